//! Measurement model: a tag's pose relative to the robot base, its Jacobians, the
//! inverse model that places a newly seen tag, and the checks a measurement must pass.

use crate::geometry::{wrap_angle, Pose2};
use nalgebra::{Matrix3, Vector3};

/// Variance added to the diagonal of every measurement covariance, m² and rad²
/// (a 0.1 mm / 0.1 mrad sigma, far below any camera's resolution): it keeps the
/// posterior's condition number inside what f64 resolves when a caller supplies a
/// vanishing covariance, so P stays positive definite.
pub const MEASUREMENT_VARIANCE_FLOOR: f64 = 1e-8;

/// The predicted measurement h(robot, tag) = robot⁻¹ ⊕ tag and its Jacobians.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Predicted {
    /// (dx, dy, dyaw) of the tag in `base_link`, dyaw wrapped.
    pub h: Vector3<f64>,
    /// ∂h/∂robot.
    pub h_robot: Matrix3<f64>,
    /// ∂h/∂tag.
    pub h_tag: Matrix3<f64>,
}

/// Predict the measurement of `tag` from `robot`. The Jacobians have a fixed
/// structure that the EKF update relies on (and a test checks): `h_tag` is the
/// rotation Rᵀ(robot yaw) ⊕ 1, and `h_robot` is −`h_tag` except for its column 2,
/// (dy, −dx, −1).
pub fn predict(robot: &Pose2, tag: &Pose2) -> Predicted {
    let (s, c) = robot.yaw.sin_cos();
    let ex = tag.x - robot.x;
    let ey = tag.y - robot.y;
    let dx = c * ex + s * ey;
    let dy = -s * ex + c * ey;
    let h = Vector3::new(dx, dy, wrap_angle(tag.yaw - robot.yaw));
    let h_robot = Matrix3::new(-c, -s, dy, s, -c, -dx, 0.0, 0.0, -1.0);
    let h_tag = Matrix3::new(c, s, 0.0, -s, c, 0.0, 0.0, 0.0, 1.0);
    Predicted { h, h_robot, h_tag }
}

/// The innovation z - h with the yaw difference wrapped.
pub fn innovation(z: &Pose2, h: &Vector3<f64>) -> Vector3<f64> {
    Vector3::new(z.x - h[0], z.y - h[1], wrap_angle(z.yaw - h[2]))
}

/// The inverse model: where a tag measured at `rel` from `robot` lies in `map`, with
/// the Jacobians with respect to the robot pose and to the measurement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Placed {
    /// The tag's pose in `map`.
    pub tag: Pose2,
    /// ∂tag/∂robot.
    pub g_robot: Matrix3<f64>,
    /// ∂tag/∂measurement.
    pub g_meas: Matrix3<f64>,
}

/// Place a tag from a measurement: tag = robot ⊕ rel.
pub fn place(robot: &Pose2, rel: &Pose2) -> Placed {
    let (s, c) = robot.yaw.sin_cos();
    let tag = robot.compose(rel);
    let g_robot = super::motion::compose_jacobian(robot.yaw, rel);
    let g_meas = Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0);
    Placed {
        tag,
        g_robot,
        g_meas,
    }
}

/// Why a measurement cannot be used.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Invalid {
    /// A NaN or infinite value in the pose or the covariance.
    NonFinite,
    /// The covariance is not symmetric positive definite.
    NotPositiveDefinite,
}

/// Relative asymmetry tolerated in a supplied covariance before it is called
/// non-symmetric: covariances computed in f64 by the vision stage are symmetric to
/// rounding, anything larger is a caller bug.
const SYMMETRY_TOL: f64 = 1e-9;

/// Check a measurement and return the covariance the filter will use: symmetrised,
/// positive definite, with [`MEASUREMENT_VARIANCE_FLOOR`] added to the diagonal.
pub fn effective_covariance(rel: &Pose2, cov: &Matrix3<f64>) -> Result<Matrix3<f64>, Invalid> {
    if !rel.is_finite() || cov.iter().any(|v| !v.is_finite()) {
        return Err(Invalid::NonFinite);
    }
    let asym = (cov - cov.transpose()).amax();
    if asym > SYMMETRY_TOL * cov.amax() {
        return Err(Invalid::NotPositiveDefinite);
    }
    let r = (cov + cov.transpose()) * 0.5 + Matrix3::identity() * MEASUREMENT_VARIANCE_FLOOR;
    if !r.iter().all(|v| v.is_finite()) {
        return Err(Invalid::NonFinite);
    }
    match r.cholesky() {
        // The floor alone would make an indefinite R look definite: require the
        // supplied matrix itself to be positive semi-definite at least on its diagonal
        // minors (a negative variance is a caller bug, not a tiny one).
        Some(_) if cov[(0, 0)] >= 0.0 && cov[(1, 1)] >= 0.0 && cov[(2, 2)] >= 0.0 => Ok(r),
        _ => Err(Invalid::NotPositiveDefinite),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fd_check(f: impl Fn(&Vector3<f64>) -> Vector3<f64>, at: Vector3<f64>, jac: &Matrix3<f64>) {
        let eps = 1e-6;
        for k in 0..3 {
            let mut hi = at;
            hi[k] += eps;
            let mut lo = at;
            lo[k] -= eps;
            let mut d = f(&hi) - f(&lo);
            d[2] = wrap_angle(d[2]);
            let col = d / (2.0 * eps);
            for r in 0..3 {
                assert!(
                    (col[r] - jac[(r, k)]).abs() < 1e-6,
                    "J[{r},{k}] {col} vs {jac}"
                );
            }
        }
    }

    #[test]
    fn jacobians_match_finite_differences() {
        let robot = Pose2::new(0.3, 1.1, 2.5);
        let tag = Pose2::new(2.0, 0.2, -2.9);
        let p = predict(&robot, &tag);
        fd_check(
            |r| predict(&Pose2::from_vector(r), &tag).h,
            robot.to_vector(),
            &p.h_robot,
        );
        fd_check(
            |t| predict(&robot, &Pose2::from_vector(t)).h,
            tag.to_vector(),
            &p.h_tag,
        );
        let rel = Pose2::new(0.8, -0.3, 3.0);
        let pl = place(&robot, &rel);
        let v = |q: Pose2| q.to_vector();
        fd_check(
            |r| v(place(&Pose2::from_vector(r), &rel).tag),
            robot.to_vector(),
            &pl.g_robot,
        );
        fd_check(
            |z| v(place(&robot, &Pose2::from_vector(z)).tag),
            rel.to_vector(),
            &pl.g_meas,
        );
    }

    #[test]
    fn jacobian_structure_the_update_relies_on() {
        for (robot, tag) in [
            (Pose2::new(0.3, 1.1, 2.5), Pose2::new(2.0, 0.2, -2.9)),
            (Pose2::new(-4.0, 0.5, -0.7), Pose2::new(1.0, -3.0, 1.2)),
        ] {
            let p = predict(&robot, &tag);
            for r in 0..3 {
                for c in 0..3 {
                    if c < 2 || r == 2 {
                        assert_eq!(p.h_robot[(r, c)], -p.h_tag[(r, c)], "({r}, {c})");
                    }
                }
            }
            assert_eq!(p.h_tag[(0, 2)], 0.0);
            assert_eq!(p.h_tag[(1, 2)], 0.0);
            assert_eq!(p.h_tag[(2, 0)], 0.0);
            assert_eq!(p.h_tag[(2, 1)], 0.0);
            assert_eq!(p.h_tag[(2, 2)], 1.0);
            assert_eq!((p.h_robot[(0, 2)], p.h_robot[(1, 2)]), (p.h[1], -p.h[0]));
        }
    }

    #[test]
    fn place_inverts_predict() {
        let robot = Pose2::new(-0.5, 0.7, -1.0);
        let rel = Pose2::new(1.2, 0.4, 2.0);
        let tag = place(&robot, &rel).tag;
        let h = predict(&robot, &tag).h;
        assert!(innovation(&rel, &h).norm() < 1e-12);
    }

    #[test]
    fn rejects_bad_covariances() {
        let rel = Pose2::new(1.0, 0.0, 0.0);
        let good = Matrix3::from_diagonal_element(1e-4);
        assert!(effective_covariance(&rel, &good).is_ok());
        assert!(
            effective_covariance(&rel, &Matrix3::zeros()).is_ok(),
            "floor makes 0 usable"
        );
        let mut nan = good;
        nan[(1, 2)] = f64::NAN;
        assert_eq!(effective_covariance(&rel, &nan), Err(Invalid::NonFinite));
        let bad_rel = Pose2 {
            x: f64::INFINITY,
            ..rel
        };
        assert_eq!(
            effective_covariance(&bad_rel, &good),
            Err(Invalid::NonFinite)
        );
        let neg = Matrix3::from_diagonal(&Vector3::new(1e-4, -1e-4, 1e-4));
        assert_eq!(
            effective_covariance(&rel, &neg),
            Err(Invalid::NotPositiveDefinite)
        );
        let mut indef = good;
        indef[(0, 1)] = 1.0;
        indef[(1, 0)] = 1.0;
        assert_eq!(
            effective_covariance(&rel, &indef),
            Err(Invalid::NotPositiveDefinite)
        );
        let mut asym = good;
        asym[(0, 1)] = 1e-5;
        assert_eq!(
            effective_covariance(&rel, &asym),
            Err(Invalid::NotPositiveDefinite)
        );
    }
}
