//! The per-slot problem: what one slot's transmission can achieve with the UAV at one position.
//!
//! For a fixed trajectory the slots decouple (fact 2), and every trajectory algorithm climbs the
//! per-slot values `F_s(q)` of fact 5 and asks for the transmission that reaches them. Which
//! problem defines `F_s` depends on the scenario alone, so it is chosen once per solve
//! ([`choose`], called from [`super::solve`]) as one implementation of [`SlotProblem`]; the
//! ascents see only the trait:
//!
//! * [`Nominal`]: one stream, every position known (fact 3, exact and O(Nt); or the `mrt`
//!   rule);
//! * [`Robust`]: one stream, discs and eavesdroppers (§9): the robust arc as `F_s`, fact 9's
//!   exchange-SDR at the final trajectory;
//! * [`Stream`]: the dedicated sensing stream (§10): facts 13 and 14, nominal or robust.
//!
//! A transmission is an information beam `w` and, with §10's sensing stream, the stream's
//! covariance `R = Σ_i r_i r_iᴴ` ([`Transmission`]; `R = 0` without it).

mod nominal;
mod robust;
mod stream;

pub use nominal::Nominal;
pub use robust::Robust;
pub use stream::{stream_capacity_at, stream_direction, Stream};

use crate::channel::{CVec, ChannelField};
use crate::model::Point2;

use super::beam::{arc_optimum, mrt_optimum, ArcGeometry, ArcOptimum, BeamCoefficients};
use super::iterate::Control;
use super::split_beam::{split_max_ratio, split_optimum, SplitGeometry, SplitPoint};

/// What the UAV sends in one slot (or sub-slot): `x = w·s + z`, `z ~ CN(0, R)`.
#[derive(Debug, Clone, PartialEq)]
pub struct Transmission {
    /// The information beam `w`, √W.
    pub beam: CVec,
    /// The sensing stream: vectors `r_i` (√W) whose outer products sum to `R`; empty for
    /// `R = 0` (one stream, MODEL.md §1–9).
    pub stream: Vec<CVec>,
}

impl Transmission {
    /// One stream: the beam alone.
    pub fn beam(w: CVec) -> Self {
        Transmission { beam: w, stream: Vec::new() }
    }

    /// `||w||² + tr R`, W.
    pub fn power_w(&self) -> f64 {
        self.beam.norm_squared() + self.stream_power_w()
    }

    /// `tr R`, W.
    pub fn stream_power_w(&self) -> f64 {
        self.stream.iter().map(|r| r.norm_squared()).sum()
    }

    /// `hᴴRh = Σ_i |hᴴr_i|²`.
    pub fn stream_gain(&self, h: &CVec) -> f64 {
        self.stream.iter().map(|r| h.dotc(r).norm_sqr()).sum()
    }
}

/// Which single-stream beam rule defines `F_s`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BeamRule {
    /// Fact 3: the secrecy-optimal beam.
    Exact,
    /// Sensing-constrained maximum ratio (the `mrt` baseline).
    MaxRatio,
}

impl BeamRule {
    /// This rule's optimum on the arc.
    pub fn optimum(self, g: &ArcGeometry, k: &BeamCoefficients) -> ArcOptimum {
        match self {
            BeamRule::Exact => arc_optimum(g, k),
            BeamRule::MaxRatio => mrt_optimum(g, k),
        }
    }

    /// This rule's optimum where sensing bounds another vector than the leak
    /// ([`crate::channel::ChannelField::sensing_apart`]); `None` where sensing cannot be met.
    pub fn split_optimum(self, g: &SplitGeometry, k: &BeamCoefficients) -> Option<SplitPoint> {
        match self {
            BeamRule::Exact => split_optimum(g, k),
            BeamRule::MaxRatio => split_max_ratio(g, k),
        }
    }
}

/// Relative rounding within which a relaxation's bound may sit below the value it covers (the
/// interior-point solution's accuracy): such a bound is that value.
pub(crate) const BOUND_ROUNDING: f64 = 1e-9;

/// Whether `bound` covers `value` up to [`BOUND_ROUNDING`] (false for a NaN bound).
pub(crate) fn bound_covers(bound: f64, value: f64) -> bool {
    bound >= value - BOUND_ROUNDING * value.abs().max(1.0)
}

/// What the final stage did for one slot at the final position.
#[derive(Debug, Clone)]
pub struct SlotOutcome {
    pub tx: Transmission,
    /// The stage ran to its end (a deadline or a cancel can cut it short).
    pub finished: bool,
    /// An upper bound on this slot's value at this position (`[·]⁺` applied), bps/Hz; `None`
    /// where none was computed or it could not be certified.
    pub bound_bps_hz: Option<f64>,
    /// Points the exchange method kept (robust designs).
    pub points: usize,
}

/// One variant of the per-slot problem (module docs).
pub trait SlotProblem: Sync {
    /// The channels of the slots (the system this problem serves: one device's).
    fn field(&self) -> &ChannelField<'_>;

    /// `F_s(q)` without `[·]⁺`, bps/Hz; `None` where sensing cannot be met at `q`.
    fn value(&self, s: usize, q: Point2) -> Option<f64>;

    /// The gradient of [`SlotProblem::value`] in the UAV's position at `q` (where the value is
    /// `value`), by central differences with step `h_m` (one-sided next to an infeasible point).
    /// A value that is a maximum over an inner variable may differentiate at that variable's
    /// optimum instead (the envelope theorem): the same gradient without a search per neighbour.
    fn value_gradient(&self, s: usize, q: Point2, value: f64, h_m: f64) -> Point2 {
        super::joint::central_difference(|p| self.value(s, p), q, value, h_m)
    }

    /// The transmission that reaches [`SlotProblem::value`].
    fn transmission(&self, s: usize, q: Point2) -> Option<Transmission>;

    /// The value of a given transmission in slot `s` at `q` (without `[·]⁺`), bps/Hz; `−∞`
    /// where it misses (robust) sensing, so no step takes it.
    fn evaluate(&self, s: usize, q: Point2, tx: &Transmission) -> f64;

    /// The same problem at the estimates alone (no discs, no eavesdroppers), where the global
    /// searches run (the hover point, the starts, the bound of fact 11): itself when nominal.
    fn nominal(&self) -> &dyn SlotProblem;

    /// An upper bound on [`SlotProblem::value`] at `q`, for the grid of the hover bound
    /// (facts 6 and 15): the value itself where it is a global optimum.
    fn value_bound(&self, s: usize, q: Point2) -> Option<f64> {
        self.value(s, q)
    }

    /// [`SlotProblem::value_bound`] is far cheaper than the value itself, so a global search
    /// grids the bound and evaluates the value only where the bound could still win
    /// ([`super::bound::bounded_global_max`]).
    fn cheap_bound(&self) -> bool {
        false
    }

    /// A global search over [`SlotProblem::value_bound`] (and over the value, where
    /// [`SlotProblem::cheap_bound`]) may skip the cells whose [`SlotProblem::pruning_bound`]
    /// cannot win ([`super::bound::bounded_global_max`]).
    fn prunes(&self) -> bool {
        false
    }

    /// An upper bound on [`SlotProblem::value_bound`] at `q` where that is defined, cheaper than
    /// it where [`SlotProblem::prunes`]; `value_bound` itself by default.
    fn pruning_bound(&self, s: usize, q: Point2) -> Option<f64> {
        self.value_bound(s, q)
    }

    /// Beyond this horizontal distance from the device no position of slot `s` has a value
    /// above `lb` (the envelope of [`super::bound`]).
    fn envelope_radius(&self, s: usize, lb: f64) -> f64 {
        super::bound::envelope_radius(self.field(), s, lb)
    }

    /// The final stage ([`SlotProblem::finish_slot`]) refines and bounds each slot, and the
    /// result reports the bounds (`beam_bounds_bps_hz`).
    fn certifies(&self) -> bool {
        false
    }

    /// `ao`'s `sca` beam step (the paper's SCA program of one stream at the estimates) applies.
    fn sca_applies(&self) -> bool {
        false
    }

    /// The final stage at the final position of slot `s`: a better transmission than
    /// `incumbent` where one is found (never when `keep`, the `mrt` baseline), and the slot's
    /// bound. `neighbours` are the adjacent slots' transmissions (starts worth trying).
    fn finish_slot(&self, s: usize, q: Point2, incumbent: &Transmission, neighbours: &[&Transmission], keep: bool, control: &Control) -> SlotOutcome;

    /// The worst case of `tx` over every disc (MODEL.md §9); `None` when every position is
    /// known, where the metrics are those at the estimates.
    fn worst_case(&self, s: usize, q: Point2, tx: &Transmission) -> Option<super::robust::WorstCase>;

    /// The positions where sensing can be met form fact 5's convex discs (one stream, every
    /// position known); robust sensing's set need not be convex (fact 10).
    fn convex_feasibility(&self) -> bool {
        true
    }

    /// Why no trajectory meets sensing in every slot (the infeasible result's `infeasibility`).
    fn diagnose(&self, region: &super::region::FeasibleRegion, control: &Control) -> super::Infeasibility {
        region.diagnose(self.field(), control)
    }

    /// Transmissions along a trajectory; `None` if some slot cannot meet sensing.
    fn transmissions(&self, traj: &[Point2]) -> Option<Vec<Transmission>> {
        traj.iter().enumerate().map(|(s, &q)| self.transmission(s, q)).collect()
    }

    /// `F_s` along a trajectory; `None` if some slot cannot meet sensing.
    fn values(&self, traj: &[Point2]) -> Option<Vec<f64>> {
        traj.iter().enumerate().map(|(s, &q)| self.value(s, q)).collect()
    }
}

/// Zero transmissions for `n` slots (results without a solution).
pub fn zero_transmissions(sys: &crate::model::System, n: usize) -> Vec<Transmission> {
    vec![Transmission::beam(CVec::zeros(sys.tx_antennas)); n]
}

/// The per-slot problem of one device's system: [`Stream`] with the sensing stream, else the
/// single stream's ([`single_stream`]). `plain` is the system at the estimates (the global
/// searches of a robust problem run there). With the stream the rule is always `Exact` (the
/// validation refuses `mrt`).
pub fn choose<'f, 'a>(field: &'f ChannelField<'a>, plain: &'f ChannelField<'a>, rule: BeamRule) -> Box<dyn SlotProblem + 'f> {
    if field.sys.sensing_stream {
        Box::new(Stream::new(field, plain))
    } else {
        single_stream(field, plain, rule)
    }
}

/// The one-stream problem: [`Robust`] with discs or eavesdroppers, else [`Nominal`].
pub fn single_stream<'f, 'a>(field: &'f ChannelField<'a>, plain: &'f ChannelField<'a>, rule: BeamRule) -> Box<dyn SlotProblem + 'f> {
    if field.sys.robust {
        Box::new(Robust::new(field, plain, rule))
    } else {
        Box::new(Nominal::new(field, rule))
    }
}

/// The problem that decides where sensing can be met: the one-stream problem, whatever the
/// variant (a sensing stream reaches the target as the beam does, fact 15), but under an
/// angle-CRB limit with the stream, which reaches farther (fact 17,
/// [`crate::model::System::sensing_reach_factor`]), the stream's own.
pub fn reach_problem<'f, 'a>(field: &'f ChannelField<'a>, plain: &'f ChannelField<'a>) -> Box<dyn SlotProblem + 'f> {
    if field.sys.sensing_stream && field.sys.angle_crb_limited {
        choose(field, plain, BeamRule::Exact)
    } else {
        single_stream(field, plain, BeamRule::Exact)
    }
}
