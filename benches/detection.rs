//! Detection benchmarks on rendered 640x480 frames with 1, 4 and 8 tags at decimate 1
//! and 2: the whole vision stage (detect, batched undistort, IPPE + polish, measurement
//! with covariance) against the bare C detector call on the same frames; and per-tag
//! pose: the stage's path, its parts and the bare OpenCV call vs apriltag's
//! `estimate_tag_pose`.
//!
//! Run: `cargo bench --bench detection`. Compare medians within one run; on a loaded
//! machine prefer `overhead_interleaved` (stage minus bare C, measured back to back)
//! and `overhead_interleaved_cpu` (the same in thread CPU time, which other processes
//! on the machine do not inflate; the detector runs on the calling thread at the
//! default `nthreads = 1`). The interleaved benches also print their overhead as the
//! median per-sample ratio to the bare time of the same iterations
//! (`overhead_interleaved_cpu/8tags/dec2: overhead +9.4 % ...`): that is the figure to
//! compare with the 10 % target.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use opencv::calib3d;
use opencv::core::{no_array, Mat, Point2d, Point3d, Vec3d, Vector};
use opencv::imgproc;
use opencv::prelude::*;
use roomba::settings::Section;
use roomba::vision::apriltag::estimate_tag_pose_c;
use roomba::vision::*;
use std::hint::black_box;
use std::path::Path;
use std::time::{Duration, Instant};

const SIZE: f64 = 0.162;

/// CPU time consumed by the calling thread.
fn thread_cpu_now() -> Duration {
    match nix::time::clock_gettime(nix::time::ClockId::CLOCK_THREAD_CPUTIME_ID) {
        Ok(t) => Duration::new(t.tv_sec() as u64, t.tv_nsec() as u32),
        Err(e) => panic!("CLOCK_THREAD_CPUTIME_ID: {e}"),
    }
}

/// Per iteration, `stage` time minus `bare` time on `clock`, summed over `iters`.
/// Noise can make the sum negative; it is floored at 1 ns per iteration (criterion
/// rejects zero), which can only overstate the overhead.
fn interleaved(
    iters: u64,
    clock: fn() -> Duration,
    bare: impl FnMut(),
    stage: impl FnMut(),
) -> Duration {
    interleaved_ratio(iters, clock, bare, stage, &mut Vec::new())
}

/// [`interleaved`], also recording the sample's `stage / bare - 1` in `ratios`: the
/// overhead as a fraction of the bare time measured in the same iterations, so a
/// machine that slows down between benches moves neither side alone.
fn interleaved_ratio(
    iters: u64,
    clock: fn() -> Duration,
    mut bare: impl FnMut(),
    mut stage: impl FnMut(),
    ratios: &mut Vec<f64>,
) -> Duration {
    let (mut bare_ns, mut stage_ns): (i128, i128) = (0, 0);
    for _ in 0..iters {
        let t0 = clock();
        bare();
        let t1 = clock();
        stage();
        let t2 = clock();
        bare_ns += (t1 - t0).as_nanos() as i128;
        stage_ns += (t2 - t1).as_nanos() as i128;
    }
    if bare_ns > 0 {
        ratios.push(stage_ns as f64 / bare_ns as f64 - 1.0);
    }
    Duration::from_nanos((stage_ns - bare_ns).max(iters as i128) as u64)
}

/// Bench `name/label`: `stage` after the bare detector on `view` in every iteration, in
/// thread CPU time (`interleaved_ratio`), then print its median overhead ratio.
fn overhead_cpu(
    g: &mut criterion::BenchmarkGroup<'_, criterion::measurement::WallTime>,
    name: &str,
    label: &str,
    bare: &mut Detector,
    view: &GrayImage<'_>,
    mut stage: impl FnMut(),
) {
    let mut ratios = Vec::new();
    g.bench_function(BenchmarkId::new(name, label), |b| {
        b.iter_custom(|iters| {
            interleaved_ratio(
                iters,
                thread_cpu_now,
                || {
                    black_box(bare.detect_count(view).expect("detect"));
                },
                &mut stage,
                &mut ratios,
            )
        })
    });
    report_ratio(&format!("{name}/{label}"), &mut ratios);
}

/// Print the median of the per-sample overhead ratios of bench `name`.
fn report_ratio(name: &str, ratios: &mut [f64]) {
    ratios.sort_by(f64::total_cmp);
    if let Some(m) = ratios.get(ratios.len() / 2) {
        println!(
            "{name}: overhead {:+.1} % of the bare detector (median of {} samples)",
            100.0 * m,
            ratios.len()
        );
    }
}

/// `f` timed in this thread's CPU time (the machine is shared: other processes do
/// not inflate it).
fn cpu_iter<R>(b: &mut criterion::Bencher, mut f: impl FnMut() -> R) {
    b.iter_custom(|iters| {
        let t0 = thread_cpu_now();
        for _ in 0..iters {
            black_box(f());
        }
        thread_cpu_now() - t0
    })
}

/// Wall-clock time since an arbitrary origin.
fn wall_now() -> Duration {
    use std::sync::OnceLock;
    static ORIGIN: OnceLock<Instant> = OnceLock::new();
    ORIGIN.get_or_init(Instant::now).elapsed()
}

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
            g.bench_function(BenchmarkId::new("stage_gray_view", &label), |b| {
                b.iter(|| black_box(stage.process_gray(0.0, 0, &view).expect("process")))
            });
            // The stage's extra time over the bare call, measured back to back in every
            // iteration so load from other processes hits both alike: per iteration,
            // (stage on the gray Mat) - (bare C), summed; compare its median with
            // `bare_c`. The `_cpu` variant counts this thread's CPU time only.
            // Each also prints the median per-sample ratio to the bare time of the same
            // iterations (`report_ratio`).
            for (name, clock) in [
                ("overhead_interleaved", wall_now as fn() -> Duration),
                ("overhead_interleaved_cpu", thread_cpu_now),
            ] {
                let mut ratios = Vec::new();
                g.bench_function(BenchmarkId::new(name, &label), |b| {
                    b.iter_custom(|iters| {
                        interleaved_ratio(
                            iters,
                            clock,
                            || {
                                black_box(bare.detect_count(&view).expect("detect"));
                            },
                            || {
                                black_box(stage.process(0.0, 0, &gray).expect("process"));
                            },
                            &mut ratios,
                        )
                    })
                });
                report_ratio(&format!("{name}/{label}"), &mut ratios);
            }
            // The floor of any stage built on OpenCV's IPPE: the detector and
            // solvePnPGeneric(IPPE_SQUARE) per tag on its corners (OpenCV undistorts
            // them inside, as in the stage), nothing else.
            let ippe_in = IppeInputs::new(&cam);
            let (mut rv, mut tv) = (Vector::new(), Vector::new());
            let mut floor_det = Detector::new(&p.detector).expect("detector");
            overhead_cpu(
                &mut g,
                "overhead_opencv_floor_cpu",
                &label,
                &mut bare,
                &view,
                || {
                    let dets = floor_det.detect(&view).expect("detect");
                    let imgs: Vec<Vector<Point2d>> = dets
                        .iter()
                        .map(|d| d.corners.iter().map(|p| Point2d::new(p.x, p.y)).collect())
                        .collect();
                    opencv_ippe_all(&ippe_in, &imgs, &mut rv, &mut tv);
                },
            );
            // The stage without the pose polish (`polish_iterations = 0`).
            let mut fast = VisionStage::new(
                &VisionParams {
                    polish_iterations: 0,
                    ..p.clone()
                },
                &cam,
                TagSizes::uniform(SIZE),
            )
            .expect("stage");
            overhead_cpu(
                &mut g,
                "overhead_unpolished_cpu",
                &label,
                &mut bare,
                &view,
                || {
                    black_box(fast.process(0.0, 0, &gray).expect("process"));
                },
            );
            g.bench_function(BenchmarkId::new("bare_c_cpu", &label), |b| {
                cpu_iter(b, || bare.detect_count(&view).expect("detect"))
            });
            // Control for the interleaved method: a second bare detector in the stage's
            // place. Its median is what interleaving alone adds (cache, allocator),
            // ~0 if the method is sound (floored at 1 ns per iteration like the others).
            let mut other = Detector::new(&p.detector).expect("detector");
            overhead_cpu(
                &mut g,
                "overhead_null_cpu",
                &label,
                &mut bare,
                &view,
                || {
                    black_box(other.detect_count(&view).expect("detect"));
                },
            );
        }
    }
    g.finish();
}

/// The fixed inputs of the bare OpenCV IPPE call as the stage makes it: K, the
/// camera's distortion (the corners are the detector's), the tag's object points.
struct IppeInputs {
    k: Mat,
    dist: Mat,
    object: Vector<Point3d>,
}

impl IppeInputs {
    fn new(cam: &CameraModel) -> IppeInputs {
        IppeInputs {
            k: cam.camera_matrix_mat().expect("K"),
            dist: cam.dist_coeffs_mat().expect("distortion"),
            object: tag_corners(SIZE)
                .iter()
                .map(|c| Point3d::new(c.x, c.y, c.z))
                .collect(),
        }
    }
}

/// OpenCV's `solvePnPGeneric(SOLVEPNP_IPPE_SQUARE)` alone on every tag's ideal
/// corners, both solutions, no polish, on reused output buffers.
fn opencv_ippe_all(
    inp: &IppeInputs,
    imgs: &[Vector<Point2d>],
    rv: &mut Vector<Vec3d>,
    tv: &mut Vector<Vec3d>,
) {
    for img in imgs {
        black_box(
            calib3d::solve_pnp_generic(
                &inp.object,
                img,
                &inp.k,
                &inp.dist,
                rv,
                tv,
                false,
                calib3d::SolvePnPMethod::SOLVEPNP_IPPE_SQUARE,
                &no_array(),
                &no_array(),
                &mut no_array(),
            )
            .expect("solvePnPGeneric"),
        );
    }
}

/// The stage's pose path for one frame: one batched undistort, IPPE for every tag,
/// then per tag polish + measurement with covariance, on reused buffers.
fn stage_path(
    est: &PoseEstimator,
    scratch: &mut PnpScratch,
    corners: &[[nalgebra::Vector2<f64>; 4]],
    model: &CovarianceModel,
) {
    let tags = corners.iter().map(|c| (c, SIZE));
    let poses = est
        .solve_all(scratch, tags, Pixels::Distorted, model.pixel_noise)
        .expect("solve");
    for tp in poses {
        black_box(est.measurement(&tp.expect("pose"), SIZE, model));
    }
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
    // Thread CPU time throughout (`cpu_iter`).
    // The stage's path: one batched undistort for the frame, IPPE (both solutions) for
    // every tag, then per tag the default polish + measurement/covariance, on reused
    // buffers.
    let corners: Vec<[nalgebra::Vector2<f64>; 4]> =
        obs.iter().map(|o| o.detection.corners).collect();
    let mut scratch = PnpScratch::new();
    g.bench_function("stage_path", |b| {
        cpu_iter(b, || {
            stage_path(&est, &mut scratch, &corners, &model);
        })
    });
    // The same without the polish (`polish_iterations = 0`).
    let unpolished = PoseEstimator::new(&cam).expect("estimator").with_polish(0);
    g.bench_function("stage_path_unpolished", |b| {
        cpu_iter(b, || {
            stage_path(&unpolished, &mut scratch, &corners, &model);
        })
    });
    // The same with fresh buffers and one undistort call per tag (the `&self` API).
    g.bench_function("allocating_path", |b| {
        cpu_iter(b, || {
            for c in &corners {
                let ideal = est.undistort(c).expect("undistort");
                let tp = est.solve(&ideal, SIZE, model.pixel_noise).expect("solve");
                let tp = tp.expect("pose");
                black_box(est.measurement(&tp, SIZE, &model));
            }
        })
    });
    // The parts, to see where the time goes.
    g.bench_function("part_undistort_batched", |b| {
        cpu_iter(b, || {
            black_box(
                est.undistort_all(&mut scratch, &corners)
                    .expect("undistort"),
            )
        })
    });
    g.bench_function("part_undistort_per_tag", |b| {
        cpu_iter(b, || {
            for c in &corners {
                black_box(est.undistort(c).expect("undistort"));
            }
        })
    });
    g.bench_function("part_ippe_polish", |b| {
        cpu_iter(b, || {
            let tags = corners.iter().map(|c| (c, SIZE));
            let poses = est.solve_all(&mut scratch, tags, Pixels::Distorted, model.pixel_noise);
            black_box(poses.expect("solve"));
        })
    });
    // OpenCV's solvePnPGeneric(IPPE_SQUARE) alone, both solutions, no polish, on
    // buffers reused across calls: the floor of the OpenCV path.
    let ippe_in = IppeInputs::new(&cam);
    let imgs: Vec<Vector<Point2d>> = corners
        .iter()
        .map(|i| i.iter().map(|p| Point2d::new(p.x, p.y)).collect())
        .collect();
    let mut rv: Vector<Vec3d> = Vector::new();
    let mut tv: Vector<Vec3d> = Vector::new();
    g.bench_function("part_opencv_solvepnp_generic", |b| {
        cpu_iter(b, || {
            opencv_ippe_all(&ippe_in, &imgs, &mut rv, &mut tv);
        })
    });
    // What the stage's path adds to the OpenCV calls it makes (batched undistort,
    // polish, measurement, conversions), interleaved in thread CPU time as in
    // `overhead_interleaved_cpu`: per iteration (stage path) - (solvePnPGeneric alone).
    g.bench_function("stage_path_over_opencv_ippe_cpu", |b| {
        b.iter_custom(|iters| {
            interleaved(
                iters,
                thread_cpu_now,
                || {
                    opencv_ippe_all(&ippe_in, &imgs, &mut rv, &mut tv);
                },
                || {
                    stage_path(&est, &mut scratch, &corners, &model);
                },
            )
        })
    });
    // The same two paths as the stage runs them: right after a detection (decimate 2,
    // the tightest budget), which leaves the caches full of the detector's data. Only
    // the pose path is timed. Compare with `stage_path` and
    // `part_opencv_solvepnp_generic`, run hot: the difference is the cold-cache cost,
    // almost all of it in OpenCV.
    let mut detector = Detector::new(&params(2.0).detector).expect("detector");
    let view = GrayImage::new(640, 480, gray.data_bytes().expect("bytes")).expect("view");
    let mut after_detect = |b: &mut criterion::Bencher, f: &mut dyn FnMut()| {
        b.iter_custom(|iters| {
            let mut total = Duration::ZERO;
            for _ in 0..iters {
                black_box(detector.detect_count(&view).expect("detect"));
                let t0 = thread_cpu_now();
                f();
                total += thread_cpu_now() - t0;
            }
            total
        })
    };
    g.bench_function("stage_path_after_detect", |b| {
        after_detect(b, &mut || {
            stage_path(&est, &mut scratch, &corners, &model);
        })
    });
    g.bench_function("opencv_solvepnp_generic_after_detect", |b| {
        after_detect(b, &mut || {
            opencv_ippe_all(&ippe_in, &imgs, &mut rv, &mut tv);
        })
    });
    let poses: Vec<TagPose> = obs.iter().map(|o| o.pose.expect("pose")).collect();
    g.bench_function("part_measurement", |b| {
        cpu_iter(b, || {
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
            d
        })
        .collect();
    g.bench_function("apriltag_estimate_tag_pose", |b| {
        cpu_iter(b, || {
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
