//! Several devices (MODEL.md §8): the one-device reduction, the schedule LP against its dual,
//! re-derived metrics and constraints on random multi-device scenarios, the weighted-sum limit,
//! validation paths, sweeps over array elements, and the CLI and HTTP surfaces.

use std::time::Duration;

use isac_uav::channel::{CVec, ChannelField, C64};
use isac_uav::model::{parse_scenario, FieldError, Objective, System};
use isac_uav::solver::conic::Budget;
use isac_uav::solver::{self, schedule, Control, NoObserver, ReportOptions, SolveResult, Status, TransmitBeamformers};
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use serde_json::{json, Value};

use crate::helpers::scenario_errors as errors;
use crate::helpers::snrs;

fn solve_value(v: &Value) -> SolveResult {
    let sc = parse_scenario(&v.to_string()).unwrap_or_else(|e| panic!("{v}: {e:?}"));
    solver::solve(&sc, &Control::new(120.0), &mut NoObserver, ReportOptions::default())
}

fn cv(pairs: &[[f64; 2]]) -> CVec {
    CVec::from_iterator(pairs.len(), pairs.iter().map(|p| C64::new(p[0], p[1])))
}

fn close(a: f64, b: f64, rel: f64) -> bool {
    (a - b).abs() <= rel * a.abs().max(b.abs()) + 1e-12
}

/// A one-element `devices` array with weight 1 is `device`, for every algorithm and both channel
/// models (bit for bit where the code paths coincide; asserted to 1e-9). With another weight the
/// trajectory and beams stay, and the objective scales: `R̄/w` for `max_min`, `w·R̄` for
/// `weighted_sum`.
#[test]
fn one_device_array_equals_device_for_every_algorithm_and_model() {
    let node = json!({"position_m": [12.0, 18.0], "noise_dbm": -82.0, "rician_k_db": 9.0});
    for model in ["los", "rician"] {
        for alg in ["joint", "ao", "straight", "mrt", "hover"] {
            let common = json!({"channel": {"model": model, "seed": 7}, "time": {"slots": 14},
                                "solver": {"algorithm": alg, "max_iterations": 40}});
            let mut single = common.clone();
            single["device"] = node.clone();
            let mut multi = common.clone();
            multi["devices"] = json!([node.clone()]);
            let a = solve_value(&single);
            let b = solve_value(&multi);
            let what = format!("{model}/{alg}");
            assert_eq!(a.status, b.status, "{what}");
            for (p, q) in a.trajectory_m.iter().zip(&b.trajectory_m) {
                assert!(close(p[0], q[0], 1e-9) && close(p[1], q[1], 1e-9), "{what}: {p:?} vs {q:?}");
            }
            let TransmitBeamformers::PerSubSlot(sub) = &b.transmit_beamformers else { panic!("{what}: multi shape expected") };
            // The wire form names the shape, and reads back to the same result.
            for (r, kind) in [(&a, "single"), (&b, "devices")] {
                let wire = serde_json::to_value(r).unwrap();
                assert_eq!(wire["kind"], kind, "{what}");
                assert_eq!(&serde_json::from_value::<SolveResult>(wire).unwrap(), r, "{what}: {kind} round trip");
            }
            for (s, slot) in sub.iter().enumerate() {
                assert_eq!(slot.len(), 1);
                for (x, y) in a.transmit_beamformers.beam(s, 0).iter().zip(&slot[0]) {
                    assert!(close(x[0], y[0], 1e-9) && close(x[1], y[1], 1e-9), "{what}: beam of slot {s}");
                }
            }
            let schedule = b.schedule.as_ref().unwrap();
            assert!(schedule.iter().all(|row| row == &vec![1.0]), "{what}");
            assert!(close(a.metrics.avg_secrecy_rate_bps_hz, b.metrics.objective_bps_hz, 1e-9), "{what}");
            assert!(close(a.metrics.avg_secrecy_rate_bps_hz, b.metrics.avg_secrecy_rate_bps_hz, 1e-9), "{what}");
            let per = &b.metrics.per_device.as_ref().unwrap()[0];
            assert_eq!(per.per_slot, a.metrics.per_slot, "{what}");
            assert!(b.metrics.per_slot.device_rate_bps_hz.is_none(), "{what}: §8 per_slot keeps two arrays");
            match (a.upper_bound_bps_hz, b.upper_bound_bps_hz) {
                (Some(x), Some(y)) => assert!(close(x, y, 1e-9), "{what}: bound {x} vs {y}"),
                (x, y) => assert_eq!(x.is_some(), y.is_some(), "{what}"),
            }

            // Weight 3: the same trajectory and beams, the objective scaled.
            for (objective, scale) in [("max_min", 1.0 / 3.0), ("weighted_sum", 3.0)] {
                let mut weighted = multi.clone();
                weighted["devices"][0]["weight"] = json!(3.0);
                weighted["objective"] = json!(objective);
                let c = solve_value(&weighted);
                assert_eq!(c.trajectory_m, b.trajectory_m, "{what} {objective}");
                assert_eq!(c.transmit_beamformers, b.transmit_beamformers, "{what} {objective}");
                assert!(close(c.metrics.objective_bps_hz, scale * a.metrics.avg_secrecy_rate_bps_hz, 1e-9), "{what} {objective}");
            }
        }
    }
}

/// The dual function of fact 7, `(1/S) Σ_s max_k (λ_k/w_k) F[k][s]`.
fn dual(values: &[Vec<f64>], weights: &[f64], lambda: &[f64]) -> f64 {
    let slots = values[0].len();
    (0..slots).map(|s| (0..values.len()).map(|k| lambda[k] / weights[k] * values[k][s]).fold(f64::NEG_INFINITY, f64::max)).sum::<f64>()
        / slots as f64
}

/// The max–min LP's value equals the dual formula of fact 7, minimised directly over λ: for
/// K = 2 exactly (the dual is piecewise linear in λ₁, so its minimum is at a breakpoint), for
/// K = 3 over a fine grid of the simplex (never below the LP value, by weak duality, and within
/// the grid's resolution of it), and at the LP's own λ to solver accuracy.
#[test]
fn max_min_lp_value_equals_the_dual_minimum() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2024);
    for trial in 0..20 {
        let k_count = 2 + trial % 2;
        let slots = rng.random_range(3..25);
        let values: Vec<Vec<f64>> = (0..k_count).map(|_| (0..slots).map(|_| rng.random_range(0.0..8.0)).collect()).collect();
        let weights: Vec<f64> = (0..k_count).map(|_| rng.random_range(0.3..3.0)).collect();
        let lp = schedule::optimal(Objective::MaxMin, &weights, &values, &Budget::seconds(30.0));
        for row in &lp.fractions {
            assert!((row.iter().sum::<f64>() - 1.0).abs() <= 1e-12 && row.iter().all(|&a| a >= 0.0));
        }
        let at_lp_lambda = dual(&values, &weights, &lp.lambda);
        assert!(at_lp_lambda >= lp.value * (1.0 - 1e-12), "weak duality: {at_lp_lambda} < {}", lp.value);
        assert!(close(at_lp_lambda, lp.value, 1e-6), "trial {trial}: dual at λ_LP {at_lp_lambda} vs LP {}", lp.value);
        if k_count == 2 {
            let mut candidates = vec![0.0, 1.0];
            for s in 0..slots {
                let (u, v) = (values[0][s] / weights[0], values[1][s] / weights[1]);
                if u + v > 0.0 {
                    candidates.push(v / (u + v));
                }
            }
            let best = candidates.iter().map(|&l| dual(&values, &weights, &[l, 1.0 - l])).fold(f64::INFINITY, f64::min);
            assert!(close(best, lp.value, 1e-7), "trial {trial}: min over λ {best} vs LP {}", lp.value);
        } else {
            let n = 300;
            let mut best = f64::INFINITY;
            for i in 0..=n {
                for j in 0..=(n - i) {
                    let l = [i as f64 / n as f64, j as f64 / n as f64, (n - i - j) as f64 / n as f64];
                    let d = dual(&values, &weights, &l);
                    assert!(d >= lp.value * (1.0 - 1e-9), "trial {trial}: dual {d} below the LP value {}", lp.value);
                    best = best.min(d);
                }
            }
            // The dual is Lipschitz in λ with constant max F/w; a grid of step 1/n is that close.
            let lipschitz = values.iter().zip(&weights).map(|(v, w)| v.iter().copied().fold(0.0, f64::max) / w).fold(0.0, f64::max);
            assert!(best - lp.value <= 2.0 * lipschitz / n as f64, "trial {trial}: grid min {best} vs LP {}", lp.value);
        }
    }
}

/// Everything a multi-device result must satisfy (MODEL.md §8 checks), re-derived from the
/// trajectory, the schedule and the beams with the formulas of §1–2.
fn check_result(text: &str, r: &SolveResult) {
    let sc = parse_scenario(text).unwrap();
    let sys = System::new(&sc);
    let k_count = sys.device_count();
    let s_count = sys.slots;
    let tol = 1e-6;
    assert_eq!(r.trajectory_m.len(), s_count);
    let schedule = r.schedule.as_ref().expect("multi-device result has a schedule");
    assert_eq!(schedule.len(), s_count);
    for row in schedule {
        assert_eq!(row.len(), k_count);
        assert!((row.iter().sum::<f64>() - 1.0).abs() <= 1e-9, "{text}: row {row:?}");
        assert!(row.iter().all(|&a| a >= 0.0), "{text}: row {row:?}");
    }
    let q = &r.trajectory_m;
    if r.status == Status::Infeasible {
        return;
    }
    assert!((q[0][0] - sys.start_m[0]).abs() <= tol && (q[0][1] - sys.start_m[1]).abs() <= tol);
    for s in 0..s_count - 1 {
        assert!((q[s + 1][0] - q[s][0]).hypot(q[s + 1][1] - q[s][1]) <= sys.max_step_m * (1.0 + tol), "{text}: slot {s}");
    }
    assert!((sys.end_m[0] - q[s_count - 1][0]).hypot(sys.end_m[1] - q[s_count - 1][1]) <= sys.max_step_m * (1.0 + tol));
    let per_device = r.metrics.per_device.as_ref().unwrap();
    assert_eq!(per_device.len(), k_count);
    let mut rates = vec![0.0; k_count];
    let mut slot_sum = vec![0.0; s_count];
    for k in 0..k_count {
        let dsys = sys.for_device(k);
        let field = ChannelField::new(&dsys);
        let d = &sys.devices[k];
        for s in 0..s_count {
            let ch = field.at(s, q[s]);
            let w = cv(r.transmit_beamformers.beam(s, k));
            let u = cv(&r.receive_beamformers[s]);
            assert!(w.norm_squared() <= sys.power_w * (1.0 + tol), "{text}: power of ({k}, {s})");
            let (gd, ge, gs) = snrs(&sys, s, q[s], d.position_m[s], d.noise_w, &ch, &w, &u);
            // Sensing holds for every sub-slot beam, scheduled or not.
            assert!(gs >= sys.min_echo_snr * (1.0 - tol), "{text}: echo SNR of ({k}, {s}) {gs} < {}", sys.min_echo_snr);
            let sec = ((1.0 + gd).log2() - (1.0 + ge).log2()).max(0.0);
            let p = &per_device[k].per_slot;
            assert!(close(p.device_rate_bps_hz.as_ref().unwrap()[s], (1.0 + gd).log2(), 1e-9), "{text}: device rate ({k}, {s})");
            assert!(close(p.eve_rate_bps_hz.as_ref().unwrap()[s], (1.0 + ge).log2(), 1e-9), "{text}: eve rate ({k}, {s})");
            assert!(close(p.sensing_rate_bps_hz[s], (1.0 + gs).log2(), 1e-9), "{text}: sensing ({k}, {s})");
            let share = schedule[s][k] * sec;
            assert!(close(p.secrecy_rate_bps_hz[s], share, 1e-9), "{text}: a·R of ({k}, {s})");
            rates[k] += share / s_count as f64;
            slot_sum[s] += share;
        }
        assert!(close(per_device[k].avg_secrecy_rate_bps_hz, rates[k], 1e-9), "{text}: R̄_{k}");
    }
    for s in 0..s_count {
        assert!(close(r.metrics.per_slot.secrecy_rate_bps_hz[s], slot_sum[s], 1e-9), "{text}: slot {s} sum");
    }
    let weights: Vec<f64> = sys.devices.iter().map(|d| d.weight).collect();
    let objective = match sys.objective {
        Objective::MaxMin => rates.iter().zip(&weights).map(|(r, w)| r / w).fold(f64::INFINITY, f64::min),
        Objective::WeightedSum => rates.iter().zip(&weights).map(|(r, w)| r * w).sum(),
    };
    assert!(close(r.metrics.objective_bps_hz, objective, 1e-9), "{text}: objective {} vs {objective}", r.metrics.objective_bps_hz);
    assert!(close(r.metrics.avg_secrecy_rate_bps_hz, rates.iter().sum(), 1e-9));
    assert!(close(r.metrics.min_device_secrecy_rate_bps_hz.unwrap(), rates.iter().copied().fold(f64::INFINITY, f64::min), 1e-9));
    if let Some(ub) = r.upper_bound_bps_hz {
        assert!(ub >= r.metrics.objective_bps_hz * (1.0 - 1e-9) - 1e-12, "{text}: bound {ub} < objective {}", r.metrics.objective_bps_hz);
    }
    for pair in r.convergence.windows(2) {
        assert!(pair[1].objective_bps_hz >= pair[0].objective_bps_hz * (1.0 - 1e-12) - 1e-12, "{text}: objective fell {pair:?}");
    }
    if let Some(last) = r.convergence.last() {
        assert!(close(last.objective_bps_hz, r.metrics.objective_bps_hz, 1e-6), "{text}: history ends at {} vs {}", last.objective_bps_hz, r.metrics.objective_bps_hz);
    }
}

fn random_scenario(seed: u64, algorithm: &str) -> String {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let k_count = rng.random_range(2..5);
    let slots: usize = rng.random_range(6..16);
    let mut devices: Vec<Value> = (0..k_count)
        .map(|_| json!({"position_m": [rng.random_range(-10.0..70.0), rng.random_range(-10.0..50.0)], "weight": rng.random_range(0.3..3.0)}))
        .collect();
    if rng.random_bool(0.3) {
        // A moving device: a straight track across the area.
        let (from, to) = ([rng.random_range(-10.0..70.0), rng.random_range(-10.0..50.0)], [rng.random_range(-10.0..70.0), rng.random_range(-10.0..50.0)]);
        let track: Vec<[f64; 2]> = (0..slots).map(|s| {
            let t = s as f64 / slots as f64;
            [from[0] + t * (to[0] - from[0]), from[1] + t * (to[1] - from[1])]
        }).collect();
        devices[0] = json!({"track_m": track, "weight": 1.0});
    }
    let model = if rng.random_bool(0.5) { "los" } else { "rician" };
    let objective = if rng.random_bool(0.5) { "max_min" } else { "weighted_sum" };
    let tx_antennas = [4, 8, 16][rng.random_range(0..3)];
    json!({
        "devices": devices, "objective": objective,
        "channel": {"model": model, "seed": rng.random_range(0..1000)},
        "uav": {"tx_antennas": tx_antennas},
        "time": {"slots": slots},
        "sensing": {"min_rate_bps_hz": rng.random_range(2.0..10.0)},
        "solver": {"algorithm": algorithm, "max_iterations": 30}
    })
    .to_string()
}

proptest! {
    #![proptest_config(crate::helpers::seeded::proptest_config(12))]

    /// Random multi-device scenarios: no panic; every constraint holds for every sub-slot beam;
    /// schedule rows sum to 1; every metric re-derives; the bound is above the objective; the
    /// history never falls; `joint` ends at least as high as `straight`.
    #[test]
    fn random_multi_device_scenarios_hold_every_check(seed in any::<u64>()) {
        let mut joint_value = None;
        for alg in ["joint", "straight", "hover", "mrt", "ao"] {
            let text = random_scenario(seed, alg);
            let sc = parse_scenario(&text).unwrap();
            let r = solver::solve(&sc, &Control::new(60.0), &mut NoObserver, ReportOptions::default());
            check_result(&text, &r);
            match alg {
                "joint" => joint_value = Some((r.status, r.metrics.objective_bps_hz)),
                "straight" if r.status != Status::Infeasible => {
                    let (status, joint) = joint_value.unwrap();
                    prop_assert!(status != Status::Infeasible);
                    prop_assert!(joint >= r.metrics.objective_bps_hz * (1.0 - 1e-9), "{text}: joint {joint} < straight {}", r.metrics.objective_bps_hz);
                }
                _ => {}
            }
        }
    }
}

/// `weighted_sum` where one device's weighted value dominates every slot gives that device every
/// slot and matches its one-device solve.
#[test]
fn dominant_weight_takes_every_slot_and_matches_the_single_device() {
    for model in ["los", "rician"] {
        for alg in ["straight", "joint"] {
            let main = json!({"position_m": [12.0, 22.0]});
            let multi = json!({"channel": {"model": model}, "objective": "weighted_sum", "solver": {"algorithm": alg},
                               "devices": [{"position_m": [12.0, 22.0], "weight": 1.0}, {"position_m": [45.0, 10.0], "weight": 1e-6}]});
            let single = json!({"channel": {"model": model}, "solver": {"algorithm": alg}, "device": main});
            let m = solve_value(&multi);
            let s = solve_value(&single);
            check_result(&multi.to_string(), &m);
            assert!(m.schedule.as_ref().unwrap().iter().all(|row| row[0] == 1.0 && row[1] == 0.0), "{model}/{alg}: {:?}", m.schedule);
            let rel = if alg == "straight" { 1e-9 } else { 2e-3 };
            assert!(
                close(m.metrics.objective_bps_hz, s.metrics.avg_secrecy_rate_bps_hz, rel),
                "{model}/{alg}: {} vs single {}",
                m.metrics.objective_bps_hz,
                s.metrics.avg_secrecy_rate_bps_hz
            );
        }
    }
}

/// `joint` ends at least as high as each of its starts run alone with the same budget, and as
/// high as the `straight` and `hover` baselines; the bound stays above it.
#[test]
fn joint_beats_its_starts_alone() {
    for objective in ["max_min", "weighted_sum"] {
        let base = json!({"channel": {"model": "los"}, "objective": objective,
                          "devices": [{"position_m": [5.0, 25.0], "weight": 2.0}, {"position_m": [55.0, 5.0]}, {"position_m": [35.0, 45.0]}, {"position_m": [60.0, 40.0], "weight": 0.5}]});
        let run = |alg: &str| {
            let mut v = base.clone();
            v["solver"] = json!({"algorithm": alg});
            solve_value(&v)
        };
        let joint = run("joint");
        let sc = parse_scenario(&base.to_string()).unwrap();
        let alone = solver::joint_starts_alone(&sc, &Control::new(120.0)).expect("several devices");
        assert!(alone.len() >= 3, "line, a tour and hover at least: {alone:?}");
        assert!(alone.iter().any(|(l, _)| l.starts_with("tour")), "{alone:?}");
        for (label, value) in &alone {
            assert!(joint.metrics.objective_bps_hz >= value * (1.0 - 1e-12), "{objective}: joint {} < start {label} alone {value}", joint.metrics.objective_bps_hz);
        }
        for alg in ["straight", "hover"] {
            let other = run(alg);
            assert!(joint.metrics.objective_bps_hz >= other.metrics.objective_bps_hz, "{objective}: joint {} < {alg} {}", joint.metrics.objective_bps_hz, other.metrics.objective_bps_hz);
        }
        let ub = joint.upper_bound_bps_hz.unwrap();
        assert!(ub >= joint.metrics.objective_bps_hz);
    }
}

/// Issue 18's class, drawn more widely than the survey's: K = 2..4 devices at least 60 m apart
/// in [−30, 130] × [−70, 70] m around a 100 m route, weights in [0.3, 3], a slow UAV (12–25 m/s,
/// 0.5 s slots, S = 16..30), LoS or Rician, Γ in [2, 6], `max_min`.
fn far_apart_scenario(seed: u64) -> String {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let k_count = rng.random_range(2..5);
    let mut points: Vec<[f64; 2]> = Vec::new();
    while points.len() < k_count {
        let p = [rng.random_range(-30.0..130.0), rng.random_range(-70.0..70.0)];
        if points.iter().all(|q| (p[0] - q[0]).hypot(p[1] - q[1]) >= 60.0) {
            points.push(p);
        }
    }
    let devices: Vec<Value> = points.iter().map(|p| json!({"position_m": p, "weight": rng.random_range(0.3..3.0)})).collect();
    let model = if rng.random_bool(0.7) { "los" } else { "rician" };
    json!({
        "devices": devices, "objective": "max_min",
        "channel": {"model": model, "seed": rng.random_range(0..1000)},
        "uav": {"start_m": [0, 0], "end_m": [100, 0], "max_speed_mps": rng.random_range(12.0..25.0)},
        "time": {"slots": rng.random_range(16..31), "slot_duration_s": 0.5},
        "sensing": {"min_rate_bps_hz": rng.random_range(2.0..6.0)}
    })
    .to_string()
}

/// Far-apart devices, unequal weights and slow UAVs (issue 18): every check of
/// [`check_result`]; `joint` at least as high as `straight`, `hover` and each of its starts run
/// alone. The class does what it is for: in at least a third of the layouts `joint` ends with
/// every device's weighted rate equal (to 1e-6), the point where the old step stalled.
#[test]
fn far_apart_devices_with_slow_uavs_hold_every_check() {
    let layouts = 8;
    let mut pinned = 0;
    for seed in 0..layouts {
        let base = far_apart_scenario(0x18_0000 + seed);
        let run = |alg: &str| {
            let mut v: Value = serde_json::from_str(&base).unwrap();
            v["solver"] = json!({"algorithm": alg});
            let text = v.to_string();
            let r = solve_value(&v);
            check_result(&text, &r);
            r
        };
        let joint = run("joint");
        if joint.status == Status::Infeasible {
            continue;
        }
        let value = joint.metrics.objective_bps_hz;
        for alg in ["straight", "hover"] {
            let other = run(alg);
            assert!(value >= other.metrics.objective_bps_hz * (1.0 - 1e-9), "{base}: joint {value} < {alg} {}", other.metrics.objective_bps_hz);
        }
        let sc = parse_scenario(&base).unwrap();
        for (label, alone) in solver::joint_starts_alone(&sc, &Control::new(120.0)).expect("several devices") {
            assert!(value >= alone * (1.0 - 1e-12), "{base}: joint {value} < start {label} alone {alone}");
        }
        let weighted: Vec<f64> = joint.metrics.per_device.as_ref().unwrap().iter().zip(sc.devices.as_ref().unwrap()).map(|(d, dev)| d.avg_secrecy_rate_bps_hz / dev.weight).collect();
        let (lo, hi) = weighted.iter().fold((f64::INFINITY, 0.0_f64), |(lo, hi), &w| (lo.min(w), hi.max(w)));
        if hi - lo <= 1e-6 * hi {
            pinned += 1;
        }
    }
    assert!(3 * pinned >= layouts, "only {pinned} of {layouts} far-apart layouts end with every device active");
}

/// `joint` ends within 0.5% of the longer run (`multi::longer_run`: its starts, every device's
/// hover point and tours in every order, each ascended alone to tolerance 1e-9) on issue 18's
/// scenario and on seeded layouts of the survey's far-apart class. Before the schedule moved
/// with the trajectory, issue 18's scenario ended 5.8% below.
#[test]
fn joint_ends_within_half_a_percent_of_the_longer_run() {
    let issue = json!({"channel": {"model": "los"}, "objective": "max_min",
        "uav": {"start_m": [0, 0], "end_m": [100, 0], "max_speed_mps": 20},
        "time": {"slots": 30, "slot_duration_s": 0.5}, "sensing": {"min_rate_bps_hz": 4},
        "devices": [{"position_m": [0, 50], "weight": 1}, {"position_m": [100, 50], "weight": 1},
                    {"position_m": [100, -50], "weight": 2}, {"position_m": [0, -50], "weight": 0.5}]})
    .to_string();
    let mut texts = vec![issue];
    texts.extend([(3, 3000), (3, 3001), (4, 4000), (4, 4001)].map(|(k, seed)| isac_uav::bench::far_apart_layout(k, seed)));
    for text in &texts {
        let sc = parse_scenario(text).unwrap();
        let r = solver::solve(&sc, &Control::new(120.0), &mut NoObserver, ReportOptions::default());
        assert_ne!(r.status, Status::Infeasible, "{text}");
        let (label, longer) = solver::multi::longer_run(&sc, &Control::new(600.0)).expect("feasible");
        let value = r.metrics.objective_bps_hz;
        assert!(value >= longer * (1.0 - 5e-3), "{text}: joint {value} is {:.2}% below the longer run's {longer} (from {label})", 100.0 * (longer - value) / longer);
    }
}

#[test]
fn bad_device_lists_name_their_paths() {
    let has = |errs: &[FieldError], path: &str, needle: &str| {
        assert!(errs.iter().any(|e| e.path == path && e.message.contains(needle)), "want `{path}: …{needle}…` in {errs:?}");
    };
    has(&errors(r#"{"device":{},"devices":[{}]}"#), "devices", "at most one of `device` and `devices`");
    has(&errors(r#"{"devices":[]}"#), "devices", "1..=64");
    let many = format!(r#"{{"devices":[{}]}}"#, vec!["{}"; 65].join(","));
    has(&errors(&many), "devices", "got 65");
    let errs = errors(r#"{"time":{"slots":3},"devices":[{"weight":0},{"weight":-1},{"track_m":[[0,0],[1,1]]},{"weight":2e7}]}"#);
    has(&errs, "devices[0].weight", "got 0");
    has(&errs, "devices[1].weight", "got -1");
    has(&errs, "devices[2].track_m", "exactly time.slots = 3 points, got 2");
    has(&errs, "devices[3].weight", "got 20000000");
    has(&errors(r#"{"devices":[{"position_m":[1,2],"colour":"red"}]}"#), "devices[0].colour", "unknown field `colour`");
    has(&errors(r#"{"objective":"fairest"}"#), "objective", "unknown variant");
    has(&errors(r#"{"devices":[[1,2]]}"#), "devices[0]", "must be an object");
}

#[test]
fn sweeps_index_device_arrays_and_take_the_objective() {
    use isac_uav::sweep::{plan, SweepRequest};
    let base = json!({"channel": {"model": "los"}, "devices": [{"position_m": [10, 20]}, {"position_m": [40, 10]}]});
    let req = |parameter: &str, values: Vec<Value>| -> SweepRequest {
        serde_json::from_value(json!({"base": base, "parameter": parameter, "values": values, "algorithms": ["straight"]})).unwrap()
    };
    let p = plan(&req("devices.1.weight", vec![json!(0.5), json!(2.0)])).unwrap();
    let weights: Vec<f64> = p.points.iter().map(|pt| pt.scenario.devices.as_ref().unwrap()[1].weight).collect();
    assert_eq!(weights, vec![0.5, 2.0]);
    let p = plan(&req("devices.0.position_m", vec![json!([1.0, 2.0])])).unwrap();
    assert_eq!(p.points[0].scenario.devices.as_ref().unwrap()[0].position_m, Some([1.0, 2.0]));
    let p = plan(&req("objective", vec![json!("max_min"), json!("weighted_sum")])).unwrap();
    assert_eq!(p.points[1].scenario.objective, Objective::WeightedSum);
    let err = plan(&req("devices.5.weight", vec![json!(1.0)])).unwrap_err();
    assert!(err.iter().any(|e| e.path == "parameter" && e.message.contains("2 entries")), "{err:?}");
    let err = plan(&req("devices.1.weight", vec![json!(-1.0)])).unwrap_err();
    assert!(err.iter().any(|e| e.path == "values[0]" && e.message.contains("devices[1].weight")), "{err:?}");
}

#[test]
fn cli_solves_devices_and_rejects_bad_lists_with_exit_2() {
    let bin = env!("CARGO_BIN_EXE_isac-uav");
    let run = |input: &str| {
        use std::io::Write;
        let mut child = std::process::Command::new(bin)
            .args(["solve", "-"])
            .stdin(std::process::Stdio::piped())
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        child.stdin.take().unwrap().write_all(input.as_bytes()).unwrap();
        child.wait_with_output().unwrap()
    };
    let out = run(r#"{"channel":{"model":"los"},"time":{"slots":12},"devices":[{"position_m":[10,20]},{"position_m":[40,5]}]}"#);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["schedule"].as_array().unwrap().len(), 12);
    assert_eq!(v["kind"], "devices", "a multi-device result says so");
    assert_eq!(v["transmit_beamformers"][0].as_array().unwrap().len(), 2);
    assert_eq!(v["transmit_beamformers"][0][1].as_array().unwrap().len(), 16);
    assert_eq!(v["metrics"]["per_device"].as_array().unwrap().len(), 2);
    assert!(v["metrics"]["objective_bps_hz"].as_f64().unwrap() <= v["upper_bound_bps_hz"].as_f64().unwrap());
    let bad = run(r#"{"time":{"slots":3},"devices":[{},{},{"track_m":[[0,0]]}]}"#);
    assert_eq!(bad.status.code(), Some(2));
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.contains("devices[2].track_m"), "{err}");
}

#[tokio::test]
async fn http_runs_a_multi_device_job_with_progress_and_rejects_bad_lists() {
    use isac_uav::service::{self, Config};
    let server = service::spawn(Config { addr: "127.0.0.1:0".into(), workers: 1, queue_capacity: 8, ..Config::default() }).await.unwrap();
    let base = server.url();
    let client = reqwest::Client::builder().timeout(Duration::from_secs(60)).build().unwrap();
    let bad = client
        .post(format!("{base}/v1/jobs"))
        .json(&json!({"devices": [{"weight": 0}], "device": {}}))
        .send()
        .await
        .unwrap();
    assert_eq!(bad.status(), 422);
    let body: Value = bad.json().await.unwrap();
    let text = body.to_string();
    assert!(text.contains("devices[0].weight") && text.contains("at most one of `device` and `devices`"), "{text}");

    let scenario = json!({"channel": {"model": "los"}, "time": {"slots": 20}, "objective": "max_min",
                          "devices": [{"position_m": [10, 20]}, {"position_m": [45, 8], "weight": 2}, {"position_m": [30, 45]}]});
    let resp = client.post(format!("{base}/v1/solve")).json(&scenario).send().await.unwrap();
    assert_eq!(resp.status(), 200);
    let result: Value = resp.json().await.unwrap();
    assert_eq!(result["objective"], "max_min");
    let r: SolveResult = serde_json::from_value(result.clone()).unwrap();
    check_result(&scenario.to_string(), &r);

    // The job route with SSE progress: iteration events carry the objective.
    let accepted: Value = client.post(format!("{base}/v1/jobs")).json(&scenario).send().await.unwrap().json().await.unwrap();
    let id = accepted["id"].as_str().unwrap();
    let events = client.get(format!("{base}/v1/jobs/{id}/events")).send().await.unwrap().text().await.unwrap();
    assert!(events.contains("objective_bps_hz"), "{events}");
    let job: Value = client.get(format!("{base}/v1/jobs/{id}?wait_ms=20000")).send().await.unwrap().json().await.unwrap();
    assert_eq!(job["state"], "succeeded", "{job}");
    assert!((job["result"]["metrics"]["objective_bps_hz"].as_f64().unwrap() - r.metrics.objective_bps_hz).abs() < 1e-9);
    let plot = client.get(format!("{base}/v1/jobs/{id}/plots/schedule.svg")).send().await.unwrap();
    assert_eq!(plot.status(), 200);
    let svg = plot.text().await.unwrap();
    assert!(svg.contains("<svg") && svg.contains("d3"), "schedule legend names every device");
    let one: Value = client.post(format!("{base}/v1/jobs")).json(&json!({"channel": {"model": "los"}, "time": {"slots": 8}})).send().await.unwrap().json().await.unwrap();
    let one_id = one["id"].as_str().unwrap();
    // `wait_ms` returns at the next change of state; a few rounds reach the end.
    for _ in 0..20 {
        let j: Value = client.get(format!("{base}/v1/jobs/{one_id}?wait_ms=5000")).send().await.unwrap().json().await.unwrap();
        if j["state"] == "succeeded" {
            break;
        }
    }
    let none = client.get(format!("{base}/v1/jobs/{one_id}/plots/schedule.svg")).send().await.unwrap();
    assert_eq!(none.status(), 404);
    server.shutdown().await;
}
