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
//!   `1e-9·P` to `P` (with `p = 0`, the single stream, and `p = c/g`, all sensing on the stream,
//!   where the value has a kink) is refined by Brent's method around its best point, on each
//!   side of the kink when the kink is best.
//! * [`relaxed_bound`] — fact 13's relaxation: dropping the device's interference and giving the
//!   stream the full gain `p·E` at the Eve can only raise the value, and the relaxation is the
//!   same search with `E` in place of `g`. Fact 3's value `Φ(P', b', c')` rises with `P'` and
//!   falls with `b'` and `c'`, so on any grid `0 = p_0 < … < p_n = P` the relaxation is at most
//!   `max_i Φ(P − p_i, b'(p_{i+1}), c'(p_{i+1}))`: a bound on every grid, refined where it is
//!   highest.
//!
//! Fact 14's semidefinite program (discs, eavesdroppers, strongly correlated channels) is in
//! [`sdp`]; the per-slot problem that uses all of them is [`super::slot::Stream`].

pub mod nulling;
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
const GRID_POINTS: usize = GRID_PER_DECADE * GRID_DECADES + 1;
/// Brent's refinement stops when its bracket, in `ln p`, is this wide (the grid step is
/// `ln 10 / 3 ≈ 0.77`): the value is flat to second order there, ~1e-14 relative.
const REFINE_TOLERANCE_LN_P: f64 = 1e-7;
/// The step, in `ln p`, of the probe that tells whether the value rises from the kink or an end
/// of the grid into the neighbouring interval (ten of Brent's tolerances: clear of rounding).
const ENDPOINT_PROBE_LN_P: f64 = 1e-6;
/// Brent's steps at most (it takes 8–15 on a smooth peak; the cap only guards a ragged one).
const REFINE_MAX_STEPS: usize = 40;

/// `p/P` at the log grid's points, `1e-9` up to `1` (computed once: the grid is the same for
/// every slot, and each search would otherwise take its exponentials again).
fn grid_ratios() -> &'static [f64; GRID_POINTS] {
    static RATIOS: std::sync::OnceLock<[f64; GRID_POINTS]> = std::sync::OnceLock::new();
    RATIOS.get_or_init(|| {
        let ln_lo = (1e-9f64).ln();
        std::array::from_fn(|i| (ln_lo * (1.0 - i as f64 / (GRID_POINTS - 1) as f64)).exp())
    })
}

/// Fact 3 with the stream's power `p` at gain `g` on the Eve: `P − p`, `b/(1 + b·p·g)`,
/// `[c − p·g]⁺`.
fn with_stream(k: &BeamCoefficients, p: f64, g: f64) -> BeamCoefficients {
    if p == 0.0 {
        return *k; // the single stream, whatever g is
    }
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
    let best = power_search(k, stream_gain, &at)?;
    let kk = with_stream(k, best.p, stream_gain);
    Some(StreamOptimum { value_bps_hz: secrecy_value(kk.a, kk.b, best.point.device_gain, best.point.eve_gain), stream_power_w: best.p, tau: best.point.tau })
}

/// Fact 13's design at a given stream power `p` (no search): fact 3 with `P − p`, the Eve
/// jammed and the sensing the stream leaves. `None` where sensing cannot be met at `p`.
pub fn value_at_power(geo: &ArcGeometry, k: &BeamCoefficients, stream_gain: f64, p: f64) -> Option<f64> {
    if p > k.power_w {
        return None;
    }
    let kk = with_stream(k, p, stream_gain);
    arc_point(geo, &kk).map(|pt| secrecy_value(kk.a, kk.b, pt.device_gain, pt.eve_gain))
}

/// Fact 13's search over the stream power `p ∈ [0, P]`, `at(p)` the arc's optimum at `p`.
fn power_search(k: &BeamCoefficients, stream_gain: f64, at: &dyn Fn(f64) -> Option<Candidate>) -> Option<Candidate> {
    let mut best = Some(at(0.0)?);
    let p_max = k.power_w;
    if stream_gain.is_nan() || stream_gain <= 0.0 || p_max.is_nan() || p_max <= 0.0 {
        return best;
    }
    // The grid's powers with the kink where all sensing moves onto the stream (c' = 0 from
    // there on), in increasing order: the value is smooth between neighbours, so the bracket
    // around the best point never straddles the kink unless the kink is the best point, and
    // then each side is refined on its own (a peak just below the kink is common when sensing
    // is demanding).
    let all_on_stream = k.c / stream_gain;
    let kink = (all_on_stream > 0.0 && all_on_stream <= p_max).then_some(all_on_stream);
    let mut powers = [0.0f64; GRID_POINTS + 1];
    let mut count = 0;
    let mut kink_at = None;
    for &r in grid_ratios() {
        let p = p_max * r;
        if let Some(kp) = kink.filter(|&kp| kink_at.is_none() && kp <= p) {
            kink_at = Some(count);
            powers[count] = kp;
            count += 1;
            if kp == p {
                continue;
            }
        }
        powers[count] = p;
        count += 1;
    }
    let powers = &powers[..count];
    let mut best_j = None;
    for (j, &p) in powers.iter().enumerate() {
        if let Some(c) = at(p) {
            if c.beats(&best) {
                best = Some(c);
                best_j = Some(j);
            }
        }
    }
    let Some(j) = best_j else {
        return best;
    };
    let refine = |lo: f64, hi: f64, best: &mut Option<Candidate>| {
        if let Some(c) = brent_max(&|x: f64| at(x.exp()), lo, hi) {
            if c.beats(best) {
                *best = Some(c);
            }
        }
    };
    let ln_p = |i: usize| powers[i].ln();
    let (lo, mid, hi) = (ln_p(j.saturating_sub(1)), ln_p(j), ln_p((j + 1).min(count - 1)));
    if kink_at != Some(j) && lo < mid && mid < hi {
        refine(lo, hi, &mut best);
    } else {
        // The best point is the kink or an end of the grid. On each side the value is smooth,
        // and its maximum is the best point itself unless the value rises from there into the
        // side, which one probe tells; then steps growing fourfold bracket the peak, and Brent
        // refines the bracket. (Brent on the whole side would creep to a peak this close to
        // its end in some thirty evaluations; on the Rician preset nearly every slot's peak is
        // within a few probes of the kink.)
        for side in [lo, hi].into_iter().filter(|&side| side != mid) {
            let toward = |step: f64| if step >= (side - mid).abs() { side } else { mid + step.copysign(side - mid) };
            let mut step = ENDPOINT_PROBE_LN_P;
            let mut cur = (toward(step), at(toward(step).exp()));
            if !cur.1.is_some_and(|c| c.beats(&best)) {
                continue;
            }
            let mut before = mid;
            let after = loop {
                step *= 4.0;
                let x = toward(step);
                let c = at(x.exp());
                if x == side || !c.is_some_and(|c| c.beats(&cur.1)) {
                    break x;
                }
                before = cur.0;
                cur = (x, c);
            };
            best = cur.1;
            // A peak within the first probe's bracket is at most curvature·(4·probe)² above the
            // probe (~1e-11 relative): Brent is not worth its evaluations there.
            if before != mid {
                refine(before.min(after), before.max(after), &mut best);
            }
        }
    }
    best
}

/// A candidate's value as the ratio `(1 + a·A)/(1 + b·B)` (the value is its `log2`), `−∞`
/// where sensing cannot be met: what Brent's parabolas are fitted to.
fn ratio_of(c: &Option<Candidate>) -> f64 {
    c.map_or(f64::NEG_INFINITY, |c| c.point.numerator / c.point.denominator)
}

/// Brent's method for the maximum of `phi` on `[lo, hi]` (`x = ln p`): a parabola through the
/// three best points where it falls well inside the bracket, a golden-section step otherwise,
/// so it keeps golden section's guarantee on any shape and converges superlinearly on a
/// smooth peak (fact 13's whole search takes about 40 of fact 3's evaluations on the unit
/// test's random slots, where golden section's refinement made it 62). Written
/// out rather than taken from an optimisation crate: it runs inside every evaluation of fact 13,
/// millions of times per solve, where a framework's per-run state would cost more than the
/// search. Returns the best point it evaluated.
fn brent_max(phi: &dyn Fn(f64) -> Option<Candidate>, lo: f64, hi: f64) -> Option<Candidate> {
    const GOLDEN: f64 = 0.381_966_011_250_105_1; // (3 − √5)/2
    let (mut a, mut b) = (lo.min(hi), lo.max(hi));
    let mut x = a + GOLDEN * (b - a);
    let mut cand_x = phi(x);
    let mut fx = ratio_of(&cand_x);
    let (mut w, mut fw, mut v, mut fv) = (x, fx, x, fx);
    // `d` is the last step, `e` the one before: a parabola is accepted only if it moves less
    // than half of `e`, which stops it from creeping.
    let (mut d, mut e) = (0.0f64, 0.0f64);
    for _ in 0..REFINE_MAX_STEPS {
        let mid = 0.5 * (a + b);
        let tol = REFINE_TOLERANCE_LN_P;
        if (x - mid).abs() <= 2.0 * tol - 0.5 * (b - a) {
            break;
        }
        let golden_step = |x: f64| if x >= mid { a - x } else { b - x };
        let mut parabolic = false;
        if e.abs() > tol && fx.is_finite() && fw.is_finite() && fv.is_finite() {
            // Vertex of the parabola through (v, fv), (w, fw), (x, fx), as x + p/q.
            let r = (x - w) * (fx - fv);
            let mut q = (x - v) * (fx - fw);
            let mut p = (x - v) * q - (x - w) * r;
            q = 2.0 * (q - r);
            // The vertex is the same for a maximum as for a minimum: the sign of f plays no part.
            if q > 0.0 {
                p = -p;
            }
            q = q.abs();
            if q > 0.0 && p.abs() < (0.5 * q * e).abs() && p > q * (a - x) && p < q * (b - x) {
                e = d;
                d = p / q;
                let u = x + d;
                if u - a < 2.0 * tol || b - u < 2.0 * tol {
                    d = tol.copysign(mid - x);
                }
                parabolic = true;
            }
        }
        if !parabolic {
            e = golden_step(x);
            d = GOLDEN * e;
        }
        let u = if d.abs() >= tol { x + d } else { x + tol.copysign(d) };
        let cand_u = phi(u);
        let fu = ratio_of(&cand_u);
        if fu >= fx {
            if u >= x {
                a = x;
            } else {
                b = x;
            }
            (v, fv, w, fw) = (w, fw, x, fx);
            (x, fx, cand_x) = (u, fu, cand_u);
        } else {
            if u < x {
                a = u;
            } else {
                b = u;
            }
            if fu >= fw || w == x {
                (v, fv, w, fw) = (w, fw, u, fu);
            } else if fu >= fv || v == x || v == w {
                (v, fv) = (u, fu);
            }
        }
    }
    cand_x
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
    let ratios = grid_ratios();
    let n = ratios.len();
    let mut points: Vec<f64> = std::iter::once(0.0).chain(ratios.iter().map(|&r| p_max * r)).collect();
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

    /// Fact 13's search against a dense scan of `p` over the whole range, on seeded random slots
    /// across the scales the channels take (gains over six decades, sensing from none to most
    /// of the power): the search is never below the scan, and it costs about 40 of fact 3's
    /// evaluations (the grid's 29 and Brent's), where golden section's refinement took 62.
    #[test]
    fn fact_13_search_matches_a_dense_scan_in_few_evaluations() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(13);
        let (mut evaluations, mut searches) = (0usize, 0usize);
        for _ in 0..300 {
            let scale = 10f64.powf(rng.random_range(-3.0..3.0));
            let geo = geometry(scale * rng.random_range(0.1..4.0), scale.sqrt() * rng.random_range(0.0..2.0), scale.sqrt() * rng.random_range(0.0..2.0));
            let power_w = rng.random_range(0.1..2.0);
            let k = BeamCoefficients { a: 10f64.powf(rng.random_range(0.0..3.0)), b: 10f64.powf(rng.random_range(0.0..3.0)), c: rng.random_range(0.0..0.9) * power_w * geo.eve_gain_max, power_w };
            let stream_gain = geo.eve_gain_max * rng.random_range(0.05..1.0);
            let at = |p: f64| arc_point(&geo, &with_stream(&k, p, stream_gain)).map(|point| Candidate { p, point });
            let calls = std::cell::Cell::new(0usize);
            let found = power_search(&k, stream_gain, &|p| {
                calls.set(calls.get() + 1);
                at(p)
            });
            evaluations += calls.get();
            searches += 1;
            let Some(found) = found else {
                assert!(k.c > power_w * geo.eve_gain_max, "feasible at p = 0 but the search found nothing");
                continue;
            };
            let better = |b: Option<Candidate>, c: Option<Candidate>| match c {
                Some(c) if c.beats(&b) => Some(c),
                _ => b,
            };
            let scan_points = 200_000;
            let scan = (0..=scan_points).map(|j| at(power_w * (1e-9f64.ln() * (1.0 - j as f64 / scan_points as f64)).exp())).fold(at(0.0), better);
            let kink = k.c / stream_gain;
            let scan = if kink <= power_w { better(scan, at(kink)) } else { scan };
            let scan = scan.expect("p = 0 is feasible where the search is");
            let value = |c: &Candidate| c.point.numerator.log2() - c.point.denominator.log2();
            assert!(value(&found) >= value(&scan) - 1e-12 * value(&scan).abs().max(1.0), "search {} at p {} below the scan's {} at p {} ({geo:?}, {k:?}, g {stream_gain})", value(&found), found.p, value(&scan), scan.p);
        }
        let mean = evaluations as f64 / searches as f64;
        assert!(mean < 45.0, "fact 13's search took {mean:.1} evaluations on average");
    }
}
