//! Building the router and running a replica: [`app`] for an [`AppState`], [`spawn`] binds a
//! listener and serves it (tests use `127.0.0.1:0`), [`run_serve`] is `isac-uav serve` and
//! [`run_worker`] is `isac-uav worker`.

use std::net::SocketAddr;
use std::process::ExitCode;
use std::time::Duration;

use axum::extract::DefaultBodyLimit;
use axum::http::{header, HeaderName, HeaderValue, Method, Request};
use axum::routing::{get, post};
use axum::Router;
use tower::ServiceBuilder;
use tower_http::catch_panic::CatchPanicLayer;
use tower_http::cors::{AllowOrigin, CorsLayer};
use tower_http::request_id::{MakeRequestUuid, PropagateRequestIdLayer, SetRequestIdLayer};
use tower_http::trace::{DefaultOnFailure, DefaultOnResponse, TraceLayer};
use utoipa_swagger_ui::SwaggerUi;

use super::config::{Config, Role, ServeArgs, WorkerArgs};
use super::error::AppError;
use super::routes::{jobs as job_routes, ops, sweeps};
use super::state::AppState;
use super::telemetry::{self, LogFormat};
use super::{auth, http, openapi, routes, ui};

/// The routes of a worker-only process: health, readiness and metrics.
pub fn ops_app(state: AppState) -> Router {
    Router::new()
        .route("/healthz", get(ops::healthz))
        .route("/readyz", get(ops::readyz))
        .route("/metrics", get(ops::metrics))
        .fallback(routes::not_found)
        .layer(CatchPanicLayer::custom(panic_response))
        .with_state(state)
}

/// The last line of defence: a handler that panics answers a 500 problem instead of dropping
/// the connection (and the panic is logged).
fn panic_response(panic: Box<dyn std::any::Any + Send + 'static>) -> axum::response::Response {
    let msg = panic
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| panic.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "handler panicked".to_string());
    axum::response::IntoResponse::into_response(AppError::Internal(format!("internal error (a bug): {msg}")))
}

/// The router with every route and middleware.
pub fn app(state: AppState) -> Router {
    let x_request_id = HeaderName::from_static("x-request-id");
    let api = Router::new()
        .route("/v1/jobs", post(job_routes::submit_job).get(job_routes::list_jobs))
        .route("/v1/jobs/{id}", get(job_routes::get_job).delete(job_routes::cancel_job))
        .route("/v1/jobs/{id}/result", get(job_routes::get_result))
        .route("/v1/jobs/{id}/events", get(job_routes::job_events))
        .route("/v1/jobs/{id}/plots/trajectory.svg", get(job_routes::job_trajectory_plot))
        .route("/v1/jobs/{id}/plots/convergence.svg", get(job_routes::job_convergence_plot))
        .route("/v1/jobs/{id}/plots/schedule.svg", get(job_routes::job_schedule_plot))
        .route("/v1/sweeps", post(sweeps::submit_sweep).get(sweeps::list_sweeps))
        .route("/v1/sweeps/{id}", get(sweeps::get_sweep).delete(sweeps::cancel_sweep))
        .route("/v1/sweeps/{id}/plots/{file}", get(sweeps::sweep_plot))
        .route("/v1/solve", post(job_routes::solve_sync))
        .route("/v1/scenarios/validate", post(job_routes::validate_scenario))
        .route("/v1/scenarios/preset", get(job_routes::preset))
        .route("/healthz", get(ops::healthz))
        .route("/readyz", get(ops::readyz))
        .route("/metrics", get(ops::metrics))
        .merge(SwaggerUi::new("/docs").external_url_unchecked("/openapi.json", openapi::document()))
        .merge(ui::router())
        .fallback(routes::not_found)
        .method_not_allowed_fallback(routes::method_not_allowed)
        .layer(axum::middleware::from_fn_with_state(state.clone(), auth::require_key))
        .layer(axum::middleware::from_fn_with_state(state.metrics.clone(), telemetry::track_http))
        .layer(DefaultBodyLimit::max(state.config.max_body_bytes))
        .layer(CatchPanicLayer::custom(panic_response));
    let api = if state.config.trust_forwarded_for {
        api.layer(axum::Extension(routes::TrustForwardedFor))
    } else {
        api
    };

    let api = match cors_layer(&state.config.cors_origins) {
        Some(cors) => api.layer(cors),
        None => api,
    };

    let rid = x_request_id.clone();
    api.layer(
        ServiceBuilder::new()
            .layer(SetRequestIdLayer::new(x_request_id.clone(), MakeRequestUuid))
            .layer(
                TraceLayer::new_for_http()
                    .make_span_with(move |req: &Request<_>| {
                        let request_id = req.headers().get(&rid).and_then(|v| v.to_str().ok()).unwrap_or("-");
                        tracing::info_span!(
                            "request",
                            method = %req.method(),
                            uri = %req.uri(),
                            request_id = %request_id,
                        )
                    })
                    .on_response(DefaultOnResponse::new().level(tracing::Level::INFO))
                    // A 503 (queue full, store down) is expected back-pressure, not an error; real
                    // 500s are logged at ERROR where they are made (`AppError::into_response`).
                    .on_failure(DefaultOnFailure::new().level(tracing::Level::WARN)),
            )
            .layer(PropagateRequestIdLayer::new(x_request_id)),
    )
    .with_state(state)
}

fn cors_layer(origins: &[String]) -> Option<CorsLayer> {
    let values: Vec<HeaderValue> = origins
        .iter()
        .filter_map(|o| match HeaderValue::from_str(o.trim()) {
            Ok(v) => Some(v),
            Err(_) => {
                tracing::warn!(origin = %o, "ignoring invalid CORS origin");
                None
            }
        })
        .collect();
    if values.is_empty() {
        return None;
    }
    Some(
        CorsLayer::new()
            .allow_origin(AllowOrigin::list(values))
            .allow_methods([Method::GET, Method::POST, Method::DELETE, Method::OPTIONS])
            .allow_headers([
                header::CONTENT_TYPE,
                header::ACCEPT,
                header::AUTHORIZATION,
                HeaderName::from_static("idempotency-key"),
                HeaderName::from_static("last-event-id"),
                HeaderName::from_static("x-request-id"),
            ])
            .expose_headers([
                header::LOCATION,
                header::RETRY_AFTER,
                header::WWW_AUTHENTICATE,
                HeaderName::from_static("x-request-id"),
            ])
            .max_age(Duration::from_secs(3600)),
    )
}

/// A running server (see [`spawn`]).
pub struct Server {
    /// The bound address (the real port when `addr` was `:0`).
    pub addr: SocketAddr,
    pub state: AppState,
    task: Option<tokio::task::JoinHandle<()>>,
}

impl Server {
    /// `http://addr`.
    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }

    /// Begin a graceful shutdown without waiting for it.
    pub fn trigger_shutdown(&self) {
        self.state.shutdown.cancel();
    }

    /// Graceful shutdown: stop accepting connections and claiming jobs, let running jobs finish
    /// within the grace period, then give them back to the queue; returns when the server,
    /// the workers and every background task are done.
    pub async fn shutdown(mut self) {
        self.trigger_shutdown();
        if let Some(task) = self.task.take() {
            let _ = task.await;
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        // Dropped without `shutdown` (e.g. at the end of a test): stop at once so no solver
        // thread outlives its server for long; running jobs go back to the queue.
        if self.task.is_some() {
            self.state.shutdown.cancel();
            self.state.pool.abort();
        }
    }
}

/// Which routes a process serves.
fn router_for(state: &AppState) -> Router {
    match state.config.role {
        Role::Worker => ops_app(state.clone()),
        _ => app(state.clone()),
    }
}

/// Bind `config.addr` and serve on it in a background task (zero2prod style).
pub async fn spawn(config: Config) -> std::io::Result<Server> {
    let listener = tokio::net::TcpListener::bind(&config.addr).await?;
    let addr = listener.local_addr()?;
    let grace = Duration::from_secs_f64(config.shutdown_grace_s);
    let state = AppState::open(config).await.map_err(std::io::Error::other)?;
    let router = router_for(&state);
    let st = state.clone();
    let task = tokio::spawn(async move {
        let stop = st.shutdown.clone();
        let limits = http::ConnectionLimits {
            header_read_timeout: st.config.header_timeout,
            idle_timeout: st.config.idle_timeout,
            max_connections: st.config.max_connections,
            body_timeout: st.config.body_timeout,
            min_body_rate: st.config.min_body_rate,
            max_client_connections: st.config.max_client_connections,
            trust_forwarded_for: st.config.trust_forwarded_for,
        };
        let shutdown = async move {
            stop.cancelled().await;
            tracing::info!("no longer accepting connections");
        };
        let http = http::serve(listener, router, limits, shutdown, grace);
        let pool = st.pool.clone();
        let stop = st.shutdown.clone();
        let workers = async move {
            stop.cancelled().await;
            let _ = tokio::task::spawn_blocking(move || pool.shutdown(grace)).await;
            tracing::info!("workers stopped");
        };
        let (served, ()) = tokio::join!(http, workers);
        if let Err(e) = served {
            tracing::error!(error = %e, "server error");
        }
        st.tasks.close();
        st.tasks.wait().await;
    });
    Ok(Server { addr, state, task: Some(task) })
}

async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => tracing::info!("SIGINT received"),
        _ = term => tracing::info!("SIGTERM received"),
    }
}

/// Run the server until SIGINT/SIGTERM.
pub fn run_serve(args: ServeArgs) -> ExitCode {
    run(Config::from(&args), args.log_format)
}

/// Run workers only (no job API) until SIGINT/SIGTERM.
pub fn run_worker(args: WorkerArgs) -> ExitCode {
    let mut config = Config::from(&args.serve);
    config.role = Role::Worker;
    config.addr = args.health_addr.clone();
    run(config, args.serve.log_format)
}

fn run(config: Config, log_format: LogFormat) -> ExitCode {
    telemetry::init_tracing(log_format);
    for o in &config.cors_origins {
        if HeaderValue::from_str(o).is_err() {
            eprintln!("error: invalid --cors-origin `{o}`");
            return ExitCode::from(2);
        }
    }
    if let Some(path) = &config.api_keys_file {
        match auth::load_keys_file(path) {
            Ok(0) => {
                eprintln!("error: keys file `{}` holds no key (lines `name: hash`; see `isac-uav hash-key`)", path.display());
                return ExitCode::from(2);
            }
            Ok(n) => tracing::info!(keys = n, "keys file read"),
            Err(e) => {
                eprintln!("error: {e}");
                return ExitCode::from(2);
            }
        }
    }
    let runtime = match tokio::runtime::Builder::new_multi_thread().enable_all().thread_name("isac-io").build() {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("error: cannot start the async runtime: {e}");
            return ExitCode::from(1);
        }
    };
    runtime.block_on(async move {
        let workers = config.worker_threads();
        let queue = config.queue_capacity;
        let role = config.role;
        let store = match &config.database_url {
            Some(_) => "postgres".to_string(),
            None => format!("sqlite:{}", config.data_dir),
        };
        let server = match spawn(config).await {
            Ok(s) => s,
            Err(e) => {
                tracing::error!(error = %e, "cannot start");
                eprintln!("error: cannot start the server: {e}");
                return ExitCode::from(1);
            }
        };
        tracing::info!(addr = %server.addr, role = role.as_str(), workers, queue_capacity = queue, store = %store, "isac-uav listening");
        // One machine-readable line on stdout (logs go to stderr): `listening on ADDR`.
        {
            use std::io::Write as _;
            let mut out = std::io::stdout().lock();
            let _ = writeln!(out, "listening on {}", server.addr);
            let _ = out.flush();
        }
        shutdown_signal().await;
        tracing::info!("shutting down gracefully");
        server.shutdown().await;
        tracing::info!("bye");
        ExitCode::SUCCESS
    })
}


