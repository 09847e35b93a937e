//! `isac-uav bench`: wall-clock timings of whole solves, printed as Markdown tables.
//!
//! Each case is solved `repeats` times after one warm-up; the median is reported together
//! with the objective and iteration count, so a speed-up that changes the answer is visible.
//! At a terminal a progress bar over every solve (warm-ups included) runs on stderr.

/// `println!` for a benchmark that streams its table: when stdout is closed
/// (`isac-uav bench | head`) the run ends quietly, as Unix tools do, instead of panicking. The
/// progress bar is lifted while the line is written, so the two do not tear each other when
/// stdout and stderr are the same terminal.
macro_rules! out {
    ($bar:expr) => { out!($bar, "") };
    ($bar:expr, $($arg:tt)*) => {{
        use std::io::Write as _;
        let written = $bar.suspend(|| {
            let mut stdout = std::io::stdout().lock();
            writeln!(stdout, $($arg)*).and_then(|()| stdout.flush())
        });
        if written.is_err() {
            std::process::exit(0);
        }
    }};
}

use std::process::ExitCode;
use std::time::Instant;

use crate::model::parse_scenario;
use crate::progress::{Progress, SolvesBar};
use crate::solver::{solve, Control, NoObserver, ReportOptions, SolveResult};

#[derive(Debug, Clone, clap::Args)]
pub struct BenchArgs {
    /// Timed runs per case (after one warm-up); the median is reported.
    #[arg(long, default_value_t = 11)]
    pub repeats: usize,
    /// Timed runs per cell of the scaling table.
    #[arg(long, default_value_t = 3)]
    pub table_repeats: usize,
    /// Skip the S × Nt scaling table.
    #[arg(long)]
    pub no_table: bool,
    /// Threads per solve (`solver::Control::threads`); default: all cores.
    #[arg(long)]
    pub threads: Option<usize>,
    /// Solves in the Monte Carlo throughput sweep (0 skips it).
    #[arg(long, default_value_t = 1000)]
    pub monte_carlo_solves: usize,
    /// Random multi-device layouts per row of the bound-gap table (0 skips it).
    #[arg(long, default_value_t = 30)]
    pub gap_layouts: usize,
    #[command(flatten)]
    pub quiet: crate::progress::QuietArg,
    /// Far-apart layouts per K in the gap table (issue 18's class; 0 skips them).
    #[arg(long, default_value_t = 10)]
    pub far_layouts: usize,
    /// Layouts per `max_min` row of the gap table that are also compared with the longer run
    /// (`solver::multi::longer_run`, seconds each).
    #[arg(long, default_value_t = 10)]
    pub reference_layouts: usize,
    /// Only the multi-device cases and tables.
    #[arg(long)]
    pub devices_only: bool,
    /// Only the sensing-stream pairs (each case with and without the stream, in turn).
    #[arg(long)]
    pub stream_only: bool,
    /// Only the CRB pairs (MODEL.md §11: each Γ's rate solve and the CRB solve at the matching
    /// limit ε(Γ), in turn).
    #[arg(long)]
    pub crb_only: bool,
}

struct Timing {
    median_ms: f64,
    min_ms: f64,
    result: SolveResult,
}

/// Solves one [`time_case`] makes: a warm-up and at least one timed run.
fn solves_per_case(repeats: usize) -> usize {
    1 + repeats.max(1)
}

fn time_case(bar: &SolvesBar, label: &str, text: &str, repeats: usize, threads: usize) -> Timing {
    let sc = parse_scenario(text).expect("benchmark scenarios are valid");
    let run = |i: usize| {
        bar.solve_started(format_args!("{label} · {}", if i == 0 { "warm-up".to_string() } else { format!("run {i}/{}", repeats.max(1)) }));
        let control = Control::new(sc.solver.time_limit_s).with_threads(threads);
        let t = Instant::now();
        let r = solve(&sc, &control, &mut NoObserver, ReportOptions::default());
        let ms = t.elapsed().as_secs_f64() * 1e3;
        bar.solve_finished();
        (ms, r)
    };
    let (_, result) = run(0);
    let mut ms: Vec<f64> = (1..solves_per_case(repeats)).map(|i| run(i).0).collect();
    ms.sort_by(f64::total_cmp);
    Timing { median_ms: ms[ms.len() / 2], min_ms: ms[0], result }
}

fn row(bar: &SolvesBar, name: &str, t: &Timing) {
    let r = &t.result;
    out!(
        bar,
        "| {name} | {:.1} | {:.1} | {:?} | {} | {:.4} | {} |",
        t.median_ms,
        t.min_ms,
        r.status,
        r.iterations,
        r.metrics.objective_bps_hz,
        r.upper_bound_bps_hz.map_or("-".to_string(), |u| format!("{u:.4}")),
    );
}

/// The single-device cases: name, scenario, timed runs.
fn cases(args: &BenchArgs) -> [(&'static str, &'static str, usize); 10] {
    [
        ("Rician preset, joint, with bound (the main job)", r#"{}"#, args.repeats),
        ("Rician preset, joint, no bound", r#"{"solver":{"upper_bound":false}}"#, args.repeats),
        (
            "Rician S=1000 Nt=64, joint, no bound",
            r#"{"time":{"slots":1000},"uav":{"tx_antennas":64},"solver":{"upper_bound":false}}"#,
            3,
        ),
        ("LoS preset, joint, no bound", r#"{"channel":{"model":"los"},"solver":{"upper_bound":false}}"#, args.repeats),
        (
            "LoS preset, ao (SCA beams)",
            r#"{"channel":{"model":"los"},"solver":{"algorithm":"ao","beamforming":"sca","upper_bound":false}}"#,
            args.repeats.min(5),
        ),
        ("LoS preset, joint, with bound", r#"{"channel":{"model":"los"}}"#, args.repeats),
        ("LoS preset, ao (exact beams)", r#"{"channel":{"model":"los"},"solver":{"algorithm":"ao","upper_bound":false}}"#, args.repeats.min(5)),
        (
            "LoS S=1000 Nt=64, joint, no bound",
            r#"{"channel":{"model":"los"},"time":{"slots":1000},"uav":{"tx_antennas":64},"solver":{"upper_bound":false}}"#,
            3,
        ),
        // MODEL.md §9: the targets of issue 15 are 2 s (LoS) and 10 s (Rician).
        ("LoS preset, 1 m target disc, joint, with bound", r#"{"channel":{"model":"los"},"target":{"uncertainty_m":1}}"#, 3),
        ("Rician preset, 1 m target disc, joint, with bound", r#"{"target":{"uncertainty_m":1}}"#, 3),
    ]
}

/// The sensing stream's speed targets of issue 27: each case with one stream and with the
/// stream (MODEL.md §10), solved in turn in the same run. Name, scenario without the stream,
/// timed runs of each.
fn stream_pairs(args: &BenchArgs) -> [(&'static str, &'static str, usize); 6] {
    [
        ("Rician preset, joint, with bound (the main job)", r#"{}"#, args.repeats),
        ("LoS preset (Γ = 5), joint, with bound", r#"{"channel":{"model":"los"}}"#, args.repeats),
        ("LoS preset, Γ = 10, joint, with bound", r#"{"channel":{"model":"los"},"sensing":{"min_rate_bps_hz":10}}"#, args.repeats),
        ("LoS preset, Γ = 15, joint, with bound", r#"{"channel":{"model":"los"},"sensing":{"min_rate_bps_hz":15}}"#, args.repeats),
        ("LoS preset, ao (exact beams)", r#"{"channel":{"model":"los"},"solver":{"algorithm":"ao","upper_bound":false}}"#, args.repeats.min(5)),
        ("LoS preset, 1 m target disc, joint, with bound", r#"{"channel":{"model":"los"},"target":{"uncertainty_m":1}}"#, 3),
    ]
}

/// `text` with `uav.sensing_stream` set.
fn with_stream(text: &str) -> String {
    let mut v: serde_json::Value = serde_json::from_str(text).expect("benchmark scenarios are JSON");
    v.as_object_mut().expect("an object").entry("uav").or_insert_with(|| serde_json::json!({}))["sensing_stream"] = serde_json::Value::Bool(true);
    v.to_string()
}

/// The stream pairs: one stream and the stream solved alternately (after a warm-up of each),
/// so that the machine's drift falls on both; the medians, their ratio and both objectives.
fn stream_cases(bar: &SolvesBar, args: &BenchArgs, threads: usize) {
    titled_table(
        bar,
        "Sensing stream (MODEL.md §10) against one stream, solved in turn:",
        &["case", "one stream ms", "with the stream ms", "ratio", "one stream bps/Hz", "with the stream bps/Hz", "stream's bound bps/Hz"],
    );
    for (name, text, repeats) in stream_pairs(args) {
        let stream = with_stream(text);
        let (one, two) = time_pair(bar, name, text, &stream, repeats, threads);
        let bound = two.result.upper_bound_bps_hz.map_or("-".to_string(), |u| format!("{u:.4}"));
        let after = [format!("{:.4}", one.result.metrics.objective_bps_hz), format!("{:.4}", two.result.metrics.objective_bps_hz), bound];
        out!(bar, "{}", pair_row(name, &[], &one, &two, &after));
    }
}

/// Γ (bps/Hz) of the CRB pairs: Fig. 6's three.
const CRB_GAMMAS_BPS_HZ: [f64; 3] = [5.0, 10.0, 15.0];

/// The preset with channel model `model`, a sensing requirement and the bound on or off.
fn channel_with(model: &str, sensing: serde_json::Value, bound: bool) -> String {
    serde_json::json!({"channel": {"model": model}, "sensing": sensing, "solver": {"upper_bound": bound}}).to_string()
}

/// The CRB issue's speed target: a single-stream CRB solve (MODEL.md §11) costs no more than
/// the rate solve of the same scenario. At each Γ the LoS preset's rate solve against the CRB
/// solve at `ε(Γ)`, the limit a beam meeting Γ exactly at the hover point has
/// ([`crate::reproduce::matched_crb`], one `hover` solve, not timed), alternated; with the bound
/// (what `solve` runs by default) and without it (the design alone). Then the same at the first
/// and the last Γ on the Rician preset (the main job), where the CRB's beam step has three
/// vectors ([`crate::solver::split_beam`]), with the LoS preset's `ε(Γ)`.
fn crb_cases(bar: &SolvesBar, args: &BenchArgs, threads: usize) {
    bar.stage("CRB");
    titled_table(
        bar,
        "CRB limit (MODEL.md §11) against the sensing rate, LoS preset (then the Rician preset), solved in turn:",
        &["case", "ε(Γ) °", "rate ms", "CRB ms", "ratio", "rate bps/Hz", "CRB bps/Hz", "CRB design's min sensing rate bps/Hz", "rate iterations", "CRB iterations"],
    );
    let rician = [CRB_GAMMAS_BPS_HZ[0], CRB_GAMMAS_BPS_HZ[CRB_GAMMAS_BPS_HZ.len() - 1]].map(|g| ("rician", g));
    for (model, gamma) in CRB_GAMMAS_BPS_HZ.iter().map(|&g| ("los", g)).chain(rician) {
        let eps_deg = match crate::reproduce::matched_crb(bar, gamma) {
            Ok(Some(m)) => m.crb_deg,
            Ok(None) => {
                out!(bar, "| Γ = {gamma}: hover infeasible, no ε | | | | | | | | | |");
                continue;
            }
            Err(e) => {
                out!(bar, "| Γ = {gamma}: {e} | | | | | | | | | |");
                continue;
            }
        };
        for bound in [true, false] {
            let rate = channel_with(model, serde_json::json!({"min_rate_bps_hz": gamma}), bound);
            let crb = channel_with(model, serde_json::json!({"max_angle_crb_deg": eps_deg}), bound);
            let name = format!("{}Γ = {gamma}, joint, {}", if model == "rician" { "Rician, " } else { "" }, if bound { "with bound" } else { "no bound" });
            let (r, c) = time_pair_labelled(bar, &name, (&rate, "rate"), (&crb, "CRB"), args.repeats, threads);
            let after = [
                format!("{:.4}", r.result.metrics.objective_bps_hz),
                format!("{:.4}", c.result.metrics.objective_bps_hz),
                format!("{:.3}", c.result.metrics.min_sensing_rate_bps_hz),
                r.result.iterations.to_string(),
                c.result.iterations.to_string(),
            ];
            out!(bar, "{}", pair_row(&name, &[format!("{eps_deg:.5}")], &r, &c, &after));
        }
    }
}

/// Solves [`crb_cases`] makes: a `hover` solve per case (LoS at every Γ, Rician at two), then two pairs.
fn crb_solves(args: &BenchArgs) -> usize {
    (CRB_GAMMAS_BPS_HZ.len() + 2) * (1 + 2 * 2 * solves_per_case(args.repeats))
}

/// A table row of a timed pair: its name, the `before` cells, both medians (ms) and their
/// ratio, then the `after` cells.
fn pair_row(name: &str, before: &[String], one: &Timing, two: &Timing, after: &[String]) -> String {
    let timings = [format!("{:.1}", one.median_ms), format!("{:.1}", two.median_ms), format!("{:.2}", two.median_ms / one.median_ms)];
    let cells: Vec<&str> = std::iter::once(name).chain(before.iter().chain(&timings).chain(after).map(String::as_str)).collect();
    format!("| {} |", cells.join(" | "))
}

/// Two scenarios timed alternately: a warm-up of each, then `repeats` runs of each in turn.
fn time_pair(bar: &SolvesBar, label: &str, a: &str, b: &str, repeats: usize, threads: usize) -> (Timing, Timing) {
    time_pair_labelled(bar, label, (a, "one stream"), (b, "with the stream"), repeats, threads)
}

/// [`time_pair`] with the progress bar's names of the two sides.
fn time_pair_labelled(bar: &SolvesBar, label: &str, (a, a_name): (&str, &str), (b, b_name): (&str, &str), repeats: usize, threads: usize) -> (Timing, Timing) {
    let (sa, sb) = (parse_scenario(a).expect("valid"), parse_scenario(b).expect("valid"));
    let run = |sc: &crate::model::Scenario, what: &str| {
        bar.solve_started(format_args!("{label} · {what}"));
        let control = Control::new(sc.solver.time_limit_s).with_threads(threads);
        let t = Instant::now();
        let r = solve(sc, &control, &mut NoObserver, ReportOptions::default());
        let ms = t.elapsed().as_secs_f64() * 1e3;
        bar.solve_finished();
        (ms, r)
    };
    let (_, ra) = run(&sa, &format!("{a_name}, warm-up"));
    let (_, rb) = run(&sb, &format!("{b_name}, warm-up"));
    let (mut ta, mut tb) = (Vec::new(), Vec::new());
    for _ in 0..repeats.max(1) {
        ta.push(run(&sa, a_name).0);
        tb.push(run(&sb, b_name).0);
    }
    let timing = |mut ms: Vec<f64>, result: SolveResult| {
        ms.sort_by(f64::total_cmp);
        Timing { median_ms: ms[ms.len() / 2], min_ms: ms[0], result }
    };
    (timing(ta, ra), timing(tb, rb))
}

/// Rows and columns of the S × Nt scaling table.
const SCALING_SLOTS: [usize; 3] = [50, 200, 1000];
const SCALING_TX_ANTENNAS: [usize; 3] = [4, 16, 64];
/// Rows and columns of the S × K table.
const DEVICE_SLOTS: [usize; 2] = [50, 200];
const DEVICE_COUNTS: [usize; 4] = [2, 4, 8, 16];
/// The two multi-device rows of the main table: devices, slots, bound, timed runs.
fn device_rows(args: &BenchArgs) -> [(&'static str, usize, usize, bool, usize); 2] {
    [
        ("LoS K=4 (ring) S=50 Nt=16, joint, with bound", 4, 50, true, args.repeats),
        ("LoS K=16 (ring) S=200 Nt=16, joint, no bound", 16, 200, false, 3),
    ]
}
/// Objectives and device counts of the bound-gap table.
const GAP_OBJECTIVES: [&str; 2] = ["max_min", "weighted_sum"];
const GAP_DEVICE_COUNTS: std::ops::RangeInclusive<usize> = 2..=4;

/// Every solve [`run`] makes, from the same tables it loops over: the progress bar's total.
fn planned_solves(args: &BenchArgs) -> usize {
    let main: usize = cases(args).iter().map(|c| solves_per_case(c.2)).sum::<usize>()
        + device_rows(args).iter().map(|r| solves_per_case(r.4)).sum::<usize>();
    let tables = if args.no_table {
        0
    } else {
        (SCALING_SLOTS.len() * SCALING_TX_ANTENNAS.len() + DEVICE_SLOTS.len() * DEVICE_COUNTS.len()) * solves_per_case(args.table_repeats)
    };
    // The longer runs of the gap table are not counted: they only lengthen the ETA's steps.
    let gaps = GAP_OBJECTIVES.len() * GAP_DEVICE_COUNTS.count() * args.gap_layouts + GAP_DEVICE_COUNTS.count() * args.far_layouts;
    let monte_carlo = if args.monte_carlo_solves > 0 { 2 * monte_carlo_realizations(args.monte_carlo_solves) } else { 0 };
    let stream: usize = stream_pairs(args).iter().map(|c| 2 * solves_per_case(c.2)).sum();
    if args.stream_only {
        return stream;
    }
    let crb = crb_solves(args);
    if args.crb_only {
        return crb;
    }
    main + tables + gaps + monte_carlo + stream + crb
}

pub fn run(args: BenchArgs) -> ExitCode {
    let threads = args.threads.unwrap_or_else(Control::all_cores).max(1);
    let bar = SolvesBar::new(planned_solves(&args), args.quiet.quiet);
    out!(bar, "Threads per solve: {threads}\n");
    if args.stream_only {
        stream_cases(&bar, &args, threads);
        bar.finish();
        return ExitCode::SUCCESS;
    }
    if args.crb_only {
        crb_cases(&bar, &args, threads);
        bar.finish();
        return ExitCode::SUCCESS;
    }
    out!(bar, "| case | median ms | min ms | status | iterations | objective bps/Hz | bound bps/Hz |");
    out!(bar, "|---|---|---|---|---|---|---|");
    if args.devices_only {
        multi_device_cases(&bar, &args, threads);
        bar.finish();
        return ExitCode::SUCCESS;
    }
    bar.stage("cases");
    for (name, text, repeats) in cases(&args) {
        row(&bar, name, &time_case(&bar, name, text, repeats, threads));
    }
    ao_step_statistics(&bar);
    multi_device_cases(&bar, &args, threads);
    stream_cases(&bar, &args, threads);
    crb_cases(&bar, &args, threads);
    if args.monte_carlo_solves > 0 {
        monte_carlo_throughput(&bar, args.monte_carlo_solves);
    }
    if !args.no_table {
        bar.stage("S × Nt");
        table_head(&bar, "Scaling, LoS preset geometry, `joint`, no bound: median ms (iterations)", "S \\ Nt", &SCALING_TX_ANTENNAS);
        for slots in SCALING_SLOTS {
            let cells: Vec<String> = SCALING_TX_ANTENNAS
                .iter()
                .map(|nt| {
                    let text = format!(
                        r#"{{"channel":{{"model":"los"}},"time":{{"slots":{slots}}},"uav":{{"tx_antennas":{nt}}},"solver":{{"upper_bound":false}}}}"#
                    );
                    let t = time_case(&bar, &format!("S = {slots}, Nt = {nt}"), &text, args.table_repeats, threads);
                    format!("{:.1} ({})", t.median_ms, t.result.iterations)
                })
                .collect();
            out!(bar, "| {slots} | {} |", cells.join(" | "));
        }
    }
    bar.finish();
    ExitCode::SUCCESS
}

/// What `ao`'s steps did on the LoS preset, with exact and with SCA beams: one run each from the
/// projected straight line, as `solver::ao::Ao` counts them (`AoStats`). A diagnostic row, not a
/// check (it was a test that only asked for one accepted trajectory step); its two solves are
/// not among the bar's.
fn ao_step_statistics(bar: &SolvesBar) {
    use crate::channel::ChannelField;
    use crate::model::System;
    use crate::solver::ao::Ao;
    use crate::solver::region::{straight_line, FeasibleRegion};
    use crate::solver::slot::{BeamRule, Nominal};
    use crate::solver::{drive, Ascent};
    bar.stage("ao steps");
    titled_table(
        bar,
        "`ao` on the LoS preset, one run each from the projected straight line: its steps (`AoStats`)",
        &["beams", "objective bps/Hz", "iterations", "ms", "trajectory solves", "accepted", "failed", "SCA solves", "accepted"],
    );
    for beam in ["exact", "sca"] {
        let text = format!(r#"{{"channel":{{"model":"los"}},"solver":{{"algorithm":"ao","beamforming":"{beam}","upper_bound":false}}}}"#);
        let sc = parse_scenario(&text).expect("the benchmark case is valid");
        let sys = System::new(&sc);
        let field = ChannelField::new(&sys);
        let control = Control::new(600.0);
        let region = FeasibleRegion::new(&field).expect("the LoS preset is feasible");
        let line = region.project(&straight_line(&sys), &control).expect("the straight line projects");
        let t = Instant::now();
        let problem = Nominal::new(&field, BeamRule::Exact);
        let mut ao = Ao::new(&problem, &region, sys.beamforming, line).expect("ao starts");
        let (_, history) = drive(&mut ao, sys.max_iterations, sys.tolerance, &control, &mut NoObserver);
        let ms = 1e3 * t.elapsed().as_secs_f64();
        let st = ao.stats;
        out!(
            bar,
            "| {beam} | {:.6} | {} | {ms:.0} | {} | {} | {} | {} | {} |",
            ao.objective(),
            history.len() - 1,
            st.trajectory_solves,
            st.trajectory_accepted,
            st.trajectory_failed_solves,
            st.sca_solves,
            st.sca_accepted
        );
    }
}

/// The title and header of a scaling table whose columns are `columns`.
fn table_head(bar: &SolvesBar, title: &str, corner: &str, columns: &[usize]) {
    let names: Vec<String> = std::iter::once(corner.to_string()).chain(columns.iter().map(|c| c.to_string())).collect();
    titled_table(bar, title, &names.iter().map(String::as_str).collect::<Vec<_>>());
}

/// A blank line, `title`, a blank line, then a Markdown table's header of `columns`.
fn titled_table(bar: &SolvesBar, title: &str, columns: &[&str]) {
    out!(bar);
    out!(bar, "{title}");
    out!(bar);
    out!(bar, "| {} |", columns.join(" | "));
    out!(bar, "|{}", "---|".repeat(columns.len()));
}

/// A multi-device scenario (MODEL.md §8): `k_count` devices on a 15 m ring around the preset
/// device, LoS, `max_min`.
fn ring_scenario(k_count: usize, slots: usize, bound: bool) -> String {
    serde_json::json!({
        "channel": {"model": "los"},
        "time": {"slots": slots},
        "devices": crate::model::defaults::device_ring(k_count, 15.0),
        "solver": {"upper_bound": bound}
    })
    .to_string()
}

/// Seeded random layouts: `k_count` devices uniform in the box [−10, 70] × [−10, 50] m, random
/// weights in [0.5, 2], LoS, the preset otherwise.
fn random_layout(k_count: usize, seed: u64, objective: &str) -> String {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let devices: Vec<serde_json::Value> = (0..k_count)
        .map(|_| serde_json::json!({"position_m": [rng.random_range(-10.0..70.0), rng.random_range(-10.0..50.0)], "weight": rng.random_range(0.5..2.0)}))
        .collect();
    serde_json::json!({"channel": {"model": "los"}, "objective": objective, "devices": devices}).to_string()
}

/// Several devices: the two targets of issue 10, the K·S scaling, and the gap to the fact-8
/// bound over seeded random layouts.
fn multi_device_cases(bar: &SolvesBar, args: &BenchArgs, threads: usize) {
    for (name, k_count, slots, bound, repeats) in device_rows(args) {
        row(bar, name, &time_case(bar, name, &ring_scenario(k_count, slots, bound), repeats, threads));
    }
    if !args.no_table {
        bar.stage("S × K");
        table_head(bar, "Scaling with devices, LoS, ring of 15 m, `joint` (`max_min`), no bound: median ms (iterations)", "S \\ K", &DEVICE_COUNTS);
        for slots in DEVICE_SLOTS {
            let cells: Vec<String> = DEVICE_COUNTS
                .iter()
                .map(|&k| {
                    let t = time_case(bar, &format!("S = {slots}, K = {k}"), &ring_scenario(k, slots, false), args.table_repeats, threads);
                    format!("{:.1} ({})", t.median_ms, t.result.iterations)
                })
                .collect();
            out!(bar, "| {slots} | {} |", cells.join(" | "));
        }
    }
    if args.gap_layouts > 0 || args.far_layouts > 0 {
        bar.stage("bound gap");
        out!(bar);
        out!(
            bar,
            "Gap of `joint` to the fact-8 bound and to the longer run (`multi::longer_run`: more starts, tolerance 1e-9), relative: (bound − objective)/bound, (longer − objective)/longer; random layouts: {} per row, the first {} of each `max_min` row with the longer run; far apart: {} per K, all with it",
            args.gap_layouts, args.reference_layouts, args.far_layouts
        );
        out!(bar);
        out!(bar, "| layouts | objective | K | n | to bound: median | 90th pct | max | n | to longer run: median | max |");
        out!(bar, "|---|---|---|---|---|---|---|---|---|---|");
        for objective in GAP_OBJECTIVES {
            for k in GAP_DEVICE_COUNTS {
                let references = if objective == "max_min" { args.reference_layouts } else { 0 };
                let texts: Vec<String> = (0..args.gap_layouts as u64).map(|seed| random_layout(k, 1000 * k as u64 + seed, objective)).collect();
                gap_row(bar, "random", objective, k, &texts, references, threads);
            }
        }
        for k in GAP_DEVICE_COUNTS {
            let texts: Vec<String> = (0..args.far_layouts as u64).map(|seed| far_apart_layout(k, 1000 * k as u64 + seed)).collect();
            gap_row(bar, "far apart", "max_min", k, &texts, texts.len(), threads);
        }
    }
}

/// Issue 18's class: `k_count` devices at least 70 m apart in [−30, 130] × [−70, 70] m around a
/// 100 m route, weights in [0.5, 2], a slow UAV (20 m/s, 30 slots of 0.5 s: 10 m per slot),
/// LoS, Γ = 4 bps/Hz, `max_min`. Travel dominates, so many optima have every device active.
pub fn far_apart_layout(k_count: usize, seed: u64) -> String {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut points: Vec<[f64; 2]> = Vec::new();
    while points.len() < k_count {
        let p = [rng.random_range(-30.0..130.0), rng.random_range(-70.0..70.0)];
        if points.iter().all(|q| (p[0] - q[0]).hypot(p[1] - q[1]) >= 70.0) {
            points.push(p);
        }
    }
    let devices: Vec<serde_json::Value> = points.iter().map(|p| serde_json::json!({"position_m": p, "weight": rng.random_range(0.5..2.0)})).collect();
    serde_json::json!({
        "channel": {"model": "los"}, "objective": "max_min", "devices": devices,
        "uav": {"start_m": [0, 0], "end_m": [100, 0], "max_speed_mps": 20},
        "time": {"slots": 30, "slot_duration_s": 0.5},
        "sensing": {"min_rate_bps_hz": 4}
    })
    .to_string()
}

/// One row of the gap table: `joint` with bound on every layout, the longer run on the first
/// `references`.
fn gap_row(bar: &SolvesBar, class: &str, objective: &str, k: usize, texts: &[String], references: usize, threads: usize) {
    let mut to_bound = Vec::new();
    let mut to_longer = Vec::new();
    for (i, text) in texts.iter().enumerate() {
        let sc = parse_scenario(text).expect("valid layout");
        let control = || Control::new(600.0).with_threads(threads);
        bar.solve_started(format_args!("{class} {objective}, K = {k}, layout {i}"));
        let r = solve(&sc, &control(), &mut NoObserver, ReportOptions::default());
        bar.solve_finished();
        let value = r.metrics.objective_bps_hz;
        if let Some(ub) = r.upper_bound_bps_hz.filter(|&ub| ub > 0.0) {
            to_bound.push((ub - value) / ub);
        }
        if i < references {
            if let Some((_, longer)) = crate::solver::multi::longer_run(&sc, &control()) {
                let best = longer.max(value);
                if best > 0.0 {
                    to_longer.push((best - value) / best);
                }
            }
        }
    }
    let pct = |v: &mut Vec<f64>, p: f64| -> String {
        v.sort_by(f64::total_cmp);
        if v.is_empty() {
            return "-".into();
        }
        format!("{:.2}%", v[((v.len() - 1) as f64 * p).round() as usize] * 100.0)
    };
    out!(
        bar,
        "| {class} | {objective} | {k} | {} | {} | {} | {} | {} | {} | {} |",
        to_bound.len(),
        pct(&mut to_bound, 0.5),
        pct(&mut to_bound, 0.9),
        pct(&mut to_bound, 1.0),
        to_longer.len(),
        pct(&mut to_longer, 0.5),
        pct(&mut to_longer, 1.0)
    );
}

/// A Monte Carlo sweep of `solves` Rician solves (`joint`, no bound; Γ = 5 and 10 bps/Hz,
/// `solves/2` channel draws each) on all cores, one solve per thread at a time, as `sweep` runs
/// it offline. Prints solves/s and the two means with their 95% intervals.
/// Channel draws per value of the Monte Carlo sweep of `solves` solves.
fn monte_carlo_realizations(solves: usize) -> usize {
    (solves / 2).clamp(1, crate::sweep::MAX_REALIZATIONS)
}

fn monte_carlo_throughput(bar: &SolvesBar, solves: usize) {
    bar.stage("Monte Carlo");
    let realizations = monte_carlo_realizations(solves);
    let request = crate::sweep::SweepRequest {
        base: serde_json::json!({"solver": {"upper_bound": false}}),
        parameter: "sensing.min_rate_bps_hz".into(),
        values: vec![serde_json::json!(5), serde_json::json!(10)],
        algorithms: vec![crate::model::Algorithm::Joint],
        realizations,
    };
    let plan = crate::sweep::plan(&request).expect("the benchmark sweep is valid");
    let cores = Control::all_cores();
    let t = Instant::now();
    let result = crate::sweep::run_offline_with(&plan, cores, bar);
    let secs = t.elapsed().as_secs_f64();
    let n = 2 * realizations;
    out!(bar);
    out!(
        bar,
        "Monte Carlo sweep: {n} Rician solves (joint, no bound, Γ = 5 and 10, {realizations} draws each) on {cores} threads in {secs:.1} s: {:.1} solves/s",
        n as f64 / secs
    );
    for p in &result.points {
        let ci = p.statistics.as_ref().and_then(|s| s.avg_secrecy_rate_bps_hz.ci95).unwrap_or(0.0);
        out!(bar, "  Γ = {}: {:.4} ± {:.4} bps/Hz (95% CI)", p.value, p.avg_secrecy_rate_bps_hz, ci);
    }
}
