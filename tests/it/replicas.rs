//! Several real `isac-uav` processes on one real PostgreSQL (a throwaway cluster started by the
//! harness): every acknowledged job ends exactly once, a killed replica's jobs finish on the
//! others, events and cancels cross replicas, SIGTERM gives jobs back, and a database outage is
//! a state the service recovers from. Traffic is loopback only; every wait is bounded.

use std::time::{Duration, Instant};

use reqwest::StatusCode;
use serde_json::Value;

use crate::helpers::jobs::{client, job, slow, small, submit_ok, wait_state};
use crate::helpers::pg::PgCluster;
use crate::helpers::replica::{gauge, Replica};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn three_replicas_run_every_job_exactly_once() {
    let pg = PgCluster::start();
    let url = pg.url();
    let replicas: Vec<Replica> = (0..3).map(|_| Replica::start(&url, &["--workers", "1"])).collect();
    let c = client();
    let mut ids = Vec::new();
    for i in 0..300 {
        ids.push(submit_ok(&c, &replicas[i % 3].base, &small()).await);
    }
    let deadline = Instant::now() + Duration::from_secs(180);
    loop {
        let m = c.get(format!("{}/metrics", replicas[0].base)).send().await.unwrap().text().await.unwrap();
        let done = gauge(&m, "isac_uav_jobs{state=\"succeeded\"}");
        if done == 300 {
            break;
        }
        assert_eq!(gauge(&m, "isac_uav_jobs{state=\"failed\"}"), 0);
        assert!(Instant::now() < deadline, "only {done} of 300 succeeded within 180 s");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    // Exactly once: each job started once, and the replicas' start counters add up to 300.
    let mut starts = 0;
    for r in &replicas {
        let m = c.get(format!("{}/metrics", r.base)).send().await.unwrap().text().await.unwrap();
        starts += gauge(&m, "isac_uav_jobs_started_total");
    }
    assert_eq!(starts, 300, "starts across replicas");
    for (i, id) in ids.iter().enumerate() {
        let j = job(&c, &replicas[(i + 1) % 3].base, id).await;
        assert_eq!(j["state"], "succeeded");
        assert_eq!(j["attempts"], 1, "job {id} ran once");
        assert!(j["result"].is_object());
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn killed_replicas_job_finishes_on_another() {
    let pg = PgCluster::start();
    let url = pg.url();
    let mut a = Replica::start(&url, &["--workers", "1"]);
    let c = client();
    let id = submit_ok(&c, &a.base, &slow(4.0)).await;
    wait_state(&c, &a.base, &id, Duration::from_secs(30), &["running"]).await;
    let b = Replica::start(&url, &["--workers", "1"]);
    a.kill9();
    let killed = Instant::now();
    // The lease (2 s) runs out, the reaper requeues it, B runs it again (4 s time limit).
    let j = wait_state(&c, &b.base, &id, Duration::from_secs(40), &["succeeded"]).await;
    assert_eq!(j["attempts"], 2, "re-run once after the kill: {j}");
    assert!(killed.elapsed() < Duration::from_secs(30), "took {:?}", killed.elapsed());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn events_and_cancel_cross_replicas() {
    let pg = PgCluster::start();
    let url = pg.url();
    let api = Replica::start(&url, &["--api-only"]);
    let worker = Replica::start(&url, &["--workers", "1"]);
    let c = client();
    let id = submit_ok(&c, &api.base, &slow(60.0)).await;
    wait_state(&c, &api.base, &id, Duration::from_secs(30), &["running"]).await;
    let health: Value = c.get(format!("{}/healthz", api.base)).send().await.unwrap().json().await.unwrap();
    assert_eq!(health["role"], "api");
    assert_eq!(health["workers"], 0);

    // SSE through the API-only replica for the job running on the worker replica.
    let mut stream = c.get(format!("{}/v1/jobs/{id}/events", api.base)).send().await.unwrap();
    assert_eq!(stream.status(), StatusCode::OK);
    let mut text = String::new();
    let until = Instant::now() + Duration::from_secs(20);
    while !text.contains("event: progress") {
        assert!(Instant::now() < until, "no progress event through the other replica: {text}");
        match tokio::time::timeout(Duration::from_secs(5), stream.chunk()).await {
            Ok(Ok(Some(chunk))) => text.push_str(&String::from_utf8_lossy(&chunk)),
            other => panic!("stream ended early: {other:?}"),
        }
    }
    // DELETE through the API replica stops the job on the worker replica.
    let deleted = Instant::now();
    let resp = c.delete(format!("{}/v1/jobs/{id}", api.base)).send().await.unwrap();
    assert_eq!(resp.status(), StatusCode::ACCEPTED);
    let j = wait_state(&c, &worker.base, &id, Duration::from_secs(10), &["cancelled"]).await;
    assert!(deleted.elapsed() < Duration::from_secs(5), "cancel took {:?}", deleted.elapsed());
    assert!(j["result"].is_object(), "best-so-far result kept");
    let until = Instant::now() + Duration::from_secs(10);
    while !text.contains("event: done") {
        assert!(Instant::now() < until, "no done event: {text}");
        match tokio::time::timeout(Duration::from_secs(5), stream.chunk()).await {
            Ok(Ok(Some(chunk))) => text.push_str(&String::from_utf8_lossy(&chunk)),
            Ok(Ok(None)) => break,
            other => panic!("stream failed: {other:?}"),
        }
    }
    assert!(text.contains("\"state\":\"cancelled\""), "{text}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_gives_running_jobs_back_to_another_replica() {
    let pg = PgCluster::start();
    let url = pg.url();
    let mut a = Replica::start(&url, &["--workers", "1"]);
    let c = client();
    let running = submit_ok(&c, &a.base, &slow(3.0)).await;
    wait_state(&c, &a.base, &running, Duration::from_secs(30), &["running"]).await;
    let queued = submit_ok(&c, &a.base, &small()).await;
    let took = a.sigterm();
    assert!(took < Duration::from_secs(10), "SIGTERM took {took:?} with a 0.5 s grace");
    let b = Replica::start(&url, &["--workers", "1"]);
    let j = wait_state(&c, &b.base, &running, Duration::from_secs(40), &["succeeded"]).await;
    // Started on A, given back at the shutdown, finished on B: a hand-back is not a crash, so
    // it does not count as an attempt (issue 16).
    assert_eq!(j["attempts"], 1, "started on A, finished on B: {j}");
    let q = wait_state(&c, &b.base, &queued, Duration::from_secs(40), &["succeeded"]).await;
    assert_eq!(q["attempts"], 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn postgres_outage_is_a_state_the_service_recovers_from() {
    let mut pg = PgCluster::start();
    let url = pg.url();
    let r = Replica::start(&url, &["--workers", "1"]);
    let c = client();
    let id = submit_ok(&c, &r.base, &slow(3.0)).await;
    wait_state(&c, &r.base, &id, Duration::from_secs(30), &["running"]).await;
    pg.stop();
    let until = Instant::now() + Duration::from_secs(20);
    loop {
        let resp = c.get(format!("{}/readyz", r.base)).send().await.unwrap();
        if resp.status() == StatusCode::SERVICE_UNAVAILABLE {
            break;
        }
        assert!(Instant::now() < until, "still ready 20 s after PostgreSQL stopped");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    let resp = c.post(format!("{}/v1/jobs", r.base)).json(&small()).send().await.unwrap();
    assert_eq!(resp.status(), StatusCode::SERVICE_UNAVAILABLE, "no 202 while the store is down");
    assert!(resp.headers().contains_key("retry-after"));
    tokio::time::sleep(Duration::from_secs(1)).await;
    pg.start_again();
    let until = Instant::now() + Duration::from_secs(30);
    loop {
        let resp = c.get(format!("{}/readyz", r.base)).send().await.unwrap();
        if resp.status() == StatusCode::OK {
            break;
        }
        assert!(Instant::now() < until, "not ready within 30 s of PostgreSQL returning");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    // The acknowledged job is not lost: it ends exactly once.
    let j = wait_state(&c, &r.base, &id, Duration::from_secs(60), &["succeeded"]).await;
    assert!(j["result"].is_object());
    let after = submit_ok(&c, &r.base, &small()).await;
    wait_state(&c, &r.base, &after, Duration::from_secs(30), &["succeeded"]).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn api_only_and_worker_roles_split_the_work() {
    let pg = PgCluster::start();
    let url = pg.url();
    let api = Replica::start(&url, &["--api-only"]);
    let worker = Replica::start_as(&["worker", "--health-addr", "127.0.0.1:0"], &url, &["--workers", "2"]);
    let c = client();
    let health: Value = c.get(format!("{}/healthz", worker.base)).send().await.unwrap().json().await.unwrap();
    assert_eq!(health["role"], "worker");
    assert_eq!(health["workers"], 2);
    assert_eq!(health["store"], "postgres");
    let ready = c.get(format!("{}/readyz", worker.base)).send().await.unwrap();
    assert_eq!(ready.status(), StatusCode::OK);
    // The worker serves no job API.
    let resp = c.post(format!("{}/v1/jobs", worker.base)).json(&small()).send().await.unwrap();
    assert_eq!(resp.status(), StatusCode::NOT_FOUND);
    let ids: Vec<String> = {
        let mut v = Vec::new();
        for _ in 0..6 {
            v.push(submit_ok(&c, &api.base, &small()).await);
        }
        v
    };
    for id in &ids {
        wait_state(&c, &api.base, id, Duration::from_secs(60), &["succeeded"]).await;
    }
    let m = c.get(format!("{}/metrics", worker.base)).send().await.unwrap().text().await.unwrap();
    assert_eq!(gauge(&m, "isac_uav_jobs_started_total"), 6, "the worker ran them all");
    let m = c.get(format!("{}/metrics", api.base)).send().await.unwrap().text().await.unwrap();
    assert_eq!(gauge(&m, "isac_uav_jobs_started_total"), 0, "the API replica ran none");
}
