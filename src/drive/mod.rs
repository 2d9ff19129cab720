//! Mecanum kinematics, the MegaPi protocol and the motor calibration model (pure library).

pub mod calib;
mod config;
pub mod kinematics;
pub mod megapi;
pub mod motor;

pub use calib::{
    AxisCalib, BodyCalib, MotorCalib, MotorCalibFile, PidCalib, WheelCalib, WheelCurve, WheelLine,
    WheelsCalib, MAX_CURVATURE,
};
pub use config::{DriveParams, PerWheel, RawDrive};
pub use kinematics::{Mecanum, PortMap};
pub use motor::{MotorCommand, MotorModel};

/// Errors of the drive library (the calibration file).
#[derive(Debug, thiserror::Error)]
pub enum DriveError {
    /// The calibration file could not be read, or is not valid.
    #[error(transparent)]
    Calib(#[from] crate::settings::ConfigError),
    /// The calibration could not be serialized.
    #[error("cannot serialize motor calibration: {message}")]
    CalibWrite {
        /// The serializer's message.
        message: String,
    },
}
