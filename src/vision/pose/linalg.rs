//! The small linear algebra of the pose solver on plain arrays: the relative rotation
//! of two rotation matrices, Rodrigues' formula, and the packed 6x6 `L D Lᵀ` solve.

use nalgebra::{Matrix3, Matrix6, Vector3, Vector6};

/// The rotation taking `a` to `b` (`b aᵀ`) as a rotation vector and its angle, from
/// the matrices (no quaternions): the skew part of `b aᵀ` is `sin θ` times the axis and
/// its trace `1 + 2 cos θ`, so `θ = atan2(|skew|, cos θ)`, accurate at every angle
/// (an `acos` of the trace loses half the digits near 0, where the merge test looks).
#[inline]
pub(super) fn rotation_between(a: &Matrix3<f64>, b: &Matrix3<f64>) -> Turn {
    let m = b * a.transpose();
    let s = 0.5
        * Vector3::new(
            m[(2, 1)] - m[(1, 2)],
            m[(0, 2)] - m[(2, 0)],
            m[(1, 0)] - m[(0, 1)],
        );
    let c = 0.5 * (m.trace() - 1.0);
    let sn = s.norm();
    let angle = sn.atan2(c);
    // A half turn has no skew part to give the axis; it is no merge candidate either
    // way (its corner shift is pixels), so any axis of length pi will do.
    let vector = if sn > f64::MIN_POSITIVE {
        s * (angle / sn)
    } else if c >= 0.0 {
        Vector3::zeros()
    } else {
        Vector3::new(angle, 0.0, 0.0)
    };
    Turn { vector, angle }
}

/// A relative rotation ([`rotation_between`]).
pub(super) struct Turn {
    /// Rotation vector (axis times angle), rad.
    pub(super) vector: Vector3<f64>,
    /// Its angle in [0, pi], rad.
    pub(super) angle: f64,
}

/// The rotation `exp([w]x)` of rotation vector `w` (Rodrigues:
/// `R = cos θ I + (sin θ / θ) [w]x + ((1 - cos θ) / θ²) w wᵀ`). Below
/// [`SERIES_ANGLE`] the two coefficients come from their Taylor series (exact to
/// rounding there, with no `sin_cos` and no cancellation in `1 - cos θ`): the polish
/// steps are almost all that small.
#[inline]
pub(super) fn exp_rotation(w: &Vector3<f64>) -> Matrix3<f64> {
    let t2 = w.norm_squared();
    let (a, b) = if t2 < SERIES_ANGLE * SERIES_ANGLE {
        (
            1.0 - t2 / 6.0 * (1.0 - t2 / 20.0 * (1.0 - t2 / 42.0)),
            0.5 * (1.0 - t2 / 12.0 * (1.0 - t2 / 30.0 * (1.0 - t2 / 56.0))),
        )
    } else {
        let t = t2.sqrt();
        let (sin, cos) = t.sin_cos();
        (sin / t, (1.0 - cos) / t2)
    };
    let c = 1.0 - b * t2;
    let (x, y, z) = (w.x, w.y, w.z);
    Matrix3::new(
        c + b * x * x,
        b * x * y - a * z,
        b * x * z + a * y,
        b * x * y + a * z,
        c + b * y * y,
        b * y * z - a * x,
        b * x * z - a * y,
        b * y * z + a * x,
        c + b * z * z,
    )
}

/// Largest angle, rad, whose Rodrigues coefficients [`exp_rotation`] takes from their
/// series (to the θ⁶ term): the first term left out is under 2e-18 below it.
const SERIES_ANGLE: f64 = 0.03;

/// The full symmetric matrix whose lower triangle `m` holds (the polish accumulates
/// only that half).
#[inline]
pub(super) fn symmetric_from_lower(m: &Packed6) -> Matrix6<f64> {
    Matrix6::from_fn(|i, k| m[tri(i.max(k), i.min(k))])
}

/// The lower triangle of `m`, packed.
#[inline]
pub(super) fn pack_lower(m: &Matrix6<f64>) -> Packed6 {
    let mut p = [0.0; 21];
    for i in 0..6 {
        for k in 0..=i {
            p[tri(i, k)] = m[(i, k)];
        }
    }
    p
}

/// The lower triangle of a symmetric 6x6 matrix, row by row: entry `(i, k)`, `i >= k`,
/// at [`tri`]`(i, k)`.
pub(super) type Packed6 = [f64; 21];

/// Where entry `(i, k)`, `i >= k`, of a [`Packed6`] lives.
#[inline]
pub(super) const fn tri(i: usize, k: usize) -> usize {
    i * (i + 1) / 2 + k
}

/// The `L D Lᵀ` factorization (`L` unit lower triangular, `D` diagonal) of a symmetric
/// positive-definite 6x6 matrix, on plain arrays. The polish factors one per step: at
/// this size nalgebra's generic Cholesky and triangular solves were much slower (perf
/// of the `pose_per_tag/stage_path` bench), and a Cholesky's six square roots sit on
/// the critical path of the elimination, which `L D Lᵀ` does without.
pub(super) struct Ldl6 {
    /// `L` strictly below the diagonal, packed row by row (entry `(i, k)`, `i > k`, at
    /// [`sub`]`(i, k)`; the unit diagonal is implied). Small enough to initialize in
    /// registers: a 6x6 array here cost a `memset` call per factorization.
    l: [f64; 15],
    /// `1 / D[i]`.
    inv_d: [f64; 6],
}

/// Where entry `(i, k)`, `i > k`, of a strictly lower 6x6 triangle lives in [`Ldl6`].
const fn sub(i: usize, k: usize) -> usize {
    i * (i - 1) / 2 + k
}

impl Ldl6 {
    /// Factor `a`. `None` unless positive definite (a non-positive or NaN pivot).
    pub(super) fn new(a: &Packed6) -> Option<Ldl6> {
        let mut l = [0.0f64; 15];
        // `w(i, k) = L(i, k) D(k)`, so each inner product takes one product per term.
        let mut w = [0.0f64; 15];
        let mut inv_d = [0.0f64; 6];
        for j in 0..6 {
            let mut d = a[tri(j, j)];
            for k in 0..j {
                d -= l[sub(j, k)] * w[sub(j, k)];
            }
            if d.is_nan() || d <= 0.0 {
                return None;
            }
            let inv = 1.0 / d;
            inv_d[j] = inv;
            for i in j + 1..6 {
                let mut v = a[tri(i, j)];
                for k in 0..j {
                    v -= l[sub(i, k)] * w[sub(j, k)];
                }
                w[sub(i, j)] = v;
                l[sub(i, j)] = v * inv;
            }
        }
        Some(Ldl6 { l, inv_d })
    }

    /// `A⁻¹ b`: forward substitution with `L`, scaling by `D⁻¹`, back substitution
    /// with `Lᵀ`.
    #[inline]
    pub(super) fn solve(&self, b: &Vector6<f64>) -> Vector6<f64> {
        let l = &self.l;
        let mut y = [0.0f64; 6];
        for i in 0..6 {
            let mut v = b[i];
            for k in 0..i {
                v -= l[sub(i, k)] * y[k];
            }
            y[i] = v;
        }
        for i in (0..6).rev() {
            let mut v = y[i] * self.inv_d[i];
            for k in i + 1..6 {
                v -= l[sub(k, i)] * y[k];
            }
            y[i] = v;
        }
        Vector6::from(y)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vision::pose::tests::oblique_pose;
    use nalgebra::{Rotation3, SMatrix, UnitQuaternion};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    #[test]
    fn ldl6_matches_nalgebra_and_refuses_what_is_not_positive_definite() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let n = Normal::new(0.0, 1.0).unwrap();
        for _ in 0..200 {
            let m = SMatrix::<f64, 8, 6>::from_fn(|_, _| n.sample(&mut rng));
            let a = m.transpose() * m;
            let b = Vector6::from_fn(|_, _| n.sample(&mut rng));
            let ours = Ldl6::new(&pack_lower(&a)).unwrap().solve(&b);
            let theirs = a.cholesky().unwrap().solve(&b);
            assert!((ours - theirs).norm() <= 1e-9 * (1.0 + theirs.norm()));
            // Packing keeps the lower triangle, and unpacking restores the matrix.
            assert_eq!(pack_lower(&a.lower_triangle()), pack_lower(&a));
            assert_eq!(symmetric_from_lower(&pack_lower(&a)), a);
        }
        let mut singular = Matrix6::identity();
        singular[(3, 3)] = 0.0;
        assert!(Ldl6::new(&pack_lower(&singular)).is_none());
        assert!(Ldl6::new(&pack_lower(&-Matrix6::identity())).is_none());
        let mut nan = Matrix6::identity();
        nan[(2, 2)] = f64::NAN;
        assert!(Ldl6::new(&pack_lower(&nan)).is_none());
    }

    #[test]
    fn rotation_between_agrees_with_nalgebra_at_every_angle() {
        let base = oblique_pose().rotation.to_rotation_matrix().into_inner();
        let axis = Vector3::new(0.3, -0.8, 0.52).normalize();
        for angle in [
            0.0, 1e-9, 0.5e-3, 0.99e-3, 1.01e-3, 2e-3, 0.1, 1.0, 3.0, 3.1,
        ] {
            let turn = UnitQuaternion::from_scaled_axis(axis * angle);
            let other = turn.to_rotation_matrix().into_inner() * base;
            let got = rotation_between(&base, &other);
            assert!((got.angle - angle).abs() < 1e-12, "{angle}: {}", got.angle);
            assert!(
                (got.vector - axis * angle).norm() < 1e-9,
                "{angle}: {}",
                got.vector
            );
        }
        // A half turn: the angle is right, whatever the axis.
        let half = UnitQuaternion::from_scaled_axis(axis * std::f64::consts::PI);
        let other = half.to_rotation_matrix().into_inner() * base;
        let got = rotation_between(&base, &other);
        assert!((got.angle - std::f64::consts::PI).abs() < 1e-7);
        assert!((got.vector.norm() - std::f64::consts::PI).abs() < 1e-7);
    }

    #[test]
    fn exp_rotation_matches_nalgebra_on_both_sides_of_the_series() {
        let axis = Vector3::new(-0.2, 0.7, 0.4).normalize();
        for angle in [0.0, 1e-12, 1e-6, 0.01, 0.0299, 0.0301, 0.3, 2.0, 3.1] {
            let w = axis * angle;
            let ours = exp_rotation(&w);
            let theirs = *Rotation3::new(w).matrix();
            assert!(
                (ours - theirs).norm() < 1e-15,
                "{angle}: {}",
                (ours - theirs).norm()
            );
        }
    }
}
