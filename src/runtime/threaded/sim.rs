//! The simulator stage: the `SimDevice` a simulated run is given as its devices and
//! the state it ends in (`SimEnd`).

use super::channels::{FrameArrival, Newest};
use super::faults::StageFaults;
use crate::msg::TagDetections;
use crate::runlog::sink::Sink;
use crate::runtime::PipelineError;
use crate::time::Stamped;
use std::sync::atomic::AtomicBool;

/// The simulator as the devices of a threaded run (see `runtime::sim_devices`).
pub trait SimDevice: Send {
    /// Run until `stop` is set, pacing the simulation against the wall clock, feeding
    /// frames to the camera feed and synthesized detections to `detections`,
    /// streaming ground truth and collisions into `sink`. Returns the collisions seen.
    fn run(
        &mut self,
        stop: &AtomicBool,
        detections: Newest<Stamped<TagDetections>>,
        arrival: &FrameArrival,
        faults: &StageFaults,
        sink: &mut dyn Sink,
    ) -> Result<SimEnd, PipelineError>;
}

/// The simulator's state when its thread ended.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SimEnd {
    /// Contacts with walls or obstacles.
    pub collisions: usize,
    /// The PWM the virtual board was applying to each wired port at the end, `(port,
    /// pwm)`: all zero when the run stopped the wheels.
    pub port_pwm: Vec<(u8, i16)>,
    /// Frames the virtual board decoded.
    pub board_frames: u64,
}
