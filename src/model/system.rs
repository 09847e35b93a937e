//! A validated scenario in the solver's units: watts, linear gains, per-slot node positions.

use super::scenario::{Algorithm, Beamforming, ChannelModel, Objective, Point2, Scenario};
use super::units::{db_to_lin, dbm_to_w};

/// Everything the solvers need, derived once from a validated [`Scenario`].
#[derive(Debug, Clone)]
pub struct System {
    pub slots: usize,
    pub altitude_m: f64,
    /// `D = v_max·Δ`, the largest horizontal move per slot.
    pub max_step_m: f64,
    pub start_m: Point2,
    pub end_m: Point2,
    pub tx_antennas: usize,
    pub rx_antennas: usize,
    pub spacing_wavelengths: f64,
    /// Transmit power budget P in W (`||w||² ≤ P`).
    pub power_w: f64,
    /// Position per slot (length `slots`) of the device this system's channels serve: device 0
    /// as built, device `k` after [`System::for_device`].
    pub device_m: Vec<Point2>,
    /// Target (Eve) position per slot, length `slots`.
    pub target_m: Vec<Point2>,
    /// The served device and the target are both static.
    pub static_nodes: bool,
    /// The target is static (shared by every device's system).
    pub target_static: bool,
    pub noise_device_w: f64,
    pub noise_eve_w: f64,
    pub noise_echo_w: f64,
    /// Rician factors (linear). Unused with the LoS model.
    pub rician_k_device: f64,
    pub rician_k_target: f64,
    pub model: ChannelModel,
    pub seed: u64,
    /// ChaCha20 stream of the served device's scatter (MODEL.md §8: 0 for device 0, `2 + k`
    /// for device `k ≥ 1`).
    pub device_stream: u64,
    /// Every device (one for a `device` scenario).
    pub devices: Vec<DeviceLink>,
    /// The scenario used `devices` (the result then has the shape of MODEL.md §8).
    pub multi_device: bool,
    /// Every listener of MODEL.md §9: index 0 is the UT (at `target_m`), index `j + 1` the
    /// passive eavesdropper `j`.
    pub listeners: Vec<ListenerLink>,
    /// Some disc has a radius or an eavesdropper listens: the robust design of MODEL.md §9.
    pub robust: bool,
    /// MODEL.md §10: a dedicated sensing stream beside the information beam.
    pub sensing_stream: bool,
    pub objective: Objective,
    /// ρ: power gain at 1 m (linear).
    pub ref_gain: f64,
    /// κ: communication path-loss exponent.
    pub kappa: f64,
    /// α: sensing path-loss exponent (round trip gain ∝ d^(−2α)).
    pub alpha: f64,
    /// ς: reflection gain (linear).
    pub reflection_gain: f64,
    /// Required echo SNR (linear), `2^Γ − 1` or from dB; with a CRB requirement the SNR it asks
    /// for broadside, the smallest over angles ([`System::required_echo_snr`]).
    pub min_echo_snr: f64,
    /// MODEL.md §11: the requirement is a limit on the angle's CRB (`min_echo_snr` then holds
    /// it as its broadside SNR, fact 16).
    pub angle_crb_limited: bool,
    /// `L`, samples per slot of the angle estimate.
    pub snapshots: f64,
    pub algorithm: Algorithm,
    pub beamforming: Beamforming,
    pub max_iterations: usize,
    pub tolerance: f64,
    pub time_limit_s: f64,
    pub upper_bound: bool,
}

/// One device's link parameters in solver units.
#[derive(Debug, Clone)]
pub struct DeviceLink {
    /// Position per slot, length `slots`.
    pub position_m: Vec<Point2>,
    pub is_static: bool,
    pub noise_w: f64,
    /// Rician factor (linear).
    pub rician_k: f64,
    /// `w_k > 0`.
    pub weight: f64,
    /// Scatter stream (see [`System::device_stream`]).
    pub stream: u64,
}

/// A listener (the UT or a passive eavesdropper) in solver units (MODEL.md §9).
#[derive(Debug, Clone)]
pub struct ListenerLink {
    /// Estimated position per slot, length `slots`.
    pub position_m: Vec<Point2>,
    pub is_static: bool,
    /// Radius of the ground disc around the estimate where it may be, m.
    pub radius_m: f64,
    pub noise_w: f64,
    /// Rician factor (linear).
    pub rician_k: f64,
    /// ChaCha20 stream of its transmit-side scatter: 1 for the UT (whose receive side is 2),
    /// `2 + K + j` for eavesdropper `j` with `K` devices.
    pub stream: u64,
}

/// The scatter stream of device `k` (0-based): streams 1 and 2 belong to the target.
pub fn device_stream(k: usize) -> u64 {
    if k == 0 {
        0
    } else {
        2 + k as u64
    }
}

impl System {
    /// The same system with its device-specific fields (`device_m`, noise, Rician factor,
    /// scatter stream) set to device `k`'s: every single-device routine then serves device `k`.
    pub fn for_device(&self, k: usize) -> System {
        let d = &self.devices[k];
        System {
            device_m: d.position_m.clone(),
            static_nodes: d.is_static && self.target_static,
            noise_device_w: d.noise_w,
            rician_k_device: d.rician_k,
            device_stream: d.stream,
            ..self.clone()
        }
    }

    /// `|β|² = ς ρ² d^(−2α)`, the echo's round-trip power gain from a target at distance `d_m`.
    pub fn echo_path_gain(&self, d_m: f64) -> f64 {
        self.reflection_gain * self.ref_gain * self.ref_gain * d_m.powf(-2.0 * self.alpha)
    }

    /// The echo SNR sensing needs from a target at direction cosine `cos_target` (MODEL.md §2 and
    /// fact 16): `γ_min` for a rate or SNR requirement; for a CRB, `γ_min / sin²θ`, since the
    /// angle's CRB is `Nr / (2L·Q·γ_s·sin²θ)` with LoS channels. Infinite on the array's axis.
    pub fn required_echo_snr(&self, cos_target: f64) -> f64 {
        if self.angle_crb_limited {
            self.min_echo_snr / (1.0 - cos_target * cos_target).max(0.0)
        } else {
            self.min_echo_snr
        }
    }

    /// How much farther sensing reaches than one stream's beam does, as a factor on the gain
    /// product `||h_r||²·||h_e||²` of fact 5's disc. 1 but under a CRB limit with the sensing
    /// stream (fact 17), where the angle information per watt can be `Nr·Q_t` instead of
    /// `Q_r·Nt` (`Q_N` = [`crate::channel::angle_curvature`]): the most `F − |G|²/E` any
    /// `R_x` of power `P` reaches is `P·max(Q_r·Nt, Nr·Q_t)` (a minimax over the nuisance, see
    /// [`crate::solver::stream::nulling`]), so the limit can be met iff fact 16's threshold is
    /// at most `P·Nt` times this factor.
    pub fn sensing_reach_factor(&self) -> f64 {
        if !(self.angle_crb_limited && self.sensing_stream) {
            return 1.0;
        }
        let curvature = |n: usize| crate::channel::angle_curvature(n, self.spacing_wavelengths);
        let (nt, nr) = (self.tx_antennas as f64, self.rx_antennas as f64);
        (nr * curvature(self.tx_antennas) / (nt * curvature(self.rx_antennas))).max(1.0)
    }

    pub fn device_count(&self) -> usize {
        self.devices.len()
    }

    /// The same system at the estimates alone: no discs, no eavesdroppers (MODEL.md §9's
    /// `metrics.nominal` and the bound of fact 11).
    pub fn nominal(&self) -> System {
        let mut ut = self.listeners[0].clone();
        ut.radius_m = 0.0;
        System { listeners: vec![ut], robust: false, ..self.clone() }
    }

    pub fn new(sc: &Scenario) -> Self {
        let slots = sc.time.slots;
        let devices: Vec<DeviceLink> = sc
            .device_nodes()
            .into_iter()
            .enumerate()
            .map(|(k, (node, weight))| DeviceLink {
                position_m: (0..slots).map(|s| node.at(s)).collect(),
                is_static: node.is_static(),
                noise_w: dbm_to_w(node.noise_dbm),
                rician_k: db_to_lin(node.rician_k_db),
                weight,
                stream: device_stream(k),
            })
            .collect();
        let first = devices[0].clone();
        let device_count = devices.len() as u64;
        let target = ListenerLink {
            position_m: (0..slots).map(|s| sc.target.at(s)).collect(),
            is_static: sc.target.track_m.is_none(),
            radius_m: sc.target.uncertainty_m,
            noise_w: dbm_to_w(sc.target.noise_dbm),
            rician_k: db_to_lin(sc.target.rician_k_db),
            stream: 1,
        };
        let listeners: Vec<ListenerLink> = std::iter::once(target)
            .chain(sc.eavesdroppers.iter().enumerate().map(|(j, e)| {
                ListenerLink {
                    position_m: (0..slots).map(|s| e.at(s)).collect(),
                    is_static: e.track_m.is_none(),
                    radius_m: e.uncertainty_m,
                    noise_w: dbm_to_w(e.noise_dbm),
                    rician_k: db_to_lin(e.rician_k_db),
                    stream: 2 + device_count + j as u64,
                }
            }))
            .collect();
        System {
            slots,
            altitude_m: sc.uav.altitude_m,
            max_step_m: sc.uav.max_speed_mps * sc.time.slot_duration_s,
            start_m: sc.uav.start_m,
            end_m: sc.uav.end_m,
            tx_antennas: sc.uav.tx_antennas,
            rx_antennas: sc.uav.rx_antennas,
            spacing_wavelengths: sc.uav.antenna_spacing_wavelengths,
            power_w: dbm_to_w(sc.uav.tx_power_dbm),
            device_m: first.position_m.clone(),
            target_m: listeners[0].position_m.clone(),
            static_nodes: first.is_static && listeners[0].is_static,
            target_static: listeners[0].is_static,
            noise_device_w: first.noise_w,
            noise_eve_w: dbm_to_w(sc.target.noise_dbm),
            noise_echo_w: dbm_to_w(sc.sensing.noise_dbm),
            rician_k_device: first.rician_k,
            rician_k_target: db_to_lin(sc.target.rician_k_db),
            model: sc.channel.model,
            seed: sc.channel.seed,
            device_stream: first.stream,
            multi_device: sc.devices.is_some(),
            robust: sc.is_robust(),
            sensing_stream: sc.uav.sensing_stream,
            listeners,
            objective: sc.objective,
            devices,
            ref_gain: db_to_lin(sc.channel.ref_path_loss_db),
            kappa: sc.channel.path_loss_exponent,
            alpha: sc.sensing.path_loss_exponent,
            reflection_gain: db_to_lin(sc.sensing.reflection_gain_db),
            min_echo_snr: sc.sensing.min_snr_linear(sc.uav.rx_antennas, sc.uav.antenna_spacing_wavelengths),
            angle_crb_limited: sc.sensing.max_angle_crb_deg.is_some(),
            snapshots: f64::from(sc.sensing.snapshots),
            algorithm: sc.solver.algorithm,
            beamforming: sc.solver.beamforming,
            max_iterations: sc.solver.max_iterations,
            tolerance: sc.solver.tolerance,
            time_limit_s: sc.solver.time_limit_s,
            upper_bound: sc.solver.upper_bound,
        }
    }
}
