//! AprilTag detection, camera model and tag pose measurements (pure library).

pub mod apriltag;
pub mod camera;
mod config;
pub mod error;
pub mod render;
pub mod tag;

pub use apriltag::{Detection, Detector, DetectorParams, GrayImage, TagFamily};
pub use camera::{CameraModel, Mount, RawCamera};
pub use config::{RawVision, VisionParams};
pub use error::VisionError;
pub use render::{Renderer, SceneTag};
pub use tag::{tag_corners, tag_frame_from_floor, TagBitmap};
