//! Real faults against real `isac-uav` processes on a real (throwaway) PostgreSQL: a replica's
//! clock skewed ±30 s (Debian's libfaketime), a replica cut off from the database by a TCP proxy
//! the test controls while it keeps running, a replica paused with SIGSTOP past its lease,
//! PostgreSQL restarted under 200 jobs, SIGTERM at several offsets around a job's end, DELETEs
//! racing claims, and an event stream whose store goes away.
//!
//! In each, every acknowledged job runs to completion exactly once and no result or event is
//! written by a stale run. Traffic is loopback only; every wait is bounded. The first five are
//! the defects of issue 16 (`ISAC_UAV_TEST_BIN=<older build>` shows them failing there).
//!
//! Issue 30's, at the end: a database behind a proxy that refuses or drops packets (liveness
//! answers at once, readiness turns 503 within 2 s, event streams of queued and running jobs on
//! API-only and worker replicas end with `error` within 3 s), five restarts in a row under load
//! with `--max-attempts 1` (no job fails: a claim whose commit's answer was lost is given back
//! uncounted), and a result replaced by a text value (500 `store-integrity` everywhere).

use std::path::PathBuf;
use std::time::{Duration, Instant};

use reqwest::{Client, StatusCode};
use serde_json::{json, Value};
use time::format_description::well_known::Rfc3339;
use time::OffsetDateTime;

use crate::helpers::jobs::{client, job, slow, small, submit_ok, sweep_points, wait_state};
use crate::helpers::pg::PgCluster;
use crate::helpers::proxy::Proxy;
use crate::helpers::replica::{gauge, Launch, Replica};

/// libfaketime's multi-threaded preload library (Debian package `faketime`).
fn faketime_lib() -> PathBuf {
    let found = std::fs::read_dir("/usr/lib")
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.path().join("faketime/libfaketimeMT.so.1"))
        .chain([PathBuf::from("/usr/lib/faketime/libfaketimeMT.so.1")])
        .find(|p| p.is_file());
    found.unwrap_or_else(|| panic!("libfaketimeMT.so.1 not found: install the Debian package `faketime` (apt-get install -y faketime)"))
}

fn time_of(v: &Value) -> OffsetDateTime {
    OffsetDateTime::parse(v.as_str().unwrap_or_else(|| panic!("not a time: {v}")), &Rfc3339).unwrap()
}

/// Every event of a finished job, through SSE: (event, data).
async fn events(c: &Client, base: &str, id: &str) -> Vec<(String, Value)> {
    let mut resp = c.get(format!("{base}/v1/jobs/{id}/events")).send().await.unwrap();
    assert_eq!(resp.status(), StatusCode::OK);
    let mut text = String::new();
    let until = Instant::now() + Duration::from_secs(20);
    while !text.contains("event: done") {
        assert!(Instant::now() < until, "no done event: {text}");
        match tokio::time::timeout(Duration::from_secs(10), resp.chunk()).await {
            Ok(Ok(Some(chunk))) => text.push_str(&String::from_utf8_lossy(&chunk)),
            Ok(Ok(None)) => break,
            other => panic!("event stream failed: {other:?}"),
        }
    }
    let mut out = Vec::new();
    for block in text.split("\n\n") {
        let mut event = String::new();
        let mut data = String::new();
        for line in block.lines() {
            if let Some(v) = line.strip_prefix("event:") {
                event = v.trim().to_string();
            } else if let Some(v) = line.strip_prefix("data:") {
                data.push_str(v.trim());
            }
        }
        if !event.is_empty() {
            out.push((event, serde_json::from_str(&data).unwrap_or(Value::Null)));
        }
    }
    out
}

/// Wait (bounded by `limit`) until the job's record carries progress.
async fn wait_for_progress(c: &Client, base: &str, id: &str, limit: Duration) {
    let until = Instant::now() + limit;
    while job(c, base, id).await["progress"].is_null() {
        assert!(Instant::now() < until, "job {id} reported no progress within {limit:?}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// The job's events say one run wrote its end: one `done`, and after the last `running` only
/// that run's progress, its iterations increasing.
fn one_run_wrote_the_end(events: &[(String, Value)]) {
    let dones = events.iter().filter(|(e, _)| e == "done").count();
    assert_eq!(dones, 1, "one done: {events:?}");
    let last_start = events.iter().rposition(|(e, d)| e == "state" && d["state"] == "running").expect("a start");
    let its: Vec<u64> =
        events[last_start..].iter().filter(|(e, _)| e == "progress").map(|(_, d)| d["iteration"].as_u64().unwrap()).collect();
    assert!(its.windows(2).all(|w| w[1] > w[0]), "progress of two runs after the last start: {its:?}");
}

/// The result was computed by the run the record shows: its solve took no longer than that
/// run's start to finish.
fn result_is_of_the_last_run(j: &Value) {
    let run_ms = (time_of(&j["finished_at"]) - time_of(&j["started_at"])).as_seconds_f64() * 1e3;
    let solve_ms = j["result"]["solve_ms"].as_f64().expect("a result");
    assert!(solve_ms <= run_ms + 500.0, "solve_ms {solve_ms} of a run longer than the record's {run_ms} ms: {j}");
}

/// Defect 1: leases were written with the owner's clock and checked with the reaper's. An
/// API-only replica 30 s ahead reaped a healthy worker's job until it failed, a worker 30 s
/// behind had its jobs reaped at once, and a +30 s insert pushed `created_at` ahead of
/// `started_at`. Now every time is the database's.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_skewed_clock_on_a_replica_changes_nothing() {
    let lib = faketime_lib();
    let lib = lib.to_str().unwrap();
    let pg = PgCluster::start();
    let url = pg.url();
    let skewed = |offset: &'static str| -> Vec<(&'static str, String)> {
        vec![("LD_PRELOAD", lib.to_string()), ("FAKETIME", offset.to_string()), ("FAKETIME_DONT_FAKE_MONOTONIC", "1".into())]
    };
    let ahead = skewed("+30s");
    let ahead_env: Vec<(&str, &str)> = ahead.iter().map(|(k, v)| (*k, v.as_str())).collect();
    let api_ahead = Replica::launch(Launch {
        command: &["serve", "--addr", "127.0.0.1:0"],
        url: &url,
        args: &["--api-only", "--lease-s", "3"],
        env: &ahead_env,
    });
    let mut worker = Replica::start(&url, &["--workers", "1", "--lease-s", "3"]);
    let c = client();

    let t0 = OffsetDateTime::now_utc();
    let id = submit_ok(&c, &api_ahead.base, &slow(6.0)).await;
    let j = wait_state(&c, &api_ahead.base, &id, Duration::from_secs(40), &["succeeded", "failed"]).await;
    assert_eq!(j["state"], "succeeded", "the +30 s replica's reaper took a healthy job: {j}");
    assert_eq!(j["attempts"], 1, "reaped and run again: {j}");
    let created = time_of(&j["created_at"]);
    assert!((created - t0).whole_seconds().abs() <= 5, "created_at {created} is not the database's time ({t0})");
    assert!(time_of(&j["started_at"]) >= created, "started before it was created: {j}");

    // A worker 30 s behind, with the +30 s replica reaping.
    worker.kill9();
    let behind = skewed("-30s");
    let behind_env: Vec<(&str, &str)> = behind.iter().map(|(k, v)| (*k, v.as_str())).collect();
    let worker_behind = Replica::launch(Launch {
        command: &["serve", "--addr", "127.0.0.1:0"],
        url: &url,
        args: &["--workers", "1", "--lease-s", "3"],
        env: &behind_env,
    });
    let id = submit_ok(&c, &worker_behind.base, &slow(5.0)).await;
    let j = wait_state(&c, &api_ahead.base, &id, Duration::from_secs(40), &["succeeded", "failed"]).await;
    assert_eq!(j["state"], "succeeded", "{j}");
    assert_eq!(j["attempts"], 1, "the -30 s worker's lease looked expired to the others: {j}");
    let m = c.get(format!("{}/metrics", worker_behind.base)).send().await.unwrap().text().await.unwrap();
    assert_eq!(gauge(&m, "isac_uav_jobs_started_total"), 1);
}

/// Defect 2: a replica with two workers, cut off from PostgreSQL while it ran a job, got the job
/// back on its second worker after another replica requeued it, while the first run went on;
/// both passed the owner check (the owner name is the process's) and the stale run wrote
/// progress and the result. Now every write names its claim.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_replica_cut_off_from_postgres_never_runs_a_job_twice() {
    let pg = PgCluster::start();
    let url = pg.url();
    let db = url.rsplit('/').next().unwrap().to_string();
    let proxy = Proxy::start(format!("127.0.0.1:{}", pg.port()).parse().unwrap()).await;
    let via_proxy = format!("postgres://postgres@{}/{db}", proxy.addr);
    // Heartbeats every second; the idle second worker looks at the queue more often than that.
    let cut_off = Replica::start(&via_proxy, &["--workers", "2", "--lease-s", "3"]);
    let reaper = Replica::start(&url, &["--api-only", "--lease-s", "1"]);
    let c = client();
    let id = submit_ok(&c, &reaper.base, &slow(8.0)).await;
    wait_state(&c, &reaper.base, &id, Duration::from_secs(30), &["running"]).await;
    // The steps are ordered by what the store and the proxy saw, not by sleeps: the cut comes
    // once the run has written progress (so it has something to write again), and the proxy
    // lets the store back once the cut-off replica has tried it after the requeue.
    wait_for_progress(&c, &reaper.base, &id, Duration::from_secs(30)).await;
    proxy.cut();
    // Past the lease: the other replica requeues the job.
    let requeued = wait_state(&c, &reaper.base, &id, Duration::from_secs(20), &["queued"]).await;
    assert_eq!(requeued["attempts"], 1);
    let refused_at_requeue = proxy.refused();
    let until = Instant::now() + Duration::from_secs(20);
    while proxy.refused() == refused_at_requeue {
        assert!(Instant::now() < until, "the cut-off replica did not try the store within 20 s of the requeue");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    proxy.restore();
    let j = wait_state(&c, &reaper.base, &id, Duration::from_secs(60), &["succeeded", "failed", "cancelled"]).await;
    assert_eq!(j["state"], "succeeded", "{j}");
    assert_eq!(j["attempts"], 2, "one crash-equivalent (the lost lease), one run to the end: {j}");
    // Both runs over on the cut-off replica (its registry empty): a stale run has made every
    // write it was going to.
    let until = Instant::now() + Duration::from_secs(30);
    loop {
        let m = c.get(format!("{}/metrics", cut_off.base)).send().await.unwrap().text().await.unwrap();
        assert!(m.lines().any(|l| l.starts_with("isac_uav_workers_busy ")), "no busy gauge: {m}");
        if gauge(&m, "isac_uav_workers_busy") == 0 {
            break;
        }
        assert!(Instant::now() < until, "a run still going on the cut-off replica 30 s after the job ended");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let j = job(&c, &reaper.base, &id).await;
    result_is_of_the_last_run(&j);
    one_run_wrote_the_end(&events(&c, &reaper.base, &id).await);
    let m = c.get(format!("{}/metrics", cut_off.base)).send().await.unwrap().text().await.unwrap();
    assert_eq!(gauge(&m, "isac_uav_jobs_started_total"), 2, "the cut-off replica ran it again itself");
}

/// Defect 3: a SIGTERM that came just after the solver finished (or in the last round trip)
/// ended the job `cancelled`, a final state, though no one sent a DELETE. Now a job whose solver
/// finished is recorded `succeeded`; one stopped by the shutdown goes back to the queue.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_around_a_jobs_end_never_cancels_it() {
    let pg = PgCluster::start();
    let url = pg.url();
    let api = Replica::start(&url, &["--api-only"]);
    let c = client();
    let mut outcomes = Vec::new();
    for offset_ms in [650u64, 750, 800, 830, 860, 900, 1000] {
        let mut worker = Replica::start(&url, &["--workers", "1", "--shutdown-grace-s", "0"]);
        let id = submit_ok(&c, &api.base, &slow(0.8)).await;
        // Timed from `started_at` (the database's clock, this machine's): a poll may see the job
        // only after it started.
        let seen = wait_state(&c, &api.base, &id, Duration::from_secs(30), &["running", "succeeded", "failed", "cancelled"]).await;
        let at = time_of(&seen["started_at"]) + Duration::from_millis(offset_ms);
        let wait = (at - OffsetDateTime::now_utc()).as_seconds_f64();
        if wait > 0.0 {
            tokio::time::sleep(Duration::from_secs_f64(wait)).await;
        }
        worker.sigterm();
        let j = c.get(format!("{}/v1/jobs/{id}", api.base)).send().await.unwrap().json::<Value>().await.unwrap();
        outcomes.push((offset_ms, id, j));
    }
    let cancelled: Vec<u64> = outcomes.iter().filter(|(_, _, j)| j["state"] == "cancelled").map(|(o, _, _)| *o).collect();
    assert!(cancelled.is_empty(), "no DELETE was sent, yet SIGTERM at {cancelled:?} ms after the start left the job cancelled");
    let mut requeued = Vec::new();
    for (offset_ms, id, j) in outcomes {
        match j["state"].as_str().unwrap() {
            "succeeded" => assert!(j["result"].is_object(), "{offset_ms} ms: {j}"),
            "queued" => {
                assert_eq!(j["attempts"], 0, "{offset_ms} ms: a hand-back is not an attempt: {j}");
                assert!(j.get("result").is_none(), "{offset_ms} ms: {j}");
                requeued.push(id);
            }
            other => panic!("{offset_ms} ms after the start, SIGTERM left the job {other}: {j}"),
        }
    }
    // The jobs given back run again to the end.
    let _worker = Replica::start(&url, &["--workers", "1"]);
    for id in &requeued {
        let j = wait_state(&c, &api.base, id, Duration::from_secs(30), &["succeeded"]).await;
        assert_eq!(j["attempts"], 1, "{j}");
    }
}

/// Defect 4: an SSE stream whose store went away just ended, like a finished job's. Now it
/// ends with an `error` event carrying a `store-unavailable` problem.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_event_stream_ends_with_an_error_when_the_store_goes() {
    let mut pg = PgCluster::start();
    let url = pg.url();
    let api = Replica::start(&url, &["--api-only"]);
    let c = client();
    let id = submit_ok(&c, &api.base, &small()).await;
    let mut stream = c.get(format!("{}/v1/jobs/{id}/events", api.base)).send().await.unwrap();
    assert_eq!(stream.status(), StatusCode::OK);
    let mut text = String::new();
    while !text.contains("event: state") {
        match tokio::time::timeout(Duration::from_secs(10), stream.chunk()).await {
            Ok(Ok(Some(chunk))) => text.push_str(&String::from_utf8_lossy(&chunk)),
            other => panic!("no queued event: {other:?} {text}"),
        }
    }
    tokio::task::block_in_place(|| pg.stop());
    // The database is gone once `pg_ctl stop` has returned (it went during the stop).
    let stopped = Instant::now();
    let until = stopped + Duration::from_secs(30);
    let mut error_after = None;
    loop {
        assert!(Instant::now() < until, "the stream neither failed visibly nor ended: {text}");
        match tokio::time::timeout(Duration::from_secs(15), stream.chunk()).await {
            Ok(Ok(Some(chunk))) => {
                text.push_str(&String::from_utf8_lossy(&chunk));
                if error_after.is_none() && text.contains("event: error") {
                    error_after = Some(stopped.elapsed());
                }
            }
            Ok(Ok(None)) | Ok(Err(_)) => break,
            Err(_) => panic!("the stream hung after the store went: {text}"),
        }
    }
    assert!(text.contains("event: error"), "the stream ended without saying why: {text}");
    // Issue 30, finding 3: the error came 11–14 s after PostgreSQL stopped; the bound is 3 s
    // (docs/api.md), with a little for the test's own scheduling.
    let error_after = error_after.unwrap();
    println!("PostgreSQL stopped: the stream's error came {error_after:?} after the stop returned");
    assert!(error_after <= Duration::from_millis(3500), "the error came {error_after:?} after the store stopped");
    let data = text.split("event: error").nth(1).and_then(|t| t.lines().find_map(|l| l.strip_prefix("data:"))).unwrap();
    let problem: Value = serde_json::from_str(data.trim()).unwrap();
    assert!(problem["type"].as_str().unwrap().ends_with("store-unavailable"), "{problem}");
    assert!(!text.contains("event: done"), "{text}");
}

/// Defect 5: `finish` ignored the cancel flag it read, so a DELETE answered 202 while a worker
/// was finishing a fast job could still end `succeeded`. Now 202 always ends `cancelled` (with
/// the result the run has); a 200 says what the job already was.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_delete_answered_202_always_ends_cancelled() {
    let pg = PgCluster::start();
    let url = pg.url();
    let api = Replica::start(&url, &["--api-only"]);
    let _worker = Replica::start(&url, &["--workers", "1"]);
    let c = client();
    let fast = json!({"channel": {"model": "los"}, "time": {"slots": 8}, "solver": {"upper_bound": false}});
    let mut accepted = 0;
    for i in 0..50u64 {
        let id = submit_ok(&c, &api.base, &fast).await;
        tokio::time::sleep(Duration::from_micros(200 * (i % 25))).await;
        let resp = c.delete(format!("{}/v1/jobs/{id}", api.base)).send().await.unwrap();
        let status = resp.status();
        let answered: Value = resp.json().await.unwrap();
        let j = wait_state(&c, &api.base, &id, Duration::from_secs(30), &["succeeded", "failed", "cancelled"]).await;
        match status {
            StatusCode::ACCEPTED => {
                accepted += 1;
                assert_eq!(j["state"], "cancelled", "DELETE answered 202, the job ended {}: {j}", j["state"]);
                assert!(j["result"].is_object(), "a cancelled run keeps its result: {j}");
            }
            StatusCode::OK => assert_eq!(j["state"], answered["state"], "answered {answered}, ended {j}"),
            other => panic!("DELETE answered {other}"),
        }
    }
    eprintln!("{accepted} of 50 DELETEs reached a running job");
}

/// Held: a replica paused (SIGSTOP) past its lease loses the job to another; resumed, it writes
/// nothing more: one run writes the end, `attempts` 2, one `done`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_replica_paused_past_its_lease_writes_nothing_after_the_hand_over() {
    let pg = PgCluster::start();
    let url = pg.url();
    let paused = Replica::start(&url, &["--workers", "1"]);
    let c = client();
    let id = submit_ok(&c, &paused.base, &slow(5.0)).await;
    wait_state(&c, &paused.base, &id, Duration::from_secs(30), &["running"]).await;
    tokio::time::sleep(Duration::from_millis(600)).await;
    paused.signal("STOP");
    let other = Replica::start(&url, &["--workers", "1"]);
    // The lease (2 s) runs out; the other replica requeues the job and runs it.
    let again = c.get(format!("{}/v1/jobs/{id}?wait_ms=100", other.base)).send().await.unwrap();
    assert_eq!(again.status(), StatusCode::OK);
    let until = Instant::now() + Duration::from_secs(30);
    loop {
        let m = c.get(format!("{}/metrics", other.base)).send().await.unwrap().text().await.unwrap();
        if gauge(&m, "isac_uav_jobs_started_total") == 1 {
            break;
        }
        assert!(Instant::now() < until, "the other replica never took the job over");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    paused.signal("CONT");
    let j = wait_state(&c, &other.base, &id, Duration::from_secs(40), &["succeeded", "failed", "cancelled"]).await;
    assert_eq!(j["state"], "succeeded", "{j}");
    assert_eq!(j["attempts"], 2, "{j}");
    result_is_of_the_last_run(&j);
    one_run_wrote_the_end(&events(&c, &other.base, &id).await);
}

/// Held: PostgreSQL restarted under 200 jobs on two replicas: every job ends `succeeded`, with
/// one `done`, and a start counts for each crash-equivalent only.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn postgres_restart_under_200_jobs_runs_each_once() {
    let mut pg = PgCluster::start();
    let url = pg.url();
    let replicas = [Replica::start(&url, &["--workers", "1"]), Replica::start(&url, &["--workers", "1"])];
    let c = client();
    let mut ids = Vec::new();
    for i in 0..200 {
        ids.push(submit_ok(&c, &replicas[i % 2].base, &small()).await);
    }
    tokio::task::block_in_place(|| {
        pg.stop();
        std::thread::sleep(Duration::from_secs(2));
        pg.start_again();
    });
    let mut extra_starts = 0;
    for id in &ids {
        let j = wait_state(&c, &replicas[0].base, id, Duration::from_secs(90), &["succeeded", "failed", "cancelled"]).await;
        assert_eq!(j["state"], "succeeded", "{j}");
        assert!(j["result"].is_object());
        extra_starts += j["attempts"].as_u64().unwrap() - 1;
    }
    let mut starts = 0;
    for r in &replicas {
        let m = c.get(format!("{}/metrics", r.base)).send().await.unwrap().text().await.unwrap();
        starts += gauge(&m, "isac_uav_jobs_started_total");
    }
    assert_eq!(starts, 200 + extra_starts, "a start beyond the first only for a run the restart cut off");
    for id in ids.iter().step_by(20) {
        one_run_wrote_the_end(&events(&c, &replicas[1].base, id).await);
    }
}

/// How the database goes away in the partition tests.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Outage {
    /// The proxy drops every connection and refuses new ones.
    Refuse,
    /// The proxy stops forwarding and closes nothing (a real partition).
    Drop,
}

/// An event stream read in the background: its text so far, and when it ended.
struct Stream {
    text: std::sync::Arc<std::sync::Mutex<String>>,
    ended: tokio::sync::watch::Receiver<Option<Instant>>,
}

async fn open_stream(c: &Client, base: &str, id: &str) -> Stream {
    let mut resp = c.get(format!("{base}/v1/jobs/{id}/events")).send().await.unwrap();
    assert_eq!(resp.status(), StatusCode::OK);
    let text = std::sync::Arc::new(std::sync::Mutex::new(String::new()));
    let (tx, ended) = tokio::sync::watch::channel(None);
    let t = text.clone();
    tokio::spawn(async move {
        while let Ok(Ok(Some(chunk))) = tokio::time::timeout(Duration::from_secs(120), resp.chunk()).await {
            t.lock().unwrap().push_str(&String::from_utf8_lossy(&chunk));
        }
        let _ = tx.send(Some(Instant::now()));
    });
    Stream { text, ended }
}

impl Stream {
    async fn wait_for(&self, what: &str, limit: Duration) {
        let until = Instant::now() + limit;
        while !self.text.lock().unwrap().contains(what) {
            assert!(Instant::now() < until, "no `{what}` in {}", self.text.lock().unwrap());
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }

    /// When the stream ended (bounded by `limit`), and its text.
    async fn end(&mut self, limit: Duration) -> (Instant, String) {
        let at = tokio::time::timeout(limit, self.ended.wait_for(|e| e.is_some())).await;
        let text = self.text.lock().unwrap().clone();
        let at = at.unwrap_or_else(|_| panic!("the stream did not end within {limit:?}: {text}")).unwrap().unwrap();
        (at, text)
    }
}

/// The `error` event ends the stream, with a `store-unavailable` problem.
fn ends_with_store_error(text: &str) {
    assert!(text.contains("event: error"), "the stream ended without saying why: {text}");
    let data = text.split("event: error").nth(1).and_then(|t| t.lines().find_map(|l| l.strip_prefix("data:"))).unwrap();
    let problem: Value = serde_json::from_str(data.trim()).unwrap();
    assert!(problem["type"].as_str().unwrap().ends_with("store-unavailable"), "{problem}");
}

/// Issue 30, findings 2 and 3. With the database behind a proxy that refuses or drops packets:
/// `/healthz` answers from the process alone (under 50 ms) on an API-only and a worker
/// replica; `/readyz` says 503 within 2 s; the event streams of a queued job (read through the
/// API-only replica) and of a running one (through the worker replica) end with an `error`
/// event within 3 s (`SSE_STORE_PATIENCE`, docs/api.md). Before, with packets dropped, the
/// first `/healthz` hung for over 80 s and the streams carried keep-alives for 90 s. Once the
/// proxy forwards again, both jobs end.
async fn partition(outage: Outage) {
    let pg = PgCluster::start();
    let url = pg.url();
    let db = url.rsplit('/').next().unwrap().to_string();
    let proxy = Proxy::start(format!("127.0.0.1:{}", pg.port()).parse().unwrap()).await;
    let via_proxy = format!("postgres://postgres@{}/{db}", proxy.addr);
    let worker = Replica::start(&via_proxy, &["--workers", "1", "--lease-s", "30"]);
    let api = Replica::start(&via_proxy, &["--api-only", "--lease-s", "30"]);
    let c = client();
    let running = submit_ok(&c, &api.base, &slow(6.0)).await;
    wait_state(&c, &api.base, &running, Duration::from_secs(30), &["running"]).await;
    let queued = submit_ok(&c, &api.base, &small()).await;
    let mut streams = [open_stream(&c, &api.base, &queued).await, open_stream(&c, &worker.base, &running).await];
    streams[0].wait_for("event: state", Duration::from_secs(10)).await;
    streams[1].wait_for("event: progress", Duration::from_secs(10)).await;
    let quick = Client::builder().timeout(Duration::from_secs(10)).build().unwrap();
    for r in [&api, &worker] {
        let ready = quick.get(format!("{}/readyz", r.base)).send().await.unwrap();
        assert_eq!(ready.status(), StatusCode::OK);
    }

    let cut_at = Instant::now();
    match outage {
        Outage::Refuse => proxy.cut(),
        Outage::Drop => proxy.blackhole(),
    }
    // Liveness from the first instant of the outage until the streams have ended: every
    // `/healthz` on both replicas, one after the other (bounded in count and time).
    let stop_liveness = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let liveness = {
        let (q, stop) = (quick.clone(), stop_liveness.clone());
        let urls = [&api, &worker].map(|r| format!("{}/healthz", r.base));
        tokio::spawn(async move {
            let (mut slowest, mut n) = (Duration::ZERO, 0usize);
            while !stop.load(std::sync::atomic::Ordering::SeqCst) && n < 4000 && cut_at.elapsed() < Duration::from_secs(40) {
                for url in &urls {
                    let t = Instant::now();
                    let resp = q.get(url).send().await.unwrap();
                    assert_eq!(resp.status(), StatusCode::OK);
                    let h: Value = resp.json().await.unwrap();
                    assert_eq!(h["status"], "ok");
                    slowest = slowest.max(t.elapsed());
                    n += 1;
                }
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
            (slowest, n)
        })
    };
    // Readiness: 503 within 2 s on both (each polled on its own every 50 ms).
    let polls = [&api, &worker].map(|r| {
        let (q, url) = (quick.clone(), format!("{}/readyz", r.base));
        tokio::spawn(async move {
            loop {
                assert!(cut_at.elapsed() < Duration::from_secs(10), "readiness never turned 503");
                if q.get(&url).send().await.unwrap().status() == StatusCode::SERVICE_UNAVAILABLE {
                    return cut_at.elapsed();
                }
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
        })
    });
    let mut not_ready = Vec::new();
    for p in polls {
        not_ready.push(Some(p.await.unwrap()));
    }
    // The streams: an `error` within 3 s (and a little for the test's own scheduling).
    let mut ended = Vec::new();
    for s in streams.iter_mut() {
        let (at, text) = s.end(Duration::from_secs(30)).await;
        ends_with_store_error(&text);
        ended.push(at.duration_since(cut_at));
    }
    // Liveness: from the process alone, whatever the store does.
    stop_liveness.store(true, std::sync::atomic::Ordering::SeqCst);
    let (slowest, probes) = liveness.await.unwrap();
    assert!(probes >= 20, "{outage:?}: only {probes} liveness probes during the outage");
    println!(
        "{outage:?}: /readyz 503 after {not_ready:?}; slowest of {probes} /healthz during the outage {slowest:?}; streams ended after {ended:?}"
    );
    for t in &not_ready {
        assert!(t.unwrap() <= Duration::from_millis(2200), "{outage:?}: /readyz 503 only after {t:?}");
    }
    assert!(slowest < Duration::from_millis(50), "{outage:?}: /healthz took {slowest:?}");
    for t in &ended {
        assert!(*t <= Duration::from_millis(3500), "{outage:?}: the stream's error came {t:?} after the outage");
    }

    proxy.restore();
    for id in [&queued, &running] {
        let j = wait_state(&c, &api.base, id, Duration::from_secs(90), &["succeeded", "failed", "cancelled"]).await;
        assert_eq!(j["state"], "succeeded", "{j}");
    }
    let ready = quick.get(format!("{}/readyz", api.base)).send().await.unwrap();
    assert_eq!(ready.status(), StatusCode::OK);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_database_that_drops_packets_leaves_liveness_alone_and_ends_streams_loudly() {
    partition(Outage::Drop).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_database_that_refuses_ends_streams_within_3_s() {
    partition(Outage::Refuse).await;
}

/// Issue 30, finding 4: after `pg_ctl restart -m fast` under load, 3 of 360 jobs ended with
/// `attempts: 2` though no replica died: a claim committed in the transaction whose answer the
/// restart cut off was left to its lease's expiry and counted as a crash. Now the worker chose
/// the claim's id, gives back whatever runs under it once the database answers, uncounted.
/// With `--max-attempts 1`, five fast restarts in a row under 480 jobs on three replicas fail
/// no job, and every job ends with one counted start.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn five_postgres_restarts_in_a_row_fail_no_job() {
    const JOBS: usize = 480;
    let mut pg = PgCluster::start();
    let url = pg.url();
    let args = ["--workers", "1", "--max-attempts", "1", "--lease-s", "10", "--queue-capacity", "1000"];
    let replicas = [Replica::start(&url, &args), Replica::start(&url, &args), Replica::start(&url, &args)];
    let c = client();
    // The Rician preset without the bound: 25–40 ms a solve, short enough for the workers to
    // claim ahead (a claim in flight beside every solve), long enough that the queue outlasts
    // the restarts. Submitted by eight clients at once.
    let body = json!({"solver": {"upper_bound": false}});
    let mut ids = Vec::new();
    for round in 0..JOBS / 8 {
        let sends = (0..8).map(|k| submit_ok(&c, &replicas[(round * 8 + k) % 3].base, &body));
        ids.extend(futures_util::future::join_all(sends).await);
    }
    // Each restart must meet work in flight: the jobs not finished yet when it begins, read
    // from the database itself (it is up then).
    let unfinished = || async {
        let (db, conn) = tokio_postgres::connect(&url, tokio_postgres::NoTls).await.unwrap();
        let conn = tokio::spawn(conn);
        let n: i64 = db
            .query_one("SELECT count(*) FROM jobs WHERE state IN ('queued', 'running')", &[])
            .await
            .unwrap()
            .get(0);
        drop(db);
        let _ = conn.await;
        n
    };
    let mut in_flight = Vec::new();
    for _ in 0..5 {
        in_flight.push(unfinished().await);
        tokio::task::block_in_place(|| {
            pg.stop();
            pg.start_again();
        });
        tokio::time::sleep(Duration::from_millis(400)).await;
    }
    println!("five restarts: jobs unfinished as each began: {in_flight:?}");
    assert!(in_flight.iter().all(|&n| n > 0), "a restart met an empty queue (not under load): {in_flight:?}");
    let mut attempts = std::collections::BTreeMap::new();
    for id in &ids {
        let j = wait_state(&c, &replicas[0].base, id, Duration::from_secs(120), &["succeeded", "failed", "cancelled"]).await;
        assert_eq!(j["state"], "succeeded", "no restart may fail a job: {j}");
        *attempts.entry(j["attempts"].as_u64().unwrap()).or_insert(0) += 1;
    }
    println!("five restarts: {} jobs, attempts {attempts:?}", ids.len());
    assert_eq!(attempts.keys().copied().collect::<Vec<_>>(), vec![1], "attempts count starts, not restarts: {attempts:?}");
}

/// Issue 30, finding 5: with one result replaced by a text value, `/result` answered 200 with
/// the raw text. Now every stored form is checked: the text value is a 500 `store-integrity` on
/// `/result`, on the job record and in the sweep that holds it; a JSON result stored as text
/// before (the form rows had before results were compressed) still reads.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_text_value_in_the_result_column_is_an_integrity_error() {
    let pg = PgCluster::start();
    let url = pg.url();
    let server = Replica::start(&url, &["--workers", "1"]);
    let c = client();
    let (sid, points) = sweep_points(&c, &server.base, &[5, 10]).await;
    for id in &points {
        wait_state(&c, &server.base, id, Duration::from_secs(60), &["succeeded"]).await;
    }
    let (db, conn) = tokio_postgres::connect(&url, tokio_postgres::NoTls).await.unwrap();
    tokio::spawn(conn);
    let legacy = c.get(format!("{}/v1/jobs/{}/result", server.base, points[1])).send().await.unwrap().text().await.unwrap();
    db.execute("UPDATE job_results SET result = $2, result_lz4 = NULL WHERE job_id = $1", &[&points[0], &"not a result"])
        .await
        .unwrap();
    db.execute("UPDATE job_results SET result = $2, result_lz4 = NULL WHERE job_id = $1", &[&points[1], &legacy]).await.unwrap();
    for path in [format!("/v1/jobs/{}/result", points[0]), format!("/v1/jobs/{}", points[0]), format!("/v1/sweeps/{sid}")] {
        let resp = c.get(format!("{}{path}", server.base)).send().await.unwrap();
        assert_eq!(resp.status(), StatusCode::INTERNAL_SERVER_ERROR, "{path}");
        let p: Value = resp.json().await.unwrap();
        assert!(p["type"].as_str().unwrap().ends_with("store-integrity"), "{path}: {p}");
        assert!(p["detail"].as_str().unwrap().contains("postgres"), "{path}: {p}");
    }
    let resp = c.get(format!("{}/v1/jobs/{}/result", server.base, points[1])).send().await.unwrap();
    assert_eq!(resp.status(), StatusCode::OK, "a JSON result stored as text still reads");
    assert_eq!(resp.text().await.unwrap(), legacy);
}
