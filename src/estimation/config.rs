//! `[ekf]` config section: the serde form and its validated parameters.

use crate::config::{FieldError, Section};
use serde::Deserialize;

/// `[ekf]` as written (every key optional; defaults documented in README).
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RawEkf {}

/// Validated `[ekf]` parameters.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct EkfParams {}

impl Section for RawEkf {
    type Params = EkfParams;
    fn validate(&self) -> Result<EkfParams, FieldError> {
        Ok(EkfParams {})
    }
}
