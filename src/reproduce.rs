//! `isac-uav reproduce`: the paper's numerical section (Figs. 2, 6, 7, 8) on the preset of
//! MODEL.md §5, Fig. 7's CRB schemes (§11), Fig. 6 with the sensing stream (§10), several
//! devices (§8) and robust designs (§9), written as `reproduction.md` with SVG figures. Every number in the document is
//! computed by this run; the discussion text only interprets them.

use std::fmt::Write as _;
use std::path::Path;

use serde_json::{json, Value};

use crate::model::{parse_scenario_value, Algorithm, Scenario};
use crate::plot;
use crate::progress::Progress;
use crate::solver::{solve, Control, NoObserver, ReportOptions, SolveResult, Status};
use crate::sweep::{self, SweepRequest, SweepResult};

/// The paper's reported average secrecy rates for Fig. 6 (Γ = 5, 10, 15 bps/Hz).
const PAPER_FIG6: [(f64, f64); 3] = [(5.0, 15.7), (10.0, 11.3), (15.0, 6.6)];

fn scenario(v: Value) -> Result<Scenario, String> {
    parse_scenario_value(v).map_err(|e| e.to_string())
}

fn solve_one(progress: &dyn Progress, v: Value) -> Result<(Scenario, SolveResult), String> {
    progress.solve_started(format_args!("{v}"));
    let sc = scenario(v)?;
    let control = Control::new(sc.solver.time_limit_s).with_threads(Control::all_cores());
    let r = solve(&sc, &control, &mut NoObserver, ReportOptions::default());
    progress.solve_finished();
    Ok((sc, r))
}

/// Channel draws behind every Rician Monte Carlo average (seeds 1..=100).
const REALIZATIONS: usize = 100;

/// Solves [`run`] makes (every seed of a sweep, every single solve, and each run of `joint`'s
/// starts alone count one): the progress bar's total. Keep it in step with `run`; a miss only
/// skews the ETA (the bar closes at the count reached).
pub fn planned_solves() -> usize {
    let algorithms = sweep::all_algorithms().len();
    let fig2 = 4 * 2; // four powers, joint and ao + SCA
    let fig6 = PAPER_FIG6.len() * (1 + REALIZATIONS + 1); // Rician, its Monte Carlo sweep, LoS
    let fig7 = 5 * algorithms * (REALIZATIONS + 1); // five slot counts, Rician Monte Carlo and LoS
    let fig8 = 12 * algorithms * (REALIZATIONS + 1); // twelve Γ, Rician Monte Carlo and LoS
    let devices = 2 * 6 * 3 + 3 + 5; // objectives × K × algorithms, K = 3 again, starts alone for K ≥ 2
    let robust = 1 + ROBUST_RADII_M.len() + 1; // the nominal design, the robust ones, the eavesdropper case
    // Fig. 8's Γ with the stream: three designs, Rician Monte Carlo and LoS, the two Γ = 15 LoS
    // solves behind the per-slot and beam pattern figures, and Fig. 6's three LoS trajectories
    // with the stream (the single-stream designs are Fig. 8's and Fig. 6's own runs).
    let stream = fig8_gammas().len() * STREAM_DESIGNS.len() * (REALIZATIONS + 1) + 2 + PAPER_FIG6.len();
    // MODEL.md §11: `hover` and the CRB design at each Γ where the rate design is feasible (the
    // rate design is Fig. 8's own run), both designs again with the sensing stream, and both on
    // the Rician preset.
    let crb = 6 * crb_gammas().into_iter().filter(|&g| los_rate_feasible(g)).count();
    fig2 + fig6 + fig7 + fig8 + devices + robust + stream + crb
}

fn run_sweep(progress: &dyn Progress, base: Value, parameter: &str, values: Vec<Value>) -> Result<SweepResult, String> {
    run_sweep_mc(progress, base, parameter, values, sweep::all_algorithms(), 1)
}

fn run_sweep_mc(progress: &dyn Progress, base: Value, parameter: &str, values: Vec<Value>, algorithms: Vec<Algorithm>, realizations: usize) -> Result<SweepResult, String> {
    let req = SweepRequest { base, parameter: parameter.into(), values, algorithms, realizations };
    let plan = sweep::plan(&req).map_err(|e| format!("{e:?}"))?;
    let threads = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    Ok(sweep::run_offline_with(&plan, threads, progress))
}

/// Column name of an algorithm in the tables (`ao` runs with its default `exact` beam step).
fn column(a: Algorithm) -> String {
    match a {
        Algorithm::Ao => "ao (exact beams)".into(),
        other => other.as_str().into(),
    }
}

/// One cell: `mean ± 95% half-width` (Monte Carlo) or the single value; `infeasible` when every
/// draw is; the number of infeasible draws when only some are.
fn cell(p: &sweep::SweepPoint) -> String {
    if p.status == Status::Infeasible {
        return "infeasible".into();
    }
    match &p.statistics {
        None => format!("{:.3}", p.avg_secrecy_rate_bps_hz),
        Some(st) => {
            let ci = st.avg_secrecy_rate_bps_hz.ci95.unwrap_or(0.0);
            let missing = st.realizations - st.counted;
            let note = if missing > 0 { format!(" ({missing} infeasible)") } else { String::new() };
            format!("{:.3} ± {:.3}{note}", p.avg_secrecy_rate_bps_hz, ci)
        }
    }
}

/// Rician Monte Carlo columns beside the LoS ones, one row per swept value.
fn mc_table(rician: &SweepResult, los: &SweepResult, unit: &str) -> String {
    let mut values: Vec<Value> = Vec::new();
    for p in &rician.points {
        if !values.contains(&p.value) {
            values.push(p.value.clone());
        }
    }
    let algs = sweep::all_algorithms();
    let header: Vec<String> = algs
        .iter()
        .map(|&a| format!("{} Rician", column(a)))
        .chain(algs.iter().map(|&a| format!("{} LoS", column(a))))
        .collect();
    let mut s = format!("| {} ({unit}) | {} |\n|---|{}\n", rician.parameter, header.join(" | "), "---|".repeat(header.len()));
    for v in &values {
        let find = |r: &SweepResult, a: Algorithm| r.points.iter().find(|p| &p.value == v && p.algorithm == a).map(cell).unwrap_or_default();
        let cells: Vec<String> = algs.iter().map(|&a| find(rician, a)).chain(algs.iter().map(|&a| find(los, a))).collect();
        let _ = writeln!(s, "| {v} | {} |", cells.join(" | "));
    }
    s
}

/// Fig. 8's sensing requirements Γ = 0, 2.5, ..., 27.5 bps/Hz.
fn fig8_gammas() -> Vec<Value> {
    (0..=11).map(|i| json!(i as f64 * 2.5)).collect()
}

/// The designs run with the sensing stream (MODEL.md §10); `mrt` is refused with it.
const STREAM_DESIGNS: [Algorithm; 3] = [Algorithm::Joint, Algorithm::Hover, Algorithm::Straight];

/// MODEL.md §10's independent reference on the LoS preset, hover over the device, at Γ = 5, 10,
/// 15 bps/Hz: (Γ, with the stream, single stream). Quoted, not computed here.
const MODEL_STREAM_REFERENCE: [(f64, f64, f64); 3] = [(5.0, 18.34, 16.42), (10.0, 18.34, 11.80), (15.0, 18.26, 6.74)];

/// A point of a sweep over Γ.
fn at(r: &SweepResult, gamma: f64, a: Algorithm) -> Option<&sweep::SweepPoint> {
    r.points.iter().find(|p| p.value.as_f64() == Some(gamma) && p.algorithm == a)
}

/// The gap of a point to the secrecy capacity on its own path: the mean over slots of
/// `C − R` (bps/Hz) and that over the mean `C`; Monte Carlo points: the means over the counted
/// draws.
fn capacity_gap(p: &sweep::SweepPoint) -> Option<(f64, f64)> {
    if p.status == Status::Infeasible {
        return None;
    }
    let c = p.avg_secrecy_capacity_bps_hz?;
    let gap = c - p.avg_secrecy_rate_bps_hz;
    Some((gap, gap / c.abs().max(1e-12)))
}

/// Three decimals, or two significant digits below 0.01 (a gap of `3.2e-5` is not `0.000`).
fn small(x: f64) -> String {
    if x.abs() >= 0.01 || x == 0.0 {
        format!("{x:.3}")
    } else {
        format!("{x:.1e}")
    }
}

/// MODEL.md §11's Fig. 7 comparison: the Γ of Fig. 8's grid with a sensing requirement (at
/// Γ = 0 there is none, so `ε = ∞` and both designs are one problem).
fn crb_gammas() -> Vec<f64> {
    fig8_gammas().iter().filter_map(Value::as_f64).filter(|&g| g > 0.0).collect()
}

/// The LoS preset, where fact 16's threshold is the CRB exactly (the comparison's main table).
fn los_preset(sensing: Value, solver: Value) -> Value {
    json!({"channel": {"model": "los"}, "sensing": sensing, "solver": solver})
}

/// Whether the LoS preset at Γ has a feasible trajectory (fact 5: one projection), so that
/// [`planned_solves`] knows, before the run, at which Γ the CRB design is solved.
fn los_rate_feasible(gamma_bps_hz: f64) -> bool {
    use crate::solver::region::{straight_line, FeasibleRegion};
    let Ok(sc) = scenario(los_preset(json!({"min_rate_bps_hz": gamma_bps_hz}), json!({}))) else { return false };
    let sys = crate::model::System::new(&sc);
    let field = crate::channel::ChannelField::new(&sys);
    let control = Control::new(sc.solver.time_limit_s);
    FeasibleRegion::new(&field).ok().and_then(|region| region.project(&straight_line(&sys), &control)).is_some()
}

/// `ε(Γ)` of MODEL.md §11's Fig. 7 comparison: the root CRB of the target's angle that a
/// single-stream beam meeting Γ with equality has at the LoS preset's hover point.
pub struct MatchedCrb {
    /// The `hover` design at Γ, which places the hover point.
    pub hover: SolveResult,
    /// A slot (0-based) the `hover` path spends at its hover point.
    pub slot: usize,
    /// `sin²θ` of the target seen from the hover point.
    pub sin2_theta: f64,
    /// `ε(Γ)` by fact 16's closed form `√(Nr / (2·L·Q·γ_s·sin²θ))`, degrees.
    pub crb_deg: f64,
    /// The root CRB of a beam meeting Γ with equality there by `solver::crb::angle_crb_rad2`
    /// (the general Fisher-information formula, not fact 16's shortcut), degrees.
    pub crb_check_deg: f64,
}

/// Solves `hover` on the LoS preset at Γ and derives [`MatchedCrb`]; `None` where `hover` is
/// infeasible (no hover point meets Γ).
pub fn matched_crb(progress: &dyn Progress, gamma_bps_hz: f64) -> Result<Option<MatchedCrb>, String> {
    use crate::channel::{angle_curvature, geometry, steering, C64};
    let (sc, hover) = solve_one(progress, los_preset(json!({"min_rate_bps_hz": gamma_bps_hz}), json!({"algorithm": "hover", "upper_bound": false})))?;
    if hover.status == Status::Infeasible {
        return Ok(None);
    }
    // The hover point is where the path stands still: the first slot that its successor repeats.
    let path = &hover.trajectory_m;
    let step_m = |s: usize| (path[s + 1][0] - path[s][0]).hypot(path[s + 1][1] - path[s][1]);
    let slot = (0..path.len().saturating_sub(1))
        .find(|&s| step_m(s) < 1e-9)
        .ok_or_else(|| format!("the hover path at Γ = {gamma_bps_hz} never stands still"))?;
    let q = path[slot];
    let target = sc.target.at(slot);
    let (_, cos_target) = geometry(q, target, sc.uav.altitude_m);
    let sin2_theta = 1.0 - cos_target * cos_target;
    let (nt, nr, spacing) = (sc.uav.tx_antennas, sc.uav.rx_antennas, sc.uav.antenna_spacing_wavelengths);
    let echo_snr = gamma_bps_hz.exp2() - 1.0;
    let q_curvature = angle_curvature(nr, spacing);
    let snapshots = f64::from(sc.sensing.snapshots);
    let crb_deg = (nr as f64 / (2.0 * snapshots * q_curvature * echo_snr * sin2_theta)).sqrt().to_degrees();
    // A beam along the target's steering vector scaled to meet the rate threshold exactly: with
    // one stream the CRB depends on the beam only through |aᴴw|² (fact 16), so any such beam
    // has the CRB of every beam meeting Γ with equality.
    let sys = crate::model::System::new(&sc);
    let field = crate::channel::ChannelField::new(&sys);
    let threshold_w = field.at(slot, q).c;
    let a = steering(nt, spacing, cos_target);
    let beam = a.map(|x| x * C64::from(threshold_w.sqrt() / nt as f64));
    let tx = crate::solver::slot::Transmission::beam(beam);
    let crb_check_deg = crate::solver::crb::angle_crb_rad2(&field, q, target, &tx).sqrt().to_degrees();
    Ok(Some(MatchedCrb { hover, slot, sin2_theta, crb_deg, crb_check_deg }))
}

/// MODEL.md §11: the paper's Fig. 7 schemes that bound the angle's CRB instead of the sensing
/// rate, against the rate design of Fig. 8 (LoS), with `ε(Γ)` from [`matched_crb`].
fn crb_section(progress: &dyn Progress, md: &mut String, write: &dyn Fn(&str, String) -> Result<(), String>, fig8_los: &SweepResult) -> Result<(), String> {
    progress.stage("Fig. 7: CRB schemes");
    let _ = write!(
        md,
        "
## Fig. 7's CRB schemes: a CRB limit in place of the sensing rate (MODEL.md §11)

The paper's Fig. 7 compares its design with schemes from the literature that bound the Cramér–Rao bound of the target's angle θ instead of a sensing rate. For each Γ of Fig. 8's grid, `ε(Γ)` is the root CRB of θ that a single-stream beam meeting Γ with equality has at the hover point of the `hover` design at Γ: by MODEL.md fact 16, `ε(Γ) = √(Nr / (2·L·Q·γ_s·sin²θ))` with `γ_s = 2^Γ − 1`, `Q = (2πδ)²·Nr(Nr² − 1)/12`, `L = 256` snapshots and `sin²θ` of the target seen from that point. The column `check` is the same CRB from the general Fisher-information formula (`solver::crb::angle_crb_rad2`) on a beam along the target that meets Γ exactly there, and `hover's beam` is the CRB the `hover` design's own beam has in that slot (equal to `ε` where its sensing constraint is active, below it where the beam senses more than it must). The CRB design is `joint` under `sensing.max_angle_crb_deg = ε(Γ)` on the whole trajectory; the rate design is Fig. 8's `joint` at Γ (LoS, bound off, the same run). Both run on the LoS preset `{{\"channel\":{{\"model\":\"los\"}}}}`, where fact 16's closed form is the CRB exactly; the Rician preset's comparison, at the same `ε(Γ)`, is the last table of this section. Γ = 0 has no sensing requirement (`ε = ∞`): both designs are one problem, and the row is left out.

| Γ (bps/Hz) | sin²θ at the hover point | ε(Γ) (°) | check: relative difference | hover's beam (°) | rate design (bps/Hz) | CRB design (bps/Hz) | gap, CRB − rate (bps/Hz) | CRB design: min sensing rate (bps/Hz) | CRB design: max sensing rate (bps/Hz) | CRB design: slots sensing below Γ | CRB design: sin²θ along the path |
|---|---|---|---|---|---|---|---|---|---|---|---|
"
    );
    let (mut rate_line, mut crb_line, mut gap_line) = (Vec::new(), Vec::new(), Vec::new());
    let mut worst_check = 0.0_f64;
    // Fact 17: the same two requirements with the sensing stream, a table of its own.
    let mut stream_rows = String::new();
    // Fact 16 under Rician channels (the LoS steering vector bounded, the Rician `h_e` leaking):
    // the preset's draw, rate and CRB designs, a table of its own.
    let mut rician_rows = String::new();
    let (mut rician_echo_max, mut rician_eve_max_all) = (f64::NEG_INFINITY, f64::NEG_INFINITY);
    let mut rician_secrecy_range = (f64::INFINITY, f64::NEG_INFINITY);
    // Γ where the CRB design beats the rate design and senses below Γ in some slot.
    let mut above_by_sensing_less = 0;
    let mut largest_gap: Option<(f64, f64)> = None;
    for gamma in crb_gammas() {
        let rate = at(fig8_los, gamma, Algorithm::Joint).filter(|p| p.status != Status::Infeasible);
        // The CRB design is solved exactly where planned_solves expects it.
        let matched = if los_rate_feasible(gamma) { matched_crb(progress, gamma)? } else { None };
        let (Some(rate), Some(m)) = (rate, matched) else {
            let _ = writeln!(md, "| {gamma} | - | - | - | - | infeasible | - | - | - | - | - | - |");
            continue;
        };
        let (_, crb) = solve_one(progress, los_preset(json!({"max_angle_crb_deg": m.crb_deg}), json!({"upper_bound": false})))?;
        let stream_on = json!({"upper_bound": false});
        let (_, rate_stream) = solve_one(progress, los_stream_preset(json!({"min_rate_bps_hz": gamma}), stream_on.clone()))?;
        let (_, crb_stream) = solve_one(progress, los_stream_preset(json!({"max_angle_crb_deg": m.crb_deg}), stream_on))?;
        let sensing_range = |r: &SolveResult| {
            let v = &r.metrics.per_slot.sensing_rate_bps_hz;
            (v.iter().copied().fold(f64::INFINITY, f64::min), v.iter().copied().fold(f64::NEG_INFINITY, f64::max))
        };
        let capacity_avg = |r: &SolveResult| r.metrics.per_slot.secrecy_capacity_bps_hz.as_ref().map(|c| c.iter().sum::<f64>() / c.len().max(1) as f64);
        let (lo, hi) = sensing_range(&crb_stream);
        let worst_crb = |r: &SolveResult| r.metrics.per_slot.angle_crb_deg.as_ref().and_then(|v| v.iter().flatten().copied().reduce(f64::max));
        let secrecy = |r: &SolveResult| (r.status != Status::Infeasible).then_some(r.metrics.avg_secrecy_rate_bps_hz);
        let shown = |x: Option<f64>| x.map_or("infeasible".to_string(), |v| format!("{v:.4}"));
        let gap_of = |crb: &SolveResult, rate: &SolveResult| secrecy(crb).zip(secrecy(rate)).map_or("-".into(), |(c, r)| signed(c - r));
        let root_crb = |r: &SolveResult| worst_crb(r).map_or("-".into(), |d| format!("{d:.5}"));
        let _ = writeln!(
            stream_rows,
            "| {gamma} | {:.5} | {} | {} | {} | {} | {lo:.4} – {hi:.4} | {} |",
            m.crb_deg,
            shown(secrecy(&rate_stream)),
            shown(secrecy(&crb_stream)),
            gap_of(&crb_stream, &rate_stream),
            capacity_avg(&crb_stream).map_or("-".into(), |c| format!("{c:.4}")),
            root_crb(&crb_stream),
        );
        let rician_on = json!({"upper_bound": false});
        let (_, rate_rician) = solve_one(progress, json!({"sensing": {"min_rate_bps_hz": gamma}, "solver": rician_on.clone()}))?;
        let (_, crb_rician) = solve_one(progress, json!({"sensing": {"max_angle_crb_deg": m.crb_deg}, "solver": rician_on}))?;
        let below_rician = crb_rician.metrics.per_slot.sensing_rate_bps_hz.iter().filter(|&&r| r < gamma - 1e-6).count();
        let (rician_sensing_min, rician_sensing_max) = sensing_range(&crb_rician);
        let rician_eve_max = crb_rician.metrics.per_slot.eve_rate_bps_hz.as_deref().map_or(f64::NAN, |v| v.iter().copied().fold(f64::NEG_INFINITY, f64::max));
        if crb_rician.status != Status::Infeasible {
            rician_echo_max = rician_echo_max.max(rician_sensing_max);
            rician_eve_max_all = rician_eve_max_all.max(rician_eve_max);
            let v = crb_rician.metrics.avg_secrecy_rate_bps_hz;
            rician_secrecy_range = (rician_secrecy_range.0.min(v), rician_secrecy_range.1.max(v));
        }
        let _ = writeln!(
            rician_rows,
            "| {gamma} | {:.5} | {} | {} | {} | {} | {} of {} | {} | {} |",
            m.crb_deg,
            shown(secrecy(&rate_rician)),
            shown(secrecy(&crb_rician)),
            gap_of(&crb_rician, &rate_rician),
            secrecy(&crb_rician).map_or("-".into(), |_| format!("{} – {}", small(rician_sensing_min), small(rician_sensing_max))),
            below_rician,
            crb_rician.metrics.per_slot.sensing_rate_bps_hz.len(),
            secrecy(&crb_rician).map_or("-".into(), |_| small(rician_eve_max)),
            root_crb(&crb_rician),
        );
        let check = (m.crb_check_deg - m.crb_deg).abs() / m.crb_deg;
        worst_check = worst_check.max(check);
        let hover_beam = m.hover.metrics.per_slot.angle_crb_deg.as_ref().and_then(|v| v.get(m.slot).copied().flatten());
        if crb.status == Status::Infeasible {
            let _ = writeln!(md, "| {gamma} | {:.4} | {:.5} | {} | {} | {:.3} | infeasible | - | - | - | - | - |", m.sin2_theta, m.crb_deg, small(check), hover_beam.map_or("-".into(), |d| format!("{d:.5}")), rate.avg_secrecy_rate_bps_hz);
            continue;
        }
        let sc = scenario(los_preset(json!({"max_angle_crb_deg": m.crb_deg}), json!({})))?;
        let sin2_along: Vec<f64> = crb
            .trajectory_m
            .iter()
            .enumerate()
            .map(|(s, &q)| 1.0 - crate::channel::geometry(q, sc.target.at(s), sc.uav.altitude_m).1.powi(2))
            .collect();
        let (sin2_min, sin2_max) = sin2_along.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &x| (lo.min(x), hi.max(x)));
        let sensing = &crb.metrics.per_slot.sensing_rate_bps_hz;
        let max_sensing = sensing.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        // Below Γ by more than the solver's tolerance, so slots held at Γ exactly do not count.
        let below = sensing.iter().filter(|&&r| r < gamma - 1e-6).count();
        let gap = crb.metrics.avg_secrecy_rate_bps_hz - rate.avg_secrecy_rate_bps_hz;
        let _ = writeln!(
            md,
            "| {gamma} | {:.4} | {:.5} | {} | {} | {:.4} | {:.4} | {} | {:.3} | {:.3} | {below} of {} | {sin2_min:.4} – {sin2_max:.4} |",
            m.sin2_theta,
            m.crb_deg,
            small(check),
            hover_beam.map_or("-".into(), |d| format!("{d:.5}")),
            rate.avg_secrecy_rate_bps_hz,
            crb.metrics.avg_secrecy_rate_bps_hz,
            signed(gap),
            crb.metrics.min_sensing_rate_bps_hz,
            max_sensing,
            sensing.len(),
        );
        rate_line.push((gamma, rate.avg_secrecy_rate_bps_hz));
        crb_line.push((gamma, crb.metrics.avg_secrecy_rate_bps_hz));
        gap_line.push((gamma, gap));
        if gap > 0.0 && below > 0 {
            above_by_sensing_less += 1;
        }
        if largest_gap.is_none_or(|(_, g)| gap.abs() > g.abs()) {
            largest_gap = Some((gamma, gap));
        }
    }
    write(
        "fig7_crb_los.svg",
        plot::lines_svg(
            &[("rate design (joint, Γ)", rate_line), ("CRB design (joint, ε(Γ))", crb_line)],
            "Secrecy of the rate and the CRB designs (LoS)",
            "sensing requirement Γ (bps/Hz)",
            "average secrecy rate (bps/Hz)",
        )?,
    )?;
    write(
        "fig7_crb_gap_los.svg",
        plot::lines_svg(&[("CRB design − rate design", gap_line.clone())], "Secrecy gap of the CRB design to the rate design (LoS)", "sensing requirement Γ (bps/Hz)", "gap (bps/Hz)")?,
    )?;
    let _ = write!(
        md,
        "
![rate and CRB designs, LoS](figures/fig7_crb_los.svg)

![gap of the CRB design, LoS](figures/fig7_crb_gap_los.svg)

Fact 16 and the closed form agree with the general formula to {} relative at every Γ. With one stream and LoS, a CRB limit is a sensing threshold on `|aᴴw|²` that scales with `1/sin²θ`, so the CRB design is the rate design with a per-slot threshold `γ_s(ε)·sin²θ_hover/sin²θ_s`: exactly Γ in the slots where the target is seen at the hover point's angle, above Γ where `sin²θ` is smaller, below it where it is larger. The two designs differ only where `sin²θ` moves along the path, so the gap measures what the geometry of θ does to the secrecy, not a different kind of scheme. Its largest magnitude over the grid is {} bps/Hz, at Γ = {}; the CRB design is above the rate design at {} of the {} solved Γ and below it at {}. The paper says that directly applying CRB schemes in sensing-rate scenarios gives a worse secrecy rate. Measured by the secrecy rate alone, as the paper does, a positive gap contradicts that and a negative one agrees. A CRB design above the rate design can only buy its secrecy where its threshold falls below Γ (slots where the target is seen nearer broadside than from the hover point, larger `sin²θ`), and there it senses less than Γ; at {} of the Γ where it is above, its minimum sensing rate is below Γ, so it is not a feasible design of the sensing-rate problem and its extra secrecy is not one the rate design leaves unused. The CRB design meets its own CRB limit in every slot, not Γ.
",
        small(worst_check),
        largest_gap.map_or("-".into(), |(_, g)| signed(g)),
        largest_gap.map_or("-".into(), |(g, _)| format!("{g}")),
        gap_line.iter().filter(|(_, g)| *g > 0.0).count(),
        gap_line.len(),
        gap_line.iter().filter(|(_, g)| *g < 0.0).count(),
        if above_by_sensing_less == gap_line.iter().filter(|(_, g)| *g > 0.0).count() { "each".to_string() } else { format!("{above_by_sensing_less}") },
    );
    let _ = write!(
        md,
        "
### With the sensing stream (MODEL.md fact 17)

The same two requirements with `uav.sensing_stream` on (LoS, `joint`, bound off): the rate design at Γ, and the CRB design at the same `ε(Γ)`, whose slots end in fact 14's program with the CRB limit as its LMI. With the stream the angle's Fisher information has a second term, and a beam that nulls the target with a stream of 1e-9·P along the target (which only makes the reflection identifiable) meets the limit through the beam's own energy along `ȧ`, with an echo that need not carry the energy a single stream's does. The columns give the CRB design's average secrecy capacity (fact 12), to compare its secrecy with, and its echo's sensing rates along the path.

| Γ (bps/Hz) | ε(Γ) (°) | rate design with the stream (bps/Hz) | CRB design with the stream (bps/Hz) | gap, CRB − rate (bps/Hz) | CRB design: average capacity (bps/Hz) | CRB design: sensing rate along the path (bps/Hz) | CRB design: worst root CRB (°) |
|---|---|---|---|---|---|---|---|
{stream_rows}
### Rician channels (MODEL.md fact 16 with three vectors)

The paper preset itself (Rician, seed 1; `joint`, bound off, one stream): the rate design at Γ, and the CRB design at the same `ε(Γ)`. The CRB uses the LoS parts of the channels, so the limit bounds the beam's gain along the target's LoS steering vector while the target-Eve listens through its Rician channel: the beam step has three vectors (`solver::split_beam`, exact by its dual). The sensing rates are the Rician echo's.

| Γ (bps/Hz) | ε(Γ) (°) | rate design (bps/Hz) | CRB design (bps/Hz) | gap, CRB − rate (bps/Hz) | CRB design: sensing rate along the path (bps/Hz) | CRB design: slots sensing below Γ | CRB design: largest Eve rate (bps/Hz) | CRB design: worst root CRB (°) |
|---|---|---|---|---|---|---|---|---|
{rician_rows}
The CRB of the literature's model sees only the LoS path, and the design takes that at its word: at every Γ its beam meets the limit along the target's LoS steering vector while it keeps the target's Rician channel, through which the echo and the leak travel, nearly dark. The echo carries at most {} bps/Hz and the target-Eve hears at most {} bps/Hz in any slot, so the CRB design's secrecy stays between {:.4} and {:.4} bps/Hz over the whole grid while the rate design's falls with Γ. Under Rician channels a CRB limit computed from the LoS parts is no sensing guarantee for the echo the model receives. The comparison that means something is the LoS one above.
",
        small(rician_echo_max),
        small(rician_eve_max_all),
        rician_secrecy_range.0,
        rician_secrecy_range.1,
    );
    Ok(())
}

/// The LoS preset with the sensing stream, `sensing` and `solver` merged in.
fn los_stream_preset(sensing: Value, solver: Value) -> Value {
    let mut v = los_preset(sensing, solver);
    v["uav"] = json!({"sensing_stream": true});
    v
}

/// [`small`] with an explicit sign: a gap's direction is the point.
fn signed(x: f64) -> String {
    if x > 0.0 {
        format!("+{}", small(x))
    } else {
        small(x)
    }
}

/// MODEL.md §10: Fig. 6's Γ with a second, pseudo-random sensing stream beside the single-stream
/// designs of Fig. 8, their gaps to the secrecy capacity (fact 12), and a beam pattern.
fn stream_section(
    progress: &dyn Progress,
    md: &mut String,
    write: &dyn Fn(&str, String) -> Result<(), String>,
    fig8: &SweepResult,
    fig8_los: &SweepResult,
    los6: &[(String, Scenario, SolveResult)],
) -> Result<(), String> {
    progress.stage("Fig. 6 with the sensing stream");
    let gammas = fig8_gammas();
    let stream = run_sweep_mc(
        progress,
        json!({"uav": {"sensing_stream": true}, "solver": {"upper_bound": false}}),
        "sensing.min_rate_bps_hz",
        gammas.clone(),
        STREAM_DESIGNS.to_vec(),
        REALIZATIONS,
    )?;
    let stream_los = run_sweep_mc(
        progress,
        json!({"channel": {"model": "los"}, "uav": {"sensing_stream": true}, "solver": {"upper_bound": false}}),
        "sensing.min_rate_bps_hz",
        gammas.clone(),
        STREAM_DESIGNS.to_vec(),
        1,
    )?;
    // The designs side by side: (label, its sweep for Rician, for LoS, algorithm).
    let designs: Vec<(String, &SweepResult, &SweepResult, Algorithm)> = STREAM_DESIGNS
        .iter()
        .map(|&a| (a.as_str().to_string(), fig8, fig8_los, a))
        .chain(STREAM_DESIGNS.iter().map(|&a| (format!("{} + stream", a.as_str()), &stream, &stream_los, a)))
        .collect();
    let xs: Vec<f64> = gammas.iter().filter_map(Value::as_f64).collect();
    let figure = |rician: bool, title: &str| -> Result<String, String> {
        let mut series: Vec<(&str, Vec<(f64, f64)>)> = designs
            .iter()
            .map(|d| {
                let pts = xs
                    .iter()
                    .filter_map(|&g| at(if rician { d.1 } else { d.2 }, g, d.3).filter(|p| p.status != Status::Infeasible).map(|p| (g, p.avg_secrecy_rate_bps_hz)))
                    .collect();
                (d.0.as_str(), pts)
            })
            .collect();
        let joint_stream = &designs[STREAM_DESIGNS.len()];
        let reference: Vec<(f64, f64)> = xs
            .iter()
            .filter_map(|&g| at(if rician { joint_stream.1 } else { joint_stream.2 }, g, Algorithm::Joint).filter(|p| p.status != Status::Infeasible))
            .filter_map(|p| Some((p.value.as_f64()?, p.avg_secrecy_capacity_bps_hz?)))
            .collect();
        series.push(("secrecy capacity", reference));
        plot::lines_svg(&series, title, "sensing requirement Γ (bps/Hz)", "average secrecy rate (bps/Hz)")
    };
    write("fig6_stream_los.svg", figure(false, "Secrecy vs Γ, one stream and with the sensing stream (LoS)")?)?;
    write("fig6_stream.svg", figure(true, "Secrecy vs Γ, one stream and with the sensing stream (Rician)")?)?;
    // How far `hover` is from `joint` at any feasible Γ (LoS): equal lines hide each other.
    let hover_off = |r: &SweepResult| {
        xs.iter()
            .filter_map(|&g| match (at(r, g, Algorithm::Joint), at(r, g, Algorithm::Hover)) {
                (Some(j), Some(h)) if j.status != Status::Infeasible && h.status != Status::Infeasible => {
                    Some((j.avg_secrecy_rate_bps_hz - h.avg_secrecy_rate_bps_hz).abs())
                }
                _ => None,
            })
            .fold(0.0, f64::max)
    };
    let first_infeasible = |r: &SweepResult| {
        r.points
            .iter()
            .filter(|p| p.algorithm == Algorithm::Joint && p.status == Status::Infeasible)
            .filter_map(|p| p.value.as_f64())
            .fold(f64::INFINITY, f64::min)
    };
    let _ = write!(
        md,
        "
## Fig. 6 with the sensing stream (MODEL.md §10)

The UAV sends a second, pseudo-random stream `z ~ CN(0, R)` beside the information beam (`uav.sensing_stream: true`): the echo comes from both, the stream carries no information, and it jams the target while the information beam steers clear of it. `mrt` and the SCA beam step are single-stream baselines and refuse the stream; `ao` (exact beams) takes it but is not run here; `joint`, `hover` and `straight` run with it on Fig. 8's Γ grid, beside their own single-stream points of Fig. 8 (the same runs). The line `secrecy capacity` is the mean over slots of MODEL.md fact 12's secrecy capacity `C` (`metrics.per_slot.secrecy_capacity_bps_hz`) along `joint + stream`'s path: no transmission from those positions, with any beams and any noise, keeps more secret. Missing points are infeasible (in every draw: no position can sense there; the stream does not change where sensing is reachable, fact 15); a Rician point where only some draws are feasible is the mean over those.

LoS (`hover` is within {} bps/Hz of `joint` at every feasible Γ with one stream and within {} with the stream, so their lines hide each other):

![secrecy vs Γ with the stream, LoS](figures/fig6_stream_los.svg)

Rician, mean over {REALIZATIONS} draws:

![secrecy vs Γ with the stream, Rician](figures/fig6_stream.svg)

Objective (the average secrecy rate) and gap to the secrecy capacity on the design's own path: the mean over slots of `C − R` (bps/Hz) and, in brackets, that over the mean `C`. Rician: means over the {REALIZATIONS} draws (± the 95% half-width of the objective's mean).

",
        small(hover_off(fig8_los)),
        small(hover_off(&stream_los)),
    );
    let table_gammas: Vec<f64> = PAPER_FIG6.iter().map(|(g, _)| *g).collect();
    for (rician, name) in [(false, "LoS"), (true, "Rician")] {
        let header: Vec<String> = table_gammas.iter().flat_map(|g| [format!("Γ = {g}: objective"), format!("Γ = {g}: gap to C")]).collect();
        let _ = write!(md, "**{name}**

| design | {} |
|---|{}
", header.join(" | "), "---|".repeat(header.len()));
        for d in &designs {
            let sweep = if rician { d.1 } else { d.2 };
            let cells: Vec<String> = table_gammas
                .iter()
                .flat_map(|&g| match at(sweep, g, d.3) {
                    None => ["-".to_string(), "-".to_string()],
                    Some(p) => [cell(p), capacity_gap(p).map_or("-".into(), |(gap, rel)| format!("{} ({}%)", small(gap), small(100.0 * rel)))],
                })
                .collect();
            let _ = writeln!(md, "| {} | {} |", d.0, cells.join(" | "));
        }
        md.push('\n');
    }

    // Fig. 6 itself with the stream: joint's LoS trajectories at Γ = 5, 10, 15.
    let traj: Vec<(String, Scenario, SolveResult)> = PAPER_FIG6
        .iter()
        .map(|(g, _)| {
            solve_one(progress, json!({"channel": {"model": "los"}, "uav": {"sensing_stream": true}, "sensing": {"min_rate_bps_hz": g}}))
                .map(|(sc, r)| (format!("Γ = {g} + stream"), sc, r))
        })
        .collect::<Result<_, _>>()?;
    let paths: Vec<(&str, &SolveResult)> = traj.iter().map(|(l, _, r)| (l.as_str(), r)).collect();
    write("fig6_trajectories_stream_los.svg", plot::trajectory_svg(&traj[0].1, &paths, "joint + stream trajectories, LoS channel")?)?;
    // The mean distance of the path to the device, m.
    let to_device = |sc: &Scenario, r: &SolveResult| {
        let node = &sc.device_nodes()[0].0;
        let n = r.trajectory_m.len().max(1) as f64;
        r.trajectory_m.iter().enumerate().map(|(s, q)| ((q[0] - node.at(s)[0]).powi(2) + (q[1] - node.at(s)[1]).powi(2)).sqrt()).sum::<f64>() / n
    };
    let list = |v: Vec<f64>, decimals: usize| v.iter().map(|x| format!("{x:.decimals$}")).collect::<Vec<_>>().join(" / ");
    let _ = write!(
        md,
        "Fig. 6 itself with the stream: `joint + stream`'s trajectories on the LoS preset at Γ = 5, 10, 15 (bound on, as in Fig. 6), beside the single-stream ones of Fig. 6 (LoS) above. Objective {} bps/Hz (hover bound {}) against {} with one stream; the path's mean distance to the device {} m against {} m.\n\n![trajectories with the stream, LoS](figures/fig6_trajectories_stream_los.svg)\n\n",
        list(traj.iter().map(|(_, _, r)| r.metrics.avg_secrecy_rate_bps_hz).collect(), 3),
        traj.iter().map(|(_, _, r)| r.upper_bound_bps_hz.map_or("-".into(), |u| format!("{u:.3}"))).collect::<Vec<_>>().join(" / "),
        list(los6.iter().map(|(_, _, r)| r.metrics.avg_secrecy_rate_bps_hz).collect(), 3),
        list(traj.iter().map(|(_, sc, r)| to_device(sc, r)).collect(), 1),
        list(los6.iter().map(|(_, sc, r)| to_device(sc, r)).collect(), 1),
    );

    // Γ = 15 on the LoS preset: per-slot secrecy against C, and the middle slot's beams.
    let (sc1, one) = solve_one(progress, json!({"channel": {"model": "los"}, "sensing": {"min_rate_bps_hz": 15}, "solver": {"upper_bound": false}}))?;
    let (sc2, two) = solve_one(
        progress,
        json!({"channel": {"model": "los"}, "uav": {"sensing_stream": true}, "sensing": {"min_rate_bps_hz": 15}, "solver": {"upper_bound": false}}),
    )?;
    let slot = two.trajectory_m.len().div_ceil(2);
    write("fig6_stream_per_slot_los.svg", plot::per_slot_secrecy_svg(&two, "joint + stream, Γ = 15, LoS: secrecy per slot")?)?;
    write("fig6_stream_power_los.svg", plot::stream_power_svg(&two, "joint + stream, Γ = 15, LoS: stream and total power")?)?;
    write("fig6_beam_one_stream_los.svg", plot::beam_pattern_svg(&sc1, &one, slot, "joint, one stream, Γ = 15, LoS")?)?;
    write("fig6_beam_stream_los.svg", plot::beam_pattern_svg(&sc2, &two, slot, "joint + stream, Γ = 15, LoS")?)?;
    let gain = |r: &SolveResult, node: crate::model::Point2| -> f64 {
        let q = r.trajectory_m[slot - 1];
        let (_, c) = crate::channel::geometry(q, node, r.altitude_m);
        let a = crate::channel::steering(sc1.uav.tx_antennas, sc1.uav.antenna_spacing_wavelengths, c);
        let w = r.transmit_beamformers.beam(slot - 1, 0);
        let w = crate::channel::CVec::from_iterator(w.len(), w.iter().map(|p| crate::channel::C64::new(p[0], p[1])));
        a.dotc(&w).norm_sqr()
    };
    let device = sc1.device_nodes()[0].0.at(slot - 1);
    let target = sc1.target.at(slot - 1);
    let db = |x: f64| 10.0 * x.max(1e-300).log10();
    let stream_power = two.metrics.per_slot.sensing_stream_power_dbm.as_ref().and_then(|v| v[slot - 1]);
    let _ = write!(
        md,
        "Γ = 15 on the LoS preset, `joint + stream`: per slot, the secrecy rate against `C` at the same position, and the stream's power beside the total:

![per-slot secrecy with the stream](figures/fig6_stream_per_slot_los.svg)

![stream power](figures/fig6_stream_power_los.svg)

Beam patterns of slot {slot} (`isac-uav plot --slot {slot}`): `|a(θ)ᴴw|²` and the stream's `a(θ)ᴴRa(θ)` over the angle θ to the array axis, with the device's and the target's directions. With one stream the beam must put the echo's power on the target; with the stream the information beam's gain toward the target is {:.1} dB under its gain toward the device ({:.1} dB with one stream), and the stream ({}) sends its power toward the target.

![beam, one stream](figures/fig6_beam_one_stream_los.svg)

![beam with the stream](figures/fig6_beam_stream_los.svg)

",
        db(gain(&two, device)) - db(gain(&two, target)),
        db(gain(&one, device)) - db(gain(&one, target)),
        stream_power.map_or("R = 0 in this slot".to_string(), |p| format!("{p:.1} dBm"))
    );

    // What the numbers show.
    let los = |d: usize, g: f64| at(designs[d].2, g, designs[d].3);
    let value = |p: Option<&sweep::SweepPoint>| p.filter(|p| p.status != Status::Infeasible).map(|p| p.avg_secrecy_rate_bps_hz);
    let show = |v: Option<f64>| v.map_or("infeasible".to_string(), |v| format!("{v:.2}"));
    let series = |d: usize| table_gammas.iter().map(|&g| show(value(los(d, g)))).collect::<Vec<_>>().join(" / ");
    let (joint, hover, joint_s, hover_s) = (0, 1, STREAM_DESIGNS.len(), STREAM_DESIGNS.len() + 1);
    let never_below = designs.iter().take(STREAM_DESIGNS.len()).enumerate().all(|(i, single)| {
        let with = &designs[i + STREAM_DESIGNS.len()];
        [false, true].iter().all(|&rician| {
            let (a, b) = if rician { (single.1, with.1) } else { (single.2, with.2) };
            xs.iter().all(|&g| match (at(a, g, single.3), at(b, g, with.3)) {
                (Some(p), Some(q)) if p.status != Status::Infeasible && q.status != Status::Infeasible => {
                    q.avg_secrecy_rate_bps_hz >= p.avg_secrecy_rate_bps_hz - 1e-6 * p.avg_secrecy_rate_bps_hz.abs().max(1.0)
                }
                _ => true,
            })
        })
    });
    let gap_at = |d: usize, g: f64| los(d, g).and_then(capacity_gap).map_or("-".to_string(), |(_, r)| format!("{}%", small(100.0 * r)));
    let largest_rel_gap = |d: usize, upto: f64| {
        xs.iter().filter(|&&g| g <= upto).filter_map(|&g| los(d, g).and_then(capacity_gap)).map(|(_, r)| r).fold(f64::NEG_INFINITY, f64::max)
    };
    let _ = write!(
        md,
        "### What the numbers show

- **Sensing no longer leaks.** On the LoS preset at Γ = 5 / 10 / 15, `joint` goes from {} bps/Hz with one stream to {} with the stream, and `hover` from {} to {}. MODEL.md §10 quotes an independent reference on a hover trajectory over the device: {} with the stream against {} with one stream (quoted, not computed here).
- **At the limit.** With the stream, `joint`'s largest gap to the secrecy capacity on its path over Γ ≤ 10 is {}% (LoS), and {} at Γ = 15; with one stream it is {} at Γ = 5 and {} at Γ = 15.
- **The stream is a choice.** `R = 0` is allowed, so with the stream no design may be worse than without: at every feasible Γ, LoS and Rician, {}.
- **Feasibility is unchanged.** The first Γ where `joint` is infeasible is {} with one stream and {} with the stream (LoS): sensing is reachable iff `c ≤ P·||h_e||²` either way (fact 15).
",
        series(joint),
        series(joint_s),
        series(hover),
        series(hover_s),
        MODEL_STREAM_REFERENCE.iter().map(|r| format!("{:.2}", r.1)).collect::<Vec<_>>().join(" / "),
        MODEL_STREAM_REFERENCE.iter().map(|r| format!("{:.2}", r.2)).collect::<Vec<_>>().join(" / "),
        small(100.0 * largest_rel_gap(joint_s, 10.0)),
        gap_at(joint_s, 15.0),
        gap_at(joint, 5.0),
        gap_at(joint, 15.0),
        if never_below { "each design with the stream is at least its single-stream self (to 1e-6 relative)" } else { "some design with the stream is below its single-stream self (see the tables): a solver issue" },
        {
            let f = first_infeasible(fig8_los);
            if f.is_finite() { format!("{f}") } else { "beyond the grid".into() }
        },
        {
            let f = first_infeasible(&stream_los);
            if f.is_finite() { format!("{f}") } else { "beyond the grid".into() }
        },
    );
    Ok(())
}

/// Radius of the ring of devices around the preset device position, m.
const RING_M: f64 = 15.0;

/// The multi-device scenario of the reproduction: `k` devices on the ring, LoS (deterministic,
/// so one solve per point), the preset otherwise.
fn ring(k: usize, objective: &str, algorithm: &str) -> Value {
    json!({"channel": {"model": "los"}, "objective": objective, "devices": crate::model::defaults::device_ring(k, RING_M), "solver": {"algorithm": algorithm}})
}

/// MODEL.md §8: secrecy against the number of devices for both objectives, the K = 3
/// trajectories and schedule, `joint`'s starts alone, and what the numbers show.
fn devices_section(progress: &dyn Progress, md: &mut String, write: &dyn Fn(&str, String) -> Result<(), String>) -> Result<(), String> {
    progress.stage("Several devices");
    let algs = ["joint", "hover", "straight"];
    let ks: Vec<usize> = (1..=6).collect();
    let _ = write!(
        md,
        "\n## Several devices (MODEL.md §8)\n\nK = 1..6 devices on a ring of {RING_M} m around the preset device position [10, 20] (the first at [{}, 20], then evenly spaced), weights 1, LoS channel (deterministic, so one solve per point), the preset otherwise; bound on. With K = 1 this is the one-device problem with the device moved to [{}, 20].\n\n",
        10.0 + RING_M,
        10.0 + RING_M
    );
    let mut results: Vec<(String, usize, String, SolveResult)> = Vec::new();
    for objective in ["max_min", "weighted_sum"] {
        for &k in &ks {
            for alg in algs {
                let (_, r) = solve_one(progress, ring(k, objective, alg))?;
                results.push((objective.to_string(), k, alg.to_string(), r));
            }
        }
    }
    let get = |objective: &str, k: usize, alg: &str| results.iter().find(|(o, kk, a, _)| o == objective && *kk == k && a == alg).map(|x| &x.3).expect("solved");
    for (objective, title, file) in [
        ("max_min", "max–min secrecy `min_k R̄_k` (objective `max_min`)", "devices_max_min.svg"),
        ("weighted_sum", "sum secrecy `Σ_k R̄_k` (objective `weighted_sum`, weights 1)", "devices_sum.svg"),
    ] {
        let _ = write!(md, "### {title}\n\n![{objective}](figures/{file})\n\n| K | joint | hover | straight | fact-8 bound | gap of joint | joint: Σ R̄ | joint: min R̄ |\n|---|---|---|---|---|---|---|---|\n");
        let mut points = Vec::new();
        for &k in &ks {
            let (j, h, s) = (get(objective, k, "joint"), get(objective, k, "hover"), get(objective, k, "straight"));
            let ub = j.upper_bound_bps_hz.unwrap_or(f64::NAN);
            let _ = writeln!(
                md,
                "| {k} | {:.3} | {:.3} | {:.3} | {ub:.3} | {:.2}% | {:.3} | {:.3} |",
                j.metrics.objective_bps_hz,
                h.metrics.objective_bps_hz,
                s.metrics.objective_bps_hz,
                100.0 * (ub - j.metrics.objective_bps_hz) / ub,
                j.metrics.avg_secrecy_rate_bps_hz,
                j.metrics.min_device_secrecy_rate_bps_hz.unwrap_or(j.metrics.avg_secrecy_rate_bps_hz),
            );
            for alg in algs {
                points.push(sweep::SweepPoint::from_result(json!(k), get(objective, k, alg)));
            }
        }
        md.push('\n');
        write(file, plot::sweep_svg(&SweepResult { parameter: "devices".into(), points }, "objective_bps_hz")?)?;
    }

    // The K = 3 case: paths and the schedule.
    let k3: Vec<(String, Scenario, SolveResult)> = algs
        .iter()
        .map(|a| solve_one(progress, ring(3, "max_min", a)).map(|(sc, r)| (a.to_string(), sc, r)))
        .collect::<Result<_, _>>()?;
    let paths: Vec<(&str, &SolveResult)> = k3.iter().map(|(l, _, r)| (l.as_str(), r)).collect();
    write("devices_k3_trajectory.svg", plot::trajectory_svg(&k3[0].1, &paths, "K = 3, max–min: trajectories")?)?;
    write("devices_k3_schedule.svg", plot::schedule_svg(&k3[0].2, "K = 3, max–min: joint's TDMA schedule")?)?;
    let served: Vec<String> = (0..3)
        .map(|k| {
            let slots = k3[0].2.schedule.as_ref().map_or(0.0, |sch| sch.iter().map(|row| row[k]).sum::<f64>());
            format!("d{} {:.1}", k + 1, slots)
        })
        .collect();
    let _ = write!(
        md,
        "### K = 3: trajectories and schedule (`max_min`)\n\n![K = 3 trajectories](figures/devices_k3_trajectory.svg)\n\n![K = 3 schedule](figures/devices_k3_schedule.svg)\n\nSlots' worth of airtime per device in `joint`'s schedule: {}.\n\n",
        served.join(", ")
    );

    // joint's starts, each alone with the full budget.
    md.push_str("### `joint`'s starts alone (`max_min`, same budget each)\n\n| K | line | tour (nearest first) | tour (along start→end) | hover | joint |\n|---|---|---|---|---|---|\n");
    let mut tour_wins = Vec::new();
    for &k in ks.iter().filter(|&&k| k >= 2) {
        let sc = scenario(ring(k, "max_min", "joint"))?;
        progress.solve_started(format_args!("joint's starts alone, K = {k}"));
        let alone = crate::solver::joint_starts_alone(&sc, &Control::new(sc.solver.time_limit_s).with_threads(Control::all_cores())).unwrap_or_default();
        progress.solve_finished();
        let find = |label: &str| alone.iter().find(|(l, _)| *l == label).map(|(_, v)| *v);
        let show = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.4}"));
        let line = find("line");
        let tour = [find("tour (nearest first)"), find("tour (along start→end)")].into_iter().flatten().fold(f64::NEG_INFINITY, f64::max);
        if line.is_some_and(|l| tour > l) {
            tour_wins.push(k);
        }
        let _ = writeln!(
            md,
            "| {k} | {} | {} | {} | {} | {:.4} |",
            show(line),
            show(find("tour (nearest first)")),
            show(find("tour (along start→end)")),
            show(find("hover")),
            get("max_min", k, "joint").metrics.objective_bps_hz
        );
    }

    // What the numbers show.
    let sum_mm = |k: usize| get("max_min", k, "joint").metrics.avg_secrecy_rate_bps_hz;
    let sum_ws = |k: usize| get("weighted_sum", k, "joint").metrics.avg_secrecy_rate_bps_hz;
    let min_ws = |k: usize| get("weighted_sum", k, "joint").metrics.min_device_secrecy_rate_bps_hz.unwrap_or(f64::NAN);
    let min_mm = |k: usize| get("max_min", k, "joint").metrics.objective_bps_hz;
    let cost: Vec<String> = ks.iter().filter(|&&k| k >= 2).map(|&k| format!("K = {k}: {:.1}%", 100.0 * (1.0 - sum_mm(k) / sum_ws(k)))).collect();
    let gaps: Vec<f64> = ks
        .iter()
        .flat_map(|&k| ["max_min", "weighted_sum"].map(|o| get(o, k, "joint")))
        .filter_map(|r| r.upper_bound_bps_hz.map(|u| 100.0 * (u - r.metrics.objective_bps_hz) / u))
        .collect();
    let _ = write!(
        md,
        "\n### What the numbers show\n\n- **Fairness costs sum rate.** Serving every device equally lowers the total: `joint`'s sum Σ R̄ under `max_min` is below its sum under `weighted_sum` by {}. Under `weighted_sum` (weights 1) the UAV instead serves whichever device is best in each slot, and the worst device gets {:.3} bps/Hz at K = 6 against {:.3} under `max_min`.\n- **Sharing the slots.** Under `max_min`, `min_k R̄_k` goes from {:.3} bps/Hz at K = 1 to {:.3} at K = 6; K·min R̄ is {:.3} at K = 6 against {:.3} at K = 1.\n\
- **The tour against the line.** The best tour start alone beats the projected line start alone at K = {}. `hover` reaches {:.3} at K = 6 against `joint`'s {:.3}: one point cannot be close to every device.\n\
- **The bound.** Fact 8 lets each device have its own best point in the same slot, so it ignores travel between devices; with D = 30 m per slot that travel is cheap here, and the largest gap of `joint` to it over every K and both objectives is {:.2}%.\n",
        if cost.is_empty() { "nothing (one device)".to_string() } else { cost.join(", ") },
        min_ws(6),
        min_mm(6),
        min_mm(1),
        min_mm(6),
        6.0 * min_mm(6),
        min_mm(1),
        if tour_wins.is_empty() { "no K here".to_string() } else { tour_wins.iter().map(|k| k.to_string()).collect::<Vec<_>>().join(", ") },
        get("max_min", 6, "hover").metrics.objective_bps_hz,
        get("max_min", 6, "joint").metrics.objective_bps_hz,
        gaps.iter().copied().fold(0.0, f64::max),
    );
    Ok(())
}

/// Target errors of the fragility table, m.
const FRAGILITY_ERRORS_M: [f64; 8] = [0.0, 0.25, 0.5, 1.0, 2.0, 3.0, 4.0, 5.0];
/// Disc radii of the robust designs, m.
const ROBUST_RADII_M: [f64; 5] = [0.25, 0.5, 1.0, 2.0, 5.0];
/// The robust designs' deadline, s: far above their solve times (r = 5 m converged in 21 s on an
/// idle 2-core machine, and ran into the default 60 s under the load of two builds), so the
/// document does not depend on the machine's load.
const ROBUST_TIME_LIMIT_S: f64 = 600.0;
/// Random true positions per radius.
const TRUE_POSITIONS: usize = 400;

/// A design re-evaluated with the target (and eavesdroppers) at true positions `truth[e]`
/// (listener `e` = 0 the target): the mean secrecy over slots and the fraction of slots whose
/// echo from the true position misses Γ (MRC toward it).
fn realized(sc: &Scenario, r: &SolveResult, truth: &[crate::model::Point2]) -> (f64, f64) {
    use crate::channel::{ChannelField, CVec, C64};
    let sys = crate::model::System::new(sc);
    let field = ChannelField::new(&sys);
    let beams: Vec<CVec> = match &r.transmit_beamformers {
        crate::solver::TransmitBeamformers::PerSlot(b) => b.iter().map(|w| CVec::from_iterator(w.len(), w.iter().map(|p| C64::new(p[0], p[1])))).collect(),
        crate::solver::TransmitBeamformers::PerSubSlot(_) => return (f64::NAN, f64::NAN),
    };
    let log2_1p = |x: f64| x.ln_1p() / std::f64::consts::LN_2;
    let (mut secrecy, mut outages) = (0.0, 0usize);
    for (s, (&q, w)) in r.trajectory_m.iter().zip(&beams).enumerate() {
        let ch = field.at(s, q);
        let mut eve: f64 = 0.0;
        for (e, &p) in truth.iter().enumerate() {
            let (h, d) = field.listener_channel(e, s, q, p);
            eve = eve.max(log2_1p(field.listener_snr_per_gain(e, d) * h.dotc(w).norm_sqr()));
            if e == 0 {
                let hr = field.echo_channel(s, q, p);
                let cos = crate::channel::geometry(q, p, sys.altitude_m).1;
                if h.dotc(w).norm_sqr() < field.sensing_threshold(d, cos, hr.norm_squared()) * (1.0 - 1e-9) {
                    outages += 1;
                }
            }
        }
        secrecy += (log2_1p(ch.a * ch.h_d.dotc(w).norm_sqr()) - eve).max(0.0);
    }
    let n = r.trajectory_m.len().max(1) as f64;
    (secrecy / n, outages as f64 / n)
}

/// The mean and the 5th percentile of `v`.
fn mean_p5(v: &mut [f64]) -> (f64, f64) {
    v.sort_by(f64::total_cmp);
    (v.iter().sum::<f64>() / v.len().max(1) as f64, v[(v.len() as f64 * 0.05) as usize])
}

/// MODEL.md §9 (issue 15): the nominal design's fragility, robust designs, an eavesdropper.
fn robust_section(progress: &dyn Progress, md: &mut String, write: &dyn Fn(&str, String) -> Result<(), String>) -> Result<(), String> {
    use rand::{Rng, SeedableRng};
    progress.stage("Robust design");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
    let (nominal_sc, nominal) = solve_one(progress, json!({"channel": {"model": "los"}}))?;
    let target = nominal_sc.target.position_m.unwrap_or([30.0, 30.0]);
    let _ = write!(
        md,
        "
## Robust design (MODEL.md §9)

LoS preset (the target at [{}, {}], its estimate). **(a) The nominal design is fragile.** Its trajectory and beams ({:.3} bps/Hz) re-evaluated with the target moved by the error in {TRUE_POSITIONS} random directions (seeded):

| target error (m) | realized secrecy, mean (bps/Hz) | 5th percentile | slots with sensing below Γ |
|---|---|---|---|
",
        target[0], target[1], nominal.metrics.objective_bps_hz
    );
    let mut frag_mean = Vec::new();
    let mut frag_p5 = Vec::new();
    for err in FRAGILITY_ERRORS_M {
        let mut values = Vec::with_capacity(TRUE_POSITIONS);
        let mut outage = 0.0;
        for _ in 0..TRUE_POSITIONS {
            let t = rng.random::<f64>() * std::f64::consts::TAU;
            let (v, o) = realized(&nominal_sc, &nominal, &[[target[0] + err * t.cos(), target[1] + err * t.sin()]]);
            values.push(v);
            outage += o;
        }
        let (mean, p5) = mean_p5(&mut values);
        let _ = writeln!(md, "| {err} | {mean:.2} | {p5:.2} | {:.0}% |", 100.0 * outage / TRUE_POSITIONS as f64);
        frag_mean.push((err, mean));
        frag_p5.push((err, p5));
    }
    let _ = write!(md, "
**(b) Robust designs** (`target.uncertainty_m` = r, `joint` with the bound). Guaranteed: the reported worst case over the disc; realized: the same design with the target at {TRUE_POSITIONS} random points of the disc (uniform in area); cost: the nominal design's objective minus the guaranteed one.

| r (m) | guaranteed (bps/Hz) | realized mean | realized 5th percentile | sensing outage | cost of robustness (bps/Hz) | slot bound gap, mean | status | solve (s) |
|---|---|---|---|---|---|---|---|---|
");
    let mut guaranteed = Vec::new();
    let mut robust_p5 = Vec::new();
    for r in ROBUST_RADII_M {
        let (sc, res) = solve_one(progress, json!({"channel": {"model": "los"}, "target": {"uncertainty_m": r}, "solver": {"time_limit_s": ROBUST_TIME_LIMIT_S}}))?;
        let mut values = Vec::with_capacity(TRUE_POSITIONS);
        let mut outage = 0.0;
        for _ in 0..TRUE_POSITIONS {
            let (rho, t) = (r * rng.random::<f64>().sqrt(), rng.random::<f64>() * std::f64::consts::TAU);
            let (v, o) = realized(&sc, &res, &[[target[0] + rho * t.cos(), target[1] + rho * t.sin()]]);
            values.push(v);
            outage += o;
        }
        let (mean, p5) = mean_p5(&mut values);
        let gap = match &res.beam_bounds_bps_hz {
            Some(crate::solver::BeamBounds::PerSlot(b)) => {
                let g: Vec<f64> = b.iter().zip(&res.metrics.per_slot.secrecy_rate_bps_hz).filter_map(|(b, v)| b.map(|b| (b - v) / b.abs().max(1e-12))).collect();
                format!("{:.2}%", 100.0 * g.iter().sum::<f64>() / g.len().max(1) as f64)
            }
            _ => "-".into(),
        };
        let _ = writeln!(
            md,
            "| {r} | {:.3} | {mean:.3} | {p5:.3} | {:.1}% | {:.3} | {gap} | {:?} | {:.1} |",
            res.metrics.objective_bps_hz,
            100.0 * outage / TRUE_POSITIONS as f64,
            nominal.metrics.objective_bps_hz - res.metrics.objective_bps_hz,
            res.status,
            res.solve_ms / 1e3
        );
        guaranteed.push((r, res.metrics.objective_bps_hz));
        robust_p5.push((r, p5));
    }
    write(
        "robust_fragility.svg",
        plot::lines_svg(
            &[
                ("nominal design, realized mean", frag_mean),
                ("nominal design, realized 5th percentile", frag_p5),
                ("robust design, guaranteed", guaranteed),
                ("robust design, realized 5th percentile", robust_p5),
            ],
            "Secrecy against the target's position error (LoS preset)",
            "target error / disc radius (m)",
            "average secrecy rate (bps/Hz)",
        )?,
    )?;
    md.push_str("
![fragility](figures/robust_fragility.svg)
");
    let eve_case = json!({"channel": {"model": "los"}, "target": {"uncertainty_m": 1.0}, "eavesdroppers": [{"position_m": [45, 10], "uncertainty_m": 2.0}], "solver": {"time_limit_s": ROBUST_TIME_LIMIT_S}});
    let (sc, res) = solve_one(progress, eve_case.clone())?;
    let by_eve = res.metrics.per_slot.worst_eve.as_ref().map_or(0, |w| w.iter().filter(|w| w.eve == 1).count());
    let mut values = Vec::with_capacity(TRUE_POSITIONS);
    for _ in 0..TRUE_POSITIONS {
        let mut truth = Vec::new();
        for (c, r) in [(target, 1.0), ([45.0, 10.0], 2.0)] {
            let (rho, t) = (r * rng.random::<f64>().sqrt(), rng.random::<f64>() * std::f64::consts::TAU);
            truth.push([c[0] + rho * t.cos(), c[1] + rho * t.sin()]);
        }
        values.push(realized(&sc, &res, &truth).0);
    }
    let (mean, p5) = mean_p5(&mut values);
    let _ = writeln!(
        md,
        "
**(c) A passive eavesdropper.** `{eve_case}`: guaranteed {:.3} bps/Hz (the same beams at the estimates: {:.3}); the eavesdropper, not the target, sets the worst Eve rate in {by_eve} of {} slots; with both at random points of their discs the realized secrecy averages {mean:.3} (5th percentile {p5:.3}). Status {:?}, {:.1} s.",
        res.metrics.objective_bps_hz,
        res.metrics.nominal.as_ref().map_or(f64::NAN, |m| m.objective_bps_hz),
        res.trajectory_m.len(),
        res.status,
        res.solve_ms / 1e3
    );
    Ok(())
}

/// Counts the solves it passes on, to check [`planned_solves`] against the run.
struct Counted<'a> {
    inner: &'a dyn Progress,
    solves: std::sync::atomic::AtomicUsize,
}

impl Progress for Counted<'_> {
    fn stage(&self, name: &str) {
        self.inner.stage(name);
    }
    fn solve_started(&self, label: std::fmt::Arguments<'_>) {
        self.solves.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        self.inner.solve_started(label);
    }
    fn solve_finished(&self) {
        self.inner.solve_finished();
    }
}

/// Generate `out/reproduction.md` and `out/figures/*.svg`.
pub fn run(out: &Path, progress: &dyn Progress) -> Result<(), String> {
    let counted = Counted { inner: progress, solves: Default::default() };
    let progress: &dyn Progress = &counted;
    let started = std::time::Instant::now();
    let fig_dir = out.join("figures");
    std::fs::create_dir_all(&fig_dir).map_err(|e| format!("creating {}: {e}", fig_dir.display()))?;
    let write = |name: &str, svg: String| std::fs::write(fig_dir.join(name), svg).map_err(|e| format!("writing {name}: {e}"));
    let mut md = String::new();
    md.push_str("# Reproduction of the paper's numerical results\n\n");
    md.push_str(&format!("Generated by `cargo run --release -- reproduce --out docs` (that is `isac-uav reproduce`; do not edit by hand). Scenario: the paper preset of MODEL.md §5 (`{{}}`; Rician, seed 1) unless a line says otherwise; the hover bound is off in the sweeps. Rician curves of Figs. 6–8 are Monte Carlo averages over {REALIZATIONS} channel draws (seeds 1–{REALIZATIONS}), given as mean ± the half-width of the 95% Student-t confidence interval of the mean, beside the LoS curves. `ao` runs with its default `exact` beam step in the sweeps and with the paper's `sca` step in Fig. 2. Wall time of this run: WALL_TIME.\n\n"));

    // Fig. 2: convergence at four transmit powers, joint and the paper's ao (SCA beams).
    progress.stage("Fig. 2");
    md.push_str("## Fig. 2: convergence at 30–33 dBm\n\n![convergence](figures/fig2_convergence.svg)\n\n| P (dBm) | joint (bps/Hz) | joint iterations | ao + SCA (bps/Hz) | ao + SCA iterations |\n|---|---|---|---|---|\n");
    let mut histories = Vec::new();
    let mut fig2_rates = Vec::new();
    for p in [30.0, 31.0, 32.0, 33.0] {
        let (_, j) = solve_one(progress, json!({"uav": {"tx_power_dbm": p}, "solver": {"upper_bound": false}}))?;
        let (_, a) = solve_one(progress, json!({"uav": {"tx_power_dbm": p}, "solver": {"algorithm": "ao", "beamforming": "sca", "upper_bound": false}}))?;
        let _ = writeln!(md, "| {p} | {:.3} | {} | {:.3} | {} |", j.metrics.avg_secrecy_rate_bps_hz, j.iterations, a.metrics.avg_secrecy_rate_bps_hz, a.iterations);
        fig2_rates.push((p, j.metrics.avg_secrecy_rate_bps_hz));
        histories.push((format!("joint {p} dBm"), j.convergence));
        histories.push((format!("ao+sca {p} dBm"), a.convergence));
    }
    let series: Vec<(&str, &[crate::solver::IterationRecord])> = histories.iter().map(|(l, h)| (l.as_str(), h.as_slice())).collect();
    write("fig2_convergence.svg", plot::convergence_svg(&series, "Objective vs outer iteration")?)?;

    // Fig. 6: trajectories at Γ = 5, 10, 15.
    progress.stage("Fig. 6");
    md.push_str("\n## Fig. 6: trajectories at Γ = 5, 10, 15 bps/Hz\n\n![trajectories](figures/fig6_trajectories.svg)\n\n| Γ (bps/Hz) | joint (bps/Hz) | hover bound (bps/Hz) | paper (bps/Hz) |\n|---|---|---|---|\n");
    let mut fig6 = Vec::new();
    for (gamma, paper) in PAPER_FIG6 {
        let (sc, r) = solve_one(progress, json!({"sensing": {"min_rate_bps_hz": gamma}}))?;
        let _ = writeln!(
            md,
            "| {gamma} | {:.3} | {} | {paper} |",
            r.metrics.avg_secrecy_rate_bps_hz,
            r.upper_bound_bps_hz.map_or("-".into(), |u| format!("{u:.3}"))
        );
        fig6.push((format!("Γ = {gamma}"), sc, r));
    }
    let fig6_mc = run_sweep_mc(
        progress,
        json!({"solver": {"upper_bound": false}}),
        "sensing.min_rate_bps_hz",
        PAPER_FIG6.iter().map(|(g, _)| json!(g)).collect(),
        vec![Algorithm::Joint],
        REALIZATIONS,
    )?;
    let _ = writeln!(md, "\nOver {REALIZATIONS} Rician draws `joint` averages (mean ± 95% CI, bps/Hz): {}.\n", fig6_mc.points.iter().map(|p| format!("Γ = {}: {}", p.value, cell(p))).collect::<Vec<_>>().join("; "));
    let paths: Vec<(&str, &SolveResult)> = fig6.iter().map(|(l, _, r)| (l.as_str(), r)).collect();
    write("fig6_trajectories.svg", plot::trajectory_svg(&fig6[0].1, &paths, "joint trajectories")?)?;
    let los6: Vec<(String, Scenario, SolveResult)> = PAPER_FIG6
        .iter()
        .map(|(g, _)| solve_one(progress, json!({"channel": {"model": "los"}, "sensing": {"min_rate_bps_hz": g}})).map(|(sc, r)| (format!("Γ = {g}"), sc, r)))
        .collect::<Result<_, _>>()?;
    let paths: Vec<(&str, &SolveResult)> = los6.iter().map(|(l, _, r)| (l.as_str(), r)).collect();
    write("fig6_trajectories_los.svg", plot::trajectory_svg(&los6[0].1, &paths, "joint trajectories, LoS channel")?)?;
    let _ = writeln!(
        md,
        "\nThe Rician small-scale fading is drawn independently in every slot, so every slot has its own best position, and with D = 30 m per slot the UAV can reach a different one each slot: the Rician paths above jump around the device. With the LoS channel every slot has the same value function and the paths are smooth (below); the same three cases give {:.3}, {:.3} and {:.3} bps/Hz (MODEL.md §5 expects about 16.1–16.4 / 11.5–11.8 / 6.5–6.8).\n\n![trajectories, LoS](figures/fig6_trajectories_los.svg)",
        los6[0].2.metrics.avg_secrecy_rate_bps_hz, los6[1].2.metrics.avg_secrecy_rate_bps_hz, los6[2].2.metrics.avg_secrecy_rate_bps_hz
    );

    // Fig. 7: secrecy rate against the number of slots.
    progress.stage("Fig. 7");
    let slots: Vec<Value> = [30, 40, 50, 60, 70].iter().map(|v| json!(v)).collect();
    let fig7 = run_sweep_mc(progress, json!({"solver": {"upper_bound": false}}), "time.slots", slots.clone(), sweep::all_algorithms(), REALIZATIONS)?;
    let fig7_los = run_sweep(progress, json!({"channel": {"model": "los"}, "solver": {"upper_bound": false}}), "time.slots", slots)?;
    write("fig7_slots.svg", plot::sweep_svg(&fig7, "avg_secrecy_rate_bps_hz")?)?;
    write("fig7_slots_los.svg", plot::sweep_svg(&fig7_los, "avg_secrecy_rate_bps_hz")?)?;
    let _ = write!(md, "\n## Fig. 7: secrecy rate against the number of slots S (Δ = 0.6 s fixed)\n\nRician, mean over {REALIZATIONS} draws with 95% error bars:\n\n![slots](figures/fig7_slots.svg)\n\nLoS:\n\n![slots, LoS](figures/fig7_slots_los.svg)\n\n");
    md.push_str(&mc_table(&fig7, &fig7_los, "slots"));

    // Fig. 8: secrecy rate against the sensing requirement.
    progress.stage("Fig. 8");
    let gammas = fig8_gammas();
    let fig8 = run_sweep_mc(progress, json!({"solver": {"upper_bound": false}}), "sensing.min_rate_bps_hz", gammas.clone(), sweep::all_algorithms(), REALIZATIONS)?;
    let fig8_los = run_sweep(progress, json!({"channel": {"model": "los"}, "solver": {"upper_bound": false}}), "sensing.min_rate_bps_hz", gammas)?;
    write("fig8_sensing.svg", plot::sweep_svg(&fig8, "avg_secrecy_rate_bps_hz")?)?;
    write("fig8_sensing_los.svg", plot::sweep_svg(&fig8_los, "avg_secrecy_rate_bps_hz")?)?;
    let _ = write!(md, "\n## Fig. 8: secrecy rate against the sensing requirement Γ\n\nRician, mean over {REALIZATIONS} draws with 95% error bars:\n\n![sensing](figures/fig8_sensing.svg)\n\nLoS:\n\n![sensing, LoS](figures/fig8_sensing_los.svg)\n\nShaded: no algorithm can meet the requirement in some slot (status `infeasible`, every draw); a cell notes how many draws were infeasible when only some were (the mean is over the others).\n\n");
    md.push_str(&mc_table(&fig8, &fig8_los, "bps/Hz"));

    // Discussion, with the numbers it rests on.
    let j5 = fig6[0].2.metrics.avg_secrecy_rate_bps_hz;
    let first_infeasible = fig8
        .points
        .iter()
        .filter(|p| p.status == Status::Infeasible)
        .filter_map(|p| p.value.as_f64())
        .fold(f64::INFINITY, f64::min);
    let monotone_power = fig2_rates.windows(2).all(|w| w[1].1 >= w[0].1 - 1e-9);
    let fig7_at = |slots: f64, alg: Algorithm| {
        fig7.points
            .iter()
            .find(|p| p.value.as_f64() == Some(slots) && p.algorithm == alg)
            .map_or("-".to_string(), |p| format!("{:.3}", p.avg_secrecy_rate_bps_hz))
    };
    let _ = write!(
        md,
        "\n## Where our numbers differ from the paper's, and why\n\n\
- **Levels.** At Γ = 5 the preset gives {j5:.2} bps/Hz against the paper's 15.7. The paper leaves ρ, Eve's noise and the sensing noise unstated or inconsistent (its table lists σ_t² = −100 dBm without a role and a sensing noise of \"5 dB\", which is not a power); MODEL.md fixes ρ = −30 dB, Eve's noise −80 dBm and σ_r² = −110 dBm. Different choices shift every curve, so only the trends and the ordering are comparable.\n\
- **Transmit power (Fig. 2).** The paper reads `||w|| ≤ P` literally; MODEL.md reads it as a power, `||w||² ≤ P`. Our secrecy rate {} with P from 30 to 33 dBm ({}). In the Eve-limited regime the optimum spends only the sensing minimum toward the target, so extra power goes to the device while Eve's rate is pinned by the sensing constraint; a device-limited rate would gain log2(10^0.1) ≈ 0.33 bps/Hz per dB, and we measure {:.3} bps/Hz per dB.\n\
- **Convergence (Fig. 2).** `joint` uses globally optimal per-slot beams and ascends the reduced problem directly; `ao` with SCA beams is the paper's Algorithm 1. Both are monotone; `ao` stops lower because its trajectory step freezes the steering vectors (MODEL.md fact 4), which the trust region makes safe but slow.\n\
- **Sensing requirement (Fig. 8).** Secrecy falls as Γ rises because every unit of echo is a unit of leaked signal: the sensing constraint forces `|h_eᴴw|² ≥ c`, and c grows like 2^Γ. From Γ = {} bps/Hz on, no position of the UAV can meet the requirement at full power toward the target in every slot, and every algorithm reports `infeasible` (the paper's figure stops before that point).\n\
- **Slots (Fig. 7).** With Δ fixed, more slots mean a longer flight and more time hovering near the device: `joint` goes from {} at S = 30 to {} at S = 70, `straight` from {} to {}.\n\
- **Receive beam.** The paper's MM step for `u` converges to maximum-ratio combining (MODEL.md fact 1); we use MRC directly.\n\
- **Objective.** The paper's common slack γ̄ would turn the sum into a max–min; we optimise the average it states as its objective (MODEL.md §4).\n\
- **Echo model.** The paper's `u^H h_ut h_ut^H w` mixes Nr- and Nt-dimensional vectors; MODEL.md's reading `u^H h_r h_e^H w` keeps its central coupling (the sensed target is the eavesdropper).\n",
        if monotone_power { "rises" } else { "does not rise monotonically" },
        fig2_rates.iter().map(|(p, r)| format!("{p} dBm: {r:.3}")).collect::<Vec<_>>().join(", "),
        (fig2_rates[3].1 - fig2_rates[0].1) / 3.0,
        if first_infeasible.is_finite() { format!("{first_infeasible}") } else { "beyond the swept range".into() },
        fig7_at(30.0, Algorithm::Joint),
        fig7_at(70.0, Algorithm::Joint),
        fig7_at(30.0, Algorithm::Straight),
        fig7_at(70.0, Algorithm::Straight),
    );
    let _ = writeln!(
        md,
        "\n`joint` ≥ every baseline at every swept point: {}.",
        if [&fig7, &fig8].iter().all(|r| {
            r.points.iter().filter(|p| p.algorithm == Algorithm::Joint && p.status != Status::Infeasible).all(|pj| {
                r.points
                    .iter()
                    .filter(|p| p.value == pj.value && p.status != Status::Infeasible)
                    .all(|p| p.avg_secrecy_rate_bps_hz <= pj.avg_secrecy_rate_bps_hz + 1e-9)
            })
        }) {
            "yes"
        } else {
            "no (see the tables)"
        }
    );
    crb_section(progress, &mut md, &write, &fig8_los)?;
    stream_section(progress, &mut md, &write, &fig8, &fig8_los, &los6)?;
    devices_section(progress, &mut md, &write)?;
    robust_section(progress, &mut md, &write)?;
    let solves = counted.solves.load(std::sync::atomic::Ordering::Relaxed);
    if solves != planned_solves() {
        eprintln!("note: the run made {solves} solves, planned_solves() says {}: keep it in step with run()", planned_solves());
    }
    let wall = format!("{:.1} s on {} threads, {solves} solves", started.elapsed().as_secs_f64(), crate::solver::Control::all_cores());
    let md = md.replace("WALL_TIME", &wall);
    std::fs::write(out.join("reproduction.md"), md).map_err(|e| format!("writing reproduction.md: {e}"))?;
    Ok(())
}
