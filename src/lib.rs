//! isac-uav: trajectory and beamforming optimisation for secure ISAC-UAV systems.
//!
//! A multi-antenna UAV serves a ground device with one ISAC beam while sensing an untrusted
//! target that may eavesdrop. The specification is `MODEL.md` (shared with the project);
//! [`model`] holds the scenario JSON, [`channel`] the channel model, [`solver`] the
//! optimisers, `service` the HTTP API. The solver never depends on the service.
//!
//! The default feature `service` adds the HTTP service, its job stores, the `isac-uav` command
//! line (`cli`, `bench`) and the OpenAPI schemas of the model's types. Without it
//! (`default-features = false`) the crate is the solver core: [`model`], [`channel`], [`solver`],
//! [`sweep`], [`plot`], [`reproduce`] and the [`progress`] hooks, with none of the async, HTTP or
//! database crates (README: "Embedding the solver").

#[cfg(feature = "service")]
pub mod bench;
pub mod channel;
#[cfg(not(feature = "system-lapack"))]
mod linalg;
#[cfg(feature = "service")]
pub mod cli;
pub mod model;
pub mod plot;
pub mod progress;
pub mod reproduce;
#[cfg(feature = "service")]
pub mod service;
pub mod solver;
pub mod sweep;

/// The README's Rust example ("Embedding the solver"), compiled and run as a doctest, with the
/// `service` feature and (in `.ci/run`) without it.
#[cfg(doctest)]
#[doc = include_str!("../README.md")]
pub struct ReadmeDoctests;
