//! The embedded backend: one SQLite file in `--data-dir` (rusqlite, bundled SQLite), owned by one
//! process at a time.
//!
//! * WAL mode with `synchronous=FULL`: every commit fsyncs, so an acknowledged (committed) job
//!   survives `kill -9` and power loss.
//! * The data dir is locked (`isac-uav.lock`, an OS file lock that dies with the process): a
//!   second process refuses to start and the error names the holder. Hence at start every
//!   `running` row belongs to a dead process and [`Repository::reap`] with `all_running` may
//!   requeue it at once.
//! * Two connections: one writer, one reader (WAL readers never wait for the writer's fsync).
//!   Calls run on tokio's blocking pool.
//! * Results live in their own table, so listings never read them; memory is bounded by SQLite's
//!   page cache (`cache_size`), not by how many results exist.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{Read, Seek, Write};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use async_trait::async_trait;
use rusqlite::{params, Connection, ErrorCode, OptionalExtension, Row, Transaction, TransactionBehavior};
use time::OffsetDateTime;
use tokio::sync::broadcast;
use uuid::Uuid;

use super::*;
use crate::service::jobs::{JobState, Progress};

/// File name of the database inside `--data-dir`.
pub const DB_FILE: &str = "isac-uav.sqlite3";
/// File name of the data-dir lock.
pub const LOCK_FILE: &str = "isac-uav.lock";

const STORE: &str = "sqlite";

/// Versioned migrations, applied in order inside one transaction each; `schema_version` holds
/// the last one applied.
const MIGRATIONS: &[(i64, &str)] = &[(
    1,
    "
CREATE TABLE jobs (
    seq                 INTEGER PRIMARY KEY AUTOINCREMENT,
    id                  TEXT NOT NULL UNIQUE,
    state               TEXT NOT NULL,
    priority            INTEGER NOT NULL,
    created_at          INTEGER NOT NULL,
    started_at          INTEGER,
    finished_at         INTEGER,
    expires_at          INTEGER,
    progress_iteration  INTEGER,
    progress_objective  REAL,
    progress_elapsed_ms REAL,
    attempts            INTEGER NOT NULL DEFAULT 0,
    error               TEXT,
    cancel_requested    INTEGER NOT NULL DEFAULT 0,
    lease_owner         TEXT,
    lease_expires_at    INTEGER,
    next_event_id       INTEGER NOT NULL DEFAULT 1,
    request_id          TEXT,
    client              TEXT,
    idempotency_key     TEXT UNIQUE,
    fingerprint         TEXT,
    sweep_id            TEXT,
    sweep_index         INTEGER,
    deadline            INTEGER,
    scenario            TEXT NOT NULL
);
CREATE INDEX jobs_claim ON jobs(state, priority, seq);
CREATE INDEX jobs_sweep ON jobs(sweep_id, sweep_index);
CREATE INDEX jobs_finished ON jobs(finished_at) WHERE finished_at IS NOT NULL;
CREATE INDEX jobs_lease ON jobs(lease_expires_at) WHERE lease_expires_at IS NOT NULL;
CREATE TABLE job_results (
    job_id TEXT PRIMARY KEY,
    result TEXT NOT NULL
) WITHOUT ROWID;
CREATE TABLE job_events (
    job_id   TEXT NOT NULL,
    event_id INTEGER NOT NULL,
    kind     TEXT NOT NULL,
    data     TEXT NOT NULL,
    PRIMARY KEY (job_id, event_id)
) WITHOUT ROWID;
CREATE TABLE sweeps (
    seq              INTEGER PRIMARY KEY AUTOINCREMENT,
    id               TEXT NOT NULL UNIQUE,
    request          TEXT NOT NULL,
    parameter        TEXT NOT NULL,
    created_at       INTEGER NOT NULL,
    client           TEXT,
    cancel_requested INTEGER NOT NULL DEFAULT 0
);
CREATE TABLE probe (id INTEGER PRIMARY KEY, at INTEGER NOT NULL);
",
)];

fn map_err(e: rusqlite::Error) -> StoreError {
    use rusqlite::Error as E;
    match &e {
        E::SqliteFailure(f, _) => match f.code {
            ErrorCode::DatabaseCorrupt | ErrorCode::NotADatabase => {
                StoreError::Corrupt { store: STORE, detail: e.to_string() }
            }
            _ => StoreError::Unavailable { store: STORE, detail: e.to_string() },
        },
        E::FromSqlConversionFailure(..) | E::InvalidColumnType(..) | E::IntegralValueOutOfRange(..) => {
            StoreError::Corrupt { store: STORE, detail: e.to_string() }
        }
        _ => StoreError::Unavailable { store: STORE, detail: e.to_string() },
    }
}

fn corrupt(detail: impl Into<String>) -> StoreError {
    StoreError::Corrupt { store: STORE, detail: detail.into() }
}

/// The data-dir lock, held for the life of the repository.
struct DirLock {
    _file: File,
}

fn lock_data_dir(dir: &Path) -> StoreResult<DirLock> {
    let path = dir.join(LOCK_FILE);
    let mut file = File::options()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .map_err(|e| StoreError::Unavailable { store: STORE, detail: format!("cannot open `{}`: {e}", path.display()) })?;
    match file.try_lock() {
        Ok(()) => {}
        Err(std::fs::TryLockError::WouldBlock) => {
            let mut holder = String::new();
            let _ = file.read_to_string(&mut holder);
            let holder = holder.trim();
            return Err(StoreError::Locked(format!(
                "data dir `{}` is in use by another isac-uav process ({}); stop it, or give this one another --data-dir \
                 (several replicas share a store through --database-url)",
                dir.display(),
                if holder.is_empty() { "holder unknown" } else { holder }
            )));
        }
        Err(std::fs::TryLockError::Error(e)) => {
            return Err(StoreError::Unavailable { store: STORE, detail: format!("cannot lock `{}`: {e}", path.display()) })
        }
    }
    let started = OffsetDateTime::now_utc().format(&time::format_description::well_known::Rfc3339).unwrap_or_default();
    let _ = file.set_len(0);
    let _ = file.rewind();
    let _ = write!(file, "pid {}, started {started}", std::process::id());
    let _ = file.flush();
    Ok(DirLock { _file: file })
}

struct Conns {
    writer: Mutex<Connection>,
    /// None for `:memory:` (an in-memory database is private to its connection).
    reader: Option<Mutex<Connection>>,
}

/// Jobs in an SQLite database (a file in `--data-dir`, or in memory for `:memory:`).
pub struct SqliteRepo {
    conns: Arc<Conns>,
    notices: broadcast::Sender<Notice>,
    path: Option<PathBuf>,
    _lock: Option<DirLock>,
}

fn configure(conn: &Connection, file: bool) -> rusqlite::Result<()> {
    if file {
        // WAL: readers never block the writer. FULL: every commit (hence every 202) is fsynced.
        let mode: String = conn.query_row("PRAGMA journal_mode = WAL", [], |r| r.get(0))?;
        if !mode.eq_ignore_ascii_case("wal") {
            tracing::warn!(mode = %mode, "SQLite did not switch to WAL");
        }
    }
    // 16 MiB page cache per connection bounds the memory results can take.
    conn.execute_batch("PRAGMA synchronous = FULL; PRAGMA foreign_keys = ON; PRAGMA cache_size = -16384;")?;
    conn.busy_timeout(Duration::from_secs(5))?;
    Ok(())
}

fn migrate(conn: &mut Connection) -> rusqlite::Result<()> {
    conn.execute_batch("CREATE TABLE IF NOT EXISTS schema_version (version INTEGER NOT NULL)")?;
    let current: i64 = conn.query_row("SELECT COALESCE(MAX(version), 0) FROM schema_version", [], |r| r.get(0))?;
    // A data dir written before versioned migrations has an unversioned `jobs` table: move it
    // aside and carry its jobs over once the new schema exists.
    let legacy = current == 0
        && conn
            .query_row("SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = 'jobs'", [], |_| Ok(()))
            .optional()?
            .is_some();
    if legacy {
        conn.execute_batch(
            "ALTER TABLE jobs RENAME TO legacy_jobs;
             DROP INDEX IF EXISTS jobs_state_seq; DROP INDEX IF EXISTS jobs_finished; DROP INDEX IF EXISTS jobs_expires;",
        )?;
    }
    for (version, sql) in MIGRATIONS {
        if *version <= current {
            continue;
        }
        let tx = conn.transaction_with_behavior(TransactionBehavior::Immediate)?;
        tx.execute_batch(sql)?;
        tx.execute("INSERT INTO schema_version (version) VALUES (?1)", params![version])?;
        tx.commit()?;
    }
    if legacy {
        let tx = conn.transaction_with_behavior(TransactionBehavior::Immediate)?;
        // Unfinished legacy jobs become queued (a running one re-runs; its start stays counted).
        tx.execute_batch(
            "INSERT INTO jobs (id, state, priority, created_at, started_at, finished_at, expires_at,
                 progress_iteration, progress_objective, progress_elapsed_ms, attempts, error,
                 request_id, idempotency_key, fingerprint, scenario)
             SELECT id, CASE state WHEN 'running' THEN 'queued' ELSE state END, 1, created_at, started_at,
                 finished_at, expires_at, progress_iteration, progress_objective, progress_elapsed_ms,
                 attempts, error, request_id, idempotency_key, fingerprint, scenario
             FROM legacy_jobs ORDER BY seq;
             INSERT INTO job_results (job_id, result) SELECT id, result FROM legacy_jobs WHERE result IS NOT NULL;
             DROP TABLE legacy_jobs;",
        )?;
        tx.commit()?;
        tracing::info!("migrated jobs of an unversioned data dir");
    }
    Ok(())
}

impl SqliteRepo {
    /// Open (creating if missing) `data_dir/isac-uav.sqlite3` and lock the data dir;
    /// `":memory:"` for a private in-memory database.
    pub fn open(data_dir: &str) -> StoreResult<Arc<SqliteRepo>> {
        let (notices, _) = broadcast::channel(1024);
        if data_dir == ":memory:" {
            let mut conn = Connection::open_in_memory().map_err(map_err)?;
            configure(&conn, false).map_err(map_err)?;
            migrate(&mut conn).map_err(map_err)?;
            return Ok(Arc::new(SqliteRepo {
                conns: Arc::new(Conns { writer: Mutex::new(conn), reader: None }),
                notices,
                path: None,
                _lock: None,
            }));
        }
        let dir = Path::new(data_dir);
        std::fs::create_dir_all(dir).map_err(|e| StoreError::Unavailable {
            store: STORE,
            detail: format!("cannot create data dir `{data_dir}`: {e}"),
        })?;
        let lock = lock_data_dir(dir)?;
        let path = dir.join(DB_FILE);
        let open = |p: &Path| -> StoreResult<Connection> {
            let c = Connection::open(p).map_err(|e| StoreError::Unavailable {
                store: STORE,
                detail: format!("cannot open `{}`: {e}", p.display()),
            })?;
            configure(&c, true).map_err(map_err)?;
            Ok(c)
        };
        let mut writer = open(&path)?;
        migrate(&mut writer).map_err(map_err)?;
        let reader = open(&path)?;
        Ok(Arc::new(SqliteRepo {
            conns: Arc::new(Conns { writer: Mutex::new(writer), reader: Some(Mutex::new(reader)) }),
            notices,
            path: Some(path),
            _lock: Some(lock),
        }))
    }

    /// The database file (None in memory).
    pub fn path(&self) -> Option<&Path> {
        self.path.as_deref()
    }

    async fn write<T: Send + 'static>(
        &self,
        f: impl FnOnce(&Transaction<'_>) -> StoreResult<(T, Vec<Notice>)> + Send + 'static,
    ) -> StoreResult<T> {
        let conns = self.conns.clone();
        let (value, notices) = tokio::task::spawn_blocking(move || {
            let mut conn = conns.writer.lock().unwrap_or_else(|e| e.into_inner());
            let tx = conn.transaction_with_behavior(TransactionBehavior::Immediate).map_err(map_err)?;
            let out = f(&tx)?;
            tx.commit().map_err(map_err)?;
            Ok::<_, StoreError>(out)
        })
        .await
        .map_err(|e| StoreError::Unavailable { store: STORE, detail: format!("store task failed: {e}") })??;
        for n in notices {
            let _ = self.notices.send(n);
        }
        Ok(value)
    }

    async fn read<T: Send + 'static>(&self, f: impl FnOnce(&Connection) -> StoreResult<T> + Send + 'static) -> StoreResult<T> {
        let conns = self.conns.clone();
        tokio::task::spawn_blocking(move || {
            let lock = conns.reader.as_ref().unwrap_or(&conns.writer);
            let conn = lock.lock().unwrap_or_else(|e| e.into_inner());
            f(&conn)
        })
        .await
        .map_err(|e| StoreError::Unavailable { store: STORE, detail: format!("store task failed: {e}") })?
    }
}

fn now_ns() -> i64 {
    ns(OffsetDateTime::now_utc())
}

const META_COLUMNS: &str = "id, state, created_at, started_at, finished_at, expires_at, progress_iteration, \
    progress_objective, progress_elapsed_ms, attempts, error, cancel_requested, sweep_id, sweep_index, request_id, \
    lease_owner, seq";

fn parse_uuid(s: &str) -> StoreResult<Uuid> {
    Uuid::parse_str(s).map_err(|_| corrupt(format!("bad job id `{s}`")))
}

fn parse_state(s: &str) -> StoreResult<JobState> {
    JobState::parse(s).ok_or_else(|| corrupt(format!("bad job state `{s}`")))
}

/// A [`JobMeta`] from the columns of [`META_COLUMNS`] (and its `seq`).
fn meta_at(row: &Row<'_>) -> rusqlite::Result<StoreResult<(JobMeta, i64)>> {
    let id: String = row.get(0)?;
    let state: String = row.get(1)?;
    let it: Option<i64> = row.get(6)?;
    let obj: Option<f64> = row.get(7)?;
    let el: Option<f64> = row.get(8)?;
    let sweep_id: Option<String> = row.get(12)?;
    let sweep_index: Option<i64> = row.get(13)?;
    let created: i64 = row.get(2)?;
    let started: Option<i64> = row.get(3)?;
    let finished: Option<i64> = row.get(4)?;
    let expires: Option<i64> = row.get(5)?;
    let attempts: i64 = row.get(9)?;
    let error: Option<String> = row.get(10)?;
    let cancel: i64 = row.get(11)?;
    let request_id: Option<String> = row.get(14)?;
    let lease_owner: Option<String> = row.get(15)?;
    let seq: i64 = row.get(16)?;
    Ok((|| {
        let sweep = match (sweep_id, sweep_index) {
            (Some(s), Some(i)) => Some((parse_uuid(&s)?, i.max(0) as u32)),
            _ => None,
        };
        Ok((
            JobMeta {
                id: parse_uuid(&id)?,
                state: parse_state(&state)?,
                created_at: from_ns(created),
                started_at: started.map(from_ns),
                finished_at: finished.map(from_ns),
                expires_at: expires.map(from_ns),
                progress: match (it, obj, el) {
                    (Some(i), Some(o), Some(e)) => {
                        Some(Progress { iteration: i.max(0) as usize, objective_bps_hz: o, elapsed_ms: e })
                    }
                    _ => None,
                },
                attempts: attempts.clamp(0, u32::MAX as i64) as u32,
                error,
                cancel_requested: cancel != 0,
                sweep,
                request_id,
                lease_owner,
            },
            seq,
        ))
    })())
}

fn get_meta_tx(conn: &Connection, id: Uuid) -> StoreResult<Option<JobMeta>> {
    let sql = format!("SELECT {META_COLUMNS} FROM jobs WHERE id = ?1");
    let row = conn.query_row(&sql, params![id.to_string()], meta_at).optional().map_err(map_err)?;
    match row {
        None => Ok(None),
        Some(r) => Ok(Some(r?.0)),
    }
}

/// Append events to a job's log, numbering them from the row's counter, and trim old progress.
fn append_events(tx: &Transaction<'_>, id: Uuid, events: &[(EventKind, String)]) -> StoreResult<()> {
    if events.is_empty() {
        return Ok(());
    }
    let key = id.to_string();
    let next: i64 = tx
        .query_row("SELECT next_event_id FROM jobs WHERE id = ?1", params![key], |r| r.get(0))
        .map_err(map_err)?;
    {
        let mut stmt = tx
            .prepare_cached("INSERT INTO job_events (job_id, event_id, kind, data) VALUES (?1, ?2, ?3, ?4)")
            .map_err(map_err)?;
        for (i, (kind, data)) in events.iter().enumerate() {
            stmt.execute(params![key, next + i as i64, kind.as_str(), data]).map_err(map_err)?;
        }
    }
    let new_next = next + events.len() as i64;
    tx.execute("UPDATE jobs SET next_event_id = ?2 WHERE id = ?1", params![key, new_next]).map_err(map_err)?;
    if events.iter().any(|(k, _)| *k == EventKind::Progress) && new_next > EVENT_LOG_CAPACITY as i64 {
        tx.execute(
            "DELETE FROM job_events WHERE job_id = ?1 AND kind = 'progress' AND event_id < ?2",
            params![key, new_next - EVENT_LOG_CAPACITY as i64],
        )
        .map_err(map_err)?;
    }
    Ok(())
}

fn state_events(state: JobState, at: OffsetDateTime) -> Vec<(EventKind, String)> {
    let mut v = vec![(EventKind::State, state_event_data(state, at))];
    if state.is_terminal() {
        v.push((EventKind::Done, done_event_data(state)));
    }
    v
}

/// Does `owner` hold the running job's lease?
fn owns(tx: &Transaction<'_>, id: Uuid, owner: &str) -> StoreResult<Option<bool>> {
    let row: Option<(String, Option<String>, i64)> = tx
        .query_row(
            "SELECT state, lease_owner, cancel_requested FROM jobs WHERE id = ?1",
            params![id.to_string()],
            |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?)),
        )
        .optional()
        .map_err(map_err)?;
    Ok(match row {
        Some((state, Some(o), cancel)) if state == "running" && o == owner => Some(cancel != 0),
        _ => None,
    })
}

fn set_progress(tx: &Transaction<'_>, id: Uuid, p: &Progress) -> StoreResult<()> {
    tx.execute(
        "UPDATE jobs SET progress_iteration = ?2, progress_objective = ?3, progress_elapsed_ms = ?4 WHERE id = ?1",
        params![id.to_string(), p.iteration as i64, p.objective_bps_hz, p.elapsed_ms],
    )
    .map_err(map_err)?;
    Ok(())
}

fn cancel_queued(tx: &Transaction<'_>, id: Uuid, ttl: Duration) -> StoreResult<()> {
    let now = OffsetDateTime::now_utc();
    tx.execute(
        "UPDATE jobs SET state = 'cancelled', cancel_requested = 1, finished_at = ?2, expires_at = ?3 WHERE id = ?1",
        params![id.to_string(), ns(now), ns(now).saturating_add(dur_ns(ttl.min(MAX_TTL)))],
    )
    .map_err(map_err)?;
    append_events(tx, id, &state_events(JobState::Cancelled, now))
}

fn sweep_row(conn: &Connection, id: Uuid) -> StoreResult<Option<(SweepRow, i64)>> {
    let row: Option<(i64, String, String, i64, i64)> = conn
        .query_row(
            "SELECT seq, request, parameter, created_at, cancel_requested FROM sweeps WHERE id = ?1",
            params![id.to_string()],
            |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?, r.get(4)?)),
        )
        .optional()
        .map_err(map_err)?;
    let Some((seq, request_json, parameter, created, cancel)) = row else { return Ok(None) };
    let mut counts: BTreeMap<JobState, u64> = JobState::ALL.iter().map(|&s| (s, 0)).collect();
    let mut stmt = conn
        .prepare_cached(
            "SELECT state, COUNT(*), MAX(finished_at), MIN(expires_at) FROM jobs WHERE sweep_id = ?1 GROUP BY state",
        )
        .map_err(map_err)?;
    let mut rows = stmt.query(params![id.to_string()]).map_err(map_err)?;
    let mut finished_max: Option<i64> = None;
    let mut expires_min: Option<i64> = None;
    while let Some(r) = rows.next().map_err(map_err)? {
        let s: String = r.get(0).map_err(map_err)?;
        let n: i64 = r.get(1).map_err(map_err)?;
        let f: Option<i64> = r.get(2).map_err(map_err)?;
        let e: Option<i64> = r.get(3).map_err(map_err)?;
        *counts.entry(parse_state(&s)?).or_default() += n.max(0) as u64;
        finished_max = finished_max.max(f);
        expires_min = match (expires_min, e) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        };
    }
    let mut sweep = SweepRow {
        id,
        request_json,
        parameter,
        created_at: from_ns(created),
        cancel_requested: cancel != 0,
        counts,
        finished_at: None,
        expires_at: None,
    };
    if sweep.done() == sweep.total() {
        sweep.finished_at = finished_max.map(from_ns);
        sweep.expires_at = expires_min.map(from_ns);
    }
    Ok(Some((sweep, seq)))
}

#[async_trait]
impl Repository for SqliteRepo {
    fn backend(&self) -> &'static str {
        STORE
    }

    async fn insert(&self, job: NewJob, admission: Admission) -> StoreResult<Inserted> {
        self.write(move |tx| {
            if let Some((key, fingerprint)) = &job.idempotency {
                let existing: Option<(String, Option<String>)> = tx
                    .query_row("SELECT id, fingerprint FROM jobs WHERE idempotency_key = ?1", params![key], |r| {
                        Ok((r.get(0)?, r.get(1)?))
                    })
                    .optional()
                    .map_err(map_err)?;
                if let Some((id, fp)) = existing {
                    let meta = get_meta_tx(tx, parse_uuid(&id)?)?.ok_or_else(|| corrupt("idempotency row vanished"))?;
                    return Ok((
                        Inserted::Existing { job: meta, same_request: fp.as_deref() == Some(fingerprint.as_str()) },
                        vec![],
                    ));
                }
            }
            if job.sweep.is_none() {
                let queued: i64 = tx
                    .query_row("SELECT COUNT(*) FROM jobs WHERE state = 'queued' AND sweep_id IS NULL", [], |r| r.get(0))
                    .map_err(map_err)?;
                if queued as u64 >= admission.queue_capacity {
                    return Ok((Inserted::QueueFull, vec![]));
                }
                if let Some(client) = &job.client {
                    let mine: i64 = tx
                        .query_row(
                            "SELECT COUNT(*) FROM jobs WHERE state = 'queued' AND sweep_id IS NULL AND client = ?1",
                            params![client],
                            |r| r.get(0),
                        )
                        .map_err(map_err)?;
                    if mine as u64 >= admission.per_client {
                        return Ok((Inserted::ClientShareFull { share: admission.per_client }, vec![]));
                    }
                }
            }
            insert_row(tx, &job)?;
            let meta = get_meta_tx(tx, job.id)?.ok_or_else(|| corrupt("inserted row vanished"))?;
            Ok((Inserted::New(meta), vec![Notice::Queued, Notice::Job(job.id)]))
        })
        .await
    }

    async fn claim(&self, owner: &str, lease: Duration) -> StoreResult<Option<Claimed>> {
        let owner = owner.to_string();
        self.write(move |tx| {
            let row: Option<(String, String, i64, Option<String>, Option<i64>, i64)> = tx
                .query_row(
                    "SELECT id, scenario, attempts, request_id, deadline, cancel_requested FROM jobs
                     WHERE state = 'queued' ORDER BY priority DESC, seq ASC LIMIT 1",
                    [],
                    |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?, r.get(4)?, r.get(5)?)),
                )
                .optional()
                .map_err(map_err)?;
            let Some((id, scenario_json, attempts, request_id, deadline, cancel)) = row else { return Ok((None, vec![])) };
            let uuid = parse_uuid(&id)?;
            let now = OffsetDateTime::now_utc();
            let attempt = attempts.max(0) + 1;
            tx.execute(
                "UPDATE jobs SET state = 'running', started_at = ?2, attempts = ?3, lease_owner = ?4,
                     lease_expires_at = ?5 WHERE id = ?1",
                params![id, ns(now), attempt, owner, ns(now).saturating_add(dur_ns(lease))],
            )
            .map_err(map_err)?;
            append_events(tx, uuid, &state_events(JobState::Running, now))?;
            let mut notices = vec![Notice::Job(uuid)];
            if let Some(sweep) = sweep_of(tx, uuid)? {
                notices.push(Notice::Sweep(sweep));
            }
            Ok((
                Some(Claimed {
                    id: uuid,
                    scenario_json,
                    attempt: attempt.clamp(0, u32::MAX as i64) as u32,
                    request_id,
                    deadline: deadline.map(from_ns),
                    cancel_requested: cancel != 0,
                }),
                notices,
            ))
        })
        .await
    }

    async fn heartbeat(&self, id: Uuid, owner: &str, lease: Duration) -> StoreResult<Owned> {
        let owner = owner.to_string();
        self.write(move |tx| {
            let Some(cancel) = owns(tx, id, &owner)? else { return Ok((Owned::Lost, vec![])) };
            tx.execute(
                "UPDATE jobs SET lease_expires_at = ?2 WHERE id = ?1",
                params![id.to_string(), now_ns().saturating_add(dur_ns(lease))],
            )
            .map_err(map_err)?;
            Ok((Owned::Yes { cancel_requested: cancel }, vec![]))
        })
        .await
    }

    async fn progress(&self, id: Uuid, owner: &str, progress: &[Progress]) -> StoreResult<Owned> {
        let owner = owner.to_string();
        let progress = progress.to_vec();
        self.write(move |tx| {
            let Some(cancel) = owns(tx, id, &owner)? else { return Ok((Owned::Lost, vec![])) };
            let Some(last) = progress.last() else { return Ok((Owned::Yes { cancel_requested: cancel }, vec![])) };
            set_progress(tx, id, last)?;
            let events: Vec<_> = progress.iter().map(|p| (EventKind::Progress, progress_event_data(p))).collect();
            append_events(tx, id, &events)?;
            Ok((Owned::Yes { cancel_requested: cancel }, vec![Notice::Job(id)]))
        })
        .await
    }

    async fn finish(&self, id: Uuid, owner: &str, finish: Finish) -> StoreResult<Owned> {
        let owner = owner.to_string();
        self.write(move |tx| {
            if owns(tx, id, &owner)?.is_none() {
                return Ok((Owned::Lost, vec![]));
            }
            let now = OffsetDateTime::now_utc();
            if let Some(p) = &finish.progress {
                set_progress(tx, id, p)?;
            }
            tx.execute(
                "UPDATE jobs SET state = ?2, finished_at = ?3, expires_at = ?4, error = ?5, lease_owner = NULL,
                     lease_expires_at = NULL WHERE id = ?1",
                params![
                    id.to_string(),
                    finish.state.as_str(),
                    ns(now),
                    ns(now).saturating_add(dur_ns(finish.ttl.min(MAX_TTL))),
                    finish.error
                ],
            )
            .map_err(map_err)?;
            if let Some(result) = &finish.result_json {
                tx.execute(
                    "INSERT OR REPLACE INTO job_results (job_id, result) VALUES (?1, ?2)",
                    params![id.to_string(), result],
                )
                .map_err(map_err)?;
            }
            append_events(tx, id, &state_events(finish.state, now))?;
            let mut notices = vec![Notice::Job(id)];
            if let Some(sweep) = sweep_of(tx, id)? {
                notices.push(Notice::Sweep(sweep));
            }
            Ok((Owned::Yes { cancel_requested: false }, notices))
        })
        .await
    }

    async fn release(&self, id: Uuid, owner: &str, progress: Option<Progress>) -> StoreResult<Owned> {
        let owner = owner.to_string();
        self.write(move |tx| {
            let Some(cancel) = owns(tx, id, &owner)? else { return Ok((Owned::Lost, vec![])) };
            if let Some(p) = &progress {
                set_progress(tx, id, p)?;
            }
            tx.execute(
                "UPDATE jobs SET state = 'queued', lease_owner = NULL, lease_expires_at = NULL WHERE id = ?1",
                params![id.to_string()],
            )
            .map_err(map_err)?;
            append_events(tx, id, &state_events(JobState::Queued, OffsetDateTime::now_utc()))?;
            Ok((Owned::Yes { cancel_requested: cancel }, vec![Notice::Queued, Notice::Job(id)]))
        })
        .await
    }

    async fn request_cancel(&self, id: Uuid, ttl: Duration) -> StoreResult<Option<CancelOutcome>> {
        self.write(move |tx| {
            let Some(meta) = get_meta_tx(tx, id)? else { return Ok((None, vec![])) };
            let mut notices = vec![];
            if let Some((s, _)) = meta.sweep {
                notices.push(Notice::Sweep(s));
            }
            let outcome = match meta.state {
                JobState::Queued => {
                    cancel_queued(tx, id, ttl)?;
                    notices.push(Notice::Job(id));
                    CancelOutcome::Cancelled(get_meta_tx(tx, id)?.ok_or_else(|| corrupt("row vanished"))?)
                }
                JobState::Running => {
                    tx.execute("UPDATE jobs SET cancel_requested = 1 WHERE id = ?1", params![id.to_string()])
                        .map_err(map_err)?;
                    notices.push(Notice::Cancel(id));
                    CancelOutcome::Requested(get_meta_tx(tx, id)?.ok_or_else(|| corrupt("row vanished"))?)
                }
                _ => CancelOutcome::Finished(meta),
            };
            Ok((Some(outcome), notices))
        })
        .await
    }

    async fn reap(&self, max_attempts: u32, ttl: Duration, all_running: bool) -> StoreResult<Reaped> {
        self.write(move |tx| {
            let now = OffsetDateTime::now_utc();
            let ids: Vec<(String, i64)> = {
                let mut stmt = tx
                    .prepare_cached(
                        "SELECT id, attempts FROM jobs WHERE state = 'running' AND (?1 OR lease_expires_at < ?2) ORDER BY seq",
                    )
                    .map_err(map_err)?;
                let rows = stmt
                    .query_map(params![all_running, ns(now)], |r| Ok((r.get(0)?, r.get(1)?)))
                    .map_err(map_err)?;
                rows.collect::<Result<_, _>>().map_err(map_err)?
            };
            let mut reaped = Reaped::default();
            let mut notices = vec![];
            for (id, attempts) in ids {
                let uuid = parse_uuid(&id)?;
                if attempts >= max_attempts as i64 {
                    tx.execute(
                        "UPDATE jobs SET state = 'failed', finished_at = ?2, expires_at = ?3, lease_owner = NULL,
                             lease_expires_at = NULL, error = ?4 WHERE id = ?1",
                        params![
                            id,
                            ns(now),
                            ns(now).saturating_add(dur_ns(ttl.min(MAX_TTL))),
                            format!(
                                "abandoned after {attempts} starts: the replica running it stopped (crashed or lost the \
                                 store) each time; --max-attempts is {max_attempts}"
                            )
                        ],
                    )
                    .map_err(map_err)?;
                    append_events(tx, uuid, &state_events(JobState::Failed, now))?;
                    reaped.failed.push(uuid);
                } else {
                    tx.execute(
                        "UPDATE jobs SET state = 'queued', lease_owner = NULL, lease_expires_at = NULL WHERE id = ?1",
                        params![id],
                    )
                    .map_err(map_err)?;
                    append_events(tx, uuid, &state_events(JobState::Queued, now))?;
                    reaped.requeued.push(uuid);
                }
                notices.push(Notice::Job(uuid));
                if let Some(s) = sweep_of(tx, uuid)? {
                    notices.push(Notice::Sweep(s));
                }
            }
            if !reaped.requeued.is_empty() {
                notices.push(Notice::Queued);
            }
            Ok((reaped, notices))
        })
        .await
    }

    async fn get(&self, id: Uuid) -> StoreResult<Option<JobFull>> {
        self.read(move |conn| {
            let Some(meta) = get_meta_tx(conn, id)? else { return Ok(None) };
            let scenario_json: String = conn
                .query_row("SELECT scenario FROM jobs WHERE id = ?1", params![id.to_string()], |r| r.get(0))
                .map_err(map_err)?;
            let result_json: Option<String> = conn
                .query_row("SELECT result FROM job_results WHERE job_id = ?1", params![id.to_string()], |r| r.get(0))
                .optional()
                .map_err(map_err)?;
            Ok(Some(JobFull { meta, scenario_json, result_json }))
        })
        .await
    }

    async fn get_meta(&self, id: Uuid) -> StoreResult<Option<JobMeta>> {
        self.read(move |conn| get_meta_tx(conn, id)).await
    }

    async fn list(&self, filter: &JobFilter, limit: usize, cursor: Option<&str>) -> StoreResult<Page<JobMeta>> {
        let below = parse_cursor(cursor)?.unwrap_or(i64::MAX);
        let state = filter.state.map(|s| s.as_str().to_string());
        let sweep = filter.sweep.map(|s| s.to_string());
        let limit = limit.max(1);
        self.read(move |conn| {
            let sql = format!(
                "SELECT {META_COLUMNS} FROM jobs WHERE seq < ?1 AND (?2 IS NULL OR state = ?2)
                 AND (?3 IS NULL OR sweep_id = ?3) ORDER BY seq DESC LIMIT ?4"
            );
            let mut stmt = conn.prepare_cached(&sql).map_err(map_err)?;
            let rows = stmt.query_map(params![below, state, sweep, limit as i64 + 1], meta_at).map_err(map_err)?;
            let mut items = Vec::new();
            let mut last_seq = None;
            let mut more = false;
            for r in rows {
                let (meta, seq) = r.map_err(map_err)??;
                if items.len() == limit {
                    more = true;
                    break;
                }
                items.push(meta);
                last_seq = Some(seq);
            }
            Ok(Page { items, next_cursor: if more { last_seq.map(|s| s.to_string()) } else { None } })
        })
        .await
    }

    async fn events_after(&self, id: Uuid, after: u64, limit: usize) -> StoreResult<Vec<StoredEvent>> {
        self.read(move |conn| {
            let mut stmt = conn
                .prepare_cached(
                    "SELECT event_id, kind, data FROM job_events WHERE job_id = ?1 AND event_id > ?2
                     ORDER BY event_id LIMIT ?3",
                )
                .map_err(map_err)?;
            let rows = stmt
                .query_map(params![id.to_string(), after.min(i64::MAX as u64) as i64, limit.max(1) as i64], |r| {
                    Ok((r.get::<_, i64>(0)?, r.get::<_, String>(1)?, r.get::<_, String>(2)?))
                })
                .map_err(map_err)?;
            let mut out = Vec::new();
            for r in rows {
                let (eid, kind, data) = r.map_err(map_err)?;
                let kind = EventKind::parse(&kind).ok_or_else(|| corrupt(format!("bad event kind `{kind}`")))?;
                out.push(StoredEvent { id: eid.max(0) as u64, kind, data });
            }
            Ok(out)
        })
        .await
    }

    async fn counts(&self) -> StoreResult<BTreeMap<JobState, u64>> {
        self.read(|conn| {
            let mut counts: BTreeMap<JobState, u64> = JobState::ALL.iter().map(|&s| (s, 0)).collect();
            let mut stmt = conn.prepare_cached("SELECT state, COUNT(*) FROM jobs GROUP BY state").map_err(map_err)?;
            let rows = stmt.query_map([], |r| Ok((r.get::<_, String>(0)?, r.get::<_, i64>(1)?))).map_err(map_err)?;
            for r in rows {
                let (s, n) = r.map_err(map_err)?;
                *counts.entry(parse_state(&s)?).or_default() += n.max(0) as u64;
            }
            Ok(counts)
        })
        .await
    }

    async fn insert_sweep(&self, sweep: NewSweep, points: Vec<NewJob>, max_unfinished: u64) -> StoreResult<SweepInserted> {
        self.write(move |tx| {
            let unfinished: i64 = tx
                .query_row(
                    "SELECT COUNT(DISTINCT sweep_id) FROM jobs WHERE sweep_id IS NOT NULL AND state IN ('queued', 'running')",
                    [],
                    |r| r.get(0),
                )
                .map_err(map_err)?;
            if unfinished as u64 >= max_unfinished {
                return Ok((SweepInserted::TooMany, vec![]));
            }
            tx.execute(
                "INSERT INTO sweeps (id, request, parameter, created_at, client) VALUES (?1, ?2, ?3, ?4, ?5)",
                params![sweep.id.to_string(), sweep.request_json, sweep.parameter, ns(sweep.created_at), sweep.client],
            )
            .map_err(map_err)?;
            for p in &points {
                insert_row(tx, p)?;
            }
            let row = sweep_row(tx, sweep.id)?.ok_or_else(|| corrupt("inserted sweep vanished"))?.0;
            Ok((SweepInserted::New(row), vec![Notice::Queued, Notice::Sweep(sweep.id)]))
        })
        .await
    }

    async fn get_sweep(&self, id: Uuid) -> StoreResult<Option<SweepRow>> {
        self.read(move |conn| Ok(sweep_row(conn, id)?.map(|(s, _)| s))).await
    }

    async fn sweep_points(&self, id: Uuid, with_results: bool) -> StoreResult<Vec<SweepPointRow>> {
        self.read(move |conn| {
            let sql = if with_results {
                "SELECT j.sweep_index, j.id, j.state, j.error, r.result FROM jobs j
                 LEFT JOIN job_results r ON r.job_id = j.id WHERE j.sweep_id = ?1 ORDER BY j.sweep_index"
            } else {
                "SELECT sweep_index, id, state, error, NULL FROM jobs WHERE sweep_id = ?1 ORDER BY sweep_index"
            };
            let mut stmt = conn.prepare_cached(sql).map_err(map_err)?;
            let rows = stmt
                .query_map(params![id.to_string()], |r| {
                    Ok((
                        r.get::<_, i64>(0)?,
                        r.get::<_, String>(1)?,
                        r.get::<_, String>(2)?,
                        r.get::<_, Option<String>>(3)?,
                        r.get::<_, Option<String>>(4)?,
                    ))
                })
                .map_err(map_err)?;
            let mut out = Vec::new();
            for r in rows {
                let (index, job, state, error, result_json) = r.map_err(map_err)?;
                out.push(SweepPointRow {
                    index: index.max(0) as u32,
                    job_id: parse_uuid(&job)?,
                    state: parse_state(&state)?,
                    error,
                    result_json,
                });
            }
            Ok(out)
        })
        .await
    }

    async fn list_sweeps(&self, filter: &SweepFilter, limit: usize, cursor: Option<&str>) -> StoreResult<Page<SweepRow>> {
        let below = parse_cursor(cursor)?.unwrap_or(i64::MAX);
        let want = filter.state;
        let limit = limit.max(1);
        self.read(move |conn| {
            // The state is derived from the points, so the filter applies after the counts; scan
            // in pages of ids to keep each step bounded.
            let mut items = Vec::new();
            let mut cursor = below;
            let mut next_cursor = None;
            'outer: loop {
                let ids: Vec<(i64, String)> = {
                    let mut stmt =
                        conn.prepare_cached("SELECT seq, id FROM sweeps WHERE seq < ?1 ORDER BY seq DESC LIMIT 256").map_err(map_err)?;
                    let rows = stmt.query_map(params![cursor], |r| Ok((r.get(0)?, r.get(1)?))).map_err(map_err)?;
                    rows.collect::<Result<_, _>>().map_err(map_err)?
                };
                if ids.is_empty() {
                    break;
                }
                for (seq, id) in ids {
                    cursor = seq;
                    let Some((row, _)) = sweep_row(conn, parse_uuid(&id)?)? else { continue };
                    if want.is_some_and(|w| row.state() != w) {
                        continue;
                    }
                    if items.len() == limit {
                        next_cursor = Some((seq + 1).to_string());
                        break 'outer;
                    }
                    items.push(row);
                }
            }
            Ok(Page { items, next_cursor })
        })
        .await
    }

    async fn cancel_sweep(&self, id: Uuid, ttl: Duration) -> StoreResult<Option<SweepRow>> {
        self.write(move |tx| {
            // A finished sweep is left as it is (like a finished job): flagging it would turn
            // its derived state from succeeded into cancelled after the fact.
            let Some((row, _)) = sweep_row(tx, id)? else { return Ok((None, vec![])) };
            if row.done() == row.total() {
                return Ok((Some(row), vec![]));
            }
            tx.execute("UPDATE sweeps SET cancel_requested = 1 WHERE id = ?1", params![id.to_string()]).map_err(map_err)?;
            let queued: Vec<String> = {
                let mut stmt = tx
                    .prepare_cached("SELECT id FROM jobs WHERE sweep_id = ?1 AND state = 'queued'")
                    .map_err(map_err)?;
                let rows = stmt.query_map(params![id.to_string()], |r| r.get(0)).map_err(map_err)?;
                rows.collect::<Result<_, _>>().map_err(map_err)?
            };
            let mut notices = vec![Notice::Sweep(id)];
            for j in queued {
                let uuid = parse_uuid(&j)?;
                cancel_queued(tx, uuid, ttl)?;
                notices.push(Notice::Job(uuid));
            }
            let running: Vec<String> = {
                let mut stmt = tx
                    .prepare_cached("SELECT id FROM jobs WHERE sweep_id = ?1 AND state = 'running'")
                    .map_err(map_err)?;
                let rows = stmt.query_map(params![id.to_string()], |r| r.get(0)).map_err(map_err)?;
                rows.collect::<Result<_, _>>().map_err(map_err)?
            };
            for j in running {
                tx.execute("UPDATE jobs SET cancel_requested = 1 WHERE id = ?1", params![j]).map_err(map_err)?;
                notices.push(Notice::Cancel(parse_uuid(&j)?));
            }
            let row = sweep_row(tx, id)?.ok_or_else(|| corrupt("sweep vanished"))?.0;
            Ok((Some(row), notices))
        })
        .await
    }

    async fn retention(&self, retention: Retention) -> StoreResult<u64> {
        self.write(move |tx| {
            let now = now_ns();
            // Points of unfinished sweeps stay: the sweep's record needs them.
            let keep_live_sweeps = "(sweep_id IS NULL OR sweep_id NOT IN
                 (SELECT DISTINCT sweep_id FROM jobs WHERE sweep_id IS NOT NULL AND state IN ('queued', 'running')))";
            let mut doomed: Vec<String> = {
                let sql = format!(
                    "SELECT id FROM jobs WHERE finished_at IS NOT NULL AND expires_at < ?1 AND {keep_live_sweeps}"
                );
                let mut stmt = tx.prepare(&sql).map_err(map_err)?;
                let rows = stmt.query_map(params![now], |r| r.get(0)).map_err(map_err)?;
                rows.collect::<Result<_, _>>().map_err(map_err)?
            };
            let finished: i64 = tx
                .query_row("SELECT COUNT(*) FROM jobs WHERE finished_at IS NOT NULL", [], |r| r.get(0))
                .map_err(map_err)?;
            let over = (finished.max(0) as u64).saturating_sub(doomed.len() as u64).saturating_sub(retention.max_jobs);
            if over > 0 {
                let sql = format!(
                    "SELECT id FROM jobs WHERE finished_at IS NOT NULL AND NOT (expires_at < ?1) AND {keep_live_sweeps}
                     ORDER BY finished_at ASC, seq ASC LIMIT ?2"
                );
                let mut stmt = tx.prepare(&sql).map_err(map_err)?;
                let rows = stmt.query_map(params![now, over as i64], |r| r.get(0)).map_err(map_err)?;
                let more: Vec<String> = rows.collect::<Result<_, _>>().map_err(map_err)?;
                doomed.extend(more);
            }
            for id in &doomed {
                tx.execute("DELETE FROM job_events WHERE job_id = ?1", params![id]).map_err(map_err)?;
                tx.execute("DELETE FROM job_results WHERE job_id = ?1", params![id]).map_err(map_err)?;
                tx.execute("DELETE FROM jobs WHERE id = ?1", params![id]).map_err(map_err)?;
            }
            tx.execute("DELETE FROM sweeps WHERE id NOT IN (SELECT DISTINCT sweep_id FROM jobs WHERE sweep_id IS NOT NULL)", [])
                .map_err(map_err)?;
            Ok((doomed.len() as u64, vec![]))
        })
        .await
    }

    async fn probe(&self) -> StoreResult<()> {
        self.write(|tx| {
            tx.execute("INSERT OR REPLACE INTO probe (id, at) VALUES (1, ?1)", params![now_ns()]).map_err(map_err)?;
            Ok(((), vec![]))
        })
        .await
    }

    fn notices(&self) -> broadcast::Receiver<Notice> {
        self.notices.subscribe()
    }
}

fn sweep_of(tx: &Connection, id: Uuid) -> StoreResult<Option<Uuid>> {
    let s: Option<Option<String>> = tx
        .query_row("SELECT sweep_id FROM jobs WHERE id = ?1", params![id.to_string()], |r| r.get(0))
        .optional()
        .map_err(map_err)?;
    match s.flatten() {
        Some(s) => Ok(Some(parse_uuid(&s)?)),
        None => Ok(None),
    }
}

fn insert_row(tx: &Transaction<'_>, job: &NewJob) -> StoreResult<()> {
    // The commit's clock, not the caller's: the writer lock orders inserts, so `created_at`
    // never decreases along `seq` and "newest first" means the same by either.
    // The previous row's too: the wall clock may step back (NTP), and the order must not.
    let last: Option<i64> = tx
        .query_row("SELECT created_at FROM jobs ORDER BY seq DESC LIMIT 1", [], |r| r.get(0))
        .optional()
        .map_err(map_err)?;
    let created_at = OffsetDateTime::now_utc().max(job.created_at).max(last.map(from_ns).unwrap_or(OffsetDateTime::UNIX_EPOCH));
    let (key, fingerprint) = match &job.idempotency {
        Some((k, f)) => (Some(k.as_str()), Some(f.as_str())),
        None => (None, None),
    };
    tx.execute(
        "INSERT INTO jobs (id, state, priority, created_at, request_id, client, idempotency_key, fingerprint,
             sweep_id, sweep_index, deadline, scenario)
         VALUES (?1, 'queued', ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11)",
        params![
            job.id.to_string(),
            job.priority.as_i64(),
            ns(created_at),
            job.request_id,
            job.client,
            key,
            fingerprint,
            job.sweep.map(|(s, _)| s.to_string()),
            job.sweep.map(|(_, i)| i as i64),
            job.deadline.map(ns),
            job.scenario_json,
        ],
    )
    .map_err(map_err)?;
    append_events(tx, job.id, &state_events(JobState::Queued, created_at))
}
