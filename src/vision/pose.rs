//! Tag pose from its four corners: OpenCV `undistortPoints`, `solvePnPGeneric` with
//! `SOLVEPNP_IPPE_SQUARE` (both IPPE solutions, each polished by a few Gauss-Newton
//! steps, with their reprojection errors), the ambiguity ratio, and the floor-plane
//! measurement in `base_link` with its covariance.
//!
//! # Covariance model
//! Corner pixels carry independent Gaussian noise of `pixel_noise` px. To first order
//! the pose's 6-D covariance is `sigma^2 (J^T J)^-1`, where `J` (8x6) is the Jacobian of
//! the four projected corners with respect to a perturbation of the tag pose
//! (translation, rotation vector) at the solution. This carries the geometry exactly:
//! `J` shrinks as 1/distance (position sigma grows ~ d, depth ~ d^2) and loses rank
//! as the tag turns edge-on or becomes too small for perspective to resolve its tilt
//! (yaw sigma grows). Corner noise itself grows as the tag turns away, so `sigma` is
//! [`effective_pixel_noise`] at the view angle. The 6-D covariance goes through the
//! Jacobian `G` (3x6) of the floor measurement (x, y of the centre and yaw of the
//! outward normal in `base_link`):
//! `Sigma = cov_scale * G Sigma6 G^T + diag(min_sigma_xy^2, min_sigma_xy^2, min_sigma_yaw^2)`.
//! `cov_scale` covers what the corner model misses (blur, rolling shutter, intrinsics),
//! the floors cover the extrinsic calibration. `J` is closed-form (it also drives the
//! Gauss-Newton refinement); `G` is a central difference on the closed-form floor
//! measurement.

use super::camera::CameraModel;
use super::config::CovarianceModel;
use super::error::VisionError;
use super::tag::{floor_from_tag_frame, tag_corners};
use crate::geometry::{wrap_angle, Pose2};
use nalgebra::{
    Isometry3, Matrix3, Point3, SMatrix, Translation3, UnitQuaternion, Vector2, Vector3, Vector6,
};
use opencv::calib3d;
use opencv::core::{Mat, Point2d, Point3d, Vector};
use opencv::prelude::*;

/// Step of the central differences of `G`, m and rad: small against a tag (cm) and a
/// degree, large against f64 rounding (1e-13 relative).
const JACOBIAN_STEP: f64 = 1e-6;

/// A tag pose from IPPE with the evidence about its reliability.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TagPose {
    /// The tag frame (x right, y down, z into the wall) in the camera optical frame:
    /// the solution with the smaller reprojection error.
    pub camera_from_tag: Isometry3<f64>,
    /// The other IPPE solution (the tilt-flipped one), refined, when it is a distinct
    /// local minimum.
    pub alternative: Option<Isometry3<f64>>,
    /// RMS corner distance of the chosen solution, px (ideal pixels).
    pub error: f64,
    /// RMS corner distance of the alternative, px (infinite if IPPE gave none; the
    /// unrefined flip when it is not a distinct minimum).
    pub alternative_error: f64,
    /// `(error + pixel_noise) / (alternative_error + pixel_noise)` in [0, 1]: near 1
    /// the corners cannot tell the two solutions apart. The noise term keeps two
    /// sub-noise errors (say 0.01 vs 0.05 px on a clean frame) from looking decisive.
    pub ambiguity: f64,
}

impl TagPose {
    /// Distance from the camera to the tag centre, m.
    pub fn distance(&self) -> f64 {
        self.camera_from_tag.translation.vector.norm()
    }

    /// Angle between the tag's outward normal and the direction to the camera, rad
    /// (0 = seen head-on, pi/2 = edge-on).
    pub fn view_angle(&self) -> f64 {
        let t = self.camera_from_tag.translation.vector;
        let n = -(self.camera_from_tag.rotation * Vector3::z());
        let c = n.dot(&(-t)) / t.norm().max(f64::MIN_POSITIVE);
        c.clamp(-1.0, 1.0).acos()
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
}

impl PoseEstimator {
    /// An estimator for `camera`.
    pub fn new(camera: &CameraModel) -> Result<PoseEstimator, VisionError> {
        Ok(PoseEstimator {
            camera: camera.clone(),
            k: camera.camera_matrix_mat()?,
            dist: camera.dist_coeffs_mat()?,
            no_dist: Mat::default(),
        })
    }

    /// The camera.
    pub fn camera(&self) -> &CameraModel {
        &self.camera
    }

    /// Distorted pixels to ideal (pinhole) pixels with OpenCV `undistortPoints`.
    pub fn undistort(&self, px: &[Vector2<f64>; 4]) -> Result<[Vector2<f64>; 4], VisionError> {
        if self.camera.is_undistorted() {
            return Ok(*px);
        }
        let src: Vector<Point2d> = px.iter().map(|p| Point2d::new(p.x, p.y)).collect();
        let mut dst: Vector<Point2d> = Vector::with_capacity(4);
        calib3d::undistort_points(
            &src,
            &mut dst,
            &self.k,
            &self.dist,
            &opencv::core::no_array(),
            &self.k,
        )?;
        let mut out = [Vector2::zeros(); 4];
        for (o, p) in out.iter_mut().zip(dst.iter()) {
            *o = Vector2::new(p.x, p.y);
        }
        Ok(out)
    }

    /// IPPE on ideal corners (detector order) of a square of edge `size`, m.
    /// `Ok(None)` when OpenCV finds no finite solution.
    pub fn solve(
        &self,
        ideal: &[Vector2<f64>; 4],
        size: f64,
        pixel_noise: f64,
    ) -> Result<Option<TagPose>, VisionError> {
        let obj: Vector<Point3d> = tag_corners(size)
            .iter()
            .map(|c| Point3d::new(c.x, c.y, c.z))
            .collect();
        let img: Vector<Point2d> = ideal.iter().map(|p| Point2d::new(p.x, p.y)).collect();
        let mut rvecs: Vector<Mat> = Vector::new();
        let mut tvecs: Vector<Mat> = Vector::new();
        // Reprojection errors are computed here (`rms_error`, on our own projection),
        // so OpenCV is not asked for them: that saves it two projectPoints calls.
        let n = calib3d::solve_pnp_generic(
            &obj,
            &img,
            &self.k,
            &self.no_dist,
            &mut rvecs,
            &mut tvecs,
            false,
            calib3d::SolvePnPMethod::SOLVEPNP_IPPE_SQUARE,
            &opencv::core::no_array(),
            &opencv::core::no_array(),
            &mut opencv::core::no_array(),
        )?;
        let mut sols: Vec<(Isometry3<f64>, f64)> = Vec::with_capacity(2);
        for i in 0..(n.max(0) as usize).min(rvecs.len()).min(tvecs.len()) {
            let r = vec3_of(&rvecs.get(i)?)?;
            let t = vec3_of(&tvecs.get(i)?)?;
            if let (Some(r), Some(t)) = (r, t) {
                let iso = Isometry3::from_parts(
                    Translation3::from(t),
                    UnitQuaternion::from_scaled_axis(r),
                );
                let e = rms_error(&self.camera, &iso, ideal, size);
                if iso.translation.vector.z > 0.0 && e.is_finite() {
                    sols.push((iso, e));
                }
            }
        }
        sols.sort_by(|a, b| a.1.total_cmp(&b.1));
        let Some(&(ippe_best, _)) = sols.first() else {
            return Ok(None);
        };
        // IPPE is closed-form and, near fronto-parallel views, lands a few degrees off
        // the least-squares pose (measured: 0.6 px RMS where the truth fits to 0.2 px);
        // a few Gauss-Newton steps on the reprojection error fix that. The alternative
        // is refined too: if it slides into the same minimum, there is no second
        // minimum and its (unrefined) IPPE error stands for how badly the flip fits.
        let (best, error) = refine(&self.camera, &ippe_best, ideal, size);
        let (alternative, alternative_error) = match sols.get(1) {
            Some(&(alt, _)) => {
                let (ralt, ealt) = refine(&self.camera, &alt, ideal, size);
                if rotation_difference(&ralt, &best) < MERGED_ANGLE {
                    (None, rms_error(&self.camera, &alt, ideal, size))
                } else {
                    (Some(ralt), ealt)
                }
            }
            None => (None, f64::INFINITY),
        };
        let alternative_error = alternative_error.max(error);
        let ambiguity = ((error + pixel_noise) / (alternative_error + pixel_noise)).clamp(0.0, 1.0);
        Ok(Some(TagPose {
            camera_from_tag: best,
            alternative,
            error,
            alternative_error,
            ambiguity,
        }))
    }

    /// The floor measurement of a tag pose: centre and outward-normal yaw in
    /// `base_link`, with the covariance of the module comment. `None` if the
    /// geometry is degenerate (singular `J^T J`, non-finite values).
    pub fn measurement(
        &self,
        pose: &TagPose,
        size: f64,
        model: &CovarianceModel,
    ) -> Option<(Pose2, Matrix3<f64>)> {
        let base = self.camera.base_from_camera();
        let (rel, _, _) = floor_from_tag_frame(&(base * pose.camera_from_tag));
        if !rel.is_finite() {
            return None;
        }
        let sigma = effective_pixel_noise(model, pose.view_angle());
        let cov6 = pose_covariance(&self.camera, &pose.camera_from_tag, size, sigma)?;
        let g = floor_jacobian(&base, &pose.camera_from_tag);
        let mut cov = g * cov6 * g.transpose() * model.cov_scale;
        cov = 0.5 * (cov + cov.transpose());
        let fxy = model.min_sigma_xy * model.min_sigma_xy;
        let fyaw = model.min_sigma_yaw * model.min_sigma_yaw;
        cov[(0, 0)] += fxy;
        cov[(1, 1)] += fxy;
        cov[(2, 2)] += fyaw;
        cov.iter().all(|v| v.is_finite()).then_some((rel, cov))
    }
}

/// Smallest cosine of the view angle used by the noise inflation (89 degrees): keeps
/// the factor finite for an edge-on tag.
const MIN_VIEW_COS: f64 = 0.017;

/// Corner noise at view angle `angle`: `pixel_noise * (1 + view_angle_gain * (1/cos - 1))`.
/// A foreshortened tag has short, steep edges whose intersection the detector locates
/// less well; on rendered frames corner errors at 75-80 degrees were 2-3 times those
/// at 20-40 degrees, which the default gain 0.3 reproduces (2.4x at 80 degrees).
pub fn effective_pixel_noise(model: &CovarianceModel, angle: f64) -> f64 {
    let c = angle.cos().max(MIN_VIEW_COS);
    model.pixel_noise * (1.0 + model.view_angle_gain * (1.0 / c - 1.0))
}

/// A 3-vector from a 3x1 or 1x3 CV_64F Mat; `None` if not finite.
fn vec3_of(m: &Mat) -> Result<Option<Vector3<f64>>, VisionError> {
    if m.total() != 3 {
        return Ok(None);
    }
    let d = m.data_typed::<f64>()?;
    let v = Vector3::new(d[0], d[1], d[2]);
    Ok(v.iter().all(|x| x.is_finite()).then_some(v))
}

/// `T` perturbed by `d` = (translation, rotation vector applied in the camera frame).
fn perturb(t: &Isometry3<f64>, d: &Vector6<f64>) -> Isometry3<f64> {
    let dr = UnitQuaternion::from_scaled_axis(Vector3::new(d[3], d[4], d[5]));
    Isometry3::from_parts(
        Translation3::from(t.translation.vector + Vector3::new(d[0], d[1], d[2])),
        dr * t.rotation,
    )
}

/// The four corners' ideal pixels for pose `t`.
fn project_corners(cam: &CameraModel, t: &Isometry3<f64>, size: f64) -> Option<[Vector2<f64>; 4]> {
    let mut out = [Vector2::zeros(); 4];
    for (o, c) in out.iter_mut().zip(tag_corners(size)) {
        *o = cam.project_ideal(&(t * Point3::from(c)).coords)?;
    }
    Some(out)
}

/// Two refined solutions closer than this (rad) are the same minimum.
const MERGED_ANGLE: f64 = 1e-3;

/// Gauss-Newton iterations of the pose refinement (converges in 2-4 from IPPE).
const REFINE_ITERATIONS: usize = 6;

/// Refinement stops once the update is this small (m / rad): a micrometre / microradian
/// is far below anything the corners can resolve.
const REFINE_TOLERANCE: f64 = 1e-6;

/// RMS distance between projected and observed ideal corners, px (infinite if any
/// corner falls behind the camera).
fn rms_error(cam: &CameraModel, t: &Isometry3<f64>, ideal: &[Vector2<f64>; 4], size: f64) -> f64 {
    match project_corners(cam, t, size) {
        Some(p) => {
            let s: f64 = p
                .iter()
                .zip(ideal)
                .map(|(a, b)| (a - b).norm_squared())
                .sum();
            (s / 4.0).sqrt()
        }
        None => f64::INFINITY,
    }
}

/// The residuals (projected - observed) and their Jacobian for pose `t`.
fn residuals(
    cam: &CameraModel,
    t: &Isometry3<f64>,
    ideal: &[Vector2<f64>; 4],
    size: f64,
) -> Option<(SMatrix<f64, 8, 1>, SMatrix<f64, 8, 6>)> {
    let p = project_corners(cam, t, size)?;
    let mut r = SMatrix::<f64, 8, 1>::zeros();
    for i in 0..4 {
        r[2 * i] = p[i].x - ideal[i].x;
        r[2 * i + 1] = p[i].y - ideal[i].y;
    }
    Some((r, corner_jacobian(cam, t, size)?))
}

/// Gauss-Newton on the corner reprojection error from `t`; returns the refined pose
/// and its RMS error, or `t` unchanged when a step does not improve the fit.
fn refine(
    cam: &CameraModel,
    t: &Isometry3<f64>,
    ideal: &[Vector2<f64>; 4],
    size: f64,
) -> (Isometry3<f64>, f64) {
    let mut best = *t;
    let mut err = rms_error(cam, t, ideal, size);
    for _ in 0..REFINE_ITERATIONS {
        let Some((r, j)) = residuals(cam, &best, ideal, size) else {
            break;
        };
        let Some(step) = (j.transpose() * j)
            .try_inverse()
            .map(|inv| -(inv * (j.transpose() * r)))
        else {
            break;
        };
        let next = perturb(&best, &step);
        let e = rms_error(cam, &next, ideal, size);
        if e.is_nan() || e > err {
            break;
        }
        best = next;
        err = e;
        if step.norm() < REFINE_TOLERANCE {
            break;
        }
    }
    (best, err)
}

/// Jacobian (8x6) of the four ideal corner pixels with respect to the pose
/// perturbation of [`perturb`], in closed form: with `a = R X` the rotated corner and
/// `P = a + t`, `dP/d(dt) = I` and `dP/d(dtheta) = -[a]x`, chained with the pinhole
/// derivative `d(u, v)/dP`. `None` if a corner is behind the camera.
fn corner_jacobian(cam: &CameraModel, t: &Isometry3<f64>, size: f64) -> Option<SMatrix<f64, 8, 6>> {
    let mut j = SMatrix::<f64, 8, 6>::zeros();
    for (i, c) in tag_corners(size).iter().enumerate() {
        let a = t.rotation * c;
        let p = a + t.translation.vector;
        if p.z.is_nan() || p.z < super::camera::MIN_DEPTH {
            return None;
        }
        let iz = 1.0 / p.z;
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
    Some(j)
}

/// First-order covariance of the 6-D pose perturbation from corner noise `sigma` px.
pub fn pose_covariance(
    cam: &CameraModel,
    t: &Isometry3<f64>,
    size: f64,
    sigma: f64,
) -> Option<SMatrix<f64, 6, 6>> {
    let j = corner_jacobian(cam, t, size)?;
    let info = j.transpose() * j;
    let inv = info.try_inverse()?;
    Some(inv * (sigma * sigma))
}

/// Jacobian (3x6) of the floor measurement with respect to the pose perturbation.
fn floor_jacobian(base: &Isometry3<f64>, t: &Isometry3<f64>) -> SMatrix<f64, 3, 6> {
    let mut g = SMatrix::<f64, 3, 6>::zeros();
    for k in 0..6 {
        let mut d = Vector6::zeros();
        d[k] = JACOBIAN_STEP;
        let (p, _, _) = floor_from_tag_frame(&(base * perturb(t, &d)));
        let (m, _, _) = floor_from_tag_frame(&(base * perturb(t, &(-d))));
        let h = 2.0 * JACOBIAN_STEP;
        g[(0, k)] = (p.x - m.x) / h;
        g[(1, k)] = (p.y - m.y) / h;
        g[(2, k)] = wrap_angle(p.yaw - m.yaw) / h;
    }
    g
}

/// Rotation angle between two poses' orientations, rad (for tests and diagnostics).
pub fn rotation_difference(a: &Isometry3<f64>, b: &Isometry3<f64>) -> f64 {
    a.rotation.angle_to(&b.rotation)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn closed_form_jacobian_matches_central_differences() {
        let raw = crate::vision::camera::RawCamera {
            width: 640,
            height: 480,
            fx: 500.0,
            fy: 510.0,
            cx: 320.0,
            cy: 240.0,
            distortion: vec![0.0; 5],
            rms: None,
            mount: crate::vision::camera::Mount {
                x: 0.0,
                y: 0.0,
                z: 0.1,
                roll: 0.0,
                pitch: 0.0,
                yaw: 0.0,
            },
        };
        let cam = CameraModel::new(&raw).unwrap();
        let t = Isometry3::from_parts(
            Translation3::new(0.1, -0.05, 1.2),
            UnitQuaternion::from_euler_angles(0.2, 0.5, -0.3),
        );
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
}
