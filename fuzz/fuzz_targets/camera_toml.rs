//! Fuzz target: `calib/camera.toml` parsing and validation.
#![no_main]

use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let text = String::from_utf8_lossy(data);
    let _ = roomba::vision::CameraModel::parse(&text, Path::new("fuzz/camera.toml"));
});
