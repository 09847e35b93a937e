//! The dedicated sensing stream (MODEL.md §10): the UAV sends `x = w·s + z`, `z ~ CN(0, R)`
//! known to it alone, with `||w||² + tr R ≤ P`. For a device and an Eve of one slot
//!
//! ```text
//!   γ_d = a|h_dᴴw|² / (1 + a·h_dᴴRh_d),   γ_e = b|h_eᴴw|² / (1 + b·h_eᴴRh_e),
//!   sensing  h_eᴴ(wwᴴ + R)h_e ≥ c        (the receiver knows both streams; MRC, fact 1)
//! ```
//!
//! * [`capacity_bps_hz`] — fact 12: no transmission keeps more than
//!   `C = [log2 λ_max(I + aP·h_dh_dᴴ, I + bP·h_eh_eᴴ)]⁺` secret. In the basis `(ê, v̂)` of
//!   fact 3 the pencil is 2×2 (`h_d = (|ρ|, ν)`, `h_e = (√E, 0)`), so `C` is closed form, O(1)
//!   from the arc invariants.
//! * [`structured_optimum`] — fact 13: the stream `R = p·ẽẽᴴ` along `ẽ`, the unit part of `h_e`
//!   orthogonal to `h_d`, never reaches the device and puts `p·g` on the Eve
//!   (`g = |ẽᴴh_e|² = E·ν²/||h_d||²`). For a fixed `p ∈ [0, P]` the information beam is fact 3
//!   with `P' = P − p`, `b' = b/(1 + b·p·g)`, `c' = [c − p·g]⁺`: O(1) and global. So the slot is
//!   a one-dimensional search over `p`; the value need not be unimodal in `p`, so a log grid from
//!   `1e-9·P` to `P` (with `p = 0`, the single stream, and `p = c/g`, all sensing on the stream)
//!   is refined by golden section around its best point.
//! * [`relaxed_bound`] — fact 13's relaxation: dropping the device's interference and giving the
//!   stream the full gain `p·E` at the Eve can only raise the value, and the relaxation is the
//!   same search with `E` in place of `g`. Fact 3's value `Φ(P', b', c')` rises with `P'` and
//!   falls with `b'` and `c'`, so on any grid `0 = p_0 < … < p_n = P` the relaxation is at most
//!   `max_i Φ(P − p_i, b'(p_{i+1}), c'(p_{i+1}))`: a bound on every grid, refined where it is
//!   highest.
//!
//! Fact 14's semidefinite program (discs, eavesdroppers, strongly correlated channels) is in
//! [`sdp`]; the per-slot problem that uses all of them is [`super::slot::Stream`].

pub mod robust;
pub mod sdp;

use super::beam::{arc_optimum, arc_point, secrecy_value, ArcGeometry, ArcOptimum, ArcPoint, BeamCoefficients};

/// Fact 12 for one Eve: `[log2 λ_max(I + aP·h_dh_dᴴ, I + bP·h_eh_eᴴ)]⁺`, bps/Hz, from the arc
/// invariants `(E, |ρ|, ν)` of `(h_d, h_e)` and the slot's `a`, `b` and `P`.
pub fn capacity_bps_hz(g: &ArcGeometry, k: &BeamCoefficients) -> f64 {
    let (ad, be) = (k.a * k.power_w, k.b * k.power_w);
    // N = M2^{-1/2} M1 M2^{-1/2} with M1 = I + ad·[ρ²  ρν; ρν  ν²], M2 = diag(1 + be·E, 1).
    let d1 = 1.0 / (1.0 + be * g.eve_gain_max);
    let n11 = (1.0 + ad * g.rho_abs * g.rho_abs) * d1;
    let n22 = 1.0 + ad * g.nu * g.nu;
    let n12 = ad * g.rho_abs * g.nu * d1.sqrt();
    let half = 0.5 * (n11 - n22);
    let root = half.hypot(n12);
    // λ_max = n22 + half + root, and n22 − 1 = ad·ν²: so λ − 1 is a sum of terms ≥ 0, each
    // computed without cancellation, and log2 λ = ln_1p(λ − 1)/ln 2 keeps its digits near 1.
    let half_plus_root = if half >= 0.0 { half + root } else { n12 * n12 / (root - half) };
    let lambda_minus_one = ad * g.nu * g.nu + half_plus_root;
    if lambda_minus_one.is_nan() || lambda_minus_one <= 0.0 {
        return 0.0;
    }
    lambda_minus_one.ln_1p() / std::f64::consts::LN_2
}

/// The optimum of fact 13's structured slot: the stream's power `p` along `ẽ`, and the
/// information beam's point `τ` of fact 3's arc with `P' = P − p`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StreamOptimum {
    pub value_bps_hz: f64,
    /// `tr R = p`, W.
    pub stream_power_w: f64,
    /// Fact 3's `τ` on the arc of power `P − p`, W.
    pub tau: f64,
}

/// Points of the log grid of `p/P` per decade, over `[1e-9, 1]`.
const GRID_PER_DECADE: usize = 3;
const GRID_DECADES: usize = 9;
/// Golden-section steps of the refinement (the bracket, two grid steps wide in `ln p`, shrinks
/// to 0.618³⁰ ≈ 5e-7 of it; the value is flat to second order there).
const GOLDEN_STEPS: usize = 30;

/// Fact 3 with the stream's power `p` at gain `g` on the Eve: `P − p`, `b/(1 + b·p·g)`,
/// `[c − p·g]⁺`.
fn with_stream(k: &BeamCoefficients, p: f64, g: f64) -> BeamCoefficients {
    let u = p * g;
    BeamCoefficients { a: k.a, b: k.b / (1.0 + k.b * u), c: (k.c - u).max(0.0), power_w: (k.power_w - p).max(0.0) }
}

fn arc_value(g: &ArcGeometry, k: &BeamCoefficients) -> Option<(f64, f64)> {
    match arc_optimum(g, k) {
        ArcOptimum::Feasible { tau, value_bps_hz } => Some((tau, value_bps_hz)),
        ArcOptimum::Infeasible { .. } => None,
    }
}

/// One point of fact 13's search: the stream power, and the arc's point with its value as the
/// ratio `numerator/denominator` (compared by cross products; the logarithm is taken once, for
/// the winner).
#[derive(Debug, Clone, Copy)]
struct Candidate {
    p: f64,
    point: ArcPoint,
}

impl Candidate {
    fn beats(&self, other: &Option<Candidate>) -> bool {
        other.is_none_or(|o| self.point.numerator * o.point.denominator > o.point.numerator * self.point.denominator)
    }
}

/// Fact 13: the best structured design of one slot from the arc invariants `geo`, the slot's
/// coefficients `k` and the stream's gain on the Eve `stream_gain` (`g = |ẽᴴh_e|²`; 0 when the
/// channels are parallel, and then the stream only costs power). `None` where sensing cannot be
/// met (`c > P·E`, as with one stream). `p = 0` is a candidate, so the value is never below
/// fact 3's.
pub fn structured_optimum(geo: &ArcGeometry, k: &BeamCoefficients, stream_gain: f64) -> Option<StreamOptimum> {
    let at = |p: f64| arc_point(geo, &with_stream(k, p, stream_gain)).map(|point| Candidate { p, point });
    let mut best = Some(Candidate { p: 0.0, point: arc_point(geo, k)? });
    let p_max = k.power_w;
    let finish = |c: Candidate| {
        let kk = with_stream(k, c.p, stream_gain);
        StreamOptimum { value_bps_hz: secrecy_value(kk.a, kk.b, c.point.device_gain, c.point.eve_gain), stream_power_w: c.p, tau: c.point.tau }
    };
    if stream_gain.is_nan() || stream_gain <= 0.0 || p_max.is_nan() || p_max <= 0.0 {
        return best.map(finish);
    }
    let n = GRID_PER_DECADE * GRID_DECADES + 1;
    let ln_lo = (1e-9f64).ln();
    let grid: Vec<f64> = (0..n).map(|i| p_max * (ln_lo * (1.0 - i as f64 / (n - 1) as f64)).exp()).collect();
    let mut best_i = None;
    for (i, &p) in grid.iter().enumerate() {
        if let Some(c) = at(p) {
            if c.beats(&best) {
                best = Some(c);
                best_i = Some(i);
            }
        }
    }
    // All sensing on the stream (c' = 0 from here on): a kink of the value.
    let all_on_stream = k.c / stream_gain;
    if all_on_stream > 0.0 && all_on_stream <= p_max {
        if let Some(c) = at(all_on_stream) {
            if c.beats(&best) {
                best = Some(c);
                best_i = None;
            }
        }
    }
    if let Some(i) = best_i {
        let (mut a, mut b) = (grid[i.saturating_sub(1)].ln(), grid[(i + 1).min(n - 1)].ln());
        let inv_phi = (5f64.sqrt() - 1.0) / 2.0;
        let mut c = b - inv_phi * (b - a);
        let mut d = a + inv_phi * (b - a);
        let (mut fc, mut fd) = (at(c.exp()), at(d.exp()));
        for _ in 0..GOLDEN_STEPS {
            let c_wins = match (&fc, &fd) {
                (Some(x), y) => x.beats(y) || y.is_some_and(|y| !y.beats(&fc)),
                (None, _) => false,
            };
            if c_wins {
                b = d;
                d = c;
                fd = fc;
                c = b - inv_phi * (b - a);
                fc = at(c.exp());
            } else {
                a = c;
                c = d;
                fc = fd;
                d = a + inv_phi * (b - a);
                fd = at(d.exp());
            }
        }
        for cand in [fc, fd].into_iter().flatten() {
            if cand.beats(&best) {
                best = Some(cand);
            }
        }
    }
    best.map(finish)
}

/// Intervals of the relaxation's grid split at most (each split halves the interval with the
/// highest bound in `ln p`).
const RELAXATION_SPLITS: usize = 48;
/// The relaxation's bound is refined until it is within this (relative) of its best value.
const RELAXATION_TOLERANCE: f64 = 1e-7;

/// Fact 13's relaxation as a certified bound: an upper bound on the slot's value over every
/// `(w, R)` (one Eve at a known position), bps/Hz, without `[·]⁺`; `None` where sensing cannot
/// be met. It is never below [`structured_optimum`]'s value at the same point.
pub fn relaxed_bound(geo: &ArcGeometry, k: &BeamCoefficients) -> Option<f64> {
    let e = geo.eve_gain_max;
    let p_max = k.power_w;
    arc_value(geo, k)?;
    if p_max.is_nan() || p_max <= 0.0 || e.is_nan() || e <= 0.0 {
        return arc_value(geo, k).map(|(_, v)| v);
    }
    // Φ over an interval [lo, hi] of stream power: the most power, the weakest Eve and the
    // smallest sensing demand of the interval.
    let interval = |lo: f64, hi: f64| -> f64 {
        let kk = BeamCoefficients { a: k.a, b: k.b / (1.0 + k.b * hi * e), c: (k.c - hi * e).max(0.0), power_w: p_max - lo };
        arc_value(geo, &kk).map_or(f64::NEG_INFINITY, |(_, v)| v)
    };
    let at = |p: f64| arc_value(geo, &with_stream(k, p, e)).map_or(f64::NEG_INFINITY, |(_, v)| v);
    let n = GRID_PER_DECADE * GRID_DECADES + 1;
    let ln_lo = (1e-9f64).ln();
    let mut points: Vec<f64> = std::iter::once(0.0).chain((0..n).map(|i| p_max * (ln_lo * (1.0 - i as f64 / (n - 1) as f64)).exp())).collect();
    points[n] = p_max;
    let mut best_value = points.iter().map(|&p| at(p)).fold(f64::NEG_INFINITY, f64::max);
    let mut bounds: Vec<f64> = points.windows(2).map(|w| interval(w[0], w[1])).collect();
    for _ in 0..RELAXATION_SPLITS {
        let (i, &top) = bounds.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).expect("the grid has intervals");
        if top - best_value <= RELAXATION_TOLERANCE * best_value.abs().max(1.0) {
            break;
        }
        let (lo, hi) = (points[i], points[i + 1]);
        let mid = if lo > 0.0 { (lo * hi).sqrt() } else { 0.5 * hi };
        best_value = best_value.max(at(mid));
        points.insert(i + 1, mid);
        bounds.splice(i..=i, [interval(lo, mid), interval(mid, hi)]);
    }
    let bound = bounds.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    Some(bound.max(best_value))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn geometry(e: f64, rho: f64, nu: f64) -> ArcGeometry {
        ArcGeometry { eve_gain_max: e, rho_abs: rho, nu }
    }

    /// Orthogonal channels: the capacity is the device's own rate, `log2(1 + aP||h_d||²)`.
    #[test]
    fn capacity_of_orthogonal_channels_is_the_device_rate() {
        let k = BeamCoefficients { a: 30.0, b: 50.0, c: 0.0, power_w: 2.0 };
        let g = geometry(3.0, 0.0, 1.5);
        let want = (1.0f64 + 30.0 * 2.0 * 2.25).log2();
        assert!((capacity_bps_hz(&g, &k) - want).abs() < 1e-12);
    }

    /// Parallel channels (Nt = 1 in effect): `[log2((1 + aP D)/(1 + bP E))]⁺`.
    #[test]
    fn capacity_of_parallel_channels_is_the_rate_difference() {
        let k = BeamCoefficients { a: 30.0, b: 5.0, c: 0.0, power_w: 1.0 };
        let g = geometry(2.0, 1.2, 0.0);
        let want = ((1.0 + 30.0 * 1.44) / (1.0 + 5.0 * 2.0f64)).log2();
        assert!((capacity_bps_hz(&g, &k) - want).abs() < 1e-12, "{} vs {want}", capacity_bps_hz(&g, &k));
        let k = BeamCoefficients { b: 500.0, ..k };
        assert_eq!(capacity_bps_hz(&g, &k), 0.0);
    }
}
