//! The simulator as the devices of a threaded run: a thread that paces the physics
//! against the wall clock (`--speed X`), answers the real serial driver through the
//! virtual MegaPi on its pty, and delivers rendered frames to the camera stage (or
//! synthesized detections to the EKF in fast mode) with the configured delay.
//!
//! Rendering runs on its own thread, off the simulated clock: the physics thread
//! samples the true pose at each capture time and hands it over; the renderer has the
//! whole capture-to-delivery delay to draw it, and delivers it when the simulated
//! camera's timing says (stamp offset and jitter, per-frame delay, losses), drawn
//! through the true camera with the motion blur of its exposure. (In
//! lock-step, rendering inside the physics step is free; in real time it would stall
//! the clock every frame and show up as control-loop jitter.)

use super::lockstep::StreamState;
use super::threaded::{
    CameraFeed, Devices, FrameArrival, Newest, SimDevice, SimEnd, StageFaults, Timebase,
};
use super::PipelineError;
use crate::config::Config;
use crate::geometry::Pose2;
use crate::hw::camera::{CameraError, Frame, FrameSource};
use crate::hw::serial::SerialConnector;
use crate::msg::TagDetections;
use crate::runlog::sink::Sink;
use crate::sim::camera::{Renderer, Scene};
use crate::sim::detections::DetectionErrors;
use crate::sim::timing::{Capture, FrameTiming};
use crate::sim::{CameraMode, Pacer, Simulator};
use crate::time::{Clock, MonotonicClock, SimClock, Stamped, Time};
use crate::vision::CameraModel;
use crate::vision::TagFamily;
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

/// Off-clock rendering (rendered mode): the renderer and the capture schedule.
struct OffClockCamera {
    /// Draws a frame from true poses (the true camera).
    renderer: Renderer,
    /// Capture period, s.
    period: f64,
    /// Exposure time, s (ending at each capture instant).
    exposure: f64,
    /// Stamps, per-frame delays and losses.
    timing: FrameTiming,
    /// Next capture time, s.
    next: Time,
    /// Next frame sequence number.
    seq: u64,
    /// The pacing clock (the renderer waits for delivery times on it).
    timebase: PacedSimTime,
}

/// One capture handed to the renderer: stamp, delivery time, sequence number and the
/// true poses at the start and the end of the exposure.
type CaptureJob = (Time, Time, u64, Pose2, Pose2);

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
    /// Rendered mode: the camera rendered off the clock.
    camera: Option<OffClockCamera>,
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
        sink.put(crate::runlog::Record::TrueTags {
            t: self.sim.now(),
            tags: self
                .sim
                .true_tags()
                .iter()
                .map(|t| (t.id, t.pose))
                .collect(),
        });
        let (cap_tx, cap_rx) = crossbeam_channel::unbounded::<CaptureJob>();
        let mut camera = self.camera.take();
        let mut capture = camera
            .as_mut()
            .map(|c| (c.next, c.period, c.seq, c.exposure, c.timing.clone()));
        let frames = self.frames.clone();
        std::thread::scope(|s| -> Result<(), PipelineError> {
            let render = camera.map(|mut cam| {
                let frames = frames.clone();
                let rx = cap_rx;
                s.spawn(move || render_loop(&mut cam, &rx, &frames, arrival, faults, stop))
            });
            let result = (|| -> Result<(), PipelineError> {
                while !stop.load(Ordering::SeqCst) {
                    let sleep = self.sim.advance_paced(&self.pacer, self.wall.now())?;
                    let now = self.sim.now();
                    // Captures due by now, from the true pose at their time.
                    if let Some((next, period, seq, exposure, timing)) = capture.as_mut() {
                        while *next <= now {
                            let to = truth_at(&self.sim, *next);
                            let from = truth_at(&self.sim, *next - *exposure);
                            if let Capture::Delivered { stamp, delivery } = timing.capture(*next) {
                                let _ = cap_tx.send((stamp, delivery, *seq, from, to));
                            }
                            *seq += 1;
                            *next += *period;
                        }
                    }
                    let synthesized = self.sim.take_detections();
                    // The stall fault: what the camera would have delivered is lost.
                    let stalled = faults
                        .camera_stall
                        .is_some_and(|(a, b)| now >= a && now < b);
                    if !stalled {
                        if !synthesized.is_empty() {
                            arrival.set(now);
                        }
                        for d in synthesized {
                            detections.push(d);
                        }
                    }
                    log.sim(&self.sim, sink);
                    std::thread::sleep(Duration::from_secs_f64(sleep).min(SIM_POLL));
                }
                Ok(())
            })();
            drop(cap_tx);
            if let Some(h) = render {
                match h.join() {
                    Ok(r) => r?,
                    Err(_) => return Err(PipelineError::Stage("the sim renderer panicked".into())),
                }
            }
            result
        })?;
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

/// The true pose at `t` (the physics sample at or before it).
fn truth_at(sim: &Simulator, t: Time) -> Pose2 {
    let all = sim.truth();
    let k = all.partition_point(|s| s.time <= t);
    match k {
        0 => sim.true_pose(),
        k => all[k - 1].pose,
    }
}

/// The renderer thread: draw each capture as it is handed over, deliver it at its
/// capture time + delay (newest kept), mark its arrival for the stall watch.
fn render_loop(
    cam: &mut OffClockCamera,
    rx: &Receiver<CaptureJob>,
    frames: &Newest<Stamped<Frame>>,
    arrival: &FrameArrival,
    faults: &StageFaults,
    stop: &AtomicBool,
) -> Result<(), PipelineError> {
    let mut pending: std::collections::VecDeque<(Time, Stamped<Frame>)> = Default::default();
    loop {
        // Deliver what is due.
        let now = cam.timebase.now();
        while pending.front().is_some_and(|(d, _)| *d <= now) {
            if let Some((_, f)) = pending.pop_front() {
                let stalled = faults
                    .camera_stall
                    .is_some_and(|(a, b)| now >= a && now < b);
                if !stalled {
                    arrival.set(now);
                    frames.push(f);
                }
            }
        }
        if stop.load(Ordering::SeqCst) {
            return Ok(());
        }
        let wait = match pending.front() {
            Some((d, _)) => cam.timebase.wall_until(*d).min(SIM_POLL),
            None => SIM_POLL,
        };
        match rx.recv_timeout(wait) {
            Ok((t, delivery, seq, from, to)) => {
                let data = cam.renderer.render_moving(&from, &to)?;
                let c = cam.renderer.camera();
                let image = crate::vision::tag::gray_mat_from_pixels(
                    c.width as i32,
                    c.height as i32,
                    &data,
                )
                .map_err(|e| PipelineError::Stage(format!("sim frame {seq}: {e}")))?;
                pending.push_back((delivery, Stamped::new(t, Frame { seq, image })));
            }
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => {
                if pending.is_empty() {
                    return Ok(());
                }
            }
        }
    }
}

/// The simulator's devices for a threaded run at `speed` times real time, the robot
/// put down by hand near `start` (the estimator starts at `start` itself).
pub fn sim_devices(
    cfg: &Config,
    camera: &CameraModel,
    start: Pose2,
    speed: f64,
) -> Result<Devices, PipelineError> {
    let mut sim = cfg.simulator()?;
    sim.place_robot(start)?;
    devices_of(sim, cfg, camera, speed)
}

/// [`sim_devices`] with the robot exactly at `pose` (where a resumed run left it).
pub fn sim_devices_at(
    cfg: &Config,
    camera: &CameraModel,
    pose: Pose2,
    speed: f64,
) -> Result<Devices, PipelineError> {
    let mut sim = cfg.simulator()?;
    sim.set_true_pose(pose)?;
    devices_of(sim, cfg, camera, speed)
}

fn devices_of(
    mut sim: Simulator,
    cfg: &Config,
    camera: &CameraModel,
    speed: f64,
) -> Result<Devices, PipelineError> {
    let port = sim.attach_megapi(None)?;
    // Fast mode: the simulator synthesizes detections in its step. Rendered mode: the
    // frames are drawn off the clock (see the module note), not inside the step.
    if cfg.sim.camera == CameraMode::Fast {
        sim.attach_camera(camera)?;
    }
    let wall = MonotonicClock::new();
    let pacer = Pacer::start(speed, &wall, &sim.clock())?;
    let timebase = Arc::new(PacedSimTime {
        sim: sim.clock(),
        wall: wall.clone(),
        pacer,
    });
    let (frames, rx) = Newest::new(SIM_FRAME_QUEUE);
    let off_clock = match cfg.sim.camera {
        CameraMode::Fast => None,
        CameraMode::Render => {
            let p = &cfg.sim;
            let scene = Scene::new(sim.world(), p.wall_height, p.obstacle_height);
            Some(OffClockCamera {
                renderer: Renderer::new(
                    &p.camera_truth.true_camera(camera)?,
                    &scene,
                    TagFamily::Tag36h11,
                    p.blur,
                    p.pixel_noise,
                    p.seed,
                )?,
                period: 1.0 / p.fps,
                exposure: p.camera_truth.exposure,
                timing: FrameTiming::new(p),
                next: 0.0,
                seq: 0,
                timebase: (*timebase).clone(),
            })
        }
    };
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
    // Rendered mode: the real detector runs in the pipeline's detector stage, which
    // adds the simulated detector's errors (fast mode: the synthesiser adds them).
    let detection_errors = match cfg.sim.camera {
        CameraMode::Fast => None,
        CameraMode::Render => Some(DetectionErrors::new(
            cfg.sim.detection,
            cfg.sim.seed,
            sim.world(),
            camera,
            &cfg.vision,
        )?),
    };
    Ok(Devices {
        timebase,
        camera: camera_feed,
        detection_errors,
        serial: SerialConnector::new(&port, cfg.drive.baud),
        frame_period: 1.0 / cfg.sim.fps,
        sim: Some(Box::new(SimThread {
            sim,
            pacer,
            wall,
            frames,
            camera: off_clock,
            cfg_ports: cfg.drive.ports,
        })),
    })
}
