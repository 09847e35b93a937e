//! The job routes: submit, read, wait, stream, cancel, list and plot jobs; `/v1/solve`; scenario
//! validation and the preset.

use std::convert::Infallible;
use std::time::Duration;

use axum::extract::rejection::QueryRejection;
use axum::extract::{Path, Query, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use tokio_stream::wrappers::ReceiverStream;
use utoipa::{IntoParams, ToSchema};
use uuid::Uuid;

use crate::model::{self, Scenario};
use crate::solver::SolveResult;

use super::super::error::{AppError, Problem};
use super::super::jobs::{JobRecord, JobState};
use super::super::repo::{
    CancelOutcome, EventKind, IdempotencyKey, Inserted, JobFilter, JobFull, NewJob, Priority,
    StoredEvent,
};
use super::super::auth::Caller;
use super::super::state::AppState;
use super::super::limits;
use super::*;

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
        (status = 429, description = "This client already holds its share of the queue (`--client-queue-share`).",
            body = Problem, content_type = "application/problem+json",
            headers(("Retry-After" = u64, description = "Seconds"))),
        (status = 500, description = "The job store's data is damaged (the detail names the store).", body = Problem,
            content_type = "application/problem+json"),
        (status = 503, description = "Queue full, the store cannot write, or shutting down.", body = Problem,
            content_type = "application/problem+json", headers(("Retry-After" = u64, description = "Seconds")))
    )
)]
pub async fn submit_job(
    State(state): State<AppState>,
    client: ClientId,
    caller: Caller,
    headers: HeaderMap,
    body: ScenarioBody,
) -> Result<Response, AppError> {
    let key = idempotency_key(&headers)?;
    // The fingerprint is of the scenario as submitted (expanded, before server limits).
    let fingerprint = serde_json::to_string(&body.scenario).expect("scenario serialises");
    let mut scenario = body.scenario;
    limits::apply(&state.config, &mut scenario)?;
    // A key belongs to its tenant (the one `--api-key`: that key; no auth: everyone's), never to
    // another tenant.
    let scope = caller.scope.clone();
    let scenario_json = serde_json::to_string(&scenario).expect("scenario serialises");
    let job = NewJob {
        id: Uuid::new_v4(),
        scenario_json: scenario_json.clone(),
        priority: Priority::Normal,
        request_id: request_id(&headers),
        client: client.0,
        idempotency: key.clone().map(|key| IdempotencyKey { scope, key, fingerprint }),
        sweep: None,
        deadline_in: None,
        tenant: caller.tenant.clone(),
    };
    let id = job.id;
    match admit(&state, job).await? {
        Inserted::New(meta) => {
            tracing::info!(job_id = %id, "job accepted");
            // The insert returned the row: no second read.
            record_response(StatusCode::ACCEPTED, &JobFull { meta, scenario_json, result_json: None })
        }
        Inserted::Existing { job, same_request } => {
            if !same_request {
                return Err(AppError::IdempotencyMismatch(format!(
                    "Idempotency-Key `{}` was used with a different scenario (job {})",
                    key.unwrap_or_default(),
                    job.id
                )));
            }
            let full = find_job(&state, &caller, &job.id.to_string()).await?;
            record_response(StatusCode::OK, &full)
        }
        Inserted::QueueFull | Inserted::ClientShareFull { .. } => {
            Err(AppError::Internal("admission refused after it was accepted (a bug)".into()))
        }
    }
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
        (status = 404, description = "Unknown job.", body = Problem, content_type = "application/problem+json"),
        (status = 500, description = "The job store's data is damaged.", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "The job store cannot be reached.", body = Problem, content_type = "application/problem+json")
    )
)]
pub async fn get_job(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
    query: Result<Query<WaitParams>, QueryRejection>,
) -> Result<Response, AppError> {
    let Query(params) = query.map_err(|e| AppError::BadRequest(e.body_text()))?;
    let meta = find_meta(&state, &caller, &id).await?;
    if let Some(ms) = params.wait_ms.filter(|&ms| ms > 0) {
        if !meta.state.is_terminal() {
            let initial = meta.state;
            wait_for(&state, meta.id, Duration::from_millis(ms.min(MAX_WAIT_MS)), |m| m.state != initial).await?;
        }
    }
    let full = find_job(&state, &caller, &id).await?;
    Ok(json_response(StatusCode::OK, &JobRecord::from_full(&full)?))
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
pub async fn get_result(State(state): State<AppState>, caller: Caller, Path(id): Path<String>) -> Result<Response, AppError> {
    let job = find_job(&state, &caller, &id).await?;
    let st = job.meta.state;
    match job.result_json {
        Some(result) if st.is_terminal() => Ok(([(header::CONTENT_TYPE, "application/json")], result).into_response()),
        _ => Err(AppError::Conflict {
            detail: match st {
                JobState::Failed => format!("job {} failed and has no result", job.meta.id),
                JobState::Cancelled => format!("job {} was cancelled before it started and has no result", job.meta.id),
                JobState::Queued | JobState::Running | JobState::Succeeded => format!("job {} is {}; its result does not exist yet", job.meta.id, st.as_str()),
            },
            state: Some(st.as_str().to_string()),
        }),
    }
}

fn sse_event(e: &StoredEvent) -> Event {
    Event::default().id(e.id.to_string()).event(e.kind.as_str()).data(e.data.clone())
}

/// `Last-Event-ID`: absent or a non-negative integer; anything else is a 400 (a silent replay
/// from the start would hand the client duplicate events).
fn last_event_id(headers: &HeaderMap) -> Result<u64, AppError> {
    match headers.get("last-event-id") {
        None => Ok(0),
        Some(v) => {
            let text = v.to_str().unwrap_or("").trim();
            if text.is_empty() {
                return Ok(0);
            }
            text.parse::<u64>().map_err(|_| {
                AppError::BadRequest(format!("Last-Event-ID must be a non-negative integer event id, got `{text}`"))
            })
        }
    }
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
            `state` (data: {state, at}) and a final `done` (data: {state}); ids increase by one. The stream closes after `done`. \
            Any replica serves the events of a job running on any other. If the job store cannot be read for a few seconds, \
            an `error` event without an id (data: a problem document, type `store-unavailable`) ends the stream instead: \
            reconnect with `Last-Event-ID`. The schema is one event after SSE parsing (`JobEvent`: one schema per event \
            name, `data` JSON text whose `contentSchema` is its schema: OpenAPI 3.2's convention); openapi-fetch must be told \
            `parseAs: \"stream\"`. A client whose SSE helper yields the parsed `data` instead (e.g. @hey-api/openapi-ts) \
            types it as `JobEventData`; `x-event-data` maps each event name to its data schema.",
            content_type = "text/event-stream", body = String),
        (status = 400, description = "`Last-Event-ID` is not an event id.", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "Unknown job.", body = Problem, content_type = "application/problem+json")
    )
)]
pub async fn job_events(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
    headers: HeaderMap,
) -> Result<Response, AppError> {
    let mut last = last_event_id(&headers)?;
    let meta = find_meta(&state, &caller, &id).await?;
    let job_id = meta.id;
    let (tx, rx) = tokio::sync::mpsc::channel::<Result<Event, Infallible>>(64);
    let span = tracing::info_span!("sse", job_id = %job_id);
    let st = state.clone();
    state.tasks.spawn(tracing::Instrument::instrument(
        async move {
            let mut notices = st.store.notices();
            // When the store last answered, and once reads fail, the time the outage is
            // counted from: the `error` event goes at most SSE_STORE_PATIENCE after it,
            // whether the store refuses (reads fail at once) or drops packets (reads hang).
            let mut last_ok = tokio::time::Instant::now();
            let mut outage_from: Option<tokio::time::Instant> = None;
            loop {
                let started = tokio::time::Instant::now();
                // A stream that waited on a slow client reads again with its full patience;
                // one that polls reads at least every WAIT_POLL.
                let base = outage_from.unwrap_or_else(|| last_ok.max(started.checked_sub(WAIT_POLL).unwrap_or(started)));
                let give_up = base + SSE_STORE_PATIENCE;
                let read = async {
                    let events = st.store.events_after(job_id, last, 256).await?;
                    // Resumed past the end of a finished job: answer its final event again.
                    if events.is_empty() {
                        if let Some(m) = st.store.get_meta(job_id).await? {
                            if m.state.is_terminal() {
                                let all = st.store.events_after(job_id, 0, usize::MAX >> 1).await?;
                                return Ok((events, Some(all.into_iter().rev().find(|e| e.kind == EventKind::Done))));
                            }
                        }
                    }
                    Ok::<_, super::super::repo::StoreError>((events, None))
                };
                let read = match tokio::time::timeout_at(give_up, read).await {
                    Ok(r) => r,
                    Err(_) => Err(super::super::repo::StoreError::Unavailable {
                        store: st.store.backend(),
                        detail: format!("no answer for {} s", SSE_STORE_PATIENCE.as_secs_f64()),
                    }),
                };
                let (events, finished) = match read {
                    Ok(r) => {
                        last_ok = tokio::time::Instant::now();
                        outage_from = None;
                        r
                    }
                    Err(e) => {
                        // A blip (a pooled connection that died with a restart) is retried; an
                        // outage ends the stream with an `error` event, never silently.
                        outage_from = Some(base);
                        let now = tokio::time::Instant::now();
                        if now < give_up && e.is_unavailable() {
                            tracing::debug!(error = %e, "event stream: store error; retrying");
                            tokio::select! {
                                _ = tokio::time::sleep_until((now + Duration::from_millis(250)).min(give_up)) => continue,
                                _ = tx.closed() => return,
                                _ = st.shutdown.cancelled() => return,
                            }
                        }
                        tracing::warn!(error = %e, "event stream stopped: store error");
                        let problem = AppError::from(e).problem();
                        let data = serde_json::to_string(&problem).unwrap_or_default();
                        let _ = tx.send(Ok(Event::default().event("error").data(data))).await;
                        return;
                    }
                };
                if let Some(done) = finished {
                    if let Some(done) = done {
                        let _ = tx.send(Ok(sse_event(&done))).await;
                    }
                    return;
                }
                for e in &events {
                    last = e.id;
                    if tx.send(Ok(sse_event(e))).await.is_err() {
                        return; // client went away
                    }
                    if e.kind == EventKind::Done {
                        return;
                    }
                }
                if events.len() == 256 {
                    continue;
                }
                tokio::select! {
                    _ = next_notice(&mut notices, |n| n.wakes_job(job_id)) => {}
                    _ = tokio::time::sleep(WAIT_POLL) => {}
                    _ = tx.closed() => return,
                    _ = st.shutdown.cancelled() => return,
                }
            }
        },
        span,
    ));
    Ok(Sse::new(ReceiverStream::new(rx)).keep_alive(KeepAlive::default()).into_response())
}

/// An event stream whose store has not answered for this long (refusing, or dropping packets)
/// ends with an `error` event: at most this long after the store became unreachable.
pub const SSE_STORE_PATIENCE: Duration = Duration::from_secs(3);

/// Cancel a queued or running job.
#[utoipa::path(
    delete,
    path = "/v1/jobs/{id}",
    tag = "jobs",
    params(("id" = String, Path, description = "Job id (UUID)")),
    responses(
        (status = 202, description = "Cancellation requested; the running job (on whichever replica) stops at its next \
            iteration and keeps its best-so-far result.", body = JobRecord),
        (status = 200, description = "Already cancelled now (it was queued) or already finished.", body = JobRecord),
        (status = 404, description = "Unknown job.", body = Problem, content_type = "application/problem+json")
    )
)]
pub async fn cancel_job(State(state): State<AppState>, caller: Caller, Path(id): Path<String>) -> Result<Response, AppError> {
    // Another tenant's job is unknown here (a job never changes tenant: the check holds).
    let uuid = find_meta(&state, &caller, &id).await?.id;
    let outcome = state.store.request_cancel(uuid, state.config.result_ttl).await;
    state.health.record(&outcome);
    let status = match outcome?.ok_or_else(|| no_job(&id))? {
        CancelOutcome::Cancelled(_) => {
            tracing::info!(job_id = %uuid, "queued job cancelled");
            StatusCode::OK
        }
        CancelOutcome::Requested(_) => {
            // Running here: stop now rather than at the next notice.
            state.pool.registry().cancel(uuid);
            tracing::info!(job_id = %uuid, "cancellation requested");
            StatusCode::ACCEPTED
        }
        CancelOutcome::Finished(_) => StatusCode::OK,
    };
    let full = find_job(&state, &caller, &id).await?;
    Ok(json_response(status, &JobRecord::from_full(&full)?))
}

/// Query of `GET /v1/jobs`.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct ListParams {
    /// Only jobs in this state (`queued`, `running`, `succeeded`, `failed`, `cancelled`).
    #[param(value_type = Option<JobState>)]
    pub state: Option<String>,
    /// Only the points of this sweep (its id).
    #[param(format = "uuid")]
    pub sweep_id: Option<String>,
    /// Page size, 1..=100 (default 20).
    #[param(minimum = 1, maximum = 100)]
    pub limit: Option<usize>,
    /// `next_cursor` of the previous page.
    pub cursor: Option<String>,
}

/// One page of jobs, newest first.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct JobList {
    /// Job records without `scenario` and `result`.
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
        (status = 400, description = "Bad state, sweep id, limit or cursor.", body = Problem, content_type = "application/problem+json")
    )
)]
pub async fn list_jobs(
    State(state): State<AppState>,
    caller: Caller,
    query: Result<Query<ListParams>, QueryRejection>,
) -> Result<Response, AppError> {
    let Query(params) = query.map_err(|e| AppError::BadRequest(e.body_text()))?;
    let filter = JobFilter {
        state: parse_state_filter(params.state.as_deref())?,
        sweep: match params.sweep_id.as_deref().map(str::trim).filter(|s| !s.is_empty()) {
            None => None,
            Some(s) => Some(Uuid::parse_str(s).map_err(|_| AppError::BadRequest(format!("invalid sweep_id `{s}`")))?),
        },
        tenant: caller.filter(),
    };
    let limit = parse_limit(params.limit)?;
    let page = state.store.list(&filter, limit, params.cursor.as_deref().filter(|c| !c.is_empty())).await;
    state.health.record(&page);
    let page = page?;
    let body = JobList { jobs: page.items.iter().map(JobRecord::from_meta).collect(), next_cursor: page.next_cursor };
    Ok(json_response(StatusCode::OK, &body))
}

/// Cancels its job when dropped armed: the client of `/v1/solve` went away, so nobody will read
/// the answer.
struct CancelOnDrop {
    state: AppState,
    id: Uuid,
    armed: bool,
}

impl Drop for CancelOnDrop {
    fn drop(&mut self) {
        if !self.armed {
            return;
        }
        let state = self.state.clone();
        let id = self.id;
        tracing::info!(job_id = %id, "client of /v1/solve went away; cancelling its job");
        if let Ok(rt) = tokio::runtime::Handle::try_current() {
            rt.spawn(async move {
                if let Ok(Some(CancelOutcome::Requested(_))) = state.store.request_cancel(id, state.config.result_ttl).await {
                    state.pool.registry().cancel(id);
                }
            });
        }
    }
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
            result with `status: time_limit`. A client that disconnects cancels its solve.", body = SolveResult),
        (status = 400, description = "Malformed JSON.", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Body too large.", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Not application/json.", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Invalid scenario or a server cost limit exceeded.", body = Problem, content_type = "application/problem+json"),
        (status = 429, description = "This client already holds its share of the queue.", body = Problem,
            content_type = "application/problem+json", headers(("Retry-After" = u64, description = "Seconds"))),
        (status = 503, description = "Queue full, store unavailable or shutting down.", body = Problem,
            content_type = "application/problem+json", headers(("Retry-After" = u64, description = "Seconds"))),
        (status = 500, description = "The solver crashed (a bug), or the store's data is damaged.", body = Problem,
            content_type = "application/problem+json"),
        (status = 504, description = "No worker became free within the sync timeout (every worker busy with long jobs).",
            body = Problem, content_type = "application/problem+json")
    )
)]
pub async fn solve_sync(
    State(state): State<AppState>,
    client: ClientId,
    caller: Caller,
    headers: HeaderMap,
    body: ScenarioBody,
) -> Result<Response, AppError> {
    let mut scenario = body.scenario;
    limits::apply(&state.config, &mut scenario)?;
    let timeout_s = state.config.sync_timeout_s;
    scenario.solver.time_limit_s = scenario.solver.time_limit_s.min(timeout_s);
    // The caller waits: the job goes ahead of queued jobs, and its time limit counts from the
    // insert (in the database's clock), so time spent waiting for a worker is taken off the
    // solve and the answer still comes within the sync timeout (best so far, `status:
    // time_limit`).
    let job = NewJob {
        id: Uuid::new_v4(),
        scenario_json: serde_json::to_string(&scenario).expect("scenario serialises"),
        priority: Priority::Interactive,
        request_id: request_id(&headers),
        client: client.0,
        idempotency: None,
        sweep: None,
        deadline_in: Some(Duration::from_secs_f64(timeout_s)),
        tenant: caller.tenant.clone(),
    };
    let id = job.id;
    admit(&state, job).await?;
    let mut guard = CancelOnDrop { state: state.clone(), id, armed: true };
    // The solver stops itself at the deadline; allow for a worker to free up and the final
    // bookkeeping.
    let mut meta = wait_for(&state, id, Duration::from_secs_f64(timeout_s + 5.0), |m| m.state.is_terminal()).await?;
    if !meta.as_ref().is_some_and(|m| m.state.is_terminal()) {
        if let Some(CancelOutcome::Requested(_)) = state.store.request_cancel(id, state.config.result_ttl).await? {
            state.pool.registry().cancel(id);
        }
        meta = wait_for(&state, id, Duration::from_secs(10), |m| m.state.is_terminal()).await?;
    }
    guard.armed = false;
    let full = state.store.get(id).await?;
    let timed_out = || AppError::Timeout(format!("no result within the sync timeout of {timeout_s} s; use POST /v1/jobs"));
    // Every state named: a new one must say here what a synchronous caller gets.
    match (meta.map(|m| m.state), full.and_then(|f| f.result_json)) {
        (Some(JobState::Succeeded | JobState::Failed | JobState::Cancelled), Some(result)) => {
            Ok(([(header::CONTENT_TYPE, "application/json")], result).into_response())
        }
        (Some(JobState::Failed), None) => {
            let error = state.store.get_meta(id).await?.and_then(|m| m.error);
            Err(AppError::Internal(error.unwrap_or_else(|| "solver failed".into())))
        }
        (Some(JobState::Succeeded | JobState::Cancelled), None) | (Some(JobState::Queued | JobState::Running) | None, _) => Err(timed_out()),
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

fn finished_result(job: &JobFull) -> Result<(Scenario, SolveResult), AppError> {
    let st = job.meta.state;
    let corrupt = |what: &str, e: serde_json::Error| {
        AppError::from(super::super::repo::StoreError::Corrupt {
            store: "job",
            detail: format!("stored {what} of job {} does not decode: {e}", job.meta.id),
        })
    };
    match &job.result_json {
        Some(r) if st.is_terminal() => Ok((
            serde_json::from_str(&job.scenario_json).map_err(|e| corrupt("scenario", e))?,
            serde_json::from_str(r).map_err(|e| corrupt("result", e))?,
        )),
        _ => Err(AppError::Conflict {
            detail: format!("job {} is {} and has no result to plot", job.meta.id, st.as_str()),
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
pub async fn job_trajectory_plot(State(state): State<AppState>, caller: Caller, Path(id): Path<String>) -> Result<Response, AppError> {
    let job = find_job(&state, &caller, &id).await?;
    let (scenario, result) = finished_result(&job)?;
    let label = result.algorithm.as_str();
    let title = format!("UAV trajectory ({label}, {:?})", result.status);
    let svg = crate::plot::trajectory_svg(&scenario, &[(label, &result)], &title).map_err(AppError::Internal)?;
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
pub async fn job_convergence_plot(State(state): State<AppState>, caller: Caller, Path(id): Path<String>) -> Result<Response, AppError> {
    let job = find_job(&state, &caller, &id).await?;
    let (_, result) = finished_result(&job)?;
    let label = result.algorithm.as_str();
    let svg = crate::plot::convergence_svg(&[(label, &result.convergence)], &format!("Convergence ({label})"))
        .map_err(AppError::Internal)?;
    Ok(svg_response(svg))
}

/// The TDMA schedule of a finished multi-device job (MODEL.md §8): per slot, the devices'
/// fractions stacked (SVG). A one-device job has no schedule: 404.
#[utoipa::path(
    get,
    path = "/v1/jobs/{id}/plots/schedule.svg",
    tag = "jobs",
    params(("id" = String, Path, description = "Job id (UUID)")),
    responses(
        (status = 200, description = "The plot.", content_type = "image/svg+xml", body = String),
        (status = 404, description = "Unknown job, or a one-device job (no schedule).", body = Problem,
            content_type = "application/problem+json"),
        (status = 409, description = "The job has no result (yet); `state` says where it is.", body = Problem,
            content_type = "application/problem+json")
    )
)]
pub async fn job_schedule_plot(State(state): State<AppState>, caller: Caller, Path(id): Path<String>) -> Result<Response, AppError> {
    let job = find_job(&state, &caller, &id).await?;
    let (_, result) = finished_result(&job)?;
    if result.schedule.is_none() {
        return Err(AppError::NotFound(format!("job {} has one device and so no schedule", job.meta.id)));
    }
    let label = result.algorithm.as_str();
    let svg = crate::plot::schedule_svg(&result, &format!("TDMA schedule ({label})")).map_err(AppError::Internal)?;
    Ok(svg_response(svg))
}

