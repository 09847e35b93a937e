//! Robust design (MODEL.md §9, issue 15): the target known only within a disc, and passive
//! eavesdroppers. Every reported beam is checked here independently of the solver's own disc
//! search: a dense polar grid of every disc (radial step r/12, angle 5°) evaluated with the
//! channel model of §1 (`ChannelField::listener_channel`, pinned by the fixtures), seeded random
//! true positions, a brute-force beam search with two antennas, and the relaxation's bound.

use isac_uav::channel::{CVec, ChannelField, C64};
use isac_uav::model::{parse_scenario, Point2, System};
use isac_uav::solver::slot::BeamRule;
use isac_uav::solver::robust::arc;
use isac_uav::solver::{self, BeamBounds, Control, NoObserver, ReportOptions, SolveResult, Status, TransmitBeamformers};
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{json, Value};

use crate::helpers::scenario_errors as errors;

fn solve_value(v: &Value) -> SolveResult {
    let sc = parse_scenario(&v.to_string()).unwrap_or_else(|e| panic!("{v}: {e:?}"));
    // A generous deadline: these cases test what a design guarantees, not how fast it comes
    // (the timings are `bench`'s), and the suite shares two cores.
    solver::solve(&sc, &Control::new(900.0).with_threads(2), &mut NoObserver, ReportOptions::default())
}

/// A short LoS case: 12 slots, the UAV passing the target's estimate.
fn small(extra: Value) -> Value {
    let mut base = json!({"channel": {"model": "los"}, "time": {"slots": 12, "slot_duration_s": 2.5}});
    merge(&mut base, extra);
    base
}

fn merge(base: &mut Value, extra: Value) {
    match (base, extra) {
        (Value::Object(b), Value::Object(e)) => {
            for (k, v) in e {
                match b.get_mut(&k) {
                    Some(slot) if slot.is_object() && v.is_object() => merge(slot, v),
                    _ => {
                        b.insert(k, v);
                    }
                }
            }
        }
        (b, e) => *b = e,
    }
}

fn beams(r: &SolveResult) -> Vec<CVec> {
    match &r.transmit_beamformers {
        TransmitBeamformers::PerSlot(b) => b.iter().map(|w| CVec::from_iterator(w.len(), w.iter().map(|p| C64::new(p[0], p[1])))).collect(),
        TransmitBeamformers::PerSubSlot(_) => panic!("one device: one beam per slot"),
    }
}

fn slot_bounds(r: &SolveResult) -> Vec<Option<f64>> {
    match r.beam_bounds_bps_hz.as_ref().expect("a robust result has beam bounds") {
        BeamBounds::PerSlot(b) => b.clone(),
        BeamBounds::PerSubSlot(_) => panic!("one device: one bound per slot"),
    }
}

/// Points of the disc of radius `r` around `c`: radial step r/12 and 5° (72 angles).
fn polar_grid(c: Point2, r: f64) -> Vec<Point2> {
    polar_grid_of(c, r, 12, 72)
}

fn polar_grid_of(c: Point2, r: f64, rings: usize, angles: usize) -> Vec<Point2> {
    let mut pts = vec![c];
    if r > 0.0 {
        for i in 1..=rings {
            let rho = r * i as f64 / rings as f64;
            for k in 0..angles {
                let t = std::f64::consts::TAU * k as f64 / angles as f64;
                pts.push([c[0] + rho * t.cos(), c[1] + rho * t.sin()]);
            }
        }
    }
    pts
}

/// `log2(1 + SNR)` of listener `e` at ground point `p`, and whether the UT's echo from `p`
/// (MRC toward `p`) meets Γ there, for beam `w` with the UAV at `q` in slot `s`.
struct Listen<'a> {
    field: ChannelField<'a>,
}

impl Listen<'_> {
    fn eve_rate(&self, e: usize, s: usize, q: Point2, p: Point2, w: &CVec) -> f64 {
        let (h, d) = self.field.listener_channel(e, s, q, p);
        (self.field.listener_snr_per_gain(e, d) * h.dotc(w).norm_sqr()).log2_1p()
    }
    /// `|h(p)ᴴw|² / c(p)`: at least 1 where sensing holds.
    fn sensing_margin(&self, s: usize, q: Point2, p: Point2, w: &CVec) -> f64 {
        let (h, d) = self.field.listener_channel(0, s, q, p);
        let hr = self.field.echo_channel(s, q, p);
        let cos = isac_uav::channel::geometry(q, p, self.field.sys.altitude_m).1;
        h.dotc(w).norm_sqr() / self.field.sensing_threshold(d, cos, hr.norm_squared())
    }
    fn device_rate(&self, s: usize, q: Point2, w: &CVec) -> f64 {
        let ch = self.field.at(s, q);
        (ch.a * ch.h_d.dotc(w).norm_sqr()).log2_1p()
    }
}

trait Log2OnePlus {
    fn log2_1p(self) -> f64;
}
impl Log2OnePlus for f64 {
    fn log2_1p(self) -> f64 {
        self.ln_1p() / std::f64::consts::LN_2
    }
}

/// Every slot on the dense grid: sensing holds to 1e-6, no Eve rate exceeds the reported worst
/// case, the reported per-slot values are the beam's, and the bound is at least the secrecy.
fn verify_on_grid(text: &Value, r: &SolveResult) {
    let sc = parse_scenario(&text.to_string()).unwrap();
    let sys = System::new(&sc);
    let listen = Listen { field: ChannelField::new(&sys) };
    let ws = beams(r);
    let per = &r.metrics.per_slot;
    let eve_reported = per.eve_rate_bps_hz.as_ref().expect("eve rates");
    let bounds = slot_bounds(r);
    for (s, (&q, w)) in r.trajectory_m.iter().zip(&ws).enumerate() {
        assert!(w.norm_squared() <= sys.power_w * (1.0 + 1e-9), "slot {s}: power {} above {}", w.norm_squared(), sys.power_w);
        let mut worst_eve: f64 = 0.0;
        for (e, l) in sys.listeners.iter().enumerate() {
            for p in polar_grid(l.position_m[s], l.radius_m) {
                worst_eve = worst_eve.max(listen.eve_rate(e, s, q, p, w));
                if e == 0 {
                    let m = listen.sensing_margin(s, q, p, w);
                    assert!(m >= 1.0 - 1e-6, "slot {s}: sensing margin {m} at {p:?} (estimate {:?}, r {})", l.position_m[s], l.radius_m);
                }
            }
        }
        assert!(worst_eve <= eve_reported[s] * (1.0 + 1e-9) + 1e-12, "slot {s}: grid Eve rate {worst_eve} above the reported {}", eve_reported[s]);
        let secrecy = (listen.device_rate(s, q, w) - eve_reported[s]).max(0.0);
        assert!((secrecy - per.secrecy_rate_bps_hz[s]).abs() < 1e-9, "slot {s}: {secrecy} vs {}", per.secrecy_rate_bps_hz[s]);
        if let Some(b) = bounds[s] {
            assert!(b >= per.secrecy_rate_bps_hz[s] - 1e-9, "slot {s}: bound {b} below the secrecy {}", per.secrecy_rate_bps_hz[s]);
        }
    }
}

/// Several devices: every sub-slot's beam on the dense grid, as one device's slot in
/// [`verify_on_grid`] (sensing, power, Eve rates, the device's values, its bound), plus the
/// schedule's bookkeeping: a device's per-slot secrecy is its fraction times its sub-slot's
/// robust rate, and a slot's is their sum. At `draws` seeded random true positions per
/// (slot, device) the realized secrecy is never below the reported one.
fn verify_devices_on_grid(text: &Value, r: &SolveResult, draws: usize) {
    let sc = parse_scenario(&text.to_string()).unwrap();
    let sys = System::new(&sc);
    let TransmitBeamformers::PerSubSlot(ws) = &r.transmit_beamformers else { panic!("several devices: a beam per sub-slot") };
    let Some(BeamBounds::PerSubSlot(bounds)) = &r.beam_bounds_bps_hz else { panic!("several devices: a bound per sub-slot") };
    let fractions = r.schedule.as_ref().expect("a schedule");
    let per_device = r.metrics.per_device.as_ref().expect("per-device metrics");
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let mut slot_sum = vec![0.0; r.trajectory_m.len()];
    for (k, dm) in per_device.iter().enumerate() {
        let sys_k = sys.for_device(k);
        let listen = Listen { field: ChannelField::new(&sys_k) };
        let per = &dm.per_slot;
        let eve_reported = per.eve_rate_bps_hz.as_ref().expect("eve rates per device");
        let device_reported = per.device_rate_bps_hz.as_ref().expect("device rates per device");
        for (s, &q) in r.trajectory_m.iter().enumerate() {
            let w = CVec::from_iterator(ws[s][k].len(), ws[s][k].iter().map(|p| C64::new(p[0], p[1])));
            assert!(w.norm_squared() <= sys.power_w * (1.0 + 1e-9), "slot {s} device {k}: power {} above {}", w.norm_squared(), sys.power_w);
            let mut worst_eve: f64 = 0.0;
            for (e, l) in sys.listeners.iter().enumerate() {
                for p in polar_grid(l.position_m[s], l.radius_m) {
                    worst_eve = worst_eve.max(listen.eve_rate(e, s, q, p, &w));
                    if e == 0 {
                        let m = listen.sensing_margin(s, q, p, &w);
                        assert!(m >= 1.0 - 1e-6, "slot {s} device {k}: sensing margin {m} at {p:?}");
                    }
                }
            }
            assert!(worst_eve <= eve_reported[s] * (1.0 + 1e-9) + 1e-12, "slot {s} device {k}: grid Eve rate {worst_eve} above {}", eve_reported[s]);
            let device_rate = listen.device_rate(s, q, &w);
            assert!((device_rate - device_reported[s]).abs() < 1e-9, "slot {s} device {k}: device rate {device_rate} vs {}", device_reported[s]);
            let rate = (device_rate - eve_reported[s]).max(0.0);
            let a = fractions[s][k];
            assert!((a * rate - per.secrecy_rate_bps_hz[s]).abs() < 1e-9, "slot {s} device {k}: {a} × {rate} vs {}", per.secrecy_rate_bps_hz[s]);
            slot_sum[s] += per.secrecy_rate_bps_hz[s];
            if let Some(b) = bounds[s][k] {
                assert!(b >= rate - 1e-9, "slot {s} device {k}: bound {b} below the robust rate {rate}");
            }
            for _ in 0..draws {
                let mut eve: f64 = 0.0;
                for (e, l) in sys.listeners.iter().enumerate() {
                    let (rho, t) = (l.radius_m * rng.random::<f64>().sqrt(), rng.random::<f64>() * std::f64::consts::TAU);
                    let c = l.position_m[s];
                    eve = eve.max(listen.eve_rate(e, s, q, [c[0] + rho * t.cos(), c[1] + rho * t.sin()], &w));
                }
                let realized = (device_rate - eve).max(0.0);
                assert!(realized >= rate - 1e-9, "slot {s} device {k}: realized {realized} below the reported {rate}");
            }
        }
    }
    for (s, sum) in slot_sum.iter().enumerate() {
        assert!((sum - r.metrics.per_slot.secrecy_rate_bps_hz[s]).abs() < 1e-9, "slot {s}: the devices' sum {sum} vs {}", r.metrics.per_slot.secrecy_rate_bps_hz[s]);
        assert!((fractions[s].iter().sum::<f64>() - 1.0).abs() < 1e-9, "slot {s}: fractions {:?}", fractions[s]);
    }
}

/// Several devices with a target disc and an eavesdropper, every algorithm and both objectives:
/// each sub-slot verified on the dense grid and at random true positions, the robust objective
/// not above the nominal design's, and each slot's worst point one of its sub-slots'.
#[test]
fn several_devices_robust_designs_hold_on_a_dense_grid_for_every_algorithm() {
    let devices = json!([{"position_m": [12, 22]}, {"position_m": [45, 10], "weight": 2}]);
    for (algorithm, objective) in [("joint", "max_min"), ("joint", "weighted_sum"), ("ao", "max_min"), ("straight", "max_min"), ("mrt", "max_min"), ("hover", "weighted_sum")] {
        let nominal_text = small(json!({"solver": {"algorithm": algorithm}, "devices": devices, "objective": objective}));
        let mut text = nominal_text.clone();
        merge(&mut text, json!({"target": {"uncertainty_m": 1.0}, "eavesdroppers": [{"position_m": [30, 35], "uncertainty_m": 1.5}]}));
        let r = solve_value(&text);
        assert!(matches!(r.status, Status::Converged | Status::MaxIterations), "{algorithm}: {:?}", r.status);
        let info = r.robust.as_ref().expect("robust info");
        assert_eq!((info.eavesdroppers, info.target_uncertainty_m), (1, 1.0));
        assert!(info.exchange_points > 0);
        verify_devices_on_grid(&text, &r, 40);
        let nominal_metrics = r.metrics.nominal.as_ref().expect("nominal metrics");
        assert!(r.metrics.objective_bps_hz <= nominal_metrics.objective_bps_hz + 1e-12, "{algorithm}: worst case above the estimates'");
        if algorithm == "joint" {
            let nominal = solve_value(&nominal_text).metrics.objective_bps_hz;
            assert!(r.metrics.objective_bps_hz <= nominal + 1e-9, "{algorithm} {objective}: robust {} above the nominal design {nominal}", r.metrics.objective_bps_hz);
        }
        let worst = r.metrics.per_slot.worst_eve.as_ref().expect("worst points per slot");
        let per_device = r.metrics.per_device.as_ref().unwrap();
        for (s, w) in worst.iter().enumerate() {
            let of_some_sub_slot = per_device.iter().any(|d| d.per_slot.worst_eve.as_ref().unwrap()[s] == *w);
            assert!(of_some_sub_slot && w.eve <= 1, "slot {s}: {w:?}");
        }
        assert!(r.upper_bound_bps_hz.is_some_and(|u| u >= r.metrics.objective_bps_hz - 1e-9), "{algorithm}: bound {:?}", r.upper_bound_bps_hz);
    }
}

/// A deadline inside the robust solve (0.6 s of the ~1.2 s the LoS 1 m disc takes idle) cuts
/// the ascent or the final fact-9 stage: either way the result is `time_limit`, not
/// `converged` with slots missing their final beam and bound (what a 0.9 s deadline gave under
/// load before: 11 iterations, 44 of 50 bounds missing), and every beam it reports is still
/// robust on the dense grid.
#[test]
fn a_deadline_inside_the_robust_solve_is_a_time_limit() {
    let text = json!({"channel": {"model": "los"}, "target": {"uncertainty_m": 1.0}});
    let sc = parse_scenario(&text.to_string()).unwrap();
    let r = solver::solve(&sc, &Control::new(0.6).with_threads(2), &mut NoObserver, ReportOptions::default());
    assert_eq!(r.status, Status::TimeLimit, "bounds {:?}", r.beam_bounds_bps_hz);
    if r.robust.is_some() {
        verify_on_grid(&text, &r);
    }
}

/// With r = 0 and no eavesdroppers every algorithm, one device and several, is today's design:
/// the explicit fields change nothing, and no robust field appears.
#[test]
fn zero_radius_and_no_eavesdroppers_are_the_nominal_design() {
    let cases = ["joint", "ao", "straight", "mrt", "hover"].map(|a| small(json!({"solver": {"algorithm": a}})));
    let devices = small(json!({"devices": [{"position_m": [10, 20]}, {"position_m": [40, 25], "weight": 2}]}));
    for base in cases.iter().chain(std::iter::once(&devices)) {
        let mut explicit = base.clone();
        merge(&mut explicit, json!({"target": {"uncertainty_m": 0}, "eavesdroppers": []}));
        let (a, b) = (solve_value(base), solve_value(&explicit));
        assert_eq!(a.status, b.status, "{base}");
        assert!((a.metrics.objective_bps_hz - b.metrics.objective_bps_hz).abs() <= 1e-9, "{base}");
        for (p, q) in a.trajectory_m.iter().zip(&b.trajectory_m) {
            assert!((p[0] - q[0]).abs() <= 1e-9 && (p[1] - q[1]).abs() <= 1e-9, "{base}");
        }
        assert!(b.robust.is_none() && b.metrics.nominal.is_none() && b.beam_bounds_bps_hz.is_none(), "{base}");
        assert!(b.metrics.per_slot.worst_eve.is_none(), "{base}");
    }
}

/// A 1 m target disc and a passive eavesdropper with its own disc, every single-device
/// algorithm: each slot verified on the dense grid, and the robust objective not above the
/// nominal design's.
#[test]
fn robust_designs_hold_on_a_dense_grid_for_every_algorithm() {
    let nominal = solve_value(&small(json!({}))).metrics.objective_bps_hz;
    for algorithm in ["joint", "ao", "straight", "mrt", "hover"] {
        let text = small(json!({
            "solver": {"algorithm": algorithm},
            "target": {"uncertainty_m": 1.0},
            "eavesdroppers": [{"position_m": [45, 10], "uncertainty_m": 2.0}]
        }));
        let r = solve_value(&text);
        assert!(matches!(r.status, Status::Converged | Status::MaxIterations), "{algorithm}: {:?}", r.status);
        let info = r.robust.as_ref().expect("robust info");
        assert_eq!(info.eavesdroppers, 1);
        assert_eq!(info.target_uncertainty_m, 1.0);
        assert!(info.exchange_points > 0);
        verify_on_grid(&text, &r);
        let nominal_metrics = r.metrics.nominal.as_ref().expect("nominal metrics");
        assert!(r.metrics.objective_bps_hz <= nominal_metrics.objective_bps_hz + 1e-12, "{algorithm}: worst case above the estimate's");
        if algorithm == "joint" {
            assert!(r.metrics.objective_bps_hz <= nominal + 1e-9, "robust {} above the nominal design {nominal}", r.metrics.objective_bps_hz);
        }
        let worst = r.metrics.per_slot.worst_eve.as_ref().expect("worst Eve points");
        assert_eq!(worst.len(), r.trajectory_m.len());
        assert!(worst.iter().all(|w| w.eve <= 1));
    }
}

/// Random true positions inside every disc (seeded): the realized secrecy of every slot is never
/// below the reported worst case, and sensing holds at every draw.
#[test]
fn realized_secrecy_is_never_below_the_reported_one() {
    let text = small(json!({"channel": {"model": "rician"}, "target": {"uncertainty_m": 2.0}, "eavesdroppers": [{"position_m": [20, 35], "uncertainty_m": 1.0}]}));
    let r = solve_value(&text);
    assert!(matches!(r.status, Status::Converged | Status::MaxIterations), "{:?}", r.status);
    let sc = parse_scenario(&text.to_string()).unwrap();
    let sys = System::new(&sc);
    let listen = Listen { field: ChannelField::new(&sys) };
    let ws = beams(&r);
    let mut rng = ChaCha8Rng::seed_from_u64(15);
    for (s, (&q, w)) in r.trajectory_m.iter().zip(&ws).enumerate() {
        for _ in 0..200 {
            let mut eve: f64 = 0.0;
            for (e, l) in sys.listeners.iter().enumerate() {
                let (rho, t) = (l.radius_m * rng.random::<f64>().sqrt(), rng.random::<f64>() * std::f64::consts::TAU);
                let c = l.position_m[s];
                let p = [c[0] + rho * t.cos(), c[1] + rho * t.sin()];
                eve = eve.max(listen.eve_rate(e, s, q, p, w));
                if e == 0 {
                    assert!(listen.sensing_margin(s, q, p, w) >= 1.0 - 1e-6, "slot {s}: sensing fails at {p:?}");
                }
            }
            let realized = (listen.device_rate(s, q, w) - eve).max(0.0);
            assert!(realized >= r.metrics.per_slot.secrecy_rate_bps_hz[s] - 1e-9, "slot {s}: realized {realized} below {}", r.metrics.per_slot.secrecy_rate_bps_hz[s]);
        }
    }
    verify_on_grid(&text, &r);
}

/// Two antennas: a brute-force search over the beam sphere (power, angle, phase), each beam
/// judged by its worst case on the dense grid, finds nothing better than the reported beam by
/// more than the grid's resolution, and the bound is above both.
#[test]
fn two_antennas_match_a_brute_force_search_over_the_beam_sphere() {
    let text = json!({"channel": {"model": "los"}, "uav": {"tx_antennas": 2}, "time": {"slots": 6, "slot_duration_s": 5}, "target": {"uncertainty_m": 1.5}, "sensing": {"min_rate_bps_hz": 2}});
    let r = solve_value(&text);
    assert!(matches!(r.status, Status::Converged | Status::MaxIterations), "{:?}", r.status);
    verify_on_grid(&text, &r);
    let sc = parse_scenario(&text.to_string()).unwrap();
    let sys = System::new(&sc);
    let listen = Listen { field: ChannelField::new(&sys) };
    let bounds = slot_bounds(&r);
    for (s, &q) in r.trajectory_m.iter().enumerate() {
        let l = &sys.listeners[0];
        // Two antennas: the pattern is broad, so r/6 and 10° resolve the disc for the search (the
        // reported beam itself is checked on the full grid above).
        let grid = polar_grid_of(l.position_m[s], l.radius_m, 6, 36);
        let mut best = f64::NEG_INFINITY;
        for ip in 1..=10 {
            let power = sys.power_w * ip as f64 / 10.0;
            for it in 0..=30 {
                let theta = std::f64::consts::FRAC_PI_2 * it as f64 / 30.0;
                for iph in 0..72 {
                    let phi = std::f64::consts::TAU * iph as f64 / 72.0;
                    let w = CVec::from_vec(vec![C64::from(power.sqrt() * theta.cos()), C64::from_polar(power.sqrt() * theta.sin(), phi)]);
                    let (mut eve, mut feasible) = (0.0f64, true);
                    for &p in &grid {
                        if listen.sensing_margin(s, q, p, &w) < 1.0 {
                            feasible = false;
                            break;
                        }
                        eve = eve.max(listen.eve_rate(0, s, q, p, &w));
                    }
                    if feasible {
                        best = best.max(listen.device_rate(s, q, &w) - eve);
                    }
                }
            }
        }
        let got = r.metrics.per_slot.secrecy_rate_bps_hz[s];
        assert!(best.is_finite(), "slot {s}: the brute force found no beam that senses the disc");
        assert!(got >= best.max(0.0) - 0.02 * best.abs().max(1.0), "slot {s}: reported {got}, brute force {best}");
        if let Some(b) = bounds[s] {
            assert!(b >= got - 1e-9, "slot {s}: bound {b} below {got}");
        }
    }
}

#[test]
fn bad_discs_and_eavesdroppers_name_their_paths() {
    let errs = errors(r#"{"target":{"uncertainty_m":-1}}"#);
    assert_eq!(errs[0].to_string(), "target.uncertainty_m: must be a finite number in [0, 1000], got -1");
    let many: Vec<Value> = (0..17).map(|i| json!({"position_m": [i, 1]})).collect();
    let errs = errors(&json!({"eavesdroppers": many}).to_string());
    assert!(errs.iter().any(|e| e.to_string() == "eavesdroppers: must have at most 16 entries, got 17"), "{errs:?}");
    let errs = errors(r#"{"eavesdroppers":[{"position_m":[1,2]},{"uncertainty_m":1}]}"#);
    assert!(errs.iter().any(|e| e.to_string() == "eavesdroppers[1]: give exactly one of position_m and track_m"), "{errs:?}");
    let errs = errors(r#"{"eavesdroppers":[{"track_m":[[0,0],[1,1],[2,2]]}]}"#);
    assert!(errs.iter().any(|e| e.path == "eavesdroppers[0].track_m" && e.message.contains("exactly time.slots = 50 points, got 3")), "{errs:?}");
    let errs = errors(r#"{"eavesdroppers":[{"position_m":[1,2],"uncertanty_m":1}]}"#);
    assert!(errs.iter().any(|e| e.path.starts_with("eavesdroppers") && e.message.contains("unknown field")), "{errs:?}");
    // Several devices take discs and eavesdroppers, with the same paths.
    let errs = errors(r#"{"devices":[{"position_m":[1,2]},{"position_m":[5,9]}],"target":{"uncertainty_m":-1},"eavesdroppers":[{"position_m":[1,2],"track_m":[[0,0]]}]}"#);
    assert!(errs.iter().any(|e| e.path == "target.uncertainty_m"), "{errs:?}");
    assert!(errs.iter().any(|e| e.path == "eavesdroppers[0]" && e.message.contains("exactly one of position_m and track_m")), "{errs:?}");
    assert!(!errs.iter().any(|e| e.path.starts_with("devices")), "{errs:?}");
    assert!(parse_scenario(r#"{"devices":[{"position_m":[1,2]},{"position_m":[5,9]}],"target":{"uncertainty_m":1},"eavesdroppers":[{"position_m":[20,5]}]}"#).is_ok());
    // Every problem at once.
    let errs = errors(r#"{"target":{"uncertainty_m":1e9},"eavesdroppers":[{"position_m":[1,2],"uncertainty_m":-2,"noise_dbm":1e9}]}"#);
    let paths: Vec<&str> = errs.iter().map(|e| e.path.as_str()).collect();
    for want in ["target.uncertainty_m", "eavesdroppers[0].uncertainty_m", "eavesdroppers[0].noise_dbm"] {
        assert!(paths.contains(&want), "missing {want} in {paths:?}");
    }
}

/// The CLI: a robust scenario solves and prints the §9 fields; a bad disc exits 2 with its path.
#[test]
fn cli_solves_a_robust_scenario_and_rejects_a_bad_disc() {
    use std::io::Write;
    use std::process::{Command, Stdio};
    let run = |text: &str| {
        let mut child = Command::new(env!("CARGO_BIN_EXE_isac-uav"))
            .arg("solve")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        child.stdin.take().unwrap().write_all(text.as_bytes()).unwrap();
        child.wait_with_output().unwrap()
    };
    let out = run(&small(json!({"target": {"uncertainty_m": 0.5}})).to_string());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["robust"]["target_uncertainty_m"], 0.5);
    assert!(v["metrics"]["nominal"]["objective_bps_hz"].as_f64().unwrap() >= v["metrics"]["objective_bps_hz"].as_f64().unwrap());
    assert_eq!(v["beam_bounds_bps_hz"].as_array().unwrap().len(), 12);
    let out = run(r#"{"target":{"uncertainty_m":-1}}"#);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("target.uncertainty_m: must be a finite number in [0, 1000], got -1"));
}

/// Found by the property test below (CI, unseeded at the time): an eavesdropper close to the
/// route makes slots where no beam keeps a secret. The relaxation's log-ratio bound is negative
/// there; the slot's secrecy is 0 and its bound must not be below it.
#[test]
fn a_slot_no_beam_keeps_secret_has_a_bound_of_zero() {
    let text = small(json!({"channel": {"seed": 0}, "eavesdroppers": [{"position_m": [7.906672413934421, 0.0], "uncertainty_m": 1.6762808210500233}]}));
    let res = solve_value(&text);
    assert_ne!(res.status, Status::Infeasible);
    let bounds = slot_bounds(&res);
    assert!(res.metrics.per_slot.secrecy_rate_bps_hz.iter().zip(&bounds).any(|(&x, b)| x == 0.0 && *b == Some(0.0)), "no slot pinned at zero secrecy: {:?}", bounds);
    verify_on_grid(&text, &res);
}

/// Found by the property test below with other seeds: a 1.6 m target disc and a passive
/// eavesdropper of 1.1 m near the route. The robust arc's beam was 4.5e-4 over the power budget
/// (the device channel lay almost in the listener span), and one slot's relaxation, solved as
/// `Solved` by Clarabel in badly scaled units, bounded the slot below the beam it reported.
#[test]
fn beams_stay_in_the_power_budget_and_below_their_bounds_where_the_span_fills_the_array() {
    let text = small(json!({
        "channel": {"seed": 0},
        "target": {"uncertainty_m": 1.5580483788039676},
        "eavesdroppers": [{"position_m": [11.03050420490098, 6.538538548765474], "uncertainty_m": 1.1453591803036758}]
    }));
    let res = solve_value(&text);
    assert_ne!(res.status, Status::Infeasible);
    verify_on_grid(&text, &res);
    let sc = parse_scenario(&text.to_string()).unwrap();
    let sys = System::new(&sc);
    let field = ChannelField::new(&sys);
    let beam = arc::arc_beam(&field, BeamRule::Exact, 6, [30.0, 15.0]).expect("robust sensing can be met there");
    assert!(beam.w.norm_squared() <= sys.power_w * (1.0 + 1e-12), "arc power {}", beam.w.norm_squared());
}

/// Found by the property test below: two eavesdroppers off the route. At the last slot every
/// round of the exchange bounded the slot (on a truncated span) below the exchange's own
/// certified beam, 2.3019 against 2.3665 bps/Hz; the whole span's relaxation on the same set is
/// 2.3669, and that is the bound reported.
#[test]
fn a_truncated_span_never_bounds_a_slot_below_its_beam() {
    let text = small(json!({
        "channel": {"seed": 13},
        "target": {"uncertainty_m": 1.2898157196365796},
        "eavesdroppers": [
            {"position_m": [13.19784544710252, 37.138980143809675], "uncertainty_m": 1.3658120088881867},
            {"position_m": [30.984120424938123, 31.049566976104728], "uncertainty_m": 2.6178379384517476}
        ]
    }));
    let res = solve_value(&text);
    assert_ne!(res.status, Status::Infeasible);
    let bounds = slot_bounds(&res);
    let last = res.metrics.per_slot.secrecy_rate_bps_hz.len() - 1;
    assert!(bounds[last].is_some(), "the last slot keeps a bound");
    verify_on_grid(&text, &res);
}

/// MODEL.md fact 10 on a wide disc (5 m at 15 m altitude): at the preset route's last slot the
/// fitted shape of the robust arc has a null on the disc, yet a beam meets robust sensing there.
/// The slot value must find it (it used to call the position infeasible, and the 5 m design
/// `infeasible`), and what it returns must meet sensing on the dense grid.
#[test]
fn a_wide_disc_is_feasible_where_the_fitted_shape_is_not() {
    let sc = parse_scenario(r#"{"channel":{"model":"los"},"target":{"uncertainty_m":5}}"#).unwrap();
    let sys = System::new(&sc);
    let field = ChannelField::new(&sys);
    let (s, q) = (49, [30.603859323844517, 24.076569516936907]);
    let fitted = arc::shape_at(&field, s, q).map_or(0.0, |sh| sh.margin * sys.power_w);
    assert!(fitted < 1.0, "the fitted shape meets sensing here (margin {fitted}); the case no longer tests the fallback");
    let beam = arc::arc_beam(&field, BeamRule::Exact, s, q).expect("fact 10 finds a beam");
    let listen = Listen { field: ChannelField::new(&sys) };
    let worst = polar_grid(sys.listeners[0].position_m[s], 5.0).into_iter().map(|p| listen.sensing_margin(s, q, p, &beam.w)).fold(f64::INFINITY, f64::min);
    assert!(worst >= 1.0 - 1e-6, "sensing margin {worst} on the grid");
    assert!(beam.w.norm_squared() <= sys.power_w * (1.0 + 1e-12));
    let text = small(json!({"target": {"uncertainty_m": 5}}));
    let res = solve_value(&text);
    assert_ne!(res.status, Status::Infeasible, "{:?}", res.infeasibility);
    verify_on_grid(&text, &res);
}

proptest! {
    #![proptest_config(crate::helpers::seeded::proptest_config(6))]

    /// Random target discs and up to two eavesdroppers: no panic; a solved design holds on the
    /// dense grid and never reports more than at the estimates.
    #[test]
    fn random_discs_and_eavesdroppers_hold_every_check(
        r in 0.0f64..3.0,
        eves in proptest::collection::vec((0.0f64..60.0, 0.0f64..40.0, 0.0f64..3.0), 0..=2),
        seed in 0u64..1000,
    ) {
        let list: Vec<Value> = eves.iter().map(|&(x, y, er)| json!({"position_m": [x, y], "uncertainty_m": er})).collect();
        let text = small(json!({"channel": {"seed": seed}, "target": {"uncertainty_m": r}, "eavesdroppers": list}));
        let res = solve_value(&text);
        if res.status != Status::Infeasible && (r > 0.0 || !eves.is_empty()) {
            verify_on_grid(&text, &res);
            let nominal = res.metrics.nominal.as_ref().expect("nominal metrics");
            prop_assert!(res.metrics.objective_bps_hz <= nominal.objective_bps_hz + 1e-12);
        }
    }
}

/// HTTP: a robust job end to end (the §9 fields in the stored result), and a sweep over
/// `target.uncertainty_m` whose objective falls as the disc grows.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn http_runs_a_robust_job_and_a_sweep_over_the_disc() {
    use crate::helpers::jobs::{finished, submit_ok, submit_sweep_ok};
    use crate::helpers::{config_in, spawn_app, TempDir};
    use std::time::Duration;
    let dir = TempDir::new("robust");
    let (server, client, base) = spawn_app(isac_uav::service::Config { workers: 2, ..config_in(dir.path()) }).await;

    let body = small(json!({"target": {"uncertainty_m": 1.0}, "eavesdroppers": [{"position_m": [50, 5]}]}));
    let id = submit_ok(&client, &base, &body).await;
    let job = finished(&client, &format!("{base}/v1/jobs/{id}"), Duration::from_secs(120)).await;
    assert_eq!(job["state"], "succeeded", "{job}");
    let result: Value = client.get(format!("{base}/v1/jobs/{id}/result")).send().await.unwrap().json().await.unwrap();
    assert_eq!(result["robust"]["eavesdroppers"], 1);
    assert!(result["metrics"]["per_slot"]["worst_eve"].as_array().unwrap().iter().all(|w| w["eve"].as_u64().unwrap() <= 1));
    assert!(result["metrics"]["nominal"]["objective_bps_hz"].is_number());
    assert_eq!(result["beam_bounds_bps_hz"].as_array().unwrap().len(), 12);

    // 16 eavesdroppers over 5 000 slots: refused up front by the robust cost limit.
    let many: Vec<Value> = (0..16).map(|i| json!({"position_m": [i * 3, 10], "uncertainty_m": 1})).collect();
    let huge = json!({"time": {"slots": 5000, "slot_duration_s": 0.01}, "eavesdroppers": many});
    let resp = client.post(format!("{base}/v1/jobs")).json(&huge).send().await.unwrap();
    assert_eq!(resp.status(), reqwest::StatusCode::UNPROCESSABLE_ENTITY);
    let problem: Value = resp.json().await.unwrap();
    let err = problem["errors"].as_array().unwrap().iter().find(|e| e["path"] == "eavesdroppers").unwrap_or_else(|| panic!("{problem}"));
    assert!(err["message"].as_str().unwrap().contains("5000 × 17 × 16 = 1360000 exceeds the server limit max_robust_work"), "{err}");
    // Several devices: a robust beam per sub-slot, so the devices count too.
    let sub_slots = json!({"time": {"slots": 400, "slot_duration_s": 0.125}, "target": {"uncertainty_m": 1},
                           "eavesdroppers": [{"position_m": [5, 5]}], "devices": [{"position_m": [10, 20]}, {"position_m": [40, 25]}, {"position_m": [20, 5]}]});
    let resp = client.post(format!("{base}/v1/jobs")).json(&sub_slots).send().await.unwrap();
    assert_eq!(resp.status(), reqwest::StatusCode::UNPROCESSABLE_ENTITY);
    let problem: Value = resp.json().await.unwrap();
    let err = problem["errors"].as_array().unwrap().iter().find(|e| e["path"] == "eavesdroppers").unwrap_or_else(|| panic!("{problem}"));
    assert!(err["message"].as_str().unwrap().contains("devices × time.slots × (1 + eavesdroppers) × uav.tx_antennas = 3 × 400 × 2 × 16 = 38400"), "{err}");

    let sweep = json!({"base": small(json!({})), "parameter": "target.uncertainty_m", "values": [0, 0.5, 2], "algorithms": ["joint"]});
    let sid = submit_sweep_ok(&client, &base, &sweep).await;
    let rec = finished(&client, &format!("{base}/v1/sweeps/{sid}"), Duration::from_secs(180)).await;
    assert_eq!(rec["state"], "succeeded", "{rec}");
    let values: Vec<f64> = rec["points"].as_array().unwrap().iter().map(|p| p["avg_secrecy_rate_bps_hz"].as_f64().unwrap()).collect();
    assert_eq!(values.len(), 3);
    assert!(values[0] >= values[1] - 1e-9 && values[1] >= values[2] - 1e-9, "the objective should fall as the disc grows: {values:?}");
    server.shutdown().await;
}

/// One seeded random robust LoS scenario of issue 29's survey: Nt ∈ {4, 8, 16}, a disc of
/// 0.5–3 m on a static or moving target, 0–3 eavesdroppers, Γ from 3 to 12; `devices` adds two
/// devices.
fn survey_scenario(rng: &mut ChaCha8Rng, devices: bool) -> Value {
    let nt = [4, 8, 16][rng.random_range(0..3)];
    let slots = 8;
    let r = rng.random_range(0.5..3.0);
    let gamma = rng.random_range(3.0..12.0);
    let (tx, ty) = (rng.random_range(20.0..40.0), rng.random_range(20.0..35.0));
    let target = if rng.random_bool(0.5) {
        let (dx, dy) = (rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
        json!({"track_m": (0..slots).map(|k| [tx + dx * k as f64, ty + dy * k as f64]).collect::<Vec<_>>(), "uncertainty_m": r})
    } else {
        json!({"position_m": [tx, ty], "uncertainty_m": r})
    };
    let eves: Vec<Value> = (0..rng.random_range(0..=3))
        .map(|_| json!({"position_m": [rng.random_range(0.0..60.0), rng.random_range(0.0..40.0)], "uncertainty_m": rng.random_range(0.0..2.0)}))
        .collect();
    let mut v = json!({"channel": {"model": "los"}, "uav": {"tx_antennas": nt}, "time": {"slots": slots, "slot_duration_s": 1.0},
        "sensing": {"min_rate_bps_hz": gamma}, "target": target, "eavesdroppers": eves, "solver": {"upper_bound": false}});
    if devices {
        v["devices"] = json!([{"position_m": [rng.random_range(0.0..30.0), rng.random_range(10.0..30.0)]}, {"position_m": [rng.random_range(30.0..60.0), rng.random_range(0.0..30.0)]}]);
    }
    v
}

/// Issue 29's survey: over seeded random robust scenarios, how close every used slot (and used
/// sub-slot) ends to its own bound; every shortfall beyond 1% is named in the result and makes
/// a converged result `uncertified`. Measured on 36 one-device scenarios of 8–12 slots
/// (the closing note of issue 29 has the distribution): 98.1% within 1%, 39% within 0.1%,
/// none below 94%. The slots that stay short sit where the relaxation itself is not rank one
/// (λ₂/λ₁ from 5e-3 to 0.1): 120 polished starts there, from the relaxation and uniform at
/// random, all end at the reported value, so the gap is the relaxation's, not the beam's.
#[test]
fn survey_of_robust_slots_against_their_bounds() {
    let mut rng = ChaCha8Rng::seed_from_u64(29);
    let (mut used, mut within, mut tight, mut lowest) = (0usize, 0usize, 0usize, f64::INFINITY);
    for case in 0..14 {
        let devices = case >= 10;
        let text = survey_scenario(&mut rng, devices);
        let r = solve_value(&text);
        if r.status == Status::Infeasible {
            continue;
        }
        let mut shorts = Vec::new();
        let mut slot = |s: usize, value: f64, bound: Option<f64>, share: f64| {
            let Some(b) = bound.filter(|&b| b > 1e-9 && share > 1e-6) else { return };
            used += 1;
            let ratio = value / b;
            lowest = lowest.min(ratio);
            if ratio >= 0.99 - 1e-12 {
                within += 1;
            } else {
                shorts.push(s + 1);
            }
            if ratio >= 0.999 {
                tight += 1;
            }
        };
        match (&r.beam_bounds_bps_hz, &r.metrics.per_device) {
            (Some(BeamBounds::PerSlot(b)), None) => {
                for (s, v) in r.metrics.per_slot.secrecy_rate_bps_hz.iter().enumerate() {
                    slot(s, *v, b[s], 1.0);
                }
                let gaps = r.metrics.per_slot.bound_gap_bps_hz.as_ref().expect("gaps");
                for (s, g) in gaps.iter().enumerate() {
                    if let (Some(g), Some(b)) = (g, b[s]) {
                        assert!((g - (b - r.metrics.per_slot.secrecy_rate_bps_hz[s])).abs() < 1e-12, "case {case}, slot {s}: gap");
                    }
                }
            }
            (Some(BeamBounds::PerSubSlot(b)), Some(per_device)) => {
                let schedule = r.schedule.as_ref().unwrap();
                for (k, d) in per_device.iter().enumerate() {
                    let gaps = d.per_slot.bound_gap_bps_hz.as_ref().expect("per-device gaps");
                    for s in 0..schedule.len() {
                        // The device's own rate during its sub-slot: its bound minus its gap.
                        if let (Some(bk), Some(gk)) = (b[s][k], gaps[s]) {
                            slot(s, bk - gk, Some(bk), schedule[s][k]);
                        }
                    }
                }
            }
            other => panic!("case {case}: a robust result bounds its slots: {other:?}"),
        }
        shorts.sort();
        shorts.dedup();
        let named = r.uncertified_slots.clone().unwrap_or_default();
        assert_eq!(named, shorts, "case {case}: the result names exactly its slots more than 1% short");
        if !shorts.is_empty() && r.iterations < text["solver"]["max_iterations"].as_u64().unwrap_or(100) as usize {
            assert_eq!(r.status, Status::Uncertified, "case {case}: a converged result with short slots is uncertified");
        }
    }
    let share = within as f64 / used as f64;
    eprintln!("survey: {used} used slots, {:.1}% within 1% of their bound, {:.1}% within 0.1%, the lowest at {:.1}%", 100.0 * share, 100.0 * tight as f64 / used as f64, 100.0 * lowest);
    assert!(used >= 80, "the survey saw {used} used slots");
    assert!(share >= 0.99, "{:.1}% of used slots within 1% of their bound", 100.0 * share);
    assert!(lowest >= 0.90, "a used slot at {:.1}% of its bound", 100.0 * lowest);
}
