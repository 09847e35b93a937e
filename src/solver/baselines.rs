//! Baselines of MODEL.md §4: `straight` (no trajectory design, exact beams) and `hover` (fly at
//! full speed to the best hover point, hover, fly to the end). `mrt` (sensing-constrained
//! maximum-ratio beams, trajectory optimised) is `joint`'s ascent on the problem with the
//! maximum-ratio rule.

use crate::model::Point2;

use super::bound::{bounded_global_max, default_spacing, global_max_threads, mission_set};
use super::joint::Reduced;
use super::region::FeasibleRegion;
use super::slot::SlotProblem;
use super::{Control, IterationRecord, Observer, Solution, Status};

/// The problem's transmissions on a given trajectory; one "iteration" (the evaluation itself).
pub fn fixed(
    problem: &dyn SlotProblem,
    traj: Vec<Point2>,
    control: &Control,
    observer: &mut dyn Observer,
) -> (Status, Vec<IterationRecord>, Solution) {
    let sys = problem.field().sys;
    let reduced = Reduced { problem };
    let objective = reduced.objective(&traj);
    let (status, transmit) = match problem.transmissions(&traj) {
        Some(w) => (Status::Converged, w),
        None => (Status::Infeasible, super::zero_transmissions(sys, traj.len())),
    };
    let record = IterationRecord {
        iteration: 0,
        objective_bps_hz: if objective.is_finite() { objective } else { 0.0 },
        elapsed_ms: control.elapsed_ms(),
    };
    observer.on_iteration(&record);
    (status, vec![record], Solution { trajectory_m: traj, transmit })
}

/// Slots used to score a hover point when the nodes move (their average is maximised).
const HOVER_SCORE_SLOTS: usize = 16;

/// The best hover point: the maximiser of the slot value (static LoS: one function; otherwise
/// the average over a few evenly spaced slots, since Rician draws differ per slot) within reach
/// of both ends.
pub fn best_hover_point(problem: &dyn SlotProblem, seeds: &[Point2]) -> Option<Point2> {
    best_hover_point_threads(problem, seeds, 1)
}

/// [`best_hover_point`] with its grid on `threads` threads (same result for any count).
pub fn best_hover_point_threads(problem: &dyn SlotProblem, seeds: &[Point2], threads: usize) -> Option<Point2> {
    let field = problem.field();
    let sys = field.sys;
    let n = sys.slots;
    let one_function = sys.static_nodes && sys.model == crate::model::ChannelModel::Los;
    let score_slots: Vec<usize> = if one_function {
        vec![0] // static LoS: every slot has the same value function
    } else if n <= HOVER_SCORE_SLOTS {
        (0..n).collect()
    } else {
        (0..HOVER_SCORE_SLOTS).map(|i| i * (n - 1) / (HOVER_SCORE_SLOTS - 1)).collect()
    };
    let mid = score_slots[score_slots.len() / 2];
    let set = mission_set(field, mid);
    let average = |value: &dyn Fn(usize, Point2) -> Option<f64>, q: Point2| -> Option<f64> {
        let mut sum = 0.0;
        for &s in &score_slots {
            sum += value(s, q)?;
        }
        Some(sum / score_slots.len() as f64)
    };
    let f = |q: Point2| average(&|s, q| problem.value(s, q), q);
    // The envelope only bounds a single slot; for an average of moving slots it is not valid.
    let radius = |lb: f64| if score_slots.len() == 1 || sys.static_nodes { problem.envelope_radius(mid, lb) } else { f64::INFINITY };
    let mut seed_pts: Vec<Point2> = seeds.to_vec();
    seed_pts.push(sys.device_m[mid]);
    let budget = 200_000 / score_slots.len().max(1);
    let found = if problem.cheap_bound() || problem.prunes() {
        let upper = |q: Point2| average(&|s, q| problem.pruning_bound(s, q), q);
        bounded_global_max(&f, &upper, &set, &seed_pts, sys.device_m[mid], &radius, default_spacing(field), budget, threads)
    } else {
        global_max_threads(&f, &set, &seed_pts, sys.device_m[mid], &radius, default_spacing(field), budget, threads)
    };
    found.map(|r| r.point)
}

/// Fly at full speed from the start toward `p`, stay, and leave just in time to reach the end.
pub fn hover_path(sys: &crate::model::System, p: Point2) -> Vec<Point2> {
    let n = sys.slots;
    let d = sys.max_step_m;
    let toward = |from: Point2, steps: f64| -> Point2 {
        let (dx, dy) = (p[0] - from[0], p[1] - from[1]);
        let len = dx.hypot(dy);
        let t = if len > 0.0 { (steps * d / len).min(1.0) } else { 1.0 };
        [from[0] + t * dx, from[1] + t * dy]
    };
    (0..n)
        .map(|s| {
            let out = toward(sys.start_m, s as f64);
            let back = toward(sys.end_m, (n - s) as f64);
            if out != p {
                out
            } else {
                back
            }
        })
        .collect()
}

/// The `hover` trajectory, projected onto the feasible set so that sensing holds in transit.
/// `line` is the projected straight line (feasible; seeds the hover-point search).
pub fn hover_trajectory(
    problem: &dyn SlotProblem,
    region: &FeasibleRegion,
    line: &[Point2],
    control: &Control,
) -> Option<Vec<Point2>> {
    let sys = problem.field().sys;
    let p = best_hover_point_threads(problem, line, control.threads)?;
    region.project(&hover_path(sys, p), control)
}
