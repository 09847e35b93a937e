//! The Eve-nulling design of a nominal slot under an angle-CRB limit with the sensing stream
//! (MODEL.md §11, fact 17).
//!
//! With `R_x = wwᴴ + R` the angle's Fisher information is (write `ḃ = βb + ḃ⊥`, `Q = ||ḃ⊥||²`,
//! `v = ȧ + β̄a`)
//!
//! ```text
//!   F − |G|²/E = Q·aᴴR_x a + Nr·(vᴴR_x v − |vᴴR_x a|²/aᴴR_x a).
//! ```
//!
//! One stream makes the bracket vanish (fact 16). Take instead a beam that nulls the target,
//! `aᴴw = 0`, and a stream `R = ε·uuᴴ` of any power `ε > 0` along `u`, the unit part of `a`
//! orthogonal to `h_d`. Then `vᴴR_x a = ε(vᴴu)(uᴴa)` and `aᴴR_x a = ε|uᴴa|²`, so the bracket is
//! `|vᴴw|² = |ȧᴴw|²` exactly, whatever `ε`: the beam's own energy along `ȧ` carries the angle,
//! and the stream only makes the reflection identifiable. The device sees no stream
//! (`h_dᴴu = 0`) and the target-Eve no beam, so the slot's value is
//!
//! ```text
//!   max log2(1 + a|h_dᴴw|²)   s.t.  Nr·|ȧᴴw|² ≥ κ − Q·ε|uᴴa|²,   aᴴw = 0,   ||w||² ≤ P − ε,
//! ```
//!
//! fact 3's arc with no Eve: in `a`'s orthogonal complement, between the device's part
//! `h = P⊥h_d` and `g = P⊥ȧ`. With `ĥ = h/||h||`, `g = γ₁ĥ + γ₂ĝ⊥` and
//! `w = √P'(cos φ·ĥ + e^{jψ} sin φ·ĝ⊥)` (the phase aligning both terms),
//! `|gᴴw|² = P'(|γ₁| cos φ + γ₂ sin φ)²` and `|hᴴw|² = P'||h||² cos²φ`, so `φ` is 0 when the
//! device's direction senses enough and otherwise the smallest angle that meets the limit.
//! It is one feasible design, not the slot's optimum (fact 14's program with the LMI decides);
//! the ascent takes the better of it and fact 13's design with fact 16's threshold.
//!
//! Where the limit can be met at all. The bracket above is the Schur complement of the Gram
//! matrix of `v` and `a` under `R_x`, `min_z (v − za)ᴴR_x(v − za)`, so
//! `F − |G|²/E = min_z tr(R_x M_z)` with `M_z = Q·aaᴴ + Nr·(v − za)(v − za)ᴴ`. Over
//! `tr R_x ≤ P` (linear in `R_x`, convex in `z`: the minimax holds) its largest value is
//! `P·min_z λ_max(M_z)`. Every `λ_max(M_z)` is at least `max(Q·Nt, Nr·||v − za||²)` and
//! `||v − za||² ≥ ||P⊥ȧ||² = Q_t` (the transmit array's curvature, the same for every `u`),
//! with equality for `v − za ⊥ a`; so the limit is reachable iff `κ ≤ P·max(Q·Nt, Nr·Q_t)`:
//! by fact 16's beam when the first term is the larger, by this module's beam turned all the way
//! to `P⊥ȧ` otherwise ([`crate::model::System::sensing_reach_factor`] widens fact 5's disc so).
//! Where either design meets the limit is exactly where any transmission does.

use crate::channel::{CVec, C64};
use crate::solver::crb::AngleLink;
use crate::solver::slot::Transmission;

/// The stream's power, as a fraction of `P`: any `ε > 0` makes the reflection identifiable,
/// and the beam gives up only this much.
const IDENTIFYING_POWER: f64 = 1e-9;

/// The Eve-nulling design of the module docs for device channel `h_d` (device SNR `a` per unit
/// gain) and the target's angle point `link`, with power `power_w`; its transmission and
/// secrecy value, or `None` where the limit cannot be met this way (the device along the
/// target, or too little of `ȧ` outside `a`).
pub fn nulling_design(h_d: &CVec, a: f64, link: &AngleLink, power_w: f64) -> Option<(Transmission, f64)> {
    let unit = |v: &CVec| {
        let n = v.norm();
        (n > 1e-12 * v.len() as f64).then(|| v / C64::from(n))
    };
    let h = link.off_target(h_d);
    let h_hat = unit(&h)?;
    let g = link.off_target(&link.a_dot);
    let gamma1 = h_hat.dotc(&g);
    let g_perp = &g - &h_hat * gamma1;
    let gamma2 = g_perp.norm();
    let stream = identifying_stream(h_d, &link.a, power_w)?;
    let u = unit(&stream)?;
    let eps = IDENTIFYING_POWER * power_w;
    let p = power_w - eps;
    let needed = ((link.required_information_w - link.curvature() * eps * link.a.dotc(&u).norm_sqr()) / link.nr()).max(0.0);
    let (g1, reach) = (gamma1.norm(), (gamma1.norm_sqr() + gamma2 * gamma2).sqrt());
    if p * reach * reach < needed {
        return None;
    }
    let target = (needed / p).sqrt();
    let phi = if g1 >= target {
        0.0
    } else {
        // |γ₁| cos φ + γ₂ sin φ = r·cos(φ − φ₀): the smallest φ ≥ 0 where it reaches `target`.
        let phi0 = gamma2.atan2(g1);
        (phi0 - (target / reach).min(1.0).acos()).max(0.0)
    };
    let phase = if g1 > 0.0 { gamma1.conj() / C64::from(g1) } else { C64::from(1.0) };
    let g_perp_hat = if gamma2 > 0.0 { &g_perp / C64::from(gamma2) } else { CVec::zeros(h_d.len()) };
    let beam = (&h_hat * C64::from(phi.cos()) + g_perp_hat * (phase * phi.sin())) * C64::from(p.sqrt());
    let device_snr = a * h_d.dotc(&beam).norm_sqr();
    let value = device_snr.ln_1p() / std::f64::consts::LN_2;
    Some((Transmission { beam, stream: vec![stream] }, value))
}

/// The identifying stream of the module docs: `√ε·u`, `u` the unit part of the target's `a`
/// orthogonal to `h_d`, `ε = 1e-9·P`; `None` where `a` is along `h_d`.
pub fn identifying_stream(h_d: &CVec, a: &CVec, power_w: f64) -> Option<CVec> {
    // The direction fact 13's stream takes toward its Eve, here toward the target.
    crate::solver::slot::stream_direction(h_d, a).map(|(u, _)| u * C64::from((IDENTIFYING_POWER * power_w).sqrt()))
}
