//! The dedicated sensing stream (MODEL.md §10): each slot's transmission is an information
//! beam `w` and a sensing stream `R`.
//!
//! * Every position known, one Eve: fact 13's structured design is the slot value (O(1) per
//!   point from the channel gains, a one-dimensional search), fact 13's relaxation and the
//!   secrecy capacity (fact 12) bound it, and fact 14's semidefinite program certifies the
//!   slots where those bounds leave a gap (strongly correlated channels) and replaces the
//!   transmission where its design is better.
//! * Discs or eavesdroppers (§9): [`crate::solver::stream::robust`]'s structured robust design
//!   is the slot value; fact 14 with the exchange method refines and bounds each slot at the
//!   final trajectory.
//!
//! Where sensing can be met is the single stream's set (fact 15: all power on the stream
//! reaches the target as all power on the beam does), so the feasible region and fact 10's
//! test are unchanged.
//!
//! Under an angle-CRB limit (MODEL.md §11, nominal slots) the ascent climbs fact 13's design
//! with fact 16's threshold on `h_eᴴR_x h_e`. That design meets the limit: the Fisher
//! information `F − |G|²/E` is at least `Q·aᴴR_x a` for every `R_x` (write `ḃ = βb + ḃ⊥`;
//! the `ḃ⊥` part of the echo's derivative is orthogonal to the rest and to the nuisance's
//! direction, and carries `||ḃ⊥||² = Q` per unit of `aᴴR_x a`), with equality for one stream.
//! It is not the slot's optimum, since `R` can send energy along `ȧ` that sharpens the angle
//! without reaching anyone (fact 17), so every slot's final stage is fact 14's program with the
//! limit as its LMI, and only bounds that ignore sensing (the secrecy capacity, fact 13's
//! relaxation without a sensing demand) hold. Where the limit can be met is wider than with one
//! stream ([`crate::model::System::sensing_reach_factor`]), and the better of the two designs
//! meets it wherever any transmission does. Under §9 the robust designs of
//! [`crate::solver::stream::robust`] take the limit over the target's disc. Under Rician
//! channels the limit bounds the LoS `a` while the UT hears through `h_e`, and each candidate
//! is valued honestly instead (`Stream::apart_design`).

use crate::channel::{CVec, ChannelField, C64};
use crate::model::Point2;

use super::{SlotOutcome, SlotProblem, Transmission};
use crate::solver::beam::{arc_beam, ArcGeometry, BeamCoefficients};
use crate::solver::iterate::Control;
use crate::solver::robust::WorstCase;
use crate::solver::stream::{self, robust as srobust, sdp};

/// The stream's slot of one device's system; with discs or eavesdroppers its global searches
/// run on `nominal` (the same system at the estimates).
pub struct Stream<'f, 'a> {
    field: &'f ChannelField<'a>,
    nominal: Option<Box<Stream<'f, 'a>>>,
    /// Robust designs and final stages already computed, by slot class and position: a robust
    /// design costs several dense searches, and a hovering UAV asks for the same one in every
    /// slot. Each entry is a function of its key alone, so the memo never changes a result.
    designs: Memo<Option<srobust::RobustDesign>>,
    finals: Memo<SlotOutcome>,
}

/// A bounded memo from `(slot class, x bits, y bits)`; it starts over when full.
struct Memo<T>(std::sync::Mutex<std::collections::HashMap<(usize, u64, u64), T>>);

/// Entries a [`Memo`] holds at most before it starts over.
const MEMO_ENTRIES: usize = 4096;

impl<T: Clone> Memo<T> {
    fn new() -> Self {
        Memo(std::sync::Mutex::new(std::collections::HashMap::new()))
    }

    fn get(&self, key: (usize, u64, u64)) -> Option<T> {
        self.0.lock().unwrap_or_else(|e| e.into_inner()).get(&key).cloned()
    }

    fn insert(&self, key: (usize, u64, u64), value: T) -> T {
        let mut map = self.0.lock().unwrap_or_else(|e| e.into_inner());
        if map.len() >= MEMO_ENTRIES {
            map.clear();
        }
        map.entry(key).or_insert(value).clone()
    }

    /// The entry of `key`, computed by `compute` (outside the lock) if absent.
    fn get_or(&self, key: (usize, u64, u64), compute: impl FnOnce() -> T) -> T {
        match self.get(key) {
            Some(v) => v,
            None => self.insert(key, compute()),
        }
    }
}

impl<'f, 'a> Stream<'f, 'a> {
    /// `plain`: the same system at the estimates alone (its field is `field` itself when every
    /// position is known).
    pub fn new(field: &'f ChannelField<'a>, plain: &'f ChannelField<'a>) -> Self {
        let nominal = field.sys.robust.then(|| Box::new(Stream { field: plain, nominal: None, designs: Memo::new(), finals: Memo::new() }));
        Stream { field, nominal, designs: Memo::new(), finals: Memo::new() }
    }

    fn robust(&self) -> bool {
        self.nominal.is_some()
    }

    /// The memo key of slot `s` at `q`: with LoS channels and every node static all slots share
    /// one class (their channels at a position are the same).
    fn key(&self, s: usize, q: Point2) -> (usize, u64, u64) {
        let sys = self.field.sys;
        let shared = sys.model == crate::model::ChannelModel::Los && sys.static_nodes && sys.listeners.iter().all(|l| l.is_static);
        (if shared { 0 } else { s }, q[0].to_bits(), q[1].to_bits())
    }

    fn robust_design(&self, s: usize, q: Point2) -> Option<srobust::RobustDesign> {
        self.designs.get_or(self.key(s, q), || srobust::design(self.field, s, q))
    }

    /// Under an angle-CRB limit with Rician channels sensing bounds the LoS `a` while the UT
    /// leaks through `h_e` (MODEL.md fact 16), so neither fact 13's design (its threshold bounds
    /// `h_e`) nor the nulling design (it nulls `a`) is what it is in LoS. Each candidate is
    /// valued by [`nominal_value`] instead, which checks the limit by the Fisher information
    /// and the leak through `h_e`: those two and the one-stream optimum of the three-vector step
    /// (`R = 0`, meeting the limit exactly as fact 16 says), the best kept. `None` where none
    /// meets the limit.
    fn apart_design(&self, s: usize, q: Point2) -> Option<(Transmission, f64)> {
        let one_stream = super::Nominal::new(self.field, super::BeamRule::Exact).transmission(s, q);
        let structured = structured_transmission(self.field, s, q).map(|d| d.0);
        let nulled = self.nulling(s, q).map(|d| d.0);
        [one_stream, structured, nulled]
            .into_iter()
            .flatten()
            .map(|tx| {
                let value = nominal_value(self.field, s, q, &tx);
                (tx, value)
            })
            .filter(|d| d.1.is_finite())
            .max_by(|x, y| x.1.total_cmp(&y.1))
    }

    /// Under an angle-CRB limit, the Eve-nulling design of slot `s` at `q` and its value
    /// ([`stream::nulling`]); `None` without a limit or where it cannot meet it.
    fn nulling(&self, s: usize, q: Point2) -> Option<(Transmission, f64)> {
        let sys = self.field.sys;
        if !sys.angle_crb_limited || self.robust() {
            return None;
        }
        let ch = self.field.at(s, q);
        let link = crate::solver::crb::AngleLink::of_target(self.field, s, q);
        stream::nulling::nulling_design(&ch.h_d, ch.a, &link, sys.power_w)
    }
}

/// The arc invariants, the coefficients and the stream's gain `g = |ẽᴴh_e|² = E − |h_eᴴh_d|²/||h_d||²`
/// on the Eve of slot `s` at `q`, from the channel gains alone.
pub fn stream_geometry(field: &ChannelField<'_>, s: usize, q: Point2) -> (ArcGeometry, BeamCoefficients, f64) {
    let (geo, k) = super::nominal::slot_arc(field, s, q);
    let hd2 = geo.rho_abs * geo.rho_abs + geo.nu * geo.nu;
    let g = if hd2 > 0.0 { geo.eve_gain_max * geo.nu * geo.nu / hd2 } else { geo.eve_gain_max };
    (geo, k, g)
}

/// `ẽ`, the unit part of `h_e` orthogonal to `h_d`, and `|ẽᴴh_e|²`; `None` for parallel
/// channels (no direction reaches the Eve without reaching the device).
pub fn stream_direction(h_d: &CVec, h_e: &CVec) -> Option<(CVec, f64)> {
    let d2 = h_d.norm_squared();
    let part = if d2 > 0.0 { h_e - h_d * (h_d.dotc(h_e) / C64::from(d2)) } else { h_e.clone() };
    let n = part.norm();
    (n > 1e-10 * h_e.norm()).then(|| {
        let e = part / C64::from(n);
        let g = e.dotc(h_e).norm_sqr();
        (e, g)
    })
}

/// Fact 13's design of slot `s` at `q`, built from the channel vectors.
pub fn structured_transmission(field: &ChannelField<'_>, s: usize, q: Point2) -> Option<(Transmission, f64)> {
    let ch = field.at(s, q);
    let power_w = field.sys.power_w;
    let geo = ArcGeometry::new(&ch.h_d, &ch.h_e);
    let k = BeamCoefficients { a: ch.a, b: ch.b, c: ch.c, power_w };
    let direction = stream_direction(&ch.h_d, &ch.h_e);
    let opt = stream::structured_optimum(&geo, &k, direction.as_ref().map_or(0.0, |d| d.1))?;
    let p = opt.stream_power_w;
    let beam = arc_beam(&ch.h_d, &ch.h_e, opt.tau, power_w - p);
    let stream = match direction {
        Some((e, _)) if p > 0.0 => vec![e * C64::from(p.sqrt())],
        _ => Vec::new(),
    };
    Some((Transmission { beam, stream }, opt.value_bps_hz))
}

/// The value of `tx` at the estimates (one Eve, the UT), bps/Hz without `[·]⁺`; `−∞` where it
/// misses sensing (to 1e-9): the echo's SNR, or under a CRB limit the angle's Fisher
/// information (fact 17), which the stream can raise without raising the echo.
pub fn nominal_value(field: &ChannelField<'_>, s: usize, q: Point2, tx: &Transmission) -> f64 {
    let ch = field.at(s, q);
    let gd = ch.h_d.dotc(&tx.beam).norm_sqr();
    let ge = ch.h_e.dotc(&tx.beam).norm_sqr();
    let (id, je) = (tx.stream_gain(&ch.h_d), tx.stream_gain(&ch.h_e));
    let sensed = if field.sys.angle_crb_limited {
        let link = crate::solver::crb::AngleLink::of_target(field, s, q);
        link.information(tx) >= link.required_information_w * (1.0 - 1e-9)
    } else {
        ge + je >= ch.c * (1.0 - 1e-9)
    };
    if !sensed {
        return f64::NEG_INFINITY;
    }
    let device = ch.a * gd / (1.0 + ch.a * id);
    let eve = ch.b * ge / (1.0 + ch.b * je);
    (device.ln_1p() - eve.ln_1p()) / std::f64::consts::LN_2
}

/// Fact 12 at the estimates of every listener of slot `s` at `q`: the smallest secrecy capacity
/// over the Eves, bps/Hz (an upper bound on every design, robust ones too, fact 12).
pub fn stream_capacity_at(field: &ChannelField<'_>, s: usize, q: Point2) -> f64 {
    let sys = field.sys;
    let ch = field.at(s, q);
    let mut c = f64::INFINITY;
    for e in 0..sys.listeners.len() {
        let (h_e, d) = if e == 0 { (ch.h_e.clone(), ch.dist_target_m) } else { field.listener_channel(e, s, q, sys.listeners[e].position_m[s]) };
        let b = field.listener_snr_per_gain(e, d);
        let geo = ArcGeometry::new(&ch.h_d, &h_e);
        c = c.min(stream::capacity_bps_hz(&geo, &BeamCoefficients { a: ch.a, b, c: 0.0, power_w: sys.power_w }));
    }
    c
}

/// A final value this close (relative) to its cheap bounds needs no semidefinite program.
const CERTIFIED_GAP: f64 = 1e-4;

impl SlotProblem for Stream<'_, '_> {
    fn field(&self) -> &ChannelField<'_> {
        self.field
    }

    fn value(&self, s: usize, q: Point2) -> Option<f64> {
        if self.robust() {
            return self.robust_design(s, q).map(|d| d.value_bps_hz);
        }
        if self.field.sensing_apart() {
            return self.apart_design(s, q).map(|d| d.1);
        }
        let (geo, k, g) = stream_geometry(self.field, s, q);
        let structured = stream::structured_optimum(&geo, &k, g).map(|o| o.value_bps_hz);
        match (structured, self.nulling(s, q)) {
            (Some(v), Some((_, n))) => Some(v.max(n)),
            (v, n) => v.or(n.map(|d| d.1)),
        }
    }

    /// Fact 13's value is a maximum over the stream power `p`, so its gradient is that of the
    /// design at the optimal `p*` held fixed (the envelope theorem), or, where `p*` is the kink
    /// `c/g` where all sensing moves onto the stream, held at the kink as it moves. Each
    /// neighbour then costs one arc instead of a search.
    fn value_gradient(&self, s: usize, q: Point2, value: f64, h_m: f64) -> Point2 {
        let searched = |p: Point2| self.value(s, p);
        if self.robust() || self.field.sensing_apart() {
            return crate::solver::joint::central_difference(searched, q, value, h_m);
        }
        let (geo, k, g) = stream_geometry(self.field, s, q);
        let best = stream::structured_optimum(&geo, &k, g);
        if let Some((_, nulled)) = self.nulling(s, q) {
            if best.is_none_or(|b| nulled >= b.value_bps_hz) {
                return crate::solver::joint::central_difference(|p: Point2| self.nulling(s, p).map(|d| d.1), q, value, h_m);
            }
        }
        let Some(best) = best else {
            return crate::solver::joint::central_difference(searched, q, value, h_m);
        };
        let p_star = best.stream_power_w;
        let on_kink = p_star > 0.0 && g > 0.0 && p_star == k.c / g;
        let held = |p: Point2| {
            let (geo, k, g) = stream_geometry(self.field, s, p);
            stream::value_at_power(&geo, &k, g, if on_kink { k.c / g } else { p_star })
        };
        crate::solver::joint::central_difference(held, q, value, h_m)
    }

    fn transmission(&self, s: usize, q: Point2) -> Option<Transmission> {
        if self.robust() {
            return self.robust_design(s, q).map(|d| d.tx);
        }
        if self.field.sensing_apart() {
            return self.apart_design(s, q).map(|d| d.0);
        }
        match (structured_transmission(self.field, s, q), self.nulling(s, q)) {
            (Some((tx, v)), Some((nulled, n))) => Some(if n > v { nulled } else { tx }),
            (tx, nulled) => tx.or(nulled).map(|d| d.0),
        }
    }

    fn evaluate(&self, s: usize, q: Point2, tx: &Transmission) -> f64 {
        if self.robust() {
            return srobust::value_of(self.field, s, q, tx).unwrap_or(f64::NEG_INFINITY);
        }
        nominal_value(self.field, s, q, tx)
    }

    fn nominal(&self) -> &dyn SlotProblem {
        match &self.nominal {
            Some(n) => n.as_ref(),
            None => self,
        }
    }

    /// Fact 15: the grid of the hover bound climbs the secrecy capacity, which bounds every
    /// design and costs O(1) per point (fact 13's relaxation costs a search per point).
    /// Under a CRB limit the stream may meet it where fact 16's threshold cannot be met, so the
    /// capacity bounds every position.
    fn value_bound(&self, s: usize, q: Point2) -> Option<f64> {
        let (geo, k, _) = stream_geometry(self.field, s, q);
        (self.field.sys.angle_crb_limited || k.c <= k.power_w * geo.eve_gain_max).then(|| stream::capacity_bps_hz(&geo, &k))
    }

    fn cheap_bound(&self) -> bool {
        true
    }

    /// The stream can take all of the sensing, so no Eve rate is forced: the envelope of the
    /// capacity.
    fn envelope_radius(&self, s: usize, lb: f64) -> f64 {
        crate::solver::bound::envelope_radius_above(self.field, s, lb, 0.0)
    }

    fn certifies(&self) -> bool {
        true
    }

    /// Fact 16's threshold moves with `sin²θ` under a CRB limit, as with one stream.
    fn convex_feasibility(&self) -> bool {
        !self.robust() && !self.field.sys.angle_crb_limited
    }

    fn diagnose(&self, region: &crate::solver::region::FeasibleRegion, control: &Control) -> crate::solver::Infeasibility {
        if self.robust() {
            crate::solver::robust::diagnose(self.field, region, control)
        } else {
            region.diagnose(self.field, control)
        }
    }

    fn finish_slot(&self, s: usize, q: Point2, incumbent: &Transmission, _neighbours: &[&Transmission], _keep: bool, control: &Control) -> SlotOutcome {
        if self.robust() {
            // The seed of the stage's random draws is the class's, so equal keys give equal
            // outcomes; an outcome cut short by the deadline is not kept.
            let key = self.key(s, q);
            let shareable = self.robust_design(s, q).is_some_and(|d| &d.tx == incumbent);
            if let Some(outcome) = self.finals.get(key).filter(|_| shareable) {
                return outcome;
            }
            let outcome = srobust::final_slot(self.field, s, q, incumbent, key.0 as u64, control);
            return if shareable && outcome.finished { self.finals.insert(key, outcome) } else { outcome };
        }
        let value = nominal_value(self.field, s, q, incumbent);
        let ch = self.field.at(s, q);
        let geo = ArcGeometry::new(&ch.h_d, &ch.h_e);
        // Under a CRB limit `ch.c` is fact 16's sufficient threshold, not a requirement: the
        // relaxation may then assume no sensing demand at all.
        let c = if self.field.sys.angle_crb_limited { 0.0 } else { ch.c };
        let k = BeamCoefficients { a: ch.a, b: ch.b, c, power_w: self.field.sys.power_w };
        let capacity = stream::capacity_bps_hz(&geo, &k);
        let relaxed = stream::relaxed_bound(&geo, &k).unwrap_or(f64::INFINITY);
        let mut bound = capacity.min(relaxed);
        let mut tx = incumbent.clone();
        let mut finished = true;
        if bound - value.max(0.0) > CERTIFIED_GAP * bound.abs().max(1e-3) {
            if control.cancelled() || control.out_of_time() {
                finished = false;
            } else if let Some(cert) = sdp::certify_nominal(self.field, s, q, incumbent, value, &control.budget()) {
                bound = bound.min(cert.bound_bps_hz);
                if let Some((better, v)) = cert.design {
                    if v > value {
                        tx = better;
                    }
                }
            }
        }
        let achieved = nominal_value(self.field, s, q, &tx);
        // A bound a rounding error below the value it covers is the value.
        if bound < achieved && super::bound_covers(bound, achieved) {
            bound = achieved;
        }
        SlotOutcome { tx, finished, bound_bps_hz: Some(bound.max(0.0)), points: 0 }
    }

    fn worst_case(&self, s: usize, q: Point2, tx: &Transmission) -> Option<WorstCase> {
        self.robust().then(|| srobust::worst_case(self.field, s, q, tx))
    }
}
