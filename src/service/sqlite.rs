//! The durable job store: one embedded SQLite database (rusqlite, bundled SQLite).
//!
//! * The database is the source of truth. Every job is a row of `jobs`: id, expanded scenario
//!   JSON, state, times, latest progress, error, result JSON, attempt count, idempotency key and
//!   request fingerprint, and `expires_at`.
//! * `insert` commits before it returns, and `POST /v1/jobs` answers 202 only after that, so an
//!   acknowledged job survives `kill -9` right after the response.
//! * Every state change is written before anyone waiting on the job is woken; progress at most
//!   every [`super::jobs::PROGRESS_PERSIST_INTERVAL`] per job (and always with the final state).
//! * In memory: the unfinished jobs (they are at most queue capacity + workers, plus what was
//!   recovered at start), and a cache of finished jobs bounded by
//!   `min(max_stored_jobs, FINISHED_CACHE_MAX)`. Anything else is read from the database on
//!   demand (a finished job read back has a synthesised event log: final state + `done`).
//! * [`SqliteStore::recover`] re-queues `queued` jobs and resets `running` ones (they re-run from
//!   scratch; `attempts` counts starts). [`SqliteStore::sweep`] applies the retention.

use std::collections::{HashMap, VecDeque};
use std::path::Path;
use std::sync::{Arc, Mutex, Weak};
use std::time::Duration;

use rusqlite::{params, Connection, OptionalExtension, Row};
use time::OffsetDateTime;
use uuid::Uuid;

use super::jobs::{Job, JobSink, JobSnapshot, JobState, Progress, StoredJob};
use super::store::{IdempotencyEntry, JobStore, Page};

/// Largest number of finished jobs kept in memory (results can be megabytes each); the rest are
/// read back from the database when asked for.
pub const FINISHED_CACHE_MAX: usize = 256;

/// Longest retention honoured (100 years).
pub const MAX_TTL: Duration = Duration::from_secs(100 * 365 * 86_400);

/// File name of the database inside `--data-dir`.
pub const DB_FILE: &str = "isac-uav.sqlite3";

const SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS jobs (
    seq                INTEGER PRIMARY KEY AUTOINCREMENT,
    id                 TEXT NOT NULL UNIQUE,
    scenario           TEXT NOT NULL,
    state              TEXT NOT NULL,
    created_at         INTEGER NOT NULL,   -- Unix time, ns
    started_at         INTEGER,
    finished_at        INTEGER,
    expires_at         INTEGER,
    progress_iteration INTEGER,
    progress_objective REAL,
    progress_elapsed_ms REAL,
    error              TEXT,
    result             TEXT,               -- SolveResult JSON
    attempts           INTEGER NOT NULL DEFAULT 0,
    idempotency_key    TEXT UNIQUE,
    fingerprint        TEXT,
    request_id         TEXT
);
CREATE INDEX IF NOT EXISTS jobs_state_seq ON jobs(state, seq);
CREATE INDEX IF NOT EXISTS jobs_finished ON jobs(finished_at) WHERE finished_at IS NOT NULL;
CREATE INDEX IF NOT EXISTS jobs_expires ON jobs(expires_at) WHERE expires_at IS NOT NULL;
";

/// Columns read back, in this order, by [`stored_at`] (`result` last; it may be left out).
const COLUMNS: &str = "id, scenario, state, created_at, started_at, finished_at, progress_iteration, \
    progress_objective, progress_elapsed_ms, error, attempts, request_id";

fn ns(t: OffsetDateTime) -> i64 {
    // i64 nanoseconds reach the year 2262.
    t.unix_timestamp_nanos() as i64
}

fn from_ns(v: i64) -> OffsetDateTime {
    OffsetDateTime::from_unix_timestamp_nanos(v as i128).unwrap_or(OffsetDateTime::UNIX_EPOCH)
}

fn sql_err(e: rusqlite::Error) -> String {
    format!("job store: {e}")
}

#[derive(Default)]
struct Cache {
    /// Jobs not yet finished: the objects workers and watchers share.
    live: HashMap<Uuid, Arc<Job>>,
    /// Recently finished jobs, oldest first in `order`.
    finished: HashMap<Uuid, Arc<Job>>,
    order: VecDeque<Uuid>,
}

/// Jobs in an SQLite database (a file in `--data-dir`, or in memory for `:memory:`).
pub struct SqliteStore {
    me: Weak<SqliteStore>,
    conn: Mutex<Connection>,
    cache: Mutex<Cache>,
    ttl: Duration,
    max_stored_jobs: usize,
    cache_cap: usize,
}

impl SqliteStore {
    /// Open (creating if missing) `data_dir/isac-uav.sqlite3`; `":memory:"` for an in-memory
    /// database.
    pub fn open(data_dir: &str, ttl: Duration, max_stored_jobs: usize) -> Result<Arc<SqliteStore>, String> {
        let conn = if data_dir == ":memory:" {
            Connection::open_in_memory().map_err(sql_err)?
        } else {
            std::fs::create_dir_all(data_dir).map_err(|e| format!("cannot create data dir `{data_dir}`: {e}"))?;
            let path = Path::new(data_dir).join(DB_FILE);
            let conn = Connection::open(&path).map_err(|e| format!("cannot open `{}`: {e}", path.display()))?;
            // WAL: readers never block the writer. synchronous=FULL: in WAL mode every commit
            // fsyncs the WAL, so a committed insert (and hence a 202) survives power loss as well
            // as `kill -9`. NORMAL would survive a process crash too, but may lose the last
            // commits on power loss; the submit rate is low (one fsync per job plus ~4/s per
            // running job for progress), so FULL is affordable.
            let mode: String = conn.query_row("PRAGMA journal_mode = WAL", [], |r| r.get(0)).map_err(sql_err)?;
            if !mode.eq_ignore_ascii_case("wal") {
                tracing::warn!(mode = %mode, "SQLite did not switch to WAL");
            }
            conn
        };
        conn.execute_batch("PRAGMA synchronous = FULL; PRAGMA foreign_keys = ON;").map_err(sql_err)?;
        conn.busy_timeout(Duration::from_secs(5)).map_err(sql_err)?;
        conn.execute_batch(SCHEMA).map_err(sql_err)?;
        let max_stored_jobs = max_stored_jobs.max(1);
        // Timestamps are i64 ns (good to 2262): keep expiry times well inside that.
        let ttl = ttl.min(MAX_TTL);
        Ok(Arc::new_cyclic(|me| SqliteStore {
            me: me.clone(),
            conn: Mutex::new(conn),
            cache: Mutex::new(Cache::default()),
            ttl,
            max_stored_jobs,
            cache_cap: max_stored_jobs.min(FINISHED_CACHE_MAX),
        }))
    }

    fn conn(&self) -> std::sync::MutexGuard<'_, Connection> {
        self.conn.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn cache(&self) -> std::sync::MutexGuard<'_, Cache> {
        self.cache.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn sink(&self) -> Weak<dyn JobSink> {
        self.me.clone()
    }

    /// Jobs held in memory: (unfinished, finished cache).
    pub fn cached(&self) -> (usize, usize) {
        let c = self.cache();
        (c.live.len(), c.finished.len())
    }

    fn cached_job(&self, id: Uuid) -> Option<Arc<Job>> {
        let c = self.cache();
        c.live.get(&id).or_else(|| c.finished.get(&id)).cloned()
    }

    fn remember_finished(&self, cache: &mut Cache, job: Arc<Job>) {
        if cache.finished.insert(job.id, job.clone()).is_none() {
            cache.order.push_back(job.id);
        }
        while cache.order.len() > self.cache_cap {
            if let Some(old) = cache.order.pop_front() {
                cache.finished.remove(&old);
            }
        }
    }

    fn load(&self, id: Uuid, with_result: bool) -> Option<StoredJob> {
        let sql = format!(
            "SELECT {COLUMNS}{} FROM jobs WHERE id = ?1",
            if with_result { ", result" } else { "" }
        );
        let conn = self.conn();
        let row = conn.query_row(&sql, params![id.to_string()], |r| stored_at(r, 0, with_result));
        match row.optional() {
            Ok(found) => found.and_then(|s| s.ok()),
            Err(e) => {
                tracing::error!(error = %e, job_id = %id, "cannot read job");
                None
            }
        }
    }

    /// Build (and attach) a job object from a stored row.
    fn materialise(&self, stored: StoredJob) -> Arc<Job> {
        let job = Job::restore(stored);
        job.attach(self.sink(), Some(self.ttl));
        job
    }
}

/// Read a row selected with [`COLUMNS`] starting at column `off` (and `result` after them when
/// `with_result`). The outer `Result` is SQLite's, the inner one a corrupt row.
fn stored_at(r: &Row<'_>, off: usize, with_result: bool) -> rusqlite::Result<Result<StoredJob, String>> {
    Ok(build_stored(
        r.get(off)?,
        r.get(off + 1)?,
        r.get(off + 2)?,
        r.get(off + 3)?,
        r.get(off + 4)?,
        r.get(off + 5)?,
        r.get(off + 6)?,
        r.get(off + 7)?,
        r.get(off + 8)?,
        r.get(off + 9)?,
        r.get(off + 10)?,
        r.get(off + 11)?,
        if with_result { r.get(off + 12)? } else { None },
    ))
}

impl JobSink for SqliteStore {
    fn persist(&self, snap: &JobSnapshot<'_>) {
        let id = snap.id.to_string();
        let (p_iter, p_obj, p_ms) = match snap.progress {
            Some(p) => (Some(p.iteration as i64), Some(p.objective_bps_hz), Some(p.elapsed_ms)),
            None => (None, None, None),
        };
        let outcome = if snap.progress_only {
            self.conn().execute(
                "UPDATE jobs SET progress_iteration = ?2, progress_objective = ?3, progress_elapsed_ms = ?4 \
                 WHERE id = ?1",
                params![id, p_iter, p_obj, p_ms],
            )
        } else {
            let result = match snap.result.map(serde_json::to_string).transpose() {
                Ok(r) => r,
                Err(e) => {
                    tracing::error!(error = %e, job_id = %snap.id, "cannot serialise the result");
                    None
                }
            };
            let expires_at = snap.finished_at.map(|f| ns(f + self.ttl));
            self.conn().execute(
                "UPDATE jobs SET state = ?2, started_at = ?3, finished_at = ?4, expires_at = ?5, \
                 progress_iteration = ?6, progress_objective = ?7, progress_elapsed_ms = ?8, error = ?9, \
                 result = ?10, attempts = ?11 WHERE id = ?1",
                params![
                    id,
                    snap.state.as_str(),
                    snap.started_at.map(ns),
                    snap.finished_at.map(ns),
                    expires_at,
                    p_iter,
                    p_obj,
                    p_ms,
                    snap.error,
                    result,
                    snap.attempts as i64,
                ],
            )
        };
        if let Err(e) = outcome {
            tracing::error!(error = %e, job_id = %snap.id, "cannot persist job");
        }
        if snap.state.is_terminal() && !snap.progress_only {
            let mut cache = self.cache();
            if let Some(job) = cache.live.remove(&snap.id) {
                self.remember_finished(&mut cache, job);
            }
        }
    }
}

impl JobStore for SqliteStore {
    fn insert(&self, job: Arc<Job>, idempotency: Option<(String, String)>) -> Result<(), String> {
        let scenario = serde_json::to_string(&job.scenario).map_err(|e| e.to_string())?;
        let (key, fingerprint) = match idempotency {
            Some((k, f)) => (Some(k), Some(f)),
            None => (None, None),
        };
        // Read the job before taking the connection lock (lock order is always job → store).
        let (id, state, created_at, attempts) =
            (job.id.to_string(), job.state(), ns(job.created_at()), job.attempts() as i64);
        // Autocommit: when `execute` returns, the row is committed (and, with synchronous=FULL,
        // fsynced).
        self.conn()
            .execute(
                "INSERT INTO jobs (id, scenario, state, created_at, attempts, idempotency_key, fingerprint, request_id) \
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8)",
                params![id, scenario, state.as_str(), created_at, attempts, key, fingerprint, job.request_id],
            )
            .map_err(sql_err)?;
        job.attach(self.sink(), Some(self.ttl));
        self.cache().live.insert(job.id, job);
        Ok(())
    }

    fn remove(&self, id: Uuid) {
        if let Err(e) = self.conn().execute("DELETE FROM jobs WHERE id = ?1", params![id.to_string()]) {
            tracing::error!(error = %e, job_id = %id, "cannot delete job");
        }
        let mut c = self.cache();
        c.live.remove(&id);
        if c.finished.remove(&id).is_some() {
            c.order.retain(|j| *j != id);
        }
    }

    fn get(&self, id: Uuid) -> Option<Arc<Job>> {
        if let Some(job) = self.cached_job(id) {
            return Some(job);
        }
        let stored = self.load(id, true)?;
        let terminal = stored.state.is_terminal();
        let job = self.materialise(stored);
        let mut cache = self.cache();
        // Someone may have loaded it meanwhile: keep one object.
        if let Some(existing) = cache.live.get(&id).or_else(|| cache.finished.get(&id)) {
            return Some(existing.clone());
        }
        if terminal {
            self.remember_finished(&mut cache, job.clone());
        }
        Some(job)
    }

    fn idempotent(&self, key: &str) -> Option<IdempotencyEntry> {
        let row: Option<(String, String)> = self
            .conn()
            .query_row(
                "SELECT id, fingerprint FROM jobs WHERE idempotency_key = ?1",
                params![key],
                |r| Ok((r.get(0)?, r.get::<_, Option<String>>(1)?.unwrap_or_default())),
            )
            .optional()
            .unwrap_or_else(|e| {
                tracing::error!(error = %e, "cannot read idempotency key");
                None
            });
        let (id, fingerprint) = row?;
        let job = self.get(Uuid::parse_str(&id).ok()?)?;
        Some(IdempotencyEntry { fingerprint, job })
    }

    fn list(&self, state: Option<JobState>, limit: usize, cursor: Option<&str>) -> Result<Page, String> {
        let upper: i64 = match cursor {
            None => i64::MAX,
            Some(c) => c.parse().map_err(|_| format!("invalid cursor `{c}`"))?,
        };
        let limit = limit.max(1);
        let rows: Vec<(i64, Result<StoredJob, String>)> = {
            let conn = self.conn();
            let sql = format!(
                "SELECT seq, {COLUMNS} FROM jobs WHERE (?1 IS NULL OR state = ?1) AND seq < ?2 \
                 ORDER BY seq DESC LIMIT ?3"
            );
            let mut stmt = conn.prepare_cached(&sql).map_err(sql_err)?;
            let mapped = stmt
                .query_map(params![state.map(|s| s.as_str()), upper, (limit + 1) as i64], |r| {
                    let seq: i64 = r.get(0)?;
                    Ok((seq, stored_at(r, 1, false)?))
                })
                .map_err(sql_err)?;
            mapped.collect::<rusqlite::Result<_>>().map_err(sql_err)?
        };
        let more = rows.len() > limit;
        let mut jobs = Vec::with_capacity(limit);
        let mut last_seq = None;
        for (seq, stored) in rows.into_iter().take(limit) {
            last_seq = Some(seq);
            match stored {
                // The shared object when there is one (live progress); else a result-less copy.
                Ok(stored) => jobs.push(self.cached_job(stored.id).unwrap_or_else(|| self.materialise(stored))),
                Err(e) => tracing::error!(error = %e, "skipping unreadable job row"),
            }
        }
        let next_cursor = if more { last_seq.map(|s| s.to_string()) } else { None };
        Ok(Page { jobs, next_cursor })
    }

    fn count_by_state(&self) -> HashMap<JobState, usize> {
        let mut counts: HashMap<JobState, usize> = JobState::ALL.iter().map(|&s| (s, 0)).collect();
        let conn = self.conn();
        let Ok(mut stmt) = conn.prepare_cached("SELECT state, COUNT(*) FROM jobs GROUP BY state") else {
            return counts;
        };
        let rows = stmt.query_map([], |r| Ok((r.get::<_, String>(0)?, r.get::<_, i64>(1)?)));
        if let Ok(rows) = rows {
            for (state, n) in rows.flatten() {
                if let Some(s) = JobState::parse(&state) {
                    counts.insert(s, n.max(0) as usize);
                }
            }
        }
        counts
    }

    fn len(&self) -> usize {
        self.conn().query_row("SELECT COUNT(*) FROM jobs", [], |r| r.get::<_, i64>(0)).map(|n| n as usize).unwrap_or(0)
    }

    fn cached_jobs(&self) -> usize {
        let (live, finished) = self.cached();
        live + finished
    }

    fn recover(&self) -> Result<Vec<Arc<Job>>, String> {
        let stored: Vec<StoredJob> = {
            let mut conn = self.conn();
            let tx = conn.transaction().map_err(sql_err)?;
            let reset = tx
                .execute(
                    "UPDATE jobs SET state = 'queued', started_at = NULL, progress_iteration = NULL, \
                     progress_objective = NULL, progress_elapsed_ms = NULL WHERE state = 'running'",
                    [],
                )
                .map_err(sql_err)?;
            if reset > 0 {
                tracing::warn!(jobs = reset, "jobs were running when the server stopped; they run again");
            }
            let rows = {
                let mut stmt = tx
                    .prepare(&format!("SELECT {COLUMNS} FROM jobs WHERE state = 'queued' ORDER BY seq ASC"))
                    .map_err(sql_err)?;
                let mapped = stmt.query_map([], |r| stored_at(r, 0, false)).map_err(sql_err)?;
                mapped.collect::<rusqlite::Result<Vec<_>>>().map_err(sql_err)?
            };
            tx.commit().map_err(sql_err)?;
            rows.into_iter()
                .filter_map(|r| r.map_err(|e| tracing::error!(error = %e, "skipping unreadable job row")).ok())
                .collect()
        };
        let jobs: Vec<Arc<Job>> = stored.into_iter().map(|s| self.materialise(s)).collect();
        let mut cache = self.cache();
        for job in &jobs {
            cache.live.insert(job.id, job.clone());
        }
        Ok(jobs)
    }

    fn sweep(&self) -> Result<usize, String> {
        let now = ns(OffsetDateTime::now_utc());
        let removed: Vec<String> = {
            let mut conn = self.conn();
            let tx = conn.transaction().map_err(sql_err)?;
            let mut ids: Vec<String> = {
                let mut stmt = tx
                    .prepare("SELECT id FROM jobs WHERE expires_at IS NOT NULL AND expires_at <= ?1")
                    .map_err(sql_err)?;
                let rows = stmt.query_map(params![now], |r| r.get(0)).map_err(sql_err)?;
                rows.collect::<rusqlite::Result<_>>().map_err(sql_err)?
            };
            tx.execute("DELETE FROM jobs WHERE expires_at IS NOT NULL AND expires_at <= ?1", params![now])
                .map_err(sql_err)?;
            let finished: i64 = tx
                .query_row("SELECT COUNT(*) FROM jobs WHERE finished_at IS NOT NULL", [], |r| r.get(0))
                .map_err(sql_err)?;
            let excess = finished - self.max_stored_jobs as i64;
            if excess > 0 {
                let oldest: Vec<String> = {
                    let mut stmt = tx
                        .prepare(
                            "SELECT id FROM jobs WHERE finished_at IS NOT NULL ORDER BY finished_at ASC, seq ASC LIMIT ?1",
                        )
                        .map_err(sql_err)?;
                    let rows = stmt.query_map(params![excess], |r| r.get(0)).map_err(sql_err)?;
                    rows.collect::<rusqlite::Result<_>>().map_err(sql_err)?
                };
                for id in &oldest {
                    tx.execute("DELETE FROM jobs WHERE id = ?1", params![id]).map_err(sql_err)?;
                }
                ids.extend(oldest);
            }
            tx.commit().map_err(sql_err)?;
            ids
        };
        if !removed.is_empty() {
            let mut c = self.cache();
            for id in &removed {
                if let Ok(id) = Uuid::parse_str(id) {
                    if c.finished.remove(&id).is_some() {
                        c.order.retain(|j| *j != id);
                    }
                }
            }
            tracing::info!(jobs = removed.len(), "retention sweep deleted finished jobs");
        }
        Ok(removed.len())
    }
}

#[allow(clippy::too_many_arguments)]
fn build_stored(
    id: String,
    scenario: String,
    state: String,
    created_at: i64,
    started_at: Option<i64>,
    finished_at: Option<i64>,
    p_iter: Option<i64>,
    p_obj: Option<f64>,
    p_ms: Option<f64>,
    error: Option<String>,
    attempts: i64,
    request_id: Option<String>,
    result: Option<String>,
) -> Result<StoredJob, String> {
    let id = Uuid::parse_str(&id).map_err(|e| format!("bad id `{id}`: {e}"))?;
    let scenario = serde_json::from_str(&scenario).map_err(|e| format!("job {id}: bad scenario: {e}"))?;
    let state = JobState::parse(&state).ok_or_else(|| format!("job {id}: bad state `{state}`"))?;
    let result = match result {
        Some(text) => Some(serde_json::from_str(&text).map_err(|e| format!("job {id}: bad result: {e}"))?),
        None => None,
    };
    let progress = p_iter.map(|it| Progress {
        iteration: it.max(0) as usize,
        objective_bps_hz: p_obj.unwrap_or(f64::NAN),
        elapsed_ms: p_ms.unwrap_or(0.0),
    });
    Ok(StoredJob {
        id,
        scenario,
        request_id,
        state,
        created_at: from_ns(created_at),
        started_at: started_at.map(from_ns),
        finished_at: finished_at.map(from_ns),
        progress,
        error,
        result,
        attempts: attempts.max(0) as u32,
    })
}
