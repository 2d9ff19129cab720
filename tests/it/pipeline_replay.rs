//! Run logs of the lock-step runner: two runs with one seed write byte-identical logs,
//! `roomba replay` recomputes every estimate and command bit for bit, and a run killed
//! mid-way leaves a log that reports and replays up to its last chunk.

use roomba::config::Config;
use roomba::drive::MotorCalib;
use roomba::planning::{plan, write_plan, Waypoint};
use roomba::report::write_report;
use roomba::runlog::sink::{LogSink, Sink};
use roomba::runlog::{read_run_log, Record, RunLogOptions, RunLogWriter};
use roomba::runtime::replay::{replay, replay_file};
use roomba::runtime::{plan_start, run_lockstep_into, RunOutcome, SimSetup};
use roomba::sim::CameraMode;
use roomba::vision::CameraModel;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const ROOM: &str = r#"
[world]
width = 1.5
height = 1.5
[[world.tags]]
id = 0
pose = [0.5, 0.0, 1.5708]
[[world.tags]]
id = 2
pose = [1.5, 0.5, 3.1416]
[[world.tags]]
id = 4
pose = [1.0, 1.5, -1.5708]
[[world.tags]]
id = 6
pose = [0.0, 1.0, 0.0]
[sim]
camera = "fast"
"#;

fn repo(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

fn short_plan(cfg: &Config) -> Vec<Waypoint> {
    let p = plan(&cfg.world, &cfg.robot, &cfg.planner).unwrap();
    p.waypoints.iter().take(10).copied().collect()
}

/// One lock-step run logged to `path` with a fixed meta record.
fn logged_run(cfg: &Config, waypoints: &[Waypoint], path: &Path) -> RunOutcome {
    let mut csv = String::from("x,y,theta\n");
    for w in waypoints {
        csv.push_str(&format!(
            "{},{},{}\n",
            w.x,
            w.y,
            w.theta.map_or(String::new(), |t| t.to_string())
        ));
    }
    let meta = Record::Meta {
        config_toml: ROOM.into(),
        plan_csv: csv,
        // The camera the run predicts its looks for a tag with: replay needs it too.
        camera_toml: std::fs::read_to_string(repo("calib/camera.toml")).unwrap(),
        mode: "lockstep".into(),
        seed: Some(cfg.sim.seed),
        started: "2026-12-13T00:00:00Z".into(),
        motors_toml: String::new(),
        start: None,
        randomized: None,
        resumed: None,
    }
    .with_run_start(String::new(), 0.0, plan_start(waypoints));
    let mut sink = LogSink::new(RunLogWriter::create(path, RunLogOptions::default()).unwrap());
    sink.put(meta);
    let outcome = run_lockstep_into(
        &SimSetup {
            config: cfg,
            camera: CameraModel::load(&repo("calib/camera.toml")).unwrap(),
            calib: MotorCalib::default(),
            plan: waypoints.to_vec(),
            resume: None,
            stop_after: None,
        },
        &mut sink,
    )
    .unwrap();
    assert!(sink.finish().is_ok());
    outcome
}

#[test]
fn same_seed_gives_byte_identical_logs_and_replay_is_bit_identical() {
    let cfg = Config::parse(ROOM, Path::new("room.toml")).unwrap();
    assert_eq!(cfg.sim.camera, CameraMode::Fast);
    let w = short_plan(&cfg);
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a.mcap"), dir.path().join("b.mcap"));
    let oa = logged_run(&cfg, &w, &a);
    let ob = logged_run(&cfg, &w, &b);
    assert_eq!(oa, ob);
    let (ba, bb) = (std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    assert!(ba.len() > 10_000);
    assert!(ba == bb, "two runs with one seed wrote different logs");
    let rep = replay_file(&a).unwrap();
    eprintln!("{rep:?}");
    assert!(rep.estimates > 100 && rep.commands == rep.estimates);
    assert!(rep.detections > 10);
    assert!(rep.identical(), "{rep:?}");

    // A tampered measurement changes what replay computes: the check is not vacuous.
    let mut log = read_run_log(&a).unwrap();
    let k = log
        .records
        .iter()
        .position(|r| matches!(r, Record::Detections { tags, .. } if !tags.is_empty()))
        .unwrap();
    if let Record::Detections { tags, .. } = &mut log.records[k] {
        tags[0].rel.x += 0.01;
    }
    assert!(!replay(&log).unwrap().identical());
}

#[test]
fn a_killed_run_leaves_a_log_that_reports_and_replays() {
    let dir = tempfile::tempdir().unwrap();
    let cfg_path = dir.path().join("room.toml");
    // A long run (the full plan, twice over) so the kill lands in the middle.
    std::fs::write(
        &cfg_path,
        format!("{ROOM}[planner]\nsecond_pass = \"mirrored\"\n"),
    )
    .unwrap();
    let cfg = Config::load(&cfg_path).unwrap();
    let p = plan(&cfg.world, &cfg.robot, &cfg.planner).unwrap();
    let plan_path = dir.path().join("plan.csv");
    write_plan(&plan_path, &p.waypoints).unwrap();
    let out = dir.path().join("run");
    let mut child = Command::new(env!("CARGO_BIN_EXE_roomba"))
        .args(["sim", "--fast", "--plan"])
        .arg(&plan_path)
        .arg("--config")
        .arg(&cfg_path)
        .arg("--camera")
        .arg(repo("calib/camera.toml"))
        .arg("--motors")
        .arg(repo("calib/motors.toml"))
        .arg("--out")
        .arg(&out)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let log_path = out.join("run.mcap");
    // Wait until a few chunks are on disk, then kill without warning.
    let t0 = Instant::now();
    while std::fs::metadata(&log_path).map_or(0, |m| m.len()) < 1_500_000 {
        assert!(
            t0.elapsed() < Duration::from_secs(300),
            "the run wrote nothing"
        );
        assert!(
            child.try_wait().unwrap().is_none(),
            "the run ended before the kill"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let log = read_run_log(&log_path).unwrap();
    assert!(log.truncated.is_some(), "a killed run has no footer");
    assert!(log.records.len() > 1000, "{} records", log.records.len());
    let (summary, files) = write_report(&log, &dir.path().join("report")).unwrap();
    assert!(summary.truncated && summary.outcome.is_none());
    eprintln!(
        "{} records, {} estimates",
        summary.records, summary.estimates
    );
    assert!(summary.estimates > 100);
    assert!(files.coverage_png.exists() && files.slam_png.exists());
    let rep = replay(&log).unwrap();
    assert!(rep.truncated && rep.estimates > 100);
    assert!(rep.identical(), "{rep:?}");
}
