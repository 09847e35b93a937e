//! Parameter sweeps over HTTP (issue 5): `POST /v1/sweeps` plans a [`crate::sweep::SweepRequest`]
//! and runs every (value, algorithm) point as a job on the service's worker pool.
//!
//! * **Queue feeding.** A sweep is accepted when the shared job queue is not full at submission
//!   time (else 503 + `Retry-After`, like `POST /v1/jobs`) and fewer than `--queue-capacity`
//!   sweeps are unfinished. A per-sweep feeder task then puts its points on the queue in plan
//!   order as slots free up, keeping at most `2 × --workers` of its points queued or running at
//!   once, so a sweep of any size (up to [`crate::sweep::MAX_POINTS`]) runs without being
//!   refused and single jobs and other sweeps still get queue slots in between.
//! * **Durability.** Sweeps live in the same SQLite database as jobs (tables `sweeps` and
//!   `sweep_points`, own connection): the sweep row is committed before the 202, each point's
//!   result is written as it finishes, the final state when the sweep ends. After a restart an
//!   unfinished sweep is planned again from its stored request and only the points without a
//!   stored result are queued. Finished sweeps expire after `--result-ttl` like jobs.
//! * **Records.** `points` lists the finished points only, in plan order (values outer,
//!   algorithms inner); `progress.done / progress.total` counts finished points (a failed point
//!   counts as done and is named in `error`). `DELETE` cancels the queued points and stops the
//!   running ones cooperatively; the sweep ends `cancelled` keeping the points finished before.

use std::collections::{HashMap, VecDeque};
use std::path::Path as FsPath;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use axum::body::Bytes;
use axum::extract::rejection::{BytesRejection, FailedToBufferBody, QueryRejection};
use axum::extract::{FromRequest, Path, Query, Request, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use rusqlite::{params, Connection, OptionalExtension};
use serde::{Deserialize, Serialize};
use time::OffsetDateTime;
use tokio::sync::{watch, Notify};
use utoipa::{IntoParams, ToSchema};
use uuid::Uuid;

use crate::model::FieldError;
use crate::sweep::{self, PlannedPoint, SweepPoint, SweepRequest, SweepResult};

use super::error::{AppError, Problem};
use super::jobs::{Job, JobState};
use super::routes::{is_json_content_type, DEFAULT_LIMIT, MAX_LIMIT, MAX_WAIT_MS, RETRY_AFTER_S};
use super::{limits, AppState, Config};

/// Finished sweeps kept in memory; older ones are read back from the database.
pub const FINISHED_SWEEP_CACHE: usize = 64;
/// How often a feeder looks at its points.
const FEED_TICK: Duration = Duration::from_millis(40);

const SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS sweeps (
    seq          INTEGER PRIMARY KEY AUTOINCREMENT,
    id           TEXT NOT NULL UNIQUE,
    request      TEXT NOT NULL,          -- SweepRequest JSON as submitted
    parameter    TEXT NOT NULL,
    state        TEXT NOT NULL,
    total        INTEGER NOT NULL,
    created_at   INTEGER NOT NULL,       -- Unix time, ns
    finished_at  INTEGER,
    expires_at   INTEGER,
    error        TEXT
);
CREATE INDEX IF NOT EXISTS sweeps_state ON sweeps(state);
CREATE TABLE IF NOT EXISTS sweep_points (
    sweep_id     TEXT NOT NULL,
    idx          INTEGER NOT NULL,
    point        TEXT,                   -- SweepPoint JSON (null when the point failed)
    error        TEXT,
    PRIMARY KEY (sweep_id, idx)
);
";

fn ns(t: OffsetDateTime) -> i64 {
    t.unix_timestamp_nanos() as i64
}

fn from_ns(v: i64) -> OffsetDateTime {
    OffsetDateTime::from_unix_timestamp_nanos(v as i128).unwrap_or(OffsetDateTime::UNIX_EPOCH)
}

fn sql_err(e: rusqlite::Error) -> String {
    format!("sweep store: {e}")
}

/// `{done, total}` of a sweep.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct SweepProgress {
    /// Points finished (including failed ones).
    pub done: usize,
    /// Points planned (values × algorithms).
    pub total: usize,
}

/// The sweep document of `GET /v1/sweeps/{id}`.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct SweepRecord {
    /// Sweep id (UUID v4).
    #[schema(value_type = String, format = "uuid")]
    pub id: Uuid,
    /// `queued` (accepted, no point started), `running`, then `succeeded`, `failed` (a point's
    /// solver crashed; see `error`) or `cancelled`.
    pub state: JobState,
    /// When the sweep was accepted (RFC 3339).
    #[serde(with = "time::serde::rfc3339")]
    #[schema(value_type = String, format = DateTime)]
    pub created_at: OffsetDateTime,
    /// When it reached a terminal state (RFC 3339); null before.
    #[serde(with = "time::serde::rfc3339::option")]
    #[schema(value_type = Option<String>, format = DateTime)]
    pub finished_at: Option<OffsetDateTime>,
    pub progress: SweepProgress,
    /// The swept dotted path.
    pub parameter: String,
    /// The finished points, in plan order (values outer, algorithms inner); pending, cancelled
    /// and failed points are not listed. Omitted in list items.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub points: Option<Vec<SweepPoint>>,
    /// Why points failed (state `failed` only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
}

/// One page of sweeps, newest first.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct SweepList {
    /// Sweep records without `points`.
    pub sweeps: Vec<SweepRecord>,
    /// Pass as `cursor` for the next page; null on the last page.
    pub next_cursor: Option<String>,
}

#[derive(Debug, Clone)]
enum Slot {
    Pending,
    Submitted(Arc<Job>),
    Done(SweepPoint),
    Failed(String),
    /// Cancelled with the sweep before it finished.
    Skipped,
}

#[derive(Debug)]
struct SweepInner {
    state: JobState,
    finished_at: Option<OffsetDateTime>,
    slots: Vec<Slot>,
    error: Option<String>,
}

/// One sweep and its points.
#[derive(Debug)]
pub struct Sweep {
    pub id: Uuid,
    pub parameter: String,
    pub created_at: OffsetDateTime,
    pub total: usize,
    cancel: AtomicBool,
    wake: Notify,
    inner: Mutex<SweepInner>,
    version: watch::Sender<u64>,
}

impl Sweep {
    fn new(id: Uuid, parameter: String, created_at: OffsetDateTime, state: JobState, slots: Vec<Slot>) -> Arc<Sweep> {
        let (version, _) = watch::channel(0);
        Arc::new(Sweep {
            id,
            parameter,
            created_at,
            total: slots.len(),
            cancel: AtomicBool::new(false),
            wake: Notify::new(),
            inner: Mutex::new(SweepInner { state, finished_at: None, slots, error: None }),
            version,
        })
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, SweepInner> {
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    pub fn state(&self) -> JobState {
        self.lock().state
    }

    fn bump(&self) {
        self.version.send_modify(|v| *v += 1);
    }

    /// The finished points in plan order.
    pub fn result(&self) -> SweepResult {
        let inner = self.lock();
        SweepResult {
            parameter: self.parameter.clone(),
            points: inner
                .slots
                .iter()
                .filter_map(|s| match s {
                    Slot::Done(p) => Some(p.clone()),
                    _ => None,
                })
                .collect(),
        }
    }

    pub fn record(&self, with_points: bool) -> SweepRecord {
        let inner = self.lock();
        let done = inner.slots.iter().filter(|s| matches!(s, Slot::Done(_) | Slot::Failed(_))).count();
        let points = with_points.then(|| {
            inner
                .slots
                .iter()
                .filter_map(|s| match s {
                    Slot::Done(p) => Some(p.clone()),
                    _ => None,
                })
                .collect()
        });
        SweepRecord {
            id: self.id,
            state: inner.state,
            created_at: self.created_at,
            finished_at: inner.finished_at,
            progress: SweepProgress { done, total: self.total },
            parameter: self.parameter.clone(),
            points,
            error: inner.error.clone(),
        }
    }

    /// Request cancellation: queued points are cancelled now, running ones at their next
    /// iteration; the feeder finishes the sweep.
    pub fn cancel(&self, state: &AppState) {
        self.cancel.store(true, Ordering::SeqCst);
        let jobs: Vec<Arc<Job>> = self
            .lock()
            .slots
            .iter()
            .filter_map(|s| match s {
                Slot::Submitted(j) => Some(j.clone()),
                _ => None,
            })
            .collect();
        for job in jobs {
            if job.cancel() {
                state.pool.queue.remove(job.id);
            }
        }
        self.wake.notify_one();
    }
}

/// A sweep row read back from the database.
struct StoredSweep {
    id: Uuid,
    request: String,
    parameter: String,
    state: JobState,
    total: usize,
    created_at: OffsetDateTime,
    finished_at: Option<OffsetDateTime>,
    error: Option<String>,
}

/// The `sweeps` / `sweep_points` tables (same database file as the jobs, own connection).
pub struct SweepDb {
    conn: Mutex<Connection>,
}

impl SweepDb {
    pub fn open(data_dir: &str) -> Result<SweepDb, String> {
        let conn = if data_dir == ":memory:" {
            Connection::open_in_memory().map_err(sql_err)?
        } else {
            std::fs::create_dir_all(data_dir).map_err(|e| format!("cannot create data dir `{data_dir}`: {e}"))?;
            let path = FsPath::new(data_dir).join(super::sqlite::DB_FILE);
            let conn = Connection::open(&path).map_err(|e| format!("cannot open `{}`: {e}", path.display()))?;
            let _: String = conn.query_row("PRAGMA journal_mode = WAL", [], |r| r.get(0)).map_err(sql_err)?;
            conn
        };
        conn.execute_batch("PRAGMA synchronous = FULL;").map_err(sql_err)?;
        conn.busy_timeout(Duration::from_secs(5)).map_err(sql_err)?;
        conn.execute_batch(SCHEMA).map_err(sql_err)?;
        Ok(SweepDb { conn: Mutex::new(conn) })
    }

    fn conn(&self) -> std::sync::MutexGuard<'_, Connection> {
        self.conn.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn insert(&self, sweep: &Sweep, request: &str) -> Result<(), String> {
        self.conn()
            .execute(
                "INSERT INTO sweeps (id, request, parameter, state, total, created_at) VALUES (?1, ?2, ?3, ?4, ?5, ?6)",
                params![
                    sweep.id.to_string(),
                    request,
                    sweep.parameter,
                    JobState::Queued.as_str(),
                    sweep.total as i64,
                    ns(sweep.created_at)
                ],
            )
            .map(|_| ())
            .map_err(sql_err)
    }

    fn set_state(&self, id: Uuid, state: JobState, finished_at: Option<OffsetDateTime>, ttl: Duration, error: Option<&str>) {
        let r = self.conn().execute(
            "UPDATE sweeps SET state = ?2, finished_at = ?3, expires_at = ?4, error = ?5 WHERE id = ?1",
            params![id.to_string(), state.as_str(), finished_at.map(ns), finished_at.map(|f| ns(f + ttl)), error],
        );
        if let Err(e) = r {
            tracing::error!(error = %e, sweep_id = %id, "cannot persist sweep state");
        }
    }

    fn put_point(&self, id: Uuid, idx: usize, point: Option<&SweepPoint>, error: Option<&str>) {
        let text = point.and_then(|p| serde_json::to_string(p).ok());
        let r = self.conn().execute(
            "INSERT OR REPLACE INTO sweep_points (sweep_id, idx, point, error) VALUES (?1, ?2, ?3, ?4)",
            params![id.to_string(), idx as i64, text, error],
        );
        if let Err(e) = r {
            tracing::error!(error = %e, sweep_id = %id, "cannot persist sweep point");
        }
    }

    const COLS: &'static str = "id, request, parameter, state, total, created_at, finished_at, error";

    fn row(r: &rusqlite::Row<'_>, off: usize) -> rusqlite::Result<Option<StoredSweep>> {
        let id: String = r.get(off)?;
        let state: String = r.get(off + 3)?;
        let (Ok(id), Some(state)) = (Uuid::parse_str(&id), JobState::parse(&state)) else { return Ok(None) };
        Ok(Some(StoredSweep {
            id,
            request: r.get(off + 1)?,
            parameter: r.get(off + 2)?,
            state,
            total: r.get::<_, i64>(off + 4)?.max(0) as usize,
            created_at: from_ns(r.get(off + 5)?),
            finished_at: r.get::<_, Option<i64>>(off + 6)?.map(from_ns),
            error: r.get(off + 7)?,
        }))
    }

    fn load(&self, id: Uuid) -> Option<StoredSweep> {
        let sql = format!("SELECT {} FROM sweeps WHERE id = ?1", Self::COLS);
        self.conn().query_row(&sql, params![id.to_string()], |r| Self::row(r, 0)).optional().ok().flatten().flatten()
    }

    fn points(&self, id: Uuid) -> Vec<(usize, Option<SweepPoint>, Option<String>)> {
        let conn = self.conn();
        let Ok(mut stmt) = conn.prepare_cached("SELECT idx, point, error FROM sweep_points WHERE sweep_id = ?1 ORDER BY idx")
        else {
            return Vec::new();
        };
        let rows = stmt.query_map(params![id.to_string()], |r| {
            Ok((r.get::<_, i64>(0)?, r.get::<_, Option<String>>(1)?, r.get::<_, Option<String>>(2)?))
        });
        let Ok(rows) = rows else { return Vec::new() };
        rows.flatten()
            .map(|(i, p, e)| (i.max(0) as usize, p.and_then(|t| serde_json::from_str(&t).ok()), e))
            .collect()
    }

    fn unfinished(&self) -> Vec<StoredSweep> {
        let sql = format!("SELECT {} FROM sweeps WHERE state IN ('queued', 'running') ORDER BY seq", Self::COLS);
        let conn = self.conn();
        let Ok(mut stmt) = conn.prepare(&sql) else { return Vec::new() };
        let Ok(rows) = stmt.query_map([], |r| Self::row(r, 0)) else { return Vec::new() };
        rows.flatten().flatten().collect()
    }

    fn list(&self, limit: usize, cursor: Option<i64>) -> Result<(Vec<StoredSweep>, Option<String>), String> {
        let sql = format!("SELECT seq, {} FROM sweeps WHERE seq < ?1 ORDER BY seq DESC LIMIT ?2", Self::COLS);
        let conn = self.conn();
        let mut stmt = conn.prepare_cached(&sql).map_err(sql_err)?;
        let rows: Vec<(i64, Option<StoredSweep>)> = stmt
            .query_map(params![cursor.unwrap_or(i64::MAX), (limit + 1) as i64], |r| Ok((r.get(0)?, Self::row(r, 1)?)))
            .map_err(sql_err)?
            .collect::<rusqlite::Result<_>>()
            .map_err(sql_err)?;
        let more = rows.len() > limit;
        let mut out = Vec::new();
        let mut last = None;
        for (seq, s) in rows.into_iter().take(limit) {
            last = Some(seq);
            out.extend(s);
        }
        Ok((out, if more { last.map(|s| s.to_string()) } else { None }))
    }

    /// Delete expired finished sweeps; returns the deleted ids.
    fn retention(&self) -> Result<Vec<Uuid>, String> {
        let now = ns(OffsetDateTime::now_utc());
        let mut conn = self.conn();
        let tx = conn.transaction().map_err(sql_err)?;
        let ids: Vec<String> = {
            let mut stmt =
                tx.prepare("SELECT id FROM sweeps WHERE expires_at IS NOT NULL AND expires_at <= ?1").map_err(sql_err)?;
            let rows = stmt.query_map(params![now], |r| r.get(0)).map_err(sql_err)?;
            rows.collect::<rusqlite::Result<_>>().map_err(sql_err)?
        };
        for id in &ids {
            tx.execute("DELETE FROM sweep_points WHERE sweep_id = ?1", params![id]).map_err(sql_err)?;
            tx.execute("DELETE FROM sweeps WHERE id = ?1", params![id]).map_err(sql_err)?;
        }
        tx.commit().map_err(sql_err)?;
        Ok(ids.iter().filter_map(|i| Uuid::parse_str(i).ok()).collect())
    }
}

#[derive(Default)]
struct SweepCache {
    live: HashMap<Uuid, Arc<Sweep>>,
    finished: HashMap<Uuid, Arc<Sweep>>,
    order: VecDeque<Uuid>,
}

/// All sweeps of a server.
pub struct SweepManager {
    db: SweepDb,
    cache: Mutex<SweepCache>,
    ttl: Duration,
}

impl SweepManager {
    pub fn open(config: &Config) -> Result<SweepManager, String> {
        Ok(SweepManager {
            db: SweepDb::open(&config.data_dir)?,
            cache: Mutex::new(SweepCache::default()),
            ttl: config.result_ttl.min(super::sqlite::MAX_TTL),
        })
    }

    fn cache(&self) -> std::sync::MutexGuard<'_, SweepCache> {
        self.cache.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Unfinished sweeps.
    pub fn live(&self) -> usize {
        self.cache().live.len()
    }

    fn remember_finished(&self, sweep: Arc<Sweep>) {
        let mut c = self.cache();
        c.live.remove(&sweep.id);
        if c.finished.insert(sweep.id, sweep.clone()).is_none() {
            c.order.push_back(sweep.id);
        }
        while c.order.len() > FINISHED_SWEEP_CACHE {
            if let Some(old) = c.order.pop_front() {
                c.finished.remove(&old);
            }
        }
    }

    /// Rebuild a sweep from its row: stored points are `Done`/`Failed`, the rest `Pending`
    /// (or `Skipped` for a finished sweep).
    fn materialise(&self, stored: &StoredSweep) -> Arc<Sweep> {
        let rest = if stored.state.is_terminal() { Slot::Skipped } else { Slot::Pending };
        let mut slots = vec![rest; stored.total];
        for (i, point, error) in self.db.points(stored.id) {
            if let Some(slot) = slots.get_mut(i) {
                *slot = match (point, error) {
                    (Some(p), _) => Slot::Done(p),
                    (None, e) => Slot::Failed(e.unwrap_or_else(|| "point failed".into())),
                };
            }
        }
        let sweep = Sweep::new(stored.id, stored.parameter.clone(), stored.created_at, stored.state, slots);
        {
            let mut inner = sweep.lock();
            inner.finished_at = stored.finished_at;
            inner.error = stored.error.clone();
        }
        sweep
    }

    pub fn get(&self, id: Uuid) -> Option<Arc<Sweep>> {
        {
            let c = self.cache();
            if let Some(s) = c.live.get(&id).or_else(|| c.finished.get(&id)) {
                return Some(s.clone());
            }
        }
        let stored = self.db.load(id)?;
        let sweep = self.materialise(&stored);
        if stored.state.is_terminal() {
            self.remember_finished(sweep.clone());
        }
        Some(sweep)
    }

    /// Delete expired finished sweeps (called by the retention loop).
    pub fn retention(&self) -> Result<usize, String> {
        let ids = self.db.retention()?;
        let mut c = self.cache();
        for id in &ids {
            if c.finished.remove(id).is_some() {
                c.order.retain(|x| x != id);
            }
        }
        Ok(ids.len())
    }

    /// Start the feeders of the sweeps that were unfinished when the server stopped. Call once,
    /// inside the runtime.
    pub fn resume(state: &AppState) {
        let me = &state.sweeps;
        for stored in me.db.unfinished() {
            let planned = serde_json::from_str::<SweepRequest>(&stored.request)
                .map_err(|e| vec![FieldError { path: "request".into(), message: e.to_string() }])
                .and_then(|req| plan_with_limits(&state.config, &req));
            match planned {
                Ok(points) if points.len() == stored.total => {
                    let sweep = me.materialise(&stored);
                    me.cache().live.insert(sweep.id, sweep.clone());
                    tracing::info!(sweep_id = %sweep.id, "resuming sweep recovered from the store");
                    tokio::spawn(feed(state.clone(), sweep, points));
                }
                other => {
                    let why = match other {
                        Err(errors) => errors.iter().map(|e| e.to_string()).collect::<Vec<_>>().join("; "),
                        Ok(_) => "the plan changed since the sweep was submitted".into(),
                    };
                    tracing::error!(sweep_id = %stored.id, error = %why, "cannot resume sweep");
                    let msg = format!("cannot resume after restart: {why}");
                    me.db.set_state(stored.id, JobState::Failed, Some(OffsetDateTime::now_utc()), me.ttl, Some(&msg));
                }
            }
        }
    }
}

/// `sweep::plan` plus the server's cost limits (and time-limit clamp) on every point.
fn plan_with_limits(config: &Config, req: &SweepRequest) -> Result<Vec<PlannedPoint>, Vec<FieldError>> {
    let mut plan = sweep::plan(req)?;
    let value_dependent = ["time.slots", "time", "uav.tx_antennas", "uav.rx_antennas", "uav", "solver.upper_bound", "solver"];
    let mut errors: Vec<FieldError> = Vec::new();
    let n_alg = req.algorithms.len().max(1);
    for (k, point) in plan.points.iter_mut().enumerate() {
        if let Err(AppError::InvalidScenario(es)) = limits::apply(config, &mut point.scenario) {
            for e in es {
                let fe = if value_dependent.contains(&plan.parameter.as_str()) {
                    FieldError { path: format!("values[{}]", k / n_alg), message: format!("{}: {}", e.path, e.message) }
                } else {
                    FieldError { path: format!("base.{}", e.path), message: e.message }
                };
                if !errors.contains(&fe) {
                    errors.push(fe);
                }
            }
        }
    }
    if errors.is_empty() {
        Ok(plan.points)
    } else {
        Err(errors)
    }
}

/// Runs one sweep: feeds its points to the pool, collects their results, finishes the sweep.
async fn feed(state: AppState, sweep: Arc<Sweep>, plan: Vec<PlannedPoint>) {
    let span = tracing::info_span!("sweep", sweep_id = %sweep.id);
    let _ = tracing::Instrument::instrument(feed_inner(state, sweep, plan), span).await;
}

async fn feed_inner(state: AppState, sweep: Arc<Sweep>, plan: Vec<PlannedPoint>) {
    let mgr = state.sweeps.clone();
    let max_outstanding = 2 * state.pool.workers().max(1);
    loop {
        let cancelled = sweep.cancel.load(Ordering::SeqCst);
        let shutting_down = state.pool.is_shutting_down();
        let mut changed = false;
        // Collect finished points.
        let finished: Vec<(usize, Arc<Job>)> = sweep
            .lock()
            .slots
            .iter()
            .enumerate()
            .filter_map(|(i, s)| match s {
                Slot::Submitted(j) if j.state().is_terminal() => Some((i, j.clone())),
                _ => None,
            })
            .collect();
        for (i, job) in finished {
            let slot = match (job.state(), job.result()) {
                (JobState::Succeeded, Some(r)) => {
                    let p = SweepPoint::from_result(plan[i].value.clone(), &r);
                    mgr.db.put_point(sweep.id, i, Some(&p), None);
                    Slot::Done(p)
                }
                (JobState::Cancelled, _) if cancelled => Slot::Skipped,
                // Cancelled by the shutdown: the point runs again after the restart.
                (JobState::Cancelled, _) if shutting_down => Slot::Pending,
                (_, _) => {
                    let e = job.record(false).error.unwrap_or_else(|| format!("point ended {}", job.state().as_str()));
                    let e = format!("point {i} (value {}, {}): {e}", plan[i].value, plan[i].algorithm.as_str());
                    mgr.db.put_point(sweep.id, i, None, Some(&e));
                    Slot::Failed(e)
                }
            };
            sweep.lock().slots[i] = slot;
            changed = true;
        }
        if cancelled {
            let mut inner = sweep.lock();
            for s in inner.slots.iter_mut() {
                match s {
                    Slot::Pending => *s = Slot::Skipped,
                    Slot::Submitted(j) if j.cancel() => state.pool.queue.remove(j.id),
                    _ => {}
                }
            }
        } else if !shutting_down {
            // Feed: in plan order, while the queue has room and this sweep has few outstanding.
            let _guard = state.submit_lock.lock().unwrap_or_else(|e| e.into_inner());
            let mut inner = sweep.lock();
            let mut outstanding = inner.slots.iter().filter(|s| matches!(s, Slot::Submitted(_))).count();
            let mut started = false;
            for (i, s) in inner.slots.iter_mut().enumerate() {
                if outstanding >= max_outstanding || state.pool.queue.is_full() {
                    break;
                }
                if !matches!(s, Slot::Pending) {
                    continue;
                }
                let job = Job::with_request_id(plan[i].scenario.clone(), Some(format!("sweep:{}#{i}", sweep.id)));
                if state.pool.submit(job.clone()).is_err() {
                    break;
                }
                *s = Slot::Submitted(job);
                outstanding += 1;
                started = true;
            }
            if started && inner.state == JobState::Queued {
                inner.state = JobState::Running;
                drop(inner);
                mgr.db.set_state(sweep.id, JobState::Running, None, mgr.ttl, None);
            }
        }
        let (pending, submitted) = {
            let inner = sweep.lock();
            (
                inner.slots.iter().any(|s| matches!(s, Slot::Pending)),
                inner.slots.iter().any(|s| matches!(s, Slot::Submitted(_))),
            )
        };
        if !submitted && (!pending || cancelled) {
            // Finished.
            let now = OffsetDateTime::now_utc();
            let (final_state, error) = {
                let mut inner = sweep.lock();
                let failures: Vec<&String> =
                    inner.slots.iter().filter_map(|s| if let Slot::Failed(e) = s { Some(e) } else { None }).collect();
                let error = match failures.len() {
                    0 => None,
                    1 => Some(failures[0].clone()),
                    n => Some(format!("{n} points failed; first: {}", failures[0])),
                };
                let st = if cancelled {
                    JobState::Cancelled
                } else if error.is_some() {
                    JobState::Failed
                } else {
                    JobState::Succeeded
                };
                inner.state = st;
                inner.finished_at = Some(now);
                inner.error = error.clone();
                (st, error)
            };
            mgr.db.set_state(sweep.id, final_state, Some(now), mgr.ttl, error.as_deref());
            mgr.remember_finished(sweep.clone());
            sweep.bump();
            tracing::info!(state = final_state.as_str(), "sweep finished");
            return;
        }
        if shutting_down && !submitted {
            // Left unfinished in the store: resumed after the restart.
            tracing::info!("server shutting down; sweep left to resume after restart");
            return;
        }
        if changed {
            sweep.bump();
        }
        tokio::select! {
            _ = tokio::time::sleep(FEED_TICK) => {}
            _ = sweep.wake.notified() => {}
        }
    }
}

// ----- handlers -----

/// The body of `POST /v1/sweeps`.
pub struct SweepBody {
    pub request: SweepRequest,
    pub text: String,
}

impl FromRequest<AppState> for SweepBody {
    type Rejection = AppError;

    async fn from_request(req: Request, state: &AppState) -> Result<Self, Self::Rejection> {
        is_json_content_type(req.headers())?;
        let bytes = Bytes::from_request(req, state).await.map_err(|e| match e {
            BytesRejection::FailedToBufferBody(FailedToBufferBody::LengthLimitError(_)) => {
                AppError::PayloadTooLarge(state.config.max_body_bytes)
            }
            other => AppError::BadRequest(format!("could not read the body: {other}")),
        })?;
        let value: serde_json::Value =
            serde_json::from_slice(&bytes).map_err(|e| AppError::BadRequest(format!("malformed JSON: {e}")))?;
        let request: SweepRequest = serde_path_to_error::deserialize(value).map_err(|e| {
            let path = e.path().to_string();
            let path = if path == "." { "body".to_string() } else { path };
            AppError::InvalidSweep(vec![FieldError { path, message: e.inner().to_string() }])
        })?;
        let text = serde_json::to_string(&request).expect("request serialises");
        Ok(SweepBody { request, text })
    }
}

fn parse_sweep_id(id: &str) -> Result<Uuid, AppError> {
    Uuid::parse_str(id).map_err(|_| AppError::NotFound(format!("no sweep `{id}`")))
}

fn find_sweep(state: &AppState, id: &str) -> Result<Arc<Sweep>, AppError> {
    let uuid = parse_sweep_id(id)?;
    state.sweeps.get(uuid).ok_or_else(|| AppError::NotFound(format!("no sweep `{id}`")))
}

fn json_response<T: Serialize>(status: StatusCode, body: &T) -> Response {
    (status, Json(body)).into_response()
}

/// Start a parameter sweep: every (value, algorithm) pair is one job on the worker pool.
#[utoipa::path(
    post,
    path = "/v1/sweeps",
    tag = "sweeps",
    request_body(content = crate::sweep::SweepRequest, content_type = "application/json",
        description = "Base scenario, dotted parameter path, values and algorithms (default all five); unknown \
            fields are errors. At most 1000 points. Every point's scenario is checked against the server's cost \
            limits and its `solver.time_limit_s` clamped to `--max-time-limit-s`."),
    responses(
        (status = 202, description = "Sweep accepted (committed to the store); its points are fed to the job queue \
            as slots free up.", body = SweepRecord,
            headers(("Location" = String, description = "`/v1/sweeps/{id}`"))),
        (status = 400, description = "Malformed JSON.", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Body too large.", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Not application/json.", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Invalid sweep: every problem with its path (`parameter`, `values[1]`, \
            `base.uav.altitude_m`, ...), including server cost limits.", body = Problem,
            content_type = "application/problem+json"),
        (status = 503, description = "Job queue full or too many unfinished sweeps (see Retry-After), or shutting down.",
            body = Problem, content_type = "application/problem+json",
            headers(("Retry-After" = u64, description = "Seconds")))
    )
)]
pub async fn submit_sweep(State(state): State<AppState>, body: SweepBody) -> Result<Response, AppError> {
    let plan = plan_with_limits(&state.config, &body.request).map_err(AppError::InvalidSweep)?;
    let sweep = {
        let _guard = state.submit_lock.lock().unwrap_or_else(|e| e.into_inner());
        if state.pool.is_shutting_down() {
            return Err(AppError::Unavailable("the service is shutting down".into()));
        }
        if state.pool.queue.is_full() || state.sweeps.live() >= state.pool.queue.capacity() {
            return Err(AppError::QueueFull { retry_after_s: RETRY_AFTER_S });
        }
        let slots = vec![Slot::Pending; plan.len()];
        let sweep = Sweep::new(Uuid::new_v4(), body.request.parameter.clone(), OffsetDateTime::now_utc(), JobState::Queued, slots);
        state.sweeps.db.insert(&sweep, &body.text).map_err(|e| {
            tracing::error!(error = %e, "cannot store sweep");
            AppError::Unavailable("the sweep could not be stored; retry later".into())
        })?;
        state.sweeps.cache().live.insert(sweep.id, sweep.clone());
        sweep
    };
    tracing::info!(sweep_id = %sweep.id, points = sweep.total, "sweep accepted");
    let record = sweep.record(true);
    tokio::spawn(feed(state.clone(), sweep.clone(), plan));
    let mut resp = json_response(StatusCode::ACCEPTED, &record);
    let loc = format!("/v1/sweeps/{}", sweep.id);
    resp.headers_mut().insert(header::LOCATION, HeaderValue::from_str(&loc).expect("ascii location"));
    Ok(resp)
}

/// Query of `GET /v1/sweeps/{id}`.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct SweepWaitParams {
    /// Long-poll: wait up to this many ms (capped at 30000) for the progress or state to change.
    pub wait_ms: Option<u64>,
}

fn wants_csv(headers: &HeaderMap) -> bool {
    headers
        .get(header::ACCEPT)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|a| a.split(',').any(|t| t.split(';').next().unwrap_or("").trim().eq_ignore_ascii_case("text/csv")))
}

/// Get a sweep: state, progress and the finished points; `Accept: text/csv` for CSV.
#[utoipa::path(
    get,
    path = "/v1/sweeps/{id}",
    tag = "sweeps",
    params(("id" = String, Path, description = "Sweep id (UUID)"), SweepWaitParams),
    responses(
        (status = 200, description = "The sweep (JSON), or with `Accept: text/csv` the finished points as CSV \
            (header `parameter,value,algorithm,status,avg_secrecy_rate_bps_hz,...`).",
            content((SweepRecord = "application/json"), (String = "text/csv"))),
        (status = 400, description = "Bad query.", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "Unknown sweep.", body = Problem, content_type = "application/problem+json")
    )
)]
pub async fn get_sweep(
    State(state): State<AppState>,
    Path(id): Path<String>,
    headers: HeaderMap,
    query: Result<Query<SweepWaitParams>, QueryRejection>,
) -> Result<Response, AppError> {
    let Query(params) = query.map_err(|e| AppError::BadRequest(e.body_text()))?;
    let sweep = find_sweep(&state, &id)?;
    if let Some(ms) = params.wait_ms.filter(|&ms| ms > 0) {
        let mut rx = sweep.version.subscribe();
        rx.borrow_and_update();
        if !sweep.state().is_terminal() {
            let _ = tokio::time::timeout(Duration::from_millis(ms.min(MAX_WAIT_MS)), rx.changed()).await;
        }
    }
    if wants_csv(&headers) {
        let csv = sweep::to_csv(&sweep.result());
        return Ok(([(header::CONTENT_TYPE, "text/csv; charset=utf-8")], csv).into_response());
    }
    Ok(json_response(StatusCode::OK, &sweep.record(true)))
}

/// Cancel a sweep: queued points are cancelled, running ones stop at their next iteration.
#[utoipa::path(
    delete,
    path = "/v1/sweeps/{id}",
    tag = "sweeps",
    params(("id" = String, Path, description = "Sweep id (UUID)")),
    responses(
        (status = 202, description = "Cancellation requested; the sweep ends `cancelled` with the points finished so far.",
            body = SweepRecord),
        (status = 200, description = "Already finished.", body = SweepRecord),
        (status = 404, description = "Unknown sweep.", body = Problem, content_type = "application/problem+json")
    )
)]
pub async fn cancel_sweep(State(state): State<AppState>, Path(id): Path<String>) -> Result<Response, AppError> {
    let sweep = find_sweep(&state, &id)?;
    if sweep.state().is_terminal() {
        return Ok(json_response(StatusCode::OK, &sweep.record(true)));
    }
    sweep.cancel(&state);
    tracing::info!(sweep_id = %sweep.id, "sweep cancellation requested");
    Ok(json_response(StatusCode::ACCEPTED, &sweep.record(true)))
}

/// Query of `GET /v1/sweeps`.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct SweepListParams {
    /// Page size, 1..=100 (default 20).
    pub limit: Option<usize>,
    /// `next_cursor` of the previous page.
    pub cursor: Option<String>,
}

/// List sweeps, newest first, paginated.
#[utoipa::path(
    get,
    path = "/v1/sweeps",
    tag = "sweeps",
    params(SweepListParams),
    responses(
        (status = 200, description = "One page.", body = SweepList),
        (status = 400, description = "Bad limit or cursor.", body = Problem, content_type = "application/problem+json")
    )
)]
pub async fn list_sweeps(
    State(state): State<AppState>,
    query: Result<Query<SweepListParams>, QueryRejection>,
) -> Result<Response, AppError> {
    let Query(params) = query.map_err(|e| AppError::BadRequest(e.body_text()))?;
    let limit = params.limit.unwrap_or(DEFAULT_LIMIT);
    if !(1..=MAX_LIMIT).contains(&limit) {
        return Err(AppError::BadRequest(format!("limit must be 1..={MAX_LIMIT}, got {limit}")));
    }
    let cursor = match params.cursor.as_deref().filter(|c| !c.is_empty()) {
        None => None,
        Some(c) => Some(c.parse::<i64>().map_err(|_| AppError::BadRequest(format!("invalid cursor `{c}`")))?),
    };
    let (rows, next_cursor) = state.sweeps.db.list(limit, cursor).map_err(AppError::Internal)?;
    let sweeps = rows
        .iter()
        .map(|s| match state.sweeps.get(s.id) {
            Some(live) => live.record(false),
            None => state.sweeps.materialise(s).record(false),
        })
        .collect();
    Ok(json_response(StatusCode::OK, &SweepList { sweeps, next_cursor }))
}

fn svg_response(svg: String) -> Response {
    ([(header::CONTENT_TYPE, "image/svg+xml")], svg).into_response()
}

/// A sweep metric against the swept parameter, one line per algorithm (SVG).
#[utoipa::path(
    get,
    path = "/v1/sweeps/{id}/plots/{metric}.svg",
    tag = "sweeps",
    params(
        ("id" = String, Path, description = "Sweep id (UUID)"),
        ("metric" = String, Path, description = "One of `avg_secrecy_rate_bps_hz`, `min_sensing_rate_bps_hz`, \
            `upper_bound_bps_hz`, `iterations`, `solve_ms`.")
    ),
    responses(
        (status = 200, description = "The plot of the finished points.", content_type = "image/svg+xml", body = String),
        (status = 404, description = "Unknown sweep or metric.", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "No point has finished yet.", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "The swept values are not numbers, so there is no x axis.", body = Problem,
            content_type = "application/problem+json")
    )
)]
pub async fn sweep_plot(State(state): State<AppState>, Path((id, file)): Path<(String, String)>) -> Result<Response, AppError> {
    let Some(metric) = file.strip_suffix(".svg") else {
        return Err(AppError::NotFound("no such route".into()));
    };
    let sweep = find_sweep(&state, &id)?;
    if !crate::plot::SWEEP_METRICS.contains(&metric) {
        return Err(AppError::NotFound(format!(
            "unknown metric `{metric}`; one of {}",
            crate::plot::SWEEP_METRICS.join(", ")
        )));
    }
    let result = sweep.result();
    if result.points.is_empty() {
        return Err(AppError::Conflict {
            detail: format!("sweep {} has no finished point yet", sweep.id),
            state: Some(sweep.state().as_str().to_string()),
        });
    }
    if result.points.iter().any(|p| p.value.as_f64().is_none()) {
        return Err(AppError::NotPlottable(format!(
            "parameter `{}` has non-numeric values; only numeric sweeps can be plotted",
            result.parameter
        )));
    }
    let svg = crate::plot::sweep_svg(&result, metric).map_err(AppError::Internal)?;
    Ok(svg_response(svg))
}
