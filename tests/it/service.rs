//! End-to-end tests of the HTTP service: a real server on 127.0.0.1:0, reqwest over loopback.
//! Every loop is bounded in count and time.

use std::collections::HashSet;
use std::time::{Duration, Instant};

use isac_uav::service::{self, Config, JobState};
use reqwest::header::CONTENT_TYPE;
use reqwest::{Client, StatusCode};
use serde_json::{json, Value};
use time::format_description::well_known::Rfc3339;
use time::OffsetDateTime;

use crate::helpers::jobs::{self, slow, small, submit, submit_ok};
use crate::helpers::{config, spawn_app};

/// Medium scenario: ~90 iterations, well under a second.
fn medium() -> Value {
    json!({"solver": {"upper_bound": false}})
}

async fn get_job(client: &Client, base: &str, id: &str, wait_ms: u64) -> Value {
    let resp = client.get(format!("{base}/v1/jobs/{id}?wait_ms={wait_ms}")).send().await.unwrap();
    assert_eq!(resp.status(), StatusCode::OK);
    resp.json().await.unwrap()
}

fn is_terminal(job: &Value) -> bool {
    matches!(job["state"].as_str(), Some("succeeded" | "failed" | "cancelled"))
}

/// Long-poll until the job is terminal; at most `limit`.
async fn wait_done(client: &Client, base: &str, id: &str, limit: Duration) -> Value {
    let deadline = Instant::now() + limit;
    for _ in 0..1000 {
        let job = get_job(client, base, id, 5_000).await;
        if is_terminal(&job) {
            return job;
        }
        assert!(Instant::now() < deadline, "job {id} not finished within {limit:?}: {job}");
    }
    panic!("job {id} did not finish");
}

/// Poll until `pred` holds on the job record; at most `limit`.
async fn wait_until(client: &Client, base: &str, id: &str, limit: Duration, pred: impl Fn(&Value) -> bool) -> Value {
    let deadline = Instant::now() + limit;
    for _ in 0..2000 {
        let job = get_job(client, base, id, 0).await;
        if pred(&job) {
            return job;
        }
        assert!(Instant::now() < deadline, "condition not reached within {limit:?}: {job}");
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
    panic!("condition not reached");
}

/// A problem document of `status` that carries its type, title and detail.
async fn assert_problem(resp: reqwest::Response, status: StatusCode) -> Value {
    let body = jobs::assert_problem(resp, status).await;
    assert!(body["type"].is_string() && body["title"].is_string() && body["detail"].is_string(), "{body}");
    body
}

#[derive(Debug, Clone)]
struct SseEvent {
    id: u64,
    event: String,
    data: Value,
}

fn parse_sse(text: &str) -> Vec<SseEvent> {
    let mut out = Vec::new();
    for block in text.split("\n\n") {
        let (mut id, mut event, mut data) = (None, String::new(), String::new());
        for line in block.lines() {
            if let Some(v) = line.strip_prefix("id:") {
                id = Some(v.trim().parse::<u64>().unwrap());
            } else if let Some(v) = line.strip_prefix("event:") {
                event = v.trim().to_string();
            } else if let Some(v) = line.strip_prefix("data:") {
                data.push_str(v.trim_start());
            }
        }
        if let Some(id) = id {
            out.push(SseEvent { id, event, data: serde_json::from_str(&data).unwrap() });
        }
    }
    out
}

/// Read an SSE stream to its end (the server closes it after `done`).
async fn read_events(client: &Client, base: &str, id: &str, last_event_id: Option<u64>) -> Vec<SseEvent> {
    let mut req = client.get(format!("{base}/v1/jobs/{id}/events"));
    if let Some(l) = last_event_id {
        req = req.header("Last-Event-ID", l.to_string());
    }
    let resp = req.send().await.unwrap();
    assert_eq!(resp.status(), StatusCode::OK);
    assert!(resp.headers()[CONTENT_TYPE].to_str().unwrap().starts_with("text/event-stream"));
    let text = tokio::time::timeout(Duration::from_secs(30), resp.text())
        .await
        .expect("SSE stream closes after the final event")
        .unwrap();
    parse_sse(&text)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn submit_poll_long_poll_result() {
    let (_server, client, base) = spawn_app(config()).await;
    let resp = submit(&client, &base, &small()).await;
    assert_eq!(resp.status(), StatusCode::ACCEPTED);
    assert!(resp.headers().contains_key("x-request-id"));
    let location = resp.headers()["location"].to_str().unwrap().to_string();
    let job: Value = resp.json().await.unwrap();
    let id = job["id"].as_str().unwrap().to_string();
    assert_eq!(location, format!("/v1/jobs/{id}"));
    assert!(job["created_at"].is_string());
    assert!(["queued", "running"].contains(&job["state"].as_str().unwrap()));

    // plain poll
    let polled: Value = client.get(format!("{base}{location}")).send().await.unwrap().json().await.unwrap();
    assert_eq!(polled["id"], job["id"]);

    // long-poll to the end
    let done = wait_done(&client, &base, &id, Duration::from_secs(30)).await;
    assert_eq!(done["state"], "succeeded");
    assert!(done["started_at"].is_string() && done["finished_at"].is_string());
    assert!(done["progress"]["iteration"].as_u64().unwrap() >= 1);
    assert!(done["progress"]["objective_bps_hz"].as_f64().unwrap() > 0.0);
    assert_eq!(done["result"]["status"], "converged");

    // long-poll of a finished job answers at once
    let t = Instant::now();
    get_job(&client, &base, &id, 10_000).await;
    assert!(t.elapsed() < Duration::from_secs(2));

    let resp = client.get(format!("{base}/v1/jobs/{id}/result")).send().await.unwrap();
    assert_eq!(resp.status(), StatusCode::OK);
    let result: Value = resp.json().await.unwrap();
    assert_eq!(result["trajectory_m"].as_array().unwrap().len(), 10);
    assert!(result["metrics"]["avg_secrecy_rate_bps_hz"].as_f64().unwrap() > 0.0);
    assert_eq!(result, done["result"]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sse_stream_in_order_and_resume() {
    let (_server, client, base) = spawn_app(config()).await;
    let id = submit_ok(&client, &base, &medium()).await;
    let events = read_events(&client, &base, &id, None).await;
    assert!(events.len() >= 5, "{events:?}");
    for w in events.windows(2) {
        assert_eq!(w[1].id, w[0].id + 1, "ids increase by one: {events:?}");
    }
    assert_eq!(events[0].id, 1);
    let states: Vec<&str> =
        events.iter().filter(|e| e.event == "state").map(|e| e.data["state"].as_str().unwrap()).collect();
    assert_eq!(states, ["queued", "running", "succeeded"]);
    let last = events.last().unwrap();
    assert_eq!(last.event, "done");
    assert_eq!(last.data["state"], "succeeded");
    let progress: Vec<&SseEvent> = events.iter().filter(|e| e.event == "progress").collect();
    assert!(progress.len() >= 2);
    for (i, p) in progress.iter().enumerate() {
        assert_eq!(p.data["iteration"].as_u64().unwrap(), i as u64);
    }
    // order: queued, running, progress..., succeeded, done
    assert_eq!(events[1].event, "state");
    assert_eq!(events[events.len() - 2].event, "state");

    // resume in the middle
    let mid = progress[progress.len() / 2].id;
    let resumed = read_events(&client, &base, &id, Some(mid)).await;
    assert_eq!(resumed.first().unwrap().id, mid + 1);
    let tail: Vec<u64> = events.iter().filter(|e| e.id > mid).map(|e| e.id).collect();
    assert_eq!(resumed.iter().map(|e| e.id).collect::<Vec<_>>(), tail);

    // a finished job answers its final event at once
    let again = read_events(&client, &base, &id, Some(last.id)).await;
    assert_eq!(again.len(), 1);
    assert_eq!(again[0].event, "done");
    assert_eq!(again[0].id, last.id);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cancel_running_job_keeps_best_so_far() {
    let (_server, client, base) = spawn_app(config()).await;
    let id = submit_ok(&client, &base, &slow(60.0)).await;
    let running = wait_until(&client, &base, &id, Duration::from_secs(30), |j| {
        j["state"] == "running" && j["progress"]["iteration"].as_u64().unwrap_or(0) >= 1
    })
    .await;
    assert_eq!(running["state"], "running");

    // no result yet: 409 with the state
    let resp = client.get(format!("{base}/v1/jobs/{id}/result")).send().await.unwrap();
    let problem = assert_problem(resp, StatusCode::CONFLICT).await;
    assert_eq!(problem["state"], "running");

    let resp = client.delete(format!("{base}/v1/jobs/{id}")).send().await.unwrap();
    assert_eq!(resp.status(), StatusCode::ACCEPTED);
    let record: Value = resp.json().await.unwrap();
    assert_eq!(record["state"], "running", "it was still running when cancelled");

    let done = wait_done(&client, &base, &id, Duration::from_secs(20)).await;
    assert_eq!(done["state"], "cancelled");
    let result: Value = client.get(format!("{base}/v1/jobs/{id}/result")).send().await.unwrap().json().await.unwrap();
    assert_eq!(result["status"], "cancelled");
    assert_eq!(result["trajectory_m"].as_array().unwrap().len(), 400);
    assert!(!result["convergence"].as_array().unwrap().is_empty());
    assert!(result["metrics"]["avg_secrecy_rate_bps_hz"].as_f64().unwrap() > 0.0);
    assert!(result["solve_ms"].as_f64().unwrap() < 59_000.0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn queue_full_answers_503_and_does_not_store() {
    let cfg = Config { workers: 1, queue_capacity: 1, ..config() };
    let (_server, client, base) = spawn_app(cfg).await;
    let first = submit_ok(&client, &base, &slow(20.0)).await;
    wait_until(&client, &base, &first, Duration::from_secs(20), |j| j["state"] == "running").await;

    let burst = (0..6).map(|_| {
        let (client, base) = (client.clone(), base.clone());
        tokio::spawn(async move { submit(&client, &base, &small()).await })
    });
    let mut accepted = Vec::new();
    let mut rejected = 0;
    for h in burst {
        let resp = h.await.unwrap();
        if resp.status() == StatusCode::ACCEPTED {
            let job: Value = resp.json().await.unwrap();
            accepted.push(job["id"].as_str().unwrap().to_string());
        } else {
            assert!(resp.headers().contains_key("retry-after"), "503 carries Retry-After");
            let p = assert_problem(resp, StatusCode::SERVICE_UNAVAILABLE).await;
            assert!(p["type"].as_str().unwrap().ends_with("queue-full"));
            rejected += 1;
        }
    }
    assert_eq!(accepted.len(), 1, "exactly one fits in the queue");
    assert_eq!(rejected, 5);

    // A full queue is back-pressure on submissions (the 503s above), not a reason to take this
    // replica out of a load balancer: it stays ready and reports the depth.
    let ready = client.get(format!("{base}/readyz")).send().await.unwrap();
    assert_eq!(ready.status(), StatusCode::OK);
    let health: Value = ready.json().await.unwrap();
    assert_eq!(health["queue_depth"], 1);
    assert_eq!(health["queue_capacity"], 1);

    // rejected jobs were not stored
    let list: Value = client.get(format!("{base}/v1/jobs")).send().await.unwrap().json().await.unwrap();
    let ids: HashSet<String> =
        list["jobs"].as_array().unwrap().iter().map(|j| j["id"].as_str().unwrap().to_string()).collect();
    assert_eq!(ids, HashSet::from([first.clone(), accepted[0].clone()]));

    // cancelling the queued job frees the slot at once
    let resp = client.delete(format!("{base}/v1/jobs/{}", accepted[0])).send().await.unwrap();
    assert_eq!(resp.status(), StatusCode::OK);
    let rec: Value = resp.json().await.unwrap();
    assert_eq!(rec["state"], "cancelled");
    let resp = client.get(format!("{base}/v1/jobs/{}/result", accepted[0])).send().await.unwrap();
    assert_problem(resp, StatusCode::CONFLICT).await;
    let ready = client.get(format!("{base}/readyz")).send().await.unwrap();
    assert_eq!(ready.status(), StatusCode::OK);

    client.delete(format!("{base}/v1/jobs/{first}")).send().await.unwrap();
    let done = wait_done(&client, &base, &first, Duration::from_secs(20)).await;
    assert_eq!(done["state"], "cancelled");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_input_is_problem_json() {
    let cfg = Config { max_body_bytes: 64 * 1024, ..config() };
    let (_server, client, base) = spawn_app(cfg).await;
    for path in ["/v1/jobs", "/v1/solve", "/v1/scenarios/validate"] {
        let url = format!("{base}{path}");
        // 422 with the field path
        let resp = client.post(&url).json(&json!({"uav": {"tx_antennas": 0}})).send().await.unwrap();
        let p = assert_problem(resp, StatusCode::UNPROCESSABLE_ENTITY).await;
        let errors = p["errors"].as_array().unwrap();
        assert!(errors.iter().any(|e| e["path"] == "uav.tx_antennas" && e["message"].is_string()), "{p}");
        // unknown field
        let resp = client.post(&url).json(&json!({"uav": {"tx_antenas": 16}})).send().await.unwrap();
        let p = assert_problem(resp, StatusCode::UNPROCESSABLE_ENTITY).await;
        assert!(p["errors"][0]["path"].as_str().unwrap().starts_with("uav"), "{p}");
        assert!(p["errors"][0]["message"].as_str().unwrap().contains("tx_antenas"), "{p}");
        // wrong JSON type
        let resp = client.post(&url).json(&json!({"time": {"slots": "many"}})).send().await.unwrap();
        let p = assert_problem(resp, StatusCode::UNPROCESSABLE_ENTITY).await;
        assert_eq!(p["errors"][0]["path"], "time.slots");
        // 400 malformed
        let resp =
            client.post(&url).header(CONTENT_TYPE, "application/json").body("{\"uav\": ").send().await.unwrap();
        assert_problem(resp, StatusCode::BAD_REQUEST).await;
        // 415
        let resp = client.post(&url).header(CONTENT_TYPE, "text/plain").body("{}").send().await.unwrap();
        assert_problem(resp, StatusCode::UNSUPPORTED_MEDIA_TYPE).await;
        let resp = client.post(&url).body("{}").send().await.unwrap();
        assert_problem(resp, StatusCode::UNSUPPORTED_MEDIA_TYPE).await;
        // 413
        let big = format!("{{\"pad\": \"{}\"}}", "x".repeat(100 * 1024));
        let resp = client.post(&url).header(CONTENT_TYPE, "application/json").body(big).send().await.unwrap();
        assert_problem(resp, StatusCode::PAYLOAD_TOO_LARGE).await;
    }
    // nothing was queued by any of that
    let list: Value = client.get(format!("{base}/v1/jobs")).send().await.unwrap().json().await.unwrap();
    assert!(list["jobs"].as_array().unwrap().is_empty());

    // 404s
    let unknown = "00000000-0000-4000-8000-000000000000";
    for path in [
        format!("/v1/jobs/{unknown}"),
        format!("/v1/jobs/{unknown}/result"),
        format!("/v1/jobs/{unknown}/events"),
        "/v1/jobs/not-a-uuid".to_string(),
        "/no/such/route".to_string(),
    ] {
        let resp = client.get(format!("{base}{path}")).send().await.unwrap();
        assert_problem(resp, StatusCode::NOT_FOUND).await;
    }
    let resp = client.delete(format!("{base}/v1/jobs/{unknown}")).send().await.unwrap();
    assert_problem(resp, StatusCode::NOT_FOUND).await;
    // bad query parameters are 400, not 500
    let resp = client.get(format!("{base}/v1/jobs?limit=abc")).send().await.unwrap();
    assert_problem(resp, StatusCode::BAD_REQUEST).await;
    let resp = client.get(format!("{base}/v1/jobs?state=sleeping")).send().await.unwrap();
    assert_problem(resp, StatusCode::BAD_REQUEST).await;
    let resp = client.get(format!("{base}/v1/jobs?limit=0")).send().await.unwrap();
    assert_problem(resp, StatusCode::BAD_REQUEST).await;
    let resp = client.get(format!("{base}/v1/jobs/{unknown}?wait_ms=-1")).send().await.unwrap();
    assert!(resp.status() == StatusCode::BAD_REQUEST || resp.status() == StatusCode::NOT_FOUND);
    let resp = client.put(format!("{base}/v1/jobs")).send().await.unwrap();
    assert_problem(resp, StatusCode::METHOD_NOT_ALLOWED).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idempotency_key() {
    let (_server, client, base) = spawn_app(config()).await;
    let post = |body: Value, key: &'static str| {
        let (client, base) = (client.clone(), base.clone());
        async move {
            client.post(format!("{base}/v1/jobs")).header("Idempotency-Key", key).json(&body).send().await.unwrap()
        }
    };
    let first = post(small(), "key-1").await;
    assert_eq!(first.status(), StatusCode::ACCEPTED);
    let first: Value = first.json().await.unwrap();
    let again = post(small(), "key-1").await;
    assert_eq!(again.status(), StatusCode::OK);
    assert_eq!(again.headers()["location"].to_str().unwrap(), format!("/v1/jobs/{}", first["id"].as_str().unwrap()));
    let again: Value = again.json().await.unwrap();
    assert_eq!(again["id"], first["id"]);
    assert_eq!(again["created_at"], first["created_at"]);

    let other = post(medium(), "key-1").await;
    let p = assert_problem(other, StatusCode::UNPROCESSABLE_ENTITY).await;
    assert!(p["type"].as_str().unwrap().ends_with("idempotency-key-reused"));

    let fresh = post(small(), "key-2").await;
    assert_eq!(fresh.status(), StatusCode::ACCEPTED);
    let fresh: Value = fresh.json().await.unwrap();
    assert_ne!(fresh["id"], first["id"]);

    // Issue 16: keys belong to their client (its API key, or none), not to everyone: the same
    // key from a client with an API key is its own job, replayed for that client only.
    let as_other = |body: Value| {
        let (client, base) = (client.clone(), base.clone());
        async move {
            client
                .post(format!("{base}/v1/jobs"))
                .header("Idempotency-Key", "key-1")
                .bearer_auth("another-client")
                .json(&body)
                .send()
                .await
                .unwrap()
        }
    };
    let theirs = as_other(medium()).await;
    assert_eq!(theirs.status(), StatusCode::ACCEPTED, "another client's key-1 is not ours");
    let theirs: Value = theirs.json().await.unwrap();
    assert_ne!(theirs["id"], first["id"]);
    let replay = as_other(medium()).await;
    assert_eq!(replay.status(), StatusCode::OK);
    assert_eq!(replay.json::<Value>().await.unwrap()["id"], theirs["id"]);
    let ours = post(small(), "key-1").await;
    assert_eq!(ours.json::<Value>().await.unwrap()["id"], first["id"], "ours is still ours");

    let list: Value = client.get(format!("{base}/v1/jobs")).send().await.unwrap().json().await.unwrap();
    assert_eq!(list["jobs"].as_array().unwrap().len(), 3, "key-1 (ours), key-2, key-1 (theirs)");
    for id in [&first["id"], &fresh["id"], &theirs["id"]] {
        wait_done(&client, &base, id.as_str().unwrap(), Duration::from_secs(30)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_hundred_concurrent_submissions() {
    // One client may fill the whole queue here: this test is about none lost, none duplicated.
    let cfg = Config { queue_capacity: 256, client_queue_share: 1.0, ..config() };
    let (_server, client, base) = spawn_app(cfg).await;
    let handles: Vec<_> = (0..200)
        .map(|_| {
            let (client, base) = (client.clone(), base.clone());
            tokio::spawn(async move { submit_ok(&client, &base, &small()).await })
        })
        .collect();
    let mut submitted = HashSet::new();
    for h in handles {
        assert!(submitted.insert(h.await.unwrap()), "duplicate id");
    }
    assert_eq!(submitted.len(), 200);

    // wait for all (bounded), then list every page
    let deadline = Instant::now() + Duration::from_secs(45);
    loop {
        let list: Value =
            client.get(format!("{base}/v1/jobs?state=succeeded&limit=1")).send().await.unwrap().json().await.unwrap();
        let counts = client.get(format!("{base}/metrics")).send().await.unwrap().text().await.unwrap();
        if counts.contains("isac_uav_jobs{state=\"succeeded\"} 200") {
            assert_eq!(list["jobs"].as_array().unwrap().len(), 1);
            break;
        }
        assert!(Instant::now() < deadline, "not all jobs finished:\n{counts}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }

    let mut listed = Vec::new();
    let mut cursor: Option<String> = None;
    for _ in 0..10 {
        let mut url = format!("{base}/v1/jobs?limit=64&state=succeeded");
        if let Some(c) = &cursor {
            url.push_str(&format!("&cursor={c}"));
        }
        let page: Value = client.get(url).send().await.unwrap().json().await.unwrap();
        for j in page["jobs"].as_array().unwrap() {
            assert!(j.get("result").is_none(), "list items omit the result");
            assert_eq!(j["state"], "succeeded");
            listed.push((j["id"].as_str().unwrap().to_string(), j["created_at"].as_str().unwrap().to_string()));
        }
        match page["next_cursor"].as_str() {
            Some(c) => cursor = Some(c.to_string()),
            None => break,
        }
    }
    assert_eq!(listed.len(), 200, "none lost");
    let ids: HashSet<String> = listed.iter().map(|(id, _)| id.clone()).collect();
    assert_eq!(ids, submitted, "none duplicated, none foreign");
    // newest first
    for w in listed.windows(2) {
        assert!(w[0].1 >= w[1].1, "newest first: {} then {}", w[0].1, w[1].1);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn graceful_shutdown_finishes_running_job() {
    let cfg = Config { workers: 1, shutdown_grace_s: 30.0, ..config() };
    let (server, client, base) = spawn_app(cfg).await;
    let running = submit_ok(&client, &base, &slow(2.0)).await;
    wait_until(&client, &base, &running, Duration::from_secs(20), |j| j["state"] == "running").await;
    let queued = submit_ok(&client, &base, &small()).await;
    let state = server.state.clone();
    tokio::time::timeout(Duration::from_secs(40), server.shutdown()).await.expect("shutdown within the grace period");

    let job = state.store.get(running.parse().unwrap()).await.unwrap().unwrap();
    assert_eq!(job.meta.state, JobState::Succeeded, "running job finished");
    let result: isac_uav::solver::SolveResult = serde_json::from_str(job.result_json.as_deref().unwrap()).unwrap();
    assert_eq!(result.status, isac_uav::solver::Status::TimeLimit);
    // Regression (issue 8, defect 1): a clean stop never cancels users' jobs; the queued job
    // waits for the next start or another replica.
    let job = state.store.get_meta(queued.parse().unwrap()).await.unwrap().unwrap();
    assert_eq!(job.state, JobState::Queued, "queued job stays queued");
    assert_eq!(job.attempts, 0);
    // no longer accepting
    assert!(client.get(format!("{base}/healthz")).send().await.is_err());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn graceful_shutdown_requeues_after_grace() {
    let cfg = Config { workers: 1, shutdown_grace_s: 0.5, ..config() };
    let (server, client, base) = spawn_app(cfg).await;
    let id = submit_ok(&client, &base, &slow(60.0)).await;
    wait_until(&client, &base, &id, Duration::from_secs(20), |j| j["state"] == "running").await;
    let state = server.state.clone();
    tokio::time::timeout(Duration::from_secs(20), server.shutdown()).await.expect("shutdown");
    // Regression (issue 8, defect 1): past the grace the running job goes back to the queue, not
    // `cancelled`; a graceful hand-back is not a crash, so its start does not count (issue 16).
    assert_handed_back(&state, &id, "after the grace").await;
}

/// The stored job `id` as a shutdown leaves it: in the queue, no start counted, and no result,
/// so that it runs again from scratch.
async fn assert_handed_back(state: &service::AppState, id: &str, when: &str) {
    let job = state.store.get(id.parse().unwrap()).await.unwrap().unwrap();
    assert_eq!(job.meta.state, JobState::Queued, "{when}: back in (or still in) the queue");
    assert_eq!(job.meta.attempts, 0, "{when}: a hand-back does not count as an attempt");
    assert!(job.result_json.is_none(), "{when}: no result");
}

/// Regression (CI, stop 13): a shutdown that came between a worker's claim and its registering
/// the job found no running job to preempt and waited for the whole 60 s solve. The window is
/// narrow on an idle machine (`jobs::tests` hits it on purpose); here the real server is shut
/// down at several points right after a submit, and must always stop soon after the grace with
/// the job back in the queue (claimed or not) and no result.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_racing_a_claim_still_preempts() {
    for delay_ms in [0u64, 2, 5, 10, 20, 40] {
        let cfg = Config { workers: 1, shutdown_grace_s: 0.2, ..config() };
        let (server, client, base) = spawn_app(cfg).await;
        let id = submit_ok(&client, &base, &slow(60.0)).await;
        tokio::time::sleep(Duration::from_millis(delay_ms)).await;
        let state = server.state.clone();
        tokio::time::timeout(Duration::from_secs(20), server.shutdown())
            .await
            .unwrap_or_else(|_| panic!("shutdown {delay_ms} ms after the submit hung"));
        assert_handed_back(&state, &id, &format!("{delay_ms} ms after the submit")).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metrics_health_and_sync_endpoints() {
    let (_server, client, base) = spawn_app(config()).await;
    let health = client.get(format!("{base}/healthz")).send().await.unwrap();
    assert_eq!(health.status(), StatusCode::OK);
    let ready = client.get(format!("{base}/readyz")).send().await.unwrap();
    assert_eq!(ready.status(), StatusCode::OK);

    // synchronous solve
    let resp = client.post(format!("{base}/v1/solve")).json(&small()).send().await.unwrap();
    assert_eq!(resp.status(), StatusCode::OK);
    let result: Value = resp.json().await.unwrap();
    assert_eq!(result["status"], "converged");
    assert_eq!(result["trajectory_m"].as_array().unwrap().len(), 10);

    // validate expands; preset is the expanded preset
    let resp = client.post(format!("{base}/v1/scenarios/validate")).json(&json!({})).send().await.unwrap();
    assert_eq!(resp.status(), StatusCode::OK);
    let expanded: Value = resp.json().await.unwrap();
    let preset: Value =
        client.get(format!("{base}/v1/scenarios/preset")).send().await.unwrap().json().await.unwrap();
    assert_eq!(expanded, preset);
    assert_eq!(preset["uav"]["tx_antennas"], 16);

    let id = submit_ok(&client, &base, &small()).await;
    wait_done(&client, &base, &id, Duration::from_secs(30)).await;

    let resp = client.get(format!("{base}/metrics")).send().await.unwrap();
    assert_eq!(resp.status(), StatusCode::OK);
    assert!(resp.headers()[CONTENT_TYPE].to_str().unwrap().starts_with("text/plain"));
    let text = resp.text().await.unwrap();
    for needle in [
        // The synchronous solve is a job too (it shows in /v1/jobs and here).
        "isac_uav_jobs{state=\"succeeded\"} 2",
        "isac_uav_jobs{state=\"queued\"} 0",
        "isac_uav_queue_depth 0",
        "isac_uav_workers_busy ",
        "isac_uav_workers 2",
        "# TYPE isac_uav_solve_duration_seconds histogram",
        "isac_uav_solve_duration_seconds_bucket{le=\"+Inf\"} 2",
        "isac_uav_solve_duration_seconds_count 2",
        "isac_uav_http_requests_total{method=\"POST\",route=\"/v1/jobs\",status=\"202\"} 1",
        "isac_uav_http_requests_total{method=\"GET\",route=\"/v1/jobs/{id}\",status=\"200\"}",
        "isac_uav_http_requests_total{method=\"POST\",route=\"/v1/solve\",status=\"200\"} 1",
    ] {
        assert!(text.contains(needle), "missing `{needle}` in\n{text}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn request_ids_and_cors() {
    let cfg = Config { cors_origins: vec!["https://ui.example".into()], ..config() };
    let (_server, client, base) = spawn_app(cfg).await;
    let resp = client.get(format!("{base}/healthz")).send().await.unwrap();
    let rid = resp.headers()["x-request-id"].to_str().unwrap();
    assert!(uuid::Uuid::parse_str(rid).is_ok(), "generated request id: {rid}");
    let resp = client.get(format!("{base}/healthz")).header("x-request-id", "abc-123").send().await.unwrap();
    assert_eq!(resp.headers()["x-request-id"], "abc-123", "a client's id is propagated");
    let resp = client.get(format!("{base}/nope")).send().await.unwrap();
    assert!(resp.headers().contains_key("x-request-id"), "errors carry the id too");

    let preflight = client
        .request(reqwest::Method::OPTIONS, format!("{base}/v1/jobs"))
        .header("Origin", "https://ui.example")
        .header("Access-Control-Request-Method", "POST")
        .header("Access-Control-Request-Headers", "content-type,idempotency-key")
        .send()
        .await
        .unwrap();
    assert!(preflight.status().is_success());
    let h = preflight.headers();
    assert_eq!(h["access-control-allow-origin"], "https://ui.example");
    assert!(h["access-control-allow-methods"].to_str().unwrap().contains("POST"));
    assert!(h["access-control-allow-headers"].to_str().unwrap().contains("idempotency-key"));

    let other = client
        .request(reqwest::Method::OPTIONS, format!("{base}/v1/jobs"))
        .header("Origin", "https://evil.example")
        .header("Access-Control-Request-Method", "POST")
        .send()
        .await
        .unwrap();
    assert!(!other.headers().contains_key("access-control-allow-origin"));

    let simple = client.get(format!("{base}/v1/jobs")).header("Origin", "https://ui.example").send().await.unwrap();
    assert_eq!(simple.headers()["access-control-allow-origin"], "https://ui.example");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn openapi_document_and_docs() {
    let generated = service::openapi_json();
    let committed = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/openapi/openapi.json"))
        .unwrap_or_default();
    assert!(
        committed.trim_end() == generated.trim_end(),
        "openapi/openapi.json is out of date; regenerate it with `cargo run -q -- openapi > openapi/openapi.json`"
    );
    let doc: Value = serde_json::from_str(&generated).unwrap();
    assert!(doc["openapi"].as_str().unwrap().starts_with("3.1"));
    for path in [
        "/v1/jobs",
        "/v1/jobs/{id}",
        "/v1/jobs/{id}/result",
        "/v1/jobs/{id}/events",
        "/v1/jobs/{id}/plots/trajectory.svg",
        "/v1/jobs/{id}/plots/convergence.svg",
        "/v1/sweeps",
        "/v1/sweeps/{id}",
        "/v1/sweeps/{id}/plots/{metric}.svg",
        "/v1/solve",
        "/v1/scenarios/validate",
        "/v1/scenarios/preset",
        "/healthz",
        "/readyz",
        "/metrics",
    ] {
        assert!(doc["paths"][path].is_object(), "missing path {path}");
    }
    let preset = serde_json::to_value(isac_uav::model::paper_preset()).unwrap();
    assert_eq!(doc["paths"]["/v1/jobs"]["post"]["requestBody"]["content"]["application/json"]["example"], preset);
    // SSE events are described as the objects clients parse them into, one schema per event name.
    let sse = &doc["paths"]["/v1/jobs/{id}/events"]["get"]["responses"]["200"]["content"]["text/event-stream"]["schema"];
    assert_eq!(sse["$ref"], "#/components/schemas/JobEvent");
    let schemas = &doc["components"]["schemas"];
    for (event, schema, data) in [
        ("progress", "ProgressEvent", "Progress"),
        ("state", "StateEvent", "StateEventData"),
        ("done", "DoneEvent", "DoneEventData"),
        ("error", "ErrorEvent", "Problem"),
    ] {
        assert_eq!(schemas["JobEvent"]["discriminator"]["mapping"][event], format!("#/components/schemas/{schema}"));
        assert_eq!(schemas[schema]["properties"]["event"]["enum"], json!([event]));
        assert_eq!(schemas[schema]["properties"]["data"]["type"], "string", "on the wire `data` is text");
        assert_eq!(schemas[schema]["properties"]["data"]["contentSchema"]["$ref"], format!("#/components/schemas/{data}"));
    }
    let record = &doc["components"]["schemas"]["JobRecord"]["properties"];
    assert!(record["created_at"]["description"].is_string());
    assert!(doc["components"]["schemas"]["Progress"]["properties"]["objective_bps_hz"]["description"]
        .as_str()
        .unwrap()
        .contains("bps/Hz"));

    let (_server, client, base) = spawn_app(config()).await;
    let served: Value = client.get(format!("{base}/openapi.json")).send().await.unwrap().json().await.unwrap();
    assert_eq!(served, doc);
    let docs = client.get(format!("{base}/docs/")).send().await.unwrap();
    assert_eq!(docs.status(), StatusCode::OK);
    assert!(docs.text().await.unwrap().contains("swagger"));
}

/// docs/reference.md is rendered from the OpenAPI document's schemas; the committed copy must be
/// the current rendering.
#[test]
fn reference_document_is_current() {
    let generated = service::reference_markdown();
    let committed = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/docs/reference.md")).unwrap_or_default();
    assert!(
        committed == generated,
        "docs/reference.md is out of date; regenerate it with `cargo run -q -- reference > docs/reference.md`"
    );
    for field in ["uav.tx_antennas", "channel.seed", "eavesdroppers[].uncertainty_m", "metrics.objective_bps_hz", "schedule"] {
        assert!(generated.contains(&format!("| `{field}` |")), "{field} missing from the reference");
    }
}

fn ts(v: &Value) -> OffsetDateTime {
    OffsetDateTime::parse(v.as_str().unwrap_or_else(|| panic!("not a time: {v}")), &Rfc3339).unwrap()
}

/// `started_at` of a job record; `None` while it never started.
fn started_at(job: &Value) -> Option<OffsetDateTime> {
    job["started_at"].as_str().map(|_| ts(&job["started_at"]))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sync_solve_jumps_the_queue() {
    // One worker, and four jobs of ~2 s each submitted before the solve: it is judged by the
    // order the worker took them in (`started_at`), not by how long it took, so a loaded machine
    // cannot make it pass or fail. Every job still waiting when the solve came must start after it.
    let (_server, client, base) = spawn_app(Config { workers: 1, ..config() }).await;
    let mut ids = Vec::new();
    for _ in 0..4 {
        ids.push(submit_ok(&client, &base, &slow(2.0)).await);
    }
    let resp = client.post(format!("{base}/v1/solve")).json(&small()).send().await.unwrap();
    assert_eq!(resp.status(), StatusCode::OK);
    let result: Value = resp.json().await.unwrap();
    assert_eq!(result["status"], "converged");
    let list: Value = client.get(format!("{base}/v1/jobs?limit=100")).send().await.unwrap().json().await.unwrap();
    let jobs = list["jobs"].as_array().unwrap();
    assert_eq!(jobs.len(), 5, "the four jobs and the solve's: {list}");
    let solve: Vec<&Value> = jobs.iter().filter(|j| !ids.iter().any(|id| j["id"] == id.as_str())).collect();
    let [solve] = solve[..] else { panic!("one job is the solve's: {list}") };
    let (solve_created, solve_started) = (ts(&solve["created_at"]), started_at(solve).expect("the solve ran"));
    // Waiting when the solve came: not started before it was accepted.
    let waiting: Vec<&Value> = jobs
        .iter()
        .filter(|j| ids.iter().any(|id| j["id"] == id.as_str()))
        .filter(|j| started_at(j).is_none_or(|at| at > solve_created))
        .collect();
    assert!(waiting.len() >= 3, "one worker: at most one of the four had started when the solve came: {list}");
    for j in waiting {
        assert!(started_at(j).is_none_or(|at| at > solve_started), "job {} started before the solve: {list}", j["id"]);
    }
    for id in &ids {
        let _ = client.delete(format!("{base}/v1/jobs/{id}")).send().await.unwrap();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sync_solve_that_waited_answers_best_so_far() {
    // The only worker is busy for ~1.5 s, longer than the 1 s sync timeout: the solve still
    // answers 200 with what it reached, `status: time_limit`.
    let (_server, client, base) = spawn_app(Config { workers: 1, sync_timeout_s: 1.0, ..config() }).await;
    let busy = submit_ok(&client, &base, &slow(1.5)).await;
    wait_until(&client, &base, &busy, Duration::from_secs(20), |j| j["state"] == "running").await;
    let started = Instant::now();
    let resp = client.post(format!("{base}/v1/solve")).json(&medium()).send().await.unwrap();
    assert_eq!(resp.status(), StatusCode::OK);
    let result: Value = resp.json().await.unwrap();
    assert_eq!(result["status"], "time_limit", "{}", result["status"]);
    assert!(started.elapsed() < Duration::from_secs(15), "sync solve took {:?}", started.elapsed());
}
