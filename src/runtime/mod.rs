//! The runtime: the stages (vision, EKF, follower, motor driver) and the runners that
//! drive them: threads, bounded channels, the state buffer and shutdown (the only
//! module that owns threads), the lock-step runner in simulated time, and replay.
//! Every runner emits `Record`s into a `runlog::Sink`; figures come from the records.
//! The live view (`live`) is a sink serving a run over Foxglove's WebSocket protocol.

pub mod live;
pub mod lockstep;
pub mod replay;
pub mod resume;
pub mod sim_devices;
pub mod stages;
pub mod state;
pub mod stats;
pub mod threaded;

pub use lockstep::{
    plan_start, run_lockstep, run_lockstep_into, run_lockstep_placed, run_lockstep_recorded,
    start_pose, LockstepRun, SimSetup,
};
pub use stages::RECOVERY_YAW_RATE;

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
    /// A run log that `--resume` cannot continue, and why.
    #[error("cannot resume {}: {why}", log.display())]
    CannotResume {
        /// The log.
        log: std::path::PathBuf,
        /// What is missing or does not match.
        why: String,
    },
    /// Anything else, with what happened.
    #[error("{0}")]
    Stage(String),
}

/// How a run ended.
#[derive(Debug, Clone, PartialEq)]
pub enum RunOutcome {
    /// The plan was completed.
    Done,
    /// The time limit was reached first.
    Timeout,
    /// Stopped early, with the reason.
    Aborted(String),
}

impl std::fmt::Display for RunOutcome {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            RunOutcome::Done => write!(f, "done"),
            RunOutcome::Timeout => write!(f, "timeout"),
            RunOutcome::Aborted(r) => write!(f, "aborted: {r}"),
        }
    }
}
