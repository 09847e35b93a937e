//! The shared driver: PostgreSQL, for any number of replicas (`--database-url`). It runs
//! [`Tx`] as the statements of [`super::sql`]; the rules are in [`super::lifecycle`] and there.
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
//! How it translates the lifecycle:
//!
//! * **One statement per step.** Every [`Tx`] call is one statement: a patch, its events, its
//!   result and its NOTIFYs are one data-modifying CTE. Single-statement transitions run in
//!   autocommit, without BEGIN/COMMIT.
//! * **Database time.** Every time is `now()` (the transaction's start) in Unix ns, plus an
//!   offset; rows read back carry it. A replica's clock is never written.
//! * **Claims** are `SELECT … FOR UPDATE SKIP LOCKED`, so replicas never take the same job and
//!   never wait on each other; so are the reaper's expired leases.
//! * **Admission** needs no lock: the places of the queue and of each client are unique
//!   indexes, and an insert that finds its place taken does nothing (`ON CONFLICT DO NOTHING`).
//!   Only sweep inserts (rare, up to 20 000 rows) take `pg_advisory_xact_lock`, for the bound on
//!   unfinished sweeps.
//! * **Notices**: `pg_notify('isac_uav', …)` in the writing statement (delivered at commit, to
//!   every replica). Each [`PgDriver`] holds one dedicated `LISTEN` connection (a background
//!   task, aborted when the driver is dropped) feeding a `broadcast` channel; when that
//!   connection drops it reconnects with bounded backoff and then sends [`Notice::Resync`] so
//!   every waiter looks again at what it may have missed.
//! * **Transactions** run on a task of their own, so a caller that goes away (a client that
//!   disconnects) never leaves a connection inside an open transaction.
//! * **Migrations** are versioned (`schema_version`) and run under `pg_advisory_lock`, so
//!   replicas starting together do not race.
//! * **Errors**: connection refused/closed, pool timeouts (5 s), `admin_shutdown`,
//!   `cannot_connect_now`, disk full (`53100`), read-only transactions and every other failure
//!   are [`StoreError::Unavailable`]; `data_corrupted` (`XX001`), `index_corrupted` (`XX002`)
//!   and rows that do not decode are [`StoreError::Corrupt`].
//! * No TLS (`NoTls`): connect over loopback, a unix socket (`host=/run/postgresql`) or a
//!   private network; a URL with `sslmode=require` fails to connect.

use std::sync::Arc;
use std::time::Duration;

use async_trait::async_trait;
use deadpool_postgres::{GenericClient, Manager, ManagerConfig, Object, Pool, RecyclingMethod, Runtime};
use futures_util::StreamExt;
use tokio::sync::broadcast;
use tokio_postgres::types::{FromSql, ToSql};
use tokio_postgres::{AsyncMessage, NoTls, Row};
use uuid::Uuid;

use super::driver::*;
use super::sql::{self, Arg, Dialect, Sql, PG_NOW};
use super::*;

const STORE: &str = "postgres";

/// The NOTIFY channel.
pub const CHANNEL: &str = "isac_uav";

/// Advisory lock keys (an arbitrary constant prefix, "isac" in ASCII, then a number).
const LOCK_MIGRATE: i64 = 0x6973_6163_0000_0001;
const LOCK_SWEEPS: i64 = 0x6973_6163_0000_0003;

/// How long a call waits for a pooled connection, or for a new one to be made.
const POOL_TIMEOUT: Duration = Duration::from_secs(5);
/// The default deadline of one store call (`--store-timeout-s`): a transaction, from taking a
/// connection to its COMMIT, that has not ended by then fails `Unavailable` and its connection
/// is closed. A database that drops packets (a partition, not a refusal) is noticed in this
/// long instead of when TCP gives up.
pub const DEFAULT_DEADLINE: Duration = Duration::from_secs(5);
/// TCP keepalive of every connection: idle time, interval and probes. With TCP_USER_TIMEOUT (the
/// longest that sent data may stay unacknowledged, the deadline), a silent peer is dropped in
/// seconds, the idle LISTEN connection included.
const KEEPALIVE_IDLE: Duration = Duration::from_secs(5);
const KEEPALIVE_INTERVAL: Duration = Duration::from_secs(2);
const KEEPALIVE_RETRIES: u32 = 3;
/// Connections in the pool of one replica.
const POOL_SIZE: usize = 16;
/// Backoff of the LISTEN connection's reconnects.
const LISTEN_BACKOFF_MIN: Duration = Duration::from_millis(100);
const LISTEN_BACKOFF_MAX: Duration = Duration::from_secs(5);

/// Versioned migrations, applied in order inside one transaction each.
const MIGRATIONS: &[(i64, &str)] = &[
    (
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
),
    // Claims fence every write of a run; admission places replace the advisory lock; an event
    // row may hold several consecutive events; idempotency keys carry their client.
    (
        2,
        "
ALTER TABLE jobs ADD COLUMN claim_id TEXT;
ALTER TABLE jobs ADD COLUMN queue_slot BIGINT;
ALTER TABLE jobs ADD COLUMN client_slot BIGINT;
CREATE UNIQUE INDEX jobs_queue_slot ON jobs (queue_slot) WHERE queue_slot IS NOT NULL;
CREATE UNIQUE INDEX jobs_client_slot ON jobs (client, client_slot) WHERE client_slot IS NOT NULL;
ALTER TABLE job_events ADD COLUMN span BIGINT NOT NULL DEFAULT 1;
ALTER TABLE job_events ADD COLUMN at BIGINT;
UPDATE jobs SET idempotency_key = 'anon' || chr(10) || idempotency_key WHERE idempotency_key IS NOT NULL;
",
    ),
    // Results are TOASTed with lz4 instead of pglz: measured (the store alone, durable, 400
    // jobs) a finish and the next claim took 3.8 ms with a 22 KB result and 10.8 ms with 127 KB
    // under pglz, 1.8 and 3.5 ms under lz4. A server built without lz4 keeps pglz.
    (
        3,
        "
DO $$ BEGIN
    ALTER TABLE job_results ALTER COLUMN result SET COMPRESSION lz4;
EXCEPTION WHEN feature_not_supported THEN
    RAISE NOTICE 'this server has no lz4; results stay compressed with pglz';
END $$;
",
    ),
    // Results are compressed by the replica (`codec`), so a finish sends and stores a few KB
    // instead of the JSON (350 KB at S = 300); already compressed, they are not compressed
    // again. Results stored before stay in `result` and read as they are.
    (
        4,
        "
ALTER TABLE job_results ADD COLUMN result_lz4 BYTEA;
ALTER TABLE job_results ALTER COLUMN result DROP NOT NULL;
ALTER TABLE job_results ALTER COLUMN result_lz4 SET STORAGE EXTERNAL;
",
    ),
    // Tenants (one per API key of `--api-keys-file`): every job and sweep belongs to one. Rows
    // from before belong to the default tenant (no auth, or the one `--api-key`), so they stay
    // readable; a constant default adds the column without rewriting the table.
    (
        5,
        "
ALTER TABLE jobs ADD COLUMN tenant TEXT NOT NULL DEFAULT 'default';
ALTER TABLE sweeps ADD COLUMN tenant TEXT NOT NULL DEFAULT 'default';
",
    ),
];

fn unavailable(detail: impl Into<String>) -> StoreError {
    StoreError::Unavailable { store: STORE, detail: detail.into() }
}

fn corrupt(detail: impl Into<String>) -> StoreError {
    StoreError::Corrupt { store: STORE, detail: detail.into() }
}

/// A stored result: compressed (`result_lz4`, [`codec`]), or plain JSON stored before.
fn stored_result(text: Option<String>, encoded: Option<Vec<u8>>) -> StoreResult<Option<String>> {
    codec::read_result(STORE, text, encoded)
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

type Args<'a> = &'a [&'a (dyn ToSql + Sync)];

async fn query<C: GenericClient>(c: &C, sql: &str, params: Args<'_>) -> StoreResult<Vec<Row>> {
    let st = c.prepare_cached(sql).await.map_err(map_err)?;
    c.query(&st, params).await.map_err(map_err)
}

async fn execute<C: GenericClient>(c: &C, sql: &str, params: Args<'_>) -> StoreResult<u64> {
    let st = c.prepare_cached(sql).await.map_err(map_err)?;
    c.execute(&st, params).await.map_err(map_err)
}

fn pg_config(url: &str, deadline: Duration) -> StoreResult<tokio_postgres::Config> {
    let mut config: tokio_postgres::Config =
        url.parse().map_err(|e| unavailable(format!("bad PostgreSQL URL: {e}")))?;
    if config.get_connect_timeout().is_none() {
        config.connect_timeout(deadline.min(POOL_TIMEOUT));
    }
    if config.get_application_name().is_none() {
        config.application_name("isac-uav");
    }
    // A peer that vanished without closing (a partition, a dead host, a dropped NAT entry) is
    // noticed in seconds rather than the OS default of hours: keepalives for the idle LISTEN
    // connection, which otherwise never writes, and TCP_USER_TIMEOUT for data sent into the
    // void. (A URL's own settings win.)
    if config.get_keepalives_idle() >= Duration::from_secs(3600) {
        config.keepalives_idle(KEEPALIVE_IDLE);
    }
    if config.get_keepalives_interval().is_none() {
        config.keepalives_interval(KEEPALIVE_INTERVAL);
    }
    if config.get_keepalives_retries().is_none() {
        config.keepalives_retries(KEEPALIVE_RETRIES);
    }
    if config.get_tcp_user_timeout().is_none() {
        config.tcp_user_timeout(deadline);
    }
    // The server gives up a statement at the deadline too (a lock wait, a slow plan), so it
    // never works on for a replica that has stopped waiting.
    if config.get_options().is_none() {
        config.options(format!("-c statement_timeout={}", deadline.as_millis().max(1)));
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
                    let _ = tx.send(Notice::Resync);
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

/// The LISTEN task: reconnects with backoff until aborted (by [`PgDriver`]'s drop).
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

/// Jobs in a PostgreSQL database shared by any number of replicas.
pub struct PgDriver {
    pool: Pool,
    /// The deadline of one call ([`DEFAULT_DEADLINE`]).
    deadline: Duration,
    notices: broadcast::Sender<Notice>,
    listener: tokio::task::AbortHandle,
}

impl Drop for PgDriver {
    fn drop(&mut self) {
        self.listener.abort();
    }
}

impl PgDriver {
    /// Connect (`postgres://user@host:port/db` or `host=/run/postgresql user=… dbname=…`), run
    /// the migrations and start the LISTEN task. Must be called inside a tokio runtime.
    pub async fn connect(url: &str) -> StoreResult<Arc<PgDriver>> {
        PgDriver::connect_with(url, DEFAULT_DEADLINE).await
    }

    /// [`PgDriver::connect`] with `deadline` for every call: connect, statement, TCP.
    pub async fn connect_with(url: &str, deadline: Duration) -> StoreResult<Arc<PgDriver>> {
        let deadline = deadline.max(Duration::from_millis(100));
        let config = pg_config(url, deadline)?;
        migrate(&config).await?;
        let manager =
            Manager::from_config(config.clone(), NoTls, ManagerConfig { recycling_method: RecyclingMethod::Fast });
        let pool_timeout = deadline.min(POOL_TIMEOUT);
        let pool = Pool::builder(manager)
            .max_size(POOL_SIZE)
            .wait_timeout(Some(pool_timeout))
            .create_timeout(Some(pool_timeout))
            .recycle_timeout(Some(pool_timeout))
            .runtime(Runtime::Tokio1)
            .build()
            .map_err(|e| unavailable(format!("cannot build the connection pool: {e}")))?;
        let (notices, _) = broadcast::channel(1024);
        let (ready_tx, ready_rx) = tokio::sync::oneshot::channel();
        let task = tokio::spawn(listen_loop(config, notices.clone(), ready_tx));
        let listener = task.abort_handle();
        // From here on the driver owns the task: an early return drops it and aborts the task.
        let driver = Arc::new(PgDriver { pool, deadline, notices, listener });
        match tokio::time::timeout(POOL_TIMEOUT * 2, ready_rx).await {
            Ok(Ok(Ok(()))) => Ok(driver),
            Ok(Ok(Err(e))) => Err(e),
            Ok(Err(_)) => Err(unavailable("LISTEN task ended")),
            Err(_) => Err(unavailable("LISTEN connection timed out")),
        }
    }

    /// The store on `url` (see [`PgDriver::connect`]).
    pub async fn store(url: &str) -> StoreResult<Store> {
        Ok(Store::new(PgDriver::connect(url).await?))
    }

    /// The store on `url` with `deadline` for every call (`--store-timeout-s`).
    pub async fn store_with(url: &str, deadline: Duration) -> StoreResult<Store> {
        Ok(Store::new(PgDriver::connect_with(url, deadline).await?))
    }
}

#[async_trait]
impl Driver for PgDriver {
    fn name(&self) -> &'static str {
        STORE
    }

    async fn run(&self, mode: Mode, work: Work) -> StoreResult<()> {
        let pool = self.pool.clone();
        let deadline = self.deadline;
        // On a task of its own: a caller dropped mid-way cannot leave the connection inside
        // an open transaction.
        let task = tokio::spawn(async move {
            let until = tokio::time::Instant::now() + deadline;
            let late = || unavailable(format!("no answer from PostgreSQL within {} ms", deadline.as_millis()));
            let client = tokio::time::timeout_at(until, pool.get()).await.map_err(|_| late())?.map_err(map_pool)?;
            let done = tokio::time::timeout_at(until, async {
                if mode == Mode::Tx {
                    client.batch_execute("BEGIN").await.map_err(|e| (map_err(e), false))?;
                }
                let mut tx = PgTx { c: &client };
                let out = work(&mut tx).await;
                if mode == Mode::Tx {
                    let end = if out.is_ok() { "COMMIT" } else { "ROLLBACK" };
                    if let Err(e) = client.batch_execute(end).await {
                        return Err((out.err().unwrap_or_else(|| map_err(e)), true));
                    }
                }
                out.map_err(|e| (e, false))
            })
            .await;
            match done {
                Ok(Ok(())) => Ok(()),
                Ok(Err((e, unclean))) => {
                    if unclean {
                        // A connection whose transaction did not end cleanly is not reused.
                        let _ = Object::take(client);
                    }
                    Err(e)
                }
                Err(_) => {
                    // Past the deadline: the connection is mid-statement (or its peer is gone);
                    // it is closed, never handed to the next caller.
                    let _ = Object::take(client);
                    Err(late())
                }
            }
        });
        task.await.map_err(|e| unavailable(format!("store task failed: {e}")))?
    }

    fn notices(&self) -> broadcast::Receiver<Notice> {
        self.notices.subscribe()
    }

    fn exclusive(&self) -> bool {
        false
    }
}

struct PgTx<'a> {
    c: &'a Object,
}

fn parse_uuid(s: &str) -> StoreResult<Uuid> {
    sql::parse_uuid(STORE, s)
}

fn parse_state(s: &str) -> StoreResult<JobState> {
    sql::parse_state(STORE, s)
}

impl sql::Columns for Row {
    fn text(&self, i: usize) -> StoreResult<Option<String>> {
        col(self, i)
    }
    fn int(&self, i: usize) -> StoreResult<Option<i64>> {
        col(self, i)
    }
    fn real(&self, i: usize) -> StoreResult<Option<f64>> {
        col(self, i)
    }
    fn flag(&self, i: usize) -> StoreResult<bool> {
        col(self, i)
    }
}

/// A [`JobRow`] from the columns of [`Sql::job_columns`].
fn job_row(row: &Row) -> StoreResult<JobRow> {
    sql::job_row(STORE, row, col(row, sql::META_LEN)?)
}

/// The arguments of a statement as PostgreSQL parameters.
fn params(s: &Sql) -> Vec<Box<dyn ToSql + Sync + Send>> {
    s.args
        .iter()
        .map(|a| -> Box<dyn ToSql + Sync + Send> {
            match a.clone() {
                Arg::Int(v) => Box::new(v),
                Arg::Real(v) => Box::new(v),
                Arg::Text(v) => Box::new(v),
                Arg::Bool(v) => Box::new(v),
                Arg::Ints(v) => Box::new(v),
                Arg::Texts(v) => Box::new(v),
                Arg::Bytes(v) => Box::new(v),
            }
        })
        .collect()
}

fn notice_payloads(notices: &[Notice]) -> Vec<String> {
    notices.iter().map(Notice::encode).collect()
}

const D: Dialect = Dialect::Postgres;

impl PgTx<'_> {
    async fn all(&self, s: &Sql) -> StoreResult<Vec<Row>> {
        let p = params(s);
        let refs: Vec<&(dyn ToSql + Sync)> = p.iter().map(|b| b.as_ref() as &(dyn ToSql + Sync)).collect();
        query(self.c, &s.text, &refs).await
    }

    async fn one(&self, s: &Sql) -> StoreResult<Option<Row>> {
        Ok(self.all(s).await?.into_iter().next())
    }

    async fn exec(&self, s: &Sql) -> StoreResult<()> {
        let p = params(s);
        let refs: Vec<&(dyn ToSql + Sync)> = p.iter().map(|b| b.as_ref() as &(dyn ToSql + Sync)).collect();
        execute(self.c, &s.text, &refs).await.map(|_| ())
    }

    async fn rows(&self, s: &Sql) -> StoreResult<Vec<JobRow>> {
        self.all(s).await?.iter().map(job_row).collect()
    }

    async fn ids(&self, s: &Sql) -> StoreResult<Vec<Uuid>> {
        self.all(s).await?.iter().map(|r| parse_uuid(&col::<String>(r, 0)?)).collect()
    }

    async fn count(&self, s: &Sql) -> StoreResult<u64> {
        let row = self.one(s).await?.ok_or_else(|| corrupt("a count returned no row"))?;
        Ok(col::<i64>(&row, 0)?.max(0) as u64)
    }

    /// The NOTIFYs of `notices` as a CTE named `n` over the rows of CTE `over`.
    fn notify_cte(s: &mut Sql, over: &str, notices: &[Notice]) -> String {
        let (channel, payloads) = (s.arg(CHANNEL), s.arg(Arg::Texts(notice_payloads(notices))));
        format!("n AS (SELECT pg_notify({channel}, x) FROM {over}, unnest({payloads}) AS x)")
    }
}

#[async_trait]
impl Tx for PgTx<'_> {
    async fn insert_job(&mut self, row: &NewRow<'_>, notices: &[Notice]) -> StoreResult<Option<JobRow>> {
        let mut s = Sql::new(D);
        let insert = sql::insert_job(&mut s, row.job, row.queue_place, row.client_place, row.admission);
        let first = sql::FIRST_EVENT;
        let (span, kind, data) = (s.arg(first.span()), s.arg(first.kind()), s.arg(first.data()));
        let notify = PgTx::notify_cte(&mut s, "j", notices);
        let cols = s.job_columns();
        s.text = format!(
            "WITH j AS ({insert} RETURNING *),
             e AS (INSERT INTO job_events (job_id, event_id, span, kind, at, data)
                   SELECT id, 1, {span}, {kind}, created_at, {data} FROM j),
             {notify}
             SELECT {cols}, (SELECT COUNT(*) FROM n) FROM j"
        );
        self.one(&s).await?.as_ref().map(job_row).transpose()
    }

    async fn insert_sweep(&mut self, sweep: &NewSweep, points: &[NewJob]) -> StoreResult<()> {
        execute(
            self.c,
            &format!("INSERT INTO sweeps (id, request, parameter, created_at, client, tenant) VALUES ($1, $2, $3, {PG_NOW}, $4, $5)"),
            &[&sweep.id.to_string(), &sweep.request_json, &sweep.parameter, &sweep.client, &sweep.tenant],
        )
        .await?;
        let ids: Vec<String> = points.iter().map(|p| p.id.to_string()).collect();
        let priorities: Vec<i64> = points.iter().map(|p| p.priority.as_i64()).collect();
        let requests: Vec<Option<String>> = points.iter().map(|p| p.request_id.clone()).collect();
        let clients: Vec<Option<String>> = points.iter().map(|p| p.client.clone()).collect();
        let sweeps: Vec<Option<String>> = points.iter().map(|p| p.sweep.map(|(s, _)| s.to_string())).collect();
        let indexes: Vec<Option<i64>> = points.iter().map(|p| p.sweep.map(|(_, i)| i as i64)).collect();
        let scenarios: Vec<&str> = points.iter().map(|p| p.scenario_json.as_str()).collect();
        // Every point in one statement: a sweep may hold 20 000.
        let first = sql::FIRST_EVENT;
        let sql = format!(
            "WITH j AS (
                 INSERT INTO jobs (id, state, priority, created_at, request_id, client, sweep_id, sweep_index, scenario,
                     next_event_id, tenant)
                 SELECT t.id, $11::text, t.pr, {PG_NOW}, t.rq, t.cl, t.sw, t.ix, t.sc, $12::bigint, $9::text
                 FROM unnest($1::text[], $2::bigint[], $3::text[], $4::text[], $5::text[], $6::bigint[], $7::text[])
                     AS t(id, pr, rq, cl, sw, ix, sc)
                 RETURNING id, created_at)
             INSERT INTO job_events (job_id, event_id, span, kind, at, data)
             SELECT id, 1, $13::bigint, $10::text, created_at, $8::text FROM j"
        );
        execute(
            self.c,
            &sql,
            &[
                &ids,
                &priorities,
                &requests,
                &clients,
                &sweeps,
                &indexes,
                &scenarios,
                &first.data(),
                &sweep.tenant,
                &first.kind(),
                &JobState::Queued.as_str(),
                &sql::first_event_next_id(),
                &first.span(),
            ],
        )
        .await?;
        Ok(())
    }

    async fn lock_job(&mut self, id: Uuid) -> StoreResult<Option<JobRow>> {
        Ok(self.rows(&sql::job(D, id, true)).await?.into_iter().next())
    }

    async fn lock_next_queued(&mut self) -> StoreResult<Option<(JobRow, String)>> {
        match self.one(&sql::lock_next_queued(D)).await? {
            None => Ok(None),
            Some(r) => Ok(Some((job_row(&r)?, col(&r, sql::META_LEN + 1)?))),
        }
    }

    async fn lock_claim(&mut self, claim: Uuid) -> StoreResult<Option<JobRow>> {
        Ok(self.rows(&sql::lock_claim(D, claim)).await?.into_iter().next())
    }

    async fn lock_expired(&mut self, all: bool) -> StoreResult<Vec<JobRow>> {
        self.rows(&sql::lock_expired(D, all)).await
    }

    async fn lock_sweep_points(&mut self, sweep: Uuid, state: JobState) -> StoreResult<Vec<JobRow>> {
        self.rows(&sql::lock_sweep_points(D, sweep, state)).await
    }

    async fn patch_job(
        &mut self,
        id: Uuid,
        guard: Guard,
        patch: &Patch,
        events: &[NewEvent],
        notices: &[Notice],
    ) -> StoreResult<Option<JobRow>> {
        let (offsets, total) = event_layout(events);
        let mut s = Sql::new(D);
        // One statement: the row, its events, its result and its NOTIFYs.
        let mut ctes = vec![format!("u AS ({} RETURNING *)", sql::patch_job(&mut s, id, guard, patch, total))];
        if !events.is_empty() {
            let spans: Vec<i64> = events.iter().map(NewEvent::span).collect();
            let kinds: Vec<String> = events.iter().map(|e| e.kind().to_string()).collect();
            let datas: Vec<String> = events.iter().map(NewEvent::data).collect();
            let first = format!("u.next_event_id - {}", s.arg(total));
            let (offsets, spans, kinds, datas) =
                (s.arg(Arg::Ints(offsets)), s.arg(Arg::Ints(spans)), s.arg(Arg::Texts(kinds)), s.arg(Arg::Texts(datas)));
            ctes.push(format!(
                "e AS (INSERT INTO job_events (job_id, event_id, span, kind, at, data)
                       SELECT u.id, {first} + t.off, t.span, t.kind, {PG_NOW}, t.data
                       FROM u, unnest({offsets}, {spans}, {kinds}, {datas}) AS t(off, span, kind, data))"
            ));
            if sql::trims(events) {
                let trim = sql::trim_progress(&mut s, "(SELECT id FROM u)", "(SELECT next_event_id FROM u)");
                ctes.push(format!("d AS ({trim})"));
            }
        }
        if let Some(result) = &patch.result {
            let (text, encoded) = match codec::encode_result(result) {
                Some(bytes) => (None, Some(bytes)),
                None => (Some(result.clone()), None),
            };
            let (text, encoded) = (s.arg(Arg::Text(text)), s.arg(Arg::Bytes(encoded)));
            ctes.push(format!(
                "r AS (INSERT INTO job_results (job_id, result, result_lz4) SELECT u.id, {text}, {encoded} FROM u
                       ON CONFLICT (job_id) DO UPDATE SET result = EXCLUDED.result, result_lz4 = EXCLUDED.result_lz4)"
            ));
        }
        let mut tail = String::new();
        if !notices.is_empty() {
            ctes.push(PgTx::notify_cte(&mut s, "u", notices));
            tail.push_str(", (SELECT COUNT(*) FROM n)");
        }
        let cols = s.job_columns();
        s.text = format!("WITH {} SELECT {cols}{tail} FROM u", ctes.join(",\n"));
        self.one(&s).await?.as_ref().map(job_row).transpose()
    }

    async fn notify(&mut self, notices: &[Notice]) -> StoreResult<()> {
        if notices.is_empty() {
            return Ok(());
        }
        query(self.c, "SELECT pg_notify($1, p) FROM unnest($2::text[]) AS p", &[&CHANNEL, &notice_payloads(notices)])
            .await
            .map(|_| ())
    }

    async fn serialize(&mut self, what: Serial) -> StoreResult<()> {
        let key = match what {
            Serial::SweepAdmission => LOCK_SWEEPS,
        };
        query(self.c, "SELECT pg_advisory_xact_lock($1)", &[&key]).await.map(|_| ())
    }

    async fn lock_sweep(&mut self, id: Uuid) -> StoreResult<Option<SweepBase>> {
        self.one(&sql::sweep_base(D, id, true)).await?.map(|r| sweep_base(&r)).transpose()
    }

    async fn set_sweep_cancelled(&mut self, id: Uuid) -> StoreResult<()> {
        self.exec(&sql::set_sweep_cancelled(D, id)).await
    }

    async fn delete_jobs(&mut self, ids: &[Uuid]) -> StoreResult<()> {
        let ids: Vec<String> = ids.iter().map(Uuid::to_string).collect();
        execute(self.c, "DELETE FROM job_events WHERE job_id = ANY($1)", &[&ids]).await?;
        execute(self.c, "DELETE FROM job_results WHERE job_id = ANY($1)", &[&ids]).await?;
        execute(self.c, "DELETE FROM jobs WHERE id = ANY($1)", &[&ids]).await?;
        Ok(())
    }

    async fn delete_orphan_sweeps(&mut self) -> StoreResult<()> {
        self.exec(&sql::delete_orphan_sweeps(D)).await
    }

    async fn probe(&mut self) -> StoreResult<()> {
        self.exec(&sql::probe(D)).await
    }

    async fn job_by_key(&mut self, stored_key: &str) -> StoreResult<Option<(JobMeta, Option<String>)>> {
        match self.one(&sql::job_by_key(D, stored_key)).await? {
            None => Ok(None),
            Some(r) => Ok(Some((job_row(&r)?.meta, col(&r, sql::META_LEN + 1)?))),
        }
    }

    async fn places_used(&mut self, client: Option<&str>) -> StoreResult<PlacesUsed> {
        let row = self.one(&sql::places_used(D, client)).await?.ok_or_else(|| corrupt("a count returned no row"))?;
        Ok(PlacesUsed { queue: col::<i64>(&row, 0)?.max(0) as u64, client: col::<i64>(&row, 1)?.max(0) as u64 })
    }

    async fn free_places(
        &mut self,
        admission: Admission,
        client: Option<&str>,
        from: (i64, i64),
    ) -> StoreResult<(Option<i64>, Option<i64>)> {
        // Both places in one round trip.
        let mut s = Sql::new(D);
        let queue = sql::free_place(&mut s, sql::int(admission.queue_capacity), from.0, None);
        let client = match client {
            Some(c) => format!("({})", sql::free_place(&mut s, sql::int(admission.per_client), from.1, Some(c))),
            None => "NULL::bigint".to_string(),
        };
        s.text = format!("SELECT ({queue}), {client}");
        let row = self.one(&s).await?.ok_or_else(|| corrupt("a place query returned no row"))?;
        Ok((col(&row, 0)?, col(&row, 1)?))
    }

    async fn get_job(&mut self, id: Uuid) -> StoreResult<Option<JobFull>> {
        let Some(row) = self.one(&sql::job_full(D, id)).await? else { return Ok(None) };
        let at = sql::META_LEN + 1;
        let result_json = stored_result(col(&row, at + 1)?, col(&row, at + 2)?)?;
        Ok(Some(JobFull { meta: job_row(&row)?.meta, scenario_json: col(&row, at)?, result_json }))
    }

    async fn get_meta(&mut self, id: Uuid) -> StoreResult<Option<JobMeta>> {
        Ok(self.rows(&sql::job(D, id, false)).await?.into_iter().next().map(|r| r.meta))
    }

    async fn list_jobs(&mut self, filter: &JobFilter, below: i64, limit: usize) -> StoreResult<Vec<(JobMeta, i64)>> {
        let rows = self.rows(&sql::list_jobs(D, filter, below, limit)).await?;
        Ok(rows.into_iter().map(|r| (r.meta, r.seq)).collect())
    }

    async fn event_rows(&mut self, id: Uuid, after: i64, limit: usize) -> StoreResult<Vec<EventRecord>> {
        self.all(&sql::event_rows(D, id, after, limit))
            .await?
            .iter()
            .map(|r| Ok(EventRecord { first_id: col(r, 0)?, span: col(r, 1)?, kind: col(r, 2)?, at_ns: col(r, 3)?, data: col(r, 4)? }))
            .collect()
    }

    async fn counts(&mut self) -> StoreResult<Vec<(JobState, u64)>> {
        let rows = self.all(&sql::counts(D)).await?;
        rows.iter().map(|r| Ok((parse_state(&col::<String>(r, 0)?)?, col::<i64>(r, 1)?.max(0) as u64))).collect()
    }

    async fn unfinished_sweeps(&mut self) -> StoreResult<u64> {
        self.count(&sql::unfinished_sweeps(D)).await
    }

    async fn sweep_base(&mut self, id: Uuid) -> StoreResult<Option<SweepBase>> {
        self.one(&sql::sweep_base(D, id, false)).await?.map(|r| sweep_base(&r)).transpose()
    }

    async fn sweep_stats(&mut self, id: Uuid) -> StoreResult<Vec<StateStats>> {
        let rows = self.all(&sql::sweep_stats(D, id)).await?;
        rows.iter()
            .map(|r| {
                Ok(StateStats {
                    state: parse_state(&col::<String>(r, 0)?)?,
                    count: col::<i64>(r, 1)?.max(0) as u64,
                    max_finished_ns: col(r, 2)?,
                    min_expires_ns: col(r, 3)?,
                })
            })
            .collect()
    }

    async fn sweep_points(&mut self, id: Uuid, with_results: bool) -> StoreResult<Vec<SweepPointRow>> {
        let rows = self.all(&sql::sweep_points(D, id, with_results)).await?;
        rows.iter()
            .map(|r| {
                let index: Option<i64> = col(r, 0)?;
                Ok(SweepPointRow {
                    index: index.unwrap_or(0).clamp(0, u32::MAX as i64) as u32,
                    job_id: parse_uuid(&col::<String>(r, 1)?)?,
                    state: parse_state(&col::<String>(r, 2)?)?,
                    error: col(r, 3)?,
                    result_json: stored_result(col(r, 4)?, col(r, 5)?)?,
                })
            })
            .collect()
    }

    async fn sweep_page(&mut self, below: i64, limit: usize, tenant: Option<&str>) -> StoreResult<Vec<(i64, Uuid)>> {
        let rows = self.all(&sql::sweep_page(D, below, limit, tenant)).await?;
        rows.iter().map(|r| Ok((col(r, 0)?, parse_uuid(&col::<String>(r, 1)?)?))).collect()
    }

    async fn doomed(&mut self, which: Doomed, now: Ts) -> StoreResult<Vec<Uuid>> {
        self.ids(&sql::doomed(D, which, now)).await
    }

    async fn count_finished(&mut self) -> StoreResult<u64> {
        self.count(&sql::count_finished(D)).await
    }
}

fn sweep_base(r: &Row) -> StoreResult<SweepBase> {
    Ok(SweepBase {
        seq: col(r, 0)?,
        request_json: col(r, 1)?,
        parameter: col(r, 2)?,
        created_at_ns: col(r, 3)?,
        cancel_requested: col(r, 4)?,
        tenant: col(r, 5)?,
    })
}
