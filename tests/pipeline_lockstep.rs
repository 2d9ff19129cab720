//! End to end in lock-step: plan a small room and the default world, calibrate the
//! simulated robot (per wheel), follow the plan with the production stages (fast camera,
//! delay-compensated EKF, follower, real serial driver into the virtual MegaPi), and
//! check what it achieved against the product's targets; the same seed gives the same
//! run bit for bit.

use roomba::calibration::sim_rig::calibrate_in_sim;
use roomba::calibration::CalibPlan;
use roomba::config::Config;
use roomba::geometry::Pose2;
use roomba::metrics::coverage::{poses_from_waypoints, CoverageMap};
use roomba::planning::plan;
use roomba::runtime::{run_lockstep, RunOutcome, SimSetup};
use roomba::sim::CameraMode;
use roomba::vision::CameraModel;
use std::path::Path;

const SMALL_ROOM: &str = include_str!("data/small_room.toml");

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
    let mut cp = CalibPlan {
        delay: cfg.sim.delay,
        ..CalibPlan::default()
    };
    for a in cp.axes.iter_mut() {
        a.max_hold = a.max_hold.min(1.2);
    }
    let calib = calibrate_in_sim(&cfg, &camera, Pose2::new(0.75, 0.75, 0.0), &cp)
        .unwrap()
        .calib;
    let p = plan(&cfg.world, &cfg.robot, &cfg.planner).unwrap();
    let setup = SimSetup {
        config: &cfg,
        camera,
        calib,
        plan: p.waypoints.clone(),
    };
    let trace = run_lockstep(&setup).unwrap();
    let s = trace.summary();
    eprintln!("{}", serde_json::to_string_pretty(&s).unwrap());
    assert_eq!(trace.outcome, RunOutcome::Done, "{}", s.outcome);
    assert_eq!(s.waypoints_reached, s.waypoints_total);
    assert!(
        s.coverage_reachable >= 0.99,
        "coverage of reachable floor {}",
        s.coverage_reachable
    );
    assert_eq!(s.collisions, 0, "collisions");
    assert!(s.pose_rmse_m <= 0.02, "pose RMSE {}", s.pose_rmse_m);
    assert!(
        s.landmark_rmse_m <= 0.01,
        "landmark RMSE {}",
        s.landmark_rmse_m
    );
    assert!(
        (850.0..=1000.0).contains(&s.latency_p50_ms),
        "latency {}",
        s.latency_p50_ms
    );
    // The wheels were stopped at the end: the last PWM the driver wrote is zero.
    assert_eq!(
        trace.sent_pwm.last().map(|x| x.1),
        Some(roomba::msg::WheelPwm::STOP)
    );
}

/// Calibrate and run the plan of `cfg`'s world; the trace and the plan's coverage.
fn calibrate_and_run(
    cfg: &Config,
    camera: CameraModel,
    calib_pose: Pose2,
) -> (roomba::runtime::RunTrace, f64) {
    let mut cp = CalibPlan {
        delay: cfg.sim.delay,
        ..CalibPlan::default()
    };
    for a in cp.axes.iter_mut() {
        a.max_hold = a.max_hold.min(1.2);
    }
    let calib = calibrate_in_sim(cfg, &camera, calib_pose, &cp)
        .unwrap()
        .calib;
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
    };
    (run_lockstep(&setup).unwrap(), planned)
}

/// Closest the true footprint came to a wall or an obstacle over the run, m (corner to
/// edge distances, exact for two non-overlapping rectangles).
fn closest_approach(cfg: &Config, trace: &roomba::runtime::RunTrace) -> f64 {
    let w = &cfg.world;
    let size = nalgebra::Vector2::new(cfg.robot.length, cfg.robot.width);
    let mut best = f64::INFINITY;
    for t in &trace.truth {
        let fp = roomba::geometry::Rect::new(t.pose.translation(), size, t.pose.yaw);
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
    let (trace, planned) = calibrate_and_run(&cfg, camera, Pose2::new(0.6, 1.25, 0.0));
    let s = trace.summary();
    eprintln!("{}", serde_json::to_string_pretty(&s).unwrap());
    assert_eq!(trace.outcome, RunOutcome::Done, "{}", s.outcome);
    assert_eq!(s.collisions, 0, "collisions");
    assert!(s.coverage_reachable >= 0.99, "{}", s.coverage_reachable);
    assert!(
        s.coverage_free >= planned - 0.01,
        "free coverage {} vs planned {planned}",
        s.coverage_free
    );
    assert!(s.coverage_free >= 0.95, "free coverage {}", s.coverage_free);
    // The perimeter passes 2 cm from the walls: the true footprint kept a clearance.
    let closest = closest_approach(&cfg, &trace);
    eprintln!("closest approach of the true footprint: {closest:.4} m");
    assert!(closest >= 0.005, "closest approach {closest} m");
    assert!(s.pose_rmse_m <= 0.02, "pose RMSE {}", s.pose_rmse_m);
    assert!(
        s.landmark_rmse_m <= 0.02,
        "landmark RMSE {}",
        s.landmark_rmse_m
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
        };
        run_lockstep(&setup).unwrap()
    };
    let (a, b) = (run(), run());
    assert_eq!(a.truth.len(), b.truth.len());
    let bytes = |t: &roomba::runtime::RunTrace| -> Vec<u8> {
        t.truth.iter().flat_map(|s| s.to_le_bytes()).collect()
    };
    assert!(
        bytes(&a) == bytes(&b),
        "ground truth differs between two runs with one seed"
    );
    assert_eq!(a.estimates.len(), b.estimates.len());
    for ((ta, ea), (tb, eb)) in a.estimates.iter().zip(&b.estimates) {
        assert_eq!(ta.to_bits(), tb.to_bits());
        assert_eq!(ea.pose.x.to_bits(), eb.pose.x.to_bits());
        assert_eq!(ea.pose.y.to_bits(), eb.pose.y.to_bits());
        assert_eq!(ea.pose.yaw.to_bits(), eb.pose.yaw.to_bits());
    }
}
