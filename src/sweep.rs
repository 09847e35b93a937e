//! Parameter sweeps: one base scenario, one dotted parameter path, a list of values, a list of
//! algorithms. Every (value, algorithm) pair is one solve. Planning validates everything up
//! front (all problems listed with their paths); running is the caller's choice: all cores
//! offline ([`run_offline`]) or the service's worker pool, one point per job.

use std::sync::atomic::{AtomicUsize, Ordering};

use serde::{Deserialize, Serialize};
use serde_json::Value;
use utoipa::ToSchema;

use crate::model::{parse_scenario_value, Algorithm, FieldError, Scenario, ScenarioError};
use crate::solver::{solve, Control, NoObserver, ReportOptions, SolveResult, Status};

/// Most points one sweep may have (values × algorithms).
pub const MAX_POINTS: usize = 1000;

/// A sweep request (`POST /v1/sweeps`, `isac-uav sweep`).
#[derive(Debug, Clone, Deserialize, Serialize, ToSchema)]
#[serde(deny_unknown_fields)]
#[schema(example = json!({"base": {"channel": {"model": "los"}}, "parameter": "sensing.min_rate_bps_hz", "values": [5, 10, 15], "algorithms": ["joint", "straight"]}))]
pub struct SweepRequest {
    /// Base scenario (MODEL.md §5); `{}` is the paper preset.
    #[serde(default = "empty_object")]
    #[schema(value_type = crate::model::ScenarioInput)]
    pub base: Value,
    /// Dotted path of the swept field, e.g. `sensing.min_rate_bps_hz` or `uav.tx_power_dbm`.
    pub parameter: String,
    /// Values the parameter takes, in order (any JSON the field accepts).
    #[schema(value_type = Vec<Object>)]
    pub values: Vec<Value>,
    /// Algorithms run at every value. Default: all five.
    #[serde(default = "all_algorithms")]
    pub algorithms: Vec<Algorithm>,
}

fn empty_object() -> Value {
    Value::Object(Default::default())
}

pub fn all_algorithms() -> Vec<Algorithm> {
    vec![Algorithm::Joint, Algorithm::Ao, Algorithm::Straight, Algorithm::Mrt, Algorithm::Hover]
}

/// One planned solve.
#[derive(Debug, Clone)]
pub struct PlannedPoint {
    pub value: Value,
    pub algorithm: Algorithm,
    pub scenario: Scenario,
}

/// A validated sweep.
#[derive(Debug, Clone)]
pub struct SweepPlan {
    pub parameter: String,
    pub points: Vec<PlannedPoint>,
}

/// One point of a finished sweep.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct SweepPoint {
    #[schema(value_type = Object)]
    pub value: Value,
    pub algorithm: Algorithm,
    pub status: Status,
    /// bps/Hz.
    pub avg_secrecy_rate_bps_hz: f64,
    /// bps/Hz.
    pub min_sensing_rate_bps_hz: f64,
    /// bps/Hz; absent when not computed.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub upper_bound_bps_hz: Option<f64>,
    pub iterations: usize,
    pub solve_ms: f64,
}

impl SweepPoint {
    pub fn from_result(value: Value, r: &SolveResult) -> Self {
        SweepPoint {
            value,
            algorithm: r.algorithm,
            status: r.status,
            avg_secrecy_rate_bps_hz: r.metrics.avg_secrecy_rate_bps_hz,
            min_sensing_rate_bps_hz: r.metrics.min_sensing_rate_bps_hz,
            upper_bound_bps_hz: r.upper_bound_bps_hz,
            iterations: r.iterations,
            solve_ms: r.solve_ms,
        }
    }
}

/// A finished sweep (`GET /v1/sweeps/{id}` body, `isac-uav sweep` output).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct SweepResult {
    pub parameter: String,
    /// One per value and algorithm, values outer, algorithms inner, in request order.
    pub points: Vec<SweepPoint>,
}

fn set_path(doc: &mut Value, path: &[&str], value: Value) -> Result<(), String> {
    let mut cur = doc;
    for (i, key) in path.iter().enumerate() {
        let obj = cur.as_object_mut().ok_or_else(|| format!("`{}` is not an object", path[..i].join(".")))?;
        if i + 1 == path.len() {
            obj.insert(key.to_string(), value);
            return Ok(());
        }
        cur = obj.entry(key.to_string()).or_insert_with(empty_object);
    }
    Ok(())
}

/// Validate a sweep: the base, the parameter path and every value, all problems at once.
pub fn plan(req: &SweepRequest) -> Result<SweepPlan, Vec<FieldError>> {
    let mut errors = Vec::new();
    let err = |path: &str, message: String| FieldError { path: path.to_string(), message };
    let segments: Vec<&str> = req.parameter.split('.').collect();
    if req.parameter.is_empty() || segments.iter().any(|s| s.is_empty()) || segments.len() < 2 {
        errors.push(err("parameter", format!("must be a dotted field path such as `sensing.min_rate_bps_hz`, got `{}`", req.parameter)));
    } else if segments[0] == "solver" && segments.get(1) == Some(&"algorithm") {
        errors.push(err("parameter", "sweep algorithms through `algorithms`, not the parameter".into()));
    }
    if req.values.is_empty() {
        errors.push(err("values", "must not be empty".into()));
    }
    if req.algorithms.is_empty() {
        errors.push(err("algorithms", "must not be empty".into()));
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
    for (i, value) in req.values.iter().enumerate() {
        let mut doc = req.base.clone();
        if let Err(m) = set_path(&mut doc, &segments, value.clone()) {
            errors.push(err("parameter", m));
            break;
        }
        for &algorithm in &req.algorithms {
            let mut d = doc.clone();
            set_path(&mut d, &["solver", "algorithm"], serde_json::to_value(algorithm).expect("enum serialises"))
                .expect("solver is an object in a valid scenario");
            match parse_scenario_value(d) {
                Ok(scenario) => points.push(PlannedPoint { value: value.clone(), algorithm, scenario }),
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
    }
    errors.dedup();
    if errors.is_empty() {
        Ok(SweepPlan { parameter: req.parameter.clone(), points })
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

/// Solve one planned point.
pub fn run_point(point: &PlannedPoint, control: &Control) -> SweepPoint {
    let r = solve(&point.scenario, control, &mut NoObserver, ReportOptions::default());
    SweepPoint::from_result(point.value.clone(), &r)
}

/// Run every point on `threads` threads; results in plan order.
pub fn run_offline(plan: &SweepPlan, threads: usize) -> SweepResult {
    let next = AtomicUsize::new(0);
    let slots: Vec<std::sync::Mutex<Option<SweepPoint>>> = plan.points.iter().map(|_| std::sync::Mutex::new(None)).collect();
    std::thread::scope(|scope| {
        for _ in 0..threads.max(1).min(plan.points.len().max(1)) {
            scope.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                let Some(p) = plan.points.get(i) else { break };
                let control = Control::new(p.scenario.solver.time_limit_s);
                let point = run_point(p, &control);
                *slots[i].lock().unwrap_or_else(|e| e.into_inner()) = Some(point);
            });
        }
    });
    SweepResult {
        parameter: plan.parameter.clone(),
        points: slots.into_iter().map(|m| m.into_inner().unwrap_or_else(|e| e.into_inner()).expect("every point ran")).collect(),
    }
}

/// CSV with a header line; the value column is the JSON text of the value.
pub fn to_csv(result: &SweepResult) -> String {
    let mut out = String::from(
        "parameter,value,algorithm,status,avg_secrecy_rate_bps_hz,min_sensing_rate_bps_hz,upper_bound_bps_hz,iterations,solve_ms\n",
    );
    for p in &result.points {
        let value = p.value.to_string();
        let value = if value.contains(',') || value.contains('"') { format!("\"{}\"", value.replace('"', "\"\"")) } else { value };
        out.push_str(&format!(
            "{},{},{},{},{},{},{},{},{:.3}\n",
            result.parameter,
            value,
            p.algorithm.as_str(),
            serde_json::to_value(p.status).ok().and_then(|v| v.as_str().map(String::from)).unwrap_or_default(),
            p.avg_secrecy_rate_bps_hz,
            p.min_sensing_rate_bps_hz,
            p.upper_bound_bps_hz.map(|v| v.to_string()).unwrap_or_default(),
            p.iterations,
            p.solve_ms
        ));
    }
    out
}
