//! Logging setup and the Prometheus metrics (hand-written text exposition).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;
use std::time::Instant;

use axum::extract::{MatchedPath, Request, State};
use axum::middleware::Next;
use axum::response::Response;

use std::sync::Arc;

use super::repo::JobState;

/// Log line format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum LogFormat {
    Text,
    Json,
}

/// Install the global tracing subscriber (`RUST_LOG` overrides the default `info` filter).
/// Safe to call more than once: later calls are no-ops.
pub fn init_tracing(format: LogFormat) {
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).with_ansi(ansi);
    let _ = match format {
        LogFormat::Text => builder.try_init(),
        LogFormat::Json => builder.json().flatten_event(true).with_current_span(true).with_span_list(true).try_init(),
    };
}

/// Upper bounds of the solve-duration histogram buckets, seconds.
pub const SOLVE_BUCKETS_S: [f64; 12] = [0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0];

/// Counters and histograms shared by the handlers and the workers.
#[derive(Debug)]
pub struct Metrics {
    started: Instant,
    jobs_started: AtomicU64,
    solve_buckets: [AtomicU64; SOLVE_BUCKETS_S.len()],
    solve_count: AtomicU64,
    /// Sum of solve durations in microseconds.
    solve_sum_us: AtomicU64,
    /// (method, route template, status) → count.
    http: Mutex<BTreeMap<(String, String, u16), u64>>,
    /// Authenticated requests per tenant of the keys file (a bounded label: the file's names,
    /// at most [`MAX_TENANT_LABELS`]).
    tenants: Mutex<BTreeMap<String, u64>>,
}

/// Most tenant label values on `/metrics`; further tenants are counted as `other`.
pub const MAX_TENANT_LABELS: usize = 256;

impl Default for Metrics {
    fn default() -> Self {
        Metrics {
            started: Instant::now(),
            jobs_started: AtomicU64::new(0),
            solve_buckets: std::array::from_fn(|_| AtomicU64::new(0)),
            solve_count: AtomicU64::new(0),
            solve_sum_us: AtomicU64::new(0),
            http: Mutex::new(BTreeMap::new()),
            tenants: Mutex::new(BTreeMap::new()),
        }
    }
}

impl Metrics {
    pub fn job_started(&self) {
        self.jobs_started.fetch_add(1, Ordering::Relaxed);
    }

    pub fn observe_solve(&self, seconds: f64) {
        for (i, &le) in SOLVE_BUCKETS_S.iter().enumerate() {
            if seconds <= le {
                self.solve_buckets[i].fetch_add(1, Ordering::Relaxed);
            }
        }
        self.solve_count.fetch_add(1, Ordering::Relaxed);
        self.solve_sum_us.fetch_add((seconds * 1e6) as u64, Ordering::Relaxed);
    }

    /// The solves observed so far and their summed duration, seconds.
    pub fn solves(&self) -> (u64, f64) {
        (self.solve_count.load(Ordering::Relaxed), self.solve_sum_us.load(Ordering::Relaxed) as f64 / 1e6)
    }

    /// One authenticated request of tenant `name` (a name of the keys file).
    pub fn tenant_request(&self, name: &str) {
        let mut tenants = self.tenants.lock().unwrap_or_else(|e| e.into_inner());
        let key = if tenants.contains_key(name) || tenants.len() < MAX_TENANT_LABELS { name } else { "other" };
        *tenants.entry(key.to_string()).or_default() += 1;
    }

    pub fn observe_http(&self, method: &str, route: &str, status: u16) {
        let mut http = self.http.lock().unwrap_or_else(|e| e.into_inner());
        *http.entry((method.to_string(), route.to_string(), status)).or_default() += 1;
    }

    /// Render the Prometheus text exposition format (version 0.0.4).
    pub fn render(&self, g: &Gauges) -> String {
        let mut out = String::new();
        let counts = g.counts.clone().unwrap_or_default();
        out.push_str("# HELP isac_uav_jobs Jobs in the store by state (every replica's).\n# TYPE isac_uav_jobs gauge\n");
        for s in JobState::ALL {
            let _ = writeln!(out, "isac_uav_jobs{{state=\"{}\"}} {}", s.as_str(), counts.get(&s).copied().unwrap_or(0));
        }
        let _ = writeln!(out, "# HELP isac_uav_queue_depth Jobs waiting for a worker.\n# TYPE isac_uav_queue_depth gauge");
        let _ = writeln!(out, "isac_uav_queue_depth {}", counts.get(&JobState::Queued).copied().unwrap_or(0));
        let _ = writeln!(out, "# HELP isac_uav_queue_capacity Capacity of the job queue.\n# TYPE isac_uav_queue_capacity gauge");
        let _ = writeln!(out, "isac_uav_queue_capacity {}", g.queue_capacity);
        let _ = writeln!(out, "# HELP isac_uav_store_writable Whether the job store accepted this replica's last write.\n# TYPE isac_uav_store_writable gauge");
        let _ = writeln!(out, "isac_uav_store_writable {}", u8::from(g.store_writable));
        let _ = writeln!(out, "# HELP isac_uav_workers Worker threads configured.\n# TYPE isac_uav_workers gauge");
        let _ = writeln!(out, "isac_uav_workers {}", g.workers);
        let _ = writeln!(out, "# HELP isac_uav_workers_busy Worker threads running a job.\n# TYPE isac_uav_workers_busy gauge");
        let _ = writeln!(out, "isac_uav_workers_busy {}", g.workers_busy);
        let _ = writeln!(out, "# HELP isac_uav_jobs_started_total Jobs a worker has started.\n# TYPE isac_uav_jobs_started_total counter");
        let _ = writeln!(out, "isac_uav_jobs_started_total {}", self.jobs_started.load(Ordering::Relaxed));

        let _ = writeln!(
            out,
            "# HELP isac_uav_solve_duration_seconds Wall-clock duration of solves.\n# TYPE isac_uav_solve_duration_seconds histogram"
        );
        for (i, le) in SOLVE_BUCKETS_S.iter().enumerate() {
            let _ = writeln!(
                out,
                "isac_uav_solve_duration_seconds_bucket{{le=\"{le}\"}} {}",
                self.solve_buckets[i].load(Ordering::Relaxed)
            );
        }
        let count = self.solve_count.load(Ordering::Relaxed);
        let _ = writeln!(out, "isac_uav_solve_duration_seconds_bucket{{le=\"+Inf\"}} {count}");
        let _ = writeln!(
            out,
            "isac_uav_solve_duration_seconds_sum {}",
            self.solve_sum_us.load(Ordering::Relaxed) as f64 / 1e6
        );
        let _ = writeln!(out, "isac_uav_solve_duration_seconds_count {count}");

        let _ = writeln!(
            out,
            "# HELP isac_uav_http_requests_total HTTP requests by method, route template and status.\n# TYPE isac_uav_http_requests_total counter"
        );
        let http = self.http.lock().unwrap_or_else(|e| e.into_inner()).clone();
        for ((method, route, status), n) in http {
            let _ = writeln!(
                out,
                "isac_uav_http_requests_total{{method=\"{method}\",route=\"{}\",status=\"{status}\"}} {n}",
                escape_label(&route)
            );
        }
        let tenants = self.tenants.lock().unwrap_or_else(|e| e.into_inner()).clone();
        if !tenants.is_empty() {
            let _ = writeln!(
                out,
                "# HELP isac_uav_tenant_requests_total Authenticated API requests by tenant (the names of the keys file).\n# TYPE isac_uav_tenant_requests_total counter"
            );
            for (tenant, n) in tenants {
                let _ = writeln!(out, "isac_uav_tenant_requests_total{{tenant=\"{}\"}} {n}", escape_label(&tenant));
            }
        }
        let _ = writeln!(out, "# HELP isac_uav_uptime_seconds Seconds since the service started.\n# TYPE isac_uav_uptime_seconds gauge");
        let _ = writeln!(out, "isac_uav_uptime_seconds {}", self.started.elapsed().as_secs_f64());
        out
    }
}

fn escape_label(s: &str) -> String {
    s.replace('\\', "\\\\").replace('"', "\\\"").replace('\n', "\\n")
}

/// What the metrics report besides their own counters, as the caller read it.
#[derive(Debug, Clone, Default)]
pub struct Gauges {
    /// Jobs by state in the store (None when it cannot be read).
    pub counts: Option<BTreeMap<JobState, u64>>,
    pub queue_capacity: usize,
    pub store_writable: bool,
    pub workers: usize,
    pub workers_busy: usize,
}

/// Middleware counting requests by route template (`/v1/jobs/{id}`, not the concrete path).
pub async fn track_http(State(metrics): State<Arc<Metrics>>, req: Request, next: Next) -> Response {
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map(|m| m.as_str().to_string())
        .unwrap_or_else(|| "unmatched".to_string());
    let method = req.method().to_string();
    let resp = next.run(req).await;
    metrics.observe_http(&method, &route, resp.status().as_u16());
    resp
}
