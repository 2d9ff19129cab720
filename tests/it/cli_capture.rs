//! `roomba capture --chessboard DIR` on a rendered video of a board held still at
//! several places (as a folder of frames, `--camera-source`): it keeps each still, new
//! view once, skips the moving and repeated frames, and `roomba calibrate camera` fits
//! the intrinsics from what it saved.

use crate::vision_calibration::views;
use opencv::core::Vector;
use opencv::imgcodecs;
use roomba::calibration::chessboard::Board;
use roomba::vision::CameraModel;
use std::path::Path;
use std::process::Command;

#[test]
fn capture_keeps_still_new_views_and_they_calibrate() {
    let truth = CameraModel::load(Path::new("calib/camera.toml")).unwrap();
    let board = Board::parse("9x6", 0.025).unwrap();
    let distinct = views(&truth, &board, 14);
    let dir = tempfile::tempdir().unwrap();
    let frames = dir.path().join("frames");
    std::fs::create_dir(&frames).unwrap();
    // Each view held for three frames (moving in, still, still), as a hand holds a board.
    let mut n = 0;
    for v in &distinct {
        for _ in 0..3 {
            let p = frames.join(format!("frame_{n:04}.png"));
            assert!(imgcodecs::imwrite(p.to_str().unwrap(), v, &Vector::new()).unwrap());
            n += 1;
        }
    }
    let out = dir.path().join("views");
    let o = Command::new(env!("CARGO_BIN_EXE_roomba"))
        .args(["capture", "--board", "9x6", "--views", "50", "--chessboard"])
        .arg(&out)
        .arg("--camera-source")
        .arg(&frames)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let saved: Vec<_> = std::fs::read_dir(&out)
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .collect();
    // At most one per distinct view (never a repeat), and most of them.
    assert!(
        (8..=distinct.len()).contains(&saved.len()),
        "{} views saved of {} distinct\n{stdout}",
        saved.len(),
        distinct.len()
    );
    assert!(
        stdout.contains(&format!("captured {} views", saved.len())),
        "{stdout}"
    );

    let cal = dir.path().join("camera.toml");
    let o = Command::new(env!("CARGO_BIN_EXE_roomba"))
        .args([
            "calibrate",
            "camera",
            "--board",
            "9x6",
            "--square",
            "0.025",
            "--images",
        ])
        .arg(&out)
        .arg("-o")
        .arg(&cal)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let got = CameraModel::load(&cal).unwrap();
    assert!(
        (got.fx - truth.fx).abs() / truth.fx < 0.02,
        "fx {} vs {}",
        got.fx,
        truth.fx
    );
}

#[test]
fn capture_refuses_bad_flags_before_opening_the_camera() {
    let dir = tempfile::tempdir().unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_roomba"))
        .args([
            "capture",
            "--views",
            "0",
            "--camera-source",
            "/nonexistent",
            "--chessboard",
        ])
        .arg(dir.path().join("v"))
        .output()
        .unwrap();
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("--views"), "{e}");
}
