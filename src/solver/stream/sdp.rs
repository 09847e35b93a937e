//! Fact 14: the general slot with the sensing stream as one semidefinite program per cap on
//! the Eves' SINR.
//!
//! Over a finite set of Eve links `(g_m, b_m)` and sensing links `(t_j, c_j)`, for a cap `t` on
//! every Eve's SINR, the best device SINR is the QCQP
//!
//! ```text
//!   S(t) = max  a|h_dᴴw|² / (1 + a·h_dᴴRh_d)
//!          s.t. b_m|g_mᴴw|² ≤ t·(1 + b_m·g_mᴴRg_m),   t_jᴴ(wwᴴ + R)t_j ≥ c_j,   ||w||² + tr R ≤ P.
//! ```
//!
//! With `X = ζ·wwᴴ/P`, `Y = ζ·R/P`, `ζ = 1/(1 + a·h_dᴴRh_d)` (Charnes–Cooper), unit-norm
//! coordinates `ĥ` in an orthonormal basis of the links' span ([`FiniteProblem::reduce`]: the
//! optimum lies there) and `A = aP||h_d||²`, `B_m = b_m P||g_m||²`, `C_j = c_j/(P||t_j||²)`, and
//! with the rank of `X` dropped, it relaxes to
//!
//! ```text
//!   S*(t) = A · max  ĥ_dᴴXĥ_d
//!           s.t.  ζ + A·ĥ_dᴴYĥ_d = 1
//!                 ĝ_mᴴXĝ_m ≤ (t/B_m)·ζ + t·ĝ_mᴴYĝ_m          (Eve points)
//!                 t̂_jᴴ(X + Y)t̂_j ≥ C_j·ζ                      (sensing points)
//!                 tr(X + Y) ≤ ζ,   X, Y ⪰ 0.
//! ```
//!
//! An angle-CRB limit (MODEL.md §11, fact 17) takes the place of a sensing point: its Fisher
//! information `F − |G|²/E` ([`AngleLink`]) is the Schur complement of `[[F, G], [G*, E]]`,
//! whose entries are linear in `R_x = (P/ζ)·U(X + Y)Uᴴ`, so `F − |G|²/E ≥ κ` is the LMI
//! `[[F(X + Y) − (κ/P)ζ, G(X + Y)], [G*, E(X + Y)]] ⪰ 0`, after a congruence
//! `diag(1/√κ', √(Q/(Nr κ')))` that brings both diagonal entries to 1 at fact 16's single
//! stream on the limit (`κ' = κ/P`). It enters as the 4×4 real embedding of the 2×2
//! Hermitian block in Clarabel's PSD cone. The relaxation drops only the rank of `X`, so its
//! bound covers every `(w, R)` that meets the limit, the energy `R` sends along `ȧ` included.
//! Its optimum nulls the target (`E = 0`: the reflection is not identifiable), so each design is
//! also tried with fact 17's identifying stream ([`super::nulling`]) added. There the program
//! is degenerate and Clarabel often stops at reduced accuracy (measured on the LoS preset at a
//! 0.0015° limit: 29 of 182 programs solved to full accuracy); a cap it cannot certify is
//! solved again with the limit's linear relaxation ([`AngleForm::Linear`]), whose bound is
//! looser but valid, and a cap neither certifies gives designs but no bound.
//!
//! `S*` is nondecreasing in `t`, so on any grid `0 = t_0 < … < t_n` with `t_n` the largest Eve
//! SNR at full power, the slot's value is at most `max_i log2(1 + S*(t_{i+1})) − log2(1 + t_i)`
//! (an optimum with Eve SINR in `[t_i, t_{i+1}]` has device SINR at most `S*(t_{i+1})`): a bound
//! on every grid, refined where it is highest ([`Certificate`]).
//!
//! Scaling. `A` is about 2·10⁵ on the preset and the stream's power `tr Y` about 1e-5 of `ζ`;
//! in these raw units an interior-point method does not resolve `Y` beside `X`. So `Y = σ²Ỹ`
//! and the listener directions of `X` are scaled by `σ` (`σ²` the power the tightest sensing
//! link needs, as fact 9's relaxation does), and every row is divided by its natural size.
//! Each solve is checked against a feasible witness (the incumbent): a bound below it was not
//! solved to its optimum, and then no bound is reported from it.
//!
//! The design comes from the best grid point: `w` from `X` (principal eigenvector, or for a real
//! `X` of rank two the exact complex beam, and Gaussian draws when it is not rank one), `R` from
//! `Y` (every eigenvector, any rank), repaired onto power and sensing and the beam polished by
//! fact 9's SCA with `R` fixed (the stream then only rescales the coefficients).

use nalgebra::{DMatrix, SymmetricEigen};

use crate::channel::{CVec, ChannelField, C64};
use crate::model::Point2;
use crate::solver::conic::{Affine, Budget, ConicProgram, ConicStatus, PsdBlock, SymBlock};
use crate::solver::crb::AngleLink;
use crate::solver::robust::sdr::{matrix_beams, FiniteProblem, Goal, Reduced};
use crate::solver::slot::Transmission;

/// How a relaxation states the angle points' CRB limits.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum AngleForm {
    /// Fact 17's LMI (module docs): exact for the relaxed `X + Y`.
    Lmi,
    /// Its linear relaxation `Q·aᴴZa + Nr·ȧ⊥ᴴZȧ⊥ ≥ κ'ζ`: the information is
    /// `min_z tr(Z·(Q·aaᴴ + Nr·(v − za)(v − za)ᴴ))` ([`super::nulling`]), at most its value at
    /// the `z` that makes `v − za = ȧ⊥`. Looser, but a row Clarabel solves where the LMI stalls.
    Linear,
}

/// The Hermitian `[[p, g], [ḡ, e]]` as the real symmetric `[[A, −B], [B, A]]` (`A` its real
/// part, `B` its imaginary part) that is PSD exactly when it is.
fn hermitian_2x2(p: Affine, (g_re, g_im): (Affine, Affine), e: Affine) -> SymBlock {
    let zero = Affine::default();
    let m = [
        [p.clone(), g_re.clone(), zero.clone(), g_im.clone() * -1.0],
        [g_re.clone(), e.clone(), g_im.clone(), zero.clone()],
        [zero.clone(), g_im.clone(), p, g_re.clone()],
        [g_im * -1.0, zero, g_re, e],
    ];
    // Clarabel's triangle: the upper triangle by columns.
    SymBlock { dim: 4, entries: (0..4).flat_map(|j| (0..=j).map(move |i| (i, j))).map(|(i, j)| m[i][j].clone()).collect() }
}

/// A feasible design of the finite problem and a certified bound on its optimum.
#[derive(Debug, Clone)]
pub struct Certificate {
    /// Upper bound on the finite problem's secrecy value (every design, any rank of `R`), bps/Hz
    /// without `[·]⁺`.
    pub bound_bps_hz: f64,
    /// The best design taken from the relaxations and its value on the finite set, if one met
    /// power and sensing.
    pub design: Option<(Transmission, f64)>,
    /// Semidefinite programs solved.
    pub programs: usize,
}

/// One solved relaxation at cap `t`.
struct CapSolution {
    /// `S*(t)`, device SINR: the dual bound, or the primal value where the solve did not
    /// reach full accuracy.
    upper: f64,
    /// Solved to full accuracy: `upper` bounds `S*(t)`. Otherwise the solution still gives
    /// designs (each is checked on the finite set), but no bound.
    certified: bool,
    x: DMatrix<C64>,
    y: DMatrix<C64>,
    zeta: f64,
}

/// Programs one certificate may solve at most (the grid's initial points and its refinements).
const MAX_PROGRAMS: usize = 12;
/// The bound is refined until it is within this (relative, on `2^R`) of the best design.
const TOLERANCE: f64 = 1e-3;
/// Sensing rows ask `1 − SLACK`: the bound covers every design that meets sensing to it.
const SLACK: f64 = 1e-7;
/// A relaxation whose bound falls below a witness's device SINR by more than this was not
/// solved to its optimum.
const WITNESS_TOLERANCE: f64 = 1e-6;
/// Gaussian draws from an `X` that is not rank one.
const DRAWS: usize = 24;
/// `λ₂/λ₁` below which `X` counts as rank one.
const RANK_ONE: f64 = 1e-7;

/// The finite problem of fact 14 (physical units: √W, 1/W, W), with the angle-CRB points of
/// fact 17 beside its sensing links.
pub struct StreamProblem<'p> {
    pub finite: &'p FiniteProblem,
    /// Points where the angle's CRB must hold (their `a` and `ȧ` must lie in the span the
    /// finite problem reduces to: give them as its `extra_directions`, with `steering_links`
    /// off, since `ȧ` is not a steering vector).
    pub angles: &'p [AngleLink],
}

impl StreamProblem<'_> {
    /// The finite problem in the basis of its span, the angle points' `a` and `ȧ` in it. With
    /// steering links (LoS) the reduction is real: the relaxation's optimum can be taken real
    /// there, because every constraint, the CRB's included (its information depends on `ȧᴴZa`
    /// only through `|ȧᴴZa|` once `ȧ` is centred, [`AngleLink::a_dot_centred`]), is unchanged
    /// when `Z` is conjugated, so the mean of an optimum and its conjugate is one. That halves
    /// the matrix variables' dimension.
    fn reduce(&self) -> Reduced {
        let symmetric: Vec<CVec> = self.angles.iter().flat_map(|l| [l.a.clone(), l.a_dot_centred()]).collect();
        let red = self.finite.reduce_with(&symmetric);
        debug_assert!(self.angles.iter().all(|l| {
            let back = red.basis.iter().fold(CVec::zeros(l.a.len()), |acc, u| acc + u * u.dotc(&l.a_dot));
            (back - &l.a_dot).norm() <= 1e-6 * l.a_dot.norm()
        }), "the reduction's span misses an angle point's ȧ");
        red
    }

    /// `(device SINR, largest Eve SINR)` of `tx` on the finite set, and whether it meets power
    /// and every sensing link to `1 − SLACK`.
    pub fn evaluate(&self, tx: &Transmission) -> (f64, f64, bool) {
        let f = self.finite;
        let device = f.a * f.h_d.dotc(&tx.beam).norm_sqr() / (1.0 + f.a * tx.stream_gain(&f.h_d));
        let eve = f.eves.iter().map(|(g, b)| b * g.dotc(&tx.beam).norm_sqr() / (1.0 + b * tx.stream_gain(g))).fold(0.0, f64::max);
        let power_ok = tx.power_w() <= f.power_w * (1.0 + 1e-12);
        let sensing_ok = f.sensing.iter().all(|(t, c)| t.dotc(&tx.beam).norm_sqr() + tx.stream_gain(t) >= c * (1.0 - SLACK));
        (device, eve, power_ok && sensing_ok && self.angle_margin(tx) >= 1.0 - SLACK)
    }

    /// The smallest `(F − |G|²/E)/κ` over the angle points (`+∞` without any): the CRB limit
    /// holds at every point iff it is at least 1.
    fn angle_margin(&self, tx: &Transmission) -> f64 {
        self.angles.iter().map(|l| l.margin(tx)).fold(f64::INFINITY, f64::min)
    }

    /// `log2((1 + γ_d)/(1 + γ_e))` of `tx` on the finite set, `None` if it misses power or sensing.
    pub fn value(&self, tx: &Transmission) -> Option<f64> {
        let (d, e, ok) = self.evaluate(tx);
        ok.then(|| (d.ln_1p() - e.ln_1p()) / std::f64::consts::LN_2)
    }

    /// The relaxation at cap `t` in the reduced coordinates `red`; `None` if Clarabel certifies
    /// nothing.
    fn solve_cap(&self, red: &Reduced, t: f64, scaled: bool, angle_form: AngleForm, budget: &Budget) -> Option<CapSolution> {
        let f = self.finite;
        let p = f.power_w;
        let n = red.basis.len();
        let big_a = f.a * p * red.device.1 * red.device.1;
        // An angle point's share is the power fact 16's single stream needs along `a`.
        let angle_shares = self.angles.iter().map(|l| l.required_information_w / (l.curvature() * p * l.a.norm_squared()));
        let tightest = red.sensing.iter().enumerate().map(|(j, (_, norm))| f.sensing[j].1 / (p * norm * norm)).chain(angle_shares).fold(f64::INFINITY, f64::min);
        let sigma2 = if scaled && tightest.is_finite() && tightest > 0.0 { tightest.min(1.0) } else { 1.0 };
        let sigma = sigma2.sqrt();
        let d: Vec<f64> = (0..n).map(|i| if i < red.listeners { sigma } else { 1.0 }).collect();
        let dx = |c: &CVec| CVec::from_iterator(n, c.iter().zip(&d).map(|(z, di)| *z * *di));
        let x = PsdBlock::new(0, n, red.real);
        let y = PsdBlock::new(x.len(), n, red.real);
        let zeta = x.len() + y.len();
        // Fact 17's blocks read `Z = X + σ²Ỹ` through four real numbers per point (`aᴴZa`,
        // `ȧᴴZa`, `ȧᴴZȧ`), each a dense row over `X` and `Y`. Naming them as variables keeps
        // those dense rows to four per point instead of the block's ten entries, and the KKT
        // system's factorisation cost with them: on a 12-slot `straight` design with 2 m discs
        // on the target and an eavesdropper (LoS, 0.01°), 20–21 s without them, 15–16 s with.
        let lmi_points = if angle_form == AngleForm::Lmi { self.angles.len() } else { 0 };
        let fisher_var = |k: usize, i: usize| Affine::var(zeta + 1 + 4 * k + i);
        let mut prog = ConicProgram::new(zeta + 1 + 4 * lmi_points);
        // max ĥᴴXĥ.
        for &(i, c) in &x.quadratic(&dx(&red.device.0)).terms {
            prog.linear_cost(i, -c);
        }
        // ζ + Aσ²·ĥᴴỸĥ = 1.
        prog.equal_zero(&[y.quadratic(&red.device.0).scaled(big_a * sigma2).add(&Affine::var(zeta)).plus(-1.0)]);
        let mut rows = Vec::new();
        for (m, (g, norm)) in red.eves.iter().enumerate() {
            // (t·ζ + tB σ²·ĝᴴỸĝ − B·ĝᴴXĝ)/(1 + t) ≥ 0.
            let b = f.eves[m].1 * p * norm * norm;
            let s = 1.0 / (1.0 + t);
            rows.push(
                x.quadratic(&dx(g)).scaled(-b * s).add(&y.quadratic(g).scaled(t * b * sigma2 * s)).add(&Affine::var(zeta).scaled(t * s)),
            );
        }
        for (j, (tj, norm)) in red.sensing.iter().enumerate() {
            // (t̂ᴴXt̂ + σ²t̂ᴴỸt̂)/C_j − (1 − SLACK)ζ ≥ 0.
            let c = f.sensing[j].1 / (p * norm * norm);
            rows.push(x.quadratic(&dx(tj)).scaled(1.0 / c).add(&y.quadratic(tj).scaled(sigma2 / c)).add(&Affine::var(zeta).scaled(-(1.0 - SLACK))));
        }
        // Fact 17: one PSD block per angle point (module docs), in the basis coordinates of `a`, `ȧ`.
        let coords = |v: &CVec| CVec::from_iterator(n, red.basis.iter().map(|u| u.dotc(v)));
        let z_form = |u: &CVec, v: &CVec| {
            let (xr, xi) = x.bilinear(&dx(u), &dx(v));
            let (yr, yi) = y.bilinear(u, v);
            (xr + yr * sigma2, xi + yi * sigma2)
        };
        let mut angle_blocks = Vec::new();
        let mut fisher_rows = Vec::new();
        for (k, link) in self.angles.iter().enumerate() {
            let (a, a_dot) = (coords(&link.a), coords(&link.a_dot));
            let kappa = link.required_information_w / p;
            if angle_form == AngleForm::Linear {
                // (Q·aᴴZa + Nr·ȧ⊥ᴴZȧ⊥)/κ' − (1 − SLACK)ζ ≥ 0, ȧ⊥ the part of ȧ orthogonal to a.
                let a_dot_perp = coords(&link.off_target(&link.a_dot));
                let info = z_form(&a, &a).0 * link.curvature() + z_form(&a_dot_perp, &a_dot_perp).0 * link.nr();
                rows.push(info * (1.0 / kappa) + Affine::var(zeta) * -(1.0 - SLACK));
                continue;
            }
            let ((aa, _), (da_re, da_im), (dd, _)) = (z_form(&a, &a), z_form(&a_dot, &a), z_form(&a_dot, &a_dot));
            for (i, form) in [aa, da_re, da_im, dd].into_iter().enumerate() {
                fisher_rows.push(fisher_var(k, i) + form * -1.0);
            }
            let (e, (g_re, g_im), f_info) = link.fisher(fisher_var(k, 0), (fisher_var(k, 1), fisher_var(k, 2)), fisher_var(k, 3));
            let (s1, s2) = ((1.0 / kappa).sqrt(), (link.curvature() / (link.nr() * kappa)).sqrt());
            let top = (f_info + Affine::var(zeta) * (-kappa * (1.0 - SLACK))) * (s1 * s1);
            let bottom = e * (s2 * s2);
            angle_blocks.push(hermitian_2x2(top, (g_re * (s1 * s2), g_im * (s1 * s2)), bottom));
        }
        // ζ − tr(D²X̃) − σ² tr Ỹ ≥ 0.
        let d2: Vec<f64> = d.iter().map(|v| v * v).collect();
        rows.push(x.diagonal_trace(&d2).scaled(-1.0).add(&y.diagonal_trace(&vec![sigma2; n]).scaled(-1.0)).add(&Affine::var(zeta)));
        if !fisher_rows.is_empty() {
            prog.equal_zero(&fisher_rows);
        }
        prog.nonneg(&rows);
        for block in angle_blocks {
            prog.psd(block);
        }
        prog.psd(x.sym());
        prog.psd(y.sym());
        let sol = prog.solve(budget);
        let certified = match sol.status {
            ConicStatus::Solved { reduced_accuracy } => !reduced_accuracy,
            // A reduced-accuracy answer gives a design but no bound one could rely on.
            ConicStatus::Infeasible | ConicStatus::Unbounded | ConicStatus::Failed(_) => return None,
        };
        let upper = big_a
            * if certified && sol.dual_objective.is_finite() {
                (-sol.dual_objective).max(-sol.objective)
            } else {
                -sol.objective
            };
        let xs = x.read(&sol.x);
        let xm = DMatrix::from_fn(n, n, |i, j| xs[(i, j)] * (d[i] * d[j]));
        let ym = y.read(&sol.x).map(|z| z * sigma2);
        Some(CapSolution { upper, certified, x: xm, y: ym, zeta: sol.x[zeta].max(1e-300) })
    }

    /// The relaxation at cap `t`, checked against `witness` (a device SINR some design reaches
    /// with Eve SINR ≤ t): scaled first, unscaled where the scaled solve falls below it; with
    /// angle points, their linear relaxation where neither is certified.
    fn cap(&self, red: &Reduced, t: f64, witness: f64, budget: &Budget) -> (Option<CapSolution>, usize) {
        let reaches = |c: &CapSolution| c.upper >= witness * (1.0 - WITNESS_TOLERANCE);
        let first = self.solve_cap(red, t, true, AngleForm::Lmi, budget);
        if first.as_ref().is_some_and(|c| c.certified && reaches(c)) {
            return (first, 1);
        }
        let second = self.solve_cap(red, t, false, AngleForm::Lmi, budget);
        let lmi = second.filter(reaches).or(first.filter(reaches));
        if self.angles.is_empty() || lmi.as_ref().is_some_and(|c| c.certified) {
            return (lmi, 2);
        }
        // The linear form's bound covers the LMI's set; its designs are kept only where they
        // meet the LMI itself (each is checked on the finite set).
        let linear = self.solve_cap(red, t, true, AngleForm::Linear, budget).filter(|c| c.certified && reaches(c));
        match (lmi, linear) {
            (Some(l), Some(b)) => (Some(CapSolution { upper: b.upper, certified: true, ..l }), 3),
            (l, b) => (b.or(l), 3),
        }
    }

    /// Designs from one relaxation, each repaired onto power and sensing: candidates for the
    /// slot (module docs).
    fn designs(&self, red: &Reduced, sol: &CapSolution, seed: u64) -> Vec<Transmission> {
        let n = red.basis.len();
        let p = self.finite.power_w;
        let scale = (p / sol.zeta).sqrt();
        let to_antennas = |v: &CVec| -> CVec {
            let mut out = CVec::zeros(self.finite.h_d.len());
            for (u, c) in red.basis.iter().zip(v.iter()) {
                out += u * *c;
            }
            out * C64::from(scale)
        };
        let stream: Vec<CVec> = {
            let eig = SymmetricEigen::new(sol.y.clone());
            let top = eig.eigenvalues.iter().copied().fold(0.0, f64::max);
            (0..n)
                .filter(|&k| eig.eigenvalues[k] > 1e-12 * top.max(1e-300))
                .map(|k| to_antennas(&CVec::from_iterator(n, eig.eigenvectors.column(k).iter().map(|z| *z * eig.eigenvalues[k].sqrt()))))
                .collect()
        };
        // `X` here is in units of P with ζ inside (scale above): the beams of `X/ζ`.
        let rank_one = {
            let eig = SymmetricEigen::new(sol.x.clone());
            let mut ev: Vec<f64> = eig.eigenvalues.iter().copied().collect();
            ev.sort_by(|a, b| b.total_cmp(a));
            ev.len() < 2 || ev[0] <= 0.0 || ev[1].max(0.0) / ev[0] <= RANK_ONE
        };
        let found = matrix_beams(&sol.x, red.real, 1.0, if rank_one { 0 } else { DRAWS }, seed);
        let beams: Vec<CVec> = std::iter::once(&found.principal).chain(found.rank_two.iter()).chain(found.draws.iter()).map(|v| to_antennas(v)).collect();
        let mut candidates: Vec<Transmission> = Vec::with_capacity(beams.len());
        for w in beams {
            // Fact 17: the relaxation's beam may all but null the target; the identifying stream
            // makes its reflection identifiable, and the exact null is tried too. The first angle
            // point is the target's estimate or a point of its disc: the others' streams would be
            // near copies (and each multiplies the candidates).
            for link in self.angles.iter().take(1) {
                let Some(extra) = super::nulling::identifying_stream(&self.finite.h_d, &link.a, p) else { continue };
                let with = |beam: CVec| Transmission { beam, stream: stream.iter().cloned().chain(std::iter::once(extra.clone())).collect() };
                candidates.push(with(link.off_target(&w)));
                candidates.push(with(w.clone()));
            }
            candidates.push(Transmission { beam: w, stream: stream.clone() });
        }
        candidates.into_iter().filter_map(|tx| self.repair(tx)).collect()
    }

    /// `tx` put onto power and the finite set's sensing links: scaled to the power budget, then
    /// the stream raised (and the beam lowered to make room) until every link is met; `None` if
    /// no such scaling exists.
    pub fn repair(&self, tx: Transmission) -> Option<Transmission> {
        let f = self.finite;
        let total = tx.power_w();
        if !total.is_finite() || total <= 0.0 {
            return None;
        }
        let s = (f.power_w / total).sqrt();
        let mut tx = Transmission { beam: &tx.beam * C64::from(s), stream: tx.stream.iter().map(|r| r * C64::from(s)).collect() };
        // The stream's share needed at each link, with the beam scaled by √β and the stream by √ρ:
        // β·G_w + ρ·G_R ≥ c with β·||w||² + ρ·tr R = P. Take ρ just large enough at the worst link.
        let (pw, pr) = (tx.beam.norm_squared(), tx.stream_power_w());
        let mut rho: f64 = 1.0;
        for (t, c) in &f.sensing {
            let (gw, gr) = (t.dotc(&tx.beam).norm_sqr(), tx.stream_gain(t));
            if gw + gr >= *c {
                continue;
            }
            if pr <= 0.0 || gr <= 0.0 {
                return None;
            }
            // With β = (P − ρ·pr)/pw: (P − ρ pr)/pw · gw + ρ gr ≥ c.
            let slope = gr - pr * gw / pw.max(1e-300);
            if slope <= 0.0 {
                return None;
            }
            rho = rho.max((c - f.power_w * gw / pw.max(1e-300)) / slope);
        }
        if rho > 1.0 {
            if rho * pr > f.power_w {
                return None;
            }
            let beta = ((f.power_w - rho * pr) / pw.max(1e-300)).max(0.0);
            tx = Transmission { beam: &tx.beam * C64::from(beta.sqrt()), stream: tx.stream.iter().map(|r| r * C64::from(rho.sqrt())).collect() };
        }
        if self.angle_margin(&tx) < 1.0 {
            tx = shift_to_stream(&tx, f.power_w, |t| self.angle_margin(t))?;
        }
        self.evaluate(&tx).2.then_some(tx)
    }

    /// Fact 9's SCA on the beam with the stream fixed: with `R` given, the device's and every
    /// Eve's coefficient shrink by their stream interference, each sensing link needs only what
    /// the stream leaves, and the beam has the power the stream leaves.
    /// The angle points' limit is not of that form, so with them the design is kept as it is.
    pub fn polish(&self, tx: &Transmission, budget: &Budget) -> Transmission {
        if !self.angles.is_empty() {
            return tx.clone();
        }
        let f = self.finite;
        let fixed = FiniteProblem {
            h_d: f.h_d.clone(),
            a: f.a / (1.0 + f.a * tx.stream_gain(&f.h_d)),
            eves: f.eves.iter().map(|(g, b)| (g.clone(), b / (1.0 + b * tx.stream_gain(g)))).collect(),
            sensing: f.sensing.iter().map(|(t, c)| (t.clone(), (c - tx.stream_gain(t)).max(0.0))).collect(),
            power_w: (f.power_w - tx.stream_power_w()).max(0.0),
            span_tolerance: f.span_tolerance,
            extra_directions: std::iter::once(tx.beam.clone()).chain(f.extra_directions.iter().cloned()).collect(),
            steering_links: f.steering_links,
        };
        let w = fixed.polish(Goal::Secrecy, tx.beam.clone(), budget);
        let candidate = Transmission { beam: w, stream: tx.stream.clone() };
        match (self.value(&candidate), self.value(tx)) {
            (Some(a), Some(b)) if a > b => candidate,
            _ => tx.clone(),
        }
    }

    /// The grid bound of the module docs and the best design met on the way, from the witness
    /// `incumbent` (its Eve SINR places the first grid points). A cap whose relaxation cannot
    /// be certified is left out of the grid (its designs still count); at the largest cap the
    /// device's SINR with no Eve, `a·P·||h_d||²`, then stands for `S*`.
    pub fn certify(&self, incumbent: &Transmission, seed: u64, budget: &Budget) -> Option<Certificate> {
        let red = self.reduce();
        if red.basis.is_empty() {
            return None;
        }
        let f = self.finite;
        let p = f.power_w;
        let (d0, e0, ok0) = self.evaluate(incumbent);
        let t_max = f.eves.iter().map(|(g, b)| b * p * g.norm_squared()).fold(0.0, f64::max);
        let mut best: Option<(Transmission, f64)> = ok0.then(|| (incumbent.clone(), (d0.ln_1p() - e0.ln_1p()) / std::f64::consts::LN_2));
        if t_max.is_nan() || t_max <= 0.0 {
            return None;
        }
        // Caps: 0, geometric steps around the incumbent's Eve SINR, and t_max.
        // An incumbent that all but nulls the Eves (fact 17's nulling design) places no caps.
        let t0 = if ok0 && e0 > t_max * 1e-9 { e0.min(t_max) } else { t_max * 1e-6 };
        let mut caps: Vec<f64> = vec![0.0, t_max];
        for f in [1e-3, 0.1, 0.5, 1.0, 2.0, 10.0] {
            let t = t0 * f;
            if t > 0.0 && t < t_max {
                caps.push(t);
            }
        }
        caps.sort_by(f64::total_cmp);
        caps.dedup();
        let witness_at = |t: f64| if ok0 && e0 <= t * (1.0 + 1e-12) { d0 } else { 0.0 };
        let mut programs = 0;
        let mut solved: Vec<(f64, f64)> = Vec::new(); // (t, S*(t))
        let mut best_sol: Option<(f64, CapSolution)> = None;
        let solve = |t: f64, programs: &mut usize, best_sol: &mut Option<(f64, CapSolution)>| -> Option<f64> {
            let (sol, used) = self.cap(&red, t, witness_at(t), budget);
            *programs += used;
            let sol = sol?;
            let value = sol.upper.ln_1p() - t.ln_1p();
            let upper = sol.certified.then_some(sol.upper);
            if best_sol.as_ref().is_none_or(|(v, _)| value > *v) {
                *best_sol = Some((value, sol));
            }
            upper
        };
        for &t in &caps {
            // The interval bound reads S* at right ends only, so the cap t = 0 (every Eve
            // nulled: a degenerate program) is never solved.
            if t == 0.0 {
                solved.push((0.0, 0.0));
                continue;
            }
            match solve(t, &mut programs, &mut best_sol) {
                Some(s) => solved.push((t, s)),
                // A cap far below the Eve's SINR makes a badly scaled program that Clarabel may
                // not certify. Leaving it out keeps the bound valid: the interval across it is
                // bounded by its right end's S*, only less tightly. At t_max the device's SINR
                // with every Eve ignored, `a·P·||h_d||²`, bounds S* instead.
                None if t < t_max => {}
                None => solved.push((t, f.a * p * f.h_d.norm_squared())),
            }
        }
        let interval_bound = |solved: &[(f64, f64)]| -> (usize, f64) {
            (0..solved.len() - 1)
                .map(|i| (i, (solved[i + 1].1.ln_1p() - solved[i].0.ln_1p()) / std::f64::consts::LN_2))
                .max_by(|a, b| a.1.total_cmp(&b.1))
                .expect("at least two caps")
        };
        loop {
            let (i, bound) = interval_bound(&solved);
            let achieved = best.as_ref().map_or(f64::NEG_INFINITY, |b| b.1);
            if (bound - achieved).exp2() - 1.0 <= TOLERANCE || programs >= MAX_PROGRAMS {
                break;
            }
            let (lo, hi) = (solved[i].0, solved[i + 1].0);
            let mid = if lo > 0.0 { (lo * hi).sqrt() } else { hi * 1e-3 };
            // A refinement the solver cannot certify leaves the grid as it is: still a bound.
            let Some(s) = solve(mid, &mut programs, &mut best_sol) else { break };
            solved.insert(i + 1, (mid, s));
            // Monotone in t: a later solve below an earlier one at a smaller cap is inaccuracy.
            for k in 1..solved.len() {
                if solved[k].1 < solved[k - 1].1 {
                    solved[k].1 = solved[k - 1].1;
                }
            }
            if let Some((_, sol)) = best_sol.as_ref() {
                for tx in self.designs(&red, sol, seed) {
                    if let Some(v) = self.value(&tx) {
                        if best.as_ref().is_none_or(|b| v > b.1) {
                            best = Some((tx, v));
                        }
                    }
                }
            }
        }
        if let Some((_, sol)) = best_sol.as_ref() {
            for tx in self.designs(&red, sol, seed) {
                let tx = self.polish(&tx, budget);
                if let Some(v) = self.value(&tx) {
                    if best.as_ref().is_none_or(|b| v > b.1) {
                        best = Some((tx, v));
                    }
                }
            }
        }
        let (_, bound) = interval_bound(&solved);
        Some(Certificate { bound_bps_hz: bound, design: best, programs })
    }
}

/// `tx` (at full power `power_w`) with power moved between the beam and the stream,
/// `β·wwᴴ + ρ·R` with `β||w||² + ρ tr R = P`, until `margin` (a CRB margin: the smallest
/// `(F − |G|²/E)/κ` over some angle points) is at least 1; `None` if no such split is. Over a
/// finite set of points the margin is concave in `ρ` (a Schur complement is concave in `R_x`,
/// and `R_x` is affine in `ρ`; a minimum of concave functions is concave), so a golden-section
/// search finds its peak and a bisection the split closest to `tx` that meets it.
pub fn shift_to_stream(tx: &Transmission, power_w: f64, margin: impl Fn(&Transmission) -> f64) -> Option<Transmission> {
    const STEPS: usize = 60;
    let p = power_w;
    let (pw, pr) = (tx.beam.norm_squared(), tx.stream_power_w());
    if pr <= 0.0 || pw <= 0.0 {
        return None;
    }
    let split = |rho: f64| {
        let beta = ((p - rho * pr) / pw).max(0.0);
        Transmission { beam: &tx.beam * C64::from(beta.sqrt()), stream: tx.stream.iter().map(|r| r * C64::from(rho.sqrt())).collect() }
    };
    let margin_at = |rho: f64| margin(&split(rho));
    let golden = (5f64.sqrt() - 1.0) / 2.0;
    let (mut lo, mut hi) = (0.0, p / pr);
    for _ in 0..STEPS {
        let (m1, m2) = (hi - golden * (hi - lo), lo + golden * (hi - lo));
        if margin_at(m1) < margin_at(m2) {
            lo = m1;
        } else {
            hi = m2;
        }
    }
    let peak = 0.5 * (lo + hi);
    if margin_at(peak) < 1.0 {
        return None;
    }
    // ρ = 1 is `tx` itself, below the limit: the crossing lies between it and the peak.
    let (mut fail, mut pass) = (1.0, peak);
    for _ in 0..STEPS {
        let mid = 0.5 * (fail + pass);
        if margin_at(mid) >= 1.0 {
            pass = mid;
        } else {
            fail = mid;
        }
    }
    Some(split(pass))
}

/// Fact 14 at one nominal slot (the UT at its estimate, no other Eve): the grid bound and the
/// best design, from the incumbent of value `value`. Under an angle-CRB limit the target is an
/// angle point (fact 17) instead of a sensing link.
pub fn certify_nominal(field: &ChannelField<'_>, s: usize, q: Point2, incumbent: &Transmission, _value: f64, budget: &Budget) -> Option<Certificate> {
    let ch = field.at(s, q);
    let crb = field.sys.angle_crb_limited;
    let angles: Vec<AngleLink> = if crb { vec![AngleLink::of_target(field, s, q)] } else { Vec::new() };
    let finite = FiniteProblem {
        h_d: ch.h_d.clone(),
        a: ch.a,
        eves: vec![(ch.h_e.clone(), ch.b)],
        sensing: if crb { Vec::new() } else { vec![(ch.h_e.clone(), ch.c)] },
        power_w: field.sys.power_w,
        span_tolerance: 1e-12,
        extra_directions: std::iter::once(incumbent.beam.clone())
            .chain(incumbent.stream.iter().cloned())
            .chain(angles.iter().flat_map(|l| [l.a.clone(), l.a_dot.clone()]))
            .collect(),
        steering_links: field.sys.model == crate::model::ChannelModel::Los && !crb,
    };
    StreamProblem { finite: &finite, angles: &angles }.certify(incumbent, s as u64, budget)
}
