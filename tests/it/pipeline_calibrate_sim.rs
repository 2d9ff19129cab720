//! `roomba calibrate` in the simulator: the calibration procedure drives the real
//! serial driver into the virtual MegaPi on a pty and measures the motion with the
//! camera; it must recover the simulator's true gain and deadband per axis, and each
//! wheel's own gain and deadband and the rollers' efficiencies, within 5 %.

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

#[test]
fn recovers_the_true_gain_and_deadband_within_5_percent() {
    let mut cfg = Config::load(&root("config.toml")).unwrap();
    cfg.sim.camera = CameraMode::Fast;
    let camera = CameraModel::load(&root("calib/camera.toml")).unwrap();
    let mut plan = CalibPlan {
        delay: cfg.sim.delay,
        ..CalibPlan::default()
    };
    for a in plan.axes.iter_mut() {
        a.max_hold = a.max_hold.min(1.2);
    }
    // Facing the obstacle's tag 0.45 m ahead, clear of every wall.
    let report = calibrate_in_sim(&cfg, &camera, Pose2::new(0.6, 1.25, 0.0), &plan).unwrap();
    // The truth per axis: the wheels' mean gain less that axis's slip, mean deadband.
    let w = &cfg.sim.wheels;
    let gain = w.iter().map(|w| w.gain).sum::<f64>() / 4.0;
    let deadband = w.iter().map(|w| w.deadband).sum::<f64>() / 4.0;
    let axes = [
        report.calib.forward,
        report.calib.strafe,
        report.calib.rotate,
    ];
    for (k, (axis, name)) in axes.iter().zip(["forward", "strafe", "rotate"]).enumerate() {
        let want_gain = gain * (1.0 - cfg.sim.slip[k]);
        let eg = (axis.gain - want_gain).abs() / want_gain;
        let ed = (axis.deadband - deadband).abs() / deadband;
        assert!(
            eg <= 0.05,
            "{name}: gain {} vs true {want_gain} ({:.1} %)",
            axis.gain,
            100.0 * eg
        );
        assert!(
            ed <= 0.05,
            "{name}: deadband {} vs true {deadband} ({:.1} %)",
            axis.deadband,
            100.0 * ed
        );
    }
    // Per wheel: the forward-equivalent gain (true gain less the forward slip), the
    // deadband, and the strafe and yaw slip relative to forward.
    let wheels = report.calib.wheels.expect("per-wheel calibration");
    for (k, (got, truth)) in wheels.to_array().iter().zip(w.iter()).enumerate() {
        let want_gain = truth.gain * (1.0 - cfg.sim.slip[0]);
        let eg = (got.gain - want_gain).abs() / want_gain;
        let ed = (got.deadband - truth.deadband).abs() / truth.deadband;
        eprintln!(
            "wheel {k}: gain {:.5} vs {want_gain:.5} ({:.1} %), deadband {:.2} vs {} ({:.1} %)",
            got.gain,
            100.0 * eg,
            got.deadband,
            truth.deadband,
            100.0 * ed
        );
        assert!(eg <= 0.05 && ed <= 0.05, "wheel {k}: {got:?} vs {truth:?}");
    }
    for (got, k) in [(wheels.strafe, 1), (wheels.rotate, 2)] {
        let want = (1.0 - cfg.sim.slip[k]) / (1.0 - cfg.sim.slip[0]);
        eprintln!("efficiency {k}: {got:.4} vs {want:.4}");
        assert!(
            (got - want).abs() / want <= 0.05,
            "efficiency {k}: {got} vs {want}"
        );
    }
    // The nominal file was deliberately wrong: calibration had something to find.
    let nominal = roomba::drive::MotorCalib::load(&root("calib/motors.toml")).unwrap();
    assert!((nominal.forward.gain - axes[0].gain).abs() / axes[0].gain > 0.05);
}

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
    // truth: the fit's backward line over its forward one recovers each within 4 %.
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
    let wheels = report.calib.wheels.unwrap().to_array();
    for (i, (w, r)) in wheels.iter().zip(truth).enumerate() {
        let back = w.reverse.expect("a backward line").gain;
        let ratio = back / w.gain;
        assert!(
            (ratio - r).abs() < 0.04,
            "wheel {i}: {ratio} for {r}: {w:?}"
        );
        // The deadband is one wheel's, whichever way.
        let d = cfg.sim.wheels[i].deadband;
        assert!((w.deadband - d).abs() < 4.0 && (w.reverse.unwrap().deadband - d).abs() < 4.0);
    }
    // The report prints each wheel's backward line.
    assert!(report.to_string().contains("(backward "), "{report}");
}
