//! The lock-step runner: the production stages (vision, EKF, follower, motor model,
//! serial driver) driven in simulated time against the simulator, one control period
//! at a time. Deterministic for a seed; used by `roomba sim --lockstep`, `make demo`
//! and the end-to-end tests.

use super::record::{event, landmarks_record, log_frame, Discard, Sink};
use super::stages::{CameraWatch, ControlStage, ControlStep, EstimatorStage, RunLimits};
use super::trace::{RunOutcome, RunTrace};
use super::PipelineError;
use crate::config::Config;
use crate::drive::MotorCalib;
use crate::geometry::Pose2;
use crate::hw::serial::{Connector, Link, MotorDriver, SerialConnector, SerialError, TickOutcome};
use crate::msg::{PoseEstimate, TagDetections, WheelPwm};
use crate::planning::Waypoint;
use crate::report::run_report::RUN_ENDED;
use crate::report::runlog::from_trace::obstruction_name;
use crate::report::runlog::Record;
use crate::sim::Simulator;
use crate::time::{Stamped, Time};
use crate::vision::{CameraModel, VisionStage};
use opencv::core::Mat;
use std::io;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// How long (wall time) the runner waits for bytes the driver wrote to reach the
/// virtual board through the kernel's pty before declaring the link stuck. The
/// transfer is a kernel copy; this bound only turns a wedged pty into an error.
const PTY_SYNC_TIMEOUT: Duration = Duration::from_secs(2);

/// Everything a simulated run is built from.
pub struct SimSetup<'a> {
    /// Validated configuration (world, stages, `[sim]` truth).
    pub config: &'a Config,
    /// The camera model (`calib/camera.toml`) the vision stage and the renderer use.
    pub camera: CameraModel,
    /// The nominal motor calibration (`calib/motors.toml`).
    pub calib: MotorCalib,
    /// The plan to follow.
    pub plan: Vec<Waypoint>,
}

/// A serial connector that counts the bytes its links send, so the lock-step runner
/// can wait until the virtual board has read them (the pty is a real kernel device).
pub(crate) struct CountingConnector {
    /// The real connector.
    pub(crate) inner: SerialConnector,
    /// Bytes sent by every link it made.
    pub(crate) sent: Arc<AtomicU64>,
}

pub(crate) struct CountingLink<L: Link> {
    inner: L,
    sent: Arc<AtomicU64>,
}

impl<L: Link> Link for CountingLink<L> {
    fn send(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.inner.send(bytes)?;
        self.sent.fetch_add(bytes.len() as u64, Ordering::SeqCst);
        Ok(())
    }

    fn poll_read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        self.inner.poll_read(buf)
    }

    fn emergency_writer(&self) -> Option<Box<dyn io::Write + Send>> {
        self.inner.emergency_writer()
    }
}

impl Connector for CountingConnector {
    type Link = CountingLink<<SerialConnector as Connector>::Link>;
    fn connect(&mut self) -> Result<Self::Link, SerialError> {
        let inner = self.inner.connect()?;
        Ok(CountingLink {
            inner,
            sent: self.sent.clone(),
        })
    }
}

/// The start pose a plan implies: its first waypoint, facing its first heading.
pub fn plan_start(plan: &[Waypoint]) -> Pose2 {
    let yaw = plan.iter().find_map(|w| w.theta).unwrap_or(0.0);
    plan.first()
        .map(|w| Pose2::new(w.x, w.y, yaw))
        .unwrap_or_default()
}

/// Run the plan in the simulator in lock-step; returns the full trace.
pub fn run_lockstep(setup: &SimSetup<'_>) -> Result<RunTrace, PipelineError> {
    run_lockstep_into(setup, &mut Discard)
}

/// How often (simulated time) the lock-step run logs the landmark map, s: often enough
/// for the report's map-over-time animation, rare enough to keep the log small.
const LANDMARK_LOG_PERIOD: f64 = 1.0;

/// Ground truth is logged every this many seconds (50 Hz): 6 mm apart at the top
/// speed, below the 1 cm coverage cell the report sweeps between samples, and an
/// eighth of the 400 Hz physics samples in the log.
const TRUTH_LOG_PERIOD: f64 = 0.02;

/// How often the run logs progress when no waypoint is reached, s.
const PROGRESS_LOG_PERIOD: f64 = 1.0;

/// Run the plan in the simulator in lock-step, streaming every record into `sink` in
/// the order the stages applied it (the caller writes the `Meta` record first);
/// returns the full trace.
pub fn run_lockstep_into(
    setup: &SimSetup<'_>,
    sink: &mut dyn Sink,
) -> Result<RunTrace, PipelineError> {
    let cfg = setup.config;
    let p = &cfg.pipeline;
    let start = plan_start(&setup.plan);
    let mut sim = Simulator::new(cfg)?;
    sim.set_true_pose(start)?;
    let port = sim.attach_megapi(None)?;
    sim.attach_camera(&setup.camera)?;

    let sent = Arc::new(AtomicU64::new(0));
    let connector = CountingConnector {
        inner: SerialConnector::new(&port, cfg.drive.baud),
        sent: sent.clone(),
    };
    let mut driver = MotorDriver::new(&cfg.drive, connector);
    let mut vision = VisionStage::from_config(cfg, &setup.camera)?;
    let mut ekf = EstimatorStage::new(cfg, 0.0, start)?;
    let mut control =
        ControlStage::new(cfg, &setup.calib, &setup.plan, RunLimits::from_config(cfg))?;

    let mut watch = CameraWatch::new(1.0 / cfg.sim.fps);
    let mut trace = RunTrace::new(cfg, &setup.plan, start);
    let mut log = StreamState::default();
    sink.put(Record::TrueTags {
        t: 0.0,
        tags: sim.true_tags().iter().map(|t| (t.id, t.pose)).collect(),
    });
    let period_nanos = (p.period() * 1e9).round() as u64;
    let mut tick: u64 = 0;
    let outcome = loop {
        tick += 1;
        let t = (tick * period_nanos) as f64 * 1e-9;
        sim.advance_to(t)?;
        log.sim(&sim, sink);

        // Sensor data delivered by now, each stamped with its capture time.
        let frames = sim.take_frames();
        let synthesized = sim.take_detections();
        if !frames.is_empty() || !synthesized.is_empty() {
            watch.frame(t);
        }
        for frame in frames {
            let f = &frame.value;
            // A Mat header over the frame's bytes: the stage borrows them, no copy.
            let mat = Mat::new_rows_cols_with_data(f.height as i32, f.width as i32, &f.data)
                .map_err(|e| PipelineError::Stage(format!("frame {}: {e}", f.seq)))?;
            log_frame(sink, p, f.seq, frame.stamp, &mat);
            let det = vision.process(frame.stamp, f.seq, &mat)?;
            apply_detections(&mut ekf, &mut trace, sink, det, t)?;
        }
        for det in synthesized {
            apply_detections(&mut ekf, &mut trace, sink, det, t)?;
        }
        if let Some(e) = watch.check(t) {
            trace.event(t, &e);
            sink.put(event(t, &e));
        }
        let estimate = ekf.tick(t)?;
        trace.estimates.push((t, estimate));
        sink.put(Record::Estimate { t, estimate });

        // Control: hold still until the first fix, then follow.
        let step = control.step(t, &estimate, ekf.fixed(), watch.ok());
        trace.reached = step.reached;
        if ekf.fixed() {
            trace.progress.push((t, step.reached, step.remaining));
        }
        log.progress(t, &step, sink);
        let cmd = step.cmd;
        ekf.control(t, cmd.expected)?;
        trace.commands.push((t, cmd.expected, cmd.pwm));
        sink.put(Record::Command {
            t,
            twist: cmd.expected,
        });
        driver.command(t, cmd.pwm);
        let before = sent.load(Ordering::SeqCst);
        let tick_out = driver.tick(t);
        if let TickOutcome::Sent(pwm) = tick_out {
            trace.sent_pwm.push((t, pwm));
            sink.put(Record::Pwm { t, pwm });
        }
        if sent.load(Ordering::SeqCst) > before {
            sync_board(&mut sim, sent.load(Ordering::SeqCst))?;
        }
        for e in &step.events {
            trace.event(t, e);
            sink.put(event(t, e));
        }
        if t - log.landmarks_at >= LANDMARK_LOG_PERIOD {
            log.landmarks_at = t;
            sink.put(landmarks_record(t, ekf.estimator()));
        }
        if let Some(fault) = driver.fault() {
            break RunOutcome::Aborted(format!("motor driver: {fault}"));
        }
        if let Some(end) = step.end {
            break end;
        }
    };

    // Every exit path: stop frames to the board, then let the robot come to rest.
    let end = sim.now();
    driver.command(end, WheelPwm::STOP);
    let stop_result = driver.stop();
    if stop_result.is_ok() {
        sync_board(&mut sim, sent.load(Ordering::SeqCst))?;
        sink.put(Record::Pwm {
            t: end,
            pwm: WheelPwm::STOP,
        });
    }
    sim.advance(p.settle.max(0.2))?;
    log.sim(&sim, sink);
    trace.finish(&sim, ekf.estimator(), outcome, driver.stats().clone());
    if let Err(e) = &stop_result {
        trace.event(sim.now(), &format!("stop frames not sent: {e}"));
    }
    let t_end = sim.now();
    sink.put(event(t_end, &format!("{RUN_ENDED}{}", trace.outcome)));
    sink.put(landmarks_record(t_end, ekf.estimator()));
    sink.put(Record::Progress {
        t: t_end,
        index: trace.reached.min(trace.plan.len()),
        total: trace.plan.len(),
        remaining_m: trace.progress.last().map_or(0.0, |p| p.2),
    });
    if let Ok(json) = serde_json::to_string(&trace.summary()) {
        sink.put(Record::Stats { t: t_end, json });
    }
    Ok(trace)
}

/// What the lock-step run has already streamed of the simulator's ground truth.
#[derive(Debug, Default)]
pub(crate) struct StreamState {
    /// Truth samples looked at.
    truth: usize,
    /// Time of the last truth sample logged.
    truth_at: Option<Time>,
    /// Collisions logged.
    collisions: usize,
    /// Time of the last landmark record.
    landmarks_at: Time,
    /// Time and count of the last progress record.
    progress: Option<(Time, usize)>,
}

impl StreamState {
    /// Log the truth samples and collisions the simulator produced since last time.
    pub(crate) fn sim(&mut self, sim: &Simulator, sink: &mut dyn Sink) {
        let all = sim.truth();
        for s in &all[self.truth.min(all.len())..] {
            if self
                .truth_at
                .is_none_or(|at| s.time - at >= TRUTH_LOG_PERIOD - 1e-9)
            {
                self.truth_at = Some(s.time);
                sink.put(Record::Truth {
                    t: s.time,
                    pose: s.pose,
                });
            }
        }
        self.truth = all.len();
        for c in &sim.collisions()[self.collisions.min(sim.collisions().len())..] {
            sink.put(Record::Collision {
                t: c.time,
                pose: c.pose,
                with: obstruction_name(&c.with),
            });
        }
        self.collisions = sim.collisions().len();
    }

    /// Log progress when a waypoint is reached, else once per period.
    fn progress(&mut self, t: Time, step: &ControlStep, sink: &mut dyn Sink) {
        let due = match self.progress {
            None => true,
            Some((at, n)) => n != step.reached || t - at >= PROGRESS_LOG_PERIOD,
        };
        if due {
            self.progress = Some((t, step.reached));
            sink.put(Record::Progress {
                t,
                index: step.reached.min(step.total),
                total: step.total,
                remaining_m: if step.remaining.is_finite() {
                    step.remaining
                } else {
                    0.0
                },
            });
        }
    }
}

fn apply_detections(
    ekf: &mut EstimatorStage,
    trace: &mut RunTrace,
    sink: &mut dyn Sink,
    det: Stamped<TagDetections>,
    arrival: Time,
) -> Result<(), PipelineError> {
    let outcomes = ekf.detections(&det)?;
    sink.put(Record::Detections {
        t_capture: det.stamp,
        t_arrival: arrival,
        frame_seq: det.value.frame_seq,
        tags: det.value.tags.clone(),
    });
    trace
        .detections
        .push((det.stamp, arrival, det.value, outcomes));
    Ok(())
}

/// Wait until the virtual board has read every byte the driver wrote (the pty is a
/// kernel device; this makes lock-step runs independent of scheduling).
pub(crate) fn sync_board(sim: &mut Simulator, sent: u64) -> Result<(), PipelineError> {
    let t0 = Instant::now();
    loop {
        sim.poll_megapi();
        let Some(board) = sim.megapi() else {
            return Ok(());
        };
        if !board.is_plugged() || board.stats().bytes_received >= sent {
            return Ok(());
        }
        if t0.elapsed() > PTY_SYNC_TIMEOUT {
            return Err(PipelineError::Stage(format!(
                "virtual MegaPi read {} of {sent} bytes within {:?}",
                board.stats().bytes_received,
                PTY_SYNC_TIMEOUT
            )));
        }
        std::thread::yield_now();
    }
}

/// The pose estimate type the trace keeps, re-exported for the report.
pub type Estimate = PoseEstimate;
