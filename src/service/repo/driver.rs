//! The narrow interface a backend implements: statements on rows, no rules.
//!
//! [`Driver::run`] runs a piece of [`super::lifecycle`] inside one transaction and hands it a
//! [`Tx`]. Every [`Tx`] method is one statement in PostgreSQL (a few in SQLite, which is local):
//! lock a job, take the next queued one, find expired leases, patch a job with its new events
//! and notices, insert a job with its first event. What to lock, what to write and which events
//! and notices follow is decided by the lifecycle, never by a driver.
//!
//! Times the lifecycle writes are [`Ts`] values, which each driver turns into its database
//! clock; rows it reads carry that clock (`now_ns`), so it never computes with a replica's.

use std::time::Duration;

use async_trait::async_trait;
use futures_util::future::BoxFuture;
use uuid::Uuid;

use super::*;

/// A time in the database's clock.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ts {
    /// The transaction's time.
    Now,
    /// The transaction's time plus this much.
    After(Duration),
}

impl Ts {
    /// The offset from the transaction's time, ns.
    pub fn offset_ns(self) -> i64 {
        match self {
            Ts::Now => 0,
            Ts::After(d) => dur_ns(d),
        }
    }
}

/// A job row as the lifecycle reads it.
#[derive(Debug, Clone, PartialEq)]
pub struct JobRow {
    pub meta: JobMeta,
    pub seq: i64,
    /// The claim of the current run (running jobs only).
    pub claim: Option<Uuid>,
    /// The deadline, Unix ns in the database's clock.
    pub deadline_ns: Option<i64>,
    /// The database's clock at this statement, Unix ns.
    pub now_ns: i64,
}

/// How a transaction is run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Reads only; no transaction (PostgreSQL autocommit, SQLite's reader connection).
    Read,
    /// At most one write statement, made atomic by itself (PostgreSQL autocommit, no
    /// BEGIN/COMMIT); the reads around it see committed data.
    Single,
    /// A transaction (BEGIN … COMMIT; rolled back on error).
    Tx,
}

/// The lease part of a patch.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Lease {
    /// A new run: its owner (replica), its claim and the lease's end.
    Take { owner: String, claim: Uuid, until: Ts },
    /// Extend the current one.
    Renew(Ts),
    /// No run: owner, claim and lease cleared.
    Clear,
}

/// Column changes of one job; `None` leaves a column as it is.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Patch {
    pub state: Option<JobState>,
    pub started_at: Option<Ts>,
    pub finished_at: Option<Ts>,
    pub expires_at: Option<Ts>,
    /// Added to `attempts` (a claim counts a start, a hand-back takes it back).
    pub attempts_delta: i64,
    pub error: Option<String>,
    pub cancel_requested: Option<bool>,
    pub lease: Option<Lease>,
    pub progress: Option<Progress>,
    /// The job leaves the queue: its admission places are freed.
    pub free_places: bool,
    /// Stored as the job's result (replacing any).
    pub result: Option<String>,
}

/// Which row a patch may change.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Guard {
    /// The row the transaction locked.
    Locked,
    /// The running job of this claim only (fencing); with `unless_cancel_requested`, only if no
    /// cancel was requested either.
    Claim { claim: Uuid, unless_cancel_requested: bool },
}

/// Events to append; numbered from the row's next event id, in this order.
#[derive(Debug, Clone, PartialEq)]
pub enum NewEvent {
    /// A `state` event (one id), at the transaction's time.
    State(JobState),
    /// One `progress` event per element (as many ids), oldest first.
    Progress(Vec<Progress>),
    /// The terminal `state` event and the `done` event (two ids).
    Done(JobState),
}

impl NewEvent {
    /// How many event ids the row takes.
    pub fn span(&self) -> i64 {
        match self {
            NewEvent::State(_) => 1,
            NewEvent::Progress(p) => p.len() as i64,
            NewEvent::Done(_) => 2,
        }
    }

    /// Stored kind.
    pub fn kind(&self) -> &'static str {
        match self {
            NewEvent::State(_) => "state",
            NewEvent::Progress(_) => "progress",
            NewEvent::Done(_) => "done",
        }
    }

    /// Stored data: the state, or the progress list.
    pub fn data(&self) -> String {
        match self {
            NewEvent::State(s) | NewEvent::Done(s) => serde_json::json!({ "state": s.as_str() }).to_string(),
            NewEvent::Progress(p) => serde_json::to_string(p).unwrap_or_else(|_| "[]".into()),
        }
    }
}

/// Where the next event ids go and which old progress rows to drop.
pub fn event_layout(events: &[NewEvent]) -> (Vec<i64>, i64) {
    let mut offsets = Vec::with_capacity(events.len());
    let mut total = 0;
    for e in events {
        offsets.push(total);
        total += e.span();
    }
    (offsets, total)
}

/// A stored event row: `span` consecutive events from `first_id`.
#[derive(Debug, Clone, PartialEq)]
pub struct EventRecord {
    pub first_id: i64,
    pub span: i64,
    pub kind: String,
    /// When it was written (database clock), ns; None in rows of schema version 1.
    pub at_ns: Option<i64>,
    pub data: String,
}

/// A new job row: the job, its admission places and its first event.
#[derive(Debug, Clone)]
pub struct NewRow<'a> {
    pub job: &'a NewJob,
    pub queue_place: Option<i64>,
    pub client_place: Option<i64>,
    /// Admission bounds the insert rechecks (a replica may run with a smaller capacity than
    /// the places in use).
    pub admission: Option<Admission>,
}

/// Places in use: of the queue, and of one client.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PlacesUsed {
    pub queue: u64,
    pub client: u64,
}

/// A sweep row without its counts.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepBase {
    pub seq: i64,
    pub request_json: String,
    pub parameter: String,
    pub created_at_ns: i64,
    pub cancel_requested: bool,
    pub tenant: String,
}

/// Points of a sweep in one state: how many, latest finish, earliest expiry (ns).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StateStats {
    pub state: JobState,
    pub count: u64,
    pub max_finished_ns: Option<i64>,
    pub min_expires_ns: Option<i64>,
}

/// Which finished jobs retention looks at.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Doomed {
    /// Expired (`expires_at` before the time given).
    Expired,
    /// The oldest unexpired ones, at most this many.
    Oldest(u64),
}

/// What the database serializes (SQLite serializes every write anyway).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Serial {
    /// Sweep admissions: the unfinished-sweep bound (rare, large inserts).
    SweepAdmission,
}

/// One transaction's statements. See the module docs.
#[async_trait]
pub trait Tx: Send {
    /// Insert a queued job with its `queued` event, unless a unique key (the idempotency key,
    /// an admission place) is taken or the recheck of `row.admission` fails: then None.
    async fn insert_job(&mut self, row: &NewRow<'_>, notices: &[Notice]) -> StoreResult<Option<JobRow>>;
    /// Insert a sweep's row (`created_at` now) and its points, queued, each with its event.
    async fn insert_sweep(&mut self, sweep: &NewSweep, points: &[NewJob]) -> StoreResult<()>;
    /// Lock a job's row until the transaction ends.
    async fn lock_job(&mut self, id: Uuid) -> StoreResult<Option<JobRow>>;
    /// Lock the next queued job (highest priority, then oldest) that no other transaction has
    /// locked; with its scenario.
    async fn lock_next_queued(&mut self) -> StoreResult<Option<(JobRow, String)>>;
    /// Lock the running job of this claim, if there is one.
    async fn lock_claim(&mut self, claim: Uuid) -> StoreResult<Option<JobRow>>;
    /// Lock running jobs whose lease ended before now (every running job with `all`), skipping
    /// rows other transactions hold.
    async fn lock_expired(&mut self, all: bool) -> StoreResult<Vec<JobRow>>;
    /// Lock a sweep's points in `state`.
    async fn lock_sweep_points(&mut self, sweep: Uuid, state: JobState) -> StoreResult<Vec<JobRow>>;
    /// Apply `patch` (and append `events`, send `notices` at commit) if `guard` holds; the row
    /// after it, or None (nothing written) if the guard failed.
    async fn patch_job(
        &mut self,
        id: Uuid,
        guard: Guard,
        patch: &Patch,
        events: &[NewEvent],
        notices: &[Notice],
    ) -> StoreResult<Option<JobRow>>;
    /// Send notices at commit.
    async fn notify(&mut self, notices: &[Notice]) -> StoreResult<()>;
    async fn serialize(&mut self, what: Serial) -> StoreResult<()>;
    /// Lock a sweep's row; None if there is no such sweep.
    async fn lock_sweep(&mut self, id: Uuid) -> StoreResult<Option<SweepBase>>;
    async fn set_sweep_cancelled(&mut self, id: Uuid) -> StoreResult<()>;
    /// Delete jobs with their events and results.
    async fn delete_jobs(&mut self, ids: &[Uuid]) -> StoreResult<()>;
    /// Delete sweeps that have no points left.
    async fn delete_orphan_sweeps(&mut self) -> StoreResult<()>;
    /// A cheap write.
    async fn probe(&mut self) -> StoreResult<()>;

    /// The job of a stored idempotency key, with the fingerprint it was stored with.
    async fn job_by_key(&mut self, stored_key: &str) -> StoreResult<Option<(JobMeta, Option<String>)>>;
    async fn places_used(&mut self, client: Option<&str>) -> StoreResult<PlacesUsed>;
    /// A free place below `queue_capacity` (and of the client below `per_client`): the first
    /// free one from `from` (a random start the lifecycle picks, per capacity), wrapping round
    /// to 0. Found by walking the places index from the start to the first gap, so its cost is
    /// the run of taken places there, not the capacity.
    async fn free_places(
        &mut self,
        admission: Admission,
        client: Option<&str>,
        from: (i64, i64),
    ) -> StoreResult<(Option<i64>, Option<i64>)>;
    async fn get_job(&mut self, id: Uuid) -> StoreResult<Option<JobFull>>;
    async fn get_meta(&mut self, id: Uuid) -> StoreResult<Option<JobMeta>>;
    /// Jobs with `seq` below `below`, newest first, with their `seq`.
    async fn list_jobs(&mut self, filter: &JobFilter, below: i64, limit: usize) -> StoreResult<Vec<(JobMeta, i64)>>;
    /// Event rows holding an event id above `after`, oldest first.
    async fn event_rows(&mut self, id: Uuid, after: i64, limit: usize) -> StoreResult<Vec<EventRecord>>;
    async fn counts(&mut self) -> StoreResult<Vec<(JobState, u64)>>;
    /// Sweeps with a point queued or running.
    async fn unfinished_sweeps(&mut self) -> StoreResult<u64>;
    async fn sweep_base(&mut self, id: Uuid) -> StoreResult<Option<SweepBase>>;
    async fn sweep_stats(&mut self, id: Uuid) -> StoreResult<Vec<StateStats>>;
    async fn sweep_points(&mut self, id: Uuid, with_results: bool) -> StoreResult<Vec<SweepPointRow>>;
    /// Sweeps with `seq` below `below`, newest first (of `tenant` only, when given).
    async fn sweep_page(&mut self, below: i64, limit: usize, tenant: Option<&str>) -> StoreResult<Vec<(i64, Uuid)>>;
    /// Finished jobs retention may delete at `now` (never points of an unfinished sweep).
    async fn doomed(&mut self, which: Doomed, now: Ts) -> StoreResult<Vec<Uuid>>;
    async fn count_finished(&mut self) -> StoreResult<u64>;
}

/// Lifecycle work run in one transaction.
pub type Work = Box<dyn for<'t> FnOnce(&'t mut dyn Tx) -> BoxFuture<'t, StoreResult<()>> + Send>;

/// A backend: runs [`Work`] in transactions and delivers notices.
#[async_trait]
pub trait Driver: Send + Sync + 'static {
    /// Backend name used in errors and metrics (`sqlite`, `postgres`).
    fn name(&self) -> &'static str;
    /// Run `work` in one transaction of `mode`: committed if it returns Ok, else rolled back.
    async fn run(&self, mode: Mode, work: Work) -> StoreResult<()>;
    /// Notices of every replica's writes, from now on.
    fn notices(&self) -> tokio::sync::broadcast::Receiver<Notice>;
    /// Whether every running job belongs to a dead process when the store opens (SQLite's
    /// data-dir lock proves it), so it may be requeued at once.
    fn exclusive(&self) -> bool;
}
