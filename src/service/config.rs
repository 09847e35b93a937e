//! Configuration: the flags of `isac-uav serve` and `isac-uav worker` and what they resolve to.

use std::time::Duration;

use super::telemetry::LogFormat;

/// Defaults of the per-job cost limits (the rules they bound are in `limits.rs`).
pub const DEFAULT_MAX_SLOT_ANTENNAS: usize = 256_000;
pub const DEFAULT_MAX_BOUND_WORK: usize = 65_536;
pub const DEFAULT_MAX_ROBUST_WORK: usize = 20_000;
pub const DEFAULT_MAX_TIME_LIMIT_S: f64 = 300.0;

/// Arguments of `isac-uav serve`. Every flag also reads an `ISAC_UAV_*` environment variable.
#[derive(Debug, Clone, clap::Args)]
pub struct ServeArgs {
    /// Address to listen on.
    #[arg(long, env = "ISAC_UAV_ADDR", default_value = "127.0.0.1:8080")]
    pub addr: String,
    /// Solver worker threads [default: number of cores].
    #[arg(long, env = "ISAC_UAV_WORKERS")]
    pub workers: Option<usize>,
    /// Jobs that may wait for a worker; beyond that submissions get 503 + Retry-After.
    #[arg(long, env = "ISAC_UAV_QUEUE_CAPACITY", default_value_t = 64)]
    pub queue_capacity: usize,
    /// Largest accepted request body, bytes.
    #[arg(long, env = "ISAC_UAV_MAX_BODY_BYTES", default_value_t = 4 * 1024 * 1024)]
    pub max_body_bytes: usize,
    /// Allowed CORS origin (repeatable; comma-separated in the env var).
    #[arg(long = "cors-origin", env = "ISAC_UAV_CORS_ORIGINS", value_delimiter = ',')]
    pub cors_origins: Vec<String>,
    /// Log line format.
    #[arg(long, env = "ISAC_UAV_LOG_FORMAT", value_enum, default_value = "text")]
    pub log_format: LogFormat,
    /// Longest wait of `POST /v1/solve`, s; the scenario's `solver.time_limit_s` is clamped to it.
    #[arg(long, env = "ISAC_UAV_SYNC_TIMEOUT_S", default_value_t = 30.0)]
    pub sync_timeout_s: f64,
    /// On SIGINT/SIGTERM, how long running jobs may continue before they are cancelled, s.
    #[arg(long, env = "ISAC_UAV_SHUTDOWN_GRACE_S", default_value_t = 20.0)]
    pub shutdown_grace_s: f64,
    /// Directory of the SQLite job database `isac-uav.sqlite3` (created if missing);
    /// `:memory:` keeps jobs in memory only (lost on exit).
    #[arg(long, env = "ISAC_UAV_DATA_DIR", default_value = "./data")]
    pub data_dir: String,
    /// How long a finished job (and its result and idempotency key) is kept: a number of seconds
    /// or a duration like `90s`, `30m`, `12h`, `7d`, `2w`.
    #[arg(long, env = "ISAC_UAV_RESULT_TTL", default_value = "7d", value_parser = parse_duration)]
    pub result_ttl: Duration,
    /// Most finished jobs kept; beyond that the oldest finished jobs are deleted.
    #[arg(long, env = "ISAC_UAV_MAX_STORED_JOBS", default_value_t = 10_000)]
    pub max_stored_jobs: usize,
    /// Interval of the retention sweep, s (it also runs once at start).
    #[arg(long, env = "ISAC_UAV_SWEEP_INTERVAL_S", default_value_t = 60.0, hide = true)]
    pub sweep_interval_s: f64,
    /// Largest `time.slots × (K·uav.tx_antennas + uav.rx_antennas)` accepted (K devices).
    #[arg(long, env = "ISAC_UAV_MAX_SLOT_ANTENNAS", default_value_t = DEFAULT_MAX_SLOT_ANTENNAS)]
    pub max_slot_antennas: usize,
    /// Largest `K × time.slots × uav.tx_antennas` accepted when `solver.upper_bound` is true
    /// (the bound may grid-search every slot of every device, O(Nt) per point).
    #[arg(long, env = "ISAC_UAV_MAX_BOUND_WORK", default_value_t = DEFAULT_MAX_BOUND_WORK)]
    pub max_bound_work: usize,
    /// Largest `time.slots × (1 + eavesdroppers) × uav.tx_antennas` accepted for a robust
    /// scenario (MODEL.md §9: every disc is searched and exchanged in every slot).
    #[arg(long, env = "ISAC_UAV_MAX_ROBUST_WORK", default_value_t = DEFAULT_MAX_ROBUST_WORK)]
    pub max_robust_work: usize,
    /// Largest `solver.time_limit_s`, s; larger values are clamped to it.
    #[arg(long, env = "ISAC_UAV_MAX_TIME_LIMIT_S", default_value_t = DEFAULT_MAX_TIME_LIMIT_S)]
    pub max_time_limit_s: f64,
    /// Require `Authorization: Bearer <key>` on `/v1/*` (health, docs and OpenAPI stay open);
    /// this key is the tenant `default`.
    #[arg(long, env = "ISAC_UAV_API_KEY", hide_env_values = true)]
    pub api_key: Option<String>,
    /// Tenants: a file of `name: hash` lines (`name: hash admin` for an operator), one API key
    /// each, hashed by `isac-uav hash-key`; read again on SIGHUP.
    #[arg(long, env = "ISAC_UAV_API_KEYS_FILE")]
    pub api_keys_file: Option<std::path::PathBuf>,
    /// With `--api-key`, also require the key on `/metrics`.
    #[arg(long, env = "ISAC_UAV_METRICS_REQUIRE_KEY")]
    pub metrics_require_key: bool,
    /// Keep jobs in PostgreSQL (`postgres://user:pass@host/db`) instead of the SQLite file of
    /// `--data-dir`; any number of replicas may share one database.
    #[arg(long, env = "ISAC_UAV_DATABASE_URL", hide_env_values = true)]
    pub database_url: Option<String>,
    /// Serve the HTTP API only, with no worker threads (other replicas or `isac-uav worker` run
    /// the jobs).
    #[arg(long, env = "ISAC_UAV_API_ONLY")]
    pub api_only: bool,
    /// Lease of a running job, s: its replica renews it every third of this; when a replica dies
    /// its jobs run again elsewhere once their leases expire.
    #[arg(long, env = "ISAC_UAV_LEASE_S", default_value_t = 30.0)]
    pub lease_s: f64,
    /// Starts after which a job whose replica keeps dying ends `failed`.
    #[arg(long, env = "ISAC_UAV_MAX_ATTEMPTS", default_value_t = 3)]
    pub max_attempts: u32,
    /// Largest fraction of `--queue-capacity` that one client (peer address) may hold queued.
    #[arg(long, env = "ISAC_UAV_CLIENT_QUEUE_SHARE", default_value_t = 0.5)]
    pub client_queue_share: f64,
    /// Take the client address for the per-client share from `X-Forwarded-For` (behind a proxy).
    #[arg(long, env = "ISAC_UAV_TRUST_FORWARDED_FOR")]
    pub trust_forwarded_for: bool,
    /// Longest time a client may take to send a request's header, s.
    #[arg(long, env = "ISAC_UAV_HEADER_TIMEOUT_S", default_value_t = 10.0)]
    pub header_timeout_s: f64,
    /// A keep-alive connection with no request in flight is closed after this long, s (the
    /// header timeout also runs between requests, so the shorter of the two applies).
    #[arg(long, env = "ISAC_UAV_IDLE_TIMEOUT_S", default_value_t = 60.0)]
    pub idle_timeout_s: f64,
    /// Most open HTTP connections; further clients wait to be accepted.
    #[arg(long, env = "ISAC_UAV_MAX_CONNECTIONS", default_value_t = 4096)]
    pub max_connections: usize,
    /// Most connections of one client (peer address; with `--trust-forwarded-for`, requests in
    /// flight per `X-Forwarded-For` address); beyond it a 429 and the connection is closed.
    #[arg(long, env = "ISAC_UAV_MAX_CLIENT_CONNECTIONS", default_value_t = 256)]
    pub max_client_connections: usize,
    /// Longest time a client may take to send a request's body, s; then 408 and the
    /// connection is closed.
    #[arg(long, env = "ISAC_UAV_BODY_TIMEOUT_S", default_value_t = 30.0)]
    pub body_timeout_s: f64,
    /// Slowest accepted request body, bytes/s, after a 2 s grace (0: none); then 408.
    #[arg(long, env = "ISAC_UAV_MIN_BODY_RATE", default_value_t = 4096)]
    pub min_body_rate: u64,
    /// Deadline of every call to PostgreSQL, s: taking a connection, the statements, the
    /// COMMIT (and the TCP user timeout); a database that drops packets fails the call then.
    #[arg(long, env = "ISAC_UAV_STORE_TIMEOUT_S", default_value_t = 5.0)]
    pub store_timeout_s: f64,
}

/// What a process does (`role` in `/healthz`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    /// HTTP API and workers (`isac-uav serve`).
    Serve,
    /// HTTP API only (`isac-uav serve --api-only`).
    Api,
    /// Workers only, with health endpoints (`isac-uav worker`).
    Worker,
}

impl Role {
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Serve => "serve",
            Role::Api => "api",
            Role::Worker => "worker",
        }
    }
}

/// Parse `90`, `90s`, `1500ms`, `30m`, `12h`, `7d`, `2w` (a plain number is seconds).
pub fn parse_duration(text: &str) -> Result<Duration, String> {
    let t = text.trim();
    let split = t.find(|c: char| !(c.is_ascii_digit() || c == '.')).unwrap_or(t.len());
    let (num, unit) = t.split_at(split);
    let value: f64 = num.parse().map_err(|_| format!("invalid duration `{text}`"))?;
    let scale = match unit.trim() {
        "" | "s" => 1.0,
        "ms" => 1e-3,
        "m" | "min" => 60.0,
        "h" => 3600.0,
        "d" => 86_400.0,
        "w" => 7.0 * 86_400.0,
        u => return Err(format!("invalid duration unit `{u}` in `{text}` (use ms, s, m, h, d or w)")),
    };
    let secs = value * scale;
    if !secs.is_finite() || !(0.0..=3.2e9).contains(&secs) {
        return Err(format!("duration `{text}` out of range (at most 100 years)"));
    }
    Ok(Duration::from_secs_f64(secs))
}

/// Server configuration (what [`ServeArgs`] resolve to).
#[derive(Debug, Clone)]
pub struct Config {
    pub addr: String,
    pub workers: usize,
    pub queue_capacity: usize,
    pub max_body_bytes: usize,
    pub cors_origins: Vec<String>,
    pub sync_timeout_s: f64,
    pub shutdown_grace_s: f64,
    /// `--data-dir`; `:memory:` (the default here, unlike the CLI's `./data`) for no file.
    pub data_dir: String,
    pub result_ttl: Duration,
    pub max_stored_jobs: usize,
    pub sweep_interval: Duration,
    pub max_slot_antennas: usize,
    pub max_bound_work: usize,
    pub max_robust_work: usize,
    pub max_time_limit_s: f64,
    pub api_key: Option<String>,
    pub api_keys_file: Option<std::path::PathBuf>,
    pub metrics_require_key: bool,
    /// PostgreSQL URL; None for the SQLite store of `data_dir`.
    pub database_url: Option<String>,
    pub role: Role,
    pub lease: Duration,
    pub max_attempts: u32,
    pub client_queue_share: f64,
    pub trust_forwarded_for: bool,
    pub header_timeout: Duration,
    pub idle_timeout: Duration,
    pub max_connections: usize,
    pub max_client_connections: usize,
    pub body_timeout: Duration,
    pub min_body_rate: u64,
    pub store_timeout: Duration,
}

fn default_workers() -> usize {
    std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
}

impl Default for Config {
    fn default() -> Self {
        Config {
            addr: "127.0.0.1:8080".into(),
            workers: default_workers(),
            queue_capacity: 64,
            max_body_bytes: 4 * 1024 * 1024,
            cors_origins: Vec::new(),
            sync_timeout_s: 30.0,
            shutdown_grace_s: 20.0,
            data_dir: ":memory:".into(),
            result_ttl: Duration::from_secs(7 * 86_400),
            max_stored_jobs: 10_000,
            sweep_interval: Duration::from_secs(60),
            max_slot_antennas: DEFAULT_MAX_SLOT_ANTENNAS,
            max_bound_work: DEFAULT_MAX_BOUND_WORK,
            max_robust_work: DEFAULT_MAX_ROBUST_WORK,
            max_time_limit_s: DEFAULT_MAX_TIME_LIMIT_S,
            api_key: None,
            api_keys_file: None,
            metrics_require_key: false,
            database_url: None,
            role: Role::Serve,
            lease: Duration::from_secs(30),
            max_attempts: 3,
            client_queue_share: 0.5,
            trust_forwarded_for: false,
            header_timeout: Duration::from_secs(10),
            idle_timeout: Duration::from_secs(60),
            max_connections: 4096,
            max_client_connections: 256,
            body_timeout: Duration::from_secs(30),
            min_body_rate: 4096,
            store_timeout: Duration::from_secs(5),
        }
    }
}

impl From<&ServeArgs> for Config {
    fn from(a: &ServeArgs) -> Self {
        Config {
            addr: a.addr.clone(),
            workers: a.workers.unwrap_or_else(default_workers).max(1),
            queue_capacity: a.queue_capacity.max(1),
            max_body_bytes: a.max_body_bytes,
            cors_origins: a.cors_origins.iter().filter(|o| !o.is_empty()).cloned().collect(),
            sync_timeout_s: a.sync_timeout_s.max(0.001),
            shutdown_grace_s: a.shutdown_grace_s.max(0.0),
            data_dir: a.data_dir.clone(),
            result_ttl: a.result_ttl,
            max_stored_jobs: a.max_stored_jobs.max(1),
            sweep_interval: Duration::from_secs_f64(a.sweep_interval_s.clamp(0.05, 86_400.0)),
            max_slot_antennas: a.max_slot_antennas,
            max_bound_work: a.max_bound_work,
            max_robust_work: a.max_robust_work,
            max_time_limit_s: if a.max_time_limit_s > 0.0 { a.max_time_limit_s } else { DEFAULT_MAX_TIME_LIMIT_S },
            api_key: a.api_key.clone().filter(|k| !k.is_empty()),
            api_keys_file: a.api_keys_file.clone().filter(|p| !p.as_os_str().is_empty()),
            metrics_require_key: a.metrics_require_key,
            database_url: a.database_url.clone().filter(|u| !u.is_empty()),
            role: if a.api_only { Role::Api } else { Role::Serve },
            lease: Duration::from_secs_f64(a.lease_s.clamp(0.2, 3600.0)),
            max_attempts: a.max_attempts.max(1),
            client_queue_share: if a.client_queue_share.is_finite() { a.client_queue_share.clamp(0.0, 1.0) } else { 0.5 },
            trust_forwarded_for: a.trust_forwarded_for,
            header_timeout: Duration::from_secs_f64(a.header_timeout_s.clamp(0.05, 3600.0)),
            idle_timeout: Duration::from_secs_f64(a.idle_timeout_s.clamp(0.05, 86_400.0)),
            max_connections: a.max_connections.max(1),
            max_client_connections: a.max_client_connections.max(1),
            body_timeout: Duration::from_secs_f64(a.body_timeout_s.clamp(0.05, 86_400.0)),
            min_body_rate: a.min_body_rate,
            store_timeout: Duration::from_secs_f64(a.store_timeout_s.clamp(0.1, 3600.0)),
        }
    }
}

impl Config {
    /// Worker threads this process runs.
    pub fn worker_threads(&self) -> usize {
        match self.role {
            Role::Api => 0,
            _ => self.workers.max(1),
        }
    }
}

/// Arguments of `isac-uav worker`: the store and worker flags of `serve`, and a health port.
#[derive(Debug, Clone, clap::Args)]
pub struct WorkerArgs {
    #[command(flatten)]
    pub serve: ServeArgs,
    /// Address of the health endpoints (`/healthz`, `/readyz`, `/metrics`); no job API.
    #[arg(long, env = "ISAC_UAV_HEALTH_ADDR", default_value = "127.0.0.1:8081")]
    pub health_addr: String,
}

