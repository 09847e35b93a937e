//! The job repository: the one place jobs, their events, sweeps and idempotency keys live.
//!
//! The database is the queue. Every replica talks to it through [`Repository`], a data-only,
//! async trait with typed errors ([`StoreError`]) and two backends that pass one contract test
//! suite (`tests/store_contract.rs`): embedded SQLite ([`sqlite::SqliteRepo`], the default, one
//! process per data dir) and PostgreSQL (`postgres::PgRepo`, any number of replicas).
//!
//! The life of a job, as rows:
//!
//! ```text
//!  insert ──► queued ──claim(lease)──► running ──finish──► succeeded | failed | cancelled
//!               ▲   │                    │  │
//!               │   └─request_cancel─► cancelled (at once)
//!               ├──────release───────────┘  │            (shutdown: back to the queue)
//!               └──reap (lease expired)─────┘──► failed   (after max_attempts starts)
//! ```
//!
//! * **Claim plus lease.** [`Repository::claim`] moves the oldest queued job of the highest
//!   priority to `running` under a lease owned by one replica and counts the start in
//!   `attempts`. The owner renews the lease with [`Repository::heartbeat`]; every write of a
//!   running job names its owner and is refused ([`Owned::Lost`]) once the lease went elsewhere,
//!   so a job never ends twice. [`Repository::reap`] puts jobs whose lease expired back in the
//!   queue (or fails them after `max_attempts` starts).
//! * **Cancels are recorded in the row**: a queued job is cancelled at once; a running one gets
//!   `cancel_requested`, which its owner sees at the next heartbeat or notice and stops within one
//!   solver iteration, keeping its best-so-far result.
//! * **Idempotency by a unique key**: [`Repository::insert`] with a key that exists returns the
//!   existing job and whether the fingerprint matched; no second row is ever written.
//! * **Capacity is checked in the insert's transaction**, so the queue bound (and the per-client
//!   share of it) holds across replicas.
//! * **Events** (`state`, `progress`, `done`) are rows too, numbered 1, 2, … per job in the
//!   order they were written, so SSE and `Last-Event-ID` work from any replica. Writers
//!   publish a [`Notice`]; [`Repository::notices`] delivers the notices of every replica
//!   (in-process for SQLite, LISTEN/NOTIFY for PostgreSQL).
//! * **A sweep is a parent row**; its points are ordinary jobs with `sweep_id` and an index. The
//!   sweep's state is a query over its children ([`SweepRow::state`]).
//!
//! Timestamps are Unix nanoseconds (`i64`, good to 2262) in both backends, so both compute the
//! same expiry and ordering.

pub mod postgres;
pub mod sqlite;

use std::collections::BTreeMap;
use std::fmt;
use std::time::Duration;

use async_trait::async_trait;
use serde::{Deserialize, Serialize};
use time::OffsetDateTime;
use tokio::sync::broadcast;
use uuid::Uuid;

use super::jobs::{JobState, Progress};

/// Most progress events kept per job; older progress events are deleted as new ones arrive
/// (state events are few and always kept), so a 100 000-iteration job keeps bounded storage.
pub const EVENT_LOG_CAPACITY: u64 = 2048;

/// Longest retention honoured (100 years): expiry times stay well inside `i64` nanoseconds.
pub const MAX_TTL: Duration = Duration::from_secs(100 * 365 * 86_400);

/// Why the store could not do what was asked.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum StoreError {
    /// The store cannot write or cannot be reached right now (disk full, read-only, connection
    /// refused, pool timeout). Transient: the request answers 503, `/readyz` turns 503, and the
    /// service retries by itself.
    Unavailable { store: &'static str, detail: String },
    /// The stored data is damaged (a corrupt page, a row that does not decode). Answers 500 and
    /// names the store; never a 404.
    Corrupt { store: &'static str, detail: String },
    /// A cursor that this store did not hand out.
    BadCursor(String),
    /// Another process holds the store (SQLite data dir lock); the detail names the holder.
    Locked(String),
}

impl StoreError {
    pub fn is_unavailable(&self) -> bool {
        matches!(self, StoreError::Unavailable { .. })
    }
}

impl fmt::Display for StoreError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            StoreError::Unavailable { store, detail } => write!(f, "{store} store unavailable: {detail}"),
            StoreError::Corrupt { store, detail } => write!(f, "{store} store integrity error: {detail}"),
            StoreError::BadCursor(c) => write!(f, "invalid cursor `{c}`"),
            StoreError::Locked(detail) => write!(f, "{detail}"),
        }
    }
}

impl std::error::Error for StoreError {}

pub type StoreResult<T> = Result<T, StoreError>;

/// Unix nanoseconds of a time.
pub fn ns(t: OffsetDateTime) -> i64 {
    t.unix_timestamp_nanos().clamp(0, i64::MAX as i128) as i64
}

/// The time of Unix nanoseconds.
pub fn from_ns(v: i64) -> OffsetDateTime {
    OffsetDateTime::from_unix_timestamp_nanos(v as i128).unwrap_or(OffsetDateTime::UNIX_EPOCH)
}

/// A duration in nanoseconds, saturating.
pub fn dur_ns(d: Duration) -> i64 {
    d.as_nanos().min(i64::MAX as u128) as i64
}

/// Claim order: higher first, then oldest first.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub enum Priority {
    /// Sweep points: run when no submitted job is waiting.
    Background = 0,
    /// `POST /v1/jobs`.
    Normal = 1,
    /// `POST /v1/solve`: a caller is waiting on the connection.
    Interactive = 2,
}

impl Priority {
    pub fn as_i64(self) -> i64 {
        self as i64
    }
}

/// A job to store.
#[derive(Debug, Clone)]
pub struct NewJob {
    pub id: Uuid,
    /// The expanded scenario as it will run (JSON of [`crate::model::Scenario`]).
    pub scenario_json: String,
    /// Acceptance time. A backend may take its own clock at commit instead (never earlier), so
    /// that `created_at` never decreases in insertion order and "newest first" is one order.
    pub created_at: OffsetDateTime,
    pub priority: Priority,
    /// `x-request-id` of the submitting request.
    pub request_id: Option<String>,
    /// Who submitted it (a hash of the API key, or the peer address), for the per-client share.
    pub client: Option<String>,
    /// `Idempotency-Key` and the fingerprint of the request it came with.
    pub idempotency: Option<(String, String)>,
    /// The sweep this job is a point of, and its index there.
    pub sweep: Option<(Uuid, u32)>,
    /// A wall-clock deadline (synchronous solves): the worker cuts the time limit to it.
    pub deadline: Option<OffsetDateTime>,
}

/// Queue bounds checked in the insert's transaction.
#[derive(Debug, Clone, Copy)]
pub struct Admission {
    /// Most jobs (outside sweeps) queued at once, across every replica.
    pub queue_capacity: u64,
    /// Most of those from one client.
    pub per_client: u64,
}

/// What [`Repository::insert`] did.
#[derive(Debug, Clone)]
pub enum Inserted {
    /// Stored (committed) and queued.
    New(JobMeta),
    /// The idempotency key exists: its job, and whether its fingerprint equals the new one.
    Existing { job: JobMeta, same_request: bool },
    /// The queue holds `queue_capacity` jobs.
    QueueFull,
    /// This client holds its share of the queue.
    ClientShareFull { share: u64 },
}

/// A job row without its scenario and result (what listings read).
#[derive(Debug, Clone, PartialEq)]
pub struct JobMeta {
    pub id: Uuid,
    pub state: JobState,
    pub created_at: OffsetDateTime,
    pub started_at: Option<OffsetDateTime>,
    pub finished_at: Option<OffsetDateTime>,
    pub expires_at: Option<OffsetDateTime>,
    pub progress: Option<Progress>,
    pub attempts: u32,
    pub error: Option<String>,
    pub cancel_requested: bool,
    pub sweep: Option<(Uuid, u32)>,
    pub request_id: Option<String>,
    /// The replica holding the lease (running jobs only).
    pub lease_owner: Option<String>,
}

/// A job with its scenario and, once it exists, its result (both JSON text, as stored).
#[derive(Debug, Clone, PartialEq)]
pub struct JobFull {
    pub meta: JobMeta,
    pub scenario_json: String,
    pub result_json: Option<String>,
}

/// A job handed to a worker by [`Repository::claim`].
#[derive(Debug, Clone)]
pub struct Claimed {
    pub id: Uuid,
    pub scenario_json: String,
    /// This start's number (1 for the first).
    pub attempt: u32,
    pub request_id: Option<String>,
    pub deadline: Option<OffsetDateTime>,
    /// A cancel requested before the claim (the worker stops at once and records `cancelled`).
    pub cancel_requested: bool,
}

/// Whether a write of a running job was applied.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Owned {
    /// Applied; `cancel_requested` is the row's flag after the write.
    Yes { cancel_requested: bool },
    /// The lease is not ours (expired and taken, or the job was reaped): nothing was written.
    Lost,
}

/// How a running job ended.
#[derive(Debug, Clone)]
pub struct Finish {
    /// `Succeeded`, `Failed` or `Cancelled`.
    pub state: JobState,
    pub result_json: Option<String>,
    pub error: Option<String>,
    pub progress: Option<Progress>,
    /// Retention of the finished job (its `expires_at` is `now + ttl`).
    pub ttl: Duration,
}

/// What [`Repository::request_cancel`] found and did.
#[derive(Debug, Clone)]
pub enum CancelOutcome {
    /// It was queued and is now `cancelled`.
    Cancelled(JobMeta),
    /// It is running; the owner will stop it.
    Requested(JobMeta),
    /// It had already finished; nothing changed.
    Finished(JobMeta),
}

/// Kind of an event.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum EventKind {
    /// One per solver iteration; data is a [`Progress`].
    Progress,
    /// One per state change; data `{"state": ..., "at": ...}`.
    State,
    /// The last event of a job; data `{"state": <terminal state>}`.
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

    pub fn parse(s: &str) -> Option<EventKind> {
        [EventKind::Progress, EventKind::State, EventKind::Done].into_iter().find(|k| k.as_str() == s)
    }
}

/// A stored event; ids start at 1 and increase by one per job.
#[derive(Debug, Clone, PartialEq)]
pub struct StoredEvent {
    pub id: u64,
    pub kind: EventKind,
    pub data: String,
}

/// `state` event data.
pub fn state_event_data(state: JobState, at: OffsetDateTime) -> String {
    let at = at.format(&time::format_description::well_known::Rfc3339).unwrap_or_default();
    serde_json::json!({ "state": state.as_str(), "at": at }).to_string()
}

/// `done` event data.
pub fn done_event_data(state: JobState) -> String {
    serde_json::json!({ "state": state.as_str() }).to_string()
}

/// `progress` event data.
pub fn progress_event_data(p: &Progress) -> String {
    serde_json::to_string(p).unwrap_or_default()
}

/// Something changed in the store; delivered to every replica's [`Repository::notices`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Notice {
    /// A job was queued (workers may claim).
    Queued,
    /// A job got new events (and possibly a new state).
    Job(Uuid),
    /// A cancel was requested for a running job.
    Cancel(Uuid),
    /// A sweep's children changed.
    Sweep(Uuid),
}

impl Notice {
    /// Wire form (a PostgreSQL NOTIFY payload).
    pub fn encode(&self) -> String {
        match self {
            Notice::Queued => "q".into(),
            Notice::Job(id) => format!("j:{id}"),
            Notice::Cancel(id) => format!("c:{id}"),
            Notice::Sweep(id) => format!("s:{id}"),
        }
    }

    pub fn decode(s: &str) -> Option<Notice> {
        if s == "q" {
            return Some(Notice::Queued);
        }
        let (tag, id) = s.split_once(':')?;
        let id = Uuid::parse_str(id).ok()?;
        match tag {
            "j" => Some(Notice::Job(id)),
            "c" => Some(Notice::Cancel(id)),
            "s" => Some(Notice::Sweep(id)),
            _ => None,
        }
    }
}

/// Filter of a job listing.
#[derive(Debug, Clone, Default)]
pub struct JobFilter {
    pub state: Option<JobState>,
    pub sweep: Option<Uuid>,
}

/// One page of a listing, newest first.
#[derive(Debug, Clone)]
pub struct Page<T> {
    pub items: Vec<T>,
    /// Opaque; pass back to get the next page. None on the last page.
    pub next_cursor: Option<String>,
}

/// A sweep to store with its points.
#[derive(Debug, Clone)]
pub struct NewSweep {
    pub id: Uuid,
    /// The request as submitted (JSON of [`crate::sweep::SweepRequest`]).
    pub request_json: String,
    pub parameter: String,
    pub created_at: OffsetDateTime,
    pub client: Option<String>,
}

/// What [`Repository::insert_sweep`] did.
#[derive(Debug, Clone)]
pub enum SweepInserted {
    New(SweepRow),
    /// `max_unfinished` sweeps are unfinished.
    TooMany,
}

/// A sweep row with the state counts of its points.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepRow {
    pub id: Uuid,
    pub request_json: String,
    pub parameter: String,
    pub created_at: OffsetDateTime,
    pub cancel_requested: bool,
    /// Points (jobs) in each state.
    pub counts: BTreeMap<JobState, u64>,
    /// Latest `finished_at` of its points, once every point is finished.
    pub finished_at: Option<OffsetDateTime>,
    /// Earliest `expires_at` of its points once every point is finished.
    pub expires_at: Option<OffsetDateTime>,
}

impl SweepRow {
    pub fn total(&self) -> u64 {
        self.counts.values().sum()
    }

    pub fn count(&self, s: JobState) -> u64 {
        self.counts.get(&s).copied().unwrap_or(0)
    }

    /// Points in a terminal state (including cancelled ones).
    pub fn done(&self) -> u64 {
        JobState::ALL.iter().filter(|s| s.is_terminal()).map(|&s| self.count(s)).sum()
    }

    /// Points that ran to an outcome: succeeded or failed (a point cancelled with its sweep is
    /// not a result).
    pub fn completed(&self) -> u64 {
        self.count(JobState::Succeeded) + self.count(JobState::Failed)
    }

    /// The sweep's state, a function of its points' states: `queued` until a point starts,
    /// `running` until every point has finished, then `failed` if a point failed, `cancelled`
    /// if the sweep was cancelled (or a point was), else `succeeded`.
    pub fn state(&self) -> JobState {
        let total = self.total();
        if total == 0 || self.done() == total {
            if self.count(JobState::Failed) > 0 {
                JobState::Failed
            } else if self.cancel_requested || self.count(JobState::Cancelled) > 0 {
                JobState::Cancelled
            } else {
                JobState::Succeeded
            }
        } else if self.count(JobState::Queued) == total {
            JobState::Queued
        } else {
            JobState::Running
        }
    }
}

/// A point of a sweep as stored.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepPointRow {
    pub index: u32,
    pub job_id: Uuid,
    pub state: JobState,
    pub error: Option<String>,
    pub result_json: Option<String>,
}

/// Filter of a sweep listing. The state filter applies to the derived sweep state.
#[derive(Debug, Clone, Default)]
pub struct SweepFilter {
    pub state: Option<JobState>,
}

/// What [`Repository::reap`] did.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Reaped {
    /// Back in the queue.
    pub requeued: Vec<Uuid>,
    /// Ended `failed` after `max_attempts` starts.
    pub failed: Vec<Uuid>,
}

/// Retention: finished jobs older than `ttl` go, and the oldest finished ones beyond `max_jobs`.
/// A sweep goes with its last point.
#[derive(Debug, Clone, Copy)]
pub struct Retention {
    pub ttl: Duration,
    pub max_jobs: u64,
}

/// The data-only job repository; see the module docs for the semantics every backend keeps.
///
/// Every method is one transaction: it happens completely or (with an error) not at all, so a
/// failed write never advances a state anyone can see.
#[async_trait]
pub trait Repository: Send + Sync + 'static {
    /// Backend name used in errors and metrics (`sqlite`, `postgres`).
    fn backend(&self) -> &'static str;

    /// Store a queued job (and its `queued` state event), unless the key exists or the queue
    /// is full. Sweep points (`job.sweep` set) do not count against `admission`.
    async fn insert(&self, job: NewJob, admission: Admission) -> StoreResult<Inserted>;

    /// Take the next queued job (highest priority, then oldest) under a lease of `lease` owned
    /// by `owner`; counts the start in `attempts` and writes the `running` state event.
    async fn claim(&self, owner: &str, lease: Duration) -> StoreResult<Option<Claimed>>;

    /// Extend the lease of a running job we own.
    async fn heartbeat(&self, id: Uuid, owner: &str, lease: Duration) -> StoreResult<Owned>;

    /// Record progress (the latest on the row, and one `progress` event each) of a job we own.
    async fn progress(&self, id: Uuid, owner: &str, progress: &[Progress]) -> StoreResult<Owned>;

    /// End a job we own: terminal state, result, `state` and `done` events, `expires_at`.
    async fn finish(&self, id: Uuid, owner: &str, finish: Finish) -> StoreResult<Owned>;

    /// Give a job we own back to the queue (shutdown): state `queued`, lease cleared, the start
    /// stays counted.
    async fn release(&self, id: Uuid, owner: &str, progress: Option<Progress>) -> StoreResult<Owned>;

    /// Cancel a queued job at once, or flag a running one; None if there is no such job.
    async fn request_cancel(&self, id: Uuid, ttl: Duration) -> StoreResult<Option<CancelOutcome>>;

    /// Jobs whose lease expired before now: back to `queued`, or `failed` once they have been
    /// started `max_attempts` times. `all_running`: every running job, whatever its lease (SQLite
    /// at start, when the data-dir lock proves no other process runs them).
    async fn reap(&self, max_attempts: u32, ttl: Duration, all_running: bool) -> StoreResult<Reaped>;

    async fn get(&self, id: Uuid) -> StoreResult<Option<JobFull>>;

    async fn get_meta(&self, id: Uuid) -> StoreResult<Option<JobMeta>>;

    /// Newest first; never reads results.
    async fn list(&self, filter: &JobFilter, limit: usize, cursor: Option<&str>) -> StoreResult<Page<JobMeta>>;

    /// Events of a job with id greater than `after`, oldest first, at most `limit`.
    async fn events_after(&self, id: Uuid, after: u64, limit: usize) -> StoreResult<Vec<StoredEvent>>;

    /// Jobs in each state (every state present, zero if none).
    async fn counts(&self) -> StoreResult<BTreeMap<JobState, u64>>;

    /// Store a sweep and all its points (queued, [`Priority::Background`]) in one transaction,
    /// unless `max_unfinished` sweeps are unfinished.
    async fn insert_sweep(&self, sweep: NewSweep, points: Vec<NewJob>, max_unfinished: u64) -> StoreResult<SweepInserted>;

    async fn get_sweep(&self, id: Uuid) -> StoreResult<Option<SweepRow>>;

    /// The sweep's points in index order, with results when `with_results`.
    async fn sweep_points(&self, id: Uuid, with_results: bool) -> StoreResult<Vec<SweepPointRow>>;

    /// Newest first.
    async fn list_sweeps(&self, filter: &SweepFilter, limit: usize, cursor: Option<&str>) -> StoreResult<Page<SweepRow>>;

    /// Flag the sweep cancelled, cancel its queued points and request cancel of running ones.
    /// A finished sweep (every point finished) is returned unchanged. None if there is no such
    /// sweep.
    async fn cancel_sweep(&self, id: Uuid, ttl: Duration) -> StoreResult<Option<SweepRow>>;

    /// Apply the retention; returns how many jobs were deleted.
    async fn retention(&self, retention: Retention) -> StoreResult<u64>;

    /// A cheap write that fails when the store cannot write (readiness).
    async fn probe(&self) -> StoreResult<()>;

    /// Notices of every replica's writes, from now on.
    fn notices(&self) -> broadcast::Receiver<Notice>;
}

/// Cursor of a listing: the `seq` of the last item returned, as text.
pub fn parse_cursor(cursor: Option<&str>) -> StoreResult<Option<i64>> {
    match cursor {
        None => Ok(None),
        Some(c) => c.parse::<i64>().ok().filter(|v| *v > 0).map(Some).ok_or_else(|| StoreError::BadCursor(c.to_string())),
    }
}
