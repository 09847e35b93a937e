//! The `isac-uav` binary: solve, preset, exit codes and error reporting.

use std::io::Write;
use std::process::{Command, Stdio};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_isac-uav"))
}

fn solve_stdin(input: &str, args: &[&str]) -> std::process::Output {
    let mut child = bin()
        .arg("solve")
        .arg("-")
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("binary runs");
    child.stdin.take().unwrap().write_all(input.as_bytes()).unwrap();
    child.wait_with_output().unwrap()
}

#[test]
fn preset_prints_the_expanded_scenario() {
    let out = bin().arg("preset").output().unwrap();
    assert!(out.status.success());
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["uav"]["tx_antennas"], 16);
    assert_eq!(v["time"]["slots"], 50);
    assert_eq!(v["sensing"]["min_rate_bps_hz"], 5.0);
    assert_eq!(v["channel"]["model"], "rician");
    // The printed preset is itself a valid scenario.
    assert_eq!(
        isac_uav::model::parse_scenario(std::str::from_utf8(&out.stdout).unwrap()).unwrap(),
        isac_uav::model::paper_preset()
    );
}

#[test]
fn solve_prints_the_result_document() {
    let out = solve_stdin(r#"{"channel":{"model":"los"},"time":{"slots":8},"solver":{"upper_bound":false}}"#, &["--channels"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["status"], "converged");
    assert_eq!(v["algorithm"], "joint");
    assert_eq!(v["kind"], "single", "a one-device result says so");
    assert_eq!(v["trajectory_m"].as_array().unwrap().len(), 8);
    assert_eq!(v["transmit_beamformers"][0].as_array().unwrap().len(), 16);
    assert_eq!(v["receive_beamformers"][0].as_array().unwrap().len(), 8);
    assert_eq!(v["metrics"]["per_slot"]["echo_snr_db"].as_array().unwrap().len(), 8);
    assert_eq!(v["channels"].as_array().unwrap().len(), 8);
    assert!(v.get("upper_bound_bps_hz").is_none());
    assert!(v["convergence"][0]["objective_bps_hz"].is_number());
}

#[test]
fn invalid_input_exits_2_and_lists_every_error() {
    let out = solve_stdin(r#"{"uav":{"tx_antennas":0,"rx_antennas":0},"time":{"slots":0}}"#, &[]);
    assert_eq!(out.status.code(), Some(2));
    assert!(out.stdout.is_empty());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("uav.tx_antennas: must be 1..=256, got 0"), "{err}");
    assert!(err.contains("uav.rx_antennas: must be 1..=256, got 0"), "{err}");
    assert!(err.contains("time.slots: must be 1..=5000, got 0"), "{err}");
    let out = solve_stdin("{not json", &[]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("malformed JSON"));
    let out = bin().args(["solve", "/nonexistent/scenario.json"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
}

#[test]
fn infeasible_scenarios_are_results_not_errors() {
    let out = solve_stdin(r#"{"channel":{"model":"los"},"sensing":{"min_rate_bps_hz":30}}"#, &[]);
    assert!(out.status.success());
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["status"], "infeasible");
    assert_eq!(v["infeasibility"]["slots"].as_array().unwrap().len(), 50);
}
