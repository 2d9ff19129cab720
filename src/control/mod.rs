//! PID and the waypoint follower (pure library).

mod config;
pub mod pid;

pub use config::{ControlParams, RawControl};
pub use pid::{Pid, PidGains};
