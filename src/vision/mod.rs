//! AprilTag detection, camera model and tag pose measurements (pure library).

#[allow(unsafe_code)] // the one exception: the wrapper over the C detector
pub mod apriltag;
pub mod camera;
mod config;
pub mod error;
pub mod pose;
pub mod render;
pub mod stage;
pub mod tag;
pub mod view;

pub use apriltag::{Detection, Detector, DetectorParams, GrayImage, TagFamily};
pub use camera::{CameraModel, Mount, RawCamera};
pub use config::{
    CameraSourceParams, CovarianceModel, Fourcc, RawCameraSource, RawVision, VisionParams,
};
pub use error::VisionError;
pub use pose::{Pixels, PnpScratch, PoseEstimator, TagPose};
pub use render::{Renderer, SceneTag};
pub use stage::{Observation, Rejection, TagSizes, VisionStage};
pub use tag::{tag_corners, tag_frame_from_floor, TagBitmap};
pub use view::{LookTarget, ViewPredictor};
