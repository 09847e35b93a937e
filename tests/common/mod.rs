//! Shared test helpers.

pub mod jobs;
pub mod pg;
pub mod proxy;
pub mod replica;
