//! Scenario model: JSON types, the paper preset, units, validation, and the derived
//! [`System`] in linear units that the solvers consume.

pub mod defaults;
pub mod scenario;
pub mod system;
pub mod units;
pub mod validate;

pub use defaults::paper_preset;
pub use scenario::*;
pub use system::System;
pub use validate::{expand, parse_scenario, parse_scenario_value, FieldError, ScenarioError};
