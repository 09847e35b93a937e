//! **Short jobs are pipelined.** When a worker's last solve took at most [`AHEAD_MAX_SOLVE`]
//! and no worker of its replica is idle, the store's work runs beside the solves instead of
//! between them: while job N solves, the outcome of N − 1 is written in the transaction that
//! claims N + 1 (a job claimed ahead). So a commit per job is still made, but the worker does
//! not wait for it. A job claimed ahead is an ordinary claim (fenced, leased, counted); it is
//! held at most [`AHEAD_MAX_HOLD`] (or a third of the lease), then given back to the queue
//! uncounted, so a job behind a long one is not kept from other workers.
//!
//! This file is the mechanism, a write in flight and the job it brings; the pool decides when
//! to claim ahead and what a write or a hand-back is, so nothing here knows the pool.

use std::future::Future;
use std::time::Duration;

use tokio::runtime::Handle;
use tokio_util::sync::CancellationToken;

use super::super::repo::Claimed;

/// A worker claims ahead only while its solves take at most this long: longer, and the commit
/// it would hide is a small part of a job.
pub const AHEAD_MAX_SOLVE: Duration = Duration::from_millis(100);

/// How long a job claimed ahead may wait behind the current solve before it goes back to the
/// queue (at most a third of the lease, which is not renewed while it waits).
pub const AHEAD_MAX_HOLD: Duration = Duration::from_millis(500);

/// A worker's write in flight: the last run's outcome (with the claim of the job after the
/// next, or alone) or a claim alone, and the job it claimed, held until the worker takes it.
pub(super) struct Ahead {
    task: tokio::task::JoinHandle<Option<Claimed>>,
    want: CancellationToken,
}

impl Ahead {
    /// Run `write` on the runtime; hold the job it claims until [`Ahead::take`], for at most
    /// [`AHEAD_MAX_HOLD`] or a third of `lease` from now, and then hand it to `give_back`.
    pub(super) fn start<W, G, B>(rt: &Handle, lease: Duration, write: W, give_back: G) -> Ahead
    where
        W: Future<Output = Option<Claimed>> + Send + 'static,
        G: FnOnce(Claimed) -> B + Send + 'static,
        B: Future<Output = ()> + Send,
    {
        let want = CancellationToken::new();
        let until = tokio::time::Instant::now() + AHEAD_MAX_HOLD.min(lease / 3);
        let w = want.clone();
        let task = rt.spawn(async move {
            let job = write.await;
            hold(job, w, until, give_back).await
        });
        Ahead { task, want }
    }

    /// Wait for the write; the job it claimed, unless it was given back.
    pub(super) fn take(self, rt: &Handle) -> Option<Claimed> {
        self.want.cancel();
        rt.block_on(self.task).ok().flatten()
    }
}

/// Hold `job`, claimed ahead, until the worker wants it ([`Ahead::take`]) or it has waited
/// its longest: then give it back and answer None.
async fn hold<G, B>(job: Option<Claimed>, want: CancellationToken, until: tokio::time::Instant, give_back: G) -> Option<Claimed>
where
    G: FnOnce(Claimed) -> B,
    B: Future<Output = ()>,
{
    let mut job = job?;
    let held = tokio::time::Instant::now();
    tokio::select! {
        biased;
        _ = want.cancelled() => {
            // The time it waited comes off its deadline.
            job.deadline_left = job.deadline_left.map(|d| d.saturating_sub(held.elapsed()));
            Some(job)
        }
        _ = tokio::time::sleep_until(until) => {
            give_back(job).await;
            None
        }
    }
}
