//! Property tests draw from a fixed seed, so every run (CI's too) checks the same cases and a
//! failure reproduces; `PROPTEST_RNG_SEED=<u64>` explores other cases.

use proptest::test_runner::{Config, RngSeed};

/// The seed of every property test unless `PROPTEST_RNG_SEED` is set.
const SEED: u64 = 0x15ac_0a1f;

/// `cases` cases from the fixed seed (or the one in `PROPTEST_RNG_SEED`).
pub fn proptest_config(cases: u32) -> Config {
    let mut config = Config::with_cases(cases);
    if std::env::var_os("PROPTEST_RNG_SEED").is_none() {
        config.rng_seed = RngSeed::Fixed(SEED);
    }
    config
}
