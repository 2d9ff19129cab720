//! The threaded runtime against the simulator's devices (virtual MegaPi on a real pty,
//! simulator thread paced against the wall clock): a short plan completes with the
//! lock-step figures, the run replays bit for bit, and every way a run ends (done,
//! Ctrl-C, a panicking stage, e-stop) leaves the wheels stopped with every thread
//! joined (`run_threaded` returning is the join).

use roomba::config::Config;
use roomba::drive::MotorCalib;
use roomba::hw::camera::{CameraError, Frame, FrameSource};
use roomba::msg::WheelPwm;
use roomba::planning::Waypoint;
use roomba::runlog::Level;
use roomba::runlog::{Record, RunLog};
use roomba::runtime::replay::replay;
use roomba::runtime::sim_devices::sim_devices;
use roomba::runtime::threaded::{
    run_threaded, CameraFeed, Devices, EStop, LiveStatus, Shutdown, StageFaults, ThreadedRun,
    ThreadedSetup,
};
use roomba::runtime::{plan_start, run_lockstep, RunOutcome, SimSetup};
use roomba::sim::CameraMode;
use roomba::time::Stamped;
use roomba::vision::CameraModel;
use std::path::{Path, PathBuf};

const ROOM: &str = concat!(
    include_str!("../data/small_room.toml"),
    r#"[pipeline]
timeout = 120.0
"#
);

/// Real-time threaded runs take this first, one at a time: their timing figures would
/// measure each other (the live-view test takes it too).
pub(crate) static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Simulated seconds per wall second of these runs: fast enough for the suite, slow
/// enough that two loaded cores keep every stage on time.
const SPEED: f64 = 3.0;

fn config(mode: CameraMode) -> Config {
    let mut cfg = Config::parse(ROOM, Path::new("room.toml")).unwrap();
    cfg.sim.camera = mode;
    cfg
}

/// The config text a run used (the tests vary only `[control] max_position_sigma`
/// and `[ekf] landmark_sigma`).
fn config_text(cfg: &Config) -> String {
    let base = Config::parse(ROOM, Path::new("room.toml")).unwrap();
    let mut text = ROOM.to_string();
    if cfg.control.max_position_sigma != base.control.max_position_sigma {
        text += &format!(
            "[control]\nmax_position_sigma = {}\n",
            cfg.control.max_position_sigma
        );
    }
    if cfg.ekf.landmark_sigma != base.ekf.landmark_sigma {
        text += &format!("[ekf]\nlandmark_sigma = {:?}\n", cfg.ekf.landmark_sigma);
    }
    text
}

fn camera() -> CameraModel {
    CameraModel::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("calib/camera.toml")).unwrap()
}

fn wp(x: f64, y: f64, theta: f64) -> Waypoint {
    Waypoint {
        x,
        y,
        theta: Some(theta),
    }
}

/// A short loop facing the tags: ~20 s of driving.
fn plan() -> Vec<Waypoint> {
    vec![
        wp(0.45, 0.45, 0.0),
        wp(1.05, 0.45, 0.0),
        wp(1.05, 1.05, 0.0),
        wp(0.45, 1.05, 0.0),
        wp(0.45, 0.6, 0.0),
    ]
}

fn meta(cfg_text: &str, plan: &[Waypoint]) -> Record {
    let mut csv = String::from("x,y,theta\n");
    for w in plan {
        csv.push_str(&format!("{},{},{}\n", w.x, w.y, w.theta.unwrap_or(0.0)));
    }
    Record::Meta {
        config_toml: cfg_text.to_string(),
        plan_csv: csv,
        // The camera the run predicts its looks for a tag with: replay needs it too.
        camera_toml: std::fs::read_to_string(
            Path::new(env!("CARGO_MANIFEST_DIR")).join("calib/camera.toml"),
        )
        .unwrap(),
        mode: "test".into(),
        seed: Some(1),
        started: "2026-12-13T00:00:00Z".into(),
        motors_toml: String::new(),
        start: None,
        randomized: None,
        resumed: None,
    }
    .with_run_start(String::new(), 0.0, plan_start(plan))
}

/// Run the plan threaded; `on_status` may end or e-stop the run.
fn run(
    cfg: &Config,
    faults: StageFaults,
    on_status: impl FnMut(&LiveStatus, &Shutdown, &EStop),
) -> (ThreadedRun, Vec<Record>) {
    run_with(cfg, faults, |d| d, on_status)
}

/// [`run`] with the simulator's devices passed through `devices` first (to wrap the
/// camera in a fault injector).
fn run_with(
    cfg: &Config,
    faults: StageFaults,
    devices: impl FnOnce(Devices) -> Devices,
    mut on_status: impl FnMut(&LiveStatus, &Shutdown, &EStop),
) -> (ThreadedRun, Vec<Record>) {
    // One real-time run at a time: they measure timing, so they must not starve each
    // other of the machine's cores.
    let _serial = ONE_AT_A_TIME.lock().unwrap_or_else(|p| p.into_inner());
    let cam = camera();
    let plan = plan();
    let start = plan_start(&plan);
    let setup = ThreadedSetup {
        config: cfg,
        camera: cam.clone(),
        calib: MotorCalib::default(),
        plan: plan.clone(),
        start,
        t0: 0.0,
        faults,
        resume: None,
        stop_after: None,
    };
    let devices = devices(sim_devices(cfg, &cam, start, SPEED).unwrap());
    let shutdown = Shutdown::default();
    let estop = EStop::default();
    let mut records = vec![meta(&config_text(cfg), &plan)];
    let run = run_threaded(&setup, devices, &shutdown, &estop, &mut records, &mut |s| {
        on_status(s, &shutdown, &estop)
    })
    .unwrap();
    (run, records)
}

fn log(records: Vec<Record>) -> RunLog {
    RunLog {
        path: PathBuf::from("test.mcap"),
        records,
        truncated: None,
    }
}

fn pwms(records: &[Record]) -> Vec<(f64, WheelPwm)> {
    records
        .iter()
        .filter_map(|r| match r {
            Record::Pwm { t, pwm } => Some((*t, *pwm)),
            _ => None,
        })
        .collect()
}

fn assert_wheels_stopped(run: &ThreadedRun, records: &[Record]) {
    let sim = run.sim.as_ref().expect("simulation end state");
    assert!(
        sim.port_pwm.iter().all(|(_, p)| *p == 0),
        "the virtual board still drives {:?}",
        sim.port_pwm
    );
    assert!(sim.board_frames > 0, "the board never heard the driver");
    if let Some((_, last)) = pwms(records).last() {
        assert_eq!(*last, WheelPwm::STOP, "the last frame sent was not a stop");
    }
}

#[test]
fn threaded_run_completes_like_lockstep_and_replays_bit_for_bit() {
    let cfg = config(CameraMode::Fast);
    let (run, records) = run(&cfg, StageFaults::default(), |_, _, _| {});
    eprintln!("{:?}\n{}", run.outcome, run.stats.lines().join("\n"));
    assert_eq!(run.outcome, RunOutcome::Done);
    assert_wheels_stopped(&run, &records);
    assert_eq!(run.sim.as_ref().unwrap().collisions, 0);

    // The same plan in lock-step: the figures agree within 20 %.
    let lock_setup = SimSetup {
        config: &cfg,
        camera: camera(),
        calib: MotorCalib::default(),
        plan: plan(),
        resume: None,
        stop_after: None,
    };
    let lock = run_lockstep(&lock_setup).unwrap();
    assert_eq!(lock.outcome, RunOutcome::Done);
    let ls = lock.summary(&lock_setup);
    let data = roomba::metrics::summary::RunData::from_log(&log(records.clone())).unwrap();
    let ts = data.summary(&data.coverage_map().summary());
    eprintln!(
        "lockstep: duration {:.1} s, path {:.2} m, coverage {:.3}, rmse {:?}\nthreaded: duration {:.1} s, path {:.2} m, coverage {:.3}, rmse {:?}",
        ls.duration_s, ls.path_length_m, ls.coverage_free, ls.pose_rmse_m,
        ts.duration_s, ts.path_length_m, ts.coverage_free, ts.pose_rmse_m
    );
    let within = |a: f64, b: f64| (a - b).abs() <= 0.2 * b.abs();
    assert!(within(ts.path_length_m, ls.path_length_m));
    assert!(within(ts.coverage_free, ls.coverage_free));
    assert!(within(ts.duration_s, ls.duration_s));
    let rmse = ts.pose_rmse_m.unwrap();
    let lock_rmse = ls.pose_rmse_m.unwrap();
    assert!(within(rmse, lock_rmse), "pose RMSE {rmse} vs {lock_rmse}");
    let lat = ts.latency_p50_ms.unwrap();
    assert!((850.0..1200.0).contains(&lat), "latency p50 {lat} ms");

    // Replay: every estimate and command bit-identical.
    let rep = replay(&log(records)).unwrap();
    assert!(rep.estimates > 100 && rep.commands > 100, "{rep:?}");
    assert!(rep.identical(), "{rep:?}");
}

#[test]
fn ctrl_c_stops_the_wheels_and_joins_every_thread() {
    let cfg = config(CameraMode::Fast);
    let (run, records) = run(&cfg, StageFaults::default(), |s, shutdown, _| {
        if s.reached >= 2 {
            // What the SIGINT handler does: a plain store into the flag.
            shutdown
                .interrupt_flag()
                .store(true, std::sync::atomic::Ordering::SeqCst);
        }
    });
    assert!(
        matches!(&run.outcome, RunOutcome::Aborted(r) if r.contains("interrupted")),
        "{:?}",
        run.outcome
    );
    assert_wheels_stopped(&run, &records);
}

#[test]
fn a_panicking_stage_ends_the_run_with_the_wheels_stopped() {
    for stage in ["ekf", "follower", "driver"] {
        let cfg = config(CameraMode::Fast);
        let faults = StageFaults {
            panic_in: Some((stage.to_string(), 4.0)),
            ..StageFaults::default()
        };
        let (run, records) = run(&cfg, faults, |_, _, _| {});
        assert!(
            matches!(&run.outcome, RunOutcome::Aborted(r) if r.contains(stage) && r.contains("panicked")),
            "{stage}: {:?}",
            run.outcome
        );
        let sim = run.sim.as_ref().unwrap();
        assert!(
            sim.port_pwm.iter().all(|(_, p)| *p == 0),
            "{stage}: wheels still driven {:?}",
            sim.port_pwm
        );
        if stage != "driver" {
            assert_wheels_stopped(&run, &records);
        }
    }
}

#[test]
fn a_panicking_camera_or_detector_ends_the_run_with_the_wheels_stopped() {
    for stage in ["camera", "detector"] {
        let cfg = config(CameraMode::Render);
        let faults = StageFaults {
            panic_in: Some((stage.to_string(), 3.0)),
            ..StageFaults::default()
        };
        let (run, records) = run(&cfg, faults, |_, _, _| {});
        assert!(
            matches!(&run.outcome, RunOutcome::Aborted(r) if r.contains(stage)),
            "{stage}: {:?}",
            run.outcome
        );
        assert_wheels_stopped(&run, &records);
    }
}

#[test]
fn estop_latches_zeros_until_reset() {
    let cfg = config(CameraMode::Fast);
    let mut latched_at = None;
    let mut reset_at = None;
    let (run, records) = run(&cfg, StageFaults::default(), |s, _, estop| {
        if latched_at.is_none() && s.reached >= 1 {
            estop.trigger();
            latched_at = Some(s.t);
        }
        if let Some(t0) = latched_at {
            if reset_at.is_none() && s.t > t0 + 3.0 {
                estop.reset();
                reset_at = Some(s.t);
            }
        }
    });
    assert_eq!(
        run.outcome,
        RunOutcome::Done,
        "the run resumes after the reset"
    );
    let (t0, t1) = (latched_at.unwrap(), reset_at.unwrap());
    let period = cfg.drive.period();
    // From one driver period after the latch until the reset: only zeros went out
    // (the status time lags the driver by up to one status period, 0.1 s wall).
    let during: Vec<_> = pwms(&records)
        .into_iter()
        .filter(|(t, _)| *t > t0 + period + 0.1 * SPEED && *t < t1)
        .collect();
    assert!(during.len() > 10, "{} frames while latched", during.len());
    assert!(
        during.iter().all(|(_, p)| *p == WheelPwm::STOP),
        "{during:?}"
    );
    assert_wheels_stopped(&run, &records);
}

fn events(records: &[Record]) -> Vec<(f64, Level, String)> {
    records
        .iter()
        .filter_map(|r| match r {
            Record::Event { t, level, text } => Some((*t, *level, text.clone())),
            _ => None,
        })
        .collect()
}

#[test]
fn camera_stall_is_flagged_the_robot_holds_still_and_resumes() {
    // A tight bound so the uncertainty passes it within the stall, over a room
    // surveyed to 5 mm: with the 2 cm default survey the position sigma of this short
    // loop stays near 4 cm and never falls under the 3.2 cm the follower resumes at.
    let text = format!(
        "{ROOM}[control]\nmax_position_sigma = 0.04\n[ekf]\nlandmark_sigma = [0.005, 0.005, 0.01]\n"
    );
    let mut cfg = Config::parse(&text, Path::new("room.toml")).unwrap();
    cfg.sim.camera = CameraMode::Fast;
    let (a, b) = (5.0, 20.0);
    let faults = StageFaults {
        camera_stall: Some((a, b)),
        ..StageFaults::default()
    };
    let (run, records) = run(&cfg, faults, |_, _, _| {});
    let ev = events(&records);
    for e in &ev {
        eprintln!("{:.2} {:?} {}", e.0, e.1, e.2);
    }
    let stalled = ev
        .iter()
        .find(|e| e.2.starts_with("camera stalled"))
        .expect("stall reported");
    let period = 1.0 / cfg.sim.fps;
    // The last frame before the stall arrived at most one frame period before `a`;
    // the watch fires 3 periods after it, at the next EKF tick. The threads run on
    // the wall clock: under a loaded test suite a tick may be scheduled late (0.05 s
    // of slack failed twice in full runs), so the upper bound allows a few ticks.
    assert!(
        stalled.0 >= a + 2.0 * period - 1e-9
            && stalled.0 <= a + 3.0 * period + 4.0 * cfg.pipeline.period() + 0.05,
        "stall flagged at {}",
        stalled.0
    );
    let resumed = ev
        .iter()
        .find(|e| e.2 == "camera resumed")
        .expect("resume reported");
    // The stall ends on the simulator's physics clock (400 Hz): the first frame after
    // it may be stamped up to one physics step before `b`.
    let tick = 1.0 / cfg.sim.physics_rate;
    assert!(
        resumed.0 >= b - tick - 1e-9 && resumed.0 <= b + 0.5,
        "resumed at {}",
        resumed.0
    );
    let stop = ev
        .iter()
        .find(|e| e.2.starts_with("follower stopped") && e.0 > stalled.0)
        .expect("the follower stopped on uncertainty during the stall");
    assert!(stop.0 < b);
    // Holding still, not search-turning: zeros from one driver period after the stop
    // (plus the wheels' command latency) until the frames return.
    let moving: Vec<_> = pwms(&records)
        .into_iter()
        .filter(|(t, p)| *t > stop.0 + 0.2 && *t < resumed.0 && *p != WheelPwm::STOP)
        .collect();
    assert!(moving.is_empty(), "driving while stalled: {moving:?}");
    // The first frame back may bring the sigma under the bound in the same tick.
    assert!(ev
        .iter()
        .any(|e| e.2 == "follower resumed" && e.0 >= resumed.0));
    assert_eq!(run.outcome, RunOutcome::Done);
    assert_wheels_stopped(&run, &records);
    let rep = replay(&log(records)).unwrap();
    assert!(rep.identical(), "{rep:?}");
}

/// A camera that fails to open twice, then delivers frames from the simulator with a
/// duplicate and a backward stamp, and dies once after 40 frames (reopened).
struct Flaky {
    inner: Box<dyn FrameSource>,
    delivered: u32,
    last: Option<Stamped<Frame>>,
    died: bool,
}

impl FrameSource for Flaky {
    fn next_frame(&mut self) -> Result<Option<Stamped<Frame>>, CameraError> {
        self.delivered += 1;
        match self.delivered {
            10 | 11 => {
                // The previous frame again (duplicate), then one stamped earlier.
                let mut f = self.last.clone().expect("a frame before");
                if self.delivered == 11 {
                    f.stamp -= 0.05;
                }
                return Ok(Some(f));
            }
            40 if !self.died => {
                self.died = true;
                return Err(CameraError::Open {
                    source_name: "flaky".into(),
                    reason: "device vanished (injected)".into(),
                });
            }
            _ => {}
        }
        let f = self.inner.next_frame()?;
        self.last = f.clone();
        Ok(f)
    }
}

#[test]
fn camera_loss_is_reopened_with_backoff_and_bad_stamps_are_rejected() {
    let cfg = config(CameraMode::Render);
    let opens = std::sync::Arc::new(std::sync::atomic::AtomicU32::new(0));
    let counter = opens.clone();
    let wrap = move |mut d: Devices| {
        let CameraFeed::Source(mut open) =
            std::mem::replace(&mut d.camera, CameraFeed::Synthesized)
        else {
            panic!("rendered mode has a frame source");
        };
        let mut died = false;
        d.camera = CameraFeed::Source(Box::new(move || {
            let n = counter.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
            if n < 2 {
                return Err(CameraError::Open {
                    source_name: "flaky".into(),
                    reason: "not there yet (injected)".into(),
                });
            }
            let inner = open()?;
            let f = Flaky {
                inner,
                delivered: if died { 100 } else { 0 },
                last: None,
                died,
            };
            died = true;
            Ok(Box::new(f) as Box<dyn FrameSource>)
        }));
        d
    };
    let (run, records) = run_with(&cfg, StageFaults::default(), wrap, |_, _, _| {});
    let ev = events(&records);
    let fails: Vec<f64> = ev
        .iter()
        .filter(|e| e.2.contains("not there yet"))
        .map(|e| e.0)
        .collect();
    assert_eq!(fails.len(), 2, "{ev:?}");
    // Backoff: the second attempt came at least the first pause after the first.
    assert!(fails[1] - fails[0] >= 0.2 - 1e-6, "{fails:?}");
    assert!(ev
        .iter()
        .any(|e| e.2.contains("device vanished") && e.2.contains("reopening")));
    assert_eq!(
        opens.load(std::sync::atomic::Ordering::SeqCst),
        4,
        "2 failures, 1 open, 1 reopen"
    );
    assert_eq!(run.stats.counters.get("camera.frames_bad_stamp"), Some(&2));
    assert_eq!(run.outcome, RunOutcome::Done);
    assert_wheels_stopped(&run, &records);
}

#[test]
fn a_failing_stage_ends_the_run_with_the_wheels_stopped() {
    for stage in ["ekf", "follower", "driver"] {
        let cfg = config(CameraMode::Fast);
        let faults = StageFaults {
            error_in: Some((stage.to_string(), 4.0)),
            ..StageFaults::default()
        };
        let (run, records) = run(&cfg, faults, |_, _, _| {});
        assert!(
            matches!(&run.outcome, RunOutcome::Aborted(r) if r.starts_with(stage) && r.contains("injected error")),
            "{stage}: {:?}",
            run.outcome
        );
        assert_wheels_stopped(&run, &records);
    }
}

#[test]
fn a_latched_driver_fault_ends_the_run_and_the_follower_stops_commanding() {
    // The serial link is cut at 3 s and never comes back: the driver's reconnects fail
    // until `fault_after` of them latch the fault.
    let text = format!("{ROOM}[sim.faults]\ndisconnect_at = 3.0\nreconnect_after = 1000.0\n");
    let mut cfg = Config::parse(&text, Path::new("room.toml")).unwrap();
    cfg.sim.camera = CameraMode::Fast;
    let (run, records) = run(&cfg, StageFaults::default(), |_, _, _| {});
    assert!(
        matches!(&run.outcome, RunOutcome::Aborted(r) if r.contains("motor driver")),
        "{:?}",
        run.outcome
    );
    let end = events(&records)
        .into_iter()
        .find(|e| e.2.starts_with("run ended"))
        .unwrap()
        .0;
    let last_command = records
        .iter()
        .filter_map(|r| match r {
            Record::Command { t, .. } => Some(*t),
            _ => None,
        })
        .fold(0.0, f64::max);
    assert!(
        last_command <= end,
        "commands after the fault ended the run"
    );
    assert!(end > 3.0 && end < 3.0 + 30.0, "fault latched at {end}");
}
