//! One stream, every position known: fact 3's exact beam (or the `mrt` rule) per slot; where
//! sensing bounds another vector than the leak (an angle-CRB limit under Rician channels) the
//! same rules on three vectors ([`crate::solver::split_beam`]).

use crate::channel::{ChannelField, SensingGains, SlotGains};
use crate::model::Point2;

use super::{BeamRule, SlotOutcome, SlotProblem, Transmission};
use crate::solver::beam::{arc_beam, ArcGeometry, ArcOptimum, BeamCoefficients};
use crate::solver::iterate::Control;
use crate::solver::sca;
use crate::solver::split_beam::{split_optimum, value_gradient as split_value_gradient, SplitGeometry, SplitPoint};

/// Fact 3 (or the `mrt` rule) on one device's channels.
pub struct Nominal<'f, 'a> {
    field: &'f ChannelField<'a>,
    rule: BeamRule,
    /// The last three-vector optima of each slot, where sensing is apart.
    recent: RecentPoints,
}

impl<'f, 'a> Nominal<'f, 'a> {
    pub fn new(field: &'f ChannelField<'a>, rule: BeamRule) -> Self {
        Nominal { field, rule, recent: RecentPoints::default() }
    }
}

/// Optima remembered per slot ([`RecentPoints`]).
const RECENT_POINTS: usize = 8;

/// The last [`RECENT_POINTS`] three-vector optima `(q, point)` of each slot, so that the gradient
/// at an ascent's iterate, whose value came from evaluating it as a candidate, needs no second
/// search there. Each entry is a function of its slot and position alone, so the memo never
/// changes a result, whichever thread wrote it; a writer that finds the slot locked skips it
/// (the hover search's threads evaluate the same slots side by side).
#[derive(Default)]
struct RecentPoints(std::sync::OnceLock<Vec<std::sync::Mutex<Ring>>>);

/// One slot's memo: the next entry to overwrite and the entries.
type Ring = (usize, [Option<(Point2, SplitPoint)>; RECENT_POINTS]);

impl RecentPoints {
    fn slots(&self, slots: usize) -> &[std::sync::Mutex<Ring>] {
        self.0.get_or_init(|| (0..slots).map(|_| std::sync::Mutex::new((0, [None; RECENT_POINTS]))).collect())
    }

    fn remember(&self, slots: usize, s: usize, q: Point2, point: SplitPoint) {
        if let Ok(mut ring) = self.slots(slots)[s].try_lock() {
            let next = ring.0;
            ring.1[next] = Some((q, point));
            ring.0 = (next + 1) % RECENT_POINTS;
        }
    }

    fn recall(&self, slots: usize, s: usize, q: Point2) -> Option<SplitPoint> {
        let ring = self.slots(slots)[s].lock().unwrap_or_else(|e| e.into_inner());
        ring.1.iter().flatten().find(|(p, _)| p[0].to_bits() == q[0].to_bits() && p[1].to_bits() == q[1].to_bits()).map(|(_, point)| *point)
    }
}

/// The arc invariants and coefficients of slot `s` at `q`, from [`ChannelField::gains`]:
/// O(1) per point for LoS (a Dirichlet kernel), O(N) without allocation for Rician.
pub fn slot_arc(field: &ChannelField<'_>, s: usize, q: Point2) -> (ArcGeometry, BeamCoefficients) {
    arc_of(field, &field.gains(s, q))
}

fn arc_of(field: &ChannelField<'_>, g: &SlotGains) -> (ArcGeometry, BeamCoefficients) {
    let rho2 = if g.he2 > 0.0 { g.cross.norm_sqr() / g.he2 } else { 0.0 };
    let geo = ArcGeometry { eve_gain_max: g.he2, rho_abs: rho2.sqrt(), nu: (g.hd2 - rho2).max(0.0).sqrt() };
    (geo, coefficients_of(field, g, g.hr2))
}

/// `a`, `b`, and `c` for an echo gain `echo_gain` (`||h_r||²`, or `Nr` where sensing is apart).
fn coefficients_of(field: &ChannelField<'_>, g: &SlotGains, echo_gain: f64) -> BeamCoefficients {
    coefficients_at(field, g.dist_device_m, g.dist_target_m, g.cos_target, echo_gain)
}

/// `a`, `b`, and `c` from the distances (m), the target's direction cosine and the echo gain.
fn coefficients_at(field: &ChannelField<'_>, dist_device_m: f64, dist_target_m: f64, cos_target: f64, echo_gain: f64) -> BeamCoefficients {
    let sys = field.sys;
    let a = sys.ref_gain * dist_device_m.powf(-sys.kappa) / sys.noise_device_w;
    let b = sys.ref_gain * dist_target_m.powf(-sys.kappa) / sys.noise_eve_w;
    let c = field.sensing_threshold(dist_target_m, cos_target, echo_gain);
    BeamCoefficients { a, b, c, power_w: sys.power_w }
}

/// Fact 3's value at `q` is at most `log2(1 + a·P·||h_d||²) − log2(1 + b·c)` (the device's gain
/// at full power, and the leak that sensing forces where `h_s = h_e`), and `None` where
/// `c > P·||h_e||²`: from the distances alone, without the beams' cross gain. LoS only, where
/// `||h_d||² = ||h_e||² = Nt`.
pub fn envelope_at(field: &ChannelField<'_>, s: usize, q: Point2) -> Option<f64> {
    let sys = field.sys;
    let (dd, _) = crate::channel::geometry(q, sys.device_m[s], sys.altitude_m);
    let (de, ce) = crate::channel::geometry(q, sys.target_m[s], sys.altitude_m);
    let nt = sys.tx_antennas as f64;
    let k = coefficients_at(field, dd, de, ce, sys.rx_antennas as f64);
    (k.c <= k.power_w * nt).then(|| ((k.a * k.power_w * nt).ln_1p() - (k.b * k.c).ln_1p()) / std::f64::consts::LN_2)
}

/// The three-vector geometry and coefficients where sensing is apart.
fn split_of(field: &ChannelField<'_>, g: &SlotGains, sg: &SensingGains) -> (SplitGeometry, BeamCoefficients) {
    (SplitGeometry::from_gains(g, sg), coefficients_of(field, g, sg.echo_gain))
}

impl SlotProblem for Nominal<'_, '_> {
    fn field(&self) -> &ChannelField<'_> {
        self.field
    }

    fn value(&self, s: usize, q: Point2) -> Option<f64> {
        let g = self.field.gains(s, q);
        if let Some(sg) = &g.sensing {
            let (geo, k) = split_of(self.field, &g, sg);
            let point = self.rule.split_optimum(&geo, &k)?;
            if self.rule == BeamRule::Exact {
                self.recent.remember(self.field.sys.slots, s, q, point);
            }
            return Some(point.value_bps_hz);
        }
        let (geo, k) = arc_of(self.field, &g);
        match self.rule.optimum(&geo, &k) {
            ArcOptimum::Feasible { value_bps_hz, .. } => Some(value_bps_hz),
            ArcOptimum::Infeasible { .. } => None,
        }
    }

    /// Where sensing is apart the value is a dual search over three vectors, and the exact rule's
    /// value is a maximum over the beam: its gradient is the envelope theorem's at the optimal
    /// beam and multiplier ([`crate::solver::split_beam::value_gradient`]): one pass over the
    /// antennas, and a search only where the value's own search at `q` is no longer remembered,
    /// instead of the four searches of central differences. Those stay where that gradient is
    /// not trusted, and for the `mrt` rule, whose value is no maximum.
    fn value_gradient(&self, s: usize, q: Point2, value: f64, h_m: f64) -> Point2 {
        let envelope = || {
            let g = self.field.gains(s, q);
            let sg = g.sensing.as_ref()?;
            let (geo, k) = split_of(self.field, &g, sg);
            let point = match self.recent.recall(self.field.sys.slots, s, q) {
                Some(point) => point,
                None => split_optimum(&geo, &k)?,
            };
            split_value_gradient(&geo, &k, &point, &g, sg, &self.field.slopes(s, q)?)
        };
        if self.rule == BeamRule::Exact && self.field.sensing_apart() {
            if let Some(gradient) = envelope() {
                return gradient;
            }
        }
        crate::solver::joint::central_difference(|p| self.value(s, p), q, value, h_m)
    }

    fn transmission(&self, s: usize, q: Point2) -> Option<Transmission> {
        let ch = self.field.at(s, q);
        let k = BeamCoefficients { a: ch.a, b: ch.b, c: ch.c, power_w: self.field.sys.power_w };
        if self.field.sensing_apart() {
            let (geo, basis) = SplitGeometry::from_vectors(&ch.h_d, &ch.h_e, ch.h_s());
            return self.rule.split_optimum(&geo, &k).map(|pt| Transmission::beam(basis.beam(&pt.x)));
        }
        let g = ArcGeometry::new(&ch.h_d, &ch.h_e);
        match self.rule.optimum(&g, &k) {
            ArcOptimum::Feasible { tau, .. } => Some(Transmission::beam(arc_beam(&ch.h_d, &ch.h_e, tau, k.power_w))),
            ArcOptimum::Infeasible { .. } => None,
        }
    }

    fn evaluate(&self, s: usize, q: Point2, tx: &Transmission) -> f64 {
        sca::slot_value(&self.field.at(s, q), &tx.beam)
    }

    fn nominal(&self) -> &dyn SlotProblem {
        self
    }

    fn sca_applies(&self) -> bool {
        true
    }

    /// Where sensing is apart the value is a dual search over three vectors (about two 3×3
    /// eigenproblems where sensing binds), and
    /// dropping the sensing constraint leaves fact 3's arc with `c = 0` (a closed form from the
    /// same gains): the secrecy no beam of power `P` exceeds, so an upper bound for either rule.
    ///
    /// Under a CRB limit with LoS channels the threshold `c(q)` grows as `1/sin²θ`, so the
    /// searches' disc (at `sin²θ = 1`) and their envelope (its leak floor at the broadside
    /// threshold) hold many cells that cannot win or cannot sense: on the LoS preset at
    /// 0.00296° the hover point's grid had 73.5 k cells against the rate's 41.1 k. The envelope
    /// at the cell itself prunes them ([`envelope_at`]).
    fn prunes(&self) -> bool {
        self.field.sensing_apart() || self.field.sys.angle_crb_limited
    }

    fn pruning_bound(&self, s: usize, q: Point2) -> Option<f64> {
        if !self.field.sensing_apart() {
            return envelope_at(self.field, s, q);
        }
        let g = self.field.gains(s, q);
        let (geo, k) = arc_of(self.field, &g);
        match BeamRule::Exact.optimum(&geo, &BeamCoefficients { c: 0.0, ..k }) {
            ArcOptimum::Feasible { value_bps_hz, .. } => Some(value_bps_hz),
            ArcOptimum::Infeasible { .. } => None,
        }
    }

    /// Fact 16: a CRB threshold grows as `1/sin²θ`, which moves with the UAV, so where it can
    /// be met is no longer fact 5's disc (the region's disc, at `sin²θ = 1`, contains it).
    fn convex_feasibility(&self) -> bool {
        !self.field.sys.angle_crb_limited
    }

    fn finish_slot(&self, _s: usize, _q: Point2, incumbent: &Transmission, _neighbours: &[&Transmission], _keep: bool, _control: &Control) -> SlotOutcome {
        SlotOutcome { tx: incumbent.clone(), finished: true, bound_bps_hz: None, points: 0 }
    }

    fn worst_case(&self, _s: usize, _q: Point2, _tx: &Transmission) -> Option<crate::solver::robust::WorstCase> {
        None
    }
}
