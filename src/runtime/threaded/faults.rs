//! Deliberate stage faults for the shutdown tests (`StageFaults`): which stage
//! panics or fails, and when.

use crate::runtime::PipelineError;
use crate::time::Time;

/// Deliberate faults for the shutdown tests: a stage that panics at a time.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StageFaults {
    /// Panic in this stage (`camera`, `detector`, `ekf`, `follower`, `driver`) once
    /// the pipeline clock passes the time.
    pub panic_in: Option<(String, Time)>,
    /// Fail (return an error from) this stage once the pipeline clock passes the time.
    pub error_in: Option<(String, Time)>,
    /// Simulation: the camera delivers nothing from the first time to the second.
    pub camera_stall: Option<(Time, Time)>,
}

impl StageFaults {
    /// Panic or fail when a fault for `stage` is due at `t`.
    pub(super) fn check(&self, stage: &str, t: Time) -> Result<(), PipelineError> {
        if let Some((name, at)) = &self.error_in {
            if name == stage && t >= *at {
                return Err(PipelineError::Stage(format!(
                    "injected error at t = {t:.3} s"
                )));
            }
        }
        if let Some((name, at)) = &self.panic_in {
            if name == stage && t >= *at {
                // A deliberate, configured fault: the shutdown path is what is tested.
                #[allow(clippy::panic)]
                {
                    panic!("injected fault: {stage} panics at t = {t:.3} s");
                }
            }
        }
        Ok(())
    }
}
