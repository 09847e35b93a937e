//! Jobs and this replica's worker pool.
//!
//! The database is the queue ([`super::repo`]). A replica runs `workers` dedicated OS threads
//! (the async runtime never runs a solve); each one claims a job, solves it, and ends the run
//! with [`Store::finish_and_claim`](super::repo::Store::finish_and_claim), which claims its next job in the same transaction (one
//! commit per job while the queue is not empty). Every write of a run names its claim, so a run whose claim went to
//! another run (on any replica, this one included) writes nothing. What this replica runs right
//! now is in its [`Registry`], keyed by claim.
//!
//! A run is stopped for one [`StopReason`]: a user's `DELETE` (a [`Notice::Cancel`](super::repo::Notice::Cancel), or the next
//! heartbeat), the job's deadline, this replica's shutdown, or a lost claim. The reason and what
//! the solver returned decide the job's fate in one place ([`super::repo::final_state`]): only
//! a user's cancel makes `cancelled`, a solver that finished is recorded as finished, and a run
//! stopped by a shutdown goes back to the queue without counting a start.
//!
//! One role a file: `record.rs` is the job document of the API; `pool.rs` the worker threads
//! and a run from claim to outcome; `pipeline.rs` how short jobs are claimed ahead; `lease.rs`
//! the companion that keeps a run's lease and writes its progress; `registry.rs` the runs here;
//! `health.rs` whether the store can write. The public names are all here.

mod health;
mod lease;
mod pipeline;
mod pool;
mod record;
mod registry;

#[cfg(test)]
mod tests;

use std::sync::Mutex;

pub use super::repo::{JobState, Progress, StopReason};
pub use health::StoreHealth;
pub use lease::PROGRESS_FLUSH_INTERVAL;
pub use pipeline::{AHEAD_MAX_HOLD, AHEAD_MAX_SOLVE};
pub use pool::{PoolConfig, WorkerPool};
pub use record::JobRecord;
pub use registry::{Registry, RunningJob};

/// A lock whose holder panicked still guards plain data: the runs and the last error stay usable.
fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}
