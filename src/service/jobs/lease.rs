//! The companion of a run: a task on the runtime, beside the solve, that renews the lease every
//! `lease / 3`, writes the buffered progress every [`PROGRESS_FLUSH_INTERVAL`] (all iterations
//! since the last flush in one event row; progress still pending at the end goes with the
//! outcome), and stops the run at its deadline or when its claim is lost or cancelled.

use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio_util::sync::CancellationToken;

use super::super::repo::{Owned, StopReason, Store};
use super::health::StoreHealth;
use super::registry::RunningJob;

/// Progress of a running job is written to the store at most this often (and always with its
/// outcome), all iterations since the last write in one event row.
pub const PROGRESS_FLUSH_INTERVAL: Duration = Duration::from_millis(200);

/// The companion of a run: lease, progress, deadline.
pub(super) async fn companion(
    store: Store,
    run: Arc<RunningJob>,
    lease: Duration,
    deadline: Option<Instant>,
    health: Arc<StoreHealth>,
    stop: CancellationToken,
) {
    let beat = (lease / 3).max(Duration::from_millis(50));
    let mut next_beat = tokio::time::Instant::now() + beat;
    let mut flush = tokio::time::interval(PROGRESS_FLUSH_INTERVAL);
    flush.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    flush.tick().await;
    let deadline = async move {
        match deadline {
            Some(d) => tokio::time::sleep_until(d.into()).await,
            None => std::future::pending().await,
        }
    };
    tokio::pin!(deadline);
    let mut deadline_done = false;
    loop {
        tokio::select! {
            _ = stop.cancelled() => return,
            _ = &mut deadline, if !deadline_done => {
                deadline_done = true;
                tracing::warn!("the job's deadline passed while it ran; stopping it");
                run.stop(StopReason::Deadline);
            }
            _ = flush.tick() => {
                let pending = run.take_pending();
                if pending.is_empty() {
                    continue;
                }
                let r = store.progress(run.claim, pending.clone()).await;
                health.record(&r);
                match r {
                    Ok(owned) => apply(&run, owned),
                    Err(e) => {
                        tracing::debug!(error = %e, "progress not written; keeping it for the next try");
                        run.restore(pending);
                    }
                }
            }
            _ = tokio::time::sleep_until(next_beat) => {
                next_beat = tokio::time::Instant::now() + beat;
                let r = store.heartbeat(run.claim, lease).await;
                health.record(&r);
                match r {
                    Ok(owned) => apply(&run, owned),
                    Err(e) => tracing::warn!(error = %e, "lease not renewed"),
                }
            }
        }
    }
}

fn apply(run: &RunningJob, owned: Owned) {
    match owned {
        Owned::Yes { cancel_requested: true } => run.stop(StopReason::UserCancel),
        Owned::Yes { .. } => {}
        Owned::Lost => {
            tracing::warn!("claim lost: another run owns this job now; stopping without writing");
            run.stop(StopReason::LeaseLost);
        }
    }
}
