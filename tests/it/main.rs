//! The integration tests, in one binary: each binary under tests/ links the whole crate again,
//! and on 2 cores those links were a large part of `cargo test`'s time (docs/testing.md). One
//! module per area, the shared helpers in `helpers`. A test that needs a process of its own (its
//! descriptor limit, its descriptor counts) stays a binary of its own: tests/connections.rs.

mod helpers;

mod ao;
mod browser;
mod crb;
mod cli;
mod cli_output;
mod devices;
mod durability;
mod fixtures;
mod flood;
mod hostile;
mod lapack_diff;
mod plot_quality;
mod progress;
mod replica_faults;
mod replicas;
mod robust;
mod service;
mod solver;
mod store_contract;
mod store_faults;
mod store_model;
mod stream;
mod sweep;
mod sweeps_http;
mod tenants;
mod validation;
