//! Calibration through the real serial driver: a pty stands in for the MegaPi, its
//! frames drive a simulated base, a noisy tag pose observes it; the fit recovers the
//! true gain and deadband within 5 %. A stop signal mid-step ends the ladder with the
//! stop frames within one driver period; the first wheel check names a dead wheel; a
//! step that moves too far is cut short and backed off.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use roomba::calibration::plant::{BasePlant, MotorParams};
use roomba::calibration::{calibrate, check_wheels, CalibError, CalibPlan, DriverRig, RigEnv};
use roomba::control::ControlParams;
use roomba::drive::megapi::{encode_banner, Decoder, Frame, ACK};
use roomba::drive::{DriveParams, Mecanum, PortMap};
use roomba::geometry::Pose2;
use roomba::hw::serial::{MotorDriver, SerialConnector, TickOutcome};
use roomba::hw::signals::StopSignal;
use roomba::msg::WheelPwm;
use serialport::{SerialPort, TTYPort};
use std::io::{Read, Write};
use std::path::PathBuf;
use std::time::Duration;

/// Plant sub-step, s.
const H: f64 = 0.005;

/// Bound on waiting for bytes already written into the pty (only a failing test waits).
const PTY_WAIT: Duration = Duration::from_secs(2);

fn truth() -> MotorParams {
    MotorParams {
        gain: 0.09,
        deadband: 44.0,
        tau: 0.06,
    }
}

/// A virtual board on the pty master plus the simulated base it drives.
struct PtyEnv {
    master: TTYPort,
    _slave: TTYPort,
    dec: Decoder,
    map: PortMap,
    plant: BasePlant,
    pwm: WheelPwm,
    t: f64,
    booted: bool,
    rng: ChaCha8Rng,
    noise: Normal<f64>,
    /// Raise this signal on the flag once the clock passes the time (while moving).
    signal_at: Option<(f64, StopSignal, i32)>,
    /// When it was raised, and the PWM of the last cycle the board got before it.
    raised: Option<(f64, WheelPwm)>,
    /// Cut a step short once the base is this far from its last observed pose, m.
    limit: Option<f64>,
    /// The true pose at the last observation.
    rest: Pose2,
    /// The capture-to-pose delay this "camera" measured, s.
    delay: Option<f64>,
}

impl PtyEnv {
    /// The driver just sent one cycle (four motor frames, after a reset on the first):
    /// read exactly that, apply it, acknowledge like the firmware.
    fn take_cycle(&mut self) {
        let mut runs = 0;
        let mut buf = [0u8; 64];
        while runs < 4 {
            let n = self.master.read(&mut buf).expect("a cycle from the driver");
            for f in self.dec.push(&buf[..n]).collect::<Vec<_>>() {
                match f {
                    Frame::MotorRun { port, speed } => {
                        let (i, pwm) = self.map.from_wire(port, speed).expect("known port");
                        self.pwm.0[i] = pwm;
                        runs += 1;
                    }
                    Frame::Reset => self.pwm = WheelPwm::STOP,
                    other => panic!("unexpected frame {other:?}"),
                }
                self.master.write_all(&ACK).unwrap();
            }
        }
    }
}

impl RigEnv for PtyEnv {
    fn now(&self) -> f64 {
        self.t
    }

    fn wait_until(&mut self, t: f64) -> Result<(), CalibError> {
        if !self.booted {
            // The board reboots when the port opens and prints its banner.
            self.master.write_all(&encode_banner("0e.01.018")).unwrap();
            self.booted = true;
        }
        while self.t < t {
            let h = H.min(t - self.t);
            self.plant.step(&self.pwm, h);
            self.t += h;
        }
        // Land exactly on `t`: the driver compares deadlines exactly.
        self.t = self.t.max(t);
        if let Some((at, flag, sig)) = &self.signal_at {
            if self.raised.is_none() && self.t >= *at && self.pwm != WheelPwm::STOP {
                flag.trigger(*sig);
                self.raised = Some((self.t, self.pwm));
            }
        }
        Ok(())
    }

    fn on_tick(&mut self, outcome: TickOutcome) -> Result<(), CalibError> {
        if let TickOutcome::Sent(_) = outcome {
            self.take_cycle();
        }
        Ok(())
    }

    fn step_limit(&mut self) -> Result<Option<String>, CalibError> {
        let moved = (self.plant.pose().translation() - self.rest.translation()).norm();
        Ok(self
            .limit
            .filter(|l| moved > *l)
            .map(|l| format!("moved {moved:.3} m (limit {l} m)")))
    }

    fn measured_delay(&self) -> Option<f64> {
        self.delay
    }

    fn observe(&mut self) -> Result<Option<Pose2>, CalibError> {
        self.rest = self.plant.pose();
        let p = self.plant.pose();
        let n = &self.noise;
        Ok(Some(Pose2::new(
            p.x + n.sample(&mut self.rng),
            p.y + n.sample(&mut self.rng),
            p.yaw + 2.0 * n.sample(&mut self.rng),
        )))
    }
}

#[test]
fn calibration_through_the_serial_driver_recovers_gain_and_deadband() {
    let drive = DriveParams::default();
    let (mut driver, env) = pty_rig_parts([truth(); 4], 0.002);
    // The robot's camera measured 80 ms from capture to pose.
    let env = PtyEnv {
        delay: Some(0.08),
        ..env
    };
    let mut rig = DriverRig {
        driver: &mut driver,
        env,
        settle: 0.5,
        connect_timeout: 5.0,
        stop: StopSignal::default(),
    };
    // Holds that are whole numbers of the driver's 50 ms period.
    let mut plan = CalibPlan::default();
    plan.axes[0].hold = 0.6;
    plan.axes[1].hold = 0.6;
    plan.axes[2].hold = 0.25;
    let report = calibrate(&mut rig, &drive, &ControlParams::default(), &plan).unwrap();
    let t = truth();
    for fit in &report.fits {
        let c = fit.calib;
        assert!(
            ((c.gain - t.gain) / t.gain).abs() < 0.05
                && ((c.deadband - t.deadband) / t.deadband).abs() < 0.05,
            "{}: gain {} deadband {}",
            fit.axis.name(),
            c.gain,
            c.deadband
        );
    }
    println!("{report}");
    // The gains are tuned for the delay measured, not the plan's.
    let pid = report.calib.pid.expect("tuned gains");
    assert_ne!(plan.delay, 0.08);
    assert_eq!(pid.delay, 0.08, "tuned for {} s", pid.delay);
    assert!(rig.env.t > 10.0, "the ladder ran on the simulated clock");
    assert_eq!(rig.driver.stats().connects, 1);
}

/// Every frame the board has not read yet (the driver wrote them before returning).
fn drain(master: &mut TTYPort) -> Vec<Frame> {
    master.set_timeout(Duration::from_millis(200)).unwrap();
    let mut dec = Decoder::new();
    let mut out = Vec::new();
    let mut buf = [0u8; 256];
    while let Ok(n) = master.read(&mut buf) {
        if n == 0 {
            break;
        }
        out.extend(dec.push(&buf[..n]));
    }
    out
}

#[test]
fn a_stop_signal_mid_step_stops_the_wheels_within_one_driver_period() {
    for (sig, name) in [
        (nix::libc::SIGINT, "SIGINT"),
        (nix::libc::SIGTERM, "SIGTERM"),
        (nix::libc::SIGHUP, "SIGHUP"),
        (nix::libc::SIGQUIT, "SIGQUIT"),
    ] {
        let drive = DriveParams::default();
        let (mut driver, env) = pty_rig_parts([truth(); 4], 0.002);
        let stop = StopSignal::default();
        // A few steps into the ladder, mid-hold.
        let env = PtyEnv {
            signal_at: Some((4.03, stop.clone(), sig)),
            ..env
        };
        let mut rig = DriverRig {
            driver: &mut driver,
            env,
            settle: 0.5,
            connect_timeout: 5.0,
            stop,
        };
        let err = calibrate(
            &mut rig,
            &drive,
            &ControlParams::default(),
            &CalibPlan::default(),
        )
        .unwrap_err();
        assert_eq!(
            err.to_string(),
            format!("interrupted by {name}: wheels stopped")
        );
        let (at, moving) = rig.env.raised.expect("the signal was raised mid-step");
        assert_ne!(moving, WheelPwm::STOP);
        assert!(
            rig.env.t - at <= drive.period() + 1e-9,
            "{name}: stop frames {} s after the signal",
            rig.env.t - at
        );
        // The board's last frames: a zero run on every wheel's port, then a reset.
        let frames = drain(&mut rig.env.master);
        let map = PortMap::new(&drive);
        let n = frames.len();
        assert!(n >= 5, "{name}: {frames:?}");
        assert_eq!(frames[n - 1], Frame::Reset, "{name}");
        let mut zeroed = [false; 4];
        for f in &frames[n - 5..n - 1] {
            match f {
                Frame::MotorRun { port, speed } => {
                    let (i, pwm) = map.from_wire(*port, *speed).unwrap();
                    assert_eq!(pwm, 0, "{name}: {f:?}");
                    zeroed[i] = true;
                }
                other => panic!("{name}: {other:?}"),
            }
        }
        assert_eq!(zeroed, [true; 4], "{name}");
    }
}

/// A board on a pty driving a base whose wheels are `wheels`, behind a fresh driver.
/// A driver on a fresh pty and the board-and-plant behind it: `wheels` true, poses
/// observed with `noise` m (twice that in rad).
fn pty_rig_parts(wheels: [MotorParams; 4], noise: f64) -> (MotorDriver<SerialConnector>, PtyEnv) {
    let (mut master, slave) = TTYPort::pair().expect("pty pair");
    master.set_timeout(PTY_WAIT).unwrap();
    let path = PathBuf::from(slave.name().unwrap());
    let drive = DriveParams::default();
    let driver = MotorDriver::new(&drive, SerialConnector::new(&path, drive.baud));
    let env = PtyEnv {
        master,
        _slave: slave,
        dec: Decoder::new(),
        map: PortMap::new(&drive),
        plant: BasePlant::new(Mecanum::new(&drive), wheels, Pose2::identity()),
        pwm: WheelPwm::STOP,
        t: 0.0,
        booted: false,
        rng: ChaCha8Rng::seed_from_u64(7),
        noise: Normal::new(0.0, noise).unwrap(),
        signal_at: None,
        raised: None,
        limit: None,
        rest: Pose2::identity(),
        delay: None,
    };
    (driver, env)
}

#[test]
fn the_wheel_check_passes_four_good_wheels_and_names_a_dead_one() {
    let drive = DriveParams::default();
    let (mut driver, env) = pty_rig_parts([truth(); 4], 0.0005);
    let mut rig = DriverRig {
        driver: &mut driver,
        env,
        settle: 0.5,
        connect_timeout: 5.0,
        stop: StopSignal::default(),
    };
    check_wheels(&mut rig, drive.ports, 90, 0.5).unwrap();
    // Each pulse is undone by the same pulse back: the robot ends near its start.
    let end = rig.env.plant.pose();
    assert!(end.translation().norm() < 0.02, "{end:?}");

    let mut dead = [truth(); 4];
    dead[2].gain = 0.0;
    let (mut driver, env) = pty_rig_parts(dead, 0.0005);
    let mut rig = DriverRig {
        driver: &mut driver,
        env,
        settle: 0.5,
        connect_timeout: 5.0,
        stop: StopSignal::default(),
    };
    let err = check_wheels(&mut rig, drive.ports, 90, 0.5).unwrap_err();
    assert!(
        matches!(
            err,
            CalibError::WheelCheck {
                wheel: "BL",
                port: 3,
                ..
            }
        ),
        "{err}"
    );
    assert!(err.to_string().contains("BL wheel (port 3)"), "{err}");
}

#[test]
fn a_step_that_moves_too_far_is_cut_short_stopped_and_backed_off() {
    let drive = DriveParams::default();
    let (mut driver, mut env) = pty_rig_parts([truth(); 4], 0.0005);
    env.limit = Some(0.05);
    let mut rig = DriverRig {
        driver: &mut driver,
        env,
        settle: 0.5,
        connect_timeout: 5.0,
        stop: StopSignal::default(),
    };
    let mut plan = CalibPlan::default();
    plan.axes[0].pwm = vec![180.0];
    plan.axes[0].hold = 1.2;
    plan.axes[0].max_hold = 1.2;
    let err = calibrate(&mut rig, &drive, &ControlParams::default(), &plan).unwrap_err();
    assert!(
        matches!(&err, CalibError::StepLimit { reason, .. } if reason.contains("limit 0.05 m")),
        "{err}"
    );
    // Cut at the limit (not after the full 1.2 s, ~0.4 m) and backed off to near the
    // start; the wheels are still.
    let end = rig.env.plant.pose();
    assert!(end.translation().norm() < 0.03, "{end:?}");
    assert_eq!(rig.env.pwm, WheelPwm::STOP);
}
