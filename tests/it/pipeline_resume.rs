//! Resuming an interrupted run, end to end in lock-step (fast camera): a default-world
//! run stopped at half its time and resumed from its log covers what the whole run
//! covers in about the same time, and logs that cannot be resumed are refused saying
//! what does not match.

use crate::pipeline_lockstep::calibrated;
use roomba::config::Config;
use roomba::drive::MotorCalib;
use roomba::geometry::Pose2;
use roomba::metrics::summary::{RunData, RunSummary, RUN_ENDED};
use roomba::planning::{plan, write_plan, PlanFile, Waypoint};
use roomba::runlog::sink::{event, LogSink, Sink};
use roomba::runlog::{read_run_log, Record, Resumed, RunLog, RunLogOptions, RunLogWriter};
use roomba::runtime::replay::replay_file;
use roomba::runtime::resume::{resume_from, resume_from_file};
use roomba::runtime::{plan_start, run_lockstep_into, PipelineError, RunOutcome, SimSetup};
use roomba::sim::CameraMode;
use roomba::vision::CameraModel;
use std::path::{Path, PathBuf};

fn repo(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

/// One lock-step run of `plan` logged to `dir/run.mcap` with the meta record `roomba
/// sim` writes; returns the log's path and how the run ended.
#[allow(clippy::too_many_arguments)]
fn logged_run(
    cfg_path: &Path,
    cfg: &Config,
    calib: &MotorCalib,
    plan: &[Waypoint],
    dir: &Path,
    resume: Option<Resumed>,
    stop_after: Option<f64>,
) -> (PathBuf, RunOutcome) {
    std::fs::create_dir_all(dir).unwrap();
    let plan_path = dir.join("plan.csv");
    write_plan(&plan_path, plan).unwrap();
    let start = resume
        .as_ref()
        .map_or(plan_start(plan), |r| r.estimate.pose);
    // The camera the run predicts its looks for a tag with: replay needs it too.
    let camera = repo("calib/camera.toml");
    let meta = Record::meta_from_files(
        cfg_path,
        &plan_path,
        Some(&camera),
        "sim-lockstep-fast",
        Some(cfg.sim.seed),
        std::time::UNIX_EPOCH,
    )
    .unwrap()
    .with_run_start(calib.to_toml("").unwrap(), 0.0, start)
    .with_resumed(resume.clone());
    let log = dir.join("run.mcap");
    let mut sink = LogSink::new(RunLogWriter::create(&log, RunLogOptions::default()).unwrap());
    sink.put(meta);
    let outcome = run_lockstep_into(
        &SimSetup {
            config: cfg,
            camera: CameraModel::load(&camera).unwrap(),
            calib: *calib,
            plan: plan.to_vec(),
            resume,
            stop_after,
        },
        &mut sink,
    )
    .unwrap();
    assert!(sink.finish().is_ok());
    (log, outcome)
}

/// The world's plan as `roomba plan` writes it and `roomba sim` reads it back.
fn planned(cfg: &Config, dir: &Path) -> Vec<Waypoint> {
    let p = dir.join("planned.csv");
    write_plan(
        &p,
        &plan(&cfg.world, &cfg.robot, &cfg.planner)
            .unwrap()
            .waypoints,
    )
    .unwrap();
    PlanFile::load(&p).unwrap().waypoints
}

fn summary_of(log: &Path) -> RunSummary {
    RunData::from_log(&read_run_log(log).unwrap())
        .unwrap()
        .run_summary()
}

fn fast(path: &Path) -> Config {
    let mut cfg = Config::load(path).unwrap();
    cfg.sim.camera = CameraMode::Fast;
    cfg
}

#[test]
fn a_run_stopped_halfway_and_resumed_covers_what_the_whole_run_covers() {
    let cfg_path = repo("config.toml");
    let cfg = fast(&cfg_path);
    let camera = CameraModel::load(&repo("calib/camera.toml")).unwrap();
    let calib = calibrated(&cfg, &camera, Pose2::new(0.6, 1.25, 0.0));
    let dir = tempfile::tempdir().unwrap();
    let waypoints = planned(&cfg, dir.path());

    let (whole_log, outcome) = logged_run(
        &cfg_path,
        &cfg,
        &calib,
        &waypoints,
        &dir.path().join("whole"),
        None,
        None,
    );
    assert_eq!(outcome, RunOutcome::Done);
    let whole = summary_of(&whole_log);

    // Stopped at half its time, as if interrupted: the wheels stopped, the log closed.
    let half = 0.5 * whole.duration_s;
    let (first_log, outcome) = logged_run(
        &cfg_path,
        &cfg,
        &calib,
        &waypoints,
        &dir.path().join("first"),
        None,
        Some(half),
    );
    assert!(
        matches!(&outcome, RunOutcome::Aborted(r) if r.contains("--stop-after")),
        "{outcome:?}"
    );
    let first = summary_of(&first_log);
    assert!(
        !first.plan_complete && first.coverage_reachable < 0.9,
        "{first:?}"
    );
    assert!(first.duration_s < half + 1.0, "{}", first.duration_s);

    let from = resume_from_file(&dir.path().join("first"), &cfg, &waypoints).unwrap();
    assert_eq!(from.runs, 1);
    assert_eq!(from.next_waypoint, first.waypoints_reached);
    assert!(from.landmarks.len() >= 10, "{}", from.landmarks.len());
    assert!(from.swept_truth.is_some());
    let (second_log, outcome) = logged_run(
        &cfg_path,
        &cfg,
        &calib,
        &waypoints,
        &dir.path().join("second"),
        Some(from),
        None,
    );
    let second = summary_of(&second_log);
    eprintln!("whole\n{}\nresumed\n{}", whole.table(), second.table());
    assert_eq!(outcome, RunOutcome::Done, "{:?}", second.outcome);
    assert!(second.plan_complete);
    assert_eq!(second.collisions + first.collisions, 0);
    // The rows driven before are not driven again: the second run drives what is left.
    assert!(
        second.path_length_m < 0.7 * whole.path_length_m,
        "{} of {} m",
        second.path_length_m,
        whole.path_length_m
    );
    // The whole job: the same floor, in about the same time.
    assert!(
        (second.coverage_reachable - whole.coverage_reachable).abs() <= 0.01,
        "resumed {} against {}",
        second.coverage_reachable,
        whole.coverage_reachable
    );
    let r = second.resumed.clone().expect("the resumed run says so");
    assert!((r.prior_duration_s - first.duration_s).abs() < 1e-9);
    assert!(
        r.total_duration_s <= 1.1 * whole.duration_s,
        "{} s against {} s",
        r.total_duration_s,
        whole.duration_s
    );
    // The log links to the one it resumed and stands alone: replay needs nothing else.
    assert!(r.from.ends_with("first/run.mcap"), "{}", r.from);
    std::fs::remove_dir_all(dir.path().join("first")).unwrap();
    assert!(summary_of(&second_log).coverage_reachable == second.coverage_reachable);
    let rep = replay_file(&second_log).unwrap();
    assert!(rep.identical() && rep.estimates > 1000, "{rep:?}");
}

/// A short run of the small room, stopped early, kept in memory as its log.
fn stopped_small_room(dir: &Path) -> (Config, Vec<Waypoint>, PathBuf) {
    let cfg_path = repo("tests/data/small_room.toml");
    let cfg = fast(&cfg_path);
    let waypoints = planned(&cfg, dir);
    let (log, _) = logged_run(
        &cfg_path,
        &cfg,
        &MotorCalib::default(),
        &waypoints,
        dir,
        None,
        Some(8.0),
    );
    (cfg, waypoints, log)
}

fn refusal(r: Result<Resumed, PipelineError>) -> String {
    match r {
        Err(e @ PipelineError::CannotResume { .. }) => e.to_string(),
        other => panic!("expected a refusal, got {other:?}"),
    }
}

#[test]
fn logs_that_cannot_be_resumed_are_refused_naming_what_does_not_match() {
    let dir = tempfile::tempdir().unwrap();
    let (cfg, waypoints, log_path) = stopped_small_room(dir.path());
    let log = read_run_log(&log_path).unwrap();
    let ok = resume_from(&log, &cfg, &waypoints).unwrap();
    assert!(ok.next_waypoint < waypoints.len());

    // Another plan: the first waypoint that differs, by its line.
    let mut other = waypoints.clone();
    other[3].x += 0.05;
    let e = refusal(resume_from(&log, &cfg, &other));
    assert!(
        e.contains("another plan") && e.contains("plan line 5"),
        "{e}"
    );
    let e = refusal(resume_from(&log, &cfg, &waypoints[1..]));
    assert!(e.contains("waypoints in the log"), "{e}");

    // Another room: a moved tag, another size.
    let mut moved = cfg.clone();
    moved.world.tags[0].pose.x += 0.1;
    let e = refusal(resume_from(&log, &moved, &waypoints));
    let id = cfg.world.tags[0].id;
    assert!(
        e.contains("another room") && e.contains(&format!("tag {id}")),
        "{e}"
    );
    let mut wider = cfg.clone();
    wider.world.width += 0.5;
    let e = refusal(resume_from(&log, &wider, &waypoints));
    assert!(e.contains("another room") && e.contains(" x "), "{e}");

    // A run that was done has nothing left.
    let mut done = log.clone();
    done.records.push(event(99.0, &format!("{RUN_ENDED}done")));
    let e = refusal(resume_from(&done, &cfg, &waypoints));
    assert!(e.contains("nothing left"), "{e}");

    // A log cut before its first landmark map: the records up to it.
    let first_map = log
        .records
        .iter()
        .position(|r| matches!(r, Record::Landmarks { .. }))
        .unwrap();
    let cut = RunLog {
        records: log.records[..first_map].to_vec(),
        truncated: Some("the log stops early".into()),
        ..log.clone()
    };
    let e = refusal(resume_from(&cut, &cfg, &waypoints));
    assert!(e.contains("before its first landmark map"), "{e}");
    // Cut inside its header: no meta record at all.
    let bytes = std::fs::read(&log_path).unwrap();
    let short = dir.path().join("short.mcap");
    std::fs::write(&short, &bytes[..40]).unwrap();
    let e = refusal(resume_from_file(&short, &cfg, &waypoints));
    assert!(e.contains("short.mcap") && e.contains("meta"), "{e}");
    // Not there at all.
    let e = refusal(resume_from_file(&dir.path().join("none"), &cfg, &waypoints));
    assert!(e.contains("none"), "{e}");
}

fn roomba(args: &[&str]) -> (i32, String, String) {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_roomba"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

#[test]
fn roomba_sim_stops_after_and_resumes_from_the_command_line() {
    let dir = tempfile::tempdir().unwrap();
    let d = |p: &str| dir.path().join(p).display().to_string();
    // The small room with its perimeter pass first: the resumed part then holds rows
    // only. With the pass last, the threaded resume at 20x on the uncalibrated
    // placeholder motors touched a wall on it in about one run of four, which exits
    // 2; this test is about resuming, not that robot's clearance.
    let room = std::fs::read_to_string(repo("tests/data/small_room.toml")).unwrap();
    let cfg = d("small_room.toml");
    std::fs::write(
        &cfg,
        format!("{room}\n[planner]\nperimeter_order = \"first\"\n"),
    )
    .unwrap();
    let (code, _, err) = roomba(&["plan", "--config", &cfg, "-o", &d("plan.csv")]);
    assert_eq!(code, 0, "{err}");
    let plan_csv = d("plan.csv");
    let sim = |extra: &[&str]| {
        let mut args = vec![
            "sim", "--config", &cfg, "--plan", &plan_csv, "--fast", "--json",
        ];
        args.extend_from_slice(extra);
        roomba(&args)
    };
    let (code, out, err) = sim(&["--stop-after", "40", "--out", &d("a")]);
    assert_eq!(code, 2, "an interrupted run is not a success: {err}");
    let a: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert!(
        a["outcome"].as_str().unwrap().contains("--stop-after 40"),
        "{a}"
    );
    let (code, out, err) = sim(&["--resume", &d("a"), "--out", &d("b")]);
    assert_eq!(code, 0, "{err}");
    assert!(
        err.contains("resuming") && err.contains("a/run.mcap"),
        "{err}"
    );
    let b: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(b["plan_complete"], true, "{b}");
    assert!(b["resumed"]["from"]
        .as_str()
        .unwrap()
        .ends_with("a/run.mcap"));
    // Uncalibrated motors (the shipped placeholder): the whole run covers 99.8 %.
    assert!(b["coverage_reachable"].as_f64().unwrap() > 0.97, "{b}");
    // The threaded pipeline resumes the same way (the robot left where it stopped).
    let (code, out, err) = sim(&["--resume", &d("a"), "--speed", "20", "--out", &d("t")]);
    assert_eq!(code, 0, "{err}");
    let t: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(t["plan_complete"], true, "{t}");
    assert!(t["mode"].as_str().unwrap().contains("threaded"), "{t}");
    assert!(t["coverage_reachable"].as_f64().unwrap() > 0.97, "{t}");
    // `roomba report` of the resumed run counts the floor of both.
    let (code, out, err) = roomba(&["report", &d("b"), "--json", "--out", &d("rb")]);
    assert_eq!(code, 0, "{err}");
    let rb: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(rb["coverage_reachable"], b["coverage_reachable"]);

    // Refusals exit non-zero before anything moves, saying why.
    let (code, _, err) = sim(&["--resume", &d("b"), "--out", &d("c")]);
    assert_ne!(code, 0);
    assert!(
        err.contains("cannot resume") && err.contains("nothing left"),
        "{err}"
    );
    let (code, _, err) = sim(&["--stop-after=-3", "--out", &d("c")]);
    assert_ne!(code, 0);
    assert!(err.contains("--stop-after") && err.contains("-3"), "{err}");
    let (code, _, err) = sim(&["--resume", &d("nowhere"), "--out", &d("c")]);
    assert_ne!(code, 0);
    assert!(err.contains("nowhere"), "{err}");
}
