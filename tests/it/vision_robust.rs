//! Frames that must give no detections and no panics: empty, uniform, noise, heavy blur,
//! garbage shapes, wrong sizes and pixel types, tags cut by the image border.

use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use opencv::core::{Mat, Point, Scalar, Size, CV_16UC1, CV_8UC1, CV_8UC3};
use opencv::imgproc;
use opencv::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use roomba::settings::Section;
use roomba::vision::*;
use std::path::Path;

fn stage(decimate: f64) -> (VisionStage, CameraModel) {
    let cam = CameraModel::load(Path::new("calib/camera.toml")).unwrap();
    let raw = RawVision {
        quad_decimate: decimate,
        ..RawVision::default()
    };
    let s = VisionStage::new(&raw.validate().unwrap(), &cam, TagSizes::uniform(0.162)).unwrap();
    (s, cam)
}

fn gray(value: f64) -> Mat {
    Mat::new_rows_cols_with_default(480, 640, CV_8UC1, Scalar::all(value)).unwrap()
}

fn noise(rng: &mut ChaCha8Rng) -> Mat {
    let mut m = gray(0.0);
    for p in m.data_bytes_mut().unwrap() {
        *p = rng.gen();
    }
    m
}

#[test]
fn empty_and_misshapen_frames_are_errors_not_panics() {
    let (mut s, _) = stage(2.0);
    assert!(s.observe(&Mat::default()).is_err());
    let small = Mat::new_rows_cols_with_default(240, 320, CV_8UC1, Scalar::all(0.0)).unwrap();
    let e = s.observe(&small).unwrap_err().to_string();
    assert!(e.contains("320x240") && e.contains("640x480"), "{e}");
    let deep = Mat::new_rows_cols_with_default(480, 640, CV_16UC1, Scalar::all(0.0)).unwrap();
    assert!(s.observe(&deep).is_err());
}

#[test]
fn uniform_noise_and_garbage_frames_give_nothing() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    for decimate in [1.0, 2.0] {
        let (mut s, _) = stage(decimate);
        for v in [0.0, 1.0, 128.0, 254.0, 255.0] {
            assert!(s.observe(&gray(v)).unwrap().is_empty(), "uniform {v}");
        }
        for _ in 0..10 {
            let n = noise(&mut rng);
            assert!(s.observe(&n).unwrap().is_empty(), "noise");
            let mut blurred = Mat::default();
            imgproc::gaussian_blur_def(&n, &mut blurred, Size::new(0, 0), 2.0).unwrap();
            assert!(s.observe(&blurred).unwrap().is_empty(), "blurred noise");
        }
        // Garbage: random filled rectangles, circles and thick lines, black and white.
        for _ in 0..10 {
            let mut m = gray(rng.gen_range(0.0..255.0));
            for _ in 0..40 {
                let c = Scalar::all(if rng.gen() { 0.0 } else { 255.0 });
                let p = Point::new(rng.gen_range(0..640), rng.gen_range(0..480));
                let q = Point::new(rng.gen_range(0..640), rng.gen_range(0..480));
                match rng.gen_range(0..3) {
                    0 => {
                        imgproc::rectangle_points(&mut m, p, q, c, -1, imgproc::LINE_8, 0).unwrap()
                    }
                    1 => {
                        imgproc::circle(&mut m, p, rng.gen_range(2..60), c, -1, imgproc::LINE_8, 0)
                            .unwrap()
                    }
                    _ => imgproc::line(&mut m, p, q, c, rng.gen_range(1..12), imgproc::LINE_8, 0)
                        .unwrap(),
                }
            }
            assert!(s.observe(&m).unwrap().is_empty(), "garbage shapes");
        }
    }
}

#[test]
fn blurred_and_clipped_tags_never_give_a_wrong_id() {
    let (mut s, cam) = stage(2.0);
    let r = Renderer::new(&cam).unwrap();
    let bm = TagBitmap::new(TagFamily::Tag36h11, 42).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    for i in 0..30 {
        // From well inside the image to half off its edge.
        let x = -0.9 + 1.8 * (i as f64) / 29.0;
        let t = Isometry3::from_parts(
            Translation3::new(x, rng.gen_range(-0.3..0.3), rng.gen_range(0.6..2.5)),
            UnitQuaternion::from_euler_angles(
                0.0,
                rng.gen_range(-0.8..0.8),
                rng.gen_range(-0.5..0.5),
            ),
        );
        let frame = r
            .render(
                170,
                &[SceneTag {
                    bitmap: &bm,
                    size: 0.162,
                    camera_from_tag: t,
                }],
            )
            .unwrap();
        let sigma = rng.gen_range(0.5..6.0);
        let mut blurred = Mat::default();
        imgproc::gaussian_blur_def(&frame, &mut blurred, Size::new(0, 0), sigma).unwrap();
        for f in [&frame, &blurred] {
            for o in s.observe(f).unwrap() {
                assert_eq!(o.detection.id, 42, "frame {i}: false id");
            }
        }
    }
}

#[test]
fn colour_frames_are_converted() {
    let (mut s, cam) = stage(2.0);
    let bm = TagBitmap::new(TagFamily::Tag36h11, 9).unwrap();
    let t = Isometry3::from_parts(
        Translation3::new(0.0, 0.0, 1.0),
        UnitQuaternion::from_euler_angles(0.0, 0.4, 0.0),
    );
    let g = Renderer::new(&cam)
        .unwrap()
        .render(
            170,
            &[SceneTag {
                bitmap: &bm,
                size: 0.162,
                camera_from_tag: t,
            }],
        )
        .unwrap();
    let mut bgr = Mat::default();
    imgproc::cvt_color_def(&g, &mut bgr, imgproc::COLOR_GRAY2BGR).unwrap();
    assert_eq!(bgr.typ(), CV_8UC3);
    let obs = s.observe(&bgr).unwrap();
    assert_eq!(obs.len(), 1);
    assert_eq!(obs[0].detection.id, 9);
}
