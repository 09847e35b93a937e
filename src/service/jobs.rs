//! Jobs and the worker pool.
//!
//! A [`Job`] owns its scenario, its cancel flag, its mutable state behind a mutex, a bounded
//! in-memory event log (for SSE and `Last-Event-ID` resume) and two `watch` channels that wake
//! long-polls (state changes) and event streams (any new event). Jobs run on `workers`
//! dedicated OS threads fed from a bounded FIFO ([`WorkQueue`]); the async runtime never runs a
//! solve.

use std::collections::VecDeque;
use std::panic::AssertUnwindSafe;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex, OnceLock, Weak};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use time::OffsetDateTime;
use tokio::sync::watch;
use utoipa::ToSchema;
use uuid::Uuid;

use crate::model::Scenario;
use crate::solver::{self, Control, IterationRecord, ReportOptions, SolveResult, Status};

use super::telemetry::Metrics;

/// Events kept per job for SSE replay; older ones are dropped first.
pub const EVENT_LOG_CAPACITY: usize = 2048;

/// Progress of a running job is written to the store at most this often (plus always the final
/// progress with the terminal state), to bound write amplification.
pub const PROGRESS_PERSIST_INTERVAL: Duration = Duration::from_millis(250);

/// Lifecycle of a job.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum JobState {
    /// Waiting in the queue for a worker.
    Queued,
    /// A worker is solving it.
    Running,
    /// The solver returned (its `status` may still be `infeasible`, `time_limit`, ...).
    Succeeded,
    /// The solver crashed; see `error`.
    Failed,
    /// Cancelled by `DELETE` or at shutdown; a running job keeps its best-so-far result.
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
    pub iteration: usize,
    /// Average secrecy rate after this iteration, bps/Hz.
    pub objective_bps_hz: f64,
    /// Time since the solve started, ms.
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
    /// When a worker started it (RFC 3339); null while queued.
    #[serde(with = "time::serde::rfc3339::option")]
    #[schema(value_type = Option<String>, format = DateTime)]
    pub started_at: Option<OffsetDateTime>,
    /// When it reached a terminal state (RFC 3339); null before.
    #[serde(with = "time::serde::rfc3339::option")]
    #[schema(value_type = Option<String>, format = DateTime)]
    pub finished_at: Option<OffsetDateTime>,
    /// Latest solver iteration; null before the first one.
    pub progress: Option<Progress>,
    /// How many times a worker has started this job: 1 normally; a job that was running when
    /// the server died is re-run from scratch after the restart and counts one more.
    #[serde(default)]
    pub attempts: u32,
    /// When a finished job is deleted by the retention sweep (`finished_at` + `--result-ttl`,
    /// default 7 days; the oldest finished jobs may also go earlier when more than
    /// `--max-stored-jobs` exist, default 10000). Null while the job is unfinished or when the
    /// store has no retention.
    #[serde(default, with = "time::serde::rfc3339::option")]
    #[schema(value_type = Option<String>, format = DateTime)]
    pub expires_at: Option<OffsetDateTime>,
    /// The expanded scenario as the server runs it (after server limits, e.g. the clamped
    /// `solver.time_limit_s`); omitted in list items.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scenario: Option<Scenario>,
    /// Why the job failed (state `failed` only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// The solver's result once it exists (omitted in list items). A cancelled job keeps its
    /// best-so-far result.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub result: Option<SolveResult>,
}

/// Kind of a server-sent event.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EventKind {
    /// One per solver iteration; data is a [`Progress`].
    Progress,
    /// One per state change; data `{"state": ..., "at": ...}`.
    State,
    /// The last event of a stream; data `{"state": <terminal state>}`.
    Done,
}

impl EventKind {
    pub fn as_str(self) -> &'static str {
        match self {
            EventKind::Progress => "progress",
            EventKind::State => "state",
            EventKind::Done => "done",
        }
    }
}

/// One entry of a job's event log; ids start at 1 and increase by one.
#[derive(Debug, Clone)]
pub struct JobEvent {
    pub id: u64,
    pub kind: EventKind,
    pub data: String,
}

#[derive(Debug)]
struct JobInner {
    state: JobState,
    created_at: OffsetDateTime,
    started_at: Option<OffsetDateTime>,
    finished_at: Option<OffsetDateTime>,
    progress: Option<Progress>,
    error: Option<String>,
    result: Option<Arc<SolveResult>>,
    events: VecDeque<JobEvent>,
    next_event_id: u64,
    attempts: u32,
    /// When progress was last written to the store.
    last_persist: Option<Instant>,
}

/// A snapshot of a job's mutable state, handed to its [`JobSink`] on every state change and
/// (throttled) on progress.
#[derive(Debug)]
pub struct JobSnapshot<'a> {
    pub id: Uuid,
    pub state: JobState,
    pub started_at: Option<OffsetDateTime>,
    pub finished_at: Option<OffsetDateTime>,
    pub progress: Option<Progress>,
    pub error: Option<&'a str>,
    pub result: Option<&'a SolveResult>,
    pub attempts: u32,
    /// True when only `progress` changed since the last write.
    pub progress_only: bool,
}

/// Where a job's changes are written (the durable store). Called with the job's lock held and
/// before anyone waiting on the job is woken, so a woken reader finds the store up to date;
/// implementations must not call back into the job.
pub trait JobSink: Send + Sync {
    fn persist(&self, snapshot: &JobSnapshot<'_>);
}

/// The sink a job writes to, and the retention of its result.
struct Attachment {
    sink: Weak<dyn JobSink>,
    ttl: Option<Duration>,
}

impl std::fmt::Debug for Attachment {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Attachment").field("ttl", &self.ttl).finish_non_exhaustive()
    }
}

/// Everything needed to rebuild a job from storage.
#[derive(Debug, Clone)]
pub struct StoredJob {
    pub id: Uuid,
    pub scenario: Scenario,
    pub request_id: Option<String>,
    pub state: JobState,
    pub created_at: OffsetDateTime,
    pub started_at: Option<OffsetDateTime>,
    pub finished_at: Option<OffsetDateTime>,
    pub progress: Option<Progress>,
    pub error: Option<String>,
    pub result: Option<SolveResult>,
    pub attempts: u32,
}

/// A submitted scenario and everything known about its solve.
#[derive(Debug)]
pub struct Job {
    pub id: Uuid,
    pub scenario: Scenario,
    pub cancel: Arc<AtomicBool>,
    /// `x-request-id` of the request that submitted it, for log correlation.
    pub request_id: Option<String>,
    inner: Mutex<JobInner>,
    state_tx: watch::Sender<JobState>,
    events_tx: watch::Sender<u64>,
    attachment: OnceLock<Attachment>,
    /// A wall-clock deadline (synchronous solves): the solver's time limit is cut to the time
    /// left when a worker starts the job, so a solve that waited in the queue still answers in
    /// time with its best-so-far result (`status: time_limit`).
    deadline: OnceLock<Instant>,
}

impl Job {
    pub fn new(scenario: Scenario) -> Arc<Job> {
        Job::with_request_id(scenario, None)
    }

    pub fn with_request_id(scenario: Scenario, request_id: Option<String>) -> Arc<Job> {
        let now = OffsetDateTime::now_utc();
        let (state_tx, _) = watch::channel(JobState::Queued);
        let (events_tx, _) = watch::channel(0);
        let job = Job {
            id: Uuid::new_v4(),
            scenario,
            cancel: Arc::new(AtomicBool::new(false)),
            request_id,
            inner: Mutex::new(JobInner {
                state: JobState::Queued,
                created_at: now,
                started_at: None,
                finished_at: None,
                progress: None,
                error: None,
                result: None,
                events: VecDeque::new(),
                next_event_id: 1,
                attempts: 0,
                last_persist: None,
            }),
            state_tx,
            events_tx,
            attachment: OnceLock::new(),
            deadline: OnceLock::new(),
        };
        {
            let mut inner = job.lock();
            push_event(&mut inner, EventKind::State, state_data(JobState::Queued, now));
        }
        Arc::new(job)
    }

    /// Rebuild a job from storage. Its event log is synthesised: a queued job has its `queued`
    /// state event; a finished one its final state event and `done`.
    pub fn restore(stored: StoredJob) -> Arc<Job> {
        let (state_tx, _) = watch::channel(stored.state);
        let (events_tx, _) = watch::channel(0);
        let job = Job {
            id: stored.id,
            scenario: stored.scenario,
            cancel: Arc::new(AtomicBool::new(false)),
            request_id: stored.request_id,
            inner: Mutex::new(JobInner {
                state: stored.state,
                created_at: stored.created_at,
                started_at: stored.started_at,
                finished_at: stored.finished_at,
                progress: stored.progress,
                error: stored.error,
                result: stored.result.map(Arc::new),
                events: VecDeque::new(),
                next_event_id: 1,
                attempts: stored.attempts,
                last_persist: None,
            }),
            state_tx,
            events_tx,
            attachment: OnceLock::new(),
            deadline: OnceLock::new(),
        };
        {
            let mut inner = job.lock();
            let at = match stored.state {
                JobState::Queued => inner.created_at,
                JobState::Running => inner.started_at.unwrap_or(inner.created_at),
                _ => inner.finished_at.unwrap_or(inner.created_at),
            };
            push_event(&mut inner, EventKind::State, state_data(stored.state, at));
            if stored.state.is_terminal() {
                push_event(
                    &mut inner,
                    EventKind::Done,
                    serde_json::json!({ "state": stored.state.as_str() }).to_string(),
                );
            }
            let id = inner.next_event_id;
            job.events_tx.send_replace(id);
        }
        Arc::new(job)
    }

    /// Write every later change of this job to `sink`; `ttl` is the retention of its result
    /// (shown as `expires_at`). Only the first call has an effect.
    pub fn attach(&self, sink: Weak<dyn JobSink>, ttl: Option<Duration>) {
        let _ = self.attachment.set(Attachment { sink, ttl });
    }

    fn persist(&self, inner: &JobInner, progress_only: bool) {
        let Some(att) = self.attachment.get() else { return };
        let Some(sink) = att.sink.upgrade() else { return };
        sink.persist(&JobSnapshot {
            id: self.id,
            state: inner.state,
            started_at: inner.started_at,
            finished_at: inner.finished_at,
            progress: inner.progress,
            error: inner.error.as_deref(),
            result: inner.result.as_deref(),
            attempts: inner.attempts,
            progress_only,
        });
    }

    pub fn attempts(&self) -> u32 {
        self.lock().attempts
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, JobInner> {
        // A panic while holding the lock cannot leave the record inconsistent beyond one field.
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    pub fn state(&self) -> JobState {
        self.lock().state
    }

    /// Set the job's deadline (once; later calls are ignored).
    pub fn set_deadline(&self, deadline: Instant) {
        let _ = self.deadline.set(deadline);
    }

    /// The solver time limit if the job started now, s.
    pub fn effective_time_limit_s(&self) -> f64 {
        let limit = self.scenario.solver.time_limit_s;
        match self.deadline.get() {
            Some(d) => limit.min(d.saturating_duration_since(Instant::now()).as_secs_f64()),
            None => limit,
        }
    }

    pub fn result(&self) -> Option<Arc<SolveResult>> {
        self.lock().result.clone()
    }

    pub fn created_at(&self) -> OffsetDateTime {
        self.lock().created_at
    }

    /// The job document; `with_result: false` for list items.
    pub fn record(&self, with_result: bool) -> JobRecord {
        let inner = self.lock();
        JobRecord {
            id: self.id,
            state: inner.state,
            created_at: inner.created_at,
            started_at: inner.started_at,
            finished_at: inner.finished_at,
            progress: inner.progress,
            attempts: inner.attempts,
            expires_at: match (inner.finished_at, self.attachment.get().and_then(|a| a.ttl)) {
                (Some(f), Some(ttl)) => Some(f + ttl),
                _ => None,
            },
            scenario: if with_result { Some(self.scenario.clone()) } else { None },
            error: inner.error.clone(),
            result: if with_result { inner.result.as_deref().cloned() } else { None },
        }
    }

    pub fn subscribe_state(&self) -> watch::Receiver<JobState> {
        self.state_tx.subscribe()
    }

    pub fn subscribe_events(&self) -> watch::Receiver<u64> {
        self.events_tx.subscribe()
    }

    /// Events with id greater than `after`, and whether the log is complete (the `done` event is
    /// among the returned or earlier ones).
    pub fn events_after(&self, after: u64) -> (Vec<JobEvent>, bool) {
        let inner = self.lock();
        let events: Vec<JobEvent> = inner.events.iter().filter(|e| e.id > after).cloned().collect();
        (events, inner.state.is_terminal())
    }

    fn set_state(&self, inner: &mut JobInner, state: JobState) {
        let now = OffsetDateTime::now_utc();
        inner.state = state;
        match state {
            JobState::Running => {
                inner.started_at = Some(now);
                inner.attempts += 1;
            }
            s if s.is_terminal() => inner.finished_at = Some(now),
            _ => {}
        }
        // Durable first, then wake the watchers.
        self.persist(inner, false);
        inner.last_persist = Some(Instant::now());
        push_event(inner, EventKind::State, state_data(state, now));
        if state.is_terminal() {
            push_event(inner, EventKind::Done, serde_json::json!({ "state": state.as_str() }).to_string());
        }
        let id = inner.next_event_id;
        self.state_tx.send_replace(state);
        self.events_tx.send_replace(id);
    }

    /// Queued → running. False if the job was cancelled while queued.
    pub fn start(&self) -> bool {
        let mut inner = self.lock();
        if inner.state != JobState::Queued {
            return false;
        }
        self.set_state(&mut inner, JobState::Running);
        true
    }

    pub fn on_iteration(&self, record: &IterationRecord) {
        let mut inner = self.lock();
        let progress = Progress::from(record);
        inner.progress = Some(progress);
        if inner.last_persist.is_none_or(|t| t.elapsed() >= PROGRESS_PERSIST_INTERVAL) {
            self.persist(&inner, true);
            inner.last_persist = Some(Instant::now());
        }
        push_event(&mut inner, EventKind::Progress, serde_json::to_string(&progress).expect("progress serialises"));
        let id = inner.next_event_id;
        self.events_tx.send_replace(id);
    }

    /// Running → terminal with the solver's outcome.
    pub fn finish(&self, outcome: Result<SolveResult, String>) -> JobState {
        let mut inner = self.lock();
        let state = match outcome {
            Ok(result) => {
                let state = if result.status == Status::Cancelled || self.cancel.load(Ordering::Relaxed) {
                    JobState::Cancelled
                } else {
                    JobState::Succeeded
                };
                inner.result = Some(Arc::new(result));
                state
            }
            Err(message) => {
                inner.error = Some(message);
                JobState::Failed
            }
        };
        self.set_state(&mut inner, state);
        state
    }

    /// Request cancellation. A queued job is cancelled at once (returns true when that happened);
    /// a running one stops at its next outer iteration.
    pub fn cancel(&self) -> bool {
        self.cancel.store(true, Ordering::Relaxed);
        let mut inner = self.lock();
        if inner.state == JobState::Queued {
            self.set_state(&mut inner, JobState::Cancelled);
            true
        } else {
            false
        }
    }

    /// Wait (async) until the job is terminal or the timeout passes; returns the state then.
    pub async fn wait_terminal(&self, timeout: Duration) -> JobState {
        let mut rx = self.subscribe_state();
        let _ = tokio::time::timeout(timeout, async { rx.wait_for(|s| s.is_terminal()).await.map(|_| ()) }).await;
        self.state()
    }
}

fn state_data(state: JobState, at: OffsetDateTime) -> String {
    let at = at.format(&time::format_description::well_known::Rfc3339).unwrap_or_default();
    serde_json::json!({ "state": state.as_str(), "at": at }).to_string()
}

fn push_event(inner: &mut JobInner, kind: EventKind, data: String) {
    let id = inner.next_event_id;
    inner.next_event_id += 1;
    if inner.events.len() >= EVENT_LOG_CAPACITY {
        // Drop the oldest progress event; state events are few and always kept.
        if let Some(pos) = inner.events.iter().position(|e| e.kind == EventKind::Progress) {
            inner.events.remove(pos);
        } else {
            inner.events.pop_front();
        }
    }
    inner.events.push_back(JobEvent { id, kind, data });
}

/// Why a job could not be queued.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EnqueueError {
    Full,
    Closed,
}

#[derive(Debug, Default)]
struct QueueInner {
    items: VecDeque<Arc<Job>>,
    closed: bool,
}

/// Bounded FIFO between the HTTP handlers and the worker threads.
#[derive(Debug)]
pub struct WorkQueue {
    inner: Mutex<QueueInner>,
    ready: Condvar,
    capacity: usize,
}

impl WorkQueue {
    pub fn new(capacity: usize) -> Self {
        WorkQueue { inner: Mutex::new(QueueInner::default()), ready: Condvar::new(), capacity: capacity.max(1) }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, QueueInner> {
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    pub fn len(&self) -> usize {
        self.lock().items.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn is_full(&self) -> bool {
        self.len() >= self.capacity
    }

    /// Queue a job recovered from storage at start-up: the capacity does not apply (every
    /// recovered job must run), only a closed queue refuses.
    pub fn push_recovered(&self, job: Arc<Job>) -> Result<(), EnqueueError> {
        let mut inner = self.lock();
        if inner.closed {
            return Err(EnqueueError::Closed);
        }
        inner.items.push_back(job);
        drop(inner);
        self.ready.notify_one();
        Ok(())
    }

    pub fn try_push(&self, job: Arc<Job>) -> Result<(), EnqueueError> {
        let mut inner = self.lock();
        if inner.closed {
            return Err(EnqueueError::Closed);
        }
        if inner.items.len() >= self.capacity {
            return Err(EnqueueError::Full);
        }
        inner.items.push_back(job);
        drop(inner);
        self.ready.notify_one();
        Ok(())
    }

    /// Like [`WorkQueue::try_push`], but ahead of every queued job (synchronous solves, whose
    /// caller is waiting).
    pub fn try_push_front(&self, job: Arc<Job>) -> Result<(), EnqueueError> {
        let mut inner = self.lock();
        if inner.closed {
            return Err(EnqueueError::Closed);
        }
        if inner.items.len() >= self.capacity {
            return Err(EnqueueError::Full);
        }
        inner.items.push_front(job);
        drop(inner);
        self.ready.notify_one();
        Ok(())
    }

    /// Remove a queued job (after it was cancelled), freeing its slot.
    pub fn remove(&self, id: Uuid) {
        self.lock().items.retain(|j| j.id != id);
    }

    /// Block until a job is available; None once closed and drained.
    fn pop(&self) -> Option<Arc<Job>> {
        let mut inner = self.lock();
        loop {
            if let Some(job) = inner.items.pop_front() {
                return Some(job);
            }
            if inner.closed {
                return None;
            }
            inner = self.ready.wait(inner).unwrap_or_else(|e| e.into_inner());
        }
    }

    /// Stop accepting, and hand back whatever was still queued.
    fn close(&self) -> Vec<Arc<Job>> {
        let mut inner = self.lock();
        inner.closed = true;
        let drained = inner.items.drain(..).collect();
        drop(inner);
        self.ready.notify_all();
        drained
    }
}

/// The worker threads and what they are running.
pub struct WorkerPool {
    pub queue: Arc<WorkQueue>,
    workers: usize,
    alive: Arc<AtomicUsize>,
    busy: Arc<AtomicUsize>,
    running: Arc<Mutex<Vec<Arc<Job>>>>,
    handles: Mutex<Vec<JoinHandle<()>>>,
    shutting_down: AtomicBool,
}

impl std::fmt::Debug for WorkerPool {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WorkerPool").field("workers", &self.workers).finish_non_exhaustive()
    }
}

impl WorkerPool {
    pub fn start(workers: usize, capacity: usize, metrics: Arc<Metrics>) -> Arc<WorkerPool> {
        let workers = workers.max(1);
        let pool = Arc::new(WorkerPool {
            queue: Arc::new(WorkQueue::new(capacity)),
            workers,
            alive: Arc::new(AtomicUsize::new(0)),
            busy: Arc::new(AtomicUsize::new(0)),
            running: Arc::new(Mutex::new(Vec::new())),
            handles: Mutex::new(Vec::new()),
            shutting_down: AtomicBool::new(false),
        });
        let mut handles = Vec::with_capacity(workers);
        for n in 0..workers {
            let queue = pool.queue.clone();
            let alive = pool.alive.clone();
            let busy = pool.busy.clone();
            let running = pool.running.clone();
            let metrics = metrics.clone();
            alive.fetch_add(1, Ordering::SeqCst);
            let handle = std::thread::Builder::new()
                .name(format!("isac-worker-{n}"))
                .spawn(move || {
                    struct Alive(Arc<AtomicUsize>);
                    impl Drop for Alive {
                        fn drop(&mut self) {
                            self.0.fetch_sub(1, Ordering::SeqCst);
                        }
                    }
                    let _alive = Alive(alive);
                    while let Some(job) = queue.pop() {
                        busy.fetch_add(1, Ordering::SeqCst);
                        lock_vec(&running).push(job.clone());
                        run_job(&job, &metrics);
                        lock_vec(&running).retain(|j| j.id != job.id);
                        busy.fetch_sub(1, Ordering::SeqCst);
                    }
                })
                .expect("spawn worker thread");
            handles.push(handle);
        }
        *pool.handles.lock().unwrap() = handles;
        pool
    }

    pub fn workers(&self) -> usize {
        self.workers
    }

    pub fn alive(&self) -> usize {
        self.alive.load(Ordering::SeqCst)
    }

    pub fn busy(&self) -> usize {
        self.busy.load(Ordering::SeqCst)
    }

    pub fn is_shutting_down(&self) -> bool {
        self.shutting_down.load(Ordering::SeqCst)
    }

    pub fn submit(&self, job: Arc<Job>) -> Result<(), EnqueueError> {
        if self.is_shutting_down() {
            return Err(EnqueueError::Closed);
        }
        self.queue.try_push(job)
    }

    /// Queue a job ahead of the others (see [`WorkQueue::try_push_front`]).
    pub fn submit_priority(&self, job: Arc<Job>) -> Result<(), EnqueueError> {
        if self.is_shutting_down() {
            return Err(EnqueueError::Closed);
        }
        self.queue.try_push_front(job)
    }

    /// Stop taking jobs and cancel everything queued or running, without waiting.
    pub fn abort(&self) {
        self.shutting_down.store(true, Ordering::SeqCst);
        for job in self.queue.close() {
            job.cancel();
        }
        for job in lock_vec(&self.running).iter() {
            job.cancel();
        }
    }

    /// Stop taking jobs, cancel the queued ones, give running jobs `grace` to finish, then
    /// cancel them cooperatively and wait for the workers to exit. Blocking: call it from a
    /// blocking context.
    pub fn shutdown(&self, grace: Duration) {
        self.shutting_down.store(true, Ordering::SeqCst);
        for job in self.queue.close() {
            job.cancel();
        }
        let deadline = Instant::now() + grace;
        while self.busy() > 0 && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(20));
        }
        let still_running: Vec<Arc<Job>> = lock_vec(&self.running).clone();
        if !still_running.is_empty() {
            tracing::warn!(jobs = still_running.len(), "grace period over; cancelling running jobs");
            for job in still_running {
                job.cancel();
            }
        }
        let handles: Vec<JoinHandle<()>> = std::mem::take(&mut *self.handles.lock().unwrap());
        for h in handles {
            let _ = h.join();
        }
    }
}

fn lock_vec(m: &Mutex<Vec<Arc<Job>>>) -> std::sync::MutexGuard<'_, Vec<Arc<Job>>> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// Run one job on the current (worker) thread.
fn run_job(job: &Arc<Job>, metrics: &Metrics) {
    let span = tracing::info_span!("job", job_id = %job.id, request_id = job.request_id.as_deref().unwrap_or("-"));
    let _enter = span.enter();
    if !job.start() {
        tracing::info!(state = job.state().as_str(), "skipping job that is no longer queued");
        return;
    }
    metrics.job_started();
    tracing::info!(
        algorithm = job.scenario.solver.algorithm.as_str(),
        slots = job.scenario.time.slots,
        "job started"
    );
    let started = Instant::now();
    let control = Control::with_cancel(job.effective_time_limit_s(), job.cancel.clone());
    let outcome = std::panic::catch_unwind(AssertUnwindSafe(|| {
        let mut observer = |r: &IterationRecord| job.on_iteration(r);
        solver::solve(&job.scenario, &control, &mut observer, ReportOptions::default())
    }))
    .map_err(|panic| {
        let msg = panic
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| panic.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "solver panicked".to_string());
        format!("solver error: {msg}")
    });
    let elapsed = started.elapsed().as_secs_f64();
    let status = match &outcome {
        Ok(r) => format!("{:?}", r.status),
        Err(_) => "error".to_string(),
    };
    // Record the duration before the state becomes terminal, so that anyone woken by the
    // state change sees the metric.
    metrics.observe_solve(elapsed);
    let state = job.finish(outcome);
    tracing::info!(
        state = state.as_str(),
        status = %status,
        elapsed_s = elapsed,
        "job finished"
    );
}
