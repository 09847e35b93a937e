//! The paper preset of MODEL.md §5: what `{}` expands to.

use super::scenario::*;

/// The fully expanded paper preset.
pub fn paper_preset() -> Scenario {
    Scenario {
        uav: Uav {
            start_m: [0.0, 0.0],
            end_m: [60.0, 30.0],
            altitude_m: 15.0,
            max_speed_mps: 50.0,
            tx_antennas: 16,
            rx_antennas: 8,
            antenna_spacing_wavelengths: 0.5,
            tx_power_dbm: 30.0,
            sensing_stream: false,
        },
        time: Time { slots: 50, slot_duration_s: 0.6 },
        device: Some(Node { position_m: Some([10.0, 20.0]), track_m: None, noise_dbm: -80.0, rician_k_db: 15.0 }),
        devices: None,
        objective: Objective::MaxMin,
        target: Target { position_m: Some([30.0, 30.0]), track_m: None, noise_dbm: -80.0, rician_k_db: 5.0, uncertainty_m: 0.0 },
        eavesdroppers: Vec::new(),
        channel: Channel {
            model: ChannelModel::Rician,
            ref_path_loss_db: -30.0,
            path_loss_exponent: 3.1,
            seed: 1,
        },
        sensing: Sensing {
            min_rate_bps_hz: Some(5.0),
            min_snr_db: None,
            max_angle_crb_deg: None,
            snapshots: super::scenario::DEFAULT_SNAPSHOTS,
            path_loss_exponent: 1.5,
            reflection_gain_db: 0.0,
            noise_dbm: -110.0,
        },
        solver: SolverConfig {
            algorithm: Algorithm::Joint,
            beamforming: Beamforming::Exact,
            max_iterations: 100,
            tolerance: 1e-6,
            time_limit_s: 60.0,
            upper_bound: true,
        },
    }
}

/// `k_count` devices evenly spaced on a circle of `radius_m` around the preset device position
/// `[10, 20]` (the first at angle 0, i.e. at `[10 + radius_m, 20]`), as `devices` JSON entries:
/// the multi-device layout of the benchmarks and the reproduction.
pub fn device_ring(k_count: usize, radius_m: f64) -> Vec<serde_json::Value> {
    (0..k_count)
        .map(|k| {
            let angle = 2.0 * std::f64::consts::PI * k as f64 / k_count.max(1) as f64;
            serde_json::json!({"position_m": [10.0 + radius_m * angle.cos(), 20.0 + radius_m * angle.sin()]})
        })
        .collect()
}
