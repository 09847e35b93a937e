//! The sensing stream against discs and passive eavesdroppers (MODEL.md §9 with §10).
//!
//! **The slot value the ascents climb** ([`design`]) is the best honest worst case of a few
//! structured transmissions built on the robust arc of [`crate::solver::robust::arc`]: its
//! sensing shape `ŝ` (a pattern in the listeners' span `S` fitted to the sensing threshold over
//! the UT's disc) and `v̂`, the part of `h_d` outside `S` that no listener hears. The stream runs
//! along `ŝ⊥`, the part of `ŝ` orthogonal to `h_d` (it never reaches the device), with power
//! `p`; the beam is `w = √τ·u·ŝ + √(P − p − τ)·v̂`:
//!
//! * `p = 0`: the single-stream robust arc itself, so the value is never below it;
//! * `p = 1/m⊥` (`m⊥` the smallest sensing margin of `ŝ⊥` over the disc per unit power): the
//!   stream senses the whole disc alone and `τ` is fact 3's on the arc with the Eve jammed;
//! * half of that, the beam's `τ` carrying the other half of the sensing.
//!
//! Each candidate is judged by the dense search of [`crate::solver::robust::disc`] (the worst
//! point of every disc for the pair `(w, R)`: the SINR of an Eve still peaks on its disc's
//! boundary or chord, the echo still dips on the boundary), never by the model that built it.
//!
//! **The final stage** ([`final_slot`]) certifies each slot: the value is at most the secrecy
//! capacity at the estimates (fact 12, the smallest over the Eves) and fact 13's relaxation at
//! the UT's estimate (the robust problem has more constraints). Where those leave a gap, fact 14
//! with the exchange method: a finite set of points, the grid bound of [`super::sdp`] on it (a
//! bound on the robust optimum: dropping points relaxes), the worst points of its design added,
//! and the best certified design kept.
//!
//! **Under an angle-CRB limit** (MODEL.md §11, fact 17 over the discs) the sensing margin is the
//! CRB's, `(F − |G|²/E)/κ` at the worst point of the UT's disc
//! ([`SlotListeners::tx_worst_angle`]). The arc's designs keep fact 16's threshold on the echo,
//! which is sufficient (the information is at least `Q·aᴴR_x a`), and fact 17's nulling design
//! at the estimate joins them with a stronger identifying stream ([`nulling_designs`]). In the
//! final stage the UT's points are angle points (fact 17's LMI), the cheap bounds ask no
//! sensing, and a design a little short of the limit on the disc is moved onto it by shifting
//! power to its stream ([`super::sdp::shift_to_stream`]).

use crate::channel::{CVec, ChannelField, C64};
use crate::model::Point2;

use super::sdp::StreamProblem;
use crate::solver::crb::AngleLink;
use crate::solver::beam::{arc_optimum, ArcGeometry, ArcOptimum, BeamCoefficients};
use crate::solver::iterate::Control;
use crate::solver::robust::arc::{self, boundary_points, disc_points};
use crate::solver::robust::beam::SENSING_SLACK;
use crate::solver::robust::disc::{DiscPoint, SlotListeners};
use crate::solver::robust::sdr::FiniteProblem;
use crate::solver::robust::WorstCase;
use crate::solver::slot::{bound_covers, BeamRule, SlotOutcome, Transmission};

/// A robust design of one slot at one position and its honest worst-case value.
#[derive(Debug, Clone)]
pub struct RobustDesign {
    pub tx: Transmission,
    /// bps/Hz, without `[·]⁺`.
    pub value_bps_hz: f64,
}

/// The worst case of `tx` in slot `s` with the UAV at `q` over every disc (dense search).
/// Under an angle-CRB limit the sensing margin is the CRB's over the disc
/// ([`SlotListeners::tx_worst_angle`]), and the echo SNR is the echo's at that worst point.
pub fn worst_case(field: &ChannelField<'_>, s: usize, q: Point2, tx: &Transmission) -> WorstCase {
    let view = SlotListeners::new(field, s, q);
    let probe = view.tx_probe(tx);
    let (worst_sensing, margin) = if field.sys.angle_crb_limited { view.tx_worst_angle(tx) } else { view.tx_worst_sensing(&probe) };
    let (worst_eve, eve_snr) = view.tx_worst_eve(&probe);
    let ch = field.at(s, q);
    WorstCase {
        device_snr: ch.a * ch.h_d.dotc(&tx.beam).norm_sqr() / (1.0 + ch.a * tx.stream_gain(&ch.h_d)),
        eve_snr,
        worst_eve,
        echo_snr: view.echo_snr(&probe, worst_sensing),
        worst_sensing,
        sensing_margin: margin,
        power_w: tx.power_w(),
        stream_power_w: tx.stream_power_w(),
    }
}

/// The robust value of `tx` (without `[·]⁺`), or `None` if it misses robust sensing somewhere
/// on the UT's disc (to [`SENSING_SLACK`]).
pub fn value_of(field: &ChannelField<'_>, s: usize, q: Point2, tx: &Transmission) -> Option<f64> {
    let wc = worst_case(field, s, q, tx);
    (wc.sensing_margin >= 1.0 - SENSING_SLACK).then(|| (wc.device_snr.ln_1p() - wc.eve_snr.ln_1p()) / std::f64::consts::LN_2)
}

/// `v` with its part along `h` removed, normalised; `None` if nothing is left.
fn orthogonal_unit(v: &CVec, h: &CVec) -> Option<CVec> {
    let h2 = h.norm_squared();
    let part = if h2 > 0.0 { v - h * (h.dotc(v) / C64::from(h2)) } else { v.clone() };
    let n = part.norm();
    (n > 1e-9 * v.norm().max(1e-300)).then(|| part / C64::from(n))
}

/// The beam's part outside the shape below this fraction of the beam is rounding.
const V_HAT_FLOOR: f64 = 1e-6;

/// The slot value of the module docs: the best honest worst case among the robust arc and its
/// stream variants; `None` where robust sensing cannot be met (the same positions as with one
/// stream, fact 15; under a CRB limit, where none of the designs below meets it).
///
/// Under an angle-CRB limit (MODEL.md §11) the arc's designs meet fact 16's threshold on the echo,
/// which is sufficient (the information is at least `Q` times the echo's gain), and
/// [`nulling_designs`] adds fact 17's: they may meet the limit where one stream cannot.
pub fn design(field: &ChannelField<'_>, s: usize, q: Point2) -> Option<RobustDesign> {
    let on_arc = arc::arc_beam(field, BeamRule::Exact, s, q).map(|single| arc_designs(field, s, q, single));
    if !field.sys.angle_crb_limited {
        return on_arc;
    }
    on_arc.into_iter().chain(nulling_designs(field, s, q)).max_by(|a, b| a.value_bps_hz.total_cmp(&b.value_bps_hz))
}

/// Identifying-stream shares of `P` [`nulling_designs`] tries, smallest first: fact 17's
/// `ε = 1e-9·P` makes the estimate's reflection identifiable, and a disc needs more (the beam
/// that nulls the estimate's `a` does not null its neighbours').
const NULLING_STREAM_SHARES: [f64; 8] = [1e-9, 1e-7, 1e-5, 1e-4, 1e-3, 1e-2, 0.1, 0.5];

/// Fact 17's nulling design at the UT's estimate ([`super::nulling`]), its identifying stream
/// raised through [`NULLING_STREAM_SHARES`] (the beam keeping the rest of the power), each judged
/// by the dense search over every disc; the best that meets the limit over the UT's disc.
fn nulling_designs(field: &ChannelField<'_>, s: usize, q: Point2) -> Option<RobustDesign> {
    let ch = field.at(s, q);
    let p = field.sys.power_w;
    let link = AngleLink::of_target(field, s, q);
    let (nulled, _) = super::nulling::nulling_design(&ch.h_d, ch.a, &link, p)?;
    let unit_stream = nulled.stream.first().map(|r| r / C64::from(r.norm()))?;
    let unit_beam = &nulled.beam / C64::from(nulled.beam.norm());
    let mut best: Option<RobustDesign> = None;
    for share in NULLING_STREAM_SHARES {
        let tx = Transmission { beam: &unit_beam * C64::from((p * (1.0 - share)).sqrt()), stream: vec![&unit_stream * C64::from((p * share).sqrt())] };
        if let Some(v) = value_of(field, s, q, &tx) {
            if best.as_ref().is_none_or(|b| v > b.value_bps_hz) {
                best = Some(RobustDesign { tx, value_bps_hz: v });
            }
        }
    }
    best
}

/// The robust arc's design and its stream variants (module docs), from the arc's beam.
fn arc_designs(field: &ChannelField<'_>, s: usize, q: Point2, single: arc::ArcBeam) -> RobustDesign {
    let sys = field.sys;
    let mut best = RobustDesign { tx: Transmission::beam(single.w.clone()), value_bps_hz: single.value_bps_hz };
    let ch = field.at(s, q);
    let shape = &single.shape;
    let Some(perp) = orthogonal_unit(shape, &ch.h_d) else { return best };
    // The beam's frame: u·√τ = ŝᴴw and the part outside the span, √(P − τ)·v̂.
    let along = shape.dotc(&single.w);
    let rest = &single.w - shape * along;
    // Where the arc put (nearly) all its power on ŝ the rest is rounding, no direction: without
    // v̂ then. Otherwise v̂ is taken orthogonal to ŝ once more, so the budget holds exactly.
    let v_hat = (rest.norm() > V_HAT_FLOOR * single.w.norm()).then(|| orthogonal_unit(&rest, shape)).flatten();
    let unit = if along.norm() > 0.0 { along / C64::from(along.norm()) } else { C64::from(1.0) };
    let view = SlotListeners::new(field, s, q);
    let perp_probe = view.probe(&perp);
    let (_, m_perp) = view.worst_sensing(&perp_probe);
    if m_perp.is_nan() || m_perp <= 0.0 {
        return best;
    }
    let p_all = 1.0 / m_perp * (1.0 + 1e-9);
    // The shape's own margin and leakage per unit τ (what the single-stream arc used), and the
    // stream's jamming at the shape's worst Eve point.
    let shape_probe = view.probe(shape);
    let (_, m_shape) = view.worst_sensing(&shape_probe);
    let (worst_eve, k_shape) = view.worst_eve(&shape_probe);
    let jam = view.eve_snr(&perp_probe, worst_eve.listener, worst_eve.p);
    let rho = shape.dotc(&ch.h_d).norm();
    let nu = v_hat.as_ref().map_or(0.0, |v| v.dotc(&ch.h_d).norm());
    let geo = ArcGeometry { eve_gain_max: 1.0, rho_abs: rho, nu };
    let build = |tau: f64, p: f64| -> Transmission {
        let mut w = shape * (unit * tau.max(0.0).sqrt());
        if let Some(v) = &v_hat {
            // v̂ carries h_d's phase as the single-stream arc built it.
            w += v * C64::from((sys.power_w - p - tau).max(0.0).sqrt());
        }
        Transmission { beam: w, stream: vec![&perp * C64::from(p.sqrt())] }
    };
    for share in [1.0, 0.5] {
        let p = p_all * share;
        if p >= sys.power_w {
            continue;
        }
        // Sensing left to the beam, conservatively: τ·m_shape + p·m⊥ ≥ 1.
        let tau_min = if share < 1.0 && m_shape > 0.0 { (1.0 - p * m_perp) / m_shape } else { 0.0 };
        let coef = BeamCoefficients { a: ch.a, b: k_shape / (1.0 + p * jam), c: tau_min, power_w: sys.power_w - p };
        let tau = match arc_optimum(&geo, &coef) {
            ArcOptimum::Feasible { tau, .. } => tau,
            ArcOptimum::Infeasible { .. } => continue,
        };
        let tx = build(tau, p);
        if let Some(v) = value_of(field, s, q, &tx) {
            if v > best.value_bps_hz {
                best = RobustDesign { tx, value_bps_hz: v };
            }
        }
    }
    best
}

/// Exchange rounds of the final stage at most.
const ROUNDS: usize = 4;
/// A slot this close (relative, on the rate) to its cheap bounds needs no exchange.
const CERTIFIED_GAP: f64 = 1e-3;
/// An Eve SINR above the finite set's by more than this (relative) adds its point.
const EVE_SLACK: f64 = 1e-5;
/// The relaxation's span keeps singular directions of the links above this (relative).
const SPAN_TOLERANCE: f64 = 1e-5;
/// Sensing seeds per period of the pattern's fastest harmonic.
const SEEDS_PER_PERIOD: f64 = 4.0;
/// The same for angle points (a CRB limit): each is an LMI block with four dense rows, not one
/// row, and the exchange adds the worst points anyway. Measured on a 2 m disc with an
/// eavesdropper (LoS, 12 slots, `straight`, limit 0.01°): 4 per period took 23 s and reached
/// 15.4664 bps/Hz, 1 per period 12 s and 15.4669.
const ANGLE_SEEDS_PER_PERIOD: f64 = 1.0;

/// The cheap bounds of slot `s` at `q`: the smallest secrecy capacity over the Eves at their
/// estimates, and fact 13's relaxation at the UT's estimate; each bounds the robust value.
///
/// Under an angle-CRB limit `ch.c` is fact 16's sufficient threshold, not a requirement (the
/// stream meets the limit with less echo, fact 17): the relaxation then asks no sensing at all.
fn cheap_bound(field: &ChannelField<'_>, s: usize, q: Point2) -> f64 {
    let ch = field.at(s, q);
    let geo = ArcGeometry::new(&ch.h_d, &ch.h_e);
    let c = if field.sys.angle_crb_limited { 0.0 } else { ch.c };
    let k = BeamCoefficients { a: ch.a, b: ch.b, c, power_w: field.sys.power_w };
    let relaxed = super::relaxed_bound(&geo, &k).unwrap_or(f64::INFINITY);
    crate::solver::slot::stream_capacity_at(field, s, q).min(relaxed)
}

/// The links of a finite point set, for fact 14. Under an angle-CRB limit the sensing points
/// are fact 17's angle points instead of sensing links, and their `a` and `ȧ` join the span.
fn finite_problem(field: &ChannelField<'_>, s: usize, q: Point2, eves: &[DiscPoint], sensing: &[Point2], extra: Vec<CVec>) -> (FiniteProblem, Vec<AngleLink>) {
    let view = SlotListeners::new(field, s, q);
    let ch = field.at(s, q);
    let crb = field.sys.angle_crb_limited;
    let angles: Vec<AngleLink> = if crb { sensing.iter().map(|&p| AngleLink::at(field, q, p)).collect() } else { Vec::new() };
    let sensing = if crb { &[][..] } else { sensing };
    let extra = extra.into_iter().chain(angles.iter().flat_map(|l| [l.a.clone(), l.a_dot.clone()])).collect();
    let finite = FiniteProblem {
        h_d: ch.h_d,
        a: ch.a,
        eves: eves.iter().map(|d| {
            let l = view.eve_link(d.listener, d.p);
            (l.h, l.coefficient)
        }).collect(),
        sensing: sensing.iter().map(|&p| {
            let l = view.sensing_link(p);
            (l.h, l.coefficient)
        }).collect(),
        power_w: field.sys.power_w,
        span_tolerance: SPAN_TOLERANCE,
        extra_directions: extra,
        // The angle points' `a` and centred `ȧ` have real forms too (StreamProblem's reduction).
        steering_links: field.sys.model == crate::model::ChannelModel::Los,
    };
    (finite, angles)
}

/// The final stage of module docs at slot `s`, position `q`, from the ascent's `incumbent`.
pub fn final_slot(field: &ChannelField<'_>, s: usize, q: Point2, incumbent: &Transmission, seed: u64, control: &Control) -> SlotOutcome {
    let mut best_value = value_of(field, s, q, incumbent).unwrap_or(f64::NEG_INFINITY);
    let mut best = incumbent.clone();
    let mut bound = cheap_bound(field, s, q);
    let gap = |bound: f64, value: f64| bound - value.max(0.0) > CERTIFIED_GAP * bound.abs().max(1e-3);
    let view = SlotListeners::new(field, s, q);
    let mut eves: Vec<DiscPoint> = Vec::new();
    for e in 0..view.listener_count() {
        eves.extend(disc_points(&view, e).into_iter().map(|p| DiscPoint { listener: e, p }));
    }
    let seeds_per_period = if field.sys.angle_crb_limited { ANGLE_SEEDS_PER_PERIOD } else { SEEDS_PER_PERIOD };
    let mut sensing: Vec<Point2> =
        if view.radius(0) > 0.0 { boundary_points(&view, view.estimate(0), view.radius(0), seeds_per_period) } else { vec![view.estimate(0)] };
    let wc = worst_case(field, s, q, incumbent);
    eves.push(wc.worst_eve);
    sensing.push(wc.worst_sensing);
    let mut finished = true;
    for round in 0..ROUNDS {
        if !gap(bound, best_value) {
            break;
        }
        if control.cancelled() || control.out_of_time() {
            finished = false;
            break;
        }
        let extra: Vec<CVec> = std::iter::once(best.beam.clone()).chain(best.stream.iter().cloned()).collect();
        let (finite, angles) = finite_problem(field, s, q, &eves, &sensing, extra);
        let problem = StreamProblem { finite: &finite, angles: &angles };
        let Some(cert) = problem.certify(&best, seed << 8 | round as u64, &control.budget()) else { break };
        bound = bound.min(cert.bound_bps_hz);
        let Some((tx, _)) = cert.design else { break };
        let wc = worst_case(field, s, q, &tx);
        let honest = (wc.sensing_margin >= 1.0 - SENSING_SLACK).then(|| (wc.device_snr.ln_1p() - wc.eve_snr.ln_1p()) / std::f64::consts::LN_2);
        // Under a CRB limit a design a little short of it somewhere on the disc is moved onto it
        // by shifting power to its stream (the dense margin, concave in the split as fact 17's
        // information is); its worst point still joins the set below.
        let shifted = (honest.is_none() && field.sys.angle_crb_limited)
            .then(|| super::sdp::shift_to_stream(&tx, field.sys.power_w, |t| view.tx_worst_angle(t).1))
            .flatten()
            .and_then(|t| value_of(field, s, q, &t).map(|v| (t, v)));
        for (candidate, v) in honest.map(|v| (tx.clone(), v)).into_iter().chain(shifted) {
            if v > best_value {
                best_value = v;
                best = candidate;
            }
        }
        // The design's worst points where they are worse than the finite set says.
        let (_, finite_eve, _) = problem.evaluate(&tx);
        let mut added = false;
        if wc.sensing_margin < 1.0 - SENSING_SLACK {
            sensing.push(wc.worst_sensing);
            added = true;
        }
        if wc.eve_snr > finite_eve * (1.0 + EVE_SLACK) {
            eves.push(wc.worst_eve);
            added = true;
        }
        if !added {
            break;
        }
    }
    // A bound a rounding error below the value it covers is the value.
    if bound < best_value && bound_covers(bound, best_value) {
        bound = best_value;
    }
    let certified = bound.is_finite() && bound_covers(bound, best_value);
    SlotOutcome { tx: best, finished, bound_bps_hz: certified.then_some(bound.max(0.0)), points: eves.len() + sensing.len() }
}
