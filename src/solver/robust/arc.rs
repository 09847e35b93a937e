//! The robust arc: a fast, deterministic robust beam of one slot at one position, the slot
//! value every trajectory algorithm climbs when some disc has a radius or eavesdroppers listen.
//!
//! Let `S` be the span of every listener's channels toward the points of its disc (numerically:
//! the dominant singular directions of sampled links, [`ListenerSpan`]). Write the beam as
//! `w = √τ·u·ŝ + √(P−τ)·v̂` with a unit *shape* `ŝ ∈ S`, a phase `u`, and `v̂` the normalised part
//! of `h_d` orthogonal to `S`. Then no listener hears `v̂`, so for every disc point
//!
//! ```text
//!   sensing margin  |h_e(p)ᴴw|²/c(p) = τ·|h_e(p)ᴴŝ|²/c(p)      Eve SNR  b(p)|g(p)ᴴw|² = τ·b(p)|g(p)ᴴŝ|²
//!   device gain     |h_dᴴw|² = (√τ·|ŝᴴh_d| + √(P−τ)·||h_d − Π_S h_d||)²       (u aligns the two)
//! ```
//!
//! and with `τ_min = 1/min_p margin(ŝ)` and `K = max_{e,p} b(p)|g(p)ᴴŝ|²` the slot's problem is
//! fact 3's arc in `τ ∈ [τ_min, P]` with Eve gain `K·τ`: the same closed form
//! ([`crate::solver::beam::arc_optimum`]). For a point target and no eavesdroppers `S` is the
//! line of `h_e` and this *is* fact 3. Under an angle-CRB limit with Rician channels sensing
//! bounds the LoS part `a(p)` while the UT leaks through `h_e(p)` (MODEL.md fact 16): `S` then
//! spans both, and the margin above is `|a(p)ᴴw|²/c(p)`.
//!
//! The shape. On the UT's disc every beam has `max_p b(p)G(p) ≥ max_p b(p)c(p) · min_p G(p)/c(p)`
//! (`G = |h_eᴴŝ|²`), with equality for a pattern proportional to the sensing threshold,
//! `G(p) ∝ c(p)`: that shape leaks the least for the sensing it buys. So `ŝ` is the least-squares
//! fit in `S` of the complex gains `√c(p)·e^{jθ_p}` at sampled points of the disc (boundary and
//! the chord under the UAV, where MODEL.md §9's worst points lie, [`super::disc`]), with gains 0
//! toward the other eavesdroppers' points, weighted by their Eve SNR relative to the UT's.
//! The phases `θ_p` start as those of a beam steered at the estimate and are refined by a few
//! Gerchberg–Saxton passes (`θ ← arg` of the fitted gain). Everything is a function of the
//! position alone, so finite differences of the value are meaningful.
//!
//! Where the fit cannot meet robust sensing at full power (a wide disc seen from afar: at r = 5 m
//! on the LoS preset the fitted pattern had a null on the disc at the route's last slot while a
//! beam with margin 1.4 exists), the shape is the part in `S` of the beam that fact 10's test
//! finds: the exchange method on the relaxation that maximises the device gain under robust
//! sensing ([`super::beam::robust_beam`] with [`Goal::DeviceGain`]). Its relaxation being
//! infeasible proves the position infeasible; a certified beam proves it feasible.
//!
//! Every value returned is the beam's value against the worst point found by the dense search
//! of [`super::disc`], never against the samples. The optimum of the semi-infinite problem can be
//! higher; [`super::beam`] (exchange, relaxation, polish) looks for it at the final trajectory.

use crate::channel::{CVec, ChannelField, C64};
use crate::model::Point2;
use crate::solver::beam::{ArcGeometry, ArcOptimum, BeamCoefficients};
use crate::solver::slot::BeamRule;

use super::disc::{DiscPoint, SlotListeners};
use super::sdr::Goal;
use crate::solver::conic::Budget;
use nalgebra::DMatrix;

/// Exchange rounds of fact 10's test where the fit falls short, and the seconds each
/// relaxation may take (the slot value has no deadline of its own; this bounds it).
const FEASIBILITY_ROUNDS: usize = 12;
const FEASIBILITY_SECONDS: f64 = 1.0;
/// Side of the cells of UAV positions that share one beam of fact 10's test, m.
const FEASIBILITY_CELL_M: f64 = 0.5;

/// Gerchberg–Saxton passes of the shape fit.
const PHASE_PASSES: usize = 3;
/// Tikhonov weight of the fit, relative to its largest squared singular value: keeps the shape
/// away from super-directive combinations of nearly parallel links.
const RIDGE: f64 = 1e-9;
/// Listener-span directions with a singular value below this fraction of the largest are
/// dropped: what they carry is below 1e-20 of any listener's gain.
pub const SPAN_TOLERANCE: f64 = 1e-10;
/// The shape is fitted in the directions of the span above this fraction of its largest
/// singular value: the weak ones buy an exactly flat pattern with super-directive, power-hungry
/// combinations (the margin per unit power fell 400-fold in a test with all of them).
const FIT_SPAN_TOLERANCE: f64 = 1e-3;
/// Samples of a disc boundary in the fit at least, and at most.
const MIN_FIT_BOUNDARY: usize = 12;
const MAX_FIT_BOUNDARY: usize = 96;
/// Chord samples in the fit, after the estimate and before the boundary in [`disc_points`].
pub const FIT_CHORD: usize = 5;

/// A robust beam of one slot from the arc, with what set its value.
#[derive(Debug, Clone)]
pub struct ArcBeam {
    pub w: CVec,
    /// Robust secrecy value of `w` (without `[·]⁺`), bps/Hz.
    pub value_bps_hz: f64,
    /// The unit shape and the power `τ` along it.
    pub shape: CVec,
    pub tau_w: f64,
    /// Where the sensing margin of the shape is smallest, and the Eve point that sets `K`.
    pub worst_sensing: Point2,
    pub worst_eve: DiscPoint,
}

/// The span `S` of the listeners' links of one slot at one position.
pub struct ListenerSpan {
    /// Orthonormal columns, Nt × m.
    pub basis: Vec<CVec>,
}

impl ListenerSpan {
    /// `Π_S h`.
    pub fn project(&self, h: &CVec) -> CVec {
        let mut out = CVec::zeros(h.len());
        for u in &self.basis {
            out += u * u.dotc(h);
        }
        out
    }

}

/// A fit point: its link vector, the target magnitude and the weight of its residual.
struct FitPoint {
    h: CVec,
    /// `√c(p)` for UT points, 0 for other eavesdroppers.
    magnitude: f64,
    weight: f64,
}

/// The device channel's residual outside the listener span below this fraction of its norm is
/// rounding, not a direction.
const RESIDUAL_TOLERANCE: f64 = 1e-12;

/// Points on the boundary of a disc for the fit, spaced like the search's samples but coarser.
pub fn boundary_points(view: &SlotListeners<'_, '_>, centre: Point2, r: f64, per_period: f64) -> Vec<Point2> {
    let sys = view.field.sys;
    let span = 2.0 * std::f64::consts::PI * sys.spacing_wavelengths * 2.0 * std::f64::consts::PI * r / sys.altitude_m;
    let per = 2.0 * std::f64::consts::PI / (per_period * (sys.tx_antennas.max(2) - 1) as f64);
    let n = ((span / per).ceil() as usize).clamp(MIN_FIT_BOUNDARY, (MAX_FIT_BOUNDARY as f64 * per_period / 2.0) as usize);
    (0..n)
        .map(|i| {
            let t = 2.0 * std::f64::consts::PI * i as f64 / n as f64;
            [centre[0] + r * t.cos(), centre[1] + r * t.sin()]
        })
        .collect()
}

/// The estimate, the chord under the UAV and the boundary samples of listener `e`'s disc.
pub fn disc_points(view: &SlotListeners<'_, '_>, e: usize) -> Vec<Point2> {
    let c = view.estimate(e);
    let r = view.radius(e);
    let mut pts = vec![c];
    if r > 0.0 {
        let dy = (view.q[1] - c[1]).clamp(-r, r);
        let half = (r * r - dy * dy).max(0.0).sqrt();
        for i in 0..FIT_CHORD {
            let x = c[0] - half + 2.0 * half * i as f64 / (FIT_CHORD - 1) as f64;
            pts.push([x, c[1] + dy]);
        }
        pts.extend(boundary_points(view, c, r, 2.0));
    }
    pts
}

/// The listener span from a set of unit link vectors (directions whose singular value is above
/// [`SPAN_TOLERANCE`] of the largest), and its part above [`FIT_SPAN_TOLERANCE`], from one SVD.
fn spans_of(links: &[CVec], nt: usize) -> (ListenerSpan, ListenerSpan) {
    let m = DMatrix::from_fn(nt, links.len(), |i, j| links[j][i]);
    let svd = m.svd(true, false);
    let u = svd.u.expect("requested");
    let top = svd.singular_values.iter().copied().fold(0.0, f64::max);
    let above = |tol: f64| ListenerSpan {
        basis: (0..svd.singular_values.len()).filter(|&k| svd.singular_values[k] > tol * top).map(|k| u.column(k).into_owned()).collect(),
    };
    (above(SPAN_TOLERANCE), above(FIT_SPAN_TOLERANCE))
}

/// Fit the shape: `min_c Σ_p weight_p²|r_pᴴc − γ_p|² + ridge·||c||²` with `r_p = Uᴴh_p`, the
/// UT targets' phases refined by Gerchberg–Saxton. Returns `ŝ = Uc/||Uc||`.
fn fit_shape(span: &ListenerSpan, points: &[FitPoint], initial_phase: &[C64]) -> Option<CVec> {
    let m = span.basis.len();
    let k = points.len();
    if m == 0 || k == 0 {
        return None;
    }
    let rows = DMatrix::from_fn(k, m, |i, j| span.basis[j].dotc(&points[i].h).conj() * points[i].weight);
    let svd = rows.clone().svd(true, true);
    let top = svd.singular_values.iter().copied().fold(0.0, f64::max);
    if top <= 0.0 {
        return None;
    }
    let ridge = RIDGE * top * top;
    let (u, vt) = (svd.u.as_ref()?, svd.v_t.as_ref()?);
    // Ridge solution: c = V diag(σ/(σ² + ridge)) Uᴴ b.
    let solve = |b: &nalgebra::DVector<C64>| -> CVec {
        let ub = u.adjoint() * b;
        let scaled = CVec::from_iterator(ub.len(), ub.iter().zip(svd.singular_values.iter()).map(|(x, s)| *x * (*s / (s * s + ridge))));
        vt.adjoint() * scaled
    };
    let mut phase: Vec<C64> = initial_phase.to_vec();
    let mut c = CVec::zeros(m);
    for pass in 0..=PHASE_PASSES {
        let b = nalgebra::DVector::from_iterator(k, points.iter().zip(&phase).map(|(p, ph)| *ph * (p.magnitude * p.weight)));
        c = solve(&b);
        if pass == PHASE_PASSES {
            break;
        }
        let fitted = &rows * &c;
        for (i, p) in points.iter().enumerate() {
            if p.magnitude > 0.0 && fitted[i].norm() > 0.0 {
                phase[i] = fitted[i] / C64::from(fitted[i].norm());
            }
        }
    }
    let mut s = CVec::zeros(span.basis[0].len());
    for (b, cj) in span.basis.iter().zip(c.iter()) {
        s += b * *cj;
    }
    let n = s.norm();
    (n > 0.0 && n.is_finite()).then(|| s / C64::from(n))
}

/// The fitted shape of one slot at one position and what the dense search found for it.
pub struct Shape {
    /// Unit-norm shape `ŝ ∈ S`.
    pub shape: CVec,
    /// The listener span `S` (to [`SPAN_TOLERANCE`]).
    pub span: ListenerSpan,
    /// The smallest sensing margin of `ŝ` over the UT's disc (per unit power along it), where.
    pub margin: f64,
    pub worst_sensing: Point2,
    /// The largest Eve SNR of `ŝ` over every disc (per unit power), where.
    pub eve_per_tau: f64,
    pub worst_eve: DiscPoint,
    /// The fit's points: the UT's disc, and each other listener's (its index, the point).
    pub ut_points: Vec<Point2>,
    pub eve_points: Vec<DiscPoint>,
}

/// Fit the shape of slot `s` at `q` (module docs); `None` if the fit degenerates.
pub fn shape_at(field: &ChannelField<'_>, s: usize, q: Point2) -> Option<Shape> {
    let sys = field.sys;
    let view = SlotListeners::new(field, s, q);
    // Fit points: the UT's disc with targets √c(p), then every other eavesdropper's with 0.
    let centre = view.estimate(0);
    let h_centre = view.sensing_link(centre).h;
    let b_centre = field.listener_snr_per_gain(0, crate::channel::geometry(q, centre, sys.altitude_m).0);
    let mut fit = Vec::new();
    let mut phase = Vec::new();
    let mut links = Vec::new();
    let ut_points = disc_points(&view, 0);
    for &p in &ut_points {
        let link = view.sensing_link(p);
        let c = link.coefficient;
        let ph = link.h.dotc(&h_centre);
        phase.push(if ph.norm() > 0.0 { ph / C64::from(ph.norm()) } else { C64::from(1.0) });
        links.push(&link.h / C64::from(link.h.norm().max(1e-300)));
        // Relative error of the gain: residual / √c(p).
        fit.push(FitPoint { magnitude: c.sqrt(), weight: 1.0 / c.sqrt(), h: link.h });
        // Where sensing bounds the LoS part alone (a CRB limit under Rician channels) the UT
        // still hears through its own channel: `v̂` must miss that too.
        if field.sensing_apart() {
            let leak = view.eve_link(0, p).h;
            links.push(&leak / C64::from(leak.norm().max(1e-300)));
        }
    }
    let c_centre = view.sensing_link(centre).coefficient;
    let mut eve_points = Vec::new();
    for e in 1..view.listener_count() {
        for p in disc_points(&view, e) {
            let link = view.eve_link(e, p);
            // The leakage relative to the UT's at unit margin: b_e(p)|gᴴs|² / (b_UT c)_centre.
            let weight = (link.coefficient / (b_centre * c_centre)).sqrt();
            links.push(&link.h / C64::from(link.h.norm().max(1e-300)));
            fit.push(FitPoint { magnitude: 0.0, weight, h: link.h });
            phase.push(C64::from(1.0));
            eve_points.push(DiscPoint { listener: e, p });
        }
    }
    let (span, fit_span) = spans_of(&links, sys.tx_antennas);
    let shape = fit_shape(&fit_span, &fit, &phase)?;
    let probe = view.probe(&shape);
    let (worst_sensing, margin) = view.worst_sensing(&probe);
    let (worst_eve, eve_per_tau) = view.worst_eve(&probe);
    (margin > 0.0).then_some(Shape { shape, span, margin, worst_sensing, eve_per_tau, worst_eve, ut_points, eve_points })
}

/// The fitted shape, or where it cannot meet robust sensing at full power, the shape of fact
/// 10's beam (module docs); `None` if neither meets it.
pub fn sensing_shape(field: &ChannelField<'_>, s: usize, q: Point2) -> Option<(Shape, ShapeSource)> {
    let fitted = shape_at(field, s, q);
    if fitted.as_ref().is_some_and(|sh| sh.margin * field.sys.power_w >= 1.0) {
        return fitted.map(|sh| (sh, ShapeSource::Fit));
    }
    let sh = fitted?;
    // The beam of fact 10 at the centre of q's cell, carried to q (its part in q's span); only
    // where that misses sensing, the test at q itself. Finite differences and nearby iterates
    // share a cell, so a slot's relaxations are a few per cell, not one per evaluation.
    let cell = |x: f64| (x / FEASIBILITY_CELL_M).floor();
    let (cx, cy) = (cell(q[0]), cell(q[1]));
    let centre = [(cx + 0.5) * FEASIBILITY_CELL_M, (cy + 0.5) * FEASIBILITY_CELL_M];
    let feasibility_beam = |at: Point2| {
        let budget = Budget::seconds(FEASIBILITY_SECONDS);
        super::beam::robust_beam(field, Goal::DeviceGain, s, at, None, &[], FEASIBILITY_ROUNDS, &budget).ok().map(|b| b.w)
    };
    let carried = field.cell_beams.get_or_compute((s, cx as i64, cy as i64), || feasibility_beam(centre));
    if let Some(shape) = carried.as_ref().and_then(|w| shape_in_span(field, s, q, &sh.span, w)) {
        return Some((shape.into_shape(sh), ShapeSource::Feasibility));
    }
    let w = feasibility_beam(q)?;
    Some((shape_in_span(field, s, q, &sh.span, &w)?.into_shape(sh), ShapeSource::Feasibility))
}

/// Where a shape came from, and so how far the span argument of the module docs holds for it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ShapeSource {
    /// The fit: its disc's links are sampled densely enough that `v̂` leaks nothing.
    Fit,
    /// Fact 10's beam on a disc too wide for the fit: the sampled span misses directions of
    /// unsampled points, so `v̂`'s leak is measured by the dense search of the whole beam.
    Feasibility,
}

/// A shape from a beam that meets robust sensing: its part in the listener span, and what the
/// dense search finds for it; `None` if it misses sensing at full power.
struct SpanShape {
    shape: CVec,
    margin: f64,
    worst_sensing: Point2,
    eve_per_tau: f64,
    worst_eve: DiscPoint,
}

impl SpanShape {
    fn into_shape(self, mut sh: Shape) -> Shape {
        sh.shape = self.shape;
        sh.margin = self.margin;
        sh.worst_sensing = self.worst_sensing;
        sh.eve_per_tau = self.eve_per_tau;
        sh.worst_eve = self.worst_eve;
        sh
    }
}

fn shape_in_span(field: &ChannelField<'_>, s: usize, q: Point2, span: &ListenerSpan, w: &CVec) -> Option<SpanShape> {
    let inside = span.project(w);
    let norm = inside.norm();
    if norm <= 0.0 || !norm.is_finite() {
        return None;
    }
    let shape = inside / C64::from(norm);
    let view = SlotListeners::new(field, s, q);
    let probe = view.probe(&shape);
    let (worst_sensing, margin) = view.worst_sensing(&probe);
    let (worst_eve, eve_per_tau) = view.worst_eve(&probe);
    (margin * field.sys.power_w >= 1.0).then_some(SpanShape { shape, margin, worst_sensing, eve_per_tau, worst_eve })
}

/// The best worst-case sensing rate the fitted shape reaches at full power, bps/Hz (the
/// diagnosis of an infeasible slot).
pub fn best_sensing_rate(field: &ChannelField<'_>, s: usize, q: Point2) -> f64 {
    let margin = shape_at(field, s, q).map_or(0.0, |sh| sh.margin);
    (field.sys.min_echo_snr * field.sys.power_w * margin).ln_1p() / std::f64::consts::LN_2
}

/// The robust arc of slot `s` at `q` for `rule`; `None` where robust sensing cannot be met with
/// the fitted shape at full power, nor with fact 10's beam.
pub fn arc_beam(field: &ChannelField<'_>, rule: BeamRule, s: usize, q: Point2) -> Option<ArcBeam> {
    let (shape, source) = sensing_shape(field, s, q)?;
    arc_beam_from(field, rule, s, q, shape, source)
}

/// [`arc_beam`] with the fitted shape only (no relaxation: the diagnosis's scan of many
/// positions).
pub fn fitted_arc_beam(field: &ChannelField<'_>, rule: BeamRule, s: usize, q: Point2) -> Option<ArcBeam> {
    arc_beam_from(field, rule, s, q, shape_at(field, s, q)?, ShapeSource::Fit)
}

fn arc_beam_from(field: &ChannelField<'_>, rule: BeamRule, s: usize, q: Point2, shape: Shape, source: ShapeSource) -> Option<ArcBeam> {
    let sys = field.sys;
    let view = SlotListeners::new(field, s, q);
    let ch = field.at(s, q);
    let Shape { shape, span, margin, worst_sensing, eve_per_tau, worst_eve, .. } = shape;
    let tau_min = 1.0 / margin;
    let rho = shape.dotc(&ch.h_d);
    // Twice: where h_d lies almost in the span, one pass leaves a residual whose rounding error
    // is a sizeable part of it, and v̂ then overlaps the shape (measured: 1.25%, the beam 4.5e-4
    // over the power budget). A residual at rounding level is no direction at all.
    let once = &ch.h_d - span.project(&ch.h_d);
    let mut v = &once - span.project(&once);
    if v.norm() <= RESIDUAL_TOLERANCE * ch.h_d.norm() {
        v.fill(C64::from(0.0));
    }
    let nu = v.norm();
    let geo = ArcGeometry { eve_gain_max: 1.0, rho_abs: rho.norm(), nu };
    let coef = BeamCoefficients { a: ch.a, b: eve_per_tau, c: tau_min, power_w: sys.power_w };
    let tau = match rule.optimum(&geo, &coef) {
        ArcOptimum::Feasible { tau, .. } => tau,
        ArcOptimum::Infeasible { .. } => return None,
    };
    let unit = if rho.norm() > 0.0 { rho / C64::from(rho.norm()) } else { C64::from(1.0) };
    let build = |tau: f64| -> CVec {
        let mut w = &shape * (unit * tau.sqrt());
        if nu > 0.0 {
            w += &v * C64::from((sys.power_w - tau).max(0.0).sqrt() / nu);
        }
        w
    };
    // What v̂ leaks through the span's dropped directions (below 1e-10 in amplitude) can still
    // shave a few ulps off the margin at the worst point: top τ up by exactly that.
    let dense = source == ShapeSource::Feasibility;
    let worst_of = |probe: &super::disc::Probe<'_>| if dense { view.worst_sensing(probe) } else { (worst_sensing, view.sensing_margin(probe, worst_sensing)) };
    let mut tau = tau;
    let mut w = build(tau);
    let mut probe = view.probe(&w);
    let (mut worst_sensing, mut sensing) = worst_of(&probe);
    for _ in 0..3 {
        if sensing >= 1.0 {
            break;
        }
        tau = (tau / sensing * (1.0 + 1e-12)).min(sys.power_w);
        w = build(tau);
        probe = view.probe(&w);
        (worst_sensing, sensing) = worst_of(&probe);
    }
    if sensing < 1.0 - 1e-12 {
        return None;
    }
    let (worst_eve, eve) = if dense {
        view.worst_eve(&probe)
    } else {
        (worst_eve, view.eve_snr(&probe, worst_eve.listener, worst_eve.p).max(eve_per_tau * tau))
    };
    let device = ch.a * ch.h_d.dotc(&w).norm_sqr();
    let value = (device.ln_1p() - eve.ln_1p()) / std::f64::consts::LN_2;
    Some(ArcBeam { w, value_bps_hz: value, shape, tau_w: tau, worst_sensing, worst_eve })
}
