//! A validated scenario in the solver's units: watts, linear gains, per-slot node positions.

use super::scenario::{Algorithm, Beamforming, ChannelModel, Point2, Scenario};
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
    /// Device position per slot, length `slots`.
    pub device_m: Vec<Point2>,
    /// Target (Eve) position per slot, length `slots`.
    pub target_m: Vec<Point2>,
    pub static_nodes: bool,
    pub noise_device_w: f64,
    pub noise_eve_w: f64,
    pub noise_echo_w: f64,
    /// Rician factors (linear). Unused with the LoS model.
    pub rician_k_device: f64,
    pub rician_k_target: f64,
    pub model: ChannelModel,
    pub seed: u64,
    /// ρ: power gain at 1 m (linear).
    pub ref_gain: f64,
    /// κ: communication path-loss exponent.
    pub kappa: f64,
    /// α: sensing path-loss exponent (round trip gain ∝ d^(−2α)).
    pub alpha: f64,
    /// ς: reflection gain (linear).
    pub reflection_gain: f64,
    /// Required echo SNR (linear), `2^Γ − 1` or from dB.
    pub min_echo_snr: f64,
    pub algorithm: Algorithm,
    pub beamforming: Beamforming,
    pub max_iterations: usize,
    pub tolerance: f64,
    pub time_limit_s: f64,
    pub upper_bound: bool,
}

impl System {
    pub fn new(sc: &Scenario) -> Self {
        let slots = sc.time.slots;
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
            device_m: (0..slots).map(|s| sc.device.at(s)).collect(),
            target_m: (0..slots).map(|s| sc.target.at(s)).collect(),
            static_nodes: sc.device.is_static() && sc.target.is_static(),
            noise_device_w: dbm_to_w(sc.device.noise_dbm),
            noise_eve_w: dbm_to_w(sc.target.noise_dbm),
            noise_echo_w: dbm_to_w(sc.sensing.noise_dbm),
            rician_k_device: db_to_lin(sc.device.rician_k_db),
            rician_k_target: db_to_lin(sc.target.rician_k_db),
            model: sc.channel.model,
            seed: sc.channel.seed,
            ref_gain: db_to_lin(sc.channel.ref_path_loss_db),
            kappa: sc.channel.path_loss_exponent,
            alpha: sc.sensing.path_loss_exponent,
            reflection_gain: db_to_lin(sc.sensing.reflection_gain_db),
            min_echo_snr: sc.sensing.min_snr_linear(),
            algorithm: sc.solver.algorithm,
            beamforming: sc.solver.beamforming,
            max_iterations: sc.solver.max_iterations,
            tolerance: sc.solver.tolerance,
            time_limit_s: sc.solver.time_limit_s,
            upper_bound: sc.solver.upper_bound,
        }
    }
}
