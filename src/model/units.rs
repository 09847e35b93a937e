//! Unit conversions. Powers in the solver are in watts, gains linear.

/// dBm → W.
pub fn dbm_to_w(dbm: f64) -> f64 {
    10f64.powf((dbm - 30.0) / 10.0)
}

/// W → dBm; `-inf` for zero power.
pub fn w_to_dbm(w: f64) -> f64 {
    10.0 * w.log10() + 30.0
}

/// dB → linear power ratio.
pub fn db_to_lin(db: f64) -> f64 {
    10f64.powf(db / 10.0)
}

/// Linear power ratio → dB.
pub fn lin_to_db(x: f64) -> f64 {
    10.0 * x.log10()
}
