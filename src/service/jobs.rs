//! Jobs and this replica's worker pool.
//!
//! The database is the queue ([`super::repo`]). A replica runs `workers` dedicated OS threads
//! (the async runtime never runs a solve); each one claims a job, solves it, and ends the run
//! with [`Store::finish_and_claim`], which claims its next job in the same transaction (one
//! commit per job while the queue is not empty). Every write of a run names its claim, so a run whose claim went to
//! another run (on any replica, this one included) writes nothing. What this replica runs right
//! now is in its [`Registry`], keyed by claim.
//!
//! A run is stopped for one [`StopReason`]: a user's `DELETE` (a [`Notice::Cancel`], or the next
//! heartbeat), the job's deadline, this replica's shutdown, or a lost claim. The reason and what
//! the solver returned decide the job's fate in one place ([`super::repo::final_state`]): only
//! a user's cancel makes `cancelled`, a solver that finished is recorded as finished, and a run
//! stopped by a shutdown goes back to the queue without counting a start.
//!
//! **Short jobs are pipelined.** When a worker's last solve took at most [`AHEAD_MAX_SOLVE`]
//! and no worker of its replica is idle, the store's work runs beside the solves instead of
//! between them: while job N solves, the outcome of N − 1 is written in the transaction that
//! claims N + 1 (a job claimed ahead). So a commit per job is still made, but the worker does
//! not wait for it. A job claimed ahead is an ordinary claim (fenced, leased, counted); it is
//! held at most [`AHEAD_MAX_HOLD`] (or a third of the lease), then given back to the queue
//! uncounted, so a job behind a long one is not kept from other workers.
//!
//! Per running job a companion task on the runtime renews the lease every `lease / 3` and writes
//! the buffered progress every [`PROGRESS_FLUSH_INTERVAL`] (all iterations since the last flush
//! in one event row); progress still pending at the end goes with the outcome.

use std::collections::HashMap;
use std::panic::AssertUnwindSafe;
use std::sync::atomic::{AtomicBool, AtomicU8, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use serde_json::value::RawValue;
use time::OffsetDateTime;
use tokio::runtime::Handle;
use tokio::sync::Notify;
use tokio_util::sync::CancellationToken;
use tracing::Instrument;
use utoipa::ToSchema;
use uuid::Uuid;

use crate::model::Scenario;
use crate::solver::{self, Control, IterationRecord, ReportOptions, SolveResult};

pub use super::repo::{JobState, Progress, StopReason};
use super::repo::{ClaimRef, Claimed, Ended, JobFull, JobMeta, NextClaim, Notice, Owned, RunEnd, Store, StoreError};
use super::telemetry::Metrics;

/// Progress of a running job is written to the store at most this often (and always with its
/// outcome), all iterations since the last write in one event row.
pub const PROGRESS_FLUSH_INTERVAL: Duration = Duration::from_millis(200);

/// How long an idle worker waits for a [`Notice::Queued`] before it looks at the queue again
/// anyway (a missed notice costs at most this much latency; a LISTEN reconnect sends
/// [`Notice::Resync`], which wakes it at once).
const IDLE_POLL: Duration = Duration::from_secs(1);

/// How long past a job's deadline its solver may run before the run is stopped (the solver
/// stops itself at the deadline; this catches an iteration that overran it).
const DEADLINE_SLACK: Duration = Duration::from_secs(1);

/// A worker claims ahead only while its solves take at most this long: longer, and the commit
/// it would hide is a small part of a job.
pub const AHEAD_MAX_SOLVE: Duration = Duration::from_millis(100);

/// How long a job claimed ahead may wait behind the current solve before it goes back to the
/// queue (at most a third of the lease, which is not renewed while it waits).
pub const AHEAD_MAX_HOLD: Duration = Duration::from_millis(500);

impl From<&IterationRecord> for Progress {
    fn from(r: &IterationRecord) -> Self {
        Progress { iteration: r.iteration, objective_bps_hz: r.objective_bps_hz, elapsed_ms: r.elapsed_ms }
    }
}

/// The job document of `GET /v1/jobs/{id}`.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct JobRecord {
    /// Job id (UUID v4).
    #[schema(value_type = String, format = "uuid")]
    pub id: Uuid,
    pub state: JobState,
    /// When the job was accepted (RFC 3339).
    #[serde(with = "time::serde::rfc3339")]
    #[schema(value_type = String, format = DateTime)]
    pub created_at: OffsetDateTime,
    /// When a worker last started it (RFC 3339); null while never started.
    #[serde(with = "time::serde::rfc3339::option")]
    #[schema(value_type = Option<String>, format = DateTime, required = true)]
    pub started_at: Option<OffsetDateTime>,
    /// When it reached a terminal state (RFC 3339); null before.
    #[serde(with = "time::serde::rfc3339::option")]
    #[schema(value_type = Option<String>, format = DateTime, required = true)]
    pub finished_at: Option<OffsetDateTime>,
    /// Latest solver iteration; null before the first one.
    #[schema(required = true)]
    pub progress: Option<Progress>,
    /// Starts of this job that count: 1 once it has started; one more each time the replica
    /// running it died (or froze, or lost the store) and it ran again from scratch. A graceful
    /// hand-back at shutdown does not count. After `--max-attempts` such starts it fails.
    #[serde(default)]
    #[schema(example = 1, required = true)]
    pub attempts: u32,
    /// When a finished job is deleted by retention (`finished_at` + `--result-ttl`, default
    /// 7 days; the oldest finished jobs may go earlier when more than `--max-stored-jobs`
    /// exist). Null while unfinished.
    #[serde(default, with = "time::serde::rfc3339::option")]
    #[schema(value_type = Option<String>, format = DateTime, required = true)]
    pub expires_at: Option<OffsetDateTime>,
    /// A cancel was requested (`DELETE`) and the job has not stopped yet.
    #[serde(default)]
    #[schema(required = true)]
    pub cancel_requested: bool,
    /// The sweep this job is a point of.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<String>, format = "uuid")]
    pub sweep_id: Option<Uuid>,
    /// Its index in the sweep's plan.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sweep_index: Option<u32>,
    /// The expanded scenario as the server runs it (after server limits, e.g. the clamped
    /// `solver.time_limit_s`); omitted in list items.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<Scenario>)]
    pub scenario: Option<Box<RawValue>>,
    /// Why the job failed: present in state `failed` only, omitted otherwise.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// The solver's result once it exists (omitted in list items). A cancelled job keeps its
    /// best-so-far result.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<SolveResult>)]
    pub result: Option<Box<RawValue>>,
}

impl JobRecord {
    /// A list item: no scenario, no result.
    pub fn from_meta(m: &JobMeta) -> JobRecord {
        JobRecord {
            id: m.id,
            state: m.state,
            created_at: m.created_at,
            started_at: m.started_at,
            finished_at: m.finished_at,
            progress: m.progress,
            attempts: m.attempts,
            expires_at: m.expires_at,
            cancel_requested: m.cancel_requested && !m.state.is_terminal(),
            sweep_id: m.sweep.map(|(s, _)| s),
            sweep_index: m.sweep.map(|(_, i)| i),
            scenario: None,
            error: m.error.clone(),
            result: None,
        }
    }

    /// The full document. Stored JSON that does not parse is an integrity error.
    pub fn from_full(j: &JobFull) -> Result<JobRecord, StoreError> {
        let raw = |text: &str, what: &str| {
            RawValue::from_string(text.to_string())
                .map_err(|e| StoreError::Corrupt { store: "job", detail: format!("stored {what} of job {}: {e}", j.meta.id) })
        };
        let mut rec = JobRecord::from_meta(&j.meta);
        rec.scenario = Some(raw(&j.scenario_json, "scenario")?);
        rec.result = match &j.result_json {
            Some(r) => Some(raw(r, "result")?),
            None => None,
        };
        Ok(rec)
    }
}

/// A run on this replica.
#[derive(Debug)]
pub struct RunningJob {
    pub claim: ClaimRef,
    /// The solver's cancel flag (checked every outer iteration); raised with a reason.
    flag: Arc<AtomicBool>,
    /// Why the run was asked to stop ([`StopReason::to_u8`]).
    stop: AtomicU8,
    /// Iterations not yet written.
    pending: Mutex<Vec<Progress>>,
}

impl RunningJob {
    fn new(claim: ClaimRef) -> Arc<RunningJob> {
        Arc::new(RunningJob {
            claim,
            flag: Arc::new(AtomicBool::new(false)),
            stop: AtomicU8::new(0),
            pending: Mutex::new(Vec::new()),
        })
    }

    /// Ask the run to stop for `reason` (a weaker reason than one already given is ignored).
    pub fn stop(&self, reason: StopReason) {
        let mut cur = self.stop.load(Ordering::SeqCst);
        loop {
            let next = StopReason::to_u8(StopReason::combine(StopReason::from_u8(cur), Some(reason)));
            match self.stop.compare_exchange(cur, next, Ordering::SeqCst, Ordering::SeqCst) {
                Ok(_) => break,
                Err(seen) => cur = seen,
            }
        }
        self.flag.store(true, Ordering::SeqCst);
    }

    /// Why the run was asked to stop, if it was.
    pub fn stop_reason(&self) -> Option<StopReason> {
        StopReason::from_u8(self.stop.load(Ordering::SeqCst))
    }

    fn push(&self, p: Progress) {
        lock(&self.pending).push(p);
    }

    fn take_pending(&self) -> Vec<Progress> {
        std::mem::take(&mut *lock(&self.pending))
    }

    /// Put progress that could not be written back in front of what came since.
    fn restore(&self, mut older: Vec<Progress>) {
        let mut p = lock(&self.pending);
        older.append(&mut p);
        *p = older;
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// The runs on this replica, by claim.
#[derive(Debug, Default)]
pub struct Registry {
    runs: Mutex<HashMap<Uuid, Arc<RunningJob>>>,
}

impl Registry {
    pub fn all(&self) -> Vec<Arc<RunningJob>> {
        lock(&self.runs).values().cloned().collect()
    }

    /// The runs of job `id` here (two only while a stale run notices that it lost its claim).
    pub fn runs_of(&self, id: Uuid) -> Vec<Arc<RunningJob>> {
        lock(&self.runs).values().filter(|r| r.claim.job == id).cloned().collect()
    }

    pub fn len(&self) -> usize {
        lock(&self.runs).len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// A user's cancel of job `id` reached this replica (a `DELETE` here, or a notice): stop its
    /// runs here. Whether it ends `cancelled` is the store's call when the run ends.
    pub fn cancel(&self, id: Uuid) -> bool {
        let runs = self.runs_of(id);
        for r in &runs {
            r.stop(StopReason::UserCancel);
        }
        !runs.is_empty()
    }

    fn insert(&self, run: Arc<RunningJob>) {
        lock(&self.runs).insert(run.claim.claim, run);
    }

    fn remove(&self, claim: Uuid) {
        lock(&self.runs).remove(&claim);
    }
}

/// Whether the store can write, as this replica last saw it.
#[derive(Debug, Default)]
pub struct StoreHealth {
    failing: AtomicBool,
    last_error: Mutex<Option<String>>,
}

impl StoreHealth {
    pub fn record<T>(&self, r: &Result<T, StoreError>) {
        match r {
            Ok(_) => {
                if self.failing.swap(false, Ordering::SeqCst) {
                    tracing::info!("store writable again");
                }
            }
            Err(e) if e.is_unavailable() => {
                if !self.failing.swap(true, Ordering::SeqCst) {
                    tracing::warn!(error = %e, "store cannot write; not ready until it can");
                }
                *lock(&self.last_error) = Some(e.to_string());
            }
            Err(_) => {}
        }
    }

    pub fn ok(&self) -> bool {
        !self.failing.load(Ordering::SeqCst)
    }

    pub fn last_error(&self) -> Option<String> {
        if self.ok() {
            None
        } else {
            lock(&self.last_error).clone()
        }
    }
}

/// Settings of a pool.
#[derive(Debug, Clone)]
pub struct PoolConfig {
    pub workers: usize,
    /// Lease of a claimed job; renewed every third of it.
    pub lease: Duration,
    /// Retention of finished jobs (their `expires_at`).
    pub ttl: Duration,
    /// Crashed starts after which a job fails.
    pub max_attempts: u32,
    /// Longest time limit of any solve, s (server limit).
    pub max_time_limit_s: f64,
    /// Cores of this machine (solves may use the idle ones).
    pub cores: usize,
}

/// This replica's worker threads.
pub struct WorkerPool {
    store: Store,
    owner: String,
    config: PoolConfig,
    registry: Arc<Registry>,
    health: Arc<StoreHealth>,
    metrics: Arc<Metrics>,
    wake: Arc<Notify>,
    stop_claiming: CancellationToken,
    /// Set once the grace period is over: every running job, and any job a worker claimed in
    /// the meantime but has not registered yet, goes back to the queue.
    preempting: AtomicBool,
    alive: Arc<AtomicUsize>,
    /// Workers waiting for a job: while one waits, the others do not claim ahead.
    idle: AtomicUsize,
    /// Solves running now (a run whose outcome is being written no longer takes a core).
    solving: AtomicUsize,
    handles: Mutex<Vec<JoinHandle<()>>>,
}

impl std::fmt::Debug for WorkerPool {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WorkerPool").field("owner", &self.owner).field("workers", &self.config.workers).finish_non_exhaustive()
    }
}

impl WorkerPool {
    /// Start `config.workers` threads claiming from `store` as `owner` (0 workers: an API-only
    /// replica). Must be called inside a tokio runtime.
    pub fn start(
        store: Store,
        owner: String,
        config: PoolConfig,
        health: Arc<StoreHealth>,
        metrics: Arc<Metrics>,
    ) -> Arc<WorkerPool> {
        let pool = Arc::new(WorkerPool {
            store,
            owner,
            config,
            registry: Arc::new(Registry::default()),
            health,
            metrics,
            wake: Arc::new(Notify::new()),
            stop_claiming: CancellationToken::new(),
            preempting: AtomicBool::new(false),
            alive: Arc::new(AtomicUsize::new(0)),
            idle: AtomicUsize::new(0),
            solving: AtomicUsize::new(0),
            handles: Mutex::new(Vec::new()),
        });
        let handle = Handle::current();
        let mut handles = Vec::new();
        for n in 0..pool.config.workers {
            let p = pool.clone();
            let rt = handle.clone();
            p.alive.fetch_add(1, Ordering::SeqCst);
            let h = std::thread::Builder::new()
                .name(format!("isac-worker-{n}"))
                .spawn(move || {
                    struct Alive(Arc<AtomicUsize>);
                    impl Drop for Alive {
                        fn drop(&mut self) {
                            self.0.fetch_sub(1, Ordering::SeqCst);
                        }
                    }
                    let _alive = Alive(p.alive.clone());
                    p.worker_loop(&rt);
                })
                .expect("spawn worker thread");
            handles.push(h);
        }
        *lock(&pool.handles) = handles;
        pool
    }

    pub fn owner(&self) -> &str {
        &self.owner
    }

    pub fn workers(&self) -> usize {
        self.config.workers
    }

    pub fn alive(&self) -> usize {
        self.alive.load(Ordering::SeqCst)
    }

    pub fn busy(&self) -> usize {
        self.registry.len()
    }

    pub fn registry(&self) -> &Arc<Registry> {
        &self.registry
    }

    /// Wake idle workers (a job was queued somewhere, or notices were missed).
    pub fn wake(&self) {
        self.wake.notify_waiters();
    }

    /// React to a notice of any replica: wake idle workers, stop runs cancelled elsewhere.
    pub fn on_notice(&self, notice: Notice) {
        if notice.wakes_workers() {
            self.wake();
        }
        if let Notice::Cancel(id) = notice {
            self.registry.cancel(id);
        }
    }

    pub fn is_stopping(&self) -> bool {
        self.stop_claiming.is_cancelled()
    }

    fn worker_loop(self: &Arc<Self>, rt: &Handle) {
        let mut backoff = Duration::from_millis(50);
        // The next job, claimed with the last run's outcome or ahead of it. A claim that
        // arrives after shutdown began is run (and given back if the grace is over), never
        // dropped: dropped, it would wait for its lease to expire and count a crash.
        let mut next: Option<Claimed> = None;
        // The write in flight (the last outcome, or a claim alone), which brings the next job.
        let mut ahead: Option<Ahead> = None;
        let mut last_solve: Option<Duration> = None;
        loop {
            if next.is_none() {
                next = ahead.take().and_then(|a| a.take(rt));
            }
            let claimed = match next.take() {
                Some(job) => Ok(Some(job)),
                None if self.stop_claiming.is_cancelled() => break,
                None => rt.block_on(self.claim()),
            };
            match claimed {
                Ok(Some(job)) => {
                    backoff = Duration::from_millis(50);
                    let short = last_solve.is_some_and(|d| d <= AHEAD_MAX_SOLVE);
                    if ahead.is_none() && short && self.may_claim_ahead() {
                        ahead = Some(Ahead::start(self, rt, None));
                    }
                    let solved = self.solve(rt, job);
                    last_solve = Some(solved.elapsed);
                    // One write in flight per worker: the previous one first; it brings the next job.
                    next = ahead.take().and_then(|a| a.take(rt));
                    if next.is_some() {
                        let claim_more = solved.elapsed <= AHEAD_MAX_SOLVE && self.may_claim_ahead();
                        ahead = Some(Ahead::start(self, rt, Some((solved, claim_more))));
                    } else {
                        next = rt.block_on(self.clone().conclude(solved, !self.stop_claiming.is_cancelled())).1;
                    }
                }
                Ok(None) => {
                    let wake = self.wake.clone();
                    let stop = self.stop_claiming.clone();
                    self.idle.fetch_add(1, Ordering::SeqCst);
                    rt.block_on(async move {
                        tokio::select! {
                            _ = wake.notified() => {}
                            _ = tokio::time::sleep(IDLE_POLL) => {}
                            _ = stop.cancelled() => {}
                        }
                    });
                    self.idle.fetch_sub(1, Ordering::SeqCst);
                }
                Err(e) => {
                    tracing::warn!(error = %e, "cannot claim a job; retrying");
                    let stop = self.stop_claiming.clone();
                    rt.block_on(async move {
                        tokio::select! {
                            _ = tokio::time::sleep(backoff) => {}
                            _ = stop.cancelled() => {}
                        }
                    });
                    backoff = (backoff * 2).min(Duration::from_secs(2));
                }
            }
        }
    }

    /// How this replica's workers claim, under a fresh claim id.
    fn next_claim(&self) -> NextClaim {
        NextClaim::new(&self.owner, self.config.lease, self.config.max_attempts, self.config.ttl)
    }

    /// Claim the next queued job for this replica, noting whether the store answered.
    async fn claim(&self) -> Result<Option<Claimed>, StoreError> {
        let next = self.next_claim();
        let claim = next.claim;
        let c = self.store.claim_next(next).await;
        self.health.record(&c);
        if c.is_err() {
            self.give_back(claim);
        }
        c
    }

    /// A transaction that may have claimed a job under `claim` failed, and its COMMIT may have
    /// happened all the same (the answer lost with the connection): give back whatever runs
    /// under that claim, uncounted, as soon as the store answers, rather than leave it to its
    /// lease's expiry and count a crash. Retried until the store answers or the lease is over
    /// (then the reaper takes the job); a claim that never committed gives back nothing.
    fn give_back(&self, claim: Uuid) {
        let store = self.store.clone();
        let ttl = self.config.ttl;
        let lease = self.config.lease;
        let Ok(rt) = Handle::try_current() else { return };
        rt.spawn(async move {
            let until = tokio::time::Instant::now() + lease;
            let mut backoff = Duration::from_millis(100);
            loop {
                match store.release_claim(claim, ttl).await {
                    Ok(Ended::Lost) => return,
                    Ok(ended) => {
                        tracing::info!(claim = %claim, ended = ?ended, "a claim whose commit's answer was lost was given back uncounted");
                        return;
                    }
                    Err(e) if tokio::time::Instant::now() + backoff < until => {
                        tracing::debug!(claim = %claim, error = %e, "cannot give back an uncertain claim yet; retrying");
                    }
                    Err(e) => {
                        tracing::warn!(claim = %claim, error = %e, "an uncertain claim could not be given back; its lease will expire");
                        return;
                    }
                }
                tokio::time::sleep(backoff).await;
                backoff = (backoff * 2).min(Duration::from_secs(2));
            }
        });
    }

    /// A worker claims ahead only while the replica claims and none of its workers waits for a
    /// job (that one would take it).
    fn may_claim_ahead(&self) -> bool {
        !self.stop_claiming.is_cancelled() && self.idle.load(Ordering::SeqCst) == 0
    }

    /// Hold `job`, claimed ahead, until the worker wants it ([`Ahead::take`]) or it has waited
    /// its longest: then give it back to the queue, uncounted, and answer None.
    async fn hold(self: Arc<Self>, job: Option<Claimed>, want: CancellationToken, until: tokio::time::Instant) -> Option<Claimed> {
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
                let r = self.store.release(job.claim, Vec::new(), self.config.ttl).await;
                self.health.record(&r);
                match r {
                    Ok(ended) => tracing::info!(job_id = %job.claim.job, ended = ?ended, "a job claimed ahead waited behind a long one; given back"),
                    Err(e) => {
                        // Not run, so not counted: keep trying to give it back.
                        tracing::warn!(job_id = %job.claim.job, error = %e, "a job claimed ahead could not be given back yet; retrying");
                        self.give_back(job.claim.claim);
                    }
                }
                None
            }
        }
    }

    /// Solve one claimed job on this thread and end its run: what was written, and the next
    /// job, claimed in the same transaction unless this replica stops claiming.
    #[cfg(test)]
    fn run(self: &Arc<Self>, rt: &Handle, claimed: Claimed) -> (Ended, Option<Claimed>) {
        let solved = self.solve(rt, claimed);
        let claim_next = !self.stop_claiming.is_cancelled();
        rt.block_on(self.clone().conclude(solved, claim_next))
    }

    /// Solve one claimed job on this thread: how its run ends, not written yet.
    fn solve(self: &Arc<Self>, rt: &Handle, claimed: Claimed) -> Solved {
        let span = tracing::info_span!(
            "job",
            job_id = %claimed.claim.job,
            request_id = claimed.request_id.as_deref().unwrap_or("-")
        );
        let _enter = span.enter();
        let running = RunningJob::new(claimed.claim);
        if claimed.cancel_requested {
            running.stop(StopReason::UserCancel);
        }
        self.registry.insert(running.clone());
        // A claim that completed after the grace ran out: shutdown has already preempted the
        // registered runs and may not see this one (registering, then reading the flag, pairs
        // with shutdown's raising it, then reading the registry).
        if self.preempting.load(Ordering::SeqCst) {
            running.stop(StopReason::Shutdown);
        }
        self.metrics.job_started();
        let started = Instant::now();

        // Renew the lease, flush progress and watch the deadline while the solve runs.
        let companion_stop = CancellationToken::new();
        let companion = rt.spawn(companion(
            self.store.clone(),
            running.clone(),
            self.config.lease,
            claimed.deadline_left.map(|d| started + d + DEADLINE_SLACK),
            self.health.clone(),
            companion_stop.clone(),
        ));

        let outcome: Result<SolveResult, String> = match serde_json::from_str::<Scenario>(&claimed.scenario_json) {
            Err(e) => Err(format!("the stored scenario does not decode: {e}")),
            Ok(scenario) => {
                let mut limit_s = scenario.solver.time_limit_s.min(self.config.max_time_limit_s);
                if let Some(left) = claimed.deadline_left {
                    limit_s = limit_s.min(left.as_secs_f64());
                }
                tracing::info!(
                    algorithm = scenario.solver.algorithm.as_str(),
                    slots = scenario.time.slots,
                    attempt = claimed.attempt,
                    "job started"
                );
                // A solve uses the cores that this replica's other workers leave idle (the bound's
                // searches and the starts run in parallel); with every worker busy it stays on
                // its own thread, so the pool never oversubscribes the machine for long.
                let solving = self.solving.fetch_add(1, Ordering::SeqCst) + 1;
                let threads = self.config.cores.saturating_sub(solving - 1).max(1);
                let control = Control::with_cancel(limit_s, running.flag.clone()).with_threads(threads);
                let solved = std::panic::catch_unwind(AssertUnwindSafe(|| {
                    let mut observer = |r: &IterationRecord| running.push(Progress::from(r));
                    solver::solve(&scenario, &control, &mut observer, ReportOptions::default())
                }));
                self.solving.fetch_sub(1, Ordering::SeqCst);
                solved.map_err(|panic| {
                    let msg = panic
                        .downcast_ref::<&str>()
                        .map(|s| s.to_string())
                        .or_else(|| panic.downcast_ref::<String>().cloned())
                        .unwrap_or_else(|| "solver panicked".to_string());
                    format!("solver error: {msg}")
                })
            }
        };
        let elapsed_s = started.elapsed().as_secs_f64();
        self.metrics.observe_solve(elapsed_s);
        companion_stop.cancel();
        let _ = rt.block_on(companion);

        Solved { running, outcome, elapsed: started.elapsed(), span: span.clone() }
    }

    /// Write how a run ended (claiming the next job in the same transaction if `claim_next`),
    /// retrying while the store cannot write; then the run is over on this replica.
    async fn conclude(self: Arc<Self>, solved: Solved, claim_next: bool) -> (Ended, Option<Claimed>) {
        let Solved { running, outcome, elapsed, span } = solved;
        // Serialized here, so a pipelined worker does it beside the next solve.
        let status = outcome.as_ref().map(|r| format!("{:?}", r.status)).unwrap_or_else(|_| "error".into());
        let end = RunEnd {
            outcome: outcome.map(|r| {
                let json = serde_json::to_string(&r).unwrap_or_else(|_| "null".into());
                (r.status, Some(json))
            }),
            stop: running.stop_reason(),
            progress: Vec::new(),
            ttl: self.config.ttl,
        };
        let (ended, next) = self.record_outcome(&running, end, claim_next).instrument(span.clone()).await;
        self.registry.remove(running.claim.claim);
        let elapsed_s = elapsed.as_secs_f64();
        span.in_scope(|| match ended {
            Ended::Final(state) => tracing::info!(state = state.as_str(), status = %status, elapsed_s, "job finished"),
            Ended::Released => tracing::info!(status = %status, elapsed_s, "job given back to the queue"),
            Ended::Lost => {
                tracing::warn!(status = %status, elapsed_s, "run abandoned: its claim is gone (another run owns the job); nothing written")
            }
        });
        (ended, next)
    }

    /// End the run, claiming the next job in the same transaction if `claim_next` and this
    /// replica still claims; retry while the store cannot write (the row keeps its last visible
    /// state meanwhile), until the claim is lost or the store answers.
    async fn record_outcome(&self, running: &Arc<RunningJob>, mut end: RunEnd, claim_next: bool) -> (Ended, Option<Claimed>) {
        let mut backoff = Duration::from_millis(50);
        // At shutdown keep trying only briefly: an outcome that cannot be written is not lost,
        // the lease expires and the job runs again.
        let mut stopping_since: Option<Instant> = None;
        loop {
            end.stop = running.stop_reason();
            let mut pending = running.take_pending();
            let mut progress = std::mem::take(&mut end.progress);
            progress.append(&mut pending);
            end.progress = progress;
            let r = if !claim_next || self.stop_claiming.is_cancelled() {
                self.store.finish(running.claim, end.clone()).await.map(|ended| (ended, None))
            } else {
                let next = self.next_claim();
                let claim = next.claim;
                let r = self.store.finish_and_claim(running.claim, end.clone(), next).await;
                if r.is_err() {
                    // The outcome is retried below; the claim it may have made is given back.
                    self.give_back(claim);
                }
                r
            };
            self.health.record(&r);
            match r {
                Ok(done) => return done,
                Err(e) => {
                    if self.stop_claiming.is_cancelled()
                        && stopping_since.get_or_insert_with(Instant::now).elapsed() > Duration::from_secs(2)
                    {
                        tracing::error!(error = %e, "giving up writing the outcome at shutdown; the lease will expire and the job run again");
                        return (Ended::Lost, None);
                    }
                    tracing::warn!(error = %e, "cannot write the job's outcome; retrying");
                    tokio::time::sleep(backoff).await;
                    backoff = (backoff * 2).min(Duration::from_secs(2));
                }
            }
        }
    }

    /// Stop claiming; give the workers `grace` to finish what they run, then stop their runs
    /// and give them back to the queue; wait for the worker threads. Blocking: call from a
    /// blocking context.
    pub fn shutdown(&self, grace: Duration) {
        self.stop_claiming.cancel();
        self.wake.notify_waiters();
        // Wait on the threads, not the registry: a worker between its claim and registering the
        // job holds a running job the registry does not show yet.
        let deadline = Instant::now() + grace;
        while self.alive() > 0 && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(20));
        }
        self.preempt_all();
        let handles: Vec<JoinHandle<()>> = std::mem::take(&mut *lock(&self.handles));
        for h in handles {
            let _ = h.join();
        }
    }

    /// Stop at once (a server dropped without a graceful shutdown, e.g. at the end of a test):
    /// running jobs are preempted and go back to the queue; does not wait.
    pub fn abort(&self) {
        self.stop_claiming.cancel();
        self.wake.notify_waiters();
        self.preempt_all();
    }

    fn preempt_all(&self) {
        self.preempting.store(true, Ordering::SeqCst);
        let still = self.registry.all();
        if !still.is_empty() {
            tracing::info!(jobs = still.len(), "returning running jobs to the queue");
        }
        for run in still {
            run.stop(StopReason::Shutdown);
        }
    }
}

/// A run whose solve is over, its outcome not written yet.
struct Solved {
    running: Arc<RunningJob>,
    /// What the solver returned, or why it crashed.
    outcome: Result<SolveResult, String>,
    elapsed: Duration,
    span: tracing::Span,
}

/// A worker's write in flight: the last run's outcome (with the claim of the job after the
/// next, or alone) or a claim alone, and the job it claimed, held until the worker takes it.
struct Ahead {
    task: tokio::task::JoinHandle<Option<Claimed>>,
    want: CancellationToken,
}

impl Ahead {
    /// `ending`: the run to conclude and whether to claim with it; None: claim only.
    fn start(pool: &Arc<WorkerPool>, rt: &Handle, ending: Option<(Solved, bool)>) -> Ahead {
        let want = CancellationToken::new();
        let until = tokio::time::Instant::now() + AHEAD_MAX_HOLD.min(pool.config.lease / 3);
        let (p, w) = (pool.clone(), want.clone());
        let task = rt.spawn(async move {
            let job = match ending {
                Some((solved, claim_more)) => p.clone().conclude(solved, claim_more).await.1,
                None => p.claim().await.ok().flatten(),
            };
            p.hold(job, w, until).await
        });
        Ahead { task, want }
    }

    /// Wait for the write; the job it claimed, unless it was given back.
    fn take(self, rt: &Handle) -> Option<Claimed> {
        self.want.cancel();
        rt.block_on(self.task).ok().flatten()
    }
}

/// The companion of a run: lease, progress, deadline.
async fn companion(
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::repo::sqlite::SqliteDriver;
    use crate::service::repo::{Admission, NewJob};

    /// A pool without worker threads: the tests drive its runs.
    fn pool(rt: &tokio::runtime::Runtime, store: &Store, lease: Duration) -> Arc<WorkerPool> {
        pool_of(rt, store, lease, 0)
    }

    fn job(scenario: &str) -> NewJob {
        let scenario = crate::model::parse_scenario(scenario).unwrap();
        NewJob::for_test(serde_json::to_string(&scenario).unwrap())
    }

    /// Long enough that running it instead of stopping it would take seconds.
    const LONG: &str = r#"{"time": {"slots": 200}, "uav": {"tx_antennas": 32}, "channel": {"model": "rician"},
        "solver": {"algorithm": "ao", "max_iterations": 100000, "tolerance": 1e-12,
                   "upper_bound": false, "time_limit_s": 3}}"#;

    const SHORT: &str = r#"{"channel": {"model": "los"}, "time": {"slots": 10}, "solver": {"upper_bound": false}}"#;

    /// A worker going from job to job claims the next one in the transaction that writes the
    /// outcome (one commit per job); once its replica stops claiming, it writes the outcome
    /// alone and the queue keeps the rest.
    #[test]
    fn a_run_claims_the_next_job_with_its_outcome_until_the_replica_stops_claiming() {
        let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().unwrap();
        let store = SqliteDriver::store(":memory:").unwrap();
        let pool = pool(&rt, &store, Duration::from_secs(30));
        let ids: Vec<Uuid> = (0..3)
            .map(|_| {
                let j = job(SHORT);
                let id = j.id;
                rt.block_on(store.insert(j, Admission { queue_capacity: 8, per_client: 8 })).unwrap();
                id
            })
            .collect();
        let first = rt.block_on(store.claim("replica-a", Duration::from_secs(30), 3, Duration::from_secs(60))).unwrap().unwrap();
        assert_eq!(first.claim.job, ids[0]);

        let (ended, next) = pool.run(rt.handle(), first);
        assert_eq!(ended, Ended::Final(JobState::Succeeded));
        let next = next.expect("the second job, claimed with the first's outcome");
        assert_eq!((next.claim.job, next.attempt), (ids[1], 1));
        let second = rt.block_on(store.get(ids[1])).unwrap().unwrap().meta;
        assert_eq!((second.state, second.lease_owner.as_deref()), (JobState::Running, Some("replica-a")));
        assert!(rt.block_on(store.get(ids[0])).unwrap().unwrap().result_json.is_some());

        pool.stop_claiming.cancel();
        let (ended, after) = pool.run(rt.handle(), next);
        assert_eq!(ended, Ended::Final(JobState::Succeeded), "a claim taken before the stop still runs to its end");
        assert!(after.is_none(), "nothing claimed once the replica stops claiming");
        let third = rt.block_on(store.get(ids[2])).unwrap().unwrap().meta;
        assert_eq!((third.state, third.attempts), (JobState::Queued, 0));
        assert!(pool.registry().is_empty());
    }

    /// A driver whose every third transaction commits and then reports an error, as when a
    /// restart cuts the connection after COMMIT was sent: the caller never learns that it did.
    struct LosesAnswers {
        inner: Arc<SqliteDriver>,
        txs: AtomicUsize,
    }

    #[async_trait::async_trait]
    impl crate::service::repo::driver::Driver for LosesAnswers {
        fn name(&self) -> &'static str {
            "sqlite"
        }

        async fn run(&self, mode: crate::service::repo::driver::Mode, work: crate::service::repo::driver::Work) -> Result<(), StoreError> {
            self.inner.run(mode, work).await?;
            if mode == crate::service::repo::driver::Mode::Tx && self.txs.fetch_add(1, Ordering::SeqCst) % 3 == 1 {
                return Err(StoreError::Unavailable { store: "sqlite", detail: "the COMMIT's answer was lost".into() });
            }
            Ok(())
        }

        fn notices(&self) -> tokio::sync::broadcast::Receiver<Notice> {
            self.inner.notices()
        }

        fn exclusive(&self) -> bool {
            false
        }
    }

    /// Issue 30, finding 4: a claim whose commit's answer was lost was left to its lease and
    /// counted as a crash. With every third transaction's answer lost (claims, and outcomes with
    /// the next claim), a worker with `max_attempts` 1 still runs every job to `succeeded`, each
    /// with one counted start, long before any lease (30 s) could expire: the claims it could
    /// not be sure of are given back uncounted.
    #[test]
    fn a_claim_whose_commit_answer_was_lost_is_given_back_uncounted() {
        let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
        let inner = SqliteDriver::open(":memory:").unwrap();
        let store = Store::new(Arc::new(LosesAnswers { inner, txs: AtomicUsize::new(0) }));
        let ids = queue(&rt, &store, &[SHORT; 24]);
        let config = PoolConfig {
            workers: 1,
            lease: Duration::from_secs(30),
            ttl: Duration::from_secs(3600),
            max_attempts: 1,
            max_time_limit_s: 600.0,
            cores: 1,
        };
        let health = Arc::new(StoreHealth::default());
        let pool = rt.block_on(async { WorkerPool::start(store.clone(), "replica-a".into(), config, health, Arc::new(Metrics::default())) });
        for id in &ids {
            let m = wait_for(&rt, &store, *id, Duration::from_secs(20), "finished", |m| m.state.is_terminal());
            assert_eq!((m.state, m.attempts), (JobState::Succeeded, 1), "{m:?}");
        }
        pool.abort();
    }

    fn pool_of(rt: &tokio::runtime::Runtime, store: &Store, lease: Duration, workers: usize) -> Arc<WorkerPool> {
        let config = PoolConfig {
            workers,
            lease,
            ttl: Duration::from_secs(3600),
            max_attempts: 3,
            max_time_limit_s: 600.0,
            cores: 1,
        };
        let health = Arc::new(StoreHealth::default());
        rt.block_on(async { WorkerPool::start(store.clone(), "replica-a".into(), config, health, Arc::new(Metrics::default())) })
    }

    /// Insert jobs in this order (the claim order).
    fn queue(rt: &tokio::runtime::Runtime, store: &Store, scenarios: &[&str]) -> Vec<Uuid> {
        scenarios
            .iter()
            .map(|sc| {
                let j = job(sc);
                let id = j.id;
                rt.block_on(store.insert(j, Admission { queue_capacity: 64, per_client: 64 })).unwrap();
                id
            })
            .collect()
    }

    fn wait_for(rt: &tokio::runtime::Runtime, store: &Store, id: Uuid, within: Duration, what: &str, pred: impl Fn(&JobMeta) -> bool) -> JobMeta {
        let t = Instant::now();
        loop {
            let m = rt.block_on(store.get_meta(id)).unwrap().unwrap();
            if pred(&m) {
                return m;
            }
            assert!(t.elapsed() < within, "{what}: not within {within:?}; job is {m:?}");
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    fn states(rt: &tokio::runtime::Runtime, store: &Store, id: Uuid) -> Vec<String> {
        rt.block_on(store.events_after(id, 0, 1000))
            .unwrap()
            .iter()
            .filter(|e| e.kind == crate::service::repo::EventKind::State)
            .map(|e| serde_json::from_str::<serde_json::Value>(&e.data).unwrap()["state"].as_str().unwrap().to_string())
            .collect()
    }

    /// About 1.5 s on one core, its time limit.
    const MEDIUM: &str = r#"{"time": {"slots": 200}, "uav": {"tx_antennas": 32}, "channel": {"model": "rician"},
        "solver": {"algorithm": "ao", "max_iterations": 100000, "tolerance": 1e-12,
                   "upper_bound": false, "time_limit_s": 1.5}}"#;

    /// A worker whose solves are short claims its next job while the current one solves: job
    /// k + 1 is claimed (its `started_at`, the claim's database time) before job k is written
    /// (`finished_at`), which a claim made in the transaction of k's outcome never is. Every
    /// job still runs once, its events in order.
    #[test]
    fn short_jobs_are_claimed_ahead_while_the_one_before_solves() {
        let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
        let store = SqliteDriver::store(":memory:").unwrap();
        let ids = queue(&rt, &store, &[SHORT; 16]);
        let pool = pool_of(&rt, &store, Duration::from_secs(30), 1);
        let last = *ids.last().unwrap();
        wait_for(&rt, &store, last, Duration::from_secs(60), "the queue drains", |m| m.state.is_terminal());
        let metas: Vec<JobMeta> = ids.iter().map(|&id| rt.block_on(store.get_meta(id)).unwrap().unwrap()).collect();
        for (m, &id) in metas.iter().zip(&ids) {
            assert_eq!((m.state, m.attempts), (JobState::Succeeded, 1), "{m:?}");
            assert_eq!(states(&rt, &store, id), ["queued", "running", "succeeded"], "one run, in order");
        }
        let ahead = metas.windows(2).filter(|w| w[1].started_at.unwrap() < w[0].finished_at.unwrap()).count();
        assert!(ahead >= metas.len() / 2, "claimed before the one before was written: {ahead} of {}", metas.len() - 1);
        pool.shutdown(Duration::from_secs(5));
    }

    /// One worker draining (short, `middle`, short), once the third is claimed ahead while
    /// `middle` solves.
    fn holding_one_ahead(middle: &str) -> (tokio::runtime::Runtime, Store, Vec<Uuid>, Arc<WorkerPool>) {
        let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
        let store = SqliteDriver::store(":memory:").unwrap();
        let ids = queue(&rt, &store, &[SHORT, middle, SHORT]);
        let pool = pool_of(&rt, &store, Duration::from_secs(30), 1);
        wait_for(&rt, &store, ids[2], Duration::from_secs(10), "claimed ahead", |m| m.state == JobState::Running);
        (rt, store, ids, pool)
    }

    /// A job claimed ahead of a long one is given back to the queue once it has waited its
    /// longest, uncounted, and runs after the long one.
    #[test]
    fn a_job_claimed_ahead_is_given_back_uncounted_behind_a_long_one() {
        let (rt, store, ids, pool) = holding_one_ahead(MEDIUM);
        let back = wait_for(&rt, &store, ids[2], AHEAD_MAX_HOLD * 3, "given back", |m| m.state == JobState::Queued);
        assert_eq!(back.attempts, 0, "a hand-back does not count");
        assert_eq!(rt.block_on(store.get_meta(ids[1])).unwrap().unwrap().state, JobState::Running, "the long one still runs");
        let done = wait_for(&rt, &store, ids[2], Duration::from_secs(30), "run after the long one", |m| m.state.is_terminal());
        assert_eq!((done.state, done.attempts), (JobState::Succeeded, 1));
        assert_eq!(states(&rt, &store, ids[2]), ["queued", "running", "queued", "running", "succeeded"]);
        pool.shutdown(Duration::from_secs(5));
    }

    /// A `DELETE` of a job claimed ahead ends it `cancelled` when it is given back, without a run.
    #[test]
    fn a_job_claimed_ahead_and_cancelled_ends_cancelled_without_running() {
        let (rt, store, ids, pool) = holding_one_ahead(MEDIUM);
        let asked = rt.block_on(store.request_cancel(ids[2], Duration::from_secs(60))).unwrap().unwrap();
        assert!(matches!(asked, crate::service::repo::CancelOutcome::Requested(_)), "{asked:?}");
        let done = wait_for(&rt, &store, ids[2], AHEAD_MAX_HOLD * 3, "cancelled", |m| m.state.is_terminal());
        assert_eq!(done.state, JobState::Cancelled);
        assert!(rt.block_on(store.get(ids[2])).unwrap().unwrap().result_json.is_none(), "it never ran");
        pool.shutdown(Duration::from_secs(5));
    }

    /// At shutdown, a job claimed ahead goes back to the queue uncounted, as the run it waited
    /// behind does.
    #[test]
    fn a_shutdown_gives_a_job_claimed_ahead_back_uncounted() {
        let (rt, store, ids, pool) = holding_one_ahead(LONG);
        pool.shutdown(Duration::ZERO);
        for &id in &ids[1..] {
            let m = rt.block_on(store.get_meta(id)).unwrap().unwrap();
            assert_eq!((m.state, m.attempts, m.lease_owner.as_deref()), (JobState::Queued, 0, None), "{m:?}");
        }
        assert!(pool.registry().is_empty());
    }

    /// Regression (CI, stop 13): a worker that claimed a job just before the grace ran out but
    /// registered it just after was not preempted, and shutdown waited for the whole solve.
    /// Here the claim lands after the preemption: the job must not run, and goes back to the
    /// queue; a hand-back is not a crash, so its start does not count.
    #[test]
    fn a_job_registered_after_the_preemption_goes_straight_back_to_the_queue() {
        let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().unwrap();
        let store = SqliteDriver::store(":memory:").unwrap();
        let pool = pool(&rt, &store, Duration::from_secs(30));
        let j = job(LONG);
        let id = j.id;
        rt.block_on(store.insert(j, Admission { queue_capacity: 8, per_client: 8 })).unwrap();
        let claimed = rt.block_on(store.claim("replica-a", Duration::from_secs(30), 3, Duration::from_secs(60))).unwrap().unwrap();

        pool.preempt_all();
        let t = Instant::now();
        let (ended, next) = pool.run(rt.handle(), claimed);
        assert_eq!(ended, Ended::Released);
        assert!(next.is_none(), "nothing claimed after a hand-back");
        assert!(t.elapsed() < Duration::from_secs(2), "it ran: {:?}", t.elapsed());

        let job = rt.block_on(store.get(id)).unwrap().unwrap();
        assert_eq!(job.meta.state, JobState::Queued, "back in the queue, not run");
        assert_eq!(job.meta.attempts, 0, "a graceful hand-back does not count as an attempt");
        assert!(job.result_json.is_none());
        assert!(pool.registry().is_empty());
    }

    /// Defects 2 and 6 (issue 16): the same replica re-claimed a job that was reaped from under
    /// a run it still ran; both runs passed the owner check (the owner was the process), and
    /// the stale one wrote progress and the result. Now every write names the claim: the stale
    /// run writes nothing, and says so (it used to log `job finished state="cancelled"`).
    #[test]
    fn a_run_whose_claim_was_reaped_writes_nothing_and_says_so() {
        let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().unwrap();
        let store = SqliteDriver::store(":memory:").unwrap();
        // A lease shorter than the solve, and no heartbeat before it expires.
        let lease = Duration::from_millis(300);
        let pool = pool(&rt, &store, lease);
        let j = job(LONG);
        let id = j.id;
        rt.block_on(store.insert(j, Admission { queue_capacity: 8, per_client: 8 })).unwrap();
        let claimed = rt.block_on(store.claim("replica-a", lease, 3, Duration::from_secs(60))).unwrap().unwrap();
        // The job is reaped (as another replica would once the lease looked expired) and claimed
        // again by this same replica, while the first run still solves.
        let s = store.clone();
        let thief = rt.spawn(async move {
            tokio::time::sleep(Duration::from_millis(600)).await;
            let reaped = s.reap(3, Duration::from_secs(60), true).await.unwrap();
            assert_eq!(reaped.requeued, vec![id]);
            s.claim("replica-a", Duration::from_secs(60), 3, Duration::from_secs(60)).await.unwrap().unwrap()
        });
        let t = Instant::now();
        let (ended, next) = pool.run(rt.handle(), claimed);
        assert_eq!(ended, Ended::Lost, "the stale run wrote nothing");
        assert!(next.is_none(), "the only job is the second run's");
        assert!(t.elapsed() < Duration::from_secs(2), "it stopped once it saw its claim gone: {:?}", t.elapsed());
        let second = rt.block_on(thief).unwrap();
        let full = rt.block_on(store.get(id)).unwrap().unwrap();
        assert_eq!(full.meta.state, JobState::Running, "still the second run's");
        assert_eq!(full.meta.lease_owner.as_deref(), Some("replica-a"), "the same replica holds it again");
        assert_eq!(full.meta.attempts, 2, "the reaped start counts");
        assert!(full.result_json.is_none(), "no result from the stale run");
        let events = rt.block_on(store.events_after(id, 0, 1000)).unwrap();
        let after_second_start = events.iter().rposition(|e| e.data.contains("running")).unwrap();
        assert_eq!(after_second_start, events.len() - 1, "nothing after the second start: {events:?}");
        assert_eq!(rt.block_on(store.heartbeat(second.claim, lease)).unwrap(), Owned::Yes { cancel_requested: false });
    }
}

