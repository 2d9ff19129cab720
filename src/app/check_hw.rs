//! `roomba check-hw`: before the first run, check the parts one at a time. The camera
//! (resolution, measured frame rate, where its stamps come from, tags in view with
//! their ids and distances), the board (its boot banner and firmware version), then each
//! wheel alone, briefly and slowly, confirmed from the camera (the view moves as that
//! wheel should move the base) or, with `--ask`, from the user. Prints a table of what
//! passed and what to fix.

use crate::app::camera_source::CameraSourceArg;
use crate::calibration::robot_rig::{CameraEnv, RobotOptions};
use crate::calibration::{DriverRig, Rig};
use crate::config::Config;
use crate::drive::Mecanum;
use crate::geometry::Pose2;
use crate::hw::camera::FrameSource;
use crate::hw::serial::{install_panic_stop, MotorDriver, SerialConnector};
use crate::msg::WheelPwm;
use crate::time::{Clock, MonotonicClock};
use crate::vision::{CameraModel, VisionStage};
use opencv::prelude::MatTraitConst;
use std::io::BufRead;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Duration;

/// Arguments of `roomba check-hw`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The config file (`[vision.camera]`, `[drive]` ports, signs and serial port).
    #[arg(long, short, default_value = "config.toml")]
    pub config: PathBuf,
    /// Camera calibration (the image size to ask for, and the tag distances).
    #[arg(long, default_value = "calib/camera.toml")]
    pub camera: PathBuf,
    /// `--camera-source PATH`: a video file or an image folder instead of the webcam.
    #[command(flatten)]
    pub camera_source: CameraSourceArg,
    /// The MegaPi's serial port (default `[drive] serial_path`).
    #[arg(long)]
    pub port: Option<PathBuf>,
    /// Ask the user whether each wheel turned the right way (wheels off the ground, or
    /// no tag in view), instead of judging from the camera.
    #[arg(long)]
    pub ask: bool,
    /// Check the camera and the board only; turn no wheel.
    #[arg(long)]
    pub no_wheels: bool,
    /// PWM of each wheel's pulse (slow: the deadband is about 40).
    #[arg(long, default_value_t = 90)]
    pub pwm: i16,
    /// Length of each wheel's pulse, s.
    #[arg(long, default_value_t = 0.6)]
    pub pulse: f64,
    /// How long to watch the camera for its frame rate, s.
    #[arg(long, default_value_t = 2.0)]
    pub camera_seconds: f64,
}

/// Largest pulse accepted: a wheel alone drives the base on a curve, keep it short.
const MAX_PULSE: f64 = 2.0;
/// Largest PWM accepted for the pulses (a check, not a drive).
const MAX_PWM: i16 = 150;
/// The robot must settle this long after a pulse before the camera judges it, s.
const SETTLE: f64 = 0.5;
/// How long the board may take to connect and print its banner, s.
const CONNECT_TIMEOUT: f64 = 5.0;
/// Below this motion (m, and rad times this lever) a pulse moved nothing visible.
const MIN_MOTION: f64 = 0.004;
/// Lever arm that makes a rotation comparable to a translation, m per rad.
const LEVER: f64 = 0.1;

/// One row of the result table.
struct Row {
    check: String,
    ok: bool,
    found: String,
    fix: String,
}

fn row(check: &str, ok: bool, found: impl Into<String>, fix: impl Into<String>) -> Row {
    Row {
        check: check.into(),
        ok,
        found: found.into(),
        fix: fix.into(),
    }
}

/// The wheel names in `WheelPwm` order.
const WHEELS: [(&str, &str); 4] = [
    ("fl", "front-left"),
    ("fr", "front-right"),
    ("bl", "back-left"),
    ("br", "back-right"),
];

/// Run `roomba check-hw`.
pub fn run(args: &Args) -> anyhow::Result<ExitCode> {
    if !(args.pulse.is_finite() && args.pulse > 0.0 && args.pulse <= MAX_PULSE) {
        anyhow::bail!(
            "--pulse: expected a duration in (0, {MAX_PULSE}] s, got {}",
            args.pulse
        );
    }
    if !(1..=MAX_PWM).contains(&args.pwm) {
        anyhow::bail!("--pwm: expected a PWM in [1, {MAX_PWM}], got {}", args.pwm);
    }
    if !(args.camera_seconds.is_finite() && args.camera_seconds > 0.0) {
        anyhow::bail!(
            "--camera-seconds: expected a positive duration, got {}",
            args.camera_seconds
        );
    }
    let mut cfg = Config::load(&args.config)?;
    if let Some(port) = &args.port {
        cfg.drive.serial_path = port.clone();
    }
    let camera = CameraModel::load(&args.camera)?;
    // SIGINT, SIGTERM, SIGHUP and SIGQUIT stop a wheel mid-pulse (the rig checks this
    // before every driver tick); installed before the board is opened.
    let stop = crate::hw::signals::StopSignal::install()?;
    let clock = MonotonicClock::new();
    let mut rows = Vec::new();

    // The camera.
    let shared: Arc<dyn Clock> = Arc::new(clock.clone());
    let opened = args
        .camera_source
        .open(&cfg.vision.camera, camera.width, camera.height, shared);
    let mut source = match opened {
        Ok(s) => Some(s),
        Err(e) => {
            rows.push(row(
                "camera opens",
                false,
                e.to_string(),
                "check the device ([vision.camera] device), its cable and permissions (group video)",
            ));
            None
        }
    };
    let mut vision = cfg.vision_stage(&camera)?;
    if let Some(src) = source.as_mut() {
        camera_rows(args, src.as_mut(), &camera, &mut vision, &mut rows)?;
    }

    // The board and the wheels.
    let mut driver = MotorDriver::new(
        &cfg.drive,
        SerialConnector::new(&cfg.drive.serial_path, cfg.drive.baud),
    );
    install_panic_stop(driver.stop_handle());
    let board_ok = board_rows(&mut driver, &clock, &cfg, &mut rows);
    // The camera judges the wheels (or, with --ask, only watches the step limits).
    let judge = match (args.ask, source) {
        (_, Some(source)) => Some(source),
        (true, None) => None,
        (false, None) => {
            rows.push(row(
                "wheels",
                false,
                "not pulsed: no camera to judge them",
                "fix the camera, or run with --ask",
            ));
            None
        }
    };
    let wheels = !args.no_wheels && (args.ask || judge.is_some());
    if board_ok && wheels {
        // Poses in the frame of the first tag seen: the check needs no surveyed room.
        let env = CameraEnv::new(
            clock.clone(),
            judge,
            vision,
            cfg.world.clone(),
            RobotOptions::default(),
        );
        let mut rig = DriverRig {
            driver: &mut driver,
            env,
            settle: SETTLE,
            connect_timeout: CONNECT_TIMEOUT,
            stop,
        };
        let result = wheel_rows(args, &cfg, &mut rig, &mut rows);
        // Every exit path leaves the wheels stopped (Drop sends stop frames too).
        let _ = driver.stop();
        result?;
    } else {
        let _ = driver.stop();
    }

    print_table(&rows);
    let failed = rows.iter().filter(|r| !r.ok).count();
    if failed == 0 {
        println!("all {} checks passed", rows.len());
        Ok(ExitCode::SUCCESS)
    } else {
        println!(
            "{failed} of {} checks to fix (see the last column)",
            rows.len()
        );
        Ok(ExitCode::from(2))
    }
}

/// Watch the camera: size, rate, stamps, tags in view.
fn camera_rows(
    args: &Args,
    src: &mut dyn FrameSource,
    camera: &CameraModel,
    vision: &mut VisionStage,
    rows: &mut Vec<Row>,
) -> anyhow::Result<()> {
    let (mut stamps, mut last, mut errors) = (Vec::new(), None, Vec::new());
    let start = std::time::Instant::now();
    // Bounded both by the frames' own stamps and by the wall clock (a dead webcam).
    while start.elapsed().as_secs_f64() < args.camera_seconds + 2.0 {
        match src.next_frame() {
            Ok(Some(f)) => {
                stamps.push(f.stamp);
                let span = f.stamp - stamps[0];
                last = Some(f);
                if span >= args.camera_seconds {
                    break;
                }
            }
            Ok(None) => break,
            Err(e) => errors.push(e.to_string()),
        }
    }
    let Some(frame) = last else {
        rows.push(row(
            "camera delivers frames",
            false,
            errors.first().cloned().unwrap_or_else(|| "no frame".into()),
            "check the device, the cable, and that no other program holds the camera",
        ));
        return Ok(());
    };
    let (w, h) = (frame.value.image.cols(), frame.value.image.rows());
    let size_ok = w == camera.width as i32 && h == camera.height as i32;
    rows.push(row(
        "camera resolution",
        size_ok,
        format!("{w}x{h}"),
        if size_ok {
            String::new()
        } else {
            format!(
                "the calibration is for {}x{}: set the camera to that size or recalibrate (roomba capture, roomba calibrate camera)",
                camera.width, camera.height
            )
        },
    ));
    let span = stamps.last().copied().unwrap_or(0.0) - stamps[0];
    let fps = if span > 0.0 {
        (stamps.len() - 1) as f64 / span
    } else {
        0.0
    };
    let fps_ok = fps >= 5.0;
    rows.push(row(
        "camera frame rate",
        fps_ok,
        format!("{fps:.1} Hz over {} frames", stamps.len()),
        if fps_ok {
            ""
        } else {
            "under 5 Hz: more light (auto exposure lengthens frames), or MJPG in [vision.camera] fourcc"
        },
    ));
    let monotonic = stamps.windows(2).all(|p| p[1] > p[0]);
    rows.push(row(
        "camera timestamps",
        monotonic,
        if args.camera_source.path().is_some() {
            "from the file's frame rate (or its sidecar)".to_string()
        } else {
            "driver buffer stamps on the monotonic clock, else grab time minus [vision.camera] capture_offset".to_string()
        },
        if monotonic { "" } else { "stamps go backwards: check the camera driver" },
    ));
    let dets = vision.process(frame.stamp, frame.value.seq, &frame.value.image)?;
    let tags: Vec<String> = dets
        .value
        .tags
        .iter()
        .map(|m| format!("{} at {:.2} m", m.id, m.rel.translation().norm()))
        .collect();
    rows.push(row(
        "tags in view",
        !tags.is_empty(),
        if tags.is_empty() {
            "none".to_string()
        } else {
            tags.join(", ")
        },
        if tags.is_empty() {
            "face the robot to a tag 0.4-1.0 m away (the wheel checks use it), or use --ask"
        } else {
            ""
        },
    ));
    Ok(())
}

/// Connect to the board and read its banner; whether the board answers.
fn board_rows(
    driver: &mut MotorDriver<SerialConnector>,
    clock: &MonotonicClock,
    cfg: &Config,
    rows: &mut Vec<Row>,
) -> bool {
    let t0 = clock.now();
    while !driver.is_running() && clock.now() - t0 < CONNECT_TIMEOUT {
        driver.command(clock.now(), WheelPwm::STOP);
        driver.tick(clock.now());
        let wait = (driver.next_deadline() - clock.now()).clamp(0.001, 0.05);
        std::thread::sleep(Duration::from_secs_f64(wait));
    }
    let port = cfg.drive.serial_path.display().to_string();
    if !driver.is_running() {
        let why = driver
            .fault()
            .map(|f| f.to_string())
            .unwrap_or_else(|| format!("no connection within {CONNECT_TIMEOUT} s"));
        rows.push(row(
            "board connects",
            false,
            format!("{port}: {why}"),
            "check the USB cable, the port (--port or [drive] serial_path), group dialout, and that Firmware_for_MegaPi is flashed",
        ));
        return false;
    }
    rows.push(row("board connects", true, port, ""));
    let version = driver.stats().version.clone();
    rows.push(row(
        "board firmware",
        version.is_some(),
        version
            .clone()
            .unwrap_or_else(|| "no banner (the board did not reset on open)".into()),
        if version.is_some() {
            ""
        } else {
            "press the board's reset button, or flash Firmware_for_MegaPi (docs/robot.md)"
        },
    ));
    true
}

/// Spin each wheel alone and judge its port and sign.
fn wheel_rows(
    args: &Args,
    cfg: &Config,
    rig: &mut DriverRig<'_, SerialConnector, CameraEnv>,
    rows: &mut Vec<Row>,
) -> anyhow::Result<()> {
    let kin = Mecanum::new(&cfg.drive);
    let stdin = std::io::stdin();
    let mut answers = stdin.lock().lines();
    for (k, (key, name)) in WHEELS.iter().enumerate() {
        let mut pwm = WheelPwm::STOP;
        pwm.0[k] = args.pwm;
        let port = cfg.drive.ports[k];
        let check = format!("wheel {name} (port {port})");
        let before = if args.ask { None } else { rig.observe()? };
        rig.drive(pwm, args.pulse)?;
        if args.ask {
            print!("did the {name} wheel turn forward (the top of the wheel moving to the robot's front)? [y/n] ");
            use std::io::Write;
            std::io::stdout().flush()?;
            let answer = answers.next().transpose()?.unwrap_or_default();
            let yes = answer.trim().eq_ignore_ascii_case("y");
            rows.push(row(
                &check,
                yes,
                format!("you said {:?}", answer.trim()),
                if yes {
                    String::new()
                } else {
                    format!(
                        "backwards: flip drive.signs.{key}; still, or another wheel turned: drive.ports.{key} is wrong"
                    )
                },
            ));
            continue;
        }
        let after = rig.observe()?;
        let (Some(b), Some(a)) = (before, after) else {
            rows.push(row(
                &check,
                false,
                "no tag in view before and after the pulse",
                "face a tag 0.4-1.0 m away, or run with --ask",
            ));
            continue;
        };
        let (ok, found, fix) = judge_wheel(&kin, k, &b, &a);
        rows.push(row(&check, ok, found, fix.replace("{key}", key)));
    }
    Ok(())
}

/// Whether the motion from `before` to `after` is the one wheel `k` alone (a positive
/// speed, through the kinematics) gives the base: (passed, what was seen, the fix, in
/// which `{key}` stands for the wheel's config key).
fn judge_wheel(kin: &Mecanum, k: usize, before: &Pose2, after: &Pose2) -> (bool, String, String) {
    // The base's motion in its own frame at the start, against the twist this wheel
    // alone should give.
    let d = before.between(after);
    let mut w = [0.0; 4];
    w[k] = 1.0;
    let t = kin.forward(&w);
    let expected = nalgebra::Vector3::new(t.vx, t.vy, t.wz * LEVER);
    let seen = nalgebra::Vector3::new(d.x, d.y, d.yaw * LEVER);
    let along = seen.dot(&expected.normalize());
    let found = format!(
        "moved {:+.3} m, {:+.3} m, {:+.1} deg",
        d.x,
        d.y,
        d.yaw.to_degrees()
    );
    if seen.norm() < MIN_MOTION {
        (
            false,
            found + " (nothing)",
            "no motion: check the wheel's power, or drive.ports.{key} (MegaPi ports 1-4 and 9-12); raise --pwm above the deadband".into(),
        )
    } else if along > 0.5 * seen.norm() {
        (true, found, String::new())
    } else if along < -0.5 * seen.norm() {
        (
            false,
            found + " (backwards)",
            "flip drive.signs.{key}".into(),
        )
    } else {
        (
            false,
            found + " (not as this wheel moves the base)",
            "another wheel turned: drive.ports.{key} names the wrong port".into(),
        )
    }
}

/// Print the result table.
fn print_table(rows: &[Row]) {
    let w = rows.iter().map(|r| r.check.len()).max().unwrap_or(5).max(5);
    println!("{:<w$}  {:<4}  {:<46}  to fix", "check", "ok", "found");
    for r in rows {
        println!(
            "{:<w$}  {:<4}  {:<46}  {}",
            r.check,
            if r.ok { "yes" } else { "NO" },
            r.found,
            r.fix
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::drive::DriveParams;

    #[test]
    fn each_wheel_is_judged_by_the_motion_it_alone_gives_the_base() {
        let kin = Mecanum::new(&DriveParams::default());
        let start = Pose2::new(1.0, 2.0, 0.7);
        for k in 0..4 {
            let mut w = [0.0; 4];
            w[k] = 8.0; // rad/s, about what the check's PWM 90 gives
            let t = kin.forward(&w);
            // 0.3 s of this wheel alone, seen from a start pose that is not the origin.
            let moved =
                |s: f64| start.compose(&Pose2::new(t.vx * 0.3 * s, t.vy * 0.3 * s, t.wz * 0.3 * s));
            let (ok, found, fix) = judge_wheel(&kin, k, &start, &moved(1.0));
            assert!(ok && fix.is_empty(), "wheel {k}: {found} {fix}");
            let (ok, found, fix) = judge_wheel(&kin, k, &start, &moved(-1.0));
            assert!(!ok && found.contains("backwards") && fix.contains("flip drive.signs.{key}"));
            let (ok, found, fix) = judge_wheel(&kin, k, &start, &moved(0.01));
            assert!(!ok && found.contains("nothing") && fix.contains("drive.ports.{key}"));
            // The motion of the wheel diagonally opposite on the other side (the
            // wrong port): another direction altogether.
            let mut other = [0.0; 4];
            other[[1, 0, 3, 2][k]] = 8.0;
            let o = kin.forward(&other);
            let wrong = start.compose(&Pose2::new(o.vx * 0.3, o.vy * 0.3, o.wz * 0.3));
            let (ok, found, fix) = judge_wheel(&kin, k, &start, &wrong);
            assert!(
                !ok,
                "wheel {k} passed on wheel {}'s motion: {found}",
                [1, 0, 3, 2][k]
            );
            assert!(fix.contains("wrong port") || fix.contains("flip"), "{fix}");
        }
    }
}
