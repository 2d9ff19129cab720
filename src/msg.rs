//! Messages between stages. Each travels inside a `time::Stamped` set at its source
//! (for anything derived from a camera frame, the frame's capture time).

use crate::geometry::Pose2;
use nalgebra::{Matrix3, Vector3};

/// Body-frame velocity of the mecanum base (`base_link`): the motion model's input.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Twist {
    /// Forward velocity, m/s.
    pub vx: f64,
    /// Leftward (strafe) velocity, m/s.
    pub vy: f64,
    /// Yaw rate, rad/s, counter-clockwise.
    pub wz: f64,
}

impl Twist {
    /// A twist.
    pub fn new(vx: f64, vy: f64, wz: f64) -> Self {
        Self { vx, vy, wz }
    }

    /// All components finite.
    pub fn is_finite(&self) -> bool {
        self.vx.is_finite() && self.vy.is_finite() && self.wz.is_finite()
    }
}

/// One tag seen in one frame, as the EKF takes it: the tag's pose relative to the
/// robot base in the floor plane, with its covariance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TagMeasurement {
    /// Tag id in its family.
    pub id: u32,
    /// Tag centre and outward normal in `base_link` (dx, dy, dyaw).
    pub rel: Pose2,
    /// Covariance of (dx, dy, dyaw), m² and rad².
    pub cov: Matrix3<f64>,
    /// How (dx, dy, dyaw) move per unit of error in the lens' radial distortion k1
    /// (the true k1 less the calibrated one), m and rad: a k1 off its calibration
    /// shifts each corner along its image radius, and the pose fit follows. Zero
    /// where unknown (then the EKF's lens state learns nothing from this view).
    pub lens: Vector3<f64>,
}

impl TagMeasurement {
    /// A measurement without a lens sensitivity (zero).
    pub fn new(id: u32, rel: Pose2, cov: Matrix3<f64>) -> Self {
        Self {
            id,
            rel,
            cov,
            lens: Vector3::zeros(),
        }
    }
}

/// Everything detected in one frame (stamped with the frame's capture time).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TagDetections {
    /// Sequence number of the frame, to spot drops and duplicates.
    pub frame_seq: u64,
    /// The measurements, one per accepted tag.
    pub tags: Vec<TagMeasurement>,
}

/// A pose estimate with its covariance (x, y, yaw).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseEstimate {
    /// Robot pose in `map`.
    pub pose: Pose2,
    /// Covariance of (x, y, yaw).
    pub cov: Matrix3<f64>,
}

impl PoseEstimate {
    /// Largest 1-sigma position uncertainty, m (square root of the larger eigenvalue
    /// of the x-y block).
    pub fn position_sigma(&self) -> f64 {
        let a = self.cov[(0, 0)];
        let b = self.cov[(0, 1)];
        let d = self.cov[(1, 1)];
        let tr = 0.5 * (a + d);
        let det = a * d - b * b;
        let l = tr + (tr * tr - det).max(0.0).sqrt();
        l.max(0.0).sqrt()
    }
}

/// PWM for the four wheels in the order FL, FR, BL, BR, each in [-255, 255].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct WheelPwm(pub [i16; 4]);

impl WheelPwm {
    /// All wheels stopped.
    pub const STOP: WheelPwm = WheelPwm([0; 4]);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn position_sigma_is_largest_axis() {
        let e = PoseEstimate {
            pose: Pose2::identity(),
            cov: Matrix3::from_diagonal(&nalgebra::Vector3::new(0.04, 0.01, 0.1)),
        };
        assert!((e.position_sigma() - 0.2).abs() < 1e-12);
    }
}
