//! The angle's Cramér–Rao bound (MODEL.md §11, issue 32), checked independently of the solver's
//! bookkeeping: the CRB rebuilt from the reported beams with explicit steering vectors and their
//! derivatives, and against a numerical Fisher information of the echo model (the echo's mean
//! differentiated in `u` by central differences, the complex reflection a nuisance); the CRB
//! requirement checked in every slot (on a dense grid of the disc under §9); and fact 16: with
//! one stream and LoS channels the CRB design is the rate design with a per-slot threshold.

use isac_uav::channel::{CVec, C64};
use isac_uav::channel::ChannelField;
use isac_uav::model::{parse_scenario, Scenario, ScenarioError, System};
use isac_uav::solver::beam::{arc_optimum, ArcGeometry, ArcOptimum, BeamCoefficients};
use isac_uav::solver::{self, Control, NoObserver, ReportOptions, SensingStreams, SolveResult, Status};
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{json, Value};

fn solve(v: &Value) -> (Scenario, SolveResult) {
    let sc = parse_scenario(&v.to_string()).unwrap_or_else(|e| panic!("{v}: {e}"));
    let r = solver::solve(&sc, &Control::new(300.0).with_threads(2), &mut NoObserver, ReportOptions { include_channels: false });
    (sc, r)
}

fn db(x: f64) -> f64 {
    10f64.powf(x / 10.0)
}

fn cv(pairs: &[[f64; 2]]) -> CVec {
    CVec::from_iterator(pairs.len(), pairs.iter().map(|p| C64::new(p[0], p[1])))
}

/// `a_N(u)` and `ȧ_N(u) = ∂a/∂u`, element by element.
fn steer_and_derivative(n: usize, delta: f64, u: f64) -> (CVec, CVec) {
    let k = 2.0 * std::f64::consts::PI * delta;
    let a = CVec::from_iterator(n, (0..n).map(|i| C64::from_polar(1.0, k * i as f64 * u)));
    let d = CVec::from_iterator(n, (0..n).map(|i| C64::new(0.0, k * i as f64) * C64::from_polar(1.0, k * i as f64 * u)));
    (a, d)
}

/// The echo's geometry toward ground point `p` with the UAV at `q`: `(d, u)`.
fn toward(sc: &Scenario, q: [f64; 2], p: [f64; 2]) -> (f64, f64) {
    let (dx, dy) = (p[0] - q[0], p[1] - q[1]);
    let d = (dx * dx + dy * dy + sc.uav.altitude_m.powi(2)).sqrt();
    (d, dx / d)
}

/// `(|α|², σ_r², L)` of the echo from distance `d`, in W and linear units.
fn echo_scalars(sc: &Scenario, d: f64) -> (f64, f64, f64) {
    let rho = db(sc.channel.ref_path_loss_db);
    let alpha2 = db(sc.sensing.reflection_gain_db) * rho * rho * d.powf(-2.0 * sc.sensing.path_loss_exponent);
    (alpha2, db(sc.sensing.noise_dbm) / 1000.0, f64::from(sc.sensing.snapshots))
}

/// §11's closed form, `CRB(θ)` in rad², from `R_x = Σ_v vvᴴ` with explicit vectors.
fn closed_form_crb(sc: &Scenario, q: [f64; 2], p: [f64; 2], vectors: &[CVec]) -> f64 {
    let (d, u) = toward(sc, q, p);
    let delta = sc.uav.antenna_spacing_wavelengths;
    let (a, a_dot) = steer_and_derivative(sc.uav.tx_antennas, delta, u);
    let (b, b_dot) = steer_and_derivative(sc.uav.rx_antennas, delta, u);
    let quad = |x: &CVec, y: &CVec| vectors.iter().map(|v| x.dotc(v) * v.dotc(y)).sum::<C64>();
    let nr = sc.uav.rx_antennas as f64;
    let (ara, adra, adrad) = (quad(&a, &a).re, quad(&a_dot, &a), quad(&a_dot, &a_dot).re);
    let e = nr * ara;
    let g = b.dotc(&b_dot) * ara + adra * nr;
    let f = b_dot.norm_squared() * ara + 2.0 * (b_dot.dotc(&b) * adra).re + nr * adrad;
    let (alpha2, noise, l) = echo_scalars(sc, d);
    noise / (2.0 * alpha2 * l * (f - g.norm_sqr() / e)) / (1.0 - u * u)
}

/// The CRB of `θ` from the Fisher information of the echo `Y = α·b(u)a(u)ᴴX + N` with `L`
/// snapshots whose sample covariance is `R_x = Σ_v vvᴴ`: the mean's derivatives in
/// `η = (u, Re α, Im α)` (in `u` by central differences), `J = (2L/σ²)·Re Σ_v ∂m_vᴴ∂m_v`,
/// `CRB(u) = [J⁻¹]₁₁`, `CRB(θ) = CRB(u)/sin²θ`.
fn fisher_crb(sc: &Scenario, q: [f64; 2], p: [f64; 2], vectors: &[CVec]) -> f64 {
    let (d, u) = toward(sc, q, p);
    let delta = sc.uav.antenna_spacing_wavelengths;
    let (alpha2, noise, l) = echo_scalars(sc, d);
    let alpha = C64::new(alpha2.sqrt() * 0.6, alpha2.sqrt() * 0.8); // any phase: |α|² is what counts
    let mean = |u: f64, v: &CVec| {
        let (a, _) = steer_and_derivative(sc.uav.tx_antennas, delta, u);
        let (b, _) = steer_and_derivative(sc.uav.rx_antennas, delta, u);
        b * (alpha * a.dotc(v))
    };
    let h = 1e-6;
    let mut j = [[0.0; 3]; 3];
    for v in vectors {
        let du = (mean(u + h, v) - mean(u - h, v)) / C64::from(2.0 * h);
        let m0 = mean(u, v) / alpha; // ∂m/∂Re α; ∂m/∂Im α = j·m0
        let parts = [du, m0.clone(), m0 * C64::new(0.0, 1.0)];
        for x in 0..3 {
            for y in 0..3 {
                j[x][y] += 2.0 * l / noise * parts[x].dotc(&parts[y]).re;
            }
        }
    }
    let m = nalgebra::Matrix3::from_fn(|x, y| j[x][y]);
    let inv = m.try_inverse().expect("the Fisher information is invertible");
    inv[(0, 0)] / (1.0 - u * u)
}

/// The transmit vectors of slot `s` of a one-device result: the beam, then the stream's.
fn vectors(r: &SolveResult, s: usize) -> Vec<CVec> {
    let mut v = vec![cv(r.transmit_beamformers.beam(s, 0))];
    if let Some(SensingStreams::PerSlot(st)) = &r.sensing_streams {
        v.extend(st[s].iter().map(|x| cv(x)));
    }
    v
}

fn reported_crb(r: &SolveResult) -> Vec<Option<f64>> {
    r.metrics.per_slot.angle_crb_deg.clone().expect("every one-device result reports the angle's CRB")
}

fn close(x: f64, y: f64, rel: f64) -> bool {
    (x - y).abs() <= rel * x.abs().max(y.abs())
}

/// The CRB every result reports re-derives from its beams (1e-9) and matches the Fisher
/// information of the echo (1e-6): rate and CRB designs, LoS and Rician, with the sensing
/// stream (where `R ≠ 0` and the `ȧ` terms count).
#[test]
fn the_reported_crb_re_derives_from_the_beams_and_matches_a_numerical_fisher_information() {
    let cases = [
        json!({"channel": {"model": "los"}}),
        json!({"channel": {"model": "los"}, "sensing": {"max_angle_crb_deg": 0.05, "snapshots": 64}}),
        json!({"time": {"slots": 12}}),
        json!({"channel": {"model": "los"}, "uav": {"sensing_stream": true}, "time": {"slots": 10}, "solver": {"algorithm": "straight"}}),
        // Fact 17's designs: the beam nulls the target and a stream of 1e-9·P makes the
        // reflection identifiable, so `E` is tiny and the Fisher matrix far from diagonal.
        json!({"channel": {"model": "los"}, "uav": {"sensing_stream": true}, "time": {"slots": 10}, "sensing": {"max_angle_crb_deg": 0.003}}),
        // Rician under a CRB limit: the limit bounds the LoS gain, the echo is Rician.
        json!({"time": {"slots": 12}, "sensing": {"max_angle_crb_deg": 0.01}}),
        json!({"time": {"slots": 12}, "uav": {"sensing_stream": true}, "sensing": {"max_angle_crb_deg": 0.01}}),
    ];
    for case in &cases {
        let (sc, r) = solve(case);
        assert!(matches!(r.status, Status::Converged | Status::MaxIterations), "{case}: {:?}", r.status);
        let crb = reported_crb(&r);
        assert_eq!(crb.len(), sc.time.slots, "{case}");
        let mut with_stream = 0;
        for (s, reported) in crb.iter().enumerate() {
            let q = r.trajectory_m[s];
            let v = vectors(&r, s);
            with_stream += usize::from(v.len() > 1);
            let exact = closed_form_crb(&sc, q, sc.target.at(s), &v);
            let fisher = fisher_crb(&sc, q, sc.target.at(s), &v);
            let reported = reported.unwrap_or_else(|| panic!("{case}: slot {s} has no CRB"));
            let reported_rad2 = reported.to_radians().powi(2);
            assert!(close(reported_rad2, exact, 1e-9), "{case}: slot {s}: reported {reported_rad2}, closed form {exact}");
            assert!(close(fisher, exact, 1e-6), "{case}: slot {s}: Fisher {fisher}, closed form {exact}");
        }
        if sc.uav.sensing_stream {
            assert!(with_stream > 0, "{case}: no slot sends the stream, so R = 0 was never checked");
        }
    }
}

/// Under a CRB requirement the bound holds in every slot to 1e-6, for every algorithm, with
/// several devices (every sub-slot's beam senses), and over every point of an uncertainty disc.
#[test]
fn a_crb_requirement_holds_in_every_slot_for_every_design() {
    let limit_deg: f64 = 0.04;
    let base = |extra: Value| {
        let mut v = json!({"channel": {"model": "los"}, "time": {"slots": 16}, "sensing": {"max_angle_crb_deg": limit_deg}});
        for (k, x) in extra.as_object().expect("an object").iter() {
            v[k] = x.clone();
        }
        v
    };
    let limit_rad2 = limit_deg.to_radians().powi(2) * (1.0 + 1e-6);
    for algorithm in ["joint", "ao", "straight", "hover", "mrt"] {
        let (sc, r) = solve(&base(json!({"solver": {"algorithm": algorithm}})));
        assert_eq!(r.status, Status::Converged, "{algorithm}");
        for s in 0..sc.time.slots {
            let crb = closed_form_crb(&sc, r.trajectory_m[s], sc.target.at(s), &vectors(&r, s));
            assert!(crb <= limit_rad2, "{algorithm}: slot {s}: CRB {} deg > {limit_deg}", crb.sqrt().to_degrees());
        }
    }
    // With the sensing stream (fact 17: the stream's `ȧ` terms count), every algorithm that takes it.
    for algorithm in ["joint", "ao", "straight", "hover"] {
        let (sc, r) = solve(&base(json!({"uav": {"sensing_stream": true}, "solver": {"algorithm": algorithm}})));
        assert_eq!(r.status, Status::Converged, "stream, {algorithm}");
        for s in 0..sc.time.slots {
            let crb = closed_form_crb(&sc, r.trajectory_m[s], sc.target.at(s), &vectors(&r, s));
            assert!(crb <= limit_rad2, "stream, {algorithm}: slot {s}: CRB {} deg > {limit_deg}", crb.sqrt().to_degrees());
        }
    }
    // Several devices: each sub-slot's beam, with one stream and with the sensing stream.
    for stream in [false, true] {
        let (sc, r) = solve(&base(json!({"devices": [{"position_m": [40.0, 0.0]}, {"position_m": [60.0, 20.0]}], "uav": {"sensing_stream": stream}})));
        assert_eq!(r.status, Status::Converged, "stream {stream}");
        for s in 0..sc.time.slots {
            for k in 0..2 {
                let mut v = vec![cv(r.transmit_beamformers.beam(s, k))];
                if let Some(SensingStreams::PerSubSlot(st)) = &r.sensing_streams {
                    v.extend(st[s][k].iter().map(|x| cv(x)));
                }
                let crb = closed_form_crb(&sc, r.trajectory_m[s], sc.target.at(s), &v);
                assert!(crb <= limit_rad2, "devices, stream {stream}: slot {s} beam {k}: CRB {} deg", crb.sqrt().to_degrees());
            }
        }
    }
    // A 1 m disc: every point of a polar grid twice as fine as the reported worst case's.
    let radius_m = 1.0;
    let (sc, r) = solve(&base(json!({"target": {"uncertainty_m": radius_m}, "solver": {"algorithm": "straight"}})));
    assert_eq!(r.status, Status::Converged);
    let reported = reported_crb(&r);
    for s in 0..sc.time.slots {
        let (q, e) = (r.trajectory_m[s], sc.target.at(s));
        let v = vectors(&r, s);
        let mut worst: f64 = 0.0;
        for ring in 0..=24 {
            for step in 0..144 {
                let (rho, t) = (radius_m * ring as f64 / 24.0, (step as f64 * 2.5).to_radians());
                let crb = closed_form_crb(&sc, q, [e[0] + rho * t.cos(), e[1] + rho * t.sin()], &v);
                assert!(crb <= limit_rad2, "disc: slot {s}, point ({rho}, {t}): CRB {} deg", crb.sqrt().to_degrees());
                worst = worst.max(crb);
            }
        }
        let reported_rad2 = reported[s].expect("a CRB").to_radians().powi(2);
        assert!(reported_rad2 <= worst * (1.0 + 1e-9), "slot {s}: reported worst {reported_rad2} above the dense grid's {worst}");
        assert!(reported_rad2 >= closed_form_crb(&sc, q, e, &v) * (1.0 - 1e-9), "slot {s}: the worst case is below the estimate's");
    }
}

/// Fact 16's threshold on `|aᴴw|²`, computed from explicit vectors: `κ/((||ḃ||² − |bᴴḃ|²/Nr)
/// sin²θ)` with `κ = σ_r²/(2|α|²Lε)`.
fn fact_16_threshold(sc: &Scenario, q: [f64; 2], p: [f64; 2], limit_rad2: f64) -> f64 {
    let (d, u) = toward(sc, q, p);
    let (b, b_dot) = steer_and_derivative(sc.uav.rx_antennas, sc.uav.antenna_spacing_wavelengths, u);
    let curvature = b_dot.norm_squared() - b.dotc(&b_dot).norm_sqr() / sc.uav.rx_antennas as f64;
    let (alpha2, noise, l) = echo_scalars(sc, d);
    noise / (2.0 * alpha2 * l * limit_rad2) / (curvature * (1.0 - u * u))
}

proptest! {
    #![proptest_config(crate::helpers::seeded::proptest_config(24))]

    /// Fact 16 on random LoS geometries: along a fixed trajectory (`straight`), each slot of the
    /// CRB design has fact 3's value with `c` = fact 16's threshold (1e-9), and the design is
    /// infeasible exactly where that threshold exceeds `P·Nt` in some slot.
    #[test]
    fn one_stream_crb_design_is_the_rate_design_with_fact_16s_threshold(
        nt in 2usize..12, nr in 2usize..12, limit_deg in 0.005f64..0.5,
        tx in (0.0f64..100.0, -40.0f64..40.0), ty in (0.0f64..100.0, -40.0f64..40.0), snapshots in 1u32..1000,
    ) {
        let v = json!({
            "channel": {"model": "los"}, "time": {"slots": 8},
            "uav": {"tx_antennas": nt, "rx_antennas": nr},
            "device": {"position_m": [tx.0, tx.1]}, "target": {"position_m": [ty.0, ty.1]},
            "sensing": {"max_angle_crb_deg": limit_deg, "snapshots": snapshots},
            "solver": {"algorithm": "straight", "upper_bound": false},
        });
        let (sc, r) = solve(&v);
        let limit_rad2 = limit_deg.to_radians().powi(2);
        let power_w = db(sc.uav.tx_power_dbm) / 1000.0;
        let rho = db(sc.channel.ref_path_loss_db);
        let mut infeasible_slots = 0;
        for s in 0..sc.time.slots {
            let q = r.trajectory_m[s];
            let (dd, ud) = toward(&sc, q, sc.device_nodes()[0].0.at(s));
            let (de, ue) = toward(&sc, q, sc.target.at(s));
            let delta = sc.uav.antenna_spacing_wavelengths;
            let (h_d, h_e) = (steer_and_derivative(nt, delta, ud).0, steer_and_derivative(nt, delta, ue).0);
            let k = BeamCoefficients {
                a: rho * dd.powf(-sc.channel.path_loss_exponent) / (db(sc.device_nodes()[0].0.noise_dbm) / 1000.0),
                b: rho * de.powf(-sc.channel.path_loss_exponent) / (db(sc.target.noise_dbm) / 1000.0),
                c: fact_16_threshold(&sc, q, sc.target.at(s), limit_rad2),
                power_w,
            };
            match arc_optimum(&ArcGeometry::new(&h_d, &h_e), &k) {
                ArcOptimum::Feasible { value_bps_hz, .. } if r.status == Status::Converged => {
                    let reported = r.metrics.per_slot.secrecy_rate_bps_hz[s];
                    prop_assert!(close(reported, value_bps_hz.max(0.0), 1e-9) || (reported - value_bps_hz.max(0.0)).abs() < 1e-12,
                        "slot {s}: CRB design {reported}, fact 3 with fact 16's threshold {value_bps_hz}");
                }
                ArcOptimum::Feasible { .. } => {}
                ArcOptimum::Infeasible { .. } => infeasible_slots += 1,
            }
        }
        prop_assert_eq!(r.status == Status::Infeasible, infeasible_slots > 0, "status {:?}, {} slots past P·Nt", r.status, infeasible_slots);
    }
}

/// The best Eve-nulling design (fact 17's class: `aᴴw = 0`, the angle carried by the beam's
/// energy along `ȧ`, a vanishing stream along `a`) by a dense scan of the beam's angle between
/// the device's and `ȧ`'s parts orthogonal to `a`: its secrecy value, or `None` if no beam of
/// the class meets `Nr·|ȧᴴw|² ≥ κ`, `κ = σ_r²/(2|α|²Lε sin²θ)`.
fn nulling_scan(sc: &Scenario, q: [f64; 2], s: usize, limit_rad2: f64) -> Option<f64> {
    let delta = sc.uav.antenna_spacing_wavelengths;
    let nt = sc.uav.tx_antennas;
    let (dd, ud) = toward(sc, q, sc.device_nodes()[0].0.at(s));
    let (de, ue) = toward(sc, q, sc.target.at(s));
    let h_d = steer_and_derivative(nt, delta, ud).0;
    let (a, a_dot) = steer_and_derivative(nt, delta, ue);
    let off_a = |v: &CVec| v - &a * (a.dotc(v) / C64::from(a.norm_squared()));
    let (h, g) = (off_a(&h_d), off_a(&a_dot));
    let h_hat = &h / C64::from(h.norm());
    let g_perp = &g - &h_hat * h_hat.dotc(&g);
    let g_hat = &g_perp / C64::from(g_perp.norm());
    let (alpha2, noise, l) = echo_scalars(sc, de);
    let kappa = noise / (2.0 * alpha2 * l * limit_rad2 * (1.0 - ue * ue));
    let power_w = db(sc.uav.tx_power_dbm) / 1000.0;
    let a_coef = db(sc.channel.ref_path_loss_db) * dd.powf(-sc.channel.path_loss_exponent) / (db(sc.device_nodes()[0].0.noise_dbm) / 1000.0);
    let nr = sc.uav.rx_antennas as f64;
    let mut best: Option<f64> = None;
    for i in 0..=20_000 {
        let phi = std::f64::consts::FRAC_PI_2 * i as f64 / 20_000.0;
        for phase in 0..16 {
            let psi = C64::from_polar(1.0, std::f64::consts::PI * phase as f64 / 8.0);
            let w = (&h_hat * C64::from(phi.cos()) + &g_hat * (psi * phi.sin())) * C64::from(power_w.sqrt());
            if nr * a_dot.dotc(&w).norm_sqr() >= kappa {
                let v = (a_coef * h_d.dotc(&w).norm_sqr()).ln_1p() / std::f64::consts::LN_2;
                best = Some(best.map_or(v, |b: f64| b.max(v)));
            }
        }
    }
    best
}

/// Fact 17 on the LoS preset: with the stream the CRB design is never below the same scenario
/// with one stream (`R = 0` is a choice), every slot is at most its secrecy capacity and its
/// beam bound and at least the best Eve-nulling design found by a dense scan, and where that
/// design wins the limit holds with an echo far weaker than fact 16's threshold asks of one
/// stream: the beam's energy along `ȧ` carries the angle.
#[test]
fn with_the_stream_a_crb_limit_is_met_without_the_echo_a_single_stream_needs() {
    let limit_deg: f64 = 0.003;
    let limit_rad2 = limit_deg.to_radians().powi(2);
    let scenario = |stream: bool| json!({"channel": {"model": "los"}, "time": {"slots": 16}, "uav": {"sensing_stream": stream}, "sensing": {"max_angle_crb_deg": limit_deg}});
    let (_, single) = solve(&scenario(false));
    let (sc, r) = solve(&scenario(true));
    assert_eq!((single.status, r.status), (Status::Converged, Status::Converged));
    let objective = |r: &SolveResult| r.metrics.objective_bps_hz;
    assert!(objective(&r) >= objective(&single) - 1e-9, "stream {} < one stream {}", objective(&r), objective(&single));
    let per = &r.metrics.per_slot;
    let capacity = per.secrecy_capacity_bps_hz.as_ref().expect("every result has the capacity");
    let Some(solver::BeamBounds::PerSlot(bounds)) = &r.beam_bounds_bps_hz else { panic!("the stream reports its beam bounds") };
    let mut weak_echo = 0;
    for s in 0..sc.time.slots {
        let (q, value) = (r.trajectory_m[s], per.secrecy_rate_bps_hz[s]);
        assert!(value <= capacity[s] * (1.0 + 1e-9), "slot {s}: {value} above the capacity {}", capacity[s]);
        let bound = bounds[s].unwrap_or_else(|| panic!("slot {s} has no beam bound"));
        assert!(value <= bound * (1.0 + 1e-9), "slot {s}: {value} above its bound {bound}");
        if let Some(nulled) = nulling_scan(&sc, q, s, limit_rad2) {
            assert!(value >= nulled - 1e-6 * nulled.abs(), "slot {s}: {value} below the nulling design's {nulled}");
        }
        let v = vectors(&r, s);
        assert!(closed_form_crb(&sc, q, sc.target.at(s), &v) <= limit_rad2 * (1.0 + 1e-6), "slot {s}: the limit fails");
        // The echo's gain against the one-stream threshold of fact 16.
        let (_, ue) = toward(&sc, q, sc.target.at(s));
        let a = steer_and_derivative(sc.uav.tx_antennas, sc.uav.antenna_spacing_wavelengths, ue).0;
        let echo_gain: f64 = v.iter().map(|x| a.dotc(x).norm_sqr()).sum();
        weak_echo += usize::from(echo_gain < 1e-3 * fact_16_threshold(&sc, q, sc.target.at(s), limit_rad2));
    }
    assert!(weak_echo > 0, "no slot meets the limit with a weak echo: fact 17's designs were never chosen");
}

/// Fact 17 under §9: with the stream, a disc around the target and an eavesdropper with its own
/// disc. The limit holds at every point of a polar grid of the target's disc (finer than the
/// solver's search), the reported worst CRB lies between the estimate's and that grid's worst, and the stream's `ȧ` terms
/// count (along the straight line some slot meets the limit with less echo at its worst point
/// than one stream needs there). The objective is never below one stream's on the same path (`R = 0` is a choice),
/// and every slot is at most its secrecy capacity and its beam bound.
#[test]
fn with_the_stream_a_crb_limit_holds_over_every_disc() {
    let (limit_deg, radius_m): (f64, f64) = (0.01, 2.0);
    let limit_rad2 = limit_deg.to_radians().powi(2);
    let scenario = |stream: bool, algorithm: &str| {
        json!({"channel": {"model": "los"}, "time": {"slots": 12}, "uav": {"sensing_stream": stream},
               "target": {"uncertainty_m": radius_m}, "eavesdroppers": [{"position_m": [60.0, 20.0], "uncertainty_m": 2.0}],
               "sensing": {"max_angle_crb_deg": limit_deg}, "solver": {"algorithm": algorithm}})
    };
    let (_, single) = solve(&scenario(false, "straight"));
    for algorithm in ["straight", "joint"] {
        let (sc, r) = solve(&scenario(true, algorithm));
        assert_eq!(r.status, Status::Converged, "{algorithm}");
        if algorithm == "straight" {
            // One stream's robust final stage may leave a slot more than 1% below its bound.
            assert!(matches!(single.status, Status::Converged | Status::Uncertified), "one stream: {:?}", single.status);
            let objective = |r: &SolveResult| r.metrics.objective_bps_hz;
            assert!(objective(&r) >= objective(&single) - 1e-9, "stream {} < one stream {}", objective(&r), objective(&single));
        }
        let per = &r.metrics.per_slot;
        let capacity = per.secrecy_capacity_bps_hz.as_ref().expect("every result has the capacity");
        let Some(solver::BeamBounds::PerSlot(bounds)) = &r.beam_bounds_bps_hz else { panic!("the stream reports its beam bounds") };
        let reported = reported_crb(&r);
        let mut weak_echo = 0;
        for s in 0..sc.time.slots {
            let value = per.secrecy_rate_bps_hz[s];
            assert!(value <= capacity[s] * (1.0 + 1e-9), "{algorithm}: slot {s}: {value} above the capacity {}", capacity[s]);
            if let Some(bound) = bounds[s] {
                assert!(value <= bound * (1.0 + 1e-9), "{algorithm}: slot {s}: {value} above its bound {bound}");
            }
            let (q, e) = (r.trajectory_m[s], sc.target.at(s));
            let v = vectors(&r, s);
            let (mut worst, mut worst_point) = (0.0_f64, e);
            for ring in 0..=24 {
                for step in 0..144 {
                    let (rho, t) = (radius_m * ring as f64 / 24.0, (step as f64 * 2.5).to_radians());
                    let p = [e[0] + rho * t.cos(), e[1] + rho * t.sin()];
                    let crb = closed_form_crb(&sc, q, p, &v);
                    assert!(crb <= limit_rad2 * (1.0 + 1e-6), "{algorithm}: slot {s}, point ({rho}, {t}): CRB {} deg", crb.sqrt().to_degrees());
                    if crb > worst {
                        (worst, worst_point) = (crb, p);
                    }
                }
            }
            let reported_rad2 = reported[s].expect("a CRB").to_radians().powi(2);
            // The reported grid is every other point of this one.
            assert!(reported_rad2 <= worst * (1.0 + 1e-9), "{algorithm}: slot {s}: reported worst {reported_rad2} above the dense grid's {worst}");
            assert!(reported_rad2 >= closed_form_crb(&sc, q, e, &v) * (1.0 - 1e-9), "{algorithm}: slot {s}: the worst case is below the estimate's");
            let (_, u) = toward(&sc, q, worst_point);
            let a = steer_and_derivative(sc.uav.tx_antennas, sc.uav.antenna_spacing_wavelengths, u).0;
            let echo_gain: f64 = v.iter().map(|x| a.dotc(x).norm_sqr()).sum();
            weak_echo += usize::from(echo_gain < 0.5 * fact_16_threshold(&sc, q, worst_point, limit_rad2));
        }
        // Along the straight line some slots meet the limit by fact 17's terms; `joint` flies
        // where the echo's own gain may serve, so it is not asked there.
        if algorithm == "straight" {
            assert!(weak_echo > 0, "{algorithm}: every slot senses as one stream must: fact 17's designs were never chosen");
        }
    }
}

/// Fact 17's reach: with the stream the most angle information per watt is `max(Q_r·Nt, Nr·Q_t)`
/// instead of `Q_r·Nt`, about 4× on the preset's 16 × 8 arrays. A limit from a start next to the
/// target that one stream cannot meet even directly above it is met with the stream, in every slot.
#[test]
fn with_the_stream_a_crb_limit_beyond_one_streams_reach_is_met() {
    let limit_deg: f64 = 0.0001;
    let scenario = |stream: bool| {
        json!({"channel": {"model": "los"}, "time": {"slots": 8}, "uav": {"sensing_stream": stream, "start_m": [28.0, 28.0], "end_m": [32.0, 32.0]}, "sensing": {"max_angle_crb_deg": limit_deg}})
    };
    let (_, single) = solve(&scenario(false));
    assert_eq!(single.status, Status::Infeasible, "one stream should not reach {limit_deg}°");
    let (sc, r) = solve(&scenario(true));
    assert!(matches!(r.status, Status::Converged | Status::Uncertified), "{:?}: {:?}", r.status, r.infeasibility);
    let limit_rad2 = limit_deg.to_radians().powi(2) * (1.0 + 1e-6);
    for s in 0..sc.time.slots {
        let crb = closed_form_crb(&sc, r.trajectory_m[s], sc.target.at(s), &vectors(&r, s));
        assert!(crb <= limit_rad2, "slot {s}: CRB {} deg > {limit_deg}", crb.sqrt().to_degrees());
    }
}

/// `log2 min_μ λ_max(B^{−1/2}(A + μC)B^{−1/2})` over all of `C^Nt`, with `A = I/P + a·h_dh_dᴴ`,
/// `B = I/P + b·h_eh_eᴴ`, `C = ssᴴ − (c/P)·I`: the Lagrangian dual of the one-stream slot
/// problem `max (1 + a|h_dᴴw|²)/(1 + b|h_eᴴw|²)` s.t. `|sᴴw|² ≥ c`, `||w||² ≤ P` (every `μ ≥ 0`
/// bounds it; `g` is convex, so a golden-section search finds its minimum).
fn dual_bound(h_d: &CVec, h_e: &CVec, s: &CVec, a: f64, b: f64, c: f64, p: f64) -> f64 {
    use nalgebra::DMatrix;
    let n = h_d.len();
    let e_hat = h_e / C64::from(h_e.norm());
    let shrink = 1.0 / (1.0 + b * p * h_e.norm_squared()).sqrt() - 1.0;
    let b_inv_sqrt = (DMatrix::<C64>::identity(n, n) + &e_hat * e_hat.adjoint() * C64::from(shrink)) * C64::from(p.sqrt());
    let g = |mu: f64| {
        let m = DMatrix::<C64>::identity(n, n) * C64::from((1.0 - mu * c) / p) + h_d * h_d.adjoint() * C64::from(a) + s * s.adjoint() * C64::from(mu);
        let w = &b_inv_sqrt * m * &b_inv_sqrt;
        w.symmetric_eigenvalues().iter().copied().fold(f64::NEG_INFINITY, f64::max)
    };
    let mut hi = 1e-6;
    while g(2.0 * hi) < g(hi) && hi < 1e30 {
        hi *= 2.0;
    }
    let (mut lo, mut hi) = (0.0, 2.0 * hi);
    let r = 0.5 * (5f64.sqrt() - 1.0);
    for _ in 0..200 {
        let (x1, x2) = (hi - r * (hi - lo), lo + r * (hi - lo));
        if g(x1) <= g(x2) {
            hi = x2;
        } else {
            lo = x1;
        }
    }
    g(0.5 * (lo + hi)).log2()
}

/// Fact 16 under Rician channels: the CRB bounds the beam's gain along the LoS part
/// `a = a_Nt(u)` while the target-Eve listens through the Rician `h_e`, so the slot problem has
/// three vectors. Along a fixed line (`straight`) each slot's reported secrecy is the global
/// optimum: it meets the Lagrangian dual bound computed here over all of `C^Nt` to 1e-7 (and
/// never exceeds it), and its beam holds the limit. The limit holds in every slot for every
/// algorithm (`ao` with exact and with `sca` beams) and for two devices.
#[test]
fn under_rician_channels_each_slot_of_the_crb_design_is_the_global_optimum_and_holds_the_limit() {
    let limit_deg: f64 = 0.01;
    let limit_rad2 = limit_deg.to_radians().powi(2);
    let v = json!({"time": {"slots": 12}, "sensing": {"max_angle_crb_deg": limit_deg}, "solver": {"algorithm": "straight", "upper_bound": false}});
    let sc = parse_scenario(&v.to_string()).expect("valid");
    assert_eq!(sc.channel.model, isac_uav::model::ChannelModel::Rician, "the preset's channel");
    let r = solver::solve(&sc, &Control::new(300.0).with_threads(2), &mut NoObserver, ReportOptions { include_channels: true });
    assert_eq!(r.status, Status::Converged);
    let channels = r.channels.as_ref().expect("channels were asked for");
    let power_w = db(sc.uav.tx_power_dbm) / 1000.0;
    let rho = db(sc.channel.ref_path_loss_db);
    let mut active = 0;
    for s in 0..sc.time.slots {
        let q = r.trajectory_m[s];
        let (h_d, h_e) = (cv(&channels[s].h_d), cv(&channels[s].h_e));
        let (dd, _) = toward(&sc, q, sc.device_nodes()[0].0.at(s));
        let (de, ue) = toward(&sc, q, sc.target.at(s));
        let los = steer_and_derivative(sc.uav.tx_antennas, sc.uav.antenna_spacing_wavelengths, ue).0;
        assert!((los.dotc(&h_e).norm() / (los.norm() * h_e.norm())) < 1.0 - 1e-6, "slot {s}: h_e is the LoS vector, nothing is tested");
        let a = rho * dd.powf(-sc.channel.path_loss_exponent) / (db(sc.device_nodes()[0].0.noise_dbm) / 1000.0);
        let b = rho * de.powf(-sc.channel.path_loss_exponent) / (db(sc.target.noise_dbm) / 1000.0);
        let c = fact_16_threshold(&sc, q, sc.target.at(s), limit_rad2);
        let w = cv(r.transmit_beamformers.beam(s, 0));
        assert!(los.dotc(&w).norm_sqr() >= c * (1.0 - 1e-9), "slot {s}: |aᴴw|² {} below fact 16's {c}", los.dotc(&w).norm_sqr());
        active += usize::from(los.dotc(&w).norm_sqr() <= c * (1.0 + 1e-6));
        let bound = dual_bound(&h_d, &h_e, &los, a, b, c, power_w);
        let reported = r.metrics.per_slot.secrecy_rate_bps_hz[s];
        assert!(reported >= bound.max(0.0) - 1e-7, "slot {s}: {reported} below the dual bound {bound}");
        assert!(reported <= bound.max(0.0) + 1e-7, "slot {s}: {reported} above the dual bound {bound}");
    }
    assert!(active > 0, "the limit is active in no slot: the three-vector step was not exercised");
    let base = |extra: Value| {
        let mut v = json!({"time": {"slots": 12}, "sensing": {"max_angle_crb_deg": limit_deg}});
        for (k, x) in extra.as_object().expect("an object").iter() {
            v[k] = x.clone();
        }
        v
    };
    let held = |sc: &Scenario, r: &SolveResult, k: usize, what: &str| {
        for s in 0..sc.time.slots {
            let crb = closed_form_crb(sc, r.trajectory_m[s], sc.target.at(s), &[cv(r.transmit_beamformers.beam(s, k))]);
            assert!(crb <= limit_rad2 * (1.0 + 1e-6), "{what}: slot {s} beam {k}: CRB {} deg > {limit_deg}", crb.sqrt().to_degrees());
        }
    };
    for solver in [json!({"algorithm": "joint"}), json!({"algorithm": "ao"}), json!({"algorithm": "ao", "beamforming": "sca"}), json!({"algorithm": "hover"}), json!({"algorithm": "mrt"})] {
        let (sc, r) = solve(&base(json!({"solver": solver})));
        assert!(matches!(r.status, Status::Converged | Status::MaxIterations), "{solver}: {:?}", r.status);
        held(&sc, &r, 0, &solver.to_string());
    }
    let (sc, r) = solve(&base(json!({"devices": [{"position_m": [40.0, 0.0]}, {"position_m": [60.0, 20.0]}]})));
    assert_eq!(r.status, Status::Converged);
    for k in 0..2 {
        held(&sc, &r, k, "two devices");
    }
}

/// `log2(1 + SNR)` of listener `e` toward ground point `p` for beam `w` (the UAV at `q`, slot
/// `s`), through the channel model of §1 (`ChannelField::listener_channel`, which the fixtures
/// pin): the Rician scatter of an eavesdropper is not in the result.
fn eve_rate(field: &ChannelField<'_>, e: usize, s: usize, q: [f64; 2], p: [f64; 2], w: &CVec) -> f64 {
    let (h, d) = field.listener_channel(e, s, q, p);
    (field.listener_snr_per_gain(e, d) * h.dotc(w).norm_sqr()).ln_1p() / std::f64::consts::LN_2
}

/// MODEL.md §9's checks of a one-stream CRB design, each slot on a polar grid of every disc
/// (`rings` radii, `angles` directions) through the channel model: the limit holds (1e-6), no
/// Eve rate exceeds the reported worst case, the reported worst CRB lies between the estimate's
/// and the grid's worst, each slot's secrecy is its beam's against the reported Eve rate and at
/// most its bound, and the robust objective is at most the nominal one. At `draws` seeded random
/// true positions per slot the realized secrecy is never below the reported one. Returns the
/// slots where the limit binds somewhere on the grid (to 1e-3).
fn check_crb_over_discs(sc: &Scenario, r: &SolveResult, rings: usize, angles: usize, draws: usize) -> usize {
    let limit_rad2 = sc.sensing.max_angle_crb_deg.expect("a CRB limit").to_radians().powi(2);
    let sys = System::new(sc);
    let field = ChannelField::new(&sys);
    let per = &r.metrics.per_slot;
    let eve_reported = per.eve_rate_bps_hz.as_ref().expect("a robust result has Eve rates");
    let Some(solver::BeamBounds::PerSlot(bounds)) = &r.beam_bounds_bps_hz else { panic!("a robust result has beam bounds") };
    let nominal = r.metrics.nominal.as_ref().expect("a robust result has nominal metrics");
    assert!(r.metrics.objective_bps_hz <= nominal.objective_bps_hz + 1e-9, "robust {} above nominal {}", r.metrics.objective_bps_hz, nominal.objective_bps_hz);
    let reported = reported_crb(r);
    let mut rng = ChaCha8Rng::seed_from_u64(32);
    let mut active = 0;
    let at = |c: [f64; 2], radius: f64, rho: f64, t: f64| [c[0] + radius * rho * t.cos(), c[1] + radius * rho * t.sin()];
    for s in 0..sc.time.slots {
        let (q, e) = (r.trajectory_m[s], sc.target.at(s));
        let w = cv(r.transmit_beamformers.beam(s, 0));
        let mut worst: f64 = 0.0;
        let mut worst_eve: f64 = 0.0;
        for ring in 0..=rings {
            for step in 0..angles {
                let (rho, t) = (ring as f64 / rings as f64, std::f64::consts::TAU * step as f64 / angles as f64);
                let p = at(e, sys.listeners[0].radius_m, rho, t);
                let crb = closed_form_crb(sc, q, p, std::slice::from_ref(&w));
                assert!(crb <= limit_rad2 * (1.0 + 1e-6), "slot {s}, point ({rho}, {t}): CRB {} deg > the limit", crb.sqrt().to_degrees());
                worst = worst.max(crb);
                for (l, listener) in sys.listeners.iter().enumerate() {
                    worst_eve = worst_eve.max(eve_rate(&field, l, s, q, at(listener.position_m[s], listener.radius_m, rho, t), &w));
                }
            }
        }
        active += usize::from(worst >= limit_rad2 * (1.0 - 1e-3));
        let reported_rad2 = reported[s].expect("a CRB").to_radians().powi(2);
        assert!(reported_rad2 <= worst * (1.0 + 1e-9), "slot {s}: reported worst {reported_rad2} above the dense grid's {worst}");
        assert!(reported_rad2 >= closed_form_crb(sc, q, e, std::slice::from_ref(&w)) * (1.0 - 1e-9), "slot {s}: the worst case is below the estimate's");
        assert!(worst_eve <= eve_reported[s] * (1.0 + 1e-9) + 1e-12, "slot {s}: grid Eve rate {worst_eve} above the reported {}", eve_reported[s]);
        let ch = field.at(s, q);
        let device_rate = (ch.a * ch.h_d.dotc(&w).norm_sqr()).ln_1p() / std::f64::consts::LN_2;
        let secrecy = per.secrecy_rate_bps_hz[s];
        assert!(((device_rate - eve_reported[s]).max(0.0) - secrecy).abs() < 1e-9, "slot {s}: {device_rate} − {} is not {secrecy}", eve_reported[s]);
        if let Some(bound) = bounds[s] {
            assert!(secrecy <= bound * (1.0 + 1e-9), "slot {s}: {secrecy} above its bound {bound}");
        }
        for _ in 0..draws {
            let mut eve: f64 = 0.0;
            for (l, listener) in sys.listeners.iter().enumerate() {
                let (rho, t) = (rng.random::<f64>().sqrt(), rng.random::<f64>() * std::f64::consts::TAU);
                eve = eve.max(eve_rate(&field, l, s, q, at(listener.position_m[s], listener.radius_m, rho, t), &w));
            }
            assert!((device_rate - eve).max(0.0) >= secrecy - 1e-9, "slot {s}: realized {} below the reported {secrecy}", device_rate - eve);
        }
    }
    active
}

/// MODEL.md §9's checks under a CRB limit with Rician channels, where the limit bounds the LoS
/// part of the target's channel and the target hears through its Rician one (fact 16): a 1 m
/// disc around the target and an eavesdropper with a 2 m disc, on a polar grid finer than the
/// solver's search ([`check_crb_over_discs`]), with 100 random true positions per slot.
#[test]
fn under_rician_channels_a_crb_limit_holds_over_every_disc() {
    let (sc, r) = solve(&json!({"time": {"slots": 12}, "target": {"uncertainty_m": 1.0},
        "eavesdroppers": [{"position_m": [60.0, 20.0], "uncertainty_m": 2.0}],
        "sensing": {"max_angle_crb_deg": 0.01}, "solver": {"algorithm": "straight"}}));
    assert_eq!(sc.channel.model, isac_uav::model::ChannelModel::Rician, "the preset's channel");
    assert!(matches!(r.status, Status::Converged | Status::Uncertified), "{:?}", r.status);
    let active = check_crb_over_discs(&sc, &r, 24, 144, 100);
    assert!(active > 0, "the limit binds in no slot: the robust step's sensing points were not exercised");
}

proptest! {
    #![proptest_config(crate::helpers::seeded::proptest_config(6))]

    /// Random Rician CRB scenarios under §9 (a target disc up to 2 m, up to one eavesdropper
    /// with a disc, random limits, antennas and draws): no panic, and a designed result holds
    /// every check of [`check_crb_over_discs`] on MODEL.md §9's grid (r/12, 5°).
    #[test]
    fn random_rician_crb_discs_hold_every_check(
        radius_m in 0.0f64..2.0, eve in proptest::option::of((0.0f64..60.0, 0.0f64..40.0, 0.0f64..2.0)),
        limit_deg in 0.003f64..0.1, nt in 3usize..12, seed in 0u64..1000,
    ) {
        let mut v = json!({"time": {"slots": 6}, "uav": {"tx_antennas": nt}, "channel": {"seed": seed},
            "target": {"uncertainty_m": radius_m}, "sensing": {"max_angle_crb_deg": limit_deg}, "solver": {"algorithm": "straight"}});
        if let Some((x, y, r)) = eve {
            v["eavesdroppers"] = json!([{"position_m": [x, y], "uncertainty_m": r}]);
        }
        let (sc, r) = solve(&v);
        let robust = radius_m > 0.0 || eve.is_some();
        if robust && r.status != Status::Infeasible {
            prop_assert!(matches!(r.status, Status::Converged | Status::Uncertified), "{v}: {:?}", r.status);
            check_crb_over_discs(&sc, &r, 12, 72, 20);
        }
    }
}

/// Fact 17 under Rician channels: the limit bounds the LoS `a` and `ȧ` while the target hears
/// the beam and the stream through its Rician `h_e`. The stream's design is never below one
/// stream's (`R = 0` is a choice); every slot meets the limit, is at most its secrecy capacity
/// and its bound, and its reported secrecy is its transmission's through the reported Rician
/// channels (a design valued as if nulling `a` nulled the leak would show here).
#[test]
fn under_rician_channels_the_stream_meets_a_crb_limit() {
    let limit_deg: f64 = 0.01;
    let limit_rad2 = limit_deg.to_radians().powi(2);
    let scenario = |stream: bool| json!({"time": {"slots": 12}, "uav": {"sensing_stream": stream}, "sensing": {"max_angle_crb_deg": limit_deg}});
    let (_, single) = solve(&scenario(false));
    let v = scenario(true);
    let sc = parse_scenario(&v.to_string()).expect("valid");
    let r = solver::solve(&sc, &Control::new(300.0).with_threads(2), &mut NoObserver, ReportOptions { include_channels: true });
    assert_eq!((single.status, r.status), (Status::Converged, Status::Converged));
    assert!(r.metrics.objective_bps_hz >= single.metrics.objective_bps_hz - 1e-9, "stream {} < one stream {}", r.metrics.objective_bps_hz, single.metrics.objective_bps_hz);
    let channels = r.channels.as_ref().expect("channels were asked for");
    let per = &r.metrics.per_slot;
    let capacity = per.secrecy_capacity_bps_hz.as_ref().expect("every result has the capacity");
    let Some(solver::BeamBounds::PerSlot(bounds)) = &r.beam_bounds_bps_hz else { panic!("the stream reports its beam bounds") };
    let rho = db(sc.channel.ref_path_loss_db);
    let mut streams = 0;
    for s in 0..sc.time.slots {
        let q = r.trajectory_m[s];
        let vs = vectors(&r, s);
        streams += usize::from(vs.len() > 1);
        let crb = closed_form_crb(&sc, q, sc.target.at(s), &vs);
        assert!(crb <= limit_rad2 * (1.0 + 1e-6), "slot {s}: CRB {} deg > {limit_deg}", crb.sqrt().to_degrees());
        let (h_d, h_e) = (cv(&channels[s].h_d), cv(&channels[s].h_e));
        let (dd, _) = toward(&sc, q, sc.device_nodes()[0].0.at(s));
        let (de, _) = toward(&sc, q, sc.target.at(s));
        let a = rho * dd.powf(-sc.channel.path_loss_exponent) / (db(sc.device_nodes()[0].0.noise_dbm) / 1000.0);
        let b = rho * de.powf(-sc.channel.path_loss_exponent) / (db(sc.target.noise_dbm) / 1000.0);
        let gain = |h: &CVec, v: &CVec| h.dotc(v).norm_sqr();
        let jam = |h: &CVec| vs[1..].iter().map(|v| gain(h, v)).sum::<f64>();
        let device = a * gain(&h_d, &vs[0]) / (1.0 + a * jam(&h_d));
        let eve = b * gain(&h_e, &vs[0]) / (1.0 + b * jam(&h_e));
        let secrecy = ((device.ln_1p() - eve.ln_1p()) / std::f64::consts::LN_2).max(0.0);
        let value = per.secrecy_rate_bps_hz[s];
        assert!((secrecy - value).abs() <= 1e-9 * value.max(1.0), "slot {s}: the transmission's secrecy {secrecy}, reported {value}");
        assert!(value <= capacity[s] * (1.0 + 1e-9), "slot {s}: {value} above the capacity {}", capacity[s]);
        let bound = bounds[s].unwrap_or_else(|| panic!("slot {s} has no beam bound"));
        assert!(value <= bound * (1.0 + 1e-9), "slot {s}: {value} above its bound {bound}");
    }
    assert!(streams > 0, "no slot sends the stream: the stream's designs were never chosen");
}

/// The CRB's refusals name their paths, every one at once, and one requirement at a time.
#[test]
fn crb_scenarios_that_cannot_be_designed_are_refused_with_their_paths() {
    let errors = |v: Value| match parse_scenario(&v.to_string()) {
        Err(ScenarioError::Invalid(e)) => e.into_iter().map(|e| format!("{}: {}", e.path, e.message)).collect::<Vec<_>>(),
        other => panic!("{v}: expected a validation error, got {other:?}"),
    };
    let two = errors(json!({"sensing": {"min_rate_bps_hz": 5, "max_angle_crb_deg": 0.1}}));
    assert_eq!(two, ["sensing: give at most one of `min_rate_bps_hz`, `min_snr_db` and `max_angle_crb_deg`, got `min_rate_bps_hz` and `max_angle_crb_deg`"]);
    let all = errors(json!({"uav": {"rx_antennas": 1, "sensing_stream": true}, "target": {"uncertainty_m": 1.0}, "sensing": {"max_angle_crb_deg": 90.5, "snapshots": 0}}));
    let expected = [
        "sensing.max_angle_crb_deg: must be a finite number in (0, 90], got 90.5",
        "sensing.snapshots: must be 1..=1000000, got 0",
        "sensing.max_angle_crb_deg: needs uav.rx_antennas >= 2 (one antenna cannot estimate an angle), got 1",
    ];
    assert_eq!(all, expected);
    // LoS: the stream takes a CRB under discs and eavesdroppers.
    parse_scenario(&json!({"channel": {"model": "los"}, "uav": {"sensing_stream": true}, "target": {"uncertainty_m": 1.0}, "eavesdroppers": [{"position_m": [30.0, 30.0]}], "sensing": {"max_angle_crb_deg": 0.1}}).to_string())
        .expect("the stream takes a CRB under discs and eavesdroppers");
    // Rician: a disc, an eavesdropper and the stream each take a CRB.
    for extra in [json!({"target": {"uncertainty_m": 1.0}}), json!({"eavesdroppers": [{"position_m": [30.0, 30.0]}]}), json!({"uav": {"sensing_stream": true}})] {
        let mut v = json!({"sensing": {"max_angle_crb_deg": 0.1}});
        for (k, x) in extra.as_object().expect("an object").iter() {
            v[k] = x.clone();
        }
        parse_scenario(&v.to_string()).unwrap_or_else(|e| panic!("{v}: {e}"));
    }
    parse_scenario(&json!({"sensing": {"max_angle_crb_deg": 0.1}}).to_string()).expect("Rician with one stream takes a CRB");
    // The default L and valid CRB scenarios, with the stream too.
    let sc = parse_scenario(&json!({"channel": {"model": "los"}, "sensing": {"max_angle_crb_deg": 0.1}}).to_string()).expect("valid");
    assert_eq!((sc.sensing.snapshots, sc.sensing.max_angle_crb_deg, sc.sensing.min_rate_bps_hz), (256, Some(0.1), None));
    parse_scenario(&json!({"channel": {"model": "los"}, "uav": {"sensing_stream": true}, "sensing": {"max_angle_crb_deg": 0.1}}).to_string()).expect("the stream takes a CRB");
}

/// Under Rician channels with a CRB limit `joint` climbs the three-vector slot value by the
/// envelope theorem's gradient (the optimal beam and sensing's multiplier held). At seeded
/// random positions of the preset around each slot's device and target, it matches central
/// differences of the value itself (Richardson's extrapolation from steps of 1e-3 and 5e-4 m,
/// to 1e-6 relative), where sensing binds (the multiplier's term) and where it is slack alike.
/// It is taken, not the differences it falls back on, at nearly every point. The optimum that
/// the value's search leaves behind for the gradient changes nothing.
#[test]
fn under_rician_channels_the_crb_values_gradient_is_the_envelope_theorems() {
    use isac_uav::solver::joint::central_difference;
    use isac_uav::solver::slot::{BeamRule, Nominal, SlotProblem};
    let (mut all_binding, mut all_slack) = (0, 0);
    for limit_deg in [0.00296, 0.01, 0.09437] {
        let sc = parse_scenario(&json!({"sensing": {"max_angle_crb_deg": limit_deg}}).to_string()).expect("valid");
        let sys = System::new(&sc);
        let field = ChannelField::new(&sys);
        assert!(field.sensing_apart(), "the preset is Rician: sensing is apart");
        let problem = Nominal::new(&field, BeamRule::Exact);
        let mut rng = ChaCha8Rng::seed_from_u64(32);
        let h = 1e-3;
        let (mut points, mut binding, mut fell_back) = (0, 0, 0);
        for _ in 0..400 {
            let s = rng.random_range(1..sc.time.slots);
            let (pd, pe) = (sys.device_m[s], sys.target_m[s]);
            let t: f64 = rng.random_range(-0.2..1.2);
            let q = [pd[0] + t * (pe[0] - pd[0]) + rng.random_range(-30.0..30.0), pd[1] + t * (pe[1] - pd[1]) + rng.random_range(-30.0..30.0)];
            let Some(value) = problem.value(s, q) else { continue };
            // A neighbour where sensing cannot be met makes the differences one-sided.
            let axes = [[h, 0.0], [0.0, h]];
            if axes.iter().any(|d| problem.value(s, [q[0] + d[0], q[1] + d[1]]).is_none() || problem.value(s, [q[0] - d[0], q[1] - d[1]]).is_none()) {
                continue;
            }
            let envelope = problem.value_gradient(s, q, value, h);
            // The problem remembers the optimum its value found at `q`; one that never saw `q`
            // searches again, and must give the same gradient bit for bit.
            assert_eq!(Nominal::new(&field, BeamRule::Exact).value_gradient(s, q, value, h), envelope, "the memo changed the gradient");
            let difference = |step: f64| central_difference(|p| problem.value(s, p), q, value, step);
            // Richardson's extrapolation cancels the differences' O(h²) error, about 1e-6 of
            // the gradient at this step.
            let (coarse, fine) = (difference(h), difference(0.5 * h));
            let differences = [0, 1].map(|k| (4.0 * fine[k] - coarse[k]) / 3.0);
            points += 1;
            if envelope == coarse {
                fell_back += 1;
                continue;
            }
            let free = problem.pruning_bound(s, q).expect("the bound without sensing exists");
            binding += usize::from(value < free - 1e-9 * free.abs().max(1.0));
            let size = differences[0].hypot(differences[1]).max(1e-6);
            let error = (envelope[0] - differences[0]).hypot(envelope[1] - differences[1]);
            assert!(error <= 1e-6 * size, "{limit_deg}°, slot {s} at {q:?}: envelope {envelope:?}, differences {differences:?}");
        }
        assert!(points >= 200, "{limit_deg}°: only {points} points with both neighbours feasible");
        assert!(fell_back * 50 <= points, "{limit_deg}°: {fell_back} of {points} points fell back to differences");
        (all_binding, all_slack) = (all_binding + binding, all_slack + points - fell_back - binding);
    }
    assert!(all_binding >= 100 && all_slack >= 100, "sensing binds at {all_binding} points and is slack at {all_slack}: one case is barely tested");
}
