//! The entry point: a validated scenario in, a result out. The per-slot problem (nominal,
//! robust, with a sensing stream) is chosen here, once per solve.

use crate::channel::{CVec, ChannelField};
use crate::model::{Objective, Point2, Scenario, System};

use super::report::{finish, finish_devices, nominal_devices_result, nominal_result};
use super::slot::{self, BeamRule, SlotProblem, Transmission};
use super::{ao, ao_multi, baselines, bound, joint, metrics, multi, region};
use super::{Control, Infeasibility, IterationRecord, NoObserver, Observer, ReportOptions, Solution, SolveResult, Status, TransmitBeamformers};

/// Solve a validated scenario.
pub fn solve(
    scenario: &Scenario,
    control: &Control,
    observer: &mut dyn Observer,
    options: ReportOptions,
) -> SolveResult {
    let sys = System::new(scenario);
    if sys.device_count() > 1 {
        return solve_devices(&sys, control, observer, options);
    }
    let field = ChannelField::new(&sys);
    if !sys.multi_device {
        return solve_system(&field, control, observer, options);
    }
    // One device written as `devices`: the one-device solve (MODEL.md §8 reduces to §1–7
    // exactly), reported in the multi-device shape with the objective scaled by its weight.
    let scale = objective_scale(&sys);
    let mut scaled = |r: &IterationRecord| observer.on_iteration(&IterationRecord { objective_bps_hz: r.objective_bps_hz * scale, ..*r });
    let r = solve_system(&field, control, &mut scaled, options);
    as_devices(r, &sys)
}

/// With one device of weight `w`: `max_min` reports `R̄/w`, `weighted_sum` `w·R̄`.
fn objective_scale(sys: &System) -> f64 {
    let w = sys.devices[0].weight;
    match sys.objective {
        Objective::MaxMin => 1.0 / w,
        Objective::WeightedSum => w,
    }
}

/// A one-device result in the shape of MODEL.md §8 (`schedule`, per-sub-slot beams,
/// `per_device`), for a scenario that used `devices` with one entry.
fn as_devices(mut r: SolveResult, sys: &System) -> SolveResult {
    let scale = objective_scale(sys);
    let slots = r.trajectory_m.len();
    r.objective = Some(sys.objective);
    r.schedule = Some(vec![vec![1.0]; slots]);
    if let TransmitBeamformers::PerSlot(beams) = r.transmit_beamformers {
        r.transmit_beamformers = TransmitBeamformers::PerSubSlot(beams.into_iter().map(|w| vec![w]).collect());
    }
    let m = &mut r.metrics;
    m.per_device = Some(vec![metrics::DeviceMetrics { avg_secrecy_rate_bps_hz: m.avg_secrecy_rate_bps_hz, per_slot: m.per_slot.clone() }]);
    m.per_slot = metrics::PerSlot {
        secrecy_rate_bps_hz: m.per_slot.secrecy_rate_bps_hz.clone(),
        sensing_rate_bps_hz: m.per_slot.sensing_rate_bps_hz.clone(),
        ..metrics::PerSlot::default()
    };
    m.min_device_secrecy_rate_bps_hz = Some(m.avg_secrecy_rate_bps_hz);
    m.objective_bps_hz = m.avg_secrecy_rate_bps_hz * scale;
    r.upper_bound_bps_hz = r.upper_bound_bps_hz.map(|u| u * scale);
    r.gap_bps_hz = r.upper_bound_bps_hz.map(|u| u - r.metrics.objective_bps_hz);
    if let Some(b) = r.bound.as_mut() {
        b.per_device_slot_bps_hz = Some(vec![b.per_slot_bps_hz.iter().map(|v| v.max(0.0)).collect()]);
        b.per_slot_bps_hz = b.per_slot_bps_hz.iter().map(|v| v.max(0.0) * scale).collect();
    }
    for c in r.convergence.iter_mut() {
        c.objective_bps_hz *= scale;
    }
    if let Some(ch) = r.channels.as_mut() {
        for c in ch.iter_mut() {
            c.h_d_devices = Some(vec![c.h_d.clone()]);
        }
    }
    r
}

/// Rounds of disc tightening before the start is declared infeasible.
const MAX_TIGHTENING_ROUNDS: usize = 8;
/// A slot whose projected point misses robust sensing gets a disc of this fraction of that
/// point's distance to the target.
const ROBUST_SHRINK: f64 = 0.7;

/// Why a solve has no start.
enum NoStart {
    Infeasible(Infeasibility),
    /// Out of time while looking for one: a failed projection then proves nothing.
    OutOfTime,
}

/// The feasible set and the projected straight line (the first start of every algorithm), or
/// why there is none. `single` decides where sensing can be met ([`slot::reach_problem`]).
fn feasible_start(single: &dyn SlotProblem, control: &Control) -> Result<(region::FeasibleRegion, Vec<Point2>), NoStart> {
    let field = single.field();
    // The start is a projection (closed form and small chains, one SOCP at worst), and it makes
    // even a result cancelled at once carry a feasible trajectory: a cancel waits for it.
    let control = &control.ignoring_cancel();
    let mut region = region::FeasibleRegion::new(field).map_err(NoStart::Infeasible)?;
    // With Rician fading the discs use gains frozen on the straight line; tighten any disc
    // whose projected point misses sensing under the true channel, and project again.
    let mut line = None;
    for _ in 0..MAX_TIGHTENING_ROUNDS {
        match region.project(&region::straight_line(field.sys), control) {
            Some(q) => {
                let changed = region.tighten(field, &q);
                line = Some(q);
                if !changed {
                    break;
                }
            }
            None => {
                line = None;
                break;
            }
        }
    }
    if !single.convex_feasibility() {
        // MODEL.md fact 10: robust sensing need not hold everywhere in the (convex) nominal
        // discs; shrink the disc of every slot that misses it toward the target and project
        // again (backtracking in the set, not in the objective).
        for _ in 0..MAX_TIGHTENING_ROUNDS {
            let Some(q) = line.clone() else { break };
            let missing: Vec<usize> = (0..q.len()).filter(|&s| single.value(s, q[s]).is_none()).collect();
            if missing.is_empty() {
                break;
            }
            for &s in &missing {
                region.shrink_toward_target(s, q[s], ROBUST_SHRINK);
            }
            line = region.project(&region::straight_line(field.sys), control);
        }
    }
    if let Some(q) = line.filter(|q| single.transmissions(q).is_some()) {
        return Ok((region, q));
    }
    // The projection and the diagnosis stop at the deadline, so their verdicts only count
    // before it.
    if control.out_of_time() {
        return Err(NoStart::OutOfTime);
    }
    let diagnosis = single.diagnose(&region, control);
    if control.out_of_time() {
        Err(NoStart::OutOfTime)
    } else {
        Err(NoStart::Infeasible(diagnosis))
    }
}

/// The beam rule of an algorithm: `mrt` maximises the device gain alone, every other the secrecy.
fn rule_of(algorithm: crate::model::Algorithm) -> BeamRule {
    if algorithm == crate::model::Algorithm::Mrt {
        BeamRule::MaxRatio
    } else {
        BeamRule::Exact
    }
}

/// Solve on an already built channel field (one device).
pub fn solve_system(
    field: &ChannelField<'_>,
    control: &Control,
    observer: &mut dyn Observer,
    options: ReportOptions,
) -> SolveResult {
    use crate::model::Algorithm;
    let sys = field.sys;
    // MODEL.md §9: with discs or eavesdroppers the global searches (the hover point, the bound
    // of fact 11) run on the nominal system, the ascent and every reported number on the robust.
    let nominal_sys = sys.robust.then(|| sys.nominal());
    let nominal_field = nominal_sys.as_ref().map(ChannelField::new);
    let plain = nominal_field.as_ref().unwrap_or(field);
    // The per-slot problem, chosen once: the design's (`exact`: the bound and the hover point
    // are the secrecy design's), the algorithm's (`mrt` has its own rule) and the one-stream
    // problem that decides where sensing can be met.
    let exact = slot::choose(field, plain, BeamRule::Exact);
    let own = (rule_of(sys.algorithm) != BeamRule::Exact).then(|| slot::choose(field, plain, rule_of(sys.algorithm)));
    let problem: &dyn SlotProblem = own.as_deref().unwrap_or(exact.as_ref());
    let single = slot::reach_problem(field, plain);
    let (region, line) = match feasible_start(single.as_ref(), control) {
        Ok(x) => x,
        Err(NoStart::Infeasible(inf)) => return unsolved_result(field, control, Status::Infeasible, Some(inf), options),
        Err(NoStart::OutOfTime) => return unsolved_result(field, control, Status::TimeLimit, None, options),
    };
    let needs_hover = matches!(sys.algorithm, Algorithm::Joint | Algorithm::Hover);
    let hover = if needs_hover { baselines::hover_trajectory(exact.nominal(), &region, &line, control) } else { None };
    // A hover path found at the estimates can miss robust sensing in transit: then it is no start.
    let hover = hover.filter(|h| exact.convex_feasibility() || exact.transmissions(h).is_some());

    let (status, history, solution) = match sys.algorithm {
        Algorithm::Joint => {
            let mut starts = vec![line.clone()];
            starts.extend(hover);
            joint::run(problem, &region, starts, control, observer)
        }
        Algorithm::Ao => ao::run(problem, &region, line.clone(), control, observer),
        Algorithm::Straight => {
            // No trajectory design: the raw line may miss sensing where a designed path would not.
            let straight = region::straight_line(sys);
            if single.transmissions(&straight).is_none() {
                let inf = region.diagnose_fixed(field, &straight);
                return unsolved_result(field, control, Status::Infeasible, Some(inf), options);
            }
            baselines::fixed(problem, straight, control, observer)
        }
        Algorithm::Hover => baselines::fixed(problem, hover.unwrap_or_else(|| line.clone()), control, observer),
        Algorithm::Mrt => joint::run(problem, &region, vec![line.clone()], control, observer),
    };
    let bound = if sys.upper_bound && status != Status::Cancelled {
        let found = if status == Status::Infeasible { &[][..] } else { &solution.trajectory_m[..] };
        bound::hover_bound_with_extra_seeds(exact.nominal(), &line, found, control)
    } else {
        None
    };
    finish(problem, control, status, history, solution, bound, options)
}

/// Several devices (MODEL.md §8): every algorithm with the schedule as one more block.
fn solve_devices(sys: &System, control: &Control, observer: &mut dyn Observer, options: ReportOptions) -> SolveResult {
    use crate::model::Algorithm;
    let systems: Vec<System> = (0..sys.device_count()).map(|k| sys.for_device(k)).collect();
    let fields: Vec<ChannelField<'_>> = systems.iter().map(ChannelField::new).collect();
    // MODEL.md §9, as with one device: the global searches (starts, the hover point, the bound
    // of fact 11) run on the nominal systems, the ascent and every reported number on the robust.
    let nominal_systems: Option<Vec<System>> = sys.robust.then(|| systems.iter().map(System::nominal).collect());
    let nominal_fields: Option<Vec<ChannelField<'_>>> = nominal_systems.as_ref().map(|v| v.iter().map(ChannelField::new).collect());
    let plain_fields: &[ChannelField<'_>] = nominal_fields.as_deref().unwrap_or(&fields);
    let problems = |rule: BeamRule| -> Vec<Box<dyn SlotProblem + '_>> { fields.iter().zip(plain_fields).map(|(f, p)| slot::choose(f, p, rule)).collect() };
    let (own, exact) = (problems(rule_of(sys.algorithm)), problems(BeamRule::Exact));
    let (dev, exact_dev) = (multi::Devices::of(&own), multi::Devices::of(&exact));
    let plain = dev.nominal();
    // A start found on the nominal systems can miss robust sensing: then it is no start.
    let robust_ok = |q: &Vec<Point2>| dev.problems[0].convex_feasibility() || dev.beams(q).is_some();
    let unsolved = |status: Status, inf: Option<Infeasibility>, traj: Vec<Point2>| {
        let mut r = nominal_devices_result(&exact_dev, control, status, Vec::new(), multi::infeasible_solution(&exact_dev, traj), None, options);
        r.infeasibility = inf;
        r
    };
    let single = slot::reach_problem(&fields[0], &plain_fields[0]);
    let (region, line) = match feasible_start(single.as_ref(), control) {
        Ok(x) => x,
        Err(NoStart::Infeasible(inf)) => return unsolved(Status::Infeasible, Some(inf), region::straight_line(sys)),
        Err(NoStart::OutOfTime) => return unsolved(Status::TimeLimit, None, region::straight_line(sys)),
    };
    let (status, history, solution) = match sys.algorithm {
        Algorithm::Joint => {
            let starts = multi::joint_starts(&plain, &region, &line, control).into_iter().map(|(_, q)| q).filter(robust_ok).collect();
            multi::run_ascent(&dev, &region, starts, control, observer)
        }
        Algorithm::Mrt => multi::run_ascent(&dev, &region, vec![line.clone()], control, observer),
        Algorithm::Ao => ao_multi::run(&dev, &region, line.clone(), control, observer),
        Algorithm::Straight => {
            let straight = region::straight_line(sys);
            if single.transmissions(&straight).is_none() {
                return unsolved(Status::Infeasible, Some(region.diagnose_fixed(&fields[0], &straight)), straight);
            }
            multi::fixed(&dev, straight, control, observer)
        }
        Algorithm::Hover => {
            let hover = multi::hover_trajectory(&plain, &region, &line, control).filter(robust_ok).unwrap_or_else(|| line.clone());
            multi::fixed(&dev, hover, control, observer)
        }
    };
    let bound = if sys.upper_bound && status != Status::Cancelled {
        let found = if status == Status::Infeasible { &[][..] } else { &solution.trajectory_m[..] };
        multi::bound(&exact_dev.nominal(), &line, found, control)
    } else {
        None
    };
    finish_devices(&dev, control, status, history, solution, bound, options)
}

/// Several devices: multi-device `joint` from each of its starts alone, each with the full
/// iteration budget of the scenario: `(start, objective of that run)`. `joint` itself runs
/// them in lockstep and keeps the best, so it should end at least as high as every entry
/// (tested; the reproduction reports where the tour beats the line). `None` with one device or
/// an infeasible scenario.
pub fn joint_starts_alone(scenario: &Scenario, control: &Control) -> Option<Vec<(&'static str, f64)>> {
    let sys = System::new(scenario);
    if sys.device_count() < 2 {
        return None;
    }
    multi::with_exact_devices(&sys, |dev| {
        let (region, line) = feasible_start(dev.problems[0], control).ok()?;
        let starts = multi::joint_starts(dev, &region, &line, control);
        Some(
            starts
                .into_iter()
                .map(|(label, q)| {
                    let (_, _, solution) = multi::run_ascent(dev, &region, vec![q], control, &mut NoObserver);
                    (label, solution.schedule.value)
                })
                .collect(),
        )
    })
}

/// Full power along the sensing vector in slot `s` at `q` (`√P·h_s/||h_s||`, `h_s = h_e` but
/// under a CRB limit with Rician channels): the beam an infeasible result reports, the one that
/// comes closest to sensing.
pub(crate) fn target_beam(field: &ChannelField<'_>, s: usize, q: Point2) -> CVec {
    let ch = field.at(s, q);
    let h_s = ch.h_s();
    let n = h_s.norm();
    if n > 0.0 {
        h_s * crate::channel::C64::from(field.sys.power_w.sqrt() / n)
    } else {
        h_s.clone()
    }
}

/// A result without a solution (infeasible, or stopped before a start was found): the straight
/// line with beams pointed at the target, so clients still get every field; the metrics show
/// how far sensing falls short.
fn unsolved_result(
    field: &ChannelField<'_>,
    control: &Control,
    status: Status,
    infeasibility: Option<Infeasibility>,
    options: ReportOptions,
) -> SolveResult {
    let trajectory_m = region::straight_line(field.sys);
    let transmit = trajectory_m.iter().enumerate().map(|(s, &q)| Transmission::beam(target_beam(field, s, q))).collect();
    let mut r = nominal_result(field, control, status, Vec::new(), Solution { trajectory_m, transmit }, None, options);
    r.infeasibility = infeasibility;
    r
}
