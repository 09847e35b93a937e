//! Progress on stderr (issue 19). With stderr not a terminal the command line writes exactly
//! what it wrote before progress existed: nothing on stderr, and on stdout the bytes the library
//! path (which has no progress hook at all) produces. Under a pseudo-terminal (util-linux
//! `script`) `sweep` draws a bar that ends at total/total, a long `solve` a status line that ends
//! with the result's numbers, and `--quiet` or a short solve draws nothing; stdout, redirected
//! to a file inside the terminal session, stays the same bytes.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use isac_uav::model::Algorithm;
use isac_uav::sweep::{plan, run_offline, SweepRequest, SweepResult};
use serde_json::{json, Value};

const BIN: &str = env!("CARGO_BIN_EXE_isac-uav");

/// LoS (one realization's worth of work per seed, deterministic), 20 slots, no bound: a few
/// milliseconds per solve.
fn base() -> Value {
    json!({"channel": {"model": "los"}, "time": {"slots": 20}, "solver": {"upper_bound": false}})
}

/// The sweep every test runs: 3 values × 2 algorithms × 2 seeds = 12 solves.
const VALUES: &str = "5,10,15";
const ALGORITHMS: &str = "joint,straight";
const REALIZATIONS: usize = 2;
const SOLVES: usize = 12;

fn sweep_args(base_file: &Path) -> Vec<String> {
    let base_file = base_file.to_str().unwrap();
    ["sweep", "--base", base_file, "--param", "sensing.min_rate_bps_hz", "--values", VALUES, "--algorithms", ALGORITHMS]
        .iter()
        .map(|s| s.to_string())
        .chain(["--realizations".into(), REALIZATIONS.to_string(), "--threads".into(), "2".into()])
        .collect()
}

/// The same sweep through the library, in process: `run_offline` has no progress hook.
fn library_sweep() -> SweepResult {
    let request = SweepRequest {
        base: base(),
        parameter: "sensing.min_rate_bps_hz".into(),
        values: vec![json!(5), json!(10), json!(15)],
        algorithms: vec![Algorithm::Joint, Algorithm::Straight],
        realizations: REALIZATIONS,
    };
    run_offline(&plan(&request).expect("valid sweep"), 2)
}

/// Copy every `solve_ms` (wall-clock time, the one thing two runs cannot share) from `from` into
/// `into` at the same place; every other field stays the library's own. Returns how many.
fn copy_wall_clock(from: &Value, into: &mut Value) -> usize {
    match (from, into) {
        (Value::Object(f), Value::Object(i)) => {
            let mut copied = 0;
            for (k, v) in i.iter_mut() {
                let Some(fv) = f.get(k) else { continue };
                if k == "solve_ms" {
                    *v = fv.clone();
                    copied += 1;
                } else {
                    copied += copy_wall_clock(fv, v);
                }
            }
            copied
        }
        (Value::Array(f), Value::Array(i)) => f.iter().zip(i.iter_mut()).map(|(f, i)| copy_wall_clock(f, i)).sum(),
        _ => 0,
    }
}

/// The stdout `isac-uav sweep` printed before this change for `lib`'s sweep: the pretty JSON of
/// the result and a newline, with the CLI run's own solve times.
fn expected_json_stdout(lib: &SweepResult, cli_stdout: &[u8]) -> String {
    let cli: Value = serde_json::from_slice(cli_stdout).expect("stdout is one JSON document");
    let mut expected = serde_json::to_value(lib).unwrap();
    // One per point and one per point's statistics: nothing else is taken from the CLI.
    assert_eq!(copy_wall_clock(&cli, &mut expected), 2 * lib.points.len());
    format!("{}\n", isac_uav::cli::pretty_json(&expected))
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("isac-progress-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// A fresh folder holding the sweep's base scenario: `(folder, base file)`.
fn sweep_dir(name: &str) -> (PathBuf, PathBuf) {
    let dir = temp_dir(name);
    let base_file = dir.join("base.json");
    std::fs::write(&base_file, base().to_string()).unwrap();
    (dir, base_file)
}

/// The sweep's stdout, written to `file` by a run at a terminal, is byte for byte the stdout of
/// a run with stderr not a terminal: the library's sweep.
fn assert_stdout_file_is_the_library_sweep(file: &Path) {
    let stdout = std::fs::read(file).unwrap();
    assert_eq!(String::from_utf8(stdout.clone()).unwrap(), expected_json_stdout(&library_sweep(), &stdout));
}

/// Wait for `child` at most `limit`, then kill it and fail.
fn wait_bounded(mut child: std::process::Child, limit: Duration) -> Output {
    let started = Instant::now();
    loop {
        if child.try_wait().unwrap().is_some() {
            return child.wait_with_output().unwrap();
        }
        if started.elapsed() > limit {
            child.kill().ok();
            let out = child.wait_with_output().unwrap();
            panic!("still running after {limit:?}; output so far: {}", String::from_utf8_lossy(&out.stdout));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn shell_quote(s: &str) -> String {
    format!("'{}'", s.replace('\'', r"'\''"))
}

/// Run `isac-uav ARGS > stdout_file` with stdin, stdout and stderr on a fresh pseudo-terminal of
/// 200 × 40 (util-linux `script`), stdout then redirected to the file. Returns what the
/// terminal showed, i.e. stderr.
fn at_a_terminal(args: &[String], stdout_file: &Path) -> String {
    let command = format!(
        "stty cols 200 rows 40; exec {} {} > {}",
        shell_quote(BIN),
        args.iter().map(|a| shell_quote(a)).collect::<Vec<_>>().join(" "),
        shell_quote(stdout_file.to_str().unwrap())
    );
    let child = Command::new("script")
        .args(["-q", "-e", "-c", &command, "/dev/null"])
        .env("TERM", "xterm")
        .env("SHELL", "/bin/sh")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("util-linux `script` runs (Debian: bsdutils, an essential package)");
    let out = wait_bounded(child, Duration::from_secs(120));
    assert!(out.status.success(), "exit {:?}: {}{}", out.status, String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).expect("the terminal showed UTF-8")
}

/// The frames the terminal showed: the text between carriage returns and newlines, with the
/// erase-line escapes indicatif writes between frames removed, trailing padding trimmed.
fn frames(screen: &str) -> Vec<String> {
    screen
        .replace("\x1b[2K", "")
        .split(['\r', '\n'])
        .map(|f| f.trim_end().to_string())
        .filter(|f| !f.is_empty())
        .collect()
}

/// `(done, total)` of a bar frame `… 7/12 solves …`.
fn counts(frame: &str) -> Option<(usize, usize)> {
    let before = &frame[..frame.find(" solves")?];
    let (done, total) = before.rsplit(' ').next()?.split_once('/')?;
    Some((done.parse().ok()?, total.parse().ok()?))
}

#[test]
fn sweep_with_stderr_not_a_terminal_writes_nothing_there_and_the_same_stdout() {
    let (dir, base_file) = sweep_dir("piped");
    let lib = library_sweep();
    for csv in [false, true] {
        let mut args = sweep_args(&base_file);
        if csv {
            args.push("--csv".into());
        }
        // A TERM that indicatif would draw on: only stderr not being a terminal keeps it quiet.
        let child = Command::new(BIN)
            .args(&args)
            .env("TERM", "xterm")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let out = wait_bounded(child, Duration::from_secs(60));
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        assert_eq!(String::from_utf8_lossy(&out.stderr), "", "stderr must stay empty when it is not a terminal");
        let stdout = String::from_utf8(out.stdout).unwrap();
        let expected = if csv {
            // The CSV's solve_ms column (the 9th, `{:.3}`) is the run's own; the rest is the library's.
            let mut lib = lib.clone();
            let rows: Vec<&str> = stdout.lines().skip(1).collect();
            assert_eq!(rows.len(), lib.points.len());
            for (p, row) in lib.points.iter_mut().zip(rows) {
                p.solve_ms = row.split(',').nth(8).unwrap().parse().unwrap();
            }
            isac_uav::sweep::to_csv(&lib)
        } else {
            expected_json_stdout(&lib, stdout.as_bytes())
        };
        assert_eq!(stdout, expected, "stdout differs from the library's sweep (csv: {csv})");
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn sweep_at_a_terminal_draws_a_bar_that_ends_at_total_and_leaves_stdout_alone() {
    let (dir, base_file) = sweep_dir("bar");
    let stdout_file = dir.join("sweep.json");
    let screen = at_a_terminal(&sweep_args(&base_file), &stdout_file);
    let frames = frames(&screen);
    let bar: Vec<(usize, usize)> = frames.iter().filter_map(|f| counts(f)).collect();
    assert!(bar.len() >= 2, "expected a bar being drawn and its last frame, got {frames:#?}");
    // Every frame counts the plan's solves, so the planned total was the real one.
    assert!(bar.iter().all(|&(_, total)| total == SOLVES), "{bar:?}");
    assert!(bar.windows(2).all(|w| w[0].0 <= w[1].0), "done went backwards: {bar:?}");
    assert!(bar[0].0 < SOLVES, "the first frame is drawn before the sweep ends: {bar:?}");
    let last = frames.last().unwrap();
    assert_eq!(counts(last), Some((SOLVES, SOLVES)), "{frames:#?}");
    assert!(last.contains(&format!("{SOLVES}/{SOLVES} solves, done in")), "{last}");
    // While running, a frame names a point with its value, algorithm and seed, plus elapsed and ETA.
    assert!(
        frames.iter().any(|f| f.contains("ETA") && f.contains("sensing.min_rate_bps_hz = ") && f.contains(" · seed ")),
        "{frames:#?}"
    );
    assert!(frames.iter().all(|f| f.starts_with('[')), "only the bar was on the terminal: {frames:#?}");
    assert_stdout_file_is_the_library_sweep(&stdout_file);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn quiet_at_a_terminal_draws_nothing() {
    let (dir, base_file) = sweep_dir("quiet");
    let stdout_file = dir.join("sweep.json");
    let mut args = sweep_args(&base_file);
    args.push("--quiet".into());
    assert_eq!(at_a_terminal(&args, &stdout_file), "");
    assert_stdout_file_is_the_library_sweep(&stdout_file);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_long_solve_at_a_terminal_shows_a_status_line_and_a_short_one_nothing() {
    let dir = temp_dir("solve");
    let stdout_file = dir.join("result.json");
    // Rician, 1,000 slots, with the bound: about 1.05 s on an idle machine here, twice the
    // half-second delay (400 slots took 0.47 s once the grid search's refinement shared its
    // fine searches, too close to it).
    let long = dir.join("long.json");
    std::fs::write(&long, json!({"time": {"slots": 1000}}).to_string()).unwrap();
    let screen = at_a_terminal(&["solve".into(), long.to_str().unwrap().into()], &stdout_file);
    let result: Value = serde_json::from_slice(&std::fs::read(&stdout_file).unwrap()).unwrap();
    assert!(result["solve_ms"].as_f64().unwrap() > 500.0, "the test scenario no longer runs long: {}", result["solve_ms"]);
    let frames = frames(&screen);
    assert!(frames.iter().any(|f| f.contains("solve: iteration ") && f.contains(" bps/Hz")), "{frames:#?}");
    let summary = format!(
        "solve: {} after {} iterations · objective {:.4} bps/Hz · gap {:.4} bps/Hz to the bound {:.4}",
        result["status"].as_str().unwrap(),
        result["iterations"],
        result["metrics"]["objective_bps_hz"].as_f64().unwrap(),
        result["gap_bps_hz"].as_f64().unwrap(),
        result["upper_bound_bps_hz"].as_f64().unwrap(),
    );
    assert!(frames.last().unwrap().ends_with(&summary), "last frame {:?}, expected it to end with {summary:?}", frames.last());

    // LoS, 8 slots, no bound: milliseconds, so nothing at all.
    let short = dir.join("short.json");
    std::fs::write(&short, base().to_string().replace("20", "8")).unwrap();
    assert_eq!(at_a_terminal(&["solve".into(), short.to_str().unwrap().into()], &stdout_file), "");
    let result: Value = serde_json::from_slice(&std::fs::read(&stdout_file).unwrap()).unwrap();
    assert_eq!(result["trajectory_m"].as_array().unwrap().len(), 8);
    std::fs::remove_dir_all(&dir).ok();
}
