//! Optional bearer-key authentication (`--api-key`).
//!
//! With a key configured, `/v1/*` (and `/metrics` with `--metrics-require-key`) need
//! `Authorization: Bearer <key>`; `/healthz`, `/readyz`, `/openapi.json` and `/docs` stay open.
//! A missing or wrong key is a 401 problem with `WWW-Authenticate: Bearer`. CORS preflights are
//! answered by the CORS layer, outside this one.

use axum::extract::{Request, State};
use axum::http::header;
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use subtle::ConstantTimeEq;

use super::error::AppError;
use super::state::AppState;

/// Whether `path` needs the key under this configuration.
pub fn is_protected(path: &str, metrics_require_key: bool) -> bool {
    path == "/v1" || path.starts_with("/v1/") || (metrics_require_key && path == "/metrics")
}

/// Constant-time comparison: the work depends only on the configured key's length, never on
/// the content of the presented one or where it differs.
pub fn key_matches(expected: &[u8], presented: &[u8]) -> bool {
    let mut equal = (expected.len() as u64).ct_eq(&(presented.len() as u64));
    for (i, e) in expected.iter().enumerate() {
        let p = presented.get(i).copied().unwrap_or(0);
        equal &= e.ct_eq(&p);
    }
    bool::from(equal)
}

/// The token of `Authorization: Bearer <token>`, if the request has one.
pub fn bearer_token(headers: &axum::http::HeaderMap) -> Option<&str> {
    let value = headers.get(header::AUTHORIZATION)?.to_str().ok()?.trim();
    let (scheme, token) = value.split_once(' ')?;
    scheme.eq_ignore_ascii_case("bearer").then(|| token.trim())
}

/// Middleware enforcing the key.
pub async fn require_key(State(state): State<AppState>, req: Request, next: Next) -> Response {
    let Some(key) = state.config.api_key.as_deref() else {
        return next.run(req).await;
    };
    if !is_protected(req.uri().path(), state.config.metrics_require_key) {
        return next.run(req).await;
    }
    match bearer_token(req.headers()) {
        Some(token) if key_matches(key.as_bytes(), token.as_bytes()) => next.run(req).await,
        Some(_) => AppError::Unauthorized("invalid API key".into()).into_response(),
        None => AppError::Unauthorized("missing `Authorization: Bearer <key>`".into()).into_response(),
    }
}
