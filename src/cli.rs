//! The `isac-uav` command line: `solve`, `preset`, `serve`, `openapi`, `reference`, `bench`.
//!
//! `solve`, `sweep`, `reproduce` and `bench` show their progress on stderr when it is a
//! terminal (src/progress.rs); `--quiet` turns that off.

use std::io::Read;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

use crate::model::{self, ScenarioError};
use crate::solver::{self, Control, ReportOptions};

#[derive(Debug, Parser)]
#[command(name = "isac-uav", version, about = "Secure ISAC-UAV trajectory and beamforming optimisation")]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

// Defined beside the displays it turns off, so `bench` takes it from there and not from here.
pub use crate::progress::QuietArg;

/// `isac-uav sweep`.
#[derive(Debug, clap::Args)]
pub struct SweepArgs {
    /// Base scenario file (`-` for stdin); omitted: the paper preset.
    #[arg(long)]
    pub base: Option<String>,
    /// Dotted parameter path, e.g. `sensing.min_rate_bps_hz`.
    #[arg(long = "param")]
    pub parameter: String,
    /// Comma-separated values (each parsed as JSON, e.g. `5,10,15` or `"los","rician"`).
    #[arg(long, value_delimiter = ',', required = true)]
    pub values: Vec<String>,
    /// Comma-separated algorithms; default all five.
    #[arg(long, value_delimiter = ',')]
    pub algorithms: Vec<String>,
    /// Print CSV instead of JSON.
    #[arg(long)]
    pub csv: bool,
    /// Worker threads; default: number of cores.
    #[arg(long)]
    pub threads: Option<usize>,
    /// Channel draws per point (Monte Carlo, 1..=1000): seeds `channel.seed + 0..N`, reported
    /// as mean, standard deviation and 95% confidence interval.
    #[arg(long, default_value_t = 1)]
    pub realizations: usize,
    #[command(flatten)]
    pub quiet: QuietArg,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Solve a scenario and print the result JSON (MODEL.md §6) on stdout.
    Solve {
        /// Scenario JSON file, `-` for stdin; omitted: piped stdin if any, else the paper preset.
        file: Option<String>,
        /// Indent the JSON.
        #[arg(long)]
        pretty: bool,
        /// Include per-slot channel vectors h_d, h_e, h_r.
        #[arg(long)]
        channels: bool,
        #[command(flatten)]
        quiet: QuietArg,
    },
    /// Print the fully expanded paper preset.
    Preset,
    /// Run the HTTP service.
    Serve(crate::service::ServeArgs),
    /// Run solver workers only (no job API): they claim jobs from the shared store
    /// (`--database-url`), with health endpoints on `--health-addr`.
    Worker(crate::service::WorkerArgs),
    /// Hash an API key into a line of the keys file (`--api-keys-file`): reads the key from
    /// stdin (never from the command line, which `ps` and shell histories show) and prints
    /// `NAME: $argon2id$...` on stdout.
    HashKey {
        /// The tenant the key belongs to (1 to 64 of A-Z, a-z, 0-9, `_`, `.`, `-`).
        name: String,
        /// An operator's key: every tenant's jobs and sweeps, and `/metrics`.
        #[arg(long)]
        admin: bool,
    },
    /// Print the OpenAPI document.
    Openapi,
    /// Print the scenario and result reference as Markdown (docs/reference.md), rendered from
    /// the OpenAPI document's schemas.
    Reference,
    /// Run a parameter sweep offline on all cores and print the sweep JSON (or CSV).
    Sweep(SweepArgs),
    /// Write SVG plots from a result (convergence, per-slot secrecy against the secrecy capacity,
    /// the sensing stream's power, and with `--scenario` the trajectory and a slot's beam
    /// pattern) or from a sweep (metric vs parameter).
    Plot {
        /// A result JSON from `solve` (with `--scenario` for the trajectory plot).
        #[arg(long, conflicts_with = "sweep")]
        result: Option<String>,
        /// The scenario the result was solved from (node positions for the trajectory plot).
        #[arg(long)]
        scenario: Option<String>,
        /// A sweep JSON from `sweep`.
        #[arg(long)]
        sweep: Option<String>,
        /// Sweep metric(s) to plot; default `avg_secrecy_rate_bps_hz`.
        #[arg(long, value_delimiter = ',')]
        metric: Vec<String>,
        /// Slot of the beam pattern (1-based, needs `--scenario`); default the middle slot, (S + 1) / 2.
        #[arg(long)]
        slot: Option<usize>,
        /// Output folder (created if missing).
        #[arg(long, default_value = ".")]
        out: String,
    },
    /// Regenerate docs/reproduction.md and its figures (the paper's Figs. 2, 6, 7, 8; Fig. 6 with the
    /// sensing stream; several devices; robust design).
    Reproduce {
        /// Output folder for reproduction.md and figures/.
        #[arg(long, default_value = "docs")]
        out: String,
        #[command(flatten)]
        quiet: QuietArg,
    },
    /// Time the solver on the benchmark scenarios and print a table.
    Bench(crate::bench::BenchArgs),
}

/// `isac-uav hash-key NAME [--admin]`: the key from stdin's first line, the keys-file line on
/// stdout.
fn hash_key_command(name: &str, admin: bool) -> ExitCode {
    let mut key = String::new();
    if let Err(e) = std::io::stdin().read_line(&mut key) {
        eprintln!("error: cannot read the key from stdin: {e}");
        return ExitCode::from(2);
    }
    let key = key.trim_end_matches(['\r', '\n']);
    match crate::service::auth::hash_key_line(name, key, admin) {
        Ok(line) => emit(&format!("{line}\n")),
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(2)
        }
    }
}

pub fn main() -> ExitCode {
    let cli = Cli::parse();
    match cli.command {
        Command::Solve { file, pretty, channels, quiet } => solve_command(file.as_deref(), pretty, channels, quiet.quiet),
        Command::Preset => print_json(&model::paper_preset(), true),
        Command::Serve(args) => crate::service::run_serve(args),
        Command::Worker(args) => crate::service::run_worker(args),
        Command::HashKey { name, admin } => hash_key_command(&name, admin),
        Command::Openapi => emit(&format!("{}\n", crate::service::openapi_json())),
        Command::Reference => emit(&crate::service::reference_markdown()),
        Command::Bench(args) => crate::bench::run(args),
        Command::Plot { result, scenario, sweep, metric, slot, out } => {
            match plot_command(result.as_deref(), scenario.as_deref(), sweep.as_deref(), &metric, slot, &out) {
                Ok(written) => emit(&written.iter().map(|w| format!("{w}\n")).collect::<String>()),
                Err(e) => {
                    eprintln!("error: {e}");
                    ExitCode::from(2)
                }
            }
        }
        Command::Reproduce { out, quiet } => {
            let bar = crate::progress::SolvesBar::new(crate::reproduce::planned_solves(), quiet.quiet);
            match crate::reproduce::run(std::path::Path::new(&out), &bar) {
                Ok(()) => {
                    bar.finish();
                    ExitCode::SUCCESS
                }
                Err(e) => {
                    drop(bar);
                    eprintln!("error: {e}");
                    ExitCode::from(1)
                }
            }
        }
        Command::Sweep(args) => sweep_command(args),
    }
}

fn read_json<T: serde::de::DeserializeOwned>(path: &str) -> Result<T, String> {
    let text = read_input(Some(path))?;
    serde_json::from_str(&text).map_err(|e| format!("{path}: {e}"))
}

fn plot_command(
    result: Option<&str>,
    scenario: Option<&str>,
    sweep: Option<&str>,
    metrics: &[String],
    slot: Option<usize>,
    out: &str,
) -> Result<Vec<String>, String> {
    if slot.is_some() && (result.is_none() || scenario.is_none()) {
        return Err("--slot picks the beam pattern's slot: it needs --result and --scenario".into());
    }
    let dir = std::path::Path::new(out);
    std::fs::create_dir_all(dir).map_err(|e| format!("creating {out}: {e}"))?;
    let write = |name: &str, svg: String| -> Result<String, String> {
        let path = dir.join(name);
        std::fs::write(&path, svg).map_err(|e| format!("writing {}: {e}", path.display()))?;
        Ok(path.display().to_string())
    };
    let mut written = Vec::new();
    match (result, sweep) {
        (Some(r), None) => {
            let r: crate::solver::SolveResult = read_json(r)?;
            let label = r.algorithm.as_str();
            written.push(write("convergence.svg", crate::plot::convergence_svg(&[(label, &r.convergence)], "Convergence")?)?);
            if r.schedule.is_some() {
                written.push(write("schedule.svg", crate::plot::schedule_svg(&r, "TDMA schedule")?)?);
            }
            let slots = r.trajectory_m.len();
            let has_slots = slots > 0 && !r.metrics.per_slot.secrecy_rate_bps_hz.is_empty();
            if has_slots {
                written.push(write("per_slot_secrecy.svg", crate::plot::per_slot_secrecy_svg(&r, "Secrecy per slot against the secrecy capacity")?)?);
            } else {
                eprintln!("note: the result has no slots (status {:?}), so no per-slot plots", r.status);
            }
            if has_slots && crate::plot::has_sensing_stream(&r) {
                written.push(write("stream_power.svg", crate::plot::stream_power_svg(&r, "Sensing stream power and total transmit power")?)?);
            }
            if let Some(sc) = scenario {
                let text = read_input(Some(sc))?;
                let sc = model::parse_scenario(&text).map_err(|e| format!("{sc}: {e}"))?;
                written.push(write("trajectory.svg", crate::plot::trajectory_svg(&sc, &[(label, &r)], "UAV trajectory")?)?);
                if has_slots {
                    let slot = slot.unwrap_or(slots.div_ceil(2));
                    let svg = crate::plot::beam_pattern_svg(&sc, &r, slot, "Beam pattern")?;
                    written.push(write(&format!("beam_pattern_slot{slot}.svg"), svg)?);
                }
            } else {
                eprintln!("note: no --scenario given, so no trajectory.svg and no beam pattern (they need the node positions)");
            }
        }
        (None, Some(w)) => {
            let w: crate::sweep::SweepResult = read_json(w)?;
            let metrics = if metrics.is_empty() { vec!["avg_secrecy_rate_bps_hz".to_string()] } else { metrics.to_vec() };
            for m in metrics {
                written.push(write(&format!("{m}.svg"), crate::plot::sweep_svg(&w, &m)?)?);
            }
        }
        _ => return Err("give --result FILE (with --scenario FILE) or --sweep FILE".into()),
    }
    Ok(written)
}

fn sweep_command(args: SweepArgs) -> ExitCode {
    let SweepArgs { base, parameter, values, algorithms, csv, threads, realizations, quiet } = args;
    let fail = |msg: String| {
        eprintln!("error: {msg}");
        ExitCode::from(2)
    };
    let base_text = match read_input(base.as_deref()) {
        Ok(t) => t,
        Err(e) => return fail(e),
    };
    let base: serde_json::Value = match serde_json::from_str(&base_text) {
        Ok(v) => v,
        Err(e) => return fail(format!("malformed base JSON: {e}")),
    };
    let mut parsed = Vec::new();
    for v in &values {
        // Bare words are strings (`--values los,rician`); everything else is JSON.
        parsed.push(serde_json::from_str(v).unwrap_or_else(|_| serde_json::Value::String(v.clone())));
    }
    let algorithms = if algorithms.is_empty() {
        crate::sweep::all_algorithms()
    } else {
        let mut out = Vec::new();
        for a in &algorithms {
            match serde_json::from_value(serde_json::Value::String(a.clone())) {
                Ok(alg) => out.push(alg),
                Err(_) => return fail(format!("--algorithms: unknown algorithm `{a}` (joint, ao, straight, mrt, hover)")),
            }
        }
        out
    };
    let request = crate::sweep::SweepRequest { base, parameter, values: parsed, algorithms, realizations };
    let plan = match crate::sweep::plan(&request) {
        Ok(p) => p,
        Err(errors) => {
            eprintln!("error: invalid sweep ({} problem{}):", errors.len(), if errors.len() == 1 { "" } else { "s" });
            for e in errors {
                eprintln!("  {e}");
            }
            return ExitCode::from(2);
        }
    };
    for (i, algorithm, why) in &plan.skipped {
        eprintln!("note: {} = {}: {} left out ({why})", plan.parameter, request.values[*i], algorithm.as_str());
    }
    let threads = threads.unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1));
    let bar = crate::progress::SolvesBar::new(plan.solves(), quiet.quiet);
    let result = crate::sweep::run_offline_with(&plan, threads, &bar);
    bar.finish();
    if csv {
        emit(&crate::sweep::to_csv(&result))
    } else {
        print_json(&result, true)
    }
}

/// Write `text` to stdout. A closed pipe (`isac-uav solve | head -3`) ends the program quietly
/// with status 0, as Unix tools do, instead of a "Broken pipe" panic.
pub fn emit(text: &str) -> ExitCode {
    use std::io::Write as _;
    let mut out = std::io::stdout().lock();
    match out.write_all(text.as_bytes()).and_then(|()| out.flush()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: writing to stdout: {e}");
            ExitCode::from(1)
        }
    }
}

fn print_json<T: serde::Serialize>(value: &T, pretty: bool) -> ExitCode {
    let value = serde_json::to_value(value).expect("result serialises");
    let mut text = if pretty { pretty_json(&value) } else { serde_json::to_string(&round_times(value)).expect("serialises") };
    text.push('\n');
    emit(&text)
}

/// Wall-clock fields (`elapsed_ms`, `solve_ms`) to the nanosecond: `118.473531`, not
/// `118.47353100000001` (the sum of float seconds × 1000).
fn round_times(mut v: serde_json::Value) -> serde_json::Value {
    fn walk(v: &mut serde_json::Value) {
        match v {
            serde_json::Value::Object(m) => {
                for (k, x) in m.iter_mut() {
                    if k.ends_with("_ms") {
                        if let Some(f) = x.as_f64() {
                            let r = (f * 1e6).round() / 1e6;
                            if let Some(n) = serde_json::Number::from_f64(r) {
                                *x = serde_json::Value::Number(n);
                            }
                        }
                    } else {
                        walk(x);
                    }
                }
            }
            serde_json::Value::Array(a) => a.iter_mut().for_each(walk),
            _ => {}
        }
    }
    walk(&mut v);
    v
}

/// Indented JSON that stays readable for results: arrays of numbers on one line, `[x, y]` points
/// and `[re, im]` pairs one per line (a beam, i.e. a slot's Nt pairs, on one line), small
/// objects inline. The preset's result is 250 lines (69 KB) instead of about 5,000 (110 KB).
pub fn pretty_json(value: &serde_json::Value) -> String {
    use serde_json::Value;
    fn depth(v: &Value) -> usize {
        match v {
            Value::Array(a) => 1 + a.iter().map(depth).max().unwrap_or(0),
            Value::Object(_) => usize::MAX / 2,
            _ => 0,
        }
    }
    fn inline(v: &Value) -> String {
        match v {
            Value::Array(a) => format!("[{}]", a.iter().map(inline).collect::<Vec<_>>().join(", ")),
            Value::Object(m) => format!(
                "{{{}}}",
                m.iter().map(|(k, x)| format!("{}: {}", Value::String(k.clone()), inline(x))).collect::<Vec<_>>().join(", ")
            ),
            other => other.to_string(),
        }
    }
    fn small_object(v: &Value) -> bool {
        matches!(v, Value::Object(m) if m.values().all(|x| !x.is_object() && !x.is_array())) && inline(v).len() <= 100
    }
    fn write(v: &Value, indent: usize, out: &mut String) {
        let pad = "  ".repeat(indent + 1);
        match v {
            Value::Object(m) if !m.is_empty() => {
                out.push_str("{\n");
                for (i, (k, x)) in m.iter().enumerate() {
                    out.push_str(&pad);
                    out.push_str(&Value::String(k.clone()).to_string());
                    out.push_str(": ");
                    write(x, indent + 1, out);
                    out.push_str(if i + 1 < m.len() { ",\n" } else { "\n" });
                }
                out.push_str(&"  ".repeat(indent));
                out.push('}');
            }
            Value::Array(a) if !a.is_empty() => {
                let d = depth(v);
                if d <= 1 || (d == 2 && inline(v).len() <= 80) {
                    out.push_str(&inline(v));
                    return;
                }
                out.push_str("[\n");
                for (i, x) in a.iter().enumerate() {
                    out.push_str(&pad);
                    if d == 3 || small_object(x) {
                        out.push_str(&inline(x));
                    } else {
                        write(x, indent + 1, out);
                    }
                    out.push_str(if i + 1 < a.len() { ",\n" } else { "\n" });
                }
                out.push_str(&"  ".repeat(indent));
                out.push(']');
            }
            other => out.push_str(&inline(other)),
        }
    }
    let mut out = String::new();
    write(&round_times(value.clone()), 0, &mut out);
    out
}

fn read_input(file: Option<&str>) -> Result<String, String> {
    match file {
        None => Ok("{}".to_string()),
        Some("-") => {
            let mut s = String::new();
            std::io::stdin().read_to_string(&mut s).map_err(|e| format!("reading stdin: {e}"))?;
            Ok(s)
        }
        Some(path) => std::fs::read_to_string(path).map_err(|e| format!("reading {path}: {e}")),
    }
}

/// Whether stdin is a pipe or a redirected file (not a terminal, not `/dev/null`).
fn stdin_is_piped() -> bool {
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt as _;
        std::fs::metadata("/dev/stdin").map(|m| m.file_type().is_fifo() || m.file_type().is_file()).unwrap_or(false)
    }
    #[cfg(not(unix))]
    {
        false
    }
}

fn solve_command(file: Option<&str>, pretty: bool, channels: bool, quiet: bool) -> ExitCode {
    // `echo '{...}' | isac-uav solve` reads the pipe, as if `-` had been given; an empty pipe or
    // a terminal means the preset.
    let (file, name) = match file {
        None if stdin_is_piped() => (Some("-"), "stdin"),
        Some("-") => (Some("-"), "stdin"),
        Some(f) => (Some(f), f),
        None => (None, "the preset"),
    };
    let mut text = match read_input(file) {
        Ok(t) => t,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(2);
        }
    };
    if file == Some("-") && text.trim().is_empty() {
        eprintln!("note: stdin is empty and no scenario file was given: solving the paper preset");
        text = "{}".into();
    }
    let scenario = match model::parse_scenario(&text) {
        Ok(s) => s,
        Err(ScenarioError::Malformed(m)) => {
            eprintln!("error: {name}: malformed JSON (scenarios are read as JSON only): {m}");
            return ExitCode::from(2);
        }
        Err(ScenarioError::Invalid(errors)) => {
            eprintln!("error: invalid scenario ({} problem{}):", errors.len(), if errors.len() == 1 { "" } else { "s" });
            for e in errors {
                eprintln!("  {e}");
            }
            return ExitCode::from(2);
        }
    };
    // A command-line solve has the machine to itself: the bound and the starts use every core.
    let control = Control::new(scenario.solver.time_limit_s).with_threads(Control::all_cores());
    let mut status = crate::progress::SolveStatus::start(quiet);
    let result = solver::solve(&scenario, &control, &mut status, ReportOptions { include_channels: channels });
    status.finish(&result);
    print_json(&result, pretty)
}
