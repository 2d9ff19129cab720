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
    predict_pose, robot_from_tag_jacobians, Ekf, Landmark, RejectReason, TwistBias, UpdateOutcome,
    MAX_MEASUREMENT_VARIANCE,
};
pub use estimator::{Counters, Estimator, Learnt};
pub use measurement::MEASUREMENT_VARIANCE_FLOOR;

/// Largest body speed a twist may ask for, m/s. The robot drives at a fraction of a
/// metre per second; a twist beyond this is a units or parsing error, and over a long
/// step it would push the covariance past what f64 holds.
pub const MAX_TWIST_SPEED: f64 = 100.0;

/// Largest yaw rate a twist may ask for, rad/s (≈ 16 turns per second), for the same
/// reason as [`MAX_TWIST_SPEED`].
pub const MAX_TWIST_YAW_RATE: f64 = 100.0;

/// Longest single prediction, s (one day: a robot left idle overnight still advances;
/// a step of 1e300 s from a corrupt stamp would overflow the covariance).
pub const MAX_PREDICT_DT: f64 = 86_400.0;

/// `Ok` for a finite twist inside the speed limits, else the error naming it.
pub(crate) fn check_twist(tw: &crate::msg::Twist) -> Result<(), Error> {
    if !tw.is_finite() {
        return Err(Error::NonFiniteTwist {
            vx: tw.vx,
            vy: tw.vy,
            wz: tw.wz,
        });
    }
    if tw.vx.hypot(tw.vy) > MAX_TWIST_SPEED || tw.wz.abs() > MAX_TWIST_YAW_RATE {
        return Err(Error::TwistOutOfRange {
            vx: tw.vx,
            vy: tw.vy,
            wz: tw.wz,
        });
    }
    Ok(())
}

/// `Ok` for a prediction step in `[0, MAX_PREDICT_DT]`, else the error naming it.
pub(crate) fn check_dt(dt: f64) -> Result<(), Error> {
    if dt.is_finite() && (0.0..=MAX_PREDICT_DT).contains(&dt) {
        Ok(())
    } else {
        Err(Error::InvalidDt { dt })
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
    #[error("time step must be between 0 and {MAX_PREDICT_DT} s, got {dt}")]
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
    /// A finite twist faster than [`MAX_TWIST_SPEED`] or [`MAX_TWIST_YAW_RATE`].
    #[error(
        "twist out of range: vx = {vx} m/s, vy = {vy} m/s, wz = {wz} rad/s \
         (at most {MAX_TWIST_SPEED} m/s and {MAX_TWIST_YAW_RATE} rad/s)"
    )]
    TwistOutOfRange {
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
    /// A map prior (a resumed run's landmark) that is not a usable covariance.
    #[error(
        "map prior of tag {id}: pose ({x}, {y}, {yaw}) with covariance diagonal \
         ({vx}, {vy}, {vyaw}) is not finite and positive definite"
    )]
    BadMapPrior {
        /// Tag id.
        id: u32,
        /// x, m.
        x: f64,
        /// y, m.
        y: f64,
        /// yaw, rad.
        yaw: f64,
        /// Variance of x, m².
        vx: f64,
        /// Variance of y, m².
        vy: f64,
        /// Variance of yaw, rad².
        vyaw: f64,
    },
    /// A start covariance (a resumed run's) that is not a usable covariance.
    #[error(
        "start pose covariance with diagonal ({vx}, {vy}, {vyaw}) is not finite and \
         positive definite"
    )]
    BadStartCovariance {
        /// Variance of x, m².
        vx: f64,
        /// Variance of y, m².
        vy: f64,
        /// Variance of yaw, rad².
        vyaw: f64,
    },
}
