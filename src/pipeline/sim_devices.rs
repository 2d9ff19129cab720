//! The simulator as the devices of a threaded run: a thread that paces the physics
//! against the wall clock (`--speed X`), answers the real serial driver through the
//! virtual MegaPi on its pty, and delivers rendered frames to the camera stage (or
//! synthesized detections to the EKF in fast mode) with the configured delay.

use super::lockstep::StreamState;
use super::record::Sink;
use super::threaded::{
    CameraFeed, Devices, FrameArrival, Newest, SimDevice, SimEnd, StageFaults, Timebase,
};
use super::PipelineError;
use crate::config::Config;
use crate::geometry::Pose2;
use crate::hw::camera::{CameraError, Frame, FrameSource};
use crate::hw::serial::SerialConnector;
use crate::msg::TagDetections;
use crate::sim::{CameraMode, Pacer, Simulator};
use crate::time::{Clock, MonotonicClock, SimClock, Stamped, Time};
use crate::vision::CameraModel;
use crossbeam_channel::{Receiver, RecvTimeoutError};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// Longest wall sleep of the simulator thread between physics catch-ups: short enough
/// that the virtual board reads the driver's bytes within a couple of milliseconds.
const SIM_POLL: Duration = Duration::from_millis(2);

/// Frames rendered but not yet taken by the camera stage (newest kept).
const SIM_FRAME_QUEUE: usize = 2;

/// Simulated time paced against the wall clock: the stages read the simulator's clock
/// and sleep for the wall time the pacer maps a simulated deadline to.
#[derive(Debug, Clone)]
pub struct PacedSimTime {
    /// The simulator's clock (advanced by the simulator thread only).
    sim: SimClock,
    /// The wall clock the pacer maps from.
    wall: MonotonicClock,
    /// Simulated seconds per wall second and the origins.
    pacer: Pacer,
}

impl Timebase for PacedSimTime {
    fn now(&self) -> Time {
        self.sim.now()
    }
    fn wall_until(&self, t: Time) -> Duration {
        let w = self.pacer.wall_until(t, self.wall.now());
        Duration::from_secs_f64(w.clamp(0.0, 3600.0))
    }
}

/// The frames the simulator thread renders, as the camera stage's frame source.
pub struct ChannelFrames {
    /// From the simulator thread.
    rx: Receiver<Stamped<Frame>>,
    /// Longest wait for one frame (wall), as a webcam's read timeout.
    timeout: Duration,
}

impl FrameSource for ChannelFrames {
    fn next_frame(&mut self) -> Result<Option<Stamped<Frame>>, CameraError> {
        match self.rx.recv_timeout(self.timeout) {
            Ok(f) => Ok(Some(f)),
            Err(RecvTimeoutError::Timeout) => Err(CameraError::Timeout {
                source_name: "sim".into(),
                waited: self.timeout.as_secs_f64(),
            }),
            Err(RecvTimeoutError::Disconnected) => Ok(None),
        }
    }
}

/// The simulator thread's state.
struct SimThread {
    /// The simulator.
    sim: Simulator,
    /// Real-time pacing.
    pacer: Pacer,
    /// Wall clock.
    wall: MonotonicClock,
    /// Rendered frames to the camera stage.
    frames: Newest<Stamped<Frame>>,
    /// The motor ports wired to wheels (`[drive] ports`), for the end state.
    cfg_ports: [u8; 4],
}

impl SimDevice for SimThread {
    fn run(
        &mut self,
        stop: &AtomicBool,
        detections: Newest<Stamped<TagDetections>>,
        arrival: &FrameArrival,
        faults: &StageFaults,
        sink: &mut dyn Sink,
    ) -> Result<SimEnd, PipelineError> {
        let mut log = StreamState::default();
        sink.put(crate::report::runlog::Record::TrueTags {
            t: self.sim.now(),
            tags: self
                .sim
                .true_tags()
                .iter()
                .map(|t| (t.id, t.pose))
                .collect(),
        });
        while !stop.load(Ordering::SeqCst) {
            let sleep = self.sim.advance_paced(&self.pacer, self.wall.now())?;
            let now = self.sim.now();
            let frames = self.sim.take_frames();
            let synthesized = self.sim.take_detections();
            // The stall fault: what the camera would have delivered is lost.
            let stalled = faults
                .camera_stall
                .is_some_and(|(a, b)| now >= a && now < b);
            if !stalled {
                if !synthesized.is_empty() {
                    arrival.set(now);
                }
                for f in frames {
                    let image = f.value.to_mat()?;
                    self.frames.push(Stamped::new(
                        f.stamp,
                        Frame {
                            seq: f.value.seq,
                            image,
                        },
                    ));
                }
                for d in synthesized {
                    detections.push(d);
                }
            }
            log.sim(&self.sim, sink);
            std::thread::sleep(Duration::from_secs_f64(sleep).min(SIM_POLL));
        }
        let port_pwm = self
            .cfg_ports
            .iter()
            .map(|&p| (p, self.sim.port_pwm(p)))
            .collect();
        let board_frames = self.sim.megapi().map_or(0, |b| b.stats().frames);
        Ok(SimEnd {
            collisions: self.sim.collisions().len(),
            port_pwm,
            board_frames,
        })
    }
}

/// The simulator's devices for a threaded run at `speed` times real time, the robot
/// placed at `start`.
pub fn sim_devices(
    cfg: &Config,
    camera: &CameraModel,
    start: Pose2,
    speed: f64,
) -> Result<Devices, PipelineError> {
    let mut sim = Simulator::new(cfg)?;
    sim.set_true_pose(start)?;
    let port = sim.attach_megapi(None)?;
    sim.attach_camera(camera)?;
    let wall = MonotonicClock::new();
    let pacer = Pacer::start(speed, &wall, &sim.clock())?;
    let timebase = Arc::new(PacedSimTime {
        sim: sim.clock(),
        wall: wall.clone(),
        pacer,
    });
    let (frames, rx) = Newest::new(SIM_FRAME_QUEUE);
    let camera_feed = match cfg.sim.camera {
        CameraMode::Fast => CameraFeed::Synthesized,
        CameraMode::Render => {
            let timeout = Duration::from_secs_f64(cfg.vision.camera.read_timeout / speed);
            CameraFeed::Source(Box::new(move || {
                Ok(Box::new(ChannelFrames {
                    rx: rx.clone(),
                    timeout,
                }) as Box<dyn FrameSource>)
            }))
        }
    };
    Ok(Devices {
        timebase,
        camera: camera_feed,
        serial: SerialConnector::new(&port, cfg.drive.baud),
        frame_period: 1.0 / cfg.sim.fps,
        sim: Some(Box::new(SimThread {
            sim,
            pacer,
            wall,
            frames,
            cfg_ports: cfg.drive.ports,
        })),
    })
}
