//! RFC 9457 problem details: every error the service answers is `application/problem+json`.

use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use utoipa::ToSchema;

use crate::model::{FieldError, ScenarioError};

/// Base of the `type` URIs of the problems this service emits.
pub const PROBLEM_BASE: &str = "https://isac-uav.dev/problems/";

/// An RFC 9457 problem document.
#[derive(Debug, Clone, Serialize, ToSchema)]
#[schema(example = json!({
    "type": "https://isac-uav.dev/problems/invalid-scenario",
    "title": "Invalid scenario",
    "status": 422,
    "detail": "the scenario has 1 invalid field",
    "errors": [{"path": "uav.tx_antennas", "message": "must be 1..=256, got 0"}]
}))]
pub struct Problem {
    /// URI identifying the problem type.
    #[serde(rename = "type")]
    pub type_: String,
    /// Short, human-readable summary of the problem type.
    pub title: String,
    /// HTTP status code.
    pub status: u16,
    /// Explanation specific to this occurrence.
    pub detail: String,
    /// Every invalid field with its JSON path (422 only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub errors: Option<Vec<FieldError>>,
    /// Current state of the job or sweep (409 on a result or plot that does not exist yet).
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<super::jobs::JobState>)]
    pub state: Option<String>,
}

/// Every way a request can fail.
#[derive(Debug, Clone)]
pub enum AppError {
    /// 400: body is not JSON, or a query parameter is malformed.
    BadRequest(String),
    /// 401: `--api-key` is set and the request has no or a wrong bearer key.
    Unauthorized(String),
    /// 404: unknown job or route (or another tenant's job or sweep).
    NotFound(String),
    /// 408: the request body came too slowly (`--body-timeout-s`, `--min-body-rate`); the
    /// connection is closed.
    RequestTimeout(String),
    /// 405.
    MethodNotAllowed,
    /// 409: the job exists but is not in a state that allows the request.
    Conflict { detail: String, state: Option<String> },
    /// 413: body larger than `--max-body-bytes`.
    PayloadTooLarge(usize),
    /// 415: not `application/json`.
    UnsupportedMediaType(String),
    /// 422: the JSON is not a valid scenario.
    InvalidScenario(Vec<FieldError>),
    /// 422: an `Idempotency-Key` reused with a different body.
    IdempotencyMismatch(String),
    /// 422: the sweep request is invalid (every problem with its path).
    InvalidSweep(Vec<FieldError>),
    /// 422: a sweep whose values are not numbers cannot be plotted.
    NotPlottable(String),
    /// 503: job queue full; retry after the given seconds.
    QueueFull { retry_after_s: u64 },
    /// 503: shutting down.
    Unavailable(String),
    /// 429: this client holds its share of the queue (`--client-queue-share`); retry later.
    ClientShareFull { share: u64, retry_after_s: u64 },
    /// 503: the job store cannot write or be reached right now (disk full, database down).
    StoreUnavailable(String),
    /// 500: the job store's data is damaged; the detail names the store.
    StoreIntegrity(String),
    /// 504: `/v1/solve` did not finish within the sync timeout.
    Timeout(String),
    /// 500: a bug (never for bad input).
    Internal(String),
}

impl From<ScenarioError> for AppError {
    fn from(e: ScenarioError) -> Self {
        match e {
            ScenarioError::Malformed(m) => AppError::BadRequest(format!("malformed JSON: {m}")),
            ScenarioError::Invalid(errors) => AppError::InvalidScenario(errors),
        }
    }
}

impl AppError {
    pub fn status(&self) -> StatusCode {
        match self {
            AppError::BadRequest(_) => StatusCode::BAD_REQUEST,
            AppError::Unauthorized(_) => StatusCode::UNAUTHORIZED,
            AppError::NotFound(_) => StatusCode::NOT_FOUND,
            AppError::RequestTimeout(_) => StatusCode::REQUEST_TIMEOUT,
            AppError::MethodNotAllowed => StatusCode::METHOD_NOT_ALLOWED,
            AppError::Conflict { .. } => StatusCode::CONFLICT,
            AppError::PayloadTooLarge(_) => StatusCode::PAYLOAD_TOO_LARGE,
            AppError::UnsupportedMediaType(_) => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            AppError::InvalidScenario(_)
            | AppError::IdempotencyMismatch(_)
            | AppError::InvalidSweep(_)
            | AppError::NotPlottable(_) => StatusCode::UNPROCESSABLE_ENTITY,
            AppError::QueueFull { .. } | AppError::Unavailable(_) | AppError::StoreUnavailable(_) => {
                StatusCode::SERVICE_UNAVAILABLE
            }
            AppError::ClientShareFull { .. } => StatusCode::TOO_MANY_REQUESTS,
            AppError::StoreIntegrity(_) => StatusCode::INTERNAL_SERVER_ERROR,
            AppError::Timeout(_) => StatusCode::GATEWAY_TIMEOUT,
            AppError::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    pub fn problem(&self) -> Problem {
        let (slug, title, detail, errors, state) = match self {
            AppError::BadRequest(d) => ("bad-request", "Bad request", d.clone(), None, None),
            AppError::Unauthorized(d) => ("unauthorized", "Unauthorized", d.clone(), None, None),
            AppError::NotFound(d) => ("not-found", "Not found", d.clone(), None, None),
            AppError::RequestTimeout(d) => ("request-timeout", "Request body too slow", d.clone(), None, None),
            AppError::MethodNotAllowed => {
                ("method-not-allowed", "Method not allowed", "method not allowed on this route".into(), None, None)
            }
            AppError::Conflict { detail, state } => ("conflict", "Conflict", detail.clone(), None, state.clone()),
            AppError::PayloadTooLarge(max) => (
                "payload-too-large",
                "Payload too large",
                format!("request body exceeds the limit of {max} bytes"),
                None,
                None,
            ),
            AppError::UnsupportedMediaType(d) => ("unsupported-media-type", "Unsupported media type", d.clone(), None, None),
            AppError::InvalidScenario(errors) => (
                "invalid-scenario",
                "Invalid scenario",
                format!(
                    "the scenario has {} invalid field{}",
                    errors.len(),
                    if errors.len() == 1 { "" } else { "s" }
                ),
                Some(errors.clone()),
                None,
            ),
            AppError::InvalidSweep(errors) => (
                "invalid-sweep",
                "Invalid sweep",
                format!("the sweep has {} problem{}", errors.len(), if errors.len() == 1 { "" } else { "s" }),
                Some(errors.clone()),
                None,
            ),
            AppError::NotPlottable(d) => ("not-plottable", "Sweep cannot be plotted", d.clone(), None, None),
            AppError::IdempotencyMismatch(d) => {
                ("idempotency-key-reused", "Idempotency key reused with a different body", d.clone(), None, None)
            }
            AppError::QueueFull { .. } => (
                "queue-full",
                "Job queue full",
                "the job queue is full; retry later".into(),
                None,
                None,
            ),
            AppError::Unavailable(d) => ("unavailable", "Service unavailable", d.clone(), None, None),
            AppError::ClientShareFull { share, .. } => (
                "client-share-full",
                "Too many queued jobs from this client",
                format!("this client already has {share} jobs queued, its share of the queue (--client-queue-share); retry later"),
                None,
                None,
            ),
            AppError::StoreUnavailable(d) => ("store-unavailable", "Job store unavailable", d.clone(), None, None),
            AppError::StoreIntegrity(d) => ("store-integrity", "Job store integrity error", d.clone(), None, None),
            AppError::Timeout(d) => ("timeout", "Solve timed out", d.clone(), None, None),
            AppError::Internal(d) => ("internal", "Internal error", d.clone(), None, None),
        };
        Problem {
            type_: format!("{PROBLEM_BASE}{slug}"),
            title: title.to_string(),
            status: self.status().as_u16(),
            detail,
            errors,
            state,
        }
    }
}

impl From<super::repo::StoreError> for AppError {
    fn from(e: super::repo::StoreError) -> Self {
        use super::repo::StoreError as E;
        match e {
            E::Unavailable { .. } => AppError::StoreUnavailable(format!("{e}; retry later")),
            E::Corrupt { .. } => AppError::StoreIntegrity(e.to_string()),
            E::BadCursor(_) => AppError::BadRequest(e.to_string()),
            E::Locked(_) => AppError::Internal(e.to_string()),
        }
    }
}

impl std::fmt::Display for AppError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}", self.problem().detail)
    }
}

impl IntoResponse for AppError {
    fn into_response(self) -> Response {
        let status = self.status();
        let problem = self.problem();
        if status.is_server_error() && status != StatusCode::SERVICE_UNAVAILABLE {
            tracing::error!(status = status.as_u16(), detail = %problem.detail, "request failed");
        }
        let body = serde_json::to_vec(&problem).expect("problem serialises");
        let mut resp = (status, body).into_response();
        let headers = resp.headers_mut();
        headers.insert(header::CONTENT_TYPE, HeaderValue::from_static("application/problem+json"));
        match &self {
            AppError::QueueFull { retry_after_s } | AppError::ClientShareFull { retry_after_s, .. } => {
                headers.insert(header::RETRY_AFTER, HeaderValue::from(*retry_after_s));
            }
            AppError::StoreUnavailable(_) => {
                headers.insert(header::RETRY_AFTER, HeaderValue::from(1u64));
            }
            _ => {}
        }
        if let AppError::RequestTimeout(_) = self {
            headers.insert(header::CONNECTION, HeaderValue::from_static("close"));
        }
        if let AppError::Unauthorized(_) = self {
            headers.insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer realm=\"isac-uav\""));
        }
        resp
    }
}
