//! The board side of issue 16's safety work: `roomba stop` against a board on a pty
//! (zeros on every wheel port, a reset, the acknowledgement reported), `[drive]` ports
//! outside the MegaPi's DC motor ports refused by name, a Firmware_for_MegaPi banner
//! switching the ack timeout on, and the quiet pause after a reboot banner mid-run.

use roomba::drive::megapi::{encode_banner, Decoder, Frame, ACK};
use roomba::drive::{DriveParams, PortMap};
use roomba::hw::serial::{MotorDriver, SerialConnector, TickOutcome};
use roomba::msg::WheelPwm;
use serialport::{SerialPort, TTYPort};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn repo(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

/// Bounds a read of bytes that are due (only a failing test waits this long).
const WAIT: Duration = Duration::from_secs(5);

/// A board on a pty: the master, the slave's path, the slave kept open so the master
/// sees no hang-up while the driver has it closed.
fn board() -> (TTYPort, TTYPort, PathBuf) {
    let (mut master, slave) = TTYPort::pair().expect("pty pair");
    master.set_timeout(WAIT).unwrap();
    let path = PathBuf::from(slave.name().unwrap());
    (master, slave, path)
}

/// Read until `n` frames have arrived, acknowledging each like the firmware if `ack`.
fn take_frames(master: &mut TTYPort, n: usize, ack: bool) -> Vec<Frame> {
    let mut dec = Decoder::new();
    let mut out = Vec::new();
    let mut buf = [0u8; 256];
    let start = Instant::now();
    while out.len() < n && start.elapsed() < WAIT {
        match master.read(&mut buf) {
            Ok(k) if k > 0 => {
                for f in dec.push(&buf[..k]).collect::<Vec<_>>() {
                    if ack {
                        master.write_all(&ACK).unwrap();
                    }
                    out.push(f);
                }
            }
            other => panic!("expected {n} frames, got {out:?} then {other:?}"),
        }
    }
    out
}

/// Speeds per wheel (FL, FR, BL, BR) of the motor runs in `frames`, with the default
/// ports; panics on a run to a port no wheel has.
fn wheel_speeds(frames: &[Frame]) -> [Option<i16>; 4] {
    let map = PortMap::new(&DriveParams::default());
    let mut out = [None; 4];
    for f in frames {
        if let Frame::MotorRun { port, speed } = f {
            let (i, pwm) = map.from_wire(*port, *speed).expect("a wheel's port");
            out[i] = Some(pwm);
        }
    }
    out
}

fn stop_cmd(port: &Path) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_roomba"));
    c.args(["stop", "--config"])
        .arg(repo("config.toml"))
        .arg("--port")
        .arg(port)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    c
}

#[test]
fn roomba_stop_sends_zeros_to_every_wheel_and_a_reset_and_reports_the_ack() {
    let (mut master, _slave, path) = board();
    let child = stop_cmd(&path).spawn().unwrap();
    let frames = take_frames(&mut master, 5, true);
    let out = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(wheel_speeds(&frames[..4]), [Some(0); 4], "{frames:?}");
    assert_eq!(frames[4], Frame::Reset);
    assert!(stdout.contains("ports 11, 2, 3, 10"), "{stdout}");
    assert!(stdout.contains("acknowledged all 5 frames"), "{stdout}");
}

#[test]
fn roomba_stop_sends_again_after_a_reboot_banner() {
    let (mut master, _slave, path) = board();
    let child = stop_cmd(&path).spawn().unwrap();
    // The board reboots on open: the first frames go into its boot, unacknowledged.
    let first = take_frames(&mut master, 5, false);
    assert_eq!(first[4], Frame::Reset);
    master.write_all(&encode_banner("0e.01.018")).unwrap();
    let again = take_frames(&mut master, 5, true);
    let out = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}");
    assert_eq!(wheel_speeds(&again[..4]), [Some(0); 4]);
    assert_eq!(again[4], Frame::Reset);
    assert!(
        stdout.contains("rebooted on open (Version: 0e.01.018)"),
        "{stdout}"
    );
}

#[test]
fn roomba_stop_says_when_the_board_does_not_acknowledge() {
    let (mut master, _slave, path) = board();
    let child = stop_cmd(&path).spawn().unwrap();
    let frames = take_frames(&mut master, 5, false);
    assert_eq!(wheel_speeds(&frames[..4]), [Some(0); 4]);
    let out = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(!out.status.success());
    assert!(stdout.contains("acknowledged 0 of 5 frames"), "{stdout}");
}

#[test]
fn roomba_stop_without_a_port_is_an_error_not_a_panic() {
    let dir = tempfile::tempdir().unwrap();
    let out = stop_cmd(&dir.path().join("no-such-tty")).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("no-such-tty"), "{stderr}");
}

#[test]
fn a_port_that_is_not_a_dc_motor_port_is_refused_by_key_and_value() {
    let dir = tempfile::tempdir().unwrap();
    let base = std::fs::read_to_string(repo("config.toml")).unwrap();
    for (wheel, bad) in [("fl", 5u8), ("br", 13), ("bl", 0)] {
        let mut ports = [("fl", 11u8), ("fr", 2), ("bl", 3), ("br", 10)];
        for p in ports.iter_mut() {
            if p.0 == wheel {
                p.1 = bad;
            }
        }
        let table: Vec<String> = ports.iter().map(|(w, p)| format!("{w} = {p}")).collect();
        let text = format!("{base}\n[drive.ports]\n{}\n", table.join("\n"));
        // config.toml may set [drive] ports already: drop its line so the table is ours.
        let text = text
            .lines()
            .filter(|l| !l.trim_start().starts_with("ports ="))
            .collect::<Vec<_>>()
            .join("\n");
        let cfg = dir.path().join(format!("bad-{wheel}.toml"));
        std::fs::write(&cfg, text).unwrap();
        let out = Command::new(env!("CARGO_BIN_EXE_roomba"))
            .args(["check-config", "--config"])
            .arg(&cfg)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{stderr}");
        assert!(stderr.contains(&format!("drive.ports.{wheel}")), "{stderr}");
        assert!(stderr.contains(&format!("got {bad}")), "{stderr}");
        assert!(stderr.contains("1-4 or 9-12"), "{stderr}");
    }
}

/// Tick at `now` until the outcome is `want` (bytes on the pty arrive asynchronously):
/// at most 1 s of 5 ms polls, only a failing test waits.
fn tick_until(d: &mut MotorDriver<SerialConnector>, now: f64, want: TickOutcome) -> TickOutcome {
    let mut got = d.tick(now);
    for _ in 0..200 {
        if got == want {
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
        got = d.tick(now);
    }
    got
}

/// A driver running against the board on a pty, after a banner of `version`.
fn running(version: &str) -> (MotorDriver<SerialConnector>, TTYPort, TTYPort) {
    let (mut master, slave, path) = board();
    let p = DriveParams::default();
    let mut d = MotorDriver::new(&p, SerialConnector::new(&path, p.baud));
    assert_eq!(d.tick(0.0), TickOutcome::AwaitingBanner);
    master.write_all(&encode_banner(version)).unwrap();
    assert_eq!(
        tick_until(&mut d, 0.05, TickOutcome::Sent(WheelPwm::STOP)),
        TickOutcome::Sent(WheelPwm::STOP)
    );
    let f = take_frames(&mut master, 5, true);
    assert_eq!(f[0], Frame::Reset);
    (d, master, slave)
}

#[test]
fn a_firmware_for_megapi_banner_switches_the_ack_timeout_on() {
    let p = DriveParams::default();
    assert_eq!(p.ack_timeout, 0.0, "off by default");
    let (d, _m, _s) = running("0e.01.018");
    assert_eq!(d.ack_timeout(), p.auto_ack_timeout);
    assert!(d.ack_timeout() > 0.0);
    let (d, _m, _s) = running("2.1-other");
    assert_eq!(d.ack_timeout(), 0.0, "another firmware: left off");
}

#[test]
fn a_hung_firmware_for_megapi_is_noticed_within_the_ack_timeout() {
    let p = DriveParams::default();
    let (mut d, mut master, _s) = running("0e.01.018");
    // The board stops acknowledging: the link counts as lost once it has been silent
    // for the ack timeout (plus at most one period).
    let lost = loop {
        let t = d.next_deadline();
        if d.tick(t) == TickOutcome::Disconnected {
            break t;
        }
        let _ = take_frames(&mut master, 4, false);
        assert!(t < 5.0, "never noticed");
    };
    assert!(lost - 0.05 > p.auto_ack_timeout - 1e-9, "{lost}");
    // The acks of the first frames are read one period later.
    assert!(
        lost - 0.05 <= p.auto_ack_timeout + 2.0 * p.period() + 1e-9,
        "{lost}"
    );
    assert_eq!(d.stats().losses, 1);
}

#[test]
fn after_a_reboot_banner_nothing_is_sent_for_the_pause_then_reset_and_zeros() {
    let p = DriveParams::default();
    let (mut d, mut master, _s) = running("0e.01.018");
    let mut t = d.next_deadline();
    d.command(t, WheelPwm([120; 4]));
    assert_eq!(d.tick(t), TickOutcome::Sent(WheelPwm([120; 4])));
    assert_eq!(
        wheel_speeds(&take_frames(&mut master, 4, true)),
        [Some(120); 4]
    );
    // Brown-out: the board reboots mid-run and prints its banner again.
    master.write_all(&encode_banner("0e.01.018")).unwrap();
    t = d.next_deadline();
    d.command(t, WheelPwm([120; 4]));
    assert_eq!(
        tick_until(&mut d, t, TickOutcome::AwaitingBanner),
        TickOutcome::AwaitingBanner
    );
    let paused_at = t;
    assert_eq!(d.stats().board_reboots, 1);
    // Through the pause the host sends nothing, whatever it is told. A cycle the
    // driver sent before the banner reached it (the pty's latency on a loaded
    // machine) is still in the pipe: it was sent before the pause, so drop it.
    master.set_timeout(Duration::ZERO).unwrap();
    let mut before = [0u8; 256];
    while matches!(master.read(&mut before), Ok(k) if k > 0) {}
    let mut dec = Decoder::new();
    let mut seen = Vec::new();
    let mut buf = [0u8; 64];
    let back = loop {
        t = d.next_deadline();
        d.command(t, WheelPwm([120; 4]));
        let out = d.tick(t);
        if let Ok(k) = master.read(&mut buf) {
            seen.extend(dec.push(&buf[..k]));
        }
        if out != TickOutcome::AwaitingBanner {
            assert_eq!(out, TickOutcome::Sent(WheelPwm::STOP), "at {t}");
            break t;
        }
        assert!(seen.is_empty(), "sent into the boot by {t}: {seen:?}");
    };
    assert!(back - paused_at >= p.reboot_pause - 1e-9, "{back}");
    assert!(
        back - paused_at <= p.reboot_pause + p.period() + 1e-9,
        "{back}"
    );
    // Then a reset and zeros, before anything else.
    master.set_timeout(WAIT).unwrap();
    let rest = 5usize.saturating_sub(seen.len());
    seen.extend(take_frames(&mut master, rest, true));
    assert_eq!(seen[0], Frame::Reset, "{seen:?}");
    assert_eq!(wheel_speeds(&seen[1..5]), [Some(0); 4]);
    // Only now are the wheels commanded again.
    d.command(back, WheelPwm([120; 4]));
    let t = d.next_deadline();
    assert_eq!(d.tick(t), TickOutcome::Sent(WheelPwm([120; 4])));
}
