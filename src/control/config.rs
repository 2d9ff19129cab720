//! `[control]` config section: the serde form and its validated parameters.

use crate::config::{FieldError, Section};
use serde::Deserialize;

/// `[control]` as written (every key optional; defaults documented in README).
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RawControl {}

/// Validated `[control]` parameters.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ControlParams {}

impl Section for RawControl {
    type Params = ControlParams;
    fn validate(&self) -> Result<ControlParams, FieldError> {
        Ok(ControlParams {})
    }
}
