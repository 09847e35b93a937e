//! Several devices (MODEL.md §8): the TDMA schedule as one more block beside the trajectory.
//!
//! Device `k`'s channels are a [`ChannelField`] of their own (the system re-targeted with
//! [`System::for_device`]); the UT and the feasible set are shared, since sensing and its discs
//! depend on the target alone. For a trajectory `q`, `F[k][s] = [F_{k,s}(q_s)]⁺` is fact 3's
//! value of device `k` (or the MRT value for `mrt`), and the objective is fact 7's optimum over
//! schedules, `V(q)`.
//!
//! `joint` ([`MultiAscent`]) is a projected-gradient ascent on `V` itself. Its gradient is the
//! LP's Lagrangian's (envelope theorem, where the LP's solution is unique):
//!
//! ```text
//!   ∇_{q_s} V = Σ_k λ_k c[k][s] ∇F_{k,s}(q_s),   c[k][s] = a[s][k]/(w_k S)  (max_min)
//! ```
//!
//! with `(a, λ)` the schedule and dual point of fact 7 (`weighted_sum`: `c = w_k a[s][k]/S`,
//! `λ = 1`). A step is accepted only if it does not lower a true objective value: that of the best
//! schedule that re-optimises the *contested* slots (those the LP shares between devices) and
//! keeps the others, a small LP (`schedule::restricted_max_min`). So the schedule moves with the
//! trajectory, as `V` does. The fixed-schedule minorant `min_k ℓ_k` of fact 7, which an earlier
//! version climbed, has every device active at each LP optimum; where the UAV's speed limits
//! bind its ascent vanished while `V`'s did not, and `joint` stopped short (issue 18).
//!
//! Starts: the projected line, tours through the devices' best points ([`tours`]; fitted to the
//! mission and screened over every visiting order where it is too short to fly them) and the
//! best hover point for the objective; they ascend in lockstep and the best is kept, as with one
//! device.

use crate::channel::ChannelField;
use crate::model::{Objective, Point2, System};

use super::baselines::hover_path;
use super::bound::{bounded_global_max, default_spacing, global_max_threads, hover_bound_with_extra_seeds, mission_set, DiscSet};
use super::joint::{central_difference, difference_step_m};
use super::slot::{SlotProblem, Transmission};
use super::region::FeasibleRegion;
use super::schedule::{self, Schedule};
use super::iterate::step_starts;
use super::{drive, Ascent, Control, IterationRecord, Observer, Status, StepOutcome};

/// The devices of one scenario, each with the per-slot problem of its own channels.
pub struct Devices<'p> {
    pub problems: Vec<&'p dyn SlotProblem>,
    pub weights: Vec<f64>,
    pub objective: Objective,
}

/// A multi-device solution: trajectory, schedule and one beam per (slot, device).
#[derive(Debug, Clone)]
pub struct MultiSolution {
    pub trajectory_m: Vec<Point2>,
    pub schedule: Schedule,
    /// `transmit[s][k]`.
    pub transmit: Vec<Vec<Transmission>>,
}

impl<'p> Devices<'p> {
    pub fn new(problems: Vec<&'p dyn SlotProblem>) -> Self {
        let sys = problems[0].field().sys;
        let (weights, objective) = (sys.devices.iter().map(|d| d.weight).collect(), sys.objective);
        Devices { problems, weights, objective }
    }

    /// The devices of owned problems, in their order.
    pub fn of(problems: &'p [Box<dyn SlotProblem + 'p>]) -> Self {
        Devices::new(problems.iter().map(|b| b.as_ref()).collect())
    }

    /// The same devices at the estimates alone (each problem's [`SlotProblem::nominal`]).
    pub fn nominal(&self) -> Devices<'p> {
        Devices { problems: self.problems.iter().map(|p| p.nominal()).collect(), weights: self.weights.clone(), objective: self.objective }
    }

    pub fn count(&self) -> usize {
        self.problems.len()
    }

    /// Device `k`'s channels.
    pub fn field(&self, k: usize) -> &'p ChannelField<'p> {
        let problem: &'p dyn SlotProblem = self.problems[k];
        problem.field()
    }

    pub fn sys(&self) -> &System {
        self.field(0).sys
    }

    /// `[F_{k,s}(q)]⁺`, `None` where sensing cannot be met at `q` (the same for every device).
    pub fn value(&self, k: usize, s: usize, q: Point2) -> Option<f64> {
        self.problems[k].value(s, q).map(|v| v.max(0.0))
    }

    /// `F[k][s]` along a trajectory, `None` if some slot is infeasible.
    pub fn values(&self, traj: &[Point2]) -> Option<Vec<Vec<f64>>> {
        (0..self.count()).map(|k| traj.iter().enumerate().map(|(s, &q)| self.value(k, s, q)).collect()).collect()
    }

    pub fn schedule(&self, values: &[Vec<f64>], control: &Control) -> Schedule {
        schedule::optimal(self.objective, &self.weights, values, &control.budget())
    }

    /// The objective of fixed fractions on values (entries with `a = 0` are not read).
    fn fixed_value(&self, values: &[Vec<f64>], fractions: &[Vec<f64>]) -> f64 {
        schedule::objective_value(self.objective, &self.weights, &schedule::device_rates(values, fractions))
    }

    /// Transmissions of every (slot, device) along a trajectory.
    pub fn beams(&self, traj: &[Point2]) -> Option<Vec<Vec<Transmission>>> {
        let per_device: Vec<Vec<Transmission>> = self.problems.iter().map(|p| p.transmissions(traj)).collect::<Option<_>>()?;
        Some((0..traj.len()).map(|s| per_device.iter().map(|w| w[s].clone()).collect()).collect())
    }

    /// The components of the fixed-schedule minorant: device groups and `c[k][s]`.
    fn components(&self, fractions: &[Vec<f64>]) -> (Vec<Vec<usize>>, Vec<Vec<f64>>) {
        let k_count = self.count();
        let inv_s = 1.0 / fractions.len().max(1) as f64;
        let coef: Vec<Vec<f64>> = (0..k_count)
            .map(|k| {
                fractions
                    .iter()
                    .map(|a| match self.objective {
                        Objective::MaxMin => a[k] * inv_s / self.weights[k],
                        Objective::WeightedSum => a[k] * inv_s * self.weights[k],
                    })
                    .collect()
            })
            .collect();
        let groups = match self.objective {
            Objective::MaxMin => (0..k_count).map(|k| vec![k]).collect(),
            Objective::WeightedSum => vec![(0..k_count).collect()],
        };
        (groups, coef)
    }

    /// Central-difference gradient of `F_{k,s}` at `q` (zero at `q₁`, which is fixed, and where
    /// the clipped value is zero).
    fn gradient(&self, k: usize, s: usize, q: Point2, value: f64) -> Point2 {
        if s == 0 || value <= 0.0 {
            return [0.0, 0.0];
        }
        central_difference(|p| self.value(k, s, p), q, value, difference_step_m(self.sys()))
    }
}

/// One start's iterate.
struct Start {
    traj: Vec<Point2>,
    values: Vec<Vec<f64>>,
    schedule: Schedule,
    /// `V` of this iterate: the schedule's value.
    objective: f64,
    /// The slots whose fractions move with the trajectory between schedule LPs (see
    /// [`contested_slots`]).
    free: Vec<usize>,
    lipschitz: Vec<f64>,
    done: bool,
    small_steps: usize,
    /// Accepted steps since the schedule was last re-optimised.
    steps_since_schedule: usize,
}

const MAX_BACKTRACKS: usize = 40;
const STRICT_ATTEMPTS: usize = 3;
const SMALL_STEPS_TO_STOP: usize = 2;
/// Accepted steps between re-optimisations of the whole schedule (see `step_start`).
const SCHEDULE_EVERY: usize = 4;
/// A fraction above this (rows sum to 1) counts as a share of the slot.
const SHARED_FRACTION: f64 = 1e-6;
/// A backtracking trial whose model gain is below this fraction of `tolerance·|V|` cannot
/// show an ascent the stopping rule would count: the start is stationary at that resolution.
const NEGLIGIBLE_MODEL_GAIN: f64 = 1e-3;
/// Contested slots kept per device (see [`contested_slots`]).
const MAX_CONTESTED_PER_DEVICE: usize = 2;
/// The smallest `L_s` relative to the median slot's.
const MIN_RELATIVE_LIPSCHITZ: f64 = 1e-3;

/// The slots whose schedule moves with the trajectory in `max_min`: those the optimal schedule
/// shares between devices. A basic optimal schedule shares at most `K − 1` slots (the LP has
/// `K + S` rows), and for a small move of the trajectory the optimal basis keeps every other
/// slot whole, so re-optimising these rows alone follows `V` to first order. Empty for
/// `weighted_sum`, whose schedule is an argmax per slot.
///
/// An interior-point answer on a degenerate LP (ties: a hover, devices close together) shares
/// far more slots; then the `2K` most evenly shared are kept, so that a trial's LP stays small.
fn contested_slots(objective: Objective, fractions: &[Vec<f64>]) -> Vec<usize> {
    if objective == Objective::WeightedSum {
        return Vec::new();
    }
    let k_count = fractions.first().map_or(0, Vec::len);
    let share = |s: usize| 1.0 - fractions[s].iter().copied().fold(0.0, f64::max);
    let mut shared: Vec<usize> = (0..fractions.len()).filter(|&s| fractions[s].iter().filter(|&&a| a > SHARED_FRACTION).count() > 1).collect();
    let cap = MAX_CONTESTED_PER_DEVICE * k_count;
    if shared.len() > cap {
        shared.sort_by(|&a, &b| share(b).total_cmp(&share(a)).then(a.cmp(&b)));
        shared.truncate(cap);
        shared.sort_unstable();
    }
    shared
}

/// `joint` for several devices: projected-gradient ascent on `V` from several starts in
/// lockstep. Unlike one device, no trailing start is dropped: a start far behind after a few
/// iterations (the line, typically) was seen to end ahead of the tours.
///
/// A step climbs the *restricted value* `V_R(q)`: the best schedule that agrees with the
/// current one `a` outside the contested slots `R` ([`contested_slots`], chosen at the last
/// schedule LP). `m_a(q) ≤ V_R(q) ≤ V(q)`, with `V_R = V` where the LP was solved, and its
/// gradient there is `V`'s own (envelope theorem on the LP, where its solution is unique):
///
/// ```text
///   ∇_{q_s} V = Σ_k λ_k · a[s][k]/(w_k S) · ∇F_{k,s}(q_s)        (λ: the LP's dual point)
/// ```
///
/// for `max_min`, and `Σ_k w_k a[s][k]/S · ∇F_{k,s}` for `weighted_sum` (`R = ∅`). The fixed-
/// schedule minorant `m_a = min_k ℓ_k` of fact 7, which this used to climb, has all `K`
/// components active at every LP optimum. Where `joint` stopped on four far-apart devices with a
/// slow UAV (issue 18), the minorant's best feasible prox-linear gain was 1.1–38× below `V`'s
/// and the minorant fell along `∇V` while `V` rose. The direction the old step took was also
/// chosen without the speed limits, so after the projection it lowered even the minorant.
/// One step:
///
/// 1. the direction `g` above, with `(a, λ)` of the last restricted or full LP;
/// 2. the candidate `Proj_C(q₀ + g/L)` with per-slot `L_s`;
/// 3. backtracking on `L_s` until the Lagrangian `Σ_s Σ_k λ_k c[k][s] F_{k,s}` passes its
///    sufficient-ascent test (slots that fail their own raise their `L_s`) and
///    `V_R(candidate) ≥ V(q₀)`, `V_R` from the small LP of [`schedule::restricted_max_min`]
///    (`K·|R| + 1` variables): a step never lowers a true objective value;
/// 4. every [`SCHEDULE_EVERY`] steps, and before a start may stop, the whole schedule is
///    re-optimised (fact 7) and `R` re-chosen. A start stops only where a step from a freshly
///    optimised schedule, that is a step on `V` itself, gains less than the tolerance.
pub struct MultiAscent<'d, 'p> {
    devices: &'d Devices<'p>,
    region: &'d FeasibleRegion,
    starts: Vec<Start>,
    tolerance: f64,
    /// The starts' step, split over threads while it is long.
    stepping: super::RepeatedStep,
}

impl<'d, 'p> MultiAscent<'d, 'p> {
    pub fn new(devices: &'d Devices<'p>, region: &'d FeasibleRegion, starts: Vec<Vec<Point2>>, tolerance: f64, control: &Control) -> Self {
        let d = devices.sys().max_step_m;
        let starts: Vec<Start> = starts
            .into_iter()
            .enumerate()
            // Every start costs a schedule LP over K·S fractions: past the deadline only the
            // first is set up, so that a result still exists.
            .take_while(|(i, _)| *i == 0 || !(control.out_of_time() || control.cancelled()))
            .filter_map(|(_, traj)| {
                let values = devices.values(&traj)?;
                let schedule = devices.schedule(&values, control);
                let objective = schedule.value;
                let mut gmax: f64 = 0.0;
                let (_, coef) = devices.components(&schedule.fractions);
                for (k, row) in coef.iter().enumerate() {
                    for (s, &c) in row.iter().enumerate() {
                        if c > 0.0 {
                            let g = devices.gradient(k, s, traj[s], values[k][s]);
                            gmax = gmax.max(c * g[0].hypot(g[1]));
                        }
                    }
                }
                let lipschitz = vec![if gmax > 0.0 { 4.0 * gmax / d } else { 1.0 }; traj.len()];
                let free = contested_slots(devices.objective, &schedule.fractions);
                Some(Start { traj, values, schedule, objective, free, lipschitz, done: false, small_steps: 0, steps_since_schedule: 0 })
            })
            .collect();
        MultiAscent { devices, region, starts, tolerance, stepping: super::RepeatedStep::default() }
    }

    pub fn has_start(&self) -> bool {
        !self.starts.is_empty()
    }

    fn best(&self) -> &Start {
        self.starts.iter().max_by(|a, b| a.objective.total_cmp(&b.objective)).expect("at least one start")
    }

    /// The best start's trajectory and schedule.
    pub fn best_point(&self) -> (Vec<Point2>, Schedule) {
        let b = self.best();
        (b.traj.clone(), b.schedule.clone())
    }

    /// The schedule a trial is judged by: the fixed fractions where their value alone does not
    /// fall below the start's, else the best schedule of `values` restricted to the contested
    /// slots (or the fixed fractions where there are none, where the restricted LP's dual bound
    /// shows it cannot reach the start's value, or where the LP gives nothing better).
    fn restricted(dev: &Devices<'_>, st: &Start, values: &[Vec<f64>], control: &Control) -> Schedule {
        let fixed = Schedule { value: dev.fixed_value(values, &st.schedule.fractions), ..st.schedule.clone() };
        // The fixed schedule's value is a true value too; its dual point goes stale until the
        // next schedule LP, which every few steps refreshes it.
        if st.free.is_empty() || fixed.value >= st.objective {
            return fixed;
        }
        // The LP costs milliseconds at K = 16; most backtracking trials fail, and the dual bound
        // at the last LP's λ (tight to first order) rejects them first.
        if schedule::restricted_dual_bound(&dev.weights, values, &st.schedule.fractions, &st.free, &st.schedule.lambda) < st.objective {
            return fixed;
        }
        match schedule::restricted_max_min(&dev.weights, values, &st.schedule.fractions, &st.free, &control.budget()) {
            Some(r) if r.value >= fixed.value => r,
            _ => fixed,
        }
    }

    fn step_start(dev: &Devices<'_>, region: &FeasibleRegion, st: &mut Start, tol: f64, control: &Control) {
        let n = st.traj.len();
        let k_count = dev.count();
        let (_, coef) = dev.components(&st.schedule.fractions);
        // The multipliers of the Lagrangian whose gradient is V_R's: the LP's dual point for
        // `max_min`; `weighted_sum` is already the single sum.
        let multiplier: Vec<f64> = match dev.objective {
            Objective::MaxMin => st.schedule.lambda.clone(),
            Objective::WeightedSum => vec![1.0; k_count],
        };
        let mut is_free = vec![false; n];
        st.free.iter().for_each(|&s| is_free[s] = true);
        // Which values a trial needs: the scheduled (k, s), and every device in a free slot.
        let needed = |k: usize, s: usize| coef[k][s] > 0.0 || is_free[s];
        let mut dir: Vec<Point2> = vec![[0.0; 2]; n];
        let mut phi_old = vec![0.0; n];
        for k in 0..k_count {
            for s in 0..n {
                let c = multiplier[k] * coef[k][s];
                if c > 0.0 {
                    phi_old[s] += c * st.values[k][s];
                    let g = dev.gradient(k, s, st.traj[s], st.values[k][s]);
                    dir[s][0] += c * g[0];
                    dir[s][1] += c * g[1];
                }
            }
        }
        let mut lipschitz: Vec<f64> = st.lipschitz.iter().map(|l| l * 0.5).collect();
        // A slot without gradient (the fixed first one, a clipped value) never fails its test,
        // so its L_s would halve without end and its slot would become free to absorb every
        // speed limit in the projection: keep it within a factor of the others.
        let floor = {
            let mut sorted = lipschitz.clone();
            sorted.sort_by(f64::total_cmp);
            MIN_RELATIVE_LIPSCHITZ * sorted[n / 2]
        };
        lipschitz.iter_mut().for_each(|l| *l = l.max(floor));
        // Cache of the last trial: per slot the point and the needed devices' values there.
        let mut tried: Vec<Option<(Point2, Vec<Option<f64>>)>> = vec![None; n];
        for attempt in 0..MAX_BACKTRACKS {
            if control.cancelled() || control.out_of_time() {
                return;
            }
            let z: Vec<Point2> = (0..n).map(|s| [st.traj[s][0] + dir[s][0] / lipschitz[s], st.traj[s][1] + dir[s][1] / lipschitz[s]]).collect();
            let metrics: Vec<[f64; 3]> = lipschitz.iter().map(|&l| [l, 0.0, l]).collect();
            let Some(cand) = region.project_metric(&z, &metrics, control) else {
                lipschitz.iter_mut().for_each(|l| *l *= 2.0);
                continue;
            };
            let model: Vec<f64> = (0..n)
                .map(|s| {
                    let dx = [cand[s][0] - st.traj[s][0], cand[s][1] - st.traj[s][1]];
                    dir[s][0] * dx[0] + dir[s][1] * dx[1] - 0.5 * lipschitz[s] * (dx[0] * dx[0] + dx[1] * dx[1])
                })
                .collect();
            // The projection's model gain is ≥ 0 (q₀ ∈ C); once it is negligible no shorter
            // step can pass the stopping rule's threshold either.
            if model.iter().sum::<f64>() <= NEGLIGIBLE_MODEL_GAIN * tol * st.objective.abs().max(1e-12) {
                Self::finish_start(dev, st, control);
                return;
            }
            let mut cand_values: Vec<Vec<f64>> = vec![vec![0.0; n]; k_count];
            let mut feasible = true;
            let mut failed = vec![false; n];
            let mut gain_over_model = 0.0;
            for s in 0..n {
                let q = cand[s];
                let vals: Vec<Option<f64>> = if q == st.traj[s] {
                    (0..k_count).map(|k| Some(st.values[k][s])).collect()
                } else if let Some((_, v)) = tried[s].as_ref().filter(|(p, _)| *p == q) {
                    v.clone()
                } else {
                    (0..k_count).map(|k| if needed(k, s) { dev.value(k, s, q) } else { Some(0.0) }).collect()
                };
                tried[s] = Some((q, vals.clone()));
                let mut phi_new = 0.0;
                for k in 0..k_count {
                    if !needed(k, s) {
                        continue;
                    }
                    match vals[k] {
                        Some(v) => {
                            cand_values[k][s] = v;
                            phi_new += multiplier[k] * coef[k][s] * v;
                        }
                        None => feasible = false,
                    }
                }
                failed[s] = !feasible || phi_new < phi_old[s] + model[s];
                gain_over_model += phi_new - phi_old[s] - model[s];
            }
            // The sufficient-ascent test is on the Lagrangian's sum: a slot held at its own
            // optimum (a dwell) fails its test whenever the speed limits drag it along with its
            // neighbours, which no L_s of its own can prevent. Its failures still raise its L_s.
            let strict = attempt < STRICT_ATTEMPTS;
            let trial = (feasible && (!strict || gain_over_model >= 0.0)).then(|| Self::restricted(dev, st, &cand_values, control));
            if let Some(trial) = trial.filter(|t| t.value >= st.objective) {
                // Accepted: complete the values (the LP below reads every device).
                let mut full = cand_values;
                for k in 0..k_count {
                    for s in 0..n {
                        if !needed(k, s) {
                            match dev.value(k, s, cand[s]) {
                                Some(v) => full[k][s] = v,
                                None => {
                                    // Sensing is device-independent, so this cannot differ
                                    // from the needed devices; treat it as a failed trial.
                                    st.done = true;
                                    return;
                                }
                            }
                        }
                    }
                }
                let change_restricted = (trial.value - st.objective).abs() / st.objective.abs().max(1e-12);
                // The whole schedule LP is most of the cost of a step: re-solve it every few
                // steps, and when the start would stop, so that it never stops on a stale
                // schedule. In between the restricted schedule is the iterate's: a feasible
                // schedule, so its value is a true value, never lower than before.
                let would_stop = change_restricted <= tol && st.small_steps + 1 >= SMALL_STEPS_TO_STOP;
                let refresh = st.steps_since_schedule + 1 >= SCHEDULE_EVERY || would_stop;
                let schedule = match refresh.then(|| dev.schedule(&full, control)) {
                    Some(fresh) if fresh.value >= trial.value => fresh,
                    _ => trial,
                };
                if refresh {
                    st.free = contested_slots(dev.objective, &schedule.fractions);
                }
                st.steps_since_schedule = if refresh { 0 } else { st.steps_since_schedule + 1 };
                let change = (schedule.value - st.objective).abs() / st.objective.abs().max(1e-12);
                for (l, f) in lipschitz.iter_mut().zip(&failed) {
                    if *f {
                        *l *= 2.0;
                    }
                }
                st.traj = cand;
                st.values = full;
                st.objective = schedule.value;
                st.schedule = schedule;
                st.lipschitz = lipschitz;
                st.small_steps = if change <= tol { st.small_steps + 1 } else { 0 };
                st.done = st.small_steps >= SMALL_STEPS_TO_STOP;
                return;
            }
            if failed.iter().any(|&f| f) {
                for (l, f) in lipschitz.iter_mut().zip(&failed) {
                    if *f {
                        *l *= 2.0;
                    }
                }
            } else {
                // Every slot passed its own test but the objective fell: the coupling through
                // the schedule needs a shorter step everywhere.
                lipschitz.iter_mut().for_each(|l| *l *= 2.0);
            }
        }
        Self::finish_start(dev, st, control);
    }

    /// A start that found no ascent step. On a freshly optimised schedule that is a
    /// stationary point of `V` (to the tolerance): the start stops. On a stale one the schedule
    /// is re-optimised (fact 7, `R` re-chosen) and the start tries again from there.
    fn finish_start(dev: &Devices<'_>, st: &mut Start, control: &Control) {
        if st.steps_since_schedule == 0 {
            st.done = true;
            return;
        }
        let fresh = dev.schedule(&st.values, control);
        st.steps_since_schedule = 0;
        st.done = false;
        if fresh.value >= st.objective {
            st.objective = fresh.value;
            st.schedule = fresh;
        }
        st.free = contested_slots(dev.objective, &st.schedule.fractions);
    }
}

impl super::iterate::Start for Start {
    fn done(&self) -> bool {
        self.done
    }
}

impl Ascent for MultiAscent<'_, '_> {
    fn objective(&self) -> f64 {
        self.best().objective
    }

    fn step(&mut self, control: &Control) -> StepOutcome {
        let tol = self.tolerance;
        let (dev, region) = (self.devices, self.region);
        step_starts(&mut self.starts, &mut self.stepping, control.threads, |st| Self::step_start(dev, region, st, tol, control), |_| ())
    }

    fn converged(&self, _previous: f64, _current: f64, _tolerance: f64) -> bool {
        self.starts.iter().all(|s| s.done)
    }
}

/// Run the multi-device ascent from the given starts (infeasible starts are dropped).
pub fn run_ascent(
    dev: &Devices<'_>,
    region: &FeasibleRegion,
    starts: Vec<Vec<Point2>>,
    control: &Control,
    observer: &mut dyn Observer,
) -> (Status, Vec<IterationRecord>, MultiSolution) {
    let sys = dev.sys();
    let fallback = starts.first().cloned().unwrap_or_else(|| super::region::straight_line(sys));
    let mut method = MultiAscent::new(dev, region, starts, sys.tolerance, control);
    if !method.has_start() {
        return (Status::Infeasible, Vec::new(), placeholder(dev, fallback));
    }
    let (status, history) = drive(&mut method, sys.max_iterations, sys.tolerance, control, observer);
    let (traj, schedule) = method.best_point();
    let transmit = dev.beams(&traj).unwrap_or_else(|| zero_beams(sys, traj.len(), dev.count()));
    (status, history, MultiSolution { trajectory_m: traj, schedule, transmit })
}

fn zero_beams(sys: &System, slots: usize, k_count: usize) -> Vec<Vec<Transmission>> {
    vec![super::zero_transmissions(sys, k_count); slots]
}

/// A trajectory with the proportional schedule and zero beams, for results without a solution.
fn placeholder(dev: &Devices<'_>, traj: Vec<Point2>) -> MultiSolution {
    let fractions = schedule::proportional(&dev.weights, traj.len());
    let k_count = dev.count();
    MultiSolution {
        transmit: zero_beams(dev.sys(), traj.len(), k_count),
        schedule: Schedule { fractions, value: 0.0, lambda: vec![1.0 / k_count as f64; k_count] },
        trajectory_m: traj,
    }
}

/// A fixed trajectory with its optimal schedule and beams; one "iteration".
pub fn fixed(dev: &Devices<'_>, traj: Vec<Point2>, control: &Control, observer: &mut dyn Observer) -> (Status, Vec<IterationRecord>, MultiSolution) {
    let (status, solution) = match (dev.values(&traj), dev.beams(&traj)) {
        (Some(values), Some(transmit)) => {
            let schedule = dev.schedule(&values, control);
            (Status::Converged, MultiSolution { trajectory_m: traj, schedule, transmit })
        }
        _ => (Status::Infeasible, placeholder(dev, traj)),
    };
    let record = IterationRecord { iteration: 0, objective_bps_hz: solution.schedule.value, elapsed_ms: control.elapsed_ms() };
    observer.on_iteration(&record);
    (status, vec![record], solution)
}

/// Slots used to score a point when values differ per slot (Rician draws, moving nodes).
const SCORE_SLOTS: usize = 8;

fn score_slots(sys: &System) -> Vec<usize> {
    let n = sys.slots;
    let all_static = sys.target_static && sys.devices.iter().all(|d| d.is_static);
    if all_static && sys.model == crate::model::ChannelModel::Los {
        vec![0]
    } else if n <= SCORE_SLOTS {
        (0..n).collect()
    } else {
        (0..SCORE_SLOTS).map(|i| i * (n - 1) / (SCORE_SLOTS - 1)).collect()
    }
}

/// The set a hover point must lie in (the mid slot's [`mission_set`]) and that slot.
fn hover_set(dev: &Devices<'_>) -> (DiscSet, usize) {
    let mid = dev.sys().slots / 2;
    (mission_set(dev.field(0), mid), mid)
}

/// The objective of hovering at `q` in every slot with `F_k` the average over the score
/// slots: `max_min` has the closed form `1 / Σ_k (w_k / F_k)` (device `k` gets the share
/// `∝ w_k/F_k` of each slot), `weighted_sum` is `max_k w_k F_k`.
fn hover_value(dev: &Devices<'_>, slots: &[usize], q: Point2) -> Option<f64> {
    hover_value_of(dev, &|k, s, q| dev.value(k, s, q), slots, q)
}

/// [`hover_value`] with the devices' values given by `value(k, s, q)`: it rises with each, so
/// upper bounds of the values give an upper bound of it.
fn hover_value_of(dev: &Devices<'_>, value: &dyn Fn(usize, usize, Point2) -> Option<f64>, slots: &[usize], q: Point2) -> Option<f64> {
    let mut inv_sum = 0.0;
    let mut best: f64 = 0.0;
    for k in 0..dev.count() {
        let mut f = 0.0;
        for &s in slots {
            f += value(k, s, q)?;
        }
        f /= slots.len() as f64;
        match dev.objective {
            Objective::MaxMin => {
                if f <= 0.0 {
                    return Some(0.0);
                }
                inv_sum += dev.weights[k] / f;
            }
            Objective::WeightedSum => best = best.max(dev.weights[k] * f),
        }
    }
    Some(match dev.objective {
        Objective::MaxMin => 1.0 / inv_sum,
        Objective::WeightedSum => best,
    })
}

/// Grid points one hover or best-point search may use (shared by all devices and score slots).
const SEARCH_BUDGET: usize = 200_000;

/// The best single hover point for the objective (the `hover` baseline of §8).
pub fn best_hover_point(dev: &Devices<'_>, seeds: &[Point2], threads: usize) -> Option<Point2> {
    let sys = dev.sys();
    let slots = score_slots(sys);
    let (set, mid) = hover_set(dev);
    let mut seed_pts = seeds.to_vec();
    seed_pts.extend(sys.devices.iter().map(|d| d.position_m[mid]));
    let f = |q: Point2| hover_value(dev, &slots, q);
    let budget = SEARCH_BUDGET / (dev.count() * slots.len()).max(1);
    let centre = sys.devices[0].position_m[mid];
    let found = if dev.problems[0].cheap_bound() {
        let upper = |q: Point2| hover_value_of(dev, &|k, s, q| dev.problems[k].value_bound(s, q).map(|v| v.max(0.0)), &slots, q);
        bounded_global_max(&f, &upper, &set, &seed_pts, centre, &|_| f64::INFINITY, default_spacing(dev.field(0)), budget, threads)
    } else {
        global_max_threads(&f, &set, &seed_pts, centre, &|_| f64::INFINITY, default_spacing(dev.field(0)), budget, threads)
    };
    found.map(|r| r.point)
}

/// Each device's best point within the hover set (its value averaged over the score slots).
fn device_points(dev: &Devices<'_>, threads: usize) -> Vec<(Point2, f64)> {
    let sys = dev.sys();
    let slots = score_slots(sys);
    let (set, mid) = hover_set(dev);
    let budget = (SEARCH_BUDGET / (dev.count() * slots.len()).max(1)).max(2_000);
    (0..dev.count())
        .filter_map(|k| {
            let average = |value: &dyn Fn(usize, Point2) -> Option<f64>, q: Point2| -> Option<f64> {
                let mut sum = 0.0;
                for &s in &slots {
                    sum += value(s, q)?;
                }
                Some(sum / slots.len() as f64)
            };
            let f = |q: Point2| average(&|s, q| dev.value(k, s, q), q);
            let centre = sys.devices[k].position_m[mid];
            let found = if dev.problems[k].cheap_bound() {
                let upper = |q: Point2| average(&|s, q| dev.problems[k].value_bound(s, q).map(|v| v.max(0.0)), q);
                bounded_global_max(&f, &upper, &set, &[centre], centre, &|_| f64::INFINITY, default_spacing(dev.field(k)), budget, threads)
            } else {
                global_max_threads(&f, &set, &[centre], centre, &|_| f64::INFINITY, default_spacing(dev.field(k)), budget, threads)
            };
            found.map(|r| (r.point, r.value))
        })
        .collect()
}

fn dist(a: Point2, b: Point2) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// A tour: fly at full speed to each waypoint in `order`, dwell there `dwell[i]` slots, then fly
/// on to the end. `None` if the flying alone takes more than the mission's slots.
fn tour_path(sys: &System, points: &[(Point2, f64)], order: &[usize], weights: &[f64]) -> Option<Vec<Point2>> {
    let d = sys.max_step_m;
    let mut legs = Vec::new();
    let mut at = sys.start_m;
    for &i in order {
        legs.push(dist(at, points[i].0));
        at = points[i].0;
    }
    let travel: usize = legs.iter().map(|l| (l / d - 1e-9).ceil().max(0.0) as usize).sum::<usize>()
        + ((dist(at, sys.end_m) / d - 1e-9).ceil().max(1.0) as usize - 1);
    let free = (sys.slots as i64) - 1 - travel as i64;
    if free < 0 {
        return None;
    }
    // Dwell in proportion to w_k / F_k: the split that equalises R̄_k / w_k when each device is
    // served only while the UAV dwells at its point.
    let need: Vec<f64> = order.iter().map(|&i| weights[i] / points[i].1.max(1e-9)).collect();
    let total: f64 = need.iter().sum();
    let mut dwell: Vec<usize> = need.iter().map(|v| (free as f64 * v / total).floor() as usize).collect();
    let left = free as usize - dwell.iter().sum::<usize>();
    let mut by_remainder: Vec<usize> = (0..order.len()).collect();
    by_remainder.sort_by(|&a, &b| {
        let ra = free as f64 * need[a] / total - dwell[a] as f64;
        let rb = free as f64 * need[b] / total - dwell[b] as f64;
        rb.total_cmp(&ra)
    });
    for &i in by_remainder.iter().cycle().take(left) {
        dwell[i] += 1;
    }
    let mut traj = vec![sys.start_m];
    let mut pos = sys.start_m;
    let toward = |from: Point2, to: Point2| -> Point2 {
        let l = dist(from, to);
        if l <= d {
            to
        } else {
            [from[0] + (to[0] - from[0]) * d / l, from[1] + (to[1] - from[1]) * d / l]
        }
    };
    for (idx, &i) in order.iter().enumerate() {
        let wp = points[i].0;
        while pos != wp && traj.len() < sys.slots {
            pos = toward(pos, wp);
            traj.push(pos);
        }
        for _ in 0..dwell[idx] {
            if traj.len() < sys.slots {
                traj.push(pos);
            }
        }
    }
    while traj.len() < sys.slots {
        pos = toward(pos, sys.end_m);
        traj.push(pos);
    }
    traj.truncate(sys.slots);
    Some(traj)
}

/// The point of the route's segment `start → end` nearest to `p`.
fn on_route(sys: &System, p: Point2) -> Point2 {
    let (a, b) = (sys.start_m, sys.end_m);
    let ab = [b[0] - a[0], b[1] - a[1]];
    let len2 = ab[0] * ab[0] + ab[1] * ab[1];
    let t = if len2 > 0.0 { (((p[0] - a[0]) * ab[0] + (p[1] - a[1]) * ab[1]) / len2).clamp(0.0, 1.0) } else { 0.0 };
    [a[0] + t * ab[0], a[1] + t * ab[1]]
}

/// [`tour_path`], or where the mission is too short to fly it, the tour through the waypoints
/// pulled toward the route (`p → r + α(p − r)`, `r` the nearest route point) by the largest
/// `α ∈ [0, 1)` that fits, to 1% (bisection): a slow UAV still leans toward each device in turn.
fn fitted_tour(sys: &System, points: &[(Point2, f64)], order: &[usize], weights: &[f64]) -> Option<Vec<Point2>> {
    if let Some(path) = tour_path(sys, points, order, weights) {
        return Some(path);
    }
    let pulled = |alpha: f64| -> Vec<(Point2, f64)> {
        points
            .iter()
            .map(|&(p, v)| {
                let r = on_route(sys, p);
                ([r[0] + alpha * (p[0] - r[0]), r[1] + alpha * (p[1] - r[1])], v)
            })
            .collect()
    };
    let (mut lo, mut hi) = (0.0, 1.0);
    tour_path(sys, &pulled(lo), order, weights)?;
    while hi - lo > 0.01 {
        let mid = 0.5 * (lo + hi);
        if tour_path(sys, &pulled(mid), order, weights).is_some() {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    tour_path(sys, &pulled(lo), order, weights)
}

/// Devices up to which [`tours`] screens every visiting order where the tours cannot be flown
/// in full (4! = 24 candidates).
const SCREEN_ORDERS_MAX_K: usize = 4;
/// Devices up to which [`tours`] screens every visiting order even where they can (3! = 6): on
/// the random layouts of the gap survey two K = 3 layouts of ten ended 0.49% and 0.55% below
/// the longer run from the two heuristic orders, and at it (0.11% and 0%) with the screened
/// ones (a lockstep run from every order reached the longer run on both). At K = 4 the survey's
/// layouts were within 0.3% of it already, and 24 more LPs and two more starts on the ring
/// of the K = 4 bench target were not worth the risk to that target.
const SCREEN_ALWAYS_MAX_K: usize = 3;
/// Screened tours kept as starts.
const SCREENED_TOURS: usize = 2;

/// Tours through every device's best point: in nearest-neighbour order from the start, and in
/// the order of the points along the start→end direction, projected onto the feasible set.
/// Where the mission is too short to fly them in full (a slow UAV, devices far apart), they are
/// fitted ([`fitted_tour`]); travel then dominates, so the order matters more than any
/// heuristic sees: with at most [`SCREEN_ORDERS_MAX_K`] devices every order is fitted and the
/// [`SCREENED_TOURS`] with the highest objective join the starts (measured on the far-apart
/// class of issue 18: the best starting tour ended best among 16–19 starts run to 1e-9). With
/// at most [`SCREEN_ALWAYS_MAX_K`] devices the orders are screened also where the tours fly in
/// full.
pub fn tours(dev: &Devices<'_>, region: &FeasibleRegion, control: &Control) -> Vec<(&'static str, Vec<Point2>)> {
    let sys = dev.sys();
    let points = device_points(dev, control.threads);
    if points.len() != dev.count() {
        return Vec::new();
    }
    let k_count = points.len();
    let mut nearest = Vec::with_capacity(k_count);
    let mut left: Vec<usize> = (0..k_count).collect();
    let mut at = sys.start_m;
    while !left.is_empty() {
        let (pos, &next) = left
            .iter()
            .enumerate()
            .min_by(|a, b| dist(at, points[*a.1].0).total_cmp(&dist(at, points[*b.1].0)))
            .expect("non-empty");
        nearest.push(next);
        at = points[next].0;
        left.remove(pos);
    }
    let axis = [sys.end_m[0] - sys.start_m[0], sys.end_m[1] - sys.start_m[1]];
    let mut along: Vec<usize> = (0..k_count).collect();
    along.sort_by(|&a, &b| {
        let pa = (points[a].0[0] - sys.start_m[0]) * axis[0] + (points[a].0[1] - sys.start_m[1]) * axis[1];
        let pb = (points[b].0[0] - sys.start_m[0]) * axis[0] + (points[b].0[1] - sys.start_m[1]) * axis[1];
        pa.total_cmp(&pb)
    });
    let mut orders = vec![("tour (nearest first)", nearest)];
    if along != orders[0].1 {
        orders.push(("tour (along start→end)", along));
    }
    let flown_in_full = orders.iter().all(|(_, order)| tour_path(sys, &points, order, &dev.weights).is_some());
    let fitted = |order: &[usize]| fitted_tour(sys, &points, order, &dev.weights).and_then(|path| region.project(&path, control));
    let mut tours: Vec<(&'static str, Vec<Point2>)> = orders.iter().filter_map(|(label, order)| fitted(order).map(|q| (*label, q))).collect();
    let screen = if flown_in_full { k_count <= SCREEN_ALWAYS_MAX_K } else { k_count <= SCREEN_ORDERS_MAX_K };
    if screen && !control.out_of_time() && !control.cancelled() {
        let mut every = Vec::new();
        permutations(&mut (0..k_count).collect(), 0, &mut every);
        let mut scored: Vec<(f64, Vec<Point2>)> = every
            .iter()
            .filter(|order| !orders.iter().any(|(_, o)| o == *order))
            .filter_map(|order| fitted(order))
            .filter_map(|q| dev.values(&q).map(|v| (dev.schedule(&v, control).value, q)))
            .collect();
        scored.sort_by(|a, b| b.0.total_cmp(&a.0));
        tours.extend(scored.into_iter().take(SCREENED_TOURS).map(|(_, q)| ("tour (screened order)", q)));
    }
    tours
}

/// The starts of multi-device `joint` (MODEL.md §8): the projected line, the tours and the
/// hover trajectory for the objective, labelled.
pub fn joint_starts(dev: &Devices<'_>, region: &FeasibleRegion, line: &[Point2], control: &Control) -> Vec<(&'static str, Vec<Point2>)> {
    // Each further start costs a grid search per device: none once the deadline has passed
    // (the line alone still gives a result).
    let mut starts = vec![("line", line.to_vec())];
    if !control.out_of_time() && !control.cancelled() {
        starts.extend(tours(dev, region, control));
    }
    if !control.out_of_time() && !control.cancelled() {
        starts.extend(hover_trajectory(dev, region, line, control).map(|h| ("hover", h)));
    }
    starts
}

/// Starts for a longer reference run than `joint`'s own (tests and the gap survey): `joint`'s
/// starts, every device's best point hovered at, and fitted tours in every order of the
/// devices (K ≤ 5; both of `joint`'s orders and their reverses above).
pub fn reference_starts(dev: &Devices<'_>, region: &FeasibleRegion, line: &[Point2], control: &Control) -> Vec<(String, Vec<Point2>)> {
    let sys = dev.sys();
    let mut starts: Vec<(String, Vec<Point2>)> = joint_starts(dev, region, line, control).into_iter().map(|(l, q)| (l.to_string(), q)).collect();
    let points = device_points(dev, control.threads);
    for (k, &(p, _)) in points.iter().enumerate() {
        if let Some(q) = region.project(&hover_path(sys, p), control) {
            starts.push((format!("hover at device {k}"), q));
        }
    }
    if points.len() != dev.count() {
        return starts;
    }
    let k_count = points.len();
    let mut orders: Vec<Vec<usize>> = Vec::new();
    if k_count <= 5 {
        let mut order: Vec<usize> = (0..k_count).collect();
        permutations(&mut order, 0, &mut orders);
    } else {
        let forward: Vec<usize> = (0..k_count).collect();
        orders.push(forward.iter().rev().copied().collect());
        orders.push(forward);
    }
    for order in orders {
        if let Some(q) = fitted_tour(sys, &points, &order, &dev.weights).and_then(|path| region.project(&path, control)) {
            starts.push((format!("tour {order:?}"), q));
        }
    }
    starts
}

/// Tolerance of [`longer_run`]: far below `joint`'s default, so that its starts end where the
/// ascent step itself stops rather than where the stopping rule does.
pub const LONGER_RUN_TOLERANCE: f64 = 1e-9;
/// Iterations of each start of [`longer_run`].
pub const LONGER_RUN_ITERATIONS: usize = 1000;

/// The longer, independent run that `joint` is checked against (issue 18; tests and `bench`):
/// every start of [`reference_starts`] ascended alone with [`LONGER_RUN_TOLERANCE`] and
/// [`LONGER_RUN_ITERATIONS`], exact beams. Returns the best start's label and `V`. `None` with
/// one device, or where no start is feasible.
pub fn longer_run(scenario: &crate::model::Scenario, control: &Control) -> Option<(String, f64)> {
    let mut sc = scenario.clone();
    sc.solver.tolerance = LONGER_RUN_TOLERANCE;
    sc.solver.max_iterations = LONGER_RUN_ITERATIONS;
    let sys = System::new(&sc);
    if sys.device_count() < 2 {
        return None;
    }
    with_exact_devices(&sys, |dev| {
        let region = FeasibleRegion::new(dev.problems[0].field()).ok()?;
        let line = region.project(&super::region::straight_line(&sys), control)?;
        reference_starts(dev, &region, &line, control)
            .into_iter()
            .filter_map(|(label, q)| {
                let (status, _, solution) = run_ascent(dev, &region, vec![q], control, &mut super::NoObserver);
                (status != Status::Infeasible).then_some((label, solution.schedule.value))
            })
            .max_by(|a, b| a.1.total_cmp(&b.1))
    })
}

/// `f` of the devices of `sys` with exact beams, each on its own system and that system's
/// nominal twin: the runs outside `solve` (the longer run, each start alone). A closure rather
/// than a return value, since the problems borrow the systems and fields built here.
pub(crate) fn with_exact_devices<T>(sys: &System, f: impl FnOnce(&Devices<'_>) -> T) -> T {
    let systems: Vec<System> = (0..sys.device_count()).map(|k| sys.for_device(k)).collect();
    let nominal_systems: Vec<System> = systems.iter().map(System::nominal).collect();
    let fields: Vec<ChannelField<'_>> = systems.iter().map(ChannelField::new).collect();
    let plain: Vec<ChannelField<'_>> = nominal_systems.iter().map(ChannelField::new).collect();
    let problems: Vec<Box<dyn SlotProblem>> = fields.iter().zip(&plain).map(|(f, p)| super::slot::choose(f, p, super::slot::BeamRule::Exact)).collect();
    f(&Devices::of(&problems))
}

fn permutations(v: &mut Vec<usize>, i: usize, out: &mut Vec<Vec<usize>>) {
    if i == v.len() {
        out.push(v.clone());
        return;
    }
    for j in i..v.len() {
        v.swap(i, j);
        permutations(v, i + 1, out);
        v.swap(i, j);
    }
}

/// The hover trajectory for the objective, projected onto the feasible set.
pub fn hover_trajectory(dev: &Devices<'_>, region: &FeasibleRegion, line: &[Point2], control: &Control) -> Option<Vec<Point2>> {
    let p = best_hover_point(dev, line, control.threads)?;
    region.project(&hover_path(dev.sys(), p), control)
}

/// Fact 8: `M[k][s]` = the fact-6 maximum of each device's `F_{k,s}` over slot `s`'s set, and
/// the schedule problem on `M`. For `max_min` the bound is the dual value
/// `(1/S) Σ_s max_k (λ_k/w_k) M[k][s]` at the LP's `λ`: an upper bound for *any* `λ` of the
/// simplex (weak duality), so the LP's accuracy cannot make it too small.
#[derive(Debug, Clone)]
pub struct MultiBound {
    pub value_bps_hz: f64,
    /// The bound's per-slot terms (their mean is the bound).
    pub per_slot_bps_hz: Vec<f64>,
    /// `M[k][s]`.
    pub per_device_slot_bps_hz: Vec<Vec<f64>>,
    pub grid_spacing_m: f64,
    pub grid_points: usize,
    pub searches: usize,
}

pub fn bound(dev: &Devices<'_>, line: &[Point2], found: &[Point2], control: &Control) -> Option<MultiBound> {
    let mut maxima = Vec::with_capacity(dev.count());
    let (mut spacing, mut points, mut searches): (f64, usize, usize) = (0.0, 0, 0);
    for &problem in &dev.problems {
        let info = hover_bound_with_extra_seeds(problem, line, found, control)?;
        spacing = spacing.max(info.grid_spacing_m);
        points += info.grid_points;
        searches += info.searches;
        maxima.push(info.per_slot_bps_hz.iter().map(|v| v.max(0.0)).collect::<Vec<f64>>());
    }
    let slots = maxima[0].len();
    let per_slot: Vec<f64> = match dev.objective {
        Objective::WeightedSum => (0..slots).map(|s| (0..dev.count()).map(|k| dev.weights[k] * maxima[k][s]).fold(0.0, f64::max)).collect(),
        Objective::MaxMin => {
            let lambda = dev.schedule(&maxima, control).lambda;
            (0..slots).map(|s| (0..dev.count()).map(|k| lambda[k] / dev.weights[k] * maxima[k][s]).fold(0.0, f64::max)).collect()
        }
    };
    Some(MultiBound {
        value_bps_hz: per_slot.iter().sum::<f64>() / slots.max(1) as f64,
        per_slot_bps_hz: per_slot,
        per_device_slot_bps_hz: maxima,
        grid_spacing_m: spacing,
        grid_points: points,
        searches,
    })
}

/// Beams for a trajectory where sensing fails: full power toward the target for every device.
pub fn target_beams(dev: &Devices<'_>, traj: &[Point2]) -> Vec<Vec<Transmission>> {
    traj.iter().enumerate().map(|(s, &q)| vec![Transmission::beam(super::target_beam(dev.field(0), s, q)); dev.count()]).collect()
}

/// A placeholder solution on a trajectory (infeasible scenarios): proportional schedule,
/// beams toward the target.
pub fn infeasible_solution(dev: &Devices<'_>, traj: Vec<Point2>) -> MultiSolution {
    let mut sol = placeholder(dev, traj);
    sol.transmit = target_beams(dev, &sol.trajectory_m);
    sol
}

