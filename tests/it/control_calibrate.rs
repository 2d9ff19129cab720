//! The calibration procedure on a simulated base observed through a noisy tag pose:
//! it recovers the true gain and deadband within 5 %, tunes PID gains whose step test
//! has bounded overshoot, refuses without a tag, and writes motors.toml atomically.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use roomba::calibration::plant::{BasePlant, MotorParams};
use roomba::calibration::{
    calibrate, fit_axis, save, write_atomic, Axis, CalibError, CalibPlan, Rig, Sample,
};
use roomba::control::ControlParams;
use roomba::drive::{DriveParams, Mecanum, MotorCalib};
use roomba::geometry::Pose2;
use roomba::msg::{Twist, WheelPwm};
use std::path::Path;

/// Plant sub-step, s.
const H: f64 = 0.005;
/// Time the rig waits after stopping for the wheels to spin down, s (≫ tau).
const SETTLE: f64 = 1.0;

/// The true motor, deliberately not the default calibration.
fn truth() -> MotorParams {
    MotorParams {
        gain: 0.083,
        deadband: 37.0,
        tau: 0.08,
    }
}

/// A simulated robot in front of a tag: poses from the tag are the true pose plus
/// noise, and the tag is out of view beyond `fov` rad of yaw or `range` m of travel.
struct PlantRig {
    plant: BasePlant,
    rng: ChaCha8Rng,
    pos_noise: Normal<f64>,
    yaw_noise: Normal<f64>,
    fov: f64,
    range: f64,
    /// Flip the measured motion (a robot with its wheel signs wrong).
    mirrored: bool,
    /// Observations left before the tag is lost (None: never).
    tag_budget: Option<usize>,
    /// Extra on-time of every forward drive, as a share (wheels stronger forward
    /// than back: a step there and back ends further on).
    forward_bias: f64,
}

impl PlantRig {
    fn new(seed: u64) -> Self {
        Self {
            plant: BasePlant::new(
                Mecanum::new(&DriveParams::default()),
                [truth(); 4],
                Pose2::identity(),
            ),
            rng: ChaCha8Rng::seed_from_u64(seed),
            pos_noise: Normal::new(0.0, 0.002).unwrap(),
            yaw_noise: Normal::new(0.0, 0.004).unwrap(),
            fov: 0.6,
            range: 1.0,
            mirrored: false,
            tag_budget: None,
            forward_bias: 0.0,
        }
    }
}

impl Rig for PlantRig {
    fn observe(&mut self) -> Result<Option<Pose2>, CalibError> {
        if let Some(b) = &mut self.tag_budget {
            if *b == 0 {
                return Ok(None);
            }
            *b -= 1;
        }
        let p = self.plant.pose();
        if p.yaw.abs() > self.fov || p.translation().norm() > self.range {
            return Ok(None);
        }
        let s = if self.mirrored { -1.0 } else { 1.0 };
        Ok(Some(Pose2::new(
            s * p.x + self.pos_noise.sample(&mut self.rng),
            s * p.y + self.pos_noise.sample(&mut self.rng),
            s * p.yaw + self.yaw_noise.sample(&mut self.rng),
        )))
    }

    fn drive(&mut self, pwm: WheelPwm, duration: f64) -> Result<f64, CalibError> {
        let forward = pwm.0.iter().all(|p| *p > 0);
        let extra = if forward { self.forward_bias } else { 0.0 };
        let n = (duration * (1.0 + extra) / H).round() as usize;
        for _ in 0..n {
            self.plant.step(&pwm, H);
        }
        for _ in 0..(SETTLE / H) as usize {
            self.plant.step(&WheelPwm::STOP, H);
        }
        Ok((n as f64 * H) / (1.0 + extra))
    }
}

/// The whole procedure with the default settings.
fn run(rig: &mut PlantRig) -> Result<roomba::calibration::CalibReport, CalibError> {
    calibrate(
        rig,
        &DriveParams::default(),
        &ControlParams::default(),
        &CalibPlan::default(),
    )
}

fn within(got: f64, want: f64, frac: f64) -> bool {
    ((got - want) / want).abs() <= frac
}

#[test]
fn recovers_true_gain_and_deadband_within_5_percent() {
    for seed in 0..10 {
        let mut rig = PlantRig::new(seed);
        let report = run(&mut rig).unwrap();
        let t = truth();
        for fit in &report.fits {
            let c = fit.calib;
            assert!(
                within(c.gain, t.gain, 0.05) && within(c.deadband, t.deadband, 0.05),
                "seed {seed} {}: gain {} deadband {}",
                fit.axis.name(),
                c.gain,
                c.deadband
            );
            assert!(c.residual < 0.5, "residual {}", c.residual);
        }
        let tun = &report.tuning;
        assert!(tun.position_step.arrived && tun.heading_step.arrived);
        assert!(tun.position_ok && tun.heading_ok, "{tun:?}");
        assert!(tun.position_step.overshoot <= 0.05, "{tun:?}");
        assert!(tun.heading_step.overshoot <= 0.05, "{tun:?}");
        assert!(
            tun.position_step.settling < 5.0 && tun.heading_step.settling < 5.0,
            "{tun:?}"
        );
        let text = report.to_string();
        assert!(
            text.contains("residual") && text.contains("overshoot") && text.contains("settling")
        );
        // The robot stayed near its tag throughout (ladders go forth and back).
        assert!(rig.plant.pose().translation().norm() < 0.3);
    }
}

#[test]
fn per_wheel_fit_recovers_each_wheel_and_the_roller_efficiencies() {
    // Four different motors (the simulator's default truth) and slipping rollers.
    let motors =
        [(0.060, 44.0), (0.068, 38.0), (0.064, 49.0), (0.057, 41.0)].map(|(gain, deadband)| {
            MotorParams {
                gain,
                deadband,
                tau: 0.1,
            }
        });
    for seed in 0..5 {
        let mut rig = PlantRig::new(20 + seed);
        rig.plant = BasePlant::new(
            Mecanum::new(&DriveParams::default()),
            motors,
            Pose2::identity(),
        )
        .with_slip(0.9, 0.95);
        let report = run(&mut rig).unwrap();
        let w = report.calib.wheels.expect("per-wheel calibration written");
        for (k, (got, want)) in w.to_array().iter().zip(motors).enumerate() {
            assert!(
                within(got.gain, want.gain, 0.05) && within(got.deadband, want.deadband, 0.05),
                "seed {seed} wheel {k}: gain {} (true {}) deadband {} (true {})",
                got.gain,
                want.gain,
                got.deadband,
                want.deadband
            );
        }
        // As strong both ways: one line per wheel (the F tests find no backward one).
        assert!(
            w.to_array().iter().all(|g| g.reverse.is_none()),
            "seed {seed}: {w:?}"
        );
        assert!(within(w.strafe, 0.9, 0.03), "strafe {}", w.strafe);
        assert!(within(w.rotate, 0.95, 0.03), "rotate {}", w.rotate);
        assert!(report.to_string().contains("wheel FL"));
    }
}

#[test]
fn per_axis_fit_sees_roller_slip() {
    // Rollers that deliver 85 % of the sideways and 92 % of the yaw motion: the strafe
    // and rotate gains come out lower by those factors, the deadbands unchanged.
    let mut rig = PlantRig::new(11);
    rig.plant = rig.plant.clone().with_slip(0.85, 0.92);
    let report = run(&mut rig).unwrap();
    let t = truth();
    for (fit, eff) in report.fits.iter().zip([1.0, 0.85, 0.92]) {
        let c = fit.calib;
        assert!(
            within(c.gain, t.gain * eff, 0.05) && within(c.deadband, t.deadband, 0.05),
            "{}: gain {} (want {}) deadband {}",
            fit.axis.name(),
            c.gain,
            t.gain * eff,
            c.deadband
        );
    }
    assert!(report.fits[1].calib.gain < report.fits[0].calib.gain);
}

#[test]
fn tuning_slows_down_for_the_seeds_delay() {
    let fast = CalibPlan {
        delay: 0.05,
        ..CalibPlan::default()
    };
    let slow = CalibPlan {
        delay: 0.9, // the seed's capture-to-detection delay
        ..CalibPlan::default()
    };
    let d = DriveParams::default();
    let c = ControlParams::default();
    let cal = MotorCalib::default();
    let a = roomba::calibration::tune(&d, &c, &cal, &fast).unwrap();
    let b = roomba::calibration::tune(&d, &c, &cal, &slow).unwrap();
    assert!(b.pid.position.kp < a.pid.position.kp, "{a:?} {b:?}");
    assert!(
        b.position_step.overshoot <= 0.05 && b.position_step.arrived,
        "{b:?}"
    );
}

#[test]
fn refuses_without_a_tag() {
    let mut rig = PlantRig::new(0);
    rig.tag_budget = Some(0);
    let e = run(&mut rig).unwrap_err();
    assert!(matches!(e, CalibError::NoTag { .. }));
    assert!(
        e.to_string()
            .contains("no AprilTag in view before the forward ladder"),
        "{e}"
    );
    // Lost mid-ladder: says where.
    let mut rig = PlantRig::new(0);
    rig.tag_budget = Some(10);
    let e = run(&mut rig).unwrap_err();
    assert!(e.to_string().contains("after forward step 2"), "{e}");
}

#[test]
fn wrong_wheel_signs_are_reported() {
    let mut rig = PlantRig::new(0);
    rig.mirrored = true;
    let e = run(&mut rig).unwrap_err();
    assert!(matches!(e, CalibError::WrongDirection { .. }), "{e}");
    assert!(e.to_string().contains("signs"), "{e}");
}

#[test]
fn fit_is_exact_on_exact_data_and_rejects_stalls() {
    let samples: Vec<Sample> = [50.0, 80.0, 120.0, -50.0, -80.0, 20.0]
        .into_iter()
        .map(|p: f64| Sample {
            pwm: p,
            speed: p.signum() * (0.05 * (p.abs() - 30.0)).max(0.0),
            twist: Twist::default(),
        })
        .collect();
    let c = fit_axis(Axis::Forward, &samples).unwrap();
    assert!((c.gain - 0.05).abs() < 1e-12 && (c.deadband - 30.0).abs() < 1e-9);
    assert!(c.residual < 1e-12);
    let stalled: Vec<Sample> = [20.0, 30.0, 40.0]
        .into_iter()
        .map(|p| Sample {
            pwm: p,
            speed: 0.0,
            twist: Twist::default(),
        })
        .collect();
    let e = fit_axis(Axis::Strafe, &stalled).unwrap_err();
    assert!(e.to_string().contains("0 of 3"), "{e}");
}

#[test]
fn atomic_write_replaces_or_keeps_the_old_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("motors.toml");
    std::fs::write(&path, "old").unwrap();
    let mut rig = PlantRig::new(4);
    let report = run(&mut rig).unwrap();
    // Dry run: text returned, file untouched.
    let text = save(&report, &path, true).unwrap();
    assert_eq!(std::fs::read_to_string(&path).unwrap(), "old");
    // A failure before the rename leaves the old file: a target name so long that the
    // temporary file's name beside it exceeds NAME_MAX.
    let long = dir.path().join("m".repeat(250));
    std::fs::write(&long, "old").unwrap();
    let e = save(&report, &long, false).unwrap_err();
    assert!(e.to_string().contains("previous file is unchanged"), "{e}");
    assert!(e.to_string().contains("create temp file"), "{e}");
    assert_eq!(std::fs::read_to_string(&long).unwrap(), "old");
    // Success: the new file parses back to the same calibration; no temp file left.
    assert_eq!(save(&report, &path, false).unwrap(), text);
    let back = MotorCalib::load(&path).unwrap();
    assert_eq!(back, report.calib);
    assert!(
        MotorCalib::load_file(&path).unwrap().measured,
        "`roomba calibrate` writes measured = true"
    );
    assert!(roomba::files::temp_files(&path).is_empty());
    // A directory that does not exist is an error naming the file.
    let e = write_atomic(Path::new("/nonexistent/dir/motors.toml"), b"x").unwrap_err();
    assert!(
        e.to_string().contains("/nonexistent/dir/motors.toml"),
        "{e}"
    );
}

#[test]
fn a_robot_stronger_forward_than_back_is_brought_home_and_calibrates() {
    // 30 % more forward than back: each pair there and back ends up to 8 cm further on,
    // past the tag's 0.45 m of view within the ladder, unless brought back.
    let mut rig = PlantRig::new(3);
    rig.forward_bias = 0.3;
    rig.range = 0.45;
    let report = run(&mut rig).expect("calibrates");
    let end = rig.plant.pose();
    assert!(end.translation().norm() < 0.1, "ended at {end:?}");
    assert!(report.fits.iter().all(|f| f.calib.gain > 0.0));
}
