//! `joint`: ascent on the reduced problem of MODEL.md fact 5.
//!
//! With exact beams (fact 3) the problem is `max (1/S) Σ_s [F_s(q_s)]⁺` over the convex set
//! `C` of [`FeasibleRegion`], where `F_s(q)` is slot `s`'s optimal secrecy value with the UAV at
//! `q`. One step is a proximal-gradient step
//!
//! ```text
//!   q⁺ = argmax_{q ∈ C}  gᵀ(q − q₀) − (L/2)||q − q₀||²  =  Proj_C(q₀ + g/L)
//! ```
//!
//! (one SOCP), with `g` the central-difference gradient and backtracking on `L` until the
//! sufficient-ascent test `J(q⁺) ≥ J(q₀) + gᵀ(q⁺−q₀) − (L/2)||q⁺−q₀||²` holds. Since the model
//! is 0 at `q₀ ∈ C`, an accepted step never lowers `J`. `F_s` is multimodal in position
//! (narrow beams have nulls), so several starts are stepped in lockstep and the best is kept.

use crate::channel::{CVec, ChannelField};
use crate::model::Point2;

use super::beam::{arc_beam, arc_optimum, mrt_optimum, ArcGeometry, ArcOptimum, BeamCoefficients};
use super::region::FeasibleRegion;
use super::{drive, Ascent, Control, IterationRecord, Observer, Solution, Status, StepOutcome};

/// Which per-slot beam rule defines `F_s`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BeamRule {
    /// Fact 3: the secrecy-optimal beam.
    Exact,
    /// Sensing-constrained maximum ratio (the `mrt` baseline).
    MaxRatio,
}

/// The arc invariants and coefficients of slot `s` at `q`, from [`ChannelField::gains`]:
/// O(1) per point for LoS (a Dirichlet kernel), O(N) without allocation for Rician.
pub fn slot_arc(field: &ChannelField<'_>, s: usize, q: Point2) -> (ArcGeometry, BeamCoefficients) {
    let sys = field.sys;
    let g = field.gains(s, q);
    let rho2 = if g.he2 > 0.0 { g.cross.norm_sqr() / g.he2 } else { 0.0 };
    let geo = ArcGeometry { eve_gain_max: g.he2, rho_abs: rho2.sqrt(), nu: (g.hd2 - rho2).max(0.0).sqrt() };
    let a = sys.ref_gain * g.dist_device_m.powf(-sys.kappa) / sys.noise_device_w;
    let b = sys.ref_gain * g.dist_target_m.powf(-sys.kappa) / sys.noise_eve_w;
    let beta2 = sys.reflection_gain * sys.ref_gain * sys.ref_gain * g.dist_target_m.powf(-2.0 * sys.alpha);
    let c = sys.min_echo_snr * sys.noise_echo_w / (beta2 * g.hr2);
    (geo, BeamCoefficients { a, b, c, power_w: sys.power_w })
}

/// `F_s(q)` without `[·]⁺`; `None` where sensing cannot be met at `q`.
pub fn slot_value(field: &ChannelField<'_>, rule: BeamRule, s: usize, q: Point2) -> Option<f64> {
    let (g, k) = slot_arc(field, s, q);
    let opt = match rule {
        BeamRule::Exact => arc_optimum(&g, &k),
        BeamRule::MaxRatio => mrt_optimum(&g, &k),
    };
    match opt {
        ArcOptimum::Feasible { value_bps_hz, .. } => Some(value_bps_hz),
        ArcOptimum::Infeasible { .. } => None,
    }
}

/// Beams of `rule` along a trajectory; `None` if any slot is infeasible.
pub fn beams_for(field: &ChannelField<'_>, rule: BeamRule, traj: &[Point2]) -> Option<Vec<CVec>> {
    traj.iter()
        .enumerate()
        .map(|(s, &q)| {
            let ch = field.at(s, q);
            let g = ArcGeometry::new(&ch.h_d, &ch.h_e);
            let k = BeamCoefficients { a: ch.a, b: ch.b, c: ch.c, power_w: field.sys.power_w };
            let opt = match rule {
                BeamRule::Exact => arc_optimum(&g, &k),
                BeamRule::MaxRatio => mrt_optimum(&g, &k),
            };
            match opt {
                ArcOptimum::Feasible { tau, .. } => Some(arc_beam(&ch.h_d, &ch.h_e, tau, k.power_w)),
                ArcOptimum::Infeasible { .. } => None,
            }
        })
        .collect()
}

/// The reduced objective and its gradient.
pub struct Reduced<'f, 'a> {
    pub field: &'f ChannelField<'a>,
    pub rule: BeamRule,
}

impl Reduced<'_, '_> {
    /// Per-slot `F_s`, `None` if some slot is infeasible.
    pub fn values(&self, traj: &[Point2]) -> Option<Vec<f64>> {
        traj.iter().enumerate().map(|(s, &q)| slot_value(self.field, self.rule, s, q)).collect()
    }

    /// `J = (1/S) Σ [F_s]⁺`, `−∞` if infeasible.
    pub fn objective(&self, traj: &[Point2]) -> f64 {
        match self.values(traj) {
            Some(v) => v.iter().map(|x| x.max(0.0)).sum::<f64>() / v.len() as f64,
            None => f64::NEG_INFINITY,
        }
    }

    /// Central-difference gradient of `J` (a one-sided difference next to an infeasible point,
    /// zero where `F_s ≤ 0`).
    pub fn gradient(&self, traj: &[Point2], values: &[f64]) -> Vec<Point2> {
        let n = traj.len() as f64;
        let h = 1e-5 * self.field.sys.altitude_m.max(1.0);
        traj.iter()
            .enumerate()
            .map(|(s, &q)| {
                if s == 0 || values[s] <= 0.0 {
                    return [0.0, 0.0]; // q₁ is fixed; [·]⁺ is flat below zero
                }
                let mut g = [0.0; 2];
                for (k, gk) in g.iter_mut().enumerate() {
                    let mut qp = q;
                    let mut qm = q;
                    qp[k] += h;
                    qm[k] -= h;
                    let fp = slot_value(self.field, self.rule, s, qp);
                    let fm = slot_value(self.field, self.rule, s, qm);
                    *gk = match (fp, fm) {
                        (Some(p), Some(m)) => (p - m) / (2.0 * h),
                        (Some(p), None) => (p - values[s]) / h,
                        (None, Some(m)) => (values[s] - m) / h,
                        (None, None) => 0.0,
                    } / n;
                }
                g
            })
            .collect()
    }
}

/// One start's iterate.
struct Start {
    traj: Vec<Point2>,
    values: Vec<f64>,
    objective: f64,
    lipschitz: f64,
    done: bool,
}

/// Proximal-gradient ascent from several starts in lockstep.
pub struct JointAscent<'f, 'a> {
    reduced: Reduced<'f, 'a>,
    region: &'f FeasibleRegion,
    starts: Vec<Start>,
    tolerance: f64,
}

const MAX_BACKTRACKS: usize = 30;

impl<'f, 'a> JointAscent<'f, 'a> {
    pub fn new(
        field: &'f ChannelField<'a>,
        region: &'f FeasibleRegion,
        rule: BeamRule,
        starts: Vec<Vec<Point2>>,
        tolerance: f64,
    ) -> Self {
        let reduced = Reduced { field, rule };
        let d = field.sys.max_step_m;
        let starts = starts
            .into_iter()
            .filter_map(|traj| {
                let values = reduced.values(&traj)?;
                let objective = values.iter().map(|x| x.max(0.0)).sum::<f64>() / values.len() as f64;
                // First trial step: the largest gradient component moves about D/4.
                let g = reduced.gradient(&traj, &values);
                let gmax = g.iter().map(|p| p[0].hypot(p[1])).fold(0.0, f64::max);
                let lipschitz = if gmax > 0.0 { 4.0 * gmax / d } else { 1.0 };
                Some(Start { traj, values, objective, lipschitz, done: false })
            })
            .collect();
        JointAscent { reduced, region, starts, tolerance }
    }

    pub fn has_start(&self) -> bool {
        !self.starts.is_empty()
    }

    fn best(&self) -> &Start {
        self.starts
            .iter()
            .max_by(|a, b| a.objective.total_cmp(&b.objective))
            .expect("at least one start")
    }

    pub fn best_trajectory(&self) -> Vec<Point2> {
        self.best().traj.clone()
    }

    fn step_start(reduced: &Reduced<'_, '_>, region: &FeasibleRegion, st: &mut Start, tol: f64, control: &Control) {
        let g = reduced.gradient(&st.traj, &st.values);
        let mut lipschitz = st.lipschitz * 0.5;
        for _ in 0..MAX_BACKTRACKS {
            if control.cancelled() || control.out_of_time() {
                return;
            }
            let z: Vec<Point2> =
                st.traj.iter().zip(&g).map(|(q, gq)| [q[0] + gq[0] / lipschitz, q[1] + gq[1] / lipschitz]).collect();
            let Some(cand) = region.project(&z, control) else {
                lipschitz *= 2.0;
                continue;
            };
            let mut lin = 0.0;
            let mut sq = 0.0;
            for ((c, q), gq) in cand.iter().zip(&st.traj).zip(&g) {
                let dx = [c[0] - q[0], c[1] - q[1]];
                lin += gq[0] * dx[0] + gq[1] * dx[1];
                sq += dx[0] * dx[0] + dx[1] * dx[1];
            }
            if sq == 0.0 {
                st.done = true;
                return;
            }
            if let Some(values) = reduced.values(&cand) {
                let obj = values.iter().map(|x| x.max(0.0)).sum::<f64>() / values.len() as f64;
                if obj >= st.objective + lin - 0.5 * lipschitz * sq && obj >= st.objective {
                    let change = (obj - st.objective).abs() / st.objective.abs().max(1e-12);
                    st.traj = cand;
                    st.values = values;
                    st.objective = obj;
                    st.lipschitz = lipschitz;
                    st.done = change <= tol;
                    return;
                }
            }
            lipschitz *= 2.0;
        }
        st.done = true; // no ascent step at any step length: stationary for this method
    }
}

impl Ascent for JointAscent<'_, '_> {
    fn objective(&self) -> f64 {
        self.best().objective
    }

    fn step(&mut self, control: &Control) -> StepOutcome {
        let tol = self.tolerance;
        for st in self.starts.iter_mut().filter(|s| !s.done) {
            Self::step_start(&self.reduced, self.region, st, tol, control);
        }
        if self.starts.iter().all(|s| s.done) {
            StepOutcome::Stalled
        } else {
            StepOutcome::Moved
        }
    }

    fn converged(&self, _previous: f64, _current: f64, _tolerance: f64) -> bool {
        self.starts.iter().all(|s| s.done)
    }
}

/// Run `joint` (or `mrt` with [`BeamRule::MaxRatio`]) from the given feasible starts.
pub fn run_with_rule(
    field: &ChannelField<'_>,
    region: &FeasibleRegion,
    rule: BeamRule,
    starts: Vec<Vec<Point2>>,
    control: &Control,
    observer: &mut dyn Observer,
) -> (Status, Vec<IterationRecord>, Solution) {
    let sys = field.sys;
    let fallback = starts.first().cloned().unwrap_or_else(|| super::region::straight_line(sys));
    let mut method = JointAscent::new(field, region, rule, starts, sys.tolerance);
    let (status, history, traj) = if method.has_start() {
        let (status, history) = drive(&mut method, sys.max_iterations, sys.tolerance, control, observer);
        (status, history, method.best_trajectory())
    } else {
        (Status::Infeasible, Vec::new(), fallback)
    };
    let transmit = beams_for(field, rule, &traj)
        .unwrap_or_else(|| traj.iter().map(|_| CVec::zeros(sys.tx_antennas)).collect());
    (status, history, Solution { trajectory_m: traj, transmit })
}

/// `joint` with exact beams.
pub fn run(
    field: &ChannelField<'_>,
    region: &FeasibleRegion,
    starts: Vec<Vec<Point2>>,
    control: &Control,
    observer: &mut dyn Observer,
) -> (Status, Vec<IterationRecord>, Solution) {
    run_with_rule(field, region, BeamRule::Exact, starts, control, observer)
}
