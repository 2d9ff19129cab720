//! The threaded runtime, wired: one thread per stage (camera capture, tag detection,
//! EKF, follower, motor driver; in simulation also the simulator as the devices),
//! bounded channels between them, the shared state buffer, one shutdown path for
//! every way a run ends, and the run's latency, loop-period and drop statistics.
//! Each stage loop has its own file; this one builds the channels, spawns the loops,
//! supervises, joins and gathers the statistics.
//!
//! Data flow (capacities from `[pipeline]`):
//! camera -frames(newest kept)-> detector -detections(newest kept)-> EKF
//! EKF -estimates(newest kept)-> follower -wheel commands(backpressure)-> driver
//! follower -controls(backpressure)-> EKF; every stage -records-> recorder.
//! The EKF is the only writer of `Command`, `Detections` and `Estimate` records, in
//! the order it applied them: that order is what `roomba replay` re-applies.
//!
//! How a run ends: the first reason given to `Shutdown` wins; every loop polls it.
//! A stage that hangs up its channel ends the stage it feeds: the follower owns the
//! command sender, so the driver leaves its loop once the follower has, and the
//! driver sends its stop frames whichever way it leaves.

mod camera;
mod channels;
mod detector;
mod devices;
mod driver;
mod ekf;
mod faults;
mod follower;
pub(crate) mod recorder;
mod shutdown;
mod sim;
mod stage;
mod supervisor;
mod timebase;

pub use channels::{FrameArrival, Newest};
pub use devices::{CameraFeed, Devices};
pub use faults::StageFaults;
pub use shutdown::{EStop, Shutdown};
pub use sim::{SimDevice, SimEnd};
pub use supervisor::LiveStatus;
pub use timebase::{Timebase, WallTime};

use super::stages::{ControlStage, EstimatorStage, RunLimits};
use super::state::StateBuffer;
use super::stats::PipelineStats;
use super::PipelineError;
use super::RunOutcome;
use crate::config::{Config, PipelineParams};
use crate::drive::MotorCalib;
use crate::geometry::Pose2;
use crate::hw::camera::Frame;
use crate::metrics::summary::RUN_ENDED;
use crate::msg::{TagDetections, Twist, WheelPwm};
use crate::planning::Waypoint;
use crate::runlog::sink::{ChannelSink, Sink};
use crate::runlog::{Level, Record, Resumed};
use crate::time::{Stamped, Time};
use crate::vision::CameraModel;
use camera::{camera_loop, CameraLoop};
use channels::EstimateMsg;
use crossbeam_channel::{bounded, unbounded};
use detector::{detector_loop, DetectorLoop};
use driver::{driver_loop, DriverLoop};
use ekf::{ekf_loop, EkfLoop};
use follower::{follower_loop, FollowerLoop};
use recorder::recorder_loop;
use sim::{sim_loop, SimLoop};
use stage::{stage, warn, StageEnv, StageReport};
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;
use std::thread::ScopedJoinHandle;
use std::time::Duration;
use supervisor::supervise;

/// Longest a stage blocks on a channel before it looks at the shutdown flag again
/// (wall time): bounds how long shutdown takes without busy-waiting.
const POLL: Duration = Duration::from_millis(20);

/// What a threaded run is given.
pub struct ThreadedSetup<'a> {
    /// Validated configuration.
    pub config: &'a Config,
    /// Camera model (the detector's intrinsics).
    pub camera: CameraModel,
    /// Motor calibration (motor model, tuned gains).
    pub calib: MotorCalib,
    /// The plan.
    pub plan: Vec<Waypoint>,
    /// Where the robot starts (the EKF's prior).
    pub start: Pose2,
    /// Deliberate faults (tests of the shutdown paths); default none.
    pub faults: StageFaults,
    /// The estimator's start time on the devices' clock (the run log's meta records
    /// it, so `roomba replay` starts the same filter).
    pub t0: Time,
    /// The run this one resumes (`--resume`): the map, progress and floor swept it
    /// left; `start` is then where its estimate ended.
    pub resume: Option<Resumed>,
    /// End the run this long after `t0` as if interrupted (`--stop-after`), s.
    pub stop_after: Option<f64>,
}

/// How a threaded run ended.
#[derive(Debug)]
pub struct ThreadedRun {
    /// Why it ended.
    pub outcome: RunOutcome,
    /// Latency, loop and drop statistics.
    pub stats: PipelineStats,
    /// The simulator's end state (simulation only).
    pub sim: Option<SimEnd>,
}

/// Run the plan on `devices` with one thread per stage until it completes, fails, is
/// interrupted or times out. Every record goes to `recorder` (on its own thread) in the
/// order each stage produced it; the wheels are stopped on every exit path.
pub fn run_threaded<S: Sink + Send>(
    setup: &ThreadedSetup<'_>,
    devices: Devices,
    shutdown: &Shutdown,
    estop: &EStop,
    recorder: &mut S,
    status: &mut dyn FnMut(&LiveStatus),
) -> Result<ThreadedRun, PipelineError> {
    let cfg = setup.config;
    let p = &cfg.pipeline;
    let Devices {
        timebase,
        camera,
        serial,
        frame_period,
        sim,
        detection_errors,
    } = devices;
    let arrival = FrameArrival::default();
    let tb: &dyn Timebase = &*timebase;
    let t0 = setup.t0;
    let limits = RunLimits {
        stop_after: setup.stop_after.map(|s| t0 + s),
        ..run_limits(cfg, t0, &setup.plan)
    };
    // Validate everything that can fail before a thread starts or a wheel turns.
    let mut ekf = match &setup.resume {
        Some(r) => EstimatorStage::resumed(cfg, t0, r)?,
        None => EstimatorStage::new(cfg, t0, setup.start)?,
    };
    let mut control =
        ControlStage::new(cfg, &setup.calib, Some(&setup.camera), &setup.plan, limits)?;
    if let Some(r) = &setup.resume {
        control.resume(r, &setup.plan)?;
    }
    let state = StateBuffer::new(p.state_window);
    let live = Mutex::new(LiveStatus {
        total: setup.plan.len(),
        pose: setup.start,
        ..LiveStatus::default()
    });

    let (rec_tx, rec_rx) = unbounded::<Record>();
    let (frames, frame_rx) = Newest::<Stamped<Frame>>::new(p.frame_queue);
    let (dets, det_rx) = Newest::<Stamped<TagDetections>>::new(p.detection_queue);
    let (ests, est_rx) = Newest::<EstimateMsg>::new(1);
    let (cmd_tx, cmd_rx) = bounded::<Stamped<WheelPwm>>(p.command_queue);
    let (ctl_tx, ctl_rx) = bounded::<Stamped<Twist>>(p.command_queue);
    let sim_stop = AtomicBool::new(false);
    let period = p.period();
    let faults = &setup.faults;
    let env = StageEnv {
        tb,
        shutdown,
        faults,
    };

    std::thread::scope(|s| -> Result<ThreadedRun, PipelineError> {
        // Each stage's own sender into the recorder, dropped when its thread ends.
        let sink = || ChannelSink::new(rec_tx.clone());
        // Every receiver and sender below is moved into the stage that owns it, so
        // a stage that ends hangs up on its neighbours.
        let recorder_h = s.spawn(move || recorder_loop(rec_rx, recorder));
        let sim_h = sim.map(|mut dev| {
            let ctx = SimLoop {
                stop: &sim_stop,
                detections: dets.clone(),
                arrival: &arrival,
                faults,
            };
            let mut sink = sink();
            s.spawn(move || stage("sim", shutdown, || sim_loop(&mut *dev, ctx, &mut sink)))
        });
        // Camera capture and tag detection (not in fast simulation).
        let (camera_h, detector_h) = match camera {
            CameraFeed::Source(open) => {
                let ctx = CameraLoop {
                    env,
                    frames: frames.clone(),
                    arrival: &arrival,
                };
                let mut cam_sink = sink();
                let cam = s.spawn(move || {
                    stage("camera", shutdown, || {
                        camera_loop(&ctx, open, &mut cam_sink)
                    })
                });
                let ctx = DetectorLoop {
                    env,
                    config: cfg,
                    camera: &setup.camera,
                    frames: frame_rx,
                    detections: dets.clone(),
                    errors: detection_errors,
                };
                let mut det_sink = sink();
                let det = s.spawn(move || {
                    stage("detector", shutdown, || detector_loop(&ctx, &mut det_sink))
                });
                (Some(cam), Some(det))
            }
            CameraFeed::Synthesized => (None, None),
        };
        let ekf_h = {
            let ctx = EkfLoop {
                env,
                period,
                t0,
                frame_period,
                arrival: &arrival,
                controls: ctl_rx,
                detections: det_rx,
                state: state.clone(),
                estimates: ests.clone(),
            };
            let mut sink = sink();
            let ekf = &mut ekf;
            s.spawn(move || stage("ekf", shutdown, || ekf_loop(&ctx, ekf, &mut sink)))
        };
        let follower_h = {
            let ctx = FollowerLoop {
                env,
                period,
                estimates: est_rx,
                commands: cmd_tx,
                controls: ctl_tx,
                live: &live,
            };
            let mut sink = sink();
            let control = &mut control;
            s.spawn(move || {
                stage("follower", shutdown, || {
                    follower_loop(&ctx, control, &mut sink)
                })
            })
        };
        let driver_h = {
            let ctx = DriverLoop {
                env,
                config: cfg,
                commands: cmd_rx,
                estop,
            };
            let mut sink = sink();
            s.spawn(move || stage("driver", shutdown, || driver_loop(&ctx, serial, &mut sink)))
        };

        let handles = Handles {
            camera: camera_h,
            detector: detector_h,
            ekf: ekf_h,
            follower: follower_h,
            driver: driver_h,
            sim: sim_h,
        };
        supervise(shutdown, &live, status, || handles.first_finished());
        let outcome = shutdown.outcome();
        tracing::info!(%outcome, "shutting down");

        // Join in data-flow order; the driver sends its stop frames as it leaves.
        let (mut joined, sim_h) = handles.join_stages();
        // Let the simulated robot come to rest after the stop frames, then stop it.
        if sim_h.is_some() {
            let settle = p.settle.max(0.2);
            let t_end = tb.now() + settle;
            tb.sleep_until(t_end);
        }
        sim_stop.store(true, Ordering::SeqCst);
        if let Some(h) = sim_h {
            joined.join("sim", h);
        }
        let drops = [
            ("frames", frames.dropped()),
            ("detections", dets.dropped()),
            ("estimates", ests.dropped()),
        ];
        let run = joined.finish(outcome, drops, p);
        put_run_end(&mut sink(), tb.now(), &run.outcome, &run.stats);
        // The recorder ends once every sender has hung up: the stages' went with
        // their threads, this is the last.
        drop(rec_tx);
        if recorder_h.join().is_err() {
            return Err(PipelineError::Stage("the recorder thread panicked".into()));
        }
        Ok(run)
    })
}

/// The follower's limits: the `[pipeline]` timeouts counted from the estimator's
/// start `t0` (a first-fix timeout of zero stays off).
fn run_limits(cfg: &Config, t0: Time, plan: &[Waypoint]) -> RunLimits {
    let p = &cfg.pipeline;
    let limits = RunLimits::from_config(cfg, plan);
    RunLimits {
        timeout: t0 + limits.timeout,
        first_fix_timeout: if p.first_fix_timeout > 0.0 {
            t0 + p.first_fix_timeout
        } else {
            0.0
        },
        ..limits
    }
}

/// The stage threads the supervisor watches and the runner joins.
struct Handles<'scope> {
    /// Camera capture (not in fast simulation).
    camera: Option<ScopedJoinHandle<'scope, StageReport>>,
    /// Tag detection (not in fast simulation).
    detector: Option<ScopedJoinHandle<'scope, StageReport>>,
    /// The EKF.
    ekf: ScopedJoinHandle<'scope, StageReport>,
    /// The follower.
    follower: ScopedJoinHandle<'scope, StageReport>,
    /// The motor driver.
    driver: ScopedJoinHandle<'scope, StageReport>,
    /// The simulator (simulation only).
    sim: Option<ScopedJoinHandle<'scope, StageReport>>,
}

impl<'scope> Handles<'scope> {
    /// The first stage whose thread has ended, in the order the supervisor names
    /// them: EKF, follower, driver, camera, detector, simulator.
    fn first_finished(&self) -> Option<&'static str> {
        let optional = |h: &Option<ScopedJoinHandle<'scope, StageReport>>| {
            h.as_ref().is_some_and(|h| h.is_finished())
        };
        [
            ("ekf", self.ekf.is_finished()),
            ("follower", self.follower.is_finished()),
            ("driver", self.driver.is_finished()),
            ("camera", optional(&self.camera)),
            ("detector", optional(&self.detector)),
            ("sim", optional(&self.sim)),
        ]
        .into_iter()
        .find_map(|(name, done)| done.then_some(name))
    }

    /// Join every stage but the simulator in data-flow order (camera, detector, EKF,
    /// follower, driver); the simulator's handle is returned, to be stopped and
    /// joined once the robot has come to rest after the driver's stop frames.
    fn join_stages(self) -> (Joined, Option<ScopedJoinHandle<'scope, StageReport>>) {
        let mut joined = Joined::default();
        if let Some(h) = self.camera {
            joined.join("camera", h);
        }
        if let Some(h) = self.detector {
            joined.join("detector", h);
        }
        joined.join("ekf", self.ekf);
        joined.join("follower", self.follower);
        joined.join("driver", self.driver);
        (joined, self.sim)
    }
}

/// The stage threads joined so far.
#[derive(Default)]
struct Joined {
    /// The report of each stage that returned.
    reports: BTreeMap<&'static str, StageReport>,
    /// The stages that panicked, in join order.
    panics: Vec<&'static str>,
}

impl Joined {
    /// Join stage `name`'s thread.
    fn join(&mut self, name: &'static str, h: ScopedJoinHandle<'_, StageReport>) {
        match h.join() {
            Ok(r) => {
                self.reports.insert(name, r);
            }
            Err(_) => self.panics.push(name),
        }
    }

    /// The run's result once every stage is joined: `outcome`, unless a stage
    /// panicked without the run already being aborted; the statistics from the
    /// reports and the sensor queues' `drops`, checked against the `[pipeline]`
    /// bounds.
    fn finish(
        mut self,
        outcome: RunOutcome,
        drops: [(&str, u64); 3],
        p: &PipelineParams,
    ) -> ThreadedRun {
        let sim = self.reports.get_mut("sim").and_then(|r| r.sim.take());
        let mut stats = PipelineStats::default();
        for (name, r) in &self.reports {
            if let Some(l) = &r.loops {
                stats.loops.push(l.summary());
            }
            for (k, v) in &r.counters {
                stats.counters.insert(format!("{name}.{k}"), *v);
            }
            if let Some(l) = r.learnt {
                stats.learnt = l;
            }
        }
        for (queue, n) in drops {
            stats.drops.insert(queue.into(), n);
        }
        stats.check_bounds(p.max_period_p99, p.max_frame_drop_fraction);
        let outcome = match self.panics.first() {
            Some(name) if !matches!(outcome, RunOutcome::Aborted(_)) => {
                RunOutcome::Aborted(format!("{name} stage panicked"))
            }
            _ => outcome,
        };
        ThreadedRun {
            outcome,
            stats,
            sim,
        }
    }
}

/// The run's last records: how it ended, each bound it broke, and its statistics.
fn put_run_end(sink: &mut dyn Sink, t_end: Time, outcome: &RunOutcome, stats: &PipelineStats) {
    sink.put(Record::Event {
        t: t_end,
        level: if *outcome == RunOutcome::Done {
            Level::Info
        } else {
            Level::Warn
        },
        text: format!("{RUN_ENDED}{outcome}"),
    });
    for v in &stats.violations {
        sink.put(warn(t_end, v));
    }
    if let Ok(json) = serde_json::to_string(&stats) {
        sink.put(Record::Stats { t: t_end, json });
    }
}
