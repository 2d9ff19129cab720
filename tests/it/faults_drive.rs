//! Driver-level fault tests (issue 8, items 1, 3, 4, 5): the real `MotorDriver` over a
//! real pseudo-terminal to the virtual MegaPi of the simulator, in simulated time. Every
//! assertion is on what the board received and when (its frame log is stamped with the
//! simulated time at which it read each frame), never on wall-clock timing.
//!
//! - deadman: a 0.3 m/s command that stops being refreshed is replaced by zeros within
//!   `cmd_timeout` + one driver period;
//! - serial loss: the cable is pulled mid-run; the driver reports it, retries with
//!   backoff (bounded attempts per simulated second), reconnects when the board is back
//!   and its first frames are a reset and zeros;
//! - write errors: every write fails; the fault latches after `fault_after` tries and
//!   commands are refused;
//! - e-stop: a request from another thread gives zero frames within one period and
//!   stays latched, whatever is commanded, until an explicit reset.

use roomba::config::Config;
use roomba::drive::megapi::Frame;
use roomba::drive::{MotorCalib, MotorModel, PortMap};
use roomba::hw::serial::{
    Connector, Link, MotorDriver, SerialConnector, SerialError, SerialLink, TickOutcome,
};
use roomba::msg::{Twist, WheelPwm};
use roomba::sim::Simulator;
use roomba::time::Time;
use std::io;
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Wall time allowed for the kernel to hand bytes across the pty (normally
/// microseconds); only bounds a failing test.
const PTY_TIMEOUT: Duration = Duration::from_secs(2);
/// Slack on simulated-time comparisons (times are multiples of the physics step).
const TIME_EPS: f64 = 1e-9;

/// The shipped config plus `extra` TOML.
fn config(extra: &str) -> Config {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("config.toml");
    let text = std::fs::read_to_string(&path).unwrap();
    Config::parse(&format!("{text}\n{extra}"), &path).unwrap()
}

/// A link that counts what it sent (so the test can wait until the board has read it)
/// and, when told, fails every write without sending anything: a fault injector
/// wrapped around the real serial link.
struct TestLink {
    inner: SerialLink,
    sent: Arc<AtomicU64>,
    fail_writes: Arc<AtomicBool>,
}

impl Link for TestLink {
    fn send(&mut self, bytes: &[u8]) -> io::Result<()> {
        if self.fail_writes.load(Ordering::SeqCst) {
            return Err(io::Error::other("injected write error"));
        }
        self.inner.send(bytes)?;
        self.sent.fetch_add(bytes.len() as u64, Ordering::SeqCst);
        Ok(())
    }

    fn poll_read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        self.inner.poll_read(buf)
    }

    fn emergency_writer(&self) -> Option<Box<dyn io::Write + Send>> {
        self.inner.emergency_writer()
    }
}

/// Opens [`TestLink`]s on the board's stable path.
struct TestConnector {
    inner: SerialConnector,
    sent: Arc<AtomicU64>,
    fail_writes: Arc<AtomicBool>,
}

impl Connector for TestConnector {
    type Link = TestLink;
    fn connect(&mut self) -> Result<TestLink, SerialError> {
        Ok(TestLink {
            inner: self.inner.connect()?,
            sent: self.sent.clone(),
            fail_writes: self.fail_writes.clone(),
        })
    }
}

/// The simulator with its virtual MegaPi, and the driver talking to it.
struct Rig {
    sim: Simulator,
    driver: MotorDriver<TestConnector>,
    sent: Arc<AtomicU64>,
    fail_writes: Arc<AtomicBool>,
    map: PortMap,
    /// Driver period, s.
    period: f64,
    cfg: Config,
}

impl Rig {
    fn new(extra: &str) -> Rig {
        let cfg = config(extra);
        let mut sim = cfg.simulator().unwrap();
        let path = sim.attach_megapi(None).unwrap();
        let sent = Arc::new(AtomicU64::new(0));
        let fail_writes = Arc::new(AtomicBool::new(false));
        let connector = TestConnector {
            inner: SerialConnector::new(&path, cfg.drive.baud),
            sent: sent.clone(),
            fail_writes: fail_writes.clone(),
        };
        Rig {
            sim,
            driver: MotorDriver::new(&cfg.drive, connector),
            sent,
            fail_writes,
            map: PortMap::new(&cfg.drive),
            period: cfg.drive.period(),
            cfg,
        }
    }

    /// The time of driver tick `k` on its fixed grid.
    fn at(&self, k: u32) -> Time {
        f64::from(k) * self.period
    }

    /// Advance the simulator to `t`, tick the driver there and let the board read
    /// whatever was written, at `t`. A fresh connection waits (bounded wall time) for
    /// the board's banner, so the reset and zeros go out at the connect time.
    fn tick(&mut self, t: Time) -> TickOutcome {
        self.sim.advance_to(t).unwrap();
        let rx0 = self.sim.megapi().unwrap().stats().bytes_received;
        let tx0 = self.sent.load(Ordering::SeqCst);
        let start = Instant::now();
        let mut outcome = self.driver.tick(t);
        while outcome == TickOutcome::AwaitingBanner && start.elapsed() < PTY_TIMEOUT {
            // The board boots when it sees the host's open, then prints its banner.
            self.sim.poll_megapi();
            std::thread::yield_now();
            outcome = self.driver.tick(t);
        }
        let tx = self.sent.load(Ordering::SeqCst) - tx0;
        let received = self.sim.sync_megapi(rx0 + tx, PTY_TIMEOUT);
        // Bytes in flight when the cable is pulled are lost, as on a real cable.
        let plugged = self.sim.megapi().is_some_and(|b| b.is_plugged());
        assert!(
            received || !plugged,
            "board did not receive the driver's bytes"
        );
        outcome
    }

    /// Frames the board acted on at or after `since`, with their simulated times.
    fn frames_since(&mut self, since: Time) -> Vec<(Time, Frame)> {
        self.sim
            .megapi()
            .unwrap()
            .frame_log()
            .filter(|(t, _)| *t >= since - TIME_EPS)
            .cloned()
            .collect()
    }

    /// Complete motor cycles (one RUN per wheel) the board received since `since`:
    /// (time, per-wheel PWM FL, FR, BL, BR). A reset frame is reported as `None`.
    fn cycles_since(&mut self, since: Time) -> Vec<(Time, Option<[i16; 4]>)> {
        let map = self.map;
        let mut out = Vec::new();
        let mut cur: Option<(Time, [Option<i16>; 4])> = None;
        for (t, f) in self.frames_since(since) {
            match f {
                Frame::Reset => out.push((t, None)),
                Frame::MotorRun { port, speed } => {
                    let (i, pwm) = map.from_wire(port, speed).expect("a wheel port");
                    let c = cur.get_or_insert((t, [None; 4]));
                    c.1[i] = Some(pwm);
                    if c.1.iter().all(Option::is_some) {
                        let (ct, w) = cur.take().unwrap();
                        out.push((ct, Some(w.map(|p| p.unwrap()))));
                    }
                }
                other => panic!("unexpected frame {other:?}"),
            }
        }
        out
    }

    /// The PWM that drives 0.3 m/s forward through the shipped motor calibration.
    fn forward_pwm(&self) -> WheelPwm {
        let calib =
            MotorCalib::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("calib/motors.toml"))
                .unwrap();
        let motor = MotorModel::new(&self.cfg.drive, &calib);
        let pwm = motor.command(&Twist::new(0.3, 0.0, 0.0)).pwm;
        assert!(pwm.0.iter().all(|p| p.abs() > 20), "{pwm:?}");
        pwm
    }

    /// Connect at tick 0 and drive with `pwm` refreshed every tick up to tick `until`
    /// (exclusive); returns the next tick index.
    fn connect_and_drive(&mut self, pwm: WheelPwm, until: u32) -> u32 {
        assert_eq!(self.tick(0.0), TickOutcome::Sent(WheelPwm::STOP));
        for k in 1..until {
            let t = self.at(k);
            self.driver.try_command(t, pwm).unwrap();
            self.tick(t);
        }
        until
    }
}

#[test]
fn deadman_zeros_reach_the_board_within_cmd_timeout_plus_one_period() {
    let mut rig = Rig::new("");
    let pwm = rig.forward_pwm();
    let k = rig.connect_and_drive(pwm, 20);
    let last_cmd = rig.at(k - 1);
    assert_eq!(
        rig.cycles_since(last_cmd).last().unwrap().1,
        Some(pwm.0),
        "driving at 0.3 m/s"
    );
    let moving_x = rig.sim.true_pose().x;
    // The follower goes silent: no more commands, the driver keeps ticking.
    for j in k..k + 40 {
        let t = rig.at(j);
        rig.tick(t);
    }
    let limit = last_cmd + rig.cfg.drive.cmd_timeout + rig.period;
    let cycles = rig.cycles_since(last_cmd + TIME_EPS);
    let first_zero = cycles
        .iter()
        .find(|(_, w)| *w == Some([0; 4]))
        .map(|(t, _)| *t)
        .expect("a zero frame reached the board");
    assert!(
        first_zero <= limit + TIME_EPS,
        "first zero at {first_zero}, limit {limit}"
    );
    // Until then the command was honoured (the deadman is not early), after it only zeros.
    for (t, w) in &cycles {
        if *t < last_cmd + rig.cfg.drive.cmd_timeout - TIME_EPS {
            assert_eq!(*w, Some(pwm.0), "at {t}");
        } else if *t >= first_zero {
            assert_eq!(*w, Some([0; 4]), "at {t}");
        }
    }
    assert!(rig.driver.stats().stale_cycles >= 30);
    // The robot has stopped: it moved before, it does not move in the last second.
    assert!(moving_x > rig.sim.params().start_pose[0] + 0.05);
    let x_before = rig.sim.true_pose().x;
    let t_end = rig.at(k + 60);
    rig.tick(t_end);
    assert!((rig.sim.true_pose().x - x_before).abs() < 1e-6);
}

#[test]
fn serial_loss_is_reported_retried_with_backoff_and_restarts_with_zeros() {
    // The cable is pulled at 1.0 s and is back 2.6 s later (before the fault latches).
    let mut rig = Rig::new("[sim.faults]\ndisconnect_at = 1.0\nreconnect_after = 2.6\n");
    let pwm = rig.forward_pwm();
    let p = rig.cfg.drive.clone();
    rig.connect_and_drive(pwm, 2);
    // The follower keeps commanding at every tick throughout.
    let mut lost_at = None;
    let mut back_at = None;
    let mut attempts_while_lost = Vec::new();
    for k in 2..200 {
        let t = rig.at(k);
        rig.driver.command(t, pwm);
        let before = rig.driver.stats().connect_attempts;
        let out = rig.tick(t);
        if out == TickOutcome::Disconnected && lost_at.is_none() {
            lost_at = Some(t);
        }
        if lost_at.is_some() && back_at.is_none() {
            if rig.driver.stats().connect_attempts > before {
                attempts_while_lost.push(t);
            }
            if rig.driver.is_running() {
                back_at = Some(t);
            }
        }
    }
    // Reported: the loss is counted, the outcome said so, at the first tick after the cut.
    let lost_at = lost_at.expect("loss reported");
    assert!(
        lost_at >= 1.0 && lost_at <= 1.0 + p.period() + TIME_EPS,
        "{lost_at}"
    );
    assert_eq!(rig.driver.stats().losses, 1);
    assert!(
        rig.driver.fault().is_none(),
        "a short loss latches no fault"
    );
    // Not a busy loop: the driver ticked 20 times a second but opened the port at most
    // once per backoff step, with doubling gaps from `reconnect_backoff`.
    let back_at = back_at.expect("reconnected");
    let lost_for = back_at - lost_at;
    assert!(lost_for < 4.0, "{lost_for}");
    let mut gaps = Vec::new();
    let mut prev = lost_at;
    for &t in &attempts_while_lost {
        gaps.push(t - prev);
        prev = t;
    }
    assert!(
        gaps.iter().all(|g| *g >= p.reconnect_backoff - TIME_EPS),
        "{gaps:?}"
    );
    assert!(gaps.windows(2).all(|w| w[1] >= w[0] - TIME_EPS), "{gaps:?}");
    let per_second = attempts_while_lost.len() as f64 / lost_for;
    assert!(
        per_second <= 1.0 / p.reconnect_backoff + TIME_EPS,
        "{per_second} attempts/s over {lost_for} s"
    );
    // Back: the first frames the re-plugged board gets are a reset and zeros, though a
    // fresh command was pending; then the command resumes.
    let after = rig.cycles_since(back_at);
    assert_eq!(after[0], (back_at, None), "{:?}", &after[..3]);
    assert_eq!(after[1], (back_at, Some([0; 4])));
    assert_eq!(after[2].1, Some(pwm.0));
    assert_eq!(rig.driver.stats().connects, 2);
}

#[test]
fn a_long_loss_costs_bounded_attempts_and_latches_the_fault() {
    let mut rig = Rig::new("[sim.faults]\ndisconnect_at = 0.5\nreconnect_after = 1000.0\n");
    let p = rig.cfg.drive.clone();
    rig.connect_and_drive(WheelPwm::STOP, 2);
    // 60 simulated seconds at 20 ticks/s with the board gone.
    for k in 2..1200 {
        let t = rig.at(k);
        rig.driver.command(t, WheelPwm::STOP);
        rig.tick(t);
    }
    let attempts = rig.driver.stats().connect_attempts;
    // 1 connect + at most one attempt per backoff_max after the first doublings.
    let bound = 1 + 6 + (60.0 / p.reconnect_backoff_max).ceil() as u64;
    assert!(
        attempts <= bound,
        "{attempts} attempts in 60 s (bound {bound})"
    );
    let fault = rig.driver.fault().expect("fault latched");
    assert!(fault.to_string().contains("latched"), "{fault}");
}

#[test]
fn write_errors_latch_the_fault_after_the_configured_tries_and_refuse_commands() {
    // The default (5 tries) and a configured 2.
    write_errors_latch_the_fault("");
    write_errors_latch_the_fault("[drive]\nfault_after = 2\n");
}

fn write_errors_latch_the_fault(extra: &str) {
    let mut rig = Rig::new(extra);
    let p = rig.cfg.drive.clone();
    let k0 = rig.connect_and_drive(WheelPwm([70; 4]), 10);
    let broke_at = rig.at(k0);
    rig.fail_writes.store(true, Ordering::SeqCst);
    let mut faulted_at = None;
    for k in k0..k0 + 600 {
        let t = rig.at(k);
        let out = rig.tick(t);
        assert!(
            !matches!(out, TickOutcome::Sent(_)),
            "nothing can be sent: {out:?}"
        );
        if rig.driver.fault().is_some() && faulted_at.is_none() {
            faulted_at = Some(t);
            assert_eq!(rig.driver.failures(), p.fault_after);
        }
        // The follower keeps trying; once the fault is latched it is refused.
        let r = rig.driver.try_command(t, WheelPwm([70; 4]));
        assert_eq!(r.is_err(), rig.driver.fault().is_some(), "{r:?}");
    }
    let faulted_at = faulted_at.expect("fault latched");
    let fault = rig.driver.fault().unwrap();
    let text = fault.to_string();
    assert!(
        text.contains(&format!(
            "latched after {} consecutive failures",
            p.fault_after
        )) && text.contains("injected write error"),
        "{text}"
    );
    assert!(matches!(
        rig.driver.try_command(faulted_at, WheelPwm([1; 4])),
        Err(SerialError::Fault { .. })
    ));
    // Each try was one reconnect after a growing backoff: 0.5 + 1 + 2 + 4 s.
    let backoffs: f64 = (0..p.fault_after - 1)
        .map(|i| (p.reconnect_backoff * 2f64.powi(i as i32)).min(p.reconnect_backoff_max))
        .sum();
    assert!(
        faulted_at - broke_at <= backoffs + p.period() * f64::from(p.fault_after) + TIME_EPS,
        "{faulted_at} - {broke_at}"
    );
    assert!(rig.driver.stats().refused_commands > 0);
    // The board got nothing once writes failed.
    assert!(rig.cycles_since(broke_at + TIME_EPS).is_empty());
    // Writes work again: the driver reconnects but only sends zeros (the fault stays).
    rig.fail_writes.store(false, Ordering::SeqCst);
    let t1 = rig.at(k0 + 600);
    let mut sent = Vec::new();
    for k in 0..200 {
        let t = t1 + rig.at(k);
        rig.driver.command(t, WheelPwm([70; 4]));
        if let TickOutcome::Sent(pwm) = rig.tick(t) {
            sent.push(pwm);
        }
    }
    assert!(!sent.is_empty());
    assert!(sent.iter().all(|p| *p == WheelPwm::STOP), "{sent:?}");
    assert!(rig
        .cycles_since(t1)
        .iter()
        .all(|(_, w)| w.is_none() || *w == Some([0; 4])));
}

#[test]
fn estop_gives_zeros_within_one_period_and_stays_latched_until_reset() {
    let mut rig = Rig::new("");
    let pwm = rig.forward_pwm();
    let k0 = rig.connect_and_drive(pwm, 20);
    // Requested between two ticks, from another thread (as a signal handler's or a
    // command's thread would), through a clone of the driver's handle.
    let requested_at = rig.at(k0 - 1) + 0.3 * rig.period;
    let handle = rig.driver.stop_handle();
    std::thread::spawn(move || handle.estop()).join().unwrap();
    assert!(rig.driver.is_estopped());
    let mut refused = 0;
    for k in k0..k0 + 60 {
        let t = rig.at(k);
        // The follower keeps commanding full speed: refused while latched.
        if let Err(e) = rig.driver.try_command(t, pwm) {
            assert!(matches!(e, SerialError::EStopped { .. }), "{e}");
            refused += 1;
        }
        rig.tick(t);
    }
    assert_eq!(refused, 60);
    let cycles = rig.cycles_since(requested_at);
    assert!(!cycles.is_empty());
    assert!(
        cycles[0].0 <= requested_at + rig.period + TIME_EPS,
        "first cycle after the request at {}",
        cycles[0].0
    );
    assert!(
        cycles.iter().all(|(_, w)| *w == Some([0; 4])),
        "only zeros while latched: {cycles:?}"
    );
    assert!(rig.driver.stats().estop_cycles >= 60);
    let x = rig.sim.true_pose().x;
    let k1 = k0 + 80;
    for k in k0 + 60..k1 {
        let t = rig.at(k);
        rig.tick(t);
    }
    assert!((rig.sim.true_pose().x - x).abs() < 1e-6, "robot at rest");
    // An explicit reset; the wheels stay still until the next command, then it drives.
    rig.driver.stop_handle().reset_estop();
    assert!(!rig.driver.is_estopped());
    let reset_at = rig.at(k1);
    assert_eq!(rig.tick(reset_at), TickOutcome::Sent(WheelPwm::STOP));
    rig.driver.try_command(reset_at, pwm).unwrap();
    let t = rig.at(k1 + 1);
    assert_eq!(rig.tick(t), TickOutcome::Sent(pwm));
    assert_eq!(rig.cycles_since(t).last().unwrap().1, Some(pwm.0));
}
