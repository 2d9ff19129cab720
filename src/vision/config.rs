//! `[vision]` config section: the serde form and its validated parameters.

use crate::config::{FieldError, Section};
use serde::Deserialize;

/// `[vision]` as written (every key optional; defaults documented in README).
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RawVision {}

/// Validated `[vision]` parameters.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct VisionParams {}

impl Section for RawVision {
    type Params = VisionParams;
    fn validate(&self) -> Result<VisionParams, FieldError> {
        Ok(VisionParams {})
    }
}
