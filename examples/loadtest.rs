//! Bounded load test of the HTTP service (loopback only).
//!
//! ```sh
//! cargo run --release --example loadtest -- [--jobs 400] [--concurrency 16] [--duration-s 60] [--workers 2]
//!     [--get-rate 200] [--data-dir DIR] [--postgres | --database-url URL] [--replicas 1]
//! ```
//!
//! `--postgres` starts a throwaway PostgreSQL cluster (the test harness, `tests/common/pg.rs`;
//! needs Debian's `postgresql`), `--database-url` uses an existing one. `--replicas N` starts N
//! servers on that database, each with `--workers` workers (separate pools, connections, leases
//! and HTTP listeners; one OS process to keep the measurement simple). Clients submit to them
//! round-robin, and the bare rate uses N × workers threads.
//!
//! 1. Bare solve rate: the same small scenario solved `jobs` times directly on `workers`
//!    threads, no HTTP.
//! 2. A real server on `127.0.0.1:0` with `workers` workers: `concurrency` clients submit
//!    `jobs` jobs (`POST /v1/jobs`, retrying after `Retry-After` on 503) while a poller issues
//!    `GET /v1/jobs/{id}` on submitted jobs at `get-rate` per second; the workers are saturated
//!    throughout.
//!
//! Prints latency percentiles of both routes, throughput, and the service overhead against the
//! bare rate. Stops after `jobs` jobs or `duration-s` seconds, whichever comes first.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

#[path = "../tests/common/pg.rs"]
#[allow(dead_code)]
mod pg;

use isac_uav::model::parse_scenario;
use isac_uav::service::{self, Config};
use isac_uav::solver::{solve, Control, NoObserver, ReportOptions};

const SCENARIO: &str = r#"{"channel":{"model":"los"},"time":{"slots":10},"solver":{"upper_bound":false}}"#;

fn arg(name: &str, default: f64) -> f64 {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .map(|v| v.parse().unwrap_or_else(|_| panic!("{name} takes a number")))
        .unwrap_or(default)
}

fn percentile(sorted_ms: &[f64], p: f64) -> f64 {
    if sorted_ms.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted_ms.len() as f64 - 1.0) * p).round() as usize;
    sorted_ms[i]
}

fn summary(name: &str, mut ms: Vec<f64>, window_s: f64) {
    ms.sort_by(f64::total_cmp);
    println!(
        "| {name} | {} | {:.0} | {:.2} | {:.2} | {:.2} | {:.2} |",
        ms.len(),
        ms.len() as f64 / window_s,
        percentile(&ms, 0.5),
        percentile(&ms, 0.9),
        percentile(&ms, 0.99),
        ms.last().copied().unwrap_or(f64::NAN)
    );
}

fn bare_rate(jobs: usize, workers: usize) -> f64 {
    let sc = parse_scenario(SCENARIO).unwrap();
    let next = AtomicUsize::new(0);
    let t = Instant::now();
    std::thread::scope(|scope| {
        for _ in 0..workers {
            scope.spawn(|| {
                while next.fetch_add(1, Ordering::Relaxed) < jobs {
                    let c = Control::new(60.0);
                    std::hint::black_box(solve(&sc, &c, &mut NoObserver, ReportOptions::default()));
                }
            });
        }
    });
    jobs as f64 / t.elapsed().as_secs_f64()
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() {
    let jobs = arg("--jobs", 400.0) as usize;
    let concurrency = arg("--concurrency", 16.0) as usize;
    let duration = Duration::from_secs_f64(arg("--duration-s", 60.0));
    let per_replica = arg("--workers", 2.0) as usize;
    let replicas = (arg("--replicas", 1.0) as usize).max(1);
    let workers = per_replica * replicas;
    let poll_interval = Duration::from_secs_f64(1.0 / arg("--get-rate", 200.0));

    let bare = tokio::task::spawn_blocking(move || bare_rate(jobs, workers)).await.unwrap();

    // `--data-dir DIR` measures the durable SQLite store; the default is its in-memory mode.
    let args: Vec<String> = std::env::args().collect();
    let data_dir = args.iter().position(|a| a == "--data-dir").and_then(|i| args.get(i + 1)).cloned();
    let mut cluster = None;
    let database_url = if args.iter().any(|a| a == "--postgres") {
        let c = pg::PgCluster::start();
        let url = c.url();
        cluster = Some(c);
        Some(url)
    } else {
        args.iter().position(|a| a == "--database-url").and_then(|i| args.get(i + 1)).cloned()
    };
    // All clients come from one address here: give them the whole queue.
    let mut config =
        Config { addr: "127.0.0.1:0".into(), workers: per_replica, queue_capacity: 64, client_queue_share: 1.0, ..Config::default() };
    if let Some(dir) = &data_dir {
        config.data_dir = dir.into();
    }
    config.database_url = database_url.clone();
    let mut servers = Vec::new();
    for _ in 0..replicas {
        servers.push(service::spawn(config.clone()).await.expect("server starts"));
    }
    let bases: Vec<String> = servers.iter().map(|s| s.url()).collect();
    let base = bases[0].clone();
    let client = reqwest::Client::builder().timeout(Duration::from_secs(30)).build().unwrap();
    let body: serde_json::Value = serde_json::from_str(SCENARIO).unwrap();

    let start = Instant::now();
    let deadline = start + duration;
    let submitted = Arc::new(AtomicUsize::new(0));
    let rejected = Arc::new(AtomicUsize::new(0));
    let ids = Arc::new(Mutex::new(Vec::<String>::new()));
    let post_ms = Arc::new(Mutex::new(Vec::<f64>::new()));
    let get_ms = Arc::new(Mutex::new(Vec::<f64>::new()));
    let stop_poller = Arc::new(AtomicBool::new(false));

    let poller = {
        let (client, base, ids, get_ms, stop) = (client.clone(), base.clone(), ids.clone(), get_ms.clone(), stop_poller.clone());
        tokio::spawn(async move {
            let mut k = 0usize;
            while !stop.load(Ordering::Relaxed) && Instant::now() < deadline {
                let id = {
                    let ids = ids.lock().unwrap();
                    if ids.is_empty() {
                        None
                    } else {
                        Some(ids[(k * 7919) % ids.len()].clone())
                    }
                };
                k += 1;
                match id {
                    Some(id) => {
                        let t = Instant::now();
                        let resp = client.get(format!("{base}/v1/jobs/{id}")).send().await.unwrap();
                        assert!(resp.status().is_success());
                        resp.bytes().await.unwrap();
                        get_ms.lock().unwrap().push(t.elapsed().as_secs_f64() * 1e3);
                        // A dashboard-like poll rate, not a CPU-bound spin that would starve the
                        // solver workers on a small machine.
                        tokio::time::sleep(poll_interval).await;
                    }
                    None => tokio::time::sleep(Duration::from_millis(2)).await,
                }
            }
        })
    };

    let mut clients = Vec::new();
    for n in 0..concurrency {
        let (client, base, body) = (client.clone(), bases[n % bases.len()].clone(), body.clone());
        let (submitted, rejected, ids, post_ms) = (submitted.clone(), rejected.clone(), ids.clone(), post_ms.clone());
        clients.push(tokio::spawn(async move {
            while submitted.fetch_add(1, Ordering::Relaxed) < jobs {
                loop {
                    if Instant::now() > deadline {
                        return;
                    }
                    let t = Instant::now();
                    let resp = client.post(format!("{base}/v1/jobs")).json(&body).send().await.unwrap();
                    let status = resp.status().as_u16();
                    post_ms.lock().unwrap().push(t.elapsed().as_secs_f64() * 1e3);
                    if status == 202 {
                        let job: serde_json::Value = resp.json().await.unwrap();
                        ids.lock().unwrap().push(job["id"].as_str().unwrap().to_string());
                        break;
                    }
                    assert_eq!(status, 503, "unexpected status");
                    rejected.fetch_add(1, Ordering::Relaxed);
                    // Back off briefly (Retry-After is a whole second; this keeps the queue full
                    // without a retry storm that would steal the workers' CPU).
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
            }
        }));
    }
    for c in clients {
        c.await.unwrap();
    }
    // Wait for the last accepted job to finish (bounded by the deadline).
    let all: Vec<String> = ids.lock().unwrap().clone();
    for id in &all {
        loop {
            let job: serde_json::Value =
                client.get(format!("{base}/v1/jobs/{id}?wait_ms=1000")).send().await.unwrap().json().await.unwrap();
            if matches!(job["state"].as_str(), Some("succeeded" | "failed" | "cancelled")) || Instant::now() > deadline {
                break;
            }
        }
    }
    let window = start.elapsed().as_secs_f64();
    stop_poller.store(true, Ordering::Relaxed);
    poller.await.unwrap();
    let service_rate = all.len() as f64 / window;

    println!("| route | requests | per s | p50 ms | p90 ms | p99 ms | max ms |");
    println!("|---|---|---|---|---|---|---|");
    let store = match &database_url {
        Some(_) => format!("PostgreSQL, {replicas} replica(s) × {per_replica} worker(s)"),
        None => format!("SQLite `{}`", data_dir.as_deref().unwrap_or(":memory:")),
    };
    println!("store: {store}");
    println!();
    summary("POST /v1/jobs (incl. 503s)", post_ms.lock().unwrap().clone(), window);
    summary("GET /v1/jobs/{id}", get_ms.lock().unwrap().clone(), window);
    println!();
    println!(
        "jobs completed: {} in {:.2} s ({} POSTs answered 503 and were retried); workers: {workers}",
        all.len(),
        window,
        rejected.load(Ordering::Relaxed)
    );
    println!(
        "solve rate: bare {bare:.1} jobs/s, through the service {service_rate:.1} jobs/s, overhead {:.1}%",
        100.0 * (1.0 - service_rate / bare)
    );
    for server in servers {
        server.shutdown().await;
    }
    drop(cluster);
}
