//! The command line as a new user meets it (issue 11): closed pipes, piped stdin without `-`,
//! error wording, compact `--pretty` output.

use std::io::{Read, Write};
use std::process::{Command, Stdio};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_isac-uav"))
}

const SMALL: &str = r#"{"channel":{"model":"los"},"time":{"slots":8},"solver":{"upper_bound":false}}"#;

/// `isac-uav ARGS | head -c 10`: read a little, close the pipe, expect a quiet exit 0.
fn closed_pipe(args: &[&str], stdin: Option<&str>) -> std::process::Output {
    let mut child = bin()
        .args(args)
        .stdin(if stdin.is_some() { Stdio::piped() } else { Stdio::null() })
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    if let Some(text) = stdin {
        child.stdin.take().unwrap().write_all(text.as_bytes()).unwrap();
    }
    let mut out = child.stdout.take().unwrap();
    let mut first = [0u8; 10];
    out.read_exact(&mut first).unwrap();
    drop(out);
    child.wait_with_output().unwrap()
}

#[test]
fn closed_stdout_is_a_quiet_exit() {
    // Both outputs are far larger than a pipe's buffer, so the writes meet the closed pipe.
    let big = r#"{"channel":{"model":"los"},"time":{"slots":1500},"solver":{"upper_bound":false}}"#;
    // `bench` streams its table: the write after the first case meets the closed pipe.
    let cases = [(&["openapi"][..], None), (&["solve", "--pretty", "-"][..], Some(big)), (&["bench", "--repeats", "1"][..], None)];
    for (args, stdin) in cases {
        let out = closed_pipe(args, stdin);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(0), "{args:?}: {err}");
        assert!(!err.contains("panicked") && !err.contains("Broken pipe"), "{args:?}: {err}");
    }
}

#[test]
fn piped_stdin_without_dash_is_read() {
    let mut child = bin().arg("solve").stdin(Stdio::piped()).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    child.stdin.take().unwrap().write_all(SMALL.as_bytes()).unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(r["trajectory_m"].as_array().unwrap().len(), 8, "the piped scenario (8 slots), not the preset (50)");
}

fn stderr_of(input: &str, args: &[&str]) -> (Option<i32>, String) {
    let mut child = bin().arg("solve").args(args).stdin(Stdio::piped()).stdout(Stdio::null()).stderr(Stdio::piped()).spawn().unwrap();
    child.stdin.take().unwrap().write_all(input.as_bytes()).unwrap();
    let out = child.wait_with_output().unwrap();
    (out.status.code(), String::from_utf8_lossy(&out.stderr).into_owned())
}

#[test]
fn errors_name_the_file_and_speak_json() {
    let dir = std::env::temp_dir().join(format!("isac-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let yaml = dir.join("scen.yaml");
    std::fs::write(&yaml, "uav:\n  tx_antennas: 8\n").unwrap();
    let out = bin().arg("solve").arg(&yaml).stdin(Stdio::null()).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2));
    assert!(err.contains("scen.yaml") && err.contains("JSON only"), "{err}");

    let (code, err) = stderr_of(r#"{"time":{"slots":"10"}}"#, &["-"]);
    assert_eq!(code, Some(2));
    assert!(err.contains("time.slots") && err.contains("expected an integer") && !err.contains("i64"), "{err}");

    let (_, err) = stderr_of(r#"{"sensing":{"min_rate":10}}"#, &["-"]);
    assert!(err.contains("did you mean `min_rate_bps_hz`"), "{err}");
    let (_, err) = stderr_of(r#"{"time":{"slot":10}}"#, &["-"]);
    assert!(err.contains("did you mean `slots`"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn pretty_output_is_compact_and_round_trips() {
    let run = |args: &[&str]| {
        let mut child = bin().args(args).stdin(Stdio::piped()).stdout(Stdio::piped()).spawn().unwrap();
        child.stdin.take().unwrap().write_all(SMALL.as_bytes()).unwrap();
        child.wait_with_output().unwrap().stdout
    };
    let pretty = run(&["solve", "--pretty", "-"]);
    let text = String::from_utf8(pretty.clone()).unwrap();
    let v: serde_json::Value = serde_json::from_slice(&pretty).unwrap();
    // One line per trajectory point and per slot's beam, not per coordinate.
    let lines = text.lines().count();
    assert!(lines < 120, "{lines} lines for 8 slots:\n{text}");
    assert!(text.lines().any(|l| l.trim_start().starts_with('[') && l.matches('[').count() == 17), "a beam (16 pairs) on one line");
    // Same numbers as the compact output (times aside).
    let compact: serde_json::Value = serde_json::from_slice(&run(&["solve", "-"])).unwrap();
    assert_eq!(v["trajectory_m"], compact["trajectory_m"]);
    assert_eq!(v["metrics"], compact["metrics"]);
    for c in v["convergence"].as_array().unwrap() {
        let t = c["elapsed_ms"].to_string();
        assert!(t.split('.').nth(1).map_or(0, str::len) <= 6, "elapsed_ms printed as {t}");
    }
}

#[test]
fn plot_writes_the_stream_charts_and_takes_a_slot() {
    let dir = std::env::temp_dir().join(format!("isac-plot-stream-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let scenario = dir.join("scenario.json");
    std::fs::write(&scenario, r#"{"channel":{"model":"los"},"time":{"slots":9},"uav":{"sensing_stream":true},"solver":{"upper_bound":false}}"#).unwrap();
    let solved = bin().args(["solve", scenario.to_str().unwrap()]).stdin(Stdio::null()).output().unwrap();
    assert!(solved.status.success(), "{}", String::from_utf8_lossy(&solved.stderr));
    let result = dir.join("result.json");
    std::fs::write(&result, &solved.stdout).unwrap();
    let plot = |extra: &[&str]| {
        let mut args = vec!["plot", "--result", result.to_str().unwrap(), "--out", dir.to_str().unwrap()];
        args.extend_from_slice(extra);
        bin().args(&args).stdin(Stdio::null()).output().unwrap()
    };
    let out = plot(&["--scenario", scenario.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let listed: Vec<String> = String::from_utf8(out.stdout).unwrap().lines().map(str::to_string).collect();
    for name in ["convergence.svg", "per_slot_secrecy.svg", "stream_power.svg", "trajectory.svg", "beam_pattern_slot5.svg"] {
        let path = dir.join(name).display().to_string();
        assert!(listed.contains(&path), "{name} not listed: {listed:?}");
        roxmltree::Document::parse(&std::fs::read_to_string(&path).unwrap()).expect("well-formed SVG");
    }
    let out = plot(&["--scenario", scenario.to_str().unwrap(), "--slot", "2"]);
    assert!(String::from_utf8(out.stdout).unwrap().lines().any(|l| l.ends_with("beam_pattern_slot2.svg")));
    let out = plot(&["--scenario", scenario.to_str().unwrap(), "--slot", "10"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("slot 10 does not exist"), "{}", String::from_utf8_lossy(&out.stderr));
    let out = plot(&["--slot", "2"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--scenario"));
    // Without --scenario: the result's own charts, and a note for the rest.
    let out = plot(&[]);
    assert!(out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("no beam pattern"));
    let _ = std::fs::remove_dir_all(&dir);
}
