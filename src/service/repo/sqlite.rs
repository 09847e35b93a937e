//! The embedded driver: one SQLite file in `--data-dir` (rusqlite, bundled SQLite), owned by one
//! process at a time. It runs [`Tx`] as the statements of [`super::sql`]; the rules are in
//! [`super::lifecycle`] and there.
//!
//! * WAL mode with `synchronous=FULL`: every commit fsyncs, so an acknowledged (committed) job
//!   survives `kill -9` and power loss.
//! * The data dir is locked (`isac-uav.lock`, an OS file lock that dies with the process): a
//!   second process refuses to start and the error names the holder. Hence at start every
//!   `running` row belongs to a dead process ([`Driver::exclusive`]).
//! * The database clock is one function, [`clock_ns`]: this process's wall clock, never going
//!   back, read once per transaction.
//! * Two connections: one writer, one reader (WAL readers never wait for the writer's fsync).
//!   A transaction runs whole on tokio's blocking pool: its [`Tx`] calls never wait, so the
//!   lifecycle's future completes in one poll there.
//! * Checkpoints (copying the WAL back into the database file, and its fsync) run on a thread of
//!   their own ([`Checkpointer`]) shortly after writes, not inside the commit that crosses
//!   SQLite's threshold: that commit is usually a worker's finish, and the worker would wait
//!   for a copy of a thousand pages.
//! * Results live in their own table, so listings never read them; memory is bounded by SQLite's
//!   page cache (`cache_size`), not by how many results exist.

use std::fs::File;
use std::future::Future;
use std::io::{Read, Seek, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicI64, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll, Waker};
use std::time::Duration;

use async_trait::async_trait;
use rusqlite::types::Value;
use rusqlite::{params, params_from_iter, Connection, ErrorCode, OptionalExtension, Row, TransactionBehavior};
use time::OffsetDateTime;
use tokio::sync::broadcast;
use uuid::Uuid;

use super::driver::*;
use super::sql::{self, Arg, Dialect, Sql};
use super::*;

/// File name of the database inside `--data-dir`.
pub const DB_FILE: &str = "isac-uav.sqlite3";
/// File name of the data-dir lock.
pub const LOCK_FILE: &str = "isac-uav.lock";

const STORE: &str = "sqlite";

/// Versioned migrations, applied in order inside one transaction each; `schema_version` holds
/// the last one applied.
const MIGRATIONS: &[(i64, &str)] = &[
    (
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
),
    // Claims fence every write of a run; admission places replace the counts under a lock;
    // an event row may hold several consecutive events; idempotency keys carry their client.
    (
        2,
        "
ALTER TABLE jobs ADD COLUMN claim_id TEXT;
ALTER TABLE jobs ADD COLUMN queue_slot INTEGER;
ALTER TABLE jobs ADD COLUMN client_slot INTEGER;
CREATE UNIQUE INDEX jobs_queue_slot ON jobs(queue_slot) WHERE queue_slot IS NOT NULL;
CREATE UNIQUE INDEX jobs_client_slot ON jobs(client, client_slot) WHERE client_slot IS NOT NULL;
ALTER TABLE job_events ADD COLUMN span INTEGER NOT NULL DEFAULT 1;
ALTER TABLE job_events ADD COLUMN at INTEGER;
UPDATE jobs SET idempotency_key = 'anon' || char(10) || idempotency_key WHERE idempotency_key IS NOT NULL;
",
    ),
    // The claim's order is priority descending, then oldest: an index with `seq` ascending
    // within a descending priority, so a claim reads one entry instead of sorting every queued
    // job of the top priority.
    (3, "DROP INDEX jobs_claim; CREATE INDEX jobs_claim ON jobs(state, priority DESC, seq);"),
    // Tenants (one per API key of `--api-keys-file`): every job and sweep belongs to one. Rows
    // from before belong to the default tenant (no auth, or the one `--api-key`).
    (
        4,
        "ALTER TABLE jobs ADD COLUMN tenant TEXT NOT NULL DEFAULT 'default';
         ALTER TABLE sweeps ADD COLUMN tenant TEXT NOT NULL DEFAULT 'default';",
    ),
];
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

/// A result is stored as a BLOB ([`codec`]); a TEXT value is one stored before, as plain JSON.
fn encode_result(json: &str) -> Value {
    codec::encode_result(json).map(Value::Blob).unwrap_or_else(|| Value::Text(json.to_string()))
}

fn decode_result(stored: Value) -> StoreResult<Option<String>> {
    match stored {
        Value::Null => Ok(None),
        Value::Text(json) => codec::read_result(STORE, Some(json), None),
        Value::Blob(bytes) => codec::read_result(STORE, None, Some(bytes)),
        other => Err(corrupt(format!("a stored result of type {}", other.data_type()))),
    }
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

/// How long the checkpointer lets writes gather after the first one before it copies them: one
/// checkpoint (and its fsync of the database file) per burst, not per commit.
const CHECKPOINT_DELAY: Duration = Duration::from_millis(200);

/// Runs `PRAGMA wal_checkpoint(PASSIVE)` on the writer's connection a moment after writes,
/// with the writer's lock held: no commit can land while it copies, so every frame is copied
/// and the next write starts the WAL over from its beginning. (On a connection of its own,
/// under a steady stream of commits, a checkpoint never caught up and the WAL never started
/// over: it grew by every job's result until the load paused, to 74 MB after 1,500 short jobs.)
/// The thread checkpoints when the lock is free; when a write holds it, that write checkpoints
/// after its commit, so back-to-back writes cannot starve it. The thread ends when the driver
/// (the sender) is dropped.
struct Checkpointer {
    wrote: std::sync::mpsc::SyncSender<()>,
    /// A checkpoint is due and the thread found the writer busy.
    due: Arc<AtomicBool>,
}

impl Checkpointer {
    fn start(conns: std::sync::Weak<Conns>) -> StoreResult<Checkpointer> {
        let (wrote, written) = std::sync::mpsc::sync_channel::<()>(1);
        let due = Arc::new(AtomicBool::new(false));
        let flag = due.clone();
        std::thread::Builder::new()
            .name("isac-sqlite-checkpoint".into())
            .spawn(move || {
                while written.recv().is_ok() {
                    std::thread::sleep(CHECKPOINT_DELAY);
                    // Writes during the delay are in this checkpoint; their signals are not needed.
                    while written.try_recv().is_ok() {}
                    let Some(live) = conns.upgrade() else { break };
                    match live.writer.try_lock() {
                        Ok(writer) => checkpoint(&writer),
                        Err(std::sync::TryLockError::Poisoned(p)) => checkpoint(&p.into_inner()),
                        Err(std::sync::TryLockError::WouldBlock) => flag.store(true, Ordering::SeqCst),
                    };
                }
            })
            .map_err(|e| StoreError::Unavailable { store: STORE, detail: format!("cannot start the checkpointer: {e}") })?;
        Ok(Checkpointer { wrote, due })
    }

    /// A write was committed on `writer` (its lock held): checkpoint now if one is due, and
    /// signal the thread (never blocks: one pending signal is enough).
    fn wrote(&self, writer: &Connection) {
        if self.due.swap(false, Ordering::SeqCst) {
            checkpoint(writer);
        }
        let _ = self.wrote.try_send(());
    }
}

fn checkpoint(writer: &Connection) {
    if let Err(e) = writer.query_row("PRAGMA wal_checkpoint(PASSIVE)", [], |_| Ok(())) {
        tracing::warn!(error = %e, "SQLite checkpoint failed; the next write retries it");
    }
}

struct Conns {
    writer: Mutex<Connection>,
    /// None for `:memory:` (an in-memory database is private to its connection).
    reader: Option<Mutex<Connection>>,
}

fn configure(conn: &Connection, file: bool) -> rusqlite::Result<()> {
    if file {
        // WAL: readers never block the writer. FULL: every commit (hence every 202) is fsynced.
        let mode: String = conn.query_row("PRAGMA journal_mode = WAL", [], |r| r.get(0))?;
        if !mode.eq_ignore_ascii_case("wal") {
            tracing::warn!(mode = %mode, "SQLite did not switch to WAL");
        }
    }
    // 16 MiB page cache per connection bounds the memory results can take. No automatic
    // checkpoints: the checkpointer makes them.
    conn.execute_batch(
        "PRAGMA synchronous = FULL; PRAGMA foreign_keys = ON; PRAGMA cache_size = -16384; PRAGMA wal_autocheckpoint = 0;",
    )?;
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
                 attempts, error, request_id,
                 CASE WHEN idempotency_key IS NULL THEN NULL ELSE 'anon' || char(10) || idempotency_key END,
                 fingerprint, scenario
             FROM legacy_jobs ORDER BY seq;
             INSERT INTO job_results (job_id, result) SELECT id, result FROM legacy_jobs WHERE result IS NOT NULL;
             DROP TABLE legacy_jobs;",
        )?;
        tx.commit()?;
        tracing::info!("migrated jobs of an unversioned data dir");
    }
    Ok(())
}


/// The database clock of SQLite: this process's wall clock in Unix ns, never earlier than a
/// time it returned before (the wall clock may step back; the order of writes must not).
pub fn clock_ns() -> i64 {
    static LAST: AtomicI64 = AtomicI64::new(0);
    let now = OffsetDateTime::now_utc().unix_timestamp_nanos().clamp(0, i64::MAX as i128) as i64;
    let prev = LAST.fetch_max(now, Ordering::SeqCst);
    prev.max(now)
}

/// Jobs in an SQLite database (a file in `--data-dir`, or in memory for `:memory:`).
pub struct SqliteDriver {
    conns: Arc<Conns>,
    notices: broadcast::Sender<Notice>,
    /// None in memory (no WAL).
    checkpointer: Option<Arc<Checkpointer>>,
    path: Option<PathBuf>,
    _lock: Option<DirLock>,
}

impl SqliteDriver {
    /// Open (creating if missing) `data_dir/isac-uav.sqlite3` and lock the data dir;
    /// `":memory:"` for a private in-memory database.
    pub fn open(data_dir: &str) -> StoreResult<Arc<SqliteDriver>> {
        let (notices, _) = broadcast::channel(1024);
        if data_dir == ":memory:" {
            let mut conn = Connection::open_in_memory().map_err(map_err)?;
            configure(&conn, false).map_err(map_err)?;
            migrate(&mut conn).map_err(map_err)?;
            return Ok(Arc::new(SqliteDriver {
                conns: Arc::new(Conns { writer: Mutex::new(conn), reader: None }),
                notices,
                checkpointer: None,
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
        let conns = Arc::new(Conns { writer: Mutex::new(writer), reader: Some(Mutex::new(reader)) });
        let checkpointer = Checkpointer::start(Arc::downgrade(&conns))?;
        Ok(Arc::new(SqliteDriver {
            conns,
            notices,
            checkpointer: Some(Arc::new(checkpointer)),
            path: Some(path),
            _lock: Some(lock),
        }))
    }

    /// The store over `data_dir` (see [`SqliteDriver::open`]).
    pub fn store(data_dir: &str) -> StoreResult<Store> {
        Ok(Store::new(SqliteDriver::open(data_dir)?))
    }

    /// The database file (None in memory).
    pub fn path(&self) -> Option<&Path> {
        self.path.as_deref()
    }
}

/// Poll a future that never waits (SQLite's [`Tx`] calls are synchronous).
fn complete<F: Future>(f: F) -> Option<F::Output> {
    let mut f = std::pin::pin!(f);
    match f.as_mut().poll(&mut Context::from_waker(Waker::noop())) {
        Poll::Ready(v) => Some(v),
        Poll::Pending => None,
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

#[async_trait]
impl Driver for SqliteDriver {
    fn name(&self) -> &'static str {
        STORE
    }

    async fn run(&self, mode: Mode, work: Work) -> StoreResult<()> {
        let conns = self.conns.clone();
        let checkpointer = self.checkpointer.clone();
        let notices = tokio::task::spawn_blocking(move || -> StoreResult<Vec<Notice>> {
            let awaited = || StoreError::Unavailable { store: STORE, detail: "an SQLite transaction waited (a bug)".into() };
            if mode == Mode::Read {
                let mut conn = lock(conns.reader.as_ref().unwrap_or(&conns.writer));
                let mut tx = SqliteTx { conn: &mut conn, now: clock_ns(), notices: Vec::new() };
                complete(work(&mut tx)).ok_or_else(awaited)??;
                return Ok(Vec::new());
            }
            let mut conn = lock(&conns.writer);
            conn.execute_batch("BEGIN IMMEDIATE").map_err(map_err)?;
            let mut tx = SqliteTx { conn: &mut conn, now: clock_ns(), notices: Vec::new() };
            let out = complete(work(&mut tx)).unwrap_or_else(|| Err(awaited()));
            let notices = std::mem::take(&mut tx.notices);
            match out.and_then(|()| conn.execute_batch("COMMIT").map_err(map_err)) {
                Ok(()) => {
                    if let Some(c) = &checkpointer {
                        c.wrote(&conn);
                    }
                    Ok(notices)
                }
                Err(e) => {
                    if !conn.is_autocommit() {
                        let _ = conn.execute_batch("ROLLBACK");
                    }
                    Err(e)
                }
            }
        })
        .await
        .map_err(|e| StoreError::Unavailable { store: STORE, detail: format!("store task failed: {e}") })??;
        for n in notices {
            let _ = self.notices.send(n);
        }
        Ok(())
    }

    fn notices(&self) -> broadcast::Receiver<Notice> {
        self.notices.subscribe()
    }

    fn exclusive(&self) -> bool {
        true
    }
}

/// One transaction (or read) on a connection.
struct SqliteTx<'c> {
    conn: &'c mut Connection,
    /// The database clock of this transaction.
    now: i64,
    /// Sent once the transaction committed.
    notices: Vec<Notice>,
}

fn parse_uuid(s: &str) -> StoreResult<Uuid> {
    sql::parse_uuid(STORE, s)
}

fn parse_state(s: &str) -> StoreResult<JobState> {
    sql::parse_state(STORE, s)
}

/// The arguments of a statement as SQLite values.
fn values(s: &Sql) -> Vec<Value> {
    s.args
        .iter()
        .map(|a| match a {
            Arg::Int(v) => v.map(Value::Integer).unwrap_or(Value::Null),
            Arg::Real(v) => Value::Real(*v),
            Arg::Text(v) => v.clone().map(Value::Text).unwrap_or(Value::Null),
            Arg::Bool(v) => Value::Integer(*v as i64),
            Arg::Bytes(v) => v.clone().map(Value::Blob).unwrap_or(Value::Null),
            // Lists are PostgreSQL's (`unnest`); no SQLite statement takes one.
            Arg::Ints(_) | Arg::Texts(_) => Value::Null,
        })
        .collect()
}

impl sql::Columns for Row<'_> {
    fn text(&self, i: usize) -> StoreResult<Option<String>> {
        self.get(i).map_err(map_err)
    }
    fn int(&self, i: usize) -> StoreResult<Option<i64>> {
        self.get(i).map_err(map_err)
    }
    fn real(&self, i: usize) -> StoreResult<Option<f64>> {
        self.get(i).map_err(map_err)
    }
    fn flag(&self, i: usize) -> StoreResult<bool> {
        self.get::<_, i64>(i).map(|v| v != 0).map_err(map_err)
    }
}

/// A [`JobRow`] from the columns of [`sql::META_COLUMNS`].
fn job_row(row: &Row<'_>, now: i64) -> rusqlite::Result<StoreResult<JobRow>> {
    Ok(sql::job_row(STORE, row, now))
}

impl SqliteTx<'_> {
    fn c(&self) -> &Connection {
        self.conn
    }

    fn d(&self) -> Dialect {
        Dialect::Sqlite { now_ns: self.now }
    }

    /// Rows of `s`, each read by `f`.
    fn query<T>(&self, s: &Sql, mut f: impl FnMut(&Row<'_>) -> rusqlite::Result<StoreResult<T>>) -> StoreResult<Vec<T>> {
        let mut stmt = self.c().prepare_cached(&s.text).map_err(map_err)?;
        let rows = stmt.query_map(params_from_iter(values(s)), |r| f(r)).map_err(map_err)?;
        let mut out = Vec::new();
        for r in rows {
            out.push(r.map_err(map_err)??);
        }
        Ok(out)
    }

    fn execute(&self, s: &Sql) -> StoreResult<usize> {
        self.c().prepare_cached(&s.text).map_err(map_err)?.execute(params_from_iter(values(s))).map_err(map_err)
    }

    fn rows(&self, s: &Sql) -> StoreResult<Vec<JobRow>> {
        let now = self.now;
        self.query(s, |r| job_row(r, now))
    }

    fn row(&self, id: Uuid) -> StoreResult<Option<JobRow>> {
        Ok(self.rows(&sql::job(self.d(), id, false))?.into_iter().next())
    }

    /// Append events from `first`, and drop progress rows that fell out of the log.
    fn append(&self, id: &str, first: i64, events: &[NewEvent]) -> StoreResult<()> {
        let (offsets, total) = event_layout(events);
        let mut stmt = self
            .c()
            .prepare_cached("INSERT INTO job_events (job_id, event_id, span, kind, at, data) VALUES (?1, ?2, ?3, ?4, ?5, ?6)")
            .map_err(map_err)?;
        for (e, off) in events.iter().zip(offsets) {
            stmt.execute(params![id, first + off, e.span(), e.kind(), self.now, e.data()]).map_err(map_err)?;
        }
        let next = first + total;
        // Nothing can have fallen out before the log is full: the statement is skipped.
        if sql::trims(events) && next > EVENT_LOG_CAPACITY as i64 {
            let mut s = Sql::new(self.d());
            let (job, next) = (s.arg(id), s.arg(next));
            s.text = sql::trim_progress(&mut s, &job, &next);
            self.execute(&s)?;
        }
        Ok(())
    }

    fn insert_row(&self, job: &NewJob, queue_place: Option<i64>, client_place: Option<i64>, admission: Option<Admission>) -> StoreResult<bool> {
        let mut s = Sql::new(self.d());
        s.text = sql::insert_job(&mut s, job, queue_place, client_place, admission);
        if self.execute(&s)? == 0 {
            return Ok(false);
        }
        self.append(&job.id.to_string(), 1, &[sql::FIRST_EVENT])?;
        Ok(true)
    }

    fn ids(&self, s: &Sql) -> StoreResult<Vec<Uuid>> {
        self.query(s, |r| Ok(parse_uuid(&r.get::<_, String>(0)?)))
    }

    fn count(&self, s: &Sql) -> StoreResult<u64> {
        let n: i64 = self.c().query_row(&s.text, params_from_iter(values(s)), |r| r.get(0)).map_err(map_err)?;
        Ok(n.max(0) as u64)
    }

    fn sweep_base_row(&self, id: Uuid) -> StoreResult<Option<SweepBase>> {
        let rows = self.query(&sql::sweep_base(self.d(), id, false), |r| {
            Ok(Ok(SweepBase {
                seq: r.get(0)?,
                request_json: r.get(1)?,
                parameter: r.get(2)?,
                created_at_ns: r.get(3)?,
                cancel_requested: r.get::<_, i64>(4)? != 0,
                tenant: r.get(5)?,
            }))
        })?;
        Ok(rows.into_iter().next())
    }
}

/// The free place query of the queue (or with a client, of the client's share), for the
/// query-plan test.
#[cfg(test)]
fn free_place_sql(per_client: bool) -> String {
    let mut s = Sql::new(Dialect::Sqlite { now_ns: 0 });
    sql::free_place(&mut s, 64, 7, per_client.then_some("a client"))
}

#[async_trait]
impl Tx for SqliteTx<'_> {
    async fn insert_job(&mut self, row: &NewRow<'_>, notices: &[Notice]) -> StoreResult<Option<JobRow>> {
        if !self.insert_row(row.job, row.queue_place, row.client_place, row.admission)? {
            return Ok(None);
        }
        self.notices.extend_from_slice(notices);
        self.row(row.job.id)
    }

    async fn insert_sweep(&mut self, sweep: &NewSweep, points: &[NewJob]) -> StoreResult<()> {
        self.c()
            .execute(
                "INSERT INTO sweeps (id, request, parameter, created_at, client, tenant) VALUES (?1, ?2, ?3, ?4, ?5, ?6)",
                params![sweep.id.to_string(), sweep.request_json, sweep.parameter, self.now, sweep.client, sweep.tenant],
            )
            .map_err(map_err)?;
        for p in points {
            if !self.insert_row(p, None, None, None)? {
                return Err(corrupt(format!("sweep point {} collides with a stored job", p.id)));
            }
        }
        Ok(())
    }

    async fn lock_job(&mut self, id: Uuid) -> StoreResult<Option<JobRow>> {
        self.row(id)
    }

    async fn lock_next_queued(&mut self) -> StoreResult<Option<(JobRow, String)>> {
        let now = self.now;
        let rows = self.query(&sql::lock_next_queued(self.d()), |r| {
            let scenario: String = r.get(sql::META_LEN)?;
            Ok(job_row(r, now)?.map(|row| (row, scenario)))
        })?;
        Ok(rows.into_iter().next())
    }

    async fn lock_claim(&mut self, claim: Uuid) -> StoreResult<Option<JobRow>> {
        Ok(self.rows(&sql::lock_claim(self.d(), claim))?.into_iter().next())
    }

    async fn lock_expired(&mut self, all: bool) -> StoreResult<Vec<JobRow>> {
        self.rows(&sql::lock_expired(self.d(), all))
    }

    async fn lock_sweep_points(&mut self, sweep: Uuid, state: JobState) -> StoreResult<Vec<JobRow>> {
        self.rows(&sql::lock_sweep_points(self.d(), sweep, state))
    }

    async fn patch_job(
        &mut self,
        id: Uuid,
        guard: Guard,
        patch: &Patch,
        events: &[NewEvent],
        notices: &[Notice],
    ) -> StoreResult<Option<JobRow>> {
        let (_, total) = event_layout(events);
        let mut s = Sql::new(self.d());
        s.text = format!("{} RETURNING next_event_id", sql::patch_job(&mut s, id, guard, patch, total));
        let next: Option<i64> = self
            .c()
            .prepare_cached(&s.text)
            .map_err(map_err)?
            .query_row(params_from_iter(values(&s)), |r| r.get(0))
            .optional()
            .map_err(map_err)?;
        let Some(next) = next else { return Ok(None) };
        let key = id.to_string();
        self.append(&key, next - total, events)?;
        if let Some(result) = &patch.result {
            self.c()
                .prepare_cached("INSERT OR REPLACE INTO job_results (job_id, result) VALUES (?1, ?2)")
                .map_err(map_err)?
                .execute(params![key, encode_result(result)])
                .map_err(map_err)?;
        }
        self.notices.extend_from_slice(notices);
        self.row(id)
    }

    async fn notify(&mut self, notices: &[Notice]) -> StoreResult<()> {
        self.notices.extend_from_slice(notices);
        Ok(())
    }

    async fn serialize(&mut self, what: Serial) -> StoreResult<()> {
        match what {
            // Every SQLite write already holds the one writer lock.
            Serial::SweepAdmission => Ok(()),
        }
    }

    async fn lock_sweep(&mut self, id: Uuid) -> StoreResult<Option<SweepBase>> {
        self.sweep_base_row(id)
    }

    async fn set_sweep_cancelled(&mut self, id: Uuid) -> StoreResult<()> {
        self.execute(&sql::set_sweep_cancelled(self.d(), id)).map(|_| ())
    }

    async fn delete_jobs(&mut self, ids: &[Uuid]) -> StoreResult<()> {
        for id in ids {
            let id = id.to_string();
            for sql in [
                "DELETE FROM job_events WHERE job_id = ?1",
                "DELETE FROM job_results WHERE job_id = ?1",
                "DELETE FROM jobs WHERE id = ?1",
            ] {
                self.c().prepare_cached(sql).map_err(map_err)?.execute(params![id]).map_err(map_err)?;
            }
        }
        Ok(())
    }

    async fn delete_orphan_sweeps(&mut self) -> StoreResult<()> {
        self.execute(&sql::delete_orphan_sweeps(self.d())).map(|_| ())
    }

    async fn probe(&mut self) -> StoreResult<()> {
        self.execute(&sql::probe(self.d())).map(|_| ())
    }

    async fn job_by_key(&mut self, stored_key: &str) -> StoreResult<Option<(JobMeta, Option<String>)>> {
        let now = self.now;
        let rows = self.query(&sql::job_by_key(self.d(), stored_key), |r| {
            let fingerprint: Option<String> = r.get(sql::META_LEN)?;
            Ok(job_row(r, now)?.map(|row| (row.meta, fingerprint)))
        })?;
        Ok(rows.into_iter().next())
    }

    async fn places_used(&mut self, client: Option<&str>) -> StoreResult<PlacesUsed> {
        let s = sql::places_used(self.d(), client);
        let (queue, client): (i64, i64) =
            self.c().query_row(&s.text, params_from_iter(values(&s)), |r| Ok((r.get(0)?, r.get(1)?))).map_err(map_err)?;
        Ok(PlacesUsed { queue: queue.max(0) as u64, client: client.max(0) as u64 })
    }

    async fn free_places(
        &mut self,
        admission: Admission,
        client: Option<&str>,
        from: (i64, i64),
    ) -> StoreResult<(Option<i64>, Option<i64>)> {
        // Each query only when it can find a place: SQLite answers locally, one at a time.
        let place = |capacity: i64, from: i64, client: Option<&str>| -> StoreResult<Option<i64>> {
            let mut s = Sql::new(self.d());
            s.text = sql::free_place(&mut s, capacity, from, client);
            let mut stmt = self.c().prepare_cached(&s.text).map_err(map_err)?;
            stmt.query_row(params_from_iter(values(&s)), |r| r.get(0)).optional().map_err(map_err)
        };
        let cap = sql::int(admission.queue_capacity);
        let queue = if cap == 0 { None } else { place(cap, from.0, None)? };
        let per = sql::int(admission.per_client);
        let client = match client {
            Some(c) if per > 0 => place(per, from.1, Some(c))?,
            _ => None,
        };
        Ok((queue, client))
    }

    async fn get_job(&mut self, id: Uuid) -> StoreResult<Option<JobFull>> {
        let now = self.now;
        let rows = self.query(&sql::job_full(self.d(), id), |r| {
            let scenario_json: String = r.get(sql::META_LEN)?;
            let stored: Value = r.get(sql::META_LEN + 1)?;
            Ok(job_row(r, now)?.map(|row| (row.meta, scenario_json, stored)))
        })?;
        let Some((meta, scenario_json, stored)) = rows.into_iter().next() else { return Ok(None) };
        Ok(Some(JobFull { meta, scenario_json, result_json: decode_result(stored)? }))
    }

    async fn get_meta(&mut self, id: Uuid) -> StoreResult<Option<JobMeta>> {
        Ok(self.row(id)?.map(|r| r.meta))
    }

    async fn list_jobs(&mut self, filter: &JobFilter, below: i64, limit: usize) -> StoreResult<Vec<(JobMeta, i64)>> {
        let rows = self.rows(&sql::list_jobs(self.d(), filter, below, limit))?;
        Ok(rows.into_iter().map(|r| (r.meta, r.seq)).collect())
    }

    async fn event_rows(&mut self, id: Uuid, after: i64, limit: usize) -> StoreResult<Vec<EventRecord>> {
        self.query(&sql::event_rows(self.d(), id, after, limit), |r| {
            Ok(Ok(EventRecord { first_id: r.get(0)?, span: r.get(1)?, kind: r.get(2)?, at_ns: r.get(3)?, data: r.get(4)? }))
        })
    }

    async fn counts(&mut self) -> StoreResult<Vec<(JobState, u64)>> {
        self.query(&sql::counts(self.d()), |r| {
            let (s, n) = (r.get::<_, String>(0)?, r.get::<_, i64>(1)?);
            Ok(parse_state(&s).map(|s| (s, n.max(0) as u64)))
        })
    }

    async fn unfinished_sweeps(&mut self) -> StoreResult<u64> {
        self.count(&sql::unfinished_sweeps(self.d()))
    }

    async fn sweep_base(&mut self, id: Uuid) -> StoreResult<Option<SweepBase>> {
        self.sweep_base_row(id)
    }

    async fn sweep_stats(&mut self, id: Uuid) -> StoreResult<Vec<StateStats>> {
        self.query(&sql::sweep_stats(self.d(), id), |r| {
            let (s, n) = (r.get::<_, String>(0)?, r.get::<_, i64>(1)?);
            let (max_finished_ns, min_expires_ns) = (r.get(2)?, r.get(3)?);
            Ok(parse_state(&s).map(|state| StateStats { state, count: n.max(0) as u64, max_finished_ns, min_expires_ns }))
        })
    }

    async fn sweep_points(&mut self, id: Uuid, with_results: bool) -> StoreResult<Vec<SweepPointRow>> {
        self.query(&sql::sweep_points(self.d(), id, with_results), |r| {
            let (index, job, state, error, stored) = (
                r.get::<_, i64>(0)?,
                r.get::<_, String>(1)?,
                r.get::<_, String>(2)?,
                r.get::<_, Option<String>>(3)?,
                r.get::<_, Value>(4)?,
            );
            Ok((|| {
                Ok(SweepPointRow {
                    index: index.clamp(0, u32::MAX as i64) as u32,
                    job_id: parse_uuid(&job)?,
                    state: parse_state(&state)?,
                    error,
                    result_json: decode_result(stored)?,
                })
            })())
        })
    }

    async fn sweep_page(&mut self, below: i64, limit: usize, tenant: Option<&str>) -> StoreResult<Vec<(i64, Uuid)>> {
        self.query(&sql::sweep_page(self.d(), below, limit, tenant), |r| {
            let (seq, id) = (r.get::<_, i64>(0)?, r.get::<_, String>(1)?);
            Ok(parse_uuid(&id).map(|id| (seq, id)))
        })
    }

    async fn doomed(&mut self, which: Doomed, now: Ts) -> StoreResult<Vec<Uuid>> {
        self.ids(&sql::doomed(self.d(), which, now))
    }

    async fn count_finished(&mut self) -> StoreResult<u64> {
        self.count(&sql::count_finished(self.d()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The steps SQLite plans for `sql` (the detail column of `EXPLAIN QUERY PLAN`).
    fn query_plan(conn: &Connection, sql: &str, params: impl rusqlite::Params) -> Vec<String> {
        let mut stmt = conn.prepare(&format!("EXPLAIN QUERY PLAN {sql}")).unwrap();
        stmt.query_map(params, |r| r.get::<_, String>(3)).unwrap().map(Result::unwrap).collect()
    }

    fn temp_dir(tag: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("isac-sqlite-{tag}-{}-{}", std::process::id(), clock_ns()));
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    /// A claim reads the first entry of an index: no sort of the queued jobs, however many.
    #[test]
    fn the_claim_reads_its_job_off_the_index() {
        let dir = temp_dir("plan");
        let driver = SqliteDriver::open(dir.to_str().unwrap()).unwrap();
        let conn = lock(&driver.conns.writer);
        let plan = query_plan(&conn, &sql::lock_next_queued(Dialect::Sqlite { now_ns: 0 }).text, []);
        assert_eq!(plan, vec!["SEARCH jobs USING INDEX jobs_claim (state=?)".to_string()], "{plan:?}");
        drop(conn);
        drop(driver);
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// A result is written as an LZ4 BLOB, reads back byte for byte through the store, and
    /// takes a fraction of the JSON's bytes; a result stored as TEXT (before) still reads.
    #[test]
    fn results_are_stored_compressed_and_read_back() {
        let dir = temp_dir("results");
        let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().unwrap();
        let driver = SqliteDriver::open(dir.to_str().unwrap()).unwrap();
        let store = Store::new(driver.clone());
        let room = Admission { queue_capacity: 64, per_client: 64 };
        // A result as repetitive as a hovering UAV's, with text that is not ASCII.
        let slot = r#"{"beam":[0.123456789012345,-0.98765432109876],"label":"Übertragung α"}"#;
        let json = format!("{{\"slots\":[{}]}}", vec![slot; 400].join(","));
        let (claim, key) = rt.block_on(async {
            store.insert(NewJob::for_test("{}".into()), room).await.unwrap();
            let c = store.claim("r1", Duration::from_secs(30), 3, Duration::from_secs(3600)).await.unwrap().unwrap();
            (c.claim, c.claim.job)
        });
        let end = RunEnd {
            outcome: Ok((crate::solver::Status::Converged, Some(json.clone()))),
            stop: None,
            progress: Vec::new(),
            ttl: Duration::from_secs(3600),
        };
        rt.block_on(store.finish(claim, end)).unwrap();
        let full = rt.block_on(store.get(key)).unwrap().unwrap();
        assert_eq!(full.result_json.as_deref(), Some(json.as_str()));
        let (kind, bytes): (String, i64) = lock(&driver.conns.writer)
            .query_row(
                "SELECT typeof(result), length(CAST(result AS BLOB)) FROM job_results WHERE job_id = ?1",
                params![key.to_string()],
                |r| Ok((r.get(0)?, r.get(1)?)),
            )
            .unwrap();
        assert_eq!(kind, "blob");
        assert!((bytes as usize) * 10 < json.len(), "{bytes} bytes stored for {} of JSON", json.len());
        // A row written as plain JSON by an earlier version.
        lock(&driver.conns.writer)
            .execute("UPDATE job_results SET result = ?2 WHERE job_id = ?1", params![key.to_string(), r#"{"old":true}"#])
            .unwrap();
        let full = rt.block_on(store.get(key)).unwrap().unwrap();
        assert_eq!(full.result_json.as_deref(), Some(r#"{"old":true}"#));
        drop(store);
        drop(driver);
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// A free place is found by index searches alone: no scan of the jobs, no list of the
    /// capacity's places, no sort but of the four candidates.
    #[test]
    fn the_free_place_is_found_off_the_places_index() {
        let dir = temp_dir("plan-places");
        let driver = SqliteDriver::open(dir.to_str().unwrap()).unwrap();
        let conn = lock(&driver.conns.writer);
        for (per_client, index) in [(false, "jobs_queue_slot"), (true, "jobs_client_slot")] {
            let plan = if per_client {
                query_plan(&conn, &free_place_sql(true), params![64, 7, "a client"])
            } else {
                query_plan(&conn, &free_place_sql(false), params![64, 7])
            };
            let reads: Vec<&String> = plan.iter().filter(|d| d.contains(" jobs") || d.contains(" j ") || d.contains(" x ")).collect();
            assert_eq!(reads.len(), 5, "{plan:?}");
            assert!(reads.iter().all(|d| d.starts_with("SEARCH") && d.contains(index)), "{plan:?}");
            assert_eq!(plan.iter().filter(|d| d.contains("TEMP B-TREE")).count(), 1, "{plan:?}");
        }
        drop(conn);
        drop(driver);
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// Writes reach the database file without a commit crossing SQLite's automatic threshold
    /// (which the store turns off): the checkpointer copies them a moment later.
    #[test]
    fn the_checkpointer_copies_commits_into_the_database_file() {
        let dir = temp_dir("checkpoint");
        let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().unwrap();
        let store = SqliteDriver::store(dir.to_str().unwrap()).unwrap();
        let file = dir.join(DB_FILE);
        let size = || std::fs::metadata(&file).unwrap().len();
        // Let the checkpoint of the migrations pass.
        std::thread::sleep(CHECKPOINT_DELAY * 3);
        let before = size();
        let t = std::time::Instant::now();
        let scenario = "x".repeat(64 * 1024);
        for _ in 0..4 {
            rt.block_on(store.insert(NewJob::for_test(scenario.clone()), Admission { queue_capacity: 64, per_client: 64 })).unwrap();
        }
        // 256 KiB in 4 commits, far below the 1000 pages at which SQLite would checkpoint.
        while size() < before + 4 * 64 * 1024 && t.elapsed() < Duration::from_secs(10) {
            std::thread::sleep(Duration::from_millis(20));
        }
        assert!(size() >= before + 4 * 64 * 1024, "database file {} bytes, {before} before the writes", size());
        assert!(t.elapsed() >= CHECKPOINT_DELAY, "copied after the delay, not by the commits: {:?}", t.elapsed());
        drop(store);
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// Under commits that never pause, checkpoints still catch up and the WAL starts over: its
    /// file stops growing at what a checkpoint's interval writes. (Before the checkpointer took
    /// the writer's lock it grew with every commit until the writes paused.) Judged against the
    /// bytes the commits wrote, not against its own size after two delays: on a loaded machine
    /// one late checkpoint makes an interval, and the file's high-water mark, a few times larger
    /// than the first two, which is not growth with the commits.
    #[test]
    fn the_wal_starts_over_under_a_steady_stream_of_commits() {
        let dir = temp_dir("wal-bounded");
        let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().unwrap();
        let store = SqliteDriver::store(dir.to_str().unwrap()).unwrap();
        let wal_bytes = || std::fs::metadata(dir.join(format!("{DB_FILE}-wal"))).map(|m| m.len()).unwrap_or(0);
        let scenario = "x".repeat(16 * 1024);
        let t = std::time::Instant::now();
        let mut commits: u64 = 0;
        // Ten checkpoint delays of commits (bounded in count too).
        while t.elapsed() < CHECKPOINT_DELAY * 10 && commits < 20_000 {
            let room = Admission { queue_capacity: 32_768, per_client: 32_768 };
            rt.block_on(store.insert(NewJob::for_test(scenario.clone()), room)).unwrap();
            commits += 1;
        }
        let late = wal_bytes();
        // Each commit writes at least its scenario's bytes to the WAL: a WAL that grew with the
        // commits would hold at least all of them. Starting over, it holds about one interval's
        // (a tenth); a loaded machine's late checkpoints made that about half of the lower
        // bound once (27 MB after 3,480 commits): three quarters separates the two.
        let written_at_least = commits * scenario.len() as u64;
        assert!(commits >= 100 && late > 0, "{commits} commits, WAL {late} bytes: too few to judge");
        assert!(late < written_at_least * 3 / 4, "WAL {late} bytes after {commits} commits of at least {} bytes each: it grew with the commits", scenario.len());
        drop(store);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
