//! Solvers of MODEL.md §3–4 and the result of §6.
//!
//! Entry point: [`solve`]. Every iterative algorithm is split argmin-style into a *step*
//! (one outer iteration, [`Ascent::step`]), the *loop* ([`drive`]: stopping rules, cancellation,
//! time limit) and the *observer* ([`Observer`]: progress reporting). The service drives jobs
//! through exactly this API; nothing here depends on the service.

pub mod ao;
pub mod ao_multi;
pub mod baselines;
pub mod beam;
pub mod bound;
pub mod conic;
pub mod joint;
pub mod kind;
pub mod metrics;
pub mod multi;
pub mod receive;
pub mod region;
pub mod robust;
pub mod sca;
pub mod schedule;
pub mod trajectory;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::channel::{CVec, ChannelField};
use crate::model::{Objective, Point2, Scenario, System};
pub use metrics::Metrics;

/// How a solve ended (MODEL.md §6). Not converging is a status, not an error.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum Status {
    /// Relative objective change fell below `solver.tolerance`.
    Converged,
    /// `solver.max_iterations` outer iterations ran.
    MaxIterations,
    /// `solver.time_limit_s` elapsed; the best solution so far is returned.
    TimeLimit,
    /// Cancelled by the caller; the best solution so far is returned.
    Cancelled,
    /// No trajectory meets mobility and sensing; see `infeasibility`.
    Infeasible,
}

/// One outer iteration as reported to observers and in `convergence`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
pub struct IterationRecord {
    /// 0 is the initial point.
    pub iteration: usize,
    /// Average secrecy rate after this iteration, bps/Hz.
    pub objective_bps_hz: f64,
    /// Time since the solve started, ms.
    pub elapsed_ms: f64,
}

/// Receives every outer iteration as it happens.
pub trait Observer {
    fn on_iteration(&mut self, record: &IterationRecord);
}

/// An observer that ignores everything.
pub struct NoObserver;
impl Observer for NoObserver {
    fn on_iteration(&mut self, _: &IterationRecord) {}
}

impl<F: FnMut(&IterationRecord)> Observer for F {
    fn on_iteration(&mut self, record: &IterationRecord) {
        self(record)
    }
}

/// Cooperative cancellation and the wall-clock deadline (checked once per outer iteration, and
/// by Clarabel at every interior-point iteration of a program), and how many threads one solve
/// may use.
#[derive(Debug, Clone)]
pub struct Control {
    pub cancel: Arc<AtomicBool>,
    pub started: Instant,
    pub time_limit_s: f64,
    /// Threads one solve may use for independent work (the hover bound's per-slot searches,
    /// the starts of `joint`), via `std::thread::scope`; 1 (the default) keeps the solve on the
    /// calling thread. Results do not depend on it: the work is split into fixed pieces whose
    /// results are combined in a fixed order.
    pub threads: usize,
}

impl Control {
    pub fn new(time_limit_s: f64) -> Self {
        Control { cancel: Arc::new(AtomicBool::new(false)), started: Instant::now(), time_limit_s, threads: 1 }
    }
    pub fn with_cancel(time_limit_s: f64, cancel: Arc<AtomicBool>) -> Self {
        Control { cancel, started: Instant::now(), time_limit_s, threads: 1 }
    }
    /// The same control with `threads` threads (at least 1) for one solve.
    pub fn with_threads(mut self, threads: usize) -> Self {
        self.threads = threads.max(1);
        self
    }
    /// All cores of this machine (for the CLI; a server should pass its own share).
    pub fn all_cores() -> usize {
        std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
    }
    pub fn cancelled(&self) -> bool {
        self.cancel.load(Ordering::Relaxed)
    }
    pub fn elapsed_s(&self) -> f64 {
        self.started.elapsed().as_secs_f64()
    }
    pub fn elapsed_ms(&self) -> f64 {
        self.elapsed_s() * 1e3
    }
    pub fn out_of_time(&self) -> bool {
        self.elapsed_s() >= self.time_limit_s
    }
    /// Seconds left, for bounding one inner conic solve.
    pub fn remaining_s(&self) -> f64 {
        (self.time_limit_s - self.elapsed_s()).max(1e-3)
    }
    /// The same deadline, deaf to this solve's cancel (for work every result needs).
    pub fn ignoring_cancel(&self) -> Self {
        Control { cancel: Arc::new(AtomicBool::new(false)), ..self.clone() }
    }
    /// What one inner conic solve may spend: the time left, stopped by this solve's cancel.
    pub fn budget(&self) -> conic::Budget {
        conic::Budget { time_limit_s: self.remaining_s(), cancel: Some(self.cancel.clone()) }
    }
}

/// What one outer iteration achieved.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StepOutcome {
    /// The iterate moved (objective did not decrease).
    Moved,
    /// No ascent step could be found: a stationary point for this method.
    Stalled,
}

/// An iterative method: a state with an objective and one step.
pub trait Ascent {
    /// Current objective (average secrecy rate, bps/Hz).
    fn objective(&self) -> f64;
    fn step(&mut self, control: &Control) -> StepOutcome;
    /// Stopping rule after a step; by default the relative objective change.
    fn converged(&self, previous: f64, current: f64, tolerance: f64) -> bool {
        (current - previous).abs() / previous.abs().max(1e-12) <= tolerance
    }
}

/// The outer loop: step until the relative change is below `tolerance`, the iteration budget or
/// the deadline is spent, or the caller cancels. Records iteration 0 (the start) and every step.
pub fn drive(
    method: &mut dyn Ascent,
    max_iterations: usize,
    tolerance: f64,
    control: &Control,
    observer: &mut dyn Observer,
) -> (Status, Vec<IterationRecord>) {
    let mut history = Vec::new();
    let record = |it: usize, obj: f64, history: &mut Vec<IterationRecord>, obs: &mut dyn Observer| {
        let r = IterationRecord { iteration: it, objective_bps_hz: obj, elapsed_ms: control.elapsed_ms() };
        obs.on_iteration(&r);
        history.push(r);
    };
    let mut previous = method.objective();
    record(0, previous, &mut history, observer);
    for it in 1..=max_iterations {
        if control.cancelled() {
            return (Status::Cancelled, history);
        }
        if control.out_of_time() {
            return (Status::TimeLimit, history);
        }
        let outcome = method.step(control);
        let current = method.objective();
        record(it, current, &mut history, observer);
        // A step cut short by a cancel or the deadline makes no progress; that is not
        // convergence (it used to be reported as `converged`).
        if control.cancelled() {
            return (Status::Cancelled, history);
        }
        if control.out_of_time() {
            return (Status::TimeLimit, history);
        }
        let converged = method.converged(previous, current, tolerance);
        previous = current;
        if outcome == StepOutcome::Stalled || converged {
            return (Status::Converged, history);
        }
    }
    (Status::MaxIterations, history)
}

/// A full solution candidate: trajectory and transmit beams (receive beams follow by MRC).
#[derive(Debug, Clone)]
pub struct Solution {
    pub trajectory_m: Vec<Point2>,
    pub transmit: Vec<CVec>,
}

/// Why a scenario is infeasible.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
pub struct Infeasibility {
    /// Why, in words (for people; `slots` and the rates are the data).
    pub reason: String,
    /// 1-based slots where the sensing requirement cannot be met anywhere the UAV can be.
    pub slots: Vec<usize>,
    /// Best sensing rate reachable in each of those slots (full power toward the target), bps/Hz.
    pub best_sensing_rate_bps_hz: Vec<f64>,
    /// The requirement, bps/Hz (`log2(1 + γ_min)`).
    pub required_sensing_rate_bps_hz: f64,
}

/// How the hover upper bound was computed (MODEL.md fact 6).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
pub struct BoundInfo {
    /// Grid spacing of the global search, m (the coarsest used over all slots).
    pub grid_spacing_m: f64,
    /// Grid points evaluated over all slots.
    pub grid_points: usize,
    /// Distinct per-slot searches run (static nodes share one).
    pub searches: usize,
    /// Per-slot maxima `max F_s`, bps/Hz; with several devices the bound's per-slot terms
    /// (`max_k w_k M_{k,s}`, or `max_k (λ_k/w_k) M_{k,s}` for `max_min`), whose mean is the bound.
    pub per_slot_bps_hz: Vec<f64>,
    /// Several devices: `M_{k,s}` of MODEL.md fact 8, K arrays of S maxima, bps/Hz.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub per_device_slot_bps_hz: Option<Vec<Vec<f64>>>,
}

/// Per-slot channel vectors, for re-checking every number (`--channels`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
pub struct SlotChannels {
    #[cfg_attr(feature = "service", schema(value_type = Vec<crate::model::units::schema::Complex>))]
    pub h_d: Vec<[f64; 2]>,
    #[cfg_attr(feature = "service", schema(value_type = Vec<crate::model::units::schema::Complex>))]
    pub h_e: Vec<[f64; 2]>,
    #[cfg_attr(feature = "service", schema(value_type = Vec<crate::model::units::schema::Complex>))]
    pub h_r: Vec<[f64; 2]>,
    /// Several devices: each device's `h_d` (K arrays of Nt); `h_d` is device 0's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "service", schema(value_type = Option<Vec<Vec<crate::model::units::schema::Complex>>>))]
    pub h_d_devices: Option<Vec<Vec<[f64; 2]>>>,
}

/// Transmit beams: S arrays of Nt `[re, im]` with one device; with several (MODEL.md §8) S
/// arrays of K arrays of Nt `[re, im]`, the beam of each sub-slot. Their shape is the result's
/// `kind` on the wire ([`kind`]): `"single"` or `"devices"`.
#[derive(Debug, Clone, PartialEq)]
pub enum TransmitBeamformers {
    PerSlot(Vec<Vec<[f64; 2]>>),
    PerSubSlot(Vec<Vec<Vec<[f64; 2]>>>),
}

impl TransmitBeamformers {
    /// Slots.
    pub fn len(&self) -> usize {
        match self {
            TransmitBeamformers::PerSlot(v) => v.len(),
            TransmitBeamformers::PerSubSlot(v) => v.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Beam of slot `s` for device `k` (`k` must be 0 with one device).
    pub fn beam(&self, s: usize, k: usize) -> &[[f64; 2]] {
        match self {
            TransmitBeamformers::PerSlot(v) => {
                assert_eq!(k, 0, "a one-device result has one beam per slot");
                &v[s]
            }
            TransmitBeamformers::PerSubSlot(v) => &v[s][k],
        }
    }
}

/// Per-slot SDR bounds of a robust result (MODEL.md §9): S numbers with one device, S arrays of
/// K with several.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
#[serde(untagged)]
pub enum BeamBounds {
    #[cfg_attr(feature = "service", schema(value_type = Vec<Option<f64>>))]
    PerSlot(Vec<Option<f64>>),
    #[cfg_attr(feature = "service", schema(value_type = Vec<Vec<Option<f64>>>))]
    PerSubSlot(Vec<Vec<Option<f64>>>),
}

/// What a robust design holds against (MODEL.md §9).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
pub struct RobustInfo {
    /// Radius of the target's uncertainty disc, m.
    pub target_uncertainty_m: f64,
    /// Passive eavesdroppers.
    pub eavesdroppers: usize,
    /// Points the exchange method kept over all slots (and devices) at the reported design.
    pub exchange_points: usize,
}

/// The result document of MODEL.md §6.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
pub struct SolveResult {
    pub status: Status,
    /// Algorithm that produced this result.
    pub algorithm: crate::model::Algorithm,
    /// Transmit beam step (`ao` only uses `sca`).
    pub beamforming: crate::model::Beamforming,
    /// S horizontal positions `[x, y]`, m.
    #[cfg_attr(feature = "service", schema(value_type = Vec<crate::model::units::schema::XyM>))]
    pub trajectory_m: Vec<Point2>,
    pub altitude_m: f64,
    /// Several devices: the objective the schedule maximises.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub objective: Option<Objective>,
    /// Several devices: S arrays of K fractions `a[k,s]` (each row sums to 1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub schedule: Option<Vec<Vec<f64>>>,
    /// Complex weights `[re, im]` (√W): S arrays of Nt, or with `devices` S arrays of K arrays of Nt.
    /// Serialised as two fields, `kind` and `transmit_beamformers` ([`kind`]); documented per
    /// kind by `service::openapi::ResultKinds`.
    #[serde(flatten)]
    #[cfg_attr(feature = "service", schema(ignore))]
    pub transmit_beamformers: TransmitBeamformers,
    /// S arrays of Nr complex weights `[re, im]`, unit norm (MRC).
    #[cfg_attr(feature = "service", schema(value_type = Vec<Vec<crate::model::units::schema::Complex>>))]
    pub receive_beamformers: Vec<Vec<[f64; 2]>>,
    pub metrics: Metrics,
    /// Upper bound on the objective (MODEL.md facts 6 and 8), bps/Hz.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub upper_bound_bps_hz: Option<f64>,
    /// `upper_bound_bps_hz − metrics.objective_bps_hz`, bps/Hz.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub gap_bps_hz: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bound: Option<BoundInfo>,
    /// One entry per outer iteration (0 = start).
    pub convergence: Vec<IterationRecord>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub infeasibility: Option<Infeasibility>,
    /// Robust designs (MODEL.md §9): per slot the fact-9 bound (semidefinite relaxation) on
    /// that slot's robust secrecy at the reported position, bps/Hz; with several devices S
    /// arrays of K. `null` where the relaxation could not be certified.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub beam_bounds_bps_hz: Option<BeamBounds>,
    /// Robust designs: what the design was made robust against.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub robust: Option<RobustInfo>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub channels: Option<Vec<SlotChannels>>,
    /// Outer iterations run.
    pub iterations: usize,
    /// Wall-clock time of the solve, ms.
    pub solve_ms: f64,
}

/// Options that change what is reported, not what is computed.
#[derive(Debug, Clone, Copy, Default)]
pub struct ReportOptions {
    pub include_channels: bool,
}

pub(crate) fn to_pairs(v: &CVec) -> Vec<[f64; 2]> {
    v.iter().map(|z| [z.re, z.im]).collect()
}

/// A step run every iteration over the same kind of items (the starts of `joint` and of the
/// several-device ascent), split over threads only while it is long enough to pay for the
/// hand-off: a step whose items took, one after the other, less than
/// [`RepeatedStep::MIN_SERIAL`] runs on the caller's thread the next time. The first step runs
/// serially and is timed; a step run in parallel is judged by its wall time × threads.
///
/// Spawning scoped threads for every iteration's step cost about what it saved where the
/// starts' steps are short: measured on a 2-core machine, solves interleaved, two threads each
/// (README "Performance"), LoS S = 20 with the hover bound 5.29 → 4.92 ms median, S = 100 9.27 →
/// 8.99 ms, the Rician preset 124.7 → 113.9 ms (its parallel time is in the bound's searches,
/// which stay split); long steps (Rician S = 1000) are split from their second iteration, as
/// before. Results do not depend on it: each item is stepped by one thread, as in the serial
/// loop.
#[derive(Debug, Clone, Default)]
pub struct RepeatedStep {
    /// The last step's time if its items had run one after the other, s.
    last_serial_s: Option<f64>,
}

impl RepeatedStep {
    /// The serial time from which a step is split over threads.
    pub const MIN_SERIAL: std::time::Duration = std::time::Duration::from_millis(2);

    /// Apply `f` to every item, on up to `threads` threads if the last step was long enough.
    pub fn for_each<T: Send, F: Fn(&mut T) + Sync>(&mut self, items: &mut [&mut T], threads: usize, f: F) {
        let threads = threads.min(items.len()).max(1);
        let split = threads > 1 && self.last_serial_s.is_some_and(|s| s >= Self::MIN_SERIAL.as_secs_f64());
        let timed = Instant::now();
        if split {
            for_each_parallel(items, threads, f);
        } else {
            items.iter_mut().for_each(|it| f(it));
        }
        let used = if split { threads } else { 1 };
        self.last_serial_s = Some(timed.elapsed().as_secs_f64() * used as f64);
    }
}

/// Apply `f` to every item on up to `threads` threads, in contiguous chunks: the first chunk on
/// the caller's thread, the others on scoped threads. Each item is touched by one thread only,
/// so the outcome is that of the serial loop (the starts of `joint` step side by side this way).
pub fn for_each_parallel<T: Send, F: Fn(&mut T) + Sync>(items: &mut [&mut T], threads: usize, f: F) {
    let threads = threads.min(items.len());
    if threads <= 1 {
        items.iter_mut().for_each(|it| f(it));
        return;
    }
    let per_thread = items.len().div_ceil(threads);
    let f = &f;
    let (mine, others) = items.split_at_mut(per_thread);
    std::thread::scope(|scope| {
        for chunk in others.chunks_mut(per_thread) {
            scope.spawn(move || chunk.iter_mut().for_each(|it| f(it)));
        }
        mine.iter_mut().for_each(|it| f(it));
    });
}

/// Run `f(i)` for `i in 0..n` on up to `threads` threads (the caller's and scoped ones) and
/// return the results in index order. Work is handed out by an atomic counter, but every result
/// is stored at its own index, so the output (and anything reduced from it in order) does not
/// depend on the thread count. The caller works too rather than wait: one thread fewer to start
/// per step, and the caller's caches stay in use (measured interleaved, two threads: the ~5 ms
/// LoS job 6.80 → 5.86 ms median, the Rician preset 106.1 → 99.4 ms; README "Performance").
pub fn parallel_map<T: Send, F: Fn(usize) -> T + Sync>(n: usize, threads: usize, f: F) -> Vec<T> {
    let threads = threads.max(1).min(n);
    if threads <= 1 {
        return (0..n).map(f).collect();
    }
    let next = std::sync::atomic::AtomicUsize::new(0);
    let take = || {
        let mut out = Vec::new();
        loop {
            let i = next.fetch_add(1, Ordering::Relaxed);
            if i >= n {
                break;
            }
            out.push((i, f(i)));
        }
        out
    };
    let mut parts: Vec<Vec<(usize, T)>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads - 1).map(|_| scope.spawn(take)).collect();
        let mine = take();
        // A panic in `f` is a bug; re-raise it on the caller's thread.
        let mut parts: Vec<Vec<(usize, T)>> =
            handles.into_iter().map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e))).collect();
        parts.push(mine);
        parts
    });
    let mut slots: Vec<Option<T>> = (0..n).map(|_| None).collect();
    for part in parts.iter_mut() {
        for (i, v) in part.drain(..) {
            slots[i] = Some(v);
        }
    }
    slots.into_iter().map(|v| v.expect("every index ran")).collect()
}

/// Solve a validated scenario.
pub fn solve(
    scenario: &Scenario,
    control: &Control,
    observer: &mut dyn Observer,
    options: ReportOptions,
) -> SolveResult {
    let sys = System::new(scenario);
    if sys.device_count() > 1 {
        return solve_devices(&sys, control, observer, options);
    }
    let field = ChannelField::new(&sys);
    if !sys.multi_device {
        return solve_system(&field, control, observer, options);
    }
    // One device written as `devices`: the one-device solve (MODEL.md §8 reduces to §1–7
    // exactly), reported in the multi-device shape with the objective scaled by its weight.
    let scale = objective_scale(&sys);
    let mut scaled = |r: &IterationRecord| observer.on_iteration(&IterationRecord { objective_bps_hz: r.objective_bps_hz * scale, ..*r });
    let r = solve_system(&field, control, &mut scaled, options);
    as_devices(r, &sys)
}

/// With one device of weight `w`: `max_min` reports `R̄/w`, `weighted_sum` `w·R̄`.
fn objective_scale(sys: &System) -> f64 {
    let w = sys.devices[0].weight;
    match sys.objective {
        Objective::MaxMin => 1.0 / w,
        Objective::WeightedSum => w,
    }
}

/// A one-device result in the shape of MODEL.md §8 (`schedule`, per-sub-slot beams,
/// `per_device`), for a scenario that used `devices` with one entry.
fn as_devices(mut r: SolveResult, sys: &System) -> SolveResult {
    let scale = objective_scale(sys);
    let slots = r.trajectory_m.len();
    r.objective = Some(sys.objective);
    r.schedule = Some(vec![vec![1.0]; slots]);
    if let TransmitBeamformers::PerSlot(beams) = r.transmit_beamformers {
        r.transmit_beamformers = TransmitBeamformers::PerSubSlot(beams.into_iter().map(|w| vec![w]).collect());
    }
    let m = &mut r.metrics;
    m.per_device = Some(vec![metrics::DeviceMetrics { avg_secrecy_rate_bps_hz: m.avg_secrecy_rate_bps_hz, per_slot: m.per_slot.clone() }]);
    m.per_slot = metrics::PerSlot {
        secrecy_rate_bps_hz: m.per_slot.secrecy_rate_bps_hz.clone(),
        sensing_rate_bps_hz: m.per_slot.sensing_rate_bps_hz.clone(),
        device_rate_bps_hz: None,
        eve_rate_bps_hz: None,
        echo_snr_db: None,
        tx_power_dbm: None,
        worst_eve: None,
    };
    m.min_device_secrecy_rate_bps_hz = Some(m.avg_secrecy_rate_bps_hz);
    m.objective_bps_hz = m.avg_secrecy_rate_bps_hz * scale;
    r.upper_bound_bps_hz = r.upper_bound_bps_hz.map(|u| u * scale);
    r.gap_bps_hz = r.upper_bound_bps_hz.map(|u| u - r.metrics.objective_bps_hz);
    if let Some(b) = r.bound.as_mut() {
        b.per_device_slot_bps_hz = Some(vec![b.per_slot_bps_hz.iter().map(|v| v.max(0.0)).collect()]);
        b.per_slot_bps_hz = b.per_slot_bps_hz.iter().map(|v| v.max(0.0) * scale).collect();
    }
    for c in r.convergence.iter_mut() {
        c.objective_bps_hz *= scale;
    }
    if let Some(ch) = r.channels.as_mut() {
        for c in ch.iter_mut() {
            c.h_d_devices = Some(vec![c.h_d.clone()]);
        }
    }
    r
}

/// Rounds of disc tightening before the start is declared infeasible.
const MAX_TIGHTENING_ROUNDS: usize = 8;
/// A slot whose projected point misses robust sensing gets a disc of this fraction of that
/// point's distance to the target.
const ROBUST_SHRINK: f64 = 0.7;

/// Why a solve has no start.
enum NoStart {
    Infeasible(Infeasibility),
    /// Out of time while looking for one: a failed projection then proves nothing.
    OutOfTime,
}

/// The feasible set and the projected straight line (the first start of every algorithm), or
/// why there is none.
fn feasible_start(field: &ChannelField<'_>, control: &Control) -> Result<(region::FeasibleRegion, Vec<Point2>), NoStart> {
    // The start is a projection (closed form and small chains, one SOCP at worst), and it makes
    // even a result cancelled at once carry a feasible trajectory: a cancel waits for it.
    let control = &control.ignoring_cancel();
    let mut region = region::FeasibleRegion::new(field).map_err(NoStart::Infeasible)?;
    // With Rician fading the discs use gains frozen on the straight line; tighten any disc
    // whose projected point misses sensing under the true channel, and project again.
    let mut line = None;
    for _ in 0..MAX_TIGHTENING_ROUNDS {
        match region.project(&region::straight_line(field.sys), control) {
            Some(q) => {
                let changed = region.tighten(field, &q);
                line = Some(q);
                if !changed {
                    break;
                }
            }
            None => {
                line = None;
                break;
            }
        }
    }
    if field.sys.robust {
        // MODEL.md fact 10: robust sensing need not hold everywhere in the (convex) nominal
        // discs; shrink the disc of every slot that misses it toward the target and project
        // again (backtracking in the set, not in the objective).
        for _ in 0..MAX_TIGHTENING_ROUNDS {
            let Some(q) = line.clone() else { break };
            let missing: Vec<usize> = (0..q.len()).filter(|&s| joint::slot_value(field, joint::BeamRule::Exact, s, q[s]).is_none()).collect();
            if missing.is_empty() {
                break;
            }
            for &s in &missing {
                region.shrink_toward_target(s, q[s], ROBUST_SHRINK);
            }
            line = region.project(&region::straight_line(field.sys), control);
        }
    }
    if let Some(q) = line.filter(|q| joint::beams_for(field, joint::BeamRule::Exact, q).is_some()) {
        return Ok((region, q));
    }
    // The projection and the diagnosis stop at the deadline, so their verdicts only count
    // before it.
    if control.out_of_time() {
        return Err(NoStart::OutOfTime);
    }
    let diagnosis = if field.sys.robust { robust::diagnose(field, &region, control) } else { region.diagnose(field, control) };
    if control.out_of_time() {
        Err(NoStart::OutOfTime)
    } else {
        Err(NoStart::Infeasible(diagnosis))
    }
}

/// Solve on an already built channel field (one device).
pub fn solve_system(
    field: &ChannelField<'_>,
    control: &Control,
    observer: &mut dyn Observer,
    options: ReportOptions,
) -> SolveResult {
    use crate::model::Algorithm;
    let sys = field.sys;
    // MODEL.md §9: with discs or eavesdroppers the global searches (the hover point, the bound
    // of fact 11) run on the nominal system, the ascent and every reported number on the robust.
    let nominal_sys = sys.robust.then(|| sys.nominal());
    let nominal_field = nominal_sys.as_ref().map(ChannelField::new);
    let plain = nominal_field.as_ref().unwrap_or(field);
    let (region, line) = match feasible_start(field, control) {
        Ok(x) => x,
        Err(NoStart::Infeasible(inf)) => return unsolved_result(field, control, Status::Infeasible, Some(inf), options),
        Err(NoStart::OutOfTime) => return unsolved_result(field, control, Status::TimeLimit, None, options),
    };
    let needs_hover = matches!(sys.algorithm, Algorithm::Joint | Algorithm::Hover);
    let hover = if needs_hover { baselines::hover_trajectory(plain, &region, &line, control) } else { None };
    // A nominal hover path can miss robust sensing in transit: then it is no start.
    let hover = hover.filter(|h| !sys.robust || joint::beams_for(field, joint::BeamRule::Exact, h).is_some());

    let (status, history, solution) = match sys.algorithm {
        Algorithm::Joint => {
            let mut starts = vec![line.clone()];
            starts.extend(hover);
            joint::run(field, &region, starts, control, observer)
        }
        Algorithm::Ao => ao::run(field, &region, line.clone(), control, observer),
        Algorithm::Straight => {
            // No trajectory design: the raw line may miss sensing where a designed path would not.
            let straight = region::straight_line(sys);
            if joint::beams_for(field, joint::BeamRule::Exact, &straight).is_none() {
                let inf = region.diagnose_fixed(field, &straight);
                return unsolved_result(field, control, Status::Infeasible, Some(inf), options);
            }
            baselines::fixed(field, straight, control, observer)
        }
        Algorithm::Hover => baselines::fixed(field, hover.unwrap_or_else(|| line.clone()), control, observer),
        Algorithm::Mrt => baselines::mrt(field, &region, line.clone(), control, observer),
    };
    let bound = if sys.upper_bound && status != Status::Cancelled {
        let found = if status == Status::Infeasible { &[][..] } else { &solution.trajectory_m[..] };
        bound::hover_bound_with_extra_seeds(plain, &line, found, control)
    } else {
        None
    };
    if sys.robust {
        return robust::finish(field, plain, control, status, history, solution, bound, options);
    }
    finish(field, control, status, history, solution, bound, options)
}

pub(crate) fn finish(
    field: &ChannelField<'_>,
    control: &Control,
    status: Status,
    history: Vec<IterationRecord>,
    solution: Solution,
    bound: Option<BoundInfo>,
    options: ReportOptions,
) -> SolveResult {
    let sys = field.sys;
    let channels: Vec<_> =
        solution.trajectory_m.iter().enumerate().map(|(s, &q)| field.at(s, q)).collect();
    let receive: Vec<CVec> = channels.iter().map(|ch| receive::mrc(&ch.h_r)).collect();
    let metrics = metrics::evaluate(sys, &channels, &solution.transmit, &receive);
    let upper = bound.as_ref().map(|b| metrics::average_secrecy(&b.per_slot_bps_hz));
    SolveResult {
        status,
        algorithm: sys.algorithm,
        beamforming: sys.beamforming,
        altitude_m: sys.altitude_m,
        objective: None,
        schedule: None,
        transmit_beamformers: TransmitBeamformers::PerSlot(solution.transmit.iter().map(to_pairs).collect()),
        receive_beamformers: receive.iter().map(to_pairs).collect(),
        gap_bps_hz: upper.map(|u| u - metrics.avg_secrecy_rate_bps_hz),
        upper_bound_bps_hz: upper,
        bound,
        iterations: history.len().saturating_sub(1),
        convergence: history,
        infeasibility: None,
        beam_bounds_bps_hz: None,
        robust: None,
        channels: options.include_channels.then(|| {
            channels
                .iter()
                .map(|ch| SlotChannels { h_d: to_pairs(&ch.h_d), h_e: to_pairs(&ch.h_e), h_r: to_pairs(&ch.h_r), h_d_devices: None })
                .collect()
        }),
        trajectory_m: solution.trajectory_m,
        metrics,
        solve_ms: control.elapsed_ms(),
    }
}

/// Several devices (MODEL.md §8): every algorithm with the schedule as one more block.
fn solve_devices(sys: &System, control: &Control, observer: &mut dyn Observer, options: ReportOptions) -> SolveResult {
    use crate::model::Algorithm;
    let systems: Vec<System> = (0..sys.device_count()).map(|k| sys.for_device(k)).collect();
    let fields: Vec<ChannelField<'_>> = systems.iter().map(ChannelField::new).collect();
    let rule = if sys.algorithm == Algorithm::Mrt { joint::BeamRule::MaxRatio } else { joint::BeamRule::Exact };
    let dev = multi::Devices::new(&fields, rule);
    let exact = multi::Devices::new(&fields, joint::BeamRule::Exact);
    // MODEL.md §9, as with one device: the global searches (starts, the hover point, the bound
    // of fact 11) run on the nominal systems, the ascent and every reported number on the robust.
    let nominal_systems: Option<Vec<System>> = sys.robust.then(|| systems.iter().map(System::nominal).collect());
    let nominal_fields: Option<Vec<ChannelField<'_>>> = nominal_systems.as_ref().map(|v| v.iter().map(ChannelField::new).collect());
    let plain_fields: &[ChannelField<'_>] = nominal_fields.as_deref().unwrap_or(&fields);
    let plain = multi::Devices::new(plain_fields, rule);
    let plain_exact = multi::Devices::new(plain_fields, joint::BeamRule::Exact);
    // A start found on the nominal systems can miss robust sensing: then it is no start.
    let robust_ok = |q: &Vec<Point2>| !sys.robust || dev.beams(q).is_some();
    let unsolved = |status: Status, inf: Option<Infeasibility>, traj: Vec<Point2>| {
        let mut r = finish_devices(&exact, control, status, Vec::new(), multi::infeasible_solution(&exact, traj), None, options);
        r.infeasibility = inf;
        r
    };
    let (region, line) = match feasible_start(&fields[0], control) {
        Ok(x) => x,
        Err(NoStart::Infeasible(inf)) => return unsolved(Status::Infeasible, Some(inf), region::straight_line(sys)),
        Err(NoStart::OutOfTime) => return unsolved(Status::TimeLimit, None, region::straight_line(sys)),
    };
    let (status, history, solution) = match sys.algorithm {
        Algorithm::Joint => {
            let starts = multi::joint_starts(&plain, &region, &line, control).into_iter().map(|(_, q)| q).filter(robust_ok).collect();
            multi::run_ascent(&dev, &region, starts, control, observer)
        }
        Algorithm::Mrt => multi::run_ascent(&dev, &region, vec![line.clone()], control, observer),
        Algorithm::Ao => ao_multi::run(&dev, &region, line.clone(), control, observer),
        Algorithm::Straight => {
            let straight = region::straight_line(sys);
            if joint::beams_for(&fields[0], joint::BeamRule::Exact, &straight).is_none() {
                return unsolved(Status::Infeasible, Some(region.diagnose_fixed(&fields[0], &straight)), straight);
            }
            multi::fixed(&dev, straight, control, observer)
        }
        Algorithm::Hover => {
            let hover = multi::hover_trajectory(&plain, &region, &line, control).filter(robust_ok).unwrap_or_else(|| line.clone());
            multi::fixed(&dev, hover, control, observer)
        }
    };
    let bound = if sys.upper_bound && status != Status::Cancelled {
        let found = if status == Status::Infeasible { &[][..] } else { &solution.trajectory_m[..] };
        multi::bound(&plain_exact, &line, found, control)
    } else {
        None
    };
    if sys.robust {
        return robust::finish_devices(&dev, &plain, control, status, history, solution, bound, options);
    }
    finish_devices(&dev, control, status, history, solution, bound, options)
}

/// Several devices: multi-device `joint` from each of its starts alone, each with the full
/// iteration budget of the scenario: `(start, objective of that run)`. `joint` itself runs
/// them in lockstep and keeps the best, so it should end at least as high as every entry
/// (tested; the reproduction reports where the tour beats the line). `None` with one device or
/// an infeasible scenario.
pub fn joint_starts_alone(scenario: &Scenario, control: &Control) -> Option<Vec<(&'static str, f64)>> {
    let sys = System::new(scenario);
    if sys.device_count() < 2 {
        return None;
    }
    let systems: Vec<System> = (0..sys.device_count()).map(|k| sys.for_device(k)).collect();
    let fields: Vec<ChannelField<'_>> = systems.iter().map(ChannelField::new).collect();
    let dev = multi::Devices::new(&fields, joint::BeamRule::Exact);
    let (region, line) = feasible_start(&fields[0], control).ok()?;
    let starts = multi::joint_starts(&dev, &region, &line, control);
    Some(
        starts
            .into_iter()
            .map(|(label, q)| {
                let (_, _, solution) = multi::run_ascent(&dev, &region, vec![q], control, &mut NoObserver);
                (label, solution.schedule.value)
            })
            .collect(),
    )
}

/// The multi-device result of MODEL.md §8, every metric computed from the trajectory, the
/// schedule and the beams.
pub(crate) fn finish_devices(
    dev: &multi::Devices<'_, '_>,
    control: &Control,
    status: Status,
    history: Vec<IterationRecord>,
    solution: multi::MultiSolution,
    bound: Option<multi::MultiBound>,
    options: ReportOptions,
) -> SolveResult {
    let sys = dev.sys();
    let k_count = dev.count();
    let traj = &solution.trajectory_m;
    let fractions = &solution.schedule.fractions;
    let channels: Vec<Vec<crate::channel::SlotChannel>> =
        dev.fields.iter().map(|f| traj.iter().enumerate().map(|(s, &q)| f.at(s, q)).collect()).collect();
    // The receive side sees the target only: the same MRC beam for every sub-slot.
    let receive: Vec<CVec> = channels[0].iter().map(|ch| receive::mrc(&ch.h_r)).collect();
    let per_device_metrics: Vec<metrics::Metrics> = (0..k_count)
        .map(|k| {
            let beams: Vec<CVec> = solution.transmit.iter().map(|w| w[k].clone()).collect();
            metrics::evaluate(dev.fields[k].sys, &channels[k], &beams, &receive)
        })
        .collect();
    let slots = traj.len();
    let metrics = device_metrics(sys.objective, &dev.weights, &per_device_metrics, fractions);
    let objective = metrics.objective_bps_hz;
    let upper = bound.as_ref().map(|b| b.value_bps_hz);
    SolveResult {
        status,
        algorithm: sys.algorithm,
        beamforming: sys.beamforming,
        altitude_m: sys.altitude_m,
        objective: Some(sys.objective),
        schedule: Some(fractions.clone()),
        transmit_beamformers: TransmitBeamformers::PerSubSlot(
            solution.transmit.iter().map(|ws| ws.iter().map(to_pairs).collect()).collect(),
        ),
        receive_beamformers: receive.iter().map(to_pairs).collect(),
        gap_bps_hz: upper.map(|u| u - objective),
        upper_bound_bps_hz: upper,
        bound: bound.map(|b| BoundInfo {
            grid_spacing_m: b.grid_spacing_m,
            grid_points: b.grid_points,
            searches: b.searches,
            per_slot_bps_hz: b.per_slot_bps_hz,
            per_device_slot_bps_hz: Some(b.per_device_slot_bps_hz),
        }),
        iterations: history.len().saturating_sub(1),
        convergence: history,
        infeasibility: None,
        beam_bounds_bps_hz: None,
        robust: None,
        channels: options.include_channels.then(|| {
            (0..slots)
                .map(|s| SlotChannels {
                    h_d: to_pairs(&channels[0][s].h_d),
                    h_e: to_pairs(&channels[0][s].h_e),
                    h_r: to_pairs(&channels[0][s].h_r),
                    h_d_devices: Some(channels.iter().map(|c| to_pairs(&c[s].h_d)).collect()),
                })
                .collect()
        }),
        trajectory_m: solution.trajectory_m,
        metrics,
        solve_ms: control.elapsed_ms(),
    }
}

/// The metrics of several devices (MODEL.md §8) from each device's per-slot metrics
/// (`per_device[k]`: device `k`'s sub-slot beams as if each had the whole slot) and the
/// schedule: a device's secrecy in slot `s` is `a[k,s]` times its rate, and a slot's sensing is
/// the worst of its sub-slots' (every sub-slot's beam must sense, even an empty one's).
pub(crate) fn device_metrics(objective: Objective, weights: &[f64], per_device: &[metrics::Metrics], fractions: &[Vec<f64>]) -> metrics::Metrics {
    let slots = fractions.len();
    let devices: Vec<metrics::DeviceMetrics> = per_device
        .iter()
        .enumerate()
        .map(|(k, m)| {
            let secrecy: Vec<f64> = (0..slots).map(|s| fractions[s][k] * m.per_slot.secrecy_rate_bps_hz[s]).collect();
            metrics::DeviceMetrics {
                avg_secrecy_rate_bps_hz: secrecy.iter().sum::<f64>() / slots.max(1) as f64,
                per_slot: metrics::PerSlot { secrecy_rate_bps_hz: secrecy, ..m.per_slot.clone() },
            }
        })
        .collect();
    let rates: Vec<f64> = devices.iter().map(|d| d.avg_secrecy_rate_bps_hz).collect();
    let slot_secrecy: Vec<f64> = (0..slots).map(|s| devices.iter().map(|d| d.per_slot.secrecy_rate_bps_hz[s]).sum()).collect();
    let slot_sensing: Vec<f64> =
        (0..slots).map(|s| per_device.iter().map(|m| m.per_slot.sensing_rate_bps_hz[s]).fold(f64::INFINITY, f64::min)).collect();
    metrics::Metrics {
        objective_bps_hz: schedule::objective_value(objective, weights, &rates),
        avg_secrecy_rate_bps_hz: rates.iter().sum(),
        min_sensing_rate_bps_hz: slot_sensing.iter().copied().fold(f64::INFINITY, f64::min),
        min_device_secrecy_rate_bps_hz: Some(rates.iter().copied().fold(f64::INFINITY, f64::min)),
        per_slot: metrics::PerSlot {
            secrecy_rate_bps_hz: slot_secrecy,
            sensing_rate_bps_hz: slot_sensing,
            device_rate_bps_hz: None,
            eve_rate_bps_hz: None,
            echo_snr_db: None,
            tx_power_dbm: None,
            worst_eve: None,
        },
        per_device: Some(devices),
        nominal: None,
    }
}

/// Full power toward the target in slot `s` at `q` (`√P·h_e/||h_e||`): the beam an infeasible
/// result reports, the one that comes closest to sensing.
pub(crate) fn target_beam(field: &ChannelField<'_>, s: usize, q: Point2) -> CVec {
    let h_e = field.at(s, q).h_e;
    let n = h_e.norm();
    if n > 0.0 {
        h_e * crate::channel::C64::from(field.sys.power_w.sqrt() / n)
    } else {
        h_e
    }
}

/// A result without a solution (infeasible, or stopped before a start was found): the straight
/// line with beams pointed at the target, so clients still get every field; the metrics show
/// how far sensing falls short.
fn unsolved_result(
    field: &ChannelField<'_>,
    control: &Control,
    status: Status,
    infeasibility: Option<Infeasibility>,
    options: ReportOptions,
) -> SolveResult {
    let trajectory_m = region::straight_line(field.sys);
    let transmit = trajectory_m.iter().enumerate().map(|(s, &q)| target_beam(field, s, q)).collect();
    let mut r = finish(field, control, status, Vec::new(), Solution { trajectory_m, transmit }, None, options);
    r.infeasibility = infeasibility;
    r
}

#[cfg(test)]
mod tests {
    use super::RepeatedStep;
    use std::thread::ThreadId;
    use std::time::Duration;

    fn threads_used(step: &mut RepeatedStep, work: Duration) -> Vec<ThreadId> {
        let mut items: Vec<Option<ThreadId>> = vec![None; 4];
        let mut refs: Vec<&mut Option<ThreadId>> = items.iter_mut().collect();
        step.for_each(&mut refs, 2, |it| {
            std::thread::sleep(work);
            *it = Some(std::thread::current().id());
        });
        let mut ids: Vec<ThreadId> = items.into_iter().map(|t| t.expect("every item stepped")).collect();
        ids.dedup();
        ids
    }

    #[test]
    fn a_short_repeated_step_stays_on_the_callers_thread() {
        let mut step = RepeatedStep::default();
        let me = std::thread::current().id();
        for _ in 0..5 {
            assert_eq!(threads_used(&mut step, Duration::ZERO), vec![me]);
        }
    }

    #[test]
    fn a_long_repeated_step_is_split_from_its_second_run() {
        let mut step = RepeatedStep::default();
        let me = std::thread::current().id();
        // 4 items of 1 ms: 4 ms one after the other, above the 2 ms from which a step is split.
        assert_eq!(threads_used(&mut step, Duration::from_millis(1)), vec![me], "the first run is serial and timed");
        let split = threads_used(&mut step, Duration::from_millis(1));
        assert_eq!(split.len(), 2, "the second run is split over two threads: {split:?}");
        assert_eq!(split[0], me, "the caller steps the first chunk itself");
    }
}
