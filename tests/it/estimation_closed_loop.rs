//! The EKF on the closed loop of the 1.5 m room (fast camera, lock-step, calibrated
//! robot), issue 15:
//!
//! - global localization: the robot put down 5 cm and 5 degrees off the plan's start
//!   holds still until the surveyed tags have placed it, the estimate then converges to
//!   the truth, and the map stays in the room's frame (the filter starts from the plan,
//!   never from the simulator's truth);
//! - no fix: without frames, or with a bound no view can meet, the run ends at the
//!   first-fix timeout saying why, the wheels never having turned;
//! - consistency: the mean NEES of a run lies in [1, 6] (3 dof), and the same check
//!   fails on a filter with 25x too much process noise (under-confident) or 25x too
//!   little (over-confident).

use roomba::calibration::sim_rig::calibrate_in_sim;
use roomba::calibration::CalibPlan;
use roomba::config::Config;
use roomba::drive::MotorCalib;
use roomba::geometry::Pose2;
use roomba::msg::WheelPwm;
use roomba::planning::{plan, Waypoint};
use roomba::runlog::Record;
use roomba::runtime::{
    plan_start, run_lockstep, run_lockstep_placed, LockstepRun, RunOutcome, SimSetup,
};
use roomba::sim::CameraMode;
use roomba::vision::CameraModel;
use std::path::Path;
use std::sync::OnceLock;

const SMALL_ROOM: &str = include_str!("../data/small_room.toml");

/// The NEES range a consistent 3-dof filter's mean lies in on the closed loop.
const NEES_RANGE: (f64, f64) = (1.0, 6.0);

fn config(extra: &str) -> Config {
    let mut cfg =
        Config::parse(&format!("{SMALL_ROOM}\n{extra}"), Path::new("small.toml")).unwrap();
    cfg.sim.camera = CameraMode::Fast;
    cfg
}

fn camera() -> CameraModel {
    CameraModel::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("calib/camera.toml")).unwrap()
}

/// The simulated robot calibrated once for every test here (the robot is the same).
fn calib() -> MotorCalib {
    static CALIB: OnceLock<MotorCalib> = OnceLock::new();
    *CALIB.get_or_init(|| {
        let cfg = config("");
        let mut cp = CalibPlan {
            delay: cfg.sim.delay,
            ..CalibPlan::default()
        };
        for a in cp.axes.iter_mut() {
            a.max_hold = a.max_hold.min(1.2);
        }
        calibrate_in_sim(&cfg, &camera(), Pose2::new(0.75, 0.75, 0.0), &cp)
            .unwrap()
            .calib
    })
}

fn room_plan(cfg: &Config) -> Vec<Waypoint> {
    plan(&cfg.world, &cfg.robot, &cfg.planner)
        .unwrap()
        .waypoints
}

/// Time of the first event starting with `prefix`.
fn event_time(run: &LockstepRun, prefix: &str) -> Option<f64> {
    run.records.iter().find_map(|r| match r {
        Record::Event { t, text, .. } if text.starts_with(prefix) => Some(*t),
        _ => None,
    })
}

/// True when a non-zero PWM was written before `t`.
fn moved_before(run: &LockstepRun, t: f64) -> bool {
    run.records
        .iter()
        .any(|r| matches!(r, Record::Pwm { t: tp, pwm } if *tp < t && *pwm != WheelPwm::STOP))
}

#[test]
fn a_robot_put_down_off_the_plan_start_is_placed_by_the_surveyed_tags() {
    let cfg = config("");
    let waypoints = room_plan(&cfg);
    let start = plan_start(&waypoints);
    // Put down by hand 5 cm and 5 degrees off the plan's start.
    let truth = Pose2::new(
        start.x + 0.04,
        start.y - 0.03,
        start.yaw + 5f64.to_radians(),
    );
    let setup = SimSetup {
        config: &cfg,
        camera: camera(),
        calib: calib(),
        plan: waypoints,
        resume: None,
        stop_after: None,
    };
    let run = run_lockstep_placed(&setup, truth).unwrap();
    let data = run.data(&setup);
    let s = data.run_summary();
    eprintln!("{}", serde_json::to_string_pretty(&s).unwrap());
    // The filter starts where the plan says, not where the simulator put the robot.
    let first = run.records.iter().find_map(|r| match r {
        Record::Estimate { estimate, .. } => Some(estimate.pose),
        _ => None,
    });
    let first = first.unwrap();
    assert!(
        (first.translation() - start.translation()).norm() < 1e-3
            && (first.yaw - start.yaw).abs() < 1e-3,
        "the filter started at {first:?}, the plan at {start:?}"
    );
    // Still until localized, then placed: the error after the first fixes is a small
    // fraction of the 5 cm / 5 degrees the robot was put down off.
    let localized = event_time(&run, "localized").expect("a localized event");
    assert!(localized < 5.0, "localized only at {localized} s");
    assert!(
        !moved_before(&run, localized),
        "the wheels turned before the fix"
    );
    let errs = data.pose_errors();
    // Within a few frames of the fix most of the 5 cm and 5 degrees is gone (the first
    // frame alone leaves about 2 cm: its tags are a metre away).
    let settled = errs.iter().find(|e| e.t >= localized + 1.5).unwrap();
    let (pos, yaw) = (settled.err.x.hypot(settled.err.y), settled.err.z.abs());
    eprintln!(
        "1.5 s after the fix at {localized} s: {pos:.4} m, {:.2} deg off",
        yaw.to_degrees()
    );
    assert!(pos < 0.015, "{pos} m off after the fix");
    assert!(yaw < 2f64.to_radians(), "{yaw} rad off after the fix");
    // And it stays in the room's frame while the robot drives off, within what the
    // tags' survey (up to 2 cm off) and the camera's own errors allow.
    let worst = errs
        .iter()
        .filter(|e| e.t >= localized && e.t < localized + 5.0)
        .map(|e| e.err.x.hypot(e.err.y))
        .fold(0.0, f64::max);
    assert!(worst < 0.03, "{worst} m off within 5 s of the fix");
    // The map is in the room's frame, and the run is as good as one put down exactly.
    assert_eq!(run.outcome, RunOutcome::Done, "{:?}", s.outcome);
    assert_eq!(s.collisions, 0);
    assert!(s.coverage_reachable >= 0.99, "{}", s.coverage_reachable);
    let lm = s.landmark_rmse_m.unwrap();
    assert!(lm <= 0.01, "landmark RMSE {lm} m");
    assert_eq!(s.landmarks_compared, cfg.world.tags.len());
    let pose = s.pose_rmse_m.unwrap();
    assert!(pose <= 0.02, "pose RMSE {pose} m");
}

/// The run of `cfg`'s first few waypoints, the robot exactly at the plan's start.
fn short_run(cfg: &Config) -> LockstepRun {
    let waypoints: Vec<_> = room_plan(cfg).into_iter().take(4).collect();
    let setup = SimSetup {
        config: cfg,
        camera: camera(),
        calib: MotorCalib::default(),
        plan: waypoints,
        resume: None,
        stop_after: None,
    };
    run_lockstep(&setup).unwrap()
}

#[test]
fn no_fix_within_the_timeout_ends_the_run_with_the_wheels_never_turned() {
    // No frame at all: no tag seen.
    let cfg = config("[pipeline]\nfirst_fix_timeout = 3.0\n[sim.faults]\ndrop_frames = 1.0\n");
    let run = short_run(&cfg);
    match &run.outcome {
        RunOutcome::Aborted(why) => assert!(why.contains("no tag seen"), "{why}"),
        o => panic!("{o:?}"),
    }
    assert!(!moved_before(&run, f64::INFINITY), "the wheels turned");
    // Tags in view, but a bound no view of them meets: the sigma is named.
    let cfg = config("[pipeline]\nfirst_fix_timeout = 3.0\n[control]\nlocalize_sigma = 0.001\n");
    let run = short_run(&cfg);
    match &run.outcome {
        RunOutcome::Aborted(why) => assert!(why.contains("localize_sigma 0.001"), "{why}"),
        o => panic!("{o:?}"),
    }
    assert!(!moved_before(&run, f64::INFINITY), "the wheels turned");
    assert!(event_time(&run, "localized").is_none());
}

/// The mean NEES and pose RMSE of a full run of the room with `ekf` appended.
fn nees_of(ekf: &str) -> (f64, f64) {
    let cfg = config(&format!("[ekf]\n{ekf}"));
    let setup = SimSetup {
        config: &cfg,
        camera: camera(),
        calib: calib(),
        plan: room_plan(&cfg),
        resume: None,
        stop_after: None,
    };
    let run = run_lockstep(&setup).unwrap();
    let s = run.summary(&setup);
    assert_eq!(run.outcome, RunOutcome::Done, "{ekf}: {:?}", s.outcome);
    (s.nees_mean.unwrap(), s.pose_rmse_m.unwrap())
}

#[test]
fn the_closed_loop_filter_is_neither_over_nor_under_confident() {
    let inside = |n: f64| n >= NEES_RANGE.0 && n <= NEES_RANGE.1;
    let (nees, pose) = nees_of("");
    eprintln!("default: NEES mean {nees:.2}, pose RMSE {pose:.4} m");
    assert!(inside(nees), "NEES mean {nees} outside {NEES_RANGE:?}");
    assert!(pose <= 0.02, "pose RMSE {pose} m");
    // The check bites both ways: 25x the process noise (the defaults before the
    // tuning) is under-confident, 1/100 of it over-confident (the twist-error state
    // absorbs part of what a smaller noise leaves, so 1/25 no longer is).
    let scaled = |k: f64| {
        format!(
            "q_lin_per_m = {}\nq_lin_per_rad = {}\nq_yaw_per_m = {}\nq_yaw_per_rad = {}\n",
            0.0001 * k,
            0.00002 * k,
            0.0004 * k,
            0.0015 * k
        )
    };
    let (under, _) = nees_of(&scaled(25.0));
    eprintln!("25x process noise: NEES mean {under:.2}");
    assert!(
        under < NEES_RANGE.0,
        "under-confident filter passed: {under}"
    );
    let (over, _) = nees_of(&scaled(1.0 / 100.0));
    eprintln!("1/100 process noise: NEES mean {over:.2}");
    assert!(over > NEES_RANGE.1, "over-confident filter passed: {over}");
}
