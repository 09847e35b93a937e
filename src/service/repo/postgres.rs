//! The shared backend: PostgreSQL, for any number of replicas (`--database-url`).
//!
//! **Why `tokio-postgres` + `deadpool-postgres`.** `tokio-postgres` is the async driver much
//! of the Rust PostgreSQL ecosystem builds on; it exposes exactly what this store is made of
//! (`FOR UPDATE SKIP LOCKED`, advisory locks, SQLSTATE codes for the error mapping, and
//! `LISTEN`/`NOTIFY` as `AsyncMessage::Notification`s polled from the connection, so we decide
//! how a lost listener reconnects and announce it), and with `NoTls` and no default features it
//! adds only the wire-protocol crates; `deadpool-postgres` is a small pool with wait/create
//! timeouts and a per-connection statement cache. `sqlx` would also do (its `PgListener`
//! reconnects by itself, `try_recv` makes that visible), but it brings a larger tree (its
//! runtime/TLS feature matrix, query macros that check SQL at build time against a live database or
//! offline metadata, a migration runner) for a few dozen hand-written statements.
//! `apalis` + `apalis-postgres` is a whole job framework with its own job table, worker loop
//! and retry model: it would replace the `Repository` contract instead of implementing it,
//! while ours (claim + lease, cancels in the row, numbered events, sweeps as parent rows) must
//! match the SQLite backend case for case, which a thin driver makes easy to hold to one
//! contract suite.
//!
//! Semantics are those of the SQLite backend ([`super::sqlite`], the reference); what differs:
//!
//! * **Claim** is `SELECT … FOR UPDATE SKIP LOCKED` then an `UPDATE`, in one transaction, so
//!   replicas never take the same job and never wait on each other.
//! * **Admission** (queue capacity, per-client share, idempotency) is serialized cluster-wide by
//!   `pg_advisory_xact_lock` inside the insert's transaction; `INSERT … ON CONFLICT
//!   (idempotency_key) DO NOTHING` guards the key even without the lock. `insert_sweep` (the
//!   unfinished-sweep bound) takes the same lock, `retention` one of its own. Under that lock
//!   `created_at` is at least the database clock and never decreases along `seq`.
//! * **Events** are numbered from the row's `next_event_id` with the row locked `FOR UPDATE`.
//! * **Notices**: every write that changes a job calls `pg_notify('isac_uav', …)` in its
//!   transaction (delivered at commit, to every replica). Each [`PgRepo`] holds one dedicated
//!   `LISTEN` connection (a background task, aborted when the repo is dropped) feeding a
//!   `broadcast` channel; when that connection drops it reconnects with bounded backoff and then
//!   sends [`Notice::Queued`] so waiters re-check what they may have missed.
//! * **Migrations** are versioned (`schema_version`) and run under `pg_advisory_lock`, so
//!   replicas starting together do not race.
//! * **Errors**: connection refused/closed, pool timeouts (5 s), `admin_shutdown`,
//!   `cannot_connect_now`, disk full (`53100`), read-only transactions and every other failure
//!   are [`StoreError::Unavailable`]; `data_corrupted` (`XX001`), `index_corrupted` (`XX002`)
//!   and rows that do not decode are [`StoreError::Corrupt`].
//! * No TLS (`NoTls`): connect over loopback, a unix socket (`host=/run/postgresql`) or a
//!   private network; a URL with `sslmode=require` fails to connect.
//! * Times are Unix ns (as in SQLite) from the writing replica's clock, except `created_at`
//!   (never earlier than the database clock, see `insert_row`); replicas are expected to run
//!   NTP, leases being seconds long.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Duration;

use async_trait::async_trait;
use deadpool_postgres::{GenericClient, Manager, ManagerConfig, Pool, RecyclingMethod, Runtime};
use futures_util::StreamExt;
use time::OffsetDateTime;
use tokio::sync::broadcast;
use tokio_postgres::types::{FromSql, ToSql};
use tokio_postgres::{AsyncMessage, NoTls, Row};
use uuid::Uuid;

use super::*;
use crate::service::jobs::{JobState, Progress};

const STORE: &str = "postgres";

/// The NOTIFY channel.
pub const CHANNEL: &str = "isac_uav";

/// Advisory lock keys (an arbitrary constant prefix, "isac" in ASCII, then a number).
const LOCK_MIGRATE: i64 = 0x6973_6163_0000_0001;
const LOCK_ADMISSION: i64 = 0x6973_6163_0000_0002;
const LOCK_RETENTION: i64 = 0x6973_6163_0000_0004;

/// How long a call waits for a pooled connection, or for a new one to be made.
const POOL_TIMEOUT: Duration = Duration::from_secs(5);
/// Connections in the pool of one replica.
const POOL_SIZE: usize = 16;
/// Backoff of the LISTEN connection's reconnects.
const LISTEN_BACKOFF_MIN: Duration = Duration::from_millis(100);
const LISTEN_BACKOFF_MAX: Duration = Duration::from_secs(5);

/// Versioned migrations, applied in order inside one transaction each.
const MIGRATIONS: &[(i64, &str)] = &[(
    1,
    "
CREATE TABLE jobs (
    seq                 BIGSERIAL PRIMARY KEY,
    id                  TEXT NOT NULL UNIQUE,
    state               TEXT NOT NULL,
    priority            BIGINT NOT NULL,
    created_at          BIGINT NOT NULL,
    started_at          BIGINT,
    finished_at         BIGINT,
    expires_at          BIGINT,
    progress_iteration  BIGINT,
    progress_objective  DOUBLE PRECISION,
    progress_elapsed_ms DOUBLE PRECISION,
    attempts            BIGINT NOT NULL DEFAULT 0,
    error               TEXT,
    cancel_requested    BOOLEAN NOT NULL DEFAULT FALSE,
    lease_owner         TEXT,
    lease_expires_at    BIGINT,
    next_event_id       BIGINT NOT NULL DEFAULT 1,
    request_id          TEXT,
    client              TEXT,
    idempotency_key     TEXT UNIQUE,
    fingerprint         TEXT,
    sweep_id            TEXT,
    sweep_index         BIGINT,
    deadline            BIGINT,
    scenario            TEXT NOT NULL
);
CREATE INDEX jobs_claim ON jobs (priority DESC, seq) WHERE state = 'queued';
CREATE INDEX jobs_state ON jobs (state);
CREATE INDEX jobs_sweep ON jobs (sweep_id, sweep_index);
CREATE INDEX jobs_finished ON jobs (finished_at) WHERE finished_at IS NOT NULL;
CREATE INDEX jobs_lease ON jobs (lease_expires_at) WHERE lease_expires_at IS NOT NULL;
CREATE TABLE job_results (
    job_id TEXT PRIMARY KEY,
    result TEXT NOT NULL
);
CREATE TABLE job_events (
    job_id   TEXT NOT NULL,
    event_id BIGINT NOT NULL,
    kind     TEXT NOT NULL,
    data     TEXT NOT NULL,
    PRIMARY KEY (job_id, event_id)
);
CREATE TABLE sweeps (
    seq              BIGSERIAL PRIMARY KEY,
    id               TEXT NOT NULL UNIQUE,
    request          TEXT NOT NULL,
    parameter        TEXT NOT NULL,
    created_at       BIGINT NOT NULL,
    client           TEXT,
    cancel_requested BOOLEAN NOT NULL DEFAULT FALSE
);
CREATE TABLE probe (id BIGINT PRIMARY KEY, at BIGINT NOT NULL);
",
)];

fn unavailable(detail: impl Into<String>) -> StoreError {
    StoreError::Unavailable { store: STORE, detail: detail.into() }
}

fn corrupt(detail: impl Into<String>) -> StoreError {
    StoreError::Corrupt { store: STORE, detail: detail.into() }
}

/// A driver error as a [`StoreError`]: damaged data is `Corrupt`; everything else (connection
/// refused or closed, `admin_shutdown` 57P01, `crash_shutdown` 57P02, `cannot_connect_now`
/// 57P03, `disk_full` 53100, `read_only_sql_transaction` 25006, serialization failures, ...)
/// is `Unavailable`, which the service retries.
fn map_err(e: tokio_postgres::Error) -> StoreError {
    let detail = match e.as_db_error() {
        Some(db) => format!("{} ({}): {}", db.message(), db.code().code(), e),
        None => e.to_string(),
    };
    match e.code().map(|c| c.code()) {
        Some("XX001") | Some("XX002") => corrupt(detail),
        _ => unavailable(detail),
    }
}

fn map_pool(e: deadpool_postgres::PoolError) -> StoreError {
    match e {
        deadpool_postgres::PoolError::Backend(e) => map_err(e),
        other => unavailable(format!("connection pool: {other}")),
    }
}

/// A column of a row, or `Corrupt` if it does not decode.
fn col<'a, T: FromSql<'a>>(row: &'a Row, i: usize) -> StoreResult<T> {
    row.try_get(i).map_err(|e| corrupt(format!("column {i} does not decode: {e}")))
}

type Params<'a> = &'a [&'a (dyn ToSql + Sync)];

async fn query<C: GenericClient>(c: &C, sql: &str, params: Params<'_>) -> StoreResult<Vec<Row>> {
    let st = c.prepare_cached(sql).await.map_err(map_err)?;
    c.query(&st, params).await.map_err(map_err)
}

async fn query_opt<C: GenericClient>(c: &C, sql: &str, params: Params<'_>) -> StoreResult<Option<Row>> {
    let st = c.prepare_cached(sql).await.map_err(map_err)?;
    c.query_opt(&st, params).await.map_err(map_err)
}

async fn query_one<C: GenericClient>(c: &C, sql: &str, params: Params<'_>) -> StoreResult<Row> {
    let st = c.prepare_cached(sql).await.map_err(map_err)?;
    c.query_one(&st, params).await.map_err(map_err)
}

async fn execute<C: GenericClient>(c: &C, sql: &str, params: Params<'_>) -> StoreResult<u64> {
    let st = c.prepare_cached(sql).await.map_err(map_err)?;
    c.execute(&st, params).await.map_err(map_err)
}

async fn advisory_xact_lock<C: GenericClient>(c: &C, key: i64) -> StoreResult<()> {
    query(c, "SELECT pg_advisory_xact_lock($1)", &[&key]).await.map(|_| ())
}

/// Queue notices for delivery at commit.
async fn notify<C: GenericClient>(c: &C, notices: &[Notice]) -> StoreResult<()> {
    if notices.is_empty() {
        return Ok(());
    }
    let payloads: Vec<String> = notices.iter().map(Notice::encode).collect();
    query(c, "SELECT pg_notify($1, p) FROM unnest($2::text[]) AS p", &[&CHANNEL, &payloads]).await.map(|_| ())
}

/// Jobs in a PostgreSQL database shared by any number of replicas.
pub struct PgRepo {
    pool: Pool,
    notices: broadcast::Sender<Notice>,
    listener: tokio::task::AbortHandle,
}

impl Drop for PgRepo {
    fn drop(&mut self) {
        self.listener.abort();
    }
}

fn pg_config(url: &str) -> StoreResult<tokio_postgres::Config> {
    let mut config: tokio_postgres::Config =
        url.parse().map_err(|e| unavailable(format!("bad PostgreSQL URL: {e}")))?;
    if config.get_connect_timeout().is_none() {
        config.connect_timeout(POOL_TIMEOUT);
    }
    if config.get_application_name().is_none() {
        config.application_name("isac-uav");
    }
    // A peer that vanished without closing (a dead host, a dropped NAT entry) is noticed in
    // about a minute rather than the OS default of hours; matters most for the idle LISTEN
    // connection, which otherwise never writes.
    if config.get_keepalives_idle() >= Duration::from_secs(3600) {
        config.keepalives_idle(Duration::from_secs(30));
    }
    if config.get_keepalives_interval().is_none() {
        config.keepalives_interval(Duration::from_secs(10));
    }
    if config.get_keepalives_retries().is_none() {
        config.keepalives_retries(3);
    }
    Ok(config)
}

async fn migrate(config: &tokio_postgres::Config) -> StoreResult<()> {
    // A connection of its own: the session-level advisory lock dies with it, whatever happens.
    let (mut client, conn) = config.connect(NoTls).await.map_err(map_err)?;
    let conn_task = tokio::spawn(async move {
        let _ = conn.await;
    });
    let out = async {
        client.query("SELECT pg_advisory_lock($1)", &[&LOCK_MIGRATE]).await.map_err(map_err)?;
        client
            .batch_execute("CREATE TABLE IF NOT EXISTS schema_version (version BIGINT NOT NULL)")
            .await
            .map_err(map_err)?;
        let row = client.query_one("SELECT COALESCE(MAX(version), 0) FROM schema_version", &[]).await.map_err(map_err)?;
        let current: i64 = col(&row, 0)?;
        for (version, sql) in MIGRATIONS {
            if *version <= current {
                continue;
            }
            let tx = client.transaction().await.map_err(map_err)?;
            tx.batch_execute(sql).await.map_err(map_err)?;
            tx.execute("INSERT INTO schema_version (version) VALUES ($1)", &[version]).await.map_err(map_err)?;
            tx.commit().await.map_err(map_err)?;
            tracing::info!(version, "applied PostgreSQL migration");
        }
        client.query("SELECT pg_advisory_unlock($1)", &[&LOCK_MIGRATE]).await.map_err(map_err)?;
        Ok::<_, StoreError>(())
    }
    .await;
    drop(client);
    let _ = tokio::time::timeout(Duration::from_secs(1), conn_task).await;
    out
}

/// One LISTEN session: returns when the connection ends (or cannot be made).
async fn listen_once(
    config: &tokio_postgres::Config,
    tx: &broadcast::Sender<Notice>,
    ready: &mut Option<tokio::sync::oneshot::Sender<StoreResult<()>>>,
    reconnected: bool,
) -> StoreResult<()> {
    let (client, mut conn) = config.connect(NoTls).await.map_err(map_err)?;
    let mut messages = futures_util::stream::poll_fn(move |cx| conn.poll_message(cx));
    let sql = format!("LISTEN {CHANNEL}");
    let listen = client.batch_execute(&sql);
    tokio::pin!(listen);
    let mut listening = false;
    loop {
        tokio::select! {
            r = &mut listen, if !listening => {
                r.map_err(map_err)?;
                listening = true;
                if let Some(ready) = ready.take() {
                    let _ = ready.send(Ok(()));
                }
                if reconnected {
                    tracing::info!("PostgreSQL LISTEN connection restored");
                    // Notices sent while we were away are lost: make every waiter look again.
                    let _ = tx.send(Notice::Queued);
                }
            }
            m = messages.next() => match m {
                Some(Ok(AsyncMessage::Notification(n))) => {
                    if n.channel() == CHANNEL {
                        match Notice::decode(n.payload()) {
                            Some(notice) => { let _ = tx.send(notice); }
                            None => tracing::warn!(payload = n.payload(), "undecodable PostgreSQL notice"),
                        }
                    }
                }
                Some(Ok(_)) => {}
                Some(Err(e)) => return Err(map_err(e)),
                None => return Err(unavailable("LISTEN connection closed")),
            }
        }
    }
}

/// The LISTEN task: reconnects with backoff until aborted (by [`PgRepo`]'s drop).
async fn listen_loop(
    config: tokio_postgres::Config,
    tx: broadcast::Sender<Notice>,
    ready: tokio::sync::oneshot::Sender<StoreResult<()>>,
) {
    let mut ready = Some(ready);
    let mut backoff = LISTEN_BACKOFF_MIN;
    let mut reconnected = false;
    loop {
        let started = std::time::Instant::now();
        let err = match listen_once(&config, &tx, &mut ready, reconnected).await {
            Ok(()) => unavailable("LISTEN ended"),
            Err(e) => e,
        };
        if let Some(ready) = ready.take() {
            let _ = ready.send(Err(err));
            return;
        }
        if started.elapsed() > LISTEN_BACKOFF_MAX * 2 {
            backoff = LISTEN_BACKOFF_MIN;
        }
        tracing::warn!(error = %err, retry_in_ms = backoff.as_millis() as u64, "PostgreSQL LISTEN connection lost; reconnecting");
        tokio::time::sleep(backoff).await;
        backoff = (backoff * 2).min(LISTEN_BACKOFF_MAX);
        reconnected = true;
    }
}

impl PgRepo {
    /// Connect (`postgres://user@host:port/db` or `host=/run/postgresql user=… dbname=…`), run
    /// the migrations and start the LISTEN task. Must be called inside a tokio runtime.
    pub async fn connect(url: &str) -> StoreResult<Arc<PgRepo>> {
        let config = pg_config(url)?;
        migrate(&config).await?;
        let manager = Manager::from_config(
            config.clone(),
            NoTls,
            ManagerConfig { recycling_method: RecyclingMethod::Fast },
        );
        let pool = Pool::builder(manager)
            .max_size(POOL_SIZE)
            .wait_timeout(Some(POOL_TIMEOUT))
            .create_timeout(Some(POOL_TIMEOUT))
            .recycle_timeout(Some(POOL_TIMEOUT))
            .runtime(Runtime::Tokio1)
            .build()
            .map_err(|e| unavailable(format!("cannot build the connection pool: {e}")))?;
        let (notices, _) = broadcast::channel(1024);
        let (ready_tx, ready_rx) = tokio::sync::oneshot::channel();
        let task = tokio::spawn(listen_loop(config, notices.clone(), ready_tx));
        let listener = task.abort_handle();
        // From here on the repo owns the task: an early return drops it and aborts the task.
        let repo = Arc::new(PgRepo { pool, notices, listener });
        match tokio::time::timeout(POOL_TIMEOUT * 2, ready_rx).await {
            Ok(Ok(Ok(()))) => Ok(repo),
            Ok(Ok(Err(e))) => Err(e),
            Ok(Err(_)) => Err(unavailable("LISTEN task ended")),
            Err(_) => Err(unavailable("LISTEN connection timed out")),
        }
    }

    async fn client(&self) -> StoreResult<deadpool_postgres::Object> {
        self.pool.get().await.map_err(map_pool)
    }
}

fn now_ns() -> i64 {
    ns(OffsetDateTime::now_utc())
}

fn expiry(now: OffsetDateTime, ttl: Duration) -> i64 {
    ns(now).saturating_add(dur_ns(ttl.min(MAX_TTL)))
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
fn meta_at(row: &Row) -> StoreResult<(JobMeta, i64)> {
    let id: String = col(row, 0)?;
    let state: String = col(row, 1)?;
    let it: Option<i64> = col(row, 6)?;
    let obj: Option<f64> = col(row, 7)?;
    let el: Option<f64> = col(row, 8)?;
    let sweep_id: Option<String> = col(row, 12)?;
    let sweep_index: Option<i64> = col(row, 13)?;
    let sweep = match (sweep_id, sweep_index) {
        (Some(s), Some(i)) => Some((parse_uuid(&s)?, i.clamp(0, u32::MAX as i64) as u32)),
        _ => None,
    };
    let attempts: i64 = col(row, 9)?;
    Ok((
        JobMeta {
            id: parse_uuid(&id)?,
            state: parse_state(&state)?,
            created_at: from_ns(col(row, 2)?),
            started_at: col::<Option<i64>>(row, 3)?.map(from_ns),
            finished_at: col::<Option<i64>>(row, 4)?.map(from_ns),
            expires_at: col::<Option<i64>>(row, 5)?.map(from_ns),
            progress: match (it, obj, el) {
                (Some(i), Some(o), Some(e)) => Some(Progress { iteration: i.max(0) as usize, objective_bps_hz: o, elapsed_ms: e }),
                _ => None,
            },
            attempts: attempts.clamp(0, u32::MAX as i64) as u32,
            error: col(row, 10)?,
            cancel_requested: col(row, 11)?,
            sweep,
            request_id: col(row, 14)?,
            lease_owner: col(row, 15)?,
        },
        col(row, 16)?,
    ))
}

async fn get_meta_tx<C: GenericClient>(c: &C, id: Uuid) -> StoreResult<Option<JobMeta>> {
    let sql = format!("SELECT {META_COLUMNS} FROM jobs WHERE id = $1");
    match query_opt(c, &sql, &[&id.to_string()]).await? {
        None => Ok(None),
        Some(r) => Ok(Some(meta_at(&r)?.0)),
    }
}

/// [`get_meta_tx`] with the row locked until the transaction ends.
async fn lock_meta<C: GenericClient>(c: &C, id: Uuid) -> StoreResult<Option<JobMeta>> {
    let sql = format!("SELECT {META_COLUMNS} FROM jobs WHERE id = $1 FOR UPDATE");
    match query_opt(c, &sql, &[&id.to_string()]).await? {
        None => Ok(None),
        Some(r) => Ok(Some(meta_at(&r)?.0)),
    }
}

/// Append events to a job's log, numbering them from the row's counter (the row locked), and
/// trim old progress.
async fn append_events<C: GenericClient>(c: &C, id: Uuid, events: &[(EventKind, String)]) -> StoreResult<()> {
    if events.is_empty() {
        return Ok(());
    }
    let key = id.to_string();
    let row = query_one(c, "SELECT next_event_id FROM jobs WHERE id = $1 FOR UPDATE", &[&key]).await?;
    let next: i64 = col(&row, 0)?;
    let kinds: Vec<&str> = events.iter().map(|(k, _)| k.as_str()).collect();
    let datas: Vec<&str> = events.iter().map(|(_, d)| d.as_str()).collect();
    execute(
        c,
        "INSERT INTO job_events (job_id, event_id, kind, data)
         SELECT $1, $2 + t.i - 1, t.k, t.d FROM unnest($3::text[], $4::text[]) WITH ORDINALITY AS t(k, d, i)",
        &[&key, &next, &kinds, &datas],
    )
    .await?;
    let new_next = next + events.len() as i64;
    execute(c, "UPDATE jobs SET next_event_id = $2 WHERE id = $1", &[&key, &new_next]).await?;
    if events.iter().any(|(k, _)| *k == EventKind::Progress) && new_next > EVENT_LOG_CAPACITY as i64 {
        execute(
            c,
            "DELETE FROM job_events WHERE job_id = $1 AND kind = 'progress' AND event_id < $2",
            &[&key, &(new_next - EVENT_LOG_CAPACITY as i64)],
        )
        .await?;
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

/// Does `owner` hold the running job's lease? Locks the row. Some(cancel_requested) if so.
async fn owns<C: GenericClient>(c: &C, id: Uuid, owner: &str) -> StoreResult<Option<(bool, Option<Uuid>)>> {
    let row = query_opt(
        c,
        "SELECT state, lease_owner, cancel_requested, sweep_id FROM jobs WHERE id = $1 FOR UPDATE",
        &[&id.to_string()],
    )
    .await?;
    let Some(row) = row else { return Ok(None) };
    let state: String = col(&row, 0)?;
    let lease_owner: Option<String> = col(&row, 1)?;
    let cancel: bool = col(&row, 2)?;
    let sweep: Option<String> = col(&row, 3)?;
    if state == "running" && lease_owner.as_deref() == Some(owner) {
        Ok(Some((cancel, sweep.as_deref().map(parse_uuid).transpose()?)))
    } else {
        Ok(None)
    }
}

async fn set_progress<C: GenericClient>(c: &C, id: Uuid, p: &Progress) -> StoreResult<()> {
    execute(
        c,
        "UPDATE jobs SET progress_iteration = $2, progress_objective = $3, progress_elapsed_ms = $4 WHERE id = $1",
        &[&id.to_string(), &(p.iteration.min(i64::MAX as usize) as i64), &p.objective_bps_hz, &p.elapsed_ms],
    )
    .await
    .map(|_| ())
}

async fn cancel_queued<C: GenericClient>(c: &C, id: Uuid, ttl: Duration) -> StoreResult<()> {
    let now = OffsetDateTime::now_utc();
    execute(
        c,
        "UPDATE jobs SET state = 'cancelled', cancel_requested = TRUE, finished_at = $2, expires_at = $3 WHERE id = $1",
        &[&id.to_string(), &ns(now), &expiry(now, ttl)],
    )
    .await?;
    append_events(c, id, &state_events(JobState::Cancelled, now)).await
}

async fn sweep_row<C: GenericClient>(c: &C, id: Uuid) -> StoreResult<Option<(SweepRow, i64)>> {
    let row = query_opt(
        c,
        "SELECT seq, request, parameter, created_at, cancel_requested FROM sweeps WHERE id = $1",
        &[&id.to_string()],
    )
    .await?;
    let Some(row) = row else { return Ok(None) };
    let seq: i64 = col(&row, 0)?;
    let mut sweep = SweepRow {
        id,
        request_json: col(&row, 1)?,
        parameter: col(&row, 2)?,
        created_at: from_ns(col(&row, 3)?),
        cancel_requested: col(&row, 4)?,
        counts: JobState::ALL.iter().map(|&s| (s, 0)).collect(),
        finished_at: None,
        expires_at: None,
    };
    let rows = query(
        c,
        "SELECT state, COUNT(*), MAX(finished_at), MIN(expires_at) FROM jobs WHERE sweep_id = $1 GROUP BY state",
        &[&id.to_string()],
    )
    .await?;
    let mut finished_max: Option<i64> = None;
    let mut expires_min: Option<i64> = None;
    for r in &rows {
        let s: String = col(r, 0)?;
        let n: i64 = col(r, 1)?;
        let f: Option<i64> = col(r, 2)?;
        let e: Option<i64> = col(r, 3)?;
        *sweep.counts.entry(parse_state(&s)?).or_default() += n.max(0) as u64;
        finished_max = finished_max.max(f);
        expires_min = match (expires_min, e) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        };
    }
    if sweep.done() == sweep.total() {
        sweep.finished_at = finished_max.map(from_ns);
        sweep.expires_at = expires_min.map(from_ns);
    }
    Ok(Some((sweep, seq)))
}

/// Insert a queued row and its `queued` event; false if the idempotency key already exists.
///
/// `created_at` is the latest of the caller's time, the database clock and the previous row's
/// `created_at`: every insert holds [`LOCK_ADMISSION`], so `created_at` never decreases along
/// `seq` across replicas (whatever their clocks) and "newest first" is one order.
async fn insert_row<C: GenericClient>(c: &C, job: &NewJob) -> StoreResult<bool> {
    let (key, fingerprint) = match &job.idempotency {
        Some((k, f)) => (Some(k.as_str()), Some(f.as_str())),
        None => (None, None),
    };
    let inserted = query_opt(
        c,
        "INSERT INTO jobs (id, state, priority, created_at, request_id, client, idempotency_key, fingerprint,
             sweep_id, sweep_index, deadline, scenario)
         VALUES ($1, 'queued', $2,
             GREATEST($3::bigint, (EXTRACT(EPOCH FROM clock_timestamp()) * 1000000000)::bigint,
                      COALESCE((SELECT created_at FROM jobs ORDER BY seq DESC LIMIT 1), 0)),
             $4, $5, $6, $7, $8, $9, $10, $11)
         ON CONFLICT (idempotency_key) DO NOTHING RETURNING created_at",
        &[
            &job.id.to_string(),
            &job.priority.as_i64(),
            &ns(job.created_at),
            &job.request_id,
            &job.client,
            &key,
            &fingerprint,
            &job.sweep.map(|(s, _)| s.to_string()),
            &job.sweep.map(|(_, i)| i as i64),
            &job.deadline.map(ns),
            &job.scenario_json,
        ],
    )
    .await?;
    let Some(row) = inserted else { return Ok(false) };
    let created_at = from_ns(col(&row, 0)?);
    append_events(c, job.id, &state_events(JobState::Queued, created_at)).await?;
    Ok(true)
}

async fn existing_by_key<C: GenericClient>(c: &C, key: &str, fingerprint: &str) -> StoreResult<Option<Inserted>> {
    let Some(row) = query_opt(c, "SELECT id, fingerprint FROM jobs WHERE idempotency_key = $1", &[&key]).await? else {
        return Ok(None);
    };
    let id: String = col(&row, 0)?;
    let fp: Option<String> = col(&row, 1)?;
    let meta = get_meta_tx(c, parse_uuid(&id)?).await?.ok_or_else(|| corrupt("idempotency row vanished"))?;
    Ok(Some(Inserted::Existing { job: meta, same_request: fp.as_deref() == Some(fingerprint) }))
}

fn ids_of(rows: &[Row]) -> StoreResult<Vec<Uuid>> {
    rows.iter().map(|r| parse_uuid(&col::<String>(r, 0)?)).collect()
}

#[async_trait]
impl Repository for PgRepo {
    fn backend(&self) -> &'static str {
        STORE
    }

    async fn insert(&self, job: NewJob, admission: Admission) -> StoreResult<Inserted> {
        let mut client = self.client().await?;
        let tx = client.transaction().await.map_err(map_err)?;
        // One admission at a time across the cluster: the counts below stay true until commit.
        advisory_xact_lock(&tx, LOCK_ADMISSION).await?;
        if let Some((key, fingerprint)) = &job.idempotency {
            if let Some(existing) = existing_by_key(&tx, key, fingerprint).await? {
                return Ok(existing);
            }
        }
        if job.sweep.is_none() {
            let row = query_one(&tx, "SELECT COUNT(*) FROM jobs WHERE state = 'queued' AND sweep_id IS NULL", &[]).await?;
            let queued: i64 = col(&row, 0)?;
            if queued.max(0) as u64 >= admission.queue_capacity {
                return Ok(Inserted::QueueFull);
            }
            if let Some(client) = &job.client {
                let row = query_one(
                    &tx,
                    "SELECT COUNT(*) FROM jobs WHERE state = 'queued' AND sweep_id IS NULL AND client = $1",
                    &[client],
                )
                .await?;
                let mine: i64 = col(&row, 0)?;
                if mine.max(0) as u64 >= admission.per_client {
                    return Ok(Inserted::ClientShareFull { share: admission.per_client });
                }
            }
        }
        if !insert_row(&tx, &job).await? {
            // The key was written by a transaction that committed after our check (only possible
            // for a writer that skipped the admission lock): theirs is the job.
            drop(tx);
            let (key, fingerprint) = job.idempotency.as_ref().ok_or_else(|| corrupt("conflict without a key"))?;
            return existing_by_key(&client, key, fingerprint)
                .await?
                .ok_or_else(|| unavailable("idempotency key conflicted, then vanished; retry"));
        }
        let meta = get_meta_tx(&tx, job.id).await?.ok_or_else(|| corrupt("inserted row vanished"))?;
        notify(&tx, &[Notice::Queued, Notice::Job(job.id)]).await?;
        tx.commit().await.map_err(map_err)?;
        Ok(Inserted::New(meta))
    }

    async fn claim(&self, owner: &str, lease: Duration) -> StoreResult<Option<Claimed>> {
        let mut client = self.client().await?;
        let tx = client.transaction().await.map_err(map_err)?;
        let row = query_opt(
            &tx,
            "SELECT id, scenario, attempts, request_id, deadline, cancel_requested, sweep_id FROM jobs
             WHERE state = 'queued' ORDER BY priority DESC, seq ASC LIMIT 1 FOR UPDATE SKIP LOCKED",
            &[],
        )
        .await?;
        let Some(row) = row else { return Ok(None) };
        let id: String = col(&row, 0)?;
        let uuid = parse_uuid(&id)?;
        let attempts: i64 = col(&row, 2)?;
        let sweep: Option<String> = col(&row, 6)?;
        let now = OffsetDateTime::now_utc();
        let attempt = attempts.max(0) + 1;
        execute(
            &tx,
            "UPDATE jobs SET state = 'running', started_at = $2, attempts = $3, lease_owner = $4,
                 lease_expires_at = $5 WHERE id = $1",
            &[&id, &ns(now), &attempt, &owner, &ns(now).saturating_add(dur_ns(lease))],
        )
        .await?;
        append_events(&tx, uuid, &state_events(JobState::Running, now)).await?;
        let mut notices = vec![Notice::Job(uuid)];
        if let Some(s) = &sweep {
            notices.push(Notice::Sweep(parse_uuid(s)?));
        }
        notify(&tx, &notices).await?;
        let claimed = Claimed {
            id: uuid,
            scenario_json: col(&row, 1)?,
            attempt: attempt.clamp(0, u32::MAX as i64) as u32,
            request_id: col(&row, 3)?,
            deadline: col::<Option<i64>>(&row, 4)?.map(from_ns),
            cancel_requested: col(&row, 5)?,
        };
        tx.commit().await.map_err(map_err)?;
        Ok(Some(claimed))
    }

    async fn heartbeat(&self, id: Uuid, owner: &str, lease: Duration) -> StoreResult<Owned> {
        let mut client = self.client().await?;
        let tx = client.transaction().await.map_err(map_err)?;
        let Some((cancel, _)) = owns(&tx, id, owner).await? else { return Ok(Owned::Lost) };
        execute(
            &tx,
            "UPDATE jobs SET lease_expires_at = $2 WHERE id = $1",
            &[&id.to_string(), &now_ns().saturating_add(dur_ns(lease))],
        )
        .await?;
        tx.commit().await.map_err(map_err)?;
        Ok(Owned::Yes { cancel_requested: cancel })
    }

    async fn progress(&self, id: Uuid, owner: &str, progress: &[Progress]) -> StoreResult<Owned> {
        let mut client = self.client().await?;
        let tx = client.transaction().await.map_err(map_err)?;
        let Some((cancel, _)) = owns(&tx, id, owner).await? else { return Ok(Owned::Lost) };
        let Some(last) = progress.last() else { return Ok(Owned::Yes { cancel_requested: cancel }) };
        set_progress(&tx, id, last).await?;
        let events: Vec<_> = progress.iter().map(|p| (EventKind::Progress, progress_event_data(p))).collect();
        append_events(&tx, id, &events).await?;
        notify(&tx, &[Notice::Job(id)]).await?;
        tx.commit().await.map_err(map_err)?;
        Ok(Owned::Yes { cancel_requested: cancel })
    }

    async fn finish(&self, id: Uuid, owner: &str, finish: Finish) -> StoreResult<Owned> {
        let mut client = self.client().await?;
        let tx = client.transaction().await.map_err(map_err)?;
        let Some((_, sweep)) = owns(&tx, id, owner).await? else { return Ok(Owned::Lost) };
        let now = OffsetDateTime::now_utc();
        if let Some(p) = &finish.progress {
            set_progress(&tx, id, p).await?;
        }
        execute(
            &tx,
            "UPDATE jobs SET state = $2, finished_at = $3, expires_at = $4, error = $5, lease_owner = NULL,
                 lease_expires_at = NULL WHERE id = $1",
            &[&id.to_string(), &finish.state.as_str(), &ns(now), &expiry(now, finish.ttl), &finish.error],
        )
        .await?;
        if let Some(result) = &finish.result_json {
            execute(
                &tx,
                "INSERT INTO job_results (job_id, result) VALUES ($1, $2)
                 ON CONFLICT (job_id) DO UPDATE SET result = EXCLUDED.result",
                &[&id.to_string(), result],
            )
            .await?;
        }
        append_events(&tx, id, &state_events(finish.state, now)).await?;
        let mut notices = vec![Notice::Job(id)];
        if let Some(s) = sweep {
            notices.push(Notice::Sweep(s));
        }
        notify(&tx, &notices).await?;
        tx.commit().await.map_err(map_err)?;
        Ok(Owned::Yes { cancel_requested: false })
    }

    async fn release(&self, id: Uuid, owner: &str, progress: Option<Progress>) -> StoreResult<Owned> {
        let mut client = self.client().await?;
        let tx = client.transaction().await.map_err(map_err)?;
        let Some((cancel, _)) = owns(&tx, id, owner).await? else { return Ok(Owned::Lost) };
        if let Some(p) = &progress {
            set_progress(&tx, id, p).await?;
        }
        execute(
            &tx,
            "UPDATE jobs SET state = 'queued', lease_owner = NULL, lease_expires_at = NULL WHERE id = $1",
            &[&id.to_string()],
        )
        .await?;
        append_events(&tx, id, &state_events(JobState::Queued, OffsetDateTime::now_utc())).await?;
        notify(&tx, &[Notice::Queued, Notice::Job(id)]).await?;
        tx.commit().await.map_err(map_err)?;
        Ok(Owned::Yes { cancel_requested: cancel })
    }

    async fn request_cancel(&self, id: Uuid, ttl: Duration) -> StoreResult<Option<CancelOutcome>> {
        let mut client = self.client().await?;
        let tx = client.transaction().await.map_err(map_err)?;
        let Some(meta) = lock_meta(&tx, id).await? else { return Ok(None) };
        let mut notices = vec![];
        if let Some((s, _)) = meta.sweep {
            notices.push(Notice::Sweep(s));
        }
        let outcome = match meta.state {
            JobState::Queued => {
                cancel_queued(&tx, id, ttl).await?;
                notices.push(Notice::Job(id));
                CancelOutcome::Cancelled(get_meta_tx(&tx, id).await?.ok_or_else(|| corrupt("row vanished"))?)
            }
            JobState::Running => {
                execute(&tx, "UPDATE jobs SET cancel_requested = TRUE WHERE id = $1", &[&id.to_string()]).await?;
                notices.push(Notice::Cancel(id));
                CancelOutcome::Requested(get_meta_tx(&tx, id).await?.ok_or_else(|| corrupt("row vanished"))?)
            }
            _ => CancelOutcome::Finished(meta),
        };
        notify(&tx, &notices).await?;
        tx.commit().await.map_err(map_err)?;
        Ok(Some(outcome))
    }

    async fn reap(&self, max_attempts: u32, ttl: Duration, all_running: bool) -> StoreResult<Reaped> {
        let mut client = self.client().await?;
        let tx = client.transaction().await.map_err(map_err)?;
        let now = OffsetDateTime::now_utc();
        // SKIP LOCKED: a row being heartbeaten (or reaped by another replica) is left alone.
        let rows = query(
            &tx,
            "SELECT id, attempts, sweep_id FROM jobs WHERE state = 'running' AND ($1 OR lease_expires_at < $2)
             ORDER BY seq FOR UPDATE SKIP LOCKED",
            &[&all_running, &ns(now)],
        )
        .await?;
        let mut reaped = Reaped::default();
        let mut notices = vec![];
        for row in &rows {
            let id: String = col(row, 0)?;
            let attempts: i64 = col(row, 1)?;
            let sweep: Option<String> = col(row, 2)?;
            let uuid = parse_uuid(&id)?;
            if attempts >= max_attempts as i64 {
                let reason = format!(
                    "abandoned after {attempts} starts: the replica running it stopped (crashed or lost the \
                     store) each time; --max-attempts is {max_attempts}"
                );
                execute(
                    &tx,
                    "UPDATE jobs SET state = 'failed', finished_at = $2, expires_at = $3, lease_owner = NULL,
                         lease_expires_at = NULL, error = $4 WHERE id = $1",
                    &[&id, &ns(now), &expiry(now, ttl), &reason],
                )
                .await?;
                append_events(&tx, uuid, &state_events(JobState::Failed, now)).await?;
                reaped.failed.push(uuid);
            } else {
                execute(
                    &tx,
                    "UPDATE jobs SET state = 'queued', lease_owner = NULL, lease_expires_at = NULL WHERE id = $1",
                    &[&id],
                )
                .await?;
                append_events(&tx, uuid, &state_events(JobState::Queued, now)).await?;
                reaped.requeued.push(uuid);
            }
            notices.push(Notice::Job(uuid));
            if let Some(s) = &sweep {
                notices.push(Notice::Sweep(parse_uuid(s)?));
            }
        }
        if !reaped.requeued.is_empty() {
            notices.push(Notice::Queued);
        }
        notify(&tx, &notices).await?;
        tx.commit().await.map_err(map_err)?;
        Ok(reaped)
    }

    async fn get(&self, id: Uuid) -> StoreResult<Option<JobFull>> {
        let client = self.client().await?;
        let sql = format!(
            "SELECT {META_COLUMNS}, scenario, (SELECT result FROM job_results r WHERE r.job_id = jobs.id)
             FROM jobs WHERE id = $1"
        );
        let Some(row) = query_opt(&client, &sql, &[&id.to_string()]).await? else { return Ok(None) };
        let (meta, _) = meta_at(&row)?;
        Ok(Some(JobFull { meta, scenario_json: col(&row, 17)?, result_json: col(&row, 18)? }))
    }

    async fn get_meta(&self, id: Uuid) -> StoreResult<Option<JobMeta>> {
        let client = self.client().await?;
        get_meta_tx(&client, id).await
    }

    async fn list(&self, filter: &JobFilter, limit: usize, cursor: Option<&str>) -> StoreResult<Page<JobMeta>> {
        let below = parse_cursor(cursor)?.unwrap_or(i64::MAX);
        let state = filter.state.map(|s| s.as_str().to_string());
        let sweep = filter.sweep.map(|s| s.to_string());
        let limit = limit.max(1);
        let client = self.client().await?;
        let sql = format!(
            "SELECT {META_COLUMNS} FROM jobs WHERE seq < $1 AND ($2::text IS NULL OR state = $2::text)
             AND ($3::text IS NULL OR sweep_id = $3::text) ORDER BY seq DESC LIMIT $4"
        );
        let rows = query(&client, &sql, &[&below, &state, &sweep, &(limit.min(i64::MAX as usize - 1) as i64 + 1)]).await?;
        let mut items = Vec::new();
        let mut last_seq = None;
        let mut more = false;
        for r in &rows {
            let (meta, seq) = meta_at(r)?;
            if items.len() == limit {
                more = true;
                break;
            }
            items.push(meta);
            last_seq = Some(seq);
        }
        Ok(Page { items, next_cursor: if more { last_seq.map(|s| s.to_string()) } else { None } })
    }

    async fn events_after(&self, id: Uuid, after: u64, limit: usize) -> StoreResult<Vec<StoredEvent>> {
        let client = self.client().await?;
        let rows = query(
            &client,
            "SELECT event_id, kind, data FROM job_events WHERE job_id = $1 AND event_id > $2 ORDER BY event_id LIMIT $3",
            &[&id.to_string(), &(after.min(i64::MAX as u64) as i64), &(limit.clamp(1, i64::MAX as usize) as i64)],
        )
        .await?;
        rows.iter()
            .map(|r| {
                let eid: i64 = col(r, 0)?;
                let kind: String = col(r, 1)?;
                let kind = EventKind::parse(&kind).ok_or_else(|| corrupt(format!("bad event kind `{kind}`")))?;
                Ok(StoredEvent { id: eid.max(0) as u64, kind, data: col(r, 2)? })
            })
            .collect()
    }

    async fn counts(&self) -> StoreResult<BTreeMap<JobState, u64>> {
        let client = self.client().await?;
        let rows = query(&client, "SELECT state, COUNT(*) FROM jobs GROUP BY state", &[]).await?;
        let mut counts: BTreeMap<JobState, u64> = JobState::ALL.iter().map(|&s| (s, 0)).collect();
        for r in &rows {
            let s: String = col(r, 0)?;
            let n: i64 = col(r, 1)?;
            *counts.entry(parse_state(&s)?).or_default() += n.max(0) as u64;
        }
        Ok(counts)
    }

    async fn insert_sweep(&self, sweep: NewSweep, points: Vec<NewJob>, max_unfinished: u64) -> StoreResult<SweepInserted> {
        let mut client = self.client().await?;
        let tx = client.transaction().await.map_err(map_err)?;
        // The same lock as `insert`: the unfinished-sweep bound holds across replicas, and
        // `created_at` stays monotonic along `seq` (see `insert_row`).
        advisory_xact_lock(&tx, LOCK_ADMISSION).await?;
        let row = query_one(
            &tx,
            "SELECT COUNT(DISTINCT sweep_id) FROM jobs WHERE sweep_id IS NOT NULL AND state IN ('queued', 'running')",
            &[],
        )
        .await?;
        let unfinished: i64 = col(&row, 0)?;
        if unfinished.max(0) as u64 >= max_unfinished {
            return Ok(SweepInserted::TooMany);
        }
        execute(
            &tx,
            "INSERT INTO sweeps (id, request, parameter, created_at, client) VALUES ($1, $2, $3, $4, $5)",
            &[&sweep.id.to_string(), &sweep.request_json, &sweep.parameter, &ns(sweep.created_at), &sweep.client],
        )
        .await?;
        for p in &points {
            if !insert_row(&tx, p).await? {
                return Err(unavailable(format!("sweep point {} reuses an idempotency key", p.id)));
            }
        }
        let row = sweep_row(&tx, sweep.id).await?.ok_or_else(|| corrupt("inserted sweep vanished"))?.0;
        notify(&tx, &[Notice::Queued, Notice::Sweep(sweep.id)]).await?;
        tx.commit().await.map_err(map_err)?;
        Ok(SweepInserted::New(row))
    }

    async fn get_sweep(&self, id: Uuid) -> StoreResult<Option<SweepRow>> {
        let client = self.client().await?;
        Ok(sweep_row(&client, id).await?.map(|(s, _)| s))
    }

    async fn sweep_points(&self, id: Uuid, with_results: bool) -> StoreResult<Vec<SweepPointRow>> {
        let client = self.client().await?;
        let sql = if with_results {
            "SELECT j.sweep_index, j.id, j.state, j.error, r.result FROM jobs j
             LEFT JOIN job_results r ON r.job_id = j.id WHERE j.sweep_id = $1 ORDER BY j.sweep_index"
        } else {
            "SELECT sweep_index, id, state, error, NULL::text FROM jobs WHERE sweep_id = $1 ORDER BY sweep_index"
        };
        let rows = query(&client, sql, &[&id.to_string()]).await?;
        rows.iter()
            .map(|r| {
                let index: Option<i64> = col(r, 0)?;
                let job: String = col(r, 1)?;
                let state: String = col(r, 2)?;
                Ok(SweepPointRow {
                    index: index.unwrap_or(0).clamp(0, u32::MAX as i64) as u32,
                    job_id: parse_uuid(&job)?,
                    state: parse_state(&state)?,
                    error: col(r, 3)?,
                    result_json: col(r, 4)?,
                })
            })
            .collect()
    }

    async fn list_sweeps(&self, filter: &SweepFilter, limit: usize, cursor: Option<&str>) -> StoreResult<Page<SweepRow>> {
        let below = parse_cursor(cursor)?.unwrap_or(i64::MAX);
        let want = filter.state;
        let limit = limit.max(1);
        let client = self.client().await?;
        // The state is derived from the points, so the filter applies after the counts; scan in
        // pages of ids to keep each step bounded.
        let mut items = Vec::new();
        let mut cursor = below;
        let mut next_cursor = None;
        'outer: loop {
            let rows = query(&client, "SELECT seq, id FROM sweeps WHERE seq < $1 ORDER BY seq DESC LIMIT 256", &[&cursor]).await?;
            if rows.is_empty() {
                break;
            }
            for r in &rows {
                let seq: i64 = col(r, 0)?;
                let id: String = col(r, 1)?;
                cursor = seq;
                let Some((row, _)) = sweep_row(&client, parse_uuid(&id)?).await? else { continue };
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
    }

    async fn cancel_sweep(&self, id: Uuid, ttl: Duration) -> StoreResult<Option<SweepRow>> {
        let mut client = self.client().await?;
        let tx = client.transaction().await.map_err(map_err)?;
        // Lock the sweep row first: concurrent cancels of one sweep take turns.
        let changed =
            execute(&tx, "UPDATE sweeps SET cancel_requested = cancel_requested WHERE id = $1", &[&id.to_string()]).await?;
        if changed == 0 {
            return Ok(None);
        }
        // A finished sweep is left as it is (like a finished job).
        let (before, _) = sweep_row(&tx, id).await?.ok_or_else(|| corrupt("sweep vanished"))?;
        if before.done() == before.total() {
            return Ok(Some(before));
        }
        execute(&tx, "UPDATE sweeps SET cancel_requested = TRUE WHERE id = $1", &[&id.to_string()]).await?;
        let mut notices = vec![Notice::Sweep(id)];
        let queued = query(
            &tx,
            "SELECT id FROM jobs WHERE sweep_id = $1 AND state = 'queued' ORDER BY seq FOR UPDATE",
            &[&id.to_string()],
        )
        .await?;
        for j in ids_of(&queued)? {
            cancel_queued(&tx, j, ttl).await?;
            notices.push(Notice::Job(j));
        }
        let running = query(
            &tx,
            "UPDATE jobs SET cancel_requested = TRUE WHERE sweep_id = $1 AND state = 'running' RETURNING id",
            &[&id.to_string()],
        )
        .await?;
        for j in ids_of(&running)? {
            notices.push(Notice::Cancel(j));
        }
        let row = sweep_row(&tx, id).await?.ok_or_else(|| corrupt("sweep vanished"))?.0;
        notify(&tx, &notices).await?;
        tx.commit().await.map_err(map_err)?;
        Ok(Some(row))
    }

    async fn retention(&self, retention: Retention) -> StoreResult<u64> {
        let mut client = self.client().await?;
        let tx = client.transaction().await.map_err(map_err)?;
        advisory_xact_lock(&tx, LOCK_RETENTION).await?;
        let now = now_ns();
        // Points of unfinished sweeps stay: the sweep's record needs them.
        let keep_live_sweeps = "(sweep_id IS NULL OR sweep_id NOT IN
             (SELECT DISTINCT sweep_id FROM jobs WHERE sweep_id IS NOT NULL AND state IN ('queued', 'running')))";
        let sql = format!("SELECT id FROM jobs WHERE finished_at IS NOT NULL AND expires_at < $1 AND {keep_live_sweeps}");
        let mut doomed: Vec<String> =
            query(&tx, &sql, &[&now]).await?.iter().map(|r| col::<String>(r, 0)).collect::<StoreResult<_>>()?;
        let row = query_one(&tx, "SELECT COUNT(*) FROM jobs WHERE finished_at IS NOT NULL", &[]).await?;
        let finished: i64 = col(&row, 0)?;
        let over = (finished.max(0) as u64).saturating_sub(doomed.len() as u64).saturating_sub(retention.max_jobs);
        if over > 0 {
            let sql = format!(
                "SELECT id FROM jobs WHERE finished_at IS NOT NULL AND NOT (expires_at < $1) AND {keep_live_sweeps}
                 ORDER BY finished_at ASC, seq ASC LIMIT $2"
            );
            let more = query(&tx, &sql, &[&now, &(over.min(i64::MAX as u64) as i64)]).await?;
            for r in &more {
                doomed.push(col(r, 0)?);
            }
        }
        if !doomed.is_empty() {
            execute(&tx, "DELETE FROM job_events WHERE job_id = ANY($1)", &[&doomed]).await?;
            execute(&tx, "DELETE FROM job_results WHERE job_id = ANY($1)", &[&doomed]).await?;
            execute(&tx, "DELETE FROM jobs WHERE id = ANY($1)", &[&doomed]).await?;
        }
        execute(
            &tx,
            "DELETE FROM sweeps WHERE id NOT IN (SELECT DISTINCT sweep_id FROM jobs WHERE sweep_id IS NOT NULL)",
            &[],
        )
        .await?;
        tx.commit().await.map_err(map_err)?;
        Ok(doomed.len() as u64)
    }

    async fn probe(&self) -> StoreResult<()> {
        let client = self.client().await?;
        execute(
            &client,
            "INSERT INTO probe (id, at) VALUES (1, $1) ON CONFLICT (id) DO UPDATE SET at = EXCLUDED.at",
            &[&now_ns()],
        )
        .await
        .map(|_| ())
    }

    fn notices(&self) -> broadcast::Receiver<Notice> {
        self.notices.subscribe()
    }
}
