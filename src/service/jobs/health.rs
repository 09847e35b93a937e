//! Whether the store can write, as this replica last saw it (readiness reads it).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;

use super::super::repo::StoreError;
use super::lock;

/// Whether the store can write, as this replica last saw it.
#[derive(Debug, Default)]
pub struct StoreHealth {
    failing: AtomicBool,
    last_error: Mutex<Option<String>>,
}

impl StoreHealth {
    pub fn record<T>(&self, r: &Result<T, StoreError>) {
        match r {
            Ok(_) => {
                if self.failing.swap(false, Ordering::SeqCst) {
                    tracing::info!("store writable again");
                }
            }
            Err(e) if e.is_unavailable() => {
                if !self.failing.swap(true, Ordering::SeqCst) {
                    tracing::warn!(error = %e, "store cannot write; not ready until it can");
                }
                *lock(&self.last_error) = Some(e.to_string());
            }
            Err(_) => {}
        }
    }

    pub fn ok(&self) -> bool {
        !self.failing.load(Ordering::SeqCst)
    }

    pub fn last_error(&self) -> Option<String> {
        if self.ok() {
            None
        } else {
            lock(&self.last_error).clone()
        }
    }
}
