//! The runs on this replica: each run's stop flag and reason and its progress not yet written,
//! and the registry of them by claim.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicU8, Ordering};
use std::sync::{Arc, Mutex};

use uuid::Uuid;

use super::super::repo::{ClaimRef, Progress, StopReason};
use super::lock;

/// A run on this replica.
#[derive(Debug)]
pub struct RunningJob {
    pub claim: ClaimRef,
    /// The solver's cancel flag (checked every outer iteration); raised with a reason.
    pub(super) flag: Arc<AtomicBool>,
    /// Why the run was asked to stop ([`StopReason::to_u8`]).
    stop: AtomicU8,
    /// Iterations not yet written.
    pending: Mutex<Vec<Progress>>,
}

impl RunningJob {
    pub(super) fn new(claim: ClaimRef) -> Arc<RunningJob> {
        Arc::new(RunningJob {
            claim,
            flag: Arc::new(AtomicBool::new(false)),
            stop: AtomicU8::new(0),
            pending: Mutex::new(Vec::new()),
        })
    }

    /// Ask the run to stop for `reason` (a weaker reason than one already given is ignored).
    pub fn stop(&self, reason: StopReason) {
        let mut cur = self.stop.load(Ordering::SeqCst);
        loop {
            let next = StopReason::to_u8(StopReason::combine(StopReason::from_u8(cur), Some(reason)));
            match self.stop.compare_exchange(cur, next, Ordering::SeqCst, Ordering::SeqCst) {
                Ok(_) => break,
                Err(seen) => cur = seen,
            }
        }
        self.flag.store(true, Ordering::SeqCst);
    }

    /// Why the run was asked to stop, if it was.
    pub fn stop_reason(&self) -> Option<StopReason> {
        StopReason::from_u8(self.stop.load(Ordering::SeqCst))
    }

    pub(super) fn push(&self, p: Progress) {
        lock(&self.pending).push(p);
    }

    pub(super) fn take_pending(&self) -> Vec<Progress> {
        std::mem::take(&mut *lock(&self.pending))
    }

    /// Put progress that could not be written back in front of what came since.
    pub(super) fn restore(&self, mut older: Vec<Progress>) {
        let mut p = lock(&self.pending);
        older.append(&mut p);
        *p = older;
    }
}

/// The runs on this replica, by claim.
#[derive(Debug, Default)]
pub struct Registry {
    runs: Mutex<HashMap<Uuid, Arc<RunningJob>>>,
}

impl Registry {
    pub fn all(&self) -> Vec<Arc<RunningJob>> {
        lock(&self.runs).values().cloned().collect()
    }

    /// The runs of job `id` here (two only while a stale run notices that it lost its claim).
    pub fn runs_of(&self, id: Uuid) -> Vec<Arc<RunningJob>> {
        lock(&self.runs).values().filter(|r| r.claim.job == id).cloned().collect()
    }

    pub fn len(&self) -> usize {
        lock(&self.runs).len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// A user's cancel of job `id` reached this replica (a `DELETE` here, or a notice): stop its
    /// runs here. Whether it ends `cancelled` is the store's call when the run ends.
    pub fn cancel(&self, id: Uuid) -> bool {
        let runs = self.runs_of(id);
        for r in &runs {
            r.stop(StopReason::UserCancel);
        }
        !runs.is_empty()
    }

    pub(super) fn insert(&self, run: Arc<RunningJob>) {
        lock(&self.runs).insert(run.claim.claim, run);
    }

    pub(super) fn remove(&self, claim: Uuid) {
        lock(&self.runs).remove(&claim);
    }
}
