//! Threads, bounded channels, the state buffer and shutdown; the only module that owns
//! threads. The lock-step runner drives the same stages in simulated time.

pub mod calib_robot;
pub mod calib_sim;
mod config;
pub mod lockstep;
pub mod record;
pub mod replay;
pub mod sim_devices;
pub mod stages;
pub mod state;
pub mod stats;
pub mod threaded;
pub mod trace;

pub use config::{PipelineParams, RawPipeline};
pub use lockstep::{plan_start, run_lockstep, run_lockstep_into, SimSetup};
pub use stages::RECOVERY_YAW_RATE;
pub use trace::{RunOutcome, RunSummary, RunTrace};

/// Errors that end a run.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    /// The simulator failed.
    #[error(transparent)]
    Sim(#[from] crate::sim::SimError),
    /// The vision stage failed (not a bad frame: those are counted).
    #[error(transparent)]
    Vision(#[from] crate::vision::VisionError),
    /// The estimator was called wrongly.
    #[error("estimator: {0}")]
    Estimation(#[from] crate::estimation::Error),
    /// The follower could not be built.
    #[error(transparent)]
    Control(#[from] crate::control::ControlError),
    /// Anything else, with what happened.
    #[error("{0}")]
    Stage(String),
}
