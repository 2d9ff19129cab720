//! Tag pose from its four corners: OpenCV `solvePnPGeneric` with `SOLVEPNP_IPPE_SQUARE`
//! (both IPPE solutions, with their reprojection errors), the ambiguity ratio, and the
//! floor-plane measurement in `base_link` with its covariance. The vision stage hands
//! OpenCV the detector's corners with the camera's distortion ([`Pixels::Distorted`]:
//! OpenCV undistorts them inside the call) and fits the polish through the lens model,
//! in the pixels where the detector's corner noise lives; corners already undistorted
//! (OpenCV `undistortPoints`, one batched call per frame: [`PoseEstimator::undistort_all`])
//! take the pinhole path ([`Pixels::Ideal`]). The OpenCV inputs and outputs live in a
//! reused [`PnpScratch`], so a tag costs one `solvePnPGeneric` call and no allocation
//! in the binding.
//!
//! Both IPPE solutions are then polished by a few Gauss-Newton steps on the corner
//! reprojection error (`[vision] polish_iterations`, at most 6 by default; a solution
//! stops where the next step would move its corners by under 0.02 px, which IPPE's
//! starting point reaches in few steps). IPPE alone meets the 1 cm / 1 degree
//! requirement at 1 m on the rendered test frames, but it is not the least-squares
//! pose: under corner noise its rotation error is larger than the polished pose's, and
//! some noisy ambiguity decisions of the unit test
//! `reused_buffers_give_the_reference_pose_and_ambiguity` change without the polish.
//! Head-on views, where IPPE is weakest, are what the motor calibration rig uses: with
//! 0 or 2 iterations `tests/pipeline_calibrate_sim.rs` misses its 5 % bound or loses
//! the tag as ambiguous. The polish is cheap next to the OpenCV call (the figures are in
//! `docs/benchmarks.md`); 0 remains available where CPU matters more.
//!
//! # Covariance model
//! Corner pixels carry independent Gaussian noise of `pixel_noise` px. To first order
//! the pose's 6-D covariance is `sigma^2 (J^T J)^-1`, where `J` (8x6) is the Jacobian of
//! the four projected corners (through the lens model on the stage's path) with
//! respect to a perturbation of the tag pose (translation, rotation vector) at the
//! solution. This carries the geometry exactly:
//! `J` shrinks as 1/distance (position sigma grows ~ d, depth ~ d^2) and loses rank
//! as the tag turns edge-on or becomes too small for perspective to resolve its tilt
//! (yaw sigma grows). Corner noise itself grows as the tag turns away, so `sigma` is
//! [`effective_pixel_noise`] at the view angle. The 6-D covariance goes through the
//! Jacobian `G` (3x6) of the floor measurement (x, y of the centre and yaw of the
//! outward normal in `base_link`):
//! `Sigma = cov_scale * G Sigma6 G^T + diag(min_sigma_xy^2, min_sigma_xy^2, min_sigma_yaw^2)`.
//! `cov_scale` covers what the corner model misses (blur, rolling shutter, intrinsics),
//! the floors cover the extrinsic calibration. `J` and `G` are both closed-form.
//!
//! # Layout
//! This file holds the public API, the choice between IPPE's two solutions and the
//! measurement covariance; `ippe` the OpenCV call, `polish` the Gauss-Newton polish
//! through the lens model, `linalg` the small linear algebra both use.

mod ippe;
mod linalg;
mod polish;

use super::camera::CameraModel;
use super::config::CovarianceModel;
use super::error::VisionError;
use super::tag::{floor_from_tag_frame, tag_corners};
use crate::geometry::Pose2;
use ippe::IppeSolutions;
use linalg::{
    exp_rotation, pack_lower, rotation_between, symmetric_from_lower, tri, Ldl6, Packed6, Turn,
};
use nalgebra::{Isometry3, Matrix3, Matrix6, RowVector3, SMatrix, Vector2, Vector3, Vector6};
use opencv::calib3d;
use opencv::core::{Mat, Point2d, Point3d, Vec3d, Vector};
use polish::{k1_gradient, normal_equations, refine, Solution};
pub use polish::{DEFAULT_POLISH_ITERATIONS, MAX_POLISH_ITERATIONS};

/// A tag pose from IPPE with the evidence about its reliability.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TagPose {
    /// The tag frame (x right, y down, z into the wall) in the camera optical frame:
    /// the IPPE solution with the smaller reprojection error.
    pub camera_from_tag: Isometry3<f64>,
    /// The other IPPE solution (the tilt-flipped one), if IPPE gave two.
    pub alternative: Option<Isometry3<f64>>,
    /// RMS corner distance of the chosen solution, px, in the pixels its corners came in
    /// ([`Pixels`]; the detector's own on the vision stage's path).
    pub error: f64,
    /// RMS corner distance of the alternative, px (infinite if IPPE gave none).
    pub alternative_error: f64,
    /// `(error + pixel_noise) / (alternative_error + pixel_noise)` in [0, 1]: near 1
    /// the corners cannot tell the two solutions apart. The noise term keeps two
    /// sub-noise errors (say 0.01 vs 0.05 px on a clean frame) from looking decisive.
    pub ambiguity: f64,
    /// JᵀJ of the corner fit at `camera_from_tag` (J the 8x6 corner Jacobian): the
    /// pose's information per unit corner variance, kept from the solver's last pass so
    /// that [`PoseEstimator::measurement`] need not build it again. `None` for a pose
    /// from elsewhere (it is then computed).
    pub information: Option<Matrix6<f64>>,
}

impl TagPose {
    /// A pose known exactly (ground truth, a simulator): no alternative, no error.
    pub fn exact(camera_from_tag: Isometry3<f64>) -> TagPose {
        TagPose {
            camera_from_tag,
            alternative: None,
            error: 0.0,
            alternative_error: f64::INFINITY,
            ambiguity: 0.0,
            information: None,
        }
    }

    /// Distance from the camera to the tag centre, m.
    pub fn distance(&self) -> f64 {
        self.camera_from_tag.translation.vector.norm()
    }

    /// Angle between the tag's outward normal and the direction to the camera, rad
    /// (0 = seen head-on, pi/2 = edge-on).
    pub fn view_angle(&self) -> f64 {
        self.view_cos().acos()
    }

    /// Cosine of [`TagPose::view_angle`], in [-1, 1] (what the noise model needs,
    /// without the `acos` and `cos` round trip).
    pub fn view_cos(&self) -> f64 {
        let t = self.camera_from_tag.translation.vector;
        let n = -(self.camera_from_tag.rotation * Vector3::z());
        let c = n.dot(&(-t)) / t.norm().max(f64::MIN_POSITIVE);
        c.clamp(-1.0, 1.0)
    }
}

/// Which pixels a tag's corners are given in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pixels {
    /// Undistorted (pinhole) pixels, e.g. from [`PoseEstimator::undistort_all`]: the
    /// fit is on the pinhole projection.
    Ideal,
    /// As the sensor saw them (the detector's output): OpenCV's IPPE undistorts them
    /// itself, and the polish fits the corners through the lens distortion, in the
    /// pixels where the detector's corner noise lives. No separate undistortion pass.
    Distorted,
}

/// The OpenCV buffers of the pose calls, kept between calls so that a tag costs no
/// allocation in the binding: the C++ vectors keep their capacity, the Rust side writes
/// and reads them in place. One per caller that wants the fast path (the vision stage
/// holds one); [`PoseEstimator`]'s `&self` methods make a temporary one.
pub struct PnpScratch {
    /// The four object points of a tag of edge `object_size`.
    object: Vector<Point3d>,
    /// Edge length `object` was built for, m (NaN until first use).
    object_size: f64,
    /// The four corners of the tag being solved (ideal or distorted pixels).
    image: Vector<Point2d>,
    /// IPPE's rotation vectors (one per solution, written in place by OpenCV).
    rvecs: Vector<Vec3d>,
    /// IPPE's translations.
    tvecs: Vector<Vec3d>,
    /// Distorted corners of every tag of a frame, for one batched `undistortPoints`.
    distorted: Vector<Point2d>,
    /// Their ideal (undistorted) pixels.
    ideal: Vector<Point2d>,
    /// The IPPE solutions of every tag of a frame ([`PoseEstimator::solve_all`]).
    solutions: Vec<(IppeSolutions, [Vector2<f64>; 4], f64)>,
}

impl PnpScratch {
    /// Empty buffers (they grow to the largest frame seen and stay there).
    pub fn new() -> PnpScratch {
        PnpScratch {
            object: Vector::from_slice(&[Point3d::default(); 4]),
            object_size: f64::NAN,
            image: Vector::from_slice(&[Point2d::default(); 4]),
            rvecs: Vector::with_capacity(2),
            tvecs: Vector::with_capacity(2),
            distorted: Vector::new(),
            ideal: Vector::new(),
            solutions: Vec::new(),
        }
    }

    /// Fill the object points for edge `size` unless they already are.
    fn set_object(&mut self, size: f64) {
        if self.object_size == size {
            return;
        }
        for (o, c) in self.object.as_mut_slice().iter_mut().zip(tag_corners(size)) {
            *o = Point3d::new(c.x, c.y, c.z);
        }
        self.object_size = size;
    }
}

impl Default for PnpScratch {
    fn default() -> Self {
        Self::new()
    }
}

impl std::fmt::Debug for PnpScratch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PnpScratch")
            .field("object_size", &self.object_size)
            .field("distorted", &self.distorted.len())
            .finish_non_exhaustive()
    }
}

/// Pose estimation for one camera: cached OpenCV matrices.
pub struct PoseEstimator {
    /// The camera (intrinsics for projection, mount for the measurement).
    camera: CameraModel,
    /// K as a Mat.
    k: Mat,
    /// Distortion as a Mat (for `undistortPoints`).
    dist: Mat,
    /// Empty distortion for `solvePnP` on already-undistorted corners.
    no_dist: Mat,
    /// Gauss-Newton iterations polishing the IPPE solutions (0 = none).
    polish_iterations: u32,
}

impl PoseEstimator {
    /// An estimator for `camera` with the default polish
    /// ([`DEFAULT_POLISH_ITERATIONS`]).
    pub fn new(camera: &CameraModel) -> Result<PoseEstimator, VisionError> {
        Ok(PoseEstimator {
            camera: camera.clone(),
            k: camera.camera_matrix_mat()?,
            dist: camera.dist_coeffs_mat()?,
            no_dist: Mat::default(),
            polish_iterations: DEFAULT_POLISH_ITERATIONS,
        })
    }

    /// The same estimator polishing with `iterations` Gauss-Newton steps (at most
    /// [`MAX_POLISH_ITERATIONS`]).
    pub fn with_polish(mut self, iterations: u32) -> PoseEstimator {
        self.polish_iterations = iterations.min(MAX_POLISH_ITERATIONS);
        self
    }

    /// The camera.
    pub fn camera(&self) -> &CameraModel {
        &self.camera
    }

    /// Distorted pixels to ideal (pinhole) pixels with OpenCV `undistortPoints`, for
    /// one tag (allocates its buffers; see [`PoseEstimator::undistort_all`]).
    pub fn undistort(&self, px: &[Vector2<f64>; 4]) -> Result<[Vector2<f64>; 4], VisionError> {
        let out = self.undistort_all(&mut PnpScratch::new(), std::iter::once(px))?;
        Ok(out.first().copied().unwrap_or(*px))
    }

    /// The corners of every tag of a frame to ideal pixels with a single OpenCV
    /// `undistortPoints` call (its fixed cost is paid once per frame, not per tag).
    pub fn undistort_all<'a>(
        &self,
        scratch: &mut PnpScratch,
        tags: impl IntoIterator<Item = &'a [Vector2<f64>; 4]>,
    ) -> Result<Vec<[Vector2<f64>; 4]>, VisionError> {
        let mut out = Vec::new();
        self.undistort_into(scratch, tags, &mut out)?;
        Ok(out)
    }

    /// [`PoseEstimator::undistort_all`] into `out` (cleared first), reusing its
    /// allocation.
    pub fn undistort_into<'a>(
        &self,
        scratch: &mut PnpScratch,
        tags: impl IntoIterator<Item = &'a [Vector2<f64>; 4]>,
        out: &mut Vec<[Vector2<f64>; 4]>,
    ) -> Result<(), VisionError> {
        out.clear();
        out.extend(tags.into_iter().copied());
        if self.camera.is_undistorted() || out.is_empty() {
            return Ok(());
        }
        let src = &mut scratch.distorted;
        src.clear();
        for p in out.iter().flatten() {
            src.push(Point2d::new(p.x, p.y));
        }
        calib3d::undistort_points(
            &scratch.distorted,
            &mut scratch.ideal,
            &self.k,
            &self.dist,
            &opencv::core::no_array(),
            &self.k,
        )?;
        let ideal = scratch.ideal.as_slice();
        if ideal.len() != 4 * out.len() {
            return Err(VisionError::BadImage(format!(
                "undistortPoints returned {} points for {}",
                ideal.len(),
                4 * out.len()
            )));
        }
        for (o, c) in out.iter_mut().zip(ideal.chunks_exact(4)) {
            *o = std::array::from_fn(|i| Vector2::new(c[i].x, c[i].y));
        }
        Ok(())
    }

    /// IPPE on ideal corners (detector order) of a square of edge `size`, m
    /// (allocates its buffers; see [`PoseEstimator::solve_with`]).
    pub fn solve(
        &self,
        ideal: &[Vector2<f64>; 4],
        size: f64,
        pixel_noise: f64,
    ) -> Result<Option<TagPose>, VisionError> {
        let scratch = &mut PnpScratch::new();
        self.solve_with(scratch, ideal, size, Pixels::Ideal, pixel_noise)
    }

    /// The pose of a tag from its corners as the detector reported them (distorted
    /// pixels, detector order), edge `size`, m: what the vision stage computes
    /// (allocates its buffers; see [`PoseEstimator::solve_with`]).
    pub fn solve_distorted(
        &self,
        px: &[Vector2<f64>; 4],
        size: f64,
        pixel_noise: f64,
    ) -> Result<Option<TagPose>, VisionError> {
        let scratch = &mut PnpScratch::new();
        self.solve_with(scratch, px, size, Pixels::Distorted, pixel_noise)
    }

    /// IPPE on the corners (detector order, in `pixels`) of a square of edge `size`, m,
    /// with reused buffers. `Ok(None)` when OpenCV finds no finite solution in front
    /// of the camera. The same as [`PoseEstimator::ippe_with`] then
    /// [`PoseEstimator::finish`].
    pub fn solve_with(
        &self,
        scratch: &mut PnpScratch,
        corners: &[Vector2<f64>; 4],
        size: f64,
        pixels: Pixels,
        pixel_noise: f64,
    ) -> Result<Option<TagPose>, VisionError> {
        let ippe = self.ippe_with(scratch, corners, size, pixels)?;
        Ok(self.finish(&ippe, corners, size, pixel_noise, pixels))
    }

    /// The poses of every tag of a frame: `tags` holds each tag's corners (detector
    /// order, in `pixels`) and edge, m; the result is, in order, the pose
    /// [`PoseEstimator::solve_with`] gives (for ideal corners). OpenCV's IPPE runs for
    /// every tag before any is checked and polished, so each side's code and data stay
    /// in cache through its own loop (interleaved per tag, each OpenCV call evicts the
    /// polish's code and data, so the polish runs cold right after a detection:
    /// `cargo bench --bench detection -- overhead_interleaved_cpu/8tags/dec2`).
    pub fn solve_all<'a>(
        &self,
        scratch: &mut PnpScratch,
        tags: impl IntoIterator<Item = (&'a [Vector2<f64>; 4], f64)>,
        pixels: Pixels,
        pixel_noise: f64,
    ) -> Result<Vec<Option<TagPose>>, VisionError> {
        let mut out = Vec::new();
        self.solve_all_into(scratch, tags, pixels, pixel_noise, &mut out)?;
        Ok(out)
    }

    /// [`PoseEstimator::solve_all`] into `out` (cleared first), reusing its allocation.
    pub fn solve_all_into<'a>(
        &self,
        scratch: &mut PnpScratch,
        tags: impl IntoIterator<Item = (&'a [Vector2<f64>; 4], f64)>,
        pixels: Pixels,
        pixel_noise: f64,
        out: &mut Vec<Option<TagPose>>,
    ) -> Result<(), VisionError> {
        out.clear();
        let mut ippe = std::mem::take(&mut scratch.solutions);
        ippe.clear();
        let mut failed = None;
        for (corners, size) in tags {
            match self.ippe_with(scratch, corners, size, pixels) {
                Ok(s) => ippe.push((s, *corners, size)),
                Err(e) => {
                    failed = Some(e);
                    break;
                }
            }
        }
        if failed.is_none() {
            out.extend(ippe.iter().map(|(sols, corners, size)| {
                self.finish(sols, corners, *size, pixel_noise, pixels)
            }));
        }
        ippe.clear();
        scratch.solutions = ippe;
        failed.map_or(Ok(()), Err)
    }

    /// The pose from IPPE's solutions `ippe` of the corners `corners` (in `pixels`): both
    /// checked, polished, compared. `None` when no solution is finite and in front of
    /// the camera.
    fn finish(
        &self,
        ippe: &IppeSolutions,
        corners: &[Vector2<f64>; 4],
        size: f64,
        pixel_noise: f64,
        pixels: Pixels,
    ) -> Option<TagPose> {
        let half = size / 2.0;
        let lens = self.lens(pixels);
        // Each solution as (rotation matrix, translation, normal equations there), built
        // in place: the normal equations give its reprojection error now and the
        // polish's first step.
        let mut sols = [Solution::UNSET; 2];
        let mut found = 0;
        for (r, t) in ippe.rvecs.iter().zip(&ippe.tvecs).take(ippe.count) {
            let (r, t) = (Vector3::from(*r), Vector3::from(*t));
            if !(r.iter().chain(t.iter()).all(|x| x.is_finite()) && t.z > 0.0) {
                continue;
            }
            let s = &mut sols[found];
            s.rot = exp_rotation(&r);
            s.trans = t;
            if normal_equations(
                &self.camera,
                lens,
                &s.rot,
                &s.trans,
                half,
                corners,
                &mut s.ne,
            ) && s.ne.rms().is_finite()
            {
                found += 1;
            }
        }
        if found == 0 {
            return None;
        }
        let [s0, s1] = &mut sols;
        let (best, alt) = if found == 2 && s1.ne.rms() < s0.ne.rms() {
            (s1, s0)
        } else {
            (s0, s1)
        };
        // IPPE is closed-form, not the least-squares pose: under 0.3 px corner noise its
        // rotation error is above the polished one (the unit test below bounds both). When a polish
        // is configured both solutions get it; if the alternative then slides into the
        // best one's minimum there is no second minimum, and its unpolished IPPE error
        // stands for how badly the flip fits.
        let iters = self.polish_iterations;
        refine(&self.camera, lens, best, corners, half, iters);
        let error = best.ne.rms();
        let (alternative, alternative_error) = if found < 2 {
            (None, f64::INFINITY)
        } else if iters == 0 {
            (Some(alt.isometry()), alt.ne.rms())
        } else {
            let ippe_error = alt.ne.rms();
            refine(&self.camera, lens, alt, corners, half, iters);
            // The same minimum: the same rotation, or poses the corners cannot tell
            // apart (the flip slid down the flat valley of a near head-on view and
            // the polish stopped where its steps fell below what it resolves).
            let turn = rotation_between(&best.rot, &alt.rot);
            if turn.angle < MERGED_ANGLE || linear_shift(best, alt, &turn) < MERGED_SHIFT {
                (None, ippe_error)
            } else {
                (Some(alt.isometry()), alt.ne.rms())
            }
        };
        let alternative_error = alternative_error.max(error);
        let ambiguity = ((error + pixel_noise) / (alternative_error + pixel_noise)).clamp(0.0, 1.0);
        Some(TagPose {
            camera_from_tag: best.isometry(),
            alternative,
            error,
            alternative_error,
            ambiguity,
            information: Some(symmetric_from_lower(&best.ne.jtj)),
        })
    }

    /// The distortion the corner fit goes through for corners in `pixels` (`None`:
    /// the pinhole projection).
    fn lens(&self, pixels: Pixels) -> Option<&[f64; 5]> {
        match pixels {
            Pixels::Distorted if !self.camera.is_undistorted() => Some(&self.camera.distortion),
            _ => None,
        }
    }

    /// The floor measurement of a tag pose: centre and outward-normal yaw in
    /// `base_link`, with the covariance of the module comment, and how it moves per
    /// unit of error in the lens' k1 (`G (JᵀJ)⁻¹ Jᵀd`, [`k1_gradient`]; zero where the
    /// corners cannot be projected). `None` if the geometry is degenerate (singular
    /// `J^T J`, a normal without a horizontal direction, non-finite values).
    pub fn measurement(
        &self,
        pose: &TagPose,
        size: f64,
        model: &CovarianceModel,
    ) -> Option<(Pose2, Matrix3<f64>, Vector3<f64>)> {
        let base = self.camera.base_from_camera();
        let (rel, _, _) = floor_from_tag_frame(&(base * pose.camera_from_tag));
        if !rel.is_finite() {
            return None;
        }
        let sigma = pixel_noise_at_cos(model, pose.view_cos());
        let g = floor_jacobian(&base, &pose.camera_from_tag)?;
        // G (J^T J)^-1 G^T through a Cholesky solve: no explicit 6x6 inverse.
        let jtj = match &pose.information {
            Some(m) => pack_lower(m),
            None => information(&self.camera, &pose.camera_from_tag, size)?,
        };
        let info = Ldl6::new(&jtj)?;
        let gt = g.transpose();
        let x = SMatrix::<f64, 6, 3>::from_columns(&[
            info.solve(&gt.column(0).into_owned()),
            info.solve(&gt.column(1).into_owned()),
            info.solve(&gt.column(2).into_owned()),
        ]);
        let mut cov = g * x * (sigma * sigma * model.cov_scale);
        cov = 0.5 * (cov + cov.transpose());
        let fxy = model.min_sigma_xy * model.min_sigma_xy;
        let fyaw = model.min_sigma_yaw * model.min_sigma_yaw;
        cov[(0, 0)] += fxy;
        cov[(1, 1)] += fxy;
        cov[(2, 2)] += fyaw;
        let t = &pose.camera_from_tag;
        let rot = t.rotation.to_rotation_matrix().into_inner();
        let lens = (!self.camera.is_undistorted()).then_some(&self.camera.distortion);
        let k1 = k1_gradient(&self.camera, lens, &rot, &t.translation.vector, size / 2.0)
            .map(|jtd| g * info.solve(&Vector6::from(jtd)))
            .filter(|s| s.iter().all(|v| v.is_finite()))
            .unwrap_or_else(Vector3::zeros);
        cov.iter().all(|v| v.is_finite()).then_some((rel, cov, k1))
    }
}

/// Smallest cosine of the view angle used by the noise inflation (89 degrees): keeps
/// the factor finite for an edge-on tag.
const MIN_VIEW_COS: f64 = 0.017;

/// Corner noise at view angle `angle`: `pixel_noise * (1 + view_angle_gain * (1/cos - 1))`.
/// A foreshortened tag has short, steep edges whose intersection the detector locates
/// less well. The default gain 0.3 follows how corner errors grow with the view angle
/// on rendered frames.
pub fn effective_pixel_noise(model: &CovarianceModel, angle: f64) -> f64 {
    pixel_noise_at_cos(model, angle.cos())
}

/// [`effective_pixel_noise`] from the cosine of the view angle.
fn pixel_noise_at_cos(model: &CovarianceModel, cos: f64) -> f64 {
    let c = cos.max(MIN_VIEW_COS);
    model.pixel_noise * (1.0 + model.view_angle_gain * (1.0 / c - 1.0))
}

/// Two polished solutions whose corners differ by less than this, px RMS to first
/// order ([`linear_shift`]), are the same minimum. Each polish stops where its next
/// step would move the corners by under [`POLISH_SHIFT_TOLERANCE`]; along the flat
/// valley of a near head-on flip it converges slowly, which can leave it somewhat more
/// than that from the minimum, so this threshold sits above the tolerance. A genuine
/// second minimum is pixels away.
const MERGED_SHIFT: f64 = 0.05;

/// Two polished solutions closer than this (rad) are the same minimum.
const MERGED_ANGLE: f64 = 1e-3;

/// RMS corner difference, px, between solution `b` and `a` to first order at `a`:
/// `sqrt(δᵀ JᵀJ δ / 4)` with δ = (translation, rotation vector `turn` from `a` to `b`)
/// (the perturbation of [`corner_jacobian`]; `a.ne.jtj` is JᵀJ packed). Below
/// [`MERGED_SHIFT`] the corners cannot tell the two poses apart; a genuine flip is
/// pixels away to first order even where the true corners nearly agree.
fn linear_shift(a: &Solution, b: &Solution, turn: &Turn) -> f64 {
    let dt = b.trans - a.trans;
    let dr = turn.vector;
    let d = Vector6::new(dt.x, dt.y, dt.z, dr.x, dr.y, dr.z);
    let m = &a.ne.jtj;
    let mut q = 0.0;
    for i in 0..6 {
        q += m[tri(i, i)] * d[i] * d[i];
        for k in 0..i {
            q += 2.0 * m[tri(i, k)] * d[i] * d[k];
        }
    }
    (q.max(0.0) / 4.0).sqrt()
}

/// JᵀJ of the corner fit at pose `t` (lower triangle, as in [`NormalEquations`]): the
/// information of the pose per unit corner variance. `None` if a corner is behind the
/// camera.
fn information(cam: &CameraModel, t: &Isometry3<f64>, size: f64) -> Option<Packed6> {
    let rot = t.rotation.to_rotation_matrix().into_inner();
    // JᵀJ does not depend on the observed corners; any will do for the pass.
    let origin = [Vector2::zeros(); 4];
    let mut ne = Solution::UNSET.ne;
    // The camera's lens, as the stage's fit of the detector's corners goes through it.
    let lens = (!cam.is_undistorted()).then_some(&cam.distortion);
    normal_equations(
        cam,
        lens,
        &rot,
        &t.translation.vector,
        size / 2.0,
        &origin,
        &mut ne,
    )
    .then_some(ne.jtj)
}

/// Jacobian (8x6) of the four ideal corner pixels with respect to the pose
/// perturbation `(dt, dtheta)` (translation `t + dt`, rotation `exp(dtheta) R`, both in
/// the camera frame), in closed form: with `a = R X` the rotated corner and `P = a + t`, `dP/d(dt) = I` and `dP/d(dtheta) = -[a]x`, chained with the pinhole
/// derivative `d(u, v)/dP`. `None` if a corner is behind the camera.
fn corner_jacobian(cam: &CameraModel, t: &Isometry3<f64>, size: f64) -> Option<SMatrix<f64, 8, 6>> {
    corner_model(cam, t, size).map(|(_, j)| j)
}

/// The four ideal corner pixels of pose `t` and their Jacobian ([`corner_jacobian`]).
fn corner_model(
    cam: &CameraModel,
    t: &Isometry3<f64>,
    size: f64,
) -> Option<([Vector2<f64>; 4], SMatrix<f64, 8, 6>)> {
    let mut px = [Vector2::zeros(); 4];
    let mut j = SMatrix::<f64, 8, 6>::zeros();
    for (i, c) in tag_corners(size).iter().enumerate() {
        let a = t.rotation * c;
        let p = a + t.translation.vector;
        if p.z.is_nan() || p.z < super::camera::MIN_DEPTH {
            return None;
        }
        let iz = 1.0 / p.z;
        px[i] = cam.normalized_to_pixel(Vector2::new(p.x / p.z, p.y / p.z));
        let du = Vector3::new(cam.fx * iz, 0.0, -cam.fx * p.x * iz * iz);
        let dv = Vector3::new(0.0, cam.fy * iz, -cam.fy * p.y * iz * iz);
        // Row d(u)/d(dtheta) = du^T (-[a]x) = (a x du)^T.
        let ru = a.cross(&du);
        let rv = a.cross(&dv);
        for k in 0..3 {
            j[(2 * i, k)] = du[k];
            j[(2 * i + 1, k)] = dv[k];
            j[(2 * i, 3 + k)] = ru[k];
            j[(2 * i + 1, 3 + k)] = rv[k];
        }
    }
    Some((px, j))
}

/// First-order covariance of the 6-D pose perturbation from corner noise `sigma` px.
pub fn pose_covariance(
    cam: &CameraModel,
    t: &Isometry3<f64>,
    size: f64,
    sigma: f64,
) -> Option<SMatrix<f64, 6, 6>> {
    let j = corner_jacobian(cam, t, size)?;
    let inv = (j.transpose() * j).cholesky()?.inverse();
    Some(inv * (sigma * sigma))
}

/// Smallest squared horizontal length of the tag's outward normal for which its yaw is
/// defined (a normal within ~0.06 degrees of vertical has none): a tag lying flat.
const MIN_NORMAL_HORIZONTAL_SQ: f64 = 1e-6;

/// Jacobian (3x6) of the floor measurement `(x, y, yaw)` of `base * T` with respect to
/// the pose perturbation of [`corner_jacobian`], in closed form. The centre is
/// `R_b (t + dt) + t_b`: `d(x, y)/d(dt)` is the first two rows of `R_b`, and the rotation does not move
/// it. The outward normal is `n = -R_b exp(dtheta) a` with `a = R z`, so `dn/d(dtheta) =
/// R_b [a]x`, and `yaw = atan2(n_y, n_x)` has `d(yaw)/dn = (-n_y, n_x, 0) / (n_x^2 +
/// n_y^2)`. `None` when the normal is (nearly) vertical.
fn floor_jacobian(base: &Isometry3<f64>, t: &Isometry3<f64>) -> Option<SMatrix<f64, 3, 6>> {
    let rb = base.rotation.to_rotation_matrix().into_inner();
    let a = t.rotation * Vector3::z();
    let n = -(rb * a);
    let h2 = n.x * n.x + n.y * n.y;
    if h2.is_nan() || h2 < MIN_NORMAL_HORIZONTAL_SQ {
        return None;
    }
    let dyaw_dn = RowVector3::new(-n.y / h2, n.x / h2, 0.0);
    let yaw_rot = dyaw_dn * rb * a.cross_matrix();
    let mut g = SMatrix::<f64, 3, 6>::zeros();
    for k in 0..3 {
        g[(0, k)] = rb[(0, k)];
        g[(1, k)] = rb[(1, k)];
        g[(2, 3 + k)] = yaw_rot[k];
    }
    Some(g)
}

/// Rotation angle between two poses' orientations, rad (for tests and diagnostics).
pub fn rotation_difference(a: &Isometry3<f64>, b: &Isometry3<f64>) -> f64 {
    a.rotation.angle_to(&b.rotation)
}

#[cfg(test)]
mod tests {
    use super::polish::POLISH_SHIFT_TOLERANCE;
    use super::*;
    use crate::geometry::wrap_angle;
    use nalgebra::{Translation3, UnitQuaternion};
    use opencv::prelude::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    /// The four corners' ideal pixels for pose `t`.
    fn project_corners(
        cam: &CameraModel,
        t: &Isometry3<f64>,
        size: f64,
    ) -> Option<[Vector2<f64>; 4]> {
        let mut out = [Vector2::zeros(); 4];
        for (o, c) in out.iter_mut().zip(tag_corners(size)) {
            *o = cam.project_ideal(&(t * nalgebra::Point3::from(c)).coords)?;
        }
        Some(out)
    }

    /// RMS distance between projected and observed ideal corners, px (infinite if any
    /// corner falls behind the camera).
    fn rms_error(
        cam: &CameraModel,
        t: &Isometry3<f64>,
        ideal: &[Vector2<f64>; 4],
        size: f64,
    ) -> f64 {
        match project_corners(cam, t, size) {
            Some(p) => rms_of(&p, ideal),
            None => f64::INFINITY,
        }
    }

    /// `T` perturbed by `d = (dt, dtheta)`: translation `t + dt`, rotation `exp(dtheta) R`
    /// (both in the camera frame). The tests' reference polish; [`refine`] applies the same
    /// perturbation to a rotation matrix.
    fn perturb(t: &Isometry3<f64>, d: &Vector6<f64>) -> Isometry3<f64> {
        let dr = UnitQuaternion::from_scaled_axis(Vector3::new(d[3], d[4], d[5]));
        Isometry3::from_parts(
            Translation3::from(t.translation.vector + Vector3::new(d[0], d[1], d[2])),
            dr * t.rotation,
        )
    }

    /// RMS of the corner residuals `projected - observed`, px.
    fn rms_of(p: &[Vector2<f64>; 4], ideal: &[Vector2<f64>; 4]) -> f64 {
        let s: f64 = p
            .iter()
            .zip(ideal)
            .map(|(a, b)| (a - b).norm_squared())
            .sum();
        (s / 4.0).sqrt()
    }

    /// Polish iterations of the estimator this crate had before its buffers were reused
    /// (the reference of the unit tests).
    const REFERENCE_POLISH_ITERATIONS: u32 = 6;

    fn camera() -> CameraModel {
        CameraModel::new(&camera_raw()).unwrap()
    }

    pub(super) fn camera_raw() -> crate::vision::camera::RawCamera {
        crate::vision::camera::RawCamera {
            measured: true,
            width: 640,
            height: 480,
            fx: 500.0,
            fy: 510.0,
            cx: 320.0,
            cy: 240.0,
            distortion: vec![0.0; 5],
            rms: None,
            mount: crate::vision::camera::Mount {
                x: 0.1,
                y: 0.0,
                z: 0.1,
                roll: 0.0,
                pitch: 0.15,
                yaw: 0.0,
            },
        }
    }

    pub(super) fn oblique_pose() -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(0.1, -0.05, 1.2),
            UnitQuaternion::from_euler_angles(0.2, 0.5, -0.3),
        )
    }

    #[test]
    fn closed_form_jacobian_matches_central_differences() {
        let cam = camera();
        let t = oblique_pose();
        let j = corner_jacobian(&cam, &t, 0.162).unwrap();
        let h = 1e-6;
        for k in 0..6 {
            let mut d = Vector6::zeros();
            d[k] = h;
            let p = project_corners(&cam, &perturb(&t, &d), 0.162).unwrap();
            let m = project_corners(&cam, &perturb(&t, &(-d)), 0.162).unwrap();
            for i in 0..4 {
                let num = (p[i] - m[i]) / (2.0 * h);
                assert!((num.x - j[(2 * i, k)]).abs() < 1e-4, "u{i} d{k}");
                assert!((num.y - j[(2 * i + 1, k)]).abs() < 1e-4, "v{i} d{k}");
            }
        }
    }

    #[test]
    fn closed_form_floor_jacobian_matches_central_differences() {
        let cam = camera();
        let base = cam.base_from_camera();
        let t = oblique_pose();
        let g = floor_jacobian(&base, &t).unwrap();
        let h = 1e-6;
        for k in 0..6 {
            let mut d = Vector6::zeros();
            d[k] = h;
            let (p, _, _) = floor_from_tag_frame(&(base * perturb(&t, &d)));
            let (m, _, _) = floor_from_tag_frame(&(base * perturb(&t, &(-d))));
            let num = [
                (p.x - m.x) / (2.0 * h),
                (p.y - m.y) / (2.0 * h),
                wrap_angle(p.yaw - m.yaw) / (2.0 * h),
            ];
            for (r, n) in num.iter().enumerate() {
                assert!(
                    (n - g[(r, k)]).abs() < 1e-6,
                    "row {r} d{k}: {n} vs {}",
                    g[(r, k)]
                );
            }
        }
        // A tag lying flat (normal vertical) has no yaw.
        let flat_in_base = Isometry3::from_parts(
            Translation3::new(1.0, 0.0, 0.0),
            UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0),
        );
        let flat = base.inverse() * flat_in_base;
        assert!(floor_jacobian(&base, &flat).is_none());
    }

    /// OpenCV's two IPPE solutions with fresh buffers (the binding's allocating path),
    /// with their RMS errors, best first.
    fn reference_ippe(
        est: &PoseEstimator,
        ideal: &[Vector2<f64>; 4],
        size: f64,
    ) -> Vec<(Isometry3<f64>, f64)> {
        let obj: Vector<Point3d> = tag_corners(size)
            .iter()
            .map(|c| Point3d::new(c.x, c.y, c.z))
            .collect();
        let img: Vector<Point2d> = ideal.iter().map(|p| Point2d::new(p.x, p.y)).collect();
        let mut rvecs: Vector<Mat> = Vector::new();
        let mut tvecs: Vector<Mat> = Vector::new();
        let n = calib3d::solve_pnp_generic(
            &obj,
            &img,
            &est.k,
            &est.no_dist,
            &mut rvecs,
            &mut tvecs,
            false,
            calib3d::SolvePnPMethod::SOLVEPNP_IPPE_SQUARE,
            &opencv::core::no_array(),
            &opencv::core::no_array(),
            &mut opencv::core::no_array(),
        )
        .unwrap();
        let mut sols: Vec<(Isometry3<f64>, f64)> = (0..n as usize)
            .map(|i| {
                let r = rvecs.get(i).unwrap();
                let t = tvecs.get(i).unwrap();
                let (r, t) = (
                    r.data_typed::<f64>().unwrap(),
                    t.data_typed::<f64>().unwrap(),
                );
                let iso = Isometry3::from_parts(
                    Translation3::new(t[0], t[1], t[2]),
                    UnitQuaternion::from_scaled_axis(Vector3::new(r[0], r[1], r[2])),
                );
                (iso, rms_error(&est.camera, &iso, ideal, size))
            })
            .filter(|(iso, e)| iso.translation.vector.z > 0.0 && e.is_finite())
            .collect();
        sols.sort_by(|a, b| a.1.total_cmp(&b.1));
        sols
    }

    /// The estimator before the buffers were reused, kept as the reference: fresh
    /// OpenCV buffers, both solutions polished through the separate (unfused)
    /// projection, residual and Jacobian, `try_inverse` for the normal equations.
    fn reference_solve(
        est: &PoseEstimator,
        ideal: &[Vector2<f64>; 4],
        size: f64,
        pixel_noise: f64,
    ) -> Option<TagPose> {
        let cam = &est.camera;
        let polish = |t: &Isometry3<f64>| {
            let mut best = *t;
            let mut err = rms_error(cam, t, ideal, size);
            for _ in 0..REFERENCE_POLISH_ITERATIONS {
                let Some(p) = project_corners(cam, &best, size) else {
                    break;
                };
                let mut r = SMatrix::<f64, 8, 1>::zeros();
                for i in 0..4 {
                    r[2 * i] = p[i].x - ideal[i].x;
                    r[2 * i + 1] = p[i].y - ideal[i].y;
                }
                let j = corner_jacobian(cam, &best, size).unwrap();
                let Some(inv) = (j.transpose() * j).try_inverse() else {
                    break;
                };
                let jtr = j.transpose() * r;
                let step = -(inv * jtr);
                // Converged: the step would move the corners by under the tolerance.
                if (-step.dot(&jtr) / 4.0).max(0.0).sqrt() < POLISH_SHIFT_TOLERANCE {
                    break;
                }
                let next = perturb(&best, &step);
                let e = rms_error(cam, &next, ideal, size);
                if e.is_nan() || e > err {
                    break;
                }
                best = next;
                err = e;
            }
            (best, err)
        };
        let sols = reference_ippe(est, ideal, size);
        let (best, error) = polish(&sols.first()?.0);
        let (alternative, alternative_error) = match sols.get(1) {
            Some(&(alt, ealt_ippe)) => {
                let (ralt, ealt) = polish(&alt);
                // The linearized corner difference through the dense 8x6 Jacobian.
                let j = corner_jacobian(cam, &best, size).unwrap();
                let dr = (ralt.rotation * best.rotation.inverse()).scaled_axis();
                let dt = ralt.translation.vector - best.translation.vector;
                let d = Vector6::new(dt.x, dt.y, dt.z, dr.x, dr.y, dr.z);
                let shift = ((j * d).norm_squared() / 4.0).sqrt();
                if rotation_difference(&ralt, &best) < MERGED_ANGLE || shift < MERGED_SHIFT {
                    (None, ealt_ippe)
                } else {
                    (Some(ralt), ealt)
                }
            }
            None => (None, f64::INFINITY),
        };
        let alternative_error = alternative_error.max(error);
        Some(TagPose {
            camera_from_tag: best,
            alternative,
            error,
            alternative_error,
            ambiguity: ((error + pixel_noise) / (alternative_error + pixel_noise)).min(1.0),
            information: None,
        })
    }

    /// Tag poses around 1 m (15-60 degrees off-axis) and head-on at 2-3 m (ambiguous).
    fn poses() -> Vec<Isometry3<f64>> {
        let mut v = Vec::new();
        for (i, &(yaw, pitch)) in [
            (15.0f64, 0.0f64),
            (-25.0, 5.0),
            (35.0, -10.0),
            (-45.0, 0.0),
            (60.0, 8.0),
            (0.0, 30.0),
            (5.0, -3.0),
        ]
        .iter()
        .enumerate()
        {
            let dx = 0.08 * (i as f64 - 3.0);
            v.push(Isometry3::from_parts(
                Translation3::new(dx, 0.03, 1.0),
                UnitQuaternion::from_euler_angles(pitch.to_radians(), yaw.to_radians(), 0.0),
            ));
        }
        for d in [2.0, 2.5, 3.0] {
            v.push(Isometry3::translation(0.05, 0.0, d));
        }
        v
    }

    /// Same ratio to the reference at 1e-9 (rounding: fused projection, Cholesky).
    const SAME: f64 = 1e-9;

    #[test]
    fn detector_pixels_through_a_strong_lens_give_the_exact_pose() {
        // A wide-angle lens: the fit through the lens model on the detector's pixels
        // recovers the pose as exactly as undistorting first and fitting the pinhole.
        let mut raw = camera_raw();
        raw.distortion = vec![-0.3, 0.1, 0.001, -0.002, 0.0];
        let cam = CameraModel::new(&raw).unwrap();
        let est = PoseEstimator::new(&cam).unwrap();
        let size = 0.162;
        for t in poses().into_iter().take(7) {
            let px: [Vector2<f64>; 4] = std::array::from_fn(|i| {
                let c = tag_corners(size)[i];
                cam.project(&(t * nalgebra::Point3::from(c)).coords)
                    .unwrap()
            });
            let lens = est.solve_distorted(&px, size, 0.5).unwrap().unwrap();
            let ideal = est.undistort(&px).unwrap();
            let via_ideal = est.solve(&ideal, size, 0.5).unwrap().unwrap();
            for p in [&lens, &via_ideal] {
                let dt = (p.camera_from_tag.translation.vector - t.translation.vector).norm();
                assert!(dt < 1e-6, "{dt} m");
                assert!(rotation_difference(&p.camera_from_tag, &t) < 1e-5);
            }
            assert!(lens.error < POLISH_SHIFT_TOLERANCE, "{}", lens.error);
            assert!(lens.ambiguity < 0.6 && lens.information.is_some());
        }
    }

    #[test]
    fn measurement_from_the_solver_information_equals_the_recomputed_one() {
        let cam = camera();
        let est = PoseEstimator::new(&cam).unwrap();
        use crate::settings::Section;
        let model = crate::vision::RawVision::default()
            .validate()
            .unwrap()
            .covariance;
        for t in poses() {
            let c = project_corners(&cam, &t, 0.162).unwrap();
            let tp = est.solve(&c, 0.162, model.pixel_noise).unwrap().unwrap();
            let info = tp.information.unwrap();
            let j = corner_jacobian(&cam, &tp.camera_from_tag, 0.162).unwrap();
            assert!((info - j.transpose() * j).norm() <= 1e-9 * info.norm());
            let fresh = TagPose {
                information: None,
                ..tp
            };
            let (a, ca, _) = est.measurement(&tp, 0.162, &model).unwrap();
            let (b, cb, _) = est.measurement(&fresh, 0.162, &model).unwrap();
            assert_eq!(a, b);
            assert!((ca - cb).norm() <= 1e-9 * cb.norm(), "{ca} vs {cb}");
        }
    }

    #[test]
    fn the_lens_sensitivity_is_how_the_measurement_moves_with_a_k1_error() {
        // Tags across the image, out to its edges, through a lens the calibration
        // knows. The measurement from the corners of a lens whose k1 is `eps` higher,
        // less the one of a lens `eps` lower, over `2 eps`, is the sensitivity the
        // calibrated measurement reports.
        use crate::settings::Section;
        let mut raw = camera_raw();
        raw.distortion = vec![-0.1, 0.02, 0.0, 0.0, 0.0];
        let cam = CameraModel::new(&raw).unwrap();
        let est = PoseEstimator::new(&cam).unwrap().with_polish(20);
        let model = crate::vision::RawVision::default()
            .validate()
            .unwrap()
            .covariance;
        let measure = |c: &CameraModel, t: &Isometry3<f64>| {
            let px = tag_corners(0.162)
                .map(|k| c.project(&(t * nalgebra::Point3::from(k)).coords).unwrap());
            let tp = est
                .solve_distorted(&px, 0.162, model.pixel_noise)
                .unwrap()
                .unwrap();
            est.measurement(&tp, 0.162, &model).unwrap()
        };
        // Large enough that the corners move well past the polish's stopping step.
        let eps = 0.005;
        let lens_at = |k1: f64| {
            let mut r = raw.clone();
            r.distortion[0] += k1;
            CameraModel::new(&r).unwrap()
        };
        let (high, low) = (lens_at(eps), lens_at(-eps));
        let mut largest = 0.0f64;
        for (x, z, yaw) in [
            (0.0, 1.0, 0.3),
            (0.45, 1.0, -0.4),
            (-0.5, 1.2, 0.5),
            (0.9, 2.0, 0.2),
            (-1.0, 1.8, 0.2),
        ] {
            let t = Isometry3::from_parts(
                Translation3::new(x, 0.03, z),
                UnitQuaternion::from_euler_angles(0.0, yaw, 0.0),
            );
            let (_, _, lens) = measure(&cam, &t);
            let (a, b) = (measure(&high, &t).0, measure(&low, &t).0);
            let moved = Vector3::new(a.x - b.x, a.y - b.y, wrap_angle(a.yaw - b.yaw)) / (2.0 * eps);
            // The position closely; the tag's yaw, which four corners pin down least,
            // within the fit's curvature.
            let (m, l) = (moved.xy(), lens.xy());
            assert!(
                (m - l).norm() <= 0.05 * l.norm() + 1e-3,
                "{x}, {z}: {moved} vs {lens}"
            );
            assert!(
                (moved.z - lens.z).abs() <= 0.1 * lens.z.abs() + 1e-3,
                "{x}, {z}: {moved} vs {lens}"
            );
            largest = largest.max(l.norm());
        }
        // Near the image's edge a k1 error of 0.02 moves a tag by centimetres.
        assert!(largest * 0.02 > 0.008, "{largest}");
    }

    #[test]
    fn a_flip_that_slides_into_the_best_valley_is_the_same_minimum() {
        // Near head-on at 1 m with corner noise, as the robot sees a wall tag from its
        // start pose: IPPE's flip is ~0.2 rad away, and the polish slides it down the
        // flat valley toward the best solution until its steps fall below what the
        // corners resolve, a few milliradians short. That is one minimum, not two.
        let cam = camera();
        let est = PoseEstimator::new(&cam).unwrap();
        let size = 0.162;
        let t = Isometry3::from_parts(
            Translation3::new(0.02, 0.05, 0.96),
            UnitQuaternion::from_euler_angles(0.03, -0.02, 0.0),
        );
        let clean = project_corners(&cam, &t, size).unwrap();
        let noise = Normal::new(0.0, 0.2).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut slid = 0;
        for _ in 0..100 {
            let mut c = clean;
            for p in c.iter_mut() {
                *p += Vector2::new(noise.sample(&mut rng), noise.sample(&mut rng));
            }
            let tp = est.solve(&c, size, 0.5).unwrap().unwrap();
            if let Some(alt) = tp.alternative {
                // A distinct minimum is resolvably away from the best one.
                let e = (tp.error - tp.alternative_error).abs();
                assert!(
                    rotation_difference(&alt, &tp.camera_from_tag) > 0.01 || e > 1e-3,
                    "an unresolvable second minimum: {tp:?}"
                );
            } else {
                slid += 1;
            }
        }
        assert!(slid > 10, "{slid} of 100 merged");
    }

    #[test]
    fn a_frame_solved_at_once_equals_its_tags_solved_one_by_one() {
        let cam = camera();
        let est = PoseEstimator::new(&cam).unwrap();
        let mut scratch = PnpScratch::new();
        // Different sizes and poses in one frame, one of them behind the camera.
        let mut tags: Vec<([Vector2<f64>; 4], f64)> = poses()
            .iter()
            .enumerate()
            .map(|(i, t)| {
                let size = 0.1 + 0.02 * i as f64;
                (project_corners(&cam, t, size).unwrap(), size)
            })
            .collect();
        tags.push(([Vector2::new(f64::NAN, 0.0); 4], 0.162));
        let all = est
            .solve_all(
                &mut scratch,
                tags.iter().map(|(c, s)| (c, *s)),
                Pixels::Ideal,
                0.5,
            )
            .unwrap();
        assert_eq!(all.len(), tags.len());
        for ((c, size), got) in tags.iter().zip(&all) {
            let one = est
                .solve_with(&mut PnpScratch::new(), c, *size, Pixels::Ideal, 0.5)
                .unwrap();
            assert_eq!(got, &one);
        }
        assert!(all[..all.len() - 1].iter().all(Option::is_some));
        assert_eq!(all.last(), Some(&None));
        assert!(est
            .solve_all(&mut scratch, [], Pixels::Ideal, 0.5)
            .unwrap()
            .is_empty());
    }

    #[test]
    fn reused_buffers_give_the_reference_pose_and_ambiguity() {
        let cam = camera();
        let raw = PoseEstimator::new(&cam).unwrap().with_polish(0);
        let polished = PoseEstimator::new(&cam)
            .unwrap()
            .with_polish(REFERENCE_POLISH_ITERATIONS);
        let mut scratch = PnpScratch::new();
        let size = 0.162;
        let pixel_noise = 0.5;
        let limit = crate::vision::RawVision::default().max_ambiguity;
        let noise = Normal::new(0.0, 0.3).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let (mut samples, mut near, mut ambiguous, mut flips) = (0, 0, 0, 0);
        let (mut sq_polished, mut sq_ippe, mut worst) = (0.0, 0.0, 0.0f64);
        for t in poses() {
            let clean = project_corners(&cam, &t, size).unwrap();
            for trial in 0..50 {
                let mut c = clean;
                if trial > 0 {
                    for p in c.iter_mut() {
                        *p += Vector2::new(noise.sample(&mut rng), noise.sample(&mut rng));
                    }
                }
                samples += 1;
                // Polished on reused buffers: the reference, to rounding.
                let new = polished
                    .solve_with(&mut scratch, &c, size, Pixels::Ideal, pixel_noise)
                    .unwrap()
                    .unwrap();
                let old = reference_solve(&polished, &c, size, pixel_noise).unwrap();
                assert!(
                    (new.ambiguity - old.ambiguity).abs() < SAME,
                    "ambiguity {} vs reference {}",
                    new.ambiguity,
                    old.ambiguity
                );
                assert_eq!(new.alternative.is_some(), old.alternative.is_some());
                assert!(rotation_difference(&new.camera_from_tag, &old.camera_from_tag) < SAME);
                let dt =
                    new.camera_from_tag.translation.vector - old.camera_from_tag.translation.vector;
                assert!(dt.norm() < SAME);
                // Unpolished: the ratio of OpenCV's two IPPE solutions' errors, exactly.
                let fast = raw
                    .solve_with(&mut scratch, &c, size, Pixels::Ideal, pixel_noise)
                    .unwrap()
                    .unwrap();
                let ippe = reference_ippe(&raw, &c, size);
                let (e1, e2) = (ippe[0].1, ippe.get(1).map_or(f64::INFINITY, |s| s.1));
                let ratio = ((e1 + pixel_noise) / (e2.max(e1) + pixel_noise)).min(1.0);
                assert!((fast.ambiguity - ratio).abs() < SAME);
                assert!(rotation_difference(&fast.camera_from_tag, &ippe[0].0) < SAME);
                flips += usize::from((fast.ambiguity > limit) != (old.ambiguity > limit));
                worst = worst.max((fast.ambiguity - old.ambiguity).abs());
                ambiguous += usize::from(fast.ambiguity > limit);
                if t.translation.vector.z < 1.5 {
                    sq_polished += rotation_difference(&new.camera_from_tag, &t).powi(2);
                    sq_ippe += rotation_difference(&fast.camera_from_tag, &t).powi(2);
                    near += 1;
                }
            }
        }
        // The head-on 2-3 m poses are mostly ambiguous, the 1 m ones almost never.
        assert!((100..=200).contains(&ambiguous), "{ambiguous} ambiguous");
        let (p, i) = (
            (sq_polished / near as f64).sqrt(),
            (sq_ippe / near as f64).sqrt(),
        );
        println!(
            "0.3 px noise: rotation RMS at 1 m polished {:.3} deg, IPPE {:.3} deg; \
             ambiguity decisions differing {flips} of {samples}, largest ratio change {worst:.3}",
            p.to_degrees(),
            i.to_degrees()
        );
        // What the optional polish buys, and how rarely skipping it changes a decision.
        assert!(p < i, "polished {p} vs IPPE {i}");
        assert!(
            flips * 50 <= samples,
            "{flips} of {samples} decisions differ"
        );
    }
}
