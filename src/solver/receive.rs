//! Receive beamformer (MODEL.md fact 1): `u` appears only in the echo SNR
//! `|β|²|uᴴh_r|²|h_eᴴw|²/(σ_r²||u||²)`, so maximum-ratio combining `u* = h_r/||h_r||` is optimal
//! for every `w`. The paper's MM iteration converges to the same vector.

use crate::channel::{CVec, C64};

/// `h_r / ||h_r||`, unit norm; the first basis vector if `h_r = 0` (any unit `u` is then optimal).
pub fn mrc(h_r: &CVec) -> CVec {
    let n = h_r.norm();
    if n > 0.0 {
        h_r / C64::from(n)
    } else {
        let mut u = CVec::zeros(h_r.len());
        if !u.is_empty() {
            u[0] = C64::from(1.0);
        }
        u
    }
}
