//! End-to-end tests of the dashboard in a real headless Chromium (issue 11), driven over W3C
//! WebDriver by Debian's `chromedriver` against the real server on 127.0.0.1:0.
//!
//! Chromium and chromedriver are required: without them these tests fail and name the Debian
//! packages (`chromium`, `chromium-driver`). Every wait is bounded.
//!
//! `ISAC_UAV_SCREENSHOTS=docs/screenshots cargo test --release --test it browser::` also saves the
//! screenshots shown in README.md and docs/dashboard.md.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use isac_uav::service::{self, Config, Server};
use serde_json::{json, Value};

use crate::helpers::config;
use crate::helpers::webdriver::{Browser, KEY_END};

const SEC: Duration = Duration::from_secs(1);

fn shots() -> Option<PathBuf> {
    std::env::var_os("ISAC_UAV_SCREENSHOTS").map(PathBuf::from)
}

async fn shot(b: &Browser, name: &str) {
    if let Some(dir) = shots() {
        b.screenshot(&dir.join(format!("{name}.png"))).await;
    }
}

/// Console entries that are errors, except network errors with one of the `expected` statuses
/// (a 422 from validation, a 401 from a wrong key: Chromium logs every non-2xx fetch).
async fn console_errors(b: &Browser, expected: &[u16]) -> Vec<String> {
    let mut bad = Vec::new();
    for e in b.console().await {
        let level = e["level"].as_str().unwrap_or("");
        let msg = e["message"].as_str().unwrap_or("").to_string();
        if level != "SEVERE" {
            continue;
        }
        let allowed = e["source"] == "network"
            && expected.iter().any(|s| msg.contains(&format!("status of {s} ")));
        if !allowed {
            bad.push(msg);
        }
    }
    let page = b.js("return window.__isacErrors || ['no dashboard']", json!([])).await;
    for e in page.as_array().cloned().unwrap_or_default() {
        bad.push(format!("page error: {e}"));
    }
    bad
}

async fn assert_clean(b: &Browser, step: &str, expected: &[u16]) {
    let errs = console_errors(b, expected).await;
    assert!(errs.is_empty(), "console errors after {step}: {errs:#?}");
}

/// Replace the scenario editor's JSON (as if pasted) and wait for the validation verdict.
async fn set_scenario(b: &Browser, scenario: &Value) {
    b.goto_hash("#/new").await;
    b.js(
        "const t = document.querySelector('#raw-json'); t.value = arguments[0]; t.dispatchEvent(new Event('input'));",
        json!([scenario.to_string()]),
    )
    .await;
    b.wait_for("document.querySelector('#validate-status').textContent.startsWith('valid:')", 20 * SEC, "valid scenario")
        .await;
}

trait Hash {
    async fn goto_hash(&self, hash: &str);
}

impl Hash for Browser {
    async fn goto_hash(&self, hash: &str) {
        self.js("location.hash = arguments[0];", json!([hash])).await;
        let view = hash.trim_start_matches("#/").split('/').next().unwrap().to_string();
        let section = if view == "sweep" { "sweeps".to_string() } else { view };
        self.wait_for(&format!("!document.querySelector('#view-{section}').hidden"), 5 * SEC, "the view").await;
    }
}

/// The inline error a form field shows (its `.field-error`), once there is one.
async fn field_error(b: &Browser, field: &str, what: &str) -> String {
    let js = format!("(document.querySelector('{field}').closest('.field').querySelector('.field-error') || {{}}).textContent");
    b.wait_for(&js, 10 * SEC, what).await.as_str().unwrap_or_default().to_string()
}

async fn job_id(b: &Browser) -> String {
    let h = b.wait_for("location.hash.startsWith('#/job/') && location.hash", 20 * SEC, "the job page").await;
    h.as_str().unwrap().trim_start_matches("#/job/").to_string()
}

/// Submit `scenario` from the new-job page and wait (at most `timeout`) until its job page shows
/// a succeeded result; the job's id.
async fn submit_and_wait(b: &Browser, scenario: &Value, timeout: Duration, what: &str) -> String {
    set_scenario(b, scenario).await;
    submit_current(b, timeout, what).await
}

/// Submit the scenario the editor holds now (as the form left it) and wait as `submit_and_wait`.
async fn submit_current(b: &Browser, timeout: Duration, what: &str) -> String {
    b.click("#btn-submit").await;
    let id = job_id(b).await;
    b.wait_for(
        "document.querySelector('#job-state').dataset.state === 'succeeded' && !document.querySelector('#job-result').hidden",
        timeout,
        what,
    )
    .await;
    id
}

async fn start_server(cfg: Config) -> Server {
    service::spawn(cfg).await.expect("server starts")
}

/// A server with the default configuration and a browser on its dashboard, the preset loaded:
/// `(server, its base URL, browser)`.
async fn open_dashboard() -> (Server, String, Browser) {
    let server = start_server(config()).await;
    let base = server.url();
    let b = Browser::launch(1400, 900).await;
    b.goto(&format!("{base}/")).await;
    b.wait_for("document.querySelector('#validate-status').textContent.startsWith('valid:')", 20 * SEC, "the preset to load").await;
    (server, base, b)
}

/// Tests 1–5 and 7 of the issue on one server and one browser (one Chromium keeps the suite
/// within about a minute on two cores).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn dashboard_end_to_end() {
    let t0 = Instant::now();
    let server = start_server(config()).await;
    let base = server.url();
    let b = Browser::launch(1400, 900).await;

    // The page itself: CSP header, embedded assets, no console errors.
    let resp = reqwest::get(format!("{base}/")).await.unwrap();
    let csp = resp.headers()["content-security-policy"].to_str().unwrap().to_string();
    assert!(csp.contains("default-src 'self'") && csp.contains("connect-src 'self'") && !csp.contains("unsafe-inline"), "{csp}");
    b.goto(&format!("{base}/")).await;
    b.wait_for("document.querySelector('#validate-status').textContent.startsWith('valid:')", 20 * SEC, "the preset to load and validate")
        .await;
    assert_eq!(b.js("return document.querySelector('#f-nt').value", json!([])).await, json!("16"));
    // A newcomer reads what the tool does, and where the model is written down.
    let about = b.text("#about").await;
    assert!(
        about.contains("trajectory and beamforming") && about.contains("secrecy rate") && about.contains("sensing constraint")
            && about.contains("README.md, section “Model”"),
        "{about}"
    );
    shot(&b, "scenario").await;
    assert_clean(&b, "loading the page", &[]).await;

    // 1. Submit the preset; progress and the convergence chart update from SSE.
    b.click("#btn-submit").await;
    let id = job_id(&b).await;
    // The preset solves in well under a second now: its live view is checked on the long job
    // of step 4; here every SSE progress event must arrive, in order.
    let t1 = Instant::now();
    loop {
        let s = b
            .js(
                "return [document.querySelector('#job-state').dataset.state, \
                 document.querySelector('#job-progress-text').textContent, \
                 document.querySelectorAll('#chart-convergence path.series').length]",
                json!([]),
            )
            .await;
        if s[0] == "succeeded" {
            break;
        }
        assert!(t1.elapsed() < 90 * SEC, "preset job did not finish: {s}");
        tokio::time::sleep(Duration::from_millis(15)).await;
    }
    b.wait_for("!document.querySelector('#job-result').hidden", 10 * SEC, "the result").await;
    let result: Value = reqwest::get(format!("{base}/v1/jobs/{id}/result")).await.unwrap().json().await.unwrap();
    let iterations = result["iterations"].as_u64().unwrap();
    let dash = b.js("return window.isacDashboard", json!([])).await;
    let live: Vec<u64> = dash["iterations"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap()).collect();
    assert!(live.len() as u64 >= iterations, "SSE progress events {} < iterations {iterations}", live.len());
    assert!(live.windows(2).all(|w| w[1] == w[0] + 1), "progress iterations not consecutive: {live:?}");
    let prog = b.js("const p = document.querySelector('#job-progress'); return [p.value, p.max]", json!([])).await;
    assert_eq!(prog[0], prog[1], "progress bar full at the end");
    // The finished job's line says how it ended, not "iteration 33 / 100".
    let line = b.text("#job-progress-text").await;
    let how = match result["status"].as_str().unwrap() {
        "converged" => format!("converged after {iterations} iterations"),
        "max_iterations" => format!("stopped at the iteration limit after {iterations} iterations"),
        other => panic!("the preset ended {other}"),
    };
    assert!(line.starts_with(&format!("complete · {how} · ")), "progress line at the end: {line}");
    // The chart ends with one point per convergence entry.
    let d = b.js("return document.querySelector('#chart-convergence path.series').getAttribute('d')", json!([])).await;
    let n_points = d.as_str().unwrap().matches(['M', 'L']).count();
    assert_eq!(n_points, result["convergence"].as_array().unwrap().len());
    assert_clean(&b, "the preset job", &[]).await;

    // 2. The map has S trajectory points; selecting a slot updates the beam pattern.
    let s_points = b.js("return document.querySelectorAll('#map-svg .traj-points circle').length", json!([])).await;
    assert_eq!(s_points, json!(50));
    assert!(b.js("return !!document.querySelector('#map-svg .sensing-disc')", json!([])).await.as_bool().unwrap());
    let beam_before = b.js("return document.querySelector('#chart-beam path.series').getAttribute('d')", json!([])).await;
    let marker_before = b.js("return document.querySelector('#slot-marker').getAttribute('cx')", json!([])).await;
    // Keyboard: focus the slider and press End (the last slot).
    b.type_text("#slot-slider", KEY_END).await;
    b.wait_for("document.querySelector('#chart-beam').dataset.slot === '50'", 5 * SEC, "slot 50 selected").await;
    let beam_after = b.js("return document.querySelector('#chart-beam path.series').getAttribute('d')", json!([])).await;
    let marker_after = b.js("return document.querySelector('#slot-marker').getAttribute('cx')", json!([])).await;
    assert_ne!(beam_before, beam_after, "the beam pattern follows the slot");
    assert_ne!(marker_before, marker_after, "the marker moves along the path");
    assert_eq!(b.text("#slot-value").await, "50");
    let axis_titles = b.js("return Array.from(document.querySelectorAll('#job-result .axis-title')).map(t => t.textContent)", json!([])).await;
    for t in axis_titles.as_array().unwrap() {
        assert!(t.as_str().unwrap().contains('('), "axis title without unit: {t}");
    }
    // Back to a middle slot for the screenshot.
    b.js("const s = document.querySelector('#slot-slider'); s.value = 20; s.dispatchEvent(new Event('input'));", json!([])).await;
    shot(&b, "job-top").await;
    b.js("document.querySelector('#job-result').scrollIntoView()", json!([])).await;
    shot(&b, "result").await;
    b.js("window.scrollTo(0, 0)", json!([])).await;
    assert_clean(&b, "the result view", &[]).await;

    // 3. An invalid field shows its path inline, as the user types.
    b.goto_hash("#/new").await;
    b.clear("#f-nt").await;
    b.type_text("#f-nt", "0").await;
    let msg = field_error(&b, "#f-nt", "the inline error at uav.tx_antennas").await;
    assert!(msg.starts_with("uav.tx_antennas: must be 1..=256"), "{msg}");
    assert_eq!(b.js("return document.querySelector('#f-nt').getAttribute('aria-invalid')", json!([])).await, json!("true"));
    shot(&b, "validation").await;
    b.clear("#f-nt").await;
    b.type_text("#f-nt", "16").await;
    b.wait_for("!document.querySelector('#f-nt').hasAttribute('aria-invalid')", 10 * SEC, "the error to clear").await;
    assert_clean(&b, "inline validation", &[422]).await;

    // 4. A long job: drop its stream (resumed with Last-Event-ID), then cancel it; it ends
    //    `cancelled` with its best-so-far result.
    let slow = json!({
        "channel": {"model": "rician"}, "time": {"slots": 400}, "uav": {"tx_antennas": 64},
        "solver": {"algorithm": "ao", "max_iterations": 100000, "tolerance": 1e-12, "upper_bound": false, "time_limit_s": 120}
    });
    set_scenario(&b, &slow).await;
    b.click("#btn-submit").await;
    job_id(&b).await;
    b.wait_for("window.isacDashboard.iterations.length >= 2", 60 * SEC, "two iterations of the long job").await;
    // Live: the state, the progress text and the growing convergence chart come from SSE.
    b.wait_for(
        "document.querySelector('#job-state').dataset.state === 'running' && \
         document.querySelector('#job-progress-text').textContent.startsWith('iteration') && \
         document.querySelectorAll('#chart-convergence path.series').length === 1",
        30 * SEC,
        "the running job's progress text and convergence chart",
    )
    .await;
    b.js("window.isacDashboard.dropStream()", json!([])).await;
    b.wait_for("window.isacDashboard.reconnects >= 1", 10 * SEC, "a reconnect").await;
    let n = b.js("return window.isacDashboard.iterations.length", json!([])).await.as_u64().unwrap();
    b.wait_for(&format!("window.isacDashboard.iterations.length > {n}"), 60 * SEC, "events after the reconnect").await;
    assert!(b.text("#job-conn").await.contains("Last-Event-ID"), "the page says how it resumed");
    b.click("#btn-cancel").await;
    b.wait_for("document.querySelector('#job-state').dataset.state === 'cancelled'", 30 * SEC, "the cancelled state").await;
    b.wait_for("!document.querySelector('#job-result').hidden", 10 * SEC, "the best-so-far result").await;
    assert_eq!(b.text("#result-summary [data-key=status]").await, "cancelled");
    let its: Vec<u64> = b.js("return window.isacDashboard.iterations", json!([])).await.as_array().unwrap().iter().map(|v| v.as_u64().unwrap()).collect();
    assert!(its.windows(2).all(|w| w[1] == w[0] + 1), "a resumed stream neither repeats nor skips: {its:?}");
    assert_eq!(b.js("return document.querySelectorAll('#map-svg .traj-points circle').length", json!([])).await, json!(400));
    assert_clean(&b, "cancel", &[]).await;

    // Jobs list: both jobs with their live states, each openable.
    b.goto_hash("#/jobs").await;
    b.wait_for("document.querySelectorAll('#jobs-table tbody tr[data-id]').length === 2", 10 * SEC, "two jobs listed").await;
    let states = b.js("return Array.from(document.querySelectorAll('#jobs-table tbody .badge')).map(e => e.textContent)", json!([])).await;
    assert_eq!(states, json!(["cancelled", "succeeded"]));
    shot(&b, "jobs").await;
    b.js("const s = document.querySelector('#jobs-filter'); s.value = 'succeeded'; s.dispatchEvent(new Event('change'));", json!([])).await;
    b.wait_for("document.querySelectorAll('#jobs-table tbody tr[data-id]').length === 1", 10 * SEC, "the state filter").await;
    // Paging with the cursor: 6 more small jobs, 5 per page.
    let http = reqwest::Client::new();
    for _ in 0..6 {
        let r = http.post(format!("{base}/v1/jobs")).json(&json!({"channel": {"model": "los"}, "time": {"slots": 5}, "solver": {"upper_bound": false}})).send().await.unwrap();
        assert_eq!(r.status(), reqwest::StatusCode::ACCEPTED);
    }
    b.js("const s = document.querySelector('#jobs-filter'); s.value = ''; s.dispatchEvent(new Event('change'));", json!([])).await;
    b.js("const s = document.querySelector('#jobs-limit'); s.value = '5'; s.dispatchEvent(new Event('change'));", json!([])).await;
    b.wait_for("document.querySelectorAll('#jobs-table tbody tr[data-id]').length === 5 && !document.querySelector('#jobs-next').disabled", 10 * SEC, "a first page of 5").await;
    let first_page = b.js("return Array.from(document.querySelectorAll('#jobs-table tbody tr[data-id]')).map(r => r.dataset.id)", json!([])).await;
    b.click("#jobs-next").await;
    b.wait_for("document.querySelectorAll('#jobs-table tbody tr[data-id]').length === 3", 10 * SEC, "the second page of 3").await;
    let second_page = b.js("return Array.from(document.querySelectorAll('#jobs-table tbody tr[data-id]')).map(r => r.dataset.id)", json!([])).await;
    for id in second_page.as_array().unwrap() {
        assert!(!first_page.as_array().unwrap().contains(id), "page 2 repeats {id}");
    }
    assert!(second_page.as_array().unwrap().contains(&json!(id)), "the oldest job is on the last page");
    b.wait_for("document.querySelector('#jobs-next').disabled", 5 * SEC, "no page after the last").await;
    b.click(&format!("#jobs-table tbody tr[data-id='{id}'] a")).await;
    b.wait_for(&format!("location.hash === '#/job/{id}' && !document.querySelector('#job-result').hidden"), 10 * SEC, "the opened job").await;
    assert_clean(&b, "jobs list", &[]).await;

    // 5. A sweep and its curves, one series per algorithm.
    set_scenario(&b, &json!({"channel": {"model": "los"}, "time": {"slots": 10}, "solver": {"upper_bound": false}})).await;
    b.goto_hash("#/sweeps").await;
    b.clear("#sw-values").await;
    b.type_text("#sw-values", "5, 10, 15").await;
    b.click("#btn-sweep").await;
    b.wait_for("location.hash.startsWith('#/sweep/')", 10 * SEC, "the sweep page").await;
    b.wait_for("document.querySelector('#sweep-state').dataset.state === 'succeeded'", 60 * SEC, "the sweep to finish").await;
    b.wait_for("document.querySelectorAll('#chart-sweep path.series').length === 2", 5 * SEC, "two curves").await;
    assert_eq!(b.js("return document.querySelectorAll('#chart-sweep circle.pt').length", json!([])).await, json!(6));
    assert_eq!(b.text("#sweep-progress-text").await, "6 / 6 points");
    b.wait_for("document.querySelector('#sweeps-table tbody .badge')?.dataset.state === 'succeeded'", 10 * SEC, "the sweeps list").await;
    b.js("document.querySelector('#sweep-detail').scrollIntoView()", json!([])).await;
    shot(&b, "sweep").await;
    // A metric that was not computed says so instead of drawing empty axes.
    b.js("const s = document.querySelector('#sweep-metric'); s.value = 'upper_bound_bps_hz'; s.dispatchEvent(new Event('change'));", json!([])).await;
    assert!(b.text("#chart-sweep .nodata").await.contains("not computed"));
    assert_clean(&b, "sweep", &[]).await;

    // Phone width: nothing overflows horizontally.
    b.set_window(390, 844).await;
    b.goto_hash(&format!("#/job/{id}")).await;
    b.wait_for("!document.querySelector('#job-result').hidden", 10 * SEC, "the result at phone width").await;
    let overflow = b.js("return document.documentElement.scrollWidth - document.documentElement.clientWidth", json!([])).await;
    assert!(overflow.as_i64().unwrap() <= 0, "horizontal overflow at phone width: {overflow}px");
    shot(&b, "phone-result").await;
    b.goto_hash("#/new").await;
    shot(&b, "phone-scenario").await;
    assert_clean(&b, "phone width", &[]).await;

    b.quit().await;
    eprintln!("dashboard_end_to_end took {:.1} s", t0.elapsed().as_secs_f64());
}

/// Several devices (MODEL.md §8): the result view shows every device on the map, the schedule
/// chart with one series per device, and the objective; no console errors.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn dashboard_multi_device() {
    let (_server, base, b) = open_dashboard().await;
    let scenario = json!({"channel": {"model": "los"}, "time": {"slots": 30}, "objective": "max_min",
                          "devices": [{"position_m": [10, 20]}, {"position_m": [45, 8], "weight": 2}, {"position_m": [30, 45]}]});
    let id = submit_and_wait(&b, &scenario, 60 * SEC, "the multi-device result").await;
    let result: Value = reqwest::get(format!("{base}/v1/jobs/{id}/result")).await.unwrap().json().await.unwrap();
    assert_eq!(result["schedule"].as_array().unwrap().len(), 30);
    b.wait_for("!document.querySelector('#schedule').hidden", 10 * SEC, "the schedule chart").await;
    assert_eq!(b.js("return document.querySelectorAll('#schedule path.series').length", json!([])).await, json!(3));
    let labels = b.js("return Array.from(document.querySelectorAll('#map-svg text')).map(t => t.textContent)", json!([])).await;
    for k in 1..=3 {
        assert!(labels.as_array().unwrap().iter().any(|l| l == &json!(format!("device {k}"))), "device {k} on the map: {labels}");
    }
    // The beam pattern of every slot: one curve per device its sub-slot serves, in the device's
    // colour, and labels (devices, Eve) that never overlap.
    let schedule = result["schedule"].as_array().unwrap();
    for s in 0..schedule.len() {
        b.js(
            "const el = document.querySelector('#slot-slider'); el.value = String(arguments[0]); \
             el.dispatchEvent(new Event('input'))",
            json!([s + 1]),
        )
        .await;
        b.wait_for(&format!("document.querySelector('#chart-beam').dataset.slot === '{}'", s + 1), 5 * SEC, "the slot's beams").await;
        let served = schedule[s].as_array().unwrap().iter().filter(|a| a.as_f64().unwrap() > 1e-3).count();
        let drawn = b
            .js(
                "const box = document.querySelector('#chart-beam'); \
                 const labels = Array.from(box.querySelectorAll('.vline-label')).map(t => { const r = t.getBBox(); \
                   return {text: t.textContent, x0: r.x, x1: r.x + r.width, y0: r.y, y1: r.y + r.height}; }); \
                 return {beams: box.querySelectorAll('path.series').length, data: Number(box.dataset.beams), \
                   colours: Array.from(box.querySelectorAll('path.series')).map(p => p.getAttribute('stroke')), labels}",
                json!([]),
            )
            .await;
        assert_eq!(drawn["beams"], json!(served), "slot {}: {drawn}", s + 1);
        assert_eq!(drawn["data"], json!(served), "slot {}: {drawn}", s + 1);
        let colours = drawn["colours"].as_array().unwrap();
        assert!(colours.iter().enumerate().all(|(i, c)| colours[..i].iter().all(|d| d != c)), "slot {}: one colour per device: {drawn}", s + 1);
        let labels = drawn["labels"].as_array().unwrap();
        assert_eq!(labels.len(), 4, "three devices and Eve: {drawn}");
        for (i, a) in labels.iter().enumerate() {
            for b2 in &labels[..i] {
                let f = |v: &Value, k: &str| v[k].as_f64().unwrap();
                let apart = f(a, "x1") <= f(b2, "x0") || f(b2, "x1") <= f(a, "x0") || f(a, "y1") <= f(b2, "y0") || f(b2, "y1") <= f(a, "y0");
                assert!(apart, "slot {}: labels {} and {} overlap: {drawn}", s + 1, a["text"], b2["text"]);
            }
        }
    }
    let objective = b.text("#result-summary [data-key='objective (max_min)']").await;
    let want = format!("{:.4}", result["metrics"]["objective_bps_hz"].as_f64().unwrap());
    assert!(objective.starts_with(&want), "summary objective {objective} vs {want}");
    // Each device's secrecy capacity (MODEL.md fact 12, `per_device[k].per_slot`) and the slot's
    // capacity at the schedule, `Σ_k a[k,s]·C_k[s]`, which bounds the slot's secrecy.
    let caps = b
        .js("return Array.from(document.querySelectorAll('#chart-rates path.capacity')).map(p => [p.dataset.series, p.getAttribute('d')])", json!([]))
        .await;
    let caps = caps.as_array().unwrap();
    let names: Vec<&str> = caps.iter().map(|c| c[0].as_str().unwrap()).collect();
    assert_eq!(names, ["scheduled capacity", "device 1 capacity", "device 2 capacity", "device 3 capacity"]);
    for c in caps {
        assert_eq!(path_points(c[1].as_str().unwrap()).len(), 30, "{}: one point per slot", c[0]);
    }
    let per_device = result["metrics"]["per_device"].as_array().unwrap();
    let scheduled: Vec<f64> = (0..30)
        .map(|s| (0..3).map(|k| num(&schedule[s][k]) * num(&per_device[k]["per_slot"]["secrecy_capacity_bps_hz"][s])).sum())
        .collect();
    let secrecy = &result["metrics"]["per_slot"]["secrecy_rate_bps_hz"];
    let gap = (0..30).map(|s| scheduled[s] - num(&secrecy[s])).sum::<f64>() / 30.0;
    assert_eq!(b.text("#result-summary [data-key='gap to capacity']").await, format!("{gap:.4} bps/Hz"));
    assert!(b.js("return document.querySelector('#power-card').hidden", json!([])).await.as_bool().unwrap(), "no stream, no power chart");
    b.js("document.querySelector('#job-result').scrollIntoView()", json!([])).await;
    shot(&b, "multi-device").await;
    assert_clean(&b, "the multi-device result", &[]).await;
    b.quit().await;
}

fn num(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

/// The points of an SVG path `d` of `M`/`L` commands (as `lineChart` draws it), in px; a new
/// `M` starts a new run, so `runs` counts them.
fn path_runs(d: &str) -> Vec<Vec<(f64, f64)>> {
    let mut runs: Vec<Vec<(f64, f64)>> = Vec::new();
    let mut rest = d;
    while let Some(cmd) = rest.chars().next() {
        let body_end = rest[1..].find(['M', 'L']).map_or(rest.len(), |i| i + 1);
        let (x, y) = rest[1..body_end].split_once(',').unwrap_or_else(|| panic!("bad path {d}"));
        if cmd == 'M' || runs.is_empty() {
            runs.push(Vec::new());
        }
        runs.last_mut().unwrap().push((x.parse().unwrap(), y.parse().unwrap()));
        rest = &rest[body_end..];
    }
    runs
}

fn path_points(d: &str) -> Vec<(f64, f64)> {
    path_runs(d).concat()
}

/// `Σ_i |a(c)ᴴ v_i|²` (W) with `a_N(c)_n = exp(j·2π·δ·n·c)` (MODEL.md §1), from `[re, im]` pairs.
fn pattern_gain(vs: &[Value], delta: f64, c: f64) -> f64 {
    vs.iter()
        .map(|v| {
            let (mut re, mut im) = (0.0, 0.0);
            for (n, z) in v.as_array().unwrap().iter().enumerate() {
                let ph = -2.0 * std::f64::consts::PI * delta * n as f64 * c;
                let (zr, zi) = (num(&z[0]), num(&z[1]));
                re += ph.cos() * zr - ph.sin() * zi;
                im += ph.cos() * zi + ph.sin() * zr;
            }
            re * re + im * im
        })
        .sum()
}

/// Set the slot slider to slot `s` (0-based) and wait for the map to show it.
async fn select_slot(b: &Browser, s: usize) {
    b.js(
        "const el = document.querySelector('#slot-slider'); el.value = String(arguments[0]); el.dispatchEvent(new Event('input'))",
        json!([s + 1]),
    )
    .await;
    b.wait_for(&format!("document.querySelector('#slot-value').textContent === '{}'", s + 1), 5 * SEC, "the slot").await;
}

/// Robust design (MODEL.md §9, issue 15): the map draws the target's and the eavesdropper's
/// uncertainty discs and the worst point of the slot under the slider, the summary shows the
/// robust objective beside the nominal one; a non-robust result afterwards shows none of it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn dashboard_robust() {
    let (_server, base, b) = open_dashboard().await;
    let scenario = json!({"channel": {"model": "los"}, "time": {"slots": 12, "slot_duration_s": 2.5},
                          "target": {"uncertainty_m": 1.0},
                          "eavesdroppers": [{"position_m": [45, 10], "uncertainty_m": 2.0}]});
    let id = submit_and_wait(&b, &scenario, 90 * SEC, "the robust result").await;
    let rec: Value = reqwest::get(format!("{base}/v1/jobs/{id}")).await.unwrap().json().await.unwrap();
    let result = &rec["result"];
    let f = |v: &Value| v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"));
    let sc = &rec["scenario"];
    // Disc centres (m) and radii (m) by Eve index: 0 the target, 1 the eavesdropper.
    let centres = [&sc["target"]["position_m"], &sc["eavesdroppers"][0]["position_m"]].map(|p| [f(&p[0]), f(&p[1])]);
    assert_eq!(centres[1], [45.0, 10.0]);
    let radii_m = [1.0, 2.0];

    // One disc per listener with a radius, each around its estimate, to the map's scale.
    let discs = b
        .js(
            "return Array.from(document.querySelectorAll('#map-svg .uncertainty-disc')).map(c => ({eve: Number(c.dataset.eve), \
             cx: Number(c.getAttribute('cx')), cy: Number(c.getAttribute('cy')), r: Number(c.getAttribute('r'))}))",
            json!([]),
        )
        .await;
    let discs = discs.as_array().unwrap();
    assert_eq!(discs.len(), 2, "the target's disc and the eavesdropper's: {discs:?}");
    assert_eq!(discs.iter().map(|d| d["eve"].clone()).collect::<Vec<_>>(), vec![json!(0), json!(1)]);
    let px_per_m = f(&discs[0]["r"]) / radii_m[0];
    assert!(px_per_m > 1.0, "{discs:?}");
    assert!((f(&discs[1]["r"]) / radii_m[1] - px_per_m).abs() < 1e-9 * px_per_m, "both discs to one scale: {discs:?}");
    // The map is to scale with equal aspect: the centres' offset in px is their offset in m.
    let (dx_px, dy_px) = (f(&discs[1]["cx"]) - f(&discs[0]["cx"]), f(&discs[1]["cy"]) - f(&discs[0]["cy"]));
    assert!((dx_px / px_per_m - (centres[1][0] - centres[0][0])).abs() < 1e-6, "{discs:?}");
    assert!((-dy_px / px_per_m - (centres[1][1] - centres[0][1])).abs() < 1e-6, "{discs:?}");
    assert_eq!(b.js("return document.querySelectorAll('#map-svg path.eavesdropper').length", json!([])).await, json!(1));
    let labels = b.js("return Array.from(document.querySelectorAll('#map-svg text')).map(t => t.textContent)", json!([])).await;
    assert!(labels.as_array().unwrap().contains(&json!("eavesdropper 1")), "{labels}");

    // The worst point follows the slider: two slots whose worst Eve differs (the listener if
    // possible, else the point).
    let worst = result["metrics"]["per_slot"]["worst_eve"].as_array().unwrap().clone();
    assert_eq!(worst.len(), 12);
    let pos = |s: usize| [f(&worst[s]["position_m"][0]), f(&worst[s]["position_m"][1])];
    let differ_eve = (1..worst.len()).find(|&s| worst[s]["eve"] != worst[0]["eve"]);
    let differ_pos = (1..worst.len()).find(|&s| (pos(s)[0] - pos(0)[0]).hypot(pos(s)[1] - pos(0)[1]) > 0.1);
    let other = differ_eve.or(differ_pos).expect("no two slots with different worst points");
    let mut seen = Vec::new();
    for s in [0, other] {
        select_slot(&b, s).await;
        let m = b
            .js(
                "const g = document.querySelector('#worst-eve'); if (!g) return null; \
                 const p = g.querySelector('.worst-point'), ray = g.querySelector('.worst-ray'), q = document.querySelector('#slot-marker'); \
                 return {eve: g.dataset.eve, slot: g.dataset.slot, hidden: g.getAttribute('visibility'), \
                   cx: Number(p.getAttribute('cx')), cy: Number(p.getAttribute('cy')), \
                   ray: [ray.getAttribute('x1'), ray.getAttribute('y1'), ray.getAttribute('x2'), ray.getAttribute('y2')].map(Number), \
                   uav: [q.getAttribute('cx'), q.getAttribute('cy')].map(Number), text: document.querySelector('#slot-robust').textContent}",
                json!([]),
            )
            .await;
        assert!(m.is_object(), "no worst-point marker in slot {}", s + 1);
        assert_eq!(m["slot"], json!((s + 1).to_string()));
        assert_eq!(m["hidden"], Value::Null, "slot {}: {m}", s + 1);
        let eve = worst[s]["eve"].as_u64().unwrap() as usize;
        assert_eq!(m["eve"], json!(eve.to_string()), "slot {}: {m}", s + 1);
        // The marker sits at worst_eve.position_m, read off its listener's disc.
        let d = &discs[eve];
        let at = [(f(&m["cx"]) - f(&d["cx"])) / px_per_m + centres[eve][0], -(f(&m["cy"]) - f(&d["cy"])) / px_per_m + centres[eve][1]];
        let want = pos(s);
        assert!((at[0] - want[0]).abs() < 1e-6 && (at[1] - want[1]).abs() < 1e-6, "slot {}: marker at {at:?}, worst point {want:?}", s + 1);
        // Its ray starts at the UAV of the slot and ends at the marker.
        let ray: Vec<f64> = m["ray"].as_array().unwrap().iter().map(f).collect();
        assert_eq!(&ray[..2], &[f(&m["uav"][0]), f(&m["uav"][1])], "slot {}: {m}", s + 1);
        assert_eq!(&ray[2..], &[f(&m["cx"]), f(&m["cy"])], "slot {}: {m}", s + 1);
        // The slot line: who, where, the nominal secrecy and the SDR bound of the slot.
        let text = m["text"].as_str().unwrap();
        let who = if eve == 0 { "target/Eve".to_string() } else { format!("eavesdropper {eve}") };
        assert!(text.contains(&format!("worst Eve: {who} at ({:.2}, {:.2}) m", want[0], want[1])), "slot {}: {text}", s + 1);
        let nominal = f(&result["metrics"]["nominal"]["per_slot"]["secrecy_rate_bps_hz"][s]);
        assert!(text.contains(&format!("nominal secrecy {nominal:.3} bps/Hz")), "slot {}: {text}", s + 1);
        let bound = match &result["beam_bounds_bps_hz"][s] {
            Value::Null => "slot bound (SDR) not certified".to_string(),
            v => format!("slot bound (SDR) {:.3} bps/Hz", f(v)),
        };
        assert!(text.contains(&bound), "slot {}: {text} lacks {bound}", s + 1);
        seen.push((m["eve"].clone(), f(&m["cx"]), f(&m["cy"])));
    }
    assert_ne!(seen[0], seen[1], "the worst-point marker follows the slider");

    // Robust beside nominal: the summary shows both objectives as the result has them.
    let robust_obj = f(&result["metrics"]["objective_bps_hz"]);
    let nominal_obj = f(&result["metrics"]["nominal"]["objective_bps_hz"]);
    let shown_robust = b.text("#result-summary [data-key='robust objective (worst case)']").await;
    let shown_nominal = b.text("#result-summary [data-key='nominal objective (at the estimates)']").await;
    assert_eq!(shown_robust, format!("{robust_obj:.4} bps/Hz"));
    assert_eq!(shown_nominal, format!("{nominal_obj:.4} bps/Hz"));
    assert_ne!(shown_robust, shown_nominal, "robustness costs something on this scenario");
    assert_eq!(
        b.text("#result-summary [data-key='cost of robustness']").await,
        format!("{:.4} bps/Hz", nominal_obj - robust_obj)
    );
    assert_eq!(
        b.text("#result-summary [data-key='exchange points']").await,
        result["robust"]["exchange_points"].as_u64().unwrap().to_string()
    );
    assert_eq!(b.text("#result-summary [data-key='target uncertainty']").await, "1.00 m");
    assert_eq!(b.text("#result-summary [data-key='eavesdroppers']").await, "1");
    // Each worst-case figure is followed by the same figure at the estimates.
    let keys = b.js("return Array.from(document.querySelectorAll('#result-summary .v')).map(v => v.dataset.key)", json!([])).await;
    assert_eq!(
        keys,
        json!(["status", "algorithm", "robust objective (worst case)", "nominal objective (at the estimates)", "cost of robustness",
               "avg secrecy rate (worst case)", "avg secrecy rate (nominal)", "min sensing rate (worst case)", "min sensing rate (nominal)",
               "hover upper bound", "gap to bound", "gap to capacity", "iterations", "solve time", "target uncertainty", "eavesdroppers", "exchange points"])
    );
    for (key, value, digits) in [
        ("avg secrecy rate (worst case)", &result["metrics"]["avg_secrecy_rate_bps_hz"], 4),
        ("avg secrecy rate (nominal)", &result["metrics"]["nominal"]["avg_secrecy_rate_bps_hz"], 4),
        ("min sensing rate (worst case)", &result["metrics"]["min_sensing_rate_bps_hz"], 3),
        ("min sensing rate (nominal)", &result["metrics"]["nominal"]["min_sensing_rate_bps_hz"], 3),
    ] {
        assert_eq!(b.text(&format!("#result-summary [data-key='{key}']")).await, format!("{:.digits$} bps/Hz", f(value)), "{key}");
    }
    // The per-slot chart carries the nominal secrecy beside the worst case, one point per slot.
    let nominal_path = b
        .js("const p = document.querySelector(\"#chart-rates path.series[data-series='secrecy rate (nominal)']\"); return p && p.getAttribute('d')", json!([]))
        .await;
    assert_eq!(nominal_path.as_str().expect("a nominal secrecy series").matches(['M', 'L']).count(), 12);
    let worst_path = b
        .js("const p = document.querySelector(\"#chart-rates path.series[data-series='secrecy rate (worst)']\"); return p && p.getAttribute('d')", json!([]))
        .await;
    assert_ne!(worst_path, nominal_path);
    assert!(b.text("#beam-caption").await.contains("eavesdropper 1 at "));
    b.js("document.querySelector('#job-result').scrollIntoView()", json!([])).await;
    shot(&b, "robust").await;
    assert_clean(&b, "the robust result", &[]).await;

    // A non-robust result in the same page: no disc, no worst point, no robust numbers.
    let plain_scenario = json!({"channel": {"model": "los"}, "time": {"slots": 10}, "solver": {"upper_bound": false}});
    let plain = submit_and_wait(&b, &plain_scenario, 60 * SEC, "the non-robust result").await;
    assert_ne!(plain, id);
    let left = b
        .js(
            "return {discs: document.querySelectorAll('#map-svg .uncertainty-disc').length, worst: !!document.querySelector('#worst-eve'), \
             crosses: document.querySelectorAll('#map-svg path.eavesdropper').length, slotRobust: document.querySelector('#slot-robust').hidden, \
             keys: Array.from(document.querySelectorAll('#result-summary .v')).map(v => v.dataset.key), \
             series: Array.from(document.querySelectorAll('#chart-rates path.series')).map(p => p.dataset.series), \
             points: document.querySelectorAll('#map-svg .traj-points circle').length}",
            json!([]),
        )
        .await;
    assert_eq!(left["points"], json!(10), "the new result is drawn: {left}");
    assert_eq!(left["discs"], json!(0), "{left}");
    assert_eq!(left["worst"], json!(false), "{left}");
    assert_eq!(left["crosses"], json!(0), "{left}");
    assert_eq!(left["slotRobust"], json!(true), "{left}");
    assert_eq!(
        left["keys"],
        json!(["status", "algorithm", "avg secrecy rate", "min sensing rate", "hover upper bound", "gap to bound", "gap to capacity", "iterations", "solve time"]),
    );
    // Every result has its secrecy capacity (MODEL.md fact 12) beside the secrecy rate.
    assert_eq!(left["series"], json!(["secrecy rate", "device rate", "Eve rate", "sensing rate", "secrecy capacity"]));
    assert_clean(&b, "the non-robust result", &[]).await;
    b.quit().await;
}

/// The dedicated sensing stream (MODEL.md §10): the form's switch and the single-stream choices
/// it rules out (mrt, sca: disabled, and the server's path-named 422 at the fields when the JSON
/// asks for them anyway); the result's capacity line, the stream's power per slot and its beam
/// pattern, each checked against the numbers of the result.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn dashboard_sensing_stream() {
    let (_server, base, b) = open_dashboard().await;
    let single_only = "return ['#f-alg option[value=mrt]', '#f-beam option[value=sca]', '#f-alg option[value=joint]']\
                       .map(s => document.querySelector(s).disabled)";
    assert_eq!(b.js(single_only, json!([])).await, json!([false, false, false]), "the preset has no stream");
    assert_eq!(b.js("return document.querySelector('#f-stream').checked", json!([])).await, json!(false));
    let hint = b.js("const i = document.querySelector('#f-stream'); return [i.getAttribute('role'), i.getAttribute('aria-describedby'), \
                     document.querySelector('label[for=f-stream]').textContent]", json!([])).await;
    assert_eq!(hint, json!(["switch", "f-stream-hint", "Dedicated sensing stream"]));
    assert!(b.text("#f-stream-hint").await.contains("MODEL.md §10"));

    // A scenario that asks for mrt and sca with the stream: each error shows at its field.
    let asked = json!({"channel": {"model": "los"}, "time": {"slots": 12}, "sensing": {"min_rate_bps_hz": 10},
                       "uav": {"sensing_stream": true}, "solver": {"algorithm": "mrt", "beamforming": "sca"}});
    b.goto_hash("#/new").await;
    b.js(
        "const t = document.querySelector('#raw-json'); t.value = arguments[0]; t.dispatchEvent(new Event('input'));",
        json!([asked.to_string()]),
    )
    .await;
    for (field, path, value) in [("#f-alg", "solver.algorithm", "mrt"), ("#f-beam", "solver.beamforming", "sca")] {
        let msg = field_error(&b, field, &format!("the inline error at {path}")).await;
        assert!(msg.starts_with(&format!("{path}: must not be \"{value}\" with uav.sensing_stream true")), "{msg}");
        let state = b
            .js(
                "const f = document.querySelector(arguments[0]); return [f.value, f.getAttribute('aria-invalid'), f.getAttribute('aria-describedby'), \
                 f.selectedOptions[0].disabled, f.selectedOptions[0].textContent]",
                json!([field]),
            )
            .await;
        let id = field.trim_start_matches('#');
        assert_eq!(state, json!([value, "true", format!("{id}-error"), true, format!("{value} (single stream only)")]), "{field}");
    }
    assert!(b.js("return document.querySelector('#f-stream').checked", json!([])).await.as_bool().unwrap());
    // The form picks the stream's algorithm and beam step; the errors clear.
    for (field, value) in [("#f-alg", "joint"), ("#f-beam", "exact")] {
        b.js(
            "const f = document.querySelector(arguments[0]); f.value = arguments[1]; f.dispatchEvent(new Event('change'));",
            json!([field, value]),
        )
        .await;
    }
    b.wait_for("document.querySelector('#validate-status').textContent.startsWith('valid:')", 10 * SEC, "a valid scenario").await;
    assert_eq!(b.js("return document.querySelectorAll('#scenario-form .field-error').length", json!([])).await, json!(0));
    assert_eq!(b.js("return document.querySelector('#f-alg').getAttribute('aria-describedby')", json!([])).await, Value::Null);
    // The switch, off and on again from the form: the JSON follows, and so do the choices.
    let stream_in_json = "return JSON.parse(document.querySelector('#raw-json').value).uav.sensing_stream";
    b.click("#f-stream").await;
    assert_eq!(b.js(stream_in_json, json!([])).await, json!(false));
    assert_eq!(b.js(single_only, json!([])).await, json!([false, false, false]));
    b.click("#f-stream").await;
    assert_eq!(b.js(stream_in_json, json!([])).await, json!(true));
    assert_eq!(b.js(single_only, json!([])).await, json!([true, true, false]), "mrt and sca cannot be picked with the stream");
    let status = b
        .wait_for("document.querySelector('#validate-status').textContent.endsWith('with sensing stream') && document.querySelector('#validate-status').textContent", 10 * SEC, "the stream in the verdict")
        .await;
    assert_eq!(status, json!("valid: 12 slots, Nt = 16, joint, los, with sensing stream"));
    assert_clean(&b, "the stream in the form", &[422]).await;

    let id = submit_current(&b, 90 * SEC, "the stream result").await;
    let rec: Value = reqwest::get(format!("{base}/v1/jobs/{id}")).await.unwrap().json().await.unwrap();
    let (sc, result) = (&rec["scenario"], &rec["result"]);
    assert_eq!(sc["uav"]["sensing_stream"], json!(true), "the form's switch reached the job");
    let ps = &result["metrics"]["per_slot"];
    let slots = result["trajectory_m"].as_array().unwrap().len();
    assert_eq!(slots, 12);
    let series = |key: &str| ps[key].as_array().unwrap_or_else(|| panic!("no {key}")).clone();
    let (secrecy, capacity, stream_dbm) = (series("secrecy_rate_bps_hz"), series("secrecy_capacity_bps_hz"), series("sensing_stream_power_dbm"));
    let streams = result["sensing_streams"].as_array().expect("sensing_streams").clone();
    assert_eq!((capacity.len(), stream_dbm.len(), streams.len()), (slots, slots, slots));

    // The summary: the stream, the mean gap to capacity, the slots the stream is on in.
    assert_eq!(b.text("#result-summary [data-key=algorithm]").await, "joint · with sensing stream");
    let gap = (0..slots).map(|s| num(&capacity[s]) - num(&secrecy[s])).sum::<f64>() / slots as f64;
    assert_eq!(b.text("#result-summary [data-key='gap to capacity']").await, format!("{gap:.4} bps/Hz"));
    let on = stream_dbm.iter().filter(|v| v.is_number()).count();
    let power = b.text("#result-summary [data-key='sensing stream power']").await;
    assert!(power.starts_with(&format!("{on} of {slots} slots · mean ")), "{power}");

    // The capacity line beside the secrecy rate: one point per slot, never below it.
    let d = |sel: &str| format!("const p = document.querySelector(\"{sel}\"); return p && p.getAttribute('d')");
    let cap_d = b.js(&d("#chart-rates path.capacity[data-series='secrecy capacity']"), json!([])).await;
    let sec_d = b.js(&d("#chart-rates path.series[data-series='secrecy rate']"), json!([])).await;
    let (cap_pts, sec_pts) = (path_points(cap_d.as_str().expect("a capacity line")), path_points(sec_d.as_str().unwrap()));
    assert_eq!((cap_pts.len(), sec_pts.len()), (slots, slots));
    for s in 0..slots {
        assert_eq!(cap_pts[s].0, sec_pts[s].0, "slot {}: the same x", s + 1);
        assert!(cap_pts[s].1 <= sec_pts[s].1 + 0.11, "slot {}: capacity drawn below the secrecy rate ({:?} vs {:?})", s + 1, cap_pts[s], sec_pts[s]);
    }
    assert!(b.text("#rates-caption").await.contains(&format!("mean gap to it {gap:.4} bps/Hz")));
    // The stream's power per slot, broken where R = 0, under the total.
    assert!(!b.js("return document.querySelector('#power-card').hidden", json!([])).await.as_bool().unwrap());
    let stream_d = b.js(&d("#chart-power path.stream-power"), json!([])).await;
    let total_d = b.js(&d("#chart-power path.total-power"), json!([])).await;
    let stream_runs = path_runs(stream_d.as_str().expect("a stream-power series"));
    let want_runs = stream_dbm.split(|v| v.is_null()).filter(|r| !r.is_empty()).count();
    assert_eq!(stream_runs.len(), want_runs, "one run per stretch of slots with the stream on");
    let stream_pts = stream_runs.concat();
    assert_eq!(stream_pts.len(), on, "one point per slot with the stream on");
    let total_pts = path_points(total_d.as_str().expect("a total-power series"));
    assert_eq!(total_pts.len(), slots);
    let xs_on: Vec<f64> = (0..slots).filter(|&s| stream_dbm[s].is_number()).map(|s| total_pts[s].0).collect();
    assert_eq!(stream_pts.iter().map(|p| p.0).collect::<Vec<_>>(), xs_on, "the stream's points sit at its slots");
    for (k, s) in (0..slots).filter(|&s| stream_dbm[s].is_number()).enumerate() {
        let below = num(&ps["tx_power_dbm"][s]) > num(&stream_dbm[s]);
        assert_eq!(stream_pts[k].1 > total_pts[s].1, below, "slot {}", s + 1);
    }

    // The stream's beam pattern beside the beam's, for two slots (the last by keyboard).
    let delta = num(&sc["uav"]["antenna_spacing_wavelengths"]);
    let (h, tgt) = (num(&result["altitude_m"]), &sc["target"]["position_m"]);
    for s in [0, slots - 1] {
        if s == 0 {
            select_slot(&b, 0).await;
        } else {
            b.type_text("#slot-slider", KEY_END).await;
            b.wait_for(&format!("document.querySelector('#chart-beam').dataset.slot === '{slots}'"), 5 * SEC, "the last slot").await;
        }
        let drawn = b
            .js(
                "const box = document.querySelector('#chart-beam'); const p = box.querySelector('path.stream-pattern'); \
                 return {slot: box.dataset.slot, beams: box.querySelectorAll('path.beam-pattern').length, \
                   streams: box.querySelectorAll('path.stream-pattern').length, d: p && p.getAttribute('d'), \
                   peak: Number(box.dataset.streamPeakDbw), deg: Number(box.dataset.streamPeakDeg), eve: Number(box.dataset.streamEveDbw), \
                   legend: Array.from(box.querySelectorAll('.legend text')).map(t => t.textContent), caption: document.querySelector('#beam-caption').textContent}",
                json!([]),
            )
            .await;
        let vs = streams[s].as_array().unwrap();
        assert_eq!(drawn["slot"], json!((s + 1).to_string()));
        assert_eq!(drawn["beams"], json!(1), "slot {}: {drawn}", s + 1);
        if vs.is_empty() {
            assert_eq!(drawn["streams"], json!(0), "slot {}: R = 0, no stream curve: {drawn}", s + 1);
            assert!(drawn["caption"].as_str().unwrap().contains("no sensing stream in this slot"), "{drawn}");
            continue;
        }
        assert_eq!(drawn["streams"], json!(1), "slot {}: {drawn}", s + 1);
        assert_eq!(path_points(drawn["d"].as_str().unwrap()).len(), 361, "θ = 0..180° in steps of 0.5°");
        assert_eq!(drawn["legend"][1], json!("sensing stream Σᵢ|aᴴrᵢ|²"), "{drawn}");
        // Σ_i |a(θ)ᴴ r_i|² from the result's vectors: its peak over the page's grid, and toward Eve.
        let (peak_deg, peak) = (0..=360)
            .map(|i| {
                let th = i as f64 / 2.0;
                (th, 10.0 * (pattern_gain(vs, delta, (th * std::f64::consts::PI / 180.0).cos()) + 1e-30).log10())
            })
            .fold((0.0, f64::NEG_INFINITY), |best, p| if p.1 > best.1 { p } else { best });
        assert!((num(&drawn["peak"]) - peak).abs() < 1e-6, "slot {}: stream peak {} dBW drawn, {peak} computed", s + 1, drawn["peak"]);
        assert_eq!(num(&drawn["deg"]), peak_deg, "slot {}: the stream's peak direction", s + 1);
        let q = &result["trajectory_m"][s];
        let (dx, dy) = (num(&tgt[0]) - num(&q[0]), num(&tgt[1]) - num(&q[1]));
        let eve = 10.0 * (pattern_gain(vs, delta, dx / (dx * dx + dy * dy + h * h).sqrt()) + 1e-30).log10();
        assert!((num(&drawn["eve"]) - eve).abs() < 1e-6, "slot {}: stream toward Eve {} dBW drawn, {eve} computed", s + 1, drawn["eve"]);
        assert!(drawn["caption"].as_str().unwrap().contains(&format!("{eve:.1} dBW toward Eve")), "{drawn}");
        // The stream's power is its pattern's mean over the array's directions: tr R, as reported.
        let tr: f64 = vs.iter().flat_map(|v| v.as_array().unwrap().iter().map(|z| num(&z[0]).powi(2) + num(&z[1]).powi(2))).sum();
        assert!((10.0 * tr.log10() + 30.0 - num(&stream_dbm[s])).abs() < 1e-9, "slot {}: tr R", s + 1);
    }
    let info = b.text("#slot-info").await;
    assert!(info.contains(&format!("(capacity {:.3})", num(&capacity[slots - 1]))), "{info}");
    // The screenshot: a middle slot, tall enough for the beam pattern, the rates and the power.
    select_slot(&b, 5).await;
    if shots().is_some() {
        b.set_window(1400, 1500).await;
        b.js("document.querySelector('#job-result').scrollIntoView()", json!([])).await;
        shot(&b, "stream").await;
        b.set_window(1400, 900).await;
    }
    assert_clean(&b, "the stream result", &[]).await;
    b.quit().await;
}

/// 6. With `--api-key`: the page asks for the key once, a wrong key shows the 401 detail, the
/// right one is kept for the tab's session and sent as a bearer token.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn dashboard_api_key() {
    let server = start_server(Config { api_key: Some("s3cret-key".into()), ..config() }).await;
    let base = server.url();
    let b = Browser::launch(1400, 900).await;
    b.goto(&format!("{base}/")).await;
    b.wait_for("document.querySelector('#key-dialog').open", 10 * SEC, "the key prompt").await;
    b.type_text("#key-input", "wrong-key").await;
    b.click("#key-submit").await;
    let detail = b.wait_for("document.querySelector('#key-error').textContent", 10 * SEC, "the 401 detail").await;
    assert_eq!(detail, json!("invalid API key"));
    assert!(b.js("return document.querySelector('#key-dialog').open", json!([])).await.as_bool().unwrap());
    shot(&b, "api-key").await;
    b.clear("#key-input").await;
    b.type_text("#key-input", "s3cret-key").await;
    b.click("#key-submit").await;
    b.wait_for("!document.querySelector('#key-dialog').open", 10 * SEC, "the prompt to close").await;
    b.wait_for("document.querySelector('#validate-status').textContent.startsWith('valid:')", 20 * SEC, "the API answering with the key")
        .await;
    assert_eq!(b.js("return sessionStorage.getItem('isac-uav.api-key')", json!([])).await, json!("s3cret-key"));
    // A job runs with the key, including its event stream.
    let keyed = json!({"channel": {"model": "los"}, "time": {"slots": 10}, "solver": {"upper_bound": false}});
    submit_and_wait(&b, &keyed, 30 * SEC, "the job with the key").await;
    // Reloading the tab keeps the key (session storage): no second prompt.
    b.goto(&format!("{base}/#/jobs")).await;
    b.wait_for("document.querySelectorAll('#jobs-table tbody tr[data-id]').length === 1", 10 * SEC, "jobs after reload").await;
    assert!(!b.js("return document.querySelector('#key-dialog').open", json!([])).await.as_bool().unwrap());
    assert_clean(&b, "api key", &[401]).await;
    b.quit().await;
}

/// What the per-slot chart draws in its CRB view: its view and title, each `path.angle-crb`
/// series (name, `d`), each limit line (its `data-y` value and pixel row), axis titles, legend
/// and caption.
async fn crb_drawn(b: &Browser) -> Value {
    b.js(
        "const box = document.querySelector('#chart-rates'); \
         return {view: box.dataset.view, title: document.querySelector('#rates-title').textContent, \
           paths: Array.from(box.querySelectorAll('path.angle-crb')).map(p => ({name: p.dataset.series, d: p.getAttribute('d')})), \
           limits: Array.from(box.querySelectorAll('line.crb-limit')).map(l => ({y: Number(l.dataset.y), px: Number(l.getAttribute('y1'))})), \
           axes: Array.from(box.querySelectorAll('.axis-title')).map(t => t.textContent), \
           legend: Array.from(box.querySelectorAll('.legend text')).map(t => t.textContent), \
           caption: document.querySelector('#rates-caption').textContent}",
        json!([]),
    )
    .await
}

/// Switch the per-slot chart to `view` ("rates" or "crb") as its select does.
async fn slot_chart_view(b: &Browser, view: &str) {
    b.js(
        "const s = document.querySelector('#rates-view'); s.value = arguments[0]; s.dispatchEvent(new Event('change'));",
        json!([view]),
    )
    .await;
    b.wait_for(&format!("document.querySelector('#chart-rates').dataset.view === '{view}'"), 5 * SEC, "the per-slot chart's view").await;
}

/// The CRB requirement (MODEL.md §11, issue 32): the form states the sensing requirement as a
/// rate, an SNR or a max angle CRB (one key in the JSON, whatever the raw JSON held), with the
/// snapshots L; a CRB scenario round-trips through the form; the per-slot chart's CRB view draws
/// the root CRB per slot under the limit line at `sensing.max_angle_crb_deg`, per device with
/// several devices.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn dashboard_angle_crb() {
    let (_server, base, b) = open_dashboard().await;
    let preset: Value = reqwest::get(format!("{base}/v1/scenarios/preset")).await.unwrap().json().await.unwrap();
    let form = "return {kind: document.querySelector('#f-sensing-kind').value, path: document.querySelector('#f-sensing-value').dataset.path, \
                value: document.querySelector('#f-sensing-value').value, label: document.querySelector('#f-sensing-label').textContent, \
                snapshots: document.querySelector('#f-snapshots').value}";
    let sensing_json = "return JSON.parse(document.querySelector('#raw-json').value).sensing";
    let gamma = num(&preset["sensing"]["min_rate_bps_hz"]);
    assert_eq!(
        b.js(form, json!([])).await,
        json!({"kind": "min_rate_bps_hz", "path": "sensing.min_rate_bps_hz", "value": gamma.to_string(), "label": "Sensing Γ (bps/Hz)",
               "snapshots": preset["sensing"]["snapshots"].to_string()})
    );

    // Load a rate scenario, then pick the CRB in the form: the JSON holds the CRB alone, the one
    // asking the same echo SNR with the target broadside (MODEL.md fact 16), to 4 digits.
    let rate = json!({"channel": {"model": "los"}, "time": {"slots": 12}, "solver": {"upper_bound": false},
                      "sensing": {"min_rate_bps_hz": 5}});
    set_scenario(&b, &rate).await;
    b.js("const s = document.querySelector('#f-sensing-kind'); s.value = 'max_angle_crb_deg'; s.dispatchEvent(new Event('change'));", json!([]))
        .await;
    let sensing = b.js(sensing_json, json!([])).await;
    assert!(sensing.get("min_rate_bps_hz").is_none() && sensing.get("min_snr_db").is_none(), "one requirement: {sensing}");
    let (nr, delta, l) = (num(&preset["uav"]["rx_antennas"]), num(&preset["uav"]["antenna_spacing_wavelengths"]), num(&preset["sensing"]["snapshots"]));
    let q = (2.0 * std::f64::consts::PI * delta).powi(2) * nr * (nr * nr - 1.0) / 12.0;
    let broadside_deg = (nr / (2.0 * l * (2f64.powf(5.0) - 1.0) * q)).sqrt().to_degrees();
    let converted = num(&sensing["max_angle_crb_deg"]);
    assert!((converted / broadside_deg - 1.0).abs() < 1e-3, "converted {converted}°, broadside {broadside_deg}°");
    assert_eq!(b.js(form, json!([])).await["label"], json!("Max root CRB of θ (°)"));

    // Edit: the limit and L typed into the form.
    b.clear("#f-sensing-value").await;
    b.type_text("#f-sensing-value", "0.05").await;
    b.clear("#f-snapshots").await;
    b.type_text("#f-snapshots", "128").await;
    b.wait_for("document.querySelector('#validate-status').textContent.startsWith('valid:')", 10 * SEC, "the CRB scenario valid").await;
    let sensing = b.js(sensing_json, json!([])).await;
    assert_eq!((&sensing["max_angle_crb_deg"], &sensing["snapshots"]), (&json!(0.05), &json!(128)), "{sensing}");
    assert!(sensing.get("min_rate_bps_hz").is_none() && sensing.get("min_snr_db").is_none(), "{sensing}");
    // The raw JSON read back into the form (as after loading the file) shows the same.
    b.js("document.querySelector('#raw-json').dispatchEvent(new Event('input'))", json!([])).await;
    assert_eq!(
        b.js(form, json!([])).await,
        json!({"kind": "max_angle_crb_deg", "path": "sensing.max_angle_crb_deg", "value": "0.05", "label": "Max root CRB of θ (°)", "snapshots": "128"})
    );
    // A raw JSON with two requirements: the server names `sensing`; the form's value keeps one.
    let two = json!({"channel": {"model": "los"}, "time": {"slots": 12}, "solver": {"upper_bound": false},
                     "sensing": {"min_rate_bps_hz": 5, "max_angle_crb_deg": 0.05, "snapshots": 128}});
    b.js("const t = document.querySelector('#raw-json'); t.value = arguments[0]; t.dispatchEvent(new Event('input'));", json!([two.to_string()])).await;
    let other = b
        .wait_for("(document.querySelector('#other-errors [data-error-path=sensing]') || {}).textContent", 10 * SEC, "the two requirements refused")
        .await;
    assert!(other.as_str().unwrap().contains("give at most one of"), "{other}");
    b.js("const s = document.querySelector('#f-sensing-kind'); s.value = 'max_angle_crb_deg'; s.dispatchEvent(new Event('change'));", json!([]))
        .await;
    b.clear("#f-sensing-value").await;
    b.type_text("#f-sensing-value", "0.05").await;
    b.wait_for("document.querySelector('#validate-status').textContent.startsWith('valid:')", 10 * SEC, "one requirement again").await;
    assert!(b.js(sensing_json, json!([])).await.get("min_rate_bps_hz").is_none());
    // The CRB under Rician is designed with one stream and with the sensing stream. One receive
    // antenna cannot estimate an angle: the server's path-named 422 shows at the value field.
    b.js("const s = document.querySelector('#f-channel'); s.value = 'rician'; s.dispatchEvent(new Event('change'));", json!([])).await;
    b.wait_for("document.querySelector('#validate-status').textContent.startsWith('valid:')", 10 * SEC, "Rician with one stream").await;
    b.click("#f-stream").await;
    b.wait_for("document.querySelector('#validate-status').textContent.startsWith('valid:')", 10 * SEC, "Rician with the stream").await;
    b.click("#f-stream").await;
    let nr = b.js("return document.querySelector('#f-nr').value", json!([])).await;
    b.clear("#f-nr").await;
    b.type_text("#f-nr", "1").await;
    let msg = field_error(&b, "#f-sensing-value", "the inline error at sensing.max_angle_crb_deg").await;
    assert!(msg.starts_with("sensing.max_angle_crb_deg: needs uav.rx_antennas >= 2"), "{msg}");
    assert_eq!(b.js("return document.querySelector('#f-sensing-value').getAttribute('aria-invalid')", json!([])).await, json!("true"));
    b.clear("#f-nr").await;
    b.type_text("#f-nr", nr.as_str().expect("the field's value")).await;
    b.js("const s = document.querySelector('#f-channel'); s.value = 'los'; s.dispatchEvent(new Event('change'));", json!([])).await;
    b.wait_for("document.querySelector('#validate-status').textContent.startsWith('valid:')", 10 * SEC, "LoS again").await;

    // Submit: the job holds the form's CRB scenario.
    let id = submit_current(&b, 90 * SEC, "the CRB result").await;
    let rec: Value = reqwest::get(format!("{base}/v1/jobs/{id}")).await.unwrap().json().await.unwrap();
    let (sc, result) = (&rec["scenario"], &rec["result"]);
    assert_eq!((&sc["sensing"]["max_angle_crb_deg"], &sc["sensing"]["snapshots"]), (&json!(0.05), &json!(128)));
    assert!(sc["sensing"].get("min_rate_bps_hz").is_none(), "{}", sc["sensing"]);
    let crb = result["metrics"]["per_slot"]["angle_crb_deg"].as_array().expect("angle_crb_deg").clone();
    assert_eq!(crb.len(), 12);
    let finite: Vec<f64> = crb.iter().filter_map(Value::as_f64).collect();
    assert!(!finite.is_empty() && finite.iter().all(|&v| v <= 0.05 * (1.0 + 1e-6)), "the limit holds: {crb:?}");
    let worst = finite.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    assert_eq!(b.text("#result-summary [data-key='max root CRB of θ']").await, format!("{worst:.4}° (limit 0.05°)"));
    // No NaN anywhere: the map's disc and legend, the summary, the slot line.
    let texts = b.js("return document.querySelector('#job-result').textContent", json!([])).await;
    assert!(!texts.as_str().unwrap().contains("NaN"), "NaN on the page: {texts}");
    let legend = b.js("return Array.from(document.querySelectorAll('#map-svg text')).map(t => t.textContent).join(' | ')", json!([])).await;
    assert!(legend.as_str().unwrap().contains("the angle CRB is reachable only inside (target broadside, full power), r = "), "{legend}");
    assert!(b.text("#slot-info").await.contains(&format!("root CRB {:.4}°", finite[0])) || crb[0].is_null());

    // The CRB view: one line, a point per slot with a CRB (a run per stretch between nulls), on
    // or under the limit line, which is at 0.05 on the same axis.
    slot_chart_view(&b, "crb").await;
    let drawn = crb_drawn(&b).await;
    assert_eq!(drawn["title"], json!("Per-slot angle CRB"), "{drawn}");
    assert_eq!(drawn["axes"][1], json!("root CRB of θ (°)"), "{drawn}");
    let paths = drawn["paths"].as_array().unwrap();
    assert_eq!(paths.len(), 1, "{drawn}");
    assert_eq!(paths[0]["name"], json!("root CRB of θ"));
    let runs = path_runs(paths[0]["d"].as_str().unwrap());
    assert_eq!(runs.len(), crb.split(|v| v.is_null()).filter(|r| !r.is_empty()).count(), "{drawn}");
    let pts = runs.concat();
    assert_eq!(pts.len(), finite.len(), "{drawn}");
    let limits = drawn["limits"].as_array().unwrap();
    assert_eq!(limits.len(), 1, "one limit line: {drawn}");
    assert_eq!(limits[0]["y"], json!(0.05), "the limit is the scenario's: {drawn}");
    assert!(drawn["legend"].as_array().unwrap().contains(&json!("limit 0.05° (max_angle_crb_deg)")), "{drawn}");
    let limit_px = num(&limits[0]["px"]);
    for (k, p) in pts.iter().enumerate() {
        assert!(p.1 >= limit_px - 0.06, "point {k} drawn above the limit: {p:?} vs {limit_px}");
    }
    // The limit's pixel row read off the y axis's tick labels (drawn 4 px under their value's
    // row): 0.05° is where the line is.
    let ticks = b
        .js(
            "return Array.from(document.querySelectorAll('#chart-rates svg > g > text[text-anchor=end]:not(.vline-label)')) \
             .map(t => [Number(t.textContent), Number(t.getAttribute('y')) - 4])",
            json!([]),
        )
        .await;
    let ticks: Vec<(f64, f64)> = ticks.as_array().unwrap().iter().map(|t| (num(&t[0]), num(&t[1]))).collect();
    assert!(ticks.len() >= 2 && ticks[0].0 == 0.0, "the CRB's axis starts at 0°: {ticks:?}");
    let (first, last) = (ticks[0], ticks[ticks.len() - 1]);
    let want = first.1 + (0.05 - first.0) * (last.1 - first.1) / (last.0 - first.0);
    assert!((limit_px - want).abs() < 0.01, "limit line at {limit_px} px, 0.05° is at {want} px ({ticks:?})");
    assert!(drawn["caption"].as_str().unwrap().contains("L = 128 snapshots") && drawn["caption"].as_str().unwrap().contains("every slot within it"), "{drawn}");
    // The slider moves the slot line in this view too; back to the rates, as before.
    select_slot(&b, 3).await;
    assert_eq!(b.js("return document.querySelector('#chart-rates').dataset.view", json!([])).await, json!("crb"));
    assert!(b.js("return Array.from(document.querySelectorAll('#chart-rates .vline-label')).map(t => t.textContent)", json!([])).await
        .as_array().unwrap().contains(&json!("slot 4")));
    slot_chart_view(&b, "rates").await;
    let series = b.js("return Array.from(document.querySelectorAll('#chart-rates path.series')).map(p => p.dataset.series)", json!([])).await;
    assert_eq!(series, json!(["secrecy rate", "device rate", "Eve rate", "sensing rate", "secrecy capacity"]));
    assert_eq!(b.js("return document.querySelectorAll('#chart-rates line.crb-limit, #chart-rates line.gamma').length", json!([])).await, json!(0));
    assert_clean(&b, "the CRB result", &[422]).await;

    // Several devices: one CRB line per device (its sub-slots), the same limit line.
    let several = json!({"channel": {"model": "los"}, "time": {"slots": 10}, "solver": {"upper_bound": false},
                         "sensing": {"max_angle_crb_deg": 0.08},
                         "devices": [{"position_m": [10, 20]}, {"position_m": [45, 8]}]});
    let id = submit_and_wait(&b, &several, 90 * SEC, "the multi-device CRB result").await;
    let result: Value = reqwest::get(format!("{base}/v1/jobs/{id}/result")).await.unwrap().json().await.unwrap();
    slot_chart_view(&b, "crb").await;
    let drawn = crb_drawn(&b).await;
    let names: Vec<&str> = drawn["paths"].as_array().unwrap().iter().map(|p| p["name"].as_str().unwrap()).collect();
    assert_eq!(names, ["device 1 sub-slot", "device 2 sub-slot"], "{drawn}");
    for (k, p) in drawn["paths"].as_array().unwrap().iter().enumerate() {
        let dev = result["metrics"]["per_device"][k]["per_slot"]["angle_crb_deg"].as_array().expect("per-device angle_crb_deg");
        let served = (0..10).filter(|&s| num(&result["schedule"][s][k]) > 1e-3 && dev[s].is_number()).count();
        assert_eq!(path_points(p["d"].as_str().unwrap()).len(), served, "device {}: a point per served sub-slot: {drawn}", k + 1);
    }
    let limits = drawn["limits"].as_array().unwrap();
    assert_eq!((limits.len(), &limits[0]["y"]), (1, &json!(0.08)), "{drawn}");
    assert_clean(&b, "the multi-device CRB result", &[422]).await;
    slot_chart_view(&b, "rates").await;
    b.quit().await;
}
