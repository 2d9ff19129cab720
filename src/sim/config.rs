//! `[sim]` config section: the serde form and its validated parameters.

use crate::config::{FieldError, Section};
use serde::Deserialize;

/// `[sim]` as written (every key optional; defaults documented in README).
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RawSim {}

/// Validated `[sim]` parameters.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SimParams {}

impl Section for RawSim {
    type Params = SimParams;
    fn validate(&self) -> Result<SimParams, FieldError> {
        Ok(SimParams {})
    }
}
