//! `ao` with several devices (MODEL.md §8): the paper's Algorithm 1 with the schedule as one
//! more block. One outer iteration is
//!
//! 1. **beam step** for every (device, slot): fact 3 (`exact`) or one SCA program (`sca`),
//!    each kept only if it does not lower that sub-slot's secrecy value;
//! 2. **schedule step**: fact 7 on the current values (argmax or the Clarabel LP), kept only if
//!    it is at least the current schedule's value;
//! 3. **trajectory step**: the conic surrogate of fact 4 with one term per scheduled
//!    (device, slot), weighted `w_k a[k,s]` (`weighted_sum`) or `λ_k a[k,s]/w_k` (`max_min`, the
//!    schedule's dual point), inside a trust region. The candidate is accepted only if the
//!    *fixed-schedule* objective with beams re-derived at the new positions (as for one device:
//!    re-optimised, or transported for `sca`) does not decrease, else the trust radius halves;
//! 4. **receive step**: MRC (fact 1), implicit.
//!
//! Every block is monotone by its acceptance test, so the objective never decreases.

use crate::model::{Beamforming, Objective, Point2};

use super::ao::{sub_slot_candidate, MAX_HALVINGS};
use super::multi::{Devices, MultiSolution};
use super::slot::{BeamRule, Nominal, SlotProblem, Transmission};
use super::region::FeasibleRegion;
use super::schedule::{self, Schedule};
use super::trajectory::{Term, TrajectoryStep};
use super::{drive, sca, Ascent, Control, IterationRecord, Observer, Status, StepOutcome};

struct AoDevices<'d, 'p> {
    dev: &'d Devices<'p>,
    step: TrajectoryStep<'d>,
    mode: Beamforming,
    q: Vec<Point2>,
    /// `w[k][s]`.
    w: Vec<Vec<Transmission>>,
    /// Sub-slot secrecy values `[R_{k,s}]⁺`.
    values: Vec<Vec<f64>>,
    schedule: Schedule,
    delta_m: f64,
    tolerance: f64,
}

/// `[F_{k,s}]⁺` of beams `w` along `q` (robust: the worst case, see [`super::ao::slot_values`]);
/// `None` if a beam misses robust sensing somewhere.
fn slot_values(problem: &dyn SlotProblem, q: &[Point2], w: &[Transmission]) -> Option<Vec<f64>> {
    super::ao::slot_values(problem, q, w).into_iter().map(|v| (v > f64::NEG_INFINITY).then_some(v.max(0.0))).collect()
}

impl<'d, 'p> AoDevices<'d, 'p> {
    fn new(dev: &'d Devices<'p>, region: &'d FeasibleRegion, q: Vec<Point2>, control: &Control) -> Option<Self> {
        let sys = dev.sys();
        let mode = super::ao::effective_mode(dev.problems[0], sys.beamforming);
        let w: Vec<Vec<Transmission>> = (0..dev.count())
            .map(|k| match mode {
                Beamforming::Exact => dev.problems[k].transmissions(&q),
                Beamforming::Sca => Nominal::new(dev.field(k), BeamRule::MaxRatio).transmissions(&q),
            })
            .collect::<Option<_>>()?;
        let values: Vec<Vec<f64>> = dev.problems.iter().zip(&w).map(|(p, wk)| slot_values(*p, &q, wk)).collect::<Option<_>>()?;
        let schedule = dev.schedule(&values, control);
        Some(AoDevices {
            dev,
            step: TrajectoryStep { field: dev.field(0), region },
            mode,
            q,
            w,
            values,
            schedule,
            delta_m: sys.max_step_m,
            tolerance: sys.tolerance,
        })
    }

    fn fixed_value(&self, values: &[Vec<f64>]) -> f64 {
        schedule::objective_value(self.dev.objective, &self.dev.weights, &schedule::device_rates(values, &self.schedule.fractions))
    }

    /// Re-optimise the schedule for the current values; keep it only if it is no worse.
    fn schedule_step(&mut self, control: &Control) {
        let current = self.fixed_value(&self.values);
        let fresh = self.dev.schedule(&self.values, control);
        if fresh.value >= current {
            self.schedule = fresh;
        } else {
            self.schedule.value = current;
        }
    }

    fn beam_step(&mut self, control: &Control) {
        let sys = self.dev.sys();
        let k_count = self.dev.count();
        let n = self.q.len();
        match self.mode {
            Beamforming::Exact => {
                for k in 0..k_count {
                    let problem = self.dev.problems[k];
                    let Some(w) = problem.transmissions(&self.q) else { return };
                    let Some(v) = slot_values(problem, &self.q, &w) else { continue };
                    for (s, (ws, vs)) in w.into_iter().zip(v).enumerate() {
                        if vs > self.values[k][s] {
                            self.w[k][s] = ws;
                            self.values[k][s] = vs;
                        }
                    }
                }
            }
            Beamforming::Sca => {
                let (dev, q, w) = (self.dev, &self.q, &self.w);
                let steps = super::parallel_map(k_count * n, control.threads, |i| {
                    let (k, s) = (i / n, i % n);
                    if control.cancelled() || control.out_of_time() {
                        return None;
                    }
                    Some(sca::step(&dev.field(k).at(s, q[s]), &w[k][s].beam, sys.power_w, &control.budget()))
                });
                for (i, r) in steps.into_iter().enumerate() {
                    let (k, s) = (i / n, i % n);
                    let Some(r) = r else { continue };
                    let v = r.value_bps_hz.max(0.0);
                    if r.accepted && v >= self.values[k][s] {
                        self.w[k][s] = Transmission::beam(r.w);
                        self.values[k][s] = v;
                    }
                }
            }
        }
        self.schedule.value = self.fixed_value(&self.values);
    }

    /// The surrogate's weight of (device `k`, slot `s`).
    fn term_weight(&self, k: usize, s: usize) -> f64 {
        let a = self.schedule.fractions[s][k];
        match self.dev.objective {
            Objective::WeightedSum => self.dev.weights[k] * a,
            Objective::MaxMin => self.schedule.lambda[k] * a / self.dev.weights[k],
        }
    }

    fn trajectory_step(&mut self, control: &Control) -> bool {
        let sys = self.dev.sys();
        let k_count = self.dev.count();
        let n = self.q.len();
        let mut delta = self.delta_m;
        // The surrogate's terms do not depend on the trust radius: built once for all halvings.
        let terms: Vec<Vec<Term<'_>>> = (0..n)
            .map(|s| {
                (0..k_count)
                    .filter(|&k| self.schedule.fractions[s][k] > 0.0)
                    .map(|k| Term { field: self.dev.field(k), tx: &self.w[k][s], weight: self.term_weight(k, s) })
                    .collect()
            })
            .collect();
        for _ in 0..=MAX_HALVINGS {
            if control.cancelled() || control.out_of_time() {
                return false;
            }
            if let Ok(q1) = self.step.solve_terms(&self.q, &terms, delta, &control.budget()) {
                if let Some((w1, v1)) = self.candidate(&q1) {
                    let value = self.fixed_value(&v1);
                    if value >= self.schedule.value {
                        self.q = q1;
                        self.w = w1;
                        self.values = v1;
                        self.schedule.value = value;
                        self.delta_m = (2.0 * delta).min(sys.max_step_m);
                        return true;
                    }
                }
            }
            delta *= 0.5;
        }
        false
    }

    /// Beams and values of every (device, slot) at a candidate trajectory.
    fn candidate(&self, q1: &[Point2]) -> Option<(Vec<Vec<Transmission>>, Vec<Vec<f64>>)> {
        let mut ws = Vec::with_capacity(self.dev.count());
        let mut vs = Vec::with_capacity(self.dev.count());
        for (k, &problem) in self.dev.problems.iter().enumerate() {
            let w = match self.mode {
                Beamforming::Exact => problem.transmissions(q1)?,
                Beamforming::Sca => (0..q1.len())
                    .map(|s| sub_slot_candidate(problem.field(), s, self.q[s], q1[s], &self.w[k][s].beam).map(Transmission::beam))
                    .collect::<Option<Vec<Transmission>>>()?,
            };
            vs.push(slot_values(problem, q1, &w)?);
            ws.push(w);
        }
        Some((ws, vs))
    }
}

impl Ascent for AoDevices<'_, '_> {
    fn objective(&self) -> f64 {
        self.schedule.value
    }

    fn step(&mut self, control: &Control) -> StepOutcome {
        let before = self.schedule.value;
        self.beam_step(control);
        self.schedule_step(control);
        let gain = self.schedule.value - before;
        let moved = self.trajectory_step(control);
        if !moved && gain <= self.tolerance * before.abs().max(1e-12) {
            StepOutcome::Stalled
        } else {
            StepOutcome::Moved
        }
    }
}

/// Run multi-device `ao` from the projected straight line.
pub fn run(
    dev: &Devices<'_>,
    region: &FeasibleRegion,
    line: Vec<Point2>,
    control: &Control,
    observer: &mut dyn Observer,
) -> (Status, Vec<IterationRecord>, MultiSolution) {
    let sys = dev.sys();
    match AoDevices::new(dev, region, line.clone(), control) {
        Some(mut ao) => {
            let (status, history) = drive(&mut ao, sys.max_iterations, sys.tolerance, control, observer);
            let n = ao.q.len();
            let transmit = (0..n).map(|s| ao.w.iter().map(|wk| wk[s].clone()).collect()).collect();
            (status, history, MultiSolution { trajectory_m: ao.q, schedule: ao.schedule, transmit })
        }
        None => (Status::Infeasible, Vec::new(), super::multi::infeasible_solution(dev, line)),
    }
}
