//! Bounded load tests of the service and its store (loopback only).
//!
//! ```sh
//! # The store's cost: fill the queue, then time N replicas × W workers draining it.
//! cargo run --release --example loadtest -- [--jobs 400] [--slots 20] [--upper-bound] [--rounds 5] [--replicas 1]
//!     [--workers 1] [--postgres | --database-url URL | --data-dir DIR]
//! # The HTTP load: clients submitting while a poller reads jobs.
//! cargo run --release --example loadtest -- --http [--jobs 400] [--concurrency 16] [--workers 2]
//!     [--get-rate 200] [--data-dir DIR] [--postgres | --database-url URL] [--replicas 1]
//! ```
//!
//! **Drain** (the default). The scenario is LoS with `--slots` slots, no hover bound unless
//! `--upper-bound` (S = 20: 1.8–3 ms a solve on an idle 2-core machine, about 5 ms with the
//! bound; the result is about 24 KB either way). In each of `--rounds` rounds (default 5) a share of the `jobs` is first
//! solved directly on as many threads as the service will run solves, each with the cores a
//! worker would give it (the bare rate, and the median `solve_ms`), and again with the solver's
//! default of one thread per solve when a worker gives more; then as many jobs are
//! inserted straight into the store (a temp SQLite data dir by default; `--postgres` starts a
//! throwaway cluster with the test harness, `tests/it/helpers/pg.rs`, with `pg_stat_statements` and
//! durability on as in production), and `--replicas` servers with `--workers` workers each (one
//! process, separate pools, leases and connections) drain it. Alternating rounds spreads the
//! load changes of a shared machine over both sides. The rate is the jobs over the windows from
//! the first start to the last finish, both in the database's clock. Also printed: the CPU the
//! replicas (this process, also by thread: workers, runtime, the SQLite checkpointer; the
//! servers' starts left out) and
//! PostgreSQL used in the drains against the bare solves' CPU, the rate per CPU-second of the
//! replicas, the workers' time in solves against the bare solve's, and for PostgreSQL where the
//! store's work goes: statements by kind, commits, row inserts and updates, event rows, per job.
//!
//! **HTTP** (`--http`). A server on `127.0.0.1:0`: `concurrency` clients submit `jobs` jobs
//! (`POST /v1/jobs`, retrying 50 ms after a 503) while a poller issues `GET /v1/jobs/{id}` at
//! `get-rate` per second; latency percentiles, throughput and the overhead against the bare rate.
//!
//! Both stop after `jobs` jobs or `--duration-s` seconds, whichever comes first.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

#[path = "../tests/it/helpers/pg.rs"]
#[allow(dead_code)]
mod pg;

use isac_uav::model::parse_scenario;
use isac_uav::service::repo::postgres::PgDriver;
use isac_uav::service::repo::sqlite::SqliteDriver;
use isac_uav::service::repo::{Admission, JobFilter, JobState, NewJob, Priority, Store};
use isac_uav::service::{self, Config};
use isac_uav::solver::{solve, Control, NoObserver, ReportOptions};

/// The LoS scenario with `slots` slots; without the hover bound unless `--upper-bound` is given
/// (the preset's default, which about triples a solve's time and adds little to its result).
fn scenario_text(slots: usize) -> String {
    let bound = flag("--upper-bound");
    format!(r#"{{"channel":{{"model":"los"}},"time":{{"slots":{slots}}},"solver":{{"upper_bound":{bound}}}}}"#)
}

fn flag(name: &str) -> bool {
    std::env::args().any(|a| a == name)
}

fn text_arg(name: &str) -> Option<String> {
    let args: Vec<String> = std::env::args().collect();
    args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)).cloned()
}


fn arg(name: &str, default: f64) -> f64 {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .map(|v| v.parse().unwrap_or_else(|_| panic!("{name} takes a number")))
        .unwrap_or(default)
}

fn percentile(sorted_ms: &[f64], p: f64) -> f64 {
    if sorted_ms.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted_ms.len() as f64 - 1.0) * p).round() as usize;
    sorted_ms[i]
}

fn summary(name: &str, mut ms: Vec<f64>, window_s: f64) {
    ms.sort_by(f64::total_cmp);
    println!(
        "| {name} | {} | {:.0} | {:.2} | {:.2} | {:.2} | {:.2} |",
        ms.len(),
        ms.len() as f64 / window_s,
        percentile(&ms, 0.5),
        percentile(&ms, 0.9),
        percentile(&ms, 0.99),
        ms.last().copied().unwrap_or(f64::NAN)
    );
}

fn bare_rate(jobs: usize, workers: usize) -> f64 {
    let sc = parse_scenario(&scenario_text(10)).unwrap();
    let next = AtomicUsize::new(0);
    let t = Instant::now();
    std::thread::scope(|scope| {
        for _ in 0..workers {
            scope.spawn(|| {
                while next.fetch_add(1, Ordering::Relaxed) < jobs {
                    let c = Control::new(60.0);
                    std::hint::black_box(solve(&sc, &c, &mut NoObserver, ReportOptions::default()));
                }
            });
        }
    });
    jobs as f64 / t.elapsed().as_secs_f64()
}


fn cores() -> usize {
    std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
}

/// `jobs` solves on `threads` threads, each solve with `per_solve` threads (what a worker gives
/// a solve): solves per second and the median solve time, ms.
fn bare(sc: &str, jobs: usize, threads: usize, per_solve: usize) -> (f64, f64) {
    let sc = parse_scenario(sc).unwrap();
    let next = AtomicUsize::new(0);
    let times = Mutex::new(Vec::with_capacity(jobs));
    let t = Instant::now();
    std::thread::scope(|scope| {
        for _ in 0..threads {
            // Named, so that a profile (and the per-thread table) tells the bare solves apart
            // from the runtime's threads.
            let runner = std::thread::Builder::new().name("loadtest-bare".into());
            runner.spawn_scoped(scope, || {
                while next.fetch_add(1, Ordering::Relaxed) < jobs {
                    let c = Control::new(60.0).with_threads(per_solve);
                    let r = solve(&sc, &c, &mut NoObserver, ReportOptions::default());
                    times.lock().unwrap().push(r.solve_ms);
                }
            })
            .expect("spawn a bare solver thread");
        }
    });
    let rate = jobs as f64 / t.elapsed().as_secs_f64();
    let mut ms = times.into_inner().unwrap();
    ms.sort_by(f64::total_cmp);
    (rate, percentile(&ms, 0.5))
}

/// CPU seconds (user + system) of process `pid` so far.
fn cpu_s(pid: &str) -> f64 {
    let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else { return 0.0 };
    // Fields after the `(comm)`, which may hold spaces: state is field 3, utime 14, stime 15.
    let rest = stat.rsplit_once(')').map(|(_, r)| r).unwrap_or("");
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = f.get(11).and_then(|v| v.parse().ok()).unwrap_or(0.0) + f.get(12).and_then(|v| v.parse().ok()).unwrap_or(0.0);
    ticks / clock_ticks()
}

/// CPU seconds so far of this process's live threads, by thread name.
fn thread_cpu_s() -> BTreeMap<String, f64> {
    let mut by_name = BTreeMap::new();
    let Ok(tasks) = std::fs::read_dir("/proc/self/task") else { return by_name };
    for t in tasks.flatten() {
        let tid = t.file_name().to_string_lossy().to_string();
        let name = std::fs::read_to_string(t.path().join("comm")).unwrap_or_default().trim().to_string();
        *by_name.entry(name).or_insert(0.0) += cpu_s(&format!("self/task/{tid}"));
    }
    by_name
}

/// Ticks per second of `/proc`'s CPU times, asked of `getconf` once (the per-thread table reads
/// every thread's times, and each read used to start a process).
fn clock_ticks() -> f64 {
    static TICKS: std::sync::OnceLock<f64> = std::sync::OnceLock::new();
    *TICKS.get_or_init(|| {
        std::process::Command::new("getconf")
            .arg("CLK_TCK")
            .output()
            .ok()
            .and_then(|o| String::from_utf8_lossy(&o.stdout).trim().parse().ok())
            .unwrap_or(100.0)
    })
}

/// CPU seconds of a PostgreSQL server: its main process and every backend it started.
fn pg_cpu_s(postmaster: u32) -> f64 {
    let mut total = cpu_s(&postmaster.to_string());
    for e in std::fs::read_dir("/proc").into_iter().flatten().flatten() {
        let name = e.file_name().to_string_lossy().to_string();
        if !name.bytes().all(|b| b.is_ascii_digit()) {
            continue;
        }
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{name}/stat")) else { continue };
        let rest = stat.rsplit_once(')').map(|(_, r)| r).unwrap_or("");
        let ppid: Option<u32> = rest.split_whitespace().nth(1).and_then(|v| v.parse().ok());
        if ppid == Some(postmaster) {
            total += cpu_s(&name);
        }
    }
    total
}

/// What PostgreSQL counted: statements by kind, commits, rows by table.
#[derive(Debug, Default, Clone)]
struct PgCounts {
    statements: BTreeMap<&'static str, i64>,
    /// Time PostgreSQL spent executing them, ms.
    exec_ms: BTreeMap<&'static str, f64>,
    commits: i64,
    rows: BTreeMap<String, (i64, i64)>,
}

/// The kind of a statement of the store, by its text.
fn kind_of(query: &str) -> &'static str {
    let q = query.trim_start();
    if q.starts_with("BEGIN") {
        "BEGIN"
    } else if q.starts_with("COMMIT") || q.starts_with("ROLLBACK") {
        "COMMIT"
    } else if q.contains("INSERT INTO jobs") {
        "insert (job + event + notify)"
    } else if q.contains("ORDER BY priority DESC") && q.contains("SKIP LOCKED") {
        "lock next queued"
    } else if q.contains("lease_expires_at <") {
        "reaper: lock expired"
    } else if q.contains("UPDATE jobs SET") && q.contains("AND claim_id =") {
        "fenced patch (finish: row + events + result + notify)"
    } else if q.contains("UPDATE jobs SET") {
        "patch of a locked row (claim: row + event + notify)"
    } else if q.contains("INSERT INTO probe") {
        "readiness probe"
    } else if q.contains("FROM jobs WHERE id = $1 FOR UPDATE") {
        "lock job"
    } else if q.contains("GROUP BY state") {
        "counts (the load test's poll)"
    } else if q.contains("pg_stat") || q.contains("pg_database") {
        "measurement"
    } else if q.starts_with("LISTEN") {
        "LISTEN"
    } else {
        "other"
    }
}

async fn pg_counts(client: &tokio_postgres::Client) -> PgCounts {
    let mut c = PgCounts::default();
    let rows = client
        .query(
            "SELECT query, calls, total_exec_time FROM pg_stat_statements WHERE dbid = (SELECT oid FROM pg_database WHERE datname = current_database())",
            &[],
        )
        .await
        .expect("pg_stat_statements");
    for r in rows {
        let q: String = r.get(0);
        let n: i64 = r.get(1);
        let ms: f64 = r.get(2);
        *c.statements.entry(kind_of(&q)).or_default() += n;
        *c.exec_ms.entry(kind_of(&q)).or_default() += ms;
        if kind_of(&q) == "other" && std::env::var_os("LOADTEST_SHOW_OTHER").is_some() {
            eprintln!("other ({n}): {q}");
        }
    }
    let r = client.query_one("SELECT xact_commit FROM pg_stat_database WHERE datname = current_database()", &[]).await.unwrap();
    c.commits = r.get(0);
    for r in client.query("SELECT relname::text, n_tup_ins, n_tup_upd FROM pg_stat_user_tables", &[]).await.unwrap() {
        c.rows.insert(r.get(0), (r.get(1), r.get(2)));
    }
    c
}

/// The first start and last finish (database clock) of the jobs in `ids`, and how many of them
/// succeeded.
async fn window(store: &Store, ids: &std::collections::HashSet<uuid::Uuid>) -> (time::OffsetDateTime, time::OffsetDateTime, usize) {
    let mut first = None;
    let mut last = None;
    let mut n = 0;
    let mut cursor: Option<String> = None;
    loop {
        let page = store.list(&JobFilter::default(), 100, cursor.as_deref()).await.unwrap();
        for m in page.items.iter().filter(|m| ids.contains(&m.id)) {
            if m.state == JobState::Succeeded {
                n += 1;
            }
            first = first.min(m.started_at).or(m.started_at);
            last = last.max(m.finished_at);
        }
        match page.next_cursor {
            Some(c) => cursor = Some(c),
            None => break,
        }
    }
    (first.unwrap(), last.unwrap(), n)
}

async fn drain() {
    let jobs = arg("--jobs", 400.0) as usize;
    let slots = arg("--slots", 20.0) as usize;
    let replicas = (arg("--replicas", 1.0) as usize).max(1);
    let per_replica = (arg("--workers", 1.0) as usize).max(1);
    let rounds = (arg("--rounds", 5.0) as usize).clamp(1, jobs.max(1));
    let duration = Duration::from_secs_f64(arg("--duration-s", 120.0));
    let sc = scenario_text(slots);
    let threads = replicas * per_replica;
    // A worker gives its solve the cores the replica's other workers leave idle.
    let per_solve = cores().saturating_sub(per_replica - 1).max(1);

    let mut cluster = None;
    let database_url = if flag("--postgres") {
        // Durable, as in production: the test harness turns fsync off, which would hide the
        // commit's flush, a part of what a job costs.
        let c = pg::PgCluster::start_with(
            "shared_preload_libraries = 'pg_stat_statements'\nfsync = on\nsynchronous_commit = on\nfull_page_writes = on",
        );
        let url = c.url();
        cluster = Some(c);
        Some(url)
    } else {
        text_arg("--database-url")
    };
    let tmp = std::env::temp_dir().join(format!("isac-loadtest-{}", std::process::id()));
    let data_dir = text_arg("--data-dir").unwrap_or_else(|| tmp.display().to_string());
    let admin = match &database_url {
        Some(url) => {
            let (client, conn) = tokio_postgres::connect(url, tokio_postgres::NoTls).await.expect("admin connection");
            tokio::spawn(conn);
            Some(client)
        }
        None => None,
    };
    let open_store = || async {
        match &database_url {
            Some(url) => PgDriver::store(url).await.expect("connect"),
            None => SqliteDriver::store(&data_dir).expect("open the data dir"),
        }
    };
    if let Some(a) = &admin {
        // The schema exists once a store has opened.
        drop(open_store().await);
        a.batch_execute("CREATE EXTENSION IF NOT EXISTS pg_stat_statements; SELECT pg_stat_statements_reset();").await.unwrap();
    }
    let before = match &admin {
        Some(a) => Some(pg_counts(a).await),
        None => None,
    };
    let scenario = serde_json::to_string(&parse_scenario(&sc).unwrap()).unwrap();
    let config = Config {
        addr: "127.0.0.1:0".into(),
        workers: per_replica,
        queue_capacity: jobs.max(64),
        client_queue_share: 1.0,
        data_dir: data_dir.clone(),
        database_url: database_url.clone(),
        ..Config::default()
    };
    let pg_pid = cluster.as_ref().and_then(|c| c.postmaster_pid());

    // Rounds of (bare solves, fill, drain): the machine's speed changes within seconds when it
    // is shared, and alternating spreads those changes over both sides alike.
    let (mut bare_s, mut drain_s, mut fill_s, mut cpu, mut pg_cpu, mut done) = (0.0, 0.0, 0.0, 0.0, 0.0, 0);
    // The bare solves' CPU, the workers' time in solves, the drains' CPU by thread name.
    let (mut bare_cpu, mut solving_s) = (0.0, 0.0);
    let mut by_thread: BTreeMap<String, f64> = BTreeMap::new();
    let mut medians = Vec::new();
    let mut ratios = Vec::new();
    // The solver's default (`Control::new`: one thread per solve), beside the worker's share of
    // the cores: the second core a short solve gains little from is where the store works.
    let mut serial_bare_s = 0.0;
    let mut starting_s = 0.0;
    for round in 0..rounds {
        let n = jobs / rounds + usize::from(round < jobs % rounds);
        let sc2 = sc.clone();
        let bare_cpu0 = cpu_s("self");
        let (rate, median_ms) = tokio::task::spawn_blocking(move || bare(&sc2, n, threads, per_solve)).await.unwrap();
        bare_cpu += cpu_s("self") - bare_cpu0;
        bare_s += n as f64 / rate;
        medians.push(median_ms);
        if per_solve > 1 {
            let sc2 = sc.clone();
            let (serial_rate, _) = tokio::task::spawn_blocking(move || bare(&sc2, n, threads, 1)).await.unwrap();
            serial_bare_s += n as f64 / serial_rate;
        }

        // Fill the queue straight into the store.
        let store = open_store().await;
        let mut ids = std::collections::HashSet::new();
        let t_fill = Instant::now();
        for _ in 0..n {
            let job = NewJob {
                id: uuid::Uuid::new_v4(),
                scenario_json: scenario.clone(),
                priority: Priority::Normal,
                request_id: None,
                client: Some("loadtest".into()),
                idempotency: None,
                sweep: None,
                deadline_in: None,
                tenant: isac_uav::service::repo::DEFAULT_TENANT.to_string(),
            };
            ids.insert(job.id);
            // Room for the round's jobs: an insert looks for a free place among the capacity's.
            let room = (2 * n + 64) as u64;
            store.insert(job, Admission { queue_capacity: room, per_client: room }).await.expect("insert");
        }
        fill_s += t_fill.elapsed().as_secs_f64();
        drop(store);

        let cpu0 = cpu_s("self");
        let threads0 = thread_cpu_s();
        let pg0 = pg_pid.map(pg_cpu_s).unwrap_or(0.0);
        let mut servers = Vec::new();
        // A server's start (its routes, the OpenAPI document, the store's checks) costs 30–40 ms
        // of CPU on this thread, whatever the jobs: left out, or it would be charged to the
        // drain's jobs, three times over with three replicas.
        let starting0 = cpu_s("thread-self");
        for _ in 0..replicas {
            servers.push(service::spawn(config.clone()).await.expect("server starts"));
        }
        let starting = cpu_s("thread-self") - starting0;
        let t = Instant::now();
        loop {
            let counts = servers[0].state.store.counts().await.unwrap();
            let open = counts[&JobState::Queued] + counts[&JobState::Running];
            if open == 0 || t.elapsed() > duration {
                break;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        for (name, t) in thread_cpu_s() {
            *by_thread.entry(name.clone()).or_insert(0.0) += t - threads0.get(&name).copied().unwrap_or(0.0);
        }
        let this_thread = std::fs::read_to_string("/proc/thread-self/comm").unwrap_or_default();
        if let Some(main) = by_thread.get_mut(this_thread.trim()) {
            *main -= starting;
        }
        cpu += cpu_s("self") - cpu0 - starting;
        starting_s += starting;
        pg_cpu += pg_pid.map(pg_cpu_s).unwrap_or(0.0) - pg0;
        let (first, last, ok) = window(&servers[0].state.store, &ids).await;
        let w = (last - first).as_seconds_f64();
        drain_s += w;
        done += ok;
        ratios.push((n as f64 / w) / rate);
        solving_s += servers.iter().map(|s| s.state.metrics.solves().1).sum::<f64>();
        for s in servers {
            s.shutdown().await;
        }
    }
    // Backends report their statistics within a second or so of going idle.
    if admin.is_some() {
        tokio::time::sleep(Duration::from_millis(2500)).await;
    }
    let bare_rate = jobs as f64 / bare_s;
    let rate = done as f64 / drain_s;
    medians.sort_by(f64::total_cmp);
    ratios.sort_by(f64::total_cmp);
    let median_ms = percentile(&medians, 0.5);

    let store_name = match &database_url {
        Some(_) => "PostgreSQL".to_string(),
        None => format!("SQLite file `{data_dir}`"),
    };
    println!("store: {store_name}; {replicas} replica(s) × {per_replica} worker(s); {jobs} jobs, LoS S = {slots}{}", if flag("--upper-bound") { ", hover bound on" } else { "" });
    println!(
        "{rounds} rounds of (bare solves, fill, drain); bare solver on {threads} thread(s) ({per_solve} per solve): \
         {bare_rate:.1} solves/s, median solve_ms {median_ms:.2}"
    );
    println!("queue filled in {fill_s:.2} s ({:.0} inserts/s)", jobs as f64 / fill_s);
    println!(
        "drained: {done} jobs in {drain_s:.2} s (first start to last finish, summed over rounds): {rate:.1} jobs/s = {:.1}% of bare \
         (rounds: {:.0}%–{:.0}%), {:.2} ms per job",
        100.0 * rate / bare_rate,
        100.0 * ratios[0],
        100.0 * ratios[ratios.len() - 1],
        1e3 / rate
    );
    if serial_bare_s > 0.0 {
        let serial_rate = jobs as f64 / serial_bare_s;
        println!(
            "the bare solver with its default of 1 thread per solve: {serial_rate:.1} solves/s; drained = {:.1}% of it",
            100.0 * rate / serial_rate
        );
    }
    let per_job = |s: f64| 1e3 * s / done.max(1) as f64;
    println!(
        "the workers' solves: {:.2} ms per job, {:.0}% of the drains' windows (the bare solves: {:.2} ms)",
        per_job(solving_s),
        100.0 * solving_s / (drain_s * threads as f64),
        1e3 * bare_s / jobs as f64 * threads as f64
    );
    println!(
        "CPU in the drain: replicas {cpu:.2} s ({:.1} jobs per replica-CPU-second; {:.2} ms per job against {:.2} ms per bare solve), \
         PostgreSQL {pg_cpu:.2} s ({:.2} ms per job)",
        done as f64 / cpu.max(1e-9),
        per_job(cpu),
        1e3 * bare_cpu / jobs as f64,
        per_job(pg_cpu)
    );
    println!("  (left out: the servers' starts, {:.0} ms of CPU per round)", 1e3 * starting_s / rounds as f64);
    // Threads that ended in the drain (scoped threads of a solve's parallel steps) are in the
    // process's CPU but no longer in its thread list.
    let named: f64 = by_thread.values().sum();
    let shares: Vec<String> =
        by_thread.iter().filter(|(_, t)| **t > 0.005).map(|(n, t)| format!("{n} {:.2}", per_job(*t))).collect();
    println!("  CPU ms per job by thread: {}, threads that ended {:.2}", shares.join(", "), per_job((cpu - named).max(0.0)));
    if let (Some(a), Some(before)) = (&admin, before) {
        let after = pg_counts(a).await;
        let n = jobs as f64;
        println!("statements per job (insert included; measured from the fill through the drain):");
        let mut lifecycle = 0i64;
        for (kind, total) in &after.statements {
            if *kind == "measurement" || *kind == "counts (the load test's poll)" {
                continue;
            }
            lifecycle += total;
            let ms = after.exec_ms.get(kind).copied().unwrap_or(0.0);
            println!("  {kind:40} {:7.2}   ({total}; {:.3} ms executing per job)", *total as f64 / n, ms / n);
        }
        println!("  {:40} {:7.2}", "all", lifecycle as f64 / n);
        // A transaction is a BEGIN … COMMIT block or a write statement run on its own.
        let st = |k: &str| after.statements.get(k).copied().unwrap_or(0) as f64 / n;
        // A worker going from job to job ends a run and claims the next in one BEGIN…COMMIT
        // block, so a fenced patch runs on its own only where no claim follows it (the last job
        // a worker drains, a hand-back): the blocks beyond the fenced patches are the claims made
        // alone (about one per drain), which this leaves out.
        let fenced = st("fenced patch (finish: row + events + result + notify)");
        let fenced_alone = (fenced - st("COMMIT")).max(0.0);
        println!(
            "transactions per job: {:.2} (BEGIN…COMMIT blocks {:.2}, autocommit inserts {:.2}, fenced patches on their own ≈ {:.2} of {:.2}, probes {:.2})",
            st("COMMIT") + st("insert (job + event + notify)") + fenced_alone + st("readiness probe"),
            st("COMMIT"),
            st("insert (job + event + notify)"),
            fenced_alone,
            fenced,
            st("readiness probe")
        );
        println!("pg_stat_database.xact_commit grew by {:.2} per job", (after.commits - before.commits) as f64 / n);
        for (table, (ins, upd)) in &after.rows {
            let (i0, u0) = before.rows.get(table).copied().unwrap_or((0, 0));
            if ins - i0 + upd - u0 > 0 {
                println!("  {table:12} rows per job: inserted {:.2}, updated {:.2}", (ins - i0) as f64 / n, (upd - u0) as f64 / n);
            }
        }
        let ev = a.query_one("SELECT COUNT(*) FROM job_events", &[]).await.unwrap();
        println!("event rows per job: {:.2}", ev.get::<_, i64>(0) as f64 / n);
    }
    drop(admin);
    drop(cluster);
    if text_arg("--data-dir").is_none() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() {
    if flag("--http") {
        http_load().await
    } else {
        drain().await
    }
}

async fn http_load() {
    let jobs = arg("--jobs", 400.0) as usize;
    let concurrency = arg("--concurrency", 16.0) as usize;
    let duration = Duration::from_secs_f64(arg("--duration-s", 60.0));
    let per_replica = arg("--workers", 2.0) as usize;
    let replicas = (arg("--replicas", 1.0) as usize).max(1);
    let workers = per_replica * replicas;
    let poll_interval = Duration::from_secs_f64(1.0 / arg("--get-rate", 200.0));

    let bare = tokio::task::spawn_blocking(move || bare_rate(jobs, workers)).await.unwrap();

    // `--data-dir DIR` measures the durable SQLite store; the default is its in-memory mode.
    let args: Vec<String> = std::env::args().collect();
    let data_dir = args.iter().position(|a| a == "--data-dir").and_then(|i| args.get(i + 1)).cloned();
    let mut cluster = None;
    let database_url = if args.iter().any(|a| a == "--postgres") {
        let c = pg::PgCluster::start();
        let url = c.url();
        cluster = Some(c);
        Some(url)
    } else {
        args.iter().position(|a| a == "--database-url").and_then(|i| args.get(i + 1)).cloned()
    };
    // All clients come from one address here: give them the whole queue.
    let mut config =
        Config { addr: "127.0.0.1:0".into(), workers: per_replica, queue_capacity: 64, client_queue_share: 1.0, ..Config::default() };
    if let Some(dir) = &data_dir {
        config.data_dir = dir.into();
    }
    config.database_url = database_url.clone();
    let mut servers = Vec::new();
    for _ in 0..replicas {
        servers.push(service::spawn(config.clone()).await.expect("server starts"));
    }
    let bases: Vec<String> = servers.iter().map(|s| s.url()).collect();
    let base = bases[0].clone();
    let client = reqwest::Client::builder().timeout(Duration::from_secs(30)).build().unwrap();
    let body: serde_json::Value = serde_json::from_str(&scenario_text(10)).unwrap();

    let start = Instant::now();
    let deadline = start + duration;
    let submitted = Arc::new(AtomicUsize::new(0));
    let rejected = Arc::new(AtomicUsize::new(0));
    let ids = Arc::new(Mutex::new(Vec::<String>::new()));
    let post_ms = Arc::new(Mutex::new(Vec::<f64>::new()));
    let get_ms = Arc::new(Mutex::new(Vec::<f64>::new()));
    let stop_poller = Arc::new(AtomicBool::new(false));

    let poller = {
        let (client, base, ids, get_ms, stop) = (client.clone(), base.clone(), ids.clone(), get_ms.clone(), stop_poller.clone());
        tokio::spawn(async move {
            let mut k = 0usize;
            while !stop.load(Ordering::Relaxed) && Instant::now() < deadline {
                let id = {
                    let ids = ids.lock().unwrap();
                    if ids.is_empty() {
                        None
                    } else {
                        Some(ids[(k * 7919) % ids.len()].clone())
                    }
                };
                k += 1;
                match id {
                    Some(id) => {
                        let t = Instant::now();
                        let resp = client.get(format!("{base}/v1/jobs/{id}")).send().await.unwrap();
                        assert!(resp.status().is_success());
                        resp.bytes().await.unwrap();
                        get_ms.lock().unwrap().push(t.elapsed().as_secs_f64() * 1e3);
                        // A dashboard-like poll rate, not a CPU-bound spin that would starve the
                        // solver workers on a small machine.
                        tokio::time::sleep(poll_interval).await;
                    }
                    None => tokio::time::sleep(Duration::from_millis(2)).await,
                }
            }
        })
    };

    let mut clients = Vec::new();
    for n in 0..concurrency {
        let (client, base, body) = (client.clone(), bases[n % bases.len()].clone(), body.clone());
        let (submitted, rejected, ids, post_ms) = (submitted.clone(), rejected.clone(), ids.clone(), post_ms.clone());
        clients.push(tokio::spawn(async move {
            while submitted.fetch_add(1, Ordering::Relaxed) < jobs {
                loop {
                    if Instant::now() > deadline {
                        return;
                    }
                    let t = Instant::now();
                    let resp = client.post(format!("{base}/v1/jobs")).json(&body).send().await.unwrap();
                    let status = resp.status().as_u16();
                    post_ms.lock().unwrap().push(t.elapsed().as_secs_f64() * 1e3);
                    if status == 202 {
                        let job: serde_json::Value = resp.json().await.unwrap();
                        ids.lock().unwrap().push(job["id"].as_str().unwrap().to_string());
                        break;
                    }
                    assert_eq!(status, 503, "unexpected status");
                    rejected.fetch_add(1, Ordering::Relaxed);
                    // Back off briefly (Retry-After is a whole second; this keeps the queue full
                    // without a retry storm that would steal the workers' CPU).
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
            }
        }));
    }
    for c in clients {
        c.await.unwrap();
    }
    // Wait for the last accepted job to finish (bounded by the deadline).
    let all: Vec<String> = ids.lock().unwrap().clone();
    for id in &all {
        loop {
            let job: serde_json::Value =
                client.get(format!("{base}/v1/jobs/{id}?wait_ms=1000")).send().await.unwrap().json().await.unwrap();
            if matches!(job["state"].as_str(), Some("succeeded" | "failed" | "cancelled")) || Instant::now() > deadline {
                break;
            }
        }
    }
    let window = start.elapsed().as_secs_f64();
    stop_poller.store(true, Ordering::Relaxed);
    poller.await.unwrap();
    let service_rate = all.len() as f64 / window;

    println!("| route | requests | per s | p50 ms | p90 ms | p99 ms | max ms |");
    println!("|---|---|---|---|---|---|---|");
    let store = match &database_url {
        Some(_) => format!("PostgreSQL, {replicas} replica(s) × {per_replica} worker(s)"),
        None => format!("SQLite `{}`", data_dir.as_deref().unwrap_or(":memory:")),
    };
    println!("store: {store}");
    println!();
    summary("POST /v1/jobs (incl. 503s)", post_ms.lock().unwrap().clone(), window);
    summary("GET /v1/jobs/{id}", get_ms.lock().unwrap().clone(), window);
    println!();
    println!(
        "jobs completed: {} in {:.2} s ({} POSTs answered 503 and were retried); workers: {workers}",
        all.len(),
        window,
        rejected.load(Ordering::Relaxed)
    );
    println!(
        "solve rate: bare {bare:.1} jobs/s, through the service {service_rate:.1} jobs/s, overhead {:.1}%",
        100.0 * (1.0 - service_rate / bare)
    );
    for server in servers {
        server.shutdown().await;
    }
    drop(cluster);
}
