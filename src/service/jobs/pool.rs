//! The worker threads of this replica and a run from its claim to its outcome: claim, solve
//! on the worker's own thread (the lease companion beside it, `lease.rs`), write the
//! outcome with the next claim; shutdown, preemption and hand-backs of uncertain claims.

use std::panic::AssertUnwindSafe;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use tokio::runtime::Handle;
use tokio::sync::Notify;
use tokio_util::sync::CancellationToken;
use tracing::Instrument;
use uuid::Uuid;

use crate::model::Scenario;
use crate::solver::{self, Control, IterationRecord, ReportOptions, SolveResult};

use super::super::repo::{Claimed, Ended, NextClaim, Notice, Progress, RunEnd, StopReason, Store, StoreError};
use super::super::telemetry::Metrics;
use super::health::StoreHealth;
use super::lease::companion;
use super::lock;
use super::pipeline::{Ahead, AHEAD_MAX_SOLVE};
use super::registry::{Registry, RunningJob};

/// How long an idle worker waits for a [`Notice::Queued`] before it looks at the queue again
/// anyway (a missed notice costs at most this much latency; a LISTEN reconnect sends
/// [`Notice::Resync`], which wakes it at once).
const IDLE_POLL: Duration = Duration::from_secs(1);

/// How long past a job's deadline its solver may run before the run is stopped (the solver
/// stops itself at the deadline; this catches an iteration that overran it).
const DEADLINE_SLACK: Duration = Duration::from_secs(1);

impl From<&IterationRecord> for Progress {
    fn from(r: &IterationRecord) -> Self {
        Progress { iteration: r.iteration, objective_bps_hz: r.objective_bps_hz, elapsed_ms: r.elapsed_ms }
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
    pub(super) stop_claiming: CancellationToken,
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
                        ahead = Some(self.ahead(rt, None));
                    }
                    let solved = self.solve(rt, job);
                    last_solve = Some(solved.elapsed);
                    // One write in flight per worker: the previous one first; it brings the next job.
                    next = ahead.take().and_then(|a| a.take(rt));
                    if next.is_some() {
                        let claim_more = solved.elapsed <= AHEAD_MAX_SOLVE && self.may_claim_ahead();
                        ahead = Some(self.ahead(rt, Some((solved, claim_more))));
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

    /// Start the write that brings the next job beside the solve ([`Ahead`]). `ending`: the run
    /// to conclude and whether to claim with it; None: claim only.
    fn ahead(self: &Arc<Self>, rt: &Handle, ending: Option<(Solved, bool)>) -> Ahead {
        let p = self.clone();
        let write = async move {
            match ending {
                Some((solved, claim_more)) => p.clone().conclude(solved, claim_more).await.1,
                None => p.claim().await.ok().flatten(),
            }
        };
        let p = self.clone();
        Ahead::start(rt, self.config.lease, write, move |job| async move { p.give_back_unwanted(job).await })
    }

    /// A job claimed ahead waited its longest behind a long solve: back to the queue, uncounted.
    async fn give_back_unwanted(&self, job: Claimed) {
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
    }

    /// Solve one claimed job on this thread and end its run: what was written, and the next
    /// job, claimed in the same transaction unless this replica stops claiming.
    #[cfg(test)]
    pub(super) fn run(self: &Arc<Self>, rt: &Handle, claimed: Claimed) -> (Ended, Option<Claimed>) {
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

    pub(super) fn preempt_all(&self) {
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
