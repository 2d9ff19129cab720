//! Motion model of the mecanum base: the exact SE(2) exponential of a constant body
//! twist over dt, its Jacobian, and the process noise that grows with the motion.

use super::config::ProcessNoise;
use crate::geometry::Pose2;
use crate::msg::Twist;
use nalgebra::{Matrix3, SMatrix};

/// Below this |wz * dt| (rad) the exponential uses its Taylor series: the closed form
/// divides by the angle, and the series' first dropped term (angle⁴ / 120) is below
/// 1e-26 here, far under f64 resolution.
const SMALL_ANGLE: f64 = 1e-6;

/// The body-frame displacement (dx, dy, dyaw) after driving the constant twist `tw`
/// for `dt` seconds: the SE(2) exponential of `tw * dt` (exact for a constant twist,
/// unlike the Euler step `v * dt`, which cuts corners when turning).
pub fn displacement(tw: &Twist, dt: f64) -> Pose2 {
    let th = tw.wz * dt;
    let (a, b) = if th.abs() < SMALL_ANGLE {
        // sin(th)/th and (1 - cos(th))/th.
        (1.0 - th * th / 6.0, th / 2.0 - th * th * th / 24.0)
    } else {
        (th.sin() / th, (1.0 - th.cos()) / th)
    };
    let ux = tw.vx * dt;
    let uy = tw.vy * dt;
    Pose2 {
        x: a * ux - b * uy,
        y: b * ux + a * uy,
        // Not wrapped: the caller composes it and wraps the result.
        yaw: th,
    }
}

/// Entries of the twist-error state β (docs/ekf.md, "Twist bias").
pub const BIAS_DIM: usize = 7;

/// The twist the base really drives for the commanded `tw` under the error `b`:
/// vx' = (1 + b₀) vx − b₅ vy + b₆ vy, vy' = (1 + b₁) vy + b₅ vx + b₆ vx,
/// wz' = (1 + b₂) wz + b₃ vx + b₄ vy (b₅: the small angle by which the base moves off
/// the commanded direction, the crab; b₆: the shear, the two diagonal wheel pairs
/// driving at different speed errors, so a body diagonal runs fast one way and slow
/// the other while straight lines and strafes are right). Linear in the command, so
/// a stopped robot stays stopped whatever the error.
pub fn biased_twist(tw: &Twist, b: &[f64; BIAS_DIM]) -> Twist {
    Twist::new(
        (1.0 + b[0]) * tw.vx + (b[6] - b[5]) * tw.vy,
        (1.0 + b[1]) * tw.vy + (b[6] + b[5]) * tw.vx,
        (1.0 + b[2]) * tw.wz + b[3] * tw.vx + b[4] * tw.vy,
    )
}

/// ∂[`displacement`]/∂(vx, vy, wz) at `tw` over `dt` (body frame).
pub fn displacement_jacobian(tw: &Twist, dt: f64) -> Matrix3<f64> {
    let th = tw.wz * dt;
    let (a, b, da, db) = if th.abs() < SMALL_ANGLE {
        // Series of sin(th)/th, (1 - cos(th))/th and their derivatives in th.
        (
            1.0 - th * th / 6.0,
            th / 2.0 - th * th * th / 24.0,
            -th / 3.0,
            0.5 - th * th / 8.0,
        )
    } else {
        let (s, c) = th.sin_cos();
        (
            s / th,
            (1.0 - c) / th,
            (th * c - s) / (th * th),
            (th * s - (1.0 - c)) / (th * th),
        )
    };
    let ux = tw.vx * dt;
    let uy = tw.vy * dt;
    Matrix3::new(
        a * dt,
        -b * dt,
        (da * ux - db * uy) * dt,
        b * dt,
        a * dt,
        (db * ux + da * uy) * dt,
        0.0,
        0.0,
        dt,
    )
}

/// ∂(new pose)/∂β for one step from heading `yaw` under the command `tw` with the
/// error `b` (the pose block's cross term in the augmented motion Jacobian).
pub fn bias_jacobian(
    yaw: f64,
    tw: &Twist,
    b: &[f64; BIAS_DIM],
    dt: f64,
) -> SMatrix<f64, 3, BIAS_DIM> {
    let jd = displacement_jacobian(&biased_twist(tw, b), dt);
    let (s, c) = yaw.sin_cos();
    let rot = Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0);
    // ∂twist'/∂β.
    let mut jt = SMatrix::<f64, 3, BIAS_DIM>::zeros();
    jt[(0, 0)] = tw.vx;
    jt[(1, 1)] = tw.vy;
    jt[(2, 2)] = tw.wz;
    jt[(2, 3)] = tw.vx;
    jt[(2, 4)] = tw.vy;
    jt[(0, 5)] = -tw.vy;
    jt[(1, 5)] = tw.vx;
    jt[(0, 6)] = tw.vy;
    jt[(1, 6)] = tw.vx;
    rot * jd * jt
}

/// Result of one motion step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotionStep {
    /// The new robot pose in `map` (yaw wrapped).
    pub pose: Pose2,
    /// Jacobian of the new pose with respect to the old one.
    pub f: Matrix3<f64>,
    /// Process noise covariance added over the step, in `map`.
    pub q: Matrix3<f64>,
}

/// One exact motion step from `pose` under the constant twist `tw` for `dt` seconds.
/// The noise is white in the body-frame displacement: its variance grows with the
/// distance driven and the angle turned in the step (so splitting a step in two adds
/// the same noise), plus the standstill floor.
pub fn step(pose: &Pose2, tw: &Twist, dt: f64, noise: &ProcessNoise) -> MotionStep {
    let d = displacement(tw, dt);
    let (s, c) = pose.yaw.sin_cos();
    let new = Pose2::new(
        pose.x + c * d.x - s * d.y,
        pose.y + s * d.x + c * d.y,
        pose.yaw + d.yaw,
    );
    let f = compose_jacobian(pose.yaw, &d);
    let q = process_noise(pose.yaw, tw, dt, noise);
    MotionStep { pose: new, f, q }
}

/// ∂(a ⊕ d)/∂a for a pose `a` with heading `yaw` composed with the relative pose `d`
/// (the motion model's F, and the Jacobian of a tag placed from a measurement).
pub fn compose_jacobian(yaw: f64, d: &Pose2) -> Matrix3<f64> {
    let (s, c) = yaw.sin_cos();
    Matrix3::new(
        1.0,
        0.0,
        -s * d.x - c * d.y,
        0.0,
        1.0,
        c * d.x - s * d.y,
        0.0,
        0.0,
        1.0,
    )
}

/// Variances of the body-frame displacement (x, y, yaw) over one step: linear in
/// the distance driven, the angle turned and the elapsed time.
pub fn body_variances(tw: &Twist, dt: f64, noise: &ProcessNoise) -> [f64; 3] {
    let dist = tw.vx.hypot(tw.vy) * dt;
    let turn = (tw.wz * dt).abs();
    let lin =
        noise.lin_per_m * dist + noise.side_per_m * (tw.vy * dt).abs() + noise.lin_per_rad * turn;
    [
        lin + noise.floor[0] * dt,
        lin + noise.floor[1] * dt,
        noise.yaw_per_m * dist + noise.yaw_per_rad * turn + noise.floor[2] * dt,
    ]
}

/// The process noise of one step in `map`: the body-frame displacement variances
/// rotated by the heading at the start of the step.
pub fn process_noise(yaw: f64, tw: &Twist, dt: f64, noise: &ProcessNoise) -> Matrix3<f64> {
    turned_covariance(yaw, body_variances(tw, dt, noise))
}

/// The covariance in `map` of variances `[x, y, yaw]` along the axes of a frame at
/// heading `yaw`: R diag(x, y) Rᵀ for the position block, the yaw uncorrelated (the
/// process noise of a step in the body frame, a tag's survey in its own frame).
pub fn turned_covariance(yaw: f64, [vx, vy, vyaw]: [f64; 3]) -> Matrix3<f64> {
    let (s, c) = yaw.sin_cos();
    let xx = c * c * vx + s * s * vy;
    let yy = s * s * vx + c * c * vy;
    let xy = c * s * (vx - vy);
    Matrix3::new(xx, xy, 0.0, xy, yy, 0.0, 0.0, 0.0, vyaw)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimation::EkfParams;

    /// Fine Euler integration error bound for the comparison, m.
    const EULER_TOL: f64 = 1e-6;

    #[test]
    fn exponential_matches_fine_integration() {
        for tw in [
            Twist::new(0.3, 0.0, 0.0),
            Twist::new(0.2, -0.1, 0.8),
            Twist::new(0.0, 0.25, -1.5),
            Twist::new(0.1, 0.1, 1e-9),
        ] {
            let dt = 0.7;
            let d = displacement(&tw, dt);
            let steps = 200_000;
            let h = dt / steps as f64;
            let mut p = Pose2::identity();
            for _ in 0..steps {
                // Midpoint rule: second order.
                let th = p.yaw + 0.5 * tw.wz * h;
                let (s, c) = th.sin_cos();
                p = Pose2 {
                    x: p.x + (c * tw.vx - s * tw.vy) * h,
                    y: p.y + (s * tw.vx + c * tw.vy) * h,
                    yaw: p.yaw + tw.wz * h,
                };
            }
            assert!((p.x - d.x).abs() < EULER_TOL, "{tw:?}: {p:?} vs {d:?}");
            assert!((p.y - d.y).abs() < EULER_TOL, "{tw:?}: {p:?} vs {d:?}");
            assert!((p.yaw - d.yaw).abs() < EULER_TOL);
        }
    }

    #[test]
    fn series_and_closed_form_agree_at_the_switch() {
        let tw = Twist::new(0.4, -0.2, 1.0);
        let a = displacement(&tw, SMALL_ANGLE * 0.999);
        let b = displacement(&tw, SMALL_ANGLE * 1.001);
        assert!((a.x / (SMALL_ANGLE * 0.999) - b.x / (SMALL_ANGLE * 1.001)).abs() < 1e-9);
        assert!((a.y / (SMALL_ANGLE * 0.999) - b.y / (SMALL_ANGLE * 1.001)).abs() < 1e-9);
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let noise = EkfParams::default().noise;
        let pose = Pose2::new(0.4, -1.2, 2.0);
        let tw = Twist::new(0.3, 0.1, -0.9);
        let st = step(&pose, &tw, 0.3, &noise);
        let eps = 1e-6;
        for k in 0..3 {
            let mut v = pose.to_vector();
            v[k] += eps;
            let hi = step(&Pose2::from_vector(&v), &tw, 0.3, &noise).pose;
            v[k] -= 2.0 * eps;
            let lo = step(&Pose2::from_vector(&v), &tw, 0.3, &noise).pose;
            let col = (hi.to_vector() - lo.to_vector()) / (2.0 * eps);
            for r in 0..3 {
                assert!((col[r] - st.f[(r, k)]).abs() < 1e-6, "F[{r},{k}]");
            }
        }
    }

    #[test]
    fn bias_jacobian_matches_finite_differences() {
        let noise = EkfParams::default().noise;
        let pose = Pose2::new(0.4, -1.2, 2.0);
        let b = [0.03, -0.02, 0.05, 0.08, -0.04, 0.02, -0.06];
        for (tw, dt) in [
            (Twist::new(0.3, 0.1, -0.9), 0.3),
            (Twist::new(0.2, -0.1, 1e-9), 0.05),
            (Twist::new(0.0, 0.0, 0.8), 0.5),
        ] {
            let jb = bias_jacobian(pose.yaw, &tw, &b, dt);
            let eps = 1e-6;
            for k in 0..BIAS_DIM {
                let (mut hi, mut lo) = (b, b);
                hi[k] += eps;
                lo[k] -= eps;
                let ph = step(&pose, &biased_twist(&tw, &hi), dt, &noise).pose;
                let pl = step(&pose, &biased_twist(&tw, &lo), dt, &noise).pose;
                let col = (ph.to_vector() - pl.to_vector()) / (2.0 * eps);
                for r in 0..3 {
                    assert!((col[r] - jb[(r, k)]).abs() < 1e-7, "{tw:?} J[{r},{k}]");
                }
            }
        }
        // A stopped robot stays stopped whatever the error.
        assert_eq!(biased_twist(&Twist::default(), &b), Twist::default());
    }

    #[test]
    fn noise_grows_with_motion_and_splits_additively() {
        let noise = EkfParams::default().noise;
        let still = process_noise(0.3, &Twist::default(), 0.1, &noise);
        let moving = process_noise(0.3, &Twist::new(0.3, 0.0, 0.0), 0.1, &noise);
        let turning = process_noise(0.3, &Twist::new(0.0, 0.0, 1.0), 0.1, &noise);
        assert!(moving[(0, 0)] > still[(0, 0)] && turning[(2, 2)] > still[(2, 2)]);
        let whole = process_noise(0.3, &Twist::new(0.3, 0.1, 0.5), 0.2, &noise);
        let half = process_noise(0.3, &Twist::new(0.3, 0.1, 0.5), 0.1, &noise);
        assert!((whole - half * 2.0).norm() < 1e-15);
        assert!(whole.symmetric_eigenvalues().iter().all(|e| *e > 0.0));
    }

    #[test]
    fn sideways_travel_adds_its_own_variance() {
        let base = EkfParams::default().noise;
        let side = ProcessNoise {
            side_per_m: 0.003,
            ..base
        };
        let dt = 0.5;
        let q = |tw: Twist, n: &ProcessNoise| body_variances(&tw, dt, n);
        // Forward: the key changes nothing.
        assert_eq!(
            q(Twist::new(0.2, 0.0, 0.3), &side),
            q(Twist::new(0.2, 0.0, 0.3), &base)
        );
        // Sideways or diagonally: its variance per metre of the body-y travel, on both
        // position axes; the yaw's is unchanged.
        for tw in [Twist::new(0.0, -0.2, 0.0), Twist::new(0.15, 0.15, 0.1)] {
            let (a, b) = (q(tw, &side), q(tw, &base));
            let extra = 0.003 * (tw.vy * dt).abs();
            assert!((a[0] - b[0] - extra).abs() < 1e-15 && (a[1] - b[1] - extra).abs() < 1e-15);
            assert_eq!(a[2], b[2]);
        }
    }
}
