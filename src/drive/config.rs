//! `[drive]` config section: the serde form and its validated parameters.

use crate::config::{FieldError, Section};
use serde::Deserialize;

/// `[drive]` as written (every key optional; defaults documented in README).
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RawDrive {}

/// Validated `[drive]` parameters.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DriveParams {}

impl Section for RawDrive {
    type Params = DriveParams;
    fn validate(&self) -> Result<DriveParams, FieldError> {
        Ok(DriveParams {})
    }
}
