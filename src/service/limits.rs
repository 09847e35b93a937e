//! Per-job cost limits of the server (on top of the model's own ranges).
//!
//! * `time.slots × (K·uav.tx_antennas + uav.rx_antennas) ≤ --max-slot-antennas`, with K the
//!   number of devices (1 without `devices`; default 256 000: the preset is 50 × 24 = 1 200,
//!   `S = 1000, Nt = Nr = 64` is 128 000, 16 devices at `S = 200, Nt = 16` are 52 800; the model
//!   alone allows up to 5000 × (64·256 + 256)). Memory and time per iteration grow with it: every
//!   device has its own channel and beam in every slot.
//! * With `solver.upper_bound = true`: `K × time.slots × uav.tx_antennas ≤ --max-bound-work`
//!   (default 65 536: `S = 1000, Nt = 64` passes). The hover bound grid-searches every slot whose
//!   channel differs (every slot for Rician or moving nodes) and each grid point costs `O(Nt)`,
//!   so its work grows with `slots × Nt` on top of the optimisation itself.
//! * A robust scenario (MODEL.md §9: `target.uncertainty_m > 0` or eavesdroppers):
//!   `K × time.slots × (1 + eavesdroppers) × uav.tx_antennas ≤ --max-robust-work` (default
//!   20 000). Every iteration searches every disc of every slot (and sub-slot), and the final stage solves a
//!   semidefinite relaxation per slot whose size grows with the listeners and the antennas. The
//!   preset with a target disc is 800 (about 2 s); with 16 eavesdroppers it is 13 600; 16
//!   eavesdroppers at 5 000 slots (1.36 M) are refused up front instead of running for an hour.
//! * `solver.time_limit_s` above `--max-time-limit-s` (default 300 s) is clamped to it; the
//!   stored scenario (`scenario` in the job record) shows the clamped value.
//!
//! A violation is a 422 problem with `errors[]` naming the limit and its configured value.

use crate::model::{FieldError, Scenario};

use super::error::AppError;
use super::Config;

// The defaults stay reachable here, where the rules they bound are written; they are defined in
// `config` with every other flag's default, so `config` does not import this module.
pub use super::config::{DEFAULT_MAX_BOUND_WORK, DEFAULT_MAX_ROBUST_WORK, DEFAULT_MAX_SLOT_ANTENNAS, DEFAULT_MAX_TIME_LIMIT_S};

/// Check the cost limits and clamp the time limit. `Err` is a 422 listing every violation.
pub fn apply(config: &Config, scenario: &mut Scenario) -> Result<(), AppError> {
    let mut errors = Vec::new();
    let s = scenario.time.slots;
    let (nt, nr) = (scenario.uav.tx_antennas, scenario.uav.rx_antennas);
    let k = scenario.devices.as_ref().map_or(1, Vec::len);
    let size = s.saturating_mul(k.saturating_mul(nt).saturating_add(nr));
    // Name the devices in the message only when there are several, as the one-device form stays.
    let (k_text, k_factor) = if k > 1 { ("devices × ", format!("{k} × ")) } else { ("", String::new()) };
    if size > config.max_slot_antennas {
        errors.push(FieldError {
            path: "time.slots".into(),
            message: format!(
                "time.slots × ({k_text}uav.tx_antennas + uav.rx_antennas) = {s} × ({k_factor}{nt} + {nr}) = {size} exceeds the \
                 server limit max_slot_antennas = {} (--max-slot-antennas)",
                config.max_slot_antennas
            ),
        });
    }
    if scenario.solver.upper_bound {
        let work = s.saturating_mul(nt).saturating_mul(k);
        if work > config.max_bound_work {
            errors.push(FieldError {
                path: "solver.upper_bound".into(),
                message: format!(
                    "with solver.upper_bound = true, {k_text}time.slots × uav.tx_antennas = {k_factor}{s} × {nt} = {work} exceeds the \
                     server limit max_bound_work = {} (--max-bound-work); set solver.upper_bound to false or use \
                     fewer slots, antennas or devices",
                    config.max_bound_work
                ),
            });
        }
    }
    if scenario.is_robust() {
        let listeners = 1 + scenario.eavesdroppers.len();
        // One robust beam per (slot, device): every sub-slot searches every disc.
        let work = s.saturating_mul(k).saturating_mul(listeners).saturating_mul(nt);
        if work > config.max_robust_work {
            errors.push(FieldError {
                path: if scenario.eavesdroppers.is_empty() { "target.uncertainty_m".into() } else { "eavesdroppers".into() },
                message: format!(
                    "a robust design's {k_text}time.slots × (1 + eavesdroppers) × uav.tx_antennas = {k_factor}{s} × {listeners} × {nt} = \
                     {work} exceeds the server limit max_robust_work = {} (--max-robust-work); use fewer slots, eavesdroppers, \
                     antennas or devices",
                    config.max_robust_work
                ),
            });
        }
    }
    if !errors.is_empty() {
        return Err(AppError::InvalidScenario(errors));
    }
    if scenario.solver.time_limit_s > config.max_time_limit_s {
        scenario.solver.time_limit_s = config.max_time_limit_s;
    }
    Ok(())
}
