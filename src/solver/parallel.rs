//! Threads for independent work of one solve. Every helper here gives the result of the serial
//! loop whatever the thread count: work is split into fixed pieces, each touched by one thread,
//! and results are combined in index order.

use std::sync::atomic::Ordering;
use std::time::Instant;

/// A step run every iteration over the same kind of items (the starts of `joint` and of the
/// several-device ascent), split over threads only while it is long enough to pay for the
/// hand-off: a step whose items took, one after the other, less than
/// [`RepeatedStep::MIN_SERIAL`] runs on the caller's thread the next time. The first step runs
/// serially and is timed; a step run in parallel is judged by its wall time × threads.
///
/// Spawning scoped threads for every iteration's step cost about what it saved where the
/// starts' steps are short: measured on a 2-core machine, solves interleaved, two threads each
/// (docs/performance.md), LoS S = 20 with the hover bound 5.29 → 4.92 ms median, S = 100 9.27 →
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

/// Apply `f` to every item on up to `threads` scoped threads, in contiguous chunks, while the
/// caller waits. Each item is touched by one thread only, so the outcome is that of the serial
/// loop (the starts of `joint` step side by side this way).
///
/// The caller does not take a chunk itself: a thread it has just woken tends to start on the
/// caller's own core and share it until the scheduler moves it, so on an idle 2-core machine a
/// working caller made the main job's solve spread from 75 to 111 ms (median 92) where a waiting
/// one keeps it at 73 ms (median of 21 alternated runs; docs/performance.md).
pub fn for_each_parallel<T: Send, F: Fn(&mut T) + Sync>(items: &mut [&mut T], threads: usize, f: F) {
    let threads = threads.min(items.len());
    if threads <= 1 {
        items.iter_mut().for_each(|it| f(it));
        return;
    }
    let per_thread = items.len().div_ceil(threads);
    let f = &f;
    std::thread::scope(|scope| {
        for chunk in items.chunks_mut(per_thread) {
            scope.spawn(move || chunk.iter_mut().for_each(|it| f(it)));
        }
    });
}

/// Run `f(i)` for `i in 0..n` on up to `threads` scoped threads and return the results in index
/// order. Work is handed out by an atomic counter, but every result is stored at its own index,
/// so the output (and anything reduced from it in order) does not depend on the thread count.
/// The caller waits rather than work, as in [`for_each_parallel`] (and for the same reason).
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
        let handles: Vec<_> = (0..threads).map(|_| scope.spawn(take)).collect();
        // A panic in `f` is a bug; re-raise it on the caller's thread.
        handles.into_iter().map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e))).collect()
    });
    let mut slots: Vec<Option<T>> = (0..n).map(|_| None).collect();
    for part in parts.iter_mut() {
        for (i, v) in part.drain(..) {
            slots[i] = Some(v);
        }
    }
    slots.into_iter().map(|v| v.expect("every index ran")).collect()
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
        assert!(!split.contains(&me), "the caller waits while scoped threads step the chunks: {split:?}");
    }
}
