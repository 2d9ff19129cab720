//! The lock-step runner: the production stages (vision, EKF, follower, motor model,
//! serial driver) driven in simulated time against the simulator, one control period
//! at a time. Deterministic for a seed; used by `roomba sim --lockstep`, `make demo`
//! and the end-to-end tests.

use super::stages::{CameraWatch, ControlStage, ControlStep, EstimatorStage, RunLimits};
use super::PipelineError;
use super::RunOutcome;
use crate::config::Config;
use crate::drive::MotorCalib;
use crate::geometry::Pose2;
use crate::hw::serial::{CountingConnector, MotorDriver, SerialConnector, TickOutcome};
use crate::metrics::summary::{RunData, RunInfo, RunSummary, RUN_ENDED};
use crate::msg::{TagDetections, WheelPwm};
use crate::planning::PlanFile;
use crate::planning::Waypoint;
use crate::runlog::sink::{event, landmarks_record, log_frame, ChannelSink, Sink};
use crate::runlog::{Level, Record, Resumed};
use crate::sim::Simulator;
use crate::time::{Stamped, Time};
use crate::vision::CameraModel;
use opencv::core::Mat;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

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
    /// The run this one resumes (`--resume`): start from its map, pose and progress.
    pub resume: Option<Resumed>,
    /// End the run at this simulated time as if interrupted (`--stop-after`), s.
    pub stop_after: Option<f64>,
}

/// The start pose a plan implies: its first waypoint, facing its first heading.
pub fn plan_start(plan: &[Waypoint]) -> Pose2 {
    let yaw = plan.iter().find_map(|w| w.theta).unwrap_or(0.0);
    plan.first()
        .map(|w| Pose2::new(w.x, w.y, yaw))
        .unwrap_or_default()
}

/// Where the estimator starts: where the run resumed left its estimate, else the
/// plan's start.
pub fn start_pose(resume: Option<&Resumed>, plan: &[Waypoint]) -> Pose2 {
    resume.map_or_else(|| plan_start(plan), |r| r.estimate.pose)
}

/// A lock-step run kept in memory: how it ended and every record it produced.
#[derive(Debug, Clone)]
pub struct LockstepRun {
    /// How it ended.
    pub outcome: RunOutcome,
    /// The records, in the order the stages applied them (no `Meta`).
    pub records: Vec<Record>,
}

impl LockstepRun {
    /// The run's records gathered for its figures (`setup` is the one it ran).
    pub fn data(&self, setup: &SimSetup<'_>) -> RunData {
        let plan = PlanFile {
            lines: (2..setup.plan.len() + 2).collect(),
            waypoints: setup.plan.clone(),
        };
        let info = RunInfo {
            mode: "sim-lockstep".into(),
            seed: Some(setup.config.sim.seed),
            started: String::new(),
            resumed: setup.resume.clone(),
        };
        RunData::from_records(
            PathBuf::from("lockstep"),
            setup.config.clone(),
            Some(plan),
            info,
            &self.records,
        )
    }

    /// The run's figures: the one summary, from its records.
    pub fn summary(&self, setup: &SimSetup<'_>) -> RunSummary {
        self.data(setup).run_summary()
    }
}

/// Run the plan in the simulator in lock-step into an in-memory sink.
pub fn run_lockstep(setup: &SimSetup<'_>) -> Result<LockstepRun, PipelineError> {
    let mut records = Vec::new();
    let outcome = run_into(setup, None, &mut records)?;
    Ok(LockstepRun { outcome, records })
}

/// [`run_lockstep`] with the robot put down at `true_start` rather than exactly at
/// the plan's start (a placement error by hand). The filter still starts at the
/// plan's start, as on the robot: only the tags can tell it where it is.
pub fn run_lockstep_placed(
    setup: &SimSetup<'_>,
    true_start: Pose2,
) -> Result<LockstepRun, PipelineError> {
    let mut records = Vec::new();
    let outcome = run_into(setup, Some(true_start), &mut records)?;
    Ok(LockstepRun { outcome, records })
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

/// [`run_lockstep_into`] with `sink` fed on a recorder thread, so serializing and
/// compressing the log (most of a fast run's cost) runs beside the simulation
/// instead of inside its loop. The records and their order are the same.
pub fn run_lockstep_recorded<S: Sink + Send>(
    setup: &SimSetup<'_>,
    sink: &mut S,
) -> Result<RunOutcome, PipelineError> {
    let (tx, rx) = crossbeam_channel::unbounded();
    std::thread::scope(|s| {
        let recorder = s.spawn(move || super::threaded::recorder::recorder_loop(rx, sink));
        // The sender is dropped when the run returns, which ends the recorder.
        let outcome = run_lockstep_into(setup, &mut ChannelSink::new(tx));
        if recorder.join().is_err() {
            return Err(PipelineError::Stage("the recorder thread panicked".into()));
        }
        outcome
    })
}

/// Run the plan in the simulator in lock-step, streaming every record into `sink` in
/// the order the stages applied it (the caller writes the `Meta` record first);
/// returns how the run ended.
pub fn run_lockstep_into(
    setup: &SimSetup<'_>,
    sink: &mut dyn Sink,
) -> Result<RunOutcome, PipelineError> {
    run_into(setup, None, sink)
}

/// The lock-step run, the robot truly at `placed` (default: the plan's start).
fn run_into(
    setup: &SimSetup<'_>,
    placed: Option<Pose2>,
    sink: &mut dyn Sink,
) -> Result<RunOutcome, PipelineError> {
    let cfg = setup.config;
    let p = &cfg.pipeline;
    // The filter's start comes from the plan (or where the run resumed left its
    // estimate), never from the simulator's truth.
    let resume = setup.resume.as_ref();
    let start = start_pose(resume, &setup.plan);
    let mut sim = cfg.simulator()?;
    // Put down by hand near the plan's start (or where a test says); the estimator
    // starts at the start itself. A resumed robot is where the run before left it.
    let left = resume
        .and_then(|r| r.true_pose)
        .map(|[x, y, yaw]| Pose2::new(x, y, yaw));
    match placed.or(left) {
        Some(p) => sim.set_true_pose(p)?,
        None => {
            sim.place_robot(start)?;
        }
    }
    let port = sim.attach_megapi(None)?;
    sim.attach_camera(&setup.camera)?;

    let sent = Arc::new(AtomicU64::new(0));
    let connector = CountingConnector {
        inner: SerialConnector::new(&port, cfg.drive.baud),
        sent: sent.clone(),
    };
    let mut driver = MotorDriver::new(&cfg.drive, connector);
    // The virtual board dies with the process, but the path is the robot's: a panic
    // writes the stop frames here as it does in `roomba run`.
    crate::hw::serial::install_panic_stop(driver.stop_handle());
    let mut vision = cfg.vision_stage(&setup.camera)?;
    let mut ekf = match resume {
        Some(r) => EstimatorStage::resumed(cfg, 0.0, r)?,
        None => EstimatorStage::new(cfg, 0.0, start)?,
    };
    let limits = RunLimits {
        stop_after: setup.stop_after,
        ..RunLimits::from_config(cfg, &setup.plan)
    };
    let mut control =
        ControlStage::new(cfg, &setup.calib, Some(&setup.camera), &setup.plan, limits)?;
    if let Some(r) = resume {
        control.resume(r, &setup.plan)?;
    }

    let mut watch = CameraWatch::new(1.0 / cfg.sim.fps);
    let mut reached;
    let mut remaining = 0.0;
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
            let mut det = vision.process(frame.stamp, f.seq, &mat)?;
            // The simulated detector's misses, false and wrong detections.
            sim.corrupt_detections(&mut det)?;
            apply_detections(&mut ekf, sink, det, t)?;
        }
        for det in synthesized {
            apply_detections(&mut ekf, sink, det, t)?;
        }
        if let Some(e) = watch.check(t) {
            sink.put(event(t, &e));
        }
        let estimate = ekf.tick(t)?;
        sink.put(Record::Estimate { t, estimate });

        // Control: hold still until the first fix, then follow.
        let step = control.step(t, &estimate, ekf.fixed(), watch.ok());
        reached = step.reached;
        if ekf.fixed() {
            remaining = step.remaining;
        }
        log.progress(t, &step, sink);
        let cmd = step.cmd;
        ekf.control(t, cmd.expected)?;
        sink.put(Record::Command {
            t,
            twist: cmd.expected,
        });
        driver.command(t, cmd.pwm);
        let before = sent.load(Ordering::SeqCst);
        let tick_out = driver.tick(t);
        if let TickOutcome::Sent(pwm) = tick_out {
            sink.put(Record::Pwm { t, pwm });
        }
        if sent.load(Ordering::SeqCst) > before {
            sim.require_synced(sent.load(Ordering::SeqCst), PTY_SYNC_TIMEOUT)?;
        }
        for e in &step.events {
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
        sim.require_synced(sent.load(Ordering::SeqCst), PTY_SYNC_TIMEOUT)?;
        sink.put(Record::Pwm {
            t: end,
            pwm: WheelPwm::STOP,
        });
    }
    sim.advance(p.settle.max(0.2))?;
    log.sim(&sim, sink);
    if let Err(e) = &stop_result {
        sink.put(event(sim.now(), &format!("stop frames not sent: {e}")));
    }
    let t_end = sim.now();
    sink.put(event(t_end, &format!("{RUN_ENDED}{outcome}")));
    sink.put(landmarks_record(t_end, ekf.estimator()));
    let total = control.total();
    sink.put(Record::Progress {
        t: t_end,
        index: reached.min(total),
        total,
        remaining_m: remaining,
    });
    let stats = serde_json::json!({
        "ekf": ekf.estimator().counters(),
        "driver": driver.stats(),
        "learnt": ekf.estimator().learnt(),
    });
    sink.put(Record::Stats {
        t: t_end,
        json: stats.to_string(),
    });
    Ok(outcome)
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
                with: c.with.to_string(),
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
    sink: &mut dyn Sink,
    det: Stamped<TagDetections>,
    arrival: Time,
) -> Result<(), PipelineError> {
    ekf.detections(&det)?;
    sink.put(Record::Detections {
        t_capture: det.stamp,
        t_arrival: arrival,
        frame_seq: det.value.frame_seq,
        tags: det.value.tags.clone(),
    });
    if let Some(text) = ekf.take_relocalization() {
        sink.put(Record::Event {
            t: arrival,
            level: Level::Warn,
            text,
        });
    }
    Ok(())
}
