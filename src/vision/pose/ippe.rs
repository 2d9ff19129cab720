//! The OpenCV `solvePnPGeneric(SOLVEPNP_IPPE_SQUARE)` call of one tag and the copy of
//! its solutions out of OpenCV's vectors.

use super::{Pixels, PnpScratch, PoseEstimator};
use crate::vision::error::VisionError;
use nalgebra::Vector2;
use opencv::calib3d;
use opencv::core::Point2d;

/// OpenCV's IPPE solutions of one tag as it returned them (rotation vector and
/// translation of each, at most two), before any check: the input of
/// [`PoseEstimator::finish`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct IppeSolutions {
    /// How many of the arrays hold a solution.
    pub(super) count: usize,
    /// Rotation vectors (Rodrigues), camera from tag.
    pub(super) rvecs: [[f64; 3]; 2],
    /// Translations of the tag centre in the camera frame, m.
    pub(super) tvecs: [[f64; 3]; 2],
}

impl PoseEstimator {
    /// OpenCV `solvePnPGeneric(SOLVEPNP_IPPE_SQUARE)` alone on ideal corners (detector
    /// order) of a square of edge `size`, m, with reused buffers: its solutions as
    /// returned, before any check.
    pub(super) fn ippe_with(
        &self,
        scratch: &mut PnpScratch,
        corners: &[Vector2<f64>; 4],
        size: f64,
        pixels: Pixels,
    ) -> Result<IppeSolutions, VisionError> {
        scratch.set_object(size);
        for (o, p) in scratch.image.as_mut_slice().iter_mut().zip(corners) {
            *o = Point2d::new(p.x, p.y);
        }
        // Distorted corners are undistorted by OpenCV inside the call (it undistorts
        // its input in any case; with no distortion that pass is the identity).
        let dist = match pixels {
            Pixels::Ideal => &self.no_dist,
            Pixels::Distorted => &self.dist,
        };
        // Reprojection errors come from our own projection (the polish's normal
        // equations), so OpenCV is not asked for them: that saves it two projectPoints
        // calls.
        let n = calib3d::solve_pnp_generic(
            &scratch.object,
            &scratch.image,
            &self.k,
            dist,
            &mut scratch.rvecs,
            &mut scratch.tvecs,
            false,
            calib3d::SolvePnPMethod::SOLVEPNP_IPPE_SQUARE,
            &opencv::core::no_array(),
            &opencv::core::no_array(),
            &mut opencv::core::no_array(),
        )?;
        let mut out = IppeSolutions {
            count: 0,
            rvecs: [[f64::NAN; 3]; 2],
            tvecs: [[f64::NAN; 3]; 2],
        };
        let (rvecs, tvecs) = (scratch.rvecs.as_slice(), scratch.tvecs.as_slice());
        for (r, t) in rvecs.iter().zip(tvecs).take(n.max(0) as usize).take(2) {
            out.rvecs[out.count] = [r[0], r[1], r[2]];
            out.tvecs[out.count] = [t[0], t[1], t[2]];
            out.count += 1;
        }
        Ok(out)
    }
}
