//! The Gauss-Newton polish of an IPPE solution on the corner reprojection error: the
//! fused normal equations of the corner fit and the Jacobian of the lens distortion.

use super::linalg::{exp_rotation, tri, Ldl6, Packed6};
use crate::vision::camera::{self, CameraModel};
use nalgebra::{
    Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector2, Vector3, Vector6,
};

/// Default cap on the Gauss-Newton polish iterations (`[vision] polish_iterations`):
/// headroom over what the slowest alternative of the benchmark scene needs to reach
/// [`POLISH_SHIFT_TOLERANCE`] (see the module comment for why the polish stays on).
pub const DEFAULT_POLISH_ITERATIONS: u32 = 6;

/// Most polish iterations accepted: from IPPE it converges in a few, more is waste.
pub const MAX_POLISH_ITERATIONS: u32 = 20;

/// The polish stops where its next Gauss-Newton step would move the corners by less
/// than this, px RMS (the step is not taken). What is left is at most the step over
/// one minus the convergence rate: from IPPE's best solution the polish converges
/// fast, so about this tolerance, under 1/15 of the 0.3 px corner noise: the pose left
/// is under 1/15 of its own standard deviation in every direction (the test is in
/// pixels, so a poorly constrained direction is judged by how little the corners
/// constrain it). Along the flat valley of a flipped alternative it converges slowly
/// and leaves somewhat more in its error, which only feeds the ambiguity ratio.
pub(super) const POLISH_SHIFT_TOLERANCE: f64 = 0.02;

/// One pose hypothesis during the polish: the rotation as a matrix (no quaternion
/// round trips per step), the translation, and the normal equations at that pose.
#[derive(Clone, Copy)]
pub(super) struct Solution {
    /// Camera-from-tag rotation.
    pub(super) rot: Matrix3<f64>,
    /// Tag centre in the camera frame, m.
    pub(super) trans: Vector3<f64>,
    /// Corner fit at (`rot`, `trans`).
    pub(super) ne: NormalEquations,
}

impl Solution {
    /// A slot not yet filled (NaN pose, zero system).
    pub(super) const UNSET: Solution = Solution {
        rot: Matrix3::new(
            f64::NAN,
            f64::NAN,
            f64::NAN,
            f64::NAN,
            f64::NAN,
            f64::NAN,
            f64::NAN,
            f64::NAN,
            f64::NAN,
        ),
        trans: Vector3::new(f64::NAN, f64::NAN, f64::NAN),
        ne: NormalEquations {
            jtj: [0.0; 21],
            jtr: [0.0; 6],
            sq: f64::NAN,
        },
    };

    /// The pose as an isometry.
    pub(super) fn isometry(&self) -> Isometry3<f64> {
        let rotation =
            UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(self.rot));
        Isometry3::from_parts(Translation3::from(self.trans), rotation)
    }
}

/// Gauss-Newton on the corner reprojection error from `sol`, in place, at most
/// `iterations` steps; `sol` is left as it was when no step improves the fit. Each
/// candidate is evaluated once ([`normal_equations`]: residuals, JᵀJ and Jᵀr in one
/// pass over the corners), so a step costs one 6x6 factorization, one Rodrigues and
/// one pass. It stops where the next step would move the corners by less than
/// [`POLISH_SHIFT_TOLERANCE`] (that step is not taken: its pass would only confirm it).
pub(super) fn refine(
    cam: &CameraModel,
    lens: Option<&[f64; 5]>,
    sol: &mut Solution,
    ideal: &[Vector2<f64>; 4],
    half: f64,
    iterations: u32,
) {
    let mut next = sol.ne;
    for _ in 0..iterations {
        let Some(ldl) = Ldl6::new(&sol.ne.jtj) else {
            break;
        };
        let step = -ldl.solve(&Vector6::from(sol.ne.jtr));
        if corner_shift(&step, &sol.ne) < POLISH_SHIFT_TOLERANCE {
            break;
        }
        let rot = exp_rotation(&Vector3::new(step[3], step[4], step[5])) * sol.rot;
        let trans = sol.trans + Vector3::new(step[0], step[1], step[2]);
        if !normal_equations(cam, lens, &rot, &trans, half, ideal, &mut next) {
            break;
        }
        if next.rms().is_nan() || next.rms() > sol.ne.rms() {
            break;
        }
        sol.rot = rot;
        sol.trans = trans;
        std::mem::swap(&mut sol.ne, &mut next);
    }
}

/// RMS corner displacement, px, that the Gauss-Newton `step` computed from `ne`
/// predicts: `sqrt(sᵀ JᵀJ s / 4)`, and `JᵀJ s = -Jᵀr` for that step.
fn corner_shift(step: &Vector6<f64>, ne: &NormalEquations) -> f64 {
    let dot: f64 = step.iter().zip(&ne.jtr).map(|(s, g)| s * g).sum();
    (-dot / 4.0).max(0.0).sqrt()
}

/// Signs of the tag corners' (x, y) in units of half the edge, in [`tag_corners`] order.
const CORNER_SIGNS: [(f64, f64); 4] = [(-1.0, 1.0), (1.0, 1.0), (1.0, -1.0), (-1.0, -1.0)];

/// The Gauss-Newton system of the corner fit at one pose.
#[derive(Clone, Copy)]
pub(super) struct NormalEquations {
    /// JᵀJ (6x6) with J the 8x6 corner Jacobian of [`corner_jacobian`], packed (the
    /// lower triangle is all the factorization reads).
    pub(super) jtj: Packed6,
    /// Jᵀr with r the residuals `projected - observed`, px.
    jtr: [f64; 6],
    /// |r|², px².
    sq: f64,
}

impl NormalEquations {
    /// RMS corner distance, px.
    #[inline]
    pub(super) fn rms(&self) -> f64 {
        (self.sq / 4.0).sqrt()
    }
}

/// OpenCV's distortion `k = [k1, k2, p1, p2, k3]` of the normalized point `(x, y)`
/// (as [`CameraModel::distort_normalized`]) with its 2x2 Jacobian `d[row][col]`
/// (rows: distorted x, y; columns: x, y). `None` beyond
/// [`MAX_NORMALIZED_R2`](camera::MAX_NORMALIZED_R2), where the polynomial folds
/// back on itself.
fn distort_with_jacobian(k: &[f64; 5], x: f64, y: f64) -> Option<(f64, f64, [[f64; 2]; 2])> {
    let [k1, k2, p1, p2, k3] = *k;
    let r2 = x * x + y * y;
    if r2.is_nan() || r2 > camera::MAX_NORMALIZED_R2 {
        return None;
    }
    let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
    // d(radial)/d(r2), and d(r2) = 2 x dx + 2 y dy.
    let dr = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2);
    let xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
    let yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
    let d = [
        [
            radial + 2.0 * x * x * dr + 2.0 * p1 * y + 6.0 * p2 * x,
            2.0 * x * y * dr + 2.0 * p1 * x + 2.0 * p2 * y,
        ],
        [
            2.0 * x * y * dr + 2.0 * p1 * x + 2.0 * p2 * y,
            radial + 2.0 * y * y * dr + 6.0 * p1 * y + 2.0 * p2 * x,
        ],
    ];
    Some((xd, yd, d))
}

/// [`NormalEquations`] at rotation `rot`, translation `trans` for a tag of half-edge
/// `half`, written into `out`, from the same closed-form rows as [`corner_model`];
/// `false` (and `out` unspecified) if a corner is behind the camera. The Jacobian is
/// built column by column (eight rows each), so every entry of JᵀJ and Jᵀr is a dot
/// product of two 8-vectors, which the compiler turns into packed SIMD; accumulating
/// row by row into 28 sums instead spilled them to memory.
pub(super) fn normal_equations(
    cam: &CameraModel,
    lens: Option<&[f64; 5]>,
    rot: &Matrix3<f64>,
    trans: &Vector3<f64>,
    half: f64,
    ideal: &[Vector2<f64>; 4],
    out: &mut NormalEquations,
) -> bool {
    let (ex, ey) = (rot.column(0) * half, rot.column(1) * half);
    // One corner's two Jacobian rows (translation, rotation) and residuals; `None`
    // behind the camera (or, through a lens, beyond the distortion model's range).
    let corner =
        |(sx, sy): (f64, f64), obs: &Vector2<f64>| -> Option<([f64; 6], [f64; 6], f64, f64)> {
            let a = ex * sx + ey * sy;
            let p = a + trans;
            if p.z.is_nan() || p.z < camera::MIN_DEPTH {
                return None;
            }
            let iz = 1.0 / p.z;
            let (xn, yn) = (p.x * iz, p.y * iz);
            // The distorted normalized point and its 2x2 Jacobian `d` in the normalized
            // point (the identity without a lens).
            let (xd, yd, d) = match lens {
                None => (xn, yn, [[1.0, 0.0], [0.0, 1.0]]),
                Some(k) => distort_with_jacobian(k, xn, yn)?,
            };
            // d(u)/dP = fx/z (d00, d01, -(d00 xn + d01 yn)), likewise v with fy and d's
            // second row (the pinhole derivative through the lens); the rotation part of a
            // row is a x d(.)/dP.
            let du = Vector3::new(d[0][0], d[0][1], -(d[0][0] * xn + d[0][1] * yn)) * (cam.fx * iz);
            let dv = Vector3::new(d[1][0], d[1][1], -(d[1][0] * xn + d[1][1] * yn)) * (cam.fy * iz);
            let (cu, cv) = (a.cross(&du), a.cross(&dv));
            Some((
                [du.x, du.y, du.z, cu.x, cu.y, cu.z],
                [dv.x, dv.y, dv.z, cv.x, cv.y, cv.z],
                cam.fx * xd + cam.cx - obs.x,
                cam.fy * yd + cam.cy - obs.y,
            ))
        };
    let [s0, s1, s2, s3] = CORNER_SIGNS;
    let (Some(c0), Some(c1), Some(c2), Some(c3)) = (
        corner(s0, &ideal[0]),
        corner(s1, &ideal[1]),
        corner(s2, &ideal[2]),
        corner(s3, &ideal[3]),
    ) else {
        return false;
    };
    // `cols[c][2i]` is d(u_i)/d(param c), `cols[c][2i + 1]` d(v_i)/d(param c), built
    // whole (no zeroing pass).
    let cols: [[f64; 8]; 6] = std::array::from_fn(|c| {
        [
            c0.0[c], c0.1[c], c1.0[c], c1.1[c], c2.0[c], c2.1[c], c3.0[c], c3.1[c],
        ]
    });
    let res = [c0.2, c0.3, c1.2, c1.3, c2.2, c2.3, c3.2, c3.3];
    let dot = |a: &[f64; 8], b: &[f64; 8]| -> f64 {
        let mut s = [0.0f64; 2];
        for k in 0..4 {
            s[0] += a[2 * k] * b[2 * k];
            s[1] += a[2 * k + 1] * b[2 * k + 1];
        }
        s[0] + s[1]
    };
    for i in 0..6 {
        for k in 0..=i {
            out.jtj[tri(i, k)] = dot(&cols[i], &cols[k]);
        }
        out.jtr[i] = dot(&cols[i], &res);
    }
    out.sq = dot(&res, &res);
    true
}

/// Jᵀd at rotation `rot`, translation `trans` for a tag of half-edge `half`, with J
/// the corner Jacobian of [`normal_equations`] and d the corners' pixel shift per unit
/// of radial distortion k1 (the lens' `x r²`, `y r²` of each normalized corner,
/// through fx and fy): the Gauss-Newton step `(JᵀJ)⁻¹ Jᵀd` is how far the fitted pose
/// moves when the true k1 is one unit above the one the fit undistorts with. `None`
/// where [`normal_equations`] has none.
pub(super) fn k1_gradient(
    cam: &CameraModel,
    lens: Option<&[f64; 5]>,
    rot: &Matrix3<f64>,
    trans: &Vector3<f64>,
    half: f64,
) -> Option<[f64; 6]> {
    let mut observed = [Vector2::zeros(); 4];
    for (o, (sx, sy)) in observed.iter_mut().zip(CORNER_SIGNS) {
        let p = rot.column(0) * (half * sx) + rot.column(1) * (half * sy) + trans;
        if p.z.is_nan() || p.z < camera::MIN_DEPTH {
            return None;
        }
        let (xn, yn) = (p.x / p.z, p.y / p.z);
        let (xd, yd) = match lens {
            None => (xn, yn),
            Some(k) => {
                let (xd, yd, _) = distort_with_jacobian(k, xn, yn)?;
                (xd, yd)
            }
        };
        let r2 = xn * xn + yn * yn;
        // Observed = projected - d, so the residuals (projected - observed) are d.
        *o = Vector2::new(
            cam.fx * (xd - xn * r2) + cam.cx,
            cam.fy * (yd - yn * r2) + cam.cy,
        );
    }
    let mut ne = Solution::UNSET.ne;
    normal_equations(cam, lens, rot, trans, half, &observed, &mut ne).then_some(ne.jtr)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vision::pose::tests::camera_raw;

    #[test]
    fn the_lens_jacobian_matches_the_model_and_central_differences() {
        let mut raw = camera_raw();
        raw.distortion = vec![-0.3, 0.1, 0.002, -0.003, -0.02];
        let cam = CameraModel::new(&raw).unwrap();
        let k = cam.distortion;
        let h = 1e-7;
        for &(x, y) in &[(0.0, 0.0), (0.3, -0.2), (-0.5, 0.4), (0.7, 0.1)] {
            let (xd, yd, d) = distort_with_jacobian(&k, x, y).unwrap();
            let m = cam.distort_normalized(Vector2::new(x, y));
            assert!((xd - m.x).abs() < 1e-15 && (yd - m.y).abs() < 1e-15);
            for (col, (dx, dy)) in [(h, 0.0), (0.0, h)].into_iter().enumerate() {
                let p = cam.distort_normalized(Vector2::new(x + dx, y + dy));
                let q = cam.distort_normalized(Vector2::new(x - dx, y - dy));
                let num = (p - q) / (2.0 * h);
                assert!((num.x - d[0][col]).abs() < 1e-7, "({x}, {y}) col {col}");
                assert!((num.y - d[1][col]).abs() < 1e-7, "({x}, {y}) col {col}");
            }
        }
        // Beyond the model's range: no value.
        assert!(distort_with_jacobian(&k, 2.0, 1.0).is_none());
        assert!(distort_with_jacobian(&k, f64::NAN, 0.0).is_none());
    }
}
