//! The static SVG plots as a reader meets them (issue 11): distinct series colours, distinct
//! tick labels on a flat curve, whole iterations, the last trajectory leg, units on every axis,
//! a "no data" note instead of empty axes.

use std::collections::HashSet;

use isac_uav::model::{paper_preset, parse_scenario};
use isac_uav::plot::{beam_pattern_svg, convergence_svg, pattern_angles, per_slot_secrecy_svg, stream_power_svg, sweep_svg, trajectory_svg};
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

// ---- The sensing stream's plots (MODEL.md §10) ---------------------------------------------

/// `#RRGGBB` of palette entry `i` as plotters writes it.
const PALETTE_HEX: [&str; 4] = ["#0072B2", "#D55E00", "#009E73", "#CC79A7"];

/// Point counts of the polylines drawn in `colour` (the legend's sample line included).
fn polyline_points(svg: &str, colour: &str) -> Vec<usize> {
    let doc = roxmltree::Document::parse(svg).unwrap();
    doc.descendants()
        .filter(|n| n.has_tag_name("polyline") && n.attribute("stroke") == Some(colour))
        .map(|n| n.attribute("points").unwrap().split_whitespace().count())
        .collect()
}

fn circles(svg: &str, colour: &str) -> usize {
    let doc = roxmltree::Document::parse(svg).unwrap();
    doc.descendants().filter(|n| n.has_tag_name("circle") && n.attribute("fill") == Some(colour)).count()
}

fn solve_json(json: &str) -> (isac_uav::model::Scenario, isac_uav::solver::SolveResult) {
    let sc = parse_scenario(json).unwrap();
    let r = solver::solve(&sc, &Control::new(60.0), &mut solver::NoObserver, ReportOptions::default());
    (sc, r)
}

const STREAM: &str = r#"{"channel":{"model":"los"},"time":{"slots":10},"uav":{"sensing_stream":true},"sensing":{"min_rate_bps_hz":15},"solver":{"upper_bound":false}}"#;

#[test]
fn per_slot_secrecy_draws_the_capacity_beside_the_rate() {
    for json in [STREAM, r#"{"channel":{"model":"los"},"time":{"slots":10},"solver":{"upper_bound":false}}"#] {
        let (_, r) = solve_json(json);
        let svg = per_slot_secrecy_svg(&r, "per slot").unwrap();
        let t = texts(&svg);
        assert!(t.iter().any(|s| s == "secrecy rate") && t.iter().any(|s| s == "secrecy capacity"), "{t:?}");
        assert!(t.iter().any(|s| s == "slot (index)") && t.iter().any(|s| s == "secrecy (bps/Hz)"), "{t:?}");
        // One point per slot on each line (the legend's sample is a 2-point line).
        assert_eq!(polyline_points(&svg, PALETTE_HEX[0]).into_iter().max(), Some(10), "secrecy rate");
        assert_eq!(circles(&svg, PALETTE_HEX[0]), 10);
        assert_eq!(polyline_points(&svg, PALETTE_HEX[1]).into_iter().max(), Some(10), "secrecy capacity");
        // The rate never exceeds the capacity (fact 12).
        let c = r.metrics.per_slot.secrecy_capacity_bps_hz.as_ref().unwrap();
        assert!(r.metrics.per_slot.secrecy_rate_bps_hz.iter().zip(c).all(|(r, c)| *r <= c + 1e-9));
    }
}

#[test]
fn per_slot_secrecy_with_devices_has_a_pair_per_device() {
    let (_, r) = solve_json(
        r#"{"channel":{"model":"los"},"time":{"slots":8},"uav":{"sensing_stream":true},"devices":[{"position_m":[10,20]},{"position_m":[25,5]}],"solver":{"upper_bound":false}}"#,
    );
    let t = texts(&per_slot_secrecy_svg(&r, "devices").unwrap());
    for label in ["d1 rate", "d1 capacity", "d2 rate", "d2 capacity"] {
        assert!(t.iter().any(|s| s == label), "{label} missing: {t:?}");
    }
    let t = texts(&stream_power_svg(&r, "devices").unwrap());
    for label in ["d1 total tx power", "d1 stream power", "d2 total tx power", "d2 stream power"] {
        assert!(t.iter().any(|s| s == label), "{label} missing: {t:?}");
    }
}

#[test]
fn stream_power_has_a_point_per_slot_and_needs_the_stream() {
    let (_, r) = solve_json(STREAM);
    let svg = stream_power_svg(&r, "power").unwrap();
    let t = texts(&svg);
    assert!(t.iter().any(|s| s == "total tx power") && t.iter().any(|s| s == "stream power"), "{t:?}");
    assert!(t.iter().any(|s| s == "power (dBm)"), "{t:?}");
    assert_eq!(circles(&svg, PALETTE_HEX[0]), 10, "total power: every slot");
    let zero = r.metrics.per_slot.sensing_stream_power_dbm.as_ref().unwrap().iter().filter(|p| p.is_none()).count();
    assert_eq!(circles(&svg, PALETTE_HEX[1]) + zero, 10, "stream power: every slot with R ≠ 0");
    assert_eq!(t.iter().any(|s| s == "no stream (R = 0)"), zero > 0);
    let (_, single) = solve_json(r#"{"channel":{"model":"los"},"time":{"slots":10},"solver":{"upper_bound":false}}"#);
    assert!(stream_power_svg(&single, "power").unwrap_err().contains("no sensing stream"));
}

#[test]
fn beam_pattern_draws_both_streams_over_the_angle_with_the_directions() {
    let (sc, r) = solve_json(STREAM);
    let slot = 5;
    let svg = beam_pattern_svg(&sc, &r, slot, "beams").unwrap();
    let t = texts(&svg);
    assert!(t.iter().any(|s| s.contains("slot 5 of 10")), "{t:?}");
    assert!(t.iter().any(|s| s == "info beam w"), "{t:?}");
    let n = pattern_angles(sc.uav.tx_antennas);
    assert_eq!(n, 721);
    assert_eq!(polyline_points(&svg, PALETTE_HEX[0]).into_iter().max(), Some(n), "w over every angle");
    let streams = match r.sensing_streams.as_ref().unwrap() {
        isac_uav::solver::SensingStreams::PerSlot(v) => &v[slot - 1],
        _ => unreachable!(),
    };
    if streams.is_empty() {
        assert!(t.iter().any(|s| s == "stream: R = 0"), "{t:?}");
    } else {
        assert!(t.iter().any(|s| s == "stream R"), "{t:?}");
        assert_eq!(polyline_points(&svg, PALETTE_HEX[1]).into_iter().max(), Some(n), "R over every angle");
    }
    // The directions, from the scenario and the trajectory (MODEL.md §1's direction cosine).
    let q = r.trajectory_m[slot - 1];
    let angle = |p: [f64; 2]| {
        let d = ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + r.altitude_m.powi(2)).sqrt();
        ((p[0] - q[0]) / d).acos().to_degrees()
    };
    let device = format!("device {:.1}°", angle(sc.device.as_ref().unwrap().at(slot - 1)));
    let target = format!("target {:.1}°", angle(sc.target.at(slot - 1)));
    assert!(t.contains(&device) && t.contains(&target), "{device}, {target}: {t:?}");
    // Each direction is a vertical line (two points at the same x) in its colour.
    let doc = roxmltree::Document::parse(&svg).unwrap();
    let verticals = doc
        .descendants()
        .filter(|n| n.has_tag_name("polyline") && matches!(n.attribute("stroke"), Some("#008000") | Some("#C80000")))
        .filter(|n| {
            let xs: Vec<&str> = n.attribute("points").unwrap().split_whitespace().map(|p| p.split(',').next().unwrap()).collect();
            xs.len() == 2 && xs[0] == xs[1]
        })
        .count();
    assert_eq!(verticals, 2, "device and target lines");
    assert!(beam_pattern_svg(&sc, &r, 0, "beams").unwrap_err().contains("does not exist"));
    assert!(beam_pattern_svg(&sc, &r, 11, "beams").unwrap_err().contains("1..=10"));
    // One stream: no stream curve.
    let (sc1, r1) = solve_json(r#"{"channel":{"model":"los"},"time":{"slots":10},"solver":{"upper_bound":false}}"#);
    let t = texts(&beam_pattern_svg(&sc1, &r1, 5, "beams").unwrap());
    assert!(t.iter().any(|s| s == "info beam w") && !t.iter().any(|s| s.starts_with("stream")), "{t:?}");
}

#[test]
fn beam_pattern_of_a_steered_beam_peaks_at_its_angle() {
    // The pattern itself against a hand computation: a beam steered at c₀ has its peak there.
    let sc = parse_scenario(r#"{"channel":{"model":"los"},"time":{"slots":2},"uav":{"tx_antennas":8}}"#).unwrap();
    let c0 = 60f64.to_radians().cos();
    let w: Vec<[f64; 2]> = (0..8).map(|n| {
        let phi = std::f64::consts::PI * n as f64 * c0;
        [0.1 * phi.cos(), 0.1 * phi.sin()]
    }).collect();
    let mut r = solve_json(r#"{"channel":{"model":"los"},"time":{"slots":2},"uav":{"tx_antennas":8},"solver":{"upper_bound":false}}"#).1;
    r.transmit_beamformers = isac_uav::solver::TransmitBeamformers::PerSlot(vec![w.clone(), w]);
    let svg = beam_pattern_svg(&sc, &r, 1, "steered").unwrap();
    let doc = roxmltree::Document::parse(&svg).unwrap();
    let curve: Vec<(f64, f64)> = doc
        .descendants()
        .filter(|n| n.has_tag_name("polyline") && n.attribute("stroke") == Some(PALETTE_HEX[0]))
        .map(|n| n.attribute("points").unwrap().split_whitespace().map(|p| {
            let mut it = p.split(',').map(|v| v.parse::<f64>().unwrap());
            (it.next().unwrap(), it.next().unwrap())
        }).collect::<Vec<_>>())
        .max_by_key(|v| v.len())
        .unwrap();
    // SVG y grows downwards: the peak is the smallest y; x maps 0..180° linearly onto the axis.
    let (x_lo, x_hi) = (curve[0].0, curve[curve.len() - 1].0);
    let peak = curve.iter().min_by(|a, b| a.1.total_cmp(&b.1)).unwrap();
    let theta = 180.0 * (peak.0 - x_lo) / (x_hi - x_lo);
    assert!((theta - 60.0).abs() < 1.5, "peak at {theta}°");
}
