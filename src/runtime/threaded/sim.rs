//! The simulator stage: the `SimDevice` a simulated run is given as its devices, the
//! state it ends in (`SimEnd`), and the loop that runs it on its own thread.

use super::channels::{FrameArrival, Newest};
use super::faults::StageFaults;
use super::stage::StageReport;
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

/// What the simulator stage is given (by value: the device owns the detection queue
/// handle for as long as it runs).
pub(super) struct SimLoop<'a> {
    /// Set by the runner after the driver's stop frames and the settle time.
    pub stop: &'a AtomicBool,
    /// The detection queue (fast mode pushes synthesized detections into it).
    pub detections: Newest<Stamped<TagDetections>>,
    /// Where the simulated camera reports frame arrivals.
    pub arrival: &'a FrameArrival,
    /// Deliberate faults (the camera stall is the simulator's).
    pub faults: &'a StageFaults,
}

/// The simulator stage: run the device until told to stop.
pub(super) fn sim_loop(
    dev: &mut dyn SimDevice,
    ctx: SimLoop<'_>,
    sink: &mut dyn Sink,
) -> Result<StageReport, PipelineError> {
    let SimLoop {
        stop,
        detections,
        arrival,
        faults,
    } = ctx;
    let end = dev.run(stop, detections, arrival, faults, sink)?;
    let mut rep = StageReport::default();
    rep.counters.insert("collisions", end.collisions as u64);
    rep.sim = Some(end);
    Ok(rep)
}
