//! Exact per-slot beam when sensing bounds another vector than the leak (MODEL.md fact 16 under
//! Rician channels: the angle's CRB uses the LoS steering vector `h_s = a_Nt(c_e)`, while the
//! target-Eve listens through `h_e`).
//!
//! ```text
//!   maximize   log2(1 + a|h_dᴴw|²) − log2(1 + b|h_eᴴw|²)
//!   subject to ||w||² ≤ P,   |h_sᴴw|² ≥ c
//! ```
//!
//! **Reduction.** The program sees `w` only through `h_dᴴw`, `h_eᴴw`, `h_sᴴw` and `||w||`, so an
//! optimum lies in `span{h_e, h_s, h_d}`. In the orthonormal basis `(e₁, e₂, e₃)` that
//! Gram–Schmidt builds in that order, `h_e = (r, 0, 0)`, `h_s = (σ₁, σ₂, 0)`,
//! `h_d = (δ₁, δ₂, δ₃)`: the problem is one of `C³` and depends on the Gram matrix alone
//! ([`SplitGeometry::from_gram`], O(1) from [`crate::channel::ChannelField::gains`]). Power left
//! unspent is a fourth coordinate `x₄` that no channel sees, so `||x||² + |x₄|² = P` exactly.
//!
//! **Homogeneous form.** With that, the ratio `(1 + a|δᴴx|²)/(1 + b r²|x₁|²)` is
//! `xᴴAx / xᴴBx` with `A = I/P + a·δδᴴ ⊕ 1/P`, `B = D ⊕ 1/P`,
//! `D = diag(1/P + b r², 1/P, 1/P)`, and sensing is `xᴴCx ≥ 0` with
//! `C = σσᴴ − (c/P)·I ⊕ −c/P`.
//!
//! **Dual.** Two Hermitian forms over `C⁴` have a convex joint numerical range, so the
//! Lagrangian dual is exact:
//! `t* = min_{μ ≥ 0} g(μ)`, `g(μ) = λ_max(B^{−1/2}(A + μC)B^{−1/2})
//!      = max(λ_max(N(μ)), 1 − μc)`, `N(μ) = D^{−1/2}((1 − μc)/P·I + a·δδᴴ + μ·σσᴴ)D^{−1/2}`
//! (the second term is the unspent coordinate's eigenvalue). `g` is convex, every `g(μ)` is an
//! upper bound on the ratio, and its right derivative is `xᴴCx` at the top eigenvector
//! `x = D^{−1/2}z` (Hellmann–Feynman), so `μ*` is where that sign changes: found by a bracketed
//! Newton iteration with perturbation theory's second derivative ([`Dual::solve`]).
//!
//! **Primal.** At `μ*` the optimum is the top eigenvector if it meets sensing; otherwise (a kink
//! of `g`, or the last bisection step) two `B`-orthonormal eigenvectors `x_i`, `x_j` with
//! `x_iᴴCx_i < 0 < x_jᴴCx_j` combine as `x_i + t·e^{jψ}x_j` with `xᴴCx = 0`: the ratio is then
//! the weighted mean of their eigenvalues. The search stops when that primal point's ratio is
//! within [`GAP`] of `g(μ)`, which certifies it.
//!
//! **Cost**, independent of `Nt`. The beam that ignores sensing (fact 3's arc with `c = 0`,
//! closed form) is tried first: where it meets sensing it is the optimum, with no eigenproblem.
//! Elsewhere it is `N(0)`'s top eigenvector, and the iteration's first point is the minimum of
//! a two-dimensional Rayleigh–Ritz model built on it ([`Dual::model_minimum`]), within about
//! 1e-6 of `μ*` on the Rician preset's CRB solve at 0.00296°. From there Newton runs on the
//! characteristic polynomial of `N(μ)` ([`Characteristic`], [`Dual::smooth_minimum`]): each step
//! is the largest root of a cubic, with `h'` and `h''` by implicit differentiation, and the top
//! eigenvector is formed once, at the end. That solve of 30 117 took two Newton steps on
//! average, and 68 of them fell back to the eigenproblem search above (a kink of `g`, or a check
//! that failed), which took 2.1 3×3 eigenproblems a solve where it was the only path. At
//! 0.09437° all but 74 of the solve's 53 k points take the first beam.
//!
//! **Gradient in the UAV's position** ([`value_gradient`]). The value is a maximum over the
//! beam, so by the envelope theorem its gradient is the Lagrangian's partial derivative at the
//! optimal beam and multiplier: the channels move, the beam stays. The ascents take it instead
//! of four searches at the neighbours of central differences.
//!
//! When `h_s ∥ h_e` (LoS, or `σ₂ = 0`) sensing bounds `|h_eᴴw|²` itself and the problem is
//! fact 3's arc ([`crate::solver::beam::arc_optimum`]), which this module calls.

use nalgebra::{Matrix3, Vector3};

use crate::channel::{CVec, ChannelSlopes, SensingGains, SlotGains, C64};

use super::beam::{arc_point, mrt_optimum, secrecy_value, ArcGeometry, ArcOptimum, BeamCoefficients};

/// Relative duality gap at which the primal point is taken as optimal.
const GAP: f64 = 1e-12;

/// `σ₂²` (or `δ₃²`) below this fraction of its vector's squared norm is rounding noise of the
/// difference that computes it (a squared residual carries the Gram entries' rounding, ~1e-16
/// of them): the vectors are taken as dependent. `r` and `ν` are direct norms and use its root.
const DEPENDENT: f64 = 1e-12;

/// The three vectors in the basis `(e₁, e₂, e₃)` of the module docs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SplitGeometry {
    /// `r = ||h_e||`.
    pub eve_norm: f64,
    /// `h_s = (σ₁, σ₂, 0)`, `σ₂ ≥ 0` real.
    pub sensing: [C64; 3],
    /// `h_d = (δ₁, δ₂, δ₃)`, `δ₃ ≥ 0` real.
    pub device: [C64; 3],
}

impl SplitGeometry {
    /// From the Gram matrix: `||h_e||², ||h_s||², ||h_d||²`, `h_sᴴh_e`, `h_eᴴh_d`, `h_sᴴh_d`.
    pub fn from_gram(he2: f64, hs2: f64, hd2: f64, hs_he: C64, he_hd: C64, hs_hd: C64) -> Self {
        let zero = C64::from(0.0);
        let r = he2.max(0.0).sqrt();
        if r <= DEPENDENT.sqrt() * hs2.max(hd2).sqrt() {
            // No leak: e₁ = ĥ_s, and the problem is the sensing-constrained maximum ratio.
            let s = hs2.max(0.0).sqrt();
            let d1 = if s > 0.0 { hs_hd / s } else { zero };
            let d2 = (hd2 - d1.norm_sqr()).max(0.0).sqrt();
            return SplitGeometry { eve_norm: 0.0, sensing: [C64::from(s), zero, zero], device: [d1, C64::from(d2), zero] };
        }
        // e₁ = h_e/r: σ₁ = e₁ᴴh_s = (h_sᴴh_e)*/r, δ₁ = e₁ᴴh_d.
        let s1 = hs_he.conj() / r;
        let s2_sq = hs2 - s1.norm_sqr();
        let s2 = if s2_sq > DEPENDENT * hs2 { s2_sq.sqrt() } else { 0.0 };
        let d1 = he_hd / r;
        // e₂ = (h_s − σ₁e₁)/σ₂: δ₂ = (h_sᴴh_d − σ₁*·δ₁)/σ₂.
        let d2 = if s2 > 0.0 { (hs_hd - s1.conj() * d1) / s2 } else { zero };
        let d3_sq = hd2 - d1.norm_sqr() - d2.norm_sqr();
        let d3 = if d3_sq > DEPENDENT * hd2 { d3_sq.sqrt() } else { 0.0 };
        SplitGeometry { eve_norm: r, sensing: [s1, C64::from(s2), zero], device: [d1, d2, C64::from(d3)] }
    }

    /// From [`ChannelField::gains`](crate::channel::ChannelField::gains) and its sensing products.
    pub fn from_gains(g: &SlotGains, sg: &SensingGains) -> Self {
        Self::from_gram(g.he2, sg.hs2, g.hd2, sg.hs_he, g.cross, sg.hs_hd)
    }

    /// From the vectors themselves, with the basis that maps coordinates back to `C^Nt`.
    pub fn from_vectors(h_d: &CVec, h_e: &CVec, h_s: &CVec) -> (Self, Basis) {
        let geo = Self::from_gram(h_e.norm_squared(), h_s.norm_squared(), h_d.norm_squared(), h_s.dotc(h_e), h_e.dotc(h_d), h_s.dotc(h_d));
        let n = h_d.len();
        let zero = CVec::zeros(n);
        let unit = |v: CVec, norm: f64| if norm > 0.0 { v / C64::from(norm) } else { CVec::zeros(n) };
        let [s1, s2, _] = geo.sensing;
        let [d1, d2, d3] = geo.device;
        let basis = if geo.eve_norm > 0.0 {
            let e1 = unit(h_e.clone(), geo.eve_norm);
            let e2 = unit(h_s - &e1 * s1, s2.re);
            let e3 = unit(h_d - &e1 * d1 - &e2 * d2, d3.re);
            [e1, e2, e3]
        } else {
            let e1 = unit(h_s.clone(), s1.re);
            let e2 = unit(h_d - &e1 * d1, d2.re);
            [e1, e2, zero]
        };
        (geo, Basis(basis))
    }

    /// `h_s ∥ h_e`: sensing bounds the leak's own gain, `|h_sᴴw|² = (|σ₁|/r)²·|h_eᴴw|²`.
    fn parallel(&self) -> bool {
        self.eve_norm > 0.0 && self.sensing[1].re == 0.0
    }

    fn sensing_vector(&self) -> Vector3<C64> {
        Vector3::from(self.sensing)
    }

    fn device_vector(&self) -> Vector3<C64> {
        Vector3::from(self.device)
    }

    /// `|h_sᴴx|²` of coordinates `x`.
    fn sensing_gain(&self, x: &Vector3<C64>) -> f64 {
        self.sensing_vector().dotc(x).norm_sqr()
    }

    /// `(|h_dᴴx|², |h_eᴴx|², |h_sᴴx|²)` of coordinates `x`.
    pub fn gains(&self, x: &Vector3<C64>) -> (f64, f64, f64) {
        let dot = |h: &Vector3<C64>| h.dotc(x).norm_sqr();
        (dot(&self.device_vector()), (x[0] * self.eve_norm).norm_sqr(), dot(&self.sensing_vector()))
    }

    /// The arc problem `h_s ∥ h_e` reduces to: `(E, |ρ|, ν)` of `(h_d, h_e)` and the threshold
    /// on `|h_eᴴw|²`.
    fn as_arc(&self, k: &BeamCoefficients) -> (ArcGeometry, BeamCoefficients) {
        let [d1, d2, d3] = self.device;
        let geo = ArcGeometry { eve_gain_max: self.eve_norm * self.eve_norm, rho_abs: d1.norm(), nu: (d2.norm_sqr() + d3.norm_sqr()).sqrt() };
        let scale = self.sensing[0].norm_sqr() / (self.eve_norm * self.eve_norm);
        let c = if scale > 0.0 { k.c / scale } else if k.c > 0.0 { f64::INFINITY } else { 0.0 };
        (geo, BeamCoefficients { c, ..*k })
    }
}

/// The orthonormal vectors `(e₁, e₂, e₃)` of [`SplitGeometry::from_vectors`] (zero where a
/// vector depends on the earlier ones).
#[derive(Debug, Clone)]
pub struct Basis([CVec; 3]);

impl Basis {
    /// `w = x₁e₁ + x₂e₂ + x₃e₃`.
    pub fn beam(&self, x: &Vector3<C64>) -> CVec {
        let mut w = &self.0[0] * x[0];
        w += &self.0[1] * x[1];
        w += &self.0[2] * x[2];
        w
    }
}

/// The optimal beam's coordinates, its value and gains.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SplitPoint {
    /// `x` with `||x||² ≤ P`; [`Basis::beam`] maps it to `w`.
    pub x: Vector3<C64>,
    pub value_bps_hz: f64,
    pub device_gain: f64,
    pub eve_gain: f64,
    pub sensing_gain: f64,
    /// An upper bound on the optimum (the dual `log2 g(μ)`; the value itself on the arc; `∞`
    /// from the `mrt` rule, which does not maximise the secrecy).
    pub bound_bps_hz: f64,
}

/// The exact optimum of the module's problem; `None` where `c > P·||h_s||²`.
pub fn split_optimum(g: &SplitGeometry, k: &BeamCoefficients) -> Option<SplitPoint> {
    let p = k.power_w;
    let hs2 = g.sensing_vector().norm_squared();
    if k.c > p * hs2 || hs2 <= 0.0 && k.c > 0.0 {
        return None;
    }
    if g.parallel() {
        return arc_split_point(g, k);
    }
    if g.eve_norm <= 0.0 {
        return split_max_ratio(g, k);
    }
    // The beam that ignores sensing is fact 3's arc with `c = 0` (closed form). Where it meets
    // sensing it is the optimum, and the dual search would stop at `μ = 0` on that very beam (its
    // top eigenvector) after a 3×3 eigenproblem: on the Rician preset's CRB solve at 0.09437°
    // that is 99.8% of the solves.
    // Its value (two logarithms) is formed only where it is the answer.
    let free = arc_split_x(g, &BeamCoefficients { c: 0.0, ..*k });
    if let Some(x) = free.filter(|x| g.sensing_gain(x) >= k.c) {
        return Some(point_of(g, k, x));
    }
    Some(Dual::new(g, k).solve(free.as_ref()))
}

/// Relative stationarity residual of the optimum below which [`value_gradient`] trusts its
/// multiplier: the dual search leaves the beam about `√GAP` from the exact optimum.
const STATIONARITY: f64 = 1e-5;

/// The gradient of [`split_optimum`]'s value in the UAV's position `q` (bps/Hz per m), by the
/// envelope theorem: with the optimal beam `w*` held and `μ*` sensing's multiplier in the
/// pencil of the module docs,
///
/// ```text
///   ∇F = [ ∇(a|h_dᴴw*|²)/(1 + a|h_dᴴw*|²) − ∇(b|h_eᴴw*|²)/(1 + b|h_eᴴw*|²)
///          + μ*·∇(|h_sᴴw*|² − c)/(1 + a|h_dᴴw*|²) ] / ln 2,
/// ```
///
/// each `∇` with `w*` fixed in `C^Nt` while the channels and `a`, `b`, `c` move
/// ([`ChannelSlopes`]). `w*` is written over the channels themselves, `w* = Σ_Y y_Y·h_Y`
/// (inverting the Gram–Schmidt triangle), so `(∇h_X)ᴴw* = Σ_Y y_Y·(∇h_X)ᴴh_Y` needs no vector.
/// `μ*` is the least-squares solution of the stationarity `(A − tB + μC)x = 0` at the optimum
/// (`t` its ratio), 0 where sensing is slack.
///
/// `None` (the caller then differences the value) where the problem has no leak (`r = 0`),
/// where writing `w*` over the channels loses accuracy (the channels nearly dependent), or where
/// `point` is not stationary to [`STATIONARITY`] (no multiplier explains it, a kink). Central
/// differences of the value cost four searches; this costs one pass over the antennas.
pub fn value_gradient(g: &SplitGeometry, k: &BeamCoefficients, point: &SplitPoint, gains: &SlotGains, sensing: &SensingGains, slopes: &ChannelSlopes) -> Option<[f64; 2]> {
    let r = g.eve_norm;
    if !(r > 0.0) {
        return None;
    }
    let x = point.x;
    let [s1, s2, _] = g.sensing;
    let [d1, d2, d3] = g.device;
    let zero = C64::from(0.0);
    // w = x₁e₁ + x₂e₂ + x₃e₃ over (h_d, h_e, h_s); a basis vector of zero norm is the zero vector.
    let y_d = if d3.re > 0.0 { x[2] / d3.re } else { zero };
    let y_s = if s2.re > 0.0 { (x[1] - d2 * y_d) / s2.re } else { zero };
    let y_e = (x[0] - s1 * y_s - d1 * y_d) / r;
    let y = [y_d, y_e, y_s];
    // `h_Xᴴw` from the coordinates (exact) and from the Gram matrix and `y` (the check on `y`).
    let z = [g.device_vector().dotc(&x), x[0] * r, g.sensing_vector().dotc(&x)];
    let gram = [
        [C64::from(gains.hd2), gains.cross.conj(), sensing.hs_hd.conj()],
        [gains.cross, C64::from(gains.he2), sensing.hs_he.conj()],
        [sensing.hs_hd, sensing.hs_he, C64::from(sensing.hs2)],
    ];
    let over = |m: &[[C64; 3]; 3], row: usize| (0..3).map(|col| m[row][col] * y[col]).sum::<C64>();
    let scale = x.norm() * gains.hd2.max(gains.he2).max(sensing.hs2).sqrt();
    if (0..3).any(|row| (over(&gram, row) - z[row]).norm() > 1e-9 * scale) {
        return None;
    }
    let mu = sensing_multiplier(g, k, &x, point)?;
    let (gd, ge) = (point.device_gain, point.eve_gain);
    let (device, eve) = (1.0 + k.a * gd, 1.0 + k.b * ge);
    let gradient = [0, 1].map(|axis| {
        let slope = |row: usize| 2.0 * (z[row].conj() * over(&slopes.products[axis], row)).re;
        let device_slope = k.a * (gd * slopes.log_a[axis] + slope(0));
        let eve_slope = k.b * (ge * slopes.log_b[axis] + slope(1));
        let sensing_slope = slope(2) - k.c * slopes.log_c[axis];
        (device_slope / device - eve_slope / eve + mu * sensing_slope / device) / std::f64::consts::LN_2
    });
    gradient.iter().all(|v| v.is_finite()).then_some(gradient)
}

/// Sensing's multiplier `μ ≥ 0` at the optimum `x` (power `P`, the rest unspent) in the pencil
/// `(A + μC, B)` of the module docs: the least-squares root of `(A − tB)X + μ·CX = 0` over
/// `X = (x, √unspent) ∈ C⁴`, and 0 where sensing is slack. `None` where the residual exceeds
/// [`STATIONARITY`] of `||AX|| + t·||BX||`.
fn sensing_multiplier(g: &SplitGeometry, k: &BeamCoefficients, x: &Vector3<C64>, point: &SplitPoint) -> Option<f64> {
    let p = k.power_w;
    let unspent = (p - x.norm_squared()).max(0.0).sqrt();
    let (delta, sigma) = (g.device_vector(), g.sensing_vector());
    let t = (1.0 + k.a * point.device_gain) / (1.0 + k.b * point.eve_gain);
    let ax = x / C64::from(p) + delta * (delta.dotc(x) * k.a);
    let bx = Vector3::new(x[0] * (1.0 / p + k.b * g.eve_norm * g.eve_norm), x[1] / p, x[2] / p);
    let cx = sigma * sigma.dotc(x) - x * C64::from(k.c / p);
    // The unspent coordinate: A and B are 1/P there, C is −c/P.
    let (ax4, bx4, cx4) = (unspent / p, unspent / p, -k.c / p * unspent);
    let rest = ax - bx * C64::from(t);
    let rest4 = ax4 - t * bx4;
    let active = point.sensing_gain <= k.c * (1.0 + 1e-9);
    let mu = if active {
        let along = cx.dotc(&rest).re + cx4 * rest4;
        let norm = cx.norm_squared() + cx4 * cx4;
        if norm > 0.0 { (-along / norm).max(0.0) } else { 0.0 }
    } else {
        0.0
    };
    let residual = ((rest + cx * C64::from(mu)).norm_squared() + (rest4 + mu * cx4).powi(2)).sqrt();
    let size = (ax.norm_squared() + ax4 * ax4).sqrt() + t * (bx.norm_squared() + bx4 * bx4).sqrt();
    (residual <= STATIONARITY * size).then_some(mu)
}

/// The sensing-constrained maximum ratio (the `mrt` rule): `max |h_dᴴw|²` under sensing, which is
/// fact 3's arc of `(h_d, h_s)`; its value uses `h_e`. `None` where `c > P·||h_s||²`.
pub fn split_max_ratio(g: &SplitGeometry, k: &BeamCoefficients) -> Option<SplitPoint> {
    let p = k.power_w;
    let sigma = g.sensing_vector();
    let hs2 = sigma.norm_squared();
    if hs2 <= 0.0 || k.c > p * hs2 {
        return None;
    }
    let s_hat = sigma / C64::from(hs2.sqrt());
    let delta = g.device_vector();
    let rho = s_hat.dotc(&delta);
    let v = delta - s_hat * rho;
    let nu = v.norm();
    let nu = if nu > DEPENDENT.sqrt() * delta.norm() { nu } else { 0.0 };
    let geo = ArcGeometry { eve_gain_max: hs2, rho_abs: rho.norm(), nu };
    let tau = match mrt_optimum(&geo, k) {
        ArcOptimum::Feasible { tau, .. } => tau,
        ArcOptimum::Infeasible { .. } => return None,
    };
    let phase = if rho.norm() > 0.0 { rho / C64::from(rho.norm()) } else { C64::from(1.0) };
    let mut x = s_hat * (phase * tau.max(0.0).sqrt());
    if nu > 0.0 {
        x += v * C64::from((p - tau).max(0.0).sqrt() / nu);
    }
    let point = point_of(g, k, x);
    Some(SplitPoint { bound_bps_hz: f64::INFINITY, ..point })
}

fn point_of(g: &SplitGeometry, k: &BeamCoefficients, x: Vector3<C64>) -> SplitPoint {
    let (device_gain, eve_gain, sensing_gain) = g.gains(&x);
    let value_bps_hz = secrecy_value(k.a, k.b, device_gain, eve_gain);
    SplitPoint { x, value_bps_hz, device_gain, eve_gain, sensing_gain, bound_bps_hz: value_bps_hz }
}

/// `h_s ∥ h_e`: fact 3's arc, its beam written in the split coordinates. With `c = 0` it is the
/// optimum without sensing, whatever `h_s`.
fn arc_split_point(g: &SplitGeometry, k: &BeamCoefficients) -> Option<SplitPoint> {
    arc_split_x(g, k).map(|x| point_of(g, k, x))
}

/// [`arc_split_point`]'s coordinates alone.
fn arc_split_x(g: &SplitGeometry, k: &BeamCoefficients) -> Option<Vector3<C64>> {
    let (geo, kk) = g.as_arc(k);
    let tau = arc_point(&geo, &kk)?.tau;
    // w(τ) = √τ·e^{jφ}·ê + √(P−τ)·v̂, ê = e₁, φ = arg δ₁, v̂ ∝ (0, δ₂, δ₃).
    let [d1, d2, d3] = g.device;
    let phase = if d1.norm() > 0.0 { d1 / C64::from(d1.norm()) } else { C64::from(1.0) };
    let mut x = Vector3::new(phase * tau.max(0.0).sqrt(), C64::from(0.0), C64::from(0.0));
    if geo.nu > 0.0 {
        let scale = (k.power_w - tau).max(0.0).sqrt() / geo.nu;
        x[1] = d2 * scale;
        x[2] = d3 * scale;
    }
    Some(x)
}

/// An eigenvector of the pencil `(A + μC, B)`, `B`-normalised: coordinates `x` and the unspent
/// power `|x₄|²` (exactly one of the two is nonzero), its eigenvalue and `xᴴCx`.
#[derive(Debug, Clone, Copy)]
struct Eigen {
    x: Vector3<C64>,
    unspent_w: f64,
    lambda: f64,
    sensing_margin: f64,
}

/// Eigenvalues and unit eigenvectors (as columns) of a 3×3 Hermitian matrix, in no order.
///
/// Closed form first: with `m = tr A/3`, `B = A − mI` and `p = ||B||_F/√6`, the eigenvalues are
/// `m + 2p·cos(φ + 2πk/3)`, `φ = acos(det(B/p)/2)/3` (the trigonometric solution of the
/// characteristic cubic). The eigenvector of the largest is the cross product of the two most
/// independent rows of `A − λI` (each row's bilinear product with it vanishes), the next one's
/// likewise, orthogonalised against it, and the third is the conjugated cross product of those
/// two (orthogonal to both in the Hermitian product). Its error grows as the eigenvalues'
/// gaps close, so every pair is checked, `||Av − λv|| ≤ 1e-13·||A||_F`, and where one fails
/// nalgebra's QR iteration answers instead. The dual search solves about 10⁵ of these a solve;
/// this path took the Rician preset's CRB solve at 0.00296° (`joint`, no bound) from 163–181 ms
/// to 121–133 ms (the best four of seven runs each), its results equal to 1.6e-12.
fn hermitian_eigen3(a: &Matrix3<C64>) -> (Vector3<f64>, Matrix3<C64>) {
    let fallback = || {
        let e = a.symmetric_eigen();
        (e.eigenvalues, e.eigenvectors)
    };
    let norm = a.norm();
    if !(norm > 0.0) || !norm.is_finite() {
        return fallback();
    }
    let m = (a[(0, 0)].re + a[(1, 1)].re + a[(2, 2)].re) / 3.0;
    let b = a - Matrix3::<C64>::identity() * C64::from(m);
    let p = (b.norm_squared() / 6.0).sqrt();
    if p <= 1e-12 * norm {
        return fallback();
    }
    let c = b / C64::from(p);
    let r = (c.determinant().re / 2.0).clamp(-1.0, 1.0);
    let phi = r.acos() / 3.0;
    let third = 2.0 * std::f64::consts::PI / 3.0;
    let top = m + 2.0 * p * phi.cos();
    let bottom = m + 2.0 * p * (phi + third).cos();
    let middle = 3.0 * m - top - bottom;
    let Some(v0) = null_vector(a, top, None) else { return fallback() };
    let Some(v1) = null_vector(a, middle, Some(&v0)) else { return fallback() };
    let v2 = v0.cross(&v1).map(|z| z.conj());
    let vectors = Matrix3::from_columns(&[v0, v1, v2]);
    // The cubic's roots carry an absolute error of about `ε·||A||`, large beside a small
    // eigenvalue; the eigenvectors do not (a null vector of `A − λI` moves by `δλ/gap`), so
    // their Rayleigh quotients give every eigenvalue to working accuracy.
    let values = Vector3::from_fn(|k, _| vectors.column(k).dotc(&(a * vectors.column(k))).re);
    let tolerance = 1e-13 * norm;
    for k in 0..3 {
        let v = vectors.column(k);
        if (a * v - v * C64::from(values[k])).norm() > tolerance {
            return fallback();
        }
    }
    (values, vectors)
}

/// A unit null vector of `A − λI` (`λ` an eigenvalue of the Hermitian `A`), made orthogonal to
/// the unit `against` where given: the cross product of the two most independent rows (each
/// row's bilinear product with it vanishes). `None` where every product vanishes.
fn null_vector(a: &Matrix3<C64>, lambda: f64, against: Option<&Vector3<C64>>) -> Option<Vector3<C64>> {
    let shifted = a - Matrix3::<C64>::identity() * C64::from(lambda);
    let rows: [Vector3<C64>; 3] = [0, 1, 2].map(|i| Vector3::from_fn(|j, _| shifted[(i, j)]));
    let mut best = Vector3::zeros();
    for (i, j) in [(0, 1), (0, 2), (1, 2)] {
        let v = rows[i].cross(&rows[j]);
        if v.norm_squared() > best.norm_squared() {
            best = v;
        }
    }
    if let Some(u) = against {
        best -= u * u.dotc(&best);
    }
    let n = best.norm();
    (n > 0.0 && n.is_finite()).then(|| best / C64::from(n))
}

/// `M·v` of a 3×3 matrix, written out: nalgebra's generic product is not inlined into the dual
/// search, where it was 5.8% of the Rician preset's CRB solve. The same sum in the same order.
#[inline]
fn times(m: &Matrix3<C64>, v: &Vector3<C64>) -> Vector3<C64> {
    Vector3::from_fn(|i, _| m[(i, 0)] * v[0] + m[(i, 1)] * v[1] + m[(i, 2)] * v[2])
}

/// `v·vᴴ`, written out as [`times`] is.
#[inline]
fn outer(v: &Vector3<C64>) -> Matrix3<C64> {
    Matrix3::from_fn(|i, j| v[i] * v[j].conj())
}

/// The dual of the module docs for one slot.
struct Dual<'g> {
    g: &'g SplitGeometry,
    k: BeamCoefficients,
    /// `D^{−1/2}` diagonal.
    d_inv_sqrt: Vector3<f64>,
    /// `N(μ) = N₀ + μ·N₁`: `N₀ = D^{−1/2}(I/P + a·δδᴴ)D^{−1/2}`, `N₁ = D^{−1/2}(σσᴴ − (c/P)·I)D^{−1/2}`.
    n0: Matrix3<C64>,
    n1: Matrix3<C64>,
}

impl<'g> Dual<'g> {
    fn new(g: &'g SplitGeometry, k: &BeamCoefficients) -> Self {
        let p = k.power_w;
        let d1 = 1.0 / p + k.b * g.eve_norm * g.eve_norm;
        let (delta, sigma) = (g.device_vector(), g.sensing_vector());
        let d_inv_sqrt = Vector3::new(1.0 / d1.sqrt(), p.sqrt(), p.sqrt());
        let whiten = |m: Matrix3<C64>| Matrix3::from_fn(|i, j| m[(i, j)] * (d_inv_sqrt[i] * d_inv_sqrt[j]));
        let identity = Matrix3::<C64>::identity();
        Dual {
            g,
            k: *k,
            d_inv_sqrt,
            n0: whiten(identity * C64::from(1.0 / p) + outer(&delta) * C64::from(k.a)),
            n1: whiten(outer(&sigma) - identity * C64::from(k.c / p)),
        }
    }

    /// `xᴴCx` of coordinates `x` (no unspent power).
    fn margin(&self, x: &Vector3<C64>) -> f64 {
        self.g.sensing_vector().dotc(x).norm_sqr() - self.k.c / self.k.power_w * x.norm_squared()
    }

    /// The four eigenpairs of the pencil at `μ`, the largest first.
    fn eigen(&self, mu: f64) -> [Eigen; 4] {
        let (p, c) = (self.k.power_w, self.k.c);
        let eig = hermitian_eigen3(&(self.n0 + self.n1 * C64::from(mu)));
        let mut out = [Eigen { x: Vector3::zeros(), unspent_w: p, lambda: 1.0 - mu * c, sensing_margin: -c }; 4];
        for (i, slot) in out.iter_mut().take(3).enumerate() {
            let z = eig.1.column(i);
            let x = Vector3::from_fn(|r, _| z[r] * self.d_inv_sqrt[r]);
            *slot = Eigen { x, unspent_w: 0.0, lambda: eig.0[i], sensing_margin: self.margin(&x) };
        }
        out.sort_by(|l, r| r.lambda.total_cmp(&l.lambda));
        out
    }

    /// The physical ratio `(1 + a|h_dᴴw|²)/(1 + b|h_eᴴw|²)` of `(x, u)` scaled to power `P`,
    /// with its beam coordinates; `None` where it misses sensing by more than rounding.
    fn physical(&self, x: &Vector3<C64>, unspent_w: f64) -> Option<(f64, Vector3<C64>)> {
        self.physical_gains(x, unspent_w).map(|(ratio, w, _)| (ratio, w))
    }

    /// [`Dual::physical`] with the beam's gains `(|h_dᴴw|², |h_eᴴw|², |h_sᴴw|²)`.
    fn physical_gains(&self, x: &Vector3<C64>, unspent_w: f64) -> Option<(f64, Vector3<C64>, (f64, f64, f64))> {
        let total = x.norm_squared() + unspent_w;
        if !(total > 0.0) || !total.is_finite() {
            return None;
        }
        let w = x * C64::from((self.k.power_w / total).sqrt());
        let (dg, eg, sg) = self.g.gains(&w);
        (sg >= self.k.c * (1.0 - 1e-12)).then(|| ((1.0 + self.k.a * dg) / (1.0 + self.k.b * eg), w, (dg, eg, sg)))
    }

    /// The best feasible primal point from the eigenpairs at one `μ`: the top eigenvector, or its
    /// combinations with the others that meet sensing with equality.
    fn primal(&self, eig: &[Eigen; 4]) -> Option<(f64, Vector3<C64>)> {
        let top = &eig[0];
        let mut best = self.physical(&top.x, top.unspent_w).filter(|_| top.sensing_margin >= 0.0);
        for other in &eig[1..] {
            if top.sensing_margin * other.sensing_margin >= 0.0 {
                continue;
            }
            let Some(candidate) = self.tight(top, other) else { continue };
            if best.as_ref().is_none_or(|b| candidate.0 > b.0) {
                best = Some(candidate);
            }
        }
        best
    }

    /// `x_i + t·e^{jψ}·x_j` with `xᴴCx = 0` and the smallest `|t|` (the least weight on the
    /// lower eigenvalue): `c_i + 2t·|c_ij| + t²·c_j = 0` with `ψ` aligning `c_ij = x_iᴴCx_j`.
    fn tight(&self, i: &Eigen, j: &Eigen) -> Option<(f64, Vector3<C64>)> {
        let (ci, cj) = (i.sensing_margin, j.sensing_margin);
        // The unspent coordinate is C-orthogonal to the others: c_ij = 0 when either is it.
        let cij = if i.unspent_w > 0.0 || j.unspent_w > 0.0 { C64::from(0.0) } else { self.cross_margin(&i.x, &j.x) };
        let r = cij.norm();
        let disc = r * r - ci * cj;
        if !(disc >= 0.0) {
            return None;
        }
        // Roots of cj·t² + 2r·t + ci: their product ci/cj < 0, so one of each sign.
        let roots = [(-r + disc.sqrt()) / cj, (-r - disc.sqrt()) / cj];
        let t = roots.into_iter().min_by(|a, b| a.abs().total_cmp(&b.abs()))?;
        let align = if r > 0.0 { cij.conj() / C64::from(r) } else { C64::from(1.0) };
        let coefficient = align * t;
        let x = i.x + j.x * coefficient;
        let unspent = i.unspent_w + j.unspent_w * t * t;
        self.physical(&x, unspent)
    }

    /// `x_iᴴCx_j` of two coordinate vectors.
    fn cross_margin(&self, xi: &Vector3<C64>, xj: &Vector3<C64>) -> C64 {
        let sigma = self.g.sensing_vector();
        sigma.dotc(xi).conj() * sigma.dotc(xj) - xi.dotc(xj) * C64::from(self.k.c / self.k.power_w)
    }

    /// Where `h` has its minimum on the Rayleigh–Ritz model of `N(μ)` on `span{z₀, N₁z₀}`, `z₀`
    /// the top eigenvector of `N(0)` (unit, whitened) and `λ₀` its eigenvalue: the first point
    /// of [`Dual::solve`]'s Newton iteration. From `μ = 0` the Newton step itself is poor: the
    /// other eigenvalues lie far below
    /// the top one there, so `h''(0)` is tiny and the step lands far past the root, and the
    /// bracket's bisections then walk back (on the Rician preset's CRB solve at 0.00296° the
    /// search took 7.7 eigenproblems a solve).
    ///
    /// On that plane `N₀` is `diag(λ₀, ν)` (`z₀` is its eigenvector) and `N₁` is
    /// `[[s₁₁, β], [β, s₂₂]]` with `β = ||N₁z₀ − s₁₁z₀||`, so the model's top eigenvalue is
    /// `m(μ) + √(e(μ)² + β²μ²)`, `m` and `e` linear in `μ`. Its stationary points are the roots
    /// of a quadratic. Returns that point, `h'(0) = s₁₁` and the model's top eigenvalue there (a
    /// lower bound on `h` there, near it); `None` where `h'(0) ≥ 0` or the model has no minimum
    /// at `μ > 0`.
    fn model_minimum(&self, z: &Vector3<C64>, lambda0: f64) -> Option<(f64, f64, f64)> {
        let y = times(&self.n1, z);
        let zy = z.dotc(&y);
        let s11 = zy.re;
        if !(s11 < 0.0) {
            return None;
        }
        let perp = y - z * zy;
        let beta = perp.norm();
        if !(beta > 1e-12 * y.norm()) {
            return None;
        }
        let u = perp / C64::from(beta);
        let s22 = u.dotc(&times(&self.n1, &u)).re;
        let nu = u.dotc(&times(&self.n0, &u)).re;
        let (a, e0, e1) = (0.5 * (s11 + s22), 0.5 * (lambda0 - nu), 0.5 * (s11 - s22));
        // h'(μ) = a + (e·e₁ + β²μ)/√(e² + β²μ²) = 0, e = e₀ + e₁μ: squared, a quadratic in μ.
        let b2 = beta * beta;
        let q2 = (e1 * e1 + b2).powi(2) - a * a * (e1 * e1 + b2);
        let q1 = 2.0 * (e0 * e1) * (e1 * e1 + b2) - 2.0 * a * a * e0 * e1;
        let q0 = (e0 * e1).powi(2) - a * a * e0 * e0;
        let slope = |mu: f64| {
            let e = e0 + e1 * mu;
            a + (e * e1 + b2 * mu) / (e * e + b2 * mu * mu).sqrt()
        };
        let roots: [f64; 2] = if q2.abs() > 1e-300 {
            let disc = q1 * q1 - 4.0 * q2 * q0;
            if !(disc >= 0.0) {
                return None;
            }
            let r = disc.sqrt();
            // The stable pair: one root from the sum, the other from Vieta's product.
            let big = -0.5 * (q1 + q1.signum() * r);
            [big / q2, if big != 0.0 { q0 / big } else { f64::NAN }]
        } else {
            [-q0 / q1, f64::NAN]
        };
        // Squaring admits the roots of `a − (...)/√(...)` too: keep those where `h'` vanishes.
        let scale = a.abs() + (e1 * e1 + b2).sqrt();
        let mu = roots.into_iter().filter(|m| *m > 0.0 && m.is_finite() && slope(*m).abs() <= 1e-6 * scale).min_by(f64::total_cmp)?;
        let e = e0 + e1 * mu;
        Some((mu, s11, 0.5 * (lambda0 + nu) + a * mu + (e * e + b2 * mu * mu).sqrt()))
    }

    /// `h(μ) = λ_max(N(μ))` (the unspent coordinate left out), `h'(μ)` and `h''(μ)` by
    /// perturbation theory: `h' = x₁ᴴCx₁`, `h'' = 2·Σ_{j>1} |x_jᴴCx₁|²/(λ₁ − λ_j)`. Generic
    /// Hermitian families do not cross (a crossing has codimension 3), so `h` is smooth; only the
    /// unspent coordinate's `1 − μc` crosses it.
    fn top(&self, eig: &[Eigen; 4]) -> (f64, f64, f64) {
        let mut spent = eig.iter().filter(|e| e.unspent_w == 0.0);
        let Some(first) = spent.next() else { return (f64::NAN, f64::NAN, f64::NAN) };
        let curvature: f64 = spent
            .map(|e| {
                let gap = first.lambda - e.lambda;
                if gap > 0.0 { 2.0 * self.cross_margin(&e.x, &first.x).norm_sqr() / gap } else { f64::INFINITY }
            })
            .sum();
        (first.lambda, first.sensing_margin, curvature)
    }

    /// `t* = min_μ max(h(μ), 1 − μc)` by a safeguarded Newton iteration on `h'` from `μ = 0`
    /// (bracketed; a step leaving the bracket bisects it, or doubles while it is open), then,
    /// where the unspent coordinate's line lies above `h` there, Newton on the crossing
    /// `h(μ) = 1 − μc` to its right. Every `μ` visited gives an upper bound; primal candidates
    /// come from the last points on either side of the root once the steps are small, and the
    /// search ends at a relative gap of [`GAP`].
    fn solve(&self, free: Option<&Vector3<C64>>) -> SplitPoint {
        let c = self.k.c;
        let mut search = Search { dual: self, best: None, bound: f64::INFINITY };
        let p = self.k.power_w;
        let slack = self.g.sensing_vector().norm_squared() - c / p;
        let first_guess = (self.k.a * self.g.device_vector().norm_squared() + self.k.b * self.g.eve_norm.powi(2) + 1.0 / p) / slack.max(1e-300);
        let h_slope = |_: f64, (_, slope, curvature): (f64, f64, f64)| (slope, curvature);
        // With the beam that ignores sensing (the caller's, missing it), `N(0)`'s top pair is
        // that beam whitened and its Rayleigh quotient: the model's first point needs no
        // eigenproblem at `μ = 0` (one of about three a solve). `h''(0)` is left unknown (0):
        // the first point is the model's, and no Newton step is taken from `μ = 0`.
        let first = free.and_then(|x| {
            let z = Vector3::from_fn(|r, _| x[r] / self.d_inv_sqrt[r]);
            let z = z / C64::from(z.norm());
            let lambda0 = z.dotc(&times(&self.n0, &z)).re;
            let (mu1, slope0, model) = self.model_minimum(&z, lambda0).filter(|_| lambda0.is_finite())?;
            Some((mu1, lambda0, slope0, model))
        });
        if let Some(point) = first.and_then(|(mu1, _, _, model)| self.smooth_minimum(mu1, model)) {
            return point;
        }
        let root = if let Some((mu1, lambda0, slope0, _)) = first {
            search.bound = lambda0.max(1.0);
            search.newton(0.0, None, (lambda0, slope0, 0.0), first_guess, Some(mu1), h_slope)
        } else {
            // No free beam, or no minimum on the model: Newton from `μ = 0` and its eigenpairs.
            let eig0 = self.eigen(0.0);
            search.bound = eig0[0].lambda;
            let (h0, slope0, curvature0) = self.top(&eig0);
            if !(slope0 < 0.0) {
                search.take(&eig0);
                return search.finish();
            }
            // h's minimum: the root of h' (increasing).
            search.newton(0.0, Some(eig0), (h0, slope0, curvature0), first_guess, None, h_slope)
        };
        // The crossing with 1 − μc to the right, where the line is above h's minimum.
        if !search.done() {
            if let Some((mu, eig)) = root {
                let top = self.top(&eig);
                if 1.0 - mu * c > top.0 {
                    search.newton(mu, Some(eig), top, 2.0 * mu.max(1e-300), None, |mu, (h, slope, _)| (h - (1.0 - mu * c), slope + c));
                }
            }
        }
        search.finish()
    }
}

/// The characteristic polynomial of the pencil's `N(μ) = N₀ + μN₁` in both variables,
///
/// ```text
///   χ(λ, μ) = det(λI − N(μ)) = λ³ − t(μ)·λ² + s(μ)·λ − d(μ),
///   t(μ) = tr N₀ + μ·tr N₁,
///   s(μ) = c₂(N₀) + μ·(tr N₀·tr N₁ − tr N₀N₁) + μ²·c₂(N₁),
///   d(μ) = det N₀ + μ·tr(adj(N₀)N₁) + μ²·tr(N₀ adj(N₁)) + μ³·det N₁,
/// ```
///
/// with `c₂` the sum of the principal 2×2 minors (the 3×3 expansions of `c₂` and `det` of a
/// sum). Its nine real coefficients are formed once a solve; then `h(μ) = λ_max(N(μ))` is its
/// largest root in `λ`, and `h'`, `h''` follow by implicit differentiation, with no
/// eigenvector: `h' = −χ_μ/χ_λ`, `h'' = −(χ_λλ·h'² + 2χ_λμ·h' + χ_μμ)/χ_λ`.
#[derive(Debug, Clone, Copy)]
struct Characteristic {
    t: [f64; 2],
    s: [f64; 3],
    d: [f64; 4],
}

/// `c₂` of a Hermitian 3×3 matrix: the sum of its principal 2×2 minors.
fn principal_minors(m: &Matrix3<C64>) -> f64 {
    let minor = |i: usize, j: usize| m[(i, i)].re * m[(j, j)].re - m[(i, j)].norm_sqr();
    minor(0, 1) + minor(0, 2) + minor(1, 2)
}

/// The adjugate (transposed cofactors) of a 3×3 matrix.
fn adjugate(m: &Matrix3<C64>) -> Matrix3<C64> {
    let cofactor = |r: usize, c: usize| {
        let (r0, r1) = ((r + 1) % 3, (r + 2) % 3);
        let (c0, c1) = ((c + 1) % 3, (c + 2) % 3);
        m[(r0, c0)] * m[(r1, c1)] - m[(r0, c1)] * m[(r1, c0)]
    };
    Matrix3::from_fn(|i, j| cofactor(j, i))
}

/// `tr(AB)` of two Hermitian matrices (real).
fn trace_of_product(a: &Matrix3<C64>, b: &Matrix3<C64>) -> f64 {
    let mut sum = 0.0;
    for i in 0..3 {
        for j in 0..3 {
            sum += (a[(i, j)] * b[(j, i)]).re;
        }
    }
    sum
}

impl Characteristic {
    fn new(n0: &Matrix3<C64>, n1: &Matrix3<C64>) -> Self {
        let trace = |m: &Matrix3<C64>| m[(0, 0)].re + m[(1, 1)].re + m[(2, 2)].re;
        let (t0, t1) = (trace(n0), trace(n1));
        let (adj0, adj1) = (adjugate(n0), adjugate(n1));
        // det M = Σ_j M_0j·adj(M)_j0 (Laplace along the first row).
        let det_of = |m: &Matrix3<C64>, adj: &Matrix3<C64>| (m[(0, 0)] * adj[(0, 0)] + m[(0, 1)] * adj[(1, 0)] + m[(0, 2)] * adj[(2, 0)]).re;
        Characteristic {
            t: [t0, t1],
            s: [principal_minors(n0), t0 * t1 - trace_of_product(n0, n1), principal_minors(n1)],
            d: [det_of(n0, &adj0), trace_of_product(&adj0, n1), trace_of_product(n0, &adj1), det_of(n1, &adj1)],
        }
    }

    /// `(t, s, d)` at `μ`.
    fn at(&self, mu: f64) -> (f64, f64, f64) {
        let [t0, t1] = self.t;
        let [s0, s1, s2] = self.s;
        let [d0, d1, d2, d3] = self.d;
        (t0 + t1 * mu, s0 + mu * (s1 + mu * s2), d0 + mu * (d1 + mu * (d2 + mu * d3)))
    }

    /// The largest root of `χ(·, μ)`, by Newton on `χ` from `guess` (a point near it, such as
    /// the tangent prediction from a nearby `μ`) or else from the cubic's trigonometric root,
    /// until the step is at rounding. `None` where the root found is not the largest: `χ_λ > 0`
    /// and `χ_λλ > 0` hold at the largest root of a cubic with real roots, and at no other.
    fn top_root(&self, mu: f64, guess: Option<f64>) -> Option<f64> {
        let (t, s, d) = self.at(mu);
        let m = t / 3.0;
        let mut lambda = guess.unwrap_or_else(|| {
            let p = s - t * m;
            let q = -d + m * s - 2.0 * m * m * m;
            if p < 0.0 {
                let r = (-p / 3.0).sqrt();
                let cos3 = (-q / (2.0 * r * r * r)).clamp(-1.0, 1.0);
                m + 2.0 * r * (cos3.acos() / 3.0).cos()
            } else {
                m + (-q).cbrt()
            }
        });
        for _ in 0..8 {
            let chi = ((lambda - t) * lambda + s) * lambda - d;
            let slope = (3.0 * lambda - 2.0 * t) * lambda + s;
            if !(slope > 0.0) {
                return None;
            }
            let step = chi / slope;
            lambda -= step;
            if step.abs() <= 4.0 * f64::EPSILON * lambda.abs().max(m.abs()) {
                break;
            }
        }
        let slope = (3.0 * lambda - 2.0 * t) * lambda + s;
        (slope > 0.0 && 6.0 * lambda - 2.0 * t > 0.0 && lambda.is_finite()).then_some(lambda)
    }

    /// `(h', h'')` at `μ` where `h(μ) = λ`.
    fn slopes(&self, lambda: f64, mu: f64) -> (f64, f64) {
        let (t, s, _) = self.at(mu);
        let [_, t1] = self.t;
        let [_, s1, s2] = self.s;
        let [_, d1, d2, d3] = self.d;
        let ds = s1 + 2.0 * s2 * mu;
        let dd = d1 + mu * (2.0 * d2 + 3.0 * d3 * mu);
        let chi_l = (3.0 * lambda - 2.0 * t) * lambda + s;
        let chi_ll = 6.0 * lambda - 2.0 * t;
        let chi_m = (-t1 * lambda + ds) * lambda - dd;
        let chi_lm = -2.0 * t1 * lambda + ds;
        let chi_mm = 2.0 * s2 * lambda - (2.0 * d2 + 6.0 * d3 * mu);
        let h1 = -chi_m / chi_l;
        (h1, -(chi_ll * h1 * h1 + 2.0 * chi_lm * h1 + chi_mm) / chi_l)
    }
}

impl Dual<'_> {
    /// [`Dual::solve`] where `h` has a smooth minimum at `μ* > 0` with `h(μ*) ≥ 1 − μ*c` (the
    /// unspent coordinate's line below it), the common case: Newton on `h'` from the model's
    /// point `mu1` (its first root from the model's eigenvalue `model` there), each step one
    /// largest root of [`Characteristic`] (a cubic, no eigenvectors), bracketed from `μ = 0`
    /// where `h'(0) < 0`. The top eigenvector is formed once, a hair to
    /// the right of `μ*`, where it meets sensing: its ratio lies below the bound `g` there by
    /// about `μ·h''·δ`, and `δ` is chosen to spend a quarter of [`GAP`] on it. Certified as
    /// [`Dual::solve`] certifies (the primal ratio within [`GAP`] of `g`); `None` where any
    /// step leaves this case (the caller then runs [`Dual::solve`]).
    fn smooth_minimum(&self, mu1: f64, model: f64) -> Option<SplitPoint> {
        let chi = Characteristic::new(&self.n0, &self.n1);
        let c = self.k.c;
        let (mut lo, mut hi) = (0.0, f64::INFINITY);
        let mut mu = mu1;
        let mut converged = None;
        // The first root starts from the model's eigenvalue, the others from the tangent's
        // prediction; where Newton from there does not end at the largest root, the cubic's
        // trigonometric root is the start.
        let mut guess = Some(model);
        for _ in 0..40 {
            let lambda = chi.top_root(mu, guess).or_else(|| chi.top_root(mu, None))?;
            let (h1, h2) = chi.slopes(lambda, mu);
            if !(h2 > 0.0) || !h1.is_finite() {
                return None;
            }
            if h1 < 0.0 {
                lo = mu;
            } else {
                hi = mu;
            }
            let newton = mu - h1 / h2;
            let next = if newton > lo && newton < hi {
                newton
            } else if hi.is_finite() {
                0.5 * (lo + hi)
            } else {
                2.0 * mu
            };
            // Newton's error squares each step: after a step of 1e-8 the next point is at
            // rounding (about 1e-16 of μ, far inside the shift below).
            if (next - mu).abs() <= 1e-8 * mu {
                converged = Some((next, lambda + h1 * (next - mu), h2));
                break;
            }
            guess = Some(lambda + (next - mu) * (h1 + 0.5 * h2 * (next - mu)));
            mu = next;
        }
        let (mu_star, lambda, curvature) = converged?;
        let mu = mu_star + 0.25 * GAP * lambda / (curvature * mu_star);
        let lambda = chi.top_root(mu, Some(lambda))?;
        let n = self.n0 + self.n1 * C64::from(mu);
        let z = null_vector(&n, lambda, None)?;
        let nz = times(&n, &z);
        let rayleigh = z.dotc(&nz).re;
        let residual = (nz - z * C64::from(rayleigh)).norm();
        if residual > 1e-13 * n.norm() {
            return None;
        }
        // The other two eigenvalues from the trace and `c₂` of `N(μ)` itself: the pair found is
        // the top one only if it lies above both.
        let (t, s, _) = chi.at(mu);
        let rest = t - rayleigh;
        let others_top = 0.5 * (rest + (rest * rest - 4.0 * (s - rayleigh * rest)).max(0.0).sqrt());
        let bound = (rayleigh + residual).max(1.0 - mu * c);
        if !(rayleigh > others_top) || 1.0 - mu * c > rayleigh {
            return None;
        }
        let x = Vector3::from_fn(|r, _| z[r] * self.d_inv_sqrt[r]);
        // The gains once (`finish` would form them again), the logarithms only when certified.
        let (ratio, w, (device_gain, eve_gain, sensing_gain)) = self.physical_gains(&x, 0.0)?;
        if !(bound - ratio <= GAP * bound) {
            return None;
        }
        let value_bps_hz = secrecy_value(self.k.a, self.k.b, device_gain, eve_gain);
        Some(SplitPoint { x: w, value_bps_hz, device_gain, eve_gain, sensing_gain, bound_bps_hz: bound.log2().max(value_bps_hz) })
    }
}

/// The state of [`Dual::solve`]: the best primal point and the least upper bound so far.
struct Search<'d, 'g> {
    dual: &'d Dual<'g>,
    best: Option<(f64, Vector3<C64>)>,
    bound: f64,
}

impl Search<'_, '_> {
    fn done(&self) -> bool {
        self.best.as_ref().is_some_and(|b| self.bound - b.0 <= GAP * self.bound)
    }

    fn take(&mut self, eig: &[Eigen; 4]) {
        if let Some(cand) = self.dual.primal(eig) {
            if self.best.as_ref().is_none_or(|b| cand.0 > b.0) {
                self.best = Some(cand);
            }
        }
    }

    /// Newton on an increasing `f(μ)` (with `f'`, from `(h, h', h'')`) from `mu` where `f < 0`,
    /// bracketed; `eig` are the eigenpairs at `mu` where computed, `first`, where given, is the
    /// first point tried, and `guess` the first point tried where a step is not usable while
    /// the bracket is open. Returns the last
    /// point with `f ≥ 0` (its top eigenvector meets sensing where `f = h'`).
    fn newton(
        &mut self,
        mut mu: f64,
        eig: Option<[Eigen; 4]>,
        top: (f64, f64, f64),
        guess: f64,
        first: Option<f64>,
        f: impl Fn(f64, (f64, f64, f64)) -> (f64, f64),
    ) -> Option<(f64, [Eigen; 4])> {
        let (mut lo, mut hi) = (mu, f64::INFINITY);
        let (mut value, mut slope) = f(mu, top);
        let mut at_lo = eig;
        let mut at_hi: Option<(f64, [Eigen; 4])> = None;
        let mut open = guess.max(mu);
        // Set when the steps are small but every point so far lies left of the root: the next
        // point steps just past it, where the top eigenvector is feasible.
        let mut overshoot: Option<f64> = None;
        let mut first = first.filter(|m| *m > mu && m.is_finite());
        for _ in 0..200 {
            let newton = mu - value / slope;
            let next = if let Some(m) = first.take() {
                m
            } else if let Some(step) = overshoot.take() {
                (mu + step).min(if hi.is_finite() { hi } else { f64::INFINITY })
            } else if newton > lo && newton < hi && newton.is_finite() {
                newton
            } else if hi.is_finite() {
                0.5 * (lo + hi)
            } else {
                let next = open.max(2.0 * lo);
                open = 2.0 * next;
                next
            };
            let step = next - mu;
            mu = next;
            let eig = self.dual.eigen(mu);
            self.bound = self.bound.min(eig[0].lambda);
            (value, slope) = f(mu, self.dual.top(&eig));
            if value >= 0.0 {
                hi = mu;
                at_hi = Some((mu, eig));
            } else {
                lo = mu;
                at_lo = Some(eig);
            }
            let collapsed = hi.is_finite() && hi - lo <= 1e-15 * hi;
            if step.abs() <= 1e-5 * mu.abs() || collapsed {
                if let Some((_, e)) = &at_hi {
                    self.take(e);
                }
                if let Some(e) = &at_lo {
                    self.take(e);
                }
                if self.done() || collapsed {
                    break;
                }
                if at_hi.is_none() {
                    overshoot = Some((4.0 * step.abs()).max(1e-12 * mu.abs()).max(f64::MIN_POSITIVE));
                }
            }
            if !mu.is_finite() {
                break;
            }
        }
        at_hi
    }

    fn finish(self) -> SplitPoint {
        self.dual.finish(self.best, self.bound)
    }
}

impl Dual<'_> {
    fn finish(&self, best: Option<(f64, Vector3<C64>)>, bound: f64) -> SplitPoint {
        // Full power along ĥ_s meets sensing whenever any beam does: the fallback if rounding
        // left no candidate.
        let x = best.map(|b| b.1).unwrap_or_else(|| {
            let sigma = self.g.sensing_vector();
            sigma * C64::from((self.k.power_w / sigma.norm_squared()).sqrt())
        });
        let point = point_of(self.g, &self.k, x);
        SplitPoint { bound_bps_hz: bound.log2().max(point.value_bps_hz), ..point }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::solver::beam::arc_optimum;
    use crate::solver::conic::Budget;
    use crate::solver::robust::sdr::{FiniteProblem, Goal};
    use rand::{Rng, SeedableRng};

    fn random_vector(rng: &mut rand_chacha::ChaCha20Rng, n: usize) -> CVec {
        CVec::from_iterator(n, (0..n).map(|_| C64::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0))))
    }

    /// A random three-vector problem of `3 + case % 6` antennas, its threshold the fraction
    /// `threshold` of `P·||h_s||²` (`P = 1`), `a` and `b` from 5 to 1e4.
    fn random_problem(rng: &mut rand_chacha::ChaCha20Rng, case: usize, threshold: std::ops::Range<f64>) -> (SplitGeometry, BeamCoefficients) {
        let n = 3 + case % 6;
        let (h_d, h_e, h_s) = (random_vector(rng, n), random_vector(rng, n), random_vector(rng, n));
        let c = rng.random_range(threshold) * h_s.norm_squared();
        let k = BeamCoefficients { a: rng.random_range(5.0..1e4), b: rng.random_range(5.0..1e4), c, power_w: 1.0 };
        (SplitGeometry::from_vectors(&h_d, &h_e, &h_s).0, k)
    }

    /// The closed-form eigenproblem against nalgebra's on random Hermitian matrices, well
    /// separated, with a cluster, with a dominant eigenvalue (the pencil's shape) and with a
    /// double one: the same eigenvalues to 1e-12 of the norm, residuals within the check's.
    #[test]
    fn the_closed_form_eigenproblem_matches_nalgebras() {
        let mut rng = rand_chacha::ChaCha20Rng::seed_from_u64(11);
        for case in 0..400 {
            let q = {
                let m = Matrix3::from_fn(|_, _| C64::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)));
                m.qr().q()
            };
            let spread: [f64; 3] = match case % 4 {
                0 => [rng.random_range(-5.0..5.0), rng.random_range(-5.0..5.0), rng.random_range(-5.0..5.0)],
                1 => [1.0, 1.0 + 1e-9 * rng.random_range(0.0..1.0), -2.0],
                2 => [5e4 * rng.random_range(1.0..2.0), 1.0, rng.random_range(0.0..1e-4)],
                _ => [3.0, 3.0, rng.random_range(-1.0..1.0)],
            };
            let d = Matrix3::from_diagonal(&Vector3::from_fn(|i, _| C64::from(spread[i])));
            let a = q * d * q.adjoint();
            let a = (a + a.adjoint()) * C64::from(0.5);
            let (values, vectors) = hermitian_eigen3(&a);
            let mut got: Vec<f64> = values.iter().copied().collect();
            let mut want: Vec<f64> = a.symmetric_eigen().eigenvalues.iter().copied().collect();
            got.sort_by(f64::total_cmp);
            want.sort_by(f64::total_cmp);
            let norm = a.norm();
            for (g, w) in got.iter().zip(&want) {
                assert!((g - w).abs() <= 1e-12 * norm, "case {case}: {got:?} vs {want:?}");
            }
            for k in 0..3 {
                let v = vectors.column(k);
                assert!((v.norm() - 1.0).abs() < 1e-12, "case {case}: eigenvector {k} not unit");
                assert!((a * v - v * C64::from(values[k])).norm() <= 1e-12 * norm, "case {case}: residual of pair {k}");
            }
        }
    }

    /// Fact 3's problem, when `h_s = h_e`: the split solver's value is the arc's.
    #[test]
    fn sensing_along_the_leak_is_fact_3() {
        let mut rng = rand_chacha::ChaCha20Rng::seed_from_u64(7);
        for _ in 0..50 {
            let (h_d, h_e) = (random_vector(&mut rng, 6), random_vector(&mut rng, 6));
            let k = BeamCoefficients { a: 50.0, b: 20.0, c: rng.random_range(0.0..2.0), power_w: 1.0 };
            let (geo, _) = SplitGeometry::from_vectors(&h_d, &h_e, &(&h_e * C64::new(0.0, 2.0)));
            let kk = BeamCoefficients { c: 4.0 * k.c, ..k };
            let arc = arc_optimum(&ArcGeometry::new(&h_d, &h_e), &k);
            match (split_optimum(&geo, &kk), arc) {
                (Some(pt), ArcOptimum::Feasible { value_bps_hz, .. }) => assert!((pt.value_bps_hz - value_bps_hz).abs() < 1e-12, "{} vs {value_bps_hz}", pt.value_bps_hz),
                (None, ArcOptimum::Infeasible { .. }) => {}
                (got, want) => panic!("{got:?} vs {want:?}"),
            }
        }
    }

    /// Three independent vectors: the beam meets power and sensing, its value sits within 1e-9
    /// of its own dual bound, no better than the exact relaxation's bound of
    /// [`FiniteProblem`] (an independent conic solve) and no worse than that relaxation's beam.
    #[test]
    fn three_vectors_match_the_semidefinite_relaxation() {
        let mut rng = rand_chacha::ChaCha20Rng::seed_from_u64(11);
        let budget = Budget::seconds(30.0);
        let mut active = 0;
        for case in 0..24 {
            let n = 3 + case % 4;
            let (h_d, h_e, h_s) = (random_vector(&mut rng, n), random_vector(&mut rng, n), random_vector(&mut rng, n));
            let p = 1.0;
            let c = rng.random_range(0.05..0.95) * p * h_s.norm_squared();
            let k = BeamCoefficients { a: rng.random_range(5.0..100.0), b: rng.random_range(5.0..100.0), c, power_w: p };
            let (geo, basis) = SplitGeometry::from_vectors(&h_d, &h_e, &h_s);
            let pt = split_optimum(&geo, &k).expect("c < P·||h_s||² is feasible");
            let w = basis.beam(&pt.x);
            assert!(w.norm_squared() <= p * (1.0 + 1e-12), "power {}", w.norm_squared());
            assert!(h_s.dotc(&w).norm_sqr() >= c * (1.0 - 1e-10), "sensing {} < {c}", h_s.dotc(&w).norm_sqr());
            let direct = secrecy_value(k.a, k.b, h_d.dotc(&w).norm_sqr(), h_e.dotc(&w).norm_sqr());
            assert!((direct - pt.value_bps_hz).abs() < 1e-9, "{direct} vs {}", pt.value_bps_hz);
            assert!(pt.bound_bps_hz - pt.value_bps_hz <= 1e-9, "gap {} − {}", pt.bound_bps_hz, pt.value_bps_hz);
            if (h_s.dotc(&w).norm_sqr() - c).abs() < 1e-6 * c {
                active += 1;
            }
            let fp = FiniteProblem { h_d: h_d.clone(), a: k.a, eves: vec![(h_e.clone(), k.b)], sensing: vec![(h_s.clone(), c)], power_w: p, span_tolerance: 1e-12, extra_directions: Vec::new(), steering_links: false };
            let r = fp.relax(Goal::Secrecy, &[], &budget).expect("solves");
            assert!(pt.value_bps_hz <= r.upper.log2() + 1e-6, "case {case}: {} above the relaxation's bound {}", pt.value_bps_hz, r.upper.log2());
            if let Some(wr) = fp.beam_from(Goal::Secrecy, &r, &[], 1, &budget) {
                assert!(pt.value_bps_hz >= fp.value(Goal::Secrecy, &wr).log2() - 1e-9, "case {case}: the relaxation's beam is better");
            }
        }
        assert!(active >= 6, "only {active} cases had sensing active: the test does not exercise the dual");
    }

    /// The two shortcuts of [`split_optimum`] against the dual search without them
    /// (`Dual::solve(None)`: the eigenproblem at `μ = 0`, plain Newton from there): where the beam
    /// that ignores sensing meets it, that beam is the answer; elsewhere the search that starts
    /// from it (no eigenproblem at `μ = 0`, the model's first point) ends at the same value and
    /// certifies it. Thresholds from 0.01 to 0.95 of `P·||h_s||²`, so that both occur.
    #[test]
    fn the_shortcuts_end_where_the_full_dual_search_does() {
        let mut rng = rand_chacha::ChaCha20Rng::seed_from_u64(23);
        let (mut free_taken, mut from_free) = (0, 0);
        for case in 0..200 {
            let (geo, k) = random_problem(&mut rng, case, 0.01..0.95);
            let c = k.c;
            let fast = split_optimum(&geo, &k).expect("c < P·||h_s||² is feasible");
            let full = Dual::new(&geo, &k).solve(None);
            let free = arc_split_point(&geo, &BeamCoefficients { c: 0.0, ..k }).expect("no sensing is always feasible");
            if free.sensing_gain >= c {
                free_taken += 1;
                assert_eq!(fast, free, "case {case}");
            } else {
                from_free += 1;
                assert!(fast.sensing_gain >= c * (1.0 - 1e-10), "case {case}: sensing {} < {c}", fast.sensing_gain);
                assert!(fast.bound_bps_hz - fast.value_bps_hz <= 1e-9, "case {case}: gap {} − {}", fast.bound_bps_hz, fast.value_bps_hz);
            }
            assert!((fast.value_bps_hz - full.value_bps_hz).abs() <= 1e-9 * full.value_bps_hz.abs().max(1.0), "case {case}: {} vs the full search's {}", fast.value_bps_hz, full.value_bps_hz);
            assert!(fast.value_bps_hz <= full.bound_bps_hz + 1e-9 && full.value_bps_hz <= fast.bound_bps_hz + 1e-9, "case {case}: a value above the other's bound");
        }
        assert!(free_taken >= 20 && from_free >= 20, "{free_taken} free beams taken, {from_free} searches from one: the test does not exercise both");
    }

    /// [`Characteristic`] against the eigenproblem at the same `μ`: the largest root is the
    /// top eigenvalue, `h'` the top eigenvector's sensing margin (Hellmann–Feynman) and `h''`
    /// perturbation theory's sum; the Newton search on it ([`Dual::smooth_minimum`]) certifies
    /// most of these cases by itself, at the value of the eigenproblem search.
    #[test]
    fn the_characteristic_polynomial_gives_the_top_eigenvalue_and_its_slopes() {
        let mut rng = rand_chacha::ChaCha20Rng::seed_from_u64(31);
        let (mut certified, mut searched) = (0, 0);
        for case in 0..300 {
            let (geo, k) = random_problem(&mut rng, case, 0.3..0.95);
            let c = k.c;
            let dual = Dual::new(&geo, &k);
            let chi = Characteristic::new(&dual.n0, &dual.n1);
            let full = dual.solve(None);
            let mu_scale = 1.0 / k.c;
            for mu in [0.0, 0.01, 0.1, 0.5, 1.0].map(|f| f * mu_scale) {
                let eig = dual.eigen(mu);
                let (h, slope, curvature) = dual.top(&eig);
                let lambda = chi.top_root(mu, None).unwrap_or_else(|| panic!("case {case}: no top root at μ = {mu}"));
                assert!((lambda - h).abs() <= 1e-10 * h.abs().max(1.0), "case {case}, μ = {mu}: root {lambda} vs {h}");
                let (h1, h2) = chi.slopes(lambda, mu);
                let scale = dual.n1.norm();
                assert!((h1 - slope).abs() <= 1e-8 * scale, "case {case}, μ = {mu}: h' {h1} vs {slope}");
                assert!((h2 - curvature).abs() <= 1e-6 * curvature.abs().max(scale * scale / h.abs().max(1.0)), "case {case}, μ = {mu}: h'' {h2} vs {curvature}");
            }
            let free = arc_split_x(&geo, &BeamCoefficients { c: 0.0, ..k }).expect("no sensing is always feasible");
            if geo.sensing_gain(&free) >= k.c {
                continue;
            }
            let z = Vector3::from_fn(|r, _| free[r] / dual.d_inv_sqrt[r]);
            let z = z / C64::from(z.norm());
            let lambda0 = z.dotc(&(dual.n0 * z)).re;
            // Without a model minimum `Dual::solve` takes its eigenproblem path from `μ = 0`.
            let Some((mu1, _, model)) = dual.model_minimum(&z, lambda0) else { continue };
            searched += 1;
            if let Some(point) = dual.smooth_minimum(mu1, model) {
                certified += 1;
                assert!(point.sensing_gain >= c * (1.0 - 1e-10), "case {case}: sensing {} < {c}", point.sensing_gain);
                assert!(point.bound_bps_hz - point.value_bps_hz <= 1e-11 * point.bound_bps_hz.abs().max(1.0), "case {case}: gap");
                assert!((point.value_bps_hz - full.value_bps_hz).abs() <= 1e-9 * full.value_bps_hz.abs().max(1.0), "case {case}: {} vs {}", point.value_bps_hz, full.value_bps_hz);
                assert!(point.value_bps_hz <= full.bound_bps_hz + 1e-9 && full.value_bps_hz <= point.bound_bps_hz + 1e-9, "case {case}: a value above the other's bound");
            }
        }
        assert!(searched >= 100 && certified * 100 >= searched * 95, "{certified} of {searched} searches from the model certified by the polynomial's Newton");
    }

    /// The `mrt` rule maximises the device's gain alone: no beam under sensing and power gives
    /// more, which a dense scan of the sphere in span{h_s, h_d} checks.
    #[test]
    fn max_ratio_maximises_the_device_gain() {
        let mut rng = rand_chacha::ChaCha20Rng::seed_from_u64(3);
        let (h_d, h_e, h_s) = (random_vector(&mut rng, 5), random_vector(&mut rng, 5), random_vector(&mut rng, 5));
        let k = BeamCoefficients { a: 10.0, b: 10.0, c: 0.5 * h_s.norm_squared(), power_w: 1.0 };
        let (geo, basis) = SplitGeometry::from_vectors(&h_d, &h_e, &h_s);
        let pt = split_max_ratio(&geo, &k).unwrap();
        let w = basis.beam(&pt.x);
        assert!((h_d.dotc(&w).norm_sqr() - pt.device_gain).abs() < 1e-12 * pt.device_gain);
        let (s_hat, d_hat) = (&h_s / C64::from(h_s.norm()), &h_d / C64::from(h_d.norm()));
        for i in 0..=400 {
            for j in 0..64 {
                let th = std::f64::consts::FRAC_PI_2 * i as f64 / 400.0;
                let v = &s_hat * C64::from(th.cos()) + &d_hat * C64::from_polar(th.sin(), std::f64::consts::TAU * j as f64 / 64.0);
                let v = &v / C64::from(v.norm());
                if h_s.dotc(&v).norm_sqr() >= k.c {
                    assert!(h_d.dotc(&v).norm_sqr() <= pt.device_gain * (1.0 + 1e-9));
                }
            }
        }
    }
}
