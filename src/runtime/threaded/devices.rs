//! The devices a threaded run drives (`Devices`): the clock, the camera feed, the
//! motor board's port and, in simulation, the simulator thread.

use super::sim::SimDevice;
use super::timebase::Timebase;
use crate::hw::camera::{CameraError, FrameSource};
use crate::hw::serial::SerialConnector;
use std::sync::Arc;

/// Where the camera frames come from.
pub enum CameraFeed {
    /// A frame source, (re)opened by this factory (with backoff after failures).
    Source(Box<dyn FnMut() -> Result<Box<dyn FrameSource>, CameraError> + Send>),
    /// The simulator synthesizes the detections (fast mode): no camera or detector
    /// thread; the devices push into the detection queue themselves.
    Synthesized,
}

/// The devices a threaded run drives: the real robot's or the simulator's.
pub struct Devices {
    /// The clock every stage stamps and waits with.
    pub timebase: Arc<dyn Timebase>,
    /// The camera.
    pub camera: CameraFeed,
    /// The motor board's serial port.
    pub serial: SerialConnector,
    /// The camera's frame period, s (the stall watch's unit).
    pub frame_period: f64,
    /// The simulator thread when simulating: it is given the detection queue (fast
    /// mode) and a record sink, and runs until told to stop.
    pub sim: Option<Box<dyn SimDevice>>,
    /// The simulated detector's errors (misses, false and wrong detections), applied
    /// by the detector stage after the real detector (rendered simulation only).
    pub detection_errors: Option<crate::sim::detections::DetectionErrors>,
}
