//! Exact per-slot transmit beamformer (MODEL.md fact 3).
//!
//! ```text
//!   maximize   log2(1 + a|h_dᴴw|²) − log2(1 + b|h_eᴴw|²)
//!   subject to ||w||² ≤ P,   |h_eᴴw|² ≥ c
//! ```
//!
//! The optimum lies on the arc `w(τ) = √τ·e^{jφ}·ê + √(P−τ)·v̂`, `τ ∈ [c/||h_e||², P]`, with
//! `ê = h_e/||h_e||`, `v̂` the normalised part of `h_d` orthogonal to `ê` and `φ = arg(êᴴh_d)`.
//! On the arc `|h_eᴴw|² = τ·E` and `|h_dᴴw|² = (√τ·|ρ| + √(P−τ)·ν)²` with `E = ||h_e||²`,
//! `ρ = êᴴh_d`, `ν = ||h_d − ρ·ê||`; so the whole problem reduces to the three numbers
//! `(E, |ρ|, ν)`. The unconstrained maximiser is the principal generalised eigenvector of the
//! 2×2 pencil `(I/P + a·g gᵀ, I/P + b·E·e₁e₁ᵀ)` with `g = (|ρ|, ν)`; if it violates the sensing
//! bound the optimum is the better end point of the feasible interval. Cost O(Nt).

use crate::channel::{CVec, C64};

/// The three invariants of a beam problem: `E = ||h_e||²`, `|ρ| = |êᴴh_d|`, `ν = ||h_d⊥ê||`.
#[derive(Debug, Clone, Copy)]
pub struct ArcGeometry {
    pub eve_gain_max: f64,
    pub rho_abs: f64,
    pub nu: f64,
}

/// `ν` below this fraction of `||h_d||` is rounding noise of `h_d − ρ·ê` (parallel channels);
/// it is treated as 0 so that the noise direction is never used as `v̂`.
const PARALLEL_TOLERANCE: f64 = 1e-10;

/// `(ê, ρ = êᴴh_d, v = h_d − ρ·ê, ν)`, with `ν = 0` for parallel channels; `None` if `h_e = 0`.
fn decompose(h_d: &CVec, h_e: &CVec) -> Option<(CVec, C64, CVec, f64)> {
    let e = h_e.norm_squared();
    if e <= 0.0 {
        return None;
    }
    let e_hat = h_e / C64::from(e.sqrt());
    let rho = e_hat.dotc(h_d);
    let v = h_d - &e_hat * rho;
    let nu = v.norm();
    let nu = if nu > PARALLEL_TOLERANCE * h_d.norm() { nu } else { 0.0 };
    Some((e_hat, rho, v, nu))
}

impl ArcGeometry {
    pub fn new(h_d: &CVec, h_e: &CVec) -> Self {
        match decompose(h_d, h_e) {
            None => ArcGeometry { eve_gain_max: 0.0, rho_abs: 0.0, nu: h_d.norm() },
            Some((_, rho, _, nu)) => ArcGeometry { eve_gain_max: h_e.norm_squared(), rho_abs: rho.norm(), nu },
        }
    }

    /// `(|h_dᴴw(τ)|², |h_eᴴw(τ)|²)` on the arc.
    pub fn gains(&self, tau: f64, power_w: f64) -> (f64, f64) {
        let amp = tau.max(0.0).sqrt() * self.rho_abs + (power_w - tau).max(0.0).sqrt() * self.nu;
        (amp * amp, tau * self.eve_gain_max)
    }
}

/// Scalars of one slot's beam problem.
#[derive(Debug, Clone, Copy)]
pub struct BeamCoefficients {
    /// Device SNR per unit `|h_dᴴw|²` (1/W).
    pub a: f64,
    /// Eve SNR per unit `|h_eᴴw|²` (1/W).
    pub b: f64,
    /// Sensing lower bound on `|h_eᴴw|²` (W).
    pub c: f64,
    pub power_w: f64,
}

/// Optimal point on the arc, or why there is none.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ArcOptimum {
    /// `τ = |ê e^{−jφ}ᴴ w|²`, the power spent along `ê`, and the objective in bps/Hz.
    Feasible { tau: f64, value_bps_hz: f64 },
    /// `c > P·E`: even all power toward the target misses the sensing bound.
    Infeasible { max_eve_gain: f64 },
}

/// Secrecy objective without `[·]⁺`.
pub fn secrecy_value(a: f64, b: f64, device_gain: f64, eve_gain: f64) -> f64 {
    (a * device_gain).ln_1p() / std::f64::consts::LN_2 - (b * eve_gain).ln_1p() / std::f64::consts::LN_2
}

/// Generalised-eigenvector maximiser of the ratio, as the fraction of power along `ê`.
fn unconstrained_tau(g: &ArcGeometry, k: &BeamCoefficients) -> f64 {
    let p = k.power_w;
    // M1 = I/P + a·[ρ²  ρν; ρν  ν²],  M2 = diag(1/P + bE, 1/P); N = M2^{-1/2} M1 M2^{-1/2}.
    let d1 = 1.0 / (1.0 / p + k.b * g.eve_gain_max).sqrt();
    let d2 = p.sqrt();
    let n11 = (1.0 / p + k.a * g.rho_abs * g.rho_abs) * d1 * d1;
    let n22 = (1.0 / p + k.a * g.nu * g.nu) * d2 * d2;
    let n12 = k.a * g.rho_abs * g.nu * d1 * d2;
    let half = 0.5 * (n11 - n22);
    let lambda = 0.5 * (n11 + n22) + (half * half + n12 * n12).sqrt();
    // Eigenvector of the larger eigenvalue, from the better-conditioned row.
    let (z1, z2) = if (lambda - n22).abs() >= (lambda - n11).abs() {
        (lambda - n22, n12)
    } else {
        (n12, lambda - n11)
    };
    let (x1, x2) = (d1 * z1, d2 * z2);
    let norm2 = x1 * x1 + x2 * x2;
    if norm2 <= 0.0 || !norm2.is_finite() {
        return p;
    }
    p * x1 * x1 / norm2
}

/// Solve the per-slot problem on the arc.
pub fn arc_optimum(g: &ArcGeometry, k: &BeamCoefficients) -> ArcOptimum {
    match arc_point(g, k) {
        Some(pt) => ArcOptimum::Feasible { tau: pt.tau, value_bps_hz: secrecy_value(k.a, k.b, pt.device_gain, pt.eve_gain) },
        None => ArcOptimum::Infeasible { max_eve_gain: k.power_w * g.eve_gain_max },
    }
}

/// The optimal point of the arc and its gains, without the logarithms of its value (callers
/// that compare many arcs compare `(1 + a·A)/(1 + b·B)` instead).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArcPoint {
    pub tau: f64,
    /// `|h_dᴴw|²`, `|h_eᴴw|²` at `τ`.
    pub device_gain: f64,
    pub eve_gain: f64,
    /// `1 + a·A` and `1 + b·B`: the value is `log2(numerator/denominator)`.
    pub numerator: f64,
    pub denominator: f64,
}

/// [`arc_optimum`]'s point; `None` where sensing cannot be met.
pub fn arc_point(g: &ArcGeometry, k: &BeamCoefficients) -> Option<ArcPoint> {
    let p = k.power_w;
    if g.eve_gain_max <= 0.0 || k.c > p * g.eve_gain_max {
        return None;
    }
    let tau_lo = (k.c / g.eve_gain_max).min(p);
    // Candidates are compared by `(1 + a·A)/(1 + b·B)` (log2 of it is the value) as a cross
    // product, so only the winner pays for the two logarithms.
    let ratio = |tau: f64| {
        let (dg, eg) = g.gains(tau, p);
        (1.0 + k.a * dg, 1.0 + k.b * eg, dg, eg)
    };
    let mut best = (p, ratio(p));
    let mut consider = |tau: f64| {
        let r = ratio(tau);
        if r.0 * best.1 .1 > best.1 .0 * r.1 {
            best = (tau, r);
        }
    };
    consider(tau_lo);
    let tau_star = unconstrained_tau(g, k);
    if tau_star >= tau_lo && tau_star <= p {
        consider(tau_star);
    }
    let (numerator, denominator, device_gain, eve_gain) = best.1;
    Some(ArcPoint { tau: best.0, device_gain, eve_gain, numerator, denominator })
}

/// Sensing-constrained maximum-ratio point (the `mrt` baseline): maximise `|h_dᴴw|²` alone.
/// Unconstrained it is `w ∝ h_d`, i.e. `τ = P·ρ²/||h_d||²`; the sensing bound raises `τ`.
pub fn mrt_optimum(g: &ArcGeometry, k: &BeamCoefficients) -> ArcOptimum {
    let p = k.power_w;
    if g.eve_gain_max <= 0.0 || k.c > p * g.eve_gain_max {
        return ArcOptimum::Infeasible { max_eve_gain: p * g.eve_gain_max };
    }
    let hd2 = g.rho_abs * g.rho_abs + g.nu * g.nu;
    let tau_mr = if hd2 > 0.0 { p * g.rho_abs * g.rho_abs / hd2 } else { p };
    let tau = tau_mr.max(k.c / g.eve_gain_max).min(p);
    let (dg, eg) = g.gains(tau, p);
    ArcOptimum::Feasible { tau, value_bps_hz: secrecy_value(k.a, k.b, dg, eg) }
}

/// The beam vector `w(τ)` on the arc.
pub fn arc_beam(h_d: &CVec, h_e: &CVec, tau: f64, power_w: f64) -> CVec {
    let Some((e_hat, rho, v, nu)) = decompose(h_d, h_e) else {
        return CVec::zeros(h_d.len());
    };
    let phase = if rho.norm() > 0.0 { rho / C64::from(rho.norm()) } else { C64::from(1.0) };
    let mut w = &e_hat * (phase * tau.max(0.0).sqrt());
    // When h_d ∥ h_e there is no useful orthogonal direction: the leftover power is not spent.
    if nu > 0.0 {
        w += v * C64::from((power_w - tau).max(0.0).sqrt() / nu);
    }
    w
}

/// Exact beamformer: the optimal `w` and its value, or `None` when the slot is infeasible.
pub fn exact_beam(h_d: &CVec, h_e: &CVec, k: &BeamCoefficients) -> Option<(CVec, f64)> {
    match arc_optimum(&ArcGeometry::new(h_d, h_e), k) {
        ArcOptimum::Feasible { tau, value_bps_hz } => Some((arc_beam(h_d, h_e, tau, k.power_w), value_bps_hz)),
        ArcOptimum::Infeasible { .. } => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cv(v: &[(f64, f64)]) -> CVec {
        CVec::from_iterator(v.len(), v.iter().map(|&(r, i)| C64::new(r, i)))
    }

    #[test]
    fn orthogonal_channels_give_interference_free_rate() {
        // h_e ⟂ h_d: all power toward the device except the sensing minimum, which sits on ê.
        let h_d = cv(&[(1.0, 0.0), (0.0, 0.0)]);
        let h_e = cv(&[(0.0, 0.0), (0.0, 2.0)]);
        let k = BeamCoefficients { a: 100.0, b: 50.0, c: 0.4, power_w: 1.0 };
        let (w, v) = exact_beam(&h_d, &h_e, &k).unwrap();
        let tau: f64 = 0.4 / 4.0;
        let expected = (1.0f64 + 100.0 * (1.0 - tau)).log2() - (1.0f64 + 50.0 * 0.4).log2();
        assert!((v - expected).abs() < 1e-12, "{v} vs {expected}");
        assert!((w.norm_squared() - 1.0).abs() < 1e-12);
        assert!((h_e.dotc(&w).norm_sqr() - 0.4).abs() < 1e-12);
    }

    #[test]
    fn infeasible_when_sensing_exceeds_full_power() {
        let h = cv(&[(1.0, 0.0)]);
        let k = BeamCoefficients { a: 1.0, b: 1.0, c: 1.5, power_w: 1.0 };
        assert!(exact_beam(&h, &h, &k).is_none());
    }
}
