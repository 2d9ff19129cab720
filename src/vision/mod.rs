//! AprilTag detection, camera model and tag pose measurements (pure library).

mod config;

pub use config::{RawVision, VisionParams};
