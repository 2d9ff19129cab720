//! Helpers shared by the integration tests: images of a tag rendered by the product's
//! own renderer through the default camera calibration.

use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use opencv::core::{Mat, Vector};
use opencv::imgcodecs;
use roomba::vision::*;
use std::path::Path;

/// Tag `id` (36h11, the config's 0.162 m) at `(x, 0, z)` in the camera frame, turned by
/// `yaw` rad about the camera's vertical axis, on a mid-grey background.
pub fn tag_image(id: u32, x: f64, z: f64, yaw: f64) -> Mat {
    let cam = CameraModel::load(Path::new("calib/camera.toml")).unwrap();
    let bm = TagBitmap::new(TagFamily::Tag36h11, id).unwrap();
    let t = Isometry3::from_parts(
        Translation3::new(x, 0.0, z),
        UnitQuaternion::from_euler_angles(0.0, yaw, 0.0),
    );
    Renderer::new(&cam)
        .unwrap()
        .render(
            170,
            &[SceneTag {
                bitmap: &bm,
                size: 0.162,
                camera_from_tag: t,
            }],
        )
        .unwrap()
}

/// Write `img` as a PNG (or whatever the extension says).
pub fn write_image(path: &Path, img: &Mat) {
    assert!(imgcodecs::imwrite(path.to_str().unwrap(), img, &Vector::new()).unwrap());
}

/// A camera-source folder: `n` copies of tag 3 (a tag of config.toml) 0.8 m ahead.
pub fn tag_frames(dir: &Path, n: usize) {
    let img = tag_image(3, 0.0, 0.8, 0.3);
    for i in 0..n {
        write_image(&dir.join(format!("f_{i:03}.png")), &img);
    }
}
