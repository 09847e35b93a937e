//! Regression tests of issue 8's defects on the embedded store: a real server on 127.0.0.1:0,
//! real SQLite files, a real full disk (a 1 MiB tmpfs). Every loop is bounded in count and time.

use std::process::Command;
use std::time::{Duration, Instant};

use isac_uav::service::{self, Config};
use reqwest::header::{CONTENT_TYPE, RETRY_AFTER};
use reqwest::{Client, StatusCode};
use serde_json::{json, Value};

use crate::helpers::jobs::{job, slow, small, submit, submit_ok, sweep_points, wait_state};
use crate::helpers::{config_in, spawn_app, TempDir};

async fn problem(resp: reqwest::Response, status: StatusCode) -> Value {
    assert_eq!(resp.status(), status);
    assert_eq!(resp.headers()[CONTENT_TYPE], "application/problem+json");
    resp.json().await.unwrap()
}

/// Defect 2: a second process on the same data dir refused to start; it is named.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn second_server_on_one_data_dir_refuses_and_names_the_holder() {
    let dir = TempDir::new("lock");
    let (first, client, base) = spawn_app(config_in(&dir.path())).await;
    let id = submit_ok(&client, &base, &small()).await;
    let second = service::spawn(config_in(&dir.path())).await;
    let err = second.err().expect("a second server on the same data dir must not start").to_string();
    assert!(err.contains("in use by another isac-uav process"), "{err}");
    assert!(err.contains(&format!("pid {}", std::process::id())), "names the holder: {err}");
    // The first one is unaffected.
    wait_state(&client, &base, &id, Duration::from_secs(30), &["succeeded"]).await;
    first.shutdown().await;
    // Once the holder is gone the data dir opens again, with the job in it.
    let (_again, client, base) = spawn_app(config_in(&dir.path())).await;
    assert_eq!(job(&client, &base, &id).await["state"], "succeeded");
}

/// Defect 5: an abandoned `/v1/solve` is cancelled, and a job behind it does not wait for it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn abandoned_sync_solve_is_cancelled() {
    let (_server, client, base) = spawn_app(Config { sync_timeout_s: 60.0, ..config_in(":memory:") }).await;
    let impatient = Client::builder().timeout(Duration::from_millis(300)).build().unwrap();
    for _ in 0..3 {
        let r = impatient.post(format!("{base}/v1/solve")).json(&slow(60.0)).send().await;
        assert!(r.is_err(), "the client gave up after 0.3 s");
    }
    let started = Instant::now();
    let id = submit_ok(&client, &base, &small()).await;
    wait_state(&client, &base, &id, Duration::from_secs(20), &["succeeded"]).await;
    assert!(started.elapsed() < Duration::from_secs(15), "the job behind them waited {:?}", started.elapsed());
    let list: Value = client.get(format!("{base}/v1/jobs?limit=10")).send().await.unwrap().json().await.unwrap();
    let cancelled = list["jobs"].as_array().unwrap().iter().filter(|j| j["state"] == "cancelled").count();
    assert_eq!(cancelled, 3, "every abandoned solve ended cancelled: {list}");
}

/// Fairness: one client may hold only its share of the queue (429 + Retry-After beyond it).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_client_gets_only_its_share_of_the_queue() {
    let (_server, client, base) = spawn_app(Config { queue_capacity: 4, client_queue_share: 0.5, ..config_in(":memory:") }).await;
    let busy = submit_ok(&client, &base, &slow(30.0)).await;
    wait_state(&client, &base, &busy, Duration::from_secs(20), &["running"]).await;
    submit_ok(&client, &base, &small()).await;
    submit_ok(&client, &base, &small()).await;
    let resp = submit(&client, &base, &small()).await;
    assert!(resp.headers().contains_key(RETRY_AFTER));
    let p = problem(resp, StatusCode::TOO_MANY_REQUESTS).await;
    assert!(p["type"].as_str().unwrap().ends_with("client-share-full"), "{p}");
    assert!(p["detail"].as_str().unwrap().contains("2 jobs queued"), "{p}");
    client.delete(format!("{base}/v1/jobs/{busy}")).send().await.unwrap();
}

/// Defect 7: a damaged row is a 500 naming the store, not a 404.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn damaged_row_is_a_500_naming_the_store() {
    let dir = TempDir::new("corrupt");
    let (_server, client, base) = spawn_app(config_in(&dir.path())).await;
    let id = submit_ok(&client, &base, &small()).await;
    wait_state(&client, &base, &id, Duration::from_secs(30), &["succeeded"]).await;
    let db = rusqlite::Connection::open(dir.join("isac-uav.sqlite3")).unwrap();
    db.busy_timeout(Duration::from_secs(5)).unwrap();
    db.execute("UPDATE jobs SET state = 'exploded' WHERE id = ?1", [&id]).unwrap();
    let resp = client.get(format!("{base}/v1/jobs/{id}")).send().await.unwrap();
    let p = problem(resp, StatusCode::INTERNAL_SERVER_ERROR).await;
    assert!(p["type"].as_str().unwrap().ends_with("store-integrity"), "{p}");
    assert!(p["detail"].as_str().unwrap().contains("sqlite"), "names the store: {p}");
    let resp = client.get(format!("{base}/v1/jobs?limit=5")).send().await.unwrap();
    problem(resp, StatusCode::INTERNAL_SERVER_ERROR).await;
}

/// Issue 30, finding 5, on SQLite: a result replaced by a text value (or a blob that is not
/// the codec's) is a 500 `store-integrity` on `/result`, the job record and the sweep; an event
/// row that does not decode ends the job's event stream with an `error` event of the same
/// problem, never served as it is.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_stored_form_is_checked() {
    let dir = TempDir::new("forms");
    let (_server, client, base) = spawn_app(config_in(&dir.path())).await;
    let (sid, points) = sweep_points(&client, &base, &[5, 10, 15]).await;
    for id in &points {
        wait_state(&client, &base, id, Duration::from_secs(30), &["succeeded"]).await;
    }
    let db = rusqlite::Connection::open(dir.join("isac-uav.sqlite3")).unwrap();
    db.busy_timeout(Duration::from_secs(5)).unwrap();
    db.execute("UPDATE job_results SET result = 'not a result' WHERE job_id = ?1", [&points[0]]).unwrap();
    db.execute("UPDATE job_results SET result = X'0105000000616263' WHERE job_id = ?1", [&points[1]]).unwrap();
    db.execute("UPDATE job_events SET data = 'garbage' WHERE job_id = ?1 AND kind = 'done'", [&points[2]]).unwrap();
    for id in &points[..2] {
        for path in [format!("/v1/jobs/{id}/result"), format!("/v1/jobs/{id}")] {
            let p = problem(client.get(format!("{base}{path}")).send().await.unwrap(), StatusCode::INTERNAL_SERVER_ERROR).await;
            assert!(p["type"].as_str().unwrap().ends_with("store-integrity"), "{path}: {p}");
            assert!(p["detail"].as_str().unwrap().contains("sqlite"), "{path}: {p}");
        }
    }
    let p = problem(client.get(format!("{base}/v1/sweeps/{sid}")).send().await.unwrap(), StatusCode::INTERNAL_SERVER_ERROR).await;
    assert!(p["type"].as_str().unwrap().ends_with("store-integrity"), "{p}");
    let mut resp = client.get(format!("{base}/v1/jobs/{}/events", points[2])).send().await.unwrap();
    assert_eq!(resp.status(), StatusCode::OK);
    let mut text = String::new();
    while let Ok(Ok(Some(chunk))) = tokio::time::timeout(Duration::from_secs(10), resp.chunk()).await {
        text.push_str(&String::from_utf8_lossy(&chunk));
    }
    assert!(text.contains("event: error") && text.contains("store-integrity"), "{text}");
    assert!(!text.contains("event: done"), "{text}");
}

/// Defect 7: the same filter rules for jobs and sweeps; a bad `Last-Event-ID` is a 400; arrays
/// are not scenarios; the sweep that used to panic the server is a 422.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn input_polish() {
    let (_server, client, base) = spawn_app(config_in(":memory:")).await;
    for url in ["/v1/jobs?state=bogus", "/v1/sweeps?state=bogus"] {
        let p = problem(client.get(format!("{base}{url}")).send().await.unwrap(), StatusCode::BAD_REQUEST).await;
        assert!(p["detail"].as_str().unwrap().contains("unknown state `bogus`"), "{url}: {p}");
    }
    let id = submit_ok(&client, &base, &small()).await;
    let resp = client.get(format!("{base}/v1/jobs/{id}/events")).header("Last-Event-ID", "banana").send().await.unwrap();
    let p = problem(resp, StatusCode::BAD_REQUEST).await;
    assert!(p["detail"].as_str().unwrap().contains("Last-Event-ID"), "{p}");
    for body in [json!([]), json!([{}, [7, 0.6]]), json!({"time": [7, 0.6]})] {
        let resp = submit(&client, &base, &body).await;
        let p = problem(resp, StatusCode::UNPROCESSABLE_ENTITY).await;
        assert!(p["errors"][0]["message"].as_str().unwrap().contains("got an array"), "{body}: {p}");
    }
    let resp = client
        .post(format!("{base}/v1/sweeps"))
        .json(&json!({"base": {"solver": [null, null, null, null, null, null]}, "parameter": "uav.tx_power_dbm", "values": [30]}))
        .send()
        .await
        .unwrap();
    let p = problem(resp, StatusCode::UNPROCESSABLE_ENTITY).await;
    assert_eq!(p["errors"][0]["path"], "base.solver", "{p}");
}

/// A tmpfs mounted on a directory, unmounted on drop (before the directory is removed).
struct Tmpfs(std::path::PathBuf);

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(&self.0).output();
    }
}

fn mount_tmpfs(dir: &std::path::Path, size: &str) -> Result<Tmpfs, String> {
    let out = Command::new("mount")
        .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
        .arg(dir)
        .output()
        .map_err(|e| format!("cannot run mount: {e}"))?;
    if out.status.success() {
        Ok(Tmpfs(dir.to_path_buf()))
    } else {
        Err(String::from_utf8_lossy(&out.stderr).into_owned())
    }
}

/// Defect 3: on a full disk a write that fails advances no visible state, `/readyz` says so,
/// and everything recovers by itself when space returns. Needs root (it mounts a tmpfs).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn full_disk_is_a_state_not_a_lie() {
    let dir = TempDir::new("full");
    let _tmpfs = mount_tmpfs(dir.dir(), "1m")
        .unwrap_or_else(|e| panic!("this test mounts a 1 MiB tmpfs and needs root (CI runs as root): {e}"));
    let cfg = Config { workers: 1, queue_capacity: 64, client_queue_share: 1.0, ..config_in(&dir.path()) };
    let (_server, client, base) = spawn_app(cfg).await;
    // Results of ~100 kB each: the disk fills within a few dozen jobs.
    let big = json!({"channel": {"model": "los"}, "time": {"slots": 300}, "uav": {"tx_antennas": 32},
                     "solver": {"upper_bound": false, "max_iterations": 3}});
    let mut accepted = Vec::new();
    let mut refused = 0;
    let deadline = Instant::now() + Duration::from_secs(60);
    while refused < 3 && accepted.len() < 400 && Instant::now() < deadline {
        let resp = submit(&client, &base, &big).await;
        match resp.status() {
            StatusCode::ACCEPTED => accepted.push(resp.json::<Value>().await.unwrap()["id"].as_str().unwrap().to_string()),
            StatusCode::SERVICE_UNAVAILABLE => {
                let p: Value = resp.json().await.unwrap();
                assert!(p["type"].as_str().unwrap().ends_with("store-unavailable"), "{p}");
                refused += 1;
            }
            other => panic!("unexpected {other}"),
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert!(refused >= 1, "the disk never filled ({} jobs accepted)", accepted.len());
    let ready = client.get(format!("{base}/readyz")).send().await.unwrap();
    assert_eq!(ready.status(), StatusCode::SERVICE_UNAVAILABLE, "not ready while the store cannot write");
    let health: Value = ready.json().await.unwrap();
    assert!(health["reason"].as_str().unwrap().contains("cannot write"), "{health}");
    // Whatever the API shows is what the database holds: every job reads back, none is shown
    // finished without its result.
    for id in &accepted {
        let resp = client.get(format!("{base}/v1/jobs/{id}")).send().await.unwrap();
        if resp.status() == StatusCode::OK {
            let j: Value = resp.json().await.unwrap();
            if j["state"] == "succeeded" {
                assert!(j["result"].is_object(), "a succeeded job has its result: {id}");
            }
        }
    }
    // Space returns: the service recovers by itself and every acknowledged job finishes once.
    let out = Command::new("mount").args(["-o", "remount,size=256m"]).arg(dir.dir()).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let until = Instant::now() + Duration::from_secs(30);
    loop {
        let r = client.get(format!("{base}/readyz")).send().await.unwrap();
        if r.status() == StatusCode::OK {
            break;
        }
        assert!(Instant::now() < until, "not ready again within 30 s of space returning");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    for id in &accepted {
        let j = wait_state(&client, &base, id, Duration::from_secs(60), &["succeeded"]).await;
        assert_eq!(j["attempts"], 1, "ran once: {id}");
        assert!(j["result"].is_object());
    }
    submit_ok(&client, &base, &small()).await;
}
