//! The lock-step runner: the production stages (vision, EKF, follower, motor model,
//! serial driver) driven in simulated time against the simulator, one control period
//! at a time. Deterministic for a seed; used by `roomba sim --lockstep`, `make demo`
//! and the end-to-end tests.

use super::trace::{RunOutcome, RunTrace};
use super::PipelineError;
use crate::config::Config;
use crate::control::{FollowStatus, Follower, StopReason};
use crate::drive::{MotorCalib, MotorModel};
use crate::estimation::Estimator;
use crate::geometry::Pose2;
use crate::hw::serial::{Connector, Link, MotorDriver, SerialConnector, SerialError, TickOutcome};
use crate::msg::{PoseEstimate, TagDetections, Twist, WheelPwm};
use crate::planning::Waypoint;
use crate::sim::Simulator;
use crate::time::{Stamped, Time};
use crate::vision::{CameraModel, VisionStage};
use opencv::core::Mat;
use opencv::prelude::*;
use std::io;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// How long (wall time) the runner waits for bytes the driver wrote to reach the
/// virtual board through the kernel's pty before declaring the link stuck. The
/// transfer is a kernel copy; this bound only turns a wedged pty into an error.
const PTY_SYNC_TIMEOUT: Duration = Duration::from_secs(2);

/// Yaw rate of the search turn when localization is lost, rad/s: slow enough for the
/// camera to detect tags sweeping past (a tag stays in view for ~1 s at 0.5 rad/s).
pub const RECOVERY_YAW_RATE: f64 = 0.5;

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
    let mut est = Estimator::new(&cfg.ekf, &cfg.world, 0.0, start)?;
    let mut follower = Follower::new(&cfg.control, &setup.plan)?;
    if let Some(pid) = setup.calib.pid {
        follower.set_gains(pid.position, pid.heading);
    }
    let motor = MotorModel::new(&cfg.drive, &setup.calib);

    let mut trace = RunTrace::new(cfg, &setup.plan, start);
    let period_nanos = (p.period() * 1e9).round() as u64;
    let mut tick: u64 = 0;
    let mut fixed = false;
    let mut stopped_since: Option<Time> = None;
    let mut done_at: Option<Time> = None;
    let outcome = loop {
        tick += 1;
        let t = (tick * period_nanos) as f64 * 1e-9;
        sim.advance_to(t)?;

        // Sensor data delivered by now, each stamped with its capture time.
        for frame in sim.take_frames() {
            let f = &frame.value;
            // The detector borrows the pixels; the vision stage takes an owned Mat.
            let mat: Mat = Mat::new_rows_cols_with_data(f.height as i32, f.width as i32, &f.data)
                .and_then(|m| m.try_clone())
                .map_err(|e| PipelineError::Stage(format!("frame {}: {e}", f.seq)))?;
            let det = vision.process(frame.stamp, f.seq, &mat)?;
            apply_detections(&mut est, &mut trace, det, t)?;
        }
        for det in sim.take_detections() {
            apply_detections(&mut est, &mut trace, det, t)?;
        }
        est.advance_to(t)?;
        let c = est.counters();
        fixed |= c.applied + c.initialized > 0;
        let estimate = est.latest();
        trace.estimates.push((t, estimate));

        // Control: hold still until the first fix, then follow.
        let (twist, status) = if done_at.is_some() {
            (Twist::default(), FollowStatus::Done)
        } else if !fixed {
            if p.first_fix_timeout > 0.0 && t > p.first_fix_timeout {
                break RunOutcome::Aborted(format!(
                    "no localization fix within {} s: no tag seen",
                    p.first_fix_timeout
                ));
            }
            (Twist::default(), FollowStatus::Settling)
        } else {
            let out = follower.process(t, &estimate);
            if let Some(k) = out.reached {
                trace.reached = trace.reached.max(k + 1);
            }
            trace
                .progress
                .push((t, out.progress.index, out.progress.distance_remaining));
            // Lost: turn in place (always safe: the footprint stays inside the
            // robot's circle) until the camera finds a tag and the follower resumes.
            let twist = match out.status {
                FollowStatus::Stopped(StopReason::Uncertain { .. }) => {
                    Twist::new(0.0, 0.0, RECOVERY_YAW_RATE)
                }
                _ => out.twist,
            };
            (twist, out.status)
        };
        let cmd = motor.command(&twist);
        est.set_control(t, cmd.expected)?;
        trace.commands.push((t, cmd.expected, cmd.pwm));
        driver.command(t, cmd.pwm);
        let before = sent.load(Ordering::SeqCst);
        let tick_out = driver.tick(t);
        if let TickOutcome::Sent(pwm) = tick_out {
            trace.sent_pwm.push((t, pwm));
        }
        if sent.load(Ordering::SeqCst) > before {
            sync_board(&mut sim, sent.load(Ordering::SeqCst))?;
        }
        if let Some(fault) = driver.fault() {
            break RunOutcome::Aborted(format!("motor driver: {fault}"));
        }

        match status {
            FollowStatus::Done if done_at.is_none() => {
                done_at = Some(t);
                trace.event(t, "plan complete");
            }
            FollowStatus::Stopped(reason) => {
                let since = *stopped_since.get_or_insert_with(|| {
                    trace.event(t, &format!("follower stopped: {reason}"));
                    t
                });
                if t - since > p.stopped_abort {
                    break RunOutcome::Aborted(format!(
                        "follower stopped for {:.0} s: {reason}",
                        t - since
                    ));
                }
            }
            _ => {
                if stopped_since.take().is_some() {
                    trace.event(t, "follower resumed");
                }
            }
        }
        if let Some(d) = done_at {
            if t - d >= p.settle {
                break RunOutcome::Done;
            }
        }
        if t >= p.timeout {
            break RunOutcome::Timeout;
        }
    };

    // Every exit path: stop frames to the board, then let the robot come to rest.
    let end = sim.now();
    driver.command(end, WheelPwm::STOP);
    let stop_result = driver.stop();
    if stop_result.is_ok() {
        sync_board(&mut sim, sent.load(Ordering::SeqCst))?;
    }
    sim.advance(p.settle.max(0.2))?;
    trace.finish(&sim, &est, outcome, driver.stats().clone());
    if let Err(e) = stop_result {
        trace.event(sim.now(), &format!("stop frames not sent: {e}"));
    }
    Ok(trace)
}

fn apply_detections(
    est: &mut Estimator,
    trace: &mut RunTrace,
    det: Stamped<TagDetections>,
    arrival: Time,
) -> Result<(), PipelineError> {
    let outcomes = est.add_detections(&det)?;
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
