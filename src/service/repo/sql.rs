//! The store's SQL, written once for both drivers.
//!
//! Each statement (and each rule it carries: the claim's order, when a lease has expired, the
//! admission re-check, the progress log's trim, what an unfinished sweep is, the free-place gap
//! walk, a [`Patch`] as SET clauses) is one function here, building its text and its arguments
//! in one [`Sql`]. The [`Dialect`] renders the few things the two databases spell differently:
//! placeholders (`?n` and `$n`, the latter cast so PostgreSQL never has to guess a type), the
//! database clock, row locks, and `MAX`/`GREATEST`. The drivers keep the connection, the
//! migrations, the mapping of [`Arg`]s and columns to their types, and how statements are
//! grouped into round trips (SQLite runs a few local statements where PostgreSQL sends one
//! data-modifying CTE).

use uuid::Uuid;

use super::driver::*;
use super::*;

/// The database clock of PostgreSQL, Unix ns: the transaction's start.
pub const PG_NOW: &str = "(EXTRACT(EPOCH FROM now()) * 1000000000)::bigint";

/// The columns a [`JobRow`] is read from, in this order ([`job_row`]).
pub const META_COLUMNS: &str = "id, state, created_at, started_at, finished_at, expires_at, progress_iteration, \
    progress_objective, progress_elapsed_ms, attempts, error, cancel_requested, sweep_id, sweep_index, request_id, \
    lease_owner, seq, claim_id, deadline, tenant";

/// How many columns [`META_COLUMNS`] holds (the next one is the first a statement adds).
pub const META_LEN: usize = 20;

/// Which database a statement is for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dialect {
    /// SQLite: its clock is the transaction's, bound as an argument.
    Sqlite { now_ns: i64 },
    Postgres,
}

/// An argument of a statement, mapped to its database type by the driver.
#[derive(Debug, Clone, PartialEq)]
pub enum Arg {
    Int(Option<i64>),
    Real(f64),
    Text(Option<String>),
    Bool(bool),
    Ints(Vec<i64>),
    Texts(Vec<String>),
    Bytes(Option<Vec<u8>>),
}

impl Arg {
    /// The PostgreSQL type of the argument's placeholder.
    fn pg_type(&self) -> &'static str {
        match self {
            Arg::Int(_) => "bigint",
            Arg::Real(_) => "double precision",
            Arg::Text(_) => "text",
            Arg::Bool(_) => "boolean",
            Arg::Ints(_) => "bigint[]",
            Arg::Texts(_) => "text[]",
            Arg::Bytes(_) => "bytea",
        }
    }
}

impl From<i64> for Arg {
    fn from(v: i64) -> Arg {
        Arg::Int(Some(v))
    }
}
impl From<Option<i64>> for Arg {
    fn from(v: Option<i64>) -> Arg {
        Arg::Int(v)
    }
}
impl From<f64> for Arg {
    fn from(v: f64) -> Arg {
        Arg::Real(v)
    }
}
impl From<bool> for Arg {
    fn from(v: bool) -> Arg {
        Arg::Bool(v)
    }
}
impl From<String> for Arg {
    fn from(v: String) -> Arg {
        Arg::Text(Some(v))
    }
}
impl From<&str> for Arg {
    fn from(v: &str) -> Arg {
        Arg::Text(Some(v.to_string()))
    }
}
impl From<Option<String>> for Arg {
    fn from(v: Option<String>) -> Arg {
        Arg::Text(v)
    }
}
impl From<Option<&str>> for Arg {
    fn from(v: Option<&str>) -> Arg {
        Arg::Text(v.map(str::to_string))
    }
}
impl From<Uuid> for Arg {
    fn from(v: Uuid) -> Arg {
        Arg::Text(Some(v.to_string()))
    }
}

/// A statement being built: its text and its arguments, numbered in the order they are added.
#[derive(Debug, Clone)]
pub struct Sql {
    pub dialect: Dialect,
    pub text: String,
    pub args: Vec<Arg>,
    /// SQLite's placeholder of the clock, once added (every use shares it).
    now: Option<String>,
}

/// A count or limit as stored (`u64` and `usize` values saturate).
pub fn int(n: u64) -> i64 {
    n.min(i64::MAX as u64) as i64
}

impl Sql {
    pub fn new(dialect: Dialect) -> Sql {
        Sql { dialect, text: String::new(), args: Vec::new(), now: None }
    }

    /// Add an argument; its placeholder.
    pub fn arg(&mut self, v: impl Into<Arg>) -> String {
        let v = v.into();
        self.args.push(v);
        let n = self.args.len();
        match self.dialect {
            Dialect::Sqlite { .. } => format!("?{n}"),
            Dialect::Postgres => format!("${n}::{}", self.args[n - 1].pg_type()),
        }
    }

    /// The database clock at this transaction, Unix ns.
    pub fn now(&mut self) -> String {
        match self.dialect {
            Dialect::Postgres => PG_NOW.to_string(),
            Dialect::Sqlite { now_ns } => {
                if self.now.is_none() {
                    self.now = Some(self.arg(now_ns));
                }
                self.now.clone().unwrap_or_default()
            }
        }
    }

    /// A time in the database's clock (None: NULL).
    pub fn at(&mut self, ts: Option<Ts>) -> String {
        match self.dialect {
            Dialect::Postgres => {
                let offset = self.arg(ts.map(Ts::offset_ns));
                format!("{PG_NOW} + {offset}")
            }
            Dialect::Sqlite { now_ns } => self.arg(ts.map(|t| now_ns.saturating_add(t.offset_ns()))),
        }
    }

    /// The row lock of a `SELECT` (SQLite's writer holds the database).
    pub fn for_update(&self) -> &'static str {
        match self.dialect {
            Dialect::Sqlite { .. } => "",
            Dialect::Postgres => " FOR UPDATE",
        }
    }

    /// The row lock of a `SELECT` that passes over rows other transactions hold.
    pub fn skip_locked(&self) -> &'static str {
        match self.dialect {
            Dialect::Sqlite { .. } => "",
            Dialect::Postgres => " FOR UPDATE SKIP LOCKED",
        }
    }

    /// The larger of two values.
    pub fn greatest(&self) -> &'static str {
        match self.dialect {
            Dialect::Sqlite { .. } => "MAX",
            Dialect::Postgres => "GREATEST",
        }
    }

    /// The columns of a [`JobRow`]: [`META_COLUMNS`], then in PostgreSQL the clock (SQLite's
    /// driver knows it already).
    pub fn job_columns(&self) -> String {
        match self.dialect {
            Dialect::Sqlite { .. } => META_COLUMNS.to_string(),
            Dialect::Postgres => format!("{META_COLUMNS}, {PG_NOW}"),
        }
    }

    fn with(mut self, text: String) -> Sql {
        self.text = text;
        self
    }
}

/// A state as an SQL literal, not an argument: a plan made for an argument could not use
/// PostgreSQL's partial index `jobs_claim` (`WHERE state = 'queued'`).
fn lit(state: JobState) -> String {
    format!("'{}'", state.as_str())
}

/// The unfinished states, as an SQL list: derived from [`JobState::is_terminal`], so a new state
/// needs no SQL.
fn unfinished_states() -> String {
    let states: Vec<String> = JobState::ALL.into_iter().filter(|s| !s.is_terminal()).map(lit).collect();
    states.join(", ")
}

/// A point of an unfinished sweep: one queued or running.
fn unfinished_point() -> String {
    format!("sweep_id IS NOT NULL AND state IN ({})", unfinished_states())
}

/// Sweeps with a point queued or running.
fn unfinished_sweep_ids() -> String {
    format!("SELECT DISTINCT sweep_id FROM jobs WHERE {}", unfinished_point())
}

/// Points of unfinished sweeps stay: the sweep's record needs them.
fn keep_live_sweeps() -> String {
    format!("(sweep_id IS NULL OR sweep_id NOT IN ({}))", unfinished_sweep_ids())
}

/// The claim's choice: the highest priority, then the oldest (`jobs_claim` serves it in order).
pub fn next_queued_clause() -> String {
    format!("WHERE state = {} ORDER BY priority DESC, seq ASC LIMIT 1", lit(JobState::Queued))
}

/// The next queued job, locked, with its scenario (the column after the job's).
pub fn lock_next_queued(d: Dialect) -> Sql {
    let s = Sql::new(d);
    let cols = s.job_columns();
    let text = format!("SELECT {cols}, scenario FROM jobs {}{}", next_queued_clause(), s.skip_locked());
    s.with(text)
}

/// `select` of the row with this `id`, locked (`lock`) or not.
fn by_id(d: Dialect, select: &str, id: Uuid, lock: bool) -> Sql {
    let mut s = Sql::new(d);
    let id = s.arg(id);
    let lock = if lock { s.for_update() } else { "" };
    let text = format!("{select} WHERE id = {id}{lock}");
    s.with(text)
}

/// One job, locked (`lock`) or not.
pub fn job(d: Dialect, id: Uuid, lock: bool) -> Sql {
    by_id(d, &format!("SELECT {} FROM jobs", Sql::new(d).job_columns()), id, lock)
}

/// One job with its scenario, its result as text and (PostgreSQL) compressed: the columns after
/// the job's.
pub fn job_full(d: Dialect, id: Uuid) -> Sql {
    let mut s = Sql::new(d);
    let cols = s.job_columns();
    let id = s.arg(id);
    let results = match d {
        Dialect::Sqlite { .. } => "r.result",
        Dialect::Postgres => "r.result, r.result_lz4",
    };
    let text = format!(
        "SELECT {cols}, scenario, {results} FROM jobs LEFT JOIN job_results r ON r.job_id = jobs.id WHERE jobs.id = {id}"
    );
    s.with(text)
}

/// The running job of a claim, locked. (Running jobs are few; only a replica that lost a
/// commit's answer asks.)
pub fn lock_claim(d: Dialect, claim: Uuid) -> Sql {
    let mut s = Sql::new(d);
    let cols = s.job_columns();
    let claim = s.arg(claim);
    let text = format!("SELECT {cols} FROM jobs WHERE state = {} AND claim_id = {claim}{}", lit(JobState::Running), s.for_update());
    s.with(text)
}

/// Running jobs whose lease ended before now (every running one with `all`), locked, skipping
/// rows other transactions hold (a run being finished, or reaped by another replica).
pub fn lock_expired(d: Dialect, all: bool) -> Sql {
    let mut s = Sql::new(d);
    let cols = s.job_columns();
    let all = s.arg(all);
    let now = s.now();
    let text = format!(
        "SELECT {cols} FROM jobs WHERE state = {} AND ({all} OR lease_expires_at < {now}) ORDER BY seq{}",
        lit(JobState::Running),
        s.skip_locked()
    );
    s.with(text)
}

/// A sweep's points in `state`, locked.
pub fn lock_sweep_points(d: Dialect, sweep: Uuid, state: JobState) -> Sql {
    let mut s = Sql::new(d);
    let cols = s.job_columns();
    let sweep = s.arg(sweep);
    let state = s.arg(state.as_str());
    let text = format!("SELECT {cols} FROM jobs WHERE sweep_id = {sweep} AND state = {state} ORDER BY seq{}", s.for_update());
    s.with(text)
}

/// Jobs below `below` (in `seq`), newest first.
pub fn list_jobs(d: Dialect, filter: &JobFilter, below: i64, limit: usize) -> Sql {
    let mut s = Sql::new(d);
    let cols = s.job_columns();
    let below = s.arg(below);
    let state = s.arg(filter.state.map(JobState::as_str));
    let sweep = s.arg(filter.sweep.map(|u| u.to_string()));
    let tenant = s.arg(filter.tenant.clone());
    let limit = s.arg(int(limit as u64));
    let text = format!(
        "SELECT {cols} FROM jobs WHERE seq < {below} AND ({state} IS NULL OR state = {state})
         AND ({sweep} IS NULL OR sweep_id = {sweep}) AND ({tenant} IS NULL OR tenant = {tenant}) ORDER BY seq DESC LIMIT {limit}"
    );
    s.with(text)
}

/// The job of a stored idempotency key, with the fingerprint (the column after the job's).
pub fn job_by_key(d: Dialect, stored_key: &str) -> Sql {
    let mut s = Sql::new(d);
    let cols = s.job_columns();
    let key = s.arg(stored_key);
    let text = format!("SELECT {cols}, fingerprint FROM jobs WHERE idempotency_key = {key}");
    s.with(text)
}

/// The event rows holding an id above `after`: `event_id, span, kind, at, data`.
pub fn event_rows(d: Dialect, id: Uuid, after: i64, limit: usize) -> Sql {
    let mut s = Sql::new(d);
    let (id, after, limit) = (s.arg(id), s.arg(after), s.arg(int(limit as u64)));
    let text = format!(
        "SELECT event_id, span, kind, at, data FROM job_events WHERE job_id = {id} AND event_id + span - 1 > {after}
         ORDER BY event_id LIMIT {limit}"
    );
    s.with(text)
}

/// Jobs per state: `state, count`.
pub fn counts(d: Dialect) -> Sql {
    Sql::new(d).with("SELECT state, COUNT(*) FROM jobs GROUP BY state".into())
}

/// How many sweeps have a point queued or running.
pub fn unfinished_sweeps(d: Dialect) -> Sql {
    Sql::new(d).with(format!("SELECT COUNT(DISTINCT sweep_id) FROM jobs WHERE {}", unfinished_point()))
}

/// How many jobs are finished.
pub fn count_finished(d: Dialect) -> Sql {
    Sql::new(d).with("SELECT COUNT(*) FROM jobs WHERE finished_at IS NOT NULL".into())
}

/// A sweep's row (`lock`ed or not): `seq, request, parameter, created_at, cancel_requested, tenant`.
pub fn sweep_base(d: Dialect, id: Uuid, lock: bool) -> Sql {
    by_id(d, "SELECT seq, request, parameter, created_at, cancel_requested, tenant FROM sweeps", id, lock)
}

/// A sweep's points per state: `state, count, max(finished_at), min(expires_at)`.
pub fn sweep_stats(d: Dialect, id: Uuid) -> Sql {
    let mut s = Sql::new(d);
    let id = s.arg(id);
    let text = format!("SELECT state, COUNT(*), MAX(finished_at), MIN(expires_at) FROM jobs WHERE sweep_id = {id} GROUP BY state");
    s.with(text)
}

/// A sweep's points in order: `index, id, state, error`, then the result columns of
/// [`job_full`] (NULL without `with_results`).
pub fn sweep_points(d: Dialect, id: Uuid, with_results: bool) -> Sql {
    let mut s = Sql::new(d);
    let id = s.arg(id);
    let (results, none) = match d {
        Dialect::Sqlite { .. } => ("r.result", "NULL"),
        Dialect::Postgres => ("r.result, r.result_lz4", "NULL::text, NULL::bytea"),
    };
    let text = if with_results {
        format!(
            "SELECT j.sweep_index, j.id, j.state, j.error, {results} FROM jobs j
             LEFT JOIN job_results r ON r.job_id = j.id WHERE j.sweep_id = {id} ORDER BY j.sweep_index"
        )
    } else {
        format!("SELECT sweep_index, id, state, error, {none} FROM jobs WHERE sweep_id = {id} ORDER BY sweep_index")
    };
    s.with(text)
}

/// Sweeps below `below` (in `seq`), newest first: `seq, id`.
pub fn sweep_page(d: Dialect, below: i64, limit: usize, tenant: Option<&str>) -> Sql {
    let mut s = Sql::new(d);
    let (below, tenant, limit) = (s.arg(below), s.arg(tenant), s.arg(int(limit as u64)));
    let text = format!("SELECT seq, id FROM sweeps WHERE seq < {below} AND ({tenant} IS NULL OR tenant = {tenant}) ORDER BY seq DESC LIMIT {limit}");
    s.with(text)
}

/// Finished jobs retention may delete at `now`, never points of an unfinished sweep: `id`.
pub fn doomed(d: Dialect, which: Doomed, now: Ts) -> Sql {
    let mut s = Sql::new(d);
    let now = s.at(Some(now));
    let keep = keep_live_sweeps();
    let text = match which {
        Doomed::Expired => format!("SELECT id FROM jobs WHERE finished_at IS NOT NULL AND expires_at < {now} AND {keep}"),
        Doomed::Oldest(n) => {
            let n = s.arg(int(n));
            format!(
                "SELECT id FROM jobs WHERE finished_at IS NOT NULL AND NOT (expires_at < {now}) AND {keep}
                 ORDER BY finished_at ASC, seq ASC LIMIT {n}"
            )
        }
    };
    s.with(text)
}

pub fn set_sweep_cancelled(d: Dialect, id: Uuid) -> Sql {
    let mut s = Sql::new(d);
    let (yes, id) = (s.arg(true), s.arg(id));
    let text = format!("UPDATE sweeps SET cancel_requested = {yes} WHERE id = {id}");
    s.with(text)
}

pub fn delete_orphan_sweeps(d: Dialect) -> Sql {
    Sql::new(d).with("DELETE FROM sweeps WHERE id NOT IN (SELECT DISTINCT sweep_id FROM jobs WHERE sweep_id IS NOT NULL)".into())
}

/// A cheap write.
pub fn probe(d: Dialect) -> Sql {
    let mut s = Sql::new(d);
    let now = s.now();
    let text = format!("INSERT INTO probe (id, at) VALUES (1, {now}) ON CONFLICT (id) DO UPDATE SET at = EXCLUDED.at");
    s.with(text)
}

/// How many admission places are taken: of the queue, and (with `client`) of the client.
pub fn places_used(d: Dialect, client: Option<&str>) -> Sql {
    let mut s = Sql::new(d);
    let client = s.arg(client);
    let text = format!(
        "SELECT (SELECT COUNT(*) FROM jobs WHERE queue_slot IS NOT NULL),
                (SELECT COUNT(*) FROM jobs WHERE client = {client} AND client_slot IS NOT NULL)"
    );
    s.with(text)
}

/// The first free place from `from` below `capacity`, else from 0 (the queue's, or with `client`
/// the client's), as a query of one column: a taken place's successor is a candidate, and the
/// index is walked in order from the start, so it reads the run of taken places there rather
/// than the capacity.
pub fn free_place(s: &mut Sql, capacity: i64, from: i64, client: Option<&str>) -> String {
    let (cap, from) = (s.arg(capacity), s.arg(from));
    let (col, mine, mine_j, mine_x, known) = match client {
        None => ("queue_slot", String::new(), String::new(), String::new(), String::new()),
        Some(c) => {
            let c = s.arg(c);
            (
                "client_slot",
                format!("client = {c} AND "),
                format!("j.client = {c} AND "),
                format!("x.client = {c} AND "),
                format!("{c} IS NOT NULL AND "),
            )
        }
    };
    let walk = |k: u8, lo: &str, hi: &str| {
        format!(
            "SELECT * FROM (
                 SELECT j.{col} + 1, {k} FROM jobs j WHERE {mine_j}j.{col} >= {lo} AND j.{col} + 1 < {hi}
                   AND NOT EXISTS (SELECT 1 FROM jobs x WHERE {mine_x}x.{col} = j.{col} + 1)
                 ORDER BY j.{col} LIMIT 1) AS w{k}"
        )
    };
    format!(
        "SELECT c.n FROM (
             SELECT {from} AS n, 0 AS k
             UNION ALL {}
             UNION ALL SELECT 0, 2
             UNION ALL {}
         ) AS c
         WHERE {known}c.n < {cap} AND NOT EXISTS (SELECT 1 FROM jobs WHERE {mine}{col} = c.n)
         ORDER BY c.k LIMIT 1",
        walk(1, &from, &cap),
        walk(3, "0", &from)
    )
}

/// The event that opens every job's log, and the id the next one takes.
pub const FIRST_EVENT: NewEvent = NewEvent::State(JobState::Queued);

pub fn first_event_next_id() -> i64 {
    1 + FIRST_EVENT.span()
}

/// The insert of a queued job, unless a unique key (the idempotency key, an admission place) is
/// taken or the re-check of `row.admission` fails: it inserts nothing then. Its first event is
/// [`FIRST_EVENT`] (the driver writes it; PostgreSQL in the same statement).
pub fn insert_job(s: &mut Sql, job: &NewJob, queue_place: Option<i64>, client_place: Option<i64>, admission: Option<Admission>) -> String {
    let (key, fingerprint) = match &job.idempotency {
        Some(k) => (Some(k.stored()), Some(k.fingerprint.clone())),
        None => (None, None),
    };
    let id = s.arg(job.id);
    let queued = s.arg(JobState::Queued.as_str());
    let priority = s.arg(job.priority.as_i64());
    let now = s.now();
    let request = s.arg(job.request_id.clone());
    let client = s.arg(job.client.clone());
    let key = s.arg(key);
    let fingerprint = s.arg(fingerprint);
    let sweep = s.arg(job.sweep.map(|(u, _)| u.to_string()));
    let index = s.arg(job.sweep.map(|(_, i)| i as i64));
    let deadline = s.at(job.deadline_in.map(Ts::After));
    let scenario = s.arg(job.scenario_json.clone());
    let queue_place = s.arg(queue_place);
    let client_place = s.arg(client_place);
    let next_event = s.arg(first_event_next_id());
    let tenant = s.arg(job.tenant.clone());
    let capacity = s.arg(admission.map(|a| int(a.queue_capacity)));
    let share = s.arg(admission.map(|a| int(a.per_client)));
    format!(
        "INSERT INTO jobs (id, state, priority, created_at, request_id, client, idempotency_key, fingerprint,
             sweep_id, sweep_index, deadline, scenario, queue_slot, client_slot, next_event_id, tenant)
         SELECT {id}, {queued}, {priority}, {now}, {request}, {client}, {key}, {fingerprint}, {sweep}, {index},
             {deadline}, {scenario}, {queue_place}, {client_place}, {next_event}, {tenant}
         WHERE ({capacity} IS NULL OR (SELECT COUNT(*) FROM jobs WHERE queue_slot IS NOT NULL) < {capacity})
           AND ({share} IS NULL OR {client} IS NULL
                OR (SELECT COUNT(*) FROM jobs WHERE client = {client} AND client_slot IS NOT NULL) < {share})
         ON CONFLICT DO NOTHING"
    )
}

/// Whether appending `events` may push progress rows out of the log (so [`trim_progress`] runs).
pub fn trims(events: &[NewEvent]) -> bool {
    events.iter().any(|e| matches!(e, NewEvent::Progress(_)))
}

/// The progress rows that fell out of the log of `job` once its next event id is `next`: the
/// log keeps [`EVENT_LOG_CAPACITY`] ids (state events are always kept).
pub fn trim_progress(s: &mut Sql, job: &str, next: &str) -> String {
    let capacity = s.arg(EVENT_LOG_CAPACITY as i64);
    format!("DELETE FROM job_events WHERE job_id = {job} AND kind = 'progress' AND event_id < {next} - {capacity}")
}

/// The UPDATE of a patch: `patch` as SET clauses (the next event id moved past `events_span`
/// ids), on the row `guard` allows. Without RETURNING (the drivers read back what they need).
pub fn patch_job(s: &mut Sql, id: Uuid, guard: Guard, patch: &Patch, events_span: i64) -> String {
    let span = s.arg(events_span);
    let mut sets = vec![format!("next_event_id = next_event_id + {span}")];
    if let Some(state) = patch.state {
        sets.push(format!("state = {}", s.arg(state.as_str())));
    }
    for (col, t) in [("started_at", patch.started_at), ("finished_at", patch.finished_at), ("expires_at", patch.expires_at)] {
        if t.is_some() {
            sets.push(format!("{col} = {}", s.at(t)));
        }
    }
    if patch.attempts_delta != 0 {
        let greatest = s.greatest();
        sets.push(format!("attempts = {greatest}(0, attempts + {})", s.arg(patch.attempts_delta)));
    }
    if let Some(e) = &patch.error {
        sets.push(format!("error = {}", s.arg(e.clone())));
    }
    if let Some(c) = patch.cancel_requested {
        sets.push(format!("cancel_requested = {}", s.arg(c)));
    }
    match &patch.lease {
        None => {}
        Some(Lease::Take { owner, claim, until }) => {
            sets.push(format!("lease_owner = {}", s.arg(owner.clone())));
            sets.push(format!("claim_id = {}", s.arg(*claim)));
            sets.push(format!("lease_expires_at = {}", s.at(Some(*until))));
        }
        Some(Lease::Renew(until)) => sets.push(format!("lease_expires_at = {}", s.at(Some(*until)))),
        Some(Lease::Clear) => sets.push("lease_owner = NULL, claim_id = NULL, lease_expires_at = NULL".into()),
    }
    if let Some(p) = &patch.progress {
        sets.push(format!("progress_iteration = {}", s.arg(int(p.iteration as u64))));
        sets.push(format!("progress_objective = {}", s.arg(p.objective_bps_hz)));
        sets.push(format!("progress_elapsed_ms = {}", s.arg(p.elapsed_ms)));
    }
    if patch.free_places {
        sets.push("queue_slot = NULL, client_slot = NULL".into());
    }
    let mut filter = format!("id = {}", s.arg(id));
    match guard {
        Guard::Locked => {}
        Guard::Claim { claim, unless_cancel_requested } => {
            filter.push_str(&format!(" AND state = {} AND claim_id = {}", lit(JobState::Running), s.arg(claim)));
            if unless_cancel_requested {
                filter.push_str(" AND NOT cancel_requested");
            }
        }
    }
    format!("UPDATE jobs SET {} WHERE {filter}", sets.join(", "))
}

/// The stored form of a job's id (or a sweep's), checked.
pub fn parse_uuid(store: &'static str, s: &str) -> StoreResult<Uuid> {
    Uuid::parse_str(s).map_err(|_| StoreError::Corrupt { store, detail: format!("bad job id `{s}`") })
}

/// The stored form of a state, checked.
pub fn parse_state(store: &'static str, s: &str) -> StoreResult<JobState> {
    JobState::parse(s).ok_or_else(|| StoreError::Corrupt { store, detail: format!("bad job state `{s}`") })
}

/// A row's columns as a driver reads them (its type mapping); a column that does not decode is
/// [`StoreError::Corrupt`].
pub trait Columns {
    fn text(&self, i: usize) -> StoreResult<Option<String>>;
    fn int(&self, i: usize) -> StoreResult<Option<i64>>;
    fn real(&self, i: usize) -> StoreResult<Option<f64>>;
    fn flag(&self, i: usize) -> StoreResult<bool>;
}

/// A [`JobRow`] from the columns of [`META_COLUMNS`], read at `now_ns` in the database's clock.
pub fn job_row(store: &'static str, r: &impl Columns, now_ns: i64) -> StoreResult<JobRow> {
    let null = |i: usize| StoreError::Corrupt { store, detail: format!("column {i} of a job is NULL") };
    let text = |i: usize| r.text(i)?.ok_or_else(|| null(i));
    let int = |i: usize| r.int(i)?.ok_or_else(|| null(i));
    let sweep = match (r.text(12)?, r.int(13)?) {
        (Some(s), Some(i)) => Some((parse_uuid(store, &s)?, i.clamp(0, u32::MAX as i64) as u32)),
        _ => None,
    };
    let progress = match (r.int(6)?, r.real(7)?, r.real(8)?) {
        (Some(i), Some(o), Some(e)) => Some(Progress { iteration: i.max(0) as usize, objective_bps_hz: o, elapsed_ms: e }),
        _ => None,
    };
    Ok(JobRow {
        meta: JobMeta {
            id: parse_uuid(store, &text(0)?)?,
            state: parse_state(store, &text(1)?)?,
            created_at: from_ns(int(2)?),
            started_at: r.int(3)?.map(from_ns),
            finished_at: r.int(4)?.map(from_ns),
            expires_at: r.int(5)?.map(from_ns),
            progress,
            attempts: int(9)?.clamp(0, u32::MAX as i64) as u32,
            error: r.text(10)?,
            cancel_requested: r.flag(11)?,
            sweep,
            request_id: r.text(14)?,
            lease_owner: r.text(15)?,
            tenant: text(19)?,
        },
        seq: int(16)?,
        claim: r.text(17)?.as_deref().map(|c| parse_uuid(store, c)).transpose()?,
        deadline_ns: r.int(18)?,
        now_ns,
    })
}
