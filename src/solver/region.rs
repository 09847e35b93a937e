//! The convex trajectory set of MODEL.md fact 5 and the projection onto it.
//!
//! ```text
//!   C = { q ∈ R^{S×2} :  q₁ = start,  ||q_{s+1} − q_s|| ≤ D,  ||end − q_S|| ≤ D,
//!                        ||q_s − p_e[s]|| ≤ r_s }
//!   r_s² = (ς ρ² ||h_r||² ||h_e||² P / (σ_r² γ_min))^{1/α} − H²
//! ```
//!
//! The last family is "sensing reachable at full power toward the target". With LoS the gains
//! `||h_r||² = Nr`, `||h_e||² = Nt` are constant and `C` is exact. With Rician fading they vary
//! with position; the region freezes them at a reference trajectory and tightens a slot's disc
//! whenever a projected point turns out infeasible under the true channel. Under an angle-CRB
//! limit the gains are those of the LoS parts (`||h_s||² = Nt`, `Nr`, MODEL.md §11), whatever the
//! channel model, and the disc is fact 16's at broadside, a superset of where the limit holds.
//! Every constraint couples at most two consecutive slots, so the SOCP is banded and Clarabel's
//! sparse factorisation costs O(S).

use crate::channel::ChannelField;
use crate::model::{Point2, System};

use super::conic::{Affine, ConicProgram, ConicStatus};
use super::{Control, Infeasibility};

/// Uniform straight line: `q_s = start + (s−1)/S·(end − start)`, so `end` is one step after `q_S`.
pub fn straight_line(sys: &System) -> Vec<Point2> {
    let n = sys.slots as f64;
    (0..sys.slots)
        .map(|s| {
            let t = s as f64 / n;
            [
                sys.start_m[0] + t * (sys.end_m[0] - sys.start_m[0]),
                sys.start_m[1] + t * (sys.end_m[1] - sys.start_m[1]),
            ]
        })
        .collect()
}

/// No transmission meets sensing on `ch`, not even at full power toward the target (fact 15;
/// farther under a CRB limit with the stream, [`System::sensing_reach_factor`]).
fn out_of_reach(sys: &System, ch: &crate::channel::SlotChannel) -> bool {
    ch.c > sys.power_w * ch.h_s().norm_squared() * sys.sensing_reach_factor()
}

fn dist(a: Point2, b: Point2) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// The set `C` with its per-slot sensing discs.
#[derive(Debug, Clone)]
pub struct FeasibleRegion {
    pub sys: System,
    /// Horizontal radius of slot `s`'s sensing disc around `p_e[s]`, m.
    pub sensing_radius_m: Vec<f64>,
}

impl FeasibleRegion {
    /// Horizontal sensing radius for gains `||h_r||²·||h_s||² = gain_product` (widened by
    /// [`System::sensing_reach_factor`]); `None` if sensing fails even directly above the target.
    pub fn sensing_radius(sys: &System, gain_product: f64) -> Option<f64> {
        let y_max = (sys.reflection_gain * sys.ref_gain * sys.ref_gain * gain_product * sys.sensing_reach_factor() * sys.power_w
            / (sys.noise_echo_w * sys.min_echo_snr))
            .powf(1.0 / sys.alpha);
        let h2 = sys.altitude_m * sys.altitude_m;
        if y_max.is_infinite() {
            return Some(f64::INFINITY); // γ_min = 0: sensing holds everywhere
        }
        (y_max >= h2).then(|| (y_max - h2).sqrt())
    }

    /// Build `C` with gains frozen on the straight line. Errors when some slot cannot sense the
    /// target from anywhere at this altitude.
    pub fn new(field: &ChannelField<'_>) -> Result<Self, Infeasibility> {
        let sys = field.sys;
        let line = straight_line(sys);
        let mut radii = Vec::with_capacity(sys.slots);
        let mut bad = Vec::new();
        for (s, &q) in line.iter().enumerate() {
            let ch = field.at(s, q);
            match Self::sensing_radius(sys, ch.sensing_gain_product()) {
                Some(r) => radii.push(r),
                None => {
                    bad.push(s);
                    radii.push(0.0);
                }
            }
        }
        let region = FeasibleRegion { sys: sys.clone(), sensing_radius_m: radii };
        if bad.is_empty() {
            Ok(region)
        } else {
            let rates = bad.iter().map(|&s| region.best_sensing_rate(field, s, sys.target_m[s])).collect();
            Err(Infeasibility {
                reason: "the sensing requirement cannot be met even directly above the target".into(),
                slots: bad.iter().map(|s| s + 1).collect(),
                best_sensing_rate_bps_hz: rates,
                required_sensing_rate_bps_hz: required_rate(sys),
            })
        }
    }

    /// `log2(1 + γ_s)` with all power toward the target, the UAV at `q` in slot `s`.
    pub fn best_sensing_rate(&self, field: &ChannelField<'_>, s: usize, q: Point2) -> f64 {
        let ch = field.at(s, q);
        let snr = ch.beta2 * ch.sensing_gain_product() * self.sys.power_w / self.sys.noise_echo_w;
        snr.ln_1p() / std::f64::consts::LN_2
    }

    /// Does `q` satisfy the disc of slot `s` (with relative slack `tol`)?
    pub fn in_disc(&self, s: usize, q: Point2, tol: f64) -> bool {
        let r = self.sensing_radius_m[s];
        dist(q, self.sys.target_m[s]) <= r * (1.0 + tol) + tol
    }

    /// Euclidean projection onto `C`: `min ½||q − z||²` over `C`, one SOCP. `None` if `C` is empty
    /// (or Clarabel fails to certify either way).
    pub fn project(&self, z: &[Point2], control: &Control) -> Option<Vec<Point2>> {
        self.project_metric(z, &vec![[1.0, 0.0, 1.0]; z.len()], control)
    }

    /// Projection in a block-diagonal metric: `min Σ_s ½(q_s − z_s)ᵀM_s(q_s − z_s)` over `C`,
    /// `M_s = [[m₀, m₁], [m₁, m₂]]` symmetric positive definite (2×2 per slot, so P stays banded).
    ///
    /// With per-slot isotropic metrics (`m₁ = 0`, `m₀ = m₂`, the only kind the solvers use) this
    /// is exact constraint generation ([`FeasibleRegion::project_by_generation`]); otherwise, or
    /// if that gives up, one SOCP over the whole trajectory.
    pub fn project_metric(&self, z: &[Point2], metrics: &[[f64; 3]], control: &Control) -> Option<Vec<Point2>> {
        if metrics.iter().all(|m| m[1] == 0.0 && m[0] == m[2] && m[0] > 0.0 && m[0].is_finite()) {
            let weights: Vec<f64> = metrics.iter().map(|m| m[0]).collect();
            match self.project_by_generation(z, &weights, control) {
                Generation::Solved(q) => return Some(q),
                Generation::Infeasible => return None,
                Generation::GaveUp => {}
            }
        }
        self.project_conic(z, metrics, control)
    }

    /// Exact projection by constraint generation, in the metric `Σ_s ½ m_s ||q_s − z_s||²`.
    ///
    /// Let `E` be the speed limits ("edges": `k < S−1` links slots `k` and `k+1`, `k = S−1`
    /// links slot `S−1` and `end`). Projecting onto `C_A` = {discs, `q₁ = start`, the edges of
    /// `A ⊆ E`} for a growing `A` gives points of supersets of `C`; once such a point meets every
    /// edge it lies in `C`, and a minimiser over a superset that lies in the set is the minimiser
    /// over the set. `A` starts empty (the per-slot clip) and gains every violated edge each
    /// round, so at most `S` rounds run; in practice 1–3, with `|A|` a few percent of `S`.
    ///
    /// With edges `A` the problem splits into independent *chains*: maximal runs of slots joined
    /// by edges of `A` (edge 0 pins slot 1 to the disc `||q₁ − start|| ≤ D`, edge `S−1` slot
    /// `S−1` to `||end − q_S|| ≤ D`). A slot alone with at most two discs is projected in closed
    /// form ([`project_two_discs`]); longer chains are a small SOCP ([`ChainProblem`]). Only
    /// chains that gained an edge are re-solved.
    fn project_by_generation(&self, z: &[Point2], weights: &[f64], control: &Control) -> Generation {
        let sys = &self.sys;
        let n = z.len();
        if n < 2 || n != sys.slots {
            return Generation::GaveUp;
        }
        // Slot 0 is pinned to the start, which must lie in its own sensing disc.
        if !self.in_disc(0, sys.start_m, 1e-9) {
            return Generation::Infeasible;
        }
        let d_max = sys.max_step_m;
        let mut active = vec![false; n];
        let mut dirty = vec![true; n];
        let mut q: Vec<Point2> = z.to_vec();
        q[0] = sys.start_m;
        for _round in 0..=n {
            // Chains over slots 1..n; slot 0 is fixed.
            let mut i = 1;
            while i < n {
                let mut j = i;
                while j + 1 < n && active[j] {
                    j += 1;
                }
                if (i..=j).any(|s| dirty[s]) {
                    let chain = ChainProblem { region: self, first: i, last: j, start_disc: active[0] && i == 1, end_disc: active[n - 1] && j == n - 1 };
                    match chain.solve(z, weights, control) {
                        Some(Some(part)) => q[i..=j].copy_from_slice(&part),
                        Some(None) => return Generation::Infeasible,
                        None => return Generation::GaveUp,
                    }
                }
                i = j + 1;
            }
            dirty.iter_mut().for_each(|d| *d = false);
            // Rounding slack: the clip and the chain solutions are exact to ~1e-12 relative.
            let limit = d_max * (1.0 + 1e-10);
            let mut violated = false;
            for k in 0..n {
                if active[k] {
                    continue;
                }
                let next = if k + 1 < n { q[k + 1] } else { sys.end_m };
                if dist(q[k], next) > limit {
                    active[k] = true;
                    violated = true;
                    dirty[k] = true;
                    if k + 1 < n {
                        dirty[k + 1] = true;
                    }
                }
            }
            if !violated {
                return Generation::Solved(self.polish(q));
            }
        }
        Generation::GaveUp
    }

    /// [`FeasibleRegion::project_metric`] always through the SOCP (no separable shortcut).
    pub fn project_conic(&self, z: &[Point2], metrics: &[[f64; 3]], control: &Control) -> Option<Vec<Point2>> {
        self.project_conic_to(z, metrics, control, None)
    }

    /// [`FeasibleRegion::project_conic`] with Clarabel's gap and feasibility tolerances set to
    /// `tol` (`None`: its defaults, 1e-8, which leave the point up to millimetres off).
    pub fn project_conic_to(&self, z: &[Point2], metrics: &[[f64; 3]], control: &Control, tol: Option<f64>) -> Option<Vec<Point2>> {
        let mut prog = self.program(z);
        // Scale so the mean diagonal is 1: the conditioning of the KKT system stays that of C.
        let mean = metrics.iter().map(|m| 0.5 * (m[0] + m[2])).sum::<f64>() / metrics.len().max(1) as f64;
        for (s, p) in z.iter().enumerate() {
            let m = metrics[s].map(|v| v / mean);
            let (x, y) = (2 * s, 2 * s + 1);
            prog.quadratic_cost(x, x, m[0]);
            prog.quadratic_cost(x, y, m[1]);
            prog.quadratic_cost(y, y, m[2]);
            prog.linear_cost(x, -(m[0] * p[0] + m[1] * p[1]));
            prog.linear_cost(y, -(m[1] * p[0] + m[2] * p[1]));
        }
        let sol = match tol {
            None => prog.solve(&control.budget()),
            Some(t) => prog.solve_precise(&control.budget(), t),
        };
        match sol.status {
            ConicStatus::Solved { .. } => Some(self.polish((0..z.len()).map(|s| [sol.x[2 * s], sol.x[2 * s + 1]]).collect())),
            ConicStatus::Infeasible | ConicStatus::Unbounded | ConicStatus::Failed(_) => None,
        }
    }

    /// Constraint rows of `C` over variables `x[2s], x[2s+1] = q_s`.
    fn program(&self, z: &[Point2]) -> ConicProgram {
        let sys = &self.sys;
        let n = z.len();
        let mut prog = ConicProgram::new(2 * n);
        let (x, y) = (|s: usize| 2 * s, |s: usize| 2 * s + 1);
        prog.equal_zero(&[
            Affine::var(x(0)).plus(-sys.start_m[0]),
            Affine::var(y(0)).plus(-sys.start_m[1]),
        ]);
        for s in 0..n.saturating_sub(1) {
            prog.second_order(&[
                Affine::constant(sys.max_step_m),
                Affine::var(x(s + 1)).term(x(s), -1.0),
                Affine::var(y(s + 1)).term(y(s), -1.0),
            ]);
        }
        prog.second_order(&[
            Affine::constant(sys.max_step_m),
            Affine::constant(sys.end_m[0]).term(x(n - 1), -1.0),
            Affine::constant(sys.end_m[1]).term(y(n - 1), -1.0),
        ]);
        for s in 0..n {
            // No sensing demand (Γ = 0) makes the disc the whole plane: no constraint at all.
            if !self.sensing_radius_m[s].is_finite() {
                continue;
            }
            prog.second_order(&[
                Affine::constant(self.sensing_radius_m[s]),
                Affine::var(x(s)).plus(-sys.target_m[s][0]),
                Affine::var(y(s)).plus(-sys.target_m[s][1]),
            ]);
        }
        prog
    }

    /// Interior-point solutions sit a hair outside the cones; pull each point back so every
    /// constraint holds to 1e-9 relative. `q₁` is set exactly.
    fn polish(&self, mut q: Vec<Point2>) -> Vec<Point2> {
        let sys = &self.sys;
        q[0] = sys.start_m;
        for s in 0..q.len() {
            let e = sys.target_m[s];
            let r = self.sensing_radius_m[s];
            let d = dist(q[s], e);
            if d > r {
                let f = r / d * (1.0 - 1e-12);
                q[s] = [e[0] + (q[s][0] - e[0]) * f, e[1] + (q[s][1] - e[1]) * f];
            }
        }
        q
    }

    /// Names the slots that cannot meet sensing wherever the UAV can be in that slot, and the
    /// best sensing rate reachable there.
    pub fn diagnose(&self, field: &ChannelField<'_>, control: &Control) -> Infeasibility {
        let sys = &self.sys;
        let direct = dist(sys.start_m, sys.end_m);
        if direct > sys.max_step_m * sys.slots as f64 * (1.0 + 1e-12) {
            return Infeasibility {
                reason: format!(
                    "end_m is {direct:.3} m from start_m but the UAV covers at most S·D = {:.3} m",
                    sys.max_step_m * sys.slots as f64
                ),
                slots: Vec::new(),
                best_sensing_rate_bps_hz: Vec::new(),
                required_sensing_rate_bps_hz: required_rate(sys),
            };
        }
        let mut slots = Vec::new();
        let mut rates = Vec::new();
        for s in 0..sys.slots {
            let closest = self.closest_reachable(s, sys.target_m[s], control);
            if let Some(q) = closest {
                if !self.in_disc(s, q, 1e-9) {
                    slots.push(s + 1);
                    rates.push(self.best_sensing_rate(field, s, q));
                }
            }
        }
        let reason = if slots.is_empty() {
            "each slot alone can meet sensing, but no single trajectory meets all of them within the speed limit".into()
        } else {
            "sensing cannot be met in some slots from any reachable position".into()
        };
        Infeasibility { reason, slots, best_sensing_rate_bps_hz: rates, required_sensing_rate_bps_hz: required_rate(sys) }
    }

    /// Names the slots of a fixed trajectory where sensing fails under the true channel.
    pub fn diagnose_fixed(&self, field: &ChannelField<'_>, traj: &[Point2]) -> Infeasibility {
        let sys = &self.sys;
        let mut slots = Vec::new();
        let mut rates = Vec::new();
        for (s, &q) in traj.iter().enumerate() {
            let ch = field.at(s, q);
            if out_of_reach(sys, &ch) {
                slots.push(s + 1);
                rates.push(self.best_sensing_rate(field, s, q));
            }
        }
        Infeasibility {
            reason: "the straight line misses the sensing requirement in these slots (a designed trajectory can meet it)".into(),
            slots,
            best_sensing_rate_bps_hz: rates,
            required_sensing_rate_bps_hz: required_rate(sys),
        }
    }

    /// Point of the reach set of slot `s` (`||q − start|| ≤ (s−1)D`, `||q − end|| ≤ (S−s+1)D`)
    /// closest to `p`.
    fn closest_reachable(&self, s: usize, p: Point2, control: &Control) -> Option<Point2> {
        let sys = &self.sys;
        let d = sys.max_step_m;
        let mut prog = ConicProgram::new(3);
        prog.linear_cost(2, 1.0);
        prog.second_order(&[Affine::var(2), Affine::var(0).plus(-p[0]), Affine::var(1).plus(-p[1])]);
        prog.second_order(&[
            Affine::constant(s as f64 * d),
            Affine::var(0).plus(-sys.start_m[0]),
            Affine::var(1).plus(-sys.start_m[1]),
        ]);
        prog.second_order(&[
            Affine::constant((sys.slots - s) as f64 * d),
            Affine::var(0).plus(-sys.end_m[0]),
            Affine::var(1).plus(-sys.end_m[1]),
        ]);
        let sol = prog.solve(&control.budget());
        sol.usable().then(|| [sol.x[0], sol.x[1]])
    }

    /// Shrink slot `s`'s disc to `factor` times `q`'s distance from the target (if smaller).
    pub fn shrink_toward_target(&mut self, s: usize, q: Point2, factor: f64) {
        let r = dist(q, self.sys.target_m[s]) * factor;
        if r < self.sensing_radius_m[s] {
            self.sensing_radius_m[s] = r;
        }
    }

    /// Tighten slot discs where the true channel at `q` misses sensing (Rician only); returns
    /// whether anything changed.
    pub fn tighten(&mut self, field: &ChannelField<'_>, q: &[Point2]) -> bool {
        let mut changed = false;
        for (s, &p) in q.iter().enumerate() {
            let ch = field.at(s, p);
            if out_of_reach(&self.sys, &ch) {
                let r = Self::sensing_radius(&self.sys, ch.sensing_gain_product()).unwrap_or(0.0);
                let new_r = r.min(dist(p, self.sys.target_m[s]) * (1.0 - 1e-6));
                if new_r < self.sensing_radius_m[s] {
                    self.sensing_radius_m[s] = new_r;
                    changed = true;
                }
            }
        }
        changed
    }
}

/// Gap and feasibility tolerance of the chain SOCPs.
const CHAIN_TOLERANCE: f64 = 1e-11;

/// Outcome of [`FeasibleRegion::project_by_generation`].
enum Generation {
    Solved(Vec<Point2>),
    /// A chain's set is empty, so `C` is.
    Infeasible,
    /// A chain solve failed numerically: use the whole-trajectory SOCP instead.
    GaveUp,
}

/// The projection restricted to one chain of slots `first..=last` (all ≥ 1), with its sensing
/// discs, the speed limits between its consecutive slots, and optionally the start/end discs.
struct ChainProblem<'r> {
    region: &'r FeasibleRegion,
    first: usize,
    last: usize,
    start_disc: bool,
    end_disc: bool,
}

impl ChainProblem<'_> {
    /// The discs `(centre, radius)` on slot `s` alone.
    fn discs(&self, s: usize) -> Vec<(Point2, f64)> {
        let sys = &self.region.sys;
        let mut out = Vec::with_capacity(3);
        let r = self.region.sensing_radius_m[s];
        if r.is_finite() {
            out.push((sys.target_m[s], r));
        }
        if self.start_disc && s == self.first {
            out.push((sys.start_m, sys.max_step_m));
        }
        if self.end_disc && s == self.last {
            out.push((sys.end_m, sys.max_step_m));
        }
        out
    }

    /// `Some(Some(q))`: the chain's minimiser; `Some(None)`: its set is empty; `None`: the
    /// solver could not tell.
    fn solve(&self, z: &[Point2], weights: &[f64], control: &Control) -> Option<Option<Vec<Point2>>> {
        if self.first == self.last {
            let discs = self.discs(self.first);
            if discs.len() <= 2 {
                return Some(project_two_discs(z[self.first], &discs).map(|p| vec![p]));
            }
        }
        self.solve_conic(z, weights, control)
    }

    fn solve_conic(&self, z: &[Point2], weights: &[f64], control: &Control) -> Option<Option<Vec<Point2>>> {
        let sys = &self.region.sys;
        let len = self.last - self.first + 1;
        let mut prog = ConicProgram::new(2 * len);
        let (x, y) = (|i: usize| 2 * i, |i: usize| 2 * i + 1);
        let slots = self.first..=self.last;
        let mean = slots.clone().map(|s| weights[s]).sum::<f64>() / len as f64;
        for (i, s) in slots.clone().enumerate() {
            let m = weights[s] / mean; // mean weight 1: the KKT system keeps C's conditioning
            prog.quadratic_cost(x(i), x(i), m);
            prog.quadratic_cost(y(i), y(i), m);
            prog.linear_cost(x(i), -m * z[s][0]);
            prog.linear_cost(y(i), -m * z[s][1]);
            for (c, r) in self.discs(s) {
                prog.second_order(&[Affine::constant(r), Affine::var(x(i)).plus(-c[0]), Affine::var(y(i)).plus(-c[1])]);
            }
            if i + 1 < len {
                prog.second_order(&[
                    Affine::constant(sys.max_step_m),
                    Affine::var(x(i + 1)).term(x(i), -1.0),
                    Affine::var(y(i + 1)).term(y(i), -1.0),
                ]);
            }
        }
        // Chains are small, so a tight tolerance is cheap; weights of one chain can span
        // decades, and the default 1e-8 gap would leave light slots centimetres off.
        let sol = prog.solve_precise(&control.budget(), CHAIN_TOLERANCE);
        match sol.status {
            ConicStatus::Solved { .. } if sol.x.iter().all(|v| v.is_finite()) => {
                Some(Some((0..len).map(|i| [sol.x[x(i)], sol.x[y(i)]]).collect()))
            }
            ConicStatus::Infeasible => Some(None),
            _ => None,
        }
    }
}

/// Euclidean projection of `z` onto the intersection of at most two discs, in closed form;
/// `None` if the intersection is empty (or more than two discs are given). The minimiser is `z` itself, the clip onto one disc if
/// that lies in the other, or else the boundary intersection point nearer to `z`.
pub fn project_two_discs(z: Point2, discs: &[(Point2, f64)]) -> Option<Point2> {
    let inside = |p: Point2, (c, r): (Point2, f64)| dist(p, c) <= r * (1.0 + 1e-12) + 1e-12;
    let clip = |p: Point2, (c, r): (Point2, f64)| -> Point2 {
        let d = dist(p, c);
        if d <= r {
            p
        } else {
            let f = r / d;
            [c[0] + (p[0] - c[0]) * f, c[1] + (p[1] - c[1]) * f]
        }
    };
    if discs.iter().any(|d| d.1 < 0.0) {
        return None;
    }
    match *discs {
        [] => Some(z),
        [a] => Some(clip(z, a)),
        [a, b] => {
            if inside(z, a) && inside(z, b) {
                return Some(z);
            }
            let pa = clip(z, a);
            if inside(pa, b) {
                return Some(pa);
            }
            let pb = clip(z, b);
            if inside(pb, a) {
                return Some(pb);
            }
            // Both constraints active: the two circles' intersection points.
            let ((c1, r1), (c2, r2)) = (a, b);
            let d = dist(c1, c2);
            if d > r1 + r2 || d == 0.0 {
                return None; // disjoint (or concentric, where a clip would have succeeded)
            }
            let u = [(c2[0] - c1[0]) / d, (c2[1] - c1[1]) / d];
            let along = (r1 * r1 - r2 * r2 + d * d) / (2.0 * d);
            let h = (r1 * r1 - along * along).max(0.0).sqrt();
            let base = [c1[0] + along * u[0], c1[1] + along * u[1]];
            let p1 = [base[0] - h * u[1], base[1] + h * u[0]];
            let p2 = [base[0] + h * u[1], base[1] - h * u[0]];
            Some(if dist(p1, z) <= dist(p2, z) { p1 } else { p2 })
        }
        _ => None,
    }
}

/// `log2(1 + γ_min)`, bps/Hz.
pub fn required_rate(sys: &System) -> f64 {
    sys.min_echo_snr.ln_1p() / std::f64::consts::LN_2
}
