//! The scenario JSON of MODEL.md §5.
//!
//! Two layers: [`ScenarioInput`] is what a client sends (every field optional, unknown
//! fields rejected), [`Scenario`] is the fully expanded form with the paper preset filled in.
//! `Scenario` serialises to the same field names, so an expanded scenario is itself a valid
//! input and round-trips unchanged.

use serde::{Deserialize, Serialize};

/// A horizontal position `[x, y]` in metres.
pub type Point2 = [f64; 2];

/// Declares a ground node type with the fields every node has (`position_m`, `track_m`,
/// `noise_dbm`, `rician_k_db`, in this order) and their schema attributes, once for the three
/// inputs (`input`: every field optional) and once for the three expanded types (`expanded`).
/// A call gives what differs: the docs, the examples, and the type's own fields after the
/// node's. A macro and not one struct the others embed: serde's `flatten` would let unknown
/// fields through `deny_unknown_fields`, and the schemas would change shape. Attributes are
/// taken as token trees so that serde and utoipa see them as if written in place.
macro_rules! node_struct {
    (
        input
        $(#[$($attr:tt)*])*
        pub struct $name:ident {
            $(#[$($position_doc:tt)*])*
            position_m (example = $position_example:tt),
            $(#[$($track_doc:tt)*])*
            track_m,
            $(#[$($rician_doc:tt)*])*
            rician_k_db (example = $rician_example:tt),
            $($own:tt)*
        }
    ) => {
        $(#[$($attr)*])*
        #[derive(Debug, Clone, Default, Deserialize, Serialize)]
        #[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
        #[serde(deny_unknown_fields)]
        pub struct $name {
            $(#[$($position_doc)*])*
            #[cfg_attr(feature = "service", schema(value_type = Option<crate::model::units::schema::XyM>, example = json!($position_example)))]
            pub position_m: Option<Point2>,
            $(#[$($track_doc)*])*
            #[cfg_attr(feature = "service", schema(value_type = Option<Vec<crate::model::units::schema::XyM>>))]
            pub track_m: Option<Vec<Point2>>,
            /// Receiver noise power σ² in dBm, [-200, 50]. Preset −80.
            #[cfg_attr(feature = "service", schema(example = -80.0))]
            pub noise_dbm: Option<f64>,
            $(#[$($rician_doc)*])*
            #[cfg_attr(feature = "service", schema(example = $rician_example))]
            pub rician_k_db: Option<f64>,
            $($own)*
        }
    };
    (
        expanded
        $(#[$($attr:tt)*])*
        pub struct $name:ident {
            $(#[$($position_doc:tt)*])*
            position_m,
            $(#[$($track_doc:tt)*])*
            track_m,
            $($own:tt)*
        }
    ) => {
        $(#[$($attr)*])*
        #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
        #[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
        #[serde(deny_unknown_fields)]
        pub struct $name {
            $(#[$($position_doc)*])*
            #[serde(skip_serializing_if = "Option::is_none")]
            #[cfg_attr(feature = "service", schema(value_type = Option<crate::model::units::schema::XyM>))]
            pub position_m: Option<Point2>,
            $(#[$($track_doc)*])*
            #[serde(skip_serializing_if = "Option::is_none")]
            #[cfg_attr(feature = "service", schema(value_type = Option<Vec<crate::model::units::schema::XyM>>))]
            pub track_m: Option<Vec<Point2>>,
            pub noise_dbm: f64,
            pub rician_k_db: f64,
            $($own)*
        }
    };
}

/// Scenario as sent by a client. `{}` is the paper preset; every omitted field takes its
/// preset value. Unknown fields are errors.
#[derive(Debug, Clone, Default, Deserialize, Serialize)]
#[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
#[cfg_attr(feature = "service", schema(example = json!({"uav": {"tx_antennas": 16}, "channel": {"model": "los"}, "solver": {"algorithm": "joint"}})))]
pub struct ScenarioInput {
    #[serde(default)]
    pub uav: UavInput,
    #[serde(default)]
    pub time: TimeInput,
    /// The legitimate IoT device (one device). At most one of `device` and `devices`; neither:
    /// the preset device.
    pub device: Option<NodeInput>,
    /// Several IoT devices served by TDMA inside each slot (MODEL.md §8), 1..=64 entries.
    pub devices: Option<Vec<DeviceInput>>,
    /// What to maximise with several devices: `"max_min"` (default) or `"weighted_sum"`.
    pub objective: Option<Objective>,
    /// The untrusted target: sensed, and a potential eavesdropper. Its position may be known
    /// only within `uncertainty_m` (MODEL.md §9).
    #[serde(default)]
    pub target: TargetInput,
    /// Passive eavesdroppers (MODEL.md §9), 0..=16 entries: they listen to every message and are
    /// not sensed. Each needs `position_m` or `track_m`.
    pub eavesdroppers: Option<Vec<TargetInput>>,
    #[serde(default)]
    pub channel: ChannelInput,
    #[serde(default)]
    pub sensing: SensingInput,
    #[serde(default)]
    pub solver: SolverInput,
}

/// UAV platform and arrays.
#[derive(Debug, Clone, Default, Deserialize, Serialize)]
#[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct UavInput {
    /// Horizontal start position `[x, y]` in m (slot 1 is here). Preset `[0, 0]`.
    #[cfg_attr(feature = "service", schema(value_type = Option<crate::model::units::schema::XyM>, example = json!([0.0, 0.0])))]
    pub start_m: Option<Point2>,
    /// Horizontal final position `[x, y]` in m (reached within one step after slot S). Preset `[60, 30]`.
    #[cfg_attr(feature = "service", schema(value_type = Option<crate::model::units::schema::XyM>, example = json!([60.0, 30.0])))]
    pub end_m: Option<Point2>,
    /// Flight altitude H in m, (0, 10000]. Preset 15.
    #[cfg_attr(feature = "service", schema(example = 15.0))]
    pub altitude_m: Option<f64>,
    /// Maximum horizontal speed in m/s, (0, 1000]. Preset 50.
    #[cfg_attr(feature = "service", schema(example = 50.0))]
    pub max_speed_mps: Option<f64>,
    /// Transmit ULA elements Nt, 1..=256. Preset 16.
    #[cfg_attr(feature = "service", schema(example = 16))]
    pub tx_antennas: Option<i64>,
    /// Receive ULA elements Nr, 1..=256. Preset 8.
    #[cfg_attr(feature = "service", schema(example = 8))]
    pub rx_antennas: Option<i64>,
    /// Element spacing δ in wavelengths, (0, 10]. Preset 0.5.
    #[cfg_attr(feature = "service", schema(example = 0.5))]
    pub antenna_spacing_wavelengths: Option<f64>,
    /// Maximum transmit power P in dBm, [-100, 100]. Preset 30. With the sensing stream it is
    /// the total, `||w||² + tr R ≤ P`.
    #[cfg_attr(feature = "service", schema(example = 30.0))]
    pub tx_power_dbm: Option<f64>,
    /// Send a second, pseudo-random stream `z ~ CN(0, R)` for sensing (MODEL.md §10): known to
    /// the UAV alone, it gives the echo without carrying information and jams every
    /// eavesdropper. Preset `false` (one stream, MODEL.md §1–9). Not with `solver.algorithm:
    /// "mrt"` or `solver.beamforming: "sca"`, the single-stream baselines.
    #[cfg_attr(feature = "service", schema(example = false))]
    pub sensing_stream: Option<bool>,
}

/// Time discretisation.
#[derive(Debug, Clone, Default, Deserialize, Serialize)]
#[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct TimeInput {
    /// Number of slots S, 1..=5000. Preset 50.
    #[cfg_attr(feature = "service", schema(example = 50))]
    pub slots: Option<i64>,
    /// Slot length Δ in s, (0, 3600]. Preset 0.6.
    #[cfg_attr(feature = "service", schema(example = 0.6))]
    pub slot_duration_s: Option<f64>,
}

node_struct! {
    input
    /// A ground node: static (`position_m`) or moving (`track_m`, one point per slot).
    pub struct NodeInput {
        /// Static horizontal position `[x, y]` in m. At most one of `position_m` and `track_m`.
        position_m (example = [10.0, 20.0]),
        /// Horizontal position per slot, exactly `time.slots` points `[x, y]` in m.
        track_m,
        /// Rician factor K of this node's link in dB, [-100, 100]. Preset 15 (device) / 5 (target).
        rician_k_db (example = 15.0),
    }
}

node_struct! {
    input
    /// The untrusted target or a passive eavesdropper: a node whose position is known only within
    /// a ground disc of radius `uncertainty_m` around its estimate (MODEL.md §9).
    pub struct TargetInput {
        /// Estimated static position `[x, y]` in m. At most one of `position_m` and `track_m`
        /// (an eavesdropper needs exactly one); the target's preset is `[30, 30]`.
        position_m (example = [30.0, 30.0]),
        /// Estimated position per slot, exactly `time.slots` points `[x, y]` in m.
        track_m,
        /// Rician factor K of this node's links in dB, [-100, 100]. Preset 5.
        rician_k_db (example = 5.0),
        /// Radius r in m of the ground disc around the estimate where the node may really be,
        /// [0, 1000]. Designs hold for every point of it. Preset 0 (position known exactly).
        #[cfg_attr(feature = "service", schema(example = 0.0))]
        pub uncertainty_m: Option<f64>,
    }
}

node_struct! {
    input
    /// One of several devices: the fields of a node plus its weight.
    pub struct DeviceInput {
        /// Static horizontal position `[x, y]` in m. At most one of `position_m` and `track_m`;
        /// neither: the preset device position.
        position_m (example = [10.0, 20.0]),
        /// Horizontal position per slot, exactly `time.slots` points `[x, y]` in m.
        track_m,
        /// Rician factor K of this device's link in dB, [-100, 100]. Preset 15.
        rician_k_db (example = 15.0),
        /// Weight `w_k > 0`, finite, at most 1e6. `max_min` maximises `min_k R̄_k / w_k`,
        /// `weighted_sum` maximises `Σ_k w_k R̄_k`. Preset 1.
        #[cfg_attr(feature = "service", schema(example = 1.0))]
        pub weight: Option<f64>,
    }
}

/// The objective with several devices (MODEL.md §8).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum Objective {
    /// Weighted fairness: maximise `min_k R̄_k / w_k`.
    MaxMin,
    /// Maximise `Σ_k w_k R̄_k`.
    WeightedSum,
}

impl Objective {
    pub fn as_str(self) -> &'static str {
        match self {
            Objective::MaxMin => "max_min",
            Objective::WeightedSum => "weighted_sum",
        }
    }
}

/// Small-scale channel model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
#[serde(rename_all = "lowercase")]
pub enum ChannelModel {
    /// `h = sqrt(K/(1+K))·a(c) + sqrt(1/(1+K))·g`, `g ~ CN(0, I)` drawn per slot and link from `seed`.
    Rician,
    /// Pure line of sight: `h = a(c)`, no randomness.
    Los,
}

/// Large- and small-scale channel.
#[derive(Debug, Clone, Default, Deserialize, Serialize)]
#[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct ChannelInput {
    /// `"rician"` or `"los"`. Preset `"rician"`.
    pub model: Option<ChannelModel>,
    /// Channel power gain ρ at 1 m in dB, [-200, 0]. Preset −30.
    #[cfg_attr(feature = "service", schema(example = -30.0))]
    pub ref_path_loss_db: Option<f64>,
    /// Communication path-loss exponent κ, [1, 10]. Preset 3.1.
    #[cfg_attr(feature = "service", schema(example = 3.1))]
    pub path_loss_exponent: Option<f64>,
    /// Seed of the Rician draws (ChaCha20, docs/algorithms.md), any u64: 0..=18446744073709551615.
    /// JavaScript's `JSON.parse` rounds integers above 2^53 − 1 (9007199254740991). Preset 1.
    #[cfg_attr(feature = "service", schema(example = 1))]
    pub seed: Option<u64>,
}

/// Sensing requirement and echo model.
#[derive(Debug, Clone, Default, Deserialize, Serialize)]
#[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct SensingInput {
    /// Minimum sensing rate Γ in bps/Hz per slot, [0, 100]. At most one of this, `min_snr_db` and
    /// `max_angle_crb_deg`; none: 5.
    #[cfg_attr(feature = "service", schema(example = 5.0))]
    pub min_rate_bps_hz: Option<f64>,
    /// Minimum echo SNR in dB per slot, [-100, 300]. Alternative to `min_rate_bps_hz`.
    pub min_snr_db: Option<f64>,
    /// Largest root Cramér–Rao bound of the target's angle θ from the array axis, in degrees,
    /// per slot (under uncertainty: at every point of the target's disc), (0, 90] (MODEL.md §11).
    /// Alternative to `min_rate_bps_hz`. Needs `uav.rx_antennas` ≥ 2. The CRB uses the LoS
    /// parts of the channels (under `rician` it bounds the beam's gain along the LoS steering
    /// vector, not along the Rician `h_e` the target-Eve hears). `uav.sensing_stream` meets it
    /// with the beam's energy along the steering vector's derivative (MODEL.md fact 17). Both
    /// channel models take it with uncertainty discs and eavesdroppers, with one stream or two.
    #[cfg_attr(feature = "service", schema(example = 0.1))]
    pub max_angle_crb_deg: Option<f64>,
    /// `L`, the samples per slot the angle estimate uses, 1..=1000000. Default 256. It scales the
    /// CRB (`metrics.per_slot.angle_crb_deg`) whatever the requirement.
    #[cfg_attr(feature = "service", schema(example = 256, minimum = 1, maximum = 1000000))]
    pub snapshots: Option<u32>,
    /// Sensing path-loss exponent α (round trip gain ∝ d^(−2α)), [0.5, 10]. Preset 1.5.
    #[cfg_attr(feature = "service", schema(example = 1.5))]
    pub path_loss_exponent: Option<f64>,
    /// Reflection gain ς of the target in dB, [-100, 100]. Preset 0.
    #[cfg_attr(feature = "service", schema(example = 0.0))]
    pub reflection_gain_db: Option<f64>,
    /// Echo receiver noise σ_r² in dBm, [-250, 50]. Preset −110.
    #[cfg_attr(feature = "service", schema(example = -110.0))]
    pub noise_dbm: Option<f64>,
}

/// Which optimiser produces the trajectory and beams.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
#[serde(rename_all = "lowercase")]
pub enum Algorithm {
    /// Proximal-gradient ascent on the reduced problem (MODEL.md fact 5), multi-start. Default.
    Joint,
    /// The paper's Algorithm 1: alternating beam / trajectory / receive steps.
    Ao,
    /// Baseline: straight line, exact beams.
    Straight,
    /// Baseline: sensing-constrained maximum-ratio beams (device gain only), trajectory optimised.
    Mrt,
    /// Baseline: fly to the best hover point, hover, fly to the end.
    Hover,
}

impl Algorithm {
    pub fn as_str(self) -> &'static str {
        match self {
            Algorithm::Joint => "joint",
            Algorithm::Ao => "ao",
            Algorithm::Straight => "straight",
            Algorithm::Mrt => "mrt",
            Algorithm::Hover => "hover",
        }
    }
}

/// Transmit beam step used by `ao`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
#[serde(rename_all = "lowercase")]
pub enum Beamforming {
    /// Globally optimal per-slot beam (MODEL.md fact 3).
    Exact,
    /// The paper's successive convex approximation (one conic program per slot).
    Sca,
}

/// Solver selection and stopping rules.
#[derive(Debug, Clone, Default, Deserialize, Serialize)]
#[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct SolverInput {
    /// Preset `"joint"`.
    pub algorithm: Option<Algorithm>,
    /// Preset `"exact"`.
    pub beamforming: Option<Beamforming>,
    /// Outer iterations, 1..=100000. Preset 100.
    #[cfg_attr(feature = "service", schema(example = 100))]
    pub max_iterations: Option<i64>,
    /// Relative objective change that stops the outer loop, (0, 1]. Preset 1e-6.
    #[cfg_attr(feature = "service", schema(example = 1e-6))]
    pub tolerance: Option<f64>,
    /// Wall-clock limit in s, (0, 86400]. Preset 60.
    #[cfg_attr(feature = "service", schema(example = 60.0))]
    pub time_limit_s: Option<f64>,
    /// Compute the hover upper bound and the gap (MODEL.md fact 6). Preset true.
    pub upper_bound: Option<bool>,
}

/// Fully expanded scenario: every field present. Same JSON names as [`ScenarioInput`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    pub uav: Uav,
    pub time: Time,
    /// Present for a one-device scenario.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub device: Option<Node>,
    /// Present for a scenario written with `devices` (even with one entry).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub devices: Option<Vec<Device>>,
    pub objective: Objective,
    pub target: Target,
    /// Passive eavesdroppers (MODEL.md §9); empty for none.
    #[serde(default)]
    pub eavesdroppers: Vec<Target>,
    pub channel: Channel,
    pub sensing: Sensing,
    pub solver: SolverConfig,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct Uav {
    #[cfg_attr(feature = "service", schema(value_type = crate::model::units::schema::XyM))]
    pub start_m: Point2,
    #[cfg_attr(feature = "service", schema(value_type = crate::model::units::schema::XyM))]
    pub end_m: Point2,
    pub altitude_m: f64,
    pub max_speed_mps: f64,
    pub tx_antennas: usize,
    pub rx_antennas: usize,
    pub antenna_spacing_wavelengths: f64,
    pub tx_power_dbm: f64,
    /// MODEL.md §10's dedicated sensing stream. Results stored before the field existed
    /// read as `false`.
    #[serde(default)]
    pub sensing_stream: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct Time {
    pub slots: usize,
    pub slot_duration_s: f64,
}

node_struct! {
    expanded
    pub struct Node {
        /// Present for a static node.
        position_m,
        /// Present for a moving node: one point per slot.
        track_m,
    }
}

/// Where a node with this position or track is in slot `s` (0-based).
fn position_at(position_m: Option<Point2>, track_m: Option<&[Point2]>, s: usize) -> Point2 {
    match (track_m, position_m) {
        (Some(track), _) => track[s],
        (None, Some(p)) => p,
        (None, None) => unreachable!("validated node has a position or a track"),
    }
}

impl Node {
    /// Position in slot `s` (0-based). Validation guarantees exactly one of the two forms.
    pub fn at(&self, s: usize) -> Point2 {
        position_at(self.position_m, self.track_m.as_deref(), s)
    }

    pub fn is_static(&self) -> bool {
        self.track_m.is_none()
    }
}

node_struct! {
    expanded
    /// The target or an eavesdropper, expanded: a node and the radius of its uncertainty disc.
    pub struct Target {
        /// Present for a static node (the estimate).
        position_m,
        /// Present for a moving node: the estimate in every slot.
        track_m,
        /// Radius of the uncertainty disc, m (0: the position is known).
        #[serde(default)]
        pub uncertainty_m: f64,
    }
}

impl Target {
    /// Estimated position in slot `s` (0-based).
    pub fn at(&self, s: usize) -> Point2 {
        position_at(self.position_m, self.track_m.as_deref(), s)
    }

    /// The node at its estimate (the radius aside).
    pub fn node(&self) -> Node {
        Node { position_m: self.position_m, track_m: self.track_m.clone(), noise_dbm: self.noise_dbm, rician_k_db: self.rician_k_db }
    }
}

node_struct! {
    expanded
    /// One of several devices, expanded.
    pub struct Device {
        position_m,
        track_m,
        pub weight: f64,
    }
}

impl Device {
    /// The device as a node (its weight aside).
    pub fn node(&self) -> Node {
        Node { position_m: self.position_m, track_m: self.track_m.clone(), noise_dbm: self.noise_dbm, rician_k_db: self.rician_k_db }
    }
}

impl Scenario {
    /// Every device with its weight: the one `device` (weight 1) or the `devices` array.
    pub fn device_nodes(&self) -> Vec<(Node, f64)> {
        match (&self.devices, &self.device) {
            (Some(list), _) => list.iter().map(|d| (d.node(), d.weight)).collect(),
            (None, Some(node)) => vec![(node.clone(), 1.0)],
            (None, None) => unreachable!("validated scenario has a device"),
        }
    }

    /// Whether the design must be robust (MODEL.md §9): the target's position is uncertain or
    /// eavesdroppers listen. Otherwise §1–8 apply exactly.
    pub fn is_robust(&self) -> bool {
        self.target.uncertainty_m > 0.0 || !self.eavesdroppers.is_empty()
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct Channel {
    pub model: ChannelModel,
    pub ref_path_loss_db: f64,
    pub path_loss_exponent: f64,
    pub seed: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct Sensing {
    /// Exactly one of `min_rate_bps_hz` / `min_snr_db` / `max_angle_crb_deg` is present.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub min_rate_bps_hz: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub min_snr_db: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_angle_crb_deg: Option<f64>,
    /// Records stored before MODEL.md §11 have no `snapshots`: theirs is the default.
    #[serde(default = "default_snapshots")]
    pub snapshots: u32,
    pub path_loss_exponent: f64,
    pub reflection_gain_db: f64,
    pub noise_dbm: f64,
}

/// MODEL.md §11: `L` when a scenario does not give it.
pub const DEFAULT_SNAPSHOTS: u32 = 256;

fn default_snapshots() -> u32 {
    DEFAULT_SNAPSHOTS
}

impl Sensing {
    /// Required echo SNR (linear): `2^Γ − 1`, or `10^(snr_db/10)`; with a CRB requirement, the
    /// SNR it asks for with the target broadside (`sin²θ = 1`, MODEL.md fact 16):
    /// `Nr / (2Lε·Q)`, `Q = ||ḃ||² − |bᴴḃ|²/Nr` ([`crate::channel::angle_curvature`]).
    pub fn min_snr_linear(&self, rx_antennas: usize, spacing_wavelengths: f64) -> f64 {
        if let Some(deg) = self.max_angle_crb_deg {
            let eps_rad2 = deg.to_radians().powi(2);
            let q = crate::channel::angle_curvature(rx_antennas, spacing_wavelengths);
            return rx_antennas as f64 / (2.0 * f64::from(self.snapshots) * eps_rad2 * q);
        }
        match (self.min_rate_bps_hz, self.min_snr_db) {
            (_, Some(db)) => 10f64.powf(db / 10.0),
            (Some(rate), None) => rate.exp2() - 1.0,
            (None, None) => unreachable!("validated sensing has a requirement"),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct SolverConfig {
    pub algorithm: Algorithm,
    pub beamforming: Beamforming,
    pub max_iterations: usize,
    pub tolerance: f64,
    pub time_limit_s: f64,
    pub upper_bound: bool,
}
