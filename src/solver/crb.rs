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

/// The Fisher information of the target's direction cosine at one point, as linear maps of
/// the transmit covariance `R_x` (the module's `E`, `G`, `F`), with what a CRB limit asks of it.
#[derive(Debug, Clone)]
pub struct AngleLink {
    /// `a = a_Nt(u)` and `ȧ`, the transmit steering vector and its derivative in `u`.
    pub a: CVec,
    pub a_dot: CVec,
    /// `bᴴḃ` and `||ḃ||²` of the receive steering vector (closed forms in `Nr`).
    b_bdot: C64,
    bdot2: f64,
    nr: f64,
    /// `2|α|²L·sin²θ/σ_r²` (1/W): `CRB(θ) = 1/(gain · (F − |G|²/E))`, rad².
    crb_gain_per_w: f64,
    /// `κ` of fact 17 in W: the limit holds iff `F − |G|²/E ≥ κ`. It is `Q·c`, `c` the
    /// single-stream threshold on `|aᴴw|²` ([`ChannelField::sensing_threshold`], fact 16: one
    /// stream meets the limit exactly when `Q|aᴴw|² = κ`), so the limit is stated in one place.
    pub required_information_w: f64,
}

impl AngleLink {
    /// The target at ground point `p` seen from the UAV at `q`.
    pub fn at(field: &ChannelField<'_>, q: Point2, p: Point2) -> Self {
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
        let alpha2 = sys.echo_path_gain(d);
        let required_information_w = crate::channel::angle_curvature(nr, sys.spacing_wavelengths) * field.sensing_threshold(d, u, nr_f);
        AngleLink {
            a,
            a_dot,
            b_bdot: C64::new(0.0, two_pi_delta * sum_n),
            bdot2: two_pi_delta * two_pi_delta * sum_n2,
            nr: nr_f,
            crb_gain_per_w: 2.0 * alpha2 * sys.snapshots * (1.0 - u * u) / sys.noise_echo_w,
            required_information_w,
        }
    }

    /// The target at its estimate of slot `s`, the UAV at `q`.
    pub fn of_target(field: &ChannelField<'_>, s: usize, q: Point2) -> Self {
        Self::at(field, q, field.sys.listeners[0].position_m[s])
    }

    /// `(E, G, F)` from `(aᴴR_x a, ȧᴴR_x a, ȧᴴR_x ȧ)`: the maps are linear, so this serves a
    /// covariance and a relaxation's matrix variable alike.
    pub fn fisher<T>(&self, aa: T, da: (T, T), dd: T) -> (T, (T, T), T)
    where
        T: Clone + std::ops::Add<Output = T> + std::ops::Mul<f64, Output = T>,
    {
        let (bi, nr) = (self.b_bdot.im, self.nr);
        // bᴴḃ = j·bi: G = j·bi·aa + Nr·da, and 2Re((ḃᴴb)·da) = 2·bi·Im(da).
        let e = aa.clone() * nr;
        let g = (da.0.clone() * nr, aa.clone() * bi + da.1.clone() * nr);
        let f = aa * self.bdot2 + da.1 * (2.0 * bi) + dd * nr;
        (e, g, f)
    }

    /// `ȧ` with the array's phase reference at its centre, `ȧ − j2πδ·(Nt − 1)/2·a`:
    /// conjugate-symmetric up to a phase, as `a` is, so both have real forms (the LoS
    /// relaxations' real reduction). The information `F − |G|²/E` does not change when `ȧ`
    /// moves along `a` (the nuisance absorbs it), so `a` and this span what the CRB reads.
    pub fn a_dot_centred(&self) -> CVec {
        let half = self.a_dot.len().saturating_sub(1) as f64 / 2.0;
        let step = if self.a_dot.len() > 1 { self.a_dot[1] / self.a[1] } else { C64::new(0.0, 0.0) };
        &self.a_dot - &self.a * (step * half)
    }

    /// `Q = ||ḃ||² − |bᴴḃ|²/Nr` ([`crate::channel::angle_curvature`]).
    pub fn curvature(&self) -> f64 {
        self.bdot2 - self.b_bdot.norm_sqr() / self.nr
    }

    /// `v`'s part orthogonal to the target's `a` (what the target-Eve does not see of a beam).
    pub fn off_target(&self, v: &CVec) -> CVec {
        v - &self.a * (self.a.dotc(v) / C64::from(self.a.norm_squared()))
    }

    /// `Nr`, the receive antennas.
    pub fn nr(&self) -> f64 {
        self.nr
    }

    /// `F − |G|²/E` of what the UAV sends (W; 0 without power toward the target).
    pub fn information(&self, tx: &Transmission) -> f64 {
        let (mut aa, mut da, mut dd) = (0.0, C64::new(0.0, 0.0), 0.0);
        for v in std::iter::once(&tx.beam).chain(&tx.stream) {
            let (x, y) = (self.a.dotc(v), self.a_dot.dotc(v));
            aa += x.norm_sqr();
            da += y * x.conj();
            dd += y.norm_sqr();
        }
        let (e, (g_re, g_im), f) = self.fisher(aa, (da.re, da.im), dd);
        if e > 0.0 {
            f - (g_re * g_re + g_im * g_im) / e
        } else {
            0.0
        }
    }

    /// `(F − |G|²/E)/κ` of what the UAV sends: the limit holds at this point iff it is ≥ 1.
    pub fn margin(&self, tx: &Transmission) -> f64 {
        self.information(tx) / self.required_information_w
    }

    /// `CRB(θ)` in rad²; `+∞` where the echo carries no angle information.
    pub fn crb_rad2(&self, tx: &Transmission) -> f64 {
        let denominator = self.crb_gain_per_w * self.information(tx);
        if denominator > 0.0 {
            1.0 / denominator
        } else {
            f64::INFINITY
        }
    }
}

/// `CRB(θ)` in rad² of the target at ground point `p` with the UAV at `q`, for what the UAV
/// sends; `+∞` where the echo carries no angle information (no power toward the target, one
/// receive antenna, or the target on the array's axis).
pub fn angle_crb_rad2(field: &ChannelField<'_>, q: Point2, p: Point2, tx: &Transmission) -> f64 {
    AngleLink::at(field, q, p).crb_rad2(tx)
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
