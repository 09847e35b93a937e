//! The finite problem of one slot (MODEL.md fact 9) and its semidefinite relaxation.
//!
//! Over a finite set of Eve links `(g_m, b_m)` and sensing links `(t_j, c_j)` the beam problem is
//!
//! ```text
//!   maximize   (1 + a|h_dᴴw|²) / (1 + max_m b_m|g_mᴴw|²)        (= 2^R, R the secrecy rate)
//!   subject to |t_jᴴw|² ≥ c_j  for every j,   ||w||² ≤ P,   w ∈ C^Nt
//! ```
//!
//! A non-convex QCQP. Only `h_d`, the `g_m` and the `t_j` enter, so an optimum lies in their span:
//! the problem is solved in an orthonormal basis `U` of it (`n ≤ 1 + M + J` complex dimensions).
//! With `v = Uᴴw/√P` and unit-norm coordinates `ĥ = Uᴴh_d/||h_d||`, `ĝ_m`, `t̂_j`, the gains in
//! units of `P` are `A = aP||h_d||²`, `B_m = b_m P||g_m||²`, `C_j = c_j/(P||t_j||²)`, and the
//! Charnes–Cooper relaxation (`X = ζ vvᴴ`, `ζ = 1/(1 + max_m B_m|ĝ_mᴴv|²)`, rank dropped) is
//!
//! ```text
//!   maximize   ζ + A·ĥᴴXĥ
//!   subject to ζ + B_m·ĝ_mᴴXĝ_m ≤ 1        (every Eve link; multiplier θ_m)
//!              t̂_jᴴXt̂_j ≥ C_j·ζ          (every sensing link; μ_j)
//!              tr X ≤ ζ,   X ⪰ 0           (Clarabel's PSD cone on the real embedding of X)
//! ```
//!
//! Its value bounds `2^R` of the finite problem from above, and so of the robust problem (fewer
//! points is a relaxation too). These units matter: in raw units `a ≈ 10⁴` and Clarabel stalls.
//! A rank-one `X = ζvvᴴ` is optimal for the QCQP. Otherwise candidates come from the principal
//! eigenvector and Gaussian randomization (`v = X^{1/2}η`), each scaled along its ray to the best
//! feasible power (the ratio is monotone in `||v||²` on a ray), and the best is polished by the
//! tangent-bound SCA of [`super::super::sca`] (one conic program per step, never worse).
//!
//! `mrt` (the device gain alone) and the feasibility question of fact 10 (the largest common
//! sensing margin `τ`, feasible iff `τ ≥ 1`) relax the same way with a different objective.

use nalgebra::{DMatrix, SymmetricEigen};
use rand::SeedableRng;
use rand_chacha::ChaCha20Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::channel::{CVec, C64};
use crate::solver::conic::{Affine, Budget, ConicProgram, ConicStatus, PsdBlock};
use crate::solver::sca;

/// Relative margin of each sensing link in the relaxation, so that a beam taken from an
/// interior-point answer (exact to about 1e-5 of a link) meets the true threshold. The bound
/// stays valid: with the rows `t̂ᴴXt̂/C_j − (1+m)ζ ≥ 0` and their multipliers `z_j`, the dual
/// function at the true thresholds exceeds the margined one by at most `m·Σ_j z_j·ζ ≤ m·Σ_j z_j`
/// (weak duality, `ζ ≤ 1`), which is added to the bound.
pub const SENSING_MARGIN: f64 = 1e-4;
/// A certified beam meets every sensing link to `1 − CERTIFIED_SENSING_SLACK` (MODEL.md asks
/// 1e-6; the relaxation is exact to about 1e-8). The bound covers every such beam.
pub const CERTIFIED_SENSING_SLACK: f64 = 1e-7;
/// A relaxation whose bound is below a witness's value by more than this (relative, on `2^R`
/// or the device gain) was not solved to its optimum.
const WITNESS_TOLERANCE: f64 = 1e-6;

/// How the relaxation's matrix variable is scaled for the interior-point method.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Scaling {
    /// The listener directions by the power of the tightest sensing link ([`FiniteProblem::relax_with`]).
    Listeners,
    None,
}

/// Gap and feasibility tolerance of the second try when a relaxation stalls at Clarabel's 1e-8.
const RETRY_TOLERANCE: f64 = 1e-6;
/// `λ₂/λ₁` below which the relaxation counts as rank one (its eigenvector is then the optimum
/// to the solver's accuracy, and no randomization or polish is needed).
const RANK_ONE: f64 = 1e-7;
/// Gaussian candidates drawn from a relaxation that is not rank one.
const RANDOMIZATION_DRAWS: usize = 48;
/// Polish steps at most; each is one small conic program.
const POLISH_STEPS: usize = 8;
/// A candidate within this fraction of the relaxation's bound (on `2^R`, about 1.4e-4 bps/Hz)
/// is not polished: SCA cannot gain more than that.
const CLOSE_TO_BOUND: f64 = 1e-4;
/// The polish stops once a step gains less than this (relative, on `2^R`).
const POLISH_TOLERANCE: f64 = 1e-10;
/// Basis directions shorter than this (relative) after orthogonalisation are dropped.
const SPAN_TOLERANCE: f64 = 1e-10;

/// What the beam maximises.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Goal {
    /// Robust secrecy (`exact` beams).
    Secrecy,
    /// The device gain alone under robust sensing (the `mrt` baseline).
    DeviceGain,
}

/// The finite problem of one slot in physical units (√W, 1/W, W).
#[derive(Debug, Clone)]
pub struct FiniteProblem {
    pub h_d: CVec,
    /// Device SNR per unit `|h_dᴴw|²` (1/W).
    pub a: f64,
    /// `(g_m, b_m)`.
    pub eves: Vec<(CVec, f64)>,
    /// `(t_j, c_j)`.
    pub sensing: Vec<(CVec, f64)>,
    pub power_w: f64,
    /// Singular values of the listener links below this fraction of the largest are dropped
    /// from the basis (the device direction is always kept).
    pub span_tolerance: f64,
    /// Directions the basis keeps whatever their weight (beams the bound must cover).
    pub extra_directions: Vec<CVec>,
    /// Every link is a ULA steering vector (the LoS model): the relaxation is then real
    /// ([`forward_backward`]).
    pub steering_links: bool,
}

/// The multipliers of a solved relaxation in physical units: the Lagrangian of the Charnes–Cooper
/// problem in raw units is `ζ + a h_dᴴXh_d + Σ θ_m(1 − ζ − b_m g_mᴴXg_m) + Σ μ_j(t_jᴴXt_j − c_jζ)
/// + ν(Pζ − tr X)`, so by the envelope theorem `d(2^R)/dq = ∂_q` of it at the solution.
#[derive(Debug, Clone, Default)]
pub struct Multipliers {
    pub eve: Vec<f64>,
    pub sensing: Vec<f64>,
    /// `ζ` of the solution.
    pub zeta: f64,
}

/// A solved relaxation.
#[derive(Debug, Clone)]
pub struct Relaxation {
    /// Upper bound on the finite problem's optimum (`2^R` for secrecy, `a|h_dᴴw|²` for the
    /// device gain), from Clarabel's dual objective (weak duality).
    pub upper: f64,
    /// `λ₂/λ₁` of `X`.
    pub rank_ratio: f64,
    pub multipliers: Multipliers,
    /// `X` in the basis coordinates, in units of `P` (`tr X ≤ ζ`).
    x: DMatrix<C64>,
    zeta: f64,
    /// Interior-point iterations the relaxation took.
    pub iterations: u32,
    /// Clarabel stopped at its reduced tolerances (`AlmostSolved`).
    pub reduced_accuracy: bool,
}

/// How a relaxation ended without a usable answer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RelaxationFailure {
    /// The finite sensing links alone cannot be met: the slot is infeasible at this position.
    Infeasible,
    /// The solver did not certify an answer (numerical trouble, or the budget ran out).
    Failed(&'static str),
}

/// An orthonormal basis of the span of the problem's channels, and the data in its coordinates.
pub(crate) struct Reduced {
    /// Antenna-space basis vectors (orthonormal).
    pub basis: Vec<CVec>,
    /// The coordinates below are real (the steering-link case).
    pub real: bool,
    /// The first `listeners` basis vectors span the listener links; the rest add the device.
    pub listeners: usize,
    /// `(unit coordinates, norm)` of `h_d`, the Eve links, the sensing links.
    pub device: (CVec, f64),
    pub eves: Vec<(CVec, f64)>,
    pub sensing: Vec<(CVec, f64)>,
}

fn orthonormal_basis<'v>(vectors: impl Iterator<Item = &'v CVec>) -> Vec<CVec> {
    let mut basis: Vec<CVec> = Vec::new();
    for v in vectors {
        let scale = v.norm();
        if scale <= 0.0 {
            continue;
        }
        let mut r = v.clone();
        // Twice: classical Gram–Schmidt run again is as stable as the modified one.
        for _ in 0..2 {
            for u in &basis {
                let c = u.dotc(&r);
                r -= u * c;
            }
        }
        let n = r.norm();
        if n > SPAN_TOLERANCE * scale {
            basis.push(r / C64::from(n));
        }
    }
    basis
}

/// The beams a relaxed matrix `X = ζ·vvᴴ` (in reduced coordinates, `tr X ≤ ζ`) offers, as
/// `v`: its principal eigenvector; for a real `X` the exact beam of its two leading
/// eigenvectors (a real `X` of rank two is the real part of the complex rank-one `yyᴴ`,
/// `y = √λ₁e₁ + j√λ₂e₂`, see [`forward_backward`]; the eigenvectors of the real matrix, since a
/// complex solver may rotate each one's phase); and `draws` Gaussian draws `X^{1/2}η`,
/// `η ~ CN(0, I)` (so `E[vvᴴ] = X/ζ`), seeded.
pub(crate) struct MatrixBeams {
    pub principal: CVec,
    pub rank_two: Option<CVec>,
    pub draws: Vec<CVec>,
}

pub(crate) fn matrix_beams(x: &DMatrix<C64>, real: bool, zeta: f64, draws: usize, seed: u64) -> MatrixBeams {
    let n = x.nrows();
    let zeta = zeta.max(1e-300);
    let eig = SymmetricEigen::new(x.clone());
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let principal = {
        let k = order[0];
        let l = eig.eigenvalues[k].max(0.0);
        CVec::from_iterator(n, eig.eigenvectors.column(k).iter().map(|z| *z * (l / zeta).sqrt()))
    };
    let rank_two = (real && n > 1).then(|| {
        let real = SymmetricEigen::new(x.map(|z| z.re));
        let mut idx: Vec<usize> = (0..n).collect();
        idx.sort_by(|&a, &b| real.eigenvalues[b].total_cmp(&real.eigenvalues[a]));
        let (k1, k2) = (idx[0], idx[1]);
        let (l1, l2) = (real.eigenvalues[k1].max(0.0), real.eigenvalues[k2].max(0.0));
        CVec::from_iterator(
            n,
            real.eigenvectors.column(k1).iter().zip(real.eigenvectors.column(k2).iter()).map(|(a, b)| C64::new(a * l1.sqrt(), b * l2.sqrt()) / C64::from(zeta.sqrt())),
        )
    });
    let mut out = Vec::with_capacity(draws);
    if draws > 0 {
        let mut rng = ChaCha20Rng::seed_from_u64(seed);
        let roots: Vec<f64> = (0..n).map(|k| (eig.eigenvalues[k].max(0.0) / zeta).sqrt()).collect();
        for _ in 0..draws {
            let mut v = CVec::zeros(n);
            for (k, root) in roots.iter().enumerate() {
                let re: f64 = StandardNormal.sample(&mut rng);
                let im: f64 = StandardNormal.sample(&mut rng);
                let eta = C64::new(re, im) * (root * std::f64::consts::FRAC_1_SQRT_2);
                for (i, e) in eig.eigenvectors.column(k).iter().enumerate() {
                    v[i] += e * eta;
                }
            }
            out.push(v);
        }
    }
    MatrixBeams { principal, rank_two, draws: out }
}

/// The forward–backward map `y = Qᴴw`: for `N = 2K`, `y_k = (w_k + w_{N−1−k})/√2` and
/// `y_{K+k} = j(w_{N−1−k} − w_k)/√2` (`k < K`), plus `y_{2K} = w_K` for odd `N`. It is unitary,
/// and it takes a conjugate-centrosymmetric vector (`u_{N−1−n} = ū_n`) to a real one. A ULA
/// steering vector `a(ψ)` is such a vector times the phase `e^{jψ(N−1)/2}`, so in LoS every
/// link is real after this map (up to a phase, which no `|hᴴw|²` sees); with real data a
/// Hermitian `X` may be replaced by its real part, and the relaxation is a real SDP of size `n`
/// instead of `2n`. Moreover a real `X` of rank two, `x₁x₁ᵀ + x₂x₂ᵀ`, is the complex rank-one
/// `yyᴴ`'s real part for `y = x₁ + jx₂`: rank two suffices for an exact beam.
fn forward_backward(w: &CVec) -> CVec {
    let n = w.len();
    let k = n / 2;
    let r = std::f64::consts::FRAC_1_SQRT_2;
    let mut y = CVec::zeros(n);
    for i in 0..k {
        let (a, b) = (w[i], w[n - 1 - i]);
        y[i] = (a + b) * r;
        y[k + i] = C64::new(0.0, 1.0) * (b - a) * r;
    }
    if n % 2 == 1 {
        y[2 * k] = w[k];
    }
    y
}

/// The inverse of [`forward_backward`]: `w = Qy`.
fn backward_forward(y: &CVec) -> CVec {
    let n = y.len();
    let k = n / 2;
    let r = std::f64::consts::FRAC_1_SQRT_2;
    let mut w = CVec::zeros(n);
    for i in 0..k {
        let (p, q) = (y[i], y[k + i]);
        w[i] = (p + C64::new(0.0, 1.0) * q) * r;
        w[n - 1 - i] = (p - C64::new(0.0, 1.0) * q) * r;
    }
    if n % 2 == 1 {
        w[k] = y[2 * k];
    }
    w
}

/// A steering-type vector (`v_{N−1−n} = e^{jθ}·v̄_n`) as the real vector `Qᴴ(e^{−jθ/2}v)`.
fn real_form(v: &CVec) -> nalgebra::DVector<f64> {
    let n = v.len();
    let pair = v[n - 1] * v[0];
    // e^{jθ} = v_{N−1}/v̄_0; the half angle of v_{N−1}·v_0 = e^{jθ}|v_0|² is θ/2 itself.
    let half = if pair.norm() > 0.0 { C64::from_polar(1.0, -0.5 * pair.arg()) } else { C64::from(1.0) };
    let y = forward_backward(&(v * half));
    nalgebra::DVector::from_iterator(n, y.iter().map(|z| z.re))
}

/// The dominant left singular vectors of the unit listener links (singular values above
/// `tolerance` times the largest), then what the device direction and `extra` add, orthonormal;
/// and how many of the first are listener directions.
fn listener_basis(h_d: &CVec, extra: &[CVec], links: &[&CVec], tolerance: f64) -> (Vec<CVec>, usize) {
    let mut dirs: Vec<CVec> = Vec::new();
    if !links.is_empty() {
        let nt = h_d.len();
        let m = DMatrix::from_fn(nt, links.len(), |i, j| links[j][i] / C64::from(links[j].norm().max(1e-300)));
        let svd = m.svd(true, false);
        let u = svd.u.expect("requested");
        let top = svd.singular_values.iter().copied().fold(0.0, f64::max);
        for (k, sv) in svd.singular_values.iter().enumerate() {
            if *sv > tolerance * top {
                dirs.push(u.column(k).into_owned());
            }
        }
    }
    let listeners = dirs.len();
    dirs.push(h_d.clone());
    dirs.extend(extra.iter().cloned());
    let basis = orthonormal_basis(dirs.iter());
    // The singular vectors are orthonormal already, so Gram–Schmidt keeps all of them first.
    (basis, listeners)
}

impl FiniteProblem {
    /// The problem in an orthonormal basis of its span (real for steering links).
    pub(crate) fn reduce(&self) -> Reduced {
        self.reduce_with(&[])
    }

    /// [`FiniteProblem::reduce`] whose span also holds `symmetric`: vectors that, like a steering
    /// vector, are conjugate-symmetric up to a phase (`J·v̄ = e^{jθ}v`, `J` the reversal), such
    /// as fact 17's `a` and centred `ȧ`. They enter the real reduction by their real forms; a
    /// complex reduction takes its extra vectors from `extra_directions` instead.
    pub(crate) fn reduce_with(&self, symmetric: &[CVec]) -> Reduced {
        if self.steering_links {
            return self.reduce_real(symmetric);
        }
        let links: Vec<&CVec> = self.eves.iter().map(|e| &e.0).chain(self.sensing.iter().map(|s| &s.0)).collect();
        let (basis, listeners) = listener_basis(&self.h_d, &self.extra_directions, &links, self.span_tolerance);
        let coords = |h: &CVec| -> (CVec, f64) {
            let n = h.norm();
            let c = CVec::from_iterator(basis.len(), basis.iter().map(|u| u.dotc(h)));
            if n > 0.0 {
                (c / C64::from(n), n)
            } else {
                (c, 0.0)
            }
        };
        Reduced {
            device: coords(&self.h_d),
            eves: self.eves.iter().map(|e| coords(&e.0)).collect(),
            sensing: self.sensing.iter().map(|s| coords(&s.0)).collect(),
            basis,
            real: false,
            listeners,
        }
    }

    /// [`FiniteProblem::reduce`] for steering links: a real basis of the real forms (the
    /// incumbents lie in the complex span of the links, whose real forms span their real and
    /// imaginary parts, so they need no direction of their own).
    fn reduce_real(&self, symmetric: &[CVec]) -> Reduced {
        let links: Vec<nalgebra::DVector<f64>> =
            self.eves.iter().map(|e| real_form(&e.0)).chain(self.sensing.iter().map(|s| real_form(&s.0))).chain(symmetric.iter().map(real_form)).collect();
        let nt = self.h_d.len();
        let mut dirs: Vec<nalgebra::DVector<f64>> = Vec::new();
        if !links.is_empty() {
            let m = DMatrix::from_fn(nt, links.len(), |i, j| links[j][i] / links[j].norm().max(1e-300));
            let svd = m.svd(true, false);
            let u = svd.u.expect("requested");
            let top = svd.singular_values.iter().copied().fold(0.0, f64::max);
            for (k, sv) in svd.singular_values.iter().enumerate() {
                if *sv > self.span_tolerance * top {
                    dirs.push(u.column(k).into_owned());
                }
            }
        }
        let listeners = dirs.len();
        let device = real_form(&self.h_d);
        let mut basis_r: Vec<nalgebra::DVector<f64>> = dirs;
        let mut r = device.clone();
        for _ in 0..2 {
            for u in &basis_r {
                let c = u.dot(&r);
                r -= u * c;
            }
        }
        if r.norm() > SPAN_TOLERANCE * device.norm() {
            let nr = r.norm();
            basis_r.push(r / nr);
        }
        let coords = |v: &nalgebra::DVector<f64>| -> (CVec, f64) {
            let n = v.norm();
            let c = CVec::from_iterator(basis_r.len(), basis_r.iter().map(|u| C64::from(u.dot(v) / n.max(1e-300))));
            (c, n)
        };
        Reduced {
            device: coords(&device),
            eves: links[..self.eves.len()].iter().map(&coords).collect(),
            sensing: links[self.eves.len()..self.eves.len() + self.sensing.len()].iter().map(&coords).collect(),
            basis: basis_r.iter().map(|u| backward_forward(&CVec::from_iterator(nt, u.iter().map(|x| C64::from(*x))))).collect(),
            real: true,
            listeners,
        }
    }

    /// Does `w` meet the finite set's sensing links (relative slack `tol`) and the power?
    pub fn feasible(&self, w: &CVec, tol: f64) -> bool {
        w.norm_squared() <= self.power_w * (1.0 + 1e-12) && self.sensing.iter().all(|(t, c)| t.dotc(w).norm_sqr() >= c * (1.0 - tol))
    }

    /// The goal's value of `w` on the finite set: `2^R` (the ratio) or the device gain `a|h_dᴴw|²`.
    pub fn value(&self, goal: Goal, w: &CVec) -> f64 {
        let device = self.a * self.h_d.dotc(w).norm_sqr();
        match goal {
            Goal::Secrecy => {
                let eve = self.eves.iter().map(|(g, b)| b * g.dotc(w).norm_sqr()).fold(0.0, f64::max);
                (1.0 + device) / (1.0 + eve)
            }
            Goal::DeviceGain => device,
        }
    }

    /// Solve the relaxation of the module docs. `witnesses` are beams known to meet the finite
    /// set's sensing links (to [`CERTIFIED_SENSING_SLACK`]); a relaxation whose bound falls below
    /// one of their values was not solved to its optimum, whatever Clarabel's status says.
    pub fn relax(&self, goal: Goal, witnesses: &[CVec], budget: &Budget) -> Result<Relaxation, RelaxationFailure> {
        let red = self.reduce();
        if red.basis.is_empty() {
            return Err(RelaxationFailure::Failed("empty span"));
        }
        let witness = witnesses
            .iter()
            .filter(|w| self.feasible(w, CERTIFIED_SENSING_SLACK))
            .map(|w| self.value(goal, w))
            .fold(f64::NEG_INFINITY, f64::max);
        let scaled = self.relax_with(&red, goal, Scaling::Listeners, budget)?;
        if scaled.upper >= witness * (1.0 - WITNESS_TOLERANCE) {
            return Ok(scaled);
        }
        self.relax_unscaled_checked(&red, goal, witness, budget)
    }

    /// The relaxation solved again without scaling, for when a beam found from `relaxation`
    /// beats its bound (the same inexact solve as in [`FiniteProblem::relax`], found after the
    /// fact): its bound, checked against `witness` in turn.
    pub fn relax_again(&self, goal: Goal, witness: &CVec, budget: &Budget) -> Result<Relaxation, RelaxationFailure> {
        let value = if self.feasible(witness, CERTIFIED_SENSING_SLACK) { self.value(goal, witness) } else { f64::NEG_INFINITY };
        self.relax_unscaled_checked(&self.reduce(), goal, value, budget)
    }

    /// `true` if `w`'s value on the finite set exceeds the relaxation's bound (beyond the
    /// solver's accuracy).
    pub fn beats(&self, goal: Goal, relaxation: &Relaxation, w: &CVec) -> bool {
        self.feasible(w, CERTIFIED_SENSING_SLACK) && self.value(goal, w) > relaxation.upper * (1.0 + WITNESS_TOLERANCE)
    }

    fn relax_unscaled_checked(&self, red: &Reduced, goal: Goal, witness: f64, budget: &Budget) -> Result<Relaxation, RelaxationFailure> {
        // Measured (LoS, a 1.6 m target disc and a passive eavesdropper of 1.1 m near the route):
        // the listener span filled 13 of 14 dimensions and held nearly all of a certified beam's
        // power, so X̃ = X/σ² reached 5e4; Clarabel reported `Solved` at 2^5.71 beside a feasible
        // beam of 2^5.85. Unscaled it solved in 21 iterations instead of 54, above the beam.
        let plain = self.relax_with(red, goal, Scaling::None, budget)?;
        if plain.upper >= witness * (1.0 - WITNESS_TOLERANCE) {
            Ok(plain)
        } else {
            Ok(Relaxation { reduced_accuracy: true, ..plain })
        }
    }

    fn relax_with(&self, red: &Reduced, goal: Goal, scaling: Scaling, budget: &Budget) -> Result<Relaxation, RelaxationFailure> {
        let n = red.basis.len();
        let p = self.power_w;
        // Scaling::Listeners: X = D X̃ D with D = diag(σ on the listener directions, 1
        // elsewhere), σ² the power the tightest sensing link needs: at the optimum the listener
        // part of X is usually of that order (~1e-5 of tr X on the preset), far below what an
        // interior-point method resolves next to the device part. In X̃ every entry is then of
        // order one; the constraints are the same, so the multipliers are too. Where the optimum
        // puts its power in the listener span instead, X̃ is huge and the solve inexact
        // ([`FiniteProblem::relax`] detects it and retries unscaled).
        let sigma = red.sensing.iter().enumerate().map(|(j, (_, norm))| self.sensing[j].1 / (p * norm * norm)).fold(f64::INFINITY, f64::min);
        let sigma = match scaling {
            Scaling::Listeners if sigma.is_finite() && sigma > 0.0 => sigma.min(1.0).sqrt(),
            _ => 1.0,
        };
        let d: Vec<f64> = (0..n).map(|i| if i < red.listeners { sigma } else { 1.0 }).collect();
        let scaled = |c: &CVec| CVec::from_iterator(n, c.iter().zip(&d).map(|(z, di)| *z * *di));
        let x = PsdBlock::new(0, n, red.real);
        let zeta = x.len();
        let secrecy = goal == Goal::Secrecy;
        let mut prog = ConicProgram::new(x.len() + 1);
        let big_a = self.a * p * red.device.1 * red.device.1;
        // Objective (minimised): −(ζ + A ĥᴴXĥ)/(1 + A) for secrecy, −ĥᴴXĥ for the device gain.
        let device_gain = x.quadratic(&scaled(&red.device.0));
        let objective_scale = if secrecy { 1.0 / (1.0 + big_a) } else { 1.0 };
        for &(i, c) in &device_gain.terms {
            prog.linear_cost(i, -c * if secrecy { big_a * objective_scale } else { 1.0 });
        }
        if secrecy {
            prog.linear_cost(zeta, -objective_scale);
        } else {
            prog.linear_cost(zeta, 0.0);
        }
        let zeta_term = |f: f64| if secrecy { Affine::var(zeta).scaled(f) } else { Affine::constant(f) };
        let mut rows = Vec::new();
        let eve_rows = if secrecy { red.eves.len() } else { 0 };
        let mut eve_scale = Vec::with_capacity(eve_rows);
        if secrecy {
            for (g, norm) in &red.eves {
                // (1 − ζ − B_m ĝᴴXĝ)/(1 + B_m) ≥ 0.
                let b = self.eves[eve_scale.len()].1 * p * norm * norm;
                let s = 1.0 / (1.0 + b);
                rows.push(x.quadratic(&scaled(g)).scaled(-b * s).add(&Affine::var(zeta).scaled(-s)).plus(s));
                eve_scale.push(s);
            }
        }
        let mut sensing_c = Vec::with_capacity(red.sensing.len());
        for (j, (t, norm)) in red.sensing.iter().enumerate() {
            // t̂ᴴXt̂ − C_j(1 + margin)ζ ≥ 0 (ζ ≡ 1 for the device gain).
            // Scaled by 1/C_j: C_j is ~1e-5 on the preset (the echo needs a sliver of the power).
            let c = self.sensing[j].1 / (p * norm * norm);
            rows.push(x.quadratic(&scaled(t)).scaled(1.0 / c).add(&zeta_term(-(1.0 + SENSING_MARGIN))));
            sensing_c.push(c);
        }
        // ζ − tr X ≥ 0, tr X = tr(D²X̃).
        let d2: Vec<f64> = d.iter().map(|v| v * v).collect();
        rows.push(x.diagonal_trace(&d2).scaled(-1.0).add(&zeta_term(1.0)));
        let first_sensing_row = eve_rows;
        prog.nonneg(&rows);
        prog.psd(x.sym());
        if !secrecy {
            prog.equal_zero(&[Affine::var(zeta).plus(-1.0)]);
        }
        let mut sol = prog.solve(budget);
        let mut retried = false;
        if matches!(sol.status, ConicStatus::Failed("numerical error" | "insufficient progress")) {
            // Measured with two antennas: a later exchange round's program stalls at Clarabel's
            // default 1e-8 while 1e-6 solves it. Its beam is good (the beam is certified by the
            // dense search anyway), but its bound is not reported (`reduced_accuracy`).
            sol = prog.solve_precise(budget, RETRY_TOLERANCE);
            retried = true;
        }
        let reduced_accuracy = match sol.status {
            ConicStatus::Solved { reduced_accuracy } => reduced_accuracy,
            ConicStatus::Infeasible => return Err(RelaxationFailure::Infeasible),
            // The objective is bounded on a bounded set; unbounded means the data are broken.
            ConicStatus::Unbounded => return Err(RelaxationFailure::Failed("unbounded relaxation")),
            ConicStatus::Failed(why) => return Err(RelaxationFailure::Failed(why)),
        };
        let reduced_accuracy = reduced_accuracy || retried;
        let xs = x.read(&sol.x);
        let xm = DMatrix::from_fn(n, n, |i, j| xs[(i, j)] * (d[i] * d[j]));
        let zeta_v = if secrecy { sol.x[zeta].max(0.0) } else { 1.0 };
        // max = −min; the dual objective bounds the minimum from below, so its negative bounds
        // the maximum from above; the primal value is a feasible point's, the smaller of the two.
        let primal = -sol.objective;
        let dual = -sol.dual_objective;
        // The sensing rows ask `1 + SENSING_MARGIN`; the bound is for beams that meet sensing to
        // `1 − CERTIFIED_SENSING_SLACK` (every certified beam). Raising an Eve multiplier by the
        // difference keeps the dual point feasible for that looser problem and raises its value
        // by exactly Σ z_j·(SENSING_MARGIN + CERTIFIED_SENSING_SLACK).
        let margin_slack: f64 = (0..red.sensing.len()).map(|j| sol.z[first_sensing_row + j].max(0.0)).sum::<f64>() * (SENSING_MARGIN + CERTIFIED_SENSING_SLACK);
        let scaled_upper = (if dual.is_finite() { dual.max(primal) } else { primal }) + margin_slack;
        let upper = if secrecy { scaled_upper / objective_scale } else { scaled_upper * self.a * p * red.device.1 * red.device.1 };
        let eig = SymmetricEigen::new(xm.clone());
        let mut ev: Vec<f64> = eig.eigenvalues.iter().copied().collect();
        ev.sort_by(|a, b| b.total_cmp(a));
        let rank_ratio = if ev.len() > 1 && ev[0] > 0.0 { (ev[1].max(0.0)) / ev[0] } else { 0.0 };
        // Physical multipliers (see [`Multipliers`]): the program is the raw Lagrangian divided by
        // 1 + A, its Eve rows scaled by s_m and its sensing rows by 1/(P||t_j||²).
        let unscale = 1.0 / objective_scale;
        let multipliers = Multipliers {
            eve: (0..eve_rows).map(|m| sol.z[m] * eve_scale[m] * unscale).collect(),
            sensing: red.sensing.iter().enumerate().map(|(j, (_, norm))| sol.z[first_sensing_row + j] * unscale / (p * norm * norm) / sensing_c[j]).collect(),
            zeta: zeta_v,
        };
        Ok(Relaxation { upper, rank_ratio, multipliers, x: xm, zeta: zeta_v, iterations: sol.iterations, reduced_accuracy })
    }

    /// The best beam from a relaxation: its principal eigenvector, or, when `X` is not rank one,
    /// the best of it and Gaussian draws; each scaled to its best feasible power, then polished.
    /// `starts` (beams known to meet every sensing link, such as an incumbent) are candidates too.
    /// `None` if no candidate meets the finite set's sensing links.
    pub fn beam_from(&self, goal: Goal, relaxation: &Relaxation, starts: &[CVec], seed: u64, budget: &Budget) -> Option<CVec> {
        let draws = if relaxation.rank_ratio > RANK_ONE { RANDOMIZATION_DRAWS } else { 0 };
        let (w, value) = self.candidates(goal, relaxation, starts, seed, draws).into_iter().next()?;
        let exact_enough = value >= relaxation.upper * (1.0 - CLOSE_TO_BOUND);
        Some(if exact_enough { w } else { self.polish(goal, w, budget) })
    }

    /// Every candidate beam of a relaxation, each scaled to its best feasible power on its ray
    /// ([`FiniteProblem::best_on_ray`]) with its value on the finite set, best first (the first
    /// considered first among equals): the principal eigenvector, the `starts`, for a real `X`
    /// the exact rank-two beam, and `draws` Gaussian draws `v = X^{1/2}η` (`E[vvᴴ] = X`).
    /// Candidates that meet no sensing link at any power are left out.
    pub fn candidates(&self, goal: Goal, relaxation: &Relaxation, starts: &[CVec], seed: u64, draws: usize) -> Vec<(CVec, f64)> {
        let red = self.reduce();
        let to_physical = |v: &CVec| -> CVec {
            let mut w = CVec::zeros(self.h_d.len());
            for (u, c) in red.basis.iter().zip(v.iter()) {
                w += u * *c;
            }
            w * C64::from(self.power_w.sqrt())
        };
        let beams = matrix_beams(&relaxation.x, red.real, relaxation.zeta, draws, seed);
        let mut out: Vec<(CVec, f64)> = Vec::new();
        let mut consider = |w: CVec| {
            if let Some(w) = self.best_on_ray(goal, &w) {
                let v = self.value(goal, &w);
                out.push((w, v));
            }
        };
        consider(to_physical(&beams.principal));
        for w in starts {
            consider(w.clone());
        }
        if let Some(y) = &beams.rank_two {
            consider(to_physical(y));
        }
        for v in &beams.draws {
            consider(to_physical(v));
        }
        // A stable sort keeps the order of consideration among equal values.
        out.sort_by(|a, b| b.1.total_cmp(&a.1));
        out
    }

    /// `w` scaled along its ray to the feasible power that maximises the goal (the ratio
    /// `(1 + A'σ)/(1 + B'σ)` of the power `σ` is monotone, and the device gain increasing), or
    /// `None` if no power on the ray meets every sensing link.
    pub fn best_on_ray(&self, goal: Goal, w: &CVec) -> Option<CVec> {
        let p = w.norm_squared();
        if p <= 0.0 || !p.is_finite() {
            return None;
        }
        let mut need: f64 = 0.0; // the smallest power factor that meets every sensing link
        for (t, c) in &self.sensing {
            let g = t.dotc(w).norm_sqr();
            if g <= 0.0 {
                return None;
            }
            need = need.max(c / g);
        }
        let most = self.power_w / p;
        if need > most {
            return None;
        }
        let device = self.a * self.h_d.dotc(w).norm_sqr();
        let eve = self.eves.iter().map(|(g, b)| b * g.dotc(w).norm_sqr()).fold(0.0, f64::max);
        let factor = match goal {
            Goal::Secrecy if device <= eve => need.max(f64::MIN_POSITIVE),
            _ => most,
        };
        Some(w * C64::from(factor.sqrt()))
    }

    /// Tangent-bound SCA steps from the feasible `w` ([`sca::solve_program_for`] in the basis of
    /// the span) until a step gains less than [`POLISH_TOLERANCE`]; never worse than `w`.
    pub fn polish(&self, goal: Goal, mut w: CVec, budget: &Budget) -> CVec {
        let links: Vec<&CVec> = self.eves.iter().map(|e| &e.0).chain(self.sensing.iter().map(|s| &s.0)).collect();
        let (basis, _) = listener_basis(&self.h_d, &self.extra_directions, &links, self.span_tolerance);
        let coords = |h: &CVec| CVec::from_iterator(basis.len(), basis.iter().map(|u| u.dotc(h)));
        let reduced = sca::Reduced {
            h_d: coords(&self.h_d),
            a: self.a,
            eves: self.eves.iter().map(|(g, b)| (coords(g), *b)).collect(),
            sensing: self.sensing.iter().map(|(t, c)| (coords(t), *c)).collect(),
        };
        let tangent_goal = match goal {
            Goal::Secrecy => sca::TangentGoal::Secrecy,
            Goal::DeviceGain => sca::TangentGoal::DeviceGain,
        };
        let mut value = self.value(goal, &w);
        for _ in 0..POLISH_STEPS {
            let Ok((c, _)) = sca::solve_program_for(&reduced, tangent_goal, &coords(&w), self.power_w, budget) else { break };
            let mut next = CVec::zeros(w.len());
            for (u, ck) in basis.iter().zip(c.iter()) {
                next += u * *ck;
            }
            let pw = next.norm_squared();
            if pw > self.power_w {
                next *= C64::from((self.power_w / pw).sqrt());
            }
            if !next.iter().all(|z| z.re.is_finite() && z.im.is_finite()) || !self.feasible(&next, 0.0) {
                break;
            }
            let v = self.value(goal, &next);
            if v < value {
                break;
            }
            let gain = (v - value) / value.abs().max(1e-300);
            w = next;
            value = v;
            if gain < POLISH_TOLERANCE {
                break;
            }
        }
        w
    }

    /// Fact 10 on the finite sensing links: the relaxation's bound on the largest common margin
    /// `max_{||w||² ≤ P} min_j |t_jᴴw|²/c_j` (sensing is infeasible at this position if it is
    /// below 1, whatever the other points of the disc).
    pub fn sensing_margin_bound(&self, budget: &Budget) -> Option<f64> {
        let red = self.reduce();
        let n = red.basis.len();
        if n == 0 || red.sensing.is_empty() {
            return None;
        }
        let p = self.power_w;
        let x = PsdBlock::new(0, n, red.real);
        let tau = x.len();
        let mut prog = ConicProgram::new(x.len() + 1);
        prog.linear_cost(tau, -1.0);
        let mut rows: Vec<Affine> = red
            .sensing
            .iter()
            .enumerate()
            // t̂ᴴXt̂/C_j − τ ≥ 0, with tr X ≤ 1: τ is the common margin.
            .map(|(j, (t, norm))| x.quadratic(t).scaled(p * norm * norm / self.sensing[j].1).add(&Affine::var(tau).scaled(-1.0)))
            .collect();
        rows.push(x.diagonal_trace(&vec![1.0; n]).scaled(-1.0).plus(1.0));
        prog.nonneg(&rows);
        prog.psd(x.sym());
        let sol = prog.solve(budget);
        match sol.status {
            ConicStatus::Solved { .. } => Some(if sol.dual_objective.is_finite() { (-sol.dual_objective).max(-sol.objective) } else { -sol.objective }),
            ConicStatus::Infeasible | ConicStatus::Unbounded | ConicStatus::Failed(_) => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cv(v: &[(f64, f64)]) -> CVec {
        CVec::from_iterator(v.len(), v.iter().map(|&(r, i)| C64::new(r, i)))
    }

    /// One Eve link equal to the one sensing link is fact 3's problem: the relaxation is tight
    /// and its beam matches the closed form.
    #[test]
    fn one_point_relaxation_matches_the_exact_beam() {
        let h_d = cv(&[(1.0, 0.2), (0.3, -0.5), (0.1, 0.9)]);
        let h_e = cv(&[(0.4, 0.1), (1.1, 0.0), (-0.2, 0.3)]);
        let (a, b, c, p) = (80.0, 30.0, 0.05, 1.0);
        let fp = FiniteProblem { h_d: h_d.clone(), a, eves: vec![(h_e.clone(), b)], sensing: vec![(h_e.clone(), c)], power_w: p, span_tolerance: 1e-12, extra_directions: Vec::new(), steering_links: false };
        let budget = Budget::seconds(10.0);
        let r = fp.relax(Goal::Secrecy, &[], &budget).expect("solves");
        let w = fp.beam_from(Goal::Secrecy, &r, &[], 1, &budget).expect("feasible");
        let (_, exact) = crate::solver::beam::exact_beam(&h_d, &h_e, &crate::solver::beam::BeamCoefficients { a, b, c, power_w: p }).unwrap();
        let got = fp.value(Goal::Secrecy, &w).log2();
        assert!((got - exact).abs() < 1e-6, "{got} vs {exact}");
        // The sensing rows are tightened by SENSING_MARGIN and the bound adds the margin's dual
        // correction back: it may sit above the optimum by first order in the margin, never below.
        assert!(r.upper.log2() >= exact - 1e-9 && r.upper.log2() <= exact + 2.0 * SENSING_MARGIN, "bound {} vs {exact}", r.upper.log2());
        assert!(r.rank_ratio < 1e-6, "rank ratio {}", r.rank_ratio);
    }
}
