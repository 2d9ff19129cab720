//! `VisionStage`: the whole vision step for one frame — gray conversion, AprilTag
//! detection, IPPE pose (OpenCV undistorts the corners inside `solvePnPGeneric`; the
//! polish fits them through the lens model), acceptance checks and the floor-plane
//! measurements the EKF takes. Pure: no threads, no clock (the capture time comes in).

use super::apriltag::{Detection, Detector, GrayImage};
use super::camera::CameraModel;
use super::config::VisionParams;
use super::error::VisionError;
use super::pose::{Pixels, PnpScratch, PoseEstimator, TagPose};
use super::tag::floor_from_tag_frame;
use crate::geometry::Pose2;
use crate::msg::{TagDetections, TagMeasurement};
use crate::time::{Stamped, Time};
use crate::world::World;
use nalgebra::Vector2;
use opencv::core::{Mat, ToInputArray, CV_8UC1, CV_8UC3, CV_8UC4};
use opencv::imgproc;
use opencv::prelude::*;
use std::collections::HashMap;

/// An ambiguous view is resolved by uprightness only when one solution's tag axis is
/// within this of vertical and the other's is not, rad (14 deg: tags are hung by hand).
const UPRIGHT_TOLERANCE: f64 = 0.25;
/// ... or when both solutions put the tag within this of each other on the floor, m,
const SAME_FLOOR_POSITION: f64 = 0.01;
/// ... and this in yaw, rad (3 deg).
const SAME_FLOOR_YAW: f64 = 0.05;

/// The tag at `camera_from_tag` on the floor plane of `base_link` (x, y, yaw).
fn floor_from(
    base_from_camera: &nalgebra::Isometry3<f64>,
    camera_from_tag: &nalgebra::Isometry3<f64>,
) -> Option<crate::geometry::Pose2> {
    let (rel, _, _) = floor_from_tag_frame(&(base_from_camera * camera_from_tag));
    rel.is_finite().then_some(rel)
}

/// Tag sizes by id: those listed in the world, a default for the rest (SLAM).
#[derive(Debug, Clone, PartialEq)]
pub struct TagSizes {
    /// Size of tags not listed, m.
    pub default: f64,
    /// Listed sizes, m.
    pub by_id: HashMap<u32, f64>,
}

impl TagSizes {
    /// Every tag `default` m.
    pub fn uniform(default: f64) -> TagSizes {
        TagSizes {
            default,
            by_id: HashMap::new(),
        }
    }

    /// The sizes of the world's tags, `default` for the others.
    pub fn from_world(world: &World, default: f64) -> TagSizes {
        TagSizes {
            default,
            by_id: world.tags.iter().map(|t| (t.id, t.size)).collect(),
        }
    }

    /// The size of tag `id`, m.
    pub fn get(&self, id: u32) -> f64 {
        self.by_id.get(&id).copied().unwrap_or(self.default)
    }
}

/// Why a detected tag gave no measurement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Rejection {
    /// The two IPPE solutions explain the corners about equally well.
    Ambiguous {
        /// The ratio found.
        ratio: f64,
        /// The configured limit.
        limit: f64,
    },
    /// Farther than `max_distance`.
    TooFar {
        /// Distance, m.
        distance: f64,
        /// Limit, m.
        limit: f64,
    },
    /// Seen too close to edge-on.
    Grazing {
        /// View angle, rad.
        angle: f64,
        /// Limit, rad.
        limit: f64,
    },
    /// `solvePnP` found no solution in front of the camera.
    NoPose,
    /// The covariance could not be formed (degenerate geometry).
    Degenerate,
}

impl std::fmt::Display for Rejection {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Rejection::Ambiguous { ratio, limit } => {
                write!(f, "ambiguous pose (ratio {ratio:.2} > {limit:.2})")
            }
            Rejection::TooFar { distance, limit } => {
                write!(f, "too far ({distance:.2} m > {limit:.2} m)")
            }
            Rejection::Grazing { angle, limit } => write!(
                f,
                "seen too obliquely ({:.1} deg > {:.1} deg)",
                angle.to_degrees(),
                limit.to_degrees()
            ),
            Rejection::NoPose => write!(f, "no pose solution in front of the camera"),
            Rejection::Degenerate => write!(f, "degenerate geometry (no covariance)"),
        }
    }
}

/// Everything known about one detected tag in one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// What the detector reported (distorted pixels).
    pub detection: Detection,
    /// The corners after undistortion (ideal pixels).
    pub ideal_corners: [Vector2<f64>; 4],
    /// The tag size used, m.
    pub size: f64,
    /// The IPPE pose, if any.
    pub pose: Option<TagPose>,
    /// The measurement, or why there is none.
    pub outcome: Result<TagMeasurement, Rejection>,
}

/// The vision stage: one detector, one camera.
pub struct VisionStage {
    /// The C detector.
    detector: Detector,
    /// Undistortion + IPPE + covariance.
    pose: PoseEstimator,
    /// Acceptance limits and covariance model.
    params: VisionParams,
    /// Tag sizes.
    sizes: TagSizes,
    /// Scratch for colour-to-gray conversion and non-contiguous frames (reused).
    gray: Mat,
    /// Reused OpenCV buffers of the undistortion and pose calls.
    scratch: PnpScratch,
    /// Reused per-frame results.
    frame: FrameBuffers,
}

impl VisionStage {
    /// A stage for `camera` with the `[vision]` settings.
    pub fn new(
        params: &VisionParams,
        camera: &CameraModel,
        sizes: TagSizes,
    ) -> Result<VisionStage, VisionError> {
        Ok(VisionStage {
            detector: Detector::new(&params.detector)?,
            pose: PoseEstimator::new(camera)?.with_polish(params.polish_iterations),
            params: params.clone(),
            sizes,
            gray: Mat::default(),
            scratch: PnpScratch::new(),
            frame: FrameBuffers::default(),
        })
    }

    /// A stage for the tags of `world` (their sizes), with the camera calibration.
    pub fn for_world(
        params: &VisionParams,
        world: &crate::world::World,
        camera: &CameraModel,
    ) -> Result<VisionStage, VisionError> {
        let sizes = TagSizes::from_world(world, params.default_tag_size);
        Self::new(params, camera, sizes)
    }

    /// The camera.
    pub fn camera(&self) -> &CameraModel {
        self.pose.camera()
    }

    /// The settings.
    pub fn params(&self) -> &VisionParams {
        &self.params
    }

    /// Detect, solve and judge every tag in `image` (8-bit gray, BGR or BGRA, of the
    /// calibrated size). Takes any borrowed Mat (`&Mat`, or the `BoxedRef<Mat>` of
    /// `Mat::new_rows_cols_with_data` over someone else's bytes); a continuous gray
    /// image is read in place, others are converted into a reused buffer.
    pub fn observe<I>(&mut self, image: &I) -> Result<Vec<Observation>, VisionError>
    where
        I: MatTraitConst + ToInputArray,
    {
        self.with_gray(image, |stage, view| stage.observe_gray(view))
    }

    /// `f` on a gray view of `image` (see [`VisionStage::observe`]).
    fn with_gray<I, T>(
        &mut self,
        image: &I,
        f: impl FnOnce(&mut Self, &GrayImage<'_>) -> Result<T, VisionError>,
    ) -> Result<T, VisionError>
    where
        I: MatTraitConst + ToInputArray,
    {
        self.check_size(image.cols(), image.rows())?;
        let typ = image.typ();
        if typ == CV_8UC1 && image.is_continuous() {
            let view = GrayImage::new(
                image.cols() as u32,
                image.rows() as u32,
                image.data_bytes()?,
            )?;
            return f(self, &view);
        }
        let mut gray = std::mem::take(&mut self.gray);
        let converted = match typ {
            t if t == CV_8UC1 => image.copy_to(&mut gray),
            t if t == CV_8UC3 => imgproc::cvt_color_def(image, &mut gray, imgproc::COLOR_BGR2GRAY),
            t if t == CV_8UC4 => imgproc::cvt_color_def(image, &mut gray, imgproc::COLOR_BGRA2GRAY),
            t => {
                self.gray = gray;
                return Err(VisionError::BadImage(format!(
                    "unsupported pixel type {t} (expected 8-bit gray, BGR or BGRA)"
                )));
            }
        };
        let out = converted.map_err(VisionError::from).and_then(|()| {
            let view = GrayImage::new(gray.cols() as u32, gray.rows() as u32, gray.data_bytes()?)?;
            f(self, &view)
        });
        self.gray = gray;
        out
    }

    /// Detect, solve and judge every tag in a borrowed 8-bit gray image of the
    /// calibrated size (no copy: the detector reads the caller's bytes).
    pub fn observe_gray(&mut self, image: &GrayImage<'_>) -> Result<Vec<Observation>, VisionError> {
        self.solve_frame(image)?;
        // The ideal corners are for the caller (the fit used the detector's own pixels).
        let f = &mut self.frame;
        self.pose.undistort_into(
            &mut self.scratch,
            f.detections.iter().map(|d| &d.corners),
            &mut f.ideal,
        )?;
        let f = &self.frame;
        Ok(self
            .outcomes()
            .zip(&f.ideal)
            .map(|((i, outcome), ideal)| Observation {
                detection: f.detections[i],
                ideal_corners: *ideal,
                size: f.sizes[i],
                pose: f.poses[i],
                outcome,
            })
            .collect())
    }

    /// Each tag of the frame last solved ([`VisionStage::solve_frame`]): its index in
    /// the frame buffers and its measurement, or why there is none.
    fn outcomes(&self) -> impl Iterator<Item = (usize, Result<TagMeasurement, Rejection>)> + '_ {
        let f = &self.frame;
        f.detections
            .iter()
            .zip(f.sizes.iter().zip(&f.poses))
            .enumerate()
            .map(|(i, (det, (&size, pose)))| (i, self.outcome(det.id, size, pose.as_ref())))
    }

    /// Detect every tag in `image` and solve its pose, into the reused frame buffers.
    /// The fit takes the detector's corners as they are (OpenCV's IPPE undistorts them
    /// itself, the polish goes through the lens model), and IPPE runs for every tag
    /// before any is polished (each side's code and data stay in cache through its own
    /// loop).
    fn solve_frame(&mut self, image: &GrayImage<'_>) -> Result<(), VisionError> {
        self.check_size(image.width as i32, image.height as i32)?;
        let f = &mut self.frame;
        self.detector.detect_into(image, &mut f.detections)?;
        f.sizes.clear();
        f.sizes
            .extend(f.detections.iter().map(|d| self.sizes.get(d.id)));
        let noise = self.params.covariance.pixel_noise;
        self.pose.solve_all_into(
            &mut self.scratch,
            f.detections
                .iter()
                .map(|d| &d.corners)
                .zip(f.sizes.iter().copied()),
            Pixels::Distorted,
            noise,
            &mut f.poses,
        )
    }

    /// An error unless the frame has the calibrated size.
    fn check_size(&self, cols: i32, rows: i32) -> Result<(), VisionError> {
        let cam = self.pose.camera();
        if cols != cam.width as i32 || rows != cam.height as i32 {
            return Err(VisionError::BadImage(format!(
                "frame is {cols}x{rows}, the camera calibration is for {}x{}",
                cam.width, cam.height
            )));
        }
        Ok(())
    }

    /// The measurement of tag `id` (edge `size`, m) at `pose`, or why there is none.
    fn outcome(
        &self,
        id: u32,
        size: f64,
        pose: Option<&TagPose>,
    ) -> Result<TagMeasurement, Rejection> {
        decide(&self.pose, &self.params, id, size, pose)
    }

    /// See [`resolve`].
    #[cfg(test)]
    fn resolve(&self, tp: &TagPose) -> Option<TagPose> {
        resolve(self.pose.camera(), tp)
    }

    /// The measurement the stage would make of tag `id` whose true pose in the optical
    /// frame is `camera_from_tag`, without rendering or detecting: `None` when the tag
    /// would not be seen (a corner behind the camera or outside the image, or its back
    /// turned), else the measurement at the true pose with the stage's covariance and
    /// its distance/view-angle checks (ambiguity cannot be judged without corner noise).
    /// For the simulator's fast mode, so synthetic and detected measurements agree.
    pub fn measure_geometry(
        &self,
        id: u32,
        camera_from_tag: &nalgebra::Isometry3<f64>,
    ) -> Option<Result<TagMeasurement, Rejection>> {
        let cam = self.pose.camera();
        let size = self.sizes.get(id);
        for c in super::tag::tag_corners(size) {
            let p = camera_from_tag * nalgebra::Point3::from(c);
            if !cam.project(&p.coords).is_some_and(|px| cam.in_image(&px)) {
                return None;
            }
        }
        let into = camera_from_tag.rotation * nalgebra::Vector3::z();
        if into.dot(&camera_from_tag.translation.vector) <= 0.0 {
            return None;
        }
        let tp = TagPose::exact(*camera_from_tag);
        Some(accept(&self.pose, &self.params, id, &tp, size))
    }

    /// The stage's step: the accepted measurements of frame `seq`, stamped with its
    /// capture time `stamp`. `image` is borrowed as in [`VisionStage::observe`].
    pub fn process<I>(
        &mut self,
        stamp: Time,
        seq: u64,
        image: &I,
    ) -> Result<Stamped<TagDetections>, VisionError>
    where
        I: MatTraitConst + ToInputArray,
    {
        self.with_gray(image, |stage, view| stage.process_gray(stamp, seq, view))
    }

    /// [`VisionStage::process`] on a borrowed 8-bit gray image (e.g. a simulator frame's
    /// bytes through `GrayImage::new(width, height, &bytes)`), with no copy and no Mat.
    /// The same measurements as [`VisionStage::observe_gray`]'s accepted outcomes,
    /// without building the observations.
    pub fn process_gray(
        &mut self,
        stamp: Time,
        seq: u64,
        image: &GrayImage<'_>,
    ) -> Result<Stamped<TagDetections>, VisionError> {
        self.solve_frame(image)?;
        let tags = self.outcomes().filter_map(|(_, o)| o.ok()).collect();
        Ok(Stamped::new(
            stamp,
            TagDetections {
                frame_seq: seq,
                tags,
            },
        ))
    }
}

/// The per-frame buffers of [`VisionStage`], kept between frames so that a frame
/// allocates only what it returns.
#[derive(Debug, Default)]
struct FrameBuffers {
    /// The detector's accepted detections.
    detections: Vec<Detection>,
    /// Their corners in ideal pixels (filled for [`VisionStage::observe_gray`] only).
    ideal: Vec<[Vector2<f64>; 4]>,
    /// Their tag edges, m.
    sizes: Vec<f64>,
    /// Their poses (`None`: no solution in front of the camera).
    poses: Vec<Option<TagPose>>,
}

/// The stage's decision on tag `id` (edge `size`, m) at `pose`: its measurement, or
/// why there is none. One home for it: the simulator's fast mode decides through it.
pub fn decide(
    estimator: &PoseEstimator,
    params: &VisionParams,
    id: u32,
    size: f64,
    pose: Option<&TagPose>,
) -> Result<TagMeasurement, Rejection> {
    match pose {
        None => Err(Rejection::NoPose),
        Some(tp) if tp.ambiguity > params.max_ambiguity => match resolve(estimator.camera(), tp) {
            Some(chosen) => accept(estimator, params, id, &chosen, size),
            None => straddle(estimator, params, id, tp, size).ok_or(Rejection::Ambiguous {
                ratio: tp.ambiguity,
                limit: params.max_ambiguity,
            }),
        },
        Some(tp) => accept(estimator, params, id, tp, size),
    }
}

/// An ambiguous view kept by what is known of it. The two IPPE solutions share the
/// tag's position; they differ in its orientation. Tags stand upright on vertical
/// faces, so where only one solution is upright it is the tag; where both give the
/// same measurement on the floor (the flip only tilts the tag forward or back), or the
/// flip slid into the same minimum (no alternative), the pose is kept with the
/// covariance its corners give. Otherwise `None`: the view cannot say which.
pub fn resolve(camera: &CameraModel, tp: &TagPose) -> Option<TagPose> {
    let Some(alt) = tp.alternative else {
        return Some(*tp);
    };
    let base = camera.base_from_camera();
    let tilt = |camera_from_tag: &nalgebra::Isometry3<f64>| {
        let down = (base * camera_from_tag).rotation * nalgebra::Vector3::y();
        down.angle(&-nalgebra::Vector3::z())
    };
    let other = flipped(tp, alt);
    let (best_up, alt_up) = (tilt(&tp.camera_from_tag), tilt(&alt));
    if best_up <= UPRIGHT_TOLERANCE && alt_up > UPRIGHT_TOLERANCE {
        return Some(*tp);
    }
    if alt_up <= UPRIGHT_TOLERANCE && best_up > UPRIGHT_TOLERANCE {
        return Some(other);
    }
    // Both upright (or neither): the same measurement on the floor, or none.
    let a = floor_from(&base, &tp.camera_from_tag)?;
    let b = floor_from(&base, &alt)?;
    let same = (a.translation() - b.translation()).norm() < SAME_FLOOR_POSITION
        && crate::geometry::wrap_angle(a.yaw - b.yaw).abs() < SAME_FLOOR_YAW;
    same.then_some(*tp)
}

/// `tp`'s other IPPE solution `alt` as a pose of its own.
fn flipped(tp: &TagPose, alt: nalgebra::Isometry3<f64>) -> TagPose {
    TagPose {
        camera_from_tag: alt,
        alternative: Some(tp.camera_from_tag),
        error: tp.alternative_error,
        alternative_error: tp.error,
        information: None,
        ..*tp
    }
}

/// Two solutions of an ambiguous view further apart on the floor than this are not
/// straddled, m (they share the tag's centre, so they agree to the corner noise).
const MAX_STRADDLE_POSITION: f64 = 0.05;

/// An ambiguous view that [`resolve`] cannot decide (both solutions upright, turned
/// apart in yaw): the tag's position is known, its yaw only to within the two. The
/// measurement is their midpoint on the floor, each component's variance widened by
/// its half-difference squared, so the filter takes the position and little of the
/// yaw. A tag seen head-on, as at every row end facing a wall, is kept this way.
fn straddle(
    estimator: &PoseEstimator,
    params: &VisionParams,
    id: u32,
    tp: &TagPose,
    size: f64,
) -> Option<TagMeasurement> {
    let alt = flipped(tp, tp.alternative?);
    let a = accept(estimator, params, id, tp, size).ok()?;
    let b = accept(estimator, params, id, &alt, size).ok()?;
    let d = b.rel.translation() - a.rel.translation();
    if d.norm() > MAX_STRADDLE_POSITION {
        return None;
    }
    let dyaw = crate::geometry::wrap_angle(b.rel.yaw - a.rel.yaw);
    let rel = Pose2::new(
        a.rel.x + 0.5 * d.x,
        a.rel.y + 0.5 * d.y,
        crate::geometry::wrap_angle(a.rel.yaw + 0.5 * dyaw),
    );
    let mut cov = 0.5 * (a.cov + b.cov);
    for (i, half) in [0.5 * d.x, 0.5 * d.y, 0.5 * dyaw].into_iter().enumerate() {
        cov[(i, i)] += half * half;
    }
    Some(TagMeasurement {
        id,
        rel,
        cov,
        lens: 0.5 * (a.lens + b.lens),
    })
}

/// The distance and view-angle checks, then the measurement with its covariance.
fn accept(
    estimator: &PoseEstimator,
    p: &VisionParams,
    id: u32,
    tp: &TagPose,
    size: f64,
) -> Result<TagMeasurement, Rejection> {
    if tp.distance() > p.max_distance {
        return Err(Rejection::TooFar {
            distance: tp.distance(),
            limit: p.max_distance,
        });
    }
    if tp.view_angle() > p.max_view_angle {
        return Err(Rejection::Grazing {
            angle: tp.view_angle(),
            limit: p.max_view_angle,
        });
    }
    match estimator.measurement(tp, size, &p.covariance) {
        Some((rel, cov, lens)) => Ok(TagMeasurement { id, rel, cov, lens }),
        None => Err(Rejection::Degenerate),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::settings::Section;
    use nalgebra::{Isometry3, Translation3, UnitQuaternion};

    fn assert_send<T: Send>() {}

    /// The shipped camera and the default `[vision]` settings, 0.162 m tags.
    fn default_stage() -> (CameraModel, VisionStage) {
        let cam = CameraModel::load(std::path::Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/calib/camera.toml"
        )))
        .unwrap();
        let p = super::super::RawVision::default().validate().unwrap();
        let s = VisionStage::new(&p, &cam, TagSizes::uniform(0.162)).unwrap();
        (cam, s)
    }

    #[test]
    fn stage_can_move_to_a_pipeline_thread() {
        assert_send::<VisionStage>();
    }

    #[test]
    fn process_gives_the_accepted_outcomes_of_observe_frame_after_frame() {
        use crate::vision::{Renderer, SceneTag, TagBitmap, TagFamily};
        let (cam, mut s) = default_stage();
        // Three tags, one of them seen head-on far away (ambiguous, but one minimum:
        // kept, with the large yaw variance its corners give).
        let poses = [
            Isometry3::from_parts(
                Translation3::new(-0.3, 0.0, 1.2),
                UnitQuaternion::from_euler_angles(0.0, 0.4, 0.0),
            ),
            Isometry3::from_parts(
                Translation3::new(0.25, 0.05, 1.0),
                UnitQuaternion::from_euler_angles(0.1, -0.3, 0.0),
            ),
            Isometry3::translation(0.0, -0.2, 3.0),
        ];
        let bitmaps: Vec<TagBitmap> = (0..3)
            .map(|i| TagBitmap::new(TagFamily::Tag36h11, 5 + i).unwrap())
            .collect();
        let scene: Vec<SceneTag> = bitmaps
            .iter()
            .zip(poses)
            .map(|(bitmap, camera_from_tag)| SceneTag {
                bitmap,
                size: 0.162,
                camera_from_tag,
            })
            .collect();
        let frame = Renderer::new(&cam).unwrap().render(170, &scene).unwrap();
        let empty = Renderer::new(&cam).unwrap().render(170, &[]).unwrap();
        // Frames of different tag counts in turn: the reused buffers carry nothing over.
        for (seq, image) in [&frame, &empty, &frame].into_iter().enumerate() {
            let obs = s.observe(image).unwrap();
            let got = s.process(1.5, seq as u64, image).unwrap();
            let want: Vec<TagMeasurement> = obs.iter().filter_map(|o| o.outcome.ok()).collect();
            assert_eq!(got.value.tags, want);
            assert_eq!((got.stamp, got.value.frame_seq), (1.5, seq as u64));
        }
        let obs = s.observe(&frame).unwrap();
        assert_eq!(obs.len(), 3);
        assert_eq!(
            obs.iter().filter(|o| o.outcome.is_ok()).count(),
            3,
            "{obs:?}"
        );
        let far = obs.iter().find(|o| o.detection.id == 7).unwrap();
        let m = far.outcome.as_ref().unwrap();
        let p = far.pose.unwrap();
        assert!(p.ambiguity > s.params.max_ambiguity, "{p:?}");
        // Its position is the tag's; its yaw is honest about what a head-on view says.
        assert!(
            (m.rel.x - 3.09).abs() < 0.03 && m.rel.y.abs() < 0.01,
            "{m:?}"
        );
        let yaw_sigma = m.cov[(2, 2)].sqrt();
        let yaw_err = crate::geometry::wrap_angle(m.rel.yaw - std::f64::consts::PI).abs();
        assert!(yaw_sigma > 0.1 && yaw_err < 3.0 * yaw_sigma, "{m:?}");
    }

    #[test]
    fn an_ambiguous_view_keeps_the_upright_solution_or_none() {
        let (cam, s) = default_stage();
        // Tag 1 m ahead of the robot, upright on a wall facing it (x right = -y_base,
        // y down = -z_base, z into the wall = +x_base), at the camera's height.
        let base = cam.base_from_camera();
        let r = nalgebra::Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0);
        let rot = UnitQuaternion::from_matrix(&r);
        let upright_in_base =
            Isometry3::from_parts(Translation3::new(1.0, 0.0, base.translation.vector.z), rot);
        let upright = base.inverse() * upright_in_base;
        // The flip IPPE offers: the tag tilted back by 0.5 rad about its own x axis.
        let tilted = upright * UnitQuaternion::from_euler_angles(0.5, 0.0, 0.0);
        let ambiguous = |best: Isometry3<f64>, alt: Isometry3<f64>| TagPose {
            camera_from_tag: best,
            alternative: Some(alt),
            error: 0.3,
            alternative_error: 0.35,
            ambiguity: 0.9,
            information: None,
        };
        // The tilted one fits a little better: the upright one is the tag.
        let got = s.resolve(&ambiguous(tilted, upright)).unwrap();
        assert!(got.camera_from_tag.rotation.angle_to(&upright.rotation) < 1e-9);
        let got = s.resolve(&ambiguous(upright, tilted)).unwrap();
        assert!(got.camera_from_tag.rotation.angle_to(&upright.rotation) < 1e-9);
        // Two upright solutions that disagree in yaw on the floor: no way to tell.
        let turned = upright * UnitQuaternion::from_euler_angles(0.0, 0.4, 0.0);
        assert!(s.resolve(&ambiguous(upright, turned)).is_none());
        // Through the stage: the measurement is the upright tag's, 1 m ahead, facing
        // the robot.
        let m = s
            .outcome(4, 0.162, Some(&ambiguous(tilted, upright)))
            .unwrap();
        assert!(
            (m.rel.x - 1.0).abs() < 1e-6 && m.rel.y.abs() < 1e-6,
            "{m:?}"
        );
        assert!(crate::geometry::wrap_angle(m.rel.yaw - std::f64::consts::PI).abs() < 1e-6);
    }

    #[test]
    fn geometry_measurement_checks_visibility() {
        let (_, s) = default_stage();
        let ahead = Isometry3::from_parts(
            Translation3::new(0.0, 0.0, 1.0),
            UnitQuaternion::from_euler_angles(0.0, 0.3, 0.0),
        );
        let m = s.measure_geometry(4, &ahead).unwrap().unwrap();
        assert!((m.rel.x - 1.09).abs() < 1e-9 && m.id == 4);
        let behind = Isometry3::translation(0.0, 0.0, -1.0);
        assert!(s.measure_geometry(4, &behind).is_none());
        let back_turned = Isometry3::from_parts(
            Translation3::new(0.0, 0.0, 1.0),
            UnitQuaternion::from_euler_angles(0.0, std::f64::consts::PI, 0.0),
        );
        assert!(s.measure_geometry(4, &back_turned).is_none());
        let off_image = Isometry3::translation(3.0, 0.0, 1.0);
        assert!(s.measure_geometry(4, &off_image).is_none());
        let grazing = Isometry3::from_parts(
            Translation3::new(0.0, 0.0, 1.0),
            UnitQuaternion::from_euler_angles(0.0, 1.45, 0.0),
        );
        assert!(matches!(
            s.measure_geometry(4, &grazing),
            Some(Err(Rejection::Grazing { .. }))
        ));
    }
}
