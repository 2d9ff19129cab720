//! Tag geometry: the tag frame convention, its corners, the tag frame of a tag placed
//! in the world (floor pose + height), and the tag bitmap as an OpenCV `Mat`.
//!
//! # Tag frame (AprilTag / OpenCV `SOLVEPNP_IPPE_SQUARE` convention)
//! Origin at the tag centre; x to the right and y down as the tag is seen upright from
//! the front; z = x cross y points *into* the wall, away from a viewer. The outward
//! normal (the direction the tag faces, `TagPlacement::pose.yaw`) is therefore -z.
//! The detector reports the corners of the detection square (the black square of
//! tag36h11) in the order bottom-left, bottom-right, top-right, top-left, which are
//! [`tag_corners`] in the same order.

use super::apriltag::{self, FamilyInfo, TagFamily};
use super::error::VisionError;
use crate::geometry::Pose2;
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector2, Vector3};
use opencv::core::{Mat, CV_8UC1};
use opencv::prelude::*;

/// The detection square's corners in the tag frame for a square of edge `size` (m), in
/// the detector's order (bottom-left, bottom-right, top-right, top-left).
pub fn tag_corners(size: f64) -> [Vector3<f64>; 4] {
    let h = size / 2.0;
    [
        Vector3::new(-h, h, 0.0),
        Vector3::new(h, h, 0.0),
        Vector3::new(h, -h, 0.0),
        Vector3::new(-h, -h, 0.0),
    ]
}

/// The tag frame in the parent frame of a tag standing upright on a vertical wall at
/// floor pose `pose` (centre x, y and outward-normal yaw) with its centre `height` above
/// the floor.
pub fn tag_frame_from_floor(pose: &Pose2, height: f64) -> Isometry3<f64> {
    let (s, c) = pose.yaw.sin_cos();
    // Columns: tag x (viewer's right), tag y (down), tag z (into the wall).
    let x = Vector3::new(-s, c, 0.0);
    let y = Vector3::new(0.0, 0.0, -1.0);
    let z = Vector3::new(-c, -s, 0.0);
    let r = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]));
    Isometry3::from_parts(
        Translation3::new(pose.x, pose.y, height),
        UnitQuaternion::from_rotation_matrix(&r),
    )
}

/// The floor measurement of a tag frame given in a floor-aligned parent (`base_link`
/// or `map`): centre (x, y) and the yaw of the outward normal (-z) projected on the floor.
/// Also returns the centre height and the normal's tilt out of the horizontal (rad), so
/// callers can check the tag really is upright.
pub fn floor_from_tag_frame(t: &Isometry3<f64>) -> (Pose2, f64, f64) {
    let n = -(t.rotation * Vector3::z());
    let horiz = (n.x * n.x + n.y * n.y).sqrt();
    let yaw = n.y.atan2(n.x);
    let tilt = n.z.atan2(horiz);
    let p = t.translation.vector;
    (Pose2::new(p.x, p.y, yaw), p.z, tilt)
}

/// The homography mapping the four points `src` onto `dst` (`dst ~ H src`),
/// normalized so that `H[2][2] = 1`; `None` for a degenerate configuration.
pub fn homography_4pt(src: &[Vector2<f64>; 4], dst: &[Vector2<f64>; 4]) -> Option<Matrix3<f64>> {
    let mut a = nalgebra::SMatrix::<f64, 8, 8>::zeros();
    let mut b = nalgebra::SVector::<f64, 8>::zeros();
    for (i, (s, d)) in src.iter().zip(dst.iter()).enumerate() {
        let (x, y, u, v) = (s.x, s.y, d.x, d.y);
        let r = 2 * i;
        a.row_mut(r)
            .copy_from_slice(&[x, y, 1.0, 0.0, 0.0, 0.0, -u * x, -u * y]);
        a.row_mut(r + 1)
            .copy_from_slice(&[0.0, 0.0, 0.0, x, y, 1.0, -v * x, -v * y]);
        b[r] = u;
        b[r + 1] = v;
    }
    let h = a.lu().solve(&b)?;
    let m = Matrix3::new(h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], 1.0);
    m.iter().all(|v| v.is_finite()).then_some(m)
}

/// A tag bitmap ready to be warped into a frame.
#[derive(Debug, Clone)]
pub struct TagBitmap {
    /// The family's layout (cells across the bitmap and across the detection square).
    pub info: FamilyInfo,
    /// `total_width` x `total_width` CV_8UC1, one pixel per cell, white border included.
    pub image: Mat,
}

impl TagBitmap {
    /// Draw tag `id` of `family` with `apriltag_to_image`.
    pub fn new(family: TagFamily, id: u32) -> Result<TagBitmap, VisionError> {
        let (info, px) = apriltag::tag_bitmap(family, id)?;
        let image = gray_mat_from_pixels(info.total_width, info.total_width, &px)?;
        Ok(TagBitmap { info, image })
    }

    /// Where the bitmap's outer corners lie in the tag frame for a detection square of
    /// edge `size`, in the order of the bitmap pixel corners (0,0), (w,0), (w,w), (0,w)
    /// (top-left, top-right, bottom-right, bottom-left of the image as drawn). The white
    /// border extends beyond the detection square by
    /// `(total_width - width_at_border) / 2` cells.
    pub fn outer_corners(&self, size: f64) -> [Vector3<f64>; 4] {
        let h =
            size / 2.0 * f64::from(self.info.total_width) / f64::from(self.info.width_at_border);
        [
            Vector3::new(-h, -h, 0.0),
            Vector3::new(h, -h, 0.0),
            Vector3::new(h, h, 0.0),
            Vector3::new(-h, h, 0.0),
        ]
    }

    /// The bitmap's pixel-edge coordinates of those outer corners: (0,0), (w,0), (w,w), (0,w).
    /// With OpenCV's pixel-centre convention, the bitmap spans [-0.5, w - 0.5]; the
    /// coordinates returned here already include that half-pixel shift.
    pub fn outer_corner_pixels(&self) -> [Vector2<f64>; 4] {
        let w = f64::from(self.info.total_width) - 0.5;
        [
            Vector2::new(-0.5, -0.5),
            Vector2::new(w, -0.5),
            Vector2::new(w, w),
            Vector2::new(-0.5, w),
        ]
    }
}

/// A CV_8UC1 `Mat` copied from tightly packed rows.
pub fn gray_mat_from_pixels(width: i32, height: i32, px: &[u8]) -> Result<Mat, VisionError> {
    if width <= 0 || height <= 0 || px.len() != (width as usize) * (height as usize) {
        return Err(VisionError::BadImage(format!(
            "{width}x{height} image from {} bytes",
            px.len()
        )));
    }
    let view = Mat::new_rows_cols_with_data(height, width, px)?;
    let mut m = Mat::default();
    view.copy_to(&mut m)?;
    debug_assert_eq!(m.typ(), CV_8UC1);
    Ok(m)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tag_frame_normal_points_along_yaw() {
        for &yaw in &[0.0, 1.0, -2.5, std::f64::consts::PI] {
            let t = tag_frame_from_floor(&Pose2::new(1.0, 2.0, yaw), 0.12);
            let (p, h, tilt) = floor_from_tag_frame(&t);
            assert!((p.x - 1.0).abs() < 1e-12 && (p.y - 2.0).abs() < 1e-12);
            assert!(crate::geometry::wrap_angle(p.yaw - yaw).abs() < 1e-12);
            assert!((h - 0.12).abs() < 1e-12 && tilt.abs() < 1e-12);
            // Right-handed frame.
            assert!((t.rotation.to_rotation_matrix().matrix().determinant() - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn viewer_in_front_sees_x_to_the_right() {
        // Tag facing -x at x = 2; a viewer at the origin looking along +x has its right
        // along -y: the tag's x axis must point to -y.
        let t = tag_frame_from_floor(&Pose2::new(2.0, 0.0, std::f64::consts::PI), 0.1);
        let x = t.rotation * Vector3::x();
        assert!((x - Vector3::new(0.0, -1.0, 0.0)).norm() < 1e-12);
    }

    #[test]
    fn bitmap_is_a_10x10_mat() {
        let b = TagBitmap::new(TagFamily::Tag36h11, 3).unwrap();
        assert_eq!(
            (b.image.rows(), b.image.cols(), b.image.typ()),
            (10, 10, CV_8UC1)
        );
        assert_eq!(*b.image.at_2d::<u8>(0, 0).unwrap(), 255);
        assert_eq!(*b.image.at_2d::<u8>(1, 1).unwrap(), 0);
        let c = b.outer_corners(0.16);
        assert!((c[2].x - 0.1).abs() < 1e-12, "10/8 of the half size");
    }
}
