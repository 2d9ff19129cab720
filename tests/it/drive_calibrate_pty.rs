//! Calibration through the real serial driver: a pty stands in for the MegaPi, its
//! frames drive a simulated base, a noisy tag pose observes it; the fit recovers the
//! true gain and deadband within 5 %.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use roomba::calibration::plant::{BasePlant, MotorParams};
use roomba::calibration::{calibrate, CalibError, CalibPlan, DriverRig, RigEnv};
use roomba::control::ControlParams;
use roomba::drive::megapi::{encode_banner, Decoder, Frame, ACK};
use roomba::drive::{DriveParams, Mecanum, PortMap};
use roomba::geometry::Pose2;
use roomba::hw::serial::{MotorDriver, SerialConnector, TickOutcome};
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
        Ok(())
    }

    fn on_tick(&mut self, outcome: TickOutcome) -> Result<(), CalibError> {
        if let TickOutcome::Sent(_) = outcome {
            self.take_cycle();
        }
        Ok(())
    }

    fn observe(&mut self) -> Result<Option<Pose2>, CalibError> {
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
    let (mut master, slave) = TTYPort::pair().expect("pty pair");
    master.set_timeout(PTY_WAIT).unwrap();
    let path = PathBuf::from(slave.name().unwrap());
    let drive = DriveParams::default();
    let mut driver = MotorDriver::new(&drive, SerialConnector::new(&path, drive.baud));
    let env = PtyEnv {
        master,
        _slave: slave,
        dec: Decoder::new(),
        map: PortMap::new(&drive),
        plant: BasePlant::new(Mecanum::new(&drive), [truth(); 4], Pose2::identity()),
        pwm: WheelPwm::STOP,
        t: 0.0,
        booted: false,
        rng: ChaCha8Rng::seed_from_u64(7),
        noise: Normal::new(0.0, 0.002).unwrap(),
    };
    let mut rig = DriverRig {
        driver: &mut driver,
        env,
        settle: 0.5,
        connect_timeout: 5.0,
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
    assert!(rig.env.t > 10.0, "the ladder ran on the simulated clock");
    assert_eq!(rig.driver.stats().connects, 1);
}
