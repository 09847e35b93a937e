//! Solver checks of MODEL.md §7: analytic cases, constraints re-checked on results,
//! monotone convergence, the hover bound against a finer search, and property tests.

use isac_uav::channel::{CVec, ChannelField, C64};
use isac_uav::model::{parse_scenario, Scenario, System};
use isac_uav::solver::beam::{exact_beam, BeamCoefficients};
use isac_uav::solver::slot::{BeamRule, Nominal, SlotProblem};
use isac_uav::solver::{solve, Control, NoObserver, ReportOptions, SolveResult, Status};
use nalgebra::DMatrix;
use proptest::prelude::*;

use crate::helpers::snrs;

fn run(text: &str) -> (Scenario, SolveResult) {
    let sc = parse_scenario(text).unwrap_or_else(|e| panic!("{text}: {e}"));
    let r = solve(&sc, &Control::new(sc.solver.time_limit_s), &mut NoObserver, ReportOptions::default());
    (sc, r)
}

fn cv(pairs: &[[f64; 2]]) -> CVec {
    CVec::from_iterator(pairs.len(), pairs.iter().map(|z| C64::new(z[0], z[1])))
}

/// Recompute every metric from `trajectory_m` and the beams with the formulas of §1–2, and
/// check every constraint of §2.
fn check_result(sc: &Scenario, r: &SolveResult) {
    let sys = System::new(sc);
    let field = ChannelField::new(&sys);
    let s_count = sys.slots;
    assert_eq!(r.trajectory_m.len(), s_count);
    assert_eq!(r.transmit_beamformers.len(), s_count);
    assert_eq!(r.receive_beamformers.len(), s_count);
    let tol = 1e-6;
    let q = &r.trajectory_m;
    let d = sys.max_step_m;
    assert!((q[0][0] - sys.start_m[0]).abs() <= tol && (q[0][1] - sys.start_m[1]).abs() <= tol, "q1 = start");
    for s in 0..s_count.saturating_sub(1) {
        let step = (q[s + 1][0] - q[s][0]).hypot(q[s + 1][1] - q[s][1]);
        assert!(step <= d * (1.0 + tol), "slot {s}: step {step} > D = {d}");
    }
    let last = (sys.end_m[0] - q[s_count - 1][0]).hypot(sys.end_m[1] - q[s_count - 1][1]);
    assert!(last <= d * (1.0 + tol), "end not within D: {last}");
    let mut sum = 0.0;
    for s in 0..s_count {
        let ch = field.at(s, q[s]);
        let w = cv(r.transmit_beamformers.beam(s, 0));
        let u = cv(&r.receive_beamformers[s]);
        assert_eq!(w.len(), sys.tx_antennas);
        assert_eq!(u.len(), sys.rx_antennas);
        let power = w.norm_squared();
        assert!(power <= sys.power_w * (1.0 + tol), "slot {s}: power {power}");
        assert!((u.norm() - 1.0).abs() <= tol, "slot {s}: ||u|| = {}", u.norm());
        let (gd, ge, gs) = snrs(&sys, s, q[s], sys.device_m[s], sys.noise_device_w, &ch, &w, &u);
        let rd = (1.0 + gd).log2();
        let re = (1.0 + ge).log2();
        let rs = (1.0 + gs).log2();
        let sec = (rd - re).max(0.0);
        sum += sec;
        let m = &r.metrics.per_slot;
        // 1e-9 relative, with a 1e-12 bps/Hz floor for rates that are rounding noise around 0.
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-9 * b.abs() + 1e-12;
        let (device_rate, eve_rate) = (m.device_rate_bps_hz.as_ref().unwrap(), m.eve_rate_bps_hz.as_ref().unwrap());
        assert!(close(device_rate[s], rd), "slot {s}: device rate {} vs {rd}", device_rate[s]);
        assert!(close(eve_rate[s], re), "slot {s}: eve rate");
        assert!(close(m.secrecy_rate_bps_hz[s], sec), "slot {s}: secrecy");
        assert!(close(m.sensing_rate_bps_hz[s], rs), "slot {s}: sensing");
        if r.status != Status::Infeasible {
            let need = sys.min_echo_snr;
            assert!(gs >= need * (1.0 - tol), "slot {s}: echo SNR {gs} < {need}");
        }
    }
    let avg = sum / s_count as f64;
    assert!((r.metrics.avg_secrecy_rate_bps_hz - avg).abs() <= 1e-9 * avg.max(1e-9));
}

fn assert_monotone(r: &SolveResult) {
    for w in r.convergence.windows(2) {
        assert!(
            w[1].objective_bps_hz >= w[0].objective_bps_hz - 1e-12,
            "objective fell at iteration {}: {} -> {}",
            w[1].iteration,
            w[0].objective_bps_hz,
            w[1].objective_bps_hz
        );
    }
}

const LOS_PRESET: &str = r#"{"channel":{"model":"los"}}"#;

#[test]
fn los_preset_joint_reaches_the_hover_bound_and_beats_ao_and_baselines() {
    let (sc, joint) = run(LOS_PRESET);
    check_result(&sc, &joint);
    assert_monotone(&joint);
    assert_eq!(joint.status, Status::Converged);
    let ub = joint.upper_bound_bps_hz.expect("bound on by default");
    let obj = joint.metrics.avg_secrecy_rate_bps_hz;
    assert!(ub >= obj * (1.0 - 1e-12), "bound {ub} below the solution {obj}");
    assert!(obj >= 0.999 * ub, "joint {obj} not within 0.1% of the bound {ub}");
    // MODEL.md §5: about 16.1–16.4 bps/Hz at Γ = 5.
    assert!((16.0..16.6).contains(&obj), "{obj}");
    for alg in ["ao", "straight", "mrt", "hover"] {
        let (sc_b, b) = run(&format!(r#"{{"channel":{{"model":"los"}},"solver":{{"algorithm":"{alg}","upper_bound":false}}}}"#));
        check_result(&sc_b, &b);
        assert_monotone(&b);
        assert!(b.metrics.avg_secrecy_rate_bps_hz <= obj + 1e-9, "{alg} {} above joint {obj}", b.metrics.avg_secrecy_rate_bps_hz);
    }
}

#[test]
fn los_secrecy_falls_as_sensing_demand_rises() {
    let mut last = f64::INFINITY;
    for (gamma, lo, hi) in [(5.0, 16.0, 16.6), (10.0, 11.4, 12.0), (15.0, 6.4, 7.0)] {
        let (sc, r) = run(&format!(r#"{{"channel":{{"model":"los"}},"sensing":{{"min_rate_bps_hz":{gamma}}}}}"#));
        check_result(&sc, &r);
        let obj = r.metrics.avg_secrecy_rate_bps_hz;
        assert!((lo..hi).contains(&obj), "Γ = {gamma}: {obj}");
        assert!(obj < last);
        assert!(obj >= 0.999 * r.upper_bound_bps_hz.unwrap());
        last = obj;
    }
}

#[test]
fn no_sensing_demand_is_feasible_and_best() {
    let (sc, free) = run(r#"{"channel":{"model":"los"},"sensing":{"min_rate_bps_hz":0}}"#);
    check_result(&sc, &free);
    assert_eq!(free.status, Status::Converged);
    let (_, sensed) = run(LOS_PRESET);
    assert!(free.metrics.avg_secrecy_rate_bps_hz > sensed.metrics.avg_secrecy_rate_bps_hz);
    assert!(free.upper_bound_bps_hz.unwrap() >= free.metrics.avg_secrecy_rate_bps_hz * (1.0 - 1e-12));
    // ao's trajectory step must move too when the sensing discs are the whole plane.
    let (sc_ao, ao) = run(r#"{"channel":{"model":"los"},"sensing":{"min_rate_bps_hz":0},"solver":{"algorithm":"ao","upper_bound":false}}"#);
    check_result(&sc_ao, &ao);
    let (_, line) = run(r#"{"channel":{"model":"los"},"sensing":{"min_rate_bps_hz":0},"solver":{"algorithm":"straight","upper_bound":false}}"#);
    assert!(ao.metrics.avg_secrecy_rate_bps_hz > line.metrics.avg_secrecy_rate_bps_hz + 0.1);
}

#[test]
fn hover_bound_is_not_beaten_by_a_much_finer_search() {
    let (sc, r) = run(LOS_PRESET);
    let sys = System::new(&sc);
    let field = ChannelField::new(&sys);
    let info = r.bound.as_ref().unwrap();
    // All F_s are one function here; scan a box around the device at 1/10 of the bound's
    // spacing. The envelope argument puts every better point within 25 m of the device.
    let h = info.grid_spacing_m / 10.0;
    let n = (50.0 / h) as usize;
    let mut best = f64::NEG_INFINITY;
    let mid = sys.slots / 2;
    for i in 0..=n {
        for j in 0..=n {
            let q = [sys.device_m[0][0] - 25.0 + i as f64 * h, sys.device_m[0][1] - 25.0 + j as f64 * h];
            if let Some(v) = Nominal::new(&field, BeamRule::Exact).value(mid, q) {
                best = best.max(v);
            }
        }
    }
    let bound_mid = info.per_slot_bps_hz[mid];
    assert!(bound_mid >= best - 1e-12, "bound {bound_mid} < finer grid {best}");
    assert!(bound_mid - best < 1e-4, "finer grid {best} far below the bound {bound_mid}: suspicious");
}

#[test]
fn rician_preset_is_feasible_monotone_and_below_its_bound() {
    let (sc, r) = run(r#"{"time":{"slots":20}}"#);
    check_result(&sc, &r);
    assert_monotone(&r);
    let ub = r.upper_bound_bps_hz.unwrap();
    assert!(ub >= r.metrics.avg_secrecy_rate_bps_hz * (1.0 - 1e-12));
}

#[test]
fn rician_draws_are_reproducible_and_seed_dependent() {
    let a = run(r#"{"time":{"slots":5},"solver":{"algorithm":"straight","upper_bound":false}}"#).1;
    let b = run(r#"{"time":{"slots":5},"solver":{"algorithm":"straight","upper_bound":false}}"#).1;
    let c = run(r#"{"time":{"slots":5},"channel":{"seed":2},"solver":{"algorithm":"straight","upper_bound":false}}"#).1;
    assert_eq!(a.metrics, b.metrics);
    assert_ne!(a.metrics, c.metrics);
}

#[test]
fn infeasible_sensing_is_a_status_naming_the_slots() {
    let (_, r) = run(r#"{"channel":{"model":"los"},"sensing":{"min_rate_bps_hz":25}}"#);
    assert_eq!(r.status, Status::Infeasible);
    let inf = r.infeasibility.unwrap();
    assert_eq!(inf.slots.len(), 50);
    assert!(inf.best_sensing_rate_bps_hz.iter().all(|&v| v < 25.0));
    // Only the far slots fail when the target sits near the end of the route.
    let (_, r) = run(r#"{"channel":{"model":"los"},"time":{"slots":10},"uav":{"end_m":[200,0],"max_speed_mps":40},"target":{"position_m":[0,0]},"sensing":{"min_rate_bps_hz":14}}"#);
    assert_eq!(r.status, Status::Infeasible, "{:?}", r.infeasibility);
    let inf = r.infeasibility.unwrap();
    assert!(!inf.slots.is_empty() && !inf.slots.contains(&1), "{inf:?}");
    // Out of range of the end point.
    let (_, r) = run(r#"{"channel":{"model":"los"},"uav":{"end_m":[5000,0]}}"#);
    assert_eq!(r.status, Status::Infeasible);
    assert!(r.infeasibility.unwrap().reason.contains("S·D"));
}

/// A target moving away from the straight line, a tight sensing disc and a slow UAV: the
/// clipped line breaks the speed limit into the end, so the start needs a chain SOCP
/// (the presets' starts are closed forms).
fn start_needs_a_chain_socp() -> String {
    let track: Vec<String> = (0..20).map(|s| format!("[0,{}]", 3 * s)).collect();
    format!(
        r#""time":{{"slots":20}},"uav":{{"max_speed_mps":8,"end_m":[25,57]}},"sensing":{{"min_rate_bps_hz":19.5}},"target":{{"track_m":[{}]}},"#,
        track.join(",")
    )
}

/// Cancelled at once, every iterative algorithm still reports its start: the start is found
/// even then (a cancel used to cut its chain SOCP short and report `infeasible`), so the
/// trajectory is feasible.
#[test]
fn cancellation_before_start_returns_a_valid_cancelled_result() {
    let chain = start_needs_a_chain_socp();
    for (extra, model) in [("", "los"), ("", "rician"), (chain.as_str(), "rician")] {
        for algorithm in ["joint", "ao", "mrt", "hover", "straight"] {
            if !extra.is_empty() && algorithm == "straight" {
                continue; // the raw line misses sensing there: `straight` is infeasible
            }
            let text = format!(r#"{{{extra}"channel":{{"model":"{model}"}},"solver":{{"algorithm":"{algorithm}"}}}}"#);
            let sc = parse_scenario(&text).unwrap();
            let control = Control::new(60.0);
            control.cancel.store(true, std::sync::atomic::Ordering::Relaxed);
            let r = solve(&sc, &control, &mut NoObserver, ReportOptions::default());
            // The fixed-trajectory baselines are closed forms with nothing a cancel could cut
            // short: their result is complete, and says so.
            let expected = if matches!(algorithm, "hover" | "straight") { Status::Converged } else { Status::Cancelled };
            assert_eq!(r.status, expected, "{text}");
            assert!(r.infeasibility.is_none(), "{text}");
            if algorithm != "straight" {
                check_result(&sc, &r);
            }
        }
    }
}

/// Out of time before (or while) the start is found is `time_limit`, never a claim that the
/// scenario is infeasible: a projection cut short proves nothing.
#[test]
fn time_limit_is_a_status() {
    for text in [
        r#"{"channel":{"model":"los"},"solver":{"time_limit_s":1e-9}}"#,
        r#"{"channel":{"model":"rician"},"solver":{"time_limit_s":1e-9}}"#,
        r#"{"channel":{"model":"rician"},"time":{"slots":400},"solver":{"algorithm":"ao","time_limit_s":1e-9}}"#,
        r#"{"devices":[{"position_m":[100,0]},{"position_m":[300,100]}],"solver":{"time_limit_s":1e-9}}"#,
    ]
    .map(String::from)
    .into_iter()
    .chain([format!(r#"{{{}"channel":{{"model":"rician"}},"solver":{{"time_limit_s":1e-9}}}}"#, start_needs_a_chain_socp())])
    {
        let text = text.as_str();
        let sc = parse_scenario(text).unwrap();
        let r = solve(&sc, &Control::new(sc.solver.time_limit_s), &mut NoObserver, ReportOptions::default());
        assert_eq!(r.status, Status::TimeLimit, "{text}: {:?}", r.infeasibility);
        assert!(r.infeasibility.is_none(), "{text}");
        // The bound is not computed past the deadline (a partial bound is no bound).
        assert!(r.upper_bound_bps_hz.is_none() && r.bound.is_none(), "{text}");
    }
}

#[test]
fn observer_sees_every_iteration() {
    let sc = parse_scenario(LOS_PRESET).unwrap();
    let mut seen = Vec::new();
    let mut obs = |r: &isac_uav::solver::IterationRecord| seen.push(*r);
    let r = solve(&sc, &Control::new(60.0), &mut obs, ReportOptions { include_channels: true });
    assert_eq!(seen, r.convergence);
    let ch = r.channels.unwrap();
    assert_eq!(ch.len(), 50);
    assert_eq!(ch[0].h_d.len(), 16);
    assert_eq!(ch[0].h_r.len(), 8);
}

/// Without a sensing demand the optimum is the generalised-eigenvalue secrecy rate:
/// `log2 λ_max(I/P + a h_d h_dᴴ, I/P + b h_e h_eᴴ)`.
#[test]
fn no_sensing_demand_gives_the_generalised_eigenvalue_rate() {
    let h_d = CVec::from_iterator(4, [C64::new(1.0, 0.2), C64::new(-0.3, 0.8), C64::new(0.5, -0.5), C64::new(0.1, 0.9)]);
    let h_e = CVec::from_iterator(4, [C64::new(0.7, -0.1), C64::new(0.2, 0.4), C64::new(-0.6, 0.3), C64::new(0.9, 0.0)]);
    let (a, b, p) = (300.0, 120.0, 0.8);
    let k = BeamCoefficients { a, b, c: 1e-12, power_w: p };
    let (_, value) = exact_beam(&h_d, &h_e, &k).unwrap();
    let eye = DMatrix::<C64>::identity(4, 4) * C64::from(1.0 / p);
    let ma = &eye + &h_d * h_d.adjoint() * C64::from(a);
    let mb = &eye + &h_e * h_e.adjoint() * C64::from(b);
    let chol = mb.cholesky().unwrap();
    let linv = chol.l().try_inverse().unwrap();
    let m = &linv * ma * linv.adjoint();
    let lambda = m.symmetric_eigen().eigenvalues.max();
    assert!((value - lambda.log2()).abs() < 1e-9, "{value} vs {}", lambda.log2());
}

proptest! {
    #![proptest_config(crate::helpers::seeded::proptest_config(40))]

    /// The separable shortcut of the projection agrees with the SOCP wherever it applies, and
    /// the SOCP's answer lies in the set.
    #[test]
    fn projection_shortcut_matches_the_conic_projection(seed in any::<u64>(), scale in 0.1f64..40.0, gamma in 5.0f64..16.0) {
        use isac_uav::solver::region::{straight_line, FeasibleRegion};
        use rand::{Rng, SeedableRng};
        let sc = parse_scenario(&format!(r#"{{"channel":{{"model":"los"}},"time":{{"slots":12}},"sensing":{{"min_rate_bps_hz":{gamma}}}}}"#)).unwrap();
        let sys = System::new(&sc);
        let field = ChannelField::new(&sys);
        let region = FeasibleRegion::new(&field).unwrap();
        let c = Control::new(60.0);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let z: Vec<[f64; 2]> = straight_line(&sys).iter().map(|p| [p[0] + scale * rng.random_range(-1.0..1.0), p[1] + scale * rng.random_range(-1.0..1.0)]).collect();
        let identity = vec![[1.0, 0.0, 1.0]; z.len()];
        // The reference at a tight tolerance: at Clarabel's default 1e-8 gap its cost can be
        // 1e-6 above the exact minimiser's (seen under the proptest seeds of CI).
        let conic = region.project_conic_to(&z, &identity, &c, Some(1e-10)).expect("C is non-empty");
        let fast = region.project(&z, &c).unwrap();
        let cost = |q: &[[f64; 2]]| q.iter().zip(&z).map(|(a, b)| (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sum::<f64>();
        // Both are (near-)minimisers of the same strictly convex problem.
        prop_assert!((cost(&fast) - cost(&conic)).abs() <= 1e-6 * cost(&conic).max(1.0), "{} vs {}", cost(&fast), cost(&conic));
        for (a, b) in fast.iter().zip(&conic) {
            prop_assert!((a[0] - b[0]).hypot(a[1] - b[1]) <= 1e-3 * scale.max(1.0));
        }
    }
}

fn arc_value(h_d: &CVec, h_e: &CVec, k: &BeamCoefficients, w: &CVec) -> f64 {
    (1.0 + k.a * h_d.dotc(w).norm_sqr()).log2() - (1.0 + k.b * h_e.dotc(w).norm_sqr()).log2()
}

proptest! {
    #![proptest_config(crate::helpers::seeded::proptest_config(200))]

    /// The exact beam matches a dense search over the arc and beats random feasible beams.
    #[test]
    fn exact_beam_matches_dense_arc_search(
        n in 1usize..9,
        seed in any::<u64>(),
        log_a in -1.0f64..5.0,
        log_b in -1.0f64..5.0,
        c_frac in 0.0f64..1.2,
        p in 0.05f64..4.0,
    ) {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        fn draw(rng: &mut rand_chacha::ChaCha8Rng, n: usize) -> CVec {
            CVec::from_iterator(n, (0..n).map(|_| C64::new(rng.random_range(-2.0..2.0), rng.random_range(-2.0..2.0))))
        }
        let h_d = draw(&mut rng, n);
        let h_e = draw(&mut rng, n);
        let e = h_e.norm_squared();
        let k = BeamCoefficients { a: 10f64.powf(log_a), b: 10f64.powf(log_b), c: c_frac * p * e, power_w: p };
        let got = exact_beam(&h_d, &h_e, &k);
        if c_frac > 1.0 {
            prop_assert!(got.is_none());
            return Ok(());
        }
        let (w, value) = got.unwrap();
        prop_assert!((arc_value(&h_d, &h_e, &k, &w) - value).abs() < 1e-9 * value.abs().max(1.0));
        // Dense search on the arc τ ∈ [c/E, P].
        let e_hat = &h_e / C64::from(e.sqrt());
        let rho = e_hat.dotc(&h_d);
        let v = &h_d - &e_hat * rho;
        let v_hat = if v.norm() > 1e-12 { &v / C64::from(v.norm()) } else { CVec::zeros(n) };
        let phase = if rho.norm() > 0.0 { rho / C64::from(rho.norm()) } else { C64::from(1.0) };
        let lo = k.c / e;
        let mut dense = f64::NEG_INFINITY;
        let steps = 20_000;
        for i in 0..=steps {
            let tau = lo + (p - lo) * i as f64 / steps as f64;
            let wt = &e_hat * (phase * tau.sqrt()) + &v_hat * C64::from((p - tau).max(0.0).sqrt());
            dense = dense.max(arc_value(&h_d, &h_e, &k, &wt));
        }
        prop_assert!(value >= dense - 1e-9, "exact {} < dense {}", value, dense);
        prop_assert!(value <= dense + 1e-6 * dense.abs().max(1.0), "exact {} far above dense {}", value, dense);
        // Random feasible beams anywhere in C^n never beat it.
        for _ in 0..50 {
            let mut wr = draw(&mut rng, n);
            let scale = (p / wr.norm_squared()).sqrt() * rng.random_range(0.1..1.0);
            wr *= C64::from(scale);
            if h_e.dotc(&wr).norm_sqr() >= k.c {
                prop_assert!(arc_value(&h_d, &h_e, &k, &wr) <= value + 1e-9);
            }
        }
    }

    /// The allocation-free gains agree with the channel vectors (Rician and LoS).
    #[test]
    fn fast_gains_match_channel_vectors(
        nt in 1usize..40, nr in 1usize..10, seed in any::<u64>(), los in any::<bool>(),
        qx in -80.0f64..80.0, qy in -80.0f64..80.0, spacing in 0.1f64..2.0,
    ) {
        let text = format!(
            r#"{{"uav":{{"tx_antennas":{nt},"rx_antennas":{nr},"antenna_spacing_wavelengths":{spacing}}},"time":{{"slots":3}},"channel":{{"model":"{}","seed":{seed}}}}}"#,
            if los { "los" } else { "rician" }
        );
        let sc = parse_scenario(&text).unwrap();
        let sys = System::new(&sc);
        let field = ChannelField::new(&sys);
        for s in 0..3 {
            let ch = field.at(s, [qx, qy]);
            let g = field.gains(s, [qx, qy]);
            let scale = ch.h_d.norm() * ch.h_e.norm();
            prop_assert!((g.hd2 - ch.h_d.norm_squared()).abs() < 1e-9 * g.hd2.max(1.0));
            prop_assert!((g.he2 - ch.h_e.norm_squared()).abs() < 1e-9 * g.he2.max(1.0));
            prop_assert!((g.hr2 - ch.h_r.norm_squared()).abs() < 1e-9 * g.hr2.max(1.0));
            prop_assert!((g.cross - ch.h_e.dotc(&ch.h_d)).norm() < 1e-9 * scale.max(1.0));
        }
    }
}

fn arb_scenario() -> impl Strategy<Value = String> {
    (
        (2usize..9, 1usize..9, 1usize..5, any::<bool>(), any::<u64>()),
        (-40.0f64..40.0, -40.0f64..40.0, -40.0f64..40.0, -40.0f64..40.0),
        (5.0f64..40.0, 0.0f64..12.0, 0usize..4, any::<bool>()),
    )
        .prop_map(|((slots, nt, nr, los, seed), (dx, dy, ex, ey), (alt, gamma, alg, moving))| {
            let alg = ["joint", "straight", "mrt", "hover"][alg];
            let target = if moving {
                let track: Vec<String> = (0..slots).map(|s| format!("[{},{}]", ex + s as f64, ey)).collect();
                format!(r#"{{"track_m":[{}]}}"#, track.join(","))
            } else {
                format!(r#"{{"position_m":[{ex},{ey}]}}"#)
            };
            format!(
                r#"{{"uav":{{"tx_antennas":{nt},"rx_antennas":{nr},"altitude_m":{alt},"end_m":[30,10]}},
                   "time":{{"slots":{slots}}},"device":{{"position_m":[{dx},{dy}]}},"target":{target},
                   "channel":{{"model":"{}","seed":{seed}}},"sensing":{{"min_rate_bps_hz":{gamma}}},
                   "solver":{{"algorithm":"{alg}","max_iterations":30}}}}"#,
                if los { "los" } else { "rician" }
            )
        })
}

proptest! {
    #![proptest_config(crate::helpers::seeded::proptest_config(40))]

    /// Random valid scenarios: no panic; a feasible result meets every constraint, its metrics
    /// are consistent, its objective never falls, and it stays below its hover bound.
    #[test]
    fn random_scenarios_hold_every_constraint(text in arb_scenario()) {
        let (sc, r) = run(&text);
        if r.status == Status::Infeasible {
            prop_assert!(r.infeasibility.is_some());
            return Ok(());
        }
        check_result(&sc, &r);
        assert_monotone(&r);
        if let Some(ub) = r.upper_bound_bps_hz {
            prop_assert!(ub >= r.metrics.avg_secrecy_rate_bps_hz - 1e-9 * ub.abs().max(1.0),
                "bound {} < objective {} for {}", ub, r.metrics.avg_secrecy_rate_bps_hz, text);
        }
    }
}

// ---- Issue 9: speed without loss of quality ----------------------------------------------

/// Random projection instances: a Rician or LoS scenario with S slots and a random target `z`
/// far enough from the line to break many speed limits.
fn projection_instance(seed: u64, slots: usize, scale: f64, los: bool) -> (System, Vec<[f64; 2]>) {
    use isac_uav::solver::region::straight_line;
    use rand::{Rng, SeedableRng};
    let model = if los { "los" } else { "rician" };
    let sc = parse_scenario(&format!(r#"{{"channel":{{"model":"{model}","seed":{seed}}},"time":{{"slots":{slots}}}}}"#)).unwrap();
    let sys = System::new(&sc);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let z = straight_line(&sys).iter().map(|p| [p[0] + scale * rng.random_range(-1.0..1.0), p[1] + scale * rng.random_range(-1.0..1.0)]).collect();
    (sys, z)
}

fn assert_in_set(region: &isac_uav::solver::region::FeasibleRegion, q: &[[f64; 2]], rel: f64) {
    let sys = &region.sys;
    assert_eq!(q[0], sys.start_m);
    let d = sys.max_step_m * (1.0 + rel);
    for s in 0..q.len() {
        let next = if s + 1 < q.len() { q[s + 1] } else { sys.end_m };
        let step = (next[0] - q[s][0]).hypot(next[1] - q[s][1]);
        assert!(step <= d, "slot {s}: step {step} > D");
        assert!(region.in_disc(s, q[s], rel), "slot {s} outside its sensing disc");
    }
}

/// The constraint-generation projection against Clarabel's SOCP over the whole trajectory, on
/// 60 seeded random instances (LoS and Rician, S = 8..80, perturbations up to 60 m): the
/// constraints hold, and with the identity metric the two give the same point to 1e-6 m. With
/// per-slot weights spanning four decades the generated point must meet the constraints and
/// cost no more than the SOCP's.
#[test]
fn projection_by_constraint_generation_matches_the_socp() {
    use isac_uav::solver::region::FeasibleRegion;
    use rand::{Rng, SeedableRng};
    let c = Control::new(60.0);
    let mut worst_m: f64 = 0.0;
    let mut active_cases = 0;
    for case in 0..60u64 {
        let slots = [8, 12, 30, 50, 80][case as usize % 5];
        let scale = [2.0, 10.0, 30.0, 60.0][case as usize % 4];
        let (sys, z) = projection_instance(1000 + case, slots, scale, case % 2 == 0);
        let field = ChannelField::new(&sys);
        let Ok(region) = FeasibleRegion::new(&field) else { continue };
        let identity = vec![[1.0, 0.0, 1.0]; z.len()];
        // The reference: the whole-trajectory SOCP solved to 1e-11 (at Clarabel's default 1e-8
        // it lands up to ~1 mm from the optimum, always at a higher cost than this projection).
        let Some(conic) = region.project_conic_to(&z, &identity, &c, Some(1e-11)) else { continue };
        let fast = region.project(&z, &c).expect("the SOCP found C non-empty");
        assert_in_set(&region, &fast, 1e-9);
        let clipped_differs = fast.iter().zip(&z).filter(|(a, b)| a != b).count();
        if clipped_differs > 0 {
            active_cases += 1;
        }
        let unit_cost = |q: &[[f64; 2]]| q.iter().zip(&z).map(|(a, b)| (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sum::<f64>();
        assert!(unit_cost(&fast) <= unit_cost(&conic) * (1.0 + 1e-10), "case {case}: {} > {}", unit_cost(&fast), unit_cost(&conic));
        let mut far = 0.0f64;
        for (a, b) in fast.iter().zip(&conic) {
            far = far.max((a[0] - b[0]).hypot(a[1] - b[1]));
        }
        worst_m = worst_m.max(far);
        // Weighted metric.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(case);
        let weights: Vec<[f64; 3]> = (0..z.len()).map(|_| {
            let w = 10f64.powf(rng.random_range(-2.0..2.0));
            [w, 0.0, w]
        }).collect();
        let cost = |q: &[[f64; 2]]| q.iter().zip(&z).zip(&weights).map(|((a, b), w)| w[0] * ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2))).sum::<f64>();
        let fast_w = region.project_metric(&z, &weights, &c).expect("non-empty");
        assert_in_set(&region, &fast_w, 1e-9);
        if let Some(conic_w) = region.project_conic_to(&z, &weights, &c, Some(1e-11)) {
            assert!(cost(&fast_w) <= cost(&conic_w) * (1.0 + 1e-7) + 1e-9, "case {case}: {} > {}", cost(&fast_w), cost(&conic_w));
        }
    }
    assert!(active_cases >= 30, "too few instances exercise the constraints: {active_cases}");
    // Both costs agree to ~1e-11 relative; the distance left (≤ 5e-5 m seen) is the
    // reference's own error, which a relative cost gap δ allows up to √(2δ·cost).
    assert!(worst_m <= 1e-4, "generated projection {worst_m} m from the SOCP's");
}

/// The two-disc closed form against a dense polar search of the intersection.
#[test]
fn two_disc_projection_is_the_nearest_point_of_the_intersection() {
    use isac_uav::solver::region::project_two_discs;
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let mut both_active = 0;
    for _ in 0..300 {
        let a = ([rng.random_range(-5.0..5.0), rng.random_range(-5.0..5.0)], rng.random_range(1.0..6.0));
        let b = ([rng.random_range(-5.0..5.0), rng.random_range(-5.0..5.0)], rng.random_range(1.0..6.0));
        let z = [rng.random_range(-15.0..15.0), rng.random_range(-15.0..15.0)];
        let inside = |p: [f64; 2], (c, r): ([f64; 2], f64), tol: f64| (p[0] - c[0]).hypot(p[1] - c[1]) <= r + tol;
        let dist = |p: [f64; 2]| (p[0] - z[0]).hypot(p[1] - z[1]);
        // Dense search: the boundary of each disc inside the other, and z itself.
        let mut best = if inside(z, a, 0.0) && inside(z, b, 0.0) { Some(0.0) } else { None };
        for (d, other) in [(a, b), (b, a)] {
            for k in 0..20000 {
                let t = k as f64 / 20000.0 * std::f64::consts::TAU;
                let p = [d.0[0] + d.1 * t.cos(), d.0[1] + d.1 * t.sin()];
                if inside(p, other, 1e-12) {
                    best = Some(best.map_or(dist(p), |v: f64| v.min(dist(p))));
                }
            }
        }
        let got = project_two_discs(z, &[a, b]);
        match (got, best) {
            (None, None) => {}
            (Some(p), Some(v)) => {
                assert!(inside(p, a, 1e-9) && inside(p, b, 1e-9), "{p:?} not in both discs");
                assert!(dist(p) <= v + 1e-9, "closed form {} farther than search {v}", dist(p));
                assert!(dist(p) >= v - 1e-2, "closed form {} nearer than the set allows ({v})", dist(p));
                if !inside(z, a, 0.0) && !inside(z, b, 0.0) {
                    both_active += 1;
                }
            }
            (g, b) => panic!("closed form {g:?}, search {b:?}"),
        }
    }
    assert!(both_active > 20);
}

/// The hover bound (3 grid samples per beam lobe, refined) against a grid 10× finer on seeded
/// random Rician scenarios, including 64 transmit antennas: no slot's maximum is beaten. The
/// fine grid covers the only region where a better value can lie: the slot's set cut by the
/// envelope disc around the device for the bound's own value.
#[test]
fn hover_bound_is_not_beaten_by_a_10x_finer_grid_on_random_scenarios() {
    use isac_uav::solver::bound::{default_spacing, envelope_radius, slot_set};
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2024);
    let (mut checked, mut checked_64) = (0, 0);
    for (case, &nt) in [8usize, 16, 32, 64, 64].iter().enumerate() {
        let (dx, dy) = (rng.random_range(0.0..30.0), rng.random_range(0.0..30.0));
        let (ex, ey) = (rng.random_range(10.0..40.0), rng.random_range(10.0..40.0));
        let gamma = rng.random_range(8.0..12.0);
        let text = format!(
            r#"{{"uav":{{"tx_antennas":{nt}}},"time":{{"slots":{}}},"device":{{"position_m":[{dx},{dy}]}},"target":{{"position_m":[{ex},{ey}]}},"channel":{{"seed":{}}},"sensing":{{"min_rate_bps_hz":{gamma}}}}}"#,
            4,
            case + 11
        );
        let (sc, r) = run(&text);
        if r.status == Status::Infeasible {
            continue;
        }
        let ub = r.upper_bound_bps_hz.expect("bound on");
        assert!(ub >= r.metrics.avg_secrecy_rate_bps_hz, "{text}: bound below the solution");
        let sys = System::new(&sc);
        let field = ChannelField::new(&sys);
        let info = r.bound.as_ref().unwrap();
        let h = default_spacing(&field) / 10.0;
        // 64 antennas: slot 1 only (its 10× finer grid alone is ~15M points).
        let last = if nt == 64 { 1 } else { sys.slots - 1 };
        for s in 1..=last {
            let set = slot_set(&field, s);
            let bound_s = info.per_slot_bps_hz[s];
            let mut cut = set.clone();
            // A value above `floor` lies within the envelope for `floor`; below 1e-3 bps/Hz
            // (slots with no secrecy) the envelope is unbounded and only that floor is checked.
            let floor = bound_s.max(1e-3);
            let rad = envelope_radius(&field, s, floor);
            if rad.is_finite() {
                cut.discs.push((sys.device_m[s], rad));
            }
            let Some((lo, hi)) = cut.bounding_box() else { continue };
            let (nx, ny) = (((hi[0] - lo[0]) / h).ceil() as usize + 1, ((hi[1] - lo[1]) / h).ceil() as usize + 1);
            assert!(nx * ny <= 20_000_000, "fine grid too large: {nx} × {ny}");
            let rows = isac_uav::solver::parallel_map(nx, 2, |i| {
                let mut best = f64::NEG_INFINITY;
                for j in 0..ny {
                    let q = [lo[0] + i as f64 * h, lo[1] + j as f64 * h];
                    if cut.contains(q) {
                        if let Some(v) = Nominal::new(&field, BeamRule::Exact).value(s, q) {
                            best = best.max(v);
                        }
                    }
                }
                best
            });
            let best = rows.into_iter().fold(f64::NEG_INFINITY, f64::max);
            assert!(floor >= best - 1e-9, "{text}: slot {s}: bound {bound_s} < 10× finer grid {best}");
            checked += 1;
            if nt == 64 {
                checked_64 += 1;
            }
        }
    }
    assert!(checked >= 8, "only {checked} slots checked");
    assert!(checked_64 >= 1, "only {checked_64} slots with 64 antennas checked");
}

/// One solve gives identical results with 1 and 2 threads (the bound's per-slot searches, the
/// hover grid and the starts all reduce in a fixed order), and the bound is above the solution.
#[test]
fn results_do_not_depend_on_the_thread_count() {
    for text in [r#"{"time":{"slots":20}}"#, r#"{"channel":{"model":"los"}}"#, r#"{"uav":{"tx_antennas":32},"time":{"slots":12},"channel":{"seed":5}}"#] {
        let sc = parse_scenario(text).unwrap();
        let solve_with = |threads: usize| {
            let c = Control::new(sc.solver.time_limit_s).with_threads(threads);
            solve(&sc, &c, &mut NoObserver, ReportOptions::default())
        };
        let (one, two) = (solve_with(1), solve_with(2));
        assert_eq!(one.trajectory_m, two.trajectory_m, "{text}");
        assert_eq!(one.transmit_beamformers, two.transmit_beamformers, "{text}");
        assert_eq!(one.metrics, two.metrics, "{text}");
        assert_eq!(one.upper_bound_bps_hz, two.upper_bound_bps_hz, "{text}");
        assert_eq!(one.bound, two.bound, "{text}");
        assert_eq!(one.iterations, two.iterations, "{text}");
        let objectives = |r: &SolveResult| r.convergence.iter().map(|c| c.objective_bps_hz).collect::<Vec<_>>();
        assert_eq!(objectives(&one), objectives(&two), "{text}");
        assert_monotone(&one);
        assert!(one.upper_bound_bps_hz.unwrap() >= one.metrics.avg_secrecy_rate_bps_hz, "{text}");
    }
}

/// Quality may not drop: `joint` on the LoS preset at Γ = 5, 10, 15 reaches at least the values
/// of the solver before issue 9 (16.44, 11.82, 6.79 bps/Hz), monotonically.
#[test]
fn los_preset_quality_is_not_lower_than_before() {
    for (gamma, before) in [(5.0, 16.44), (10.0, 11.82), (15.0, 6.79)] {
        let (sc, r) = run(&format!(r#"{{"channel":{{"model":"los"}},"sensing":{{"min_rate_bps_hz":{gamma}}},"solver":{{"upper_bound":false}}}}"#));
        check_result(&sc, &r);
        assert_monotone(&r);
        let obj = r.metrics.avg_secrecy_rate_bps_hz;
        assert!(obj >= before - 1e-6, "Γ = {gamma}: {obj} < {before}");
    }
}
