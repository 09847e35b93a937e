//! The robust beam of one slot (MODEL.md fact 9) by the exchange method.
//!
//! For a fixed UAV position the semi-infinite problem has a constraint per point of every disc.
//! Keep a finite set of points ([`PointSet`]), solve the finite problem ([`super::sdr`]), search
//! every disc for the point where the beam is worst ([`super::disc`]), add it if it is worse than
//! the set by more than the tolerance, and repeat. The beam returned is certified on the whole
//! disc by that search: its sensing margin is at least `1 − SENSING_SLACK` everywhere, and its
//! value is computed with the worst Eve point found, never with the finite set's.
//!
//! Warm start: the set of a nearby position (the previous iterate of the same slot) is usually
//! already the active set, so one relaxation per call is the common case.

use crate::channel::{CVec, ChannelField};
use crate::model::Point2;
use crate::solver::conic::Budget;

use super::disc::{DiscPoint, SlotListeners};
use super::sdr::{FiniteProblem, Goal, Multipliers, RelaxationFailure};

/// A beam whose worst sensing margin is below `1 − SENSING_SLACK` adds the worst point; a beam
/// returned meets sensing to this, and the relaxation's bound covers it.
pub const SENSING_SLACK: f64 = super::sdr::CERTIFIED_SENSING_SLACK;
/// A worst Eve SNR above the finite set's by more than this (relative) adds the worst point.
/// It bounds only how far the exchange may stop from the semi-infinite optimum (about 1e-5 of
/// the Eve rate); the value returned is always against the worst point itself.
pub const EVE_SLACK: f64 = 1e-5;
/// Exchange rounds at most per call.
pub const MAX_ROUNDS: usize = 40;
/// The exchange stops once its best certified beam is within this fraction of the lowest bound.
const CLOSE_ENOUGH: f64 = 5e-3;
/// The relaxation works in the span of the device, the incumbents and the dominant directions of
/// the finite set's links: singular values below this fraction of the largest are dropped (they
/// carry under 1e-10 of any link's gain; the cost of the PSD cone grows with the sixth power of
/// the span's dimension).
pub(crate) const RELAXATION_SPAN_TOLERANCE: f64 = 1e-5;
/// Weights of the best certified beam in the blends tried when the relaxation's beam misses
/// sensing somewhere on the disc.
const BLENDS: [f64; 3] = [0.1, 0.3, 0.6];
/// Two points closer than this are the same point, m.
const SAME_POINT_M: f64 = 1e-9;

/// The finite set of the exchange method: Eve points (any listener) and sensing points (the
/// UT's disc).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PointSet {
    pub eves: Vec<DiscPoint>,
    pub sensing: Vec<Point2>,
}

impl PointSet {
    /// Every listener's estimate as an Eve point and the UT disc's seeds as sensing points.
    pub fn initial(view: &SlotListeners<'_, '_>) -> Self {
        PointSet {
            eves: (0..view.listener_count()).map(|e| DiscPoint { listener: e, p: view.estimate(e) }).collect(),
            sensing: view.sensing_seeds(),
        }
    }

    pub fn len(&self) -> usize {
        self.eves.len() + self.sensing.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub(crate) fn has_eve(&self, d: &DiscPoint) -> bool {
        self.eves.iter().any(|e| e.listener == d.listener && dist(e.p, d.p) < SAME_POINT_M)
    }

    pub(crate) fn has_sensing(&self, p: Point2) -> bool {
        self.sensing.iter().any(|s| dist(*s, p) < SAME_POINT_M)
    }
}

fn dist(a: Point2, b: Point2) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// A certified robust beam of one slot at one position.
#[derive(Debug, Clone)]
pub struct RobustBeam {
    /// √W, `||w||² ≤ P`.
    pub w: CVec,
    /// `log2(1 + γ_d) − log2(1 + γ_e*)` with the worst Eve point of every disc, bps/Hz
    /// (without `[·]⁺`; for `mrt` beams too).
    pub value_bps_hz: f64,
    /// The relaxation's bound on the robust optimum at this position (`log2` of its `2^R`),
    /// bps/Hz; for `mrt` beams the secrecy bound is not computed and this is `NaN`.
    pub bound_bps_hz: f64,
    /// The point that sets the Eve rate, and that rate's SNR.
    pub worst_eve: DiscPoint,
    pub worst_eve_snr: f64,
    /// The smallest sensing margin over the UT's disc (≥ 1 − [`SENSING_SLACK`]) and where.
    pub worst_sensing: Point2,
    pub min_sensing_margin: f64,
    /// The exchange's final set (warm start for a nearby position).
    pub points: PointSet,
    /// Multipliers of the last relaxation, for the envelope gradient.
    pub multipliers: Multipliers,
    /// The Eve and sensing links of the last relaxation's set, in its order.
    pub eve_points: Vec<DiscPoint>,
    pub sensing_points: Vec<Point2>,
    /// Relaxations solved.
    pub relaxations: usize,
}

/// Why a slot has no robust beam at a position.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum NoBeam {
    /// Robust sensing cannot be met here (fact 10): the finite set's links alone are infeasible.
    Infeasible,
    /// No certified beam within the rounds and the budget (numerical trouble or time).
    Uncertified(&'static str),
}

/// The device this beam serves in slot `s`: `h_d` at the UAV position and its SNR coefficient.
pub fn device_link(field: &ChannelField<'_>, s: usize, q: Point2) -> (CVec, f64) {
    let ch = field.at(s, q);
    (ch.h_d, ch.a)
}

/// The robust beam of slot `s` at `q` for `goal`, from the finite set `warm` (a set found at a
/// nearby position, or the points of the robust arc) or [`PointSet::initial`]. `incumbents`
/// are beams the relaxation's span must contain, so that its bound holds for them too.
pub fn robust_beam(
    field: &ChannelField<'_>,
    goal: Goal,
    s: usize,
    q: Point2,
    warm: Option<&PointSet>,
    incumbents: &[CVec],
    max_rounds: usize,
    budget: &Budget,
) -> Result<RobustBeam, NoBeam> {
    let view = SlotListeners::new(field, s, q);
    let (h_d, a) = device_link(field, s, q);
    let mut points = warm.cloned().unwrap_or_else(|| PointSet::initial(&view));
    if points.sensing.is_empty() {
        points.sensing = view.sensing_seeds();
    }
    let mut relaxations = 0;
    let mut bound = f64::INFINITY;
    let mut reported_bound = f64::NEG_INFINITY;
    let mut best: Option<RobustBeam> = None;
    let mut failure = "no certified beam";
    let value_of = |w: &CVec, eve_snr: f64| ((a * h_d.dotc(w).norm_sqr()).ln_1p() - eve_snr.max(0.0).ln_1p()) / std::f64::consts::LN_2;
    // A candidate is certified by the dense search of every disc, or not kept.
    let certify = |w: &CVec, points: &PointSet, relaxation_multipliers: &Multipliers, relaxations: usize| -> Option<RobustBeam> {
        let probe = view.probe(w);
        let (worst_sensing, margin) = view.worst_sensing(&probe);
        let (worst_eve, eve_snr) = view.worst_eve(&probe);
        (margin >= 1.0 - SENSING_SLACK).then(|| RobustBeam {
            w: w.clone(),
            value_bps_hz: value_of(w, eve_snr),
            bound_bps_hz: f64::NAN,
            worst_eve,
            worst_eve_snr: eve_snr,
            worst_sensing,
            min_sensing_margin: margin,
            multipliers: relaxation_multipliers.clone(),
            eve_points: points.eves.clone(),
            sensing_points: points.sensing.clone(),
            points: points.clone(),
            relaxations,
        })
    };
    let keep_better = |best: &mut Option<RobustBeam>, candidate: Option<RobustBeam>| {
        if let Some(c) = candidate {
            if best.as_ref().is_none_or(|b| c.value_bps_hz > b.value_bps_hz) {
                *best = Some(c);
            }
        }
    };
    // The incumbents are certified candidates from the start: the exchange only ever improves
    // on the algorithm's own beam, and a slot whose relaxation beams all dip keeps it.
    for w in incumbents {
        keep_better(&mut best, certify(w, &points, &Multipliers::default(), 0));
    }
    for round in 0..max_rounds.min(MAX_ROUNDS) {
        let eves: Vec<_> = points.eves.iter().map(|d| view.eve_link(d.listener, d.p)).collect();
        let sensing: Vec<_> = points.sensing.iter().map(|&p| view.sensing_link(p)).collect();
        let problem = FiniteProblem {
            h_d: h_d.clone(),
            a,
            eves: eves.iter().map(|l| (l.h.clone(), l.coefficient)).collect(),
            sensing: sensing.iter().map(|l| (l.h.clone(), l.coefficient)).collect(),
            power_w: field.sys.power_w,
            span_tolerance: RELAXATION_SPAN_TOLERANCE,
            extra_directions: incumbents.to_vec(),
            steering_links: field.sys.model == crate::model::ChannelModel::Los,
        };
        relaxations += 1;
        // Witnesses of the relaxation's optimum: the incumbents and the best certified beam.
        let witnesses: Vec<CVec> = incumbents.iter().cloned().chain(best.iter().map(|b| b.w.clone())).collect();
        let mut relaxation = match problem.relax(goal, &witnesses, budget) {
            Ok(r) => r,
            Err(RelaxationFailure::Infeasible) => return Err(NoBeam::Infeasible),
            Err(RelaxationFailure::Failed(why)) => {
                failure = why;
                break;
            }
        };
        let seed = (s as u64) << 16 | round as u64;
        // The best certified beam so far starts the polish: it meets every point of the disc.
        let starts: Vec<CVec> = best.iter().map(|b| b.w.clone()).chain(incumbents.iter().cloned()).collect();
        let Some(w) = problem.beam_from(goal, &relaxation, &starts, seed, budget) else {
            failure = "no feasible beam from the relaxation";
            break;
        };
        let probe = view.probe(&w);
        let dips = view.sensing_dips(&probe);
        let peaks = view.eve_peaks(&probe);
        let (worst_sensing, margin) = dips.iter().copied().min_by(|a, b| a.1.total_cmp(&b.1)).expect("never empty");
        let (worst_eve, eve_snr) = peaks.iter().copied().max_by(|a, b| a.1.total_cmp(&b.1)).expect("never empty");
        let finite_eve = points.eves.iter().map(|d| view.eve_snr(&probe, d.listener, d.p)).fold(0.0, f64::max);
        let value = value_of(&w, eve_snr);
        if margin >= 1.0 - SENSING_SLACK && goal == Goal::Secrecy && problem.beats(goal, &relaxation, &w) {
            // The relaxation's own beam beats its bound: the solve was inexact (sdr.rs).
            match problem.relax_again(goal, &w, budget) {
                Ok(again) => relaxation = again,
                Err(_) => relaxation.reduced_accuracy = true,
            }
        }
        // Every round's relaxation bounds the semi-infinite optimum, but only up to the error of
        // its span (links below RELAXATION_SPAN_TOLERANCE dropped), which differs from round to
        // round: measured, a later round's bound was 5e-5 (relative) below an earlier one's with
        // more points. The lowest decides when to stop; the highest is the bound reported, so no
        // single round's truncation puts the bound below a beam.
        if goal == Goal::Secrecy && !relaxation.reduced_accuracy {
            bound = bound.min(relaxation.upper.log2());
            reported_bound = reported_bound.max(relaxation.upper.log2());
        }
        if margin >= 1.0 - SENSING_SLACK {
            if best.as_ref().is_none_or(|b| value > b.value_bps_hz) {
                best = Some(RobustBeam {
                    w: w.clone(),
                    value_bps_hz: value,
                    bound_bps_hz: bound,
                    worst_eve,
                    worst_eve_snr: eve_snr,
                    worst_sensing,
                    min_sensing_margin: margin,
                    multipliers: relaxation.multipliers.clone(),
                    eve_points: points.eves.clone(),
                    sensing_points: points.sensing.clone(),
                    points: points.clone(),
                    relaxations,
                });
            }
        } else if let Some(b) = best.as_ref().map(|b| b.w.clone()) {
            // The relaxation's beam dips between the set's points by a hair: blends with the
            // best certified beam keep most of its gain and are certified in turn. (A blend of
            // two beams within the power budget is within it.)
            for t in BLENDS {
                let blend: CVec = w.scale(1.0 - t) + b.scale(t);
                keep_better(&mut best, certify(&blend, &points, &relaxation.multipliers, relaxations));
            }
        }
        if let Some(b) = best.as_ref() {
            if goal == Goal::DeviceGain || b.value_bps_hz >= bound - CLOSE_ENOUGH * bound.abs().max(1.0) {
                break;
            }
        }
        // Every violating local extremum joins the set, not just the worst: the dips and peaks
        // of one pattern move little from round to round, so one round settles several.
        let mut added = false;
        for &(p, m) in &dips {
            if m < 1.0 - SENSING_SLACK && !points.has_sensing(p) {
                points.sensing.push(p);
                added = true;
            }
        }
        for &(d, v) in &peaks {
            if v > finite_eve * (1.0 + EVE_SLACK) && !points.has_eve(&d) {
                points.eves.push(d);
                added = true;
            }
        }
        if !added {
            break;
        }
    }
    match best {
        Some(mut b) => {
            b.bound_bps_hz = if goal == Goal::Secrecy && reported_bound.is_finite() { reported_bound } else { f64::NAN };
            b.relaxations = relaxations;
            b.points = points;
            Ok(b)
        }
        None => Err(NoBeam::Uncertified(failure)),
    }
}
