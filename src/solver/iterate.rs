//! The iteration framework every ascent runs in, kept apart as argmin keeps `core`, `state`
//! and `termination`: a *step* ([`Ascent::step`], one outer iteration), the *loop* ([`drive`]:
//! stopping rules, cancellation, time limit) and the *observer* ([`Observer`]: progress
//! reporting). Cancellation is a flag checked once per iteration (and by Clarabel at every
//! interior-point iteration of a program).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use serde::{Deserialize, Serialize};

use super::conic;
use super::parallel::RepeatedStep;
use super::result::Status;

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

/// A start of a several-start ascent (`joint`, the several-device ascent): stepped until done.
pub(crate) trait Start: Send {
    fn done(&self) -> bool;
}

/// One iteration of a several-start ascent: every start not yet done takes a `step`, side by
/// side when that pays (see [`RepeatedStep`]); then `after` sees them all, to stop some (`joint`
/// drops the trailing ones). `Stalled` once every start is done.
pub(crate) fn step_starts<S: Start>(
    starts: &mut [S],
    stepping: &mut RepeatedStep,
    threads: usize,
    step: impl Fn(&mut S) + Sync,
    after: impl FnOnce(&mut [S]),
) -> StepOutcome {
    let mut active: Vec<&mut S> = starts.iter_mut().filter(|s| !s.done()).collect();
    stepping.for_each(&mut active, threads, step);
    after(starts);
    if starts.iter().all(|s| s.done()) {
        StepOutcome::Stalled
    } else {
        StepOutcome::Moved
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

