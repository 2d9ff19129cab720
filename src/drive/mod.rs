//! Mecanum kinematics, the MegaPi protocol and the motor calibration model (pure library).

mod config;
pub mod megapi;

pub use config::{DriveParams, RawDrive};
