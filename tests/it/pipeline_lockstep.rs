//! End to end in lock-step: plan a small room and the default world, calibrate the
//! simulated robot (per wheel), follow the plan with the production stages (fast camera,
//! and once rendered frames through the real detector; delay-compensated EKF,
//! follower, real serial driver into the virtual MegaPi), and
//! check what it achieved against the product's targets; the same seed gives the same
//! run bit for bit.

use roomba::calibration::sim_rig::calibrate_in_sim;
use roomba::calibration::CalibPlan;
use roomba::config::Config;
use roomba::drive::MotorCalib;
use roomba::geometry::Pose2;
use roomba::metrics::coverage::{poses_from_waypoints, CoverageMap};
use roomba::metrics::summary::RunSummary;
use roomba::planning::plan;
use roomba::runlog::Record;
use roomba::runtime::{run_lockstep, LockstepRun, RunOutcome, SimSetup};
use roomba::sim::CameraMode;
use roomba::vision::CameraModel;
use std::path::Path;

const SMALL_ROOM: &str = include_str!("../data/small_room.toml");

fn setup() -> (Config, CameraModel) {
    let mut cfg = Config::parse(SMALL_ROOM, Path::new("small.toml")).unwrap();
    cfg.sim.camera = CameraMode::Fast;
    let camera =
        CameraModel::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("calib/camera.toml"))
            .unwrap();
    (cfg, camera)
}

#[test]
fn a_calibrated_robot_covers_the_small_room() {
    let (cfg, camera) = setup();
    let calib = calibrated(&cfg, &camera, Pose2::new(0.75, 0.75, 0.0));
    let (run, s, _) = run_plan(&cfg, camera, calib);
    eprintln!("{}", serde_json::to_string_pretty(&s).unwrap());
    assert_eq!(run.outcome, RunOutcome::Done, "{:?}", s.outcome);
    assert_eq!(s.waypoints_reached, s.waypoints_total);
    assert!(
        s.coverage_reachable >= 0.99,
        "coverage of reachable floor {}",
        s.coverage_reachable
    );
    assert_eq!(s.collisions, 0, "collisions");
    let pose = s.pose_rmse_m.unwrap();
    assert!(pose <= 0.02, "pose RMSE {pose}");
    let landmarks = s.landmark_rmse_m.unwrap();
    assert!(landmarks <= 0.01, "landmark RMSE {landmarks}");
    let latency = s.latency_p50_ms.unwrap();
    assert!((850.0..=1000.0).contains(&latency), "latency {latency}");
    // The wheels were stopped at the end: the last PWM the driver wrote is zero.
    let last_pwm = run.records.iter().rev().find_map(|r| match r {
        Record::Pwm { pwm, .. } => Some(*pwm),
        _ => None,
    });
    assert_eq!(last_pwm, Some(roomba::msg::WheelPwm::STOP));
}

#[test]
fn a_lens_off_its_calibration_is_learnt_in_the_run() {
    // The small room through a lens whose k1 is 0.03 below `calib/camera.toml`'s (the
    // robot calibrated before the lens was changed): the vision stage's lens
    // sensitivities reach the filter, which learns the error, and the robot is placed
    // better than by the same filter without the state.
    let (mut cfg, camera) = setup();
    let calib = calibrated(&cfg, &camera, Pose2::new(0.75, 0.75, 0.0));
    cfg.sim.camera_truth.distortion_error = [-0.03, 0.0, 0.0, 0.0, 0.0];
    let (run, s, _) = run_plan(&cfg, camera.clone(), calib);
    assert_eq!(run.outcome, RunOutcome::Done, "{:?}", s.outcome);
    let learnt = s
        .pipeline_stats
        .as_ref()
        .and_then(|v| v.pointer("/learnt/lens_k1"))
        .and_then(|v| serde_json::from_value::<(f64, f64)>(v.clone()).ok());
    let (mu, sigma) = learnt.expect("the lens state's estimate in the run's statistics");
    assert!(
        (mu + 0.03).abs() < 0.01 && sigma < 0.005,
        "mu {mu} sigma {sigma}"
    );
    cfg.ekf.lens_k1 = None;
    let (_, without, _) = run_plan(&cfg, camera, calib);
    let (with, off) = (s.pose_rmse_m.unwrap(), without.pose_rmse_m.unwrap());
    eprintln!("mu {mu} sigma {sigma}; pose RMSE {with} with the state, {off} without");
    assert!(with < off, "pose RMSE {with} with the state, {off} without");
}

#[test]
fn rendered_frames_and_the_real_detector_cover_the_small_room() {
    // The camera the demo uses: frames rendered from the true pose through the true
    // camera, the AprilTag C library on each, the vision stage's measurements.
    let (mut cfg, camera) = setup();
    let calib = calibrated(&cfg, &camera, Pose2::new(0.75, 0.75, 0.0));
    cfg.sim.camera = CameraMode::Render;
    let (run, s, _) = run_plan(&cfg, camera, calib);
    eprintln!("{}", serde_json::to_string_pretty(&s).unwrap());
    assert_eq!(run.outcome, RunOutcome::Done, "{:?}", s.outcome);
    assert!(s.detection_frames > 100, "{} frames", s.detection_frames);
    assert!(s.coverage_reachable >= 0.99, "{}", s.coverage_reachable);
    assert_eq!(s.collisions, 0, "collisions");
    let pose = s.pose_rmse_m.unwrap();
    assert!(pose <= 0.02, "pose RMSE {pose}");
    let landmarks = s.landmark_rmse_m.unwrap();
    assert!(landmarks <= 0.01, "landmark RMSE {landmarks}");
    let nees = s.nees_mean.unwrap();
    assert!((1.0..=6.0).contains(&nees), "NEES {nees}");
}

/// `roomba calibrate --sim` of `cfg`'s robot from `pose` (holds capped at 1.2 s to keep
/// the tests short), as the tests use it.
pub fn calibrated(cfg: &Config, camera: &CameraModel, pose: Pose2) -> MotorCalib {
    let mut cp = CalibPlan {
        delay: cfg.sim.delay,
        ..CalibPlan::default()
    };
    for a in cp.axes.iter_mut() {
        a.max_hold = a.max_hold.min(1.2);
    }
    calibrate_in_sim(cfg, camera, pose, &cp).unwrap().calib
}

/// Calibrate and run the plan of `cfg`'s world; the run, its summary and the plan's
/// coverage.
pub fn calibrate_and_run(
    cfg: &Config,
    camera: CameraModel,
    calib_pose: Pose2,
) -> (LockstepRun, RunSummary, f64) {
    let calib = calibrated(cfg, &camera, calib_pose);
    run_plan(cfg, camera, calib)
}

/// Run the plan of `cfg`'s world with the motors `calib`; the run, its summary and the
/// plan's coverage.
pub fn run_plan(
    cfg: &Config,
    camera: CameraModel,
    calib: MotorCalib,
) -> (LockstepRun, RunSummary, f64) {
    let p = plan(&cfg.world, &cfg.robot, &cfg.planner).unwrap();
    let mut cov = CoverageMap::new(
        &cfg.world,
        &cfg.robot,
        p.safe_dist,
        cfg.coverage.cell,
        p.waypoints.first().map(|w| w.pos()),
    );
    cov.add_trajectory(&poses_from_waypoints(&p.waypoints));
    let planned = cov.summary().coverage_free;
    let setup = SimSetup {
        config: cfg,
        camera,
        calib,
        plan: p.waypoints.clone(),
        resume: None,
        stop_after: None,
    };
    let run = run_lockstep(&setup).unwrap();
    let summary = run.summary(&setup);
    (run, summary, planned)
}

/// Closest the true footprint came to a wall or an obstacle over the run, m (corner to
/// edge distances, exact for two non-overlapping rectangles).
fn closest_approach(cfg: &Config, run: &LockstepRun) -> f64 {
    let w = &cfg.world;
    let size = nalgebra::Vector2::new(cfg.robot.length, cfg.robot.width);
    let mut best = f64::INFINITY;
    let truth = run.records.iter().filter_map(|r| match r {
        Record::Truth { pose, .. } => Some(*pose),
        _ => None,
    });
    for pose in truth {
        let fp = roomba::geometry::Rect::new(pose.translation(), size, pose.yaw);
        for c in fp.corners() {
            best = best
                .min(c.x)
                .min(c.y)
                .min(w.width - c.x)
                .min(w.height - c.y);
            for o in &w.obstacles {
                best = best.min(o.distance(c));
            }
        }
        for o in &w.obstacles {
            for c in o.corners() {
                best = best.min(fp.distance(c));
            }
        }
    }
    best
}

#[test]
fn the_default_world_meets_the_targets() {
    // The default world and config (issue 7's "Done when"), with synthesized detections
    // (the rendered run is `make demo`): 0 collisions, every reachable cell covered,
    // 95 % of the free floor (as planned), pose and landmark errors within 2 cm.
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut cfg = Config::load(&root.join("config.toml")).unwrap();
    cfg.sim.camera = CameraMode::Fast;
    let camera = CameraModel::load(&root.join("calib/camera.toml")).unwrap();
    let (run, s, planned) = calibrate_and_run(&cfg, camera, Pose2::new(0.6, 1.25, 0.0));
    eprintln!("{}", serde_json::to_string_pretty(&s).unwrap());
    assert_eq!(run.outcome, RunOutcome::Done, "{:?}", s.outcome);
    assert_eq!(s.collisions, 0, "collisions");
    assert!(s.coverage_reachable >= 0.99, "{}", s.coverage_reachable);
    assert!(
        s.coverage_free >= planned - 0.01,
        "free coverage {} vs planned {planned}",
        s.coverage_free
    );
    assert!(s.coverage_free >= 0.95, "free coverage {}", s.coverage_free);
    // The perimeter passes 2 cm from the walls: the true footprint kept a clearance.
    // Driven last (`perimeter_order`), once the estimate has converged, the wall
    // guard no longer holds it off: 4.3 mm against 7.6 mm driven first, for 0.5
    // points more of the free floor (docs/benchmarks.md, "Perimeter last").
    let closest = closest_approach(&cfg, &run);
    eprintln!("closest approach of the true footprint: {closest:.4} m");
    assert!(closest >= 0.004, "closest approach {closest} m");
    let pose = s.pose_rmse_m.unwrap();
    assert!(pose <= 0.02, "pose RMSE {pose}");
    let landmarks = s.landmark_rmse_m.unwrap();
    assert!(landmarks <= 0.02, "landmark RMSE {landmarks}");
    // The table says what the filter learnt: the camera's focal length is 1.2 % long,
    // so the tags look nearer (a negative range scale).
    let table = s.table();
    let line = table
        .lines()
        .find(|l| l.starts_with("filter learnt"))
        .unwrap_or_else(|| panic!("{table}"));
    assert!(
        line.contains("camera range -") && line.contains("crab"),
        "{line}"
    );
}

#[test]
fn same_seed_same_run() {
    let (cfg, camera) = setup();
    let p = plan(&cfg.world, &cfg.robot, &cfg.planner).unwrap();
    // A short piece of the plan is enough to compare.
    let waypoints: Vec<_> = p.waypoints.iter().take(8).copied().collect();
    let run = || {
        let setup = SimSetup {
            config: &cfg,
            camera: camera.clone(),
            calib: roomba::drive::MotorCalib::default(),
            plan: waypoints.clone(),
            resume: None,
            stop_after: None,
        };
        run_lockstep(&setup).unwrap()
    };
    let (a, b) = (run(), run());
    // The same records, bit for bit (truth, estimates, commands, everything).
    assert_eq!(a.records.len(), b.records.len());
    let bytes = |r: &LockstepRun| -> Vec<u8> {
        r.records
            .iter()
            .flat_map(|x| serde_json::to_vec(x).unwrap())
            .collect()
    };
    assert!(
        bytes(&a) == bytes(&b),
        "the records differ between two runs with one seed"
    );
    let truth = |r: &LockstepRun| {
        r.records
            .iter()
            .filter(|x| matches!(x, Record::Truth { .. }))
            .count()
    };
    assert!(truth(&a) > 100, "{} truth records", truth(&a));
}

#[test]
fn an_unsure_robot_by_a_wall_looks_for_a_tag_and_drives_on_surer() {
    // The 3 m room with one tag in the middle of each wall: from its corner the first
    // fix (two tags 2.9 m away) leaves a sigma near the 5 cm start bound, more than
    // the wall guard has room for by the walls. The closed loop (calibrated motors,
    // synthesized detections, EKF, follower, driver, virtual MegaPi) turns to a tag,
    // holds still for fixes, turns back and drives on; the first 40 s.
    let mut cfg = Config::parse(
        include_str!("../data/one_tag_per_wall.toml"),
        Path::new("one_tag_per_wall.toml"),
    )
    .unwrap();
    cfg.sim.camera = CameraMode::Fast;
    let camera =
        CameraModel::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("calib/camera.toml"))
            .unwrap();
    // Calibrated where `roomba calibrate --sim` puts it down: 0.7 m from tag 3.
    let calib = calibrated(&cfg, &camera, Pose2::new(0.7, 1.5, std::f64::consts::PI));
    let p = plan(&cfg.world, &cfg.robot, &cfg.planner).unwrap();
    let setup = SimSetup {
        config: &cfg,
        camera,
        calib,
        plan: p.waypoints.clone(),
        resume: None,
        stop_after: Some(40.0),
    };
    let run = run_lockstep(&setup).unwrap();
    // The run's records as its figures gather them (the one home), and its commands.
    let data = run.data(&setup);
    let events: Vec<(f64, &str)> = data
        .events
        .iter()
        .map(|(t, _, e)| (*t, e.as_str()))
        .collect();
    let truth = &data.truth;
    let commands: Vec<(f64, roomba::msg::Twist)> = run
        .records
        .iter()
        .filter_map(|r| match r {
            Record::Command { t, twist } => Some((*t, *twist)),
            _ => None,
        })
        .collect();
    let at = |t: f64| {
        truth
            .iter()
            .rev()
            .find(|(s, _)| *s <= t)
            .map(|(_, p)| *p)
            .unwrap()
    };
    // Each look: its start, its end and the sigmas its end reports.
    let sigmas = |text: &str| -> (f64, f64) {
        let s = text.split("position sigma ").nth(1).unwrap();
        let mut it = s.split(" cm");
        let a: f64 = it.next().unwrap().trim().parse().unwrap();
        let b: f64 = it
            .next()
            .unwrap()
            .trim_start_matches(" ->")
            .trim()
            .parse()
            .unwrap();
        (a, b)
    };
    let mut looks = Vec::new();
    for (k, (t, text)) in events.iter().enumerate() {
        if text.starts_with("look: the wall guard lacks") {
            let (t_end, done) = events[k..]
                .iter()
                .find(|(_, e)| e.starts_with("look done"))
                .expect("every look ends within the run");
            looks.push((*t, *t_end, sigmas(done)));
        }
    }
    eprintln!("{looks:?}");
    assert!(!looks.is_empty(), "no look in {events:?}");
    for (t0, t1, _) in &looks {
        // A look only turns in place or holds still (at its end's step the follower
        // drives on).
        for (t, tw) in commands.iter().filter(|(t, _)| t0 < t && t < t1) {
            assert!(tw.vx.hypot(tw.vy) < 1e-9, "at {t} s a look drove {tw:?}");
        }
        // It turned, and turned back to where it began.
        let turned = commands
            .iter()
            .filter(|(t, _)| t0 < t && t <= t1)
            .any(|(_, tw)| tw.wz.abs() > 0.3);
        assert!(turned, "the look at {t0} s did not turn");
        let back = roomba::geometry::wrap_angle(at(*t1).yaw - at(*t0).yaw);
        assert!(back.abs() < 0.1, "the look at {t0} s ended {back} rad off");
    }
    // The fixes it held for made the robot surer: a look halves the sigma.
    assert!(looks.iter().any(|(_, _, (a, b))| *b < 0.6 * a), "{looks:?}");
    // And the robot drove on between the looks, touching nothing.
    let driven: f64 = truth
        .windows(2)
        .map(|w| (w[1].1.translation() - w[0].1.translation()).norm())
        .sum();
    assert!(driven > 2.0, "drove {driven} m");
    assert!(data.collisions.is_empty(), "{:?}", data.collisions);
}
