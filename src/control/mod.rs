//! PID, the waypoint follower, its wall guard, looking for a tag, contact detection
//! and the base model it is tuned and tested on (pure library).

mod config;
pub mod contact;
pub mod follower;
mod guard;
pub mod look;
pub mod pid;

pub use config::{ControlParams, RawControl};
pub use contact::{Contact, ContactWatch};
pub use follower::{
    expected_duration, FollowStatus, Follower, FollowerOutput, Progress, StopReason,
};
pub use guard::{Guarded, WallGuard};
pub use look::{LookParams, LookStep, Looker, LOOK_EVENT};
pub use pid::{Pid, PidGains};

/// Errors of the control library.
#[derive(Debug, thiserror::Error)]
pub enum ControlError {
    /// A plan with no waypoints.
    #[error("the plan has no waypoints")]
    EmptyPlan,
    /// A waypoint with a NaN or infinite coordinate.
    #[error("waypoint {index} is not finite: x = {x}, y = {y}, theta = {theta:?}")]
    BadWaypoint {
        /// 0-based index in the plan.
        index: usize,
        /// x, m.
        x: f64,
        /// y, m.
        y: f64,
        /// theta, rad.
        theta: Option<f64>,
    },
}
