//! EKF SLAM on AprilTag landmarks with delay compensation (pure: no threads, no clock
//! reads). [`Ekf`] is the filter core (exact SE(2) motion, O(n) predict, O(n²)
//! update); [`Estimator`] keeps the state history and applies late measurements at
//! their capture time (`replay`), or as the seed did (`lagged_forward`), or not at
//! all (`none`), per `[ekf] delay_mode`.

mod config;
mod ekf;
mod estimator;
pub mod measurement;
pub mod motion;

pub use config::{
    DelayMode, EkfParams, LandmarkMode, LandmarkPrior, ProcessNoise, RawEkf, TwistBiasParams,
};
pub use ekf::{
    predict_pose, Ekf, Landmark, RejectReason, TwistBias, UpdateOutcome, MAX_MEASUREMENT_VARIANCE,
};
pub use estimator::{Counters, Estimator};
pub use measurement::MEASUREMENT_VARIANCE_FLOOR;

/// `Ok` for a finite twist, else the error naming it.
pub(crate) fn check_twist(tw: &crate::msg::Twist) -> Result<(), Error> {
    if tw.is_finite() {
        Ok(())
    } else {
        Err(Error::NonFiniteTwist {
            vx: tw.vx,
            vy: tw.vy,
            wz: tw.wz,
        })
    }
}

/// Errors from the estimation API: calls the caller got wrong (bad measurements are
/// not errors: they are rejected, counted and reported as an [`UpdateOutcome`]).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Error {
    /// A time that is NaN or infinite.
    #[error("time must be a finite number of seconds, got {t}")]
    NonFiniteTime {
        /// The offending time, s.
        t: f64,
    },
    /// A predict step that is negative or not finite.
    #[error("time step must be a finite non-negative number of seconds, got {dt}")]
    InvalidDt {
        /// The offending step, s.
        dt: f64,
    },
    /// A twist with NaN or infinity.
    #[error("twist must be finite, got vx = {vx} m/s, vy = {vy} m/s, wz = {wz} rad/s")]
    NonFiniteTwist {
        /// Forward velocity, m/s.
        vx: f64,
        /// Leftward velocity, m/s.
        vy: f64,
        /// Yaw rate, rad/s.
        wz: f64,
    },
    /// A start pose with NaN or infinity.
    #[error("start pose must be finite, got ({x}, {y}, {yaw})")]
    NonFinitePose {
        /// x, m.
        x: f64,
        /// y, m.
        y: f64,
        /// yaw, rad.
        yaw: f64,
    },
}
