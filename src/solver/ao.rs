//! `ao`: the paper's Algorithm 1 (alternating optimisation), MODEL.md §4.
//!
//! State: trajectory `q` (m), transmit beams `w` (√W), and the true objective
//! `J(q, w) = (1/S) Σ_s [log2(1 + a_s|h_dᴴw_s|²) − log2(1 + b_s|h_eᴴw_s|²)]⁺` (bps/Hz) with the
//! channels evaluated at `q`. One outer iteration ([`Ao::step`]) is
//!
//! 1. **beam step** for fixed `q`, `u`: `exact` — the globally optimal per-slot beam of fact 3;
//!    `sca` — one SCA program per slot ([`super::sca::step`]), each never worse than its start;
//! 2. **trajectory step** for fixed beam gains: the conic surrogate of fact 4
//!    ([`super::trajectory::TrajectoryStep`]) inside a trust region `||q_s − q₀_s|| ≤ δ`; the
//!    candidate is accepted only if `J` with the beams re-optimised at the new positions does not
//!    decrease, else `δ` is halved (at most [`MAX_HALVINGS`] times);
//! 3. **receive step**: MRC `u = h_r/||h_r||` (fact 1), which is closed-form and already built
//!    into the sensing threshold `c_s` and the reported metrics; it needs no state.
//!
//! "Beams re-optimised at the new positions" means: `exact` — fact 3 at `q'`; `sca` — the current
//! beams *transported* to `q'` (same power split and phase relative to the sensing direction
//! `ŝ = h_s/||h_s||`, which is `h_e/||h_e||` but under a CRB limit with Rician channels, and the
//! device direction `v̂` orthogonal to it, i.e. the same point of the arc of fact 3, with just
//! enough power moved onto `ŝ` to keep sensing), or the untouched beam, or the
//! sensing-constrained MRT beam at `q'`, whichever is best and feasible per slot; the next SCA
//! beam step refines them (no conic solve inside the trust-region loop). Transport is continuous
//! in `q'`, so a small enough trust region is not penalised by a jump in the beams. Both steps
//! are monotone by acceptance test, so `J` never decreases from one outer iteration to the next.
//!
//! Cost per outer iteration: one trajectory program (6S variables, banded) per trust-region
//! trial, plus for `sca` S programs of at most 9 variables (see [`super::sca::step`]).
//!
//! Starting beams: `exact` — fact 3 on the line; `sca` — the sensing-constrained MRT beam
//! (`beam::mrt_optimum`), which is feasible and leaves SCA something to do (starting SCA from the
//! exact beam would make every beam step a no-op, since that beam is globally optimal).
//!
//! Stops (via [`super::drive`]) when the relative change of `J` is below the tolerance, or when
//! no trust-region step is accepted and the beam step no longer improves `J`.

use crate::channel::{CVec, ChannelField, SlotChannel, C64};
use crate::model::{Beamforming, Point2};

use super::beam::{arc_beam, mrt_optimum, ArcGeometry, ArcOptimum, BeamCoefficients};
use super::region::FeasibleRegion;
use super::slot::{BeamRule, Nominal, SlotProblem, Transmission};
use super::trajectory::TrajectoryStep;
use super::{drive, sca, Ascent, Control, IterationRecord, Observer, Solution, Status, StepOutcome};

/// Trust-region halvings per trajectory step before giving up (δ from `D` down to `D/2¹²`).
pub const MAX_HALVINGS: usize = 12;

/// Relative slack on `||w||² ≤ P` and `|h_eᴴw|² ≥ c` when judging candidate beams (rounding
/// only; MODEL.md asks for 1e-6).
const FEASIBILITY_TOL: f64 = 1e-12;

/// Counters of what the iterations did (for tests and diagnostics).
#[derive(Debug, Clone, Copy, Default)]
pub struct AoStats {
    pub sca_solves: usize,
    pub sca_accepted: usize,
    pub trajectory_solves: usize,
    pub trajectory_accepted: usize,
    pub trajectory_failed_solves: usize,
}

/// Algorithm 1's state.
pub struct Ao<'p> {
    problem: &'p dyn SlotProblem,
    step: TrajectoryStep<'p>,
    mode: Beamforming,
    q: Vec<Point2>,
    w: Vec<Transmission>,
    /// Per-slot secrecy values without `[·]⁺`, bps/Hz.
    values: Vec<f64>,
    objective: f64,
    /// Trust radius to try first in the next trajectory step, m.
    delta_m: f64,
    tolerance: f64,
    pub stats: AoStats,
}

use super::metrics::average_secrecy as average;

/// Per-slot values of transmissions `w` along `q` (bps/Hz, without `[·]⁺`): the problem's
/// [`SlotProblem::evaluate`] (the worst case over every disc where there are discs, `−∞` for a
/// transmission that misses robust sensing, so no step takes it). The ascent then climbs, and
/// its progress reports, the objective the result reports.
pub(crate) fn slot_values(problem: &dyn SlotProblem, q: &[Point2], w: &[Transmission]) -> Vec<f64> {
    q.iter().zip(w).enumerate().map(|(s, (&p, ws))| problem.evaluate(s, p, ws)).collect()
}

/// The beam step `ao` runs: the paper's SCA program of §4 constrains sensing at the estimate
/// with one stream, so any other problem runs its own exact step (the `exact` path); a robust
/// problem's final stage then replaces each slot's beam by the exchange method's where that is
/// better.
pub(crate) fn effective_mode(problem: &dyn SlotProblem, mode: Beamforming) -> Beamforming {
    if problem.sca_applies() {
        mode
    } else {
        Beamforming::Exact
    }
}

fn coefficients(ch: &SlotChannel, power_w: f64) -> BeamCoefficients {
    BeamCoefficients { a: ch.a, b: ch.b, c: ch.c, power_w }
}

/// The sensing-constrained MRT beam at this slot channel, if sensing can be met: the arc
/// between `h_d` and the sensing vector `h_s` (`h_e`, or apart from it under a CRB limit with
/// Rician channels), since it maximises `|h_dᴴw|²` alone.
fn mrt_beam(ch: &SlotChannel, power_w: f64) -> Option<CVec> {
    match mrt_optimum(&ArcGeometry::new(&ch.h_d, ch.h_s()), &coefficients(ch, power_w)) {
        ArcOptimum::Feasible { tau, .. } => Some(arc_beam(&ch.h_d, ch.h_s(), tau, power_w)),
        ArcOptimum::Infeasible { .. } => None,
    }
}

/// The frame `(ŝ, v̂, e^{jφ})` of fact 3's arc about the sensing vector: `ŝ = h_s/||h_s||`
/// (`h_s = h_e` but where sensing is apart), `v̂` the normalised part of `h_d` orthogonal to
/// `ŝ` (zero if none), `φ = arg(ŝᴴh_d)`.
fn frame(ch: &SlotChannel) -> Option<(CVec, CVec, C64)> {
    let e = ch.h_s().norm();
    if e <= 0.0 {
        return None;
    }
    let e_hat = ch.h_s() / C64::from(e);
    let rho = e_hat.dotc(&ch.h_d);
    let phase = if rho.norm() > 0.0 { rho / C64::from(rho.norm()) } else { C64::from(1.0) };
    let v = &ch.h_d - &e_hat * rho;
    let nu = v.norm();
    let v_hat = if nu > 1e-12 * ch.h_d.norm().max(1e-300) { v / C64::from(nu) } else { CVec::zeros(ch.h_d.len()) };
    Some((e_hat, v_hat, phase))
}

/// Carry `w` from channel `from` to channel `to`, keeping its coordinates in the arc frame
/// (the part outside span{h_d, h_s} only wastes power and is dropped). If the sensing bound of
/// `to` is missed, power moves from `v̂` to `ŝ` just enough to meet it (continuous in the
/// position, so small moves cost little); `None` if even all power toward `ŝ` misses it.
fn transport(w: &CVec, from: &SlotChannel, to: &SlotChannel, power_w: f64) -> Option<CVec> {
    let (e0, v0, p0) = frame(from)?;
    let (e1, v1, p1) = frame(to)?;
    let mut alpha = e0.dotc(w) * p0.conj();
    let mut beta = v0.dotc(w);
    let gain = to.h_s().norm_squared();
    let need = to.c / gain * (1.0 + 1e-10);
    if alpha.norm_sqr() * gain < to.c {
        if need > power_w {
            return None;
        }
        let unit = if alpha.norm() > 0.0 { alpha / C64::from(alpha.norm()) } else { C64::from(1.0) };
        alpha = unit * need.sqrt();
        let room = (power_w - need).max(0.0);
        if beta.norm_sqr() > room {
            beta *= (room / beta.norm_sqr()).sqrt();
        }
    }
    let mut out = &e1 * (alpha * p1) + &v1 * beta;
    // Rounding can put a full-power beam a few ulps above P.
    let p = out.norm_squared();
    if p > power_w {
        out *= C64::from((power_w / p).sqrt());
    }
    Some(out)
}

/// The `sca` beam of slot `s` carried from `from` to `to`: the best feasible one of the
/// transported beam, the untouched beam and the sensing-constrained MRT beam at `to`; `None`
/// if none meets power and sensing there.
pub fn sub_slot_candidate(field: &ChannelField<'_>, s: usize, from: Point2, to: Point2, w: &CVec) -> Option<CVec> {
    let power_w = field.sys.power_w;
    let ch_to = field.at(s, to);
    let ch_from = field.at(s, from);
    let mut best: Option<(CVec, f64)> = None;
    let mut consider = |w: CVec| {
        if sca::feasible(&ch_to, &w, power_w, FEASIBILITY_TOL) {
            let v = sca::slot_value(&ch_to, &w);
            if best.as_ref().is_none_or(|b| v > b.1) {
                best = Some((w, v));
            }
        }
    };
    if let Some(t) = transport(w, &ch_from, &ch_to, power_w) {
        consider(t);
    }
    consider(w.clone());
    if let Some(m) = mrt_beam(&ch_to, power_w) {
        consider(m);
    }
    best.map(|(w, _)| w)
}

impl<'p> Ao<'p> {
    /// Initial state on the (feasible) trajectory `q`; `None` if some slot cannot meet sensing.
    pub fn new(problem: &'p dyn SlotProblem, region: &'p FeasibleRegion, mode: Beamforming, q: Vec<Point2>) -> Option<Self> {
        let field = problem.field();
        let sys = field.sys;
        let mode = effective_mode(problem, mode);
        let w = match mode {
            Beamforming::Exact => problem.transmissions(&q)?,
            Beamforming::Sca => Nominal::new(field, BeamRule::MaxRatio).transmissions(&q)?,
        };
        let values = slot_values(problem, &q, &w);
        if values.iter().any(|v| *v == f64::NEG_INFINITY) {
            return None;
        }
        let objective = average(&values);
        Some(Ao {
            problem,
            step: TrajectoryStep { field, region },
            mode,
            q,
            w,
            values,
            objective,
            delta_m: sys.max_step_m,
            tolerance: sys.tolerance,
            stats: AoStats::default(),
        })
    }

    pub fn solution(&self) -> Solution {
        Solution { trajectory_m: self.q.clone(), transmit: self.w.clone() }
    }

    pub fn trajectory(&self) -> &[Point2] {
        &self.q
    }

    pub fn beams(&self) -> &[Transmission] {
        &self.w
    }

    /// Beam step for fixed `q`. Returns whether any beam changed.
    fn beam_step(&mut self, control: &Control) -> bool {
        let sys = self.problem.field().sys;
        match self.mode {
            Beamforming::Exact => {
                let Some(w) = self.problem.transmissions(&self.q) else { return false };
                let values = slot_values(self.problem, &self.q, &w);
                // Fact 3 is globally optimal per slot; keep the old beam wherever rounding says
                // otherwise, so the objective cannot decrease.
                let mut changed = false;
                for (s, (ws, v)) in w.into_iter().zip(values).enumerate() {
                    if v > self.values[s] {
                        self.w[s] = ws;
                        self.values[s] = v;
                        changed = true;
                    }
                }
                self.objective = average(&self.values);
                changed
            }
            Beamforming::Sca => {
                // The S programs are independent (slots decouple for fixed q, fact 2): solve them
                // on `control.threads` threads; results are applied in slot order.
                let (field, q, w) = (self.problem.field(), &self.q, &self.w);
                let steps = super::parallel_map(q.len(), control.threads, |s| {
                    if control.cancelled() || control.out_of_time() {
                        return None;
                    }
                    Some(sca::step(&field.at(s, q[s]), &w[s].beam, sys.power_w, &control.budget()))
                });
                let mut changed = false;
                for (s, r) in steps.into_iter().enumerate() {
                    let Some(r) = r else { continue };
                    self.stats.sca_solves += 1;
                    if r.accepted && r.value_bps_hz >= self.values[s] {
                        self.stats.sca_accepted += 1;
                        changed |= r.value_bps_hz > self.values[s];
                        self.w[s] = Transmission::beam(r.w);
                        self.values[s] = r.value_bps_hz;
                    }
                }
                self.objective = average(&self.values);
                changed
            }
        }
    }

    /// Beams at the candidate trajectory `q1` and their per-slot values; `None` if some slot has
    /// no feasible beam.
    fn candidate_beams(&self, q1: &[Point2]) -> Option<(Vec<Transmission>, Vec<f64>)> {
        match self.mode {
            Beamforming::Exact => {
                let w = self.problem.transmissions(q1)?;
                let v = slot_values(self.problem, q1, &w);
                // `average` clips at 0: a slot that misses robust sensing must not count as 0.
                v.iter().all(|x| *x > f64::NEG_INFINITY).then_some((w, v))
            }
            Beamforming::Sca => {
                let mut ws = Vec::with_capacity(q1.len());
                let mut vs = Vec::with_capacity(q1.len());
                let field = self.problem.field();
                for (s, &p) in q1.iter().enumerate() {
                    let w = sub_slot_candidate(field, s, self.q[s], p, &self.w[s].beam)?;
                    vs.push(sca::slot_value(&field.at(s, p), &w));
                    ws.push(Transmission::beam(w));
                }
                Some((ws, vs))
            }
        }
    }

    /// Trajectory step with trust-region acceptance. Returns whether a step was accepted.
    fn trajectory_step(&mut self, control: &Control) -> bool {
        let d = self.problem.field().sys.max_step_m;
        let mut delta = self.delta_m;
        for _ in 0..=MAX_HALVINGS {
            if control.cancelled() || control.out_of_time() {
                return false;
            }
            self.stats.trajectory_solves += 1;
            match self.step.solve(&self.q, &self.w, delta, &control.budget()) {
                Ok(q1) => {
                    if let Some((w1, v1)) = self.candidate_beams(&q1) {
                        let j1 = average(&v1);
                        if j1 >= self.objective {
                            self.q = q1;
                            self.w = w1;
                            self.values = v1;
                            self.objective = j1;
                            self.delta_m = (2.0 * delta).min(d);
                            self.stats.trajectory_accepted += 1;
                            return true;
                        }
                    }
                }
                Err(_) => self.stats.trajectory_failed_solves += 1,
            }
            delta *= 0.5;
        }
        false
    }
}

impl Ascent for Ao<'_> {
    fn objective(&self) -> f64 {
        self.objective
    }

    fn step(&mut self, control: &Control) -> StepOutcome {
        let before = self.objective;
        self.beam_step(control);
        let beam_gain = self.objective - before;
        let moved = self.trajectory_step(control);
        // Receive step: MRC (fact 1), closed-form and implicit in `c_s` and the metrics.
        if !moved && beam_gain <= self.tolerance * before.abs().max(1e-12) {
            StepOutcome::Stalled
        } else {
            StepOutcome::Moved
        }
    }
}

/// Run `ao` from the projected straight line `line` (feasible for the region).
pub fn run(
    problem: &dyn SlotProblem,
    region: &FeasibleRegion,
    line: Vec<Point2>,
    control: &Control,
    observer: &mut dyn Observer,
) -> (Status, Vec<IterationRecord>, Solution) {
    let sys = problem.field().sys;
    match Ao::new(problem, region, sys.beamforming, line.clone()) {
        Some(mut ao) => {
            let (status, history) = drive(&mut ao, sys.max_iterations, sys.tolerance, control, observer);
            (status, history, ao.solution())
        }
        None => {
            let transmit = super::zero_transmissions(sys, line.len());
            (Status::Infeasible, Vec::new(), Solution { trajectory_m: line, transmit })
        }
    }
}
