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
//! (one SOCP), with `g` the slots' [`SlotProblem::value_gradient`] (central differences, or the
//! envelope theorem's where a value is a maximum over an inner variable: the stream's power,
//! the three-vector beam). `J` is a sum of per-slot terms, so `L`
//! is per slot (a diagonal metric, `Σ_s (L_s/2)||q_s − q₀_s||²`): each slot backtracks on its
//! own `L_s` until its sufficient-ascent test
//! `φ_s(q⁺_s) ≥ φ_s(q₀_s) + g_sᵀ(q⁺_s−q₀_s) − (L_s/2)||q⁺_s−q₀_s||²` holds. Summed, these give
//! `J(q⁺) ≥ J(q₀) + model(q⁺) ≥ J(q₀)` because the model is 0 at `q₀ ∈ C`: an accepted step
//! never lowers `J`. Per-slot steps matter: slots far from the device have gradients orders of
//! magnitude smaller than slots near it. `F_s` is multimodal in position
//! (narrow beams have nulls), so several starts are stepped in lockstep and the best is kept.

use crate::model::Point2;

use super::metrics::average_secrecy;
use super::region::FeasibleRegion;
use super::slot::SlotProblem;
use super::iterate::step_starts;
use super::{drive, Ascent, Control, IterationRecord, Observer, Solution, Status, StepOutcome};

/// The reduced objective and its gradient.
pub struct Reduced<'p> {
    pub problem: &'p dyn SlotProblem,
}

impl Reduced<'_> {
    /// Per-slot `F_s`, `None` if some slot is infeasible.
    pub fn values(&self, traj: &[Point2]) -> Option<Vec<f64>> {
        self.problem.values(traj)
    }

    /// `J = (1/S) Σ [F_s]⁺`, `−∞` if infeasible.
    pub fn objective(&self, traj: &[Point2]) -> f64 {
        match self.values(traj) {
            Some(v) => average_secrecy(&v),
            None => f64::NEG_INFINITY,
        }
    }

    /// Central-difference gradient of `J` (a one-sided difference next to an infeasible point,
    /// zero where `F_s ≤ 0`).
    pub fn gradient(&self, traj: &[Point2], values: &[f64]) -> Vec<Point2> {
        let n = traj.len() as f64;
        let h = difference_step_m(self.problem.field().sys);
        traj.iter()
            .enumerate()
            .map(|(s, &q)| {
                if s == 0 || values[s] <= 0.0 {
                    return [0.0, 0.0]; // q₁ is fixed; [·]⁺ is flat below zero
                }
                let g = self.problem.value_gradient(s, q, values[s], h);
                [g[0] / n, g[1] / n]
            })
            .collect()
    }
}

/// The step of the finite differences of `F_s`, m: small against the altitude, which sets the
/// scale on which the direction cosines (and so the beam gains) change.
pub fn difference_step_m(sys: &crate::model::System) -> f64 {
    1e-5 * sys.altitude_m.max(1.0)
}

/// Central-difference gradient of `f` at `q` (where `f(q) = value`) with step `h`; a one-sided
/// difference where one neighbour is infeasible, zero where both are.
pub fn central_difference(f: impl Fn(Point2) -> Option<f64>, q: Point2, value: f64, h: f64) -> Point2 {
    let mut g = [0.0; 2];
    for (k, gk) in g.iter_mut().enumerate() {
        let (mut qp, mut qm) = (q, q);
        qp[k] += h;
        qm[k] -= h;
        *gk = match (f(qp), f(qm)) {
            (Some(p), Some(m)) => (p - m) / (2.0 * h),
            (Some(p), None) => (p - value) / h,
            (None, Some(m)) => (value - m) / h,
            (None, None) => 0.0,
        };
    }
    g
}

/// One start's iterate.
struct Start {
    traj: Vec<Point2>,
    values: Vec<f64>,
    objective: f64,
    /// Per-slot curvature estimates `L_s`.
    lipschitz: Vec<f64>,
    done: bool,
    /// Consecutive accepted steps with a relative change below the tolerance.
    small_steps: usize,
    /// The objective's gain at each accepted step, bps/Hz.
    gains_bps_hz: Vec<f64>,
}

impl super::iterate::Start for Start {
    fn done(&self) -> bool {
        self.done
    }
}

/// Consecutive small steps that end a start.
const SMALL_STEPS_TO_STOP: usize = 2;

/// Proximal-gradient ascent from several starts in lockstep.
pub struct JointAscent<'p> {
    reduced: Reduced<'p>,
    region: &'p FeasibleRegion,
    starts: Vec<Start>,
    tolerance: f64,
    /// Outer iterations run so far, and the budget of them (`solver.max_iterations`).
    iterations: usize,
    max_iterations: usize,
    /// The starts' step, split over threads while it is long.
    stepping: super::RepeatedStep,
}

/// Iterations before a trailing start may be dropped (see [`JointAscent::drop_trailing_starts`]).
const DROP_AFTER_ITERATIONS: usize = 5;
/// Relative margin by which a start must trail the best one to be dropped.
const DROP_MARGIN: f64 = 0.03;

const MAX_BACKTRACKS: usize = 40;
/// Backtracking trials that require every slot's own sufficient-ascent test.
const STRICT_ATTEMPTS: usize = 3;

impl<'p> JointAscent<'p> {
    pub fn new(problem: &'p dyn SlotProblem, region: &'p FeasibleRegion, starts: Vec<Vec<Point2>>, tolerance: f64) -> Self {
        let reduced = Reduced { problem };
        let d = problem.field().sys.max_step_m;
        let starts = starts
            .into_iter()
            .filter_map(|traj| {
                let values = reduced.values(&traj)?;
                let objective = average_secrecy(&values);
                // First trial step: the largest gradient component moves about D/4.
                let g = reduced.gradient(&traj, &values);
                let gmax = g.iter().map(|p| p[0].hypot(p[1])).fold(0.0, f64::max);
                let lipschitz = vec![if gmax > 0.0 { 4.0 * gmax / d } else { 1.0 }; traj.len()];
                Some(Start { traj, values, objective, lipschitz, done: false, small_steps: 0, gains_bps_hz: Vec::new() })
            })
            .collect();
        let max_iterations = problem.field().sys.max_iterations;
        JointAscent { reduced, region, starts, tolerance, iterations: 0, max_iterations, stepping: super::RepeatedStep::default() }
    }

    /// Stop stepping starts that trail the best one by a clear margin: after
    /// [`DROP_AFTER_ITERATIONS`] iterations, a start whose objective is below
    /// `(1 − DROP_MARGIN)·best` is marked done. Each start ascends monotonically, but a start that
    /// far behind has, in every case measured (LoS and Rician presets, S up to 1000, Nt up to
    /// 64), ended below the leader; stepping it to the end doubled the cost of `joint`.
    ///
    /// Once the leader has converged, a start behind it also stops when the iterations left
    /// (`iterations_left`), each gaining at most the largest gain of its last
    /// [`DROP_AFTER_ITERATIONS`] steps, cannot take it to the leader's objective: an ascent whose
    /// steps do not grow cannot pass the leader within the budget, so the result is the one
    /// stepping it to the end would give. On the Rician preset under a CRB limit of 0.09437° the
    /// straight line's start trailed by 0.5% and crept for 37 iterations after the hover start
    /// had converged at iteration 17.
    fn drop_trailing_starts(starts: &mut [Start], iterations: usize, iterations_left: usize) {
        if iterations < DROP_AFTER_ITERATIONS || starts.len() < 2 {
            return;
        }
        let leader = starts.iter().max_by(|a, b| a.objective.total_cmp(&b.objective)).expect("at least two starts");
        let (best, leader_done) = (leader.objective, leader.done);
        let cut = best - DROP_MARGIN * best.abs();
        for st in starts.iter_mut() {
            if st.objective < cut {
                st.done = true;
            }
            let recent = &st.gains_bps_hz[st.gains_bps_hz.len().saturating_sub(DROP_AFTER_ITERATIONS)..];
            let pace = recent.iter().copied().fold(0.0, f64::max);
            if leader_done && st.objective < best && pace * (iterations_left as f64) < best - st.objective {
                st.done = true;
            }
        }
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

    fn step_start(reduced: &Reduced<'_>, region: &FeasibleRegion, st: &mut Start, tol: f64, control: &Control) {
        let n = st.traj.len() as f64;
        let g = reduced.gradient(&st.traj, &st.values);
        let mut lipschitz: Vec<f64> = st.lipschitz.iter().map(|l| l * 0.5).collect();
        let phi = |v: f64| v.max(0.0) / n;
        let mut tried: Vec<(Point2, Option<f64>)> = Vec::new();
        for attempt in 0..MAX_BACKTRACKS {
            if control.cancelled() || control.out_of_time() {
                return;
            }
            let z: Vec<Point2> = st
                .traj
                .iter()
                .zip(&g)
                .zip(&lipschitz)
                .map(|((q, gq), l)| [q[0] + gq[0] / l, q[1] + gq[1] / l])
                .collect();
            let metrics: Vec<[f64; 3]> = lipschitz.iter().map(|&l| [l, 0.0, l]).collect();
            let Some(cand) = region.project_metric(&z, &metrics, control) else {
                lipschitz.iter_mut().for_each(|l| *l *= 2.0);
                continue;
            };
            let moved: f64 = cand.iter().zip(&st.traj).map(|(c, q)| (c[0] - q[0]).hypot(c[1] - q[1])).sum();
            if moved == 0.0 {
                st.done = true;
                return;
            }
            // Only slots whose candidate moved since the last trial (or from the iterate) need a
            // new beam evaluation: between trials only the failed slots' L_s change.
            let values: Vec<Option<f64>> = cand
                .iter()
                .enumerate()
                .map(|(s, &q)| {
                    if q == st.traj[s] {
                        Some(st.values[s])
                    } else if tried.get(s).is_some_and(|&(p, _)| p == q) {
                        tried[s].1
                    } else {
                        reduced.problem.value(s, q)
                    }
                })
                .collect();
            tried = cand.iter().copied().zip(values.iter().copied()).collect();
            // Monotonicity needs only the summed test. The first few trials also ask every slot
            // to pass its own test (that is what keeps each L_s honest); after that the summed
            // test suffices, so one kinked slot cannot force dozens of re-solves at large S.
            let mut failed = vec![false; cand.len()];
            let mut total_model = 0.0;
            let mut feasible = true;
            for s in 0..cand.len() {
                let dx = [cand[s][0] - st.traj[s][0], cand[s][1] - st.traj[s][1]];
                let model = g[s][0] * dx[0] + g[s][1] * dx[1] - 0.5 * lipschitz[s] * (dx[0] * dx[0] + dx[1] * dx[1]);
                total_model += model;
                match values[s] {
                    Some(v) => failed[s] = phi(v) < phi(st.values[s]) + model,
                    None => {
                        failed[s] = true;
                        feasible = false;
                    }
                }
            }
            if feasible {
                let values: Vec<f64> = values.into_iter().map(|v| v.expect("feasible")).collect();
                let obj = average_secrecy(&values);
                let strict = attempt < STRICT_ATTEMPTS;
                let slots_ok = !strict || !failed.iter().any(|&f| f);
                if slots_ok && obj >= st.objective && total_model >= 0.0 {
                    let change = (obj - st.objective).abs() / st.objective.abs().max(1e-12);
                    for (l, f) in lipschitz.iter_mut().zip(&failed) {
                        if *f {
                            *l *= 2.0;
                        }
                    }
                    st.gains_bps_hz.push(obj - st.objective);
                    st.traj = cand;
                    st.values = values;
                    st.objective = obj;
                    st.lipschitz = lipschitz;
                    // One tiny step can be a backtracking artefact (a kinked slot forced small
                    // steps everywhere); stop only after SMALL_STEPS_TO_STOP in a row.
                    st.small_steps = if change <= tol { st.small_steps + 1 } else { 0 };
                    st.done = st.small_steps >= SMALL_STEPS_TO_STOP;
                    return;
                }
            }
            for (l, f) in lipschitz.iter_mut().zip(&failed) {
                if *f {
                    *l *= 2.0;
                }
            }
        }
        st.done = true; // no ascent step at any step length: stationary for this method
    }
}

impl Ascent for JointAscent<'_> {
    fn objective(&self) -> f64 {
        self.best().objective
    }

    fn step(&mut self, control: &Control) -> StepOutcome {
        let tol = self.tolerance;
        let (reduced, region) = (&self.reduced, self.region);
        self.iterations += 1;
        let iterations = self.iterations;
        // Starts are independent: step them side by side when that pays.
        let step = |st: &mut Start| Self::step_start(reduced, region, st, tol, control);
        let iterations_left = self.max_iterations.saturating_sub(iterations);
        step_starts(&mut self.starts, &mut self.stepping, control.threads, step, |starts| Self::drop_trailing_starts(starts, iterations, iterations_left))
    }

    fn converged(&self, _previous: f64, _current: f64, _tolerance: f64) -> bool {
        self.starts.iter().all(|s| s.done)
    }
}

/// Run `joint` (or `mrt`, whose problem has the maximum-ratio rule) from the given feasible
/// starts.
pub fn run(
    problem: &dyn SlotProblem,
    region: &FeasibleRegion,
    starts: Vec<Vec<Point2>>,
    control: &Control,
    observer: &mut dyn Observer,
) -> (Status, Vec<IterationRecord>, Solution) {
    let sys = problem.field().sys;
    let fallback = starts.first().cloned().unwrap_or_else(|| super::region::straight_line(sys));
    let mut method = JointAscent::new(problem, region, starts, sys.tolerance);
    let (status, history, traj) = if method.has_start() {
        let (status, history) = drive(&mut method, sys.max_iterations, sys.tolerance, control, observer);
        (status, history, method.best_trajectory())
    } else {
        (Status::Infeasible, Vec::new(), fallback)
    };
    let transmit = problem.transmissions(&traj).unwrap_or_else(|| super::zero_transmissions(sys, traj.len()));
    (status, history, Solution { trajectory_m: traj, transmit })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn start(objective: f64, gains_bps_hz: Vec<f64>, done: bool) -> Start {
        Start { traj: Vec::new(), values: Vec::new(), objective, lipschitz: Vec::new(), done, small_steps: 0, gains_bps_hz }
    }

    /// A start behind a converged leader stops once its recent pace cannot close the gap in the
    /// iterations left, and only then: not while the leader still moves, not when the pace could
    /// close it, and a start ahead of the leader's objective is never the one stopped.
    #[test]
    fn a_trailing_start_stops_when_its_pace_cannot_reach_the_converged_leader() {
        let crawl = vec![0.5, 0.1, 1e-3, 1e-3, 1e-3, 1e-3, 1e-3];
        // Gap 0.1 bps/Hz, 50 iterations left at 1e-3: 0.05 < 0.1.
        let mut starts = [start(18.3, crawl.clone(), false), start(18.4, vec![0.1], true)];
        JointAscent::drop_trailing_starts(&mut starts, 20, 50);
        assert!(starts[0].done, "the crawling start should stop");
        // 200 iterations left at 1e-3 could close 0.1: it goes on.
        let mut starts = [start(18.3, crawl.clone(), false), start(18.4, vec![0.1], true)];
        JointAscent::drop_trailing_starts(&mut starts, 20, 200);
        assert!(!starts[0].done, "a pace that can close the gap must not stop it");
        // A gain of 0.1 among the last five steps: 50 of them could close it.
        let mut recent = crawl.clone();
        recent[4] = 0.1;
        let mut starts = [start(18.3, recent, false), start(18.4, vec![0.1], true)];
        JointAscent::drop_trailing_starts(&mut starts, 20, 50);
        assert!(!starts[0].done, "the largest recent gain sets the pace");
        // The leader still moving: the trailing start goes on.
        let mut starts = [start(18.3, crawl.clone(), false), start(18.4, vec![0.1], false)];
        JointAscent::drop_trailing_starts(&mut starts, 20, 50);
        assert!(!starts[0].done && !starts[1].done, "no start stops while the leader moves");
        // Before DROP_AFTER_ITERATIONS nothing stops.
        let mut starts = [start(18.3, crawl, false), start(18.4, vec![0.1], true)];
        JointAscent::drop_trailing_starts(&mut starts, DROP_AFTER_ITERATIONS - 1, 50);
        assert!(!starts[0].done);
    }
}
