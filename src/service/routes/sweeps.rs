//! Parameter sweeps over HTTP (issue 5): `POST /v1/sweeps` plans a [`crate::sweep::SweepRequest`]
//! and stores it as a parent row with one ordinary job per (value, algorithm) point.
//!
//! * **One job system.** The points are jobs (`sweep_id`, index) inserted in the sweep's
//!   transaction, claimed, leased, recovered, cancelled and listed through the one
//!   [`super::repo::Repository`] like any other job (`GET /v1/jobs?sweep_id=…`). They run at
//!   [`super::repo::Priority::Background`]: a waiting submitted job goes first, so a sweep of
//!   any size (up to [`crate::sweep::MAX_POINTS`]) never blocks single jobs, and it never counts
//!   against `--queue-capacity`. At most `--queue-capacity` sweeps may be unfinished at once.
//! * **The state is a query.** A sweep's state, progress and finish time are computed from its
//!   points' rows ([`super::repo::SweepRow::state`]); nothing else can drift.
//! * **Monte Carlo.** With `realizations: N` every point is N jobs, one per channel seed
//!   (`channel.seed + r`; job index `point × N + r`), spread over the workers of every replica
//!   like any other job. A point is finished when all its seeds are, and its record is
//!   [`crate::sweep::aggregate`] of them: means, std, 95% CI and the per-seed values.
//!   `progress` counts solves (points × N). One HTTP sweep has at most [`MAX_SWEEP_SOLVES`].
//! * **Records.** `points` lists the finished points only, in plan order (values outer,
//!   algorithms inner); `progress.done / progress.total` counts finished points (a failed point
//!   counts as done and is named in `error`). `DELETE` cancels the queued points and stops the
//!   running ones cooperatively; the sweep ends `cancelled` keeping the points finished before.

use std::time::Duration;

use axum::extract::rejection::QueryRejection;
use axum::extract::{FromRequest, Path, Query, Request, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::{Deserialize, Serialize};
use time::OffsetDateTime;
use utoipa::{IntoParams, ToSchema};
use uuid::Uuid;

use crate::model::FieldError;
use crate::solver::SolveResult;
use crate::sweep::{self, PlannedPoint, SeedRun, SweepPoint, SweepRequest, SweepResult};

use super::super::config::Config;
use super::super::error::{AppError, Problem};
use super::super::jobs::JobState;
use super::super::limits;
use super::super::auth::Caller;
use super::super::repo::{NewJob, NewSweep, Priority, SweepFilter, SweepInserted, SweepRow};
use super::super::state::AppState;
use super::{json_body, next_notice, parse_limit, parse_state_filter, ClientId, MAX_WAIT_MS, RETRY_AFTER_S, WAIT_POLL};

/// `{done, total}` of a sweep.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct SweepProgress {
    /// Solves finished (including failed ones): points × realizations in all.
    pub done: usize,
    /// Solves planned (values × algorithms × realizations).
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

/// `sweep::plan` plus the server's cost limits (and time-limit clamp) on every point.
fn plan_with_limits(config: &Config, req: &SweepRequest) -> Result<Vec<PlannedPoint>, Vec<FieldError>> {
    let mut plan = sweep::plan(req)?;
    let value_dependent = ["time.slots", "time", "uav.tx_antennas", "uav.rx_antennas", "uav", "solver.upper_bound", "solver"];
    let mut errors: Vec<FieldError> = Vec::new();
    for point in plan.points.iter_mut() {
        if let Err(AppError::InvalidScenario(es)) = limits::apply(config, &mut point.scenario) {
            for e in es {
                let fe = if value_dependent.contains(&plan.parameter.as_str()) {
                    FieldError { path: format!("values[{}]", point.value_index), message: format!("{}: {}", e.path, e.message) }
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

/// The body of `POST /v1/sweeps`.
pub struct SweepBody {
    pub request: SweepRequest,
    pub text: String,
}

impl FromRequest<AppState> for SweepBody {
    type Rejection = AppError;

    async fn from_request(req: Request, state: &AppState) -> Result<Self, Self::Rejection> {
        let value = json_body(req, state).await?;
        let request: SweepRequest = serde_path_to_error::deserialize(value).map_err(|e| {
            let path = e.path().to_string();
            let path = if path == "." { "body".to_string() } else { path };
            AppError::InvalidSweep(vec![FieldError { path, message: e.inner().to_string() }])
        })?;
        let text = serde_json::to_string(&request).expect("request serialises");
        Ok(SweepBody { request, text })
    }
}

/// Most solves (points × realizations) one HTTP sweep may queue: they are inserted in one
/// transaction. The offline `isac-uav sweep` has no such bound.
pub const MAX_SWEEP_SOLVES: usize = 20_000;

fn parse_sweep_id(id: &str) -> Result<Uuid, AppError> {
    Uuid::parse_str(id).map_err(|_| AppError::NotFound(format!("no sweep `{id}`")))
}

/// The sweep, or 404 (also for another tenant's sweep).
async fn find_sweep(state: &AppState, caller: &Caller, id: &str) -> Result<SweepRow, AppError> {
    let uuid = parse_sweep_id(id)?;
    let found = state.store.get_sweep(uuid).await;
    state.health.record(&found);
    found?.filter(|s| caller.sees(&s.tenant)).ok_or_else(|| AppError::NotFound(format!("no sweep `{id}`")))
}

fn json_response<T: Serialize>(status: StatusCode, body: &T) -> Response {
    (status, Json(body)).into_response()
}

/// The stored request's plan (deterministic, so it maps a point's index to its value).
fn stored_plan(row: &SweepRow) -> Result<(SweepRequest, Vec<PlannedPoint>), AppError> {
    let corrupt = |detail: String| AppError::from(super::super::repo::StoreError::Corrupt { store: "sweep", detail });
    let request: SweepRequest = serde_json::from_str(&row.request_json)
        .map_err(|e| corrupt(format!("stored request of sweep {} does not decode: {e}", row.id)))?;
    let plan = sweep::plan(&request).map_err(|errors| {
        corrupt(format!(
            "stored request of sweep {} no longer plans: {}",
            row.id,
            errors.iter().map(|e| e.to_string()).collect::<Vec<_>>().join("; ")
        ))
    })?;
    Ok((request, plan.points))
}

/// The finished points in plan order (a Monte Carlo point once all its seeds are), and the
/// failures named.
async fn collect_points(state: &AppState, row: &SweepRow) -> Result<(SweepResult, Option<String>), AppError> {
    let (_, plan) = stored_plan(row)?;
    let jobs = state.store.sweep_points(row.id, true).await?;
    let corrupt = |detail: String| AppError::from(super::super::repo::StoreError::Corrupt { store: "sweep", detail });
    // Job index = point × N + r.
    let mut by_point: Vec<Vec<Option<&super::super::repo::SweepPointRow>>> =
        plan.iter().map(|p| vec![None; p.realizations.max(1)]).collect();
    let n = plan.first().map_or(1, |p| p.realizations.max(1));
    for j in &jobs {
        let (point, r) = (j.index as usize / n, j.index as usize % n);
        if let Some(slot) = by_point.get_mut(point).and_then(|seeds| seeds.get_mut(r)) {
            *slot = Some(j);
        }
    }
    let mut done = Vec::new();
    let mut failures = Vec::new();
    for (i, (planned, seeds)) in plan.iter().zip(&by_point).enumerate() {
        let mut runs = Vec::with_capacity(seeds.len());
        let mut complete = true;
        for (r, job) in seeds.iter().enumerate() {
            match job.map(|j| (j.state, j.result_json.as_deref(), j.error.as_deref())) {
                Some((JobState::Succeeded, Some(text), _)) => {
                    let result: SolveResult = serde_json::from_str(text)
                        .map_err(|e| corrupt(format!("result of point {i} seed {r} of sweep {}: {e}", row.id)))?;
                    runs.push(SeedRun::from_result(planned.seed(r), &result));
                }
                Some((JobState::Failed, _, error)) => {
                    failures.push(format!(
                        "point {i} (value {}, {}, seed {}): {}",
                        planned.value,
                        planned.algorithm.as_str(),
                        planned.seed(r),
                        error.unwrap_or("failed")
                    ));
                    complete = false;
                }
                // Every state named: a new one must say here whether a point is done.
                Some((JobState::Succeeded, None, _) | (JobState::Queued | JobState::Running | JobState::Cancelled, _, _)) | None => complete = false,
            }
        }
        if complete {
            done.push(sweep::aggregate(planned.value.clone(), planned.algorithm, &runs));
        }
    }
    let error = match failures.len() {
        0 => None,
        1 => Some(failures[0].clone()),
        n => Some(format!("{n} solves failed; first: {}", failures[0])),
    };
    Ok((SweepResult { parameter: row.parameter.clone(), points: done }, error))
}

async fn record(state: &AppState, row: &SweepRow, with_points: bool) -> Result<SweepRecord, AppError> {
    let st = row.state();
    let (points, error) = if with_points || st == JobState::Failed {
        let (result, error) = collect_points(state, row).await?;
        (with_points.then_some(result.points), error)
    } else {
        (None, None)
    };
    Ok(SweepRecord {
        id: row.id,
        state: st,
        created_at: row.created_at,
        finished_at: row.finished_at,
        progress: SweepProgress { done: row.completed() as usize, total: row.total() as usize },
        parameter: row.parameter.clone(),
        points,
        error,
    })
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
        (status = 202, description = "Sweep accepted: it and all its points are committed to the store. The points \
            run as background jobs, after any waiting submitted job.", body = SweepRecord,
            headers(("Location" = String, description = "`/v1/sweeps/{id}`"))),
        (status = 400, description = "Malformed JSON.", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Body too large.", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Not application/json.", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Invalid sweep: every problem with its path (`parameter`, `values[1]`, \
            `base.uav.altitude_m`, ...), including server cost limits.", body = Problem,
            content_type = "application/problem+json"),
        (status = 500, description = "The job store's data is damaged.", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "Too many unfinished sweeps (see Retry-After), the store cannot write, or shutting down.",
            body = Problem, content_type = "application/problem+json",
            headers(("Retry-After" = u64, description = "Seconds")))
    )
)]
pub async fn submit_sweep(
    State(state): State<AppState>,
    client: ClientId,
    caller: Caller,
    body: SweepBody,
) -> Result<Response, AppError> {
    let plan = plan_with_limits(&state.config, &body.request).map_err(AppError::InvalidSweep)?;
    if state.shutdown.is_cancelled() {
        return Err(AppError::Unavailable("the service is shutting down".into()));
    }
    let solves: usize = plan.iter().map(|p| p.realizations.max(1)).sum();
    if solves > MAX_SWEEP_SOLVES {
        return Err(AppError::InvalidSweep(vec![FieldError {
            path: "realizations".into(),
            message: format!(
                "values × algorithms × realizations must be at most {MAX_SWEEP_SOLVES} for one HTTP sweep, got {solves} \
                 (split it, or run it offline with `isac-uav sweep`)"
            ),
        }]));
    }
    let id = Uuid::new_v4();
    let mut points: Vec<NewJob> = Vec::with_capacity(solves);
    for (i, p) in plan.iter().enumerate() {
        let n = p.realizations.max(1);
        for r in 0..n {
            let index = i * n + r;
            points.push(NewJob {
                id: Uuid::new_v4(),
                scenario_json: serde_json::to_string(&p.scenario_for(r)).expect("scenario serialises"),
                priority: Priority::Background,
                request_id: Some(format!("sweep:{id}#{index}")),
                client: client.0.clone(),
                idempotency: None,
                sweep: Some((id, index as u32)),
                deadline_in: None,
                tenant: caller.tenant.clone(),
            });
        }
    }
    let sweep = NewSweep {
        id,
        request_json: body.text.clone(),
        parameter: body.request.parameter.clone(),
        client: client.0.clone(),
        tenant: caller.tenant.clone(),
    };
    let inserted = state.store.insert_sweep(sweep, points, state.config.queue_capacity as u64).await;
    state.health.record(&inserted);
    let row = match inserted? {
        SweepInserted::New(row) => row,
        SweepInserted::TooMany => return Err(AppError::QueueFull { retry_after_s: RETRY_AFTER_S }),
    };
    tracing::info!(sweep_id = %id, points = plan.len(), "sweep accepted");
    let mut resp = json_response(StatusCode::ACCEPTED, &record(&state, &row, true).await?);
    let loc = format!("/v1/sweeps/{id}");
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

/// Wait until the sweep's progress or state changes, or `timeout` passes.
async fn wait_sweep(state: &AppState, row: SweepRow, timeout: Duration) -> Result<SweepRow, AppError> {
    let mut notices = state.store.notices();
    let deadline = tokio::time::Instant::now() + timeout;
    let initial = (row.state(), row.done());
    let mut row = row;
    while !row.state().is_terminal() && (row.state(), row.done()) == initial && tokio::time::Instant::now() < deadline {
        let id = row.id;
        tokio::select! {
            _ = next_notice(&mut notices, |n| n.wakes_sweep(id)) => {}
            _ = tokio::time::sleep_until(deadline.min(tokio::time::Instant::now() + WAIT_POLL)) => {}
            _ = state.shutdown.cancelled() => break,
        }
        row = state.store.get_sweep(row.id).await?.ok_or_else(|| AppError::NotFound(format!("no sweep `{}`", row.id)))?;
    }
    Ok(row)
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
    caller: Caller,
    Path(id): Path<String>,
    headers: HeaderMap,
    query: Result<Query<SweepWaitParams>, QueryRejection>,
) -> Result<Response, AppError> {
    let Query(params) = query.map_err(|e| AppError::BadRequest(e.body_text()))?;
    let mut row = find_sweep(&state, &caller, &id).await?;
    if let Some(ms) = params.wait_ms.filter(|&ms| ms > 0) {
        row = wait_sweep(&state, row, Duration::from_millis(ms.min(MAX_WAIT_MS))).await?;
    }
    if wants_csv(&headers) {
        let (result, _) = collect_points(&state, &row).await?;
        let csv = sweep::to_csv(&result);
        return Ok(([(header::CONTENT_TYPE, "text/csv; charset=utf-8")], csv).into_response());
    }
    Ok(json_response(StatusCode::OK, &record(&state, &row, true).await?))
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
pub async fn cancel_sweep(State(state): State<AppState>, caller: Caller, Path(id): Path<String>) -> Result<Response, AppError> {
    let row = find_sweep(&state, &caller, &id).await?;
    if row.state().is_terminal() {
        return Ok(json_response(StatusCode::OK, &record(&state, &row, true).await?));
    }
    let row = state
        .store
        .cancel_sweep(row.id, state.config.result_ttl)
        .await?
        .ok_or_else(|| AppError::NotFound(format!("no sweep `{id}`")))?;
    for p in state.store.sweep_points(row.id, false).await? {
        if p.state == JobState::Running {
            state.pool.registry().cancel(p.job_id);
        }
    }
    tracing::info!(sweep_id = %row.id, "sweep cancellation requested");
    Ok(json_response(StatusCode::ACCEPTED, &record(&state, &row, true).await?))
}

/// Query of `GET /v1/sweeps`.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct SweepListParams {
    /// Only sweeps in this state (`queued`, `running`, `succeeded`, `failed`, `cancelled`).
    #[param(value_type = Option<JobState>)]
    pub state: Option<String>,
    /// Page size, 1..=100 (default 20).
    #[param(minimum = 1, maximum = 100)]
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
        (status = 400, description = "Bad state, limit or cursor.", body = Problem, content_type = "application/problem+json")
    )
)]
pub async fn list_sweeps(
    State(state): State<AppState>,
    caller: Caller,
    query: Result<Query<SweepListParams>, QueryRejection>,
) -> Result<Response, AppError> {
    let Query(params) = query.map_err(|e| AppError::BadRequest(e.body_text()))?;
    let filter = SweepFilter { state: parse_state_filter(params.state.as_deref())?, tenant: caller.filter() };
    let limit = parse_limit(params.limit)?;
    let page = state.store.list_sweeps(&filter, limit, params.cursor.as_deref().filter(|c| !c.is_empty())).await;
    state.health.record(&page);
    let page = page?;
    let mut sweeps = Vec::with_capacity(page.items.len());
    for row in &page.items {
        sweeps.push(record(&state, row, false).await?);
    }
    Ok(json_response(StatusCode::OK, &SweepList { sweeps, next_cursor: page.next_cursor }))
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
        ("metric" = String, Path, description = "One of `objective_bps_hz`, `avg_secrecy_rate_bps_hz`, \
            `avg_secrecy_capacity_bps_hz`, `min_device_secrecy_rate_bps_hz`, `min_sensing_rate_bps_hz`, `upper_bound_bps_hz`, `iterations`, `solve_ms`.")
    ),
    responses(
        (status = 200, description = "The plot of the finished points.", content_type = "image/svg+xml", body = String),
        (status = 404, description = "Unknown sweep or metric.", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "No point has finished yet.", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "The swept values are neither all numbers nor all booleans, so there is no x axis.", body = Problem,
            content_type = "application/problem+json")
    )
)]
pub async fn sweep_plot(
    State(state): State<AppState>,
    caller: Caller,
    Path((id, file)): Path<(String, String)>,
) -> Result<Response, AppError> {
    let Some(metric) = file.strip_suffix(".svg") else {
        return Err(AppError::NotFound("no such route".into()));
    };
    let row = find_sweep(&state, &caller, &id).await?;
    if !crate::plot::SWEEP_METRICS.contains(&metric) {
        return Err(AppError::NotFound(format!(
            "unknown metric `{metric}`; one of {}",
            crate::plot::SWEEP_METRICS.join(", ")
        )));
    }
    let (result, _) = collect_points(&state, &row).await?;
    if result.points.is_empty() {
        return Err(AppError::Conflict {
            detail: format!("sweep {} has no finished point yet", row.id),
            state: Some(row.state().as_str().to_string()),
        });
    }
    if !crate::plot::plottable_values(&result) {
        return Err(AppError::NotPlottable(format!(
            "parameter `{}` has non-numeric values; only numeric and boolean sweeps can be plotted",
            result.parameter
        )));
    }
    let svg = crate::plot::sweep_svg(&result, metric).map_err(AppError::Internal)?;
    Ok(svg_response(svg))
}
