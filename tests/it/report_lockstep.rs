//! A lock-step run of the production stages (fast camera, EKF, follower, serial driver
//! into the virtual MegaPi) kept in memory, then written through `RunLogWriter` and
//! reported by `roomba report`: the figures from the file are those from memory (one
//! summary, computed once from the records).

use roomba::config::Config;
use roomba::planning::plan;
use roomba::runlog::{Record, RunLogOptions, RunLogWriter};
use roomba::runtime::{run_lockstep, SimSetup};
use roomba::sim::CameraMode;
use roomba::vision::CameraModel;
use std::path::Path;

#[test]
fn report_agrees_with_the_pipeline_summary() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(root.join("config.toml")).unwrap();
    let mut cfg = Config::parse(&text, &root.join("config.toml")).unwrap();
    cfg.sim.camera = CameraMode::Fast;
    let p = plan(&cfg.world, &cfg.robot, &cfg.planner).unwrap();
    let waypoints: Vec<_> = p.waypoints.iter().take(10).copied().collect();
    let mut csv = String::from("x,y,theta\n");
    for w in &waypoints {
        let th = w.theta.map_or(String::new(), |t| t.to_string());
        csv.push_str(&format!("{},{},{th}\n", w.x, w.y));
    }
    let setup = SimSetup {
        config: &cfg,
        camera: CameraModel::load(&root.join("calib/camera.toml")).unwrap(),
        calib: roomba::drive::MotorCalib::default(),
        plan: waypoints,
        resume: None,
        stop_after: None,
    };
    let run = run_lockstep(&setup).unwrap();
    let want = run.summary(&setup);
    let meta = Record::Meta {
        // The fast camera, as the run had it.
        config_toml: format!("{text}\n[sim]\ncamera = \"fast\"\n"),
        plan_csv: csv,
        camera_toml: String::new(),
        mode: "lockstep".into(),
        seed: Some(cfg.sim.seed),
        started: "2026-12-13T00:00:00Z".into(),
        motors_toml: String::new(),
        start: None,
        randomized: None,
        resumed: None,
    };
    let d = tempfile::tempdir().unwrap();
    let log = d.path().join("run.mcap");
    let mut w = RunLogWriter::create(&log, RunLogOptions::default()).unwrap();
    w.write(&meta).unwrap();
    for r in &run.records {
        w.write(r).unwrap();
    }
    w.finish().unwrap();
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_roomba"))
        .arg("report")
        .arg(d.path())
        .arg("--json")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let got: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    eprintln!("pipeline {}", serde_json::to_string(&want).unwrap());
    eprintln!("report   {got}");
    let f = |k: &str| got[k].as_f64().unwrap_or(f64::NAN);
    let o = |v: Option<f64>| v.unwrap_or(f64::NAN);
    // Same evaluator, trajectory and start: identical coverage.
    assert_eq!(f("coverage_free"), want.coverage_free);
    assert_eq!(f("coverage_reachable"), want.coverage_reachable);
    assert_eq!(got["collisions"], want.collisions);
    assert_eq!(f("path_length_m"), want.path_length_m);
    // The same tags, truth and definition (`metrics::summary::landmark_rmse`): identical.
    assert_eq!(f("landmark_rmse_m"), o(want.landmark_rmse_m));
    assert_eq!(f("latency_p99_ms"), o(want.latency_p99_ms));
    assert_eq!(got["waypoints_reached"], want.waypoints_reached);
    // The same records and the same definition: the pose figures agree exactly too.
    assert!(want.pose_rmse_m.is_some_and(|e| e > 0.0));
    assert_eq!(f("pose_rmse_m"), o(want.pose_rmse_m));
    assert_eq!(f("yaw_rmse_deg"), o(want.yaw_rmse_deg));
    assert_eq!(f("nees_mean"), o(want.nees_mean));
    assert_eq!(f("duration_s"), want.duration_s);
    assert_eq!(got["truncated"], false);
}
