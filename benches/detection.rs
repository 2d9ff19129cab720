//! Detection benchmarks on rendered 640x480 frames with 1, 4 and 8 tags at decimate 1
//! and 2: the whole vision stage (detect, undistort, IPPE + refinement, measurement
//! with covariance) against the bare C detector call on the same frames; and per-tag
//! pose: OpenCV IPPE path vs apriltag's `estimate_tag_pose`.
//!
//! Run: `cargo bench --bench detection`. Compare medians within one run; on a loaded
//! machine prefer `overhead_interleaved` (stage minus bare C, measured back to back).

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use opencv::calib3d;
use opencv::core::{no_array, Mat, Point2d, Point3d, Vector};
use opencv::imgproc;
use opencv::prelude::*;
use roomba::config::Section;
use roomba::vision::apriltag::{estimate_tag_pose_c, homography_from_corners};
use roomba::vision::*;
use std::hint::black_box;
use std::path::Path;
use std::time::{Duration, Instant};

const SIZE: f64 = 0.162;

/// Eight tags in a 4x2 grid about 1.3 m away, each turned a little differently.
fn scene(n: usize) -> Vec<(u32, Isometry3<f64>)> {
    (0..n)
        .map(|i| {
            let col = (i % 4) as f64;
            let row = (i / 4) as f64;
            let t = Translation3::new(-0.57 + 0.38 * col, -0.17 + 0.34 * row, 1.3 + 0.05 * col);
            let r = UnitQuaternion::from_euler_angles(0.1 * (row - 0.5), 0.35 - 0.2 * col, 0.0);
            (i as u32 * 11, Isometry3::from_parts(t, r))
        })
        .collect()
}

fn frame(cam: &CameraModel, n: usize) -> Mat {
    let tags = scene(n);
    let bitmaps: Vec<TagBitmap> = tags
        .iter()
        .map(|(id, _)| TagBitmap::new(TagFamily::Tag36h11, *id).expect("bitmap"))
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
    Renderer::new(cam)
        .expect("renderer")
        .render(170, &scene)
        .expect("render")
}

fn params(decimate: f64) -> VisionParams {
    RawVision {
        quad_decimate: decimate,
        ..RawVision::default()
    }
    .validate()
    .expect("params")
}

fn bench_stage(c: &mut Criterion) {
    let cam = CameraModel::load(Path::new("calib/camera.toml")).expect("calib/camera.toml");
    let mut g = c.benchmark_group("detect");
    g.sample_size(20)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(3));
    for n in [1usize, 4, 8] {
        let gray = frame(&cam, n);
        let mut bgr = Mat::default();
        imgproc::cvt_color_def(&gray, &mut bgr, imgproc::COLOR_GRAY2BGR).expect("bgr");
        for decimate in [1.0, 2.0] {
            let p = params(decimate);
            let mut stage = VisionStage::new(&p, &cam, TagSizes::uniform(SIZE)).expect("stage");
            let got = stage
                .process(0.0, 0, &gray)
                .expect("process")
                .value
                .tags
                .len();
            assert_eq!(
                got, n,
                "{n} tags at decimate {decimate}: only {got} measured"
            );
            let mut bare = Detector::new(&p.detector).expect("detector");
            let view = GrayImage::new(640, 480, gray.data_bytes().expect("bytes")).expect("view");
            let label = format!("{n}tags/dec{decimate}");
            g.bench_function(BenchmarkId::new("bare_c", &label), |b| {
                b.iter(|| black_box(bare.detect_count(&view).expect("detect")))
            });
            g.bench_function(BenchmarkId::new("stage_gray", &label), |b| {
                b.iter(|| black_box(stage.process(0.0, 0, &gray).expect("process")))
            });
            g.bench_function(BenchmarkId::new("stage_bgr", &label), |b| {
                b.iter(|| black_box(stage.process(0.0, 0, &bgr).expect("process")))
            });
            // The stage's extra time over the bare call, measured back to back in every
            // iteration so load from other processes hits both alike: per iteration,
            // (stage on gray) - (bare C), summed; compare its median with `bare_c`.
            g.bench_function(BenchmarkId::new("overhead_interleaved", &label), |b| {
                b.iter_custom(|iters| {
                    let mut extra: i128 = 0;
                    for _ in 0..iters {
                        let t0 = Instant::now();
                        black_box(bare.detect_count(&view).expect("detect"));
                        let t1 = Instant::now();
                        black_box(stage.process(0.0, 0, &gray).expect("process"));
                        let t2 = Instant::now();
                        extra += (t2 - t1).as_nanos() as i128 - (t1 - t0).as_nanos() as i128;
                    }
                    // Noise can make a sample's sum negative; it is floored at 1 ns per
                    // iteration (criterion rejects zero), which can only overstate.
                    Duration::from_nanos(extra.max(iters as i128) as u64)
                })
            });
        }
    }
    g.finish();
}

fn bench_pose(c: &mut Criterion) {
    let cam = CameraModel::load(Path::new("calib/camera.toml")).expect("calib/camera.toml");
    let gray = frame(&cam, 8);
    let p = params(1.0);
    let mut stage = VisionStage::new(&p, &cam, TagSizes::uniform(SIZE)).expect("stage");
    let obs = stage.observe(&gray).expect("observe");
    assert_eq!(obs.len(), 8);
    let est = PoseEstimator::new(&cam).expect("estimator");
    let model = p.covariance;
    let mut g = c.benchmark_group("pose_per_tag");
    g.sample_size(30)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(2));
    // Each iteration handles all 8 tags: divide the medians by 8 for per-tag figures.
    // Per tag: undistort + IPPE (both solutions) + refinement + measurement/covariance.
    g.bench_function("opencv_ippe_full", |b| {
        b.iter(|| {
            for o in &obs {
                let ideal = est.undistort(&o.detection.corners).expect("undistort");
                let tp = est.solve(&ideal, SIZE, model.pixel_noise).expect("solve");
                let tp = tp.expect("pose");
                black_box(est.measurement(&tp, SIZE, &model));
            }
        })
    });
    // The parts, to see where the time goes.
    let ideals: Vec<_> = obs.iter().map(|o| o.ideal_corners).collect();
    g.bench_function("part_undistort", |b| {
        b.iter(|| {
            for o in &obs {
                black_box(est.undistort(&o.detection.corners).expect("undistort"));
            }
        })
    });
    g.bench_function("part_ippe_refine", |b| {
        b.iter(|| {
            for i in &ideals {
                black_box(est.solve(i, SIZE, model.pixel_noise).expect("solve"));
            }
        })
    });
    // OpenCV's solvePnPGeneric(IPPE_SQUARE) alone, both solutions, no refinement.
    let k = cam.camera_matrix_mat().expect("K");
    let no_dist = Mat::default();
    let obj: Vector<Point3d> = tag_corners(SIZE)
        .iter()
        .map(|c| Point3d::new(c.x, c.y, c.z))
        .collect();
    let imgs: Vec<Vector<Point2d>> = ideals
        .iter()
        .map(|i| i.iter().map(|p| Point2d::new(p.x, p.y)).collect())
        .collect();
    g.bench_function("part_opencv_solvepnp_generic", |b| {
        b.iter(|| {
            for img in &imgs {
                let mut rv: Vector<Mat> = Vector::new();
                let mut tv: Vector<Mat> = Vector::new();
                black_box(
                    calib3d::solve_pnp_generic(
                        &obj,
                        img,
                        &k,
                        &no_dist,
                        &mut rv,
                        &mut tv,
                        false,
                        calib3d::SolvePnPMethod::SOLVEPNP_IPPE_SQUARE,
                        &no_array(),
                        &no_array(),
                        &mut no_array(),
                    )
                    .expect("solvePnPGeneric"),
                );
            }
        })
    });
    let poses: Vec<TagPose> = obs.iter().map(|o| o.pose.expect("pose")).collect();
    g.bench_function("part_measurement", |b| {
        b.iter(|| {
            for tp in &poses {
                black_box(est.measurement(tp, SIZE, &model));
            }
        })
    });
    // The apriltag C pose (homography + orthogonal iteration) on the same corners.
    let undistorted: Vec<Detection> = obs
        .iter()
        .map(|o| {
            let mut d = o.detection;
            d.corners = o.ideal_corners;
            d.homography = homography_from_corners(&d.corners).expect("homography");
            d
        })
        .collect();
    g.bench_function("apriltag_estimate_tag_pose", |b| {
        b.iter(|| {
            for d in &undistorted {
                black_box(
                    estimate_tag_pose_c(d, SIZE, cam.fx, cam.fy, cam.cx, cam.cy).expect("pose"),
                );
            }
        })
    });
    g.finish();
}

criterion_group!(benches, bench_stage, bench_pose);
criterion_main!(benches);
