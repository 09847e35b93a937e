//! HTTP handlers. Every handler carries `#[utoipa::path]`; every rejection is problem+json.

use std::convert::Infallible;
use std::sync::Arc;
use std::time::Duration;

use axum::body::Bytes;
use axum::extract::rejection::{BytesRejection, FailedToBufferBody, QueryRejection};
use axum::extract::{FromRequest, Path, Query, Request, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::{Deserialize, Serialize};
use tokio_stream::wrappers::ReceiverStream;
use utoipa::{IntoParams, ToSchema};
use uuid::Uuid;

use crate::model::{self, Scenario};
use crate::solver::SolveResult;

use super::error::{AppError, Problem};
use super::jobs::{EnqueueError, EventKind, Job, JobEvent, JobRecord, JobState};
use super::{limits, AppState};

/// Longest `wait_ms` honoured by the long-poll, ms.
pub const MAX_WAIT_MS: u64 = 30_000;
/// Default and largest page size of `GET /v1/jobs`.
pub const DEFAULT_LIMIT: usize = 20;
pub const MAX_LIMIT: usize = 100;
/// `Retry-After` sent with a 503 when the queue is full, seconds.
pub const RETRY_AFTER_S: u64 = 1;

/// A scenario body: content type checked, size limited, JSON parsed and validated.
/// Every rejection is an [`AppError`], so it answers problem+json.
pub struct ScenarioBody {
    pub scenario: Scenario,
}

pub(crate) fn is_json_content_type(headers: &HeaderMap) -> Result<(), AppError> {
    let Some(value) = headers.get(header::CONTENT_TYPE) else {
        return Err(AppError::UnsupportedMediaType("expected `Content-Type: application/json`".into()));
    };
    let text = value.to_str().unwrap_or("");
    let essence = text.split(';').next().unwrap_or("").trim().to_ascii_lowercase();
    let ok = essence == "application/json" || (essence.starts_with("application/") && essence.ends_with("+json"));
    if ok {
        Ok(())
    } else {
        Err(AppError::UnsupportedMediaType(format!("expected `Content-Type: application/json`, got `{text}`")))
    }
}

impl FromRequest<AppState> for ScenarioBody {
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
        let scenario = model::parse_scenario_value(value)?;
        Ok(ScenarioBody { scenario })
    }
}

fn request_id(headers: &HeaderMap) -> Option<String> {
    headers.get("x-request-id").and_then(|v| v.to_str().ok()).map(str::to_string)
}

fn parse_job_id(id: &str) -> Result<Uuid, AppError> {
    Uuid::parse_str(id).map_err(|_| AppError::NotFound(format!("no job `{id}`")))
}

pub(crate) fn find_job(state: &AppState, id: &str) -> Result<Arc<Job>, AppError> {
    let uuid = parse_job_id(id)?;
    state.store.get(uuid).ok_or_else(|| AppError::NotFound(format!("no job `{id}`")))
}

fn json_response<T: Serialize>(status: StatusCode, body: &T) -> Response {
    (status, Json(body)).into_response()
}

fn enqueue_error(e: EnqueueError) -> AppError {
    match e {
        EnqueueError::Full => AppError::QueueFull { retry_after_s: RETRY_AFTER_S },
        EnqueueError::Closed => AppError::Unavailable("the service is shutting down".into()),
    }
}

/// Submit a scenario as an asynchronous job.
#[utoipa::path(
    post,
    path = "/v1/jobs",
    tag = "jobs",
    request_body(content = crate::model::ScenarioInput, content_type = "application/json",
        description = "Scenario (MODEL.md §5); `{}` is the paper preset. `solver.time_limit_s` above \
            `--max-time-limit-s` (default 300) is clamped; the record's `scenario` shows the value used."),
    params(
        ("Idempotency-Key" = Option<String>, Header,
            description = "Same key and same scenario return the original job; a different scenario is a 422.")
    ),
    responses(
        (status = 202, description = "Job queued; sent only after the job is committed to the store.", body = JobRecord,
            headers(("Location" = String, description = "`/v1/jobs/{id}`"))),
        (status = 200, description = "Replay of an earlier submission with the same Idempotency-Key.", body = JobRecord,
            headers(("Location" = String, description = "`/v1/jobs/{id}`"))),
        (status = 400, description = "Malformed JSON.", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Body too large.", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Not application/json.", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Invalid scenario, a server cost limit exceeded (`--max-slot-antennas`, \
            `--max-bound-work`; the error names the limit and its value), or Idempotency-Key reused with another body.", body = Problem,
            content_type = "application/problem+json"),
        (status = 503, description = "Queue full (see Retry-After) or shutting down.", body = Problem,
            content_type = "application/problem+json", headers(("Retry-After" = u64, description = "Seconds")))
    )
)]
pub async fn submit_job(
    State(state): State<AppState>,
    headers: HeaderMap,
    body: ScenarioBody,
) -> Result<Response, AppError> {
    let key = match headers.get("idempotency-key") {
        None => None,
        Some(v) => {
            let k = v.to_str().map_err(|_| AppError::BadRequest("Idempotency-Key must be ASCII".into()))?.trim();
            if k.is_empty() || k.len() > 255 {
                return Err(AppError::BadRequest("Idempotency-Key must be 1..=255 characters".into()));
            }
            Some(k.to_string())
        }
    };
    // The fingerprint is of the scenario as submitted (expanded, before server limits).
    let fingerprint = serde_json::to_string(&body.scenario).expect("scenario serialises");
    let mut scenario = body.scenario;
    limits::apply(&state.config, &mut scenario)?;

    // Check key, capacity, insert and enqueue under one lock so that concurrent retries with the
    // same key create one job and a job refused by a full queue is never stored. Only
    // submissions (all under this lock) fill the queue, so a free slot seen here stays free.
    let guard = state.submit_lock.lock().unwrap_or_else(|e| e.into_inner());
    if let Some(key) = &key {
        if let Some(entry) = state.store.idempotent(key) {
            drop(guard);
            if entry.fingerprint != fingerprint {
                return Err(AppError::IdempotencyMismatch(format!(
                    "Idempotency-Key `{key}` was used with a different scenario (job {})",
                    entry.job.id
                )));
            }
            return Ok(job_created_response(StatusCode::OK, &entry.job));
        }
    }
    if state.pool.is_shutting_down() {
        return Err(enqueue_error(EnqueueError::Closed));
    }
    if state.pool.queue.is_full() {
        return Err(enqueue_error(EnqueueError::Full));
    }
    let job = Job::with_request_id(scenario, request_id(&headers));
    // Durable before it can run and before the 202.
    state.store.insert(job.clone(), key.map(|k| (k, fingerprint))).map_err(|e| {
        tracing::error!(error = %e, "cannot store job");
        AppError::Unavailable("the job could not be stored; retry later".into())
    })?;
    if let Err(e) = state.pool.submit(job.clone()) {
        state.store.remove(job.id);
        return Err(enqueue_error(e));
    }
    drop(guard);
    tracing::info!(job_id = %job.id, "job accepted");
    Ok(job_created_response(StatusCode::ACCEPTED, &job))
}

fn job_created_response(status: StatusCode, job: &Job) -> Response {
    let mut resp = json_response(status, &job.record(true));
    let loc = format!("/v1/jobs/{}", job.id);
    resp.headers_mut().insert(header::LOCATION, HeaderValue::from_str(&loc).expect("ascii location"));
    resp
}

/// Query of `GET /v1/jobs/{id}`.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct WaitParams {
    /// Long-poll: wait up to this many ms (capped at 30000) for the state to change.
    pub wait_ms: Option<u64>,
}

/// Get a job record; `?wait_ms=` long-polls for a state change.
#[utoipa::path(
    get,
    path = "/v1/jobs/{id}",
    tag = "jobs",
    params(("id" = String, Path, description = "Job id (UUID)"), WaitParams),
    responses(
        (status = 200, description = "The job.", body = JobRecord),
        (status = 400, description = "Bad query.", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "Unknown job.", body = Problem, content_type = "application/problem+json")
    )
)]
pub async fn get_job(
    State(state): State<AppState>,
    Path(id): Path<String>,
    query: Result<Query<WaitParams>, QueryRejection>,
) -> Result<Response, AppError> {
    let Query(params) = query.map_err(|e| AppError::BadRequest(e.body_text()))?;
    let job = find_job(&state, &id)?;
    if let Some(ms) = params.wait_ms.filter(|&ms| ms > 0) {
        let mut rx = job.subscribe_state();
        let initial = *rx.borrow_and_update();
        if !initial.is_terminal() {
            let wait = Duration::from_millis(ms.min(MAX_WAIT_MS));
            let _ = tokio::time::timeout(wait, rx.changed()).await;
        }
    }
    Ok(json_response(StatusCode::OK, &job.record(true)))
}

/// Get the result of a finished job.
#[utoipa::path(
    get,
    path = "/v1/jobs/{id}/result",
    tag = "jobs",
    params(("id" = String, Path, description = "Job id (UUID)")),
    responses(
        (status = 200, description = "The solver's result (MODEL.md §6); for a cancelled job the best so far.",
            body = SolveResult),
        (status = 404, description = "Unknown job.", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "Not finished yet (or failed); `state` says where it is.", body = Problem,
            content_type = "application/problem+json")
    )
)]
pub async fn get_result(State(state): State<AppState>, Path(id): Path<String>) -> Result<Response, AppError> {
    let job = find_job(&state, &id)?;
    let st = job.state();
    match job.result() {
        Some(result) if st.is_terminal() => Ok(json_response(StatusCode::OK, &*result)),
        _ => Err(AppError::Conflict {
            detail: match st {
                JobState::Failed => format!("job {} failed and has no result", job.id),
                JobState::Cancelled => format!("job {} was cancelled before it started and has no result", job.id),
                _ => format!("job {} is {}; its result does not exist yet", job.id, st.as_str()),
            },
            state: Some(st.as_str().to_string()),
        }),
    }
}

/// One server-sent event as a client parses it (every field is a string on the wire).
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct SseEvent {
    /// Event id: 1, 2, ... (send as `Last-Event-ID` to resume).
    pub id: Option<String>,
    /// `progress`, `state` or `done`.
    pub event: Option<String>,
    /// JSON text: a `Progress` for `progress`, `{state, at}` for `state`, `{state}` for `done`.
    pub data: Option<String>,
    /// Reconnection delay, ms (not sent by this server).
    pub retry: Option<String>,
}

fn sse_event(e: &JobEvent) -> Event {
    Event::default().id(e.id.to_string()).event(e.kind.as_str()).data(e.data.clone())
}

/// Server-sent events of a job: `progress` per iteration, `state` per state change, then `done`.
#[utoipa::path(
    get,
    path = "/v1/jobs/{id}/events",
    tag = "jobs",
    params(
        ("id" = String, Path, description = "Job id (UUID)"),
        ("Last-Event-ID" = Option<u64>, Header, description = "Resume after this event id.")
    ),
    responses(
        (status = 200, description = "`text/event-stream`. Events `progress` (data: {iteration, objective_bps_hz, elapsed_ms}), \
            `state` (data: {state, at}) and a final `done` (data: {state}); ids increase by one. The stream closes after `done`.",
            content_type = "text/event-stream", body = SseEvent),
        (status = 404, description = "Unknown job.", body = Problem, content_type = "application/problem+json")
    )
)]
pub async fn job_events(
    State(state): State<AppState>,
    Path(id): Path<String>,
    headers: HeaderMap,
) -> Result<Response, AppError> {
    let job = find_job(&state, &id)?;
    let mut last: u64 = headers
        .get("last-event-id")
        .and_then(|v| v.to_str().ok())
        .and_then(|s| s.trim().parse().ok())
        .unwrap_or(0);
    let (tx, rx) = tokio::sync::mpsc::channel::<Result<Event, Infallible>>(64);
    let span = tracing::info_span!("sse", job_id = %job.id);
    tokio::spawn(tracing::Instrument::instrument(
        async move {
            let mut changes = job.subscribe_events();
            loop {
                changes.borrow_and_update();
                let (events, terminal) = job.events_after(last);
                for e in &events {
                    last = e.id;
                    if tx.send(Ok(sse_event(e))).await.is_err() {
                        return; // client went away
                    }
                    if e.kind == EventKind::Done {
                        return;
                    }
                }
                if terminal {
                    // Resumed past the end: answer the final event again and close.
                    let (all, _) = job.events_after(0);
                    if let Some(done) = all.iter().rev().find(|e| e.kind == EventKind::Done) {
                        let _ = tx.send(Ok(sse_event(done))).await;
                    }
                    return;
                }
                tokio::select! {
                    changed = changes.changed() => if changed.is_err() { return; },
                    _ = tx.closed() => return,
                }
            }
        },
        span,
    ));
    Ok(Sse::new(ReceiverStream::new(rx)).keep_alive(KeepAlive::default()).into_response())
}

/// Cancel a queued or running job.
#[utoipa::path(
    delete,
    path = "/v1/jobs/{id}",
    tag = "jobs",
    params(("id" = String, Path, description = "Job id (UUID)")),
    responses(
        (status = 202, description = "Cancellation requested; the running job stops at its next iteration and keeps \
            its best-so-far result.", body = JobRecord),
        (status = 200, description = "Already cancelled now (it was queued) or already finished.", body = JobRecord),
        (status = 404, description = "Unknown job.", body = Problem, content_type = "application/problem+json")
    )
)]
pub async fn cancel_job(State(state): State<AppState>, Path(id): Path<String>) -> Result<Response, AppError> {
    let job = find_job(&state, &id)?;
    if job.state().is_terminal() {
        return Ok(json_response(StatusCode::OK, &job.record(true)));
    }
    if job.cancel() {
        state.pool.queue.remove(job.id);
        tracing::info!(job_id = %job.id, "queued job cancelled");
        return Ok(json_response(StatusCode::OK, &job.record(true)));
    }
    tracing::info!(job_id = %job.id, "cancellation requested");
    Ok(json_response(StatusCode::ACCEPTED, &job.record(true)))
}

/// Query of `GET /v1/jobs`.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct ListParams {
    /// Only jobs in this state (`queued`, `running`, `succeeded`, `failed`, `cancelled`).
    pub state: Option<String>,
    /// Page size, 1..=100 (default 20).
    pub limit: Option<usize>,
    /// `next_cursor` of the previous page.
    pub cursor: Option<String>,
}

/// One page of jobs, newest first.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct JobList {
    /// Job records without `result`.
    pub jobs: Vec<JobRecord>,
    /// Pass as `cursor` for the next page; null on the last page.
    pub next_cursor: Option<String>,
}

/// List jobs, newest first, paginated.
#[utoipa::path(
    get,
    path = "/v1/jobs",
    tag = "jobs",
    params(ListParams),
    responses(
        (status = 200, description = "One page.", body = JobList),
        (status = 400, description = "Bad state, limit or cursor.", body = Problem, content_type = "application/problem+json")
    )
)]
pub async fn list_jobs(
    State(state): State<AppState>,
    query: Result<Query<ListParams>, QueryRejection>,
) -> Result<Response, AppError> {
    let Query(params) = query.map_err(|e| AppError::BadRequest(e.body_text()))?;
    let filter = match params.state.as_deref().filter(|s| !s.is_empty()) {
        None => None,
        Some(s) => Some(JobState::parse(s).ok_or_else(|| AppError::BadRequest(format!("unknown state `{s}`")))?),
    };
    let limit = params.limit.unwrap_or(DEFAULT_LIMIT);
    if !(1..=MAX_LIMIT).contains(&limit) {
        return Err(AppError::BadRequest(format!("limit must be 1..={MAX_LIMIT}, got {limit}")));
    }
    let page = state
        .store
        .list(filter, limit, params.cursor.as_deref().filter(|c| !c.is_empty()))
        .map_err(AppError::BadRequest)?;
    let body = JobList { jobs: page.jobs.iter().map(|j| j.record(false)).collect(), next_cursor: page.next_cursor };
    Ok(json_response(StatusCode::OK, &body))
}

/// Solve synchronously on the worker pool, waiting up to the sync timeout.
#[utoipa::path(
    post,
    path = "/v1/solve",
    tag = "solve",
    request_body(content = crate::model::ScenarioInput, content_type = "application/json",
        description = "Scenario; `solver.time_limit_s` is clamped to the server's sync timeout (and `--max-time-limit-s`)."),
    responses(
        (status = 200, description = "The result (MODEL.md §6). The solve runs ahead of queued jobs and its time limit \
            counts from the request, so a solve that cannot finish within the sync timeout answers its best-so-far \
            result with `status: time_limit`.", body = SolveResult),
        (status = 400, description = "Malformed JSON.", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Body too large.", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Not application/json.", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Invalid scenario or a server cost limit exceeded.", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "Queue full or shutting down.", body = Problem, content_type = "application/problem+json"),
        (status = 500, description = "The solver crashed (a bug).", body = Problem, content_type = "application/problem+json"),
        (status = 504, description = "No worker became free within the sync timeout (every worker busy with long jobs).",
            body = Problem, content_type = "application/problem+json")
    )
)]
pub async fn solve_sync(State(state): State<AppState>, headers: HeaderMap, body: ScenarioBody) -> Result<Response, AppError> {
    let mut scenario = body.scenario;
    limits::apply(&state.config, &mut scenario)?;
    let timeout_s = state.config.sync_timeout_s;
    scenario.solver.time_limit_s = scenario.solver.time_limit_s.min(timeout_s);
    let job = Job::with_request_id(scenario, request_id(&headers));
    // The caller waits: the job goes ahead of queued jobs, and its time limit counts from now,
    // so time spent waiting for a worker is taken off the solve and the answer still comes
    // within the sync timeout (best so far, `status: time_limit`).
    job.set_deadline(std::time::Instant::now() + Duration::from_secs_f64(timeout_s));
    {
        // Same lock as submissions, so that their capacity check stays valid.
        let _guard = state.submit_lock.lock().unwrap_or_else(|e| e.into_inner());
        state.pool.submit_priority(job.clone()).map_err(enqueue_error)?;
    }
    // The solver stops itself at the deadline; allow for a worker to free up and the final
    // bookkeeping.
    let mut st = job.wait_terminal(Duration::from_secs_f64(timeout_s + 5.0)).await;
    if !st.is_terminal() {
        job.cancel();
        state.pool.queue.remove(job.id);
        st = job.wait_terminal(Duration::from_secs(10)).await;
    }
    match (st, job.result()) {
        (s, Some(result)) if s.is_terminal() => Ok(json_response(StatusCode::OK, &*result)),
        (JobState::Failed, _) => {
            Err(AppError::Internal(job.record(false).error.unwrap_or_else(|| "solver failed".into())))
        }
        _ => Err(AppError::Timeout(format!("no result within the sync timeout of {timeout_s} s; use POST /v1/jobs"))),
    }
}

/// Validate a scenario and return it fully expanded.
#[utoipa::path(
    post,
    path = "/v1/scenarios/validate",
    tag = "scenarios",
    request_body(content = crate::model::ScenarioInput, content_type = "application/json"),
    responses(
        (status = 200, description = "The expanded scenario (every field explicit) as a job would run it: server \
            limits checked, `solver.time_limit_s` clamped to `--max-time-limit-s`.", body = Scenario),
        (status = 400, description = "Malformed JSON.", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Body too large.", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Not application/json.", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Every invalid field with its JSON path, and every server cost limit exceeded.", body = Problem,
            content_type = "application/problem+json")
    )
)]
pub async fn validate_scenario(State(state): State<AppState>, body: ScenarioBody) -> Result<Response, AppError> {
    let mut scenario = body.scenario;
    limits::apply(&state.config, &mut scenario)?;
    Ok(json_response(StatusCode::OK, &scenario))
}

/// The fully expanded paper preset.
#[utoipa::path(
    get,
    path = "/v1/scenarios/preset",
    tag = "scenarios",
    responses((status = 200, description = "The paper preset (MODEL.md §5).", body = Scenario))
)]
pub async fn preset() -> Response {
    json_response(StatusCode::OK, &model::paper_preset())
}

/// Health document of `/healthz` and `/readyz`.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct Health {
    /// `ok`, `ready` or `not_ready`.
    pub status: String,
    /// Worker threads alive.
    pub workers_alive: usize,
    /// Worker threads configured.
    pub workers: usize,
    /// Jobs waiting.
    pub queue_depth: usize,
    /// Queue capacity.
    pub queue_capacity: usize,
}

fn health(state: &AppState, status: &str) -> Health {
    Health {
        status: status.to_string(),
        workers_alive: state.pool.alive(),
        workers: state.pool.workers(),
        queue_depth: state.pool.queue.len(),
        queue_capacity: state.pool.queue.capacity(),
    }
}

/// Liveness.
#[utoipa::path(get, path = "/healthz", tag = "ops", responses((status = 200, description = "Alive.", body = Health)))]
pub async fn healthz(State(state): State<AppState>) -> Response {
    json_response(StatusCode::OK, &health(&state, "ok"))
}

/// Readiness: all workers running and the queue not full.
#[utoipa::path(
    get,
    path = "/readyz",
    tag = "ops",
    responses(
        (status = 200, description = "Ready.", body = Health),
        (status = 503, description = "Not ready (workers down, queue full or shutting down).", body = Health)
    )
)]
pub async fn readyz(State(state): State<AppState>) -> Response {
    let ready =
        !state.pool.is_shutting_down() && state.pool.alive() == state.pool.workers() && !state.pool.queue.is_full();
    if ready {
        json_response(StatusCode::OK, &health(&state, "ready"))
    } else {
        json_response(StatusCode::SERVICE_UNAVAILABLE, &health(&state, "not_ready"))
    }
}

/// Prometheus metrics.
#[utoipa::path(
    get,
    path = "/metrics",
    tag = "ops",
    responses((status = 200, description = "Prometheus text exposition format 0.0.4.", content_type = "text/plain", body = String))
)]
pub async fn metrics(State(state): State<AppState>) -> Response {
    let body = state.metrics.render(&state);
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4; charset=utf-8")], body).into_response()
}

fn svg_response(svg: String) -> Response {
    ([(header::CONTENT_TYPE, "image/svg+xml")], svg).into_response()
}

fn finished_result(job: &Job) -> Result<Arc<SolveResult>, AppError> {
    let st = job.state();
    match job.result() {
        Some(r) if st.is_terminal() => Ok(r),
        _ => Err(AppError::Conflict {
            detail: format!("job {} is {} and has no result to plot", job.id, st.as_str()),
            state: Some(st.as_str().to_string()),
        }),
    }
}

/// The UAV trajectory of a finished job, with the device, target, start and end (SVG).
#[utoipa::path(
    get,
    path = "/v1/jobs/{id}/plots/trajectory.svg",
    tag = "jobs",
    params(("id" = String, Path, description = "Job id (UUID)")),
    responses(
        (status = 200, description = "The plot.", content_type = "image/svg+xml", body = String),
        (status = 404, description = "Unknown job.", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "The job has no result (yet); `state` says where it is.", body = Problem,
            content_type = "application/problem+json")
    )
)]
pub async fn job_trajectory_plot(State(state): State<AppState>, Path(id): Path<String>) -> Result<Response, AppError> {
    let job = find_job(&state, &id)?;
    let result = finished_result(&job)?;
    let label = result.algorithm.as_str();
    let title = format!("UAV trajectory ({label}, {:?})", result.status);
    let svg = crate::plot::trajectory_svg(&job.scenario, &[(label, &result)], &title).map_err(AppError::Internal)?;
    Ok(svg_response(svg))
}

/// The convergence history (objective per outer iteration) of a finished job (SVG).
#[utoipa::path(
    get,
    path = "/v1/jobs/{id}/plots/convergence.svg",
    tag = "jobs",
    params(("id" = String, Path, description = "Job id (UUID)")),
    responses(
        (status = 200, description = "The plot.", content_type = "image/svg+xml", body = String),
        (status = 404, description = "Unknown job.", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "The job has no result (yet); `state` says where it is.", body = Problem,
            content_type = "application/problem+json")
    )
)]
pub async fn job_convergence_plot(State(state): State<AppState>, Path(id): Path<String>) -> Result<Response, AppError> {
    let job = find_job(&state, &id)?;
    let result = finished_result(&job)?;
    let label = result.algorithm.as_str();
    let svg = crate::plot::convergence_svg(&[(label, &result.convergence)], &format!("Convergence ({label})"))
        .map_err(AppError::Internal)?;
    Ok(svg_response(svg))
}

pub async fn not_found() -> AppError {
    AppError::NotFound("no such route".into())
}

pub async fn method_not_allowed() -> AppError {
    AppError::MethodNotAllowed
}
