//! isac-uav: trajectory and beamforming optimisation for secure ISAC-UAV systems.
//!
//! A multi-antenna UAV serves a ground device with one ISAC beam while sensing an untrusted
//! target that may eavesdrop. The specification is `MODEL.md` (shared with the project);
//! [`model`] holds the scenario JSON, [`channel`] the channel model, [`solver`] the
//! optimisers, [`service`] the HTTP API. The solver never depends on the service.

pub mod bench;
pub mod channel;
pub mod cli;
pub mod model;
pub mod plot;
pub mod progress;
pub mod reproduce;
pub mod service;
pub mod solver;
pub mod sweep;
