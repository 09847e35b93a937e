//! Progress of long command-line runs, on stderr: a bar over the solves of `sweep`, `reproduce`
//! and `bench`, and a one-line status for a `solve` that runs longer than half a second.
//!
//! The library reports through two hooks that cost next to nothing when nobody listens:
//! [`Progress`] (one call when a solve starts, one when it ends, from the worker threads) and the
//! solver's [`Observer`] (every outer iteration). The displays here draw only when stderr is a
//! terminal (and `TERM` is set and not `dumb`) and `--quiet` was not given. Otherwise they are
//! inert: no thread, no write, so piped or redirected stderr is byte for byte what it was without
//! them, and stdout is never touched. When they draw, it is at most [`FRAMES_PER_S`] frames a
//! second, and labels are formatted at most once a frame: never once per iteration.

use std::fmt;
#[cfg(feature = "service")]
use std::sync::{mpsc, Arc, Mutex};
#[cfg(feature = "service")]
use std::thread::JoinHandle;
#[cfg(feature = "service")]
use std::time::{Duration, Instant};

#[cfg(feature = "service")]
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

#[cfg(feature = "service")]
use crate::solver::{IterationRecord, Observer, SolveResult};

/// Frames a second at most (the issue asks for about 10).
#[cfg(feature = "service")]
pub const FRAMES_PER_S: u8 = 10;
/// One frame: the steady tick, and the least time between two label updates.
#[cfg(feature = "service")]
const FRAME: Duration = Duration::from_millis(1000 / FRAMES_PER_S as u64);
/// A `solve` that ends sooner shows nothing at all.
#[cfg(feature = "service")]
pub const SOLVE_STATUS_DELAY: Duration = Duration::from_millis(500);

/// `-q, --quiet` of the long-running subcommands.
#[cfg(feature = "service")]
#[derive(Debug, Clone, Copy, Default, clap::Args)]
pub struct QuietArg {
    /// No progress on stderr, even at a terminal (when stderr is not a terminal there is none).
    #[arg(short, long)]
    pub quiet: bool,
}

/// Hears about the solves of a long offline run (a sweep, the reproduction, the benchmark) as
/// they start and end. Called from worker threads, once per solve, never per iteration; every
/// method does nothing by default.
pub trait Progress: Sync {
    /// A new part of the run begins (`Fig. 7`); the solves after it belong to it.
    fn stage(&self, _name: &str) {}
    /// A solve starts; `label` names it, e.g. `sensing.min_rate_bps_hz = 10 · joint · seed 3`.
    /// Lazy, so a listener that does not show it never formats it.
    fn solve_started(&self, _label: fmt::Arguments<'_>) {}
    /// A solve ended, whatever its status.
    fn solve_finished(&self) {}
}

/// Nobody listens.
pub struct NoProgress;
impl Progress for NoProgress {}

/// The stderr draw target if progress may be drawn there, else `None`.
#[cfg(feature = "service")]
fn stderr_target(quiet: bool) -> Option<ProgressDrawTarget> {
    // indicatif hides a target that is not a terminal, or whose TERM is unset or `dumb`.
    let target = ProgressDrawTarget::stderr_with_hz(FRAMES_PER_S);
    (!quiet && !target.is_hidden()).then_some(target)
}

/// A bar over a known number of solves: done/total, elapsed, ETA and the solve that started
/// last (with several worker threads, several run at once).
#[cfg(feature = "service")]
pub struct SolvesBar {
    bar: Option<ProgressBar>,
    /// When the label last changed: at most once a frame.
    labelled: Mutex<Option<Instant>>,
}

#[cfg(feature = "service")]
impl SolvesBar {
    /// A bar over `total` solves, drawn on stderr unless `quiet` or stderr is no terminal.
    pub fn new(total: usize, quiet: bool) -> Self {
        let bar = stderr_target(quiet).map(|target| {
            let style = ProgressStyle::with_template(
                "{prefix}[{elapsed_precise}] [{bar:25}] {pos}/{len} solves · ETA {eta} · {wide_msg}",
            )
            .expect("the template is valid")
            .progress_chars("=> ");
            let bar = ProgressBar::with_draw_target(Some(total as u64), target).with_style(style);
            // Elapsed and ETA move on while every thread is inside a long solve.
            bar.enable_steady_tick(FRAME);
            bar
        });
        SolvesBar { bar, labelled: Mutex::new(None) }
    }

    /// Whether anything is drawn.
    pub fn is_visible(&self) -> bool {
        self.bar.is_some()
    }

    /// Run `f` (which may write to stdout or stderr) with the bar lifted off the terminal, so
    /// its lines do not tear the bar when both share a terminal.
    pub fn suspend<R>(&self, f: impl FnOnce() -> R) -> R {
        match &self.bar {
            Some(bar) => bar.suspend(f),
            None => f(),
        }
    }

    /// The last frame: every solve done, the total time. Should the planned total have missed
    /// (it only feeds the ETA), the bar closes at the count reached.
    pub fn finish(&self) {
        if let Some(bar) = &self.bar {
            bar.set_length(bar.position());
            bar.set_prefix("");
            bar.set_style(
                ProgressStyle::with_template("[{elapsed_precise}] [{bar:25}] {pos}/{len} solves, done in {elapsed}")
                    .expect("the template is valid")
                    .progress_chars("=> "),
            );
            bar.finish();
        }
    }
}

#[cfg(feature = "service")]
impl Drop for SolvesBar {
    /// A run that ends early (an error) leaves the bar where it stopped, on a line of its own, so
    /// the error printed next starts on a fresh line.
    fn drop(&mut self) {
        if let Some(bar) = &self.bar {
            if !bar.is_finished() {
                bar.abandon();
            }
        }
    }
}

#[cfg(feature = "service")]
impl Progress for SolvesBar {
    fn stage(&self, name: &str) {
        if let Some(bar) = &self.bar {
            bar.set_prefix(format!("{name} "));
        }
    }

    fn solve_started(&self, label: fmt::Arguments<'_>) {
        let Some(bar) = &self.bar else { return };
        let mut labelled = self.labelled.lock().unwrap_or_else(|e| e.into_inner());
        let now = Instant::now();
        if labelled.is_none_or(|t| now - t >= FRAME) {
            *labelled = Some(now);
            bar.set_message(label.to_string());
        }
    }

    fn solve_finished(&self) {
        if let Some(bar) = &self.bar {
            bar.inc(1);
        }
    }
}

/// The live one-line status of one `solve`: iteration and objective while it runs, then status,
/// objective and the gap to the bound. It appears only once the solve has run
/// [`SOLVE_STATUS_DELAY`]; a shorter solve writes nothing.
///
/// As the solver's [`Observer`] it only stores the newest record (a lock and a copy per outer
/// iteration); a display thread formats it once a frame.
#[cfg(feature = "service")]
pub struct SolveStatus {
    live: Option<Live>,
}

#[cfg(feature = "service")]
struct Live {
    bar: ProgressBar,
    latest: Arc<Mutex<Option<IterationRecord>>>,
    stop: mpsc::Sender<()>,
    /// The display thread; it returns whether the line was shown.
    display: JoinHandle<bool>,
}

#[cfg(feature = "service")]
impl SolveStatus {
    /// Start the clock; nothing is drawn if `quiet` or stderr is no terminal.
    pub fn start(quiet: bool) -> Self {
        let Some(target) = stderr_target(quiet) else { return SolveStatus { live: None } };
        let style = ProgressStyle::with_template("{spinner} [{elapsed_precise}] solve: {wide_msg}")
            .expect("the template is valid")
            .tick_chars("|/-\\ ");
        // Hidden until the delay has passed; the elapsed time counts from now.
        let bar = ProgressBar::with_draw_target(None, ProgressDrawTarget::hidden())
            .with_style(style)
            .with_message("finding a feasible start");
        let latest = Arc::new(Mutex::new(None::<IterationRecord>));
        let (stop, stopped) = mpsc::channel::<()>();
        let display = {
            let (bar, latest) = (bar.clone(), latest.clone());
            std::thread::spawn(move || {
                // A message, or the sender gone, means the solve ended first: draw nothing.
                if stopped.recv_timeout(SOLVE_STATUS_DELAY) != Err(mpsc::RecvTimeoutError::Timeout) {
                    return false;
                }
                bar.set_draw_target(target);
                let mut shown: Option<usize> = None;
                loop {
                    let record = *latest.lock().unwrap_or_else(|e| e.into_inner());
                    match record {
                        Some(r) if shown != Some(r.iteration) => {
                            shown = Some(r.iteration);
                            bar.set_message(format!("iteration {} · objective {:.4} bps/Hz", r.iteration, r.objective_bps_hz));
                        }
                        _ => bar.tick(),
                    }
                    if stopped.recv_timeout(FRAME) != Err(mpsc::RecvTimeoutError::Timeout) {
                        return true;
                    }
                }
            })
        };
        SolveStatus { live: Some(Live { bar, latest, stop, display }) }
    }

    /// The solve is over: if the status line was shown, its last frame becomes the summary
    /// (status, iterations, objective, gap to the bound); otherwise nothing is written.
    pub fn finish(self, result: &SolveResult) {
        let Some(live) = self.live else { return };
        let _ = live.stop.send(());
        // The thread answers within one frame (or returns at once if the delay had not passed).
        let shown = live.display.join().unwrap_or(false);
        if !shown {
            return;
        }
        live.bar.set_style(ProgressStyle::with_template("[{elapsed_precise}] solve: {wide_msg}").expect("the template is valid"));
        live.bar.finish_with_message(summary(result));
    }
}

/// `converged after 12 iterations · objective 16.1234 bps/Hz · gap 0.0123 bps/Hz to the bound`.
#[cfg(feature = "service")]
fn summary(r: &SolveResult) -> String {
    let status = serde_json::to_value(r.status).ok().and_then(|v| v.as_str().map(String::from)).unwrap_or_default();
    let mut s = format!("{status} after {} iterations · objective {:.4} bps/Hz", r.iterations, r.metrics.objective_bps_hz);
    if let (Some(gap), Some(bound)) = (r.gap_bps_hz, r.upper_bound_bps_hz) {
        s.push_str(&format!(" · gap {gap:.4} bps/Hz to the bound {bound:.4}"));
    }
    s
}

#[cfg(feature = "service")]
impl Observer for SolveStatus {
    fn on_iteration(&mut self, record: &IterationRecord) {
        if let Some(live) = &self.live {
            *live.latest.lock().unwrap_or_else(|e| e.into_inner()) = Some(*record);
        }
    }
}
