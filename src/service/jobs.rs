//! Jobs and this replica's worker pool.
//!
//! The database is the queue ([`super::repo`]). A replica runs `workers` dedicated OS threads
//! (the async runtime never runs a solve); each one claims a job under a lease, solves it, and
//! writes the outcome with its owner name, so a job whose lease went to another replica is never
//! finished twice. What this replica runs right now is in its [`Registry`]: the cancel flags that
//! a `DELETE` on any replica reaches (a [`super::repo::Notice::Cancel`], or the next heartbeat)
//! and the shutdown path uses.
//!
//! Per running job a companion task on the runtime renews the lease every
//! `lease / 3`, writes the buffered progress every [`PROGRESS_FLUSH_INTERVAL`] (one `progress`
//! event per solver iteration), and raises the cancel flag when the row says so or the lease is
//! lost. On shutdown the pool stops claiming, gives running jobs the grace period, then stops
//! them cooperatively and gives them back to the queue ([`super::repo::Repository::release`]):
//! only a user's `DELETE` makes `cancelled`.

use std::collections::HashMap;
use std::panic::AssertUnwindSafe;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use serde_json::value::RawValue;
use time::OffsetDateTime;
use tokio::runtime::Handle;
use tokio::sync::Notify;
use tokio_util::sync::CancellationToken;
use utoipa::ToSchema;
use uuid::Uuid;

use crate::model::Scenario;
use crate::solver::{self, Control, IterationRecord, ReportOptions, SolveResult, Status};

use super::repo::{Claimed, Finish, JobFull, JobMeta, Owned, Repository, StoreError};
use super::telemetry::Metrics;

/// Progress of a running job is written to the store at most this often (and always before
/// its final state), batching one event per iteration into one transaction.
pub const PROGRESS_FLUSH_INTERVAL: Duration = Duration::from_millis(200);

/// How long an idle worker waits for a [`super::repo::Notice::Queued`] before it looks at the
/// queue again anyway (a missed notice costs at most this much latency).
const IDLE_POLL: Duration = Duration::from_millis(500);

/// Lifecycle of a job.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum JobState {
    /// Waiting for a worker (on any replica).
    Queued,
    /// A worker is solving it.
    Running,
    /// The solver returned (its `status` may still be `infeasible`, `time_limit`, ...).
    Succeeded,
    /// The solver crashed, or the job was abandoned after `--max-attempts` starts; see `error`.
    Failed,
    /// Cancelled by `DELETE`; a running job keeps its best-so-far result.
    Cancelled,
}

impl JobState {
    pub const ALL: [JobState; 5] =
        [JobState::Queued, JobState::Running, JobState::Succeeded, JobState::Failed, JobState::Cancelled];

    pub fn as_str(self) -> &'static str {
        match self {
            JobState::Queued => "queued",
            JobState::Running => "running",
            JobState::Succeeded => "succeeded",
            JobState::Failed => "failed",
            JobState::Cancelled => "cancelled",
        }
    }

    pub fn parse(s: &str) -> Option<JobState> {
        JobState::ALL.into_iter().find(|st| st.as_str() == s)
    }

    pub fn is_terminal(self) -> bool {
        matches!(self, JobState::Succeeded | JobState::Failed | JobState::Cancelled)
    }
}

/// Latest outer iteration of a running (or finished) job.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Progress {
    /// Outer iteration, 0 = the initial point.
    #[schema(example = 12)]
    pub iteration: usize,
    /// Average secrecy rate after this iteration, bps/Hz.
    #[schema(example = 16.44)]
    pub objective_bps_hz: f64,
    /// Time since the solve started, ms.
    #[schema(example = 118.5)]
    pub elapsed_ms: f64,
}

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
    #[schema(value_type = Option<String>, format = DateTime)]
    pub started_at: Option<OffsetDateTime>,
    /// When it reached a terminal state (RFC 3339); null before.
    #[serde(with = "time::serde::rfc3339::option")]
    #[schema(value_type = Option<String>, format = DateTime)]
    pub finished_at: Option<OffsetDateTime>,
    /// Latest solver iteration; null before the first one.
    pub progress: Option<Progress>,
    /// How many times a worker has started this job: 1 normally; a job whose replica died or
    /// shut down mid-run is run again from scratch and counts one more.
    #[serde(default)]
    #[schema(example = 1)]
    pub attempts: u32,
    /// When a finished job is deleted by retention (`finished_at` + `--result-ttl`, default
    /// 7 days; the oldest finished jobs may go earlier when more than `--max-stored-jobs`
    /// exist). Null while unfinished.
    #[serde(default, with = "time::serde::rfc3339::option")]
    #[schema(value_type = Option<String>, format = DateTime)]
    pub expires_at: Option<OffsetDateTime>,
    /// A cancel was requested (`DELETE`) and the job has not stopped yet.
    #[serde(default)]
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
    /// Why the job failed (state `failed` only).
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

/// A job running on this replica.
#[derive(Debug)]
pub struct RunningJob {
    pub id: Uuid,
    /// The solver's cancel flag (checked every outer iteration).
    pub cancel: Arc<AtomicBool>,
    /// Set with `cancel` at shutdown: give the job back to the queue instead of ending it.
    pub preempted: AtomicBool,
    /// Set when the lease went to another replica: write nothing more.
    pub lost: AtomicBool,
    /// Iterations not yet written.
    pending: Mutex<Vec<Progress>>,
    latest: Mutex<Option<Progress>>,
}

impl RunningJob {
    fn new(id: Uuid) -> Arc<RunningJob> {
        Arc::new(RunningJob {
            id,
            cancel: Arc::new(AtomicBool::new(false)),
            preempted: AtomicBool::new(false),
            lost: AtomicBool::new(false),
            pending: Mutex::new(Vec::new()),
            latest: Mutex::new(None),
        })
    }

    fn push(&self, p: Progress) {
        lock(&self.pending).push(p);
        *lock(&self.latest) = Some(p);
    }

    fn take_pending(&self) -> Vec<Progress> {
        std::mem::take(&mut *lock(&self.pending))
    }

    fn latest(&self) -> Option<Progress> {
        *lock(&self.latest)
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// The jobs running on this replica, by id.
#[derive(Debug, Default)]
pub struct Registry {
    jobs: Mutex<HashMap<Uuid, Arc<RunningJob>>>,
}

impl Registry {
    pub fn get(&self, id: Uuid) -> Option<Arc<RunningJob>> {
        lock(&self.jobs).get(&id).cloned()
    }

    pub fn all(&self) -> Vec<Arc<RunningJob>> {
        lock(&self.jobs).values().cloned().collect()
    }

    pub fn len(&self) -> usize {
        lock(&self.jobs).len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Raise the cancel flag of a job running here (a `DELETE` seen through a notice).
    pub fn cancel(&self, id: Uuid) -> bool {
        match self.get(id) {
            Some(j) => {
                j.cancel.store(true, Ordering::Relaxed);
                true
            }
            None => false,
        }
    }

    fn insert(&self, job: Arc<RunningJob>) {
        lock(&self.jobs).insert(job.id, job);
    }

    fn remove(&self, id: Uuid) {
        lock(&self.jobs).remove(&id);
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
    /// Longest time limit of any solve, s (server limit).
    pub max_time_limit_s: f64,
    /// Cores of this machine (solves may use the idle ones).
    pub cores: usize,
}

/// This replica's worker threads.
pub struct WorkerPool {
    repo: Arc<dyn Repository>,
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
    handles: Mutex<Vec<JoinHandle<()>>>,
}

impl std::fmt::Debug for WorkerPool {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WorkerPool").field("owner", &self.owner).field("workers", &self.config.workers).finish_non_exhaustive()
    }
}

impl WorkerPool {
    /// Start `config.workers` threads claiming from `repo` as `owner` (0 workers: an API-only
    /// replica). Must be called inside a tokio runtime.
    pub fn start(
        repo: Arc<dyn Repository>,
        owner: String,
        config: PoolConfig,
        health: Arc<StoreHealth>,
        metrics: Arc<Metrics>,
    ) -> Arc<WorkerPool> {
        let pool = Arc::new(WorkerPool {
            repo,
            owner,
            config,
            registry: Arc::new(Registry::default()),
            health,
            metrics,
            wake: Arc::new(Notify::new()),
            stop_claiming: CancellationToken::new(),
            preempting: AtomicBool::new(false),
            alive: Arc::new(AtomicUsize::new(0)),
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

    /// Wake idle workers (a job was queued somewhere).
    pub fn wake(&self) {
        self.wake.notify_waiters();
    }

    pub fn is_stopping(&self) -> bool {
        self.stop_claiming.is_cancelled()
    }

    fn worker_loop(self: &Arc<Self>, rt: &Handle) {
        let mut backoff = Duration::from_millis(50);
        while !self.stop_claiming.is_cancelled() {
            let claimed = rt.block_on(self.repo.claim(&self.owner, self.config.lease));
            self.health.record(&claimed);
            match claimed {
                Ok(Some(job)) => {
                    backoff = Duration::from_millis(50);
                    self.run(rt, job);
                }
                Ok(None) => {
                    let wake = self.wake.clone();
                    let stop = self.stop_claiming.clone();
                    rt.block_on(async move {
                        tokio::select! {
                            _ = wake.notified() => {}
                            _ = tokio::time::sleep(IDLE_POLL) => {}
                            _ = stop.cancelled() => {}
                        }
                    });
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

    /// Solve one claimed job on this thread and record its outcome.
    fn run(self: &Arc<Self>, rt: &Handle, claimed: Claimed) {
        let span = tracing::info_span!("job", job_id = %claimed.id, request_id = claimed.request_id.as_deref().unwrap_or("-"));
        let _enter = span.enter();
        let running = RunningJob::new(claimed.id);
        if claimed.cancel_requested {
            running.cancel.store(true, Ordering::Relaxed);
        }
        self.registry.insert(running.clone());
        // A claim that completed after the grace ran out: shutdown has already preempted the
        // registered jobs and may not see this one (registering, then reading the flag, pairs
        // with shutdown's raising it, then reading the registry).
        if self.preempting.load(Ordering::SeqCst) {
            preempt(&running);
        }
        self.metrics.job_started();

        // Renew the lease, flush progress and watch for cancels while the solve runs.
        let companion_stop = CancellationToken::new();
        let companion = rt.spawn(companion(
            self.repo.clone(),
            self.owner.clone(),
            running.clone(),
            self.config.lease,
            self.health.clone(),
            companion_stop.clone(),
        ));

        let started = Instant::now();
        let outcome: Result<SolveResult, String> = match serde_json::from_str::<Scenario>(&claimed.scenario_json) {
            Err(e) => Err(format!("the stored scenario does not decode: {e}")),
            Ok(scenario) => {
                let mut limit_s = scenario.solver.time_limit_s.min(self.config.max_time_limit_s);
                if let Some(deadline) = claimed.deadline {
                    let left = (deadline - OffsetDateTime::now_utc()).as_seconds_f64();
                    limit_s = limit_s.min(left.max(0.0));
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
                let threads = self.config.cores.saturating_sub(self.registry.len().saturating_sub(1)).max(1);
                let control = Control::with_cancel(limit_s, running.cancel.clone()).with_threads(threads);
                std::panic::catch_unwind(AssertUnwindSafe(|| {
                    let mut observer = |r: &IterationRecord| running.push(Progress::from(r));
                    solver::solve(&scenario, &control, &mut observer, ReportOptions::default())
                }))
                .map_err(|panic| {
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

        let preempted = running.preempted.load(Ordering::SeqCst);
        let finish = match &outcome {
            // Stopped by shutdown, not by the user: back to the queue, to run again.
            Ok(r) if preempted && r.status == Status::Cancelled => None,
            Ok(r) => Some(Finish {
                state: if r.status == Status::Cancelled || running.cancel.load(Ordering::SeqCst) {
                    JobState::Cancelled
                } else {
                    JobState::Succeeded
                },
                result_json: Some(serde_json::to_string(r).unwrap_or_else(|_| "null".into())),
                error: None,
                progress: running.latest(),
                ttl: self.config.ttl,
            }),
            Err(msg) => Some(Finish {
                state: JobState::Failed,
                result_json: None,
                error: Some(msg.clone()),
                progress: running.latest(),
                ttl: self.config.ttl,
            }),
        };
        let state_name = finish.as_ref().map(|f| f.state.as_str()).unwrap_or("queued");
        self.record_outcome(rt, &running, finish);
        self.registry.remove(running.id);
        tracing::info!(
            state = state_name,
            status = %outcome.as_ref().map(|r| format!("{:?}", r.status)).unwrap_or_else(|_| "error".into()),
            elapsed_s,
            "job finished"
        );
    }

    /// Write the outcome; retry while the store cannot write (the row keeps its last visible
    /// state meanwhile), until the lease is lost or the store answers.
    fn record_outcome(&self, rt: &Handle, running: &Arc<RunningJob>, finish: Option<Finish>) {
        let mut backoff = Duration::from_millis(50);
        // At shutdown keep trying only briefly: an outcome that cannot be written is not lost,
        // the lease expires and the job runs again.
        let mut stopping_since: Option<Instant> = None;
        loop {
            if running.lost.load(Ordering::SeqCst) {
                tracing::warn!("lease lost; another replica runs this job, dropping this outcome");
                return;
            }
            let r = rt.block_on(async {
                let pending = running.take_pending();
                if !pending.is_empty() {
                    if let Err(e) = self.repo.progress(running.id, &self.owner, &pending).await {
                        // Put them back so a retry writes them.
                        let mut p = lock(&running.pending);
                        let mut all = pending;
                        all.append(&mut p);
                        *p = all;
                        return Err(e);
                    }
                }
                match &finish {
                    Some(f) => self.repo.finish(running.id, &self.owner, f.clone()).await,
                    None => self.repo.release(running.id, &self.owner, running.latest()).await,
                }
            });
            self.health.record(&r);
            match r {
                Ok(Owned::Yes { .. }) => return,
                Ok(Owned::Lost) => {
                    tracing::warn!("lease lost before the outcome was written; another replica runs this job");
                    return;
                }
                Err(e) => {
                    if self.stop_claiming.is_cancelled()
                        && stopping_since.get_or_insert_with(Instant::now).elapsed() > Duration::from_secs(2)
                    {
                        tracing::error!(error = %e, "giving up writing the outcome at shutdown; the lease will expire and the job run again");
                        return;
                    }
                    tracing::warn!(error = %e, "cannot write the job's outcome; retrying");
                    std::thread::sleep(backoff);
                    backoff = (backoff * 2).min(Duration::from_secs(2));
                }
            }
        }
    }

    /// Stop claiming; give the workers `grace` to finish what they run, then stop their jobs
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
        for job in still {
            preempt(&job);
        }
    }
}

/// Stop a running job for this replica's sake, not its user's: it goes back to the queue.
fn preempt(job: &RunningJob) {
    job.preempted.store(true, Ordering::SeqCst);
    job.cancel.store(true, Ordering::SeqCst);
}

/// The companion of a running job: lease, progress, cancel.
async fn companion(
    repo: Arc<dyn Repository>,
    owner: String,
    job: Arc<RunningJob>,
    lease: Duration,
    health: Arc<StoreHealth>,
    stop: CancellationToken,
) {
    let beat = (lease / 3).max(Duration::from_millis(50));
    let mut next_beat = tokio::time::Instant::now() + beat;
    let mut flush = tokio::time::interval(PROGRESS_FLUSH_INTERVAL);
    flush.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tokio::select! {
            _ = stop.cancelled() => return,
            _ = flush.tick() => {
                let pending = job.take_pending();
                if pending.is_empty() {
                    continue;
                }
                let r = repo.progress(job.id, &owner, &pending).await;
                health.record(&r);
                match r {
                    Ok(owned) => apply(&job, owned),
                    Err(e) => {
                        tracing::debug!(error = %e, "progress not written; keeping it for the next try");
                        let mut p = lock(&job.pending);
                        let mut all = pending;
                        all.append(&mut p);
                        *p = all;
                    }
                }
            }
            _ = tokio::time::sleep_until(next_beat) => {
                next_beat = tokio::time::Instant::now() + beat;
                let r = repo.heartbeat(job.id, &owner, lease).await;
                health.record(&r);
                match r {
                    Ok(owned) => apply(&job, owned),
                    Err(e) => tracing::warn!(error = %e, "lease not renewed"),
                }
            }
        }
    }
}

fn apply(job: &RunningJob, owned: Owned) {
    match owned {
        Owned::Yes { cancel_requested: true } => job.cancel.store(true, Ordering::Relaxed),
        Owned::Yes { .. } => {}
        Owned::Lost => {
            job.lost.store(true, Ordering::SeqCst);
            job.cancel.store(true, Ordering::SeqCst);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::repo::sqlite::SqliteRepo;
    use crate::service::repo::{Admission, NewJob, Priority};

    /// Regression (CI, stop 13): a worker that claimed a job just before the grace ran out but
    /// registered it just after was not preempted, and shutdown waited for the whole solve.
    /// Here the claim lands after the preemption: the job must not run, and goes back to the
    /// queue with its start counted.
    #[test]
    fn a_job_registered_after_the_preemption_goes_straight_back_to_the_queue() {
        let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().unwrap();
        let repo: Arc<dyn Repository> = SqliteRepo::open(":memory:").unwrap();
        let config = PoolConfig {
            workers: 0,
            lease: Duration::from_secs(30),
            ttl: Duration::from_secs(3600),
            max_time_limit_s: 600.0,
            cores: 1,
        };
        let health = Arc::new(StoreHealth::default());
        let pool = rt.block_on(async {
            WorkerPool::start(repo.clone(), "replica-a".into(), config, health, Arc::new(Metrics::default()))
        });
        // Long enough that running it instead of preempting it fails the state check below.
        let scenario = crate::model::parse_scenario(
            r#"{"time": {"slots": 200}, "uav": {"tx_antennas": 32}, "channel": {"model": "rician"},
                "solver": {"algorithm": "ao", "max_iterations": 100000, "tolerance": 1e-12,
                           "upper_bound": false, "time_limit_s": 3}}"#,
        )
        .unwrap();
        let id = Uuid::new_v4();
        let job = NewJob {
            id,
            scenario_json: serde_json::to_string(&scenario).unwrap(),
            created_at: OffsetDateTime::now_utc(),
            priority: Priority::Normal,
            request_id: None,
            client: None,
            idempotency: None,
            sweep: None,
            deadline: None,
        };
        rt.block_on(repo.insert(job, Admission { queue_capacity: 8, per_client: 8 })).unwrap();
        let claimed = rt.block_on(repo.claim("replica-a", Duration::from_secs(30))).unwrap().unwrap();

        pool.preempt_all();
        pool.run(rt.handle(), claimed);

        let job = rt.block_on(repo.get(id)).unwrap().unwrap();
        assert_eq!(job.meta.state, JobState::Queued, "back in the queue, not run");
        assert_eq!(job.meta.attempts, 1, "its start is counted");
        assert!(job.result_json.is_none());
        assert!(pool.registry().is_empty());
    }
}
