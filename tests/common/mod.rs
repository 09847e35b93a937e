//! Shared test helpers.

pub mod jobs;
pub mod pg;
