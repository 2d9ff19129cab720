//! The virtual MegaPi over a real pseudo-terminal: bytes the host writes reach the
//! board intact, garbage between frames does not desynchronise it, RUN is acked, the
//! banner is printed on open, there is no watchdog, and injected faults behave.

use roomba::config::Config;
use roomba::drive::megapi::{self, Frame, Reply, ReplyDecoder};
use roomba::msg::WheelPwm;
use roomba::sim::Simulator;
use serialport::TTYPort;
use std::io::{Read, Write};
use std::path::Path;
use std::time::Duration;

fn config(extra: &str) -> Config {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("config.toml");
    let text = std::fs::read_to_string(&path).unwrap();
    Config::parse(&format!("{text}\n{extra}"), &path).unwrap()
}

fn open_host(path: &Path) -> TTYPort {
    serialport::new(path.to_string_lossy(), 115_200)
        .timeout(Duration::ZERO)
        .open_native()
        .unwrap()
}

/// Wall time allowed for the kernel to hand pty bytes over (normally microseconds).
const PTY_TIMEOUT: Duration = Duration::from_secs(2);

/// What the board has written, decoded: read until `enough` says so or the timeout.
fn replies_until(
    host: &mut TTYPort,
    dec: &mut ReplyDecoder,
    enough: impl Fn(&[Reply]) -> bool,
) -> Vec<Reply> {
    let mut out = Vec::new();
    let mut buf = [0u8; 256];
    let start = std::time::Instant::now();
    while !enough(&out) && start.elapsed() < PTY_TIMEOUT {
        match host.read(&mut buf) {
            Ok(n) if n > 0 => out.extend(dec.push(&buf[..n])),
            _ => std::thread::yield_now(),
        }
    }
    out
}

/// Write `bytes` from the host and let the board read all of them now.
fn send(sim: &mut Simulator, host: &mut TTYPort, bytes: &[u8]) {
    let before = sim.megapi().unwrap().stats().bytes_received;
    host.write_all(bytes).unwrap();
    assert!(sim.sync_megapi(before + bytes.len() as u64, PTY_TIMEOUT));
}

fn sim_with_board(extra: &str) -> (Simulator, TTYPort) {
    let mut sim = config(extra).simulator().unwrap();
    let path = sim.attach_megapi(None).unwrap();
    let host = open_host(&path);
    sim.step().unwrap();
    (sim, host)
}

#[test]
fn banner_on_open_then_frames_arrive_intact_and_acked() {
    let (mut sim, mut host) = sim_with_board("");
    let mut dec = ReplyDecoder::new();
    let r = replies_until(&mut host, &mut dec, |r| {
        r.iter().any(|r| matches!(r, Reply::Banner(_)))
    });
    assert!(
        r.iter()
            .any(|r| matches!(r, Reply::Banner(v) if v.contains("sim"))),
        "banner printed when the host opens the port: {r:?}"
    );

    // All four ports, with garbage (including a false header) between the frames.
    let mut bytes = Vec::new();
    let sent = [(11u8, -120i16), (2, 130), (3, -300), (10, 255)];
    for (i, (port, speed)) in sent.iter().enumerate() {
        bytes.extend_from_slice(&[0x00, 0xFF, 0x13, 0x55, 0xFF, 0x55, 0xEE][..i + 3]);
        // Written by hand: the encoder would clamp -300, the board must clamp too.
        let [lo, hi] = speed.to_le_bytes();
        bytes.extend_from_slice(&[0xFF, 0x55, 0x06, i as u8, 0x02, 0x0A, *port, lo, hi]);
    }
    send(&mut sim, &mut host, &bytes);
    let log: Vec<Frame> = sim
        .megapi()
        .unwrap()
        .frame_log()
        .map(|(_, f)| f.clone())
        .collect();
    let runs: Vec<Frame> = log
        .into_iter()
        .filter(|f| matches!(f, Frame::MotorRun { .. }))
        .collect();
    assert_eq!(
        runs,
        sent.iter()
            .map(|&(port, speed)| Frame::MotorRun { port, speed })
            .collect::<Vec<_>>()
    );
    assert_eq!(sim.port_pwm(11), -120);
    assert_eq!(sim.port_pwm(2), 130);
    assert_eq!(sim.port_pwm(3), -255, "clamped like the firmware");
    assert_eq!(sim.port_pwm(10), 255);
    let acks = replies_until(&mut host, &mut dec, |r| r.len() >= 4)
        .into_iter()
        .filter(|r| *r == Reply::Ack)
        .count();
    assert_eq!(acks, 4, "every RUN acknowledged with FF 55 0D 0A");

    // Reset stops everything.
    send(&mut sim, &mut host, &megapi::encode_reset());
    for port in [11, 2, 3, 10] {
        assert_eq!(sim.port_pwm(port), 0);
    }
}

#[test]
fn no_watchdog_wheels_keep_turning_when_host_goes_quiet_or_cable_is_pulled() {
    let (mut sim, mut host) = sim_with_board("");
    sim.set_true_pose(roomba::geometry::Pose2::new(0.4, 0.6, 0.0))
        .unwrap();
    for (port, speed) in [(11u8, -150i16), (2, 150), (3, -150), (10, 150)] {
        send(
            &mut sim,
            &mut host,
            &megapi::encode_motor_run(0, port, speed),
        );
    }
    sim.advance(0.5).unwrap();
    let x0 = sim.true_pose().x;
    // The host says nothing for a second: the robot keeps going.
    sim.advance(1.0).unwrap();
    let x1 = sim.true_pose().x;
    assert!(x1 - x0 > 0.1, "still driving: {x0} -> {x1}");
    // Pull the cable: still driving; the host's port now fails.
    sim.megapi().unwrap().unplug();
    sim.advance(0.5).unwrap();
    assert!(sim.true_pose().x - x1 > 0.05);
    let mut buf = [0u8; 16];
    let w = host.write(&[0u8; 4]);
    let r = host.read(&mut buf);
    assert!(
        w.is_err() || r.is_err(),
        "host sees the lost port ({w:?}, {r:?})"
    );
    assert!(!sim.megapi().unwrap().path().exists(), "link gone");
    drop(host);
    // Plug back in: the link reappears, the host reopens, the board reboots and stops.
    sim.megapi().unwrap().plug().unwrap();
    let path = sim.megapi().unwrap().path().to_path_buf();
    assert!(path.exists());
    let mut host = open_host(&path);
    sim.step().unwrap();
    let mut dec = ReplyDecoder::new();
    let banner = |r: &[Reply]| r.iter().any(|r| matches!(r, Reply::Banner(_)));
    assert!(banner(&replies_until(&mut host, &mut dec, banner)));
    assert_eq!(sim.port_pwm(2), 0, "reboot stops the motors");
    let stats = sim.megapi().unwrap().stats();
    assert_eq!(stats.boots, 2);
    assert_eq!(stats.disconnects, 1);
}

#[test]
fn injected_latency_delays_commands() {
    let (mut sim, mut host) = sim_with_board("[sim.faults]\nlatency = 0.2\n");
    send(&mut sim, &mut host, &megapi::encode_motor_run(0, 2, 100));
    let t0 = sim.now();
    sim.advance(0.15).unwrap();
    assert_eq!(sim.port_pwm(2), 0, "not yet");
    sim.advance(0.1).unwrap();
    assert_eq!(sim.port_pwm(2), 100);
    let (t, _) = sim.megapi().unwrap().frame_log().last().unwrap().clone();
    assert!(
        t - t0 >= 0.2 - 1e-9 && t - t0 < 0.2 + 2.0 * sim.dt(),
        "applied at {t}"
    );
}

#[test]
fn dropped_bytes_are_counted_and_the_parser_recovers() {
    let (mut sim, mut host) = sim_with_board("[sim.faults]\ndrop_bytes = 0.05\n[sim]\nseed = 9\n");
    let frames = 400;
    for i in 0..frames {
        send(
            &mut sim,
            &mut host,
            &megapi::encode_motor_run(0, 2, 60 + (i % 100) as i16),
        );
        sim.step().unwrap();
    }
    let s = sim.megapi().unwrap().stats();
    assert_eq!(s.bytes_received, frames as u64 * 9);
    assert!(s.bytes_dropped > 50 && s.bytes_dropped < 300, "{s:?}");
    // With 5 % byte loss a 9-byte frame survives ~63 % of the time; some frames are
    // torn, the rest decoded with the right values.
    let good = sim
        .megapi()
        .unwrap()
        .frame_log()
        .filter(
            |(_, f)| matches!(f, Frame::MotorRun { port: 2, speed } if (60..160).contains(speed)),
        )
        .count();
    assert!(
        good > frames / 3,
        "{good} of {frames} frames survive, {s:?}"
    );
}

#[test]
fn scheduled_disconnect_and_reconnect() {
    let (mut sim, host) =
        sim_with_board("[sim.faults]\ndisconnect_at = 1.0\nreconnect_after = 0.5\n");
    sim.set_wheel_pwm(WheelPwm([0; 4]));
    sim.advance_to(1.2).unwrap();
    assert!(!sim.megapi().unwrap().is_plugged());
    drop(host);
    sim.advance_to(1.6).unwrap();
    assert!(sim.megapi().unwrap().is_plugged());
    assert!(sim.megapi().unwrap().path().exists());
}

/// The real serial driver (hw::serial) over the pty, in lock-step with the simulator.
mod real_driver {
    use super::*;
    use roomba::drive::PortMap;
    use roomba::hw::serial::{motor_bytes, MotorDriver, SerialConnector};

    /// Lock-step slice, s: finer than the driver's 20 Hz period.
    const SLICE: f64 = 0.005;

    fn run(
        sim: &mut Simulator,
        d: &mut MotorDriver<SerialConnector>,
        until: f64,
        pwm: Option<WheelPwm>,
    ) {
        while sim.now() < until - 1e-9 {
            let now = sim.now();
            if let Some(p) = pwm {
                d.command(now, p);
            }
            d.tick(now);
            sim.advance(SLICE).unwrap();
        }
    }

    /// A simulator with a board, the robot with room ahead, and the real driver on
    /// the board's link.
    fn setup(extra: &str) -> (Config, Simulator, MotorDriver<SerialConnector>) {
        let cfg = config(extra);
        let mut sim = cfg.simulator().unwrap();
        sim.set_true_pose(roomba::geometry::Pose2::new(0.4, 0.6, 0.0))
            .unwrap();
        let path = sim.attach_megapi(None).unwrap();
        let d = MotorDriver::new(&cfg.drive, SerialConnector::new(&path, cfg.drive.baud));
        (cfg, sim, d)
    }

    #[test]
    fn driver_bytes_reach_the_board_intact_and_drive_the_robot() {
        let (cfg, mut sim, mut d) = setup("");
        let pwm = WheelPwm([140, 140, 140, 140]);
        run(&mut sim, &mut d, 2.0, Some(pwm));
        assert!(d.is_running(), "driver saw the banner and runs");
        assert_eq!(
            d.stats().version.as_deref(),
            Some(roomba::sim::megapi::VERSION)
        );
        assert!(d.stats().acks > 0, "acks read back: {:?}", d.stats());

        // Every frame the board decoded is one the driver encodes, byte for byte.
        let map = PortMap::new(&cfg.drive);
        let expected_cycle = motor_bytes(&map, &pwm);
        let board = sim.megapi().unwrap();
        let stats = board.stats();
        assert_eq!(
            stats.bytes_skipped, 0,
            "no garbage, nothing torn: {stats:?}"
        );
        let log: Vec<Vec<u8>> = board.frame_log().map(|(_, f)| f.encode()).collect();
        let tail: Vec<u8> = log[log.len() - 4..].concat();
        assert_eq!(tail, expected_cycle, "the last cycle, byte for byte");

        // The wheels the driver meant are the ones that turn: forward motion.
        let p = sim.true_pose();
        assert!(p.x > 0.6, "drove forward: {p:?}");
        assert!(p.y.abs() - 0.6 < 0.1);
        assert!(sim.unknown_port_frames() == 0);

        // Stop on drop: the driver's Drop sends stop frames.
        let before = sim.megapi().unwrap().stats().bytes_received;
        drop(d);
        let n = roomba::hw::serial::stop_bytes(&map).len() as u64;
        assert!(
            sim.sync_megapi(before + n, PTY_TIMEOUT),
            "stop frames arrive"
        );
        for port in map.ports {
            assert_eq!(sim.port_pwm(port), 0);
        }
    }

    #[test]
    fn driver_reconnects_after_unplug_and_replug() {
        let (_, mut sim, mut d) =
            setup("[sim.faults]\ndisconnect_at = 1.0\nreconnect_after = 0.7\n");
        let pwm = WheelPwm([120, 120, 120, 120]);
        run(&mut sim, &mut d, 1.5, Some(pwm));
        assert!(!sim.megapi().unwrap().is_plugged());
        run(&mut sim, &mut d, 6.0, Some(pwm));
        assert!(d.is_running(), "reconnected: {:?}", d.stats());
        assert!(
            d.stats().connects >= 2 && d.stats().losses >= 1,
            "{:?}",
            d.stats()
        );
        let s = sim.megapi().unwrap().stats();
        assert_eq!(s.boots, 2, "the board rebooted on the new open: {s:?}");
        assert_eq!(sim.port_pwm(2), 120, "commands flow again");
    }
}

mod garbage {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]
        /// Any garbage without a header byte between frames: every frame arrives, in
        /// order, with its value, and the skipped count equals the garbage length.
        #[test]
        fn garbage_between_frames_never_desynchronises(
            frames in proptest::collection::vec((0usize..4, -255i16..=255), 1..12),
            junk in proptest::collection::vec(proptest::collection::vec(0u8..0xFF, 0..12), 12),
        ) {
            let (mut sim, mut host) = sim_with_board("");
            let ports = [11u8, 2, 3, 10];
            let mut bytes = Vec::new();
            let mut junk_len = 0;
            for (i, (w, speed)) in frames.iter().enumerate() {
                bytes.extend_from_slice(&junk[i]);
                junk_len += junk[i].len();
                bytes.extend_from_slice(&megapi::encode_motor_run(i as u8, ports[*w], *speed));
            }
            send(&mut sim, &mut host, &bytes);
            let got: Vec<Frame> = sim.megapi().unwrap().frame_log().map(|(_, f)| f.clone()).collect();
            let want: Vec<Frame> = frames
                .iter()
                .map(|(w, speed)| Frame::MotorRun { port: ports[*w], speed: *speed })
                .collect();
            prop_assert_eq!(got, want);
            prop_assert_eq!(sim.megapi().unwrap().stats().bytes_skipped, junk_len as u64);
            let (w, speed) = frames[frames.len() - 1];
            prop_assert_eq!(sim.port_pwm(ports[w]), speed);
        }
    }
}
