//! The Cramér–Rao bound of the target's angle (MODEL.md §11).
//!
//! A point target at direction cosine `u = cos θ` with an unknown complex reflection `α`
//! (`|α|² = ς ρ² d_e^(−2α)`), `L` snapshots of the echo `Y = α·b aᴴX + N`, noise `σ_r²`, and the
//! transmit covariance `R_x = wwᴴ + R` (`R = 0` with one stream). With the LoS steering vectors
//! `a = a_Nt(u)`, `b = a_Nr(u)` and their derivatives in `u` (`ȧ_n = j2πδn·a_n`, likewise `ḃ`):
//!
//! ```text
//! E = Nr·aᴴR_x a
//! G = (bᴴḃ)·aᴴR_x a + Nr·ȧᴴR_x a
//! F = ||ḃ||²·aᴴR_x a + 2·Re((ḃᴴb)·ȧᴴR_x a) + Nr·ȧᴴR_x ȧ
//! CRB(u) = σ_r² / (2|α|²L·(F − |G|²/E)),   CRB(θ) = CRB(u) / sin²θ   (rad²)
//! ```
//!
//! `F − |G|²/E` is the Fisher information of `u` left after the nuisance `α` is estimated (its
//! Schur complement). With one stream the `ȧ` terms cancel and it is
//! `|aᴴw|²·Q`, `Q = ||ḃ||² − |bᴴḃ|²/Nr` (fact 16, [`crate::channel::angle_curvature`]), so a CRB
//! limit is a threshold on `|aᴴw|²`: [`crate::model::System::required_echo_snr`]. Rician scatter
//! does not depend on `u`, so the bound uses the LoS parts, as the literature does.

use crate::channel::{geometry, steering, CVec, ChannelField, C64};
use crate::model::Point2;

use super::slot::Transmission;

/// `CRB(θ)` in rad² of the target at ground point `p` with the UAV at `q`, for what the UAV
/// sends; `+∞` where the echo carries no angle information (no power toward the target, one
/// receive antenna, or the target on the array's axis).
pub fn angle_crb_rad2(field: &ChannelField<'_>, q: Point2, p: Point2, tx: &Transmission) -> f64 {
    let sys = field.sys;
    let (d, u) = geometry(q, p, sys.altitude_m);
    let (nt, nr) = (sys.tx_antennas, sys.rx_antennas);
    let two_pi_delta = 2.0 * std::f64::consts::PI * sys.spacing_wavelengths;
    let a = steering(nt, sys.spacing_wavelengths, u);
    let a_dot = CVec::from_iterator(nt, a.iter().enumerate().map(|(n, x)| x * C64::new(0.0, two_pi_delta * n as f64)));
    // bᴴḃ = j2πδ·Σn and ||ḃ||² = (2πδ)²·Σn², n = 0..Nr−1.
    let nr_f = nr as f64;
    let sum_n = nr_f * (nr_f - 1.0) / 2.0;
    let sum_n2 = nr_f * (nr_f - 1.0) * (2.0 * nr_f - 1.0) / 6.0;
    let b_bdot = C64::new(0.0, two_pi_delta * sum_n);
    let bdot2 = two_pi_delta * two_pi_delta * sum_n2;
    // aᴴR_x a, ȧᴴR_x a, ȧᴴR_x ȧ over R_x = Σ_v vvᴴ (the beam and the stream's vectors).
    let (mut aa, mut da, mut dd) = (0.0, C64::new(0.0, 0.0), 0.0);
    for v in std::iter::once(&tx.beam).chain(&tx.stream) {
        let (x, y) = (a.dotc(v), a_dot.dotc(v));
        aa += x.norm_sqr();
        da += y * x.conj();
        dd += y.norm_sqr();
    }
    let e = nr_f * aa;
    let g = b_bdot * aa + da * nr_f;
    let f = bdot2 * aa + 2.0 * (b_bdot.conj() * da).re + nr_f * dd;
    let info = if e > 0.0 { f - g.norm_sqr() / e } else { 0.0 };
    let sin2 = 1.0 - u * u;
    let alpha2 = sys.reflection_gain * sys.ref_gain * sys.ref_gain * d.powf(-2.0 * sys.alpha);
    let denominator = 2.0 * alpha2 * sys.snapshots * info * sin2;
    if denominator > 0.0 {
        sys.noise_echo_w / denominator
    } else {
        f64::INFINITY
    }
}

/// Radial and angular steps of the disc scan of [`worst_angle_crb_deg`] (MODEL.md §9's check
/// grid: radial step `r/12`, angular step 5°).
const DISC_RINGS: usize = 12;
const DISC_ANGLES: usize = 72;

/// The root CRB of `θ` in degrees reported per slot (`metrics.per_slot.angle_crb_deg`): at the
/// target's estimate, or with an uncertainty disc the largest over a polar grid of it; `None`
/// where the echo carries no angle information.
pub fn worst_angle_crb_deg(field: &ChannelField<'_>, s: usize, q: Point2, tx: &Transmission) -> Option<f64> {
    let target = &field.sys.listeners[0];
    let estimate = target.position_m[s];
    let radius = target.radius_m;
    let mut worst = angle_crb_rad2(field, q, estimate, tx);
    if radius > 0.0 {
        for ring in 1..=DISC_RINGS {
            let rho = radius * ring as f64 / DISC_RINGS as f64;
            for k in 0..DISC_ANGLES {
                let t = 2.0 * std::f64::consts::PI * k as f64 / DISC_ANGLES as f64;
                let p = [estimate[0] + rho * t.cos(), estimate[1] + rho * t.sin()];
                worst = worst.max(angle_crb_rad2(field, q, p, tx));
            }
        }
    }
    worst.is_finite().then(|| worst.sqrt().to_degrees())
}
