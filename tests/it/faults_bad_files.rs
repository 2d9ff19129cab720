//! Bad files (issue 8, item 12): tables of broken plans and calibrations
//! (`calib/motors.toml`, `calib/camera.toml`), each rejected with the file, the line or
//! key, and what was expected; and the CLI refusing them before any motor moves:
//! `roomba sim` exits non-zero without creating its run folder (the virtual MegaPi and
//! the driver are only made after every file has loaded), `roomba check-config` and
//! `roomba plan` exit non-zero without writing anything. (Broken configs: the table in
//! `tests/config_errors.rs`.)

use roomba::config::Config;
use roomba::drive::MotorCalib;
use roomba::planning::PlanFile;
use roomba::vision::CameraModel;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn repo(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

fn read(p: &str) -> String {
    std::fs::read_to_string(repo(p)).unwrap()
}

/// `text` with the first `from` replaced by `to` (which must occur).
fn edit(text: &str, from: &str, to: &str) -> String {
    assert!(text.contains(from), "{from:?} not in the file");
    text.replacen(from, to, 1)
}

/// A plan that is valid in the shipped world (start at the sim's start pose).
const GOOD_PLAN: &str = "x,y,theta\n0.3,0.3,0\n0.6,0.3,\n0.6,0.6,1.5708\n";

/// Parse and check a plan against the shipped world, as `roomba sim` does.
fn plan_error(text: &str) -> String {
    let path = Path::new("plan.csv");
    let cfg = Config::load(&repo("config.toml")).unwrap();
    let required = cfg.robot.radius + cfg.planner.margin;
    PlanFile::parse(text, path)
        .and_then(|p| {
            p.check(path, cfg.world.width, cfg.world.height, required, &|q| {
                cfg.world.clearance(q)
            })
        })
        .unwrap_err()
        .to_string()
}

/// The broken plans and the message each must give.
fn broken_plans() -> Vec<(String, &'static str)> {
    vec![
        (
            "x,y,theta\n0.3,nan,\n".into(),
            "plan.csv:2: column `y`: expected a finite number, got `nan`",
        ),
        (
            "x,y,theta\n0.3,0.3,inf\n".into(),
            "plan.csv:2: column `theta`: expected a finite number, got `inf`",
        ),
        (
            "x,y,theta\n0.3,abc,0\n".into(),
            "plan.csv:2: column `y`: expected a finite number, got `abc`",
        ),
        (
            "x,y,theta\n\"0.3\",0.3,\n".into(),
            "plan.csv:2: column `x`: expected a finite number, got `\"0.3\"`",
        ),
        (
            "x,y\n0.3,0.3\n".into(),
            "plan.csv:1: expected the header `x,y,theta`, got `x,y`",
        ),
        (
            "x,y,theta\n0.3,0.3,0\n0.4,0.3\n".into(),
            "plan.csv:3: expected 3 fields `x,y,theta` (theta may be empty), got 2",
        ),
        (
            "x,y,theta\n# nothing\n".into(),
            "plan.csv: the plan has no waypoints",
        ),
        (
            "x,y,theta\n0.3,0.3,0\n1.25,1.25,\n".into(),
            "plan.csv:3: waypoint (1.25, 1.25) has clearance 0.000 m, below the safe distance",
        ),
        (
            "x,y,theta\n0.3,0.3,0\n0.05,0.3,\n".into(),
            "plan.csv:3: waypoint (0.05, 0.3) has clearance 0.050 m, below the safe distance",
        ),
        (
            "x,y,theta\n3.0,0.3,\n".into(),
            "plan.csv:2: waypoint (3, 0.3) is outside the room [0, 2.5] x [0, 2.5] m",
        ),
        (
            "x,y,theta\n0.3,-0.2,\n".into(),
            "plan.csv:2: waypoint (0.3, -0.2) is outside the room",
        ),
    ]
}

#[test]
fn broken_plans_name_file_line_column_and_expectation() {
    for (text, want) in broken_plans() {
        let got = plan_error(&text);
        assert!(got.contains(want), "\nwant: {want}\n got: {got}");
    }
}

/// The broken motor calibrations (edits of the shipped file) and their messages.
fn broken_motors() -> Vec<(String, &'static str)> {
    let m = read("calib/motors.toml");
    vec![
        (
            edit(&m, "gain = 0.07", "gain = nan"),
            "calib/motors.toml:11: forward.gain: must be a positive number (rad/s per PWM), got NaN",
        ),
        (
            edit(&m, "gain = 0.06", "gain = -0.06"),
            "calib/motors.toml:16: strafe.gain: must be a positive number (rad/s per PWM), got -0.06",
        ),
        (
            edit(&m, "deadband = 42.0", "deadband = -4.0"),
            "calib/motors.toml:22: rotate.deadband: must be a number in [0, 200] (PWM), got -4",
        ),
        (
            edit(&m, "deadband = 40.0", "deadband = 400.0"),
            "calib/motors.toml:12: forward.deadband: must be a number in [0, 200] (PWM), got 400",
        ),
        (
            edit(&m, "delay = 0.0", "delay = -1.0"),
            "calib/motors.toml:26: pid.delay: must be a non-negative number (s), got -1",
        ),
        (
            edit(&m, "residual = 0.0\n\n[strafe]", "residual = 0.0\nslip = 2\n\n[strafe]"),
            "calib/motors.toml:14: unknown field `slip`, expected one of `gain`, `deadband`, `residual`",
        ),
        (
            edit(&m, "[forward]\ngain = 0.07\n", "[forward]\n"),
            "calib/motors.toml:10: missing field `gain`",
        ),
        (
            edit(&m, "kp = 1.5", "kp = \"big\""),
            "calib/motors.toml:29: invalid type: string \"big\", expected f64",
        ),
    ]
}

#[test]
fn broken_motor_calibrations_name_file_line_key_and_expectation() {
    for (text, want) in broken_motors() {
        let got = MotorCalib::parse(&text, Path::new("calib/motors.toml"))
            .map(|_| ())
            .unwrap_err()
            .to_string();
        assert!(got.contains(want), "\nwant: {want}\n got: {got}");
    }
}

/// The broken camera calibrations and their messages (after the file name).
fn broken_cameras() -> Vec<(String, &'static str)> {
    let c = read("calib/camera.toml");
    vec![
        (
            edit(&c, "fx = 500.0", "fx = nan"),
            ":15: fx: must be a positive number (px), got NaN",
        ),
        (
            edit(&c, "fy = 500.0", "fy = -500.0"),
            ":16: fy: must be a positive number (px), got -500",
        ),
        (
            edit(&c, "width = 640", "width = -640"),
            ":13: invalid value: integer `-640`, expected u32",
        ),
        (
            edit(&c, "fy = 500.0", "fy = 500.0\nfz = 1.0"),
            ":17: unknown field `fz`, expected one of `measured`, `width`, `height`, `fx`, `fy`, `cx`, `cy`, `distortion`, `rms`, `mount`",
        ),
        (edit(&c, "cx = 319.5\n", ""), "missing field `cx`"),
        (
            edit(&c, "distortion = [-0.05, 0.01, 0.0, 0.0, 0.0]", "distortion = [-0.05, 0.01]"),
            ":19: distortion: must be five finite numbers [k1, k2, p1, p2, k3], got [-0.05, 0.01]",
        ),
        (
            edit(&c, "z = 0.10", "z = inf"),
            ":24: mount.z: must be a number in [0, 2] (m), got inf",
        ),
        (
            edit(&c, "pitch = 0.0", "pitch = \"down\""),
            ":26: invalid type: string \"down\", expected f64",
        ),
        (
            edit(&c, "\n[mount]\n", "\n[mount]\nheight = 1\n"),
            "unknown field `height`",
        ),
    ]
}

#[test]
fn broken_camera_calibrations_name_file_line_key_and_expectation() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("camera.toml");
    for (text, want) in broken_cameras() {
        std::fs::write(&path, &text).unwrap();
        let got = CameraModel::load(&path)
            .map(|_| ())
            .unwrap_err()
            .to_string();
        let file = path.display().to_string();
        let located = if want.starts_with(':') {
            got.starts_with(&format!("{file}{want}"))
        } else {
            got.starts_with(&file) && got.contains(want)
        };
        assert!(located, "\nwant: {file}{want}\n got: {got}");
    }
}

fn roomba(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_roomba"))
        .args(args)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .unwrap()
}

/// Files for one `roomba sim` invocation in `dir`, the shipped ones unless replaced.
struct SimFiles {
    config: PathBuf,
    plan: PathBuf,
    camera: PathBuf,
    motors: PathBuf,
}

impl SimFiles {
    fn new(dir: &Path) -> SimFiles {
        let plan = dir.join("plan.csv");
        std::fs::write(&plan, GOOD_PLAN).unwrap();
        SimFiles {
            config: repo("config.toml"),
            plan,
            camera: repo("calib/camera.toml"),
            motors: repo("calib/motors.toml"),
        }
    }

    /// Run `roomba sim --fast` into `out`.
    fn run(&self, out: &Path) -> Output {
        let s = |p: &Path| p.display().to_string();
        roomba(&[
            "sim",
            "--fast",
            "--plan",
            &s(&self.plan),
            "--config",
            &s(&self.config),
            "--camera",
            &s(&self.camera),
            "--motors",
            &s(&self.motors),
            "--out",
            &s(out),
        ])
    }
}

/// Assert a refused run: non-zero exit, the message on stderr, no run folder (so the
/// virtual MegaPi never got a frame: it is created after every file has loaded).
fn assert_refused(o: &Output, out: &Path, file: &Path, want: &str) {
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "exit {:?}: {stderr}", o.status);
    assert_eq!(o.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains(&file.display().to_string()), "{stderr}");
    assert!(stderr.contains(want), "want {want:?} in {stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(!out.exists(), "run folder {} created", out.display());
}

#[test]
fn roomba_sim_refuses_each_broken_file_before_any_motor_moves() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    // Broken plans.
    for (i, (text, want)) in broken_plans().into_iter().enumerate() {
        let mut f = SimFiles::new(dir.path());
        f.plan = dir.path().join(format!("plan{i}.csv"));
        std::fs::write(&f.plan, text).unwrap();
        let want = want.trim_start_matches("plan.csv");
        assert_refused(&f.run(&out), &out, &f.plan, want);
    }
    // Broken motor calibrations (three of the table: NaN, negative, unknown key).
    for (i, (text, want)) in broken_motors().into_iter().enumerate().step_by(3) {
        let mut f = SimFiles::new(dir.path());
        f.motors = dir.path().join(format!("motors{i}.toml"));
        std::fs::write(&f.motors, text).unwrap();
        let want = want.trim_start_matches("calib/motors.toml");
        assert_refused(&f.run(&out), &out, &f.motors, want);
    }
    // Broken camera calibrations (NaN, missing key, unknown key).
    for (i, (text, want)) in broken_cameras().into_iter().enumerate().step_by(4) {
        let mut f = SimFiles::new(dir.path());
        f.camera = dir.path().join(format!("camera{i}.toml"));
        std::fs::write(&f.camera, text).unwrap();
        assert_refused(&f.run(&out), &out, &f.camera, want);
    }
    // Broken configs: negative timeouts, NaN, a wrong type, an unknown key.
    let good = read("config.toml");
    let configs = [
        (
            "[drive]\ncmd_timeout = -0.5\n",
            "drive.cmd_timeout: must be a number in [0.01, 10] (s), got -0.5",
        ),
        (
            "[pipeline]\ntimeout = -3.0\n",
            "pipeline.timeout: must be a non-negative number (s), got -3",
        ),
        ("[ekf]\nlag = nan\n", "ekf.lag"),
        (
            "[drive]\nrate = \"fast\"\n",
            "invalid type: string \"fast\", expected f64",
        ),
        ("[drive]\nspeed = 1\n", "unknown field `speed`"),
    ];
    for (i, (extra, want)) in configs.iter().enumerate() {
        let mut f = SimFiles::new(dir.path());
        f.config = dir.path().join(format!("config{i}.toml"));
        std::fs::write(&f.config, format!("{good}\n{extra}")).unwrap();
        assert_refused(&f.run(&out), &out, &f.config, want);
    }
    // The control: the same invocation with good files does run.
    let f = SimFiles::new(dir.path());
    let mut cfg = read("config.toml");
    cfg.push_str("\n[pipeline]\ntimeout = 1.0\n");
    let cfg_path = dir.path().join("short.toml");
    std::fs::write(&cfg_path, cfg).unwrap();
    let f = SimFiles {
        config: cfg_path,
        ..f
    };
    let o = f.run(&out);
    assert!(
        out.exists(),
        "good files run: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

#[test]
fn check_config_and_plan_refuse_broken_configs() {
    let dir = tempfile::tempdir().unwrap();
    let good = read("config.toml");
    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, format!("{good}\n[drive]\nbanner_timeout = -1.0\n")).unwrap();
    let want = "drive.banner_timeout: must be a number in [0, 30] (s), got -1";
    let o = roomba(&["check-config", "--config", &bad.display().to_string()]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains(&format!("{}:", bad.display())) && stderr.contains(want),
        "{stderr}"
    );
    assert!(o.stdout.is_empty());
    let csv = dir.path().join("plan.csv");
    let o = roomba(&[
        "plan",
        "--config",
        &bad.display().to_string(),
        "-o",
        &csv.display().to_string(),
    ]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains(want), "{stderr}");
    assert!(!csv.exists() && !csv.with_extension("png").exists());
    // Good config: both succeed (the control).
    let o = roomba(&["check-config", "--config", "config.toml"]);
    assert!(o.status.success());
    assert!(String::from_utf8_lossy(&o.stdout).contains(": ok: room 2.5 x 2.5 m"));
}
