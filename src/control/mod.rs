//! PID and the waypoint follower (pure library).

mod config;

pub use config::{ControlParams, RawControl};
