//! The operations routes: liveness, readiness and metrics.

use axum::extract::State;
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::super::config::Role;
use super::super::jobs::JobState;
use super::super::state::AppState;
use super::super::telemetry::Gauges;
use super::json_response;

/// `status` of the health document.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum HealthStatus {
    /// `/healthz`: the process answers.
    Ok,
    /// `/readyz` 200.
    Ready,
    /// `/readyz` 503; `reason` says why.
    NotReady,
}

/// The job store a replica uses (`store` of the health document): the driver's name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum StoreBackend {
    /// The embedded SQLite database of `--data-dir`.
    Sqlite,
    /// A shared PostgreSQL database (`--database-url`).
    Postgres,
}

/// Health document of `/healthz` and `/readyz`.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct Health {
    /// `ok` (`/healthz`), `ready` or `not_ready` (`/readyz`).
    pub status: HealthStatus,
    /// Why not ready (`not_ready` only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    /// `serve`, `api` (no workers) or `worker` (no API).
    pub role: Role,
    /// This replica's lease-owner name.
    pub replica: String,
    /// `sqlite` or `postgres` (the driver's own name).
    #[schema(value_type = StoreBackend)]
    pub store: String,
    /// Whether the store accepted this replica's last write.
    pub store_writable: bool,
    /// Worker threads alive on this replica.
    pub workers_alive: usize,
    /// Worker threads configured on this replica.
    pub workers: usize,
    /// Jobs running on this replica.
    pub workers_busy: usize,
    /// Jobs waiting, across every replica: on a ready `/readyz` only (null on `/healthz`, which
    /// never reads the store, on a 503, and when the store does not answer within 250 ms).
    pub queue_depth: Option<u64>,
    /// Queue capacity (across every replica).
    pub queue_capacity: usize,
}

/// How long `/readyz` waits for the queue depth before it answers without it.
const DEPTH_DEADLINE: std::time::Duration = std::time::Duration::from_millis(250);

/// The health document; with `read_depth`, the queue depth read from the store (for at most
/// [`DEPTH_DEADLINE`]).
async fn health(state: &AppState, status: HealthStatus, reason: Option<String>, read_depth: bool) -> Health {
    let counts = if read_depth {
        tokio::time::timeout(DEPTH_DEADLINE, state.store.counts()).await.ok().and_then(Result::ok)
    } else {
        None
    };
    Health {
        status,
        reason,
        role: state.config.role,
        replica: state.pool.owner().to_string(),
        store: state.store.backend().to_string(),
        store_writable: state.health.ok(),
        workers_alive: state.pool.alive(),
        workers: state.pool.workers(),
        workers_busy: state.pool.busy(),
        queue_depth: counts.map(|c| c.get(&JobState::Queued).copied().unwrap_or(0)),
        queue_capacity: state.config.queue_capacity,
    }
}

/// Liveness: answered from the process alone, never waiting on the store (a database that
/// drops packets must not make an orchestrator restart a healthy replica).
#[utoipa::path(
    get,
    path = "/healthz",
    tag = "ops",
    responses((status = 200, description = "Alive. Answered from the process alone (`queue_depth` is null here).", body = Health))
)]
pub async fn healthz(State(state): State<AppState>) -> Response {
    json_response(StatusCode::OK, &health(&state, HealthStatus::Ok, None, false).await)
}

/// Why this replica should not get traffic, if it should not.
pub(crate) fn not_ready_reason(state: &AppState) -> Option<String> {
    if state.shutdown.is_cancelled() {
        Some("shutting down".into())
    } else if let Some(e) = state.health.last_error() {
        Some(format!("the job store cannot write: {e}"))
    } else if state.pool.alive() < state.pool.workers() {
        Some(format!("{} of {} workers alive", state.pool.alive(), state.pool.workers()))
    } else {
        None
    }
}

/// Readiness: the store can write, every worker runs, not shutting down.
#[utoipa::path(
    get,
    path = "/readyz",
    tag = "ops",
    responses(
        (status = 200, description = "Ready.", body = Health),
        (status = 503, description = "Not ready (the store cannot write, workers down, or shutting down); `reason` says why.",
            body = Health)
    )
)]
pub async fn readyz(State(state): State<AppState>) -> Response {
    match not_ready_reason(&state) {
        None => json_response(StatusCode::OK, &health(&state, HealthStatus::Ready, None, true).await),
        // Not ready: answered at once, the depth not read (the store may be why).
        Some(why) => json_response(StatusCode::SERVICE_UNAVAILABLE, &health(&state, HealthStatus::NotReady, Some(why), false).await),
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
    let counts = state.store.counts().await;
    state.health.record(&counts);
    let gauges = Gauges {
        counts: counts.ok(),
        queue_capacity: state.config.queue_capacity,
        store_writable: state.health.ok(),
        workers: state.pool.workers(),
        workers_busy: state.pool.busy(),
    };
    let body = state.metrics.render(&gauges);
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4; charset=utf-8")], body).into_response()
}

