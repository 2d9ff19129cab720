//! Detection and pose on self-rendered frames: ids, corners, pose accuracy at 1 m,
//! lens distortion, ambiguity and view-angle rejection, the `base_link` measurement and
//! the covariance model against Monte Carlo corner noise.

use nalgebra::{Isometry3, Matrix3, Point3, Translation3, UnitQuaternion, Vector2, Vector3};
use opencv::core::{Mat, Point2d, Point3d, Vector};
use opencv::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use roomba::geometry::Pose2;
use roomba::settings::Section;
use roomba::vision::pose::rotation_difference;
use roomba::vision::*;
use std::path::Path;

/// Required corner accuracy, px (the figure).
const CORNER_TOL: f64 = 0.5;
/// Required position accuracy at 1 m, m.
const POS_TOL: f64 = 0.01;
/// Required orientation accuracy at 1 m, rad (1 degree).
const ROT_TOL: f64 = 0.017_453;
/// Tag edge used throughout (the seed's printed tags), m.
const SIZE: f64 = 0.162;

fn shipped_camera() -> CameraModel {
    CameraModel::load(Path::new("calib/camera.toml")).unwrap()
}

fn pinhole_camera() -> CameraModel {
    let c = shipped_camera();
    c.with_intrinsics(c.fx, c.fy, c.cx, c.cy, [0.0; 5], None)
        .unwrap()
}

fn params(decimate: f64) -> VisionParams {
    let raw = RawVision {
        quad_decimate: decimate,
        ..RawVision::default()
    };
    raw.validate().unwrap()
}

/// A tag at `distance` m on the optical axis, offset by (`dx`, `dy`) m, turned by `yaw`
/// about the camera's vertical and `pitch` about its horizontal axis (rad).
fn tag_pose(distance: f64, dx: f64, dy: f64, yaw: f64, pitch: f64) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(dx, dy, distance),
        UnitQuaternion::from_euler_angles(pitch, yaw, 0.0),
    )
}

fn render(cam: &CameraModel, tags: &[(u32, Isometry3<f64>)]) -> Mat {
    let r = Renderer::new(cam).unwrap();
    let bitmaps: Vec<TagBitmap> = tags
        .iter()
        .map(|(id, _)| TagBitmap::new(TagFamily::Tag36h11, *id).unwrap())
        .collect();
    let scene: Vec<SceneTag> = tags
        .iter()
        .zip(&bitmaps)
        .map(|((_, t), b)| SceneTag {
            bitmap: b,
            size: SIZE,
            camera_from_tag: *t,
        })
        .collect();
    r.render(180, &scene).unwrap()
}

/// Poses around 1 m, 15-60 degrees off-axis in yaw and/or pitch, off-centre.
fn poses_at_1m() -> Vec<Isometry3<f64>> {
    let mut v = Vec::new();
    for (i, &(yaw, pitch)) in [
        (15.0f64, 0.0f64),
        (-25.0, 5.0),
        (35.0, -10.0),
        (-45.0, 0.0),
        (60.0, 8.0),
        (0.0, 30.0),
        (20.0, -20.0),
        (-55.0, -5.0),
    ]
    .iter()
    .enumerate()
    {
        let dx = 0.15 * ((i as f64) * 1.3).sin();
        let dy = 0.08 * ((i as f64) * 0.7).cos();
        v.push(tag_pose(1.0, dx, dy, yaw.to_radians(), pitch.to_radians()));
    }
    v
}

#[test]
fn ids_found_and_corners_within_half_a_pixel() {
    for cam in [pinhole_camera(), shipped_camera()] {
        for decimate in [1.0, 2.0] {
            let mut stage =
                VisionStage::new(&params(decimate), &cam, TagSizes::uniform(SIZE)).unwrap();
            for (k, t) in poses_at_1m().iter().enumerate() {
                let id = 10 + 37 * k as u32;
                let img = render(&cam, &[(id, *t)]);
                let obs = stage.observe(&img).unwrap();
                assert_eq!(obs.len(), 1, "pose {k} decimate {decimate}: {obs:?}");
                assert_eq!(obs[0].detection.id, id);
                assert_eq!(obs[0].detection.hamming, 0);
                for (c, x) in obs[0].detection.corners.iter().zip(tag_corners(SIZE)) {
                    let truth = cam.project(&(t * Point3::from(x)).coords).unwrap();
                    let e = (c - truth).norm();
                    assert!(
                        e < CORNER_TOL,
                        "pose {k} dec {decimate}: corner off by {e:.3} px"
                    );
                }
            }
        }
    }
}

#[test]
fn pose_within_1cm_and_1deg_at_1m() {
    for cam in [pinhole_camera(), shipped_camera()] {
        let mut stage = VisionStage::new(&params(1.0), &cam, TagSizes::uniform(SIZE)).unwrap();
        for (k, t) in poses_at_1m().iter().enumerate() {
            let img = render(&cam, &[(k as u32, *t)]);
            let obs = stage.observe(&img).unwrap();
            assert_eq!(obs.len(), 1);
            let o = &obs[0];
            assert!(o.outcome.is_ok(), "pose {k}: {:?}", o.outcome);
            let p = o.pose.unwrap();
            let dp = (p.camera_from_tag.translation.vector - t.translation.vector).norm();
            let dr = rotation_difference(&p.camera_from_tag, t);
            assert!(dp < POS_TOL, "pose {k}: position off by {dp:.4} m");
            assert!(
                dr < ROT_TOL,
                "pose {k}: rotation off by {:.3} deg",
                dr.to_degrees()
            );
        }
    }
}

#[test]
fn several_tags_in_one_frame() {
    let cam = shipped_camera();
    let mut stage = VisionStage::new(&params(2.0), &cam, TagSizes::uniform(SIZE)).unwrap();
    let tags: Vec<(u32, Isometry3<f64>)> = (0..4)
        .map(|i| {
            let x = -0.45 + 0.3 * i as f64;
            (100 + i, tag_pose(1.4, x, 0.0, 0.4 - 0.25 * i as f64, 0.0))
        })
        .collect();
    let img = render(&cam, &tags);
    let mut ids: Vec<u32> = stage
        .observe(&img)
        .unwrap()
        .iter()
        .map(|o| o.detection.id)
        .collect();
    ids.sort();
    assert_eq!(ids, vec![100, 101, 102, 103]);
}

#[test]
fn borrowed_frames_and_batched_undistortion_match_the_per_tag_path() {
    let cam = shipped_camera();
    let mut stage = VisionStage::new(&params(2.0), &cam, TagSizes::uniform(SIZE)).unwrap();
    let tags: Vec<(u32, Isometry3<f64>)> = (0..4)
        .map(|i| {
            let x = -0.45 + 0.3 * i as f64;
            (20 + i, tag_pose(1.2, x, 0.1, 0.5 - 0.3 * i as f64, 0.1))
        })
        .collect();
    let img = render(&cam, &tags);
    let owned = stage.process(1.5, 7, &img).unwrap();
    assert_eq!(owned.value.tags.len(), 4);
    // A Mat header over someone else's bytes (no clone) and a plain byte view.
    let bytes = img.data_bytes().unwrap().to_vec();
    let header = Mat::new_rows_cols_with_data(480, 640, &bytes).unwrap();
    assert_eq!(stage.process(1.5, 7, &header).unwrap(), owned);
    let view = GrayImage::new(640, 480, &bytes).unwrap();
    assert_eq!(stage.process_gray(1.5, 7, &view).unwrap(), owned);
    let wrong = GrayImage::new(320, 480, &bytes).unwrap();
    assert!(matches!(
        stage.process_gray(0.0, 0, &wrong),
        Err(VisionError::BadImage(_))
    ));
    // One undistortPoints call for the frame gives each tag's own call's corners.
    let est = PoseEstimator::new(&cam).unwrap();
    for o in stage.observe_gray(&view).unwrap() {
        let single = est.undistort(&o.detection.corners).unwrap();
        for (a, b) in single.iter().zip(&o.ideal_corners) {
            assert!((a - b).norm() < 1e-12, "{a} vs {b}");
        }
        assert!(
            (single[0] - o.detection.corners[0]).norm() > 1e-3,
            "lens did nothing"
        );
    }
}

#[test]
fn distortion_round_trip_matches_opencv() {
    let cam = shipped_camera();
    let k = cam.camera_matrix_mat().unwrap();
    let d = cam.dist_coeffs_mat().unwrap();
    let pts: Vec<Vector3<f64>> = (0..50)
        .map(|i| {
            let a = i as f64 * 0.41;
            Vector3::new(0.5 * a.sin(), 0.35 * (1.7 * a).cos(), 1.0 + 0.02 * i as f64)
        })
        .collect();
    let obj: Vector<Point3d> = pts.iter().map(|p| Point3d::new(p.x, p.y, p.z)).collect();
    let zero = Mat::from_slice(&[0.0f64; 3]).unwrap().try_clone().unwrap();
    let mut img: Vector<Point2d> = Vector::new();
    opencv::calib3d::project_points_def(&obj, &zero, &zero, &k, &d, &mut img).unwrap();
    let mut und: Vector<Point2d> = Vector::new();
    opencv::calib3d::undistort_points(&img, &mut und, &k, &d, &opencv::core::no_array(), &k)
        .unwrap();
    for (i, p) in pts.iter().enumerate() {
        let ours = cam.project(p).unwrap();
        let cv = img.get(i).unwrap();
        assert!(
            (ours - Vector2::new(cv.x, cv.y)).norm() < 1e-9,
            "projection {i}"
        );
        let ideal = cam.project_ideal(p).unwrap();
        let back = cam.undistort_pixel(ours);
        assert!((back - ideal).norm() < 1e-6, "our undistortion {i}");
        let u = und.get(i).unwrap();
        assert!(
            (Vector2::new(u.x, u.y) - ideal).norm() < 1e-3,
            "OpenCV undistortion {i}"
        );
    }
    // The renderer's distortion is the model's: a tag rendered through the distorted
    // camera is found where the model projects it (checked above in the corner test),
    // and the same scene with and without distortion differs (the lens does something).
    let t = tag_pose(0.8, 0.25, 0.15, 0.3, 0.0);
    let a = render(&cam, &[(1, t)]);
    let b = render(&pinhole_camera(), &[(1, t)]);
    let mut diff = Mat::default();
    opencv::core::absdiff(&a, &b, &mut diff).unwrap();
    assert!(opencv::core::count_non_zero(&diff).unwrap() > 100);
}

#[test]
fn frontal_far_tags_keep_what_they_know_and_grazing_ones_are_rejected() {
    let cam = pinhole_camera();
    let mut stage = VisionStage::new(&params(1.0), &cam, TagSizes::uniform(SIZE)).unwrap();
    let seen = |stage: &mut VisionStage, d: f64| {
        let obs = stage
            .observe(&render(&cam, &[(3, tag_pose(d, 0.0, 0.0, 0.0, 0.0))]))
            .unwrap();
        assert_eq!(obs.len(), 1);
        let ratio = obs[0].pose.map(|p| p.ambiguity).unwrap();
        assert!(ratio > 0.6, "{d} m head-on: ratio {ratio}");
        obs[0].outcome
    };
    // Head-on at 2 m both IPPE solutions fit the corners alike, but only one of them
    // is upright (or both say the same on the floor): kept, within three sigma of its
    // own covariance.
    let ahead = cam.base_from_camera().translation.vector.x;
    let m = seen(&mut stage, 2.0).unwrap();
    let s = |i: usize| m.cov[(i, i)].sqrt();
    assert!((m.rel.x - (2.0 + ahead)).abs() < 3.0 * s(0) && m.rel.y.abs() < 3.0 * s(1));
    let yaw_err = roomba::geometry::wrap_angle(m.rel.yaw - std::f64::consts::PI).abs();
    assert!(yaw_err < 3.0 * s(2), "{m:?}");
    // At 3 m both solutions are upright and disagree on the yaw: the position they
    // share is kept, the yaw only to within the two (a wide sigma that covers it).
    let m = seen(&mut stage, 3.0).unwrap();
    let s = |i: usize| m.cov[(i, i)].sqrt();
    assert!((m.rel.x - (3.0 + ahead)).abs() < 3.0 * s(0) && m.rel.y.abs() < 3.0 * s(1));
    let yaw_err = roomba::geometry::wrap_angle(m.rel.yaw - std::f64::consts::PI).abs();
    assert!(yaw_err < 3.0 * s(2) && s(2) > 0.05, "3 m head-on: {m:?}");
    // Across the line of sight the tag is placed to a centimetre; its range, from its
    // size in the image at 3 m, to several.
    assert!(s(1) < 0.02 && s(0) < 0.1, "the position is known: {m:?}");
    // Grazing (80 degrees at 1 m): detected, but beyond the view-angle limit.
    let obs = stage
        .observe(&render(
            &cam,
            &[(3, tag_pose(1.0, 0.0, 0.0, 80f64.to_radians(), 0.0))],
        ))
        .unwrap();
    assert_eq!(obs.len(), 1);
    assert!(
        matches!(obs[0].outcome, Err(Rejection::Grazing { .. })),
        "{:?}",
        obs[0].outcome
    );
    // At 40 degrees the same tag is neither.
    let obs = stage
        .observe(&render(
            &cam,
            &[(3, tag_pose(1.0, 0.0, 0.0, 40f64.to_radians(), 0.0))],
        ))
        .unwrap();
    assert!(obs[0].outcome.is_ok(), "{:?}", obs[0].outcome);
    assert!(obs[0].pose.unwrap().ambiguity < 0.3);
}

#[test]
fn measurement_in_base_link_matches_the_world() {
    let text = std::fs::read_to_string("config.toml").unwrap();
    let cfg = roomba::config::Config::parse(&text, Path::new("config.toml")).unwrap();
    let cam = shipped_camera();
    let mut stage = cfg.vision_stage(&cam).unwrap();
    // Robot in the lower left, facing the right wall (tags 3, 4, 5 face -x at x = 2.5).
    let robot = Pose2::new(1.3, 1.0, 0.15);
    let cam_in_map = cam.camera_in_map(&robot);
    let bitmaps: Vec<(TagBitmap, &roomba::world::TagPlacement)> = cfg
        .world
        .tags
        .iter()
        .map(|t| (TagBitmap::new(TagFamily::Tag36h11, t.id).unwrap(), t))
        .collect();
    let scene: Vec<SceneTag> = bitmaps
        .iter()
        .map(|(b, t)| SceneTag {
            bitmap: b,
            size: t.size,
            camera_from_tag: cam_in_map.inverse() * tag_frame_from_floor(&t.pose, t.height),
        })
        .collect();
    let frame = Renderer::new(&cam).unwrap().render(170, &scene).unwrap();
    let out = stage.process(12.5, 42, &frame).unwrap();
    assert_eq!(out.stamp, 12.5);
    assert_eq!(out.value.frame_seq, 42);
    assert!(!out.value.tags.is_empty(), "no tag seen");
    for m in &out.value.tags {
        let truth = robot.between(&cfg.world.tag(m.id).unwrap().pose);
        let dpos = m.rel.distance(&truth);
        let dyaw = roomba::geometry::wrap_angle(m.rel.yaw - truth.yaw).abs();
        let range = truth.translation().norm();
        // 1 cm per metre of range and 1.5 degrees: a few sigma of the model at these ranges.
        assert!(
            dpos < 0.01 * range.max(1.0),
            "tag {}: {dpos:.4} m off at {range:.2} m",
            m.id
        );
        assert!(
            dyaw < 1.5f64.to_radians(),
            "tag {}: yaw off {:.2} deg",
            m.id,
            dyaw.to_degrees()
        );
        let c = m.cov;
        assert!((c - c.transpose()).norm() < 1e-12, "symmetric");
        assert!(c.cholesky().is_some(), "positive definite");
    }
}

/// Covariance of the error samples.
fn sample_cov(e: &[Vector3<f64>]) -> Matrix3<f64> {
    let n = e.len() as f64;
    let mean = e.iter().fold(Vector3::zeros(), |a, x| a + x) / n;
    e.iter().fold(Matrix3::zeros(), |a, x| {
        a + (x - mean) * (x - mean).transpose()
    }) / (n - 1.0)
}

#[test]
fn covariance_matches_monte_carlo_corner_noise() {
    let cam = pinhole_camera();
    let est = PoseEstimator::new(&cam).unwrap();
    let model = CovarianceModel {
        pixel_noise: 0.5,
        view_angle_gain: 0.0,
        cov_scale: 1.0,
        min_sigma_xy: 0.0,
        min_sigma_yaw: 0.0,
    };
    let noise = Normal::new(0.0, model.pixel_noise).unwrap();
    let max_ambiguity = RawVision::default().max_ambiguity;
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    for t in [
        tag_pose(1.0, 0.1, 0.0, 0.6, 0.0),
        tag_pose(1.6, -0.2, 0.05, -0.8, 0.1),
    ] {
        let truth_px: Vec<Vector2<f64>> = tag_corners(SIZE)
            .iter()
            .map(|x| cam.project_ideal(&(t * Point3::from(*x)).coords).unwrap())
            .collect();
        let clean = TagPose::exact(t);
        let (truth, predicted, _) = est.measurement(&clean, SIZE, &model).unwrap();
        let mut errs = Vec::new();
        let mut rejected = 0;
        for _ in 0..400 {
            let mut c = [Vector2::zeros(); 4];
            for (o, p) in c.iter_mut().zip(&truth_px) {
                *o = p + Vector2::new(noise.sample(&mut rng), noise.sample(&mut rng));
            }
            let p = est.solve(&c, SIZE, model.pixel_noise).unwrap().unwrap();
            if p.ambiguity > max_ambiguity {
                rejected += 1;
                continue;
            }
            let (m, _, _) = est.measurement(&p, SIZE, &model).unwrap();
            errs.push(Vector3::new(
                m.x - truth.x,
                m.y - truth.y,
                roomba::geometry::wrap_angle(m.yaw - truth.yaw),
            ));
        }
        let emp = sample_cov(&errs);
        assert!(
            rejected < 40,
            "{rejected} of 400 noisy samples were ambiguous"
        );
        for i in 0..3 {
            let ratio = emp[(i, i)] / predicted[(i, i)];
            // 400 samples: the variance estimate is within about +-15 % (2 sigma).
            assert!(
                (0.7..1.4).contains(&ratio),
                "axis {i}: empirical/predicted variance {ratio:.2}"
            );
        }
    }
}

#[test]
fn covariance_grows_with_distance_and_view_angle() {
    let cam = pinhole_camera();
    let est = PoseEstimator::new(&cam).unwrap();
    let model = RawVision::default().validate().unwrap().covariance;
    let cov_at = |t: Isometry3<f64>| {
        let p = TagPose::exact(t);
        est.measurement(&p, SIZE, &model).unwrap().1
    };
    let near = cov_at(tag_pose(1.0, 0.0, 0.0, 0.5, 0.0));
    let far = cov_at(tag_pose(2.5, 0.0, 0.0, 0.5, 0.0));
    let oblique = cov_at(tag_pose(1.0, 0.0, 0.0, 1.2, 0.0));
    assert!(far.trace() > 2.0 * near.trace());
    assert!(
        oblique[(0, 0)] > near[(0, 0)],
        "depth sigma grows at grazing angles"
    );
}

#[test]
fn c_pose_estimate_agrees_with_ippe() {
    let cam = pinhole_camera();
    let mut stage = VisionStage::new(&params(1.0), &cam, TagSizes::uniform(SIZE)).unwrap();
    let t = tag_pose(1.0, 0.05, 0.02, 0.5, 0.1);
    let obs = stage.observe(&render(&cam, &[(5, t)])).unwrap();
    let o = &obs[0];
    let (r, tr, err) = roomba::vision::apriltag::estimate_tag_pose_c(
        &o.detection,
        SIZE,
        cam.fx,
        cam.fy,
        cam.cx,
        cam.cy,
    )
    .unwrap();
    assert!(err.is_finite());
    let c = Isometry3::from_parts(
        Translation3::from(tr),
        UnitQuaternion::from_rotation_matrix(&r),
    );
    assert!((c.translation.vector - t.translation.vector).norm() < POS_TOL);
    assert!(rotation_difference(&c, &t) < 2.0 * ROT_TOL);
}
