//! The paper's trajectory step (Sec. III.B) in the form of MODEL.md fact 4: one conic program
//! over all slots with the beam gains frozen at the current iterate.
//!
//! For slot `s` let `A_s = |h_dᴴw_s|²`, `B_s = |h_eᴴw_s|²` (W, at the current `q₀`, `w`),
//! `a'_s = ρA_s/σ_d²`, `b'_s = ρB_s/σ_e²`, `k = κ/2`, and
//! `x_s = ||q_s − p_d||² + H²`, `y_s = ||q_s − p_e||² + H²` (m²). The frozen secrecy value is
//! `ln(1 + a'_s x_s^−k) − ln(1 + b'_s y_s^−k)` (nats). The program (all in nats, m) is
//!
//! ```text
//!   minimize    Σ_s  |f'_s(x₀_s)|·||q_s − p_d||²  +  r_s
//!   over        q_s ∈ R²,  v_s, r_s, z1_s, z2_s ∈ R           (6 variables per slot)
//!   subject to  q_1 = start
//!               ||q_{s+1} − q_s|| ≤ D,   ||end − q_S|| ≤ D                      (SOC)
//!               ||q_s − q₀_s|| ≤ δ                                            (trust region, SOC)
//!               ||q_s − p_e|| ≤ min(R_s, √(Y_s − H²))                          (sensing, SOC)
//!               (v_s, 1, ȳ_s(q_s)) ∈ K_exp          ⇔  v_s ≤ ln ȳ_s
//!               (−r_s, 1, z1_s) ∈ K_exp,  (ln b'_s − k v_s − r_s, 1, z2_s) ∈ K_exp,
//!               z1_s + z2_s ≤ 1                      ⇔  ln(1 + b'_s e^{−k v_s}) ≤ r_s
//! ```
//!
//! * Device term: `f(x) = ln(1 + a' x^−k)` is convex in `x`, so its tangent at `x₀` is a global
//!   lower bound; its slope `f'(x₀) = −k a' x₀^{−k−1}/(1 + a' x₀^−k)` is negative, so
//!   `f(x₀) + f'(x₀)(x − x₀)` is concave in `q`: up to a constant it is the convex quadratic cost
//!   `|f'|·||q − p_d||²` (Clarabel's `P`, diagonal).
//! * Eve term: `y` is convex in `q`, so `ȳ(q) = ||q₀−p_e||² + 2(q₀−p_e)ᵀ(q−q₀) + H² ≤ y(q)`;
//!   `−ln(1 + b' ȳ^−k)` is increasing in `ȳ`, so using `ȳ` is a lower bound, and it is kept
//!   exactly through `v = ln ȳ` and the two-cone log-sum-exp `ln(e⁰ + e^{ln b' − k v}) ≤ r`.
//! * Sensing with frozen `B_s` (and MRC, `||h_r||²` at `q₀`): `y ≤ Y_s =
//!   (ς ρ² ||h_r||² B_s/(σ_r² γ_min))^{1/α}`; `R_s` is the region's full-power disc. Where
//!   sensing bounds another vector than the leak (an angle CRB under Rician channels) `B_s` is
//!   the sensing vector's gain `|h_sᴴw_s|²` and `||h_r||²` is `Nr` (MODEL.md §11).
//!
//! The program is a global lower bound of the frozen-gain objective, tight at `q₀`, and `q₀` is
//! feasible. Every constraint couples at most two consecutive slots, so `A` is banded and the
//! program is built from sparse rows only (O(S) nonzeros). The steering vectors move with `q`
//! though, so the caller must accept the step only if the *true* objective does not decrease.

use crate::channel::ChannelField;
use crate::model::Point2;

use super::conic::{Affine, Budget, ConicProgram, ConicStatus};
use super::region::FeasibleRegion;
use super::slot::Transmission;

/// Relative tightening of the mobility constraints inside the program, so that the
/// interior-point solution meets `||q_{s+1} − q_s|| ≤ D` after rounding.
const MARGIN: f64 = 1e-7;
/// Stream interference at the device below this fraction of its total gain is rounding (fact
/// 13's stream is orthogonal to `h_d`): no interference block for it.
const INTERFERENCE_FLOOR: f64 = 1e-12;

/// The trajectory surrogate of fact 4 for one scenario.
pub struct TrajectoryStep<'p> {
    pub field: &'p ChannelField<'p>,
    pub region: &'p FeasibleRegion,
}

/// One objective term of a slot in [`TrajectoryStep::solve_terms`]: the secrecy surrogate of
/// the device that `field` serves, with transmission `tx`, times `weight ≥ 0`.
pub struct Term<'t> {
    pub field: &'t ChannelField<'t>,
    pub tx: &'t Transmission,
    pub weight: f64,
}

impl TrajectoryStep<'_> {
    /// Solve the surrogate around `q0` with beams `w` and trust radius `delta_m`. Returns the new
    /// trajectory (mobility constraints verified to 1e-9 relative, `q₁ = start` exactly), or the
    /// conic status when the program gives no usable point.
    pub fn solve(&self, q0: &[Point2], w: &[Transmission], delta_m: f64, budget: &Budget) -> Result<Vec<Point2>, ConicStatus> {
        let terms: Vec<Vec<Term<'_>>> = w.iter().map(|ws| vec![Term { field: self.field, tx: ws, weight: 1.0 }]).collect();
        self.solve_terms(q0, &terms, delta_m, budget)
    }

    /// The surrogate with several weighted terms per slot (MODEL.md §8: one per scheduled
    /// device, weighted by its fraction and the objective's weights):
    /// `Σ_s Σ_t weight_t·(device tangent_t − ln(1 + b'_t e^{−k v_s}))`, with one `v_s = ln ȳ_s`
    /// per slot (the target is shared) and one `(r, z1, z2)` per term. The sensing disc is the
    /// tightest over the slot's terms. With one term of weight 1 per slot this is exactly the
    /// program of [`TrajectoryStep::solve`].
    pub fn solve_terms(&self, q0: &[Point2], terms: &[Vec<Term<'_>>], delta_m: f64, budget: &Budget) -> Result<Vec<Point2>, ConicStatus> {
        let sys = self.field.sys;
        let n = q0.len();
        let h2 = sys.altitude_m * sys.altitude_m;
        let k = 0.5 * sys.kappa;
        let d_max = sys.max_step_m * (1.0 - MARGIN);
        // The stream's interference at each term's device (MODEL.md §10), frozen: a term with
        // some gets the interference block below.
        let interference: Vec<Vec<f64>> = (0..n)
            .map(|s| {
                terms[s]
                    .iter()
                    .map(|t| {
                        if t.tx.stream.is_empty() {
                            return 0.0;
                        }
                        let ch = t.field.at(s, q0[s]);
                        let (own, stream) = (ch.h_d.dotc(&t.tx.beam).norm_sqr(), t.tx.stream_gain(&ch.h_d));
                        if stream > INTERFERENCE_FLOOR * (own + stream) { stream } else { 0.0 }
                    })
                    .collect()
            })
            .collect();
        let interfered = |s: usize| interference[s].iter().filter(|&&i| i > 0.0).count();
        // Per slot: q_x, q_y, v, then (r, z1, z2) per term (at least one, pinned if unused),
        // then (v_x, r_x, z1_x, z2_x) per interfered term.
        let width = |s: usize| 3 + 3 * terms[s].len().max(1) + 4 * interfered(s);
        let offsets: Vec<usize> = (0..n).scan(0, |acc, s| {
            let o = *acc;
            *acc += width(s);
            Some(o)
        }).collect();
        let total = offsets.last().map_or(0, |&o| o + width(n - 1));
        let mut prog = ConicProgram::new(total);
        let (qx, qy, iv) = (|s: usize| offsets[s], |s: usize| offsets[s] + 1, |s: usize| offsets[s] + 2);
        let (ir, iz1, iz2) = (|s: usize, t: usize| offsets[s] + 3 + 3 * t, |s: usize, t: usize| offsets[s] + 4 + 3 * t, |s: usize, t: usize| offsets[s] + 5 + 3 * t);

        prog.equal_zero(&[Affine::var(qx(0)).plus(-sys.start_m[0]), Affine::var(qy(0)).plus(-sys.start_m[1])]);
        for s in 0..n {
            let q = q0[s];
            let pe = sys.target_m[s];
            let mut radius = self.region.sensing_radius_m[s];
            let mut leak = Vec::new();
            let mut hr2 = None;
            let mut block = offsets[s] + 3 + 3 * terms[s].len().max(1);
            for (t_index, term) in terms[s].iter().enumerate() {
                let ch = term.field.at(s, q);
                // With a stream the device's term is ln(1 + a(A + I)) − ln(1 + aI) and the Eve's
                // −ln(1 + b(B + J)) + ln(1 + bJ): the first of each pair is the single-stream term
                // with the total gain; the second pair is added below where I, J > 0.
                let jam = term.tx.stream_gain(&ch.h_e);
                let interference_d = interference[s][t_index];
                let gain_d = ch.h_d.dotc(&term.tx.beam).norm_sqr() + interference_d;
                let gain_e = ch.h_e.dotc(&term.tx.beam).norm_sqr() + jam;
                let tsys = term.field.sys;
                let pd = tsys.device_m[s];

                // Device: cost |f'(x₀)|·||q − p_d||² = |f'|(qᵀq − 2p_dᵀq) + const.
                let a1 = tsys.ref_gain * gain_d / tsys.noise_device_w;
                let x0 = (q[0] - pd[0]).powi(2) + (q[1] - pd[1]).powi(2) + h2;
                let snr = a1 * x0.powf(-k);
                let slope = term.weight * (k * snr / (x0 * (1.0 + snr))); // = weight·|f'(x₀)|
                if slope > 0.0 && slope.is_finite() {
                    for (j, idx) in [qx(s), qy(s)].into_iter().enumerate() {
                        prog.quadratic_cost(idx, idx, 2.0 * slope);
                        prog.linear_cost(idx, -2.0 * slope * pd[j]);
                    }
                }
                leak.push((tsys.ref_gain * gain_e / tsys.noise_eve_w, term.weight));
                if jam > 0.0 && term.weight > 0.0 {
                    // +ln(1 + b_J y^−k) is convex and decreasing in y: its tangent at y₀ is a lower
                    // bound, concave in q; up to a constant the cost |f'(y₀)|·||q − p_e||².
                    let b_j = tsys.ref_gain * jam / tsys.noise_eve_w;
                    let y0 = (q[0] - pe[0]).powi(2) + (q[1] - pe[1]).powi(2) + h2;
                    let snr = b_j * y0.powf(-k);
                    let slope = term.weight * (k * snr / (y0 * (1.0 + snr)));
                    if slope > 0.0 && slope.is_finite() {
                        for (j, idx) in [qx(s), qy(s)].into_iter().enumerate() {
                            prog.quadratic_cost(idx, idx, 2.0 * slope);
                            prog.linear_cost(idx, -2.0 * slope * pe[j]);
                        }
                    }
                }
                if interference_d > 0.0 {
                    // −ln(1 + a_I x^−k) is increasing in x: with x̄(q) = x₀ + 2(q₀ − p_d)ᵀ(q − q₀) ≤ x
                    // it is a lower bound, kept exactly as the Eve's term is (v_x ≤ ln x̄, a
                    // two-cone log-sum-exp).
                    let a_i = tsys.ref_gain * interference_d / tsys.noise_device_w;
                    let (iv_x, ir_x, iz1_x, iz2_x) = (block, block + 1, block + 2, block + 3);
                    block += 4;
                    let x0 = (q[0] - pd[0]).powi(2) + (q[1] - pd[1]).powi(2) + h2;
                    let (gx, gy) = (2.0 * (q[0] - pd[0]), 2.0 * (q[1] - pd[1]));
                    let xbar = Affine { terms: vec![(qx(s), gx), (qy(s), gy)], constant: x0 - gx * q[0] - gy * q[1] };
                    prog.exponential(Affine::var(iv_x), Affine::constant(1.0), xbar);
                    prog.exponential(Affine { terms: vec![(ir_x, -1.0)], constant: 0.0 }, Affine::constant(1.0), Affine::var(iz1_x));
                    prog.exponential(
                        Affine { terms: vec![(iv_x, -k), (ir_x, -1.0)], constant: a_i.ln() },
                        Affine::constant(1.0),
                        Affine::var(iz2_x),
                    );
                    prog.nonneg(&[Affine { terms: vec![(iz1_x, -1.0), (iz2_x, -1.0)], constant: 1.0 }]);
                    prog.linear_cost(ir_x, term.weight);
                }
                if term.weight > 0.0 {
                    let hr = *hr2.get_or_insert(ch.echo_gain);
                    // Sensing disc with frozen B (the sensing vector's gain: `h_e`'s but where
                    // sensing is apart), intersected with the region's disc.
                    let gain_s = ch.h_s().dotc(&term.tx.beam).norm_sqr() + term.tx.stream_gain(ch.h_s());
                    let y_max = (sys.reflection_gain * sys.ref_gain * sys.ref_gain * hr * gain_s
                        / (sys.noise_echo_w * sys.min_echo_snr))
                        .powf(1.0 / sys.alpha);
                    radius = radius.min((y_max - h2).max(0.0).sqrt());
                }
            }

            // Eve: v ≤ ln ȳ(q),  ȳ = y₀ + 2(q₀ − p_e)ᵀ(q − q₀).
            let y0 = (q[0] - pe[0]).powi(2) + (q[1] - pe[1]).powi(2) + h2;
            let (gx, gy) = (2.0 * (q[0] - pe[0]), 2.0 * (q[1] - pe[1]));
            let ybar = Affine { terms: vec![(qx(s), gx), (qy(s), gy)], constant: y0 - gx * q[0] - gy * q[1] };
            prog.exponential(Affine::var(iv(s)), Affine::constant(1.0), ybar);
            if leak.is_empty() {
                prog.equal_zero(&[Affine::var(ir(s, 0)), Affine::var(iz1(s, 0)), Affine::var(iz2(s, 0))]);
            }
            for (t, &(b1, weight)) in leak.iter().enumerate() {
                if b1 > 0.0 && weight > 0.0 {
                    // ln(1 + b' e^{−k v}) ≤ r.
                    prog.exponential(Affine { terms: vec![(ir(s, t), -1.0)], constant: 0.0 }, Affine::constant(1.0), Affine::var(iz1(s, t)));
                    prog.exponential(
                        Affine { terms: vec![(iv(s), -k), (ir(s, t), -1.0)], constant: b1.ln() },
                        Affine::constant(1.0),
                        Affine::var(iz2(s, t)),
                    );
                    prog.nonneg(&[Affine { terms: vec![(iz1(s, t), -1.0), (iz2(s, t), -1.0)], constant: 1.0 }]);
                    prog.linear_cost(ir(s, t), weight);
                } else {
                    // No leakage term: pin the unused slacks.
                    prog.equal_zero(&[Affine::var(ir(s, t)), Affine::var(iz1(s, t)), Affine::var(iz2(s, t))]);
                }
            }

            // Γ = 0 (no sensing demand): the disc is the whole plane.
            if radius.is_finite() {
                prog.second_order(&[
                    Affine::constant(radius),
                    Affine::var(qx(s)).plus(-pe[0]),
                    Affine::var(qy(s)).plus(-pe[1]),
                ]);
            }

            // Trust region.
            prog.second_order(&[
                Affine::constant(delta_m),
                Affine::var(qx(s)).plus(-q[0]),
                Affine::var(qy(s)).plus(-q[1]),
            ]);

            // Mobility.
            if s + 1 < n {
                prog.second_order(&[
                    Affine::constant(d_max),
                    Affine::var(qx(s + 1)).term(qx(s), -1.0),
                    Affine::var(qy(s + 1)).term(qy(s), -1.0),
                ]);
            } else {
                prog.second_order(&[
                    Affine::constant(d_max),
                    Affine::constant(sys.end_m[0]).term(qx(s), -1.0),
                    Affine::constant(sys.end_m[1]).term(qy(s), -1.0),
                ]);
            }
        }

        let sol = prog.solve(budget);
        match sol.status {
            ConicStatus::Solved { .. } => {}
            ConicStatus::Infeasible | ConicStatus::Unbounded | ConicStatus::Failed(_) => return Err(sol.status),
        }
        let mut q: Vec<Point2> = (0..n).map(|s| [sol.x[qx(s)], sol.x[qy(s)]]).collect();
        if q.iter().any(|p| !p[0].is_finite() || !p[1].is_finite()) {
            return Err(ConicStatus::Failed("non-finite solution"));
        }
        q[0] = sys.start_m;
        if !mobility_ok(sys, &q, 1e-9) {
            return Err(ConicStatus::Failed("mobility constraints violated after rounding"));
        }
        Ok(q)
    }
}

fn dist(a: Point2, b: Point2) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// `q₁ = start`, `||q_{s+1} − q_s|| ≤ D`, `||end − q_S|| ≤ D`, to relative slack `tol`.
pub fn mobility_ok(sys: &crate::model::System, q: &[Point2], tol: f64) -> bool {
    let d = sys.max_step_m * (1.0 + tol);
    q.first() == Some(&sys.start_m)
        && q.windows(2).all(|p| dist(p[0], p[1]) <= d)
        && q.last().is_some_and(|&l| dist(l, sys.end_m) <= d)
}
