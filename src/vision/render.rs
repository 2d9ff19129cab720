//! Synthetic camera frames: tags drawn from `apriltag_to_image` bitmaps into a frame
//! seen by a [`CameraModel`], with OpenCV `warpPerspective` (pinhole) and `remap`
//! (lens distortion). Used by the simulator's camera, the tests and the benches.
//!
//! Rendering happens in two steps so callers can draw more (floor, walls, obstacles)
//! between them: tags are warped onto an *ideal* (undistorted, pinhole) canvas slightly
//! larger than the image — barrel distortion pulls in content from outside the ideal
//! field of view — and [`Renderer::finish`] resamples that canvas through the distortion
//! model into the sensor image.

use super::camera::CameraModel;
use super::error::VisionError;
use super::tag::TagBitmap;
use nalgebra::{Isometry3, Matrix3, Point3, Vector2};
use opencv::core::{self as cv, Mat, Rect, Scalar, Size, CV_32FC1, CV_8UC1};
use opencv::imgproc;
use opencv::prelude::*;

/// Bitmap pixels per tag cell before warping: cells are upscaled with nearest-neighbour
/// (crisp edges) and then minified by the bilinear warp, which keeps edges within a
/// pixel of where the geometry puts them.
pub const CELL_PX: i32 = 16;

/// Largest canvas margin around the image, as a fraction of the image side: beyond it
/// the distortion polynomial is outside any real lens's calibrated range.
pub const MAX_MARGIN_FRACTION: f64 = 0.5;

/// One tag to draw.
#[derive(Debug, Clone, Copy)]
pub struct SceneTag<'a> {
    /// The tag's bitmap (family layout + cells).
    pub bitmap: &'a TagBitmap,
    /// Detection-square edge, m (the configured tag size).
    pub size: f64,
    /// The tag frame (see `tag`) in the camera optical frame.
    pub camera_from_tag: Isometry3<f64>,
}

/// Renders frames for one camera; holds the distortion resampling maps.
pub struct Renderer {
    /// The camera rendered from.
    camera: CameraModel,
    /// Ideal-pixel coordinates of the canvas's top-left pixel (integer, <= 0).
    origin: Vector2<f64>,
    /// Canvas size, px.
    canvas: Size,
    /// For each sensor pixel, where to sample the canvas (x and y, CV_32FC1); `None`
    /// for a distortion-free camera (the canvas is then the image itself).
    maps: Option<(Mat, Mat)>,
}

impl Renderer {
    /// A renderer for `camera`, precomputing the distortion maps.
    pub fn new(camera: &CameraModel) -> Result<Renderer, VisionError> {
        let (w, h) = (camera.width as i32, camera.height as i32);
        if camera.is_undistorted() {
            return Ok(Renderer {
                camera: camera.clone(),
                origin: Vector2::zeros(),
                canvas: Size::new(w, h),
                maps: None,
            });
        }
        // Ideal pixel of every sensor pixel.
        let mut ideal = Vec::with_capacity((w * h) as usize);
        let (mut lo, mut hi) = (Vector2::new(0.0f64, 0.0), Vector2::new(w as f64, h as f64));
        for v in 0..h {
            for u in 0..w {
                let p = camera.undistort_pixel(Vector2::new(f64::from(u), f64::from(v)));
                if p.x.is_finite() && p.y.is_finite() {
                    lo = lo.inf(&p);
                    hi = hi.sup(&p);
                }
                ideal.push(p);
            }
        }
        let mx = MAX_MARGIN_FRACTION * f64::from(w);
        let my = MAX_MARGIN_FRACTION * f64::from(h);
        let ox = lo.x.max(-mx).floor() - 1.0;
        let oy = lo.y.max(-my).floor() - 1.0;
        let cw = (hi.x.min(f64::from(w) + mx).ceil() + 2.0 - ox) as i32;
        let ch = (hi.y.min(f64::from(h) + my).ceil() + 2.0 - oy) as i32;
        let mut mapx = Mat::new_rows_cols_with_default(h, w, CV_32FC1, Scalar::all(-1.0))?;
        let mut mapy = Mat::new_rows_cols_with_default(h, w, CV_32FC1, Scalar::all(-1.0))?;
        {
            let xs = mapx.data_typed_mut::<f32>()?;
            for (x, p) in xs.iter_mut().zip(&ideal) {
                *x = (p.x - ox) as f32;
            }
        }
        {
            let ys = mapy.data_typed_mut::<f32>()?;
            for (y, p) in ys.iter_mut().zip(&ideal) {
                *y = (p.y - oy) as f32;
            }
        }
        Ok(Renderer {
            camera: camera.clone(),
            origin: Vector2::new(ox, oy),
            canvas: Size::new(cw, ch),
            maps: Some((mapx, mapy)),
        })
    }

    /// The camera this renderer draws for.
    pub fn camera(&self) -> &CameraModel {
        &self.camera
    }

    /// A uniform ideal canvas (CV_8UC1) to draw on.
    pub fn blank_canvas(&self, gray: u8) -> Result<Mat, VisionError> {
        Ok(Mat::new_size_with_default(
            self.canvas,
            CV_8UC1,
            Scalar::all(f64::from(gray)),
        )?)
    }

    /// Where a point of the optical frame lands on the ideal canvas, px; `None` behind
    /// the camera. For drawing scenery with OpenCV primitives.
    pub fn project_to_canvas(&self, p_cam: &nalgebra::Vector3<f64>) -> Option<Vector2<f64>> {
        self.camera.project_ideal(p_cam).map(|p| p - self.origin)
    }

    /// Warp one tag onto the ideal canvas. Returns `false` (and draws nothing) when any
    /// of its corners is behind the camera, the tag is seen from behind (a printed tag
    /// on a wall shows nothing from its back), or it lies entirely off the canvas.
    pub fn draw_tag(&self, canvas: &mut Mat, tag: &SceneTag<'_>) -> Result<bool, VisionError> {
        // Back-face: the tag's z (into the wall) must point away from the camera.
        let centre = tag.camera_from_tag.translation.vector;
        let into = tag.camera_from_tag.rotation * nalgebra::Vector3::z();
        if into.dot(&centre) <= 0.0 {
            return Ok(false);
        }
        let n = tag.bitmap.info.total_width * CELL_PX;
        let mut big = Mat::default();
        imgproc::resize(
            &tag.bitmap.image,
            &mut big,
            Size::new(n, n),
            0.0,
            0.0,
            imgproc::INTER_NEAREST,
        )?;
        let corners = tag
            .bitmap
            .outer_corners(tag.size)
            .map(|c| (tag.camera_from_tag * Point3::from(c)).coords);
        self.draw_plane(canvas, &big, &corners)
    }

    /// Warp the whole of `image` (8-bit gray) onto the ideal canvas as a flat picture
    /// whose corners — the image's top-left, top-right, bottom-right and bottom-left
    /// pixel edges — lie at `corners` in the optical frame. Returns `false` (nothing
    /// drawn) if a corner is behind the camera or the picture misses the canvas.
    pub fn draw_plane(
        &self,
        canvas: &mut Mat,
        image: &Mat,
        corners: &[nalgebra::Vector3<f64>; 4],
    ) -> Result<bool, VisionError> {
        let mut dst = [Vector2::zeros(); 4];
        for (d, c) in dst.iter_mut().zip(corners) {
            match self.project_to_canvas(c) {
                Some(q) => *d = q,
                None => return Ok(false),
            }
        }
        let (cw, ch) = (f64::from(canvas.cols()), f64::from(canvas.rows()));
        let lo = dst
            .iter()
            .fold(Vector2::repeat(f64::INFINITY), |a, p| a.inf(p));
        let hi = dst
            .iter()
            .fold(Vector2::repeat(f64::NEG_INFINITY), |a, p| a.sup(p));
        let x0 = lo.x.floor().max(0.0);
        let y0 = lo.y.floor().max(0.0);
        let x1 = (hi.x.ceil() + 1.0).min(cw);
        let y1 = (hi.y.ceil() + 1.0).min(ch);
        if x1 <= x0 || y1 <= y0 {
            return Ok(false);
        }
        let roi = Rect::new(x0 as i32, y0 as i32, (x1 - x0) as i32, (y1 - y0) as i32);
        let (w, h) = (f64::from(image.cols()) - 0.5, f64::from(image.rows()) - 0.5);
        let src = [
            Vector2::new(-0.5, -0.5),
            Vector2::new(w, -0.5),
            Vector2::new(w, h),
            Vector2::new(-0.5, h),
        ];
        let shifted = dst.map(|p| p - Vector2::new(x0, y0));
        let Some(hm) = super::tag::homography_4pt(&src, &shifted) else {
            return Ok(false);
        };
        let hm = mat3_to_mat(&hm)?;
        let mut sub = Mat::roi_mut(canvas, roi)?;
        imgproc::warp_perspective(
            image,
            &mut sub,
            &hm,
            Size::new(roi.width, roi.height),
            imgproc::INTER_LINEAR,
            cv::BORDER_TRANSPARENT,
            Scalar::all(0.0),
        )?;
        Ok(true)
    }

    /// Resample the ideal canvas through the lens distortion into the sensor image
    /// (`width` x `height`, CV_8UC1).
    pub fn finish(&self, canvas: &Mat) -> Result<Mat, VisionError> {
        match &self.maps {
            None => Ok(canvas.clone()),
            Some((mx, my)) => {
                let mut out = Mat::default();
                imgproc::remap(
                    canvas,
                    &mut out,
                    mx,
                    my,
                    imgproc::INTER_LINEAR,
                    cv::BORDER_REPLICATE,
                    Scalar::all(0.0),
                )?;
                Ok(out)
            }
        }
    }

    /// A whole frame: uniform `background`, the tags (farthest first, so nearer ones
    /// cover them), distortion applied.
    pub fn render(&self, background: u8, tags: &[SceneTag<'_>]) -> Result<Mat, VisionError> {
        let mut canvas = self.blank_canvas(background)?;
        let mut order: Vec<&SceneTag<'_>> = tags.iter().collect();
        order.sort_by(|a, b| {
            let da = a.camera_from_tag.translation.vector.norm();
            let db = b.camera_from_tag.translation.vector.norm();
            db.total_cmp(&da)
        });
        for t in order {
            self.draw_tag(&mut canvas, t)?;
        }
        self.finish(&canvas)
    }
}

/// A 3x3 nalgebra matrix as an OpenCV CV_64FC1 `Mat`.
pub fn mat3_to_mat(m: &Matrix3<f64>) -> Result<Mat, VisionError> {
    let rows = [
        [m[(0, 0)], m[(0, 1)], m[(0, 2)]],
        [m[(1, 0)], m[(1, 1)], m[(1, 2)]],
        [m[(2, 0)], m[(2, 1)], m[(2, 2)]],
    ];
    Ok(Mat::from_slice_2d(&rows)?)
}
