//! `roomba run` refuses to start, with the reason and a non-zero exit, before any
//! thread or motor starts: missing or invalid calibrations, a serial port that cannot
//! be opened, a camera that cannot be opened. Nothing is written to the run folder and
//! the (pty) port never sees a motor frame.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::Command;

fn repo(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

struct Case {
    dir: tempfile::TempDir,
    plan: PathBuf,
}

fn case() -> Case {
    let dir = tempfile::tempdir().unwrap();
    let plan = dir.path().join("plan.csv");
    let out = Command::new(env!("CARGO_BIN_EXE_roomba"))
        .args(["plan", "--config"])
        .arg(repo("config.toml"))
        .arg("-o")
        .arg(&plan)
        .output()
        .unwrap();
    assert!(out.status.success());
    Case { dir, plan }
}

fn run(c: &Case, extra: &[&str], config: &Path) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_roomba"))
        .arg("run")
        .arg("--plan")
        .arg(&c.plan)
        .arg("--config")
        .arg(config)
        .arg("--out")
        .arg(c.dir.path().join("run"))
        .args(extra)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn refuses_without_a_motor_calibration() {
    let c = case();
    let missing = c.dir.path().join("none.toml");
    let (ok, err) = run(
        &c,
        &["--motors", missing.to_str().unwrap()],
        &repo("config.toml"),
    );
    assert!(!ok);
    assert!(
        err.contains("refusing to move without a valid motor calibration")
            && err.contains("none.toml"),
        "{err}"
    );
    assert!(!c.dir.path().join("run").exists(), "a run folder was made");
}

#[test]
fn refuses_an_invalid_camera_calibration_naming_the_key() {
    let c = case();
    let cam = c.dir.path().join("camera.toml");
    let text = std::fs::read_to_string(repo("calib/camera.toml")).unwrap();
    let bad = text.replacen("fx = ", "fx = -", 1);
    assert_ne!(bad, text);
    std::fs::write(&cam, bad).unwrap();
    let (ok, err) = run(
        &c,
        &[
            "--camera",
            cam.to_str().unwrap(),
            "--motors",
            repo("calib/motors.toml").to_str().unwrap(),
        ],
        &repo("config.toml"),
    );
    assert!(!ok);
    assert!(
        err.contains("refusing to move without a valid camera calibration") && err.contains("fx"),
        "{err}"
    );
}

#[test]
fn refuses_when_the_port_or_the_camera_cannot_be_opened() {
    let c = case();
    let motors = repo("calib/motors.toml");
    let (ok, err) = run(
        &c,
        &[
            "--motors",
            motors.to_str().unwrap(),
            "--port",
            "/dev/ttyNOPE",
            "--allow-uncalibrated",
        ],
        &repo("config.toml"),
    );
    assert!(!ok);
    assert!(
        err.contains("serial port cannot be opened") && err.contains("/dev/ttyNOPE"),
        "{err}"
    );

    // A real pty as the port (it opens), a camera device that does not exist.
    let (mut master, slave) = serialport::TTYPort::pair().unwrap();
    let slave_path = slave.name().unwrap();
    let cfg = c.dir.path().join("config.toml");
    let text = std::fs::read_to_string(repo("config.toml")).unwrap();
    std::fs::write(
        &cfg,
        format!("{text}\n[vision.camera]\ndevice = \"/dev/video-nope\"\nread_timeout = 0.2\n"),
    )
    .unwrap();
    let (ok, err) = run(
        &c,
        &[
            "--motors",
            motors.to_str().unwrap(),
            "--port",
            &slave_path,
            "--allow-uncalibrated",
        ],
        &cfg,
    );
    assert!(!ok);
    assert!(
        err.contains("camera cannot be opened") && err.contains("/dev/video-nope"),
        "{err}"
    );
    // Not one byte (no motor frame) reached the port.
    use serialport::SerialPort;
    master
        .set_timeout(std::time::Duration::from_millis(50))
        .unwrap();
    let mut buf = [0u8; 64];
    let n = master.read(&mut buf).unwrap_or(0);
    assert_eq!(n, 0, "bytes reached the motor board: {:?}", &buf[..n]);
    drop(slave);
}

#[test]
fn refuses_placeholder_calibrations_naming_the_commands_unless_allowed() {
    let c = case();
    let motors = repo("calib/motors.toml");
    let base = [
        "--motors",
        motors.to_str().unwrap(),
        "--port",
        "/dev/ttyNOPE",
    ];
    // The shipped files are placeholders: refused, each named with its command.
    let (ok, err) = run(&c, &base, &repo("config.toml"));
    assert!(!ok);
    assert!(
        err.contains("placeholder")
            && err.contains("motors.toml")
            && err.contains("`roomba calibrate` makes")
            && err.contains("camera.toml")
            && err.contains("`roomba calibrate camera --images DIR` makes")
            && err.contains("--allow-uncalibrated"),
        "{err}"
    );
    assert!(
        !err.contains("serial port"),
        "checked before the port: {err}"
    );
    assert!(!c.dir.path().join("run").exists(), "a run folder was made");

    // The flag lets them through (to the next check, the port).
    let mut allowed = base.to_vec();
    allowed.push("--allow-uncalibrated");
    let (ok, err) = run(&c, &allowed, &repo("config.toml"));
    assert!(!ok);
    assert!(
        err.contains("serial port cannot be opened") && err.contains("driving uncalibrated"),
        "{err}"
    );

    // Measured files (as the calibrations write them) pass without the flag; only
    // the placeholder one of the two is named.
    let cam = c.dir.path().join("camera.toml");
    let text = std::fs::read_to_string(repo("calib/camera.toml")).unwrap();
    std::fs::write(&cam, text.replace("measured = false", "measured = true")).unwrap();
    let mut measured_cam = base.to_vec();
    measured_cam.extend(["--camera", cam.to_str().unwrap()]);
    let (ok, err) = run(&c, &measured_cam, &repo("config.toml"));
    assert!(!ok);
    assert!(
        err.contains("motors.toml is a placeholder") && !err.contains("camera.toml"),
        "{err}"
    );
    let mot = c.dir.path().join("motors.toml");
    let text = std::fs::read_to_string(&motors).unwrap();
    std::fs::write(&mot, text.replace("measured = false", "measured = true")).unwrap();
    let (ok, err) = run(
        &c,
        &[
            "--motors",
            mot.to_str().unwrap(),
            "--camera",
            cam.to_str().unwrap(),
            "--port",
            "/dev/ttyNOPE",
        ],
        &repo("config.toml"),
    );
    assert!(!ok);
    assert!(
        err.contains("serial port cannot be opened") && !err.contains("placeholder"),
        "{err}"
    );
}

#[test]
fn camera_source_is_opened_by_run_and_a_wrong_size_is_refused() {
    use opencv::core::{Mat, Scalar, Vector, CV_8UC1};
    let c = case();
    let frames = c.dir.path().join("frames");
    std::fs::create_dir(&frames).unwrap();
    let img = Mat::new_rows_cols_with_default(240, 320, CV_8UC1, Scalar::all(128.0)).unwrap();
    let p = frames.join("f0000.png");
    assert!(opencv::imgcodecs::imwrite(p.to_str().unwrap(), &img, &Vector::new()).unwrap());
    let (mut master, slave) = serialport::TTYPort::pair().unwrap();
    let slave_path = slave.name().unwrap();
    let motors = repo("calib/motors.toml");
    let (ok, err) = run(
        &c,
        &[
            "--motors",
            motors.to_str().unwrap(),
            "--port",
            &slave_path,
            "--allow-uncalibrated",
            "--camera-source",
            frames.to_str().unwrap(),
        ],
        &repo("config.toml"),
    );
    assert!(!ok);
    assert!(
        err.contains("camera cannot be opened")
            && err.contains("frames")
            && err.contains("640x480")
            && err.contains("320x240"),
        "{err}"
    );
    use serialport::SerialPort;
    master
        .set_timeout(std::time::Duration::from_millis(50))
        .unwrap();
    let mut buf = [0u8; 64];
    let n = master.read(&mut buf).unwrap_or(0);
    assert_eq!(n, 0, "bytes reached the motor board: {:?}", &buf[..n]);
    drop(slave);
}

#[test]
fn refuses_to_resume_a_run_of_another_room_before_anything_moves() {
    let c = case();
    // A short simulated run of another room, stopped early.
    let small = repo("tests/data/small_room.toml");
    let small_plan = c.dir.path().join("small.csv");
    let other = c.dir.path().join("other");
    for args in [
        vec!["plan", "--config", small.to_str().unwrap(), "-o"],
        vec![
            "sim",
            "--config",
            small.to_str().unwrap(),
            "--fast",
            "--stop-after",
            "5",
            "--out",
            other.to_str().unwrap(),
            "--plan",
        ],
    ] {
        let out = Command::new(env!("CARGO_BIN_EXE_roomba"))
            .args(args)
            .arg(&small_plan)
            .output()
            .unwrap();
        assert!(out.stdout.len() + out.stderr.len() > 0);
    }
    assert!(other.join("run.mcap").exists());
    let (ok, err) = run(
        &c,
        &["--resume", other.to_str().unwrap()],
        &repo("config.toml"),
    );
    assert!(!ok);
    assert!(
        err.contains("cannot resume") && err.contains("another room"),
        "{err}"
    );
    assert!(!c.dir.path().join("run").exists(), "a run folder was made");
}
