//! `roomba detect`: text and JSON output on rendered images, and an unreadable file
//! reported with a non-zero exit while the other images are still processed.

use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use opencv::core::Vector;
use opencv::imgcodecs;
use roomba::vision::*;
use std::path::Path;
use std::process::Command;

fn write_tag_image(path: &Path, id: u32) {
    let cam = CameraModel::load(Path::new("calib/camera.toml")).unwrap();
    let bm = TagBitmap::new(TagFamily::Tag36h11, id).unwrap();
    let t = Isometry3::from_parts(
        Translation3::new(0.1, 0.0, 1.0),
        UnitQuaternion::from_euler_angles(0.0, 0.5, 0.0),
    );
    let img = Renderer::new(&cam)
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
    assert!(imgcodecs::imwrite(path.to_str().unwrap(), &img, &Vector::new()).unwrap());
}

fn roomba() -> Command {
    Command::new(env!("CARGO_BIN_EXE_roomba"))
}

#[test]
fn detect_prints_tags_and_reports_unreadable_files() {
    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("good.png");
    write_tag_image(&good, 17);
    let missing = dir.path().join("missing.png");
    let junk = dir.path().join("junk.png");
    std::fs::write(&junk, b"not a png").unwrap();

    let out = roomba()
        .args(["detect", "--config", "config.toml"])
        .arg(&missing)
        .arg(&good)
        .arg(&junk)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success(),
        "unreadable files make the exit code non-zero"
    );
    assert!(stdout.contains("good.png: 1 tag(s)"), "{stdout}");
    assert!(
        stdout.contains("tag 17") && stdout.contains("base_link"),
        "{stdout}"
    );
    assert!(
        stderr.contains("missing.png") && stderr.contains("junk.png"),
        "{stderr}"
    );

    let out = roomba()
        .args(["detect", "--json", "--decimate", "1"])
        .arg(&good)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let tag = &v[0]["tags"][0];
    assert_eq!(tag["id"], 17);
    assert_eq!(tag["corners"].as_array().unwrap().len(), 4);
    let z = tag["camera_pose"]["translation"][2].as_f64().unwrap();
    assert!((z - 1.0).abs() < 0.02, "depth {z}");
    // Camera at x = 0.09 m on the robot, looking forward: the tag is ~1.09 m ahead.
    let x = tag["base_link"]["x"].as_f64().unwrap();
    assert!((x - 1.09).abs() < 0.02, "base_link x {x}");

    let out = roomba()
        .args(["detect", "--decimate", "0.2"])
        .arg(&good)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("quad_decimate"));
}
