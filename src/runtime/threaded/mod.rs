//! The threaded runtime: one thread per stage (camera capture, tag detection, EKF,
//! follower, motor driver; in simulation also the simulator as the devices), bounded
//! channels between them, the shared state buffer, one shutdown path for every way a
//! run ends, and the run's latency, loop-period and drop statistics.
//!
//! Data flow (capacities from `[pipeline]`):
//! camera -frames(newest kept)-> detector -detections(newest kept)-> EKF
//! EKF -estimates(newest kept)-> follower -wheel commands(backpressure)-> driver
//! follower -controls(backpressure)-> EKF; every stage -records-> recorder.
//! The EKF is the only writer of `Command`, `Detections` and `Estimate` records, in
//! the order it applied them: that order is what `roomba replay` re-applies.

mod channels;
mod devices;
mod faults;
mod shutdown;
mod sim;
mod timebase;

pub use channels::{FrameArrival, Newest};
pub use devices::{CameraFeed, Devices};
pub use faults::StageFaults;
pub use shutdown::{EStop, Shutdown};
pub use sim::{SimDevice, SimEnd};
pub use timebase::{Timebase, WallTime};

use super::stages::{CameraWatch, ControlStage, EstimatorStage, RunLimits};
use super::state::StateBuffer;
use super::stats::{LoopStats, PipelineStats};
use super::PipelineError;
use super::RunOutcome;
use crate::config::Config;
use crate::drive::MotorCalib;
use crate::geometry::Pose2;
use crate::hw::camera::{CameraError, Frame, FrameSource};
use crate::hw::serial::{MotorDriver, SerialConnector, TickOutcome};
use crate::metrics::summary::RUN_ENDED;
use crate::msg::{TagDetections, Twist, WheelPwm};
use crate::planning::Waypoint;
use crate::runlog::sink::{event, landmarks_record, log_frame, ChannelSink, Sink};
use crate::runlog::{Level, Record};
use crate::time::{Stamped, Time};
use crate::vision::CameraModel;
use channels::{send_blocking, EstimateMsg};
use crossbeam_channel::{bounded, unbounded, Receiver, RecvTimeoutError};
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// Longest a stage blocks on a channel before it looks at the shutdown flag again
/// (wall time): bounds how long shutdown takes without busy-waiting.
const POLL: Duration = Duration::from_millis(20);

/// First and largest pause before reopening a camera that failed, s (pipeline clock).
const CAMERA_BACKOFF: (f64, f64) = (0.2, 3.0);

/// How often the EKF logs the landmark map, s.
const LANDMARK_LOG_PERIOD: f64 = 1.0;

/// How often the supervisor updates the live status (progress bar), wall s.
const STATUS_PERIOD: Duration = Duration::from_millis(100);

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
}

/// The live figures the supervisor hands to a progress display.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LiveStatus {
    /// Pipeline time, s.
    pub t: Time,
    /// Waypoints reached.
    pub reached: usize,
    /// Waypoints in the plan.
    pub total: usize,
    /// Estimated time left, s.
    pub eta: f64,
    /// Path left, m.
    pub remaining: f64,
    /// 1-sigma position uncertainty along its worst axis, m (`PoseEstimate::position_sigma`,
    /// the figure the follower gates on).
    pub sigma: f64,
    /// Latest pose estimate.
    pub pose: Pose2,
    /// A tag has localized the robot.
    pub localized: bool,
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

/// Per-stage results returned through the join handles.
#[derive(Debug, Default)]
struct StageReport {
    /// Loop statistics of a periodic stage.
    loops: Option<LoopStats>,
    /// Named counters.
    counters: BTreeMap<&'static str, u64>,
    /// The simulator's end state.
    sim: Option<SimEnd>,
}

/// Sets the shutdown flag when the stage ends for any reason other than a clean
/// return (an error or a panic unwinding through it).
struct StageGuard<'a> {
    /// The stage's name, for the reason.
    name: &'static str,
    /// The run's shutdown.
    shutdown: &'a Shutdown,
    /// Cleared when the stage returns normally.
    armed: bool,
}

impl Drop for StageGuard<'_> {
    fn drop(&mut self) {
        if self.armed {
            self.shutdown
                .request(RunOutcome::Aborted(format!("{} stage panicked", self.name)));
        }
    }
}

/// Run one stage body; its error ends the run with the stage's name in the reason.
fn stage<F>(name: &'static str, shutdown: &Shutdown, body: F) -> StageReport
where
    F: FnOnce() -> Result<StageReport, PipelineError>,
{
    let mut guard = StageGuard {
        name,
        shutdown,
        armed: true,
    };
    let _span = tracing::info_span!("stage", name).entered();
    let r = body();
    guard.armed = false;
    match r {
        Ok(rep) => rep,
        Err(e) => {
            tracing::error!("{name}: {e}");
            shutdown.request(RunOutcome::Aborted(format!("{name}: {e}")));
            StageReport::default()
        }
    }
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
    } = devices;
    let arrival = FrameArrival::default();
    let tb: &dyn Timebase = &*timebase;
    let t0 = setup.t0;
    let limits = RunLimits {
        timeout: t0 + p.timeout,
        first_fix_timeout: if p.first_fix_timeout > 0.0 {
            t0 + p.first_fix_timeout
        } else {
            0.0
        },
        ..RunLimits::from_config(cfg)
    };
    // Validate everything that can fail before a thread starts or a wheel turns.
    let mut ekf = EstimatorStage::new(cfg, t0, setup.start)?;
    let mut control = ControlStage::new(cfg, &setup.calib, &setup.plan, limits)?;
    let state = StateBuffer::new(p.state_window);
    let live = Arc::new(Mutex::new(LiveStatus {
        total: setup.plan.len(),
        pose: setup.start,
        ..LiveStatus::default()
    }));

    let (rec_tx, rec_rx) = unbounded::<Record>();
    let (frames, frame_rx) = Newest::<Stamped<Frame>>::new(p.frame_queue);
    let (dets, det_rx) = Newest::<Stamped<TagDetections>>::new(p.detection_queue);
    let (ests, est_rx) = Newest::<EstimateMsg>::new(1);
    let (cmd_tx, cmd_rx) = bounded::<Stamped<WheelPwm>>(p.command_queue);
    let (ctl_tx, ctl_rx) = bounded::<Stamped<Twist>>(p.command_queue);
    let sim_stop = AtomicBool::new(false);
    let period = p.period();
    let faults = &setup.faults;

    let outcome_stats = std::thread::scope(|s| -> Result<ThreadedRun, PipelineError> {
        // Recorder: the only writer of the log.
        let recorder_h = s.spawn(move || {
            for rec in rec_rx.iter() {
                recorder.put(rec);
            }
        });

        // Simulator devices (simulation only).
        let sim_h = sim.map(|mut dev| {
            let dets = dets.clone();
            let mut sink = ChannelSink::new(rec_tx.clone());
            let sim_stop = &sim_stop;
            let arrival = &arrival;
            s.spawn(move || {
                stage("sim", shutdown, || {
                    let end = dev.run(sim_stop, dets, arrival, faults, &mut sink)?;
                    let mut rep = StageReport::default();
                    rep.counters.insert("collisions", end.collisions as u64);
                    rep.sim = Some(end);
                    Ok(rep)
                })
            })
        });

        // Camera capture and tag detection (not in fast simulation).
        let (camera_h, detector_h) = match camera {
            CameraFeed::Source(open) => {
                let frames = frames.clone();
                let mut sink = ChannelSink::new(rec_tx.clone());
                let arrival = &arrival;
                let cam = s.spawn(move || {
                    stage("camera", shutdown, || {
                        camera_loop(open, tb, &frames, arrival, shutdown, faults, &mut sink)
                    })
                });
                let dets = dets.clone();
                let camera_model = &setup.camera;
                let mut frame_sink = ChannelSink::new(rec_tx.clone());
                let det = s.spawn(move || {
                    stage("detector", shutdown, || {
                        let mut vision = cfg.vision_stage(camera_model)?;
                        let mut rep = StageReport::default();
                        loop {
                            faults.check("detector", tb.now())?;
                            match frame_rx.recv_timeout(POLL) {
                                Ok(f) => {
                                    log_frame(
                                        &mut frame_sink,
                                        p,
                                        f.value.seq,
                                        f.stamp,
                                        &f.value.image,
                                    );
                                    match vision.process(f.stamp, f.value.seq, &f.value.image) {
                                        Ok(d) => dets.push(d),
                                        Err(e) => {
                                            *rep.counters.entry("detector_errors").or_default() +=
                                                1;
                                            tracing::warn!("detector: frame {}: {e}", f.value.seq);
                                        }
                                    }
                                }
                                Err(RecvTimeoutError::Timeout) => {}
                                Err(RecvTimeoutError::Disconnected) => break,
                            }
                            if shutdown.requested() {
                                break;
                            }
                        }
                        Ok(rep)
                    })
                });
                (Some(cam), Some(det))
            }
            CameraFeed::Synthesized => (None, None),
        };

        // EKF: fixed rate; applies controls, then detections, then predicts to now.
        let ekf_h = {
            let mut sink = ChannelSink::new(rec_tx.clone());
            let state = state.clone();
            let ests = ests.clone();
            let ekf = &mut ekf;
            let arrival = &arrival;
            s.spawn(move || {
                stage("ekf", shutdown, || {
                    let mut loops = LoopStats::new("ekf", period);
                    let mut next = t0;
                    let mut landmarks_at = t0;
                    let mut last_t = t0;
                    let mut watch = CameraWatch::new(frame_period);
                    while !shutdown.requested() {
                        next += period;
                        tb.sleep_until(next);
                        let t = tb.now();
                        // A simulator running behind its pacer has not moved time on.
                        if t <= last_t {
                            continue;
                        }
                        last_t = t;
                        faults.check("ekf", t)?;
                        loops.tick(t, next);
                        for c in ctl_rx.try_iter() {
                            ekf.control(c.stamp, c.value)?;
                            sink.put(Record::Command {
                                t: c.stamp,
                                twist: c.value,
                            });
                        }
                        for d in det_rx.try_iter() {
                            ekf.detections(&d)?;
                            sink.put(Record::Detections {
                                t_capture: d.stamp,
                                t_arrival: t,
                                frame_seq: d.value.frame_seq,
                                tags: d.value.tags.clone(),
                            });
                        }
                        if let Some(a) = arrival.get() {
                            watch.frame(a);
                        }
                        if let Some(e) = watch.check(t) {
                            tracing::warn!("{e}");
                            sink.put(warn(t, &e));
                        }
                        let estimate = ekf.tick(t)?;
                        state.push(t, estimate);
                        sink.put(Record::Estimate { t, estimate });
                        ests.push(EstimateMsg {
                            t,
                            estimate,
                            fixed: ekf.fixed(),
                            camera_ok: watch.ok(),
                        });
                        if t - landmarks_at >= LANDMARK_LOG_PERIOD {
                            landmarks_at = t;
                            sink.put(landmarks_record(t, ekf.estimator()));
                        }
                    }
                    let t = tb.now();
                    sink.put(landmarks_record(t, ekf.estimator()));
                    let c = *ekf.estimator().counters();
                    let mut rep = StageReport {
                        loops: Some(loops),
                        ..StageReport::default()
                    };
                    rep.counters.insert("measurements_applied", c.applied);
                    rep.counters.insert("landmarks_initialized", c.initialized);
                    rep.counters.insert("measurements_gated", c.gated);
                    rep.counters.insert(
                        "measurements_rejected",
                        c.rejected_nan + c.rejected_invalid + c.unknown_tag + c.too_old + c.too_new,
                    );
                    Ok(rep)
                })
            })
        };

        // Follower: one step per estimate; commands to the driver and back to the EKF.
        let follower_h = {
            let mut sink = ChannelSink::new(rec_tx.clone());
            let live = live.clone();
            let control = &mut control;
            s.spawn(move || {
                stage("follower", shutdown, || {
                    let mut loops = LoopStats::new("follower", period);
                    let mut last_reached = usize::MAX;
                    while !shutdown.requested() {
                        let EstimateMsg {
                            t,
                            estimate,
                            fixed,
                            camera_ok,
                        } = match est_rx.recv_timeout(POLL) {
                            Ok(e) => e,
                            Err(RecvTimeoutError::Timeout) => continue,
                            Err(RecvTimeoutError::Disconnected) => break,
                        };
                        loops.tick(tb.now(), t);
                        faults.check("follower", t)?;
                        let step = control.step(t, &estimate, fixed, camera_ok);
                        for e in &step.events {
                            sink.put(event(t, e));
                        }
                        if step.reached != last_reached {
                            last_reached = step.reached;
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
                        if let Ok(mut g) = live.lock() {
                            *g = LiveStatus {
                                t,
                                reached: step.reached,
                                total: step.total,
                                eta: step.eta,
                                remaining: step.remaining,
                                sigma: estimate.position_sigma(),
                                pose: estimate.pose,
                                localized: fixed,
                            };
                        }
                        if let Some(end) = step.end {
                            shutdown.request(end);
                            break;
                        }
                        if !send_blocking(&cmd_tx, Stamped::new(t, step.cmd.pwm), shutdown)
                            || !send_blocking(&ctl_tx, Stamped::new(t, step.cmd.expected), shutdown)
                        {
                            break;
                        }
                    }
                    Ok(StageReport {
                        loops: Some(loops),
                        ..StageReport::default()
                    })
                })
            })
        };

        // Motor driver: fixed rate, deadman, e-stop, stop frames on the way out.
        let driver_h = {
            let mut sink = ChannelSink::new(rec_tx.clone());
            s.spawn(move || {
                stage("driver", shutdown, || {
                    let env = StageEnv {
                        tb,
                        shutdown,
                        faults,
                    };
                    driver_loop(cfg, serial, env, &cmd_rx, estop, &mut sink)
                })
            })
        };

        // Supervisor: live status, unexpected stage ends.
        let handles_alive = || {
            let mut dead = Vec::new();
            for (name, done) in [
                ("ekf", ekf_h.is_finished()),
                ("follower", follower_h.is_finished()),
                ("driver", driver_h.is_finished()),
            ] {
                if done {
                    dead.push(name);
                }
            }
            if let Some(h) = &camera_h {
                if h.is_finished() {
                    dead.push("camera");
                }
            }
            if let Some(h) = &detector_h {
                if h.is_finished() {
                    dead.push("detector");
                }
            }
            if let Some(h) = &sim_h {
                if h.is_finished() {
                    dead.push("sim");
                }
            }
            dead
        };
        while !shutdown.requested() {
            std::thread::sleep(STATUS_PERIOD);
            let dead = handles_alive();
            if let Some(name) = dead.first() {
                shutdown.request(RunOutcome::Aborted(format!(
                    "{name} stage ended unexpectedly"
                )));
            }
            let st = match live.lock() {
                Ok(g) => *g,
                Err(p) => *p.into_inner(),
            };
            status(&st);
        }
        let outcome = shutdown.outcome();
        tracing::info!(%outcome, "shutting down");

        // Join in data-flow order; the driver sends its stop frames as it leaves.
        let mut reports = BTreeMap::new();
        let mut panics = Vec::new();
        let mut join = |name: &'static str, h: std::thread::ScopedJoinHandle<'_, StageReport>| {
            match h.join() {
                Ok(r) => {
                    reports.insert(name, r);
                }
                Err(_) => panics.push(name),
            }
        };
        if let Some(h) = camera_h {
            join("camera", h);
        }
        if let Some(h) = detector_h {
            join("detector", h);
        }
        join("ekf", ekf_h);
        join("follower", follower_h);
        join("driver", driver_h);
        // Let the simulated robot come to rest after the stop frames, then stop it.
        if sim_h.is_some() {
            let settle = p.settle.max(0.2);
            let t_end = tb.now() + settle;
            tb.sleep_until(t_end);
        }
        sim_stop.store(true, Ordering::SeqCst);
        if let Some(h) = sim_h {
            join("sim", h);
        }
        let mut stats = PipelineStats::default();
        let sim_end = reports.get_mut("sim").and_then(|r| r.sim.take());
        for (name, r) in &reports {
            if let Some(l) = &r.loops {
                stats.loops.push(l.summary());
            }
            for (k, v) in &r.counters {
                stats.counters.insert(format!("{name}.{k}"), *v);
            }
        }
        stats.drops.insert("frames".into(), frames.dropped());
        stats.drops.insert("detections".into(), dets.dropped());
        stats.drops.insert("estimates".into(), ests.dropped());
        stats.check_bounds(p.max_period_p99, p.max_frame_drop_fraction);
        let outcome = match panics.first() {
            Some(name) if !matches!(outcome, RunOutcome::Aborted(_)) => {
                RunOutcome::Aborted(format!("{name} stage panicked"))
            }
            _ => outcome,
        };
        let t_end = tb.now();
        let mut sink = ChannelSink::new(rec_tx.clone());
        sink.put(Record::Event {
            t: t_end,
            level: if outcome == RunOutcome::Done {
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
        drop(sink);
        drop(rec_tx);
        if recorder_h.join().is_err() {
            return Err(PipelineError::Stage("the recorder thread panicked".into()));
        }
        Ok(ThreadedRun {
            outcome,
            stats,
            sim: sim_end,
        })
    })?;
    Ok(outcome_stats)
}

/// The camera stage: read frames, reject duplicate or backward stamps, reopen a failed
/// source with exponential backoff.
fn camera_loop(
    mut open: Box<dyn FnMut() -> Result<Box<dyn FrameSource>, CameraError> + Send>,
    tb: &dyn Timebase,
    frames: &Newest<Stamped<Frame>>,
    arrival: &FrameArrival,
    shutdown: &Shutdown,
    faults: &StageFaults,
    sink: &mut dyn Sink,
) -> Result<StageReport, PipelineError> {
    let mut rep = StageReport::default();
    let mut source: Option<Box<dyn FrameSource>> = None;
    let mut backoff = CAMERA_BACKOFF.0;
    let mut last_stamp = f64::NEG_INFINITY;
    let count = |rep: &mut StageReport, k: &'static str| {
        *rep.counters.entry(k).or_default() += 1;
    };
    while !shutdown.requested() {
        faults.check("camera", tb.now())?;
        let src = match source.as_mut() {
            Some(s) => s,
            None => match open() {
                Ok(s) => {
                    backoff = CAMERA_BACKOFF.0;
                    source.insert(s)
                }
                Err(e) => {
                    count(&mut rep, "camera_open_failures");
                    sink.put(warn(tb.now(), &format!("{e}; retrying in {backoff:.1} s")));
                    let until = tb.now() + backoff;
                    while !shutdown.requested() && tb.now() < until {
                        std::thread::sleep(tb.wall_until(until).min(POLL));
                    }
                    backoff = (backoff * 2.0).min(CAMERA_BACKOFF.1);
                    continue;
                }
            },
        };
        match src.next_frame() {
            Ok(Some(f)) => {
                if f.stamp.is_nan() || f.stamp <= last_stamp {
                    count(&mut rep, "frames_bad_stamp");
                    continue;
                }
                last_stamp = f.stamp;
                arrival.set(tb.now());
                count(&mut rep, "frames");
                frames.push(f);
            }
            Ok(None) => {
                sink.put(event(tb.now(), "camera: end of the frame source"));
                break;
            }
            Err(e @ (CameraError::Timeout { .. } | CameraError::Stalled { .. })) => {
                count(&mut rep, "camera_stalls");
                sink.put(warn(tb.now(), &e.to_string()));
            }
            Err(e @ CameraError::BadFrame { .. }) => {
                count(&mut rep, "camera_bad_frames");
                tracing::warn!("{e}");
            }
            Err(e) => {
                count(&mut rep, "camera_errors");
                sink.put(warn(tb.now(), &format!("{e}; reopening")));
                source = None;
            }
        }
    }
    Ok(rep)
}

/// A warning event record.
fn warn(t: Time, text: &str) -> Record {
    Record::Event {
        t,
        level: Level::Warn,
        text: text.to_string(),
    }
}

/// What every stage loop shares: the clock, the shutdown and the injected faults.
#[derive(Clone, Copy)]
struct StageEnv<'a> {
    /// The clock.
    tb: &'a dyn Timebase,
    /// The run's shutdown.
    shutdown: &'a Shutdown,
    /// Deliberate faults.
    faults: &'a StageFaults,
}

/// The motor driver stage.
fn driver_loop(
    cfg: &Config,
    serial: SerialConnector,
    env: StageEnv<'_>,
    cmd_rx: &Receiver<Stamped<WheelPwm>>,
    estop: &EStop,
    sink: &mut dyn Sink,
) -> Result<StageReport, PipelineError> {
    let StageEnv {
        tb,
        shutdown,
        faults,
    } = env;
    let mut driver = MotorDriver::new(&cfg.drive, serial);
    crate::hw::serial::install_panic_stop(driver.stop_handle());
    let mut loops = LoopStats::new("driver", cfg.drive.period());
    let mut rep = StageReport::default();
    while !shutdown.requested() {
        let deadline = driver.next_deadline();
        let wait = tb.wall_until(deadline).min(POLL);
        // The e-stop latch lives in the driver (zeros from its next tick, commands
        // refused); the signal flags only request it and its reset.
        if estop.take_reset() && driver.is_estopped() {
            driver.reset_estop();
            sink.put(warn(tb.now(), "e-stop reset"));
        }
        if estop.is_latched() && !driver.is_estopped() {
            driver.estop();
            sink.put(warn(tb.now(), "e-stop latched: zeros until reset"));
        }
        match cmd_rx.recv_timeout(wait) {
            Ok(c) => {
                if driver.try_command(tb.now(), c.value).is_err() {
                    *rep.counters.entry("refused_commands").or_default() += 1;
                }
            }
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => break,
        }
        let now = tb.now();
        // The driver never leaves early: an error ends the run through the stop below.
        if let Err(e) = faults.check("driver", now) {
            shutdown.request(RunOutcome::Aborted(format!("driver: {e}")));
            break;
        }
        if now >= driver.next_deadline() {
            loops.tick(now, deadline);
            if let TickOutcome::Sent(pwm) = driver.tick(now) {
                sink.put(Record::Pwm { t: now, pwm });
            }
        }
        if let Some(fault) = driver.fault() {
            shutdown.request(RunOutcome::Aborted(format!("motor driver: {fault}")));
            break;
        }
    }
    let now = tb.now();
    driver.command(now, WheelPwm::STOP);
    match driver.stop() {
        Ok(()) => sink.put(Record::Pwm {
            t: now,
            pwm: WheelPwm::STOP,
        }),
        Err(e) => sink.put(warn(now, &format!("stop frames not sent: {e}"))),
    }
    let st = driver.stats();
    rep.counters.insert("cycles", st.cycles);
    rep.counters.insert("stale_cycles", st.stale_cycles);
    rep.loops = Some(loops);
    Ok(rep)
}
