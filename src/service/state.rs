//! What the handlers and the background tasks share ([`AppState`]), and the background tasks
//! of a replica: notices, reaper, retention, readiness probe.

use std::sync::Arc;
use std::time::Duration;

use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;
use uuid::Uuid;

use super::auth::Auth;
use super::config::Config;
use super::jobs::{self, WorkerPool};
use super::repo::{self, Store, StoreError};
use super::telemetry::Metrics;

/// Everything the handlers share.
#[derive(Clone)]
pub struct AppState {
    pub config: Arc<Config>,
    /// The job store (the lifecycle over this replica's database).
    pub store: Store,
    pub pool: Arc<WorkerPool>,
    pub metrics: Arc<Metrics>,
    pub health: Arc<jobs::StoreHealth>,
    /// The API keys and tenants (`--api-key`, `--api-keys-file`).
    pub auth: Arc<Auth>,
    /// Background tasks of this process (event streams, notices, reaper, retention, probe).
    pub tasks: TaskTracker,
    /// Cancelled when the process begins to shut down.
    pub shutdown: CancellationToken,
}

/// How often the readiness probe writes, and how long it may take.
pub const PROBE_INTERVAL: Duration = Duration::from_secs(1);
pub const PROBE_DEADLINE: Duration = Duration::from_millis(800);

/// This replica's name as a lease owner: host, pid and a random suffix (a restarted process
/// never inherits the leases of its predecessor).
fn replica_name() -> String {
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .map(|h| h.trim().to_string())
        .filter(|h| !h.is_empty())
        .unwrap_or_else(|| "host".into());
    let suffix = Uuid::new_v4().simple().to_string();
    format!("{host}-{}-{}", std::process::id(), &suffix[..8])
}

/// Open the store `config` names: PostgreSQL for `database_url`, else SQLite in `data_dir`.
pub async fn open_store(config: &Config) -> Result<Store, StoreError> {
    match &config.database_url {
        Some(url) => repo::postgres::PgDriver::store_with(url, config.store_timeout).await,
        None => {
            let dir = config.data_dir.clone();
            tokio::task::spawn_blocking(move || repo::sqlite::SqliteDriver::store(&dir))
                .await
                .map_err(|e| StoreError::Unavailable { store: "sqlite", detail: e.to_string() })?
        }
    }
}

impl AppState {
    /// Open the store of `config`, recover what a previous process left, start the workers
    /// and the background tasks.
    pub async fn open(config: Config) -> Result<Self, StoreError> {
        let store = open_store(&config).await?;
        Self::with_store(config, store).await
    }

    pub async fn with_store(config: Config, store: Store) -> Result<Self, StoreError> {
        let auth = Arc::new(Auth::new(config.api_key.clone(), config.api_keys_file.clone()).map_err(StoreError::Locked)?);
        // When this process alone runs the store's jobs (SQLite's data-dir lock proves it),
        // whatever is `running` was cut off by a crash and runs again now. PostgreSQL waits
        // for the leases instead.
        if store.exclusive() {
            let reaped = store.reap(config.max_attempts, config.result_ttl, true).await?;
            if !reaped.requeued.is_empty() || !reaped.failed.is_empty() {
                tracing::info!(requeued = reaped.requeued.len(), failed = reaped.failed.len(), "recovered jobs of a previous run");
            }
        }
        let metrics = Arc::new(Metrics::default());
        let health = Arc::new(jobs::StoreHealth::default());
        let pool = WorkerPool::start(
            store.clone(),
            replica_name(),
            jobs::PoolConfig {
                workers: config.worker_threads(),
                lease: config.lease,
                ttl: config.result_ttl,
                max_attempts: config.max_attempts,
                max_time_limit_s: config.max_time_limit_s,
                cores: std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
            },
            health.clone(),
            metrics.clone(),
        );
        let state = AppState {
            config: Arc::new(config),
            store,
            pool,
            metrics,
            health,
            auth,
            tasks: TaskTracker::new(),
            shutdown: CancellationToken::new(),
        };
        state.start_background();
        Ok(state)
    }

    /// The queue bounds of an insert.
    pub fn admission(&self) -> repo::Admission {
        let cap = self.config.queue_capacity.max(1) as u64;
        let share = ((cap as f64) * self.config.client_queue_share).ceil().clamp(1.0, cap as f64) as u64;
        repo::Admission { queue_capacity: cap, per_client: share }
    }

    fn start_background(&self) {
        // Notices of every replica: wake idle workers, and stop jobs cancelled elsewhere.
        let st = self.clone();
        self.tasks.spawn(async move {
            let mut rx = st.store.notices();
            loop {
                tokio::select! {
                    _ = st.shutdown.cancelled() => return,
                    n = rx.recv() => match n {
                        Ok(notice) => st.pool.on_notice(notice),
                        Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => st.pool.wake(),
                        Err(tokio::sync::broadcast::error::RecvError::Closed) => return,
                    },
                }
            }
        });
        // Reaper: jobs of dead replicas go back to the queue once their leases expire.
        let st = self.clone();
        self.tasks.spawn(async move {
            let every = (st.config.lease / 2).max(Duration::from_millis(100));
            loop {
                tokio::select! {
                    _ = st.shutdown.cancelled() => return,
                    _ = tokio::time::sleep(every) => {}
                }
                let r = st.store.reap(st.config.max_attempts, st.config.result_ttl, false).await;
                st.health.record(&r);
                match r {
                    Ok(reaped) => {
                        for id in &reaped.requeued {
                            tracing::warn!(job_id = %id, "lease expired; job queued to run again");
                        }
                        for id in &reaped.failed {
                            tracing::warn!(job_id = %id, "lease expired too often; job failed");
                        }
                    }
                    Err(e) => tracing::debug!(error = %e, "reaper could not run"),
                }
            }
        });
        // Retention: once now, then every interval.
        let st = self.clone();
        self.tasks.spawn(async move {
            loop {
                let r = st
                    .store
                    .retention(repo::Retention { ttl: st.config.result_ttl, max_jobs: st.config.max_stored_jobs as u64 })
                    .await;
                match r {
                    Ok(n) if n > 0 => tracing::info!(deleted = n, "retention"),
                    Ok(_) => {}
                    Err(e) => tracing::warn!(error = %e, "retention failed"),
                }
                tokio::select! {
                    _ = st.shutdown.cancelled() => return,
                    _ = tokio::time::sleep(st.config.sweep_interval) => {}
                }
            }
        });
        // Readiness probe: a tiny write every second, so `/readyz` follows the store's health
        // even when no request writes, and turns ready again by itself once space (or the
        // database) returns. A probe that takes longer than PROBE_DEADLINE fails: a database
        // that drops packets turns `/readyz` 503 within two seconds.
        let st = self.clone();
        self.tasks.spawn(async move {
            let mut every = tokio::time::interval(PROBE_INTERVAL);
            every.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            loop {
                tokio::select! {
                    _ = st.shutdown.cancelled() => return,
                    _ = every.tick() => {}
                }
                let r = match tokio::time::timeout(PROBE_DEADLINE, st.store.probe()).await {
                    Ok(r) => r,
                    Err(_) => Err(StoreError::Unavailable {
                        store: st.store.backend(),
                        detail: format!("the readiness probe got no answer within {} ms", PROBE_DEADLINE.as_millis()),
                    }),
                };
                st.health.record(&r);
            }
        });
        // SIGHUP: read the keys file again (a file that does not parse keeps the keys in force).
        #[cfg(unix)]
        if self.config.api_keys_file.is_some() {
            let st = self.clone();
            self.tasks.spawn(async move {
                let Ok(mut hup) = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::hangup()) else {
                    tracing::warn!("cannot listen for SIGHUP; the keys file is read at start only");
                    return;
                };
                loop {
                    tokio::select! {
                        _ = st.shutdown.cancelled() => return,
                        got = hup.recv() => if got.is_none() { return },
                    }
                    match st.auth.reload() {
                        Ok(n) => tracing::info!(keys = n, tenants = st.auth.tenants().len(), "keys file read again (SIGHUP)"),
                        Err(e) => tracing::error!(error = %e, "keys file not reloaded; the keys in force stay"),
                    }
                }
            });
        }
    }
}

