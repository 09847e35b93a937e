//! The job store: the one place jobs, their events, sweeps and idempotency keys live.
//!
//! The database is the queue. Every replica talks to it through one [`Store`], whose lifecycle
//! ([`lifecycle`]: transitions, events, notices, reaping, attempt accounting, retention, sweep
//! aggregation) is written once over a narrow per-transaction interface ([`driver::Tx`]: lock a
//! job, patch it, append events, take the next queued one, find expired leases). Its statements,
//! and the rules in them, are written once ([`sql`], with a small dialect); two drivers run them,
//! each with its connection, its schema and its type mapping: embedded SQLite
//! ([`sqlite::SqliteDriver`], the default, one process per data dir) and PostgreSQL
//! ([`postgres::PgDriver`], any number of replicas). One contract suite
//! (`tests/it/store_contract.rs`) and one model-based test (`tests/it/store_model.rs`) run on both.
//!
//! The life of a job, as rows:
//!
//! ```text
//!  insert ──► queued ──claim(lease)──► running ──finish──► succeeded | failed | cancelled
//!               ▲   │                    │  │
//!               │   └─request_cancel─► cancelled (at once)
//!               ├──────release───────────┘  │            (shutdown: back to the queue, not counted)
//!               └──reap (lease expired)─────┘──► failed   (after max_attempts crashed starts)
//! ```
//!
//! * **Claim, lease and fencing.** [`Store::claim`] moves the oldest queued job of the highest
//!   priority to `running` under a fresh random claim id ([`ClaimRef`]) and a lease, both in the
//!   database's clock. Every later write of the run (heartbeat, progress, finish, release) names
//!   that claim and is refused ([`Owned::Lost`]) once the claim is gone (reaped, or re-claimed),
//!   so a stale run, even on the same replica, writes nothing and a job ends exactly once.
//! * **Database time.** Leases, expiry, reaping and every timestamp use the database's clock
//!   (`now()` in PostgreSQL, one clock function in SQLite), never a replica's.
//! * **Attempts mean crashes.** A claim counts a start in `attempts`; a graceful hand-back
//!   ([`Store::release`]) takes it back. A job whose lease expired `max_attempts` times fails with
//!   the reason, and a claim never starts a job past `max_attempts`.
//! * **Cancels are recorded in the row**: a queued job is cancelled at once; a running one gets
//!   `cancel_requested`, which its owner sees at the next heartbeat or notice. A run that ends
//!   after a cancel was requested ends `cancelled` with its result, whatever the solver said
//!   ([`lifecycle::final_state`]).
//! * **Idempotency** by a unique key scoped to the client (its API key, or none).
//! * **Admission without a global lock.** The queue bound and the per-client share are places
//!   (`queue_slot`, `client_slot`) under unique indexes: an insert takes a free place or is
//!   refused, so the bounds hold across replicas while concurrent inserts never wait on each
//!   other unless they pick the same place.
//! * **Events** are rows numbered 1, 2, … per job; one row may carry several consecutive events
//!   (a flush of progress, or a terminal `state` with its `done`), so a short job writes four rows
//!   while SSE still sees one `progress` per iteration. Writers publish a [`Notice`];
//!   [`Store::notices`] delivers the notices of every replica (in-process for SQLite,
//!   LISTEN/NOTIFY for PostgreSQL).
//! * **A sweep is a parent row**; its points are ordinary jobs with `sweep_id` and an index. The
//!   sweep's state is a query over its children ([`SweepRow::state`]).

pub mod codec;
pub mod driver;
pub mod lifecycle;
pub mod postgres;
pub mod sql;
pub mod sqlite;

use std::collections::BTreeMap;
use std::fmt;
use std::time::Duration;

use serde::{Deserialize, Serialize};
use time::OffsetDateTime;
use utoipa::ToSchema;
use uuid::Uuid;

pub use lifecycle::{final_state, Ending, NextClaim, Store, StopReason};

/// Most events kept per job; older progress events are deleted as new ones arrive (state events
/// are few and always kept), so a 100 000-iteration job keeps bounded storage.
pub const EVENT_LOG_CAPACITY: u64 = 2048;

/// The tenant of every job and sweep stored before tenants existed, and of every request
/// without a keys file (no auth, or the one `--api-key`).
pub const DEFAULT_TENANT: &str = "default";

/// Longest retention honoured (100 years): expiry times stay well inside `i64` nanoseconds.
pub const MAX_TTL: Duration = Duration::from_secs(100 * 365 * 86_400);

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

/// The time of Unix nanoseconds (how both schemas store times).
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

/// An `Idempotency-Key` with the client it belongs to and the fingerprint of its request.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct IdempotencyKey {
    /// Whose key it is: `anon` without an API key, else a hash of the key ([`idempotency_scope`]).
    pub scope: String,
    pub key: String,
    pub fingerprint: String,
}

impl IdempotencyKey {
    /// The stored form: the scope and the key, which cannot contain a newline.
    pub(crate) fn stored(&self) -> String {
        format!("{}\n{}", self.scope, self.key)
    }
}

/// The idempotency scope of a request presenting `api_key` (a bearer token) or none.
pub fn idempotency_scope(api_key: Option<&str>) -> String {
    use sha2::Digest;
    match api_key {
        None => "anon".to_string(),
        Some(k) => {
            let digest = sha2::Sha256::digest(k.as_bytes());
            let hex: String = digest[..16].iter().map(|b| format!("{b:02x}")).collect();
            format!("key:{hex}")
        }
    }
}

/// A job to store. Its `created_at` is the database's clock at the insert.
#[derive(Debug, Clone)]
pub struct NewJob {
    pub id: Uuid,
    /// The expanded scenario as it will run (JSON of [`crate::model::Scenario`]).
    pub scenario_json: String,
    pub priority: Priority,
    /// `x-request-id` of the submitting request.
    pub request_id: Option<String>,
    /// Who submitted it (the peer address, or the forwarded one), for the per-client share.
    pub client: Option<String>,
    pub idempotency: Option<IdempotencyKey>,
    /// The sweep this job is a point of, and its index there.
    pub sweep: Option<(Uuid, u32)>,
    /// A deadline, counted from the insert in the database's clock (synchronous solves): the
    /// worker cuts the time limit to what is left of it.
    pub deadline_in: Option<Duration>,
    /// The tenant it belongs to (the API key's name, [`DEFAULT_TENANT`] without a keys file).
    pub tenant: String,
}

#[cfg(test)]
impl NewJob {
    /// A normal-priority job of no client, key, sweep or deadline.
    pub(crate) fn for_test(scenario_json: String) -> NewJob {
        NewJob {
            id: Uuid::new_v4(),
            scenario_json,
            priority: Priority::Normal,
            request_id: None,
            client: None,
            idempotency: None,
            sweep: None,
            deadline_in: None,
            tenant: DEFAULT_TENANT.to_string(),
        }
    }
}

/// Queue bounds checked by the insert itself.
#[derive(Debug, Clone, Copy)]
pub struct Admission {
    /// Most jobs (outside sweeps) waiting for their first start at once, across every replica.
    pub queue_capacity: u64,
    /// Most of those from one client.
    pub per_client: u64,
}

/// What [`Store::insert`] did.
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
    /// Starts that count: the current one, and every earlier one that ended in a crash.
    pub attempts: u32,
    pub error: Option<String>,
    pub cancel_requested: bool,
    pub sweep: Option<(Uuid, u32)>,
    pub request_id: Option<String>,
    /// The replica holding the lease (running jobs only).
    pub lease_owner: Option<String>,
    /// The tenant it belongs to.
    pub tenant: String,
}

/// A job with its scenario and, once it exists, its result (both JSON text, as stored).
#[derive(Debug, Clone, PartialEq)]
pub struct JobFull {
    pub meta: JobMeta,
    pub scenario_json: String,
    pub result_json: Option<String>,
}

/// One run of a job: the job and the random id of the claim that started the run. Every owner
/// write names it; none is applied once the claim is gone.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ClaimRef {
    pub job: Uuid,
    pub claim: Uuid,
    /// The job's sweep (its notices go there too).
    pub sweep: Option<Uuid>,
}

/// A job handed to a worker by [`Store::claim`].
#[derive(Debug, Clone)]
pub struct Claimed {
    pub claim: ClaimRef,
    pub scenario_json: String,
    /// `attempts` with this start counted (1 unless earlier starts crashed).
    pub attempt: u32,
    pub request_id: Option<String>,
    /// What was left of the job's deadline at the claim, by the database's clock.
    pub deadline_left: Option<Duration>,
    /// A cancel requested before the claim (the run stops at once and ends `cancelled`).
    pub cancel_requested: bool,
}

/// Whether a write of a running job was applied.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Owned {
    /// Applied; `cancel_requested` is the row's flag after the write.
    Yes { cancel_requested: bool },
    /// The claim is gone (expired and reaped, re-claimed, or the job finished): nothing was
    /// written.
    Lost,
}

/// How a run ended, as its worker saw it: what the solver returned and why it was stopped.
#[derive(Debug, Clone)]
pub struct RunEnd {
    /// The solver's status and result (JSON; None for a run stopped before it had one), or why
    /// it crashed.
    pub outcome: Result<(crate::solver::Status, Option<String>), String>,
    /// Why the run was asked to stop, if it was.
    pub stop: Option<StopReason>,
    /// Progress not written yet, oldest first.
    pub progress: Vec<Progress>,
    /// Retention of the finished job (its `expires_at` is the database's now + `ttl`).
    pub ttl: Duration,
}

/// What [`Store::finish`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ended {
    /// The job reached this final state.
    Final(JobState),
    /// The job went back to the queue (a shutdown stopped it); its start is not counted.
    Released,
    /// The claim was gone: nothing was written.
    Lost,
}

/// What [`Store::request_cancel`] found and did.
#[derive(Debug, Clone)]
pub enum CancelOutcome {
    /// It was queued and is now `cancelled`.
    Cancelled(JobMeta),
    /// It is running; the owner will stop it, and it ends `cancelled`.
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

/// An event as clients see it; ids start at 1 and increase by one per job.
#[derive(Debug, Clone, PartialEq)]
pub struct StoredEvent {
    pub id: u64,
    pub kind: EventKind,
    pub data: String,
}

/// Something changed in the store; delivered to every replica's [`Store::notices`].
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
    /// Notices may have been missed (a PostgreSQL LISTEN connection was re-made): every waiter
    /// and idle worker looks at the store again.
    Resync,
}

impl Notice {
    /// Wire form (a PostgreSQL NOTIFY payload).
    pub fn encode(&self) -> String {
        match self {
            Notice::Queued => "q".into(),
            Notice::Resync => "r".into(),
            Notice::Job(id) => format!("j:{id}"),
            Notice::Cancel(id) => format!("c:{id}"),
            Notice::Sweep(id) => format!("s:{id}"),
        }
    }

    pub fn decode(s: &str) -> Option<Notice> {
        match s {
            "q" => return Some(Notice::Queued),
            "r" => return Some(Notice::Resync),
            _ => {}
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

    /// Whether a waiter on job `id` (long-poll, SSE, `/v1/solve`) should look again.
    pub fn wakes_job(&self, id: Uuid) -> bool {
        matches!(self, Notice::Job(j) if *j == id) || *self == Notice::Resync
    }

    /// Whether a waiter on sweep `id` should look again.
    pub fn wakes_sweep(&self, id: Uuid) -> bool {
        matches!(self, Notice::Sweep(s) if *s == id) || *self == Notice::Resync
    }

    /// Whether an idle worker should look at the queue.
    pub fn wakes_workers(&self) -> bool {
        matches!(self, Notice::Queued | Notice::Resync)
    }
}

/// Filter of a job listing.
#[derive(Debug, Clone, Default)]
pub struct JobFilter {
    pub state: Option<JobState>,
    pub sweep: Option<Uuid>,
    /// Only this tenant's jobs (None: every tenant's, for an admin).
    pub tenant: Option<String>,
}

/// One page of a listing, newest first.
#[derive(Debug, Clone)]
pub struct Page<T> {
    pub items: Vec<T>,
    /// Opaque; pass back to get the next page. None on the last page.
    pub next_cursor: Option<String>,
}

/// A sweep to store with its points. Its `created_at` is the database's clock.
#[derive(Debug, Clone)]
pub struct NewSweep {
    pub id: Uuid,
    /// The request as submitted (JSON of [`crate::sweep::SweepRequest`]).
    pub request_json: String,
    pub parameter: String,
    pub client: Option<String>,
    /// The tenant it (and every point) belongs to.
    pub tenant: String,
}

/// What [`Store::insert_sweep`] did.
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
    /// The tenant it belongs to.
    pub tenant: String,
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
    /// Only this tenant's sweeps (None: every tenant's, for an admin).
    pub tenant: Option<String>,
}

/// What [`Store::reap`] did.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Reaped {
    /// Back in the queue.
    pub requeued: Vec<Uuid>,
    /// Ended `failed` after `max_attempts` crashed starts.
    pub failed: Vec<Uuid>,
}

/// Retention: finished jobs older than `ttl` go, and the oldest finished ones beyond `max_jobs`.
/// A sweep goes with its last point.
#[derive(Debug, Clone, Copy)]
pub struct Retention {
    pub ttl: Duration,
    pub max_jobs: u64,
}

/// Cursor of a listing: the `seq` of the last item returned, as text.
pub fn parse_cursor(cursor: Option<&str>) -> StoreResult<Option<i64>> {
    match cursor {
        None => Ok(None),
        Some(c) => c.parse::<i64>().ok().filter(|v| *v > 0).map(Some).ok_or_else(|| StoreError::BadCursor(c.to_string())),
    }
}
