//! Flood: 10,000 submissions in a row against `--queue-capacity 64` keep the server's resident
//! memory bounded: the overflow gets 503s, the store never holds more than `--max-stored-jobs`
//! finished jobs, nothing else comes back. Real binary, loopback only, bounded in count and time.

use std::process::Command;
use std::time::{Duration, Instant};

use crate::helpers::replica::spawn_listening;
use crate::helpers::TempDir;

const SUBMISSIONS: usize = 10_000;
const MAX_STORED: usize = 50;
/// Growth allowed after warm-up. Far below what 10,000 stored results would take (each result
/// of the Rician preset is about 60 kB of JSON, plus its job record and event log).
const RSS_GROWTH_LIMIT_KB: u64 = 48 * 1024;

fn rss_kb(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).expect("procfs");
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .expect("VmRSS line")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ten_thousand_submissions_keep_memory_bounded() {
    let data_dir = TempDir::new("flood");
    let mut command = Command::new(env!("CARGO_BIN_EXE_isac-uav"));
    command
        .args(["serve", "--addr", "127.0.0.1:0", "--workers", "1", "--queue-capacity", "64"])
        .args(["--max-stored-jobs", &MAX_STORED.to_string(), "--sweep-interval-s", "1"])
        .args(["--data-dir", data_dir.path()])
        .env("RUST_LOG", "warn");
    let (mut child, base) = spawn_listening(command, Duration::from_secs(30));
    let pid = child.id();
    let client = reqwest::Client::builder().timeout(Duration::from_secs(10)).build().unwrap();
    // The Rician preset without the bound: 25–40 ms a solve, far slower than one client's
    // submissions (1–3 ms each), so the queue fills and back-pressure is tested. (A 10-slot LoS
    // job, about 1 ms since the starts step serially while short, was drained as fast as it was
    // submitted, and the queue never filled.)
    let body = serde_json::json!({"solver": {"upper_bound": false}});

    let deadline = Instant::now() + Duration::from_secs(240);
    let (mut accepted, mut rejected) = (0usize, 0usize);
    let mut baseline_kb = 0;
    let mut peak_kb = 0;
    for i in 0..SUBMISSIONS {
        assert!(Instant::now() < deadline, "flood did not finish in time ({i} sent)");
        let resp = client.post(format!("{base}/v1/jobs")).json(&body).send().await.unwrap();
        match resp.status().as_u16() {
            202 => accepted += 1,
            // 429: this one client holds its share of the queue; 503: the queue is full. Both are
            // back-pressure with Retry-After.
            429 | 503 => {
                assert!(resp.headers().contains_key("retry-after"));
                rejected += 1;
            }
            other => panic!("submission {i}: unexpected status {other}"),
        }
        if i == 500 {
            baseline_kb = rss_kb(pid);
        }
        if i % 250 == 0 {
            peak_kb = peak_kb.max(rss_kb(pid));
        }
    }
    assert_eq!(accepted + rejected, SUBMISSIONS);
    assert!(rejected > 0, "the queue never filled: the flood did not test back-pressure");
    assert!(accepted > MAX_STORED, "too few accepted ({accepted}) to exercise the stored-jobs cap");
    // Let the queue drain and the retention sweep run, then check the store's size.
    let drain_deadline = Instant::now() + Duration::from_secs(120);
    loop {
        let metrics = client.get(format!("{base}/metrics")).send().await.unwrap().text().await.unwrap();
        let gauge = |state: &str| -> usize {
            metrics
                .lines()
                .find_map(|l| l.strip_prefix(&format!("isac_uav_jobs{{state=\"{state}\"}} ")))
                .and_then(|v| v.trim().parse().ok())
                .unwrap_or(0)
        };
        let unfinished = gauge("queued") + gauge("running");
        let finished = gauge("succeeded") + gauge("failed") + gauge("cancelled");
        if unfinished == 0 && finished <= MAX_STORED {
            break;
        }
        assert!(Instant::now() < drain_deadline, "queue did not drain or store not trimmed: {unfinished} unfinished, {finished} finished");
        tokio::time::sleep(Duration::from_millis(250)).await;
    }
    let final_kb = rss_kb(pid);
    peak_kb = peak_kb.max(final_kb);
    let _ = child.kill();
    let _ = child.wait();
    println!("flood: {accepted} accepted, {rejected} rejected; RSS after 500: {baseline_kb} kB, peak {peak_kb} kB, final {final_kb} kB");
    assert!(
        peak_kb.saturating_sub(baseline_kb) < RSS_GROWTH_LIMIT_KB,
        "resident memory grew by {} kB (baseline {baseline_kb} kB, peak {peak_kb} kB)",
        peak_kb - baseline_kb
    );
}
