//! `FileCamera` over a video written here with OpenCV `VideoWriter` and over an image
//! folder: every frame comes back, gray, in order, stamped from the frame rate or the
//! sidecar CSV, and the tags rendered into it are still detected after compression.

use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use opencv::core::{Mat, Size, Vector};
use opencv::imgcodecs;
use opencv::imgproc;
use opencv::prelude::*;
use opencv::videoio::{self, VideoWriter};
use roomba::hw::camera::{CameraError, FileCamera, FrameSource};
use roomba::settings::Section;
use roomba::vision::*;
use std::path::Path;

const FRAMES: u64 = 12;

fn frames() -> (CameraModel, Vec<Mat>) {
    let cam = CameraModel::load(Path::new("calib/camera.toml")).unwrap();
    let r = Renderer::new(&cam).unwrap();
    let out = (0..FRAMES)
        .map(|i| {
            let bm = TagBitmap::new(TagFamily::Tag36h11, i as u32).unwrap();
            let t = Isometry3::from_parts(
                Translation3::new(-0.2 + 0.03 * i as f64, 0.0, 1.0),
                UnitQuaternion::from_euler_angles(0.0, 0.3, 0.0),
            );
            r.render(
                170,
                &[SceneTag {
                    bitmap: &bm,
                    size: 0.162,
                    camera_from_tag: t,
                }],
            )
            .unwrap()
        })
        .collect();
    (cam, out)
}

fn stage(cam: &CameraModel) -> VisionStage {
    let p = RawVision::default().validate().unwrap();
    VisionStage::new(&p, cam, TagSizes::uniform(0.162)).unwrap()
}

#[test]
fn video_written_by_videowriter_plays_back() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("run.avi");
    let (cam, imgs) = frames();
    {
        let fourcc = VideoWriter::fourcc('M', 'J', 'P', 'G').unwrap();
        let mut w = VideoWriter::new_with_backend(
            path.to_str().unwrap(),
            videoio::CAP_OPENCV_MJPEG,
            fourcc,
            15.0,
            Size::new(640, 480),
            true,
        )
        .unwrap();
        assert!(w.is_opened().unwrap());
        for g in &imgs {
            let mut bgr = Mat::default();
            imgproc::cvt_color_def(g, &mut bgr, imgproc::COLOR_GRAY2BGR).unwrap();
            w.write(&bgr).unwrap();
        }
        w.release().unwrap();
    }
    let mut s = stage(&cam);
    let mut src = FileCamera::open(&path, None, None).unwrap();
    let mut n = 0;
    while let Some(f) = src.next_frame().unwrap() {
        assert_eq!(f.value.seq, n);
        assert!(
            (f.stamp - n as f64 / 15.0).abs() < 1e-9,
            "stamp from the video's fps"
        );
        assert_eq!(f.value.image.typ(), opencv::core::CV_8UC1);
        let obs = s.observe(&f.value.image).unwrap();
        let ids: Vec<u32> = obs.iter().map(|o| o.detection.id).collect();
        assert_eq!(ids, vec![n as u32], "frame {n}");
        n += 1;
    }
    assert_eq!(n, FRAMES);
    assert!(src.next_frame().unwrap().is_none(), "stays at the end");

    // A sidecar CSV next to the video overrides the frame rate.
    let csv: String = std::iter::once("seq,stamp\n".to_string())
        .chain((0..FRAMES).map(|i| format!("{i},{}\n", 100.0 + 0.07 * i as f64)))
        .collect();
    std::fs::write(dir.path().join("run.avi.csv"), csv).unwrap();
    let mut src = FileCamera::open(&path, None, None).unwrap();
    let f0 = src.next_frame().unwrap().unwrap();
    let f1 = src.next_frame().unwrap().unwrap();
    assert_eq!((f0.stamp, f1.stamp), (100.0, 100.07));
}

#[test]
fn image_folder_plays_back_in_name_order() {
    let dir = tempfile::tempdir().unwrap();
    let (cam, imgs) = frames();
    for (i, g) in imgs.iter().enumerate() {
        let p = dir.path().join(format!("frame_{i:04}.png"));
        assert!(imgcodecs::imwrite(p.to_str().unwrap(), g, &Vector::new()).unwrap());
    }
    std::fs::write(dir.path().join("notes.txt"), "not an image").unwrap();
    let mut s = stage(&cam);
    let mut src = FileCamera::open(dir.path(), Some(10.0), None).unwrap();
    let mut n = 0;
    while let Some(f) = src.next_frame().unwrap() {
        assert!((f.stamp - n as f64 * 0.1).abs() < 1e-9);
        let obs = s.observe(&f.value.image).unwrap();
        assert_eq!(obs.len(), 1);
        assert_eq!(obs[0].detection.id, n as u32);
        n += 1;
    }
    assert_eq!(n, FRAMES);
}

#[test]
fn bad_sources_are_typed_errors() {
    let dir = tempfile::tempdir().unwrap();
    assert!(matches!(
        FileCamera::open(&dir.path().join("missing.avi"), None, None),
        Err(CameraError::Open { .. })
    ));
    assert!(matches!(
        FileCamera::open(dir.path(), None, None),
        Err(CameraError::Open { .. })
    ));
    let junk = dir.path().join("junk.avi");
    std::fs::write(&junk, b"this is not a video").unwrap();
    assert!(FileCamera::open(&junk, None, None).is_err());
    // A corrupt image inside a folder: an error for that frame, not a panic.
    let folder = dir.path().join("imgs");
    std::fs::create_dir(&folder).unwrap();
    std::fs::write(folder.join("a.png"), b"garbage").unwrap();
    let mut src = FileCamera::open(&folder, None, None).unwrap();
    assert!(matches!(
        src.next_frame(),
        Err(CameraError::BadFrame { .. })
    ));
}
