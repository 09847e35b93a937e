//! Robust design (MODEL.md §9): the target's position known only within a disc, and passive
//! eavesdroppers with discs of their own.
//!
//! * [`disc`]: the listeners of one slot seen from one UAV position; the worst point of every
//!   disc for a beam, by a one-dimensional dense search (boundary and chord).
//! * [`arc`]: the robust arc, a fast deterministic robust beam (O(search) per slot, no conic
//!   program). It is the slot value every trajectory algorithm climbs.
//! * [`sdr`] and [`beam`]: fact 9 proper. The exchange method on the finite problem, its
//!   semidefinite relaxation (Clarabel's PSD cone), the beam taken from it and the SCA polish.
//!   It runs once per slot at the final trajectory ([`final_slot`], the final stage of
//!   [`super::slot::Robust`]): it reports the relaxation's bound (`beam_bounds_bps_hz`) and
//!   replaces the arc's beam where it finds a better one.
//!
//! Every number reported is the reported beam's worst case over the dense search of every disc
//! ([`worst_case`]); the nominal metrics are the same beams at the estimates alone.

pub mod arc;
pub mod beam;
pub mod disc;
pub mod sdr;

use crate::channel::{CVec, ChannelField};
use crate::model::units::{lin_to_db, w_to_dbm};
use crate::model::Point2;

use self::beam::{robust_beam, PointSet};
use self::disc::{DiscPoint, SlotListeners};
use self::sdr::Goal;
use super::metrics::{Metrics, PerSlot, WorstEve};
use super::slot::{bound_covers, SlotOutcome, Transmission};
use super::{Control, Infeasibility};

/// A beam's worst case in one slot at one position (the dense search of [`disc`]).
#[derive(Debug, Clone, Copy)]
pub struct WorstCase {
    pub device_snr: f64,
    /// The largest Eve SNR over every listener and disc, and where.
    pub eve_snr: f64,
    pub worst_eve: DiscPoint,
    /// The echo SNR (MRC) from the point of the UT's disc with the smallest sensing margin, and
    /// that point: the smallest echo SNR over the disc when the requirement is a rate or an SNR.
    pub echo_snr: f64,
    pub worst_sensing: Point2,
    /// The smallest `|h_e(p)ᴴw|²/c(p)` over the disc (≥ 1: sensing holds at every point).
    pub sensing_margin: f64,
    /// `||w||² + tr R`, W.
    pub power_w: f64,
    /// `tr R`, W (0 with one stream).
    pub stream_power_w: f64,
}

impl WorstCase {
    pub fn secrecy_bps_hz(&self) -> f64 {
        ((self.device_snr.ln_1p() - self.eve_snr.ln_1p()) / std::f64::consts::LN_2).max(0.0)
    }
}

/// The worst case of beam `w` in slot `s` with the UAV at `q`.
pub fn worst_case(field: &ChannelField<'_>, s: usize, q: Point2, w: &CVec) -> WorstCase {
    let view = SlotListeners::new(field, s, q);
    let probe = view.probe(w);
    let (worst_sensing, margin) = view.worst_sensing(&probe);
    let (worst_eve, eve_snr) = view.worst_eve(&probe);
    let ch = field.at(s, q);
    WorstCase {
        device_snr: ch.a * ch.h_d.dotc(w).norm_sqr(),
        eve_snr,
        worst_eve,
        echo_snr: view.echo_snr_of(&probe, &[], worst_sensing),
        worst_sensing,
        sensing_margin: margin,
        power_w: w.norm_squared(),
        stream_power_w: 0.0,
    }
}

/// The exchange reports the highest of its rounds' bounds: each relaxation drops the link
/// directions below the span tolerance, and a later round's could sit a hair below a beam. But
/// the early rounds have few points, and their bounds are loose: measured on a survey of random
/// robust scenarios, a slot at 3.4083 reported 3.5234 (3.4%) while the relaxation on its final
/// set was 3.4097 (rank ratio 3e-4), another 10.4570 against 10.5451 and 10.4580. So the bound
/// is solved once more on the exchange's final set with the whole span of its links (no
/// truncation: a valid bound on the robust optimum, since the set is a subset of the discs).
/// That bound replaces the exchange's: a truncated span can also put every round's bound below
/// the exchange's own certified beam (measured: a last slot at 2.3665 bps/Hz with the exchange's
/// bound at 2.3019 and the whole span's at 2.3669), so the lower of the two is not a bound.
/// Where the whole span cannot be solved, a bound below the certified beam is dropped.
fn tighten_bound(field: &ChannelField<'_>, s: usize, q: Point2, rb: &mut beam::RobustBeam, incumbent: &CVec, control: &Control) {
    let view = SlotListeners::new(field, s, q);
    let (h_d, a) = beam::device_link(field, s, q);
    let problem = sdr::FiniteProblem {
        h_d,
        a,
        eves: rb.points.eves.iter().map(|d| view.eve_link(d.listener, d.p)).map(|l| (l.h, l.coefficient)).collect(),
        sensing: rb.points.sensing.iter().map(|&p| view.sensing_link(p)).map(|l| (l.h, l.coefficient)).collect(),
        power_w: field.sys.power_w,
        span_tolerance: FULL_SPAN,
        extra_directions: vec![rb.w.clone(), incumbent.clone()],
        steering_links: field.sys.model == crate::model::ChannelModel::Los,
    };
    let tight = problem
        .relax(Goal::Secrecy, &[rb.w.clone(), incumbent.clone()], &control.budget())
        .ok()
        .filter(|relaxation| !relaxation.reduced_accuracy)
        .map(|relaxation| relaxation.upper.log2())
        .filter(|tight| tight.is_finite() && bound_covers(*tight, rb.value_bps_hz));
    match tight {
        Some(tight) => rb.bound_bps_hz = tight.max(rb.value_bps_hz),
        None if !bound_covers(rb.bound_bps_hz, rb.value_bps_hz) => rb.bound_bps_hz = f64::NAN,
        None => {}
    }
}

/// The span tolerance of [`tighten_bound`]'s relaxation: every direction of the links.
const FULL_SPAN: f64 = 1e-12;

/// Rounds of [`recover`]'s exchange at most.
const RECOVERY_ROUNDS: usize = 2;
/// Gaussian draws from each relaxation in [`recover`].
const RECOVERY_DRAWS: usize = 64;
/// The best candidates [`recover`] polishes in each round (besides every start).
const RECOVERY_POLISHED: usize = 4;
/// Seconds one slot's recovery may take (past them it keeps what it has): the slots it serves
/// are few, and §9's timing targets hold with it.
const RECOVERY_SECONDS: f64 = 0.5;

/// The recovery of a slot whose exchange ended more than [`RETRY_GAP`] below its bound (issue
/// 29; measured: six slots of twenty 3–6% short with Nt = 8, a 2 m disc on a moving target,
/// and one at 0 against a bound of 9.25): on the exchange's final set, the relaxation again and
/// many candidates from it (its principal eigenvector, the exact rank-two beam, 96 Gaussian
/// draws `X^{1/2}η` each scaled onto the sensing points, the slot's best beam and its
/// neighbouring slots' beams), the best few and every start polished by the tangent-bound SCA,
/// each certified by the dense search; where a polished beam dips between the set's points,
/// its violating points join the set for the next round. `rb` keeps the best certified beam;
/// its bound is the exchange's.
fn recover(field: &ChannelField<'_>, s: usize, q: Point2, rb: &mut beam::RobustBeam, neighbours: &[CVec], control: &Control) {
    let started = std::time::Instant::now();
    let out_of_budget = || control.cancelled() || control.out_of_time() || started.elapsed().as_secs_f64() > RECOVERY_SECONDS;
    let view = SlotListeners::new(field, s, q);
    let (h_d, a) = beam::device_link(field, s, q);
    let mut points = rb.points.clone();
    for round in 0..RECOVERY_ROUNDS {
        if !far_from_bound(rb) || out_of_budget() {
            break;
        }
        let budget = control.budget();
        let starts: Vec<CVec> = std::iter::once(rb.w.clone()).chain(neighbours.iter().cloned()).collect();
        let problem = sdr::FiniteProblem {
            h_d: h_d.clone(),
            a,
            eves: points.eves.iter().map(|d| view.eve_link(d.listener, d.p)).map(|l| (l.h, l.coefficient)).collect(),
            sensing: points.sensing.iter().map(|&p| view.sensing_link(p)).map(|l| (l.h, l.coefficient)).collect(),
            power_w: field.sys.power_w,
            span_tolerance: beam::RELAXATION_SPAN_TOLERANCE,
            extra_directions: starts.clone(),
            steering_links: field.sys.model == crate::model::ChannelModel::Los,
        };
        let Ok(relaxation) = problem.relax(Goal::Secrecy, std::slice::from_ref(&rb.w), &budget) else { break };
        let seed = (s as u64) << 20 | 0xC0DE << 4 | round as u64;
        let candidates = problem.candidates(Goal::Secrecy, &relaxation, &starts, seed, RECOVERY_DRAWS);
        let mut tried: Vec<CVec> = candidates.iter().take(RECOVERY_POLISHED).map(|c| c.0.clone()).collect();
        tried.extend(starts.iter().filter_map(|w| problem.best_on_ray(Goal::Secrecy, w)));
        let mut added = false;
        for w in tried {
            if out_of_budget() {
                break;
            }
            let w = problem.polish(Goal::Secrecy, w, &budget);
            let probe = view.probe(&w);
            let dips = view.sensing_dips(&probe);
            let peaks = view.eve_peaks(&probe);
            let (worst_sensing, margin) = dips.iter().copied().min_by(|x, y| x.1.total_cmp(&y.1)).expect("never empty");
            let (worst_eve, eve_snr) = peaks.iter().copied().max_by(|x, y| x.1.total_cmp(&y.1)).expect("never empty");
            if margin >= 1.0 - beam::SENSING_SLACK {
                let value = ((a * h_d.dotc(&w).norm_sqr()).ln_1p() - eve_snr.ln_1p()) / std::f64::consts::LN_2;
                if value > rb.value_bps_hz {
                    rb.w = w;
                    rb.value_bps_hz = value;
                    rb.worst_eve = worst_eve;
                    rb.worst_eve_snr = eve_snr;
                    rb.worst_sensing = worst_sensing;
                    rb.min_sensing_margin = margin;
                }
                continue;
            }
            // It dips between the set's points: its dips join the set.
            for &(p, m) in &dips {
                if m < 1.0 - beam::SENSING_SLACK && !points.has_sensing(p) {
                    points.sensing.push(p);
                    added = true;
                }
            }
            let finite_eve = points.eves.iter().map(|d| view.eve_snr(&probe, d.listener, d.p)).fold(0.0, f64::max);
            for &(d, v) in &peaks {
                if v > finite_eve * (1.0 + beam::EVE_SLACK) && !points.has_eve(&d) {
                    points.eves.push(d);
                    added = true;
                }
            }
        }
        if !added {
            break;
        }
        rb.points = points.clone();
    }
    tighten_bound(field, s, q, rb, &rb.w.clone(), control);
}

/// The robust value of beam `w` (without `[·]⁺`), or `None` if it misses robust sensing (to
/// 1e-9) somewhere on the UT's disc.
pub fn beam_value(field: &ChannelField<'_>, s: usize, q: Point2, w: &CVec) -> Option<f64> {
    let wc = worst_case(field, s, q, w);
    (wc.sensing_margin >= 1.0 - beam::SENSING_SLACK).then(|| (wc.device_snr.ln_1p() - wc.eve_snr.ln_1p()) / std::f64::consts::LN_2)
}

/// Exchange rounds of the final fact-9 stage per slot (its set starts dense: the arc's points).
const FINAL_ROUNDS: usize = 6;
/// Sensing seeds of the final stage per period of the pattern's fastest harmonic.
const SEED_SENSING_PER_PERIOD: f64 = 4.0;

/// The points of the robust arc at `q` and the worst points of `w`: the first finite set of the
/// final stage, dense enough that one or two exchange rounds settle it.
pub(crate) fn seed_points(field: &ChannelField<'_>, s: usize, q: Point2, wc: &WorstCase) -> PointSet {
    let view = SlotListeners::new(field, s, q);
    let mut eves: Vec<DiscPoint> = arc::disc_points(&view, 0).into_iter().map(|p| DiscPoint { listener: 0, p }).collect();
    for e in 1..view.listener_count() {
        eves.extend(arc::disc_points(&view, e).into_iter().map(|p| DiscPoint { listener: e, p }));
    }
    eves.push(wc.worst_eve);
    // Sensing at four points per period of the pattern's fastest harmonic: a finite solution
    // then dips little between them, and the exchange settles in a round or two.
    let mut sensing: Vec<Point2> =
        if view.radius(0) > 0.0 { arc::boundary_points(&view, view.estimate(0), view.radius(0), SEED_SENSING_PER_PERIOD) } else { vec![view.estimate(0)] };
    sensing.push(wc.worst_sensing);
    PointSet { eves, sensing }
}

/// Fact 9 at the final position of slot `s`: the exchange method on the relaxation from the
/// arc's points, with `incumbent` (the algorithm's beam) in the span. Secrecy beams are replaced
/// when the relaxation's beam is better; `mrt` keeps its own beam. The bound is the relaxation's.
pub(crate) fn final_slot(
    field: &ChannelField<'_>,
    s: usize,
    q: Point2,
    incumbent: &Transmission,
    neighbours: &[&Transmission],
    keep_incumbent: bool,
    control: &Control,
) -> SlotOutcome {
    let unchanged = |bound_bps_hz: Option<f64>, points: usize| SlotOutcome { tx: incumbent.clone(), finished: bound_bps_hz.is_some(), bound_bps_hz, points };
    let incumbent = &incumbent.beam;
    let wc = worst_case(field, s, q, incumbent);
    let seeds = seed_points(field, s, q, &wc);
    let seeded = seeds.len();
    if control.cancelled() || control.out_of_time() {
        return unchanged(None, seeded);
    }
    match robust_beam(field, Goal::Secrecy, s, q, Some(&seeds), std::slice::from_ref(incumbent), FINAL_ROUNDS, &control.budget()) {
        Ok(mut rb) => {
            let running = || !(control.cancelled() || control.out_of_time());
            // The whole span's relaxation is solved where the exchange's bound does not settle
            // the slot: more than 1% above its beam (then it decides the recovery and the
            // status), or below it (then it is no bound). Elsewhere it costs most of a Rician
            // slot's final stage (complex programs on the whole span) for a bound within 1%.
            let unsettled = far_from_bound(&rb) || rb.bound_bps_hz.is_nan() || rb.bound_bps_hz < rb.value_bps_hz;
            if !keep_incumbent && running() && unsettled {
                tighten_bound(field, s, q, &mut rb, incumbent, control);
            }
            // From the estimates, then from the seeds again with the best beam so far in the span.
            for warm in [None, Some(&seeds)] {
                if keep_incumbent || !far_from_bound(&rb) || !running() {
                    break;
                }
                exchange_again(field, s, q, warm, incumbent, &mut rb, control);
                tighten_bound(field, s, q, &mut rb, incumbent, control);
            }
            if !keep_incumbent && far_from_bound(&rb) && running() {
                let others: Vec<CVec> = neighbours.iter().map(|t| t.beam.clone()).collect();
                recover(field, s, q, &mut rb, &others, control);
            }
            let incumbent_value = beam_value(field, s, q, incumbent);
            let better = !keep_incumbent && incumbent_value.is_none_or(|v| rb.value_bps_hz > v);
            // The slot's secrecy is `[·]⁺` of the value the relaxation bounds, so its bound is too:
            // a slot no beam can keep secret has bound 0, not the relaxation's negative log.
            // A bound below the beam reported for the slot is no bound (it was not solved where
            // that beam lives): the slot is then reported without one.
            let reported = if better { rb.value_bps_hz } else { incumbent_value.unwrap_or(rb.value_bps_hz) };
            let bound_bps_hz = (rb.bound_bps_hz.is_finite() && bound_covers(rb.bound_bps_hz, reported)).then_some(rb.bound_bps_hz.max(0.0));
            if better {
                SlotOutcome { tx: Transmission::beam(rb.w), finished: bound_bps_hz.is_some(), bound_bps_hz, points: rb.points.len() }
            } else {
                unchanged(bound_bps_hz, rb.points.len())
            }
        }
        Err(_) => unchanged(None, seeded),
    }
}

/// A final beam further than this fraction below its slot's bound gets a second exchange.
const RETRY_GAP: f64 = 0.01;

fn far_from_bound(rb: &beam::RobustBeam) -> bool {
    rb.bound_bps_hz.is_finite() && rb.bound_bps_hz > 0.0 && rb.bound_bps_hz - rb.value_bps_hz.max(0.0) > RETRY_GAP * rb.bound_bps_hz
}

/// The exchange from the arc's dense seeds can settle on a set whose relaxation's beam misses
/// the disc between its points, and then keeps the incumbent: seen with several devices, a
/// sub-slot 7.9% below its bound whose exchange from the estimates alone (a sparser set, other
/// relaxation beams) reached 0.1% of that bound in 5 relaxations, and another 1.6% below whose
/// seeded exchange with the better beam in its span reached 0.2%. So a slot that ends further
/// than [`RETRY_GAP`] from its bound runs the exchange again from `warm` (`None`: the
/// estimates) with the incumbent and the best beam so far in its span; the better certified
/// beam is kept and the lower consistent bound reported (each relaxes the same slot problem).
fn exchange_again(field: &ChannelField<'_>, s: usize, q: Point2, warm: Option<&PointSet>, incumbent: &CVec, rb: &mut beam::RobustBeam, control: &Control) {
    let candidates = [incumbent.clone(), rb.w.clone()];
    let Ok(again) = robust_beam(field, Goal::Secrecy, s, q, warm, &candidates, FINAL_ROUNDS, &control.budget()) else { return };
    let best_value = rb.value_bps_hz.max(again.value_bps_hz);
    // A bound below a certified beam of the other exchange was not solved to its optimum.
    let bound_bps_hz = [rb.bound_bps_hz, again.bound_bps_hz]
        .into_iter()
        .filter(|b| b.is_finite() && *b >= best_value)
        .fold(f64::INFINITY, f64::min);
    if again.value_bps_hz > rb.value_bps_hz {
        *rb = again;
    }
    rb.bound_bps_hz = if bound_bps_hz.is_finite() { bound_bps_hz } else { f64::NAN };
}

/// Worst-case metrics of MODEL.md §9 from each slot's worst case.
pub fn robust_metrics(worst: &[WorstCase]) -> Metrics {
    let col = |f: &dyn Fn(&WorstCase) -> f64| worst.iter().map(f).collect::<Vec<f64>>();
    super::metrics::from_per_slot(PerSlot {
        device_rate_bps_hz: Some(col(&|w| w.device_snr.ln_1p() / std::f64::consts::LN_2)),
        eve_rate_bps_hz: Some(col(&|w| w.eve_snr.ln_1p() / std::f64::consts::LN_2)),
        echo_snr_db: Some(col(&|w| lin_to_db(w.echo_snr))),
        tx_power_dbm: Some(col(&|w| w_to_dbm(w.power_w))),
        worst_eve: Some(worst.iter().map(|w| WorstEve { eve: w.worst_eve.listener, position_m: w.worst_eve.p }).collect()),
        secrecy_rate_bps_hz: col(&|w| w.secrecy_bps_hz()),
        sensing_rate_bps_hz: col(&|w| w.echo_snr.ln_1p() / std::f64::consts::LN_2),
        ..PerSlot::default()
    })
}

/// Positions tried per slot by [`diagnose`]: rings around the target within the nominal disc.
const DIAGNOSIS_RINGS: usize = 8;
const DIAGNOSIS_ANGLES: usize = 24;

/// Why no trajectory met robust sensing (fact 10): the slots where no position tried (rings
/// around the target within the slot's reach and its nominal disc) meets it, with the best
/// worst-case sensing rate found there.
pub fn diagnose(field: &ChannelField<'_>, region: &super::region::FeasibleRegion, control: &Control) -> Infeasibility {
    let sys = field.sys;
    let nominal = region.diagnose(field, control);
    if !nominal.slots.is_empty() || sys.slots == 0 {
        return nominal; // sensing fails even at the estimates
    }
    let d = sys.max_step_m;
    let reach = |s: usize, q: Point2| {
        let from_start = (q[0] - sys.start_m[0]).hypot(q[1] - sys.start_m[1]);
        let to_end = (q[0] - sys.end_m[0]).hypot(q[1] - sys.end_m[1]);
        from_start <= s as f64 * d * (1.0 + 1e-12) + 1e-9 && to_end <= (sys.slots - s) as f64 * d * (1.0 + 1e-12) + 1e-9
    };
    let mut slots = Vec::new();
    let mut rates = Vec::new();
    for s in 0..sys.slots {
        if control.out_of_time() {
            break;
        }
        let target = sys.target_m[s];
        let radius = region.sensing_radius_m[s].min(4.0 * sys.altitude_m + 4.0 * sys.listeners[0].radius_m);
        let mut feasible = false;
        let mut best: f64 = 0.0;
        let mut best_q: Option<Point2> = None;
        let mut tried = false;
        for i in 0..=DIAGNOSIS_RINGS {
            let rho = radius * i as f64 / DIAGNOSIS_RINGS as f64;
            let angles = if i == 0 { 1 } else { DIAGNOSIS_ANGLES };
            for k in 0..angles {
                let t = 2.0 * std::f64::consts::PI * k as f64 / angles as f64;
                let q = [target[0] + rho * t.cos(), target[1] + rho * t.sin()];
                if !reach(s, q) {
                    continue;
                }
                tried = true;
                if arc::fitted_arc_beam(field, super::slot::BeamRule::Exact, s, q).is_some() {
                    feasible = true;
                    break;
                }
                let rate = arc::best_sensing_rate(field, s, q);
                if best_q.is_none() || rate > best {
                    best = rate;
                    best_q = Some(q);
                }
            }
            if feasible {
                break;
            }
        }
        // The scan uses the fitted shape alone (a relaxation per position would take minutes);
        // fact 10's test decides at the scan's best position.
        if !feasible && !control.out_of_time() {
            feasible = best_q.is_some_and(|q| arc::arc_beam(field, super::slot::BeamRule::Exact, s, q).is_some());
        }
        if tried && !feasible {
            slots.push(s + 1);
            rates.push(best);
        }
    }
    let reason = if slots.is_empty() {
        "each slot alone can meet robust sensing somewhere it can reach, but no single trajectory found meets it in every slot".to_string()
    } else {
        format!(
            "robust sensing (every point of the target's {} m disc) cannot be met in some slots from any position tried within reach",
            sys.listeners[0].radius_m
        )
    };
    Infeasibility { reason, slots, best_sensing_rate_bps_hz: rates, required_sensing_rate_bps_hz: super::region::required_rate(sys) }
}
