//! The dedicated sensing stream (MODEL.md §10, issue 27). Every check of §10 is here, computed
//! independently of the solver's own bookkeeping: metrics re-derived from the trajectory, the
//! beams, the stream vectors and the channel model of §1; the robust designs on a dense polar
//! grid of every disc; fact 13 against a brute-force search with two antennas; fact 14's
//! program against fact 13; single-stream results against the figures the solver gave before
//! the stream existed.

use isac_uav::channel::{CVec, ChannelField, C64};
use isac_uav::model::{parse_scenario, Point2, System};
use isac_uav::solver::beam::{arc_optimum, ArcGeometry, ArcOptimum, BeamCoefficients};
use isac_uav::solver::conic::Budget;
use isac_uav::solver::slot::{stream_capacity_at, SlotProblem, Stream, Transmission};
use isac_uav::solver::stream::{capacity_bps_hz, relaxed_bound, sdp, structured_optimum};
use isac_uav::solver::{self, BeamBounds, Control, NoObserver, ReportOptions, SensingStreams, SolveResult, Status, TransmitBeamformers};
use proptest::prelude::*;
use serde_json::{json, Value};

use crate::helpers::scenario_errors as errors;

fn solve_value(v: &Value, channels: bool) -> SolveResult {
    let sc = parse_scenario(&v.to_string()).unwrap_or_else(|e| panic!("{v}: {e:?}"));
    solver::solve(&sc, &Control::new(300.0).with_threads(2), &mut NoObserver, ReportOptions { include_channels: channels })
}

fn merge(base: &mut Value, extra: &Value) {
    match (base, extra) {
        (Value::Object(b), Value::Object(e)) => {
            for (k, v) in e {
                match b.get_mut(k) {
                    Some(slot) if slot.is_object() && v.is_object() => merge(slot, v),
                    _ => {
                        b.insert(k.clone(), v.clone());
                    }
                }
            }
        }
        (b, e) => *b = e.clone(),
    }
}

fn with(base: &Value, extra: Value) -> Value {
    let mut v = base.clone();
    merge(&mut v, &extra);
    v
}

fn cv(pairs: &[[f64; 2]]) -> CVec {
    CVec::from_iterator(pairs.len(), pairs.iter().map(|p| C64::new(p[0], p[1])))
}

fn log2_1p(x: f64) -> f64 {
    x.ln_1p() / std::f64::consts::LN_2
}

/// Slot `s`'s transmission of a one-device result.
fn transmission(r: &SolveResult, s: usize) -> Transmission {
    let stream = match &r.sensing_streams {
        Some(SensingStreams::PerSlot(v)) => v[s].iter().map(|x| cv(x)).collect(),
        None => Vec::new(),
        Some(SensingStreams::PerSubSlot(_)) => panic!("a one-device result has one stream per slot"),
    };
    Transmission { beam: cv(r.transmit_beamformers.beam(s, 0)), stream }
}

fn slot_bounds(r: &SolveResult) -> Vec<Option<f64>> {
    match r.beam_bounds_bps_hz.as_ref().expect("stream results report their slots' bounds") {
        BeamBounds::PerSlot(b) => b.clone(),
        BeamBounds::PerSubSlot(_) => panic!("one device"),
    }
}

/// 1e-9 relative, with a 1e-12 bps/Hz floor for rates that are rounding noise around 0.
fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-9 * b.abs().max(a.abs()) + 1e-12
}

/// MODEL.md §10's checks on a one-device result at the estimates: every metric re-derives from
/// the trajectory, `w` and the stream vectors (channels of §1 at the reported positions);
/// power and sensing hold to 1e-6; every slot is at most its secrecy capacity and its bound.
fn verify_nominal(text: &Value, r: &SolveResult) {
    let sc = parse_scenario(&text.to_string()).unwrap();
    let sys = System::new(&sc);
    let field = ChannelField::new(&sys);
    let per = &r.metrics.per_slot;
    let bounds = slot_bounds(r);
    let capacity = per.secrecy_capacity_bps_hz.as_ref().expect("every result has the capacity");
    let stream_power = per.sensing_stream_power_dbm.as_ref().expect("stream results report the stream's power");
    let mut sum = 0.0;
    for (s, &q) in r.trajectory_m.iter().enumerate() {
        let tx = transmission(r, s);
        let ch = field.at(s, q);
        let u = cv(&r.receive_beamformers[s]);
        let (gw_d, gr_d) = (ch.h_d.dotc(&tx.beam).norm_sqr(), tx.stream.iter().map(|v| ch.h_d.dotc(v).norm_sqr()).sum::<f64>());
        let (gw_e, gr_e) = (ch.h_e.dotc(&tx.beam).norm_sqr(), tx.stream.iter().map(|v| ch.h_e.dotc(v).norm_sqr()).sum::<f64>());
        let device = log2_1p(ch.a * gw_d / (1.0 + ch.a * gr_d));
        let eve = log2_1p(ch.b * gw_e / (1.0 + ch.b * gr_e));
        let echo = ch.beta2 * u.dotc(&ch.h_r).norm_sqr() * (gw_e + gr_e) / (sys.noise_echo_w * u.norm_squared());
        let secrecy = (device - eve).max(0.0);
        let power = tx.beam.norm_squared() + tx.stream.iter().map(|v| v.norm_squared()).sum::<f64>();
        let tr_r = power - tx.beam.norm_squared();
        assert!(close(per.device_rate_bps_hz.as_ref().unwrap()[s], device), "slot {s}: device rate");
        assert!(close(per.eve_rate_bps_hz.as_ref().unwrap()[s], eve), "slot {s}: eve rate");
        assert!(close(per.secrecy_rate_bps_hz[s], secrecy), "slot {s}: secrecy {} vs {secrecy}", per.secrecy_rate_bps_hz[s]);
        assert!(close(per.sensing_rate_bps_hz[s], log2_1p(echo)), "slot {s}: sensing");
        assert!(close(per.tx_power_dbm.as_ref().unwrap()[s], 10.0 * (power * 1e3).log10()), "slot {s}: tx power is ||w||² + tr R");
        match stream_power[s] {
            Some(dbm) => assert!(close(dbm, 10.0 * (tr_r * 1e3).log10()), "slot {s}: stream power"),
            None => assert_eq!(tr_r, 0.0, "slot {s}: a null stream power is R = 0"),
        }
        assert!(power <= sys.power_w * (1.0 + 1e-6), "slot {s}: power {power} above {}", sys.power_w);
        if r.status != Status::Infeasible {
            assert!(echo >= sys.min_echo_snr * (1.0 - 1e-6), "slot {s}: echo SNR {echo} below {}", sys.min_echo_snr);
        }
        assert!(secrecy <= capacity[s] * (1.0 + 1e-9) + 1e-12, "slot {s}: secrecy {secrecy} above the capacity {}", capacity[s]);
        assert!(close(capacity[s], stream_capacity_at(&field, s, q)), "slot {s}: the reported capacity is fact 12's at the position");
        let b = bounds[s].unwrap_or_else(|| panic!("slot {s}: no bound"));
        assert!(secrecy <= b * (1.0 + 1e-9) + 1e-12, "slot {s}: secrecy {secrecy} above its bound {b}");
        sum += secrecy;
    }
    let avg = sum / r.trajectory_m.len() as f64;
    assert!(close(r.metrics.avg_secrecy_rate_bps_hz, avg), "average secrecy");
}

fn los() -> Value {
    json!({"channel": {"model": "los"}, "uav": {"sensing_stream": true}})
}

#[test]
fn every_algorithm_with_the_stream_rederives_and_holds_every_constraint() {
    let cases = [
        with(&los(), json!({"sensing": {"min_rate_bps_hz": 15}})),
        with(&los(), json!({"time": {"slots": 20}, "solver": {"algorithm": "ao"}})),
        with(&los(), json!({"solver": {"algorithm": "straight"}, "sensing": {"min_rate_bps_hz": 12}})),
        with(&los(), json!({"solver": {"algorithm": "hover"}, "sensing": {"min_rate_bps_hz": 10}})),
        json!({"time": {"slots": 20}, "uav": {"sensing_stream": true}, "sensing": {"min_rate_bps_hz": 12}}),
        json!({"time": {"slots": 12}, "uav": {"sensing_stream": true, "tx_antennas": 6}, "solver": {"algorithm": "ao"}}),
    ];
    for text in cases {
        let r = solve_value(&text, true);
        assert!(matches!(r.status, Status::Converged | Status::MaxIterations), "{text}: {:?}", r.status);
        verify_nominal(&text, &r);
    }
}

/// `R = 0` is one of the stream's choices: with the stream a design is never below the same
/// scenario's without it, for every algorithm that takes it, LoS and Rician, with devices and
/// under §9.
#[test]
fn the_stream_never_loses_to_one_stream() {
    let scenarios = [
        json!({"channel": {"model": "los"}, "sensing": {"min_rate_bps_hz": 12}}),
        json!({"time": {"slots": 16}, "sensing": {"min_rate_bps_hz": 8}}),
        json!({"channel": {"model": "los"}, "time": {"slots": 10}, "devices": [{"position_m": [10, 20]}, {"position_m": [50, 5], "weight": 2}], "sensing": {"min_rate_bps_hz": 10}}),
        json!({"channel": {"model": "los"}, "time": {"slots": 10}, "target": {"uncertainty_m": 1.0}, "sensing": {"min_rate_bps_hz": 8}}),
    ];
    for base in scenarios {
        for algorithm in ["joint", "ao", "straight", "hover"] {
            let single = with(&base, json!({"solver": {"algorithm": algorithm, "upper_bound": false}}));
            let both = with(&single, json!({"uav": {"sensing_stream": true}}));
            let (a, b) = (solve_value(&single, false), solve_value(&both, false));
            let (one, two) = (a.metrics.objective_bps_hz, b.metrics.objective_bps_hz);
            assert!(two >= one - 1e-9 * one.abs() - 1e-12, "{algorithm} on {base}: {two} with the stream below {one} without");
        }
    }
}

/// Fact 13's structured value of slot `s` at `q` (the nominal stream's slot value).
fn structured_value(field: &ChannelField<'_>, s: usize, q: Point2) -> f64 {
    Stream::new(field, field).value(s, q).expect("sensing can be met on the trajectory")
}

#[test]
fn on_the_los_preset_every_slot_reaches_fact_13_and_joint_the_reference_figures() {
    // The reference of MODEL.md §10 (an independent implementation, a hover over the device):
    // 18.34 / 18.34 / 18.26 bps/Hz at Γ = 5 / 10 / 15; the issue asks for at least that, less 0.2%.
    for (gamma, reference) in [(5.0, 18.34), (10.0, 18.34), (15.0, 18.26)] {
        let text = with(&los(), json!({"sensing": {"min_rate_bps_hz": gamma}}));
        let r = solve_value(&text, true);
        verify_nominal(&text, &r);
        assert!(r.metrics.objective_bps_hz >= reference * (1.0 - 0.002), "Γ = {gamma}: {} below the reference {reference}", r.metrics.objective_bps_hz);
        let sc = parse_scenario(&text.to_string()).unwrap();
        let sys = System::new(&sc);
        let field = ChannelField::new(&sys);
        for (s, &q) in r.trajectory_m.iter().enumerate() {
            let want = structured_value(&field, s, q);
            let got = r.metrics.per_slot.secrecy_rate_bps_hz[s];
            assert!(got >= want.max(0.0) - 1e-6 * want.abs(), "Γ = {gamma}, slot {s}: {got} below fact 13's {want}");
        }
        // The single stream's trade-off is gone: at Γ = 15 the stream keeps 2.7× the single
        // stream's secrecy on the same preset.
        if gamma == 15.0 {
            let single = solve_value(&json!({"channel": {"model": "los"}, "sensing": {"min_rate_bps_hz": 15}}), false);
            assert!(r.metrics.objective_bps_hz > 2.5 * single.metrics.objective_bps_hz, "{} vs {}", r.metrics.objective_bps_hz, single.metrics.objective_bps_hz);
        }
    }
}

/// Fact 13 by brute force with two antennas: every beam of the power sphere and every rank-one
/// stream on a grid (power split, the beam's and the stream's directions and phases). No grid
/// point beats fact 13's relaxation or the secrecy capacity, and the structured optimum is not
/// beaten by more than the grid's resolution.
#[test]
fn fact_13_matches_a_brute_force_search_with_two_antennas() {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(13);
    for case in 0..6 {
        let draw = |rng: &mut rand_chacha::ChaCha8Rng| CVec::from_iterator(2, (0..2).map(|_| C64::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0))));
        let (h_d, h_e) = (draw(&mut rng), draw(&mut rng));
        let p = 1.0;
        let (a, b) = (rng.random_range(50.0..500.0), rng.random_range(20.0..300.0));
        let c = rng.random_range(0.05..0.6) * p * h_e.norm_squared();
        let k = BeamCoefficients { a, b, c, power_w: p };
        let geo = ArcGeometry::new(&h_d, &h_e);
        let g = {
            let d2 = h_d.norm_squared();
            h_e.norm_squared() - h_d.dotc(&h_e).norm_sqr() / d2
        };
        let structured = structured_optimum(&geo, &k, g).expect("feasible").value_bps_hz;
        let bound = relaxed_bound(&geo, &k).expect("feasible");
        let capacity = capacity_bps_hz(&geo, &k);
        let value = |w: &CVec, r: &CVec| -> Option<f64> {
            let (gd, ge) = (h_d.dotc(w).norm_sqr(), h_e.dotc(w).norm_sqr());
            let (id, je) = (h_d.dotc(r).norm_sqr(), h_e.dotc(r).norm_sqr());
            (ge + je >= c).then(|| log2_1p(a * gd / (1.0 + a * id)) - log2_1p(b * ge / (1.0 + b * je)))
        };
        let unit = |theta: f64, phi: f64| CVec::from_vec(vec![C64::from(theta.cos()), C64::from_polar(theta.sin(), phi)]);
        let mut best = f64::NEG_INFINITY;
        let n = 16;
        for ip in 0..=n {
            // Stream power on a log scale from 1e-6·P, and none.
            let ps = if ip == 0 { 0.0 } else { p * 10f64.powf(-6.0 * (1.0 - ip as f64 / n as f64)) };
            let pw = (p - ps).max(0.0);
            for it in 0..n {
                let tr = std::f64::consts::FRAC_PI_2 * it as f64 / (n - 1) as f64;
                for jf in 0..n {
                    let r = unit(tr, 2.0 * std::f64::consts::PI * jf as f64 / n as f64) * C64::from(ps.sqrt());
                    for iw in 0..2 * n {
                        let tw = std::f64::consts::FRAC_PI_2 * iw as f64 / (2 * n - 1) as f64;
                        for jw in 0..2 * n {
                            let w = unit(tw, 2.0 * std::f64::consts::PI * jw as f64 / (2 * n) as f64) * C64::from(pw.sqrt());
                            if let Some(v) = value(&w, &r) {
                                best = best.max(v);
                            }
                        }
                    }
                }
            }
        }
        assert!(best <= bound + 1e-9, "case {case}: a grid point {best} beats fact 13's relaxation {bound}");
        assert!(best <= capacity + 1e-9, "case {case}: a grid point {best} beats the capacity {capacity}");
        assert!(structured >= best - 2e-2 * best.abs().max(1.0), "case {case}: fact 13 {structured} well below the grid's {best}");
        assert!(structured <= bound + 1e-9 && structured <= capacity + 1e-9, "case {case}: {structured} above its bounds {bound}, {capacity}");
    }
}

/// Fact 14's program where fact 13 applies too (one Eve at a known position): its design is
/// within 0.04% of fact 13's value (both measured by MODEL.md's reference), and its bound is
/// never below either.
#[test]
fn fact_14_agrees_with_fact_13_where_both_apply() {
    for (gamma, points) in [(15.0, vec![[10.0, 20.0], [20.0, 25.0], [5.0, 10.0]]), (10.0, vec![[12.0, 18.0], [25.0, 28.0]])] {
        let text = with(&los(), json!({"sensing": {"min_rate_bps_hz": gamma}}));
        let sc = parse_scenario(&text.to_string()).unwrap();
        let sys = System::new(&sc);
        let field = ChannelField::new(&sys);
        let problem = Stream::new(&field, &field);
        for q in points {
            let tx = problem.transmission(0, q).expect("feasible");
            let value = problem.evaluate(0, q, &tx);
            let cert = sdp::certify_nominal(&field, 0, q, &tx, value, &Budget::seconds(30.0)).expect("the program is certified");
            let (_, sdp_value) = cert.design.expect("a design");
            assert!(sdp_value >= value - 1e-9, "at {q:?}: the program's design {sdp_value} below its witness {value}");
            assert!((sdp_value - value).abs() <= 4e-4 * value.abs(), "at {q:?}, Γ = {gamma}: fact 14 {sdp_value} vs fact 13 {value}");
            assert!(cert.bound_bps_hz >= sdp_value - 1e-9, "at {q:?}: bound {} below the design {sdp_value}", cert.bound_bps_hz);
        }
    }
}

/// The same channels seen by [`fact_13_holds_on_random_geometries`]: fact 3's value and
/// everything fact 13 computes from them.
fn geometry_case(seed: u64, nt: usize, k_db: f64, gamma: f64, q: Point2) -> (f64, f64, f64, f64) {
    let text = json!({"uav": {"tx_antennas": nt, "sensing_stream": true}, "time": {"slots": 3}, "channel": {"seed": seed},
        "device": {"rician_k_db": k_db}, "sensing": {"min_rate_bps_hz": gamma}});
    let sc = parse_scenario(&text.to_string()).unwrap();
    let sys = System::new(&sc);
    let field = ChannelField::new(&sys);
    let ch = field.at(1, q);
    let geo = ArcGeometry::new(&ch.h_d, &ch.h_e);
    let k = BeamCoefficients { a: ch.a, b: ch.b, c: ch.c, power_w: sys.power_w };
    let single = match arc_optimum(&geo, &k) {
        ArcOptimum::Feasible { value_bps_hz, .. } => value_bps_hz,
        ArcOptimum::Infeasible { .. } => f64::NAN,
    };
    let stream = Stream::new(&field, &field).value(1, q).unwrap_or(f64::NAN);
    (single, stream, relaxed_bound(&geo, &k).unwrap_or(f64::NAN), capacity_bps_hz(&geo, &k))
}

proptest! {
    #![proptest_config(crate::helpers::seeded::proptest_config(48))]
    /// Random Rician geometries: wherever sensing can be met the stream's value is at least one
    /// stream's (fact 3) and at most fact 13's relaxation and the capacity.
    #[test]
    fn fact_13_holds_on_random_geometries(seed in any::<u64>(), nt in 1usize..12, k_db in -5.0f64..20.0, gamma in 0.0f64..16.0,
                                          x in -20.0f64..80.0, y in -20.0f64..60.0) {
        let (single, stream, bound, capacity) = geometry_case(seed, nt, k_db, gamma, [x, y]);
        prop_assume!(single.is_finite());
        prop_assert!(stream >= single - 1e-12 * single.abs(), "stream {} below one stream {}", stream, single);
        prop_assert!(stream <= bound + 1e-9 * bound.abs() + 1e-12, "stream {} above its relaxation {}", stream, bound);
        prop_assert!(stream.max(0.0) <= capacity + 1e-9 * capacity + 1e-12, "stream {} above the capacity {}", stream, capacity);
    }
}

/// `log2(1 + SINR)` of listener `e` at ground point `p`, and the echo margin at `p`, for a
/// transmission with its stream (MODEL.md §9 with §10).
fn eve_rate(field: &ChannelField<'_>, e: usize, s: usize, q: Point2, p: Point2, tx: &Transmission) -> f64 {
    let (h, d) = field.listener_channel(e, s, q, p);
    let b = field.listener_snr_per_gain(e, d);
    let jam: f64 = tx.stream.iter().map(|r| h.dotc(r).norm_sqr()).sum();
    log2_1p(b * h.dotc(&tx.beam).norm_sqr() / (1.0 + b * jam))
}

fn sensing_margin(field: &ChannelField<'_>, s: usize, q: Point2, p: Point2, tx: &Transmission) -> f64 {
    let (h, d) = field.listener_channel(0, s, q, p);
    let hr = field.echo_channel(s, q, p);
    let gain = h.dotc(&tx.beam).norm_sqr() + tx.stream.iter().map(|r| h.dotc(r).norm_sqr()).sum::<f64>();
    let cos = isac_uav::channel::geometry(q, p, field.sys.altitude_m).1;
    gain / field.sensing_threshold(d, cos, hr.norm_squared())
}

/// A dense polar grid of a disc: radial step r/12, angle 5° (MODEL.md §9's checks).
fn polar_grid(c: Point2, r: f64) -> Vec<Point2> {
    if r <= 0.0 {
        return vec![c];
    }
    let mut pts = vec![c];
    for i in 1..=12 {
        let rho = r * i as f64 / 12.0;
        for k in 0..72 {
            let t = 2.0 * std::f64::consts::PI * k as f64 / 72.0;
            pts.push([c[0] + rho * t.cos(), c[1] + rho * t.sin()]);
        }
    }
    pts
}

/// The robust stream's designs on the dense grid of every disc: sensing holds to 1e-6 with
/// both streams, no Eve rate exceeds the reported worst case, the secrecy re-derives from the
/// beams and the reported Eve rate, each slot is at most its bound and its capacity, and the
/// robust objective is never above the estimates' one.
#[test]
fn robust_stream_designs_hold_on_a_dense_grid() {
    let cases = [
        json!({"channel": {"model": "los"}, "time": {"slots": 12}, "uav": {"sensing_stream": true}, "target": {"uncertainty_m": 1.0}, "sensing": {"min_rate_bps_hz": 10}}),
        json!({"channel": {"model": "los"}, "time": {"slots": 10}, "uav": {"sensing_stream": true}, "target": {"uncertainty_m": 0.5},
               "eavesdroppers": [{"position_m": [20, 10], "uncertainty_m": 1.0}]}),
        json!({"time": {"slots": 8}, "uav": {"sensing_stream": true, "tx_antennas": 8}, "target": {"uncertainty_m": 2.0}, "solver": {"algorithm": "hover"}}),
    ];
    for text in cases {
        let r = solve_value(&text, false);
        // The Rician 2 m disc is uncertified (some relaxations of its complex programs reach only
        // Clarabel's reduced accuracy, so their grid stays coarse): then the slots it names must
        // be exactly those more than 1% below their bound.
        assert!(matches!(r.status, Status::Converged | Status::MaxIterations | Status::Uncertified), "{text}: {:?}", r.status);
        let short: Vec<usize> = slot_bounds(&r)
            .iter()
            .zip(&r.metrics.per_slot.secrecy_rate_bps_hz)
            .enumerate()
            .filter(|(_, (b, v))| b.is_some_and(|b| **v < 0.99 * b - 1e-12))
            .map(|(s, _)| s + 1)
            .collect();
        assert_eq!(r.uncertified_slots.clone().unwrap_or_default(), short, "{text}: the slots named uncertified");
        assert_eq!(r.status == Status::Uncertified, !short.is_empty(), "{text}: {:?} with short slots {short:?}", r.status);
        let sc = parse_scenario(&text.to_string()).unwrap();
        let sys = System::new(&sc);
        let field = ChannelField::new(&sys);
        let per = &r.metrics.per_slot;
        let eve_reported = per.eve_rate_bps_hz.as_ref().expect("Eve rates");
        let capacity = per.secrecy_capacity_bps_hz.as_ref().expect("capacity");
        let bounds = slot_bounds(&r);
        for (s, &q) in r.trajectory_m.iter().enumerate() {
            let tx = transmission(&r, s);
            assert!(tx.power_w() <= sys.power_w * (1.0 + 1e-9), "{text}, slot {s}: power {} of {} ({} in the beam, {} stream vectors)", tx.power_w(), sys.power_w, tx.beam.norm_squared(), tx.stream.len());
            let mut worst: f64 = 0.0;
            for (e, l) in sys.listeners.iter().enumerate() {
                for p in polar_grid(l.position_m[s], l.radius_m) {
                    worst = worst.max(eve_rate(&field, e, s, q, p, &tx));
                    if e == 0 {
                        let m = sensing_margin(&field, s, q, p, &tx);
                        assert!(m >= 1.0 - 1e-6, "{text}, slot {s}: sensing margin {m} at {p:?}");
                    }
                }
            }
            assert!(worst <= eve_reported[s] * (1.0 + 1e-9) + 1e-12, "slot {s}: grid Eve rate {worst} above the reported {}", eve_reported[s]);
            let ch = field.at(s, q);
            let device = log2_1p(ch.a * ch.h_d.dotc(&tx.beam).norm_sqr() / (1.0 + ch.a * tx.stream_gain(&ch.h_d)));
            let secrecy = (device - eve_reported[s]).max(0.0);
            assert!((secrecy - per.secrecy_rate_bps_hz[s]).abs() < 1e-9, "slot {s}: {secrecy} vs {}", per.secrecy_rate_bps_hz[s]);
            assert!(secrecy <= capacity[s] * (1.0 + 1e-9) + 1e-12, "slot {s}: above the capacity");
            if let Some(b) = bounds[s] {
                assert!(b >= secrecy - 1e-9, "slot {s}: bound {b} below the secrecy {secrecy}");
            }
        }
        let nominal = r.metrics.nominal.as_ref().expect("robust results carry the estimates' metrics");
        assert!(r.metrics.objective_bps_hz <= nominal.objective_bps_hz + 1e-9, "robust {} above nominal {}", r.metrics.objective_bps_hz, nominal.objective_bps_hz);
    }
}

/// Several devices with the stream: each sub-slot has its own `(w, R)` meeting power and
/// sensing; a device's per-slot secrecy is its fraction times its sub-slot's rate (with its
/// stream's interference), never above its capacity.
#[test]
fn several_devices_each_sub_slot_has_its_stream() {
    let text = json!({"channel": {"model": "los"}, "time": {"slots": 12}, "uav": {"sensing_stream": true},
        "devices": [{"position_m": [10, 20]}, {"position_m": [50, 5], "weight": 2}, {"position_m": [40, 40]}], "sensing": {"min_rate_bps_hz": 12}});
    let r = solve_value(&text, false);
    assert!(matches!(r.status, Status::Converged | Status::MaxIterations), "{:?}", r.status);
    let sc = parse_scenario(&text.to_string()).unwrap();
    let sys = System::new(&sc);
    let Some(SensingStreams::PerSubSlot(streams)) = &r.sensing_streams else { panic!("per sub-slot streams") };
    let TransmitBeamformers::PerSubSlot(beams) = &r.transmit_beamformers else { panic!("per sub-slot beams") };
    let schedule = r.schedule.as_ref().expect("schedule");
    let per_device = r.metrics.per_device.as_ref().expect("per-device metrics");
    for k in 0..sys.device_count() {
        let ks = sys.for_device(k);
        let field = ChannelField::new(&ks);
        let capacity = per_device[k].per_slot.secrecy_capacity_bps_hz.as_ref().expect("each device has its capacity");
        for (s, &q) in r.trajectory_m.iter().enumerate() {
            let tx = Transmission { beam: cv(&beams[s][k]), stream: streams[s][k].iter().map(|v| cv(v)).collect() };
            let ch = field.at(s, q);
            assert!(tx.power_w() <= sys.power_w * (1.0 + 1e-6), "device {k}, slot {s}: power");
            let echo_gain = ch.h_e.dotc(&tx.beam).norm_sqr() + tx.stream_gain(&ch.h_e);
            assert!(echo_gain >= ch.c * (1.0 - 1e-6), "device {k}, slot {s}: sensing");
            let device = log2_1p(ch.a * ch.h_d.dotc(&tx.beam).norm_sqr() / (1.0 + ch.a * tx.stream_gain(&ch.h_d)));
            let eve = log2_1p(ch.b * ch.h_e.dotc(&tx.beam).norm_sqr() / (1.0 + ch.b * tx.stream_gain(&ch.h_e)));
            let rate = (device - eve).max(0.0);
            assert!(close(per_device[k].per_slot.secrecy_rate_bps_hz[s], schedule[s][k] * rate), "device {k}, slot {s}: secrecy");
            assert!(rate <= capacity[s] * (1.0 + 1e-9) + 1e-12, "device {k}, slot {s}: above its capacity");
            assert!(close(capacity[s], stream_capacity_at(&field, s, q)), "device {k}, slot {s}: capacity");
        }
    }
}

/// MODEL.md §10: with `sensing_stream` false every result stays what it was, to 1e-9, for every
/// algorithm, with devices and under §9: the figures the solver gave before the stream existed
/// (tests/golden/single_stream.json, from `isac-uav solve` at commit 3f7c56d).
#[test]
fn single_stream_results_are_those_from_before_the_stream() {
    let doc: Value = serde_json::from_str(include_str!("golden/single_stream.json")).expect("golden file");
    for case in doc["cases"].as_array().expect("cases") {
        let name = case["name"].as_str().unwrap();
        for explicit in [false, true] {
            let text = if explicit { with(&case["scenario"], json!({"uav": {"sensing_stream": false}})) } else { case["scenario"].clone() };
            let r = solve_value(&text, false);
            let rel = |a: f64, b: f64| (a - b).abs() <= 1e-9 * a.abs().max(b.abs()) + 1e-12;
            assert_eq!(serde_json::to_value(r.status).unwrap(), case["status"], "{name}: status");
            assert!(rel(r.metrics.objective_bps_hz, case["objective_bps_hz"].as_f64().unwrap()), "{name}: objective {} vs {}", r.metrics.objective_bps_hz, case["objective_bps_hz"]);
            assert!(rel(r.metrics.avg_secrecy_rate_bps_hz, case["avg_secrecy_rate_bps_hz"].as_f64().unwrap()), "{name}: average secrecy");
            assert_eq!(r.iterations as u64, case["iterations"].as_u64().unwrap(), "{name}: iterations");
            for (s, v) in case["secrecy_rate_bps_hz"].as_array().unwrap().iter().enumerate() {
                assert!(rel(r.metrics.per_slot.secrecy_rate_bps_hz[s], v.as_f64().unwrap()), "{name}: slot {s} secrecy");
            }
            for (s, p) in case["trajectory_m"].as_array().unwrap().iter().enumerate() {
                for j in 0..2 {
                    assert!(rel(r.trajectory_m[s][j], p[j].as_f64().unwrap()), "{name}: slot {s} position");
                }
            }
            match (r.upper_bound_bps_hz, case["upper_bound_bps_hz"].as_f64()) {
                (Some(a), Some(b)) => assert!(rel(a, b), "{name}: bound {a} vs {b}"),
                (None, None) => {}
                (a, b) => panic!("{name}: bound {a:?} vs {b:?}"),
            }
            if let Some(bounds) = case.get("beam_bounds_bps_hz") {
                assert_eq!(serde_json::to_value(&r.beam_bounds_bps_hz).unwrap(), *bounds, "{name}: beam bounds");
            }
            assert!(r.sensing_streams.is_none() && r.metrics.per_slot.sensing_stream_power_dbm.is_none(), "{name}: no stream fields without the stream");
        }
    }
}

#[test]
fn mrt_and_sca_are_refused_with_the_stream_by_path() {
    let e = errors(r#"{"uav": {"sensing_stream": true}, "solver": {"algorithm": "mrt", "beamforming": "sca"}}"#);
    let paths: Vec<&str> = e.iter().map(|f| f.path.as_str()).collect();
    assert!(paths.contains(&"solver.algorithm") && paths.contains(&"solver.beamforming"), "{e:?}");
    assert!(e.iter().all(|f| f.message.contains("sensing_stream")), "{e:?}");
    for ok in [r#"{"uav": {"sensing_stream": true}}"#, r#"{"uav": {"sensing_stream": false}, "solver": {"algorithm": "mrt"}}"#] {
        assert!(parse_scenario(ok).is_ok(), "{ok}");
    }
    let e = errors(r#"{"uav": {"sensing_stream": "yes"}}"#);
    assert!(e.iter().any(|f| f.path == "uav.sensing_stream"), "{e:?}");
}


/// HTTP end to end: a stream job's result carries the streams, their power and the capacity
/// beside the single stream's fields; a sweep over the switch shows the trade-off go; the
/// refusals are 422 with paths, and nothing is queued for them.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn http_runs_a_stream_job_and_a_sweep_over_the_switch() {
    use crate::helpers::jobs::{finished, submit_ok, submit_sweep_ok};
    use crate::helpers::{config_in, spawn_app, TempDir};
    use std::time::Duration;
    let dir = TempDir::new("stream");
    let (server, client, base) = spawn_app(isac_uav::service::Config { workers: 2, ..config_in(dir.path()) }).await;
    let small = json!({"channel": {"model": "los"}, "time": {"slots": 12}, "sensing": {"min_rate_bps_hz": 12}});

    let body = with(&small, json!({"uav": {"sensing_stream": true}}));
    let id = submit_ok(&client, &base, &body).await;
    let job = finished(&client, &format!("{base}/v1/jobs/{id}"), Duration::from_secs(180)).await;
    assert_eq!(job["state"], "succeeded", "{job}");
    assert_eq!(job["scenario"]["uav"]["sensing_stream"], true, "the expanded scenario keeps the switch: {job}");
    let result: Value = client.get(format!("{base}/v1/jobs/{id}/result")).send().await.unwrap().json().await.unwrap();
    let per = &result["metrics"]["per_slot"];
    assert_eq!(result["sensing_streams"].as_array().unwrap().len(), 12);
    assert_eq!(per["sensing_stream_power_dbm"].as_array().unwrap().len(), 12);
    let (secrecy, capacity) = (per["secrecy_rate_bps_hz"].as_array().unwrap(), per["secrecy_capacity_bps_hz"].as_array().unwrap());
    for (s, (v, c)) in secrecy.iter().zip(capacity).enumerate() {
        assert!(v.as_f64().unwrap() <= c.as_f64().unwrap() * (1.0 + 1e-9), "slot {s}: {v} above the capacity {c}");
    }
    assert_eq!(result["beam_bounds_bps_hz"].as_array().unwrap().len(), 12);

    // Refused, with paths, and nothing queued.
    let before: Value = client.get(format!("{base}/v1/jobs")).send().await.unwrap().json().await.unwrap();
    let bad = with(&body, json!({"solver": {"algorithm": "mrt"}}));
    let resp = client.post(format!("{base}/v1/jobs")).json(&bad).send().await.unwrap();
    assert_eq!(resp.status(), reqwest::StatusCode::UNPROCESSABLE_ENTITY);
    let problem: Value = resp.json().await.unwrap();
    assert!(problem["errors"].as_array().unwrap().iter().any(|e| e["path"] == "solver.algorithm"), "{problem}");
    let after: Value = client.get(format!("{base}/v1/jobs")).send().await.unwrap().json().await.unwrap();
    assert_eq!(before["jobs"].as_array().map(Vec::len), after["jobs"].as_array().map(Vec::len), "a refused job is not queued");

    let sweep = json!({"base": small, "parameter": "uav.sensing_stream", "values": [false, true], "algorithms": ["joint"]});
    let sid = submit_sweep_ok(&client, &base, &sweep).await;
    let rec = finished(&client, &format!("{base}/v1/sweeps/{sid}"), Duration::from_secs(180)).await;
    assert_eq!(rec["state"], "succeeded", "{rec}");
    let values: Vec<f64> = rec["points"].as_array().unwrap().iter().map(|p| p["avg_secrecy_rate_bps_hz"].as_f64().unwrap()).collect();
    assert_eq!(values.len(), 2);
    assert!(values[1] > 1.3 * values[0], "at Γ = 12 the stream should keep far more secret: {values:?}");
    server.shutdown().await;
}
