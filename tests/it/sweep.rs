//! Sweeps and plots: validation with paths, physical trends, CSV, CLI agreement, valid SVG.

use std::process::Command;

use isac_uav::model::{parse_scenario, Algorithm};
use isac_uav::solver::{solve, Control, NoObserver, ReportOptions, SolveResult, Status};
use isac_uav::sweep::{plan, run_offline, to_csv, SweepPoint, SweepRequest, SweepResult};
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

/// The single solve that `p`, a point of a sweep over `uav.<uav_key>` on [`request`]'s base,
/// stands for.
fn single_solve(uav_key: &str, p: &SweepPoint) -> SolveResult {
    let sc = parse_scenario(
        &json!({"channel": {"model": "los"}, "time": {"slots": 20}, "uav": {uav_key: p.value},
                "solver": {"upper_bound": false, "algorithm": p.algorithm}})
        .to_string(),
    )
    .unwrap();
    solve(&sc, &Control::new(60.0), &mut NoObserver, ReportOptions::default())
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
        let r = single_solve("tx_power_dbm", p);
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

// ---- Monte Carlo over channel draws (issue 9) --------------------------------------------

use isac_uav::sweep::{aggregate, student_t_975, SeedRun};

fn seed_run(seed: u64, status: Status, secrecy: f64, bound: Option<f64>) -> SeedRun {
    SeedRun { seed, status, objective_bps_hz: Some(secrecy), min_device_secrecy_rate_bps_hz: None, avg_secrecy_rate_bps_hz: secrecy, min_sensing_rate_bps_hz: 5.0 + secrecy, upper_bound_bps_hz: bound, avg_secrecy_capacity_bps_hz: None, iterations: seed as usize, solve_ms: 10.0 * seed as f64 }
}

/// The aggregation against a hand computation: seeds 1..=5 with secrecy 1, 2, 3, 4 and one
/// infeasible draw (excluded from the statistics but listed): mean 2.5, sample std √(5/3),
/// 95% half-width t₀.₉₇₅,₃ · √(5/3)/2 with t₀.₉₇₅,₃ = 3.182446305.
#[test]
fn monte_carlo_aggregation_matches_a_hand_computation() {
    let runs = vec![
        seed_run(1, Status::Converged, 1.0, Some(2.0)),
        seed_run(2, Status::Converged, 2.0, Some(3.0)),
        seed_run(3, Status::Infeasible, 0.5, None),
        seed_run(4, Status::MaxIterations, 3.0, Some(4.0)),
        seed_run(5, Status::Converged, 4.0, Some(5.0)),
    ];
    let p = aggregate(json!(7), Algorithm::Joint, &runs);
    let st = p.statistics.as_ref().expect("statistics with 5 runs");
    assert_eq!(st.realizations, 5);
    assert_eq!(st.counted, 4);
    assert_eq!(st.seeds, vec![1, 2, 3, 4, 5]);
    assert_eq!(st.statuses[2], Status::Infeasible);
    assert_eq!(p.status, Status::MaxIterations, "least favourable counted status");
    let std = (5.0f64 / 3.0).sqrt();
    assert!((p.avg_secrecy_rate_bps_hz - 2.5).abs() < 1e-15);
    assert!((st.avg_secrecy_rate_bps_hz.std.unwrap() - std).abs() < 1e-12);
    assert!((st.avg_secrecy_rate_bps_hz.ci95.unwrap() - 3.182446305 * std / 2.0).abs() < 1e-9);
    assert_eq!(st.avg_secrecy_rate_bps_hz.values, vec![1.0, 2.0, 0.5, 3.0, 4.0]);
    assert!((p.min_sensing_rate_bps_hz - 7.5).abs() < 1e-12);
    assert!((p.upper_bound_bps_hz.unwrap() - 3.5).abs() < 1e-12, "bound mean over counted seeds");
    assert_eq!(p.iterations, 3, "mean of 1, 2, 4, 5 iterations is 3");
    assert!((p.solve_ms - 30.0).abs() < 1e-12);
    // JSON: the scalar fields stay, the statistics sit beside them.
    let v = serde_json::to_value(&p).unwrap();
    assert_eq!(v["avg_secrecy_rate_bps_hz"], json!(2.5));
    assert_eq!(v["statistics"]["avg_secrecy_rate_bps_hz"]["values"].as_array().unwrap().len(), 5);
    // One run: exactly the single-solve point, no statistics.
    let one = aggregate(json!(7), Algorithm::Joint, &runs[..1]);
    assert!(one.statistics.is_none());
    assert_eq!(one.avg_secrecy_rate_bps_hz, 1.0);
    assert!(serde_json::to_value(&one).unwrap().get("statistics").is_none());
    // Every draw infeasible: the point is infeasible and the statistics cover all draws.
    let bad = aggregate(json!(7), Algorithm::Joint, &[seed_run(1, Status::Infeasible, 1.0, None), seed_run(2, Status::Infeasible, 3.0, None)]);
    assert_eq!(bad.status, Status::Infeasible);
    assert_eq!(bad.statistics.as_ref().unwrap().counted, 2);
    assert_eq!(bad.avg_secrecy_rate_bps_hz, 2.0);
}

/// Student-t quantiles: the table and the expansion beyond it against published values.
#[test]
fn student_t_quantiles_match_published_values() {
    for (dof, t) in [(1, 12.706204736), (3, 3.182446305), (30, 2.042272456), (31, 2.039513446), (40, 2.021075390), (100, 1.983971519), (1000, 1.962339081)] {
        assert!((student_t_975(dof) - t).abs() < 2e-9, "dof {dof}: {} vs {t}", student_t_975(dof));
    }
}

/// A Monte Carlo sweep runs seeds `channel.seed + 0..N`; its per-seed values equal single solves
/// with those seeds, and its mean is theirs. `realizations` is validated with its path.
#[test]
fn monte_carlo_sweep_runs_consecutive_seeds() {
    let mut req = request("sensing.min_rate_bps_hz", vec![json!(5)], vec![Algorithm::Joint]);
    req.base = json!({"time": {"slots": 10}, "channel": {"seed": 40}, "solver": {"upper_bound": false}});
    req.realizations = 3;
    let result = run_offline(&plan(&req).expect("valid"), 2);
    let p = &result.points[0];
    let st = p.statistics.as_ref().expect("three draws");
    assert_eq!(st.seeds, vec![40, 41, 42]);
    let mut sum = 0.0;
    for (i, seed) in [40u64, 41, 42].iter().enumerate() {
        let sc = parse_scenario(&format!(r#"{{"time":{{"slots":10}},"channel":{{"seed":{seed}}},"sensing":{{"min_rate_bps_hz":5}},"solver":{{"upper_bound":false}}}}"#)).unwrap();
        let r = solve(&sc, &Control::new(60.0), &mut NoObserver, ReportOptions::default());
        assert_eq!(st.avg_secrecy_rate_bps_hz.values[i], r.metrics.avg_secrecy_rate_bps_hz, "seed {seed}");
        sum += r.metrics.avg_secrecy_rate_bps_hz;
    }
    assert!((p.avg_secrecy_rate_bps_hz - sum / 3.0).abs() < 1e-12);
    assert!(st.avg_secrecy_rate_bps_hz.std.unwrap() > 0.0, "different draws differ");
    let csv = to_csv(&result);
    assert!(csv.lines().nth(1).unwrap().contains(",3,"), "{csv}");
    for bad in [0, 1001] {
        req.realizations = bad;
        let errs = plan(&req).unwrap_err();
        assert_eq!(errs[0].path, "realizations", "{errs:?}");
    }
    let parsed: SweepRequest = serde_json::from_value(json!({"parameter": "uav.tx_power_dbm", "values": [30]})).unwrap();
    assert_eq!(parsed.realizations, 1, "default");
}

/// Monte Carlo sweep plots carry error bars (one vertical bar and two caps per point).
#[test]
fn monte_carlo_plot_has_error_bars() {
    let mut req = request("uav.tx_power_dbm", vec![json!(30), json!(33)], vec![Algorithm::Joint]);
    req.base = json!({"time": {"slots": 8}, "solver": {"upper_bound": false}});
    req.realizations = 4;
    let result = run_offline(&plan(&req).expect("valid"), 2);
    let svg = isac_uav::plot::sweep_svg(&result, "avg_secrecy_rate_bps_hz").unwrap();
    let single = {
        req.realizations = 1;
        isac_uav::plot::sweep_svg(&run_offline(&plan(&req).unwrap(), 2), "avg_secrecy_rate_bps_hz").unwrap()
    };
    let paths = |s: &str| s.matches("<polyline").count() + s.matches("<path").count() + s.matches("<line").count();
    assert!(paths(&svg) >= paths(&single) + 6, "{} vs {}", paths(&svg), paths(&single));
}

// ---- The sensing stream through a sweep (MODEL.md §10) ------------------------------------

#[test]
fn boolean_stream_sweep_leaves_mrt_out_where_it_is_refused() {
    // All five algorithms (the default): mrt runs without the stream and is left out with it.
    let req = request("uav.sensing_stream", vec![json!(false), json!(true)], isac_uav::sweep::all_algorithms());
    let plan = plan(&req).expect("valid sweep");
    assert_eq!(plan.points.len(), 5 + 4);
    assert_eq!(plan.skipped.len(), 1, "{:?}", plan.skipped);
    assert_eq!((plan.skipped[0].0, plan.skipped[0].1), (1, Algorithm::Mrt));
    assert!(plan.skipped[0].2.contains("sensing_stream"), "{:?}", plan.skipped);
    assert!(plan.points.iter().all(|p| p.value_index == usize::from(p.value == json!(true))));
    assert!(plan.points.iter().all(|p| p.scenario.uav.sensing_stream == (p.value == json!(true))));
    // A sweep where nothing runs at a value is an error with the value's path.
    let errs = plan_err(request("uav.sensing_stream", vec![json!(false), json!(true)], vec![Algorithm::Mrt]));
    assert_eq!(errs[0].path, "values[1]", "{errs:?}");
    assert!(errs[0].message.contains("solver.algorithm") && errs[0].message.contains("mrt"), "{errs:?}");
    // A string is not a boolean.
    let errs = plan_err(request("uav.sensing_stream", vec![json!("true")], vec![Algorithm::Joint]));
    assert_eq!(errs[0].path, "values[0]");
    assert!(errs[0].message.contains("expected a boolean"), "{errs:?}");
}

fn plan_err(req: SweepRequest) -> Vec<isac_uav::model::FieldError> {
    plan(&req).unwrap_err()
}

#[test]
fn stream_sweep_reports_the_capacity_in_json_and_csv() {
    let result = run("uav.sensing_stream", vec![json!(false), json!(true)], vec![Algorithm::Joint, Algorithm::Hover]);
    assert_eq!(result.points.len(), 4);
    for p in &result.points {
        assert_ne!(p.status, Status::Infeasible);
        let c = p.avg_secrecy_capacity_bps_hz.expect("one device: the capacity");
        assert!(p.avg_secrecy_rate_bps_hz <= c + 1e-9, "{p:?}");
        // The point is the single solve's.
        let r = single_solve("sensing_stream", p);
        assert_eq!(r.metrics.avg_secrecy_rate_bps_hz, p.avg_secrecy_rate_bps_hz);
        let caps = r.metrics.per_slot.secrecy_capacity_bps_hz.unwrap();
        assert!((caps.iter().sum::<f64>() / caps.len() as f64 - c).abs() < 1e-12);
    }
    // With the stream never below without it (R = 0 is a choice).
    for a in [Algorithm::Joint, Algorithm::Hover] {
        let v = |on: bool| result.points.iter().find(|p| p.algorithm == a && p.value == json!(on)).unwrap().avg_secrecy_rate_bps_hz;
        assert!(v(true) >= v(false) - 1e-9, "{a:?}: {} < {}", v(true), v(false));
    }
    let csv = to_csv(&result);
    let lines: Vec<&str> = csv.lines().collect();
    let header: Vec<&str> = lines[0].split(',').collect();
    assert_eq!(header.last(), Some(&"avg_secrecy_capacity_bps_hz"));
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    assert_eq!(lines.len(), 5);
    for (line, p) in lines[1..].iter().zip(&result.points) {
        let cells: Vec<&str> = line.split(',').collect();
        assert_eq!(cells.len(), header.len(), "{line}");
        assert_eq!(cells[col("value")], p.value.to_string());
        assert_eq!(cells[col("avg_secrecy_capacity_bps_hz")].parse::<f64>().unwrap(), p.avg_secrecy_capacity_bps_hz.unwrap());
    }
    assert!(lines[3].starts_with("uav.sensing_stream,true,joint,converged,"), "{csv}");
    // JSON round trip, and a plot over the boolean axis.
    let back: SweepResult = serde_json::from_str(&serde_json::to_string(&result).unwrap()).unwrap();
    assert_eq!(back, result);
    let svg = isac_uav::plot::sweep_svg(&result, "avg_secrecy_rate_bps_hz").unwrap();
    assert_valid_svg(&svg, &["joint", "hover", "false", "true", "uav.sensing_stream"]);
    let svg = isac_uav::plot::sweep_svg(&result, "avg_secrecy_capacity_bps_hz").unwrap();
    assert_valid_svg(&svg, &["avg_secrecy_capacity_bps_hz (bps/Hz)"]);
}

#[test]
fn monte_carlo_stream_sweep_over_gamma_aggregates_the_capacity() {
    let mut req = request("sensing.min_rate_bps_hz", vec![json!(5), json!(15)], vec![Algorithm::Joint]);
    req.base = json!({"time": {"slots": 6}, "uav": {"sensing_stream": true}, "solver": {"upper_bound": false}});
    req.realizations = 3;
    let result = run_offline(&plan(&req).unwrap(), 2);
    for p in &result.points {
        let st = p.statistics.as_ref().unwrap();
        let caps = st.avg_secrecy_capacity_bps_hz.as_ref().expect("every seed has the capacity");
        assert_eq!(caps.values.len(), 3);
        assert!((caps.mean - p.avg_secrecy_capacity_bps_hz.unwrap()).abs() < 1e-12);
        for (c, r) in caps.values.iter().zip(&st.avg_secrecy_rate_bps_hz.values) {
            assert!(r <= &(c + 1e-9), "{r} > {c}");
        }
    }
}

#[test]
fn cli_sweeps_the_stream_with_every_algorithm() {
    let dir = std::env::temp_dir().join(format!("isac-sweep-stream-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let base = dir.join("base.json");
    std::fs::write(&base, r#"{"channel":{"model":"los"},"time":{"slots":8},"solver":{"upper_bound":false}}"#).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_isac-uav"))
        .args(["sweep", "--base", base.to_str().unwrap(), "--param", "uav.sensing_stream", "--values", "false,true", "--csv"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("note: uav.sensing_stream = true: mrt left out"), "{err}");
    let csv = String::from_utf8(out.stdout).unwrap();
    assert_eq!(csv.lines().count(), 1 + 5 + 4, "{csv}");
    assert!(csv.lines().any(|l| l.starts_with("uav.sensing_stream,false,mrt,")), "{csv}");
    assert!(!csv.lines().any(|l| l.starts_with("uav.sensing_stream,true,mrt,")), "{csv}");
    std::fs::remove_dir_all(&dir).ok();
}
