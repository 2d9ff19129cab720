//! `roomba detect`: text and JSON output on rendered images, and an unreadable file
//! reported with a non-zero exit while the other images are still processed.

use crate::support::{tag_image, write_image};
use opencv::core::Vector;
use opencv::imgcodecs;
use std::path::Path;
use std::process::Command;

fn write_tag_image(path: &Path, id: u32) {
    write_image(path, &tag_image(id, 0.1, 1.0, 0.5));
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

#[test]
fn detect_works_on_images_of_any_size() {
    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("good.png");
    write_tag_image(&good, 17);
    let img = imgcodecs::imread(good.to_str().unwrap(), imgcodecs::IMREAD_GRAYSCALE).unwrap();
    // Half size, same aspect: poses from the scaled intrinsics, said so.
    let half = dir.path().join("half.png");
    let mut small = opencv::core::Mat::default();
    opencv::imgproc::resize(
        &img,
        &mut small,
        opencv::core::Size::new(320, 240),
        0.0,
        0.0,
        opencv::imgproc::INTER_AREA,
    )
    .unwrap();
    assert!(imgcodecs::imwrite(half.to_str().unwrap(), &small, &Vector::new()).unwrap());
    // Another aspect (799x533, an ordinary photo's): ids and corners, no pose, a note.
    let photo = dir.path().join("photo.png");
    let mut odd = opencv::core::Mat::default();
    opencv::imgproc::resize(
        &img,
        &mut odd,
        opencv::core::Size::new(799, 533),
        0.0,
        0.0,
        opencv::imgproc::INTER_LINEAR,
    )
    .unwrap();
    assert!(imgcodecs::imwrite(photo.to_str().unwrap(), &odd, &Vector::new()).unwrap());
    let out = roomba()
        .args(["detect", "--config", "config.toml"])
        .arg(&half)
        .arg(&photo)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("half.png: 1 tag(s)"), "{stdout}");
    assert!(stdout.contains("scaled by 0.5000"), "{stdout}");
    assert!(stdout.contains("photo.png: 1 tag(s)"), "{stdout}");
    assert!(
        stdout.contains("another aspect") && stdout.contains("no pose"),
        "{stdout}"
    );
    assert_eq!(stdout.matches("tag 17").count(), 2, "{stdout}");
    // The half-size image still gives the 1 m pose (one base_link line), the photo none.
    assert_eq!(stdout.matches("base_link").count(), 1, "{stdout}");
}
