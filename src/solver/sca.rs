//! The paper's SCA transmit-beam step (Sec. III.A, eqs. pro2_1, pro2_2, pro202) for one slot,
//! with the UAV position `q` and the receive beam `u` (MRC, MODEL.md fact 1) fixed.
//!
//! The true per-slot problem (MODEL.md fact 3) is
//!
//! ```text
//!   maximize   log2(1 + a|h_dᴴw|²) − log2(1 + b|h_eᴴw|²)
//!   subject to ||w||² ≤ P,   |h_eᴴw|² ≥ c
//! ```
//!
//! (sensing bounds `|h_sᴴw|²` where an angle-CRB limit meets Rician channels, MODEL.md §11:
//! [`crate::channel::SlotChannel::h_s`]; the program takes it as it is, `h_s = h_e` elsewhere)
//! with `w ∈ C^Nt` (√W), `a = ρ d_d^−κ/σ_d²`, `b = ρ d_e^−κ/σ_e²` (1/W) and the MRC sensing
//! threshold `c` (W). Around the current feasible beam `w₀` (with `z_d = h_dᴴw₀`,
//! `z_e = h_eᴴw₀`) one SCA step solves the convex program
//!
//! ```text
//!   maximize    r − (e − e₀)/(1 + e₀)                                  [nats]
//!   over        v ∈ C^Nt (w = √P·v; solved in span{h_d, h_e, h_s}, see [`step`]),  g, e, r ∈ R
//!   subject to  ||v|| ≤ 1                                              (power, SOC)
//!               g ≤ a·(2√P·Re(z_d* h_dᴴv) − |z_d|²)                    (pro2_1, affine)
//!               2√P·Re(z_s* h_sᴴv) − |z_s|² ≥ c                        (pro2_2, affine)
//!               e ≥ b·P·|h_eᴴv|²                                       (rotated SOC)
//!               (r, 1, 1 + g) ∈ K_exp   ⇔   r ≤ ln(1 + g)              (exponential cone)
//! ```
//!
//! where `e₀ = b|z_e|²` and `z_s = h_sᴴw₀`. Why this is a minorise–maximise step:
//! * `|hᴴw|²` is convex in `w`, so its tangent `2Re(z*·hᴴw) − |z|²` is a global *lower* bound
//!   (tight at `w₀`): the device SNR `g` and the sensing constraint are restricted, never relaxed,
//!   so every feasible point of the program is feasible for the true problem.
//! * `ln(1 + e)` is concave in `e`, so its tangent `ln(1+e₀) + (e−e₀)/(1+e₀)` is a global *upper*
//!   bound; subtracting it gives a lower bound of `−ln(1 + b|h_eᴴw|²)`.
//!
//! Hence the surrogate is a global lower bound of the true objective (times `ln 2`), tight at
//! `w₀`, and `w₀` is feasible: the optimum of the program cannot be worse than `w₀`. Numerically
//! (interior-point tolerance) that is re-checked on the true objective, and `w₀` is kept whenever
//! the solve fails, is infeasible, or the candidate is not at least as good.
//!
//! This is the average objective the paper states (slots decouple for fixed `q`), not the
//! max–min form that the paper's common slack `γ̄` would produce.

use crate::channel::{CVec, SlotChannel, C64};

use super::beam::secrecy_value;
use super::conic::{Affine, Budget, ComplexBlock, ConicProgram, ConicStatus};

/// Relative margin the program keeps inside the sensing and power constraints, so that the
/// interior-point solution satisfies the true constraints after a tiny rescale.
const MARGIN: f64 = 1e-9;

/// Result of one SCA step for one slot.
#[derive(Debug, Clone)]
pub struct ScaStep {
    pub w: CVec,
    /// True secrecy value (without `[·]⁺`) of `w`, bps/Hz.
    pub value_bps_hz: f64,
    /// Whether the program's point replaced `w₀`.
    pub accepted: bool,
    /// How the conic solve ended.
    pub status: ConicStatus,
}

/// True secrecy value of `w` in slot channel `ch` (bps/Hz, no `[·]⁺`).
pub fn slot_value(ch: &SlotChannel, w: &CVec) -> f64 {
    secrecy_value(ch.a, ch.b, ch.h_d.dotc(w).norm_sqr(), ch.h_e.dotc(w).norm_sqr())
}

/// Does `w` meet `||w||² ≤ P` and `|h_sᴴw|² ≥ c` (relative slack `tol`)?
pub fn feasible(ch: &SlotChannel, w: &CVec, power_w: f64, tol: f64) -> bool {
    w.norm_squared() <= power_w * (1.0 + tol) && ch.h_s().dotc(w).norm_sqr() >= ch.c * (1.0 - tol)
}

/// One SCA step from the feasible beam `w0` (see the module docs). Never returns a beam worse
/// than `w0`; returns `w0` itself if `w0` is not feasible.
///
/// The program is solved in the coordinates of an orthonormal basis `U = [ê, v̂]` of
/// span{h_e, h_d} (`ê = h_e/||h_e||`, `v̂` the normalised part of `h_d` orthogonal to `ê`;
/// one column when `h_d ∥ h_e`; the part of `h_s` outside it a third column where sensing is
/// apart): with `w = U·c`, `hᴴw = (Uᴴh)ᴴc` and `||w|| = ||c||`. This is
/// exact, not an approximation: the program depends on `w` only through `h_dᴴw`, `h_eᴴw`,
/// `h_sᴴw` and `||w||`, and the orthogonal projection of any feasible `w` onto the span keeps the
/// first three and does not increase the last, so an optimum lies in the span (MODEL.md fact 3
/// makes the same argument). It shrinks the program from `2Nt + 3` to at most 9 variables;
/// [`step_full_space`] solves the same program over all of `C^Nt`.
pub fn step(ch: &SlotChannel, w0: &CVec, power_w: f64, budget: &Budget) -> ScaStep {
    let e = ch.h_e.norm();
    if e <= 0.0 {
        return step_full_space(ch, w0, power_w, budget);
    }
    let mut basis: Vec<CVec> = Vec::with_capacity(3);
    for h in [&ch.h_e, &ch.h_d, ch.h_s()] {
        let mut v = h.clone();
        for u in &basis {
            v -= u * u.dotc(&v);
        }
        let nu = v.norm();
        if nu > 1e-9 * h.norm() {
            basis.push(v / C64::from(nu));
        }
    }
    let coords = |h: &CVec| CVec::from_iterator(basis.len(), basis.iter().map(|u| u.dotc(h)));
    let reduced = Reduced::nominal(coords(&ch.h_d), coords(&ch.h_e), coords(ch.h_s()), ch.a, ch.b, ch.c);
    let v0 = slot_value(ch, w0);
    let keep = |status| ScaStep { w: w0.clone(), value_bps_hz: v0, accepted: false, status };
    if !feasible(ch, w0, power_w, 1e-9) {
        return keep(ConicStatus::Infeasible);
    }
    let (c, status) = match solve_program(&reduced, &coords(w0), power_w, budget) {
        Ok(ok) => ok,
        Err(st) => return keep(st),
    };
    let mut w = CVec::zeros(w0.len());
    for (u, ck) in basis.iter().zip(c.iter()) {
        w += u * *ck;
    }
    finish(ch, w0, v0, w, power_w, status)
}

/// [`step`] over all `2Nt` real coordinates of `w` (no subspace reduction); same optimum, for
/// checking the reduction.
pub fn step_full_space(ch: &SlotChannel, w0: &CVec, power_w: f64, budget: &Budget) -> ScaStep {
    let v0 = slot_value(ch, w0);
    let keep = |status| ScaStep { w: w0.clone(), value_bps_hz: v0, accepted: false, status };
    if !feasible(ch, w0, power_w, 1e-9) {
        return keep(ConicStatus::Infeasible);
    }
    let reduced = Reduced::nominal(ch.h_d.clone(), ch.h_e.clone(), ch.h_s().clone(), ch.a, ch.b, ch.c);
    match solve_program(&reduced, w0, power_w, budget) {
        Ok((w, status)) => finish(ch, w0, v0, w, power_w, status),
        Err(st) => keep(st),
    }
}

/// Rescale into the power budget, then accept only a feasible, not-worse beam.
fn finish(ch: &SlotChannel, w0: &CVec, v0: f64, mut w: CVec, power_w: f64, status: ConicStatus) -> ScaStep {
    if w.iter().any(|z| !z.re.is_finite() || !z.im.is_finite()) {
        return ScaStep { w: w0.clone(), value_bps_hz: v0, accepted: false, status: ConicStatus::Failed("non-finite solution") };
    }
    let p = w.norm_squared();
    if p > power_w {
        w *= C64::from((power_w / p).sqrt());
    }
    let v = slot_value(ch, &w);
    if feasible(ch, &w, power_w, 0.0) && v >= v0 {
        ScaStep { w, value_bps_hz: v, accepted: true, status }
    } else {
        ScaStep { w: w0.clone(), value_bps_hz: v0, accepted: false, status }
    }
}

/// Channel data of the program in some coordinates: the device link, the Eve links
/// `(g_m, b_m)` and the sensing links `(t_j, c_j)`. The nominal slot has one of each, `h_e` and
/// `h_s`; the robust beam step of MODEL.md §9 has one per point of its finite set, and its Eve
/// term is the largest of them: `e ≥ b_m P|g_mᴴv|²` for every `m`.
pub struct Reduced {
    pub h_d: CVec,
    pub a: f64,
    pub eves: Vec<(CVec, f64)>,
    pub sensing: Vec<(CVec, f64)>,
}

impl Reduced {
    fn nominal(h_d: CVec, h_e: CVec, h_s: CVec, a: f64, b: f64, c: f64) -> Self {
        Reduced { h_d, a, eves: vec![(h_e, b)], sensing: vec![(h_s, c)] }
    }
}

/// What the tangent program maximises.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TangentGoal {
    /// The secrecy surrogate of the module docs.
    Secrecy,
    /// The device gain alone (`mrt`): `g`.
    DeviceGain,
}

/// Build and solve the program of the module docs in the coordinates of `k`; returns `w`
/// (same coordinates, √W) or the conic status when there is no usable point.
pub fn solve_program(k: &Reduced, w0: &CVec, power_w: f64, budget: &Budget) -> Result<(CVec, ConicStatus), ConicStatus> {
    solve_program_for(k, TangentGoal::Secrecy, w0, power_w, budget)
}

/// [`solve_program`] for either goal.
pub fn solve_program_for(k: &Reduced, goal: TangentGoal, w0: &CVec, power_w: f64, budget: &Budget) -> Result<(CVec, ConicStatus), ConicStatus> {
    let n = w0.len();
    let z_d = k.h_d.dotc(w0);
    let z_sensing: Vec<C64> = k.sensing.iter().map(|(t, _)| t.dotc(w0)).collect();
    if z_sensing.iter().any(|z| z.norm_sqr() <= 0.0) {
        return Err(ConicStatus::Infeasible);
    }
    let sp = power_w.sqrt();
    // Variables: v (2n reals), g, e, r.
    let blk = ComplexBlock { offset: 0, len: n };
    let (ig, ie, ir) = (2 * n, 2 * n + 1, 2 * n + 2);
    let mut prog = ConicProgram::new(2 * n + 3);
    let e0 = k.eves.iter().map(|(g, b)| b * g.dotc(w0).norm_sqr()).fold(0.0, f64::max);
    match goal {
        TangentGoal::Secrecy => {
            prog.linear_cost(ir, -1.0);
            prog.linear_cost(ie, 1.0 / (1.0 + e0));
        }
        // The device gain in the program's units (a·|h_dᴴw|² is the SNR), scaled to order one.
        TangentGoal::DeviceGain => prog.linear_cost(ig, -1.0 / (1.0 + k.a * z_d.norm_sqr())),
    }
    let scale = |mut a: Affine, f: f64| {
        for t in a.terms.iter_mut() {
            t.1 *= f;
        }
        a
    };

    // ||v|| ≤ 1 − margin.
    prog.second_order(&blk.norm_rows(1.0 - MARGIN));
    // g ≤ a(2√P Re(z_d* h_dᴴv) − |z_d|²), with Re(z_d* h_dᴴv) = Re((z_d h_d)ᴴv).
    let dev = scale(blk.re_inner(&(&k.h_d * z_d)), 2.0 * sp * k.a).term(ig, -1.0).plus(-k.a * z_d.norm_sqr());
    let mut rows = vec![dev];
    // Sensing, scaled by 1/|z_j|²: (2√P Re(z_j* t_jᴴv) − |z_j|²)/|z_j|² − c_j(1+margin)/|z_j|² ≥ 0.
    for ((t, c), z) in k.sensing.iter().zip(&z_sensing) {
        let z2 = z.norm_sqr();
        rows.push(scale(blk.re_inner(&(t * *z)), 2.0 * sp / z2).plus(-1.0 - c * (1.0 + MARGIN) / z2));
    }
    prog.nonneg(&rows);
    if goal == TangentGoal::Secrecy {
        // e ≥ b_m P|g_mᴴv|²  ⇔  (e+1)/2 ≥ ||((e−1)/2, √(b_m P)Re(g_mᴴv), √(b_m P)Im(g_mᴴv))||.
        for (g, b) in &k.eves {
            let sb = (b * power_w).sqrt();
            prog.second_order(&[
                Affine { terms: vec![(ie, 0.5)], constant: 0.5 },
                Affine { terms: vec![(ie, 0.5)], constant: -0.5 },
                scale(blk.re_inner(g), sb),
                scale(blk.im_inner(g), sb),
            ]);
        }
        // r ≤ ln(1 + g).
        prog.exponential(Affine::var(ir), Affine::constant(1.0), Affine::var(ig).plus(1.0));
    }

    let sol = prog.solve(budget);
    match sol.status {
        ConicStatus::Solved { .. } => Ok((blk.read(&sol.x) * C64::from(sp), sol.status)),
        // Infeasible cannot happen in exact arithmetic (w₀ is feasible); unbounded cannot
        // happen (r ≤ ln(1+g) with g bounded, and g ≤ the device tangent); a failed solve's
        // iterate is not trusted.
        ConicStatus::Infeasible | ConicStatus::Unbounded | ConicStatus::Failed(_) => Err(sol.status),
    }
}
