//! The serial driver against the real MegaPi firmware: Makeblock's Firmware_for_MegaPi
//! running on simavr's emulated ATmega2560 (scripts/firmware/harness.c), its UART0 on
//! a pseudo-terminal, driven by the real `MotorDriver` over the real `SerialConnector`
//! the way `roomba run` drives it. The motor state is read back from the emulated
//! chip's timer compare registers and H-bridge direction pins, not from the frames.
//!
//! Needs the harness and the firmware ELF: run with `make firmware-check`, which builds
//! both and sets `FIRMWARE_HARNESS` and `FIRMWARE_ELF`. Each test boots its own chip.

use roomba::config::Config;
use roomba::drive::megapi::{encode_motor_run, encode_reset, Reply, ReplyDecoder};
use roomba::drive::DriveParams;
use roomba::hw::serial::{
    Connector, CountingConnector, Link, MotorDriver, SerialConnector, TickOutcome,
};
use roomba::msg::WheelPwm;
use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

const NEEDS: &str = "needs the simavr harness: make firmware-check";

/// The version Firmware_for_MegaPi prints in its boot banner.
const FIRMWARE_VERSION: &str = "0e.01.018";

/// Every DC motor port the MegaPi has (PORT1A..PORT4A, PORT1B..PORT4B).
const DC_PORTS: [u8; 8] = [1, 2, 3, 4, 9, 10, 11, 12];

/// Longest sleep of the driver loop between deadlines (as the threaded runner's POLL).
const POLL: Duration = Duration::from_millis(5);

/// Allowance for the way from the driver's write to the chip's output register: the
/// pty, the harness's byte pump (1 ms), 9 bytes at 115200 baud (0.8 ms each frame),
/// the firmware's parse, and the harness's 0.1 ms sampling, on an emulator that runs
/// near real time on a loaded 2-core machine.
const TRANSPORT: f64 = 0.05;

/// One change of a port's output, as the harness reported it.
#[derive(Debug, Clone, Copy)]
struct Event {
    /// When the test read the record.
    wall: Instant,
    /// Simulated time since the chip's boot, µs.
    sim_us: u64,
    /// MegaPi port.
    port: u8,
    /// PWM duty, 0-255.
    duty: u16,
    /// Direction pins: 1 (h1 high), -1 (h2 high), 0 (both low), 2 (both high).
    dir: i8,
}

/// What the harness has reported so far.
#[derive(Default)]
struct BoardState {
    /// The latest output per port: (duty, direction).
    motors: BTreeMap<u8, (u16, i8)>,
    /// Every change, in order.
    events: Vec<Event>,
    /// Simulated time of the latest heartbeat, µs, and the wall time the harness gave.
    sim_us: u64,
    harness_wall_us: u64,
    /// Bytes the chip's UART0 has received and sent.
    rx: u64,
    tx: u64,
    /// Boots seen.
    boots: u32,
    /// The emulated core stopped.
    crashed: bool,
    /// The pseudo-terminal.
    pty: Option<PathBuf>,
}

/// One emulated MegaPi: the harness process and what it reports.
struct Board {
    child: Child,
    stdin: ChildStdin,
    state: Arc<Mutex<BoardState>>,
    pty: PathBuf,
}

fn env_path(var: &str) -> PathBuf {
    let p = std::env::var_os(var).unwrap_or_else(|| panic!("{var} is not set ({NEEDS})"));
    let p = PathBuf::from(p);
    assert!(p.exists(), "{var}={} does not exist ({NEEDS})", p.display());
    p
}

impl Board {
    /// Start a chip held in reset (it boots on [`Board::power_on`]).
    fn start() -> Board {
        let mut child = Command::new(env_path("FIRMWARE_HARNESS"))
            .arg(env_path("FIRMWARE_ELF"))
            .arg("--hold")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("start the harness");
        let stdin = child.stdin.take().expect("harness stdin");
        let stdout = child.stdout.take().expect("harness stdout");
        let state = Arc::new(Mutex::new(BoardState::default()));
        let shared = state.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                let Ok(line) = line else { break };
                let wall = Instant::now();
                let f: Vec<&str> = line.split_whitespace().collect();
                let num = |i: usize| f.get(i).and_then(|s| s.parse::<i64>().ok()).unwrap_or(-1);
                let mut s = shared.lock().unwrap();
                match f.first().copied() {
                    Some("pty") => s.pty = f.get(1).map(PathBuf::from),
                    Some("boot") => s.boots += 1,
                    Some("crashed") => s.crashed = true,
                    Some("time") => {
                        s.sim_us = num(1) as u64;
                        s.harness_wall_us = num(2) as u64;
                        s.rx = num(3) as u64;
                        s.tx = num(4) as u64;
                    }
                    Some("motor") => {
                        let e = Event {
                            wall,
                            sim_us: num(1) as u64,
                            port: num(2) as u8,
                            duty: num(3) as u16,
                            dir: num(4) as i8,
                        };
                        s.motors.insert(e.port, (e.duty, e.dir));
                        s.events.push(e);
                    }
                    _ => {}
                }
            }
        });
        let mut board = Board {
            child,
            stdin,
            state,
            pty: PathBuf::new(),
        };
        board.wait(Duration::from_secs(10), "the harness's pty", |s| {
            s.pty.is_some()
        });
        board.pty = board.state.lock().unwrap().pty.clone().unwrap();
        board
    }

    /// Release the chip from reset (or reboot it): what the USB adapter's DTR line does
    /// when the host opens the port.
    fn power_on(&mut self) {
        self.stdin.write_all(b"reset\n").expect("harness stdin");
        self.stdin.flush().expect("harness stdin");
    }

    /// Wait until `pred` holds, failing the test after `limit`; the wall time it held.
    fn wait(&self, limit: Duration, what: &str, pred: impl Fn(&BoardState) -> bool) -> Instant {
        let end = Instant::now() + limit;
        loop {
            {
                let s = self.state.lock().unwrap();
                assert!(!s.crashed, "the emulated core stopped");
                if pred(&s) {
                    return Instant::now();
                }
            }
            assert!(
                Instant::now() < end,
                "timed out after {limit:?} waiting for {what}"
            );
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    fn motors(&self) -> BTreeMap<u8, (u16, i8)> {
        self.state.lock().unwrap().motors.clone()
    }

    fn events(&self) -> Vec<Event> {
        self.state.lock().unwrap().events.clone()
    }
}

impl Drop for Board {
    fn drop(&mut self) {
        let _ = self.stdin.write_all(b"quit\n");
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Every DC port at duty 0 (the direction pins do not matter with no PWM: the MegaPi's
/// H-bridges are enabled by the PWM pin).
fn all_stopped(m: &BTreeMap<u8, (u16, i8)>) -> bool {
    DC_PORTS
        .iter()
        .all(|p| m.get(p).is_some_and(|&(d, _)| d == 0))
}

/// The output a port should show for an on-wire speed: (duty, direction).
fn expected(speed: i16) -> (u16, i8) {
    let s = speed.clamp(-255, 255);
    (s.unsigned_abs(), s.signum() as i8)
}

/// `[drive]` of the repository's config.toml, the one `roomba run` reads.
fn drive_config() -> DriveParams {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("config.toml");
    Config::load(&path).expect("config.toml").drive
}

/// The driver, its wall clock and its byte counter, as `roomba run` sets it up.
struct Host {
    driver: MotorDriver<CountingConnector>,
    t0: Instant,
    sent: Arc<AtomicU64>,
    params: DriveParams,
}

impl Host {
    fn new(board: &Board) -> Host {
        let params = drive_config();
        let sent = Arc::new(AtomicU64::new(0));
        let connector = CountingConnector {
            inner: SerialConnector::new(&board.pty, params.baud),
            sent: sent.clone(),
        };
        Host {
            driver: MotorDriver::new(&params, connector),
            t0: Instant::now(),
            sent,
            params,
        }
    }

    fn now(&self) -> f64 {
        self.t0.elapsed().as_secs_f64()
    }

    /// The driver stage's loop for `secs`: sleep to the next deadline (at most POLL),
    /// give the command `cmd(now)` returns (the follower's role), tick when due.
    /// Returns every cycle sent, with its time.
    fn run_for(
        &mut self,
        secs: f64,
        mut cmd: impl FnMut(f64) -> Option<WheelPwm>,
    ) -> Vec<(f64, WheelPwm)> {
        let end = self.now() + secs;
        let mut sent = Vec::new();
        loop {
            let now = self.now();
            if now >= end {
                return sent;
            }
            let due = self.driver.next_deadline();
            if now >= due {
                if let Some(pwm) = cmd(now) {
                    self.driver.command(now, pwm);
                }
                if let TickOutcome::Sent(pwm) = self.driver.tick(now) {
                    sent.push((now, pwm));
                }
            } else {
                let wait = (due - now).min(end - now).max(0.0);
                std::thread::sleep(Duration::from_secs_f64(wait).min(POLL));
            }
        }
    }

    /// Open the port, boot the board and run until the driver is past the banner.
    /// Returns how long that took, s.
    fn connect(&mut self, board: &mut Board) -> f64 {
        assert_eq!(self.driver.tick(self.now()), TickOutcome::AwaitingBanner);
        board.power_on();
        let limit = self.params.banner_timeout + 1.0;
        while !self.driver.is_running() {
            assert!(self.now() < limit, "driver never started");
            self.run_for(self.params.period(), |_| None);
        }
        self.now()
    }
}

/// One wheel alone at `pwm`, the others still (order FL, FR, BL, BR).
fn one_wheel(i: usize, pwm: i16) -> WheelPwm {
    let mut w = [0; 4];
    w[i] = pwm;
    WheelPwm(w)
}

#[test]
#[ignore = "needs the simavr harness: make firmware-check"]
fn banner_then_each_wheel_on_its_port_with_its_sign() {
    let mut board = Board::start();
    let mut host = Host::new(&board);
    let p = host.params.clone();
    let started = host.connect(&mut board);
    let st = host.driver.stats().clone();
    assert_eq!(st.version.as_deref(), Some(FIRMWARE_VERSION), "banner");
    assert!(
        started < p.banner_timeout,
        "the driver started on the banner, not on the banner timeout ({started:.2} s)"
    );
    assert_eq!(st.board_reboots, 0);
    assert_eq!(board.state.lock().unwrap().boots, 1);
    // The first frames (reset, zeros) leave everything still.
    host.run_for(0.2, |_| None);
    assert!(all_stopped(&board.motors()), "{:?}", board.motors());

    for i in 0..4 {
        for pwm in [120, -200, 255, -37] {
            let cmd = one_wheel(i, pwm);
            host.run_for(0.25, |_| Some(cmd));
            let want = expected(pwm * i16::from(p.signs[i]));
            let m = board.motors();
            assert_eq!(
                m.get(&p.ports[i]),
                Some(&want),
                "wheel {i} (port {}, sign {}) at {pwm}: {m:?}",
                p.ports[i],
                p.signs[i]
            );
            for port in DC_PORTS.iter().filter(|&&q| q != p.ports[i]) {
                assert_eq!(m.get(port).map(|x| x.0), Some(0), "port {port}: {m:?}");
            }
            eprintln!(
                "wheel {i} pwm {pwm:4}: port {:2} duty {:3} dir {:2}",
                p.ports[i], want.0, want.1
            );
        }
    }
    // All four at once, each on its own port with its own sign.
    let all = WheelPwm([60, -90, 150, -210]);
    host.run_for(0.25, |_| Some(all));
    let m = board.motors();
    for i in 0..4 {
        assert_eq!(
            m.get(&p.ports[i]),
            Some(&expected(all.0[i] * i16::from(p.signs[i]))),
            "{m:?}"
        );
    }
    assert_eq!(host.driver.stats().garbage_bytes, 0);
}

#[test]
#[ignore = "needs the simavr harness: make firmware-check"]
fn reset_and_every_stop_path_leave_all_motors_at_zero() {
    let p = drive_config();
    let moving = WheelPwm([100, 100, 100, 100]);
    let turning = |b: &Board| {
        b.wait(Duration::from_secs(2), "all four wheels turning", |s| {
            p.ports
                .iter()
                .all(|q| s.motors.get(q).is_some_and(|&(d, _)| d == 100))
        });
    };
    let stopped = |b: &Board, what: &str| {
        let t = Instant::now();
        b.wait(Duration::from_secs(2), what, |s| all_stopped(&s.motors));
        eprintln!("{what}: all motors at zero after {:?}", t.elapsed());
    };

    // The firmware's RESET on its own, on a raw link (the driver sends it first on
    // every connect and last in its stop frames): every port at zero, acked.
    let mut board = Board::start();
    {
        let mut link = SerialConnector::new(&board.pty, p.baud)
            .connect()
            .expect("open the pty");
        board.power_on();
        let mut replies = ReplyDecoder::new();
        let mut acks = 0;
        let mut banner = false;
        let mut read = |link: &mut dyn Link, acks: &mut u32, banner: &mut bool| {
            let mut buf = [0u8; 256];
            let n = link.poll_read(&mut buf).expect("read");
            for r in replies.push(&buf[..n]) {
                match r {
                    Reply::Ack => *acks += 1,
                    Reply::Banner(v) => *banner = v == FIRMWARE_VERSION,
                    _ => {}
                }
            }
        };
        let end = Instant::now() + Duration::from_secs(3);
        while !banner && Instant::now() < end {
            read(&mut link, &mut acks, &mut banner);
            std::thread::sleep(Duration::from_millis(5));
        }
        assert!(banner, "no banner on the raw link");
        for (port, speed) in p.ports.iter().zip(moving.0) {
            link.send(&encode_motor_run(0, *port, speed)).expect("send");
        }
        turning(&board);
        link.send(&encode_reset()).expect("send");
        stopped(&board, "reset frame");
        let end = Instant::now() + Duration::from_secs(1);
        while acks < 5 && Instant::now() < end {
            read(&mut link, &mut acks, &mut banner);
            std::thread::sleep(Duration::from_millis(5));
        }
        assert_eq!(acks, 5, "four runs and a reset, each acked");
    }

    // The driver's explicit stop, the panic hook's stop handle, and Drop.
    let mut host = Host::new(&board);
    // The raw link closed the port; this driver opens it again. The chip is running, so
    // reboot it as the real board does on open.
    host.connect(&mut board);
    assert_eq!(board.state.lock().unwrap().boots, 2);
    assert_eq!(
        host.driver.stats().version.as_deref(),
        Some(FIRMWARE_VERSION)
    );
    host.run_for(0.3, |_| Some(moving));
    turning(&board);
    host.driver.stop().expect("stop frames");
    stopped(&board, "MotorDriver::stop");

    host.run_for(0.3, |_| Some(moving));
    turning(&board);
    assert!(host.driver.stop_handle().emergency_stop());
    stopped(&board, "StopHandle::emergency_stop (the panic hook)");

    host.run_for(0.3, |_| Some(moving));
    turning(&board);
    host.driver.estop();
    host.run_for(0.1, |_| Some(moving));
    stopped(&board, "e-stop latch (after 0.1 s of ticks)");
    host.driver.reset_estop();

    host.run_for(0.3, |_| Some(moving));
    turning(&board);
    drop(host);
    stopped(&board, "dropping the driver");
}

#[test]
#[ignore = "needs the simavr harness: make firmware-check"]
fn zeros_reach_the_board_within_cmd_timeout_plus_one_period() {
    let mut board = Board::start();
    let mut host = Host::new(&board);
    let p = host.params.clone();
    host.connect(&mut board);
    let cmd = WheelPwm([150, -150, 80, -80]);
    // The follower commands every period, then goes silent (a hung stage).
    let mut last_cmd = 0.0;
    host.run_for(1.0, |t| {
        last_cmd = t;
        Some(cmd)
    });
    let last_wall = host.t0 + Duration::from_secs_f64(last_cmd);
    assert!(!all_stopped(&board.motors()));
    let sent = host.run_for(p.cmd_timeout + 3.0 * p.period(), |_| None);
    let zero_sent = sent
        .iter()
        .find(|(_, pwm)| *pwm == WheelPwm::STOP)
        .map(|(t, _)| t - last_cmd)
        .expect("the driver sent zeros");
    let last_zero = board
        .events()
        .into_iter()
        .filter(|e| e.wall > last_wall && e.duty == 0 && p.ports.contains(&e.port))
        .max_by_key(|e| e.wall)
        .expect("the board went to zero");
    let zero_seen = last_zero.wall.duration_since(last_wall).as_secs_f64();
    eprintln!(
        "last command at {last_cmd:.3} s; zeros sent after {zero_sent:.3} s, all four ports \
         at zero on the chip after {zero_seen:.3} s (simulated t = {:.3} s; cmd_timeout {} s, \
         period {} s)",
        last_zero.sim_us as f64 * 1e-6,
        p.cmd_timeout,
        p.period()
    );
    assert!(all_stopped(&board.motors()), "{:?}", board.motors());
    // On the driver's clock (the wall clock here), up to the test loop's wake-up jitter.
    assert!(
        zero_sent <= p.cmd_timeout + p.period() + 0.01,
        "{zero_sent}"
    );
    assert!(
        zero_seen <= p.cmd_timeout + p.period() + TRANSPORT,
        "zeros on the chip after {zero_seen:.3} s"
    );
    assert!(host.driver.stats().stale_cycles > 0);
}

/// How long the 20 Hz burst runs, s (FIRMWARE_BURST_SECS, default two minutes).
fn burst_secs() -> f64 {
    std::env::var("FIRMWARE_BURST_SECS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(120.0)
}

/// A wheel's PWM in cycle `k`: a different value every cycle (consecutive values differ
/// by 37 modulo 401), so every frame changes the chip's output and a lost frame shows.
fn pattern(k: u64, wheel: usize) -> i16 {
    let v = (k * 37 + wheel as u64 * 61) % 401;
    v as i16 - 200
}

#[test]
#[ignore = "needs the simavr harness: make firmware-check"]
fn a_burst_at_20_hz_loses_no_frame() {
    let mut board = Board::start();
    let mut host = Host::new(&board);
    let p = host.params.clone();
    host.connect(&mut board);
    let secs = burst_secs();
    let mut k = 0u64;
    let t_start = Instant::now();
    let cycles = host.run_for(secs, |_| {
        k += 1;
        Some(WheelPwm(std::array::from_fn(|i| pattern(k, i))))
    });
    host.driver.stop().expect("stop frames");
    let wall = t_start.elapsed().as_secs_f64();
    let bytes = host.sent.load(Ordering::SeqCst);
    // Frames: 9 bytes per motor run, 5 per reset (one on connect, one in the stop).
    let frames = (bytes - 10) / 9 + 2;
    // Drain: tick at a time before the next cycle, so the driver only reads the acks
    // and sends nothing more, until the chip has received every byte (its heartbeat
    // comes every 100 ms simulated) and every frame is acknowledged.
    let frozen = host.driver.next_deadline() - 1e-3;
    let end = Instant::now() + Duration::from_secs(3);
    while Instant::now() < end {
        assert_eq!(host.driver.tick(frozen), TickOutcome::Idle);
        let rx = board.state.lock().unwrap().rx;
        if rx >= bytes && host.driver.stats().acks >= frames {
            break;
        }
        std::thread::sleep(POLL);
    }
    assert_eq!(host.sent.load(Ordering::SeqCst), bytes);
    let st = host.driver.stats().clone();
    assert_eq!((bytes - 10) % 9, 0, "{bytes} bytes");
    let (rx, tx, sim_us, harness_wall) = {
        let s = board.state.lock().unwrap();
        (s.rx, s.tx, s.sim_us, s.harness_wall_us)
    };
    eprintln!(
        "burst: {} cycles at {} Hz over {wall:.1} s wall ({:.1} s simulated by the last \
         heartbeat at {:.1} s wall): {frames} frames, {bytes} bytes sent, {rx} received by the \
         chip, {} acks, {tx} bytes from the chip",
        cycles.len(),
        p.rate,
        sim_us as f64 * 1e-6,
        harness_wall as f64 * 1e-6,
        st.acks
    );
    // The cycle count is the host's timing (a loaded 2-core machine wakes late and the
    // driver sends one cycle per wake-up, never a catch-up burst): 95 % of the rate.
    // What the board must see is every frame that was sent, checked below exactly.
    let expect_cycles = (0.95 * secs * p.rate) as usize;
    assert!(
        cycles.len() + 2 >= expect_cycles,
        "{} cycles in {secs} s at {} Hz",
        cycles.len(),
        p.rate
    );
    assert_eq!(rx, bytes, "every byte reached the chip's UART");
    assert_eq!(st.acks, frames, "every frame acknowledged");
    assert_eq!(st.garbage_bytes, 0);
    assert_eq!(st.board_reboots, 0);
    // Every cycle's value appears on the chip's outputs, in order, on each wheel's port.
    let events = board.events();
    for i in 0..4 {
        let want: Vec<(u16, i8)> = cycles
            .iter()
            .filter(|(_, pwm)| *pwm != WheelPwm::STOP)
            .map(|(_, pwm)| expected(pwm.0[i] * i16::from(p.signs[i])))
            .collect();
        let mut j = 0;
        for e in events.iter().filter(|e| e.port == p.ports[i]) {
            if j < want.len() && (e.duty, e.dir) == want[j] {
                j += 1;
            }
        }
        assert_eq!(
            j,
            want.len(),
            "wheel {i} (port {}): the chip showed only {j} of the {} commanded values in order",
            p.ports[i],
            want.len()
        );
    }
    assert!(all_stopped(&board.motors()));
}

#[test]
#[ignore = "needs the simavr harness: make firmware-check"]
fn a_reboot_mid_run_is_counted_and_the_board_boots_stopped() {
    let mut board = Board::start();
    let mut host = Host::new(&board);
    host.connect(&mut board);
    let cmd = WheelPwm([90, 90, 90, 90]);
    host.run_for(0.5, |_| Some(cmd));
    assert!(!all_stopped(&board.motors()));
    // A brown-out: the chip reboots while the driver keeps streaming. (No bootloader
    // runs under simavr: the ELF starts at once, so the real board's ~1 s in the
    // bootloader after a reset is not reproduced.)
    let before = board.events().len();
    board.power_on();
    // Until the driver has seen the new banner (bounded: an emulator slowed by a busy
    // machine takes longer to boot than the real chip).
    let t0 = std::time::Instant::now();
    while host.driver.stats().board_reboots == 0 && t0.elapsed().as_secs_f64() < 10.0 {
        host.run_for(0.1, |_| Some(cmd));
    }
    host.run_for(0.5, |_| Some(cmd));
    let st = host.driver.stats().clone();
    assert_eq!(st.board_reboots, 1, "the reboot banner is counted");
    assert_eq!(st.version.as_deref(), Some(FIRMWARE_VERSION));
    assert_eq!(board.state.lock().unwrap().boots, 2);
    // The harness reports every port right after the reboot: all at zero.
    let events = board.events();
    let after: Vec<&Event> = events[before..].iter().take(DC_PORTS.len()).collect();
    assert!(
        after.iter().all(|e| e.duty == 0 && e.sim_us == 0),
        "the firmware boots with every motor stopped: {after:?}"
    );
    eprintln!(
        "reboot: counted; {} cycles, {} acks, {} garbage bytes; the chip's outputs after \
         1 s: {:?}",
        st.cycles,
        st.acks,
        st.garbage_bytes,
        board.motors()
    );
}
