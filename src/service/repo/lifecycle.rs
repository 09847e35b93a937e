//! The job lifecycle, written once: every transition, the events and notices it writes, attempt
//! accounting, reaping, retention and sweep aggregation, over the [`Tx`] of any driver.
//!
//! Each public method of [`Store`] is one transition in one transaction ([`Mode`]); the common
//! path of every transition a job takes (insert, claim, heartbeat, progress, finish) is a single
//! transaction of at most two statements, so a short job costs a handful of statements
//! (docs/performance.md, "Store cost").

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use futures_util::future::BoxFuture;
use tokio::sync::broadcast;
use uuid::Uuid;

use super::driver::*;
use super::*;
use crate::solver::Status;

/// Why a run was asked to stop. One run has at most one: a later, weaker reason does not
/// replace a stronger one ([`StopReason::combine`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum StopReason {
    /// The claim is gone (reaped, or taken by another run): write nothing.
    LeaseLost,
    /// A user's `DELETE` (on any replica).
    UserCancel,
    /// The job's deadline (synchronous solves) passed.
    Deadline,
    /// This replica is shutting down: give the job back.
    Shutdown,
}

impl StopReason {
    pub const ALL: [StopReason; 4] =
        [StopReason::LeaseLost, StopReason::UserCancel, StopReason::Deadline, StopReason::Shutdown];

    /// Strength: a lost claim overrides everything (nothing may be written); a user's cancel
    /// overrides a deadline and a shutdown (its best-so-far is kept); a deadline overrides a
    /// shutdown (its caller has been answered, the result is recorded).
    fn rank(self) -> u8 {
        match self {
            StopReason::LeaseLost => 4,
            StopReason::UserCancel => 3,
            StopReason::Deadline => 2,
            StopReason::Shutdown => 1,
        }
    }

    /// The stronger of two reasons.
    pub fn combine(a: Option<StopReason>, b: Option<StopReason>) -> Option<StopReason> {
        match (a, b) {
            (Some(x), Some(y)) => Some(if y.rank() > x.rank() { y } else { x }),
            (x, y) => x.or(y),
        }
    }

    /// Compact form for an atomic (0 = none).
    pub fn to_u8(r: Option<StopReason>) -> u8 {
        r.map(StopReason::rank).unwrap_or(0)
    }

    pub fn from_u8(v: u8) -> Option<StopReason> {
        StopReason::ALL.into_iter().find(|r| r.rank() == v)
    }
}

/// What becomes of a job whose run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ending {
    /// It reaches this final state.
    Final(JobState),
    /// It goes back to the queue, its start not counted (a graceful hand-back).
    Release,
    /// Nothing is written: the run no longer owns the job.
    Abandon,
}

/// The job's fate from how its solver ended (`Err` = it crashed) and why the run was stopped.
///
/// * A lost claim writes nothing, whatever happened.
/// * A crash is `failed`.
/// * A user's cancel is `cancelled`, with the result the solver has (its best so far, or its
///   final one if it finished first): a `DELETE` answered 202 never ends `succeeded`.
/// * A solver that finished by itself is `succeeded`, even if a shutdown or the deadline came in
///   the last round trip.
/// * Stopped for a shutdown: back to the queue; for the deadline: `succeeded` with the best so
///   far (its caller is waiting for it).
///
/// Only a user's cancel produces `cancelled`.
pub fn final_state(solver: Result<Status, ()>, stop: Option<StopReason>) -> Ending {
    match (solver, stop) {
        (_, Some(StopReason::LeaseLost)) => Ending::Abandon,
        (Err(()), _) => Ending::Final(JobState::Failed),
        (Ok(_), Some(StopReason::UserCancel)) => Ending::Final(JobState::Cancelled),
        (Ok(Status::Cancelled), Some(StopReason::Shutdown)) => Ending::Release,
        (Ok(Status::Cancelled), Some(StopReason::Deadline)) => Ending::Final(JobState::Succeeded),
        // The solver reports a cancel only when its flag was raised, which happens only with a
        // reason; should it happen anyway, what it returned is recorded.
        (Ok(Status::Cancelled), None) => Ending::Final(JobState::Succeeded),
        (
            Ok(Status::Converged | Status::Uncertified | Status::MaxIterations | Status::TimeLimit | Status::Infeasible),
            None | Some(StopReason::Shutdown) | Some(StopReason::Deadline),
        ) => Ending::Final(JobState::Succeeded),
    }
}

/// Why a job that kept crashing is abandoned.
fn abandoned(attempts: u32, max_attempts: u32) -> String {
    format!(
        "abandoned after {attempts} starts that each ended in a crash (the replica running it died, froze or \
         lost the store before finishing); --max-attempts is {max_attempts}"
    )
}

/// How often an insert picks new admission places after another insert took the ones it
/// picked, before it answers 503.
const ADMISSION_TRIES: usize = 8;

/// A random place in `0..n` (None when there is no place at all).
fn random_place(n: u64) -> Option<i64> {
    (n > 0).then(|| (Uuid::new_v4().as_u128() % n as u128) as i64)
}

fn sweep_notice(meta: &JobMeta) -> Option<Notice> {
    meta.sweep.map(|(s, _)| Notice::Sweep(s))
}

/// The job store: the lifecycle over one driver. Cheap to clone.
#[derive(Clone)]
pub struct Store {
    driver: Arc<dyn Driver>,
    /// How far ahead of the database's clock retention judges expiry, ns: 0 but in tests, which
    /// step it instead of sleeping past an expiry.
    retention_ahead_ns: Arc<AtomicU64>,
}

impl std::fmt::Debug for Store {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Store").field("backend", &self.driver.name()).finish()
    }
}

impl Store {
    pub fn new(driver: Arc<dyn Driver>) -> Store {
        Store { driver, retention_ahead_ns: Arc::new(AtomicU64::new(0)) }
    }

    /// Move the clock retention judges expiry by `by` ahead (of every clone of this store), so a
    /// test reaches an expiry without waiting for it.
    pub fn advance_retention_clock(&self, by: Duration) {
        let by = dur_ns(by).max(0) as u64;
        let _ = self.retention_ahead_ns.fetch_update(Ordering::SeqCst, Ordering::SeqCst, |ns| Some(ns.saturating_add(by)));
    }

    /// Backend name used in errors and metrics (`sqlite`, `postgres`).
    pub fn backend(&self) -> &'static str {
        self.driver.name()
    }

    /// Whether this process alone runs the store's jobs (SQLite's locked data dir).
    pub fn exclusive(&self) -> bool {
        self.driver.exclusive()
    }

    /// Notices of every replica's writes, from now on.
    pub fn notices(&self) -> broadcast::Receiver<Notice> {
        self.driver.notices()
    }

    async fn run<T, F>(&self, mode: Mode, f: F) -> StoreResult<T>
    where
        T: Send + 'static,
        F: for<'t> FnOnce(&'t mut dyn Tx) -> BoxFuture<'t, StoreResult<T>> + Send + 'static,
    {
        let slot: Arc<Mutex<Option<T>>> = Arc::new(Mutex::new(None));
        let out = slot.clone();
        let work: Work = Box::new(move |tx: &mut dyn Tx| {
            Box::pin(async move {
                let v = f(tx).await?;
                *out.lock().unwrap_or_else(|e| e.into_inner()) = Some(v);
                Ok(())
            })
        });
        self.driver.run(mode, work).await?;
        let v = slot.lock().unwrap_or_else(|e| e.into_inner()).take();
        v.ok_or_else(|| StoreError::Unavailable { store: self.backend(), detail: "transaction returned nothing".into() })
    }

    /// Store a queued job (and its `queued` event), unless its key exists or the queue (or the
    /// client's share of it) is full. Sweep points (`job.sweep` set) take no place.
    pub async fn insert(&self, job: NewJob, admission: Admission) -> StoreResult<Inserted> {
        let job = Arc::new(job);
        let counted = job.sweep.is_none();
        let mut places = if counted {
            (random_place(admission.queue_capacity), job.client.as_ref().and_then(|_| random_place(admission.per_client)))
        } else {
            (None, None)
        };
        for _ in 0..ADMISSION_TRIES {
            let no_place = counted && (places.0.is_none() || (job.client.is_some() && places.1.is_none()));
            if !no_place {
                let j = job.clone();
                let (queue_place, client_place) = places;
                let row = self
                    .run(Mode::Single, move |tx| {
                        Box::pin(async move {
                            let row = NewRow { job: &j, queue_place, client_place, admission: counted.then_some(admission) };
                            tx.insert_job(&row, &[Notice::Queued, Notice::Job(j.id)]).await
                        })
                    })
                    .await?;
                if let Some(row) = row {
                    return Ok(Inserted::New(row.meta));
                }
            }
            // A unique key is taken: the idempotency key (the existing job answers), or the
            // places (full, or another insert took them first: pick free ones and try again).
            let j = job.clone();
            let why = self
                .run(Mode::Read, move |tx| {
                    Box::pin(async move {
                        if let Some(k) = &j.idempotency {
                            if let Some((meta, fp)) = tx.job_by_key(&k.stored()).await? {
                                let same_request = fp.as_deref() == Some(k.fingerprint.as_str());
                                return Ok(Err(Inserted::Existing { job: meta, same_request }));
                            }
                        }
                        if !counted {
                            return Ok(Ok((None, None)));
                        }
                        let used = tx.places_used(j.client.as_deref()).await?;
                        if used.queue >= admission.queue_capacity {
                            return Ok(Err(Inserted::QueueFull));
                        }
                        if j.client.is_some() && used.client >= admission.per_client {
                            return Ok(Err(Inserted::ClientShareFull { share: admission.per_client }));
                        }
                        let from = (
                            random_place(admission.queue_capacity).unwrap_or(0),
                            random_place(admission.per_client).unwrap_or(0),
                        );
                        Ok(Ok(tx.free_places(admission, j.client.as_deref(), from).await?))
                    })
                })
                .await?;
            match why {
                Err(answer) => return Ok(answer),
                Ok(free) => places = free,
            }
        }
        Err(StoreError::Unavailable {
            store: self.backend(),
            detail: "every free place of the queue was taken by concurrent submissions; retry".into(),
        })
    }

    /// Take the next queued job (highest priority, then oldest) under a fresh claim and a lease
    /// of `lease` owned by `owner`, counting the start in `attempts`. A queued job already
    /// started `max_attempts` times (each ending in a crash) is failed instead, with the reason.
    pub async fn claim(&self, owner: &str, lease: Duration, max_attempts: u32, ttl: Duration) -> StoreResult<Option<Claimed>> {
        self.claim_next(NextClaim::new(owner, lease, max_attempts, ttl)).await
    }

    /// [`Store::claim`] under the claim id `next.claim`, chosen by the caller: should the
    /// commit's answer be lost (a connection cut after COMMIT was sent), the caller still knows
    /// which claim it may hold and gives it back with [`Store::release_claim`], so a start that
    /// never ran is never counted as a crash.
    pub async fn claim_next(&self, next: NextClaim) -> StoreResult<Option<Claimed>> {
        self.run(Mode::Tx, move |tx| Box::pin(async move { claim_locked(tx, &next).await })).await
    }

    /// Give back the run of `claim`, if a job is running under it: queued again, its start not
    /// counted (a cancel requested meanwhile makes it `cancelled`). For a claim whose
    /// transaction's outcome its owner never learned, or a job held ahead that its owner will
    /// not run: nothing was solved, so nothing counts. `Lost` if no job runs under the claim
    /// (the transaction did not commit, or the run already ended).
    pub async fn release_claim(&self, claim: Uuid, ttl: Duration) -> StoreResult<Ended> {
        self.run(Mode::Tx, move |tx| {
            Box::pin(async move {
                let Some(row) = tx.lock_claim(claim).await? else { return Ok(Ended::Lost) };
                if row.meta.state != JobState::Running || row.claim != Some(claim) {
                    return Ok(Ended::Lost);
                }
                let claim_ref = ClaimRef { job: row.meta.id, claim, sweep: row.meta.sweep.map(|(s, _)| s) };
                let stop = if row.meta.cancel_requested { Some(StopReason::UserCancel) } else { Some(StopReason::Shutdown) };
                let end = RunEnd { outcome: Ok((Status::Cancelled, None)), stop, progress: Vec::new(), ttl };
                let ending = final_state(Ok(Status::Cancelled), stop);
                Ok(apply_ending(tx, claim_ref, Guard::Locked, ending, &end).await?.unwrap_or(Ended::Lost))
            })
        })
        .await
    }

    /// Extend the lease of our run.
    pub async fn heartbeat(&self, claim: ClaimRef, lease: Duration) -> StoreResult<Owned> {
        self.run(Mode::Single, move |tx| {
            Box::pin(async move {
                let patch = Patch { lease: Some(Lease::Renew(Ts::After(lease))), ..Patch::default() };
                let row = tx.patch_job(claim.job, fenced(claim, false), &patch, &[], &[]).await?;
                Ok(owned(row))
            })
        })
        .await
    }

    /// Record progress of our run: the latest on the row, and one `progress` event each (one
    /// row for all of them).
    pub async fn progress(&self, claim: ClaimRef, progress: Vec<Progress>) -> StoreResult<Owned> {
        self.run(Mode::Single, move |tx| {
            Box::pin(async move {
                let patch = Patch { progress: progress.last().copied(), ..Patch::default() };
                let (events, notices) = if progress.is_empty() {
                    (vec![], vec![])
                } else {
                    (vec![NewEvent::Progress(progress)], vec![Notice::Job(claim.job)])
                };
                let row = tx.patch_job(claim.job, fenced(claim, false), &patch, &events, &notices).await?;
                Ok(owned(row))
            })
        })
        .await
    }

    /// End our run: the job's fate follows from how the solver ended, why the run was stopped,
    /// and whether a cancel was requested ([`final_state`]). Writes the result, the pending
    /// progress and the terminal events in one statement when the row's cancel flag cannot
    /// change the outcome (or is not set), else in a transaction that reads it.
    pub async fn finish(&self, claim: ClaimRef, end: RunEnd) -> StoreResult<Ended> {
        let (solver, plain, cancelled) = fates(&end);
        if plain == Ending::Abandon {
            return Ok(Ended::Lost);
        }
        let end = Arc::new(end);
        // The common path: fenced by the claim (and by "no cancel requested" when a cancel
        // would change the fate).
        let e = end.clone();
        let direct = self
            .run(Mode::Single, move |tx| {
                Box::pin(async move {
                    let guard = fenced(claim, plain != cancelled);
                    apply_ending(tx, claim, guard, plain, &e).await
                })
            })
            .await?;
        if let Some(ended) = direct {
            return Ok(ended);
        }
        if plain == cancelled {
            return Ok(Ended::Lost);
        }
        self.run(Mode::Tx, move |tx| Box::pin(async move { settle_locked(tx, claim, solver, &end).await })).await
    }

    /// [`Store::finish`] our run, then [`Store::claim`] the next job for `next`, in one
    /// transaction: a worker that goes from one job to the next pays one commit (one flush of
    /// the log, one round of the driver) instead of two. The claim is made whatever became of
    /// the run (even one whose claim was lost), as a separate claim would be, except after a
    /// hand-back (a shutdown's).
    pub async fn finish_and_claim(&self, claim: ClaimRef, end: RunEnd, next: NextClaim) -> StoreResult<(Ended, Option<Claimed>)> {
        let (solver, plain, cancelled) = fates(&end);
        self.run(Mode::Tx, move |tx| {
            Box::pin(async move {
                let ended = if plain == Ending::Abandon {
                    Ended::Lost
                } else {
                    match apply_ending(tx, claim, fenced(claim, plain != cancelled), plain, &end).await? {
                        Some(ended) => ended,
                        None if plain == cancelled => Ended::Lost,
                        None => settle_locked(tx, claim, solver, &end).await?,
                    }
                };
                // A run given back was stopped by its replica's shutdown: take nothing more.
                let next = if ended == Ended::Released { None } else { claim_locked(tx, &next).await? };
                Ok((ended, next))
            })
        })
        .await
    }

    /// Give our run back to the queue (it was stopped by a shutdown before it produced
    /// anything): state `queued`, its start not counted. A run whose job had a cancel requested
    /// ends `cancelled` instead.
    pub async fn release(&self, claim: ClaimRef, progress: Vec<Progress>, ttl: Duration) -> StoreResult<Ended> {
        let end = RunEnd { outcome: Ok((Status::Cancelled, None)), stop: Some(StopReason::Shutdown), progress, ttl };
        self.finish(claim, end).await
    }

    /// Cancel a queued job at once, or flag a running one; None if there is no such job.
    pub async fn request_cancel(&self, id: Uuid, ttl: Duration) -> StoreResult<Option<CancelOutcome>> {
        self.run(Mode::Tx, move |tx| {
            Box::pin(async move {
                let Some(row) = tx.lock_job(id).await? else { return Ok(None) };
                Ok(Some(cancel_locked(tx, row, ttl).await?))
            })
        })
        .await
    }

    /// Runs whose lease expired (by the database's clock) go back to the queue, or end
    /// `failed` once they have been started `max_attempts` times. `all_running`: every running
    /// job, whatever its lease (SQLite at start, when the data-dir lock proves no other process
    /// runs them).
    pub async fn reap(&self, max_attempts: u32, ttl: Duration, all_running: bool) -> StoreResult<Reaped> {
        self.run(Mode::Tx, move |tx| {
            Box::pin(async move {
                let rows = tx.lock_expired(all_running).await?;
                let mut reaped = Reaped::default();
                for row in rows {
                    let id = row.meta.id;
                    let notices: Vec<Notice> = [Some(Notice::Job(id)), sweep_notice(&row.meta)].into_iter().flatten().collect();
                    if row.meta.attempts >= max_attempts {
                        let reason = abandoned(row.meta.attempts, max_attempts);
                        let patch = terminal(JobState::Failed, ttl, Some(reason), None, None);
                        tx.patch_job(id, Guard::Locked, &patch, &[NewEvent::Done(JobState::Failed)], &notices).await?;
                        reaped.failed.push(id);
                    } else {
                        let patch = Patch { state: Some(JobState::Queued), lease: Some(Lease::Clear), ..Patch::default() };
                        tx.patch_job(id, Guard::Locked, &patch, &[NewEvent::State(JobState::Queued)], &notices).await?;
                        reaped.requeued.push(id);
                    }
                }
                if !reaped.requeued.is_empty() {
                    tx.notify(&[Notice::Queued]).await?;
                }
                Ok(reaped)
            })
        })
        .await
    }

    pub async fn get(&self, id: Uuid) -> StoreResult<Option<JobFull>> {
        self.run(Mode::Read, move |tx| Box::pin(async move { tx.get_job(id).await })).await
    }

    pub async fn get_meta(&self, id: Uuid) -> StoreResult<Option<JobMeta>> {
        self.run(Mode::Read, move |tx| Box::pin(async move { tx.get_meta(id).await })).await
    }

    /// Newest first; never reads results.
    pub async fn list(&self, filter: &JobFilter, limit: usize, cursor: Option<&str>) -> StoreResult<Page<JobMeta>> {
        let below = parse_cursor(cursor)?.unwrap_or(i64::MAX);
        let filter = filter.clone();
        let limit = limit.max(1);
        self.run(Mode::Read, move |tx| {
            Box::pin(async move {
                let rows = tx.list_jobs(&filter, below, limit.saturating_add(1)).await?;
                let more = rows.len() > limit;
                let items: Vec<(JobMeta, i64)> = rows.into_iter().take(limit).collect();
                let next_cursor = if more { items.last().map(|(_, seq)| seq.to_string()) } else { None };
                Ok(Page { items: items.into_iter().map(|(m, _)| m).collect(), next_cursor })
            })
        })
        .await
    }

    /// Events of a job with id greater than `after`, oldest first, at most `limit`.
    pub async fn events_after(&self, id: Uuid, after: u64, limit: usize) -> StoreResult<Vec<StoredEvent>> {
        let after = after.min(i64::MAX as u64 / 2) as i64;
        let limit = limit.max(1);
        let store = self.backend();
        self.run(Mode::Read, move |tx| {
            Box::pin(async move {
                let rows = tx.event_rows(id, after, limit.min(1 << 20)).await?;
                let mut out = Vec::new();
                for r in &rows {
                    expand(store, r, &mut out)?;
                }
                out.retain(|e| e.id as i64 > after);
                out.truncate(limit);
                Ok(out)
            })
        })
        .await
    }

    /// Jobs in each state (every state present, zero if none).
    pub async fn counts(&self) -> StoreResult<BTreeMap<JobState, u64>> {
        self.run(Mode::Read, move |tx| {
            Box::pin(async move {
                let mut counts: BTreeMap<JobState, u64> = JobState::ALL.iter().map(|&s| (s, 0)).collect();
                for (s, n) in tx.counts().await? {
                    *counts.entry(s).or_default() += n;
                }
                Ok(counts)
            })
        })
        .await
    }

    /// Store a sweep and all its points (queued, [`Priority::Background`]) in one transaction,
    /// unless `max_unfinished` sweeps are unfinished.
    pub async fn insert_sweep(&self, sweep: NewSweep, points: Vec<NewJob>, max_unfinished: u64) -> StoreResult<SweepInserted> {
        self.run(Mode::Tx, move |tx| {
            Box::pin(async move {
                tx.serialize(Serial::SweepAdmission).await?;
                if tx.unfinished_sweeps().await? >= max_unfinished {
                    return Ok(SweepInserted::TooMany);
                }
                tx.insert_sweep(&sweep, &points).await?;
                tx.notify(&[Notice::Queued, Notice::Sweep(sweep.id)]).await?;
                let row = sweep_row(tx, sweep.id).await?.ok_or_else(|| corrupt(tx, "inserted sweep vanished"))?;
                Ok(SweepInserted::New(row.0))
            })
        })
        .await
    }

    pub async fn get_sweep(&self, id: Uuid) -> StoreResult<Option<SweepRow>> {
        self.run(Mode::Read, move |tx| Box::pin(async move { Ok(sweep_row(tx, id).await?.map(|(s, _)| s)) })).await
    }

    /// The sweep's points in index order, with results when `with_results`.
    pub async fn sweep_points(&self, id: Uuid, with_results: bool) -> StoreResult<Vec<SweepPointRow>> {
        self.run(Mode::Read, move |tx| Box::pin(async move { tx.sweep_points(id, with_results).await })).await
    }

    /// Newest first. The state is derived from the points, so the filter applies after the
    /// counts; the scan goes in pages of ids to keep each step bounded.
    pub async fn list_sweeps(&self, filter: &SweepFilter, limit: usize, cursor: Option<&str>) -> StoreResult<Page<SweepRow>> {
        let below = parse_cursor(cursor)?.unwrap_or(i64::MAX);
        let want = filter.state;
        let tenant = filter.tenant.clone();
        let limit = limit.max(1);
        self.run(Mode::Read, move |tx| {
            Box::pin(async move {
                let mut items = Vec::new();
                let mut cursor = below;
                loop {
                    let ids = tx.sweep_page(cursor, 256, tenant.as_deref()).await?;
                    if ids.is_empty() {
                        return Ok(Page { items, next_cursor: None });
                    }
                    for (seq, id) in ids {
                        cursor = seq;
                        let Some((row, _)) = sweep_row(tx, id).await? else { continue };
                        if want.is_some_and(|w| row.state() != w) {
                            continue;
                        }
                        if items.len() == limit {
                            return Ok(Page { items, next_cursor: Some((seq + 1).to_string()) });
                        }
                        items.push(row);
                    }
                }
            })
        })
        .await
    }

    /// Flag the sweep cancelled, cancel its queued points and request cancel of running ones.
    /// A finished sweep (every point finished) is returned unchanged. None if there is no such
    /// sweep.
    pub async fn cancel_sweep(&self, id: Uuid, ttl: Duration) -> StoreResult<Option<SweepRow>> {
        self.run(Mode::Tx, move |tx| {
            Box::pin(async move {
                // Lock the sweep first: concurrent cancels of one sweep take turns.
                if tx.lock_sweep(id).await?.is_none() {
                    return Ok(None);
                }
                let (before, _) = sweep_row(tx, id).await?.ok_or_else(|| corrupt(tx, "sweep vanished"))?;
                if before.done() == before.total() {
                    return Ok(Some(before));
                }
                tx.set_sweep_cancelled(id).await?;
                tx.notify(&[Notice::Sweep(id)]).await?;
                for state in [JobState::Queued, JobState::Running] {
                    for row in tx.lock_sweep_points(id, state).await? {
                        cancel_locked(tx, row, ttl).await?;
                    }
                }
                Ok(Some(sweep_row(tx, id).await?.ok_or_else(|| corrupt(tx, "sweep vanished"))?.0))
            })
        })
        .await
    }

    /// Apply the retention; returns how many jobs were deleted.
    pub async fn retention(&self, retention: Retention) -> StoreResult<u64> {
        let ahead_ns = self.retention_ahead_ns.load(Ordering::SeqCst).min(i64::MAX as u64);
        let now = if ahead_ns == 0 { Ts::Now } else { Ts::After(Duration::from_nanos(ahead_ns)) };
        self.run(Mode::Tx, move |tx| {
            Box::pin(async move {
                let mut doomed = tx.doomed(Doomed::Expired, now).await?;
                let finished = tx.count_finished().await?;
                let over = finished.saturating_sub(doomed.len() as u64).saturating_sub(retention.max_jobs);
                if over > 0 {
                    doomed.extend(tx.doomed(Doomed::Oldest(over), now).await?);
                }
                if !doomed.is_empty() {
                    tx.delete_jobs(&doomed).await?;
                }
                tx.delete_orphan_sweeps().await?;
                Ok(doomed.len() as u64)
            })
        })
        .await
    }

    /// A cheap write that fails when the store cannot write (readiness).
    pub async fn probe(&self) -> StoreResult<()> {
        self.run(Mode::Single, move |tx| Box::pin(async move { tx.probe().await })).await
    }
}

fn corrupt(_tx: &mut dyn Tx, detail: &str) -> StoreError {
    StoreError::Corrupt { store: "job", detail: detail.to_string() }
}

fn fenced(claim: ClaimRef, unless_cancel_requested: bool) -> Guard {
    Guard::Claim { claim: claim.claim, unless_cancel_requested }
}

fn owned(row: Option<JobRow>) -> Owned {
    match row {
        Some(r) => Owned::Yes { cancel_requested: r.meta.cancel_requested },
        None => Owned::Lost,
    }
}

/// The patch of a job reaching `state`.
fn terminal(state: JobState, ttl: Duration, error: Option<String>, progress: Option<Progress>, result: Option<String>) -> Patch {
    Patch {
        state: Some(state),
        finished_at: Some(Ts::Now),
        expires_at: Some(Ts::After(ttl.min(MAX_TTL))),
        error,
        lease: Some(Lease::Clear),
        progress,
        result,
        ..Patch::default()
    }
}

/// How the solver ended (`Err` = it crashed), the run's fate as it stands, and its fate should a
/// cancel have been requested: when the two differ, the write is fenced by the cancel flag too.
fn fates(end: &RunEnd) -> (Result<Status, ()>, Ending, Ending) {
    let solver = end.outcome.as_ref().map(|(s, _)| *s).map_err(|_| ());
    let plain = final_state(solver, end.stop);
    let cancelled = final_state(solver, StopReason::combine(end.stop, Some(StopReason::UserCancel)));
    (solver, plain, cancelled)
}

/// Who claims, for how long, and the rules a claim applies ([`Store::claim`]).
#[derive(Debug, Clone)]
pub struct NextClaim {
    pub owner: String,
    pub lease: Duration,
    pub max_attempts: u32,
    /// Retention of a job the claim fails for having crashed `max_attempts` times.
    pub ttl: Duration,
    /// The id the claim takes (fresh and random for each claim: [`NextClaim::new`]).
    pub claim: Uuid,
}

impl NextClaim {
    /// A claim under a fresh random claim id.
    pub fn new(owner: &str, lease: Duration, max_attempts: u32, ttl: Duration) -> NextClaim {
        NextClaim { owner: owner.to_string(), lease, max_attempts, ttl, claim: Uuid::new_v4() }
    }
}

/// Take the next queued job in `tx` ([`Store::claim`]).
async fn claim_locked(tx: &mut dyn Tx, next: &NextClaim) -> StoreResult<Option<Claimed>> {
    loop {
        let Some((row, scenario_json)) = tx.lock_next_queued().await? else { return Ok(None) };
        let id = row.meta.id;
        let notices: Vec<Notice> = [Some(Notice::Job(id)), sweep_notice(&row.meta)].into_iter().flatten().collect();
        if row.meta.attempts >= next.max_attempts {
            let patch = terminal(JobState::Failed, next.ttl, Some(abandoned(row.meta.attempts, next.max_attempts)), None, None);
            let patch = Patch { free_places: true, ..patch };
            tx.patch_job(id, Guard::Locked, &patch, &[NewEvent::Done(JobState::Failed)], &notices).await?;
            continue;
        }
        let claim = next.claim;
        let patch = Patch {
            state: Some(JobState::Running),
            started_at: Some(Ts::Now),
            attempts_delta: 1,
            lease: Some(Lease::Take { owner: next.owner.clone(), claim, until: Ts::After(next.lease) }),
            free_places: true,
            ..Patch::default()
        };
        tx.patch_job(id, Guard::Locked, &patch, &[NewEvent::State(JobState::Running)], &notices).await?;
        let deadline_left = row.deadline_ns.map(|d| Duration::from_nanos(d.saturating_sub(row.now_ns).max(0) as u64));
        return Ok(Some(Claimed {
            claim: ClaimRef { job: id, claim, sweep: row.meta.sweep.map(|(s, _)| s) },
            scenario_json,
            attempt: row.meta.attempts + 1,
            request_id: row.meta.request_id,
            deadline_left,
            cancel_requested: row.meta.cancel_requested,
        }));
    }
}

/// End a run whose fenced write did not apply: its claim is gone, or a cancel was requested;
/// the locked row tells which.
async fn settle_locked(tx: &mut dyn Tx, claim: ClaimRef, solver: Result<Status, ()>, end: &RunEnd) -> StoreResult<Ended> {
    let Some(row) = tx.lock_job(claim.job).await? else { return Ok(Ended::Lost) };
    if row.meta.state != JobState::Running || row.claim != Some(claim.claim) {
        return Ok(Ended::Lost);
    }
    let stop = if row.meta.cancel_requested { StopReason::combine(end.stop, Some(StopReason::UserCancel)) } else { end.stop };
    Ok(apply_ending(tx, claim, Guard::Locked, final_state(solver, stop), end).await?.unwrap_or(Ended::Lost))
}

/// Write `ending` for the run `claim`; None if `guard` failed (nothing written).
async fn apply_ending(tx: &mut dyn Tx, claim: ClaimRef, guard: Guard, ending: Ending, end: &RunEnd) -> StoreResult<Option<Ended>> {
    let latest = end.progress.last().copied();
    let mut events = Vec::new();
    if !end.progress.is_empty() {
        events.push(NewEvent::Progress(end.progress.clone()));
    }
    let mut notices = vec![Notice::Job(claim.job)];
    notices.extend(claim.sweep.map(Notice::Sweep));
    let (patch, ended) = match ending {
        Ending::Abandon => return Ok(Some(Ended::Lost)),
        Ending::Release => {
            events.push(NewEvent::State(JobState::Queued));
            notices.push(Notice::Queued);
            let patch = Patch {
                state: Some(JobState::Queued),
                attempts_delta: -1,
                lease: Some(Lease::Clear),
                progress: latest,
                ..Patch::default()
            };
            (patch, Ended::Released)
        }
        Ending::Final(state) => {
            events.push(NewEvent::Done(state));
            let (error, result) = match &end.outcome {
                Err(msg) => (Some(msg.clone()), None),
                Ok((_, result)) => (None, result.clone()),
            };
            (terminal(state, end.ttl, error, latest, result), Ended::Final(state))
        }
    };
    Ok(tx.patch_job(claim.job, guard, &patch, &events, &notices).await?.map(|_| ended))
}

/// Cancel the locked job `row`: at once if queued, by flag if running.
async fn cancel_locked(tx: &mut dyn Tx, row: JobRow, ttl: Duration) -> StoreResult<CancelOutcome> {
    let id = row.meta.id;
    let sweep = sweep_notice(&row.meta);
    Ok(match row.meta.state {
        JobState::Queued => {
            let patch = Patch { cancel_requested: Some(true), free_places: true, ..terminal(JobState::Cancelled, ttl, None, None, None) };
            let notices: Vec<Notice> = [Some(Notice::Job(id)), sweep].into_iter().flatten().collect();
            let after = tx.patch_job(id, Guard::Locked, &patch, &[NewEvent::Done(JobState::Cancelled)], &notices).await?;
            CancelOutcome::Cancelled(after.map(|r| r.meta).ok_or_else(|| corrupt(tx, "cancelled row vanished"))?)
        }
        JobState::Running => {
            let patch = Patch { cancel_requested: Some(true), ..Patch::default() };
            let notices: Vec<Notice> = [Some(Notice::Cancel(id)), sweep].into_iter().flatten().collect();
            let after = tx.patch_job(id, Guard::Locked, &patch, &[], &notices).await?;
            CancelOutcome::Requested(after.map(|r| r.meta).ok_or_else(|| corrupt(tx, "cancelled row vanished"))?)
        }
        JobState::Succeeded | JobState::Failed | JobState::Cancelled => CancelOutcome::Finished(row.meta),
    })
}

/// The sweep's row with its points' counts: its state is a function of them.
async fn sweep_row(tx: &mut dyn Tx, id: Uuid) -> StoreResult<Option<(SweepRow, i64)>> {
    let Some(base) = tx.sweep_base(id).await? else { return Ok(None) };
    let mut sweep = SweepRow {
        id,
        request_json: base.request_json,
        parameter: base.parameter,
        created_at: from_ns(base.created_at_ns),
        cancel_requested: base.cancel_requested,
        tenant: base.tenant,
        counts: JobState::ALL.iter().map(|&s| (s, 0)).collect(),
        finished_at: None,
        expires_at: None,
    };
    let mut finished_max: Option<i64> = None;
    let mut expires_min: Option<i64> = None;
    for s in tx.sweep_stats(id).await? {
        *sweep.counts.entry(s.state).or_default() += s.count;
        finished_max = finished_max.max(s.max_finished_ns);
        expires_min = match (expires_min, s.min_expires_ns) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        };
    }
    if sweep.done() == sweep.total() {
        sweep.finished_at = finished_max.map(from_ns);
        sweep.expires_at = expires_min.map(from_ns);
    }
    Ok(Some((sweep, base.seq)))
}

/// `state` event data.
pub fn state_event_data(state: &str, at: OffsetDateTime) -> String {
    let at = at.format(&time::format_description::well_known::Rfc3339).unwrap_or_default();
    serde_json::json!({ "state": state, "at": at }).to_string()
}

/// The events a stored row holds.
fn expand(store: &'static str, r: &EventRecord, out: &mut Vec<StoredEvent>) -> StoreResult<()> {
    let bad = |what: String| StoreError::Corrupt { store, detail: what };
    let id = |k: i64| (r.first_id + k).max(0) as u64;
    let state_of = || -> StoreResult<String> {
        let v: serde_json::Value =
            serde_json::from_str(&r.data).map_err(|e| bad(format!("event {} does not decode: {e}", r.first_id)))?;
        match v["state"].as_str() {
            Some(s) if JobState::parse(s).is_some() => Ok(s.to_string()),
            _ => Err(bad(format!("event {} names no job state", r.first_id))),
        }
    };
    match (r.kind.as_str(), r.at_ns) {
        ("state", Some(at)) => {
            out.push(StoredEvent { id: id(0), kind: EventKind::State, data: state_event_data(&state_of()?, from_ns(at)) })
        }
        // Rows of schema version 1 hold their event's data as it is sent: checked, never
        // passed on as they are if they are not what was written.
        ("state", None) => {
            state_of()?;
            out.push(StoredEvent { id: id(0), kind: EventKind::State, data: r.data.clone() })
        }
        ("progress", _) if r.data.trim_start().starts_with('[') => {
            let list: Vec<Progress> =
                serde_json::from_str(&r.data).map_err(|e| bad(format!("progress event {} does not decode: {e}", r.first_id)))?;
            for (k, p) in list.iter().enumerate() {
                out.push(StoredEvent { id: id(k as i64), kind: EventKind::Progress, data: serde_json::to_string(p).unwrap_or_default() });
            }
        }
        ("progress", _) => {
            serde_json::from_str::<Progress>(&r.data)
                .map_err(|e| bad(format!("progress event {} does not decode: {e}", r.first_id)))?;
            out.push(StoredEvent { id: id(0), kind: EventKind::Progress, data: r.data.clone() })
        }
        ("done", Some(at)) if r.span == 2 => {
            let state = state_of()?;
            out.push(StoredEvent { id: id(0), kind: EventKind::State, data: state_event_data(&state, from_ns(at)) });
            out.push(StoredEvent { id: id(1), kind: EventKind::Done, data: serde_json::json!({ "state": state }).to_string() });
        }
        ("done", _) => {
            state_of()?;
            out.push(StoredEvent { id: id(0), kind: EventKind::Done, data: r.data.clone() })
        }
        (other, _) => return Err(bad(format!("bad event kind `{other}`"))),
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every (solver outcome, stop reason) pair against a table written from the rules (the
    /// module docs and `final_state`'s): a lost claim writes nothing; a crash fails; a user's
    /// cancel is the only way to `cancelled`; a solver that finished is recorded, whatever
    /// stopped it in the last round trip; a shutdown hands a stopped run back to the queue; the
    /// deadline records the best so far.
    #[test]
    fn final_state_follows_the_table_of_outcomes() {
        use Ending::{Abandon as A, Release as R};
        const S: Ending = Ending::Final(JobState::Succeeded);
        const F: Ending = Ending::Final(JobState::Failed);
        const C: Ending = Ending::Final(JobState::Cancelled);
        let outcomes = [
            Ok(Status::Converged),
            Ok(Status::Uncertified),
            Ok(Status::MaxIterations),
            Ok(Status::TimeLimit),
            Ok(Status::Cancelled),
            Ok(Status::Infeasible),
            Err(()),
        ];
        // A status added to the enum must be given its column: this match stops compiling until it is.
        match Status::Converged {
            Status::Converged | Status::Uncertified | Status::MaxIterations | Status::TimeLimit | Status::Cancelled | Status::Infeasible => {}
        }
        // Columns: the outcomes above, in order (the solver's status, then a crash).
        let table: [(Option<StopReason>, [Ending; 7]); 5] = [
            (None, [S, S, S, S, S, S, F]),
            (Some(StopReason::LeaseLost), [A, A, A, A, A, A, A]),
            (Some(StopReason::UserCancel), [C, C, C, C, C, C, F]),
            (Some(StopReason::Deadline), [S, S, S, S, S, S, F]),
            (Some(StopReason::Shutdown), [S, S, S, S, R, S, F]),
        ];
        let mut reasons: Vec<Option<StopReason>> = table.iter().map(|(r, _)| *r).collect();
        reasons.sort_by_key(|r| StopReason::to_u8(*r));
        let mut every: Vec<Option<StopReason>> = std::iter::once(None).chain(StopReason::ALL.into_iter().map(Some)).collect();
        every.sort_by_key(|r| StopReason::to_u8(*r));
        assert_eq!(reasons, every, "the table has a row for every stop reason");
        for (reason, row) in table {
            for (&outcome, want) in outcomes.iter().zip(row) {
                assert_eq!(final_state(outcome, reason), want, "{outcome:?} with {reason:?}");
            }
        }
    }

    #[test]
    fn stronger_stop_reasons_win_whatever_the_order() {
        use StopReason::*;
        for a in StopReason::ALL {
            for b in StopReason::ALL {
                let ab = StopReason::combine(Some(a), Some(b));
                assert_eq!(ab, StopReason::combine(Some(b), Some(a)), "{a:?} {b:?}");
                assert_eq!(StopReason::from_u8(StopReason::to_u8(ab)), ab);
            }
            assert_eq!(StopReason::combine(None, Some(a)), Some(a));
        }
        // A shutdown after a user's cancel keeps the cancel (and its best-so-far).
        assert_eq!(StopReason::combine(Some(UserCancel), Some(Shutdown)), Some(UserCancel));
        assert_eq!(StopReason::combine(Some(Shutdown), Some(UserCancel)), Some(UserCancel));
        assert_eq!(StopReason::combine(Some(UserCancel), Some(LeaseLost)), Some(LeaseLost));
        assert_eq!(StopReason::combine(Some(Shutdown), Some(Deadline)), Some(Deadline));
        assert_eq!(StopReason::from_u8(0), None);
    }
}
