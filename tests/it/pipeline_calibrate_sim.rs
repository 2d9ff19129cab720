//! `roomba calibrate` in the simulator: the calibration procedure drives the real
//! serial driver into the virtual MegaPi on a pty and measures the motion with the
//! camera; each wheel's fitted curve must predict the simulator's true wheel speed
//! (a curve of another shape, off nominal) both ways, and the rollers' efficiencies,
//! within the bounds below.

use roomba::calibration::sim_rig::calibrate_in_sim;
use roomba::calibration::CalibPlan;
use roomba::config::Config;
use roomba::geometry::Pose2;
use roomba::sim::CameraMode;
use roomba::vision::CameraModel;
use std::path::Path;

fn root(p: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

/// The speed the simulator's truth gives wheel `i` at physical PWM `pwm` (a turning
/// wheel, so its running deadband), as the calibration sees it: forward-equivalent
/// (the forward slip taken off) and on the nominal radius (the true one and the
/// wheel's own error folded in). The battery sag over a calibration is under 0.5 %.
fn true_speed(cfg: &Config, i: usize, pwm: f64) -> f64 {
    let p = &cfg.sim;
    let t = &p.wheels[i];
    // The port PWM that turns the wheel this way (lossless: |pwm| <= 190).
    let port = (t.sign * pwm).round() as i16;
    let c = p.saturation / (1.0 - p.saturation);
    let rim = t.steady_speed(port, c, 1.0).abs() * (1.0 + t.radius_error);
    rim * p.wheel_radius / cfg.drive.wheel_radius * (1.0 - p.slip[0])
}

/// PWMs the follower uses (0.25 m/s is about PWM 190 on these wheels).
const USED_PWM: [f64; 5] = [70.0, 100.0, 130.0, 160.0, 190.0];

#[test]
fn the_fitted_curves_predict_the_true_wheel_speeds() {
    // The shipped truth: wheels off their nominal radius and each other, a motor
    // curve that flattens towards full PWM, each wheel weaker or stronger backward,
    // stiction, a camera off its calibration, the tags off their survey.
    let mut cfg = Config::load(&root("config.toml")).unwrap();
    cfg.sim.camera = CameraMode::Fast;
    let camera = CameraModel::load(&root("calib/camera.toml")).unwrap();
    let plan = CalibPlan {
        delay: cfg.sim.delay,
        ..CalibPlan::default()
    };
    // Facing the obstacle's tag 0.45 m ahead, clear of every wall.
    let report = calibrate_in_sim(&cfg, &camera, Pose2::new(0.6, 1.25, 0.0), &plan).unwrap();
    let wheels = report.calib.wheels.expect("per-wheel calibration");
    eprintln!("{report}");
    // The curve bends: a straight line through these wheels mispredicts the ends.
    assert!(wheels.curvature > 0.05, "curvature {}", wheels.curvature);
    // Each wheel's curve, both ways, at the PWMs the follower uses.
    let mut worst: f64 = 0.0;
    for (i, w) in wheels.to_array().iter().enumerate() {
        for forward in [true, false] {
            let curve = w.curve(forward, wheels.curvature);
            for p in USED_PWM {
                let want = true_speed(&cfg, i, if forward { p } else { -p });
                let e = (curve.speed(p) - want) / want;
                worst = worst.max(e.abs());
                assert!(
                    (curve.speed(p) - want).abs() <= (SPEED_TOL * want).max(SPEED_FLOOR),
                    "wheel {i} {} at PWM {p}: {:.3} rad/s vs true {want:.3} ({:+.1} %)",
                    if forward { "forward" } else { "backward" },
                    curve.speed(p),
                    100.0 * e
                );
            }
        }
        let d = cfg.sim.wheels[i].deadband;
        assert!(
            (w.deadband - d).abs() < 5.0,
            "wheel {i}: deadband {} vs {d}",
            w.deadband
        );
    }
    eprintln!("worst wheel speed error {:.1} %", 100.0 * worst);
    // The right wheels stronger backward than the left ones: a base that curves when
    // it backs unless each wheel keeps its own backward gain. That side-to-side
    // asymmetry (what the yaw sees) is recovered, at PWM 130.
    let side = |ratio: &dyn Fn(usize) -> f64| 0.5 * (ratio(1) + ratio(3) - ratio(0) - ratio(2));
    let fitted = side(&|i| {
        let w = &wheels.to_array()[i];
        w.curve(false, wheels.curvature).speed(130.0) / w.curve(true, wheels.curvature).speed(130.0)
    });
    let truth = side(&|i| true_speed(&cfg, i, -130.0) / true_speed(&cfg, i, 130.0));
    eprintln!("backward side-to-side asymmetry {fitted:.3} for {truth:.3}");
    assert!(wheels.to_array().iter().all(|w| w.reverse.is_some()));
    assert!((fitted - truth).abs() < 0.03, "{fitted} for {truth}");
    // The rollers: strafe and yaw relative to forward (the yaw also on the true lever).
    let p = &cfg.sim;
    let lever = (p.half_length + p.half_width) / (cfg.drive.half_length + cfg.drive.half_width);
    for (got, k, scale) in [(wheels.strafe, 1, 1.0), (wheels.rotate, 2, 1.0 / lever)] {
        let want = (1.0 - p.slip[k]) / (1.0 - p.slip[0]) * scale;
        eprintln!("efficiency {k}: {got:.4} vs {want:.4}");
        assert!(
            (got - want).abs() / want <= EFFICIENCY_TOL,
            "efficiency {k}: {got} vs {want}"
        );
    }
    // The nominal file was deliberately wrong: calibration had something to find.
    let nominal = roomba::drive::MotorCalib::load(&root("calib/motors.toml")).unwrap();
    assert!((nominal.forward.gain - report.calib.forward.gain).abs() / nominal.forward.gain > 0.05);
}

/// How far a fitted wheel speed may be off the truth: the camera's own errors (its
/// focal length 1.2 % long) and the tags' pose noise over sub-second steps.
const SPEED_TOL: f64 = 0.08;
/// ... or this much, wheel rad/s, near the deadband (the tag noise over a slow step).
const SPEED_FLOOR: f64 = 0.2;
/// How far a roller efficiency may be off the truth.
const EFFICIENCY_TOL: f64 = 0.08;

#[test]
fn refuses_when_no_tag_is_in_view() {
    let mut cfg = Config::load(&root("config.toml")).unwrap();
    cfg.sim.camera = CameraMode::Fast;
    let camera = CameraModel::load(&root("calib/camera.toml")).unwrap();
    // In the corner facing into it: no tag in the field of view.
    let err = calibrate_in_sim(
        &cfg,
        &camera,
        Pose2::new(0.2, 0.2, -2.356),
        &CalibPlan::default(),
    )
    .unwrap_err();
    assert!(err.to_string().contains("no AprilTag in view"), "{err}");
}

#[test]
fn each_wheel_is_fitted_both_ways_on_a_base_weaker_one_way() {
    // Each wheel's reverse gain off its forward one by up to 10 %, as the simulator's
    // truth: the fit's backward curve over its forward one recovers each within 6 %.
    let mut cfg = Config::load(&root("config.toml")).unwrap();
    cfg.sim.camera = CameraMode::Fast;
    let truth = [0.9, 1.1, 0.95, 1.05];
    for (w, r) in cfg.sim.wheels.iter_mut().zip(truth) {
        w.reverse_gain = r;
    }
    let camera = CameraModel::load(&root("calib/camera.toml")).unwrap();
    let plan = CalibPlan {
        delay: cfg.sim.delay,
        ..CalibPlan::default()
    };
    let report = calibrate_in_sim(&cfg, &camera, Pose2::new(0.6, 1.25, 0.0), &plan).unwrap();
    let calib = report.calib.wheels.unwrap();
    for (i, (w, r)) in calib.to_array().iter().zip(truth).enumerate() {
        assert!(w.reverse.is_some(), "wheel {i}: a backward line");
        // Backward over forward speed where the follower drives.
        for p in [100.0, 160.0] {
            let ratio =
                w.curve(false, calib.curvature).speed(p) / w.curve(true, calib.curvature).speed(p);
            let want = true_speed(&cfg, i, -p) / true_speed(&cfg, i, p);
            eprintln!("wheel {i} PWM {p}: {ratio:.3} for {want:.3}");
            assert!(
                (ratio - want).abs() < 0.06,
                "wheel {i} at PWM {p}: {ratio} for {want} ({r}): {w:?}"
            );
        }
        // The deadband is one wheel's, whichever way (within what the curve's bend and
        // the stiction leave of it: the speeds above are what the follower uses).
        let d = cfg.sim.wheels[i].deadband;
        assert!((w.deadband - d).abs() < 8.0 && (w.reverse.unwrap().deadband - d).abs() < 8.0);
    }
    // The report prints each wheel's backward line.
    assert!(report.to_string().contains("(backward "), "{report}");
}

/// The true motion per metre (along, across, turn) of a simulator with `cfg`'s truth
/// under the PWM `model` gives for `twist`, held `hold` s from rest, then stopped.
fn driven(
    cfg: &Config,
    model: &roomba::drive::MotorModel,
    twist: roomba::msg::Twist,
    hold: f64,
) -> [f64; 3] {
    let mut sim = cfg.simulator().unwrap();
    let start = Pose2::new(1.0, 0.6, 0.0);
    sim.set_true_pose(start).unwrap();
    sim.set_wheel_pwm(model.command(&twist).pwm);
    sim.advance(hold).unwrap();
    sim.set_wheel_pwm(roomba::msg::WheelPwm::STOP);
    sim.advance(0.8).unwrap();
    let d = start.between(&sim.true_pose());
    let travel = d.translation().norm();
    [d.x / travel, d.y / travel, d.yaw / travel]
}

#[test]
fn the_check_drive_measures_what_the_fitted_base_does_and_the_model_undoes_it() {
    // Robot R = 1 of the robustness matrix: its fitted wheels leave a base that turns
    // as it drives; the check drive sees it and the motor model then drives straighter.
    let mut cfg = Config::load(&root("config.toml")).unwrap();
    cfg.sim.camera = CameraMode::Fast;
    let (w, h) = (cfg.world.width, cfg.world.height);
    roomba::sim::randomize::randomize(&mut cfg.sim, 1, w, h);
    let camera = CameraModel::load(&root("calib/camera.toml")).unwrap();
    let plan = CalibPlan {
        delay: cfg.sim.delay,
        ..CalibPlan::default()
    };
    let report = calibrate_in_sim(&cfg, &camera, Pose2::new(0.6, 1.25, 0.0), &plan).unwrap();
    eprintln!("{report}");
    let body = report.calib.body.expect("the check drive's [body]");
    assert_eq!(report.moves.len(), 8);
    assert!(
        report.to_string().contains("check    at 0.25 m/s"),
        "{report}"
    );
    let plain = roomba::drive::MotorModel::new(
        &cfg.drive,
        &roomba::drive::MotorCalib {
            body: None,
            ..report.calib
        },
    );
    let checked = roomba::drive::MotorModel::new(&cfg.drive, &report.calib);
    // Each way at the check's speed: what the check measured is what the base does
    // (its turn per metre within the tag's noise over the check's 0.2 m moves), and
    // it is undone (driven 0.5 m, so the check's own moves are not what is judged).
    use roomba::msg::Twist;
    for (name, twist, col, along) in [
        ("forward", Twist::new(0.25, 0.0, 0.0), body.forward, 0),
        ("backward", Twist::new(-0.25, 0.0, 0.0), body.backward, 0),
        ("left", Twist::new(0.0, 0.25, 0.0), body.left, 1),
    ] {
        let before = driven(&cfg, &plain, twist, 2.0);
        let after = driven(&cfg, &checked, twist, 2.0);
        // Per metre of travel, signed as the check's columns: per m/s asked for.
        let sign = (twist.vx + twist.vy).signum();
        let (turn, fixed) = (sign * before[2], sign * after[2]);
        eprintln!(
            "{name}: turn {turn:+.3} rad/m measured {:+.3}, with [body] {fixed:+.3}; across {:+.3} -> {:+.3}",
            col[2],
            sign * before[1 - along],
            sign * after[1 - along]
        );
        assert!(
            (col[2] - turn).abs() < 0.08,
            "{name}: {col:?} vs {before:?}"
        );
        assert!(
            fixed.abs() < (0.5 * turn.abs()).max(0.04),
            "{name}: {after:?} vs {before:?}"
        );
    }
}
