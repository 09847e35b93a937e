//! Per-slot performance metrics of MODEL.md §2, computed from positions and beams only.

use serde::{Deserialize, Serialize};

use crate::channel::{CVec, SlotChannel};
use crate::model::units::{lin_to_db, w_to_dbm};
use crate::model::System;
use crate::solver::slot::Transmission;

/// Arrays of S numbers, one per slot. With several devices (MODEL.md §8) the result's
/// `metrics.per_slot` has only `secrecy_rate_bps_hz` (`Σ_k a[k,s]·R[k,s]`) and
/// `sensing_rate_bps_hz` (the smallest over the slot's beams); each `metrics.per_device[k]`
/// has all six, for device `k`'s sub-slot.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
pub struct PerSlot {
    /// `[log2(1+γ_d) − log2(1+γ_e)]⁺`, bps/Hz (per device: times its fraction `a[k,s]`).
    pub secrecy_rate_bps_hz: Vec<f64>,
    /// `log2(1+γ_d)`, bps/Hz.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub device_rate_bps_hz: Option<Vec<f64>>,
    /// `log2(1+γ_e)`, the eavesdropper's rate, bps/Hz.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub eve_rate_bps_hz: Option<Vec<f64>>,
    /// `log2(1+γ_s)`, bps/Hz.
    pub sensing_rate_bps_hz: Vec<f64>,
    /// Echo SNR `γ_s`, dB.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub echo_snr_db: Option<Vec<f64>>,
    /// The transmit power `||w||² + tr R`, dBm (`tr R = 0` without the sensing stream).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tx_power_dbm: Option<Vec<f64>>,
    /// With the sensing stream (MODEL.md §10): its power `tr R`, dBm; `null` where it is 0.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sensing_stream_power_dbm: Option<Vec<Option<f64>>>,
    /// MODEL.md fact 12: the secrecy capacity `[log2 λ_max(I + aP h_dh_dᴴ, I + bP h_eh_eᴴ)]⁺` at the
    /// reported position, bps/Hz: no transmission (one stream or two, any beams) keeps more
    /// secret. With eavesdroppers the smallest over the Eves at their estimates (it bounds the
    /// robust value too). Every one-device result has it; with several devices it is in
    /// `per_device[k].per_slot`, for device `k`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub secrecy_capacity_bps_hz: Option<Vec<f64>>,
    /// MODEL.md §11: the root Cramér–Rao bound of the target's angle θ (from the array axis),
    /// degrees, for the reported beams (and stream), the UAV's position and `sensing.snapshots`;
    /// with an uncertainty disc the largest over it. `null` where the echo carries no angle
    /// information (no power toward the target, one receive antenna). Every one-device result
    /// has it, whatever the sensing requirement; with several devices it is in
    /// `per_device[k].per_slot`, for device `k`'s sub-slot.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub angle_crb_deg: Option<Vec<Option<f64>>>,
    /// Results that bound their slots (robust designs, the sensing stream): per slot
    /// `beam_bounds_bps_hz − secrecy`, bps/Hz, where the bound was certified (`null` where not);
    /// per device with several devices, for the sub-slot's own rate (empty sub-slots included:
    /// they may stay short, and only used ones can make a result `uncertified`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bound_gap_bps_hz: Option<Vec<Option<f64>>>,
    /// Robust designs (MODEL.md §9): per slot the listener and the point of its disc that set
    /// `eve_rate_bps_hz`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub worst_eve: Option<Vec<WorstEve>>,
}

/// Where the Eve rate of a robust slot is set (MODEL.md §9).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
pub struct WorstEve {
    /// 0 is the untrusted target, `j + 1` is `eavesdroppers[j]`.
    pub eve: usize,
    /// The point of that listener's disc, `[x, y]` in m.
    #[cfg_attr(feature = "service", schema(value_type = crate::model::units::schema::XyM))]
    pub position_m: [f64; 2],
}

/// One device's metrics in a multi-device result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
pub struct DeviceMetrics {
    /// `R̄_k = (1/S) Σ_s a[k,s]·R[k,s]`, bps/Hz.
    pub avg_secrecy_rate_bps_hz: f64,
    /// `secrecy_rate_bps_hz` is `a[k,s]·R[k,s]`; the other arrays hold during the sub-slot.
    pub per_slot: PerSlot,
}

/// Metrics of a trajectory with its beams.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
pub struct Metrics {
    /// The objective's value, bps/Hz: the average secrecy rate with one device; with several
    /// `min_k R̄_k / w_k` (`max_min`) or `Σ_k w_k R̄_k` (`weighted_sum`).
    pub objective_bps_hz: f64,
    /// Average of the per-slot secrecy rates, bps/Hz (with several devices `Σ_k R̄_k`).
    pub avg_secrecy_rate_bps_hz: f64,
    /// Smallest per-slot sensing rate, bps/Hz.
    pub min_sensing_rate_bps_hz: f64,
    /// Several devices: `min_k R̄_k`, bps/Hz.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub min_device_secrecy_rate_bps_hz: Option<f64>,
    pub per_slot: PerSlot,
    /// Several devices: one entry per device, in the order of `devices`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub per_device: Option<Vec<DeviceMetrics>>,
    /// Robust designs (MODEL.md §9): the same metrics at the estimates alone (no disc, no
    /// eavesdroppers), so that a client sees what robustness costs. The metrics above are the
    /// worst case.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "service", schema(no_recursion))]
    pub nominal: Option<Box<Metrics>>,
}

/// The objective from per-slot values: `(1/S) Σ [v_s]⁺`, bps/Hz.
pub fn average_secrecy(values: &[f64]) -> f64 {
    values.iter().map(|v| v.max(0.0)).sum::<f64>() / values.len().max(1) as f64
}

/// Per-slot quantities of one slot.
#[derive(Debug, Clone, Copy)]
pub struct SlotMetrics {
    pub device_snr: f64,
    pub eve_snr: f64,
    pub echo_snr: f64,
    pub power_w: f64,
}

impl SlotMetrics {
    pub fn device_rate(&self) -> f64 {
        self.device_snr.ln_1p() / std::f64::consts::LN_2
    }
    pub fn eve_rate(&self) -> f64 {
        self.eve_snr.ln_1p() / std::f64::consts::LN_2
    }
    pub fn secrecy_rate(&self) -> f64 {
        (self.device_rate() - self.eve_rate()).max(0.0)
    }
    pub fn sensing_rate(&self) -> f64 {
        self.echo_snr.ln_1p() / std::f64::consts::LN_2
    }
}

/// `γ_d = a|h_dᴴw|²/(1 + a·h_dᴴRh_d)`, `γ_e = b|h_eᴴw|²/(1 + b·h_eᴴRh_e)`,
/// `γ_s = |β|²|uᴴh_r|²·h_eᴴ(wwᴴ + R)h_e/(σ_r²||u||²)` (MODEL.md §2, §10; `R = 0` with one stream).
pub fn slot_with_stream(sys: &System, ch: &SlotChannel, tx: &Transmission, u: &CVec) -> SlotMetrics {
    if tx.stream.is_empty() {
        return slot(sys, ch, &tx.beam, u);
    }
    let (eve_gain, eve_jam) = (ch.h_e.dotc(&tx.beam).norm_sqr(), tx.stream_gain(&ch.h_e));
    let u2 = u.norm_squared();
    let echo = if u2 > 0.0 { ch.beta2 * u.dotc(&ch.h_r).norm_sqr() * (eve_gain + eve_jam) / (sys.noise_echo_w * u2) } else { 0.0 };
    SlotMetrics {
        device_snr: ch.a * ch.h_d.dotc(&tx.beam).norm_sqr() / (1.0 + ch.a * tx.stream_gain(&ch.h_d)),
        eve_snr: ch.b * eve_gain / (1.0 + ch.b * eve_jam),
        echo_snr: echo,
        power_w: tx.power_w(),
    }
}

/// `γ_d = a|h_dᴴw|²`, `γ_e = b|h_eᴴw|²`, `γ_s = |β|²|uᴴh_r|²|h_eᴴw|²/(σ_r²||u||²)`.
pub fn slot(sys: &System, ch: &SlotChannel, w: &CVec, u: &CVec) -> SlotMetrics {
    let eve_gain = ch.h_e.dotc(w).norm_sqr();
    let u2 = u.norm_squared();
    let echo = if u2 > 0.0 {
        ch.beta2 * u.dotc(&ch.h_r).norm_sqr() * eve_gain / (sys.noise_echo_w * u2)
    } else {
        0.0
    };
    SlotMetrics {
        device_snr: ch.a * ch.h_d.dotc(w).norm_sqr(),
        eve_snr: ch.b * eve_gain,
        echo_snr: echo,
        power_w: w.norm_squared(),
    }
}

/// Metrics over all slots.
pub fn evaluate(sys: &System, channels: &[SlotChannel], transmit: &[Transmission], receive: &[CVec]) -> Metrics {
    let per: Vec<SlotMetrics> =
        channels.iter().zip(transmit).zip(receive).map(|((ch, tx), u)| slot_with_stream(sys, ch, tx, u)).collect();
    let col = |f: &dyn Fn(&SlotMetrics) -> f64| per.iter().map(f).collect::<Vec<f64>>();
    from_per_slot(PerSlot {
        device_rate_bps_hz: Some(col(&|m| m.device_rate())),
        eve_rate_bps_hz: Some(col(&|m| m.eve_rate())),
        echo_snr_db: Some(col(&|m| lin_to_db(m.echo_snr))),
        tx_power_dbm: Some(col(&|m| w_to_dbm(m.power_w))),
        secrecy_rate_bps_hz: col(&|m| m.secrecy_rate()),
        sensing_rate_bps_hz: col(&|m| m.sensing_rate()),
        ..PerSlot::default()
    })
}

/// One device's metrics from its per-slot values: the objective is the mean secrecy rate, the
/// sensing figure the smallest slot's (nominal and robust results alike).
pub(crate) fn from_per_slot(per_slot: PerSlot) -> Metrics {
    let secrecy = &per_slot.secrecy_rate_bps_hz;
    let avg = secrecy.iter().sum::<f64>() / secrecy.len().max(1) as f64;
    Metrics {
        objective_bps_hz: avg,
        avg_secrecy_rate_bps_hz: avg,
        min_sensing_rate_bps_hz: per_slot.sensing_rate_bps_hz.iter().copied().fold(f64::INFINITY, f64::min),
        min_device_secrecy_rate_bps_hz: None,
        per_slot,
        per_device: None,
        nominal: None,
    }
}
