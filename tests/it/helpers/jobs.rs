//! Scenarios and job helpers shared by the HTTP tests that talk to real servers.

#![allow(dead_code)]

use std::time::{Duration, Instant};

use reqwest::{Client, StatusCode};
use serde_json::{json, Value};

/// Small scenario: tens of ms.
pub fn small() -> Value {
    json!({"channel": {"model": "los"}, "time": {"slots": 10}, "solver": {"upper_bound": false}})
}

/// Runs until cancelled or its time limit (s): `ao` with exact beams takes ~85 ms per iteration
/// here and never meets a 1e-12 tolerance.
pub fn slow(time_limit_s: f64) -> Value {
    json!({
        "channel": {"model": "rician"}, "time": {"slots": 400}, "uav": {"tx_antennas": 64},
        "solver": {"algorithm": "ao", "max_iterations": 100000, "tolerance": 1e-12,
                   "upper_bound": false, "time_limit_s": time_limit_s}
    })
}

pub fn client() -> Client {
    Client::builder().timeout(Duration::from_secs(40)).build().unwrap()
}

pub async fn submit(c: &Client, base: &str, body: &Value) -> reqwest::Response {
    c.post(format!("{base}/v1/jobs")).json(body).send().await.unwrap()
}

/// Submit and expect a 202; the job's id.
pub async fn submit_ok(c: &Client, base: &str, body: &Value) -> String {
    let resp = submit(c, base, body).await;
    assert_eq!(resp.status(), StatusCode::ACCEPTED, "{}", resp.text().await.unwrap_or_default());
    let job: Value = resp.json().await.unwrap();
    job["id"].as_str().unwrap().to_string()
}

/// A `status` answer with a problem document (`application/problem+json`, the same `status`).
pub async fn assert_problem(resp: reqwest::Response, status: StatusCode) -> Value {
    assert_eq!(resp.status(), status);
    let ct = resp.headers().get(reqwest::header::CONTENT_TYPE).unwrap().to_str().unwrap().to_string();
    assert_eq!(ct, "application/problem+json");
    let body: Value = resp.json().await.unwrap();
    assert_eq!(body["status"], json!(status.as_u16()));
    body
}

/// Submit with an `Idempotency-Key` when `key` is given.
pub async fn submit_keyed(c: &Client, base: &str, body: &Value, key: Option<&str>) -> reqwest::Response {
    let mut req = c.post(format!("{base}/v1/jobs")).json(body);
    if let Some(k) = key {
        req = req.header("Idempotency-Key", k);
    }
    req.send().await.unwrap()
}

/// Submit (with an `Idempotency-Key` when `key` is given) and expect a 202; the job record.
pub async fn submit_keyed_ok(c: &Client, base: &str, body: &Value, key: Option<&str>) -> Value {
    let resp = submit_keyed(c, base, body, key).await;
    assert_eq!(resp.status(), StatusCode::ACCEPTED, "{}", resp.text().await.unwrap_or_default());
    resp.json().await.unwrap()
}

/// Submit a sweep of `straight` over `sensing.min_rate_bps_hz` at `values` on [`small`]; its
/// id and its points' job ids.
pub async fn sweep_points(c: &Client, base: &str, values: &[u32]) -> (String, Vec<String>) {
    let body = json!({"base": small(), "parameter": "sensing.min_rate_bps_hz", "values": values, "algorithms": ["straight"]});
    let resp = c.post(format!("{base}/v1/sweeps")).json(&body).send().await.unwrap();
    assert_eq!(resp.status(), StatusCode::ACCEPTED, "{}", resp.text().await.unwrap_or_default());
    let sweep: Value = resp.json().await.unwrap();
    let sid = sweep["id"].as_str().unwrap().to_string();
    let list: Value = c.get(format!("{base}/v1/jobs?sweep_id={sid}")).send().await.unwrap().json().await.unwrap();
    let points = list["jobs"].as_array().unwrap().iter().map(|j| j["id"].as_str().unwrap().to_string()).collect();
    (sid, points)
}

/// The job record, long-polling up to 1 s for a state change.
pub async fn job(c: &Client, base: &str, id: &str) -> Value {
    let resp = c.get(format!("{base}/v1/jobs/{id}?wait_ms=1000")).send().await.unwrap();
    assert_eq!(resp.status(), StatusCode::OK);
    resp.json().await.unwrap()
}

/// Wait (bounded by `limit`) until the job is in one of `want`; its record then.
pub async fn wait_state(c: &Client, base: &str, id: &str, limit: Duration, want: &[&str]) -> Value {
    let deadline = Instant::now() + limit;
    loop {
        let j = job(c, base, id).await;
        if want.contains(&j["state"].as_str().unwrap_or("")) {
            return j;
        }
        assert!(Instant::now() < deadline, "job {id} not in {want:?} within {limit:?}: state {}", j["state"]);
    }
}

/// The record at `url` (a job's or a sweep's), long-polled until it is terminal, within `limit`.
pub async fn finished(c: &Client, url: &str, limit: Duration) -> Value {
    let deadline = Instant::now() + limit;
    loop {
        let rec: Value = c.get(format!("{url}?wait_ms=2000")).send().await.unwrap().json().await.unwrap();
        if ["succeeded", "failed", "cancelled"].contains(&rec["state"].as_str().unwrap_or("")) {
            return rec;
        }
        assert!(Instant::now() < deadline, "{url} not finished within {limit:?}: {rec}");
    }
}

/// Submit a sweep and expect a 202; its id.
pub async fn submit_sweep_ok(c: &Client, base: &str, body: &Value) -> String {
    let resp = c.post(format!("{base}/v1/sweeps")).json(body).send().await.unwrap();
    assert_eq!(resp.status(), StatusCode::ACCEPTED, "{}", resp.text().await.unwrap_or_default());
    let sweep: Value = resp.json().await.unwrap();
    sweep["id"].as_str().unwrap().to_string()
}
