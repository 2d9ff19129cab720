//! Chessboard calibration on boards rendered through a known camera: the intrinsics
//! come back within 1 %, `roomba calibrate camera` writes a loadable file keeping the
//! mount, and too few usable views are refused without touching the output.

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use opencv::core::{Mat, Rect, Scalar, Size, Vector, CV_8UC1};
use opencv::imgcodecs;
use opencv::imgproc;
use roomba::app::calibrate_camera::{run_camera, CameraArgs};
use roomba::calibration::chessboard::{calibrate, find_corners, Board};
use roomba::vision::{CameraModel, Renderer};
use std::path::Path;

/// Required relative accuracy of fx, fy, cx, cy (the figure).
const REL_TOL: f64 = 0.01;
/// Board picture pixels per square.
const SQUARE_PX: i32 = 40;

/// The board picture: (cols+1) x (rows+1) squares, black at the top-left, with a
/// one-square white margin.
fn board_image(b: &Board) -> Mat {
    let (nx, ny) = (b.cols + 1, b.rows + 1);
    let mut m = Mat::new_rows_cols_with_default(
        (ny + 2) * SQUARE_PX,
        (nx + 2) * SQUARE_PX,
        CV_8UC1,
        Scalar::all(255.0),
    )
    .unwrap();
    for j in 0..ny {
        for i in 0..nx {
            if (i + j) % 2 == 0 {
                let r = Rect::new(
                    (1 + i) * SQUARE_PX,
                    (1 + j) * SQUARE_PX,
                    SQUARE_PX,
                    SQUARE_PX,
                );
                imgproc::rectangle(&mut m, r, Scalar::all(0.0), -1, imgproc::LINE_8, 0).unwrap();
            }
        }
    }
    m
}

/// `n` views of the board from varied positions and angles, as gray frames.
pub(crate) fn views(cam: &CameraModel, b: &Board, n: usize) -> Vec<Mat> {
    let r = Renderer::new(cam).unwrap();
    let pic = board_image(b);
    let s = b.square;
    // Picture corners in the board frame (object points start at the first inner corner).
    let (x0, y0) = (-2.0 * s, -2.0 * s);
    let (x1, y1) = (f64::from(b.cols) * s + s, f64::from(b.rows) * s + s);
    let centre = Vector3::new((x0 + x1) / 2.0, (y0 + y1) / 2.0, 0.0);
    (0..n)
        .map(|k| {
            let a = k as f64 * 2.399; // golden-angle spread
            let tilt_x = 0.45 * a.sin();
            let tilt_y = 0.45 * (1.3 * a).cos();
            let dist = 0.55 + 0.1 * (0.7 * a).sin();
            let u = 0.12 * (1.7 * a).cos();
            let v = 0.08 * (2.3 * a).sin();
            let rot = UnitQuaternion::from_euler_angles(tilt_x, tilt_y, 0.1 * a.sin());
            let t = Vector3::new(u, v, dist) - rot * centre;
            let pose = Isometry3::from_parts(Translation3::from(t), rot);
            let corners = [
                Vector3::new(x0, y0, 0.0),
                Vector3::new(x1, y0, 0.0),
                Vector3::new(x1, y1, 0.0),
                Vector3::new(x0, y1, 0.0),
            ]
            .map(|c| (pose * Point3::from(c)).coords);
            let mut canvas = r.blank_canvas(200).unwrap();
            assert!(r.draw_plane(&mut canvas, &pic, &corners).unwrap());
            r.finish(&canvas).unwrap()
        })
        .collect()
}

#[test]
fn calibration_recovers_intrinsics_within_1_percent() {
    let truth = CameraModel::load(Path::new("calib/camera.toml")).unwrap();
    let board = Board::parse("9x6", 0.025).unwrap();
    let imgs = views(&truth, &board, 16);
    let found: Vec<_> = imgs
        .iter()
        .filter_map(|g| find_corners(g, &board).unwrap())
        .collect();
    assert!(found.len() >= 12, "only {} boards found", found.len());
    let cal = calibrate(&found, &board, Size::new(640, 480), 8).unwrap();
    for (name, got, want) in [
        ("fx", cal.fx, truth.fx),
        ("fy", cal.fy, truth.fy),
        ("cx", cal.cx, truth.cx),
        ("cy", cal.cy, truth.cy),
    ] {
        let rel = (got - want).abs() / want;
        assert!(
            rel < REL_TOL,
            "{name}: {got:.2} vs {want:.2} ({:.2} %)",
            rel * 100.0
        );
    }
    assert!(cal.rms < 0.5, "RMS {:.3} px", cal.rms);
    assert!(
        (cal.distortion[0] - truth.distortion[0]).abs() < 0.03,
        "k1 {:?}",
        cal.distortion
    );
}

#[test]
fn calibrate_command_writes_the_file_and_refuses_too_few_views() {
    let truth = CameraModel::load(Path::new("calib/camera.toml")).unwrap();
    let board = Board::parse("9x6", 0.025).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let imgs_dir = dir.path().join("imgs");
    std::fs::create_dir(&imgs_dir).unwrap();
    for (i, g) in views(&truth, &board, 12).iter().enumerate() {
        let p = imgs_dir.join(format!("view_{i:02}.png"));
        assert!(imgcodecs::imwrite(p.to_str().unwrap(), g, &Vector::new()).unwrap());
    }
    // A prior calibration with a distinctive mount: the mount must survive.
    let prior = dir.path().join("camera.toml");
    let mut raw = truth.to_raw();
    raw.mount.z = 0.137;
    raw.measured = false;
    std::fs::write(&prior, CameraModel::new(&raw).unwrap().to_toml().unwrap()).unwrap();
    let args = CameraArgs {
        images: imgs_dir.clone(),
        board: "9x6".into(),
        square: 0.025,
        output: prior.clone(),
        camera: None,
        min_views: 8,
    };
    run_camera(&args).unwrap();
    let out = CameraModel::load(&prior).unwrap();
    assert_eq!(out.mount.z, 0.137);
    assert!(
        out.measured,
        "`roomba calibrate camera` writes measured = true"
    );
    assert!((out.fx - truth.fx).abs() / truth.fx < REL_TOL);
    assert!(out.rms.is_some());
    let leftovers: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().contains(".tmp"))
        .collect();
    assert!(leftovers.is_empty(), "temporary file left behind");

    // Too few usable views: a clear error, and the output is not touched.
    let before = std::fs::read_to_string(&prior).unwrap();
    let args = CameraArgs {
        min_views: 20,
        ..args
    };
    let e = run_camera(&args).unwrap_err().to_string();
    assert!(e.contains("usable view") && e.contains("20"), "{e}");
    assert_eq!(std::fs::read_to_string(&prior).unwrap(), before);
}
