//! Parameter sweeps: one base scenario, one dotted parameter path, a list of values, a list of
//! algorithms. Every (value, algorithm) pair is one solve. Planning validates everything up
//! front (all problems listed with their paths); running is the caller's choice: all cores
//! offline ([`run_offline`]) or the service's worker pool, one point per job.
//!
//! **Monte Carlo.** With `realizations: N > 1` each point is solved for the channel seeds
//! `channel.seed + 0..N` (wrapping) and reported as the statistics of those solves
//! ([`aggregate`], a pure function of the per-seed results): mean, sample standard deviation and
//! the half-width of a two-sided 95% Student-t confidence interval of the mean, with the per-seed
//! values. With LoS channels the seed is unused and all realizations coincide.

use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::model::{parse_scenario_value, Algorithm, FieldError, Scenario, ScenarioError};
use crate::progress::{NoProgress, Progress};
use crate::solver::{solve, Control, NoObserver, ReportOptions, SolveResult, Status};

/// Most points one sweep may have (values × algorithms).
pub const MAX_POINTS: usize = 1000;

/// A sweep request (`POST /v1/sweeps`, `isac-uav sweep`).
#[derive(Debug, Clone, Deserialize, Serialize)]
#[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
#[cfg_attr(feature = "service", schema(example = json!({"base": {"channel": {"model": "los"}}, "parameter": "sensing.min_rate_bps_hz", "values": [5, 10, 15], "algorithms": ["joint", "straight"]})))]
pub struct SweepRequest {
    /// Base scenario (MODEL.md §5); `{}` is the paper preset.
    #[serde(default = "empty_object")]
    #[cfg_attr(feature = "service", schema(value_type = crate::model::ScenarioInput))]
    pub base: Value,
    /// Dotted path of the swept field, e.g. `sensing.min_rate_bps_hz` or `uav.tx_power_dbm`.
    pub parameter: String,
    /// Values the parameter takes, in order (any JSON the field accepts).
    #[cfg_attr(feature = "service", schema(value_type = Vec<Object>))]
    pub values: Vec<Value>,
    /// Algorithms run at every value. Default: all five. At a value with `uav.sensing_stream`
    /// true, `mrt` (a single-stream baseline, MODEL.md §10) is left out while another runs.
    #[serde(default = "all_algorithms")]
    pub algorithms: Vec<Algorithm>,
    /// Channel draws per point, 1..=1000: point runs seeds `channel.seed + 0..N` and reports
    /// their mean, standard deviation and 95% confidence interval. Default 1 (one solve).
    #[serde(default = "one_realization")]
    #[cfg_attr(feature = "service", schema(minimum = 1, maximum = 1000, example = 100))]
    pub realizations: usize,
}

/// Most channel draws per sweep point.
pub const MAX_REALIZATIONS: usize = 1000;

fn one_realization() -> usize {
    1
}

fn empty_object() -> Value {
    Value::Object(Default::default())
}

pub fn all_algorithms() -> Vec<Algorithm> {
    vec![Algorithm::Joint, Algorithm::Ao, Algorithm::Straight, Algorithm::Mrt, Algorithm::Hover]
}

/// One planned point: `realizations` solves of `scenario` with seeds `seed + 0..N`.
#[derive(Debug, Clone)]
pub struct PlannedPoint {
    pub value: Value,
    /// Index of `value` in the request's `values`.
    pub value_index: usize,
    pub algorithm: Algorithm,
    /// The scenario of realization 0 (the base seed).
    pub scenario: Scenario,
    /// Channel draws of this point (≥ 1).
    pub realizations: usize,
}

impl PlannedPoint {
    /// Channel seed of realization `r`: `channel.seed + r`, wrapping at 2⁶⁴.
    pub fn seed(&self, r: usize) -> u64 {
        self.scenario.channel.seed.wrapping_add(r as u64)
    }

    /// The scenario of realization `r` (`r < realizations`).
    pub fn scenario_for(&self, r: usize) -> Scenario {
        let mut sc = self.scenario.clone();
        sc.channel.seed = self.seed(r);
        sc
    }
}

/// A validated sweep.
#[derive(Debug, Clone)]
pub struct SweepPlan {
    pub parameter: String,
    pub points: Vec<PlannedPoint>,
    /// Pairs left out: a single-stream baseline (`mrt`) at a value with `uav.sensing_stream`
    /// true, which the scenario refuses (MODEL.md §10), while another algorithm runs there.
    /// `(value index, algorithm, why)`.
    pub skipped: Vec<(usize, Algorithm, String)>,
}

impl SweepPlan {
    /// Solves the plan makes: every realization of every point.
    pub fn solves(&self) -> usize {
        self.points.iter().map(|p| p.realizations.max(1)).sum()
    }
}

/// One point of a finished sweep.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
pub struct SweepPoint {
    #[cfg_attr(feature = "service", schema(value_type = Object))]
    pub value: Value,
    pub algorithm: Algorithm,
    pub status: Status,
    /// The objective (`metrics.objective_bps_hz`), bps/Hz: the average secrecy rate with one
    /// device, fact 7's value with several.
    pub objective_bps_hz: f64,
    /// bps/Hz (with several devices the sum `Σ_k R̄_k`).
    pub avg_secrecy_rate_bps_hz: f64,
    /// Several devices: `min_k R̄_k`, bps/Hz.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub min_device_secrecy_rate_bps_hz: Option<f64>,
    /// bps/Hz.
    pub min_sensing_rate_bps_hz: f64,
    /// Bound on the objective, bps/Hz; absent when not computed.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub upper_bound_bps_hz: Option<f64>,
    /// One device: the mean over slots of the secrecy capacity at the reported positions
    /// (MODEL.md fact 12, `metrics.per_slot.secrecy_capacity_bps_hz`), bps/Hz: the limit no
    /// transmission from that path beats. Absent with several devices and when infeasible.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub avg_secrecy_capacity_bps_hz: Option<f64>,
    pub iterations: usize,
    pub solve_ms: f64,
    /// Monte Carlo statistics over the channel draws; absent with one realization.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub statistics: Option<PointStatistics>,
}

impl SweepPoint {
    /// The point of one solve: [`aggregate`] of its single run (a one-run point reports no
    /// seed, so the seed given to the run does not matter).
    pub fn from_result(value: Value, r: &SolveResult) -> Self {
        aggregate(value, r.algorithm, &[SeedRun::from_result(0, r)])
    }
}

/// What one realization (one seed) of a point produced: the per-seed input of [`aggregate`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
pub struct SeedRun {
    pub seed: u64,
    pub status: Status,
    /// bps/Hz (absent in runs stored before several devices existed: then the average rate).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub objective_bps_hz: Option<f64>,
    /// bps/Hz.
    pub avg_secrecy_rate_bps_hz: f64,
    /// Several devices: `min_k R̄_k`, bps/Hz.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub min_device_secrecy_rate_bps_hz: Option<f64>,
    /// bps/Hz.
    pub min_sensing_rate_bps_hz: f64,
    /// bps/Hz; absent when not computed.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub upper_bound_bps_hz: Option<f64>,
    /// One device: the mean of `metrics.per_slot.secrecy_capacity_bps_hz`, bps/Hz (absent in
    /// runs stored before it existed, with several devices, and when infeasible).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub avg_secrecy_capacity_bps_hz: Option<f64>,
    pub iterations: usize,
    pub solve_ms: f64,
}

impl SeedRun {
    /// The objective, bps/Hz.
    pub fn objective(&self) -> f64 {
        self.objective_bps_hz.unwrap_or(self.avg_secrecy_rate_bps_hz)
    }

    pub fn from_result(seed: u64, r: &SolveResult) -> Self {
        SeedRun {
            seed,
            status: r.status,
            objective_bps_hz: Some(r.metrics.objective_bps_hz),
            min_device_secrecy_rate_bps_hz: r.metrics.min_device_secrecy_rate_bps_hz,
            avg_secrecy_rate_bps_hz: r.metrics.avg_secrecy_rate_bps_hz,
            min_sensing_rate_bps_hz: r.metrics.min_sensing_rate_bps_hz,
            upper_bound_bps_hz: r.upper_bound_bps_hz,
            avg_secrecy_capacity_bps_hz: r
                .metrics
                .per_slot
                .secrecy_capacity_bps_hz
                .as_ref()
                .filter(|c| !c.is_empty())
                .map(|c| c.iter().sum::<f64>() / c.len() as f64),
            iterations: r.iterations,
            solve_ms: r.solve_ms,
        }
    }
}

/// Statistics of one metric over a point's realizations.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
pub struct MetricStats {
    /// Mean over the counted seeds (see [`PointStatistics::counted`]).
    pub mean: f64,
    /// Sample standard deviation (divisor n − 1) over the counted seeds; null when n < 2.
    pub std: Option<f64>,
    /// Half-width of the two-sided 95% Student-t confidence interval of the mean,
    /// `t_{0.975, n−1}·std/√n`; null when n < 2.
    pub ci95: Option<f64>,
    /// The value of every seed, in seed order (counted or not).
    pub values: Vec<f64>,
}

/// A Monte Carlo point's statistics (present when `realizations > 1`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
pub struct PointStatistics {
    pub realizations: usize,
    /// Channel seeds, `channel.seed + 0..N` (u64, wrapping; JavaScript's `JSON.parse` rounds
    /// those above 2^53 − 1).
    pub seeds: Vec<u64>,
    /// Status of every seed, in seed order.
    pub statuses: Vec<Status>,
    /// Seeds the statistics are taken over: those not `infeasible` (all seeds when every one
    /// is infeasible). An infeasible draw has no solution to average.
    pub counted: usize,
    pub objective_bps_hz: MetricStats,
    pub avg_secrecy_rate_bps_hz: MetricStats,
    /// Several devices: `min_k R̄_k`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub min_device_secrecy_rate_bps_hz: Option<MetricStats>,
    pub min_sensing_rate_bps_hz: MetricStats,
    /// Present when every counted seed computed the bound.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub upper_bound_bps_hz: Option<MetricStats>,
    /// Present when every counted seed reports the secrecy capacity (one device).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub avg_secrecy_capacity_bps_hz: Option<MetricStats>,
    pub iterations: MetricStats,
    pub solve_ms: MetricStats,
}

/// Two-sided 95% quantile of Student's t with `dof` degrees of freedom, `t_{0.975, dof}`:
/// tabulated to 9 digits for `dof ≤ 30`, beyond that the Cornish–Fisher expansion in `1/dof`
/// to fifth order (error below 1e-9 there).
pub fn student_t_975(dof: usize) -> f64 {
    const TABLE: [f64; 30] = [
        12.706204736, 4.302652730, 3.182446305, 2.776445105, 2.570581836, 2.446911851, 2.364624252, 2.306004135,
        2.262157163, 2.228138852, 2.200985160, 2.178812830, 2.160368656, 2.144786688, 2.131449546, 2.119905299,
        2.109815578, 2.100922040, 2.093024054, 2.085963447, 2.079613845, 2.073873068, 2.068657610, 2.063898562,
        2.059538553, 2.055529439, 2.051830516, 2.048407142, 2.045229642, 2.042272456,
    ];
    if dof == 0 {
        return f64::INFINITY;
    }
    if dof <= TABLE.len() {
        return TABLE[dof - 1];
    }
    let z: f64 = 1.959_963_984_540_054;
    let v = dof as f64;
    let (z3, z5, z7, z9) = (z.powi(3), z.powi(5), z.powi(7), z.powi(9));
    let g1 = (z3 + z) / 4.0;
    let g2 = (5.0 * z5 + 16.0 * z3 + 3.0 * z) / 96.0;
    let g3 = (3.0 * z7 + 19.0 * z5 + 17.0 * z3 - 15.0 * z) / 384.0;
    let g4 = (79.0 * z9 + 776.0 * z7 + 1482.0 * z5 - 1920.0 * z3 - 945.0 * z) / 92160.0;
    let z11 = z.powi(11);
    let g5 = (27.0 * z11 + 339.0 * z9 + 930.0 * z7 - 1782.0 * z5 - 765.0 * z3 + 17955.0 * z) / 368640.0;
    z + g1 / v + g2 / (v * v) + g3 / v.powi(3) + g4 / v.powi(4) + g5 / v.powi(5)
}

/// Mean, sample standard deviation and 95% half-width of the entries of `values` selected by
/// `counted`, plus all values.
pub fn metric_stats(values: Vec<f64>, counted: &[bool]) -> MetricStats {
    let used: Vec<f64> = values.iter().zip(counted).filter(|(_, &c)| c).map(|(&v, _)| v).collect();
    let n = used.len();
    let mean = if n == 0 { f64::NAN } else { used.iter().sum::<f64>() / n as f64 };
    let (std, ci95) = if n >= 2 {
        let var = used.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
        let std = var.sqrt();
        (Some(std), Some(student_t_975(n - 1) * std / (n as f64).sqrt()))
    } else {
        (None, None)
    };
    MetricStats { mean, std, ci95, values }
}

/// The point of `value`/`algorithm` from its per-seed runs (in seed order), a pure function: the
/// offline runner and the HTTP service both call it once every seed of a point has finished.
///
/// - One run: that run's values (no `statistics`); this is [`SweepPoint::from_result`].
/// - Several: the scalar fields are the means over the counted seeds (`iterations` rounded),
///   `status` is `infeasible` if every seed is, else the least favourable status among the
///   counted seeds (`cancelled` > `time_limit` > `max_iterations` > `converged`), and
///   `statistics` holds mean, std, ci95 and per-seed values of every metric.
///
/// An empty `runs` gives a `cancelled` point with NaN metrics (nothing ran).
pub fn aggregate(value: Value, algorithm: Algorithm, runs: &[SeedRun]) -> SweepPoint {
    if let [r] = runs {
        return SweepPoint {
            value,
            algorithm,
            status: r.status,
            objective_bps_hz: r.objective(),
            min_device_secrecy_rate_bps_hz: r.min_device_secrecy_rate_bps_hz,
            avg_secrecy_rate_bps_hz: r.avg_secrecy_rate_bps_hz,
            min_sensing_rate_bps_hz: r.min_sensing_rate_bps_hz,
            upper_bound_bps_hz: r.upper_bound_bps_hz,
            avg_secrecy_capacity_bps_hz: r.avg_secrecy_capacity_bps_hz,
            iterations: r.iterations,
            solve_ms: r.solve_ms,
            statistics: None,
        };
    }
    let all_infeasible = runs.iter().all(|r| r.status == Status::Infeasible);
    let counted: Vec<bool> = runs.iter().map(|r| all_infeasible || r.status != Status::Infeasible).collect();
    let severity = |s: Status| match s {
        Status::Converged => 0,
        Status::Uncertified => 1,
        Status::MaxIterations => 2,
        Status::TimeLimit => 3,
        Status::Cancelled => 4,
        Status::Infeasible => 5,
    };
    let status = if runs.is_empty() {
        Status::Cancelled
    } else if all_infeasible {
        Status::Infeasible
    } else {
        runs.iter().zip(&counted).filter(|(_, &c)| c).map(|(r, _)| r.status).max_by_key(|&s| severity(s)).unwrap_or(Status::Converged)
    };
    let col = |f: &dyn Fn(&SeedRun) -> f64| metric_stats(runs.iter().map(f).collect(), &counted);
    let secrecy = col(&|r| r.avg_secrecy_rate_bps_hz);
    let objective = col(&|r| r.objective());
    let min_device = runs
        .iter()
        .all(|r| r.min_device_secrecy_rate_bps_hz.is_some())
        .then(|| col(&|r| r.min_device_secrecy_rate_bps_hz.unwrap_or(f64::NAN)))
        .filter(|_| !runs.is_empty());
    let sensing = col(&|r| r.min_sensing_rate_bps_hz);
    let bound_everywhere = runs.iter().zip(&counted).all(|(r, &c)| !c || r.upper_bound_bps_hz.is_some());
    let bound = (bound_everywhere && !runs.is_empty()).then(|| col(&|r| r.upper_bound_bps_hz.unwrap_or(f64::NAN)));
    let capacity_everywhere = runs.iter().zip(&counted).all(|(r, &c)| !c || r.avg_secrecy_capacity_bps_hz.is_some());
    let capacity =
        (capacity_everywhere && !runs.is_empty()).then(|| col(&|r| r.avg_secrecy_capacity_bps_hz.unwrap_or(f64::NAN)));
    let iterations = col(&|r| r.iterations as f64);
    let solve_ms = col(&|r| r.solve_ms);
    SweepPoint {
        value,
        algorithm,
        status,
        objective_bps_hz: objective.mean,
        min_device_secrecy_rate_bps_hz: min_device.as_ref().map(|m| m.mean),
        avg_secrecy_rate_bps_hz: secrecy.mean,
        min_sensing_rate_bps_hz: sensing.mean,
        upper_bound_bps_hz: bound.as_ref().map(|b| b.mean),
        avg_secrecy_capacity_bps_hz: capacity.as_ref().map(|c| c.mean),
        iterations: if iterations.mean.is_finite() { iterations.mean.round() as usize } else { 0 },
        solve_ms: solve_ms.mean,
        statistics: Some(PointStatistics {
            realizations: runs.len(),
            seeds: runs.iter().map(|r| r.seed).collect(),
            statuses: runs.iter().map(|r| r.status).collect(),
            counted: counted.iter().filter(|&&c| c).count(),
            objective_bps_hz: objective,
            avg_secrecy_rate_bps_hz: secrecy,
            min_device_secrecy_rate_bps_hz: min_device,
            min_sensing_rate_bps_hz: sensing,
            upper_bound_bps_hz: bound,
            avg_secrecy_capacity_bps_hz: capacity,
            iterations,
            solve_ms,
        }),
    }
}

/// A finished sweep (`GET /v1/sweeps/{id}` body, `isac-uav sweep` output).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
pub struct SweepResult {
    pub parameter: String,
    /// One per value and algorithm, values outer, algorithms inner, in request order; a
    /// single-stream baseline (`mrt`) is left out at values with `uav.sensing_stream` true.
    pub points: Vec<SweepPoint>,
}

/// Set the field at a dotted path. A segment that is a number indexes an array
/// (`devices.1.weight`); the array element must exist. Missing objects on the way are created.
fn set_path(doc: &mut Value, path: &[&str], value: Value) -> Result<(), String> {
    let mut cur = doc;
    for (i, key) in path.iter().enumerate() {
        let last = i + 1 == path.len();
        let here = || if i == 0 { "the scenario".to_string() } else { format!("`{}`", path[..i].join(".")) };
        cur = match cur {
            Value::Array(list) => {
                let index: usize = key.parse().map_err(|_| format!("{} is an array: `{key}` must be an index", here()))?;
                let len = list.len();
                let slot = list.get_mut(index).ok_or_else(|| format!("{} has {len} entries, so index {index} does not exist", here()))?;
                if last {
                    *slot = value;
                    return Ok(());
                }
                slot
            }
            Value::Object(obj) => {
                if last {
                    obj.insert(key.to_string(), value);
                    return Ok(());
                }
                if path[i + 1].parse::<usize>().is_ok() && !obj.get(*key).is_some_and(Value::is_array) {
                    return Err(format!("`{}` must be an array in the base scenario to index it", path[..=i].join(".")));
                }
                obj.entry(key.to_string()).or_insert_with(empty_object)
            }
            _ => return Err(format!("{} is not an object or an array", here())),
        };
    }
    Ok(())
}

/// Top-level fields that are values themselves, so they can be swept by their bare name.
const TOP_LEVEL_VALUES: [&str; 3] = ["objective", "devices", "device"];

/// Validate a sweep: the base, the parameter path and every value, all problems at once.
pub fn plan(req: &SweepRequest) -> Result<SweepPlan, Vec<FieldError>> {
    let mut errors = Vec::new();
    let err = |path: &str, message: String| FieldError { path: path.to_string(), message };
    let segments: Vec<&str> = req.parameter.split('.').collect();
    let bare_value = segments.len() == 1 && TOP_LEVEL_VALUES.contains(&segments[0]);
    if req.parameter.is_empty() || segments.iter().any(|s| s.is_empty()) || (segments.len() < 2 && !bare_value) {
        errors.push(err(
            "parameter",
            format!(
                "must be a dotted field path such as `sensing.min_rate_bps_hz` or `devices.1.weight` (or one of {}), got `{}`",
                TOP_LEVEL_VALUES.map(|v| format!("`{v}`")).join(", "),
                req.parameter
            ),
        ));
    } else if segments[0] == "solver" && segments.get(1) == Some(&"algorithm") {
        errors.push(err("parameter", "sweep algorithms through `algorithms`, not the parameter".into()));
    }
    if req.values.is_empty() {
        errors.push(err("values", "must not be empty".into()));
    }
    if req.algorithms.is_empty() {
        errors.push(err("algorithms", "must not be empty".into()));
    }
    if !(1..=MAX_REALIZATIONS).contains(&req.realizations) {
        errors.push(err("realizations", format!("must be 1..={MAX_REALIZATIONS}, got {}", req.realizations)));
    }
    let total = req.values.len() * req.algorithms.len();
    if total > MAX_POINTS {
        errors.push(err("values", format!("values × algorithms must be at most {MAX_POINTS}, got {total}")));
    }
    if !req.base.is_object() {
        errors.push(err("base", "must be a scenario object".into()));
    } else {
        match parse_scenario_value(req.base.clone()) {
            Ok(_) => {}
            Err(ScenarioError::Invalid(es)) => errors.extend(es.into_iter().map(|e| err(&join("base", &e.path), e.message))),
            Err(ScenarioError::Malformed(m)) => errors.push(err("base", m)),
        }
    }
    if !errors.is_empty() {
        return Err(errors);
    }
    let mut points = Vec::with_capacity(total);
    let mut skipped = Vec::new();
    for (i, value) in req.values.iter().enumerate() {
        let mut doc = req.base.clone();
        if let Err(m) = set_path(&mut doc, &segments, value.clone()) {
            errors.push(err("parameter", m));
            break;
        }
        let before = points.len();
        let mut refused: Vec<(Algorithm, String)> = Vec::new();
        for &algorithm in &req.algorithms {
            let mut d = doc.clone();
            set_path(&mut d, &["solver", "algorithm"], serde_json::to_value(algorithm).expect("enum serialises"))
                .expect("solver is an object in a valid scenario");
            match parse_scenario_value(d) {
                Ok(scenario) => {
                    points.push(PlannedPoint { value: value.clone(), value_index: i, algorithm, scenario, realizations: req.realizations })
                }
                // Only the algorithm is refused (MODEL.md §10: `mrt` with the sensing stream):
                // the value is fine for the others, so this pair is left out.
                Err(ScenarioError::Invalid(es)) if es.iter().all(|e| e.path == "solver.algorithm") => {
                    refused.push((algorithm, es.iter().map(|e| format!("{}: {}", e.path, e.message)).collect::<Vec<_>>().join("; ")));
                }
                Err(ScenarioError::Invalid(es)) => {
                    for e in es {
                        // An unknown field at the parameter path means the path is wrong.
                        let path = if e.message.starts_with("unknown field") { "parameter".to_string() } else { format!("values[{i}]") };
                        errors.push(err(&path, format!("{}: {}", e.path, e.message)));
                    }
                    break; // the same value fails for every algorithm
                }
                Err(ScenarioError::Malformed(m)) => errors.push(err(&format!("values[{i}]"), m)),
            }
        }
        if points.len() > before {
            skipped.extend(refused.into_iter().map(|(a, why)| (i, a, why)));
        } else {
            // No algorithm runs at this value: that is an error, not a gap.
            errors.extend(refused.into_iter().map(|(_, why)| err(&format!("values[{i}]"), why)));
        }
    }
    errors.dedup();
    if errors.is_empty() {
        Ok(SweepPlan { parameter: req.parameter.clone(), points, skipped })
    } else {
        Err(errors)
    }
}

fn join(prefix: &str, path: &str) -> String {
    if path.is_empty() {
        prefix.to_string()
    } else {
        format!("{prefix}.{path}")
    }
}

/// Solve one realization of a planned point (one seed).
pub fn run_seed(point: &PlannedPoint, r: usize, control: &Control) -> SeedRun {
    let res = solve(&point.scenario_for(r), control, &mut NoObserver, ReportOptions::default());
    SeedRun::from_result(point.seed(r), &res)
}

/// Solve every realization of one planned point in turn and aggregate them.
pub fn run_point(point: &PlannedPoint, control: &Control) -> SweepPoint {
    let runs: Vec<SeedRun> = (0..point.realizations.max(1)).map(|r| run_seed(point, r, control)).collect();
    aggregate(point.value.clone(), point.algorithm, &runs)
}

/// Run every solve (point × realization) on `threads` threads, one solve per thread at a
/// time (independent solves parallelise better than the inside of one solve); results in plan
/// order, each point aggregated from its seeds in seed order.
pub fn run_offline(plan: &SweepPlan, threads: usize) -> SweepResult {
    run_offline_with(plan, threads, &NoProgress)
}

/// [`run_offline`], telling `progress` as each solve starts and ends (the command line's bar).
pub fn run_offline_with(plan: &SweepPlan, threads: usize, progress: &dyn Progress) -> SweepResult {
    let tasks: Vec<(usize, usize)> =
        plan.points.iter().enumerate().flat_map(|(i, p)| (0..p.realizations.max(1)).map(move |r| (i, r))).collect();
    let runs = crate::solver::parallel_map(tasks.len(), threads, |t| {
        let (i, r) = tasks[t];
        let p = &plan.points[i];
        progress.solve_started(format_args!("{} = {} · {} · seed {}", plan.parameter, p.value, p.algorithm.as_str(), p.seed(r)));
        let control = Control::new(p.scenario.solver.time_limit_s);
        let run = run_seed(p, r, &control);
        progress.solve_finished();
        run
    });
    let mut runs = runs.into_iter();
    let points = plan
        .points
        .iter()
        .map(|p| {
            let mine: Vec<SeedRun> = runs.by_ref().take(p.realizations.max(1)).collect();
            aggregate(p.value.clone(), p.algorithm, &mine)
        })
        .collect();
    SweepResult { parameter: plan.parameter.clone(), points }
}

/// CSV with a header line; the value column is the JSON text of the value. Then the
/// realizations and, for Monte Carlo points, the secrecy rate's standard deviation and 95%
/// half-width (empty otherwise); then the objective and, with several devices, `min_k R̄_k`; last
/// the mean secrecy capacity (one device; empty otherwise).
pub fn to_csv(result: &SweepResult) -> String {
    let mut out = String::from(
        "parameter,value,algorithm,status,avg_secrecy_rate_bps_hz,min_sensing_rate_bps_hz,upper_bound_bps_hz,iterations,solve_ms,realizations,avg_secrecy_rate_std_bps_hz,avg_secrecy_rate_ci95_bps_hz,objective_bps_hz,min_device_secrecy_rate_bps_hz,avg_secrecy_capacity_bps_hz\n",
    );
    let opt = |v: Option<f64>| v.map(|v| v.to_string()).unwrap_or_default();
    for p in &result.points {
        let value = p.value.to_string();
        let value = if value.contains(',') || value.contains('"') { format!("\"{}\"", value.replace('"', "\"\"")) } else { value };
        let stats = p.statistics.as_ref();
        out.push_str(&format!(
            "{},{},{},{},{},{},{},{},{:.3},{},{},{},{},{},{}\n",
            result.parameter,
            value,
            p.algorithm.as_str(),
            serde_json::to_value(p.status).ok().and_then(|v| v.as_str().map(String::from)).unwrap_or_default(),
            p.avg_secrecy_rate_bps_hz,
            p.min_sensing_rate_bps_hz,
            opt(p.upper_bound_bps_hz),
            p.iterations,
            p.solve_ms,
            stats.map_or(1, |s| s.realizations),
            opt(stats.and_then(|s| s.avg_secrecy_rate_bps_hz.std)),
            opt(stats.and_then(|s| s.avg_secrecy_rate_bps_hz.ci95)),
            p.objective_bps_hz,
            opt(p.min_device_secrecy_rate_bps_hz),
            opt(p.avg_secrecy_capacity_bps_hz),
        ));
    }
    out
}
