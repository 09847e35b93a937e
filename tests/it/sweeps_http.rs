//! Sweeps and plots over HTTP (issue 5): a real server on 127.0.0.1:0, reqwest over loopback,
//! and the real binary for the CLI comparison. Every loop is bounded in count and time.

use std::process::Command;
use std::time::{Duration, Instant};

use isac_uav::service::Config;
use reqwest::header::{ACCEPT, CONTENT_TYPE, LOCATION};
use reqwest::{Client, StatusCode};
use serde_json::{json, Value};

use crate::helpers::jobs::small;
use crate::helpers::{config, spawn_app, TempDir};

/// Runs until cancelled or its time limit (the time limit is what the sweep varies).
fn slow_base() -> Value {
    json!({
        "channel": {"model": "rician"}, "time": {"slots": 400}, "uav": {"tx_antennas": 64},
        "solver": {"algorithm": "ao", "max_iterations": 100000, "tolerance": 1e-12, "upper_bound": false, "time_limit_s": 20}
    })
}

async fn post_sweep(client: &Client, base: &str, body: &Value) -> reqwest::Response {
    client.post(format!("{base}/v1/sweeps")).json(body).send().await.unwrap()
}

async fn post_sweep_ok(client: &Client, base: &str, body: &Value) -> String {
    let resp = post_sweep(client, base, body).await;
    assert_eq!(resp.status(), StatusCode::ACCEPTED);
    let loc = resp.headers()[LOCATION].to_str().unwrap().to_string();
    let rec: Value = resp.json().await.unwrap();
    let id = rec["id"].as_str().unwrap().to_string();
    assert_eq!(loc, format!("/v1/sweeps/{id}"));
    id
}

async fn get_sweep(client: &Client, base: &str, id: &str, wait_ms: u64) -> Value {
    let resp = client.get(format!("{base}/v1/sweeps/{id}?wait_ms={wait_ms}")).send().await.unwrap();
    assert_eq!(resp.status(), StatusCode::OK);
    resp.json().await.unwrap()
}

fn is_terminal(rec: &Value) -> bool {
    matches!(rec["state"].as_str(), Some("succeeded" | "failed" | "cancelled"))
}

/// Long-poll until `pred` holds on the sweep record; at most `limit`.
async fn wait_sweep(client: &Client, base: &str, id: &str, limit: Duration, pred: impl Fn(&Value) -> bool) -> Value {
    let deadline = Instant::now() + limit;
    for _ in 0..2000 {
        let rec = get_sweep(client, base, id, 1_000).await;
        if pred(&rec) {
            return rec;
        }
        assert!(Instant::now() < deadline, "sweep {id}: condition not met within {limit:?}: {rec}");
    }
    panic!("sweep {id}: condition never met");
}

async fn wait_job(client: &Client, base: &str, id: &str, limit: Duration) -> Value {
    let deadline = Instant::now() + limit;
    for _ in 0..1000 {
        let job: Value = client.get(format!("{base}/v1/jobs/{id}?wait_ms=2000")).send().await.unwrap().json().await.unwrap();
        if is_terminal(&job) {
            return job;
        }
        assert!(Instant::now() < deadline, "job {id} not finished within {limit:?}");
    }
    panic!("job {id} did not finish");
}

/// Parse an SVG document and collect its text content.
fn svg_texts(svg: &str) -> Vec<String> {
    let doc = roxmltree::Document::parse(svg).expect("well-formed SVG");
    assert_eq!(doc.root_element().tag_name().name(), "svg");
    doc.descendants().filter(|n| n.is_text()).filter_map(|n| n.text()).map(|t| t.trim().to_string()).collect()
}

async fn get_svg(client: &Client, url: &str) -> String {
    let resp = client.get(url).send().await.unwrap();
    assert_eq!(resp.status(), StatusCode::OK, "{url}");
    assert_eq!(resp.headers()[CONTENT_TYPE], "image/svg+xml");
    resp.text().await.unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sweep_matches_cli_and_serves_csv_and_plots() {
    // Queue capacity 2 < 6 points: the points are fed in as slots free up.
    let (server, client, base) = spawn_app(Config { queue_capacity: 2, ..config() }).await;
    let request = json!({
        "base": small(), "parameter": "sensing.min_rate_bps_hz", "values": [1, 2, 3], "algorithms": ["joint", "straight"]
    });
    let id = post_sweep_ok(&client, &base, &request).await;
    let rec = wait_sweep(&client, &base, &id, Duration::from_secs(120), is_terminal).await;
    assert_eq!(rec["state"], "succeeded", "{rec}");
    assert_eq!(rec["progress"], json!({"done": 6, "total": 6}));
    assert_eq!(rec["parameter"], "sensing.min_rate_bps_hz");
    let points = rec["points"].as_array().unwrap();
    assert_eq!(points.len(), 6);

    // The CLI on the same request prints the same points.
    let dir = TempDir::new("cli");
    let base_file = dir.join("base.json");
    std::fs::write(&base_file, small().to_string()).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_isac-uav"))
        .args(["sweep", "--base", base_file.to_str().unwrap(), "--param", "sensing.min_rate_bps_hz"])
        .args(["--values", "1,2,3", "--algorithms", "joint,straight"])
        .output()
        .expect("run the CLI");
    assert!(out.status.success(), "CLI failed: {}", String::from_utf8_lossy(&out.stderr));
    let cli: Value = serde_json::from_slice(&out.stdout).expect("CLI prints JSON");
    let cli_points = cli["points"].as_array().unwrap();
    assert_eq!(cli_points.len(), points.len());
    for (h, c) in points.iter().zip(cli_points) {
        assert_eq!(h["value"], c["value"]);
        assert_eq!(h["algorithm"], c["algorithm"]);
        assert_eq!(h["status"], c["status"]);
        assert_eq!(h["avg_secrecy_rate_bps_hz"], c["avg_secrecy_rate_bps_hz"], "http {h} vs cli {c}");
    }

    // CSV via Accept.
    let resp = client.get(format!("{base}/v1/sweeps/{id}")).header(ACCEPT, "text/csv").send().await.unwrap();
    assert_eq!(resp.status(), StatusCode::OK);
    assert!(resp.headers()[CONTENT_TYPE].to_str().unwrap().starts_with("text/csv"));
    let csv = resp.text().await.unwrap();
    let lines: Vec<&str> = csv.lines().collect();
    assert!(lines[0].starts_with("parameter,value,algorithm,status,avg_secrecy_rate_bps_hz"), "{csv}");
    assert_eq!(lines.len(), 7, "{csv}");
    assert!(lines[1].starts_with("sensing.min_rate_bps_hz,1,joint,"), "{csv}");
    assert!(lines[2].starts_with("sensing.min_rate_bps_hz,1,straight,"), "{csv}");

    // Sweep plots: every metric, with one series per algorithm.
    for metric in isac_uav::plot::SWEEP_METRICS {
        let svg = get_svg(&client, &format!("{base}/v1/sweeps/{id}/plots/{metric}.svg")).await;
        let texts = svg_texts(&svg);
        assert!(texts.iter().any(|t| t == "joint"), "{metric}: {texts:?}");
        assert!(texts.iter().any(|t| t == "straight"), "{metric}: {texts:?}");
    }
    let resp = client.get(format!("{base}/v1/sweeps/{id}/plots/nope.svg")).send().await.unwrap();
    assert_eq!(resp.status(), StatusCode::NOT_FOUND);
    assert_eq!(resp.headers()[CONTENT_TYPE], "application/problem+json");

    // Listed, newest first.
    let list: Value = client.get(format!("{base}/v1/sweeps?limit=5")).send().await.unwrap().json().await.unwrap();
    assert_eq!(list["sweeps"][0]["id"], id.as_str());
    assert!(list["sweeps"][0].get("points").is_none());
    server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn invalid_sweeps_name_every_path() {
    let (_server, client, base) = spawn_app(Config { max_slot_antennas: 1000, ..config() }).await;
    let problems = |body: Value| {
        let client = client.clone();
        let base = base.clone();
        async move {
            let resp = post_sweep(&client, &base, &body).await;
            assert_eq!(resp.status(), StatusCode::UNPROCESSABLE_ENTITY, "{body}");
            assert_eq!(resp.headers()[CONTENT_TYPE], "application/problem+json");
            let p: Value = resp.json().await.unwrap();
            assert_eq!(p["status"], 422);
            p["errors"].as_array().unwrap().iter().map(|e| e["path"].as_str().unwrap().to_string()).collect::<Vec<_>>()
        }
    };
    // A parameter path that does not exist.
    let paths = problems(json!({"base": small(), "parameter": "uav.no_such_field", "values": [1], "algorithms": ["joint"]})).await;
    assert!(paths.contains(&"parameter".to_string()), "{paths:?}");
    // Bad values, each named by its index.
    let paths =
        problems(json!({"base": small(), "parameter": "uav.altitude_m", "values": [100, -5, "high"], "algorithms": ["joint"]}))
            .await;
    assert!(paths.contains(&"values[1]".to_string()), "{paths:?}");
    assert!(paths.contains(&"values[2]".to_string()), "{paths:?}");
    assert!(!paths.contains(&"values[0]".to_string()), "{paths:?}");
    // A bad base field.
    let paths = problems(json!({"base": {"uav": {"altitude_m": -1}}, "parameter": "sensing.min_rate_bps_hz", "values": [1]})).await;
    assert_eq!(paths, vec!["base.uav.altitude_m".to_string()]);
    // Unknown fields, empty lists.
    let paths = problems(json!({"parameter": "sensing.min_rate_bps_hz", "values": [1], "extra": true})).await;
    assert_eq!(paths.len(), 1, "{paths:?}");
    let paths = problems(json!({"parameter": "x", "values": [], "algorithms": []})).await;
    for p in ["parameter", "values", "algorithms"] {
        assert!(paths.contains(&p.to_string()), "{paths:?}");
    }
    // The server's cost limits apply to every point.
    let paths = problems(json!({"base": small(), "parameter": "time.slots", "values": [10, 100], "algorithms": ["joint"]})).await;
    assert_eq!(paths, vec!["values[1]".to_string()]);
    // Malformed JSON and wrong content type are not 422.
    let resp = client.post(format!("{base}/v1/sweeps")).header(CONTENT_TYPE, "application/json").body("{").send().await.unwrap();
    assert_eq!(resp.status(), StatusCode::BAD_REQUEST);
    let resp = client.post(format!("{base}/v1/sweeps")).header(CONTENT_TYPE, "text/plain").body("{}").send().await.unwrap();
    assert_eq!(resp.status(), StatusCode::UNSUPPORTED_MEDIA_TYPE);
    // Unknown sweep.
    let resp = client.get(format!("{base}/v1/sweeps/00000000-0000-4000-8000-000000000000")).send().await.unwrap();
    assert_eq!(resp.status(), StatusCode::NOT_FOUND);
    let resp = client.delete(format!("{base}/v1/sweeps/nope")).send().await.unwrap();
    assert_eq!(resp.status(), StatusCode::NOT_FOUND);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cancelled_sweep_keeps_the_points_done() {
    let (server, client, base) = spawn_app(config()).await;
    // The first point stops at its 0.3 s time limit; the others would run 20 s each.
    let request = json!({
        "base": slow_base(), "parameter": "solver.time_limit_s", "values": [0.3, 20, 20, 20, 20], "algorithms": ["ao"]
    });
    let id = post_sweep_ok(&client, &base, &request).await;
    let rec = wait_sweep(&client, &base, &id, Duration::from_secs(60), |r| r["progress"]["done"].as_u64() >= Some(1)).await;
    assert_eq!(rec["state"], "running", "{rec}");
    let resp = client.delete(format!("{base}/v1/sweeps/{id}")).send().await.unwrap();
    assert_eq!(resp.status(), StatusCode::ACCEPTED);
    let started = Instant::now();
    let rec = wait_sweep(&client, &base, &id, Duration::from_secs(60), is_terminal).await;
    assert!(started.elapsed() < Duration::from_secs(19), "cancel took {:?}", started.elapsed());
    assert_eq!(rec["state"], "cancelled", "{rec}");
    let done = rec["progress"]["done"].as_u64().unwrap();
    assert!((1..5).contains(&done), "{rec}");
    assert_eq!(rec["progress"]["total"], 5);
    let points = rec["points"].as_array().unwrap();
    assert_eq!(points.len() as u64, done);
    assert_eq!(points[0]["value"], json!(0.3));
    assert_eq!(points[0]["status"], "time_limit");
    assert!(rec["finished_at"].is_string());
    // Deleting again answers the finished record.
    let resp = client.delete(format!("{base}/v1/sweeps/{id}")).send().await.unwrap();
    assert_eq!(resp.status(), StatusCode::OK);
    // The workers are free again: a small job runs at once.
    let resp = client.post(format!("{base}/v1/jobs")).json(&small()).send().await.unwrap();
    assert_eq!(resp.status(), StatusCode::ACCEPTED);
    let job: Value = resp.json().await.unwrap();
    let job = wait_job(&client, &base, job["id"].as_str().unwrap(), Duration::from_secs(30)).await;
    assert_eq!(job["state"], "succeeded");
    server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn job_plots_are_svg_with_their_series() {
    let (server, client, base) = spawn_app(config()).await;
    let resp = client.post(format!("{base}/v1/jobs")).json(&small()).send().await.unwrap();
    assert_eq!(resp.status(), StatusCode::ACCEPTED);
    let job: Value = resp.json().await.unwrap();
    let id = job["id"].as_str().unwrap().to_string();
    let job = wait_job(&client, &base, &id, Duration::from_secs(30)).await;
    assert_eq!(job["state"], "succeeded");

    let texts = svg_texts(&get_svg(&client, &format!("{base}/v1/jobs/{id}/plots/trajectory.svg")).await);
    for label in ["joint", "device", "target (Eve)", "start", "end"] {
        assert!(texts.iter().any(|t| t == label), "trajectory lacks `{label}`: {texts:?}");
    }
    let texts = svg_texts(&get_svg(&client, &format!("{base}/v1/jobs/{id}/plots/convergence.svg")).await);
    assert!(texts.iter().any(|t| t == "joint"), "{texts:?}");

    // No result yet: 409 with the state.
    let slow = json!({
        "channel": {"model": "rician"}, "time": {"slots": 400}, "uav": {"tx_antennas": 64},
        "solver": {"algorithm": "ao", "max_iterations": 100000, "tolerance": 1e-12, "upper_bound": false, "time_limit_s": 20}
    });
    let job: Value = client.post(format!("{base}/v1/jobs")).json(&slow).send().await.unwrap().json().await.unwrap();
    let slow_id = job["id"].as_str().unwrap().to_string();
    let resp = client.get(format!("{base}/v1/jobs/{slow_id}/plots/trajectory.svg")).send().await.unwrap();
    assert_eq!(resp.status(), StatusCode::CONFLICT);
    let p: Value = resp.json().await.unwrap();
    assert!(matches!(p["state"].as_str(), Some("queued" | "running")), "{p}");
    let _ = client.delete(format!("{base}/v1/jobs/{slow_id}")).send().await.unwrap();
    let resp = client.get(format!("{base}/v1/jobs/00000000-0000-4000-8000-000000000000/plots/convergence.svg")).send().await.unwrap();
    assert_eq!(resp.status(), StatusCode::NOT_FOUND);

    // A sweep over non-numeric values cannot be plotted (422) but runs.
    let request = json!({"base": small(), "parameter": "channel.model", "values": ["los", "rician"], "algorithms": ["straight"]});
    let sid = post_sweep_ok(&client, &base, &request).await;
    let rec = wait_sweep(&client, &base, &sid, Duration::from_secs(60), is_terminal).await;
    assert_eq!(rec["state"], "succeeded", "{rec}");
    let resp = client.get(format!("{base}/v1/sweeps/{sid}/plots/avg_secrecy_rate_bps_hz.svg")).send().await.unwrap();
    assert_eq!(resp.status(), StatusCode::UNPROCESSABLE_ENTITY);
    server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unfinished_sweep_resumes_after_restart() {
    let dir = TempDir::new("restart");
    let cfg = Config { workers: 1, data_dir: dir.path().into(), shutdown_grace_s: 0.0, ..config() };
    let (server, client, base) = spawn_app(cfg.clone()).await;
    // Four points of ~0.5 s each (time-limited), on one worker.
    let request = json!({
        "base": slow_base(), "parameter": "solver.time_limit_s", "values": [0.5, 0.51, 0.52, 0.53], "algorithms": ["joint"]
    });
    let id = post_sweep_ok(&client, &base, &request).await;
    let before = wait_sweep(&client, &base, &id, Duration::from_secs(60), |r| r["progress"]["done"].as_u64() >= Some(1)).await;
    server.shutdown().await;
    assert!(before["progress"]["done"].as_u64().unwrap() < 4, "finished before the restart: {before}");

    let (server, client, base) = spawn_app(cfg).await;
    let rec = wait_sweep(&client, &base, &id, Duration::from_secs(120), is_terminal).await;
    assert_eq!(rec["state"], "succeeded", "before restart {before}, after {rec}");
    assert_eq!(rec["progress"], json!({"done": 4, "total": 4}));
    let values: Vec<Value> = rec["points"].as_array().unwrap().iter().map(|p| p["value"].clone()).collect();
    assert_eq!(values, vec![json!(0.5), json!(0.51), json!(0.52), json!(0.53)]);
    // The points finished before the restart were kept, not re-run.
    for p in before["points"].as_array().unwrap() {
        let after = rec["points"].as_array().unwrap().iter().find(|q| q["value"] == p["value"]).unwrap();
        assert_eq!(after["solve_ms"], p["solve_ms"]);
    }
    server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn monte_carlo_sweep_runs_one_job_per_seed_and_matches_offline() {
    let (_server, client, base) = spawn_app(config()).await;
    let rician = json!({"channel": {"model": "rician", "seed": 7}, "time": {"slots": 10}, "solver": {"upper_bound": false}});
    let request = json!({
        "base": rician, "parameter": "uav.tx_power_dbm", "values": [27, 30], "algorithms": ["joint"], "realizations": 3
    });
    let id = post_sweep_ok(&client, &base, &request).await;
    let rec = wait_sweep(&client, &base, &id, Duration::from_secs(120), is_terminal).await;
    assert_eq!(rec["state"], "succeeded", "{rec}");
    assert_eq!(rec["progress"], json!({"done": 6, "total": 6}), "2 points × 3 seeds");
    // Each seed is an ordinary job of the sweep.
    let jobs: Value = client.get(format!("{base}/v1/jobs?sweep_id={id}&limit=100")).send().await.unwrap().json().await.unwrap();
    let jobs = jobs["jobs"].as_array().unwrap();
    assert_eq!(jobs.len(), 6);
    let mut indices: Vec<u64> = jobs.iter().map(|j| j["sweep_index"].as_u64().unwrap()).collect();
    indices.sort();
    assert_eq!(indices, vec![0, 1, 2, 3, 4, 5]);
    // The same request planned and run offline gives the same statistics, seed by seed.
    let req: isac_uav::sweep::SweepRequest = serde_json::from_value(request.clone()).unwrap();
    let offline = isac_uav::sweep::run_offline(&isac_uav::sweep::plan(&req).unwrap(), 2);
    let points = rec["points"].as_array().unwrap();
    assert_eq!(points.len(), 2);
    for (h, o) in points.iter().zip(&offline.points) {
        let stats = &h["statistics"];
        assert_eq!(stats["seeds"], json!([7, 8, 9]), "{h}");
        let want = o.statistics.as_ref().unwrap();
        let got: Vec<f64> = stats["avg_secrecy_rate_bps_hz"]["values"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
        assert_eq!(got, want.avg_secrecy_rate_bps_hz.values, "per-seed secrecy, HTTP vs offline");
        assert_eq!(h["avg_secrecy_rate_bps_hz"].as_f64().unwrap(), o.avg_secrecy_rate_bps_hz);
        assert!(stats["avg_secrecy_rate_bps_hz"]["ci95"].as_f64().unwrap() >= 0.0);
    }
    // Too many solves for one HTTP sweep is a 422 naming `realizations`.
    let huge = json!({"base": small(), "parameter": "uav.tx_power_dbm", "values": (0..30).collect::<Vec<i32>>(),
                      "algorithms": ["joint"], "realizations": 1000});
    let resp = client.post(format!("{base}/v1/sweeps")).json(&huge).send().await.unwrap();
    assert_eq!(resp.status(), StatusCode::UNPROCESSABLE_ENTITY);
    let p: Value = resp.json().await.unwrap();
    assert_eq!(p["errors"][0]["path"], "realizations", "{p}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stream_sweep_with_every_algorithm_leaves_mrt_out_where_refused() {
    // The server's cost limit bites at value 1 only; the pair left out at value 0 (mrt with the
    // stream) must not shift the index the error names.
    let (server, client, base) = spawn_app(Config { max_slot_antennas: 500, ..config() }).await;
    let mut stream_base = small();
    stream_base["uav"] = json!({"sensing_stream": true});
    let resp = post_sweep(&client, &base, &json!({"base": stream_base, "parameter": "uav.tx_antennas", "values": [16, 64]})).await;
    assert_eq!(resp.status(), StatusCode::UNPROCESSABLE_ENTITY);
    let p: Value = resp.json().await.unwrap();
    let paths: Vec<&str> = p["errors"].as_array().unwrap().iter().map(|e| e["path"].as_str().unwrap()).collect();
    assert_eq!(paths, vec!["values[1]"], "{p}");

    // Default algorithms over the boolean: mrt runs without the stream only.
    let id = post_sweep_ok(&client, &base, &json!({"base": small(), "parameter": "uav.sensing_stream", "values": [false, true]})).await;
    let rec = wait_sweep(&client, &base, &id, Duration::from_secs(120), is_terminal).await;
    assert_eq!(rec["state"], "succeeded", "{rec}");
    assert_eq!(rec["progress"]["total"], 9, "{rec}");
    let points = rec["points"].as_array().unwrap();
    assert_eq!(points.len(), 9);
    assert!(!points.iter().any(|p| p["value"] == json!(true) && p["algorithm"] == "mrt"), "{rec}");
    for p in points {
        let c = p["avg_secrecy_capacity_bps_hz"].as_f64().expect("the capacity");
        assert!(p["avg_secrecy_rate_bps_hz"].as_f64().unwrap() <= c + 1e-9, "{p}");
    }
    // A boolean sweep plots (false and true on the x axis).
    let texts = svg_texts(&get_svg(&client, &format!("{base}/v1/sweeps/{id}/plots/avg_secrecy_capacity_bps_hz.svg")).await);
    assert!(texts.iter().any(|t| t == "false") && texts.iter().any(|t| t == "true"), "{texts:?}");
    server.shutdown().await;
}
