//! Sweeps and plots: validation with paths, physical trends, CSV, CLI agreement, valid SVG.

use std::process::Command;

use isac_uav::model::{parse_scenario, Algorithm};
use isac_uav::solver::{solve, Control, NoObserver, ReportOptions, Status};
use isac_uav::sweep::{plan, run_offline, to_csv, SweepRequest, SweepResult};
use serde_json::json;

fn request(parameter: &str, values: Vec<serde_json::Value>, algorithms: Vec<Algorithm>) -> SweepRequest {
    SweepRequest {
        base: json!({"channel": {"model": "los"}, "time": {"slots": 20}, "solver": {"upper_bound": false}}),
        parameter: parameter.into(),
        values,
        algorithms,
        realizations: 1,
    }
}

fn run(parameter: &str, values: Vec<serde_json::Value>, algorithms: Vec<Algorithm>) -> SweepResult {
    run_offline(&plan(&request(parameter, values, algorithms)).expect("valid sweep"), 2)
}

#[test]
fn invalid_paths_and_values_are_named() {
    let errs = plan(&request("sensing.min_rat", vec![json!(5)], vec![Algorithm::Joint])).unwrap_err();
    assert_eq!(errs[0].path, "parameter", "{errs:?}");
    assert!(errs[0].message.contains("unknown field `min_rat`"), "{errs:?}");
    let errs = plan(&request("uav.tx_antennas", vec![json!(4), json!(0), json!("x")], vec![Algorithm::Joint])).unwrap_err();
    let paths: Vec<&str> = errs.iter().map(|e| e.path.as_str()).collect();
    assert!(paths.contains(&"values[1]") && paths.contains(&"values[2]"), "{errs:?}");
    assert!(errs.iter().any(|e| e.message.contains("uav.tx_antennas: must be 1..=256, got 0")), "{errs:?}");
    let errs = plan(&request("", vec![], vec![])).unwrap_err();
    let paths: Vec<&str> = errs.iter().map(|e| e.path.as_str()).collect();
    assert!(paths.contains(&"parameter") && paths.contains(&"values") && paths.contains(&"algorithms"), "{errs:?}");
    let mut bad_base = request("uav.tx_power_dbm", vec![json!(30)], vec![Algorithm::Joint]);
    bad_base.base = json!({"uav": {"altitude_m": -1}});
    let errs = plan(&bad_base).unwrap_err();
    assert_eq!(errs[0].path, "base.uav.altitude_m");
    let errs = plan(&request("solver.algorithm", vec![json!("ao")], vec![Algorithm::Joint])).unwrap_err();
    assert_eq!(errs[0].path, "parameter");
}

#[test]
fn secrecy_falls_as_sensing_demand_rises_and_rises_with_power() {
    let by_gamma = run("sensing.min_rate_bps_hz", vec![json!(0), json!(5), json!(10), json!(15)], vec![Algorithm::Joint, Algorithm::Straight]);
    assert_eq!(by_gamma.points.len(), 8);
    for alg in [Algorithm::Joint, Algorithm::Straight] {
        let rates: Vec<f64> = by_gamma.points.iter().filter(|p| p.algorithm == alg).map(|p| p.avg_secrecy_rate_bps_hz).collect();
        assert!(rates.windows(2).all(|w| w[1] < w[0]), "{alg:?}: {rates:?}");
    }
    let by_power = run("uav.tx_power_dbm", vec![json!(30), json!(31), json!(32), json!(33)], vec![Algorithm::Joint]);
    let rates: Vec<f64> = by_power.points.iter().map(|p| p.avg_secrecy_rate_bps_hz).collect();
    assert!(rates.windows(2).all(|w| w[1] > w[0]), "{rates:?}");
    // joint is never below the straight line at the same value.
    for pair in by_gamma.points.chunks(2) {
        assert!(pair[0].avg_secrecy_rate_bps_hz >= pair[1].avg_secrecy_rate_bps_hz - 1e-9);
    }
    let infeasible = run("sensing.min_rate_bps_hz", vec![json!(40)], vec![Algorithm::Joint]);
    assert_eq!(infeasible.points[0].status, Status::Infeasible);
}

#[test]
fn sweep_points_equal_single_solves_and_csv_lists_them() {
    let result = run("uav.tx_power_dbm", vec![json!(28), json!(32)], vec![Algorithm::Joint, Algorithm::Hover]);
    for p in &result.points {
        let sc = parse_scenario(
            &json!({"channel": {"model": "los"}, "time": {"slots": 20}, "uav": {"tx_power_dbm": p.value},
                    "solver": {"upper_bound": false, "algorithm": p.algorithm}})
            .to_string(),
        )
        .unwrap();
        let r = solve(&sc, &Control::new(60.0), &mut NoObserver, ReportOptions::default());
        assert_eq!(r.metrics.avg_secrecy_rate_bps_hz, p.avg_secrecy_rate_bps_hz);
        assert_eq!(r.iterations, p.iterations);
    }
    let csv = to_csv(&result);
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines.len(), 5);
    assert!(lines[0].starts_with("parameter,value,algorithm,status,avg_secrecy_rate_bps_hz"));
    assert!(lines[1].starts_with("uav.tx_power_dbm,28,joint,converged,"));
}

#[test]
fn cli_sweep_agrees_with_the_library() {
    let dir = std::env::temp_dir().join(format!("isac-sweep-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let base = dir.join("base.json");
    std::fs::write(&base, request("x.y", vec![], vec![]).base.to_string()).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_isac-uav"))
        .args(["sweep", "--base", base.to_str().unwrap(), "--param", "sensing.min_rate_bps_hz", "--values", "5,10", "--algorithms", "joint,straight"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let cli: SweepResult = serde_json::from_slice(&out.stdout).unwrap();
    let lib = run("sensing.min_rate_bps_hz", vec![json!(5), json!(10)], vec![Algorithm::Joint, Algorithm::Straight]);
    assert_eq!(cli.points.len(), lib.points.len());
    for (a, b) in cli.points.iter().zip(&lib.points) {
        assert_eq!((a.value.as_f64(), a.algorithm, a.status), (b.value.as_f64(), b.algorithm, b.status));
        assert_eq!(a.avg_secrecy_rate_bps_hz, b.avg_secrecy_rate_bps_hz);
    }
    // Plot the CLI's sweep and a result through the CLI.
    let sweep_file = dir.join("sweep.json");
    std::fs::write(&sweep_file, &out.stdout).unwrap();
    let plot = Command::new(env!("CARGO_BIN_EXE_isac-uav"))
        .args(["plot", "--sweep", sweep_file.to_str().unwrap(), "--metric", "avg_secrecy_rate_bps_hz,iterations", "--out", dir.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(plot.status.success(), "{}", String::from_utf8_lossy(&plot.stderr));
    let svg = std::fs::read_to_string(dir.join("avg_secrecy_rate_bps_hz.svg")).unwrap();
    assert_valid_svg(&svg, &["joint", "straight", "sensing.min_rate_bps_hz"]);
    let bad = Command::new(env!("CARGO_BIN_EXE_isac-uav"))
        .args(["sweep", "--param", "nope.x", "--values", "1"])
        .output()
        .unwrap();
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("parameter"));
    std::fs::remove_dir_all(&dir).ok();
}

fn assert_valid_svg(svg: &str, labels: &[&str]) {
    let doc = roxmltree::Document::parse(svg).expect("well-formed XML");
    assert_eq!(doc.root_element().tag_name().name(), "svg");
    let texts: Vec<&str> = doc.descendants().filter(|n| n.is_text()).filter_map(|n| n.text()).collect();
    for l in labels {
        assert!(texts.iter().any(|t| t.contains(l)), "label {l} missing from {texts:?}");
    }
    let lines = doc.descendants().filter(|n| n.has_tag_name("polyline") || n.has_tag_name("path")).count();
    assert!(lines >= 1, "no series drawn");
}

#[test]
fn plots_are_valid_svg_with_their_series() {
    use isac_uav::plot::{convergence_svg, sweep_svg, trajectory_svg};
    let sc = parse_scenario(r#"{"channel":{"model":"los"},"time":{"slots":20},"solver":{"upper_bound":false}}"#).unwrap();
    let r = solve(&sc, &Control::new(60.0), &mut NoObserver, ReportOptions::default());
    let svg = trajectory_svg(&sc, &[("joint", &r)], "UAV trajectory").unwrap();
    assert_valid_svg(&svg, &["joint", "device", "target (Eve)", "start", "end", "UAV trajectory"]);
    let doc = roxmltree::Document::parse(&svg).unwrap();
    let circles = doc.descendants().filter(|n| n.has_tag_name("circle")).count();
    assert!(circles >= 20, "one marker per slot expected, got {circles}");
    let svg = convergence_svg(&[("joint", &r.convergence)], "Convergence").unwrap();
    assert_valid_svg(&svg, &["joint", "outer iteration"]);
    let sweep = run("sensing.min_rate_bps_hz", vec![json!(5), json!(15), json!(40)], vec![Algorithm::Joint]);
    let svg = sweep_svg(&sweep, "avg_secrecy_rate_bps_hz").unwrap();
    assert_valid_svg(&svg, &["joint", "infeasible"]);
    assert!(sweep_svg(&sweep, "nonsense").is_err());
    let words = run("channel.model", vec![json!("los"), json!("rician")], vec![Algorithm::Straight]);
    assert!(sweep_svg(&words, "avg_secrecy_rate_bps_hz").unwrap_err().contains("non-numeric"));
}
