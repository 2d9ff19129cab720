//! The real serial driver over a real pseudo-terminal pair: banner, reset, zeros first,
//! commands, the watchdog, stop frames on drop, and reconnect after the board's end
//! closes and a new one appears behind the same (by-id style) path.

use roomba::drive::megapi::{encode_banner, Decoder, Frame};
use roomba::drive::{DriveParams, PortMap};
use roomba::hw::serial::{MotorDriver, SerialConnector, TickOutcome};
use roomba::msg::WheelPwm;
use serialport::{SerialPort, TTYPort};
use std::io::{Read, Write};
use std::path::Path;
use std::time::Duration;

/// How long the board side waits for bytes that should already be in the pty (they
/// are written before the read starts, so this only bounds a failing test).
const READ_WAIT: Duration = Duration::from_millis(500);

/// A fresh "board": the master end of a pty, its slave reachable through `link`. The
/// pair's own slave handle is kept open (and never read) so the master does not see a
/// hang-up before the driver opens the slave by path.
fn board(link: &Path) -> (TTYPort, TTYPort) {
    let (mut master, slave) = TTYPort::pair().expect("pty pair");
    let name = slave.name().expect("slave name");
    master.set_timeout(READ_WAIT).unwrap();
    let _ = std::fs::remove_file(link);
    std::os::unix::fs::symlink(name, link).unwrap();
    (master, slave)
}

/// Tick at `now` until the outcome is `want`: bytes written on the master reach the
/// slave asynchronously, so poll with a bounded number of short waits.
fn tick_until<C: roomba::hw::serial::Connector>(
    d: &mut MotorDriver<C>,
    now: f64,
    want: TickOutcome,
) -> TickOutcome {
    let mut got = d.tick(now);
    for _ in 0..POLL_TRIES {
        if got == want {
            break;
        }
        std::thread::sleep(POLL_STEP);
        got = d.tick(now);
    }
    got
}

/// Bounded polling for bytes in flight through the pty: 200 x 5 ms = 1 s at most.
const POLL_TRIES: usize = 200;
const POLL_STEP: Duration = Duration::from_millis(5);

/// Read from the board side until `n` frames have arrived.
fn read_frames(master: &mut TTYPort, dec: &mut Decoder, n: usize) -> Vec<Frame> {
    let mut out = Vec::new();
    let mut buf = [0u8; 256];
    while out.len() < n {
        match master.read(&mut buf) {
            Ok(k) if k > 0 => out.extend(dec.push(&buf[..k])),
            other => panic!("expected {n} frames, got {out:?} then {other:?}"),
        }
    }
    out
}

fn wheel_speeds(frames: &[Frame]) -> [i16; 4] {
    let map = PortMap::new(&DriveParams::default());
    let mut out = [i16::MIN; 4];
    for f in frames {
        if let Frame::MotorRun { port, speed } = f {
            let (i, pwm) = map.from_wire(*port, *speed).unwrap();
            out[i] = pwm;
        }
    }
    out
}

fn params() -> DriveParams {
    DriveParams::default()
}

#[test]
fn pty_session_watchdog_drop_and_reconnect() {
    let dir = tempfile::tempdir().unwrap();
    let link = dir.path().join("megapi-by-id");
    let (mut master, slave) = board(&link);
    let p = params();
    let mut d = MotorDriver::new(&p, SerialConnector::new(&link, p.baud));
    let mut dec = Decoder::new();

    // Open, then the board boots and prints its banner.
    assert_eq!(d.tick(0.0), TickOutcome::AwaitingBanner);
    master.write_all(&encode_banner("0e.01.018")).unwrap();
    assert_eq!(
        tick_until(&mut d, 0.05, TickOutcome::Sent(WheelPwm::STOP)),
        TickOutcome::Sent(WheelPwm::STOP)
    );
    let f = read_frames(&mut master, &mut dec, 5);
    assert_eq!(f[0], Frame::Reset);
    assert_eq!(wheel_speeds(&f[1..]), [0; 4]);

    // A command goes out on the next cycle, then the watchdog zeros it.
    d.command(0.06, WheelPwm([40, -50, 60, -70]));
    assert_eq!(
        d.tick(0.10),
        TickOutcome::Sent(WheelPwm([40, -50, 60, -70]))
    );
    assert_eq!(
        wheel_speeds(&read_frames(&mut master, &mut dec, 4)),
        [40, -50, 60, -70]
    );
    let mut t;
    let zero_at = loop {
        t = d.next_deadline();
        if let TickOutcome::Sent(pwm) = d.tick(t) {
            let f = read_frames(&mut master, &mut dec, 4);
            if pwm == WheelPwm::STOP {
                assert_eq!(wheel_speeds(&f), [0; 4]);
                break t;
            }
        }
        assert!(t < 2.0, "watchdog never fired");
    };
    assert!(
        zero_at <= 0.06 + p.cmd_timeout + p.period() + 1e-9,
        "{zero_at}"
    );

    // The board's end goes away (USB unplugged): the driver notices and backs off.
    drop(master);
    drop(slave);
    let mut lost_at = None;
    for k in 0..POLL_TRIES {
        let now = t + 0.05 * (k + 1) as f64;
        if d.tick(now) == TickOutcome::Disconnected {
            lost_at = Some(now);
            break;
        }
        std::thread::sleep(POLL_STEP);
    }
    let lost_at = lost_at.expect("loss detected");
    assert_eq!(d.stats().losses, 1);
    assert!(d.next_deadline() >= lost_at + p.reconnect_backoff - 1e-9);

    // A new board appears behind the same path; the driver reconnects and starts at zero.
    let (mut master, _slave) = board(&link);
    let mut dec = Decoder::new();
    let t = d.next_deadline();
    assert_eq!(d.tick(t), TickOutcome::AwaitingBanner);
    d.command(t, WheelPwm([99; 4]));
    master.write_all(&encode_banner("0e.01.018")).unwrap();
    assert_eq!(
        tick_until(&mut d, t + 0.05, TickOutcome::Sent(WheelPwm::STOP)),
        TickOutcome::Sent(WheelPwm::STOP)
    );
    let f = read_frames(&mut master, &mut dec, 5);
    assert_eq!(f[0], Frame::Reset);
    assert_eq!(
        wheel_speeds(&f[1..]),
        [0; 4],
        "first frames after reconnect are zeros"
    );
    assert_eq!(d.stats().connects, 2);

    // Drop: stop frames on every port, then a reset.
    d.command(t + 0.06, WheelPwm([120; 4]));
    d.tick(t + 0.1);
    read_frames(&mut master, &mut dec, 4);
    drop(d);
    let f = read_frames(&mut master, &mut dec, 5);
    assert_eq!(wheel_speeds(&f[..4]), [0; 4]);
    assert_eq!(f[4], Frame::Reset);
}

#[test]
fn missing_port_is_an_open_error_not_a_panic() {
    let p = params();
    let mut d = MotorDriver::new(
        &p,
        SerialConnector::new(Path::new("/nonexistent/megapi"), p.baud),
    );
    for k in 0..20 {
        d.tick(f64::from(k) * 10.0);
    }
    let fault = d.fault().expect("fault latched");
    assert!(fault.to_string().contains("/nonexistent/megapi"), "{fault}");
    assert!(d.stop().is_err());
}

#[test]
fn port_can_be_reopened_after_the_driver_is_dropped() {
    let dir = tempfile::tempdir().unwrap();
    let link = dir.path().join("megapi");
    let (_master, _slave) = board(&link);
    let p = params();
    let mut d = MotorDriver::new(&p, SerialConnector::new(&link, p.baud));
    assert_eq!(d.tick(0.0), TickOutcome::AwaitingBanner);
    // The panic hook keeps the stop handle alive after the driver is gone.
    roomba::hw::serial::install_panic_stop(d.stop_handle());
    drop(d);
    // The port is opened exclusively: a leaked second handle would make this fail.
    let mut d = MotorDriver::new(&p, SerialConnector::new(&link, p.baud));
    assert_eq!(d.tick(0.0), TickOutcome::AwaitingBanner);
    assert_eq!(d.failures(), 0);
}
