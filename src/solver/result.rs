//! The result document of MODEL.md §6 (with §8–9's additions) and the solution candidates the
//! algorithms hand to the report.

use serde::{Deserialize, Serialize};

use crate::channel::CVec;
use crate::model::{Objective, Point2};
pub use super::metrics::Metrics;
use super::iterate::IterationRecord;

/// How a solve ended (MODEL.md §6). Not converging is a status, not an error.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum Status {
    /// Relative objective change fell below `solver.tolerance`.
    Converged,
    /// The algorithm converged, but the final stage left some used slot (or sub-slot) more
    /// than 1% below its own bound (`beam_bounds_bps_hz`): those slots are named in
    /// `uncertified_slots`, each one's shortfall is `metrics.per_slot.bound_gap_bps_hz`. Only
    /// results that bound their slots (robust designs, the sensing stream) can end so, and not
    /// `mrt`'s (a baseline that does not maximise secrecy).
    Uncertified,
    /// `solver.max_iterations` outer iterations ran.
    MaxIterations,
    /// `solver.time_limit_s` elapsed; the best solution so far is returned.
    TimeLimit,
    /// Cancelled by the caller; the best solution so far is returned.
    Cancelled,
    /// No trajectory meets mobility and sensing; see `infeasibility`.
    Infeasible,
}

/// A full solution candidate: trajectory and transmissions (receive beams follow by MRC).
#[derive(Debug, Clone)]
pub struct Solution {
    pub trajectory_m: Vec<Point2>,
    pub transmit: Vec<super::slot::Transmission>,
}

/// Why a scenario is infeasible.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
pub struct Infeasibility {
    /// Why, in words (for people; `slots` and the rates are the data).
    pub reason: String,
    /// 1-based slots where the sensing requirement cannot be met anywhere the UAV can be.
    pub slots: Vec<usize>,
    /// Best sensing rate reachable in each of those slots (full power toward the target), bps/Hz.
    pub best_sensing_rate_bps_hz: Vec<f64>,
    /// The requirement, bps/Hz (`log2(1 + γ_min)`). With `sensing.max_angle_crb_deg` the rate
    /// that CRB asks with the target broadside, the least it asks anywhere (MODEL.md fact 16: it
    /// grows as `1/sin²θ`), so a listed slot's best rate can exceed it.
    pub required_sensing_rate_bps_hz: f64,
}

/// How the hover upper bound was computed (MODEL.md fact 6).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
pub struct BoundInfo {
    /// Grid spacing of the global search, m (the coarsest used over all slots).
    pub grid_spacing_m: f64,
    /// Grid points evaluated over all slots.
    pub grid_points: usize,
    /// Distinct per-slot searches run (static nodes share one).
    pub searches: usize,
    /// Per-slot maxima `max F_s`, bps/Hz; with several devices the bound's per-slot terms
    /// (`max_k w_k M_{k,s}`, or `max_k (λ_k/w_k) M_{k,s}` for `max_min`), whose mean is the bound.
    pub per_slot_bps_hz: Vec<f64>,
    /// Several devices: `M_{k,s}` of MODEL.md fact 8, K arrays of S maxima, bps/Hz.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub per_device_slot_bps_hz: Option<Vec<Vec<f64>>>,
}

/// Per-slot channel vectors, for re-checking every number (`--channels`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
pub struct SlotChannels {
    #[cfg_attr(feature = "service", schema(value_type = Vec<crate::model::units::schema::Complex>))]
    pub h_d: Vec<[f64; 2]>,
    #[cfg_attr(feature = "service", schema(value_type = Vec<crate::model::units::schema::Complex>))]
    pub h_e: Vec<[f64; 2]>,
    #[cfg_attr(feature = "service", schema(value_type = Vec<crate::model::units::schema::Complex>))]
    pub h_r: Vec<[f64; 2]>,
    /// Several devices: each device's `h_d` (K arrays of Nt); `h_d` is device 0's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "service", schema(value_type = Option<Vec<Vec<crate::model::units::schema::Complex>>>))]
    pub h_d_devices: Option<Vec<Vec<[f64; 2]>>>,
}

/// Transmit beams: S arrays of Nt `[re, im]` with one device; with several (MODEL.md §8) S
/// arrays of K arrays of Nt `[re, im]`, the beam of each sub-slot. Their shape is the result's
/// `kind` on the wire ([`kind`]): `"single"` or `"devices"`.
#[derive(Debug, Clone, PartialEq)]
pub enum TransmitBeamformers {
    PerSlot(Vec<Vec<[f64; 2]>>),
    PerSubSlot(Vec<Vec<Vec<[f64; 2]>>>),
}

impl TransmitBeamformers {
    /// Slots.
    pub fn len(&self) -> usize {
        match self {
            TransmitBeamformers::PerSlot(v) => v.len(),
            TransmitBeamformers::PerSubSlot(v) => v.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Beam of slot `s` for device `k` (`k` must be 0 with one device).
    pub fn beam(&self, s: usize, k: usize) -> &[[f64; 2]] {
        match self {
            TransmitBeamformers::PerSlot(v) => {
                assert_eq!(k, 0, "a one-device result has one beam per slot");
                &v[s]
            }
            TransmitBeamformers::PerSubSlot(v) => &v[s][k],
        }
    }
}

/// Per-slot upper bounds on the secrecy a slot's beams can reach, bps/Hz: a robust result's
/// semidefinite relaxation (MODEL.md §9, fact 9) or the sensing stream's bound (§10: the
/// capacity, fact 13's relaxation, fact 14's grid bound). S numbers with one device, S arrays
/// of K with several; `null` where a slot could not be bounded.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
#[serde(untagged)]
pub enum BeamBounds {
    #[cfg_attr(feature = "service", schema(value_type = Vec<Option<f64>>))]
    PerSlot(Vec<Option<f64>>),
    #[cfg_attr(feature = "service", schema(value_type = Vec<Vec<Option<f64>>>))]
    PerSubSlot(Vec<Vec<Option<f64>>>),
}

/// The sensing streams of a result (MODEL.md §10): per slot a list of `Nt`-vectors `[re, im]`
/// (√W) whose outer products sum to `R` (`[]` for `R = 0`); with several devices S arrays of K
/// such lists.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
#[serde(untagged)]
pub enum SensingStreams {
    #[cfg_attr(feature = "service", schema(value_type = Vec<Vec<Vec<crate::model::units::schema::Complex>>>))]
    PerSlot(Vec<Vec<Vec<[f64; 2]>>>),
    #[cfg_attr(feature = "service", schema(value_type = Vec<Vec<Vec<Vec<crate::model::units::schema::Complex>>>>))]
    PerSubSlot(Vec<Vec<Vec<Vec<[f64; 2]>>>>),
}

/// What a robust design holds against (MODEL.md §9).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
pub struct RobustInfo {
    /// Radius of the target's uncertainty disc, m.
    pub target_uncertainty_m: f64,
    /// Passive eavesdroppers.
    pub eavesdroppers: usize,
    /// Points the exchange method kept over all slots (and devices) at the reported design.
    pub exchange_points: usize,
}

/// The result document of MODEL.md §6.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
pub struct SolveResult {
    pub status: Status,
    /// Algorithm that produced this result.
    pub algorithm: crate::model::Algorithm,
    /// Transmit beam step (`ao` only uses `sca`).
    pub beamforming: crate::model::Beamforming,
    /// S horizontal positions `[x, y]`, m.
    #[cfg_attr(feature = "service", schema(value_type = Vec<crate::model::units::schema::XyM>))]
    pub trajectory_m: Vec<Point2>,
    pub altitude_m: f64,
    /// Several devices: the objective the schedule maximises.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub objective: Option<Objective>,
    /// Several devices: S arrays of K fractions `a[k,s]` (each row sums to 1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub schedule: Option<Vec<Vec<f64>>>,
    /// Complex weights `[re, im]` (√W): S arrays of Nt, or with `devices` S arrays of K arrays of Nt.
    /// Serialised as two fields, `kind` and `transmit_beamformers` ([`kind`]); documented per
    /// kind by `service::openapi::ResultKinds`.
    #[serde(flatten)]
    #[cfg_attr(feature = "service", schema(ignore))]
    pub transmit_beamformers: TransmitBeamformers,
    /// With the sensing stream (MODEL.md §10): each slot's stream, a list of `Nt`-vectors
    /// `[re, im]` (√W) whose outer products sum to its covariance `R` (`[]` where `R = 0`;
    /// usually one vector); with several devices S arrays of K such lists, one per sub-slot.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sensing_streams: Option<SensingStreams>,
    /// S arrays of Nr complex weights `[re, im]`, unit norm (MRC).
    #[cfg_attr(feature = "service", schema(value_type = Vec<Vec<crate::model::units::schema::Complex>>))]
    pub receive_beamformers: Vec<Vec<[f64; 2]>>,
    pub metrics: Metrics,
    /// Upper bound on the objective (MODEL.md facts 6 and 8), bps/Hz.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub upper_bound_bps_hz: Option<f64>,
    /// `upper_bound_bps_hz − metrics.objective_bps_hz`, bps/Hz.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub gap_bps_hz: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bound: Option<BoundInfo>,
    /// One entry per outer iteration (0 = start).
    pub convergence: Vec<IterationRecord>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub infeasibility: Option<Infeasibility>,
    /// Per slot an upper bound on that slot's secrecy at the reported position, bps/Hz; with
    /// several devices S arrays of K. Robust designs (MODEL.md §9): fact 9's semidefinite
    /// relaxation. With the sensing stream (§10): the smallest of the secrecy capacity (fact 12),
    /// fact 13's relaxation and, where they leave a gap, fact 14's grid bound (and under §9 its
    /// exchange). `null` where it could not be certified.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub beam_bounds_bps_hz: Option<BeamBounds>,
    /// 1-based slots where a used slot (with devices: some sub-slot with a share of the slot)
    /// ends more than 1% below its bound after the final stage; present only when some do,
    /// and then `status` is `uncertified` (if the algorithm converged).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub uncertified_slots: Option<Vec<usize>>,
    /// Robust designs: what the design was made robust against.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub robust: Option<RobustInfo>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub channels: Option<Vec<SlotChannels>>,
    /// Outer iterations run.
    pub iterations: usize,
    /// Wall-clock time of the solve, ms.
    pub solve_ms: f64,
}

/// Options that change what is reported, not what is computed.
#[derive(Debug, Clone, Copy, Default)]
pub struct ReportOptions {
    pub include_channels: bool,
}

pub(crate) fn to_pairs(v: &CVec) -> Vec<[f64; 2]> {
    v.iter().map(|z| [z.re, z.im]).collect()
}
