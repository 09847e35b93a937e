//! Durability, retention, limits and authentication of the HTTP service (issue 4).
//! Real servers on 127.0.0.1:0 (in process, or the real binary for the crash test), reqwest over
//! loopback. Every loop is bounded in count and time.

use std::process::{Child, Command};
use std::time::{Duration, Instant};

use isac_uav::service::{self, Config};
use reqwest::header::{AUTHORIZATION, WWW_AUTHENTICATE};
use reqwest::{Client, StatusCode};
use serde_json::{json, Value};
use time::format_description::well_known::Rfc3339;
use time::OffsetDateTime;

use crate::helpers::jobs::{assert_problem, client, small, submit_keyed, submit_keyed_ok};
use crate::helpers::replica::spawn_listening;
use crate::helpers::{config_in, spawn_app, TempDir};

/// Runs until its time limit.
fn slow(time_limit_s: f64) -> Value {
    json!({
        "channel": {"model": "los"}, "time": {"slots": 300}, "uav": {"tx_antennas": 32},
        "solver": {"algorithm": "ao", "max_iterations": 100000, "tolerance": 1e-12, "upper_bound": false, "time_limit_s": time_limit_s}
    })
}

async fn get_job(client: &Client, base: &str, id: &str, wait_ms: u64) -> (StatusCode, Value) {
    let resp = client.get(format!("{base}/v1/jobs/{id}?wait_ms={wait_ms}")).send().await.unwrap();
    let status = resp.status();
    (status, resp.json().await.unwrap())
}

fn is_terminal(job: &Value) -> bool {
    matches!(job["state"].as_str(), Some("succeeded" | "failed" | "cancelled"))
}

async fn wait_done(client: &Client, base: &str, id: &str, limit: Duration) -> Value {
    let deadline = Instant::now() + limit;
    for _ in 0..1000 {
        let (status, job) = get_job(client, base, id, 5_000).await;
        assert_eq!(status, StatusCode::OK, "{job}");
        if is_terminal(&job) {
            return job;
        }
        assert!(Instant::now() < deadline, "job {id} not finished within {limit:?}: {job}");
    }
    panic!("job {id} did not finish");
}

fn ts(v: &Value) -> OffsetDateTime {
    OffsetDateTime::parse(v.as_str().unwrap_or_else(|| panic!("not a time: {v}")), &Rfc3339).unwrap()
}

/// The real binary, killed (SIGKILL) on drop.
struct Proc {
    child: Child,
    base: String,
}

impl Proc {
    fn start(data_dir: &str, extra: &[&str]) -> Proc {
        let mut command = Command::new(env!("CARGO_BIN_EXE_isac-uav"));
        command.args(["serve", "--addr", "127.0.0.1:0", "--workers", "1", "--data-dir", data_dir]).args(extra).env("RUST_LOG", "warn");
        let (child, base) = spawn_listening(command, Duration::from_secs(30));
        Proc { child, base }
    }

    /// SIGKILL: no graceful shutdown, nothing flushed beyond what was committed.
    fn kill9(mut self) {
        self.child.kill().expect("kill -9");
        let _ = self.child.wait();
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn kill9_then_restart_recovers_every_acknowledged_job() {
    let dir = TempDir::new("crash");
    let client = client();
    let first = Proc::start(&dir.path(), &["--queue-capacity", "8"]);
    let base = first.base.clone();

    let slow_job = submit_keyed_ok(&client, &base, &slow(3.0), Some("crash-key")).await;
    let slow_id = slow_job["id"].as_str().unwrap().to_string();
    let mut small_ids = Vec::new();
    for _ in 0..3 {
        let job = submit_keyed_ok(&client, &base, &small(), None).await;
        small_ids.push(job["id"].as_str().unwrap().to_string());
    }
    // Wait until the slow one is running (one worker: the small ones stay queued behind it).
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        let (_, job) = get_job(&client, &base, &slow_id, 0).await;
        if job["state"] == "running" {
            assert_eq!(job["attempts"], 1);
            break;
        }
        assert!(Instant::now() < deadline, "slow job never started: {job}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    // Acknowledged immediately before the kill: the 202 means it is on disk.
    let last = submit_keyed_ok(&client, &base, &small(), None).await;
    small_ids.push(last["id"].as_str().unwrap().to_string());
    first.kill9();

    // Restart on the same data dir with a queue smaller than what is recovered: all still run.
    let second = Proc::start(&dir.path(), &["--queue-capacity", "1"]);
    let base = second.base.clone();

    // The retried POST with the same key returns the original job.
    let retry = submit_keyed(&client, &base, &slow(3.0), Some("crash-key")).await;
    assert_eq!(retry.status(), StatusCode::OK);
    let retry: Value = retry.json().await.unwrap();
    assert_eq!(retry["id"], slow_job["id"]);
    assert_eq!(retry["created_at"], slow_job["created_at"]);

    let done = wait_done(&client, &base, &slow_id, Duration::from_secs(40)).await;
    assert_eq!(done["state"], "succeeded", "{done}");
    assert_eq!(done["attempts"], 2, "re-run from scratch after the crash");
    let status = done["result"]["status"].as_str().unwrap();
    assert!(["converged", "time_limit", "max_iterations"].contains(&status), "{status}");
    assert_eq!(done["result"]["trajectory_m"].as_array().unwrap().len(), 300);
    assert_eq!(done["created_at"], slow_job["created_at"]);
    for id in &small_ids {
        let done = wait_done(&client, &base, id, Duration::from_secs(30)).await;
        assert_eq!(done["state"], "succeeded", "{done}");
        assert_eq!(done["attempts"], 1);
        assert_eq!(done["result"]["status"], "converged");
        assert_eq!(done["result"]["trajectory_m"].as_array().unwrap().len(), 10);
        assert!(done["result"]["metrics"]["avg_secrecy_rate_bps_hz"].as_f64().unwrap() > 0.0);
        let expires = ts(&done["expires_at"]);
        assert_eq!(expires - ts(&done["finished_at"]), time::Duration::days(7), "default TTL");
        let resp = client.get(format!("{base}/v1/jobs/{id}/result")).send().await.unwrap();
        assert_eq!(resp.status(), StatusCode::OK);
    }
    let list: Value = client.get(format!("{base}/v1/jobs?state=succeeded")).send().await.unwrap().json().await.unwrap();
    assert_eq!(list["jobs"].as_array().unwrap().len(), 5);
    drop(second);

    // A third start reads the finished jobs back from disk: record, result and events.
    let third = Proc::start(&dir.path(), &[]);
    let base = third.base.clone();
    let (status, job) = get_job(&client, &base, &slow_id, 0).await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(job["state"], "succeeded");
    assert_eq!(job["attempts"], 2);
    assert_eq!(job["result"], done["result"]);
    let resp = client.get(format!("{base}/v1/jobs/{slow_id}/events")).send().await.unwrap();
    let text = tokio::time::timeout(Duration::from_secs(10), resp.text()).await.unwrap().unwrap();
    assert!(text.contains("event: state") && text.contains("event: done"), "{text}");
    assert!(text.contains("succeeded"), "{text}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn finished_jobs_expire_after_the_ttl() {
    let dir = TempDir::new("ttl");
    let cfg = Config {
        result_ttl: Duration::from_secs(1),
        sweep_interval: Duration::from_millis(200),
        ..config_in(&dir.path())
    };
    let (_server, _, base) = spawn_app(cfg).await;
    let client = client();
    let job = submit_keyed_ok(&client, &base, &small(), Some("ttl-key")).await;
    assert!(job["expires_at"].is_null(), "unfinished: no expiry: {job}");
    let id = job["id"].as_str().unwrap().to_string();
    let done = wait_done(&client, &base, &id, Duration::from_secs(30)).await;
    assert_eq!(done["state"], "succeeded");
    assert_eq!(ts(&done["expires_at"]) - ts(&done["finished_at"]), time::Duration::seconds(1));

    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let (status, _) = get_job(&client, &base, &id, 0).await;
        if status == StatusCode::NOT_FOUND {
            break;
        }
        assert!(Instant::now() < deadline, "job not swept within 10 s");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let resp = client.get(format!("{base}/v1/jobs/{id}/result")).send().await.unwrap();
    assert_problem(resp, StatusCode::NOT_FOUND).await;
    let list: Value = client.get(format!("{base}/v1/jobs")).send().await.unwrap().json().await.unwrap();
    assert!(list["jobs"].as_array().unwrap().is_empty());
    // Its idempotency key went with it: the same key now makes a new job.
    let again = submit_keyed_ok(&client, &base, &small(), Some("ttl-key")).await;
    assert_ne!(again["id"], job["id"]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn oldest_finished_jobs_beyond_max_stored_jobs_are_deleted() {
    let dir = TempDir::new("maxjobs");
    let cfg = Config { max_stored_jobs: 2, sweep_interval: Duration::from_millis(200), ..config_in(&dir.path()) };
    let (server, _, base) = spawn_app(cfg).await;
    let client = client();
    let mut ids = Vec::new();
    for _ in 0..4 {
        let job = submit_keyed_ok(&client, &base, &small(), None).await;
        let id = job["id"].as_str().unwrap().to_string();
        wait_done(&client, &base, &id, Duration::from_secs(30)).await;
        ids.push(id);
    }
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let list: Value = client.get(format!("{base}/v1/jobs")).send().await.unwrap().json().await.unwrap();
        let listed: Vec<String> =
            list["jobs"].as_array().unwrap().iter().map(|j| j["id"].as_str().unwrap().to_string()).collect();
        if listed.len() == 2 {
            assert_eq!(listed, vec![ids[3].clone(), ids[2].clone()], "the two newest remain, newest first");
            break;
        }
        assert!(Instant::now() < deadline, "not swept down to 2 within 10 s: {listed:?}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    for old in &ids[..2] {
        assert_eq!(get_job(&client, &base, old, 0).await.0, StatusCode::NOT_FOUND);
    }
    for new in &ids[2..] {
        assert_eq!(get_job(&client, &base, new, 0).await.0, StatusCode::OK);
    }
    // The store holds exactly what the API shows: no stale finished job lives on in memory.
    let counts = server.state.store.counts().await.unwrap();
    assert_eq!(counts.values().sum::<u64>(), 2, "{counts:?}");
    let metrics = client.get(format!("{base}/metrics")).send().await.unwrap().text().await.unwrap();
    assert!(metrics.contains("isac_uav_jobs{state=\"succeeded\"} 2"), "{metrics}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idempotency_keys_survive_a_restart() {
    let dir = TempDir::new("idem");
    let client = client();
    let (server, _, base) = spawn_app(config_in(&dir.path())).await;
    let first = submit_keyed_ok(&client, &base, &small(), Some("restart-key")).await;
    let id = first["id"].as_str().unwrap().to_string();
    let done = wait_done(&client, &base, &id, Duration::from_secs(30)).await;
    tokio::time::timeout(Duration::from_secs(20), server.shutdown()).await.expect("shutdown");

    let (_server, _, base) = spawn_app(config_in(&dir.path())).await;
    let again = submit_keyed(&client, &base, &small(), Some("restart-key")).await;
    assert_eq!(again.status(), StatusCode::OK);
    assert_eq!(again.headers()["location"].to_str().unwrap(), format!("/v1/jobs/{id}"));
    let again: Value = again.json().await.unwrap();
    assert_eq!(again["id"], first["id"]);
    assert_eq!(again["created_at"], first["created_at"]);
    assert_eq!(again["state"], "succeeded");
    assert_eq!(again["result"], done["result"]);
    let other = submit_keyed(&client, &base, &slow(1.0), Some("restart-key")).await;
    let p = assert_problem(other, StatusCode::UNPROCESSABLE_ENTITY).await;
    assert!(p["type"].as_str().unwrap().ends_with("idempotency-key-reused"));
    let list: Value = client.get(format!("{base}/v1/jobs")).send().await.unwrap().json().await.unwrap();
    assert_eq!(list["jobs"].as_array().unwrap().len(), 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn api_key_protects_v1_and_optionally_metrics() {
    let client = client();
    let key = "s3cret-key-0123456789";
    for metrics_require_key in [false, true] {
        let cfg = Config {
            api_key: Some(key.into()),
            metrics_require_key,
            ..config_in(":memory:")
        };
        let (_server, _, base) = spawn_app(cfg).await;
        // missing, wrong (same length, other length, other scheme): 401 problem + WWW-Authenticate
        for auth in [None, Some("Bearer s3cret-key-0123456788".to_string()), Some("Bearer s3cret".into()),
            Some(format!("Basic {key}")), Some(format!("Bearer {key}x"))]
        {
            let mut req = client.get(format!("{base}/v1/jobs"));
            if let Some(a) = &auth {
                req = req.header(AUTHORIZATION, a);
            }
            let resp = req.send().await.unwrap();
            assert!(resp.headers()[WWW_AUTHENTICATE].to_str().unwrap().starts_with("Bearer"), "{auth:?}");
            let p = assert_problem(resp, StatusCode::UNAUTHORIZED).await;
            assert!(p["type"].as_str().unwrap().ends_with("unauthorized"));
        }
        let resp = client.post(format!("{base}/v1/jobs")).json(&small()).send().await.unwrap();
        assert_problem(resp, StatusCode::UNAUTHORIZED).await;
        // the right key
        let resp = client.get(format!("{base}/v1/jobs")).bearer_auth(key).send().await.unwrap();
        assert_eq!(resp.status(), StatusCode::OK);
        let resp = client.post(format!("{base}/v1/jobs")).bearer_auth(key).json(&small()).send().await.unwrap();
        assert_eq!(resp.status(), StatusCode::ACCEPTED);
        // open endpoints
        for path in ["/healthz", "/readyz", "/openapi.json", "/docs/"] {
            let resp = client.get(format!("{base}{path}")).send().await.unwrap();
            assert_eq!(resp.status(), StatusCode::OK, "{path}");
        }
        let resp = client.get(format!("{base}/metrics")).send().await.unwrap();
        if metrics_require_key {
            assert_problem(resp, StatusCode::UNAUTHORIZED).await;
            let resp = client.get(format!("{base}/metrics")).bearer_auth(key).send().await.unwrap();
            assert_eq!(resp.status(), StatusCode::OK);
        } else {
            assert_eq!(resp.status(), StatusCode::OK);
        }
    }
    // without a key configured nothing is required
    let (_server, _, base) = spawn_app(config_in(":memory:")).await;
    let resp = client.get(format!("{base}/v1/jobs")).send().await.unwrap();
    assert_eq!(resp.status(), StatusCode::OK);
    // the OpenAPI document declares the scheme
    let doc: Value = serde_json::from_str(&service::openapi_json()).unwrap();
    assert_eq!(doc["components"]["securitySchemes"]["bearerAuth"]["scheme"], "bearer");
    assert_eq!(doc["paths"]["/v1/jobs"]["post"]["security"][0]["bearerAuth"], json!([]));
    assert!(doc["paths"]["/v1/jobs"]["post"]["responses"]["401"].is_object());
    // the open routes say so: `security: []`, no 401
    assert_eq!(doc["paths"]["/healthz"]["get"]["security"], json!([]));
    assert!(doc["paths"]["/healthz"]["get"]["responses"]["401"].is_null());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cost_limits_are_422_and_time_limit_is_clamped() {
    let client = client();
    let (_server, _, base) = spawn_app(config_in(":memory:")).await;
    // slots × (Nt + Nr) over the default 256000
    let big = json!({"time": {"slots": 5000}, "uav": {"tx_antennas": 64, "rx_antennas": 64},
                     "solver": {"upper_bound": false}});
    for path in ["/v1/jobs", "/v1/solve", "/v1/scenarios/validate"] {
        let resp = client.post(format!("{base}{path}")).json(&big).send().await.unwrap();
        let p = assert_problem(resp, StatusCode::UNPROCESSABLE_ENTITY).await;
        let e = &p["errors"][0];
        assert_eq!(e["path"], "time.slots", "{p}");
        let msg = e["message"].as_str().unwrap();
        assert!(msg.contains("max_slot_antennas = 256000") && msg.contains("640000"), "{msg}");
    }
    // hover-bound work over the default 65536
    let bound = json!({"time": {"slots": 1000}, "uav": {"tx_antennas": 128, "rx_antennas": 8},
                       "solver": {"upper_bound": true}});
    let resp = client.post(format!("{base}/v1/jobs")).json(&bound).send().await.unwrap();
    let p = assert_problem(resp, StatusCode::UNPROCESSABLE_ENTITY).await;
    assert_eq!(p["errors"][0]["path"], "solver.upper_bound", "{p}");
    assert!(p["errors"][0]["message"].as_str().unwrap().contains("max_bound_work = 65536"), "{p}");
    // Several devices multiply both costs: 64 devices × S = 300 × Nt = 16 is over both limits.
    let devices: Vec<Value> = (0..64).map(|k| json!({"position_m": [k as f64, 10.0]})).collect();
    let many = json!({"time": {"slots": 300}, "devices": devices, "solver": {"upper_bound": true}});
    let resp = client.post(format!("{base}/v1/scenarios/validate")).json(&many).send().await.unwrap();
    let p = assert_problem(resp, StatusCode::UNPROCESSABLE_ENTITY).await;
    let messages: Vec<&str> = p["errors"].as_array().unwrap().iter().map(|e| e["message"].as_str().unwrap()).collect();
    assert!(messages.iter().any(|m| m.contains("devices × uav.tx_antennas") && m.contains("309600")), "{p}");
    assert!(messages.iter().any(|m| m.contains("64 × 300 × 16 = 307200")), "{p}");
    // the documented sizes pass: the preset and S = 1000, Nt = 64 (with the bound)
    for ok in [json!({}), json!({"time": {"slots": 1000}, "uav": {"tx_antennas": 64, "rx_antennas": 64}})] {
        let resp = client.post(format!("{base}/v1/scenarios/validate")).json(&ok).send().await.unwrap();
        assert_eq!(resp.status(), StatusCode::OK, "{ok}");
    }
    let list: Value = client.get(format!("{base}/v1/jobs")).send().await.unwrap().json().await.unwrap();
    assert!(list["jobs"].as_array().unwrap().is_empty(), "nothing stored");

    // time limit clamped to the default 300 s, visible in the stored scenario
    let mut long = small();
    long["solver"]["time_limit_s"] = json!(3600.0);
    let job = submit_keyed_ok(&client, &base, &long, None).await;
    assert_eq!(job["scenario"]["solver"]["time_limit_s"], json!(300.0));
    let id = job["id"].as_str().unwrap();
    let (_, rec) = get_job(&client, &base, id, 0).await;
    assert_eq!(rec["scenario"]["solver"]["time_limit_s"], json!(300.0));
    wait_done(&client, &base, id, Duration::from_secs(30)).await;

    // configured limits are the ones named
    let cfg = Config { max_slot_antennas: 1000, max_time_limit_s: 5.0, ..config_in(":memory:") };
    let (_server, _, base) = spawn_app(cfg).await;
    let resp = client.post(format!("{base}/v1/jobs")).json(&json!({})).send().await.unwrap();
    let p = assert_problem(resp, StatusCode::UNPROCESSABLE_ENTITY).await;
    assert!(p["errors"][0]["message"].as_str().unwrap().contains("max_slot_antennas = 1000"), "{p}");
    let resp = client.post(format!("{base}/v1/scenarios/validate")).json(&small()).send().await.unwrap();
    let v: Value = resp.json().await.unwrap();
    assert_eq!(v["solver"]["time_limit_s"], json!(5.0));
}

#[test]
fn durations_and_key_comparison() {
    use isac_uav::service::auth::key_matches;
    use isac_uav::service::parse_duration;
    assert_eq!(parse_duration("7d").unwrap(), Duration::from_secs(7 * 86_400));
    assert_eq!(parse_duration("90").unwrap(), Duration::from_secs(90));
    assert_eq!(parse_duration("1.5s").unwrap(), Duration::from_millis(1500));
    assert_eq!(parse_duration("250ms").unwrap(), Duration::from_millis(250));
    assert_eq!(parse_duration("12h").unwrap(), Duration::from_secs(12 * 3600));
    assert_eq!(parse_duration("2w").unwrap(), Duration::from_secs(14 * 86_400));
    for bad in ["", "d", "7y", "-1s", "1e99", "abc"] {
        assert!(parse_duration(bad).is_err(), "{bad}");
    }
    assert!(key_matches(b"secret", b"secret"));
    assert!(!key_matches(b"secret", b"secreT"));
    assert!(!key_matches(b"secret", b"secret2"));
    assert!(!key_matches(b"secret", b"secre"));
    assert!(!key_matches(b"secret", b""));
}
