//! The one place where the solvers' problems become real Clarabel data.
//!
//! Clarabel solves
//!
//! ```text
//!   minimize   ½ xᵀPx + qᵀx
//!   subject to Ax + s = b,   s ∈ K = K₁ × … × K_m
//! ```
//!
//! [`ConicProgram`] collects `P`, `q` and the cone blocks of `(A, b)` as sparse triplets, so each
//! caller states its constraints in the form "this affine expression lies in that cone" and
//! never touches `s`. Every [`clarabel::solver::SolverStatus`] maps to a [`ConicStatus`].

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
};

/// What one program may spend: at most `time_limit_s` seconds, and it stops at the next
/// interior-point iteration once `cancel` is raised (a user's `DELETE`, a shutdown), so a
/// large program never holds a worker past a cancel.
#[derive(Debug, Clone)]
pub struct Budget {
    pub time_limit_s: f64,
    pub cancel: Option<Arc<AtomicBool>>,
}

impl Budget {
    /// `time_limit_s` seconds, not cancellable.
    pub fn seconds(time_limit_s: f64) -> Self {
        Budget { time_limit_s, cancel: None }
    }
}

/// An affine expression `Σ coefᵢ·x[indexᵢ] + constant`.
#[derive(Debug, Clone, Default)]
pub struct Affine {
    pub terms: Vec<(usize, f64)>,
    pub constant: f64,
}

impl Affine {
    pub fn constant(c: f64) -> Self {
        Affine { terms: Vec::new(), constant: c }
    }
    pub fn var(i: usize) -> Self {
        Affine { terms: vec![(i, 1.0)], constant: 0.0 }
    }
    pub fn term(mut self, i: usize, coef: f64) -> Self {
        self.terms.push((i, coef));
        self
    }
    pub fn plus(mut self, c: f64) -> Self {
        self.constant += c;
        self
    }
    /// `f·e`.
    pub fn scaled(mut self, f: f64) -> Self {
        for t in &mut self.terms {
            t.1 *= f;
        }
        self.constant *= f;
        self
    }
    /// `e + other`.
    pub fn add(mut self, other: &Affine) -> Self {
        self.terms.extend_from_slice(&other.terms);
        self.constant += other.constant;
        self
    }
}

impl std::ops::Add for Affine {
    type Output = Affine;
    fn add(self, other: Affine) -> Affine {
        Affine::add(self, &other)
    }
}

impl std::ops::Mul<f64> for Affine {
    type Output = Affine;
    fn mul(self, f: f64) -> Affine {
        self.scaled(f)
    }
}

/// How a conic solve ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConicStatus {
    /// Solved to full (`Solved`) or reduced (`AlmostSolved`) accuracy; `x` is usable.
    Solved { reduced_accuracy: bool },
    /// A primal infeasibility certificate (full or reduced accuracy).
    Infeasible,
    /// Dual infeasible: the objective is unbounded on the feasible set.
    Unbounded,
    /// Stopped by Clarabel's iteration or time limit, by lack of progress or a numerical error;
    /// `x` is the last iterate and may be used only after the caller re-checks it.
    Failed(&'static str),
}

/// Result of one conic program.
#[derive(Debug, Clone)]
pub struct ConicSolution {
    pub status: ConicStatus,
    pub x: Vec<f64>,
    /// Dual variables, one per constraint row in the order the rows were added (see
    /// [`ConicProgram::rows_so_far`]); for an `e ≥ 0` row, the multiplier `≥ 0` of that row.
    pub z: Vec<f64>,
    pub objective: f64,
    /// Clarabel's dual objective: a lower bound on the minimum (weak duality) once the dual
    /// iterate is feasible to the tolerance, which `Solved` certifies.
    pub dual_objective: f64,
    pub iterations: u32,
}

impl ConicSolution {
    pub fn usable(&self) -> bool {
        matches!(self.status, ConicStatus::Solved { .. })
    }
}

enum Cone {
    Zero(usize),
    Nonneg(usize),
    Soc(usize),
    Exp,
    /// A `k×k` symmetric matrix, its upper triangle by columns with off-diagonals scaled by √2.
    Psd(usize),
}

/// Builder for one conic program over `n` real variables.
pub struct ConicProgram {
    n: usize,
    q: Vec<f64>,
    p_triplets: Vec<(usize, usize, f64)>,
    a_triplets: Vec<(usize, usize, f64)>,
    b: Vec<f64>,
    cones: Vec<Cone>,
}

impl ConicProgram {
    pub fn new(n: usize) -> Self {
        ConicProgram {
            n,
            q: vec![0.0; n],
            p_triplets: Vec::new(),
            a_triplets: Vec::new(),
            b: Vec::new(),
            cones: Vec::new(),
        }
    }

    /// Constraint rows added so far: the index of the next row, to find its dual in
    /// [`ConicSolution::z`].
    pub fn rows_so_far(&self) -> usize {
        self.b.len()
    }

    /// Adds `coef·x[i]` to the linear objective (minimised).
    pub fn linear_cost(&mut self, i: usize, coef: f64) {
        self.q[i] += coef;
    }

    /// Adds `½·coef·x[i]·x[j]` (and its symmetric twin) to the objective; stored upper-triangular.
    pub fn quadratic_cost(&mut self, i: usize, j: usize, coef: f64) {
        let (r, c) = if i <= j { (i, j) } else { (j, i) };
        self.p_triplets.push((r, c, coef));
    }

    /// Appends rows `s = e(x)` for each expression, i.e. `A = −coefs`, `b = constant`.
    fn rows(&mut self, exprs: &[Affine]) {
        for e in exprs {
            let row = self.b.len();
            for &(i, c) in &e.terms {
                debug_assert!(i < self.n);
                self.a_triplets.push((row, i, -c));
            }
            self.b.push(e.constant);
        }
    }

    /// `e = 0` for every expression.
    pub fn equal_zero(&mut self, exprs: &[Affine]) {
        self.rows(exprs);
        self.cones.push(Cone::Zero(exprs.len()));
    }

    /// `e ≥ 0` for every expression.
    pub fn nonneg(&mut self, exprs: &[Affine]) {
        self.rows(exprs);
        self.cones.push(Cone::Nonneg(exprs.len()));
    }

    /// `exprs[0] ≥ ||exprs[1..]||₂`.
    pub fn second_order(&mut self, exprs: &[Affine]) {
        self.rows(exprs);
        self.cones.push(Cone::Soc(exprs.len()));
    }

    /// `(u, v, w) ∈ K_exp`, i.e. `v·exp(u/v) ≤ w`, `v > 0`.
    pub fn exponential(&mut self, u: Affine, v: Affine, w: Affine) {
        self.rows(&[u, v, w]);
        self.cones.push(Cone::Exp);
    }

    /// `M ⪰ 0` for the symmetric matrix of affine entries `m` (Clarabel's PSD triangle cone).
    pub fn psd(&mut self, m: SymBlock) {
        let k = m.dim;
        let mut rows = Vec::with_capacity(k * (k + 1) / 2);
        for j in 0..k {
            for i in 0..=j {
                let e = m.entries[j * (j + 1) / 2 + i].clone();
                rows.push(if i == j { e } else { e.scaled(std::f64::consts::SQRT_2) });
            }
        }
        self.rows(&rows);
        self.cones.push(Cone::Psd(k));
    }

    /// Solve with Clarabel within `budget`.
    pub fn solve(&self, budget: &Budget) -> ConicSolution {
        self.solve_to(budget, None)
    }

    /// [`ConicProgram::solve`] with gap and feasibility tolerances `tol` instead of Clarabel's
    /// 1e-8 (small programs whose answer must be exact to far better than 1e-6, such as the
    /// projection's chains).
    pub fn solve_precise(&self, budget: &Budget, tol: f64) -> ConicSolution {
        self.solve_to(budget, Some(tol))
    }

    fn solve_to(&self, budget: &Budget, tol: Option<f64>) -> ConicSolution {
        let m = self.b.len();
        let csc = |rows: usize, t: &[(usize, usize, f64)]| {
            let (i, rest): (Vec<usize>, Vec<(usize, f64)>) =
                t.iter().map(|&(r, c, v)| (r, (c, v))).unzip();
            let (j, v): (Vec<usize>, Vec<f64>) = rest.into_iter().unzip();
            CscMatrix::new_from_triplets(rows, self.n, i, j, v)
        };
        let p = csc(self.n, &self.p_triplets);
        let a = csc(m, &self.a_triplets);
        let cones: Vec<SupportedConeT<f64>> = self
            .cones
            .iter()
            .map(|c| match *c {
                Cone::Zero(k) => SupportedConeT::ZeroConeT(k),
                Cone::Nonneg(k) => SupportedConeT::NonnegativeConeT(k),
                Cone::Soc(k) => SupportedConeT::SecondOrderConeT(k),
                Cone::Exp => SupportedConeT::ExponentialConeT(),
                Cone::Psd(k) => SupportedConeT::PSDTriangleConeT(k),
            })
            .collect();
        let mut settings = DefaultSettings::<f64> {
            verbose: false,
            time_limit: budget.time_limit_s.max(1e-3),
            max_iter: 200,
            ..DefaultSettings::default()
        };
        if let Some(t) = tol {
            settings.tol_gap_abs = t;
            settings.tol_gap_rel = t;
            settings.tol_feas = t;
            settings.tol_ktratio = t.sqrt().min(settings.tol_ktratio);
        }
        let mut solver = match DefaultSolver::new(&p, &self.q, &a, &self.b, &cones, settings) {
            Ok(s) => s,
            Err(_) => {
                return ConicSolution {
                    status: ConicStatus::Failed("rejected problem data"),
                    x: vec![f64::NAN; self.n],
                    z: vec![f64::NAN; m],
                    objective: f64::NAN,
                    dual_objective: f64::NAN,
                    iterations: 0,
                }
            }
        };
        if let Some(flag) = budget.cancel.clone() {
            solver.set_termination_callback(move |_| flag.load(Ordering::Relaxed));
        }
        solver.solve();
        let sol = &solver.solution;
        let status = match sol.status {
            SolverStatus::Solved => ConicStatus::Solved { reduced_accuracy: false },
            SolverStatus::AlmostSolved => ConicStatus::Solved { reduced_accuracy: true },
            SolverStatus::PrimalInfeasible | SolverStatus::AlmostPrimalInfeasible => {
                ConicStatus::Infeasible
            }
            SolverStatus::DualInfeasible | SolverStatus::AlmostDualInfeasible => {
                ConicStatus::Unbounded
            }
            SolverStatus::MaxIterations => ConicStatus::Failed("iteration limit"),
            SolverStatus::MaxTime => ConicStatus::Failed("time limit"),
            SolverStatus::NumericalError => ConicStatus::Failed("numerical error"),
            SolverStatus::InsufficientProgress => ConicStatus::Failed("insufficient progress"),
            SolverStatus::CallbackTerminated => ConicStatus::Failed("cancelled"),
            SolverStatus::Unsolved => ConicStatus::Failed("not run"),
        };
        ConicSolution {
            status,
            x: sol.x.clone(),
            z: sol.z.clone(),
            objective: sol.obj_val,
            dual_objective: sol.obj_val_dual,
            iterations: sol.iterations,
        }
    }
}

/// Complex vectors `w ∈ C^n` stored as `2n` real variables from `offset`:
/// `x[offset + 2k] = Re w_k`, `x[offset + 2k + 1] = Im w_k`.
#[derive(Debug, Clone, Copy)]
pub struct ComplexBlock {
    pub offset: usize,
    pub len: usize,
}

impl ComplexBlock {
    pub fn re(&self, k: usize) -> usize {
        self.offset + 2 * k
    }
    pub fn im(&self, k: usize) -> usize {
        self.offset + 2 * k + 1
    }

    /// `Re(cᴴw)` as an affine expression in the block's real variables.
    pub fn re_inner(&self, c: &crate::channel::CVec) -> Affine {
        let mut e = Affine::default();
        for (k, ck) in c.iter().enumerate() {
            e.terms.push((self.re(k), ck.re));
            e.terms.push((self.im(k), ck.im));
        }
        e
    }

    /// `Im(cᴴw)` as an affine expression in the block's real variables.
    pub fn im_inner(&self, c: &crate::channel::CVec) -> Affine {
        let mut e = Affine::default();
        for (k, ck) in c.iter().enumerate() {
            e.terms.push((self.im(k), ck.re));
            e.terms.push((self.re(k), -ck.im));
        }
        e
    }

    /// Read the block back from a solution vector.
    pub fn read(&self, x: &[f64]) -> crate::channel::CVec {
        crate::channel::CVec::from_iterator(
            self.len,
            (0..self.len).map(|k| crate::channel::C64::new(x[self.re(k)], x[self.im(k)])),
        )
    }

    /// `√P ≥ ||w||₂` as second-order cone rows: `[√P; Re w; Im w]`.
    pub fn norm_rows(&self, radius: f64) -> Vec<Affine> {
        let mut rows = vec![Affine::constant(radius)];
        rows.extend((0..2 * self.len).map(|i| Affine::var(self.offset + i)));
        rows
    }
}

/// A symmetric `dim×dim` matrix of affine entries, its upper triangle by columns: entry `(i, j)`,
/// `i ≤ j`, at `j(j+1)/2 + i` (unscaled; [`ConicProgram::psd`] applies Clarabel's √2).
#[derive(Debug, Clone)]
pub struct SymBlock {
    pub dim: usize,
    pub entries: Vec<Affine>,
}

fn tri(i: usize, j: usize) -> usize {
    let (i, j) = if i <= j { (i, j) } else { (j, i) };
    j * (j + 1) / 2 + i
}

/// A real symmetric `n×n` matrix variable `X`, its upper triangle by columns from `offset`.
#[derive(Debug, Clone, Copy)]
pub struct RealSymBlock {
    pub offset: usize,
    pub n: usize,
}

/// A complex Hermitian `n×n` matrix variable `X = A + jB` (`A` symmetric, `B` antisymmetric),
/// stored from `offset` as the upper triangle of `A` by columns, then the strict upper triangle
/// of `B` by columns: `n²` real variables. `X ⪰ 0` iff its real embedding
/// `[[A, −B], [B, A]] ⪰ 0` (size `2n`), which is the cone [`HermitianBlock::sym`] states.
#[derive(Debug, Clone, Copy)]
pub struct HermitianBlock {
    pub offset: usize,
    pub n: usize,
}

impl HermitianBlock {
    fn a(&self, i: usize, j: usize) -> usize {
        self.offset + tri(i, j)
    }
    /// Index of `B_ij` for `i < j` (`B_ji = −B_ij`, `B_ii = 0`).
    fn b(&self, i: usize, j: usize) -> usize {
        debug_assert!(i < j);
        self.offset + self.n * (self.n + 1) / 2 + j * (j - 1) / 2 + i
    }
    pub fn len(&self) -> usize {
        self.n * self.n
    }
}

/// The matrix variable of a semidefinite relaxation: real symmetric (when every datum is real)
/// or complex Hermitian. Both give `cᴴXc`, weighted traces, the PSD cone and the read-back.
#[derive(Debug, Clone, Copy)]
pub enum PsdBlock {
    Real(RealSymBlock),
    Complex(HermitianBlock),
}

impl PsdBlock {
    /// An `n×n` matrix variable from `offset`, real if `real`.
    pub fn new(offset: usize, n: usize, real: bool) -> Self {
        if real {
            PsdBlock::Real(RealSymBlock { offset, n })
        } else {
            PsdBlock::Complex(HermitianBlock { offset, n })
        }
    }

    /// Real variables the block takes.
    pub fn len(&self) -> usize {
        match self {
            PsdBlock::Real(b) => b.n * (b.n + 1) / 2,
            PsdBlock::Complex(b) => b.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// `cᴴXc` (real for Hermitian `X`) as an affine expression. For a real block only `Re c`
    /// and `Im c` enter through `|c_i|²` and `Re(c̄_i c_j)`, which is `cᴴXc` for real `X`.
    pub fn quadratic(&self, c: &crate::channel::CVec) -> Affine {
        let mut e = Affine::default();
        match self {
            PsdBlock::Real(b) => {
                for j in 0..b.n {
                    e.terms.push((b.offset + tri(j, j), c[j].norm_sqr()));
                    for i in 0..j {
                        e.terms.push((b.offset + tri(i, j), 2.0 * (c[i].conj() * c[j]).re));
                    }
                }
            }
            PsdBlock::Complex(b) => {
                // c̄_i X_ij c_j + c̄_j X_ji c_i = 2 Re(z X_ij), z = c̄_i c_j, X_ij = A_ij + jB_ij.
                for j in 0..b.n {
                    e.terms.push((b.a(j, j), c[j].norm_sqr()));
                    for i in 0..j {
                        let z = c[i].conj() * c[j];
                        e.terms.push((b.a(i, j), 2.0 * z.re));
                        e.terms.push((b.b(i, j), -2.0 * z.im));
                    }
                }
            }
        }
        e
    }

    /// `uᴴXv` as `(Re, Im)` affine expressions (`quadratic` is its real part at `u = v`).
    pub fn bilinear(&self, u: &crate::channel::CVec, v: &crate::channel::CVec) -> (Affine, Affine) {
        let (mut re, mut im) = (Affine::default(), Affine::default());
        let n = match self {
            PsdBlock::Real(b) => b.n,
            PsdBlock::Complex(b) => b.n,
        };
        for i in 0..n {
            for j in 0..n {
                let z = u[i].conj() * v[j];
                match self {
                    PsdBlock::Real(b) => {
                        re.terms.push((b.offset + tri(i, j), z.re));
                        im.terms.push((b.offset + tri(i, j), z.im));
                    }
                    // z·X_ij with X_ij = A_ij + jB_ij (B_ji = −B_ij, B_ii = 0).
                    PsdBlock::Complex(b) => {
                        re.terms.push((b.a(i, j), z.re));
                        im.terms.push((b.a(i, j), z.im));
                        if i != j {
                            let (k, sign) = if i < j { (b.b(i, j), 1.0) } else { (b.b(j, i), -1.0) };
                            re.terms.push((k, -sign * z.im));
                            im.terms.push((k, sign * z.re));
                        }
                    }
                }
            }
        }
        (re, im)
    }

    /// `Σ d_i X_ii`.
    pub fn diagonal_trace(&self, d: &[f64]) -> Affine {
        let (offset_of, n): (Box<dyn Fn(usize) -> usize>, usize) = match *self {
            PsdBlock::Real(b) => (Box::new(move |i| b.offset + tri(i, i)), b.n),
            PsdBlock::Complex(b) => (Box::new(move |i| b.a(i, i)), b.n),
        };
        Affine { terms: (0..n).map(|i| (offset_of(i), d[i])).collect(), constant: 0.0 }
    }

    /// The symmetric matrix that must be PSD: `X` itself, or the real embedding of a Hermitian `X`.
    pub fn sym(&self) -> SymBlock {
        match *self {
            PsdBlock::Real(b) => SymBlock { dim: b.n, entries: (0..b.n * (b.n + 1) / 2).map(|k| Affine::var(b.offset + k)).collect() },
            PsdBlock::Complex(b) => {
                let n = b.n;
                let k = 2 * n;
                let mut entries = vec![Affine::default(); k * (k + 1) / 2];
                let b_entry = |i: usize, j: usize| -> Affine {
                    match i.cmp(&j) {
                        std::cmp::Ordering::Less => Affine::var(b.b(i, j)),
                        std::cmp::Ordering::Greater => Affine::var(b.b(j, i)).scaled(-1.0),
                        std::cmp::Ordering::Equal => Affine::default(),
                    }
                };
                for col in 0..k {
                    for row in 0..=col {
                        let (i, j) = (row % n, col % n);
                        entries[tri(row, col)] = match (row < n, col < n) {
                            (true, true) | (false, false) => Affine::var(b.a(i, j)),
                            // Upper-right block: −B_ij.
                            (true, false) => b_entry(i, j).scaled(-1.0),
                            // Lower-left block (not in the upper triangle of a column < n).
                            (false, true) => b_entry(i, j),
                        };
                    }
                }
                SymBlock { dim: k, entries }
            }
        }
    }

    /// `X` from a solution vector.
    pub fn read(&self, x: &[f64]) -> nalgebra::DMatrix<crate::channel::C64> {
        use crate::channel::C64;
        match *self {
            PsdBlock::Real(b) => nalgebra::DMatrix::from_fn(b.n, b.n, |i, j| C64::new(x[b.offset + tri(i, j)], 0.0)),
            PsdBlock::Complex(b) => nalgebra::DMatrix::from_fn(b.n, b.n, |i, j| {
                let im = match i.cmp(&j) {
                    std::cmp::Ordering::Less => x[b.b(i, j)],
                    std::cmp::Ordering::Greater => -x[b.b(j, i)],
                    std::cmp::Ordering::Equal => 0.0,
                };
                C64::new(x[b.a(i, j)], im)
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `min x  s.t.  x ≥ 1`.
    fn at_least_one() -> ConicProgram {
        let mut prog = ConicProgram::new(1);
        prog.q[0] = 1.0;
        prog.nonneg(&[Affine { terms: vec![(0, 1.0)], constant: -1.0 }]);
        prog
    }

    #[test]
    fn a_raised_cancel_stops_the_program_at_its_first_iteration() {
        let flag = Arc::new(AtomicBool::new(true));
        let sol = at_least_one().solve(&Budget { time_limit_s: 10.0, cancel: Some(flag.clone()) });
        assert_eq!(sol.status, ConicStatus::Failed("cancelled"));
        assert_eq!(sol.iterations, 0);

        flag.store(false, Ordering::Relaxed);
        let sol = at_least_one().solve(&Budget { time_limit_s: 10.0, cancel: Some(flag) });
        assert_eq!(sol.status, ConicStatus::Solved { reduced_accuracy: false });
        assert!((sol.x[0] - 1.0).abs() < 1e-7, "x = {}", sol.x[0]);
    }

    /// `uᴴXv` read off a solution vector equals the matrix product with the read-back `X`, for a
    /// real and a complex block, and at `u = v` its real part is `quadratic`.
    #[test]
    fn the_bilinear_form_is_the_matrix_product_of_the_read_back() {
        use crate::channel::{C64, CVec};
        let u = CVec::from_vec(vec![C64::new(0.3, -1.2), C64::new(2.0, 0.4), C64::new(-0.7, 0.9)]);
        let v = CVec::from_vec(vec![C64::new(-1.1, 0.2), C64::new(0.5, 0.5), C64::new(1.3, -0.6)]);
        for real in [false, true] {
            let x = PsdBlock::new(2, 3, real);
            let values: Vec<f64> = (0..x.len() + 2).map(|k| ((k * 7 + 3) % 11) as f64 / 5.0 - 1.0).collect();
            let m = x.read(&values);
            let want = u.dotc(&(&m * &v));
            let eval = |e: &Affine| e.terms.iter().map(|&(i, c)| c * values[i]).sum::<f64>() + e.constant;
            let (re, im) = x.bilinear(&u, &v);
            assert!((eval(&re) - want.re).abs() < 1e-12 && (eval(&im) - want.im).abs() < 1e-12, "real {real}: {} + {}j, want {want}", eval(&re), eval(&im));
            let (re_uu, _) = x.bilinear(&u, &u);
            assert!((eval(&re_uu) - eval(&x.quadratic(&u))).abs() < 1e-12, "real {real}");
        }
    }

    /// `max cᴴXc  s.t.  tr X ≤ 1, X ⪰ 0` is `||c||²`, attained by `X = ccᴴ/||c||²`: the complex
    /// embedding and the read-back must give exactly that rank-one matrix, and the dual bound too.
    #[test]
    fn the_psd_cone_finds_the_largest_eigenvalue_of_a_rank_one_form() {
        use crate::channel::{C64, CVec};
        let c = CVec::from_vec(vec![C64::new(1.0, 0.5), C64::new(-0.3, 2.0), C64::new(0.2, -0.7)]);
        for real in [false, true] {
            let c = if real { c.map(|z| C64::new(z.re, 0.0)) } else { c.clone() };
            let x = PsdBlock::new(0, 3, real);
            let mut prog = ConicProgram::new(x.len());
            for &(i, v) in &x.quadratic(&c).terms {
                prog.linear_cost(i, -v);
            }
            prog.nonneg(&[x.diagonal_trace(&[1.0; 3]).scaled(-1.0).plus(1.0)]);
            prog.psd(x.sym());
            let sol = prog.solve(&Budget::seconds(10.0));
            assert!(sol.usable(), "{:?}", sol.status);
            let norm2 = c.norm_squared();
            assert!((-sol.objective - norm2).abs() < 1e-6 * norm2, "real {real}: {} vs {norm2}", -sol.objective);
            assert!(-sol.dual_objective >= norm2 * (1.0 - 1e-7), "real {real}: the dual bound {} is below {norm2}", -sol.dual_objective);
            let xm = x.read(&sol.x);
            let want = &c * c.adjoint() / C64::from(norm2);
            assert!((xm - want).norm() < 1e-5, "real {real}");
        }
    }
}
