//! The static SVG plots as a reader meets them (issue 11): distinct series colours, distinct
//! tick labels on a flat curve, whole iterations, the last trajectory leg, units on every axis,
//! a "no data" note instead of empty axes.

use std::collections::HashSet;

use isac_uav::model::{paper_preset, parse_scenario};
use isac_uav::plot::{convergence_svg, sweep_svg, trajectory_svg};
use isac_uav::solver::{self, Control, IterationRecord, ReportOptions};
use isac_uav::sweep::{SweepPoint, SweepResult};

fn texts(svg: &str) -> Vec<String> {
    let doc = roxmltree::Document::parse(svg).expect("well-formed SVG");
    doc.descendants().filter(|n| n.has_tag_name("text")).map(|n| n.text().unwrap_or("").trim().to_string()).collect()
}

fn line_colours(svg: &str) -> Vec<String> {
    let doc = roxmltree::Document::parse(svg).unwrap();
    doc.descendants()
        .filter(|n| n.has_tag_name("polyline"))
        .filter_map(|n| n.attribute("stroke").map(str::to_string))
        .collect()
}

#[test]
fn eight_series_get_eight_colours() {
    let histories: Vec<(String, Vec<IterationRecord>)> = (0..8)
        .map(|i| {
            let h = (0..5)
                .map(|k| IterationRecord { iteration: k, objective_bps_hz: 10.0 + i as f64 + k as f64 * 0.1, elapsed_ms: k as f64 })
                .collect();
            (format!("series {i}"), h)
        })
        .collect();
    let series: Vec<(&str, &[IterationRecord])> = histories.iter().map(|(l, h)| (l.as_str(), h.as_slice())).collect();
    let svg = convergence_svg(&series, "eight").unwrap();
    let colours: HashSet<String> = line_colours(&svg).into_iter().collect();
    assert!(colours.len() >= 8, "{colours:?}");
    // The legend sits right of the plot area (the SVG is 960 wide, the legend column 190).
    let doc = roxmltree::Document::parse(&svg).unwrap();
    let legend_x: Vec<f64> = doc
        .descendants()
        .filter(|n| n.has_tag_name("text") && n.text().is_some_and(|t| t.trim().starts_with("series ")))
        .map(|n| n.attribute("x").unwrap().parse().unwrap())
        .collect();
    assert_eq!(legend_x.len(), 8);
    assert!(legend_x.iter().all(|&x| x >= 770.0), "legend inside the plot: {legend_x:?}");
}

#[test]
fn flat_convergence_has_distinct_ticks_and_whole_iterations() {
    let h: Vec<IterationRecord> = (0..4)
        .map(|k| IterationRecord { iteration: k, objective_bps_hz: 16.44150 + 2e-5 * (k as f64 / 3.0), elapsed_ms: 1.0 })
        .collect();
    let svg = convergence_svg(&[("joint", &h)], "flat").unwrap();
    let t = texts(&svg);
    let y_ticks: Vec<&String> = t.iter().filter(|s| s.starts_with("16.44")).collect();
    assert!(y_ticks.len() >= 3, "{t:?}");
    let distinct: HashSet<&&String> = y_ticks.iter().collect();
    assert_eq!(distinct.len(), y_ticks.len(), "repeated tick labels: {y_ticks:?}");
    assert!(t.iter().any(|s| s == "3") && !t.iter().any(|s| s == "1.0" || s == "3.0"), "{t:?}");
    assert!(t.iter().any(|s| s == "outer iteration (count)"));
}

#[test]
fn trajectory_draws_the_last_leg_and_units() {
    let sc = parse_scenario(r#"{"channel":{"model":"los"},"time":{"slots":10},"solver":{"upper_bound":false}}"#).unwrap();
    let r = solver::solve(&sc, &Control::new(30.0), &mut solver::NoObserver, ReportOptions::default());
    let svg = trajectory_svg(&sc, &[("joint", &r)], "t").unwrap();
    let doc = roxmltree::Document::parse(&svg).unwrap();
    let n = doc
        .descendants()
        .filter(|n| n.has_tag_name("polyline"))
        .filter_map(|n| n.attribute("points"))
        .map(|p| p.split_whitespace().count())
        .max()
        .unwrap();
    assert_eq!(n, 11, "S points and the end point");
    let t = texts(&svg);
    assert!(t.iter().any(|s| s == "x (m)") && t.iter().any(|s| s == "y (m)"));
    let _ = paper_preset();
}

#[test]
fn sweep_axes_have_units_and_missing_metrics_say_so() {
    let point = |v: f64, alg: &str| SweepPoint {
        statistics: None,
        value: serde_json::json!(v),
        algorithm: serde_json::from_value(serde_json::json!(alg)).unwrap(),
        status: isac_uav::solver::Status::Converged,
        objective_bps_hz: 10.0 - v / 10.0,
        avg_secrecy_rate_bps_hz: 10.0 - v / 10.0,
        min_device_secrecy_rate_bps_hz: None,
        min_sensing_rate_bps_hz: v,
        upper_bound_bps_hz: None,
        avg_secrecy_capacity_bps_hz: None,
        iterations: 5,
        solve_ms: 3.0,
    };
    let sweep = SweepResult {
        parameter: "sensing.min_rate_bps_hz".into(),
        points: vec![point(5.0, "joint"), point(10.0, "joint"), point(5.0, "straight"), point(10.0, "straight")],
    };
    let t = texts(&sweep_svg(&sweep, "avg_secrecy_rate_bps_hz").unwrap());
    assert!(t.iter().any(|s| s == "sensing.min_rate_bps_hz (bps/Hz)"), "{t:?}");
    assert!(t.iter().any(|s| s == "avg_secrecy_rate_bps_hz (bps/Hz)"), "{t:?}");
    let t = texts(&sweep_svg(&sweep, "upper_bound_bps_hz").unwrap());
    assert!(t.iter().any(|s| s.starts_with("no data")), "{t:?}");
    let t = texts(&sweep_svg(&sweep, "iterations").unwrap());
    assert!(t.iter().any(|s| s == "iterations (count)"), "{t:?}");
}
