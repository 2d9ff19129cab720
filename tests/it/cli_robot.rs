//! The robot's commands as real processes: `roomba run` and `roomba calibrate` read
//! their frames from a folder (`--camera-source`) and drive a virtual MegaPi on a
//! pseudo-terminal (`--port`). SIGINT, SIGTERM, SIGHUP and SIGQUIT sent while the
//! wheels turn each end the process with zeros on every wheel's port within one driver
//! period; a whole run ends done, with its log reported and the wheels stopped.

use crate::support::tag_frames;
use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;
use roomba::drive::megapi::Frame;
use roomba::settings::Section;
use roomba::sim::megapi::VirtualMegaPi;
use roomba::sim::RawFaults;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// The signals every motor-moving command must stop the wheels on.
const STOP_SIGNALS: [Signal; 4] = [
    Signal::SIGINT,
    Signal::SIGTERM,
    Signal::SIGHUP,
    Signal::SIGQUIT,
];

/// Where the robot stands when it sees tag 3 of config.toml (2.5, 0.6, facing -x) as
/// the frames of `tag_frames` show it (0.889 m ahead, yaw 162.8 degrees in
/// `base_link`, per `roomba detect`): the plan starts there, so the first view
/// agrees with the surveyed map (a view that does not is gated, and the robot stays).
const TAG3_VIEW_START: &str = "1.651,0.337,0.300";

/// config.toml's wheel ports.
const PORTS: [u8; 4] = [11, 2, 3, 10];
/// config.toml's `[drive] rate` is 20 Hz.
const PERIOD: f64 = 0.05;
/// What a loaded test machine may add to the process's wake-up, s (the figure is
/// printed: one period is what it shows on an idle one).
const SCHEDULING: f64 = 0.03;

fn repo(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

/// What the board saw of one signalled process.
struct Seen {
    text: String,
    code: Option<i32>,
    /// When the signal was sent, board time s.
    signalled: f64,
    /// Every motor frame (board time, port, PWM).
    runs: Vec<(f64, u8, i16)>,
}

impl Seen {
    /// When every wheel's port last got zero and kept it, board time s.
    fn all_zero_since(&self) -> f64 {
        PORTS
            .iter()
            .map(|port| {
                let mine: Vec<_> = self.runs.iter().filter(|r| r.1 == *port).collect();
                let last_moving = mine.iter().rposition(|r| r.2 != 0);
                match last_moving {
                    Some(i) => mine.get(i + 1).map_or(f64::INFINITY, |r| r.0),
                    None => 0.0,
                }
            })
            .fold(0.0, f64::max)
    }
}

/// Start `roomba <args> --camera-source F --port P`, wait until a wheel is commanded,
/// let it turn for `after` s, send `sig`, and follow the board to the exit.
fn signal_while_driving(args: &[&str], sig: Signal, after: f64) -> Seen {
    let dir = tempfile::tempdir().unwrap();
    board_run(args, Some((sig, after)), dir.path())
}

/// [`signal_while_driving`], or with no signal a run left to end by itself, in `dir`.
fn board_run(args: &[&str], signal: Option<(Signal, f64)>, dir: &Path) -> Seen {
    let src = dir.join("frames");
    std::fs::create_dir(&src).unwrap();
    tag_frames(&src, 300);
    let mut board = VirtualMegaPi::new(&RawFaults::default().validate().unwrap(), 1, None).unwrap();
    let child = Command::new(env!("CARGO_BIN_EXE_roomba"))
        .args(args)
        .arg("--camera-source")
        .arg(&src)
        .arg("--port")
        .arg(board.path())
        .current_dir(dir)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let pid = Pid::from_raw(i32::try_from(child.id()).unwrap());
    let t0 = Instant::now();
    let mut moving_since = None;
    let mut signalled = None;
    let mut child = child;
    let status = loop {
        let now = t0.elapsed().as_secs_f64();
        board.poll(now);
        if moving_since.is_none()
            && board
                .frame_log()
                .any(|(_, f)| matches!(f, Frame::MotorRun { speed, .. } if *speed != 0))
        {
            moving_since = Some(now);
        }
        if let (Some(m), None, Some((sig, after))) = (moving_since, signalled, signal) {
            if now - m >= after {
                kill(pid, sig).unwrap();
                signalled = Some(now);
            }
        }
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "{args:?} hung (moving since {moving_since:?}, signalled {signalled:?})"
        );
        std::thread::yield_now();
    };
    board.poll(t0.elapsed().as_secs_f64());
    let out = child.wait_with_output().unwrap();
    let text =
        String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr);
    let signalled = match signal {
        Some(_) => signalled.unwrap_or_else(|| panic!("the wheels never turned: {text}")),
        None => f64::NAN,
    };
    let runs = board
        .frame_log()
        .filter_map(|(t, f)| match f {
            Frame::MotorRun { port, speed } => Some((*t, *port, *speed)),
            _ => None,
        })
        .collect();
    Seen {
        text,
        code: status.code(),
        signalled,
        runs,
    }
}

fn assert_stopped(seen: &Seen, sig: Signal) {
    assert_ne!(
        seen.code,
        Some(0),
        "{sig}: a signalled run succeeded: {}",
        seen.text
    );
    assert!(
        seen.code.is_some(),
        "{sig} killed the process before it stopped the wheels: {}",
        seen.text
    );
    assert!(
        seen.runs.iter().any(|r| r.0 < seen.signalled && r.2 != 0),
        "{sig}: no wheel was turning when the signal came"
    );
    for port in PORTS {
        let last = seen.runs.iter().rev().find(|r| r.1 == port).map(|r| r.2);
        assert_eq!(last, Some(0), "{sig}: port {port} was left at {last:?}");
    }
    let stopped = seen.all_zero_since() - seen.signalled;
    eprintln!(
        "{sig}: exit {:?}, zeros on every port {stopped:.3} s after the signal; {}",
        seen.code,
        seen.text.lines().last().unwrap_or("")
    );
    assert!(
        stopped <= PERIOD + SCHEDULING,
        "{sig}: zeros on every port {stopped:.3} s after the signal (one period is {PERIOD} s)"
    );
}

#[test]
fn run_stops_the_wheels_on_every_stop_signal() {
    // From the view's pose along the bottom wall: the frames never change, so the
    // robot keeps driving towards the second waypoint until the signal.
    let plan = tempfile::NamedTempFile::new().unwrap();
    std::fs::write(
        plan.path(),
        format!("x,y,theta\n{TAG3_VIEW_START}\n2.2,0.337,0.0\n2.2,0.8,1.57\n"),
    )
    .unwrap();
    let cfg = repo("config.toml");
    let camera = repo("calib/camera.toml");
    let motors = repo("calib/motors.toml");
    for sig in STOP_SIGNALS {
        let seen = signal_while_driving(
            &[
                "run",
                "--plan",
                plan.path().to_str().unwrap(),
                "--config",
                cfg.to_str().unwrap(),
                "--camera",
                camera.to_str().unwrap(),
                "--motors",
                motors.to_str().unwrap(),
                "--allow-uncalibrated",
            ],
            sig,
            0.3,
        );
        assert_stopped(&seen, sig);
    }
}

#[test]
fn calibrate_stops_the_wheels_on_every_stop_signal() {
    let cfg = repo("config.toml");
    let camera = repo("calib/camera.toml");
    for sig in STOP_SIGNALS {
        // Mid-pulse of the first wheel check (0.5 s at PWM 90).
        let seen = signal_while_driving(
            &[
                "calibrate",
                "--config",
                cfg.to_str().unwrap(),
                "--camera",
                camera.to_str().unwrap(),
                "--dry-run",
            ],
            sig,
            0.2,
        );
        assert_stopped(&seen, sig);
    }
}

#[test]
fn a_whole_run_from_a_camera_source_ends_done_and_is_reported() {
    // The robot is put down on the plan's only waypoint: it localizes on the recorded
    // tag, settles, and the plan is done; the log is closed and `roomba report` reads it.
    let dir = tempfile::tempdir().unwrap();
    let plan = dir.path().join("plan.csv");
    std::fs::write(&plan, format!("x,y,theta\n{TAG3_VIEW_START}\n")).unwrap();
    let out = dir.path().join("run");
    let cfg = repo("config.toml");
    let camera = repo("calib/camera.toml");
    let motors = repo("calib/motors.toml");
    let seen = board_run(
        &[
            "run",
            "--plan",
            plan.to_str().unwrap(),
            "--config",
            cfg.to_str().unwrap(),
            "--camera",
            camera.to_str().unwrap(),
            "--motors",
            motors.to_str().unwrap(),
            "--allow-uncalibrated",
            "--out",
            out.to_str().unwrap(),
        ],
        None,
        dir.path(),
    );
    assert_eq!(seen.code, Some(0), "{}", seen.text);
    assert!(seen.text.contains("done"), "{}", seen.text);
    // The board was driven (zeros at the fixed rate) and left with every port at zero.
    for port in PORTS {
        let last = seen.runs.iter().rev().find(|r| r.1 == port).map(|r| r.2);
        assert_eq!(last, Some(0), "port {port} was left at {last:?}");
    }
    let report = Command::new(env!("CARGO_BIN_EXE_roomba"))
        .arg("report")
        .arg(&out)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&report.stdout);
    assert!(
        report.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&report.stderr)
    );
    assert!(text.contains("done") && text.contains("1/1"), "{text}");
    assert!(out.join("summary.json").exists());
}
