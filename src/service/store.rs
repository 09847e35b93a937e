//! Where jobs live: the [`JobStore`] trait, the embedded SQLite store
//! ([`super::sqlite::SqliteStore`], the default) and a plain in-memory one ([`MemoryStore`],
//! lost on restart, no retention).

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use uuid::Uuid;

use super::jobs::{Job, JobState};

/// An `Idempotency-Key` binding: the key's request fingerprint and the job it created.
#[derive(Debug, Clone)]
pub struct IdempotencyEntry {
    pub fingerprint: String,
    pub job: Arc<Job>,
}

/// One page of a listing.
#[derive(Debug, Clone)]
pub struct Page {
    pub jobs: Vec<Arc<Job>>,
    /// Opaque cursor of the next page, if there is one.
    pub next_cursor: Option<String>,
}

/// Storage of jobs, their order and idempotency keys.
pub trait JobStore: Send + Sync + 'static {
    /// Store a new job, optionally bound to an idempotency key with its request fingerprint.
    /// When this returns `Ok` the job is durable (for a durable store: committed to disk).
    fn insert(&self, job: Arc<Job>, idempotency: Option<(String, String)>) -> Result<(), String>;
    /// Forget a job that was inserted but could not be queued.
    fn remove(&self, id: Uuid);
    /// Jobs to run again after a restart (state `queued`, in creation order; jobs that were
    /// `running` are reset to `queued` first). Called once, before the workers take jobs.
    fn recover(&self) -> Result<Vec<Arc<Job>>, String> {
        Ok(Vec::new())
    }
    /// Delete expired finished jobs and the oldest finished ones beyond the cap; returns how
    /// many were deleted.
    fn sweep(&self) -> Result<usize, String> {
        Ok(0)
    }
    fn get(&self, id: Uuid) -> Option<Arc<Job>>;
    fn idempotent(&self, key: &str) -> Option<IdempotencyEntry>;
    /// Newest first, optionally only one state; `cursor` is a `next_cursor` from a previous page.
    fn list(&self, state: Option<JobState>, limit: usize, cursor: Option<&str>) -> Result<Page, String>;
    /// Number of jobs in each state.
    fn count_by_state(&self) -> HashMap<JobState, usize>;
    fn len(&self) -> usize;
    /// Jobs held in process memory (a durable store keeps only a bounded cache).
    fn cached_jobs(&self) -> usize {
        self.len()
    }
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

#[derive(Default)]
struct MemoryInner {
    /// Insertion order: `order[i]` has sequence number `i`.
    order: Vec<Arc<Job>>,
    by_id: HashMap<Uuid, usize>,
    keys: HashMap<String, IdempotencyEntry>,
}

/// Jobs in process memory; lost on restart.
#[derive(Default)]
pub struct MemoryStore {
    inner: Mutex<MemoryInner>,
}

impl MemoryStore {
    pub fn new() -> Self {
        Self::default()
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, MemoryInner> {
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }
}

impl JobStore for MemoryStore {
    fn insert(&self, job: Arc<Job>, idempotency: Option<(String, String)>) -> Result<(), String> {
        let mut inner = self.lock();
        let seq = inner.order.len();
        inner.by_id.insert(job.id, seq);
        if let Some((key, fingerprint)) = idempotency {
            inner.keys.insert(key, IdempotencyEntry { fingerprint, job: job.clone() });
        }
        inner.order.push(job);
        Ok(())
    }

    fn remove(&self, id: Uuid) {
        let mut inner = self.lock();
        if let Some(seq) = inner.by_id.remove(&id) {
            // Keep sequence numbers stable: only drop it when it is the newest one.
            if seq + 1 == inner.order.len() {
                inner.order.pop();
            }
            inner.keys.retain(|_, e| e.job.id != id);
        }
    }

    fn get(&self, id: Uuid) -> Option<Arc<Job>> {
        let inner = self.lock();
        inner.by_id.get(&id).map(|&i| inner.order[i].clone())
    }

    fn idempotent(&self, key: &str) -> Option<IdempotencyEntry> {
        self.lock().keys.get(key).cloned()
    }

    fn list(&self, state: Option<JobState>, limit: usize, cursor: Option<&str>) -> Result<Page, String> {
        let inner = self.lock();
        // Cursor = sequence number of the last item returned; the next page starts below it.
        let upper = match cursor {
            None => inner.order.len(),
            Some(c) => {
                let seq: usize = c.parse().map_err(|_| format!("invalid cursor `{c}`"))?;
                seq.min(inner.order.len())
            }
        };
        let limit = limit.max(1);
        let mut jobs = Vec::new();
        let mut next_cursor = None;
        for seq in (0..upper).rev() {
            let job = &inner.order[seq];
            if state.is_some_and(|s| job.state() != s) {
                continue;
            }
            if jobs.len() == limit {
                next_cursor = Some((seq + 1).to_string());
                break;
            }
            jobs.push(job.clone());
        }
        Ok(Page { jobs, next_cursor })
    }

    fn count_by_state(&self) -> HashMap<JobState, usize> {
        let inner = self.lock();
        let mut counts: HashMap<JobState, usize> = JobState::ALL.iter().map(|&s| (s, 0)).collect();
        for job in &inner.order {
            *counts.entry(job.state()).or_default() += 1;
        }
        counts
    }

    fn len(&self) -> usize {
        self.lock().order.len()
    }
}
