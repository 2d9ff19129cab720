//! Mecanum kinematics, the MegaPi protocol and the motor calibration model (pure library).

pub mod calib;
mod config;
pub mod kinematics;
pub mod megapi;
pub mod motor;

pub use calib::{AxisCalib, MotorCalib, PidCalib, WheelCalib, WheelsCalib};
pub use config::{DriveParams, PerWheel, RawDrive};
pub use kinematics::{Mecanum, PortMap};
pub use motor::{MotorCommand, MotorModel};

use std::path::PathBuf;

/// Errors of the drive library (the calibration file).
#[derive(Debug, thiserror::Error)]
pub enum DriveError {
    /// The calibration file could not be read.
    #[error("{path}: cannot read motor calibration: {source}")]
    CalibRead {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// TOML syntax, a wrong type, a missing or an unknown key.
    #[error("{path}:{line}: {message}")]
    CalibParse {
        /// The file.
        path: PathBuf,
        /// 1-based line (0 when unknown).
        line: usize,
        /// The parser's message.
        message: String,
    },
    /// A value out of range.
    #[error("{path}:{line}: {key}: {message}")]
    CalibInvalid {
        /// The file.
        path: PathBuf,
        /// 1-based line of the key (0 when unknown).
        line: usize,
        /// Key path, e.g. `forward.deadband`.
        key: String,
        /// What was expected and found.
        message: String,
    },
    /// The calibration could not be serialized.
    #[error("cannot serialize motor calibration: {message}")]
    CalibWrite {
        /// The serializer's message.
        message: String,
    },
}
