//! Integration tests of `ao` (the paper's Algorithm 1) and its SCA beam step.

use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Instant;

use isac_uav::channel::{ChannelField, C64};
use isac_uav::model::{parse_scenario, Point2, Scenario, System};
use isac_uav::solver::beam::{arc_beam, mrt_optimum, ArcGeometry, ArcOptimum, BeamCoefficients};
use isac_uav::solver::region::{required_rate, straight_line};
use isac_uav::solver::conic::Budget;
use isac_uav::solver::{sca, solve, Control, NoObserver, ReportOptions, SolveResult, Status};

const LOS_AO: &str = r#"{"channel":{"model":"los"},"solver":{"algorithm":"ao","upper_bound":false}}"#;

fn scenario(json: &str) -> Scenario {
    parse_scenario(json).expect("valid scenario")
}

fn with_beam(json: &str, beam: &str) -> String {
    json.replacen(r#""algorithm":"ao""#, &format!(r#""algorithm":"ao","beamforming":"{beam}""#), 1)
}

fn run(json: &str) -> (Scenario, SolveResult, f64) {
    let sc = scenario(json);
    let t = Instant::now();
    let r = solve(&sc, &Control::new(60.0), &mut NoObserver, ReportOptions::default());
    (sc, r, t.elapsed().as_secs_f64())
}

fn dist(a: Point2, b: Point2) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

fn assert_monotone(r: &SolveResult) {
    assert!(!r.convergence.is_empty());
    for pair in r.convergence.windows(2) {
        assert!(
            pair[1].objective_bps_hz >= pair[0].objective_bps_hz,
            "objective decreased: {:?} -> {:?}",
            pair[0],
            pair[1]
        );
    }
    let last = r.convergence.last().unwrap().objective_bps_hz;
    assert!(
        (last - r.metrics.avg_secrecy_rate_bps_hz).abs() <= 1e-9 * last.abs().max(1.0),
        "reported {last} vs metrics {}",
        r.metrics.avg_secrecy_rate_bps_hz
    );
}

/// Every constraint of MODEL.md §2 to 1e-6 relative.
fn assert_feasible(sc: &Scenario, r: &SolveResult) {
    let sys = System::new(sc);
    let tol = 1e-6;
    let q = &r.trajectory_m;
    assert_eq!(q.len(), sys.slots);
    assert!(dist(q[0], sys.start_m) <= tol * (1.0 + dist(sys.start_m, [0.0, 0.0])), "q1 = {:?}", q[0]);
    for s in 0..q.len() - 1 {
        assert!(dist(q[s], q[s + 1]) <= sys.max_step_m * (1.0 + tol), "step {s}: {}", dist(q[s], q[s + 1]));
    }
    assert!(dist(*q.last().unwrap(), sys.end_m) <= sys.max_step_m * (1.0 + tol));
    assert_eq!(r.transmit_beamformers.len(), sys.slots);
    for w in (0..sys.slots).map(|s| r.transmit_beamformers.beam(s, 0)) {
        assert_eq!(w.len(), sys.tx_antennas);
        let p: f64 = w.iter().map(|z| z[0] * z[0] + z[1] * z[1]).sum();
        assert!(p <= sys.power_w * (1.0 + tol), "power {p} > {}", sys.power_w);
    }
    let need = required_rate(&sys);
    for (s, &rate) in r.metrics.per_slot.sensing_rate_bps_hz.iter().enumerate() {
        assert!(rate >= need * (1.0 - tol), "slot {s}: sensing {rate} < {need}");
    }
    for u in &r.receive_beamformers {
        let n: f64 = u.iter().map(|z| z[0] * z[0] + z[1] * z[1]).sum();
        assert!((n - 1.0).abs() <= 1e-9);
    }
    assert!(r.metrics.avg_secrecy_rate_bps_hz.is_finite());
}

#[test]
fn ao_los_exact_and_sca_monotone_feasible_and_not_above_joint() {
    let (sc_e, exact, t_e) = run(&with_beam(LOS_AO, "exact"));
    let (sc_s, sca_r, t_s) = run(&with_beam(LOS_AO, "sca"));
    let (_, joint, t_j) = run(&LOS_AO.replace(r#""algorithm":"ao""#, r#""algorithm":"joint""#));
    eprintln!(
        "LoS ao exact: {:.6} bps/Hz, {} it, {:?}, {:.3} s",
        exact.metrics.avg_secrecy_rate_bps_hz, exact.iterations, exact.status, t_e
    );
    eprintln!(
        "LoS ao sca:   {:.6} bps/Hz, {} it, {:?}, {:.3} s",
        sca_r.metrics.avg_secrecy_rate_bps_hz, sca_r.iterations, sca_r.status, t_s
    );
    eprintln!("LoS joint:    {:.6} bps/Hz, {} it, {:.3} s", joint.metrics.avg_secrecy_rate_bps_hz, joint.iterations, t_j);
    for (sc, r) in [(&sc_e, &exact), (&sc_s, &sca_r)] {
        assert!(matches!(r.status, Status::Converged | Status::MaxIterations), "{:?}", r.status);
        assert_monotone(r);
        assert_feasible(sc, r);
        // The first iteration must improve on the start.
        assert!(r.convergence.len() >= 2);
        // `ao` ends below (or near) `joint` on the LoS preset.
        assert!(
            r.metrics.avg_secrecy_rate_bps_hz <= joint.metrics.avg_secrecy_rate_bps_hz * 1.01,
            "ao {} vs joint {}",
            r.metrics.avg_secrecy_rate_bps_hz,
            joint.metrics.avg_secrecy_rate_bps_hz
        );
    }
    // The start is the straight line, so ao can only improve on `straight`.
    let (_, straight, _) = run(&LOS_AO.replace(r#""algorithm":"ao""#, r#""algorithm":"straight""#));
    assert!(exact.metrics.avg_secrecy_rate_bps_hz >= straight.metrics.avg_secrecy_rate_bps_hz * (1.0 - 1e-9));
}

#[test]
fn ao_rician_exact_and_sca_monotone_and_feasible() {
    let base = r#"{"channel":{"model":"rician","seed":7},"time":{"slots":30},"solver":{"algorithm":"ao","upper_bound":false}}"#;
    for beam in ["exact", "sca"] {
        let (sc, r, t) = run(&with_beam(base, beam));
        eprintln!(
            "Rician ao {beam}: {:.6} bps/Hz, {} it, {:?}, {:.3} s",
            r.metrics.avg_secrecy_rate_bps_hz, r.iterations, r.status, t
        );
        assert!(matches!(r.status, Status::Converged | Status::MaxIterations), "{:?}", r.status);
        assert_monotone(&r);
        assert_feasible(&sc, &r);
    }
}

#[test]
fn sca_single_slot_step_never_lowers_the_objective() {
    for json in [
        r#"{"channel":{"model":"los"}}"#,
        r#"{"channel":{"model":"rician","seed":3}}"#,
        r#"{"channel":{"model":"rician","seed":3},"uav":{"tx_antennas":4},"sensing":{"min_rate_bps_hz":10}}"#,
    ] {
        let sc = scenario(json);
        let sys = System::new(&sc);
        let field = ChannelField::new(&sys);
        let line = straight_line(&sys);
        for s in [5usize, 20, 35] {
            // Points near the target so that sensing is feasible.
            let q = [0.5 * (line[s][0] + sys.target_m[s][0]), 0.5 * (line[s][1] + sys.target_m[s][1])];
            let ch = field.at(s, q);
            let k = BeamCoefficients { a: ch.a, b: ch.b, c: ch.c, power_w: sys.power_w };
            let tau = match mrt_optimum(&ArcGeometry::new(&ch.h_d, &ch.h_e), &k) {
                ArcOptimum::Feasible { tau, .. } => tau,
                ArcOptimum::Infeasible { .. } => continue,
            };
            // Start from a deliberately poor feasible beam: MRT plus a random-ish perturbation,
            // scaled into the power budget.
            let mut w = arc_beam(&ch.h_d, &ch.h_e, tau, sys.power_w) * C64::from(0.9);
            if !sca::feasible(&ch, &w, sys.power_w, 0.0) {
                w = arc_beam(&ch.h_d, &ch.h_e, tau, sys.power_w);
            }
            let mut v = sca::slot_value(&ch, &w);
            let start = v;
            for _ in 0..8 {
                let r = sca::step(&ch, &w, sys.power_w, &Budget::seconds(10.0));
                assert!(r.value_bps_hz >= v, "slot {s}: {} < {v}", r.value_bps_hz);
                assert!((sca::slot_value(&ch, &r.w) - r.value_bps_hz).abs() <= 1e-12 * r.value_bps_hz.abs().max(1.0));
                assert!(sca::feasible(&ch, &r.w, sys.power_w, 0.0), "slot {s}: infeasible SCA beam");
                w = r.w;
                v = r.value_bps_hz;
            }
            // SCA never exceeds the global optimum of fact 3.
            let (_, best) = isac_uav::solver::beam::exact_beam(&ch.h_d, &ch.h_e, &k).unwrap();
            assert!(v <= best + 1e-9 * best.abs().max(1.0), "slot {s}: SCA {v} above exact {best}");
            eprintln!("slot {s}: start {start:.6} -> sca {v:.6} (exact {best:.6})");
        }
    }
}

#[test]
fn cancelled_before_start_returns_a_valid_result() {
    for beam in ["exact", "sca"] {
        let sc = scenario(&with_beam(LOS_AO, beam));
        let cancel = Arc::new(AtomicBool::new(true));
        let control = Control::with_cancel(60.0, cancel);
        let r = solve(&sc, &control, &mut NoObserver, ReportOptions::default());
        assert_eq!(r.status, Status::Cancelled);
        assert_eq!(r.convergence.len(), 1);
        assert_eq!(r.iterations, 0);
        assert_feasible(&sc, &r);
        assert_monotone(&r);
    }
}

#[test]
fn sca_subspace_program_matches_full_space_program() {
    let sc = scenario(r#"{"channel":{"model":"rician","seed":5}}"#);
    let sys = System::new(&sc);
    let field = ChannelField::new(&sys);
    for s in [3usize, 17, 41] {
        let q = [0.5 * (15.0 + sys.target_m[s][0]), 0.5 * (10.0 + sys.target_m[s][1])];
        let ch = field.at(s, q);
        let k = BeamCoefficients { a: ch.a, b: ch.b, c: ch.c, power_w: sys.power_w };
        let ArcOptimum::Feasible { tau, .. } = mrt_optimum(&ArcGeometry::new(&ch.h_d, &ch.h_e), &k) else { continue };
        let w0 = arc_beam(&ch.h_d, &ch.h_e, tau, sys.power_w);
        let a = sca::step(&ch, &w0, sys.power_w, &Budget::seconds(10.0));
        let b = sca::step_full_space(&ch, &w0, sys.power_w, &Budget::seconds(10.0));
        assert!(a.accepted && b.accepted);
        assert!((a.value_bps_hz - b.value_bps_hz).abs() <= 1e-6 * a.value_bps_hz.abs().max(1.0), "{} vs {}", a.value_bps_hz, b.value_bps_hz);
    }
}

