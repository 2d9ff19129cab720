//! `[pipeline]` config section: the serde form and its validated parameters.

use crate::config::{FieldError, Section};
use serde::Deserialize;

/// `[pipeline]` as written (every key optional; defaults documented in README).
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RawPipeline {}

/// Validated `[pipeline]` parameters.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PipelineParams {}

impl Section for RawPipeline {
    type Params = PipelineParams;
    fn validate(&self) -> Result<PipelineParams, FieldError> {
        Ok(PipelineParams {})
    }
}
