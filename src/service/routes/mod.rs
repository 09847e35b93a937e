//! HTTP handlers, in [`jobs`], [`sweeps`] and [`ops`], and what they share: body and header
//! extractors, lookups and the waits on notices. Every handler carries `#[utoipa::path]`;
//! every rejection is problem+json.

pub mod jobs;
pub mod ops;
pub mod sweeps;

use std::convert::Infallible;
use std::net::SocketAddr;
use std::time::Duration;

use axum::body::Bytes;
use axum::extract::rejection::{BytesRejection, FailedToBufferBody};
use axum::extract::{ConnectInfo, FromRequest, FromRequestParts, Request};
use axum::http::request::Parts;
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Serialize;
use uuid::Uuid;

use crate::model::{self, Scenario};

use super::auth::Caller;
use super::error::AppError;
use super::jobs::{JobRecord, JobState};
use super::repo::{Inserted, JobFull, JobMeta, NewJob, Notice};
use super::state::AppState;

/// Longest `wait_ms` honoured by the long-poll, ms.
pub const MAX_WAIT_MS: u64 = 30_000;
/// Default and largest page size of `GET /v1/jobs`.
pub const DEFAULT_LIMIT: usize = 20;
pub const MAX_LIMIT: usize = 100;
/// `Retry-After` sent with a 503 when the queue is full, seconds.
pub const RETRY_AFTER_S: u64 = 1;
/// Waiters (long-poll, SSE, `/v1/solve`) look at the store at least this often anyway. Lost
/// notices are announced ([`Notice::Resync`] after a LISTEN reconnect wakes every waiter at
/// once); this only bounds what an unannounced loss could cost.
pub const WAIT_POLL: Duration = Duration::from_secs(1);

/// A scenario body: content type checked, size limited, JSON parsed and validated.
/// Every rejection is an [`AppError`], so it answers problem+json.
pub struct ScenarioBody {
    pub scenario: Scenario,
}

/// The JSON value of a request body (scenarios and sweeps): content type checked, size limited
/// (413), parsed (400); not yet validated.
pub(crate) async fn json_body(req: Request, state: &AppState) -> Result<serde_json::Value, AppError> {
    is_json_content_type(req.headers())?;
    let bytes = Bytes::from_request(req, state).await.map_err(|e| match e {
        BytesRejection::FailedToBufferBody(FailedToBufferBody::LengthLimitError(_)) => {
            AppError::PayloadTooLarge(state.config.max_body_bytes)
        }
        other => match super::http::is_body_too_slow(&other) {
            // The connection layer's deadline or minimum rate: 408, and the connection closes.
            Some(detail) => AppError::RequestTimeout(detail),
            None => AppError::BadRequest(format!("could not read the body: {other}")),
        },
    })?;
    serde_json::from_slice(&bytes).map_err(|e| AppError::BadRequest(format!("malformed JSON: {e}")))
}

fn is_json_content_type(headers: &HeaderMap) -> Result<(), AppError> {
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
        let value = json_body(req, state).await?;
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

fn no_job(id: &str) -> AppError {
    AppError::NotFound(format!("no job `{id}`"))
}

/// The full stored job, or 404 (also for another tenant's job: ids leak nothing).
pub(crate) async fn find_job(state: &AppState, caller: &Caller, id: &str) -> Result<JobFull, AppError> {
    let uuid = parse_job_id(id)?;
    let found = state.store.get(uuid).await;
    state.health.record(&found);
    found?.filter(|j| caller.sees(&j.meta.tenant)).ok_or_else(|| no_job(id))
}

/// The stored job without scenario and result, or 404 (also for another tenant's job).
async fn find_meta(state: &AppState, caller: &Caller, id: &str) -> Result<JobMeta, AppError> {
    let uuid = parse_job_id(id)?;
    let found = state.store.get_meta(uuid).await;
    state.health.record(&found);
    found?.filter(|m| caller.sees(&m.tenant)).ok_or_else(|| no_job(id))
}

fn json_response<T: Serialize>(status: StatusCode, body: &T) -> Response {
    (status, Json(body)).into_response()
}

fn record_response(status: StatusCode, job: &JobFull) -> Result<Response, AppError> {
    let mut resp = json_response(status, &JobRecord::from_full(job)?);
    let loc = format!("/v1/jobs/{}", job.meta.id);
    resp.headers_mut().insert(header::LOCATION, HeaderValue::from_str(&loc).expect("ascii location"));
    Ok(resp)
}

/// Who is submitting, for the per-client share of the queue: the peer's IP address, or with
/// `--trust-forwarded-for` the first address of `X-Forwarded-For` (behind a proxy every peer is
/// the proxy).
#[derive(Debug, Clone)]
pub struct ClientId(pub Option<String>);

impl<S: Send + Sync> FromRequestParts<S> for ClientId {
    type Rejection = Infallible;

    async fn from_request_parts(parts: &mut Parts, _state: &S) -> Result<Self, Self::Rejection> {
        let trust = parts.extensions.get::<TrustForwardedFor>().is_some();
        if trust {
            if let Some(first) = parts
                .headers
                .get("x-forwarded-for")
                .and_then(|v| v.to_str().ok())
                .and_then(|v| v.split(',').next())
                .map(str::trim)
                .filter(|v| !v.is_empty())
            {
                return Ok(ClientId(Some(first.to_string())));
            }
        }
        Ok(ClientId(parts.extensions.get::<ConnectInfo<SocketAddr>>().map(|c| c.0.ip().to_string())))
    }
}

/// Marker extension: the server was told to trust `X-Forwarded-For`.
#[derive(Debug, Clone, Copy)]
pub struct TrustForwardedFor;

fn idempotency_key(headers: &HeaderMap) -> Result<Option<String>, AppError> {
    match headers.get("idempotency-key") {
        None => Ok(None),
        Some(v) => {
            let k = v.to_str().map_err(|_| AppError::BadRequest("Idempotency-Key must be ASCII".into()))?.trim();
            if k.is_empty() || k.len() > 255 {
                return Err(AppError::BadRequest("Idempotency-Key must be 1..=255 characters".into()));
            }
            Ok(Some(k.to_string()))
        }
    }
}

/// Store a job: 503 when shutting down, the queue is full or the store cannot write; 429 when
/// the client holds its share.
async fn admit(state: &AppState, job: NewJob) -> Result<Inserted, AppError> {
    if state.shutdown.is_cancelled() {
        return Err(AppError::Unavailable("the service is shutting down".into()));
    }
    let inserted = state.store.insert(job, state.admission()).await;
    state.health.record(&inserted);
    match inserted.map_err(|e| {
        tracing::warn!(error = %e, "cannot store job");
        AppError::from(e)
    })? {
        Inserted::QueueFull => Err(AppError::QueueFull { retry_after_s: RETRY_AFTER_S }),
        Inserted::ClientShareFull { share } => Err(AppError::ClientShareFull { share, retry_after_s: RETRY_AFTER_S }),
        other => Ok(other),
    }
}

/// Resolves at the next notice that `hit` accepts, or when notices were dropped (the receiver
/// lagged: the caller must look at the store again); never once the channel is closed.
pub(crate) async fn next_notice(rx: &mut tokio::sync::broadcast::Receiver<Notice>, hit: impl Fn(&Notice) -> bool) {
    use tokio::sync::broadcast::error::RecvError;
    loop {
        match rx.recv().await {
            Ok(n) if hit(&n) => return,
            Ok(_) => continue,
            Err(RecvError::Lagged(_)) => return,
            Err(RecvError::Closed) => std::future::pending::<()>().await,
        }
    }
}

/// Wait until `id`'s state satisfies `done` or `timeout` passes (or the server shuts down);
/// returns the last row seen. Notices of every replica wake it; a slow poll covers lost ones.
pub(crate) async fn wait_for(
    state: &AppState,
    id: Uuid,
    timeout: Duration,
    done: impl Fn(&JobMeta) -> bool,
) -> Result<Option<JobMeta>, AppError> {
    let mut notices = state.store.notices();
    let deadline = tokio::time::Instant::now() + timeout;
    loop {
        let meta = state.store.get_meta(id).await?;
        match &meta {
            None => return Ok(None),
            Some(m) if done(m) => return Ok(meta),
            _ => {}
        }
        if tokio::time::Instant::now() >= deadline {
            return Ok(meta);
        }
        tokio::select! {
            _ = next_notice(&mut notices, |n| n.wakes_job(id)) => {}
            _ = tokio::time::sleep_until(deadline.min(tokio::time::Instant::now() + WAIT_POLL)) => {}
            _ = state.shutdown.cancelled() => return Ok(meta),
        }
    }
}

/// `?state=`: empty or absent is no filter; anything but a state name is a 400 (the same rule
/// for jobs and sweeps).
pub(crate) fn parse_state_filter(text: Option<&str>) -> Result<Option<JobState>, AppError> {
    match text.map(str::trim).filter(|s| !s.is_empty()) {
        None => Ok(None),
        Some(s) => JobState::parse(s).map(Some).ok_or_else(|| {
            AppError::BadRequest(format!(
                "unknown state `{s}`; one of {}",
                JobState::ALL.iter().map(|s| s.as_str()).collect::<Vec<_>>().join(", ")
            ))
        }),
    }
}

/// `?limit=`: 1..=100, default 20.
pub(crate) fn parse_limit(limit: Option<usize>) -> Result<usize, AppError> {
    let limit = limit.unwrap_or(DEFAULT_LIMIT);
    if !(1..=MAX_LIMIT).contains(&limit) {
        return Err(AppError::BadRequest(format!("limit must be 1..={MAX_LIMIT}, got {limit}")));
    }
    Ok(limit)
}

fn svg_response(svg: String) -> Response {
    ([(header::CONTENT_TYPE, "image/svg+xml")], svg).into_response()
}

pub async fn not_found() -> AppError {
    AppError::NotFound("no such route".into())
}

pub async fn method_not_allowed() -> AppError {
    AppError::MethodNotAllowed
}

