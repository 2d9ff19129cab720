//! `roomba report` on synthetic run logs made here: a known path with estimates of
//! known error (the RMSE, NEES, landmark and latency figures equal the values put in),
//! coverage equal to `roomba coverage` of the same path, a truncated log, a run with
//! no ground truth; the pictures exist and are PNG / GIF.

use nalgebra::{Matrix3, Vector3};
use roomba::geometry::Pose2;
use roomba::metrics::summary::{interpolate, RunData};
use roomba::msg::{PoseEstimate, TagMeasurement};
use roomba::runlog::{read_run_log, Level, Record, RunLogOptions, RunLogReader, RunLogWriter};
use std::path::{Path, PathBuf};
use std::process::Command;

fn roomba() -> Command {
    Command::new(env!("CARGO_BIN_EXE_roomba"))
}

fn config_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("config.toml")
}

/// A loop around the default world's obstacle, heading held at 0 (mecanum strafes).
const PLAN: &str = "x,y,theta\n0.4,0.4,0\n2.1,0.4,\n2.1,2.1,\n0.4,2.1,\n0.4,0.6,\n";
/// Speed along the plan, m/s.
const SPEED: f64 = 0.2;
/// Known estimate error: +-(3, 4) cm alternating -> 5 cm RMSE; yaw +0.02 rad.
const ERR: [f64; 3] = [0.03, 0.04, 0.02];
/// Known sigmas: equal to the errors, so every NEES is exactly 3.
const SIGMA: [f64; 3] = [0.03, 0.04, 0.02];

fn waypoints() -> Vec<Pose2> {
    PLAN.lines()
        .skip(1)
        .map(|l| {
            let v: Vec<f64> = l.split(',').take(2).map(|x| x.parse().unwrap()).collect();
            Pose2::new(v[0], v[1], 0.0)
        })
        .collect()
}

/// Truth: the waypoints at the times a constant speed reaches them.
fn truth() -> Vec<(f64, Pose2)> {
    let w = waypoints();
    let mut t = 0.0;
    let mut out = vec![(0.0, w[0])];
    for p in w.windows(2) {
        t += p[0].distance(&p[1]) / SPEED;
        out.push((t, p[1]));
    }
    out
}

struct Synthetic {
    records: Vec<Record>,
    end: f64,
}

fn synthetic(with_truth: bool) -> Synthetic {
    let config_toml = std::fs::read_to_string(config_path()).unwrap();
    let cfg = roomba::config::Config::load(&config_path()).unwrap();
    let track = truth();
    let end = track.last().unwrap().0;
    let mut recs = vec![Record::Meta {
        config_toml,
        plan_csv: PLAN.into(),
        camera_toml: String::new(),
        mode: if with_truth { "lockstep" } else { "run" }.into(),
        seed: with_truth.then_some(42),
        started: "2026-12-13T00:00:00Z".into(),
        motors_toml: String::new(),
        start: None,
        randomized: None,
        resumed: None,
    }];
    if with_truth {
        for (t, p) in &track {
            recs.push(Record::Truth { t: *t, pose: *p });
        }
        recs.push(Record::TrueTags {
            t: 0.0,
            tags: cfg.world.tags.iter().map(|t| (t.id, t.pose)).collect(),
        });
    }
    let n = (end / 0.05).floor() as usize;
    for k in 0..=n {
        let t = k as f64 * 0.05;
        let p = interpolate(&track, t).unwrap();
        let s = if k % 2 == 0 { 1.0 } else { -1.0 };
        recs.push(Record::Estimate {
            t,
            estimate: PoseEstimate {
                pose: Pose2::new(p.x + s * ERR[0], p.y + s * ERR[1], p.yaw + ERR[2]),
                cov: Matrix3::from_diagonal(&Vector3::new(
                    SIGMA[0] * SIGMA[0],
                    SIGMA[1] * SIGMA[1],
                    SIGMA[2] * SIGMA[2],
                )),
            },
        });
        if k % 5 == 0 {
            // 0.9 s latency, one frame in a hundred at 1.5 s.
            let lat = if k % 1000 == 500 { 1.5 } else { 0.9 };
            recs.push(Record::Detections {
                t_capture: t - lat,
                t_arrival: t,
                frame_seq: k as u64,
                tags: vec![TagMeasurement {
                    id: 1,
                    rel: Pose2::new(1.0, 0.0, 3.1),
                    cov: Matrix3::identity() * 1e-4,
                    lens: nalgebra::Vector3::zeros(),
                }],
            });
        }
        if k % 20 == 0 {
            // Tags mapped with known errors: 1 cm (even ids) and 2 cm (odd ids).
            let tags = cfg
                .world
                .tags
                .iter()
                .map(|tg| {
                    let e = if tg.id % 2 == 0 { 0.01 } else { 0.02 };
                    (
                        tg.id,
                        Pose2::new(tg.pose.x + e, tg.pose.y, tg.pose.yaw),
                        Matrix3::from_diagonal(&Vector3::new(1e-4, 4e-4, 1e-3)),
                    )
                })
                .collect();
            recs.push(Record::Landmarks { t, tags });
        }
    }
    recs.push(Record::Collision {
        t: 3.0,
        pose: track[1].1,
        with: "wall".into(),
    });
    recs.push(Record::Progress {
        t: end,
        index: 5,
        total: 5,
        remaining_m: 0.0,
    });
    recs.push(Record::Event {
        t: end,
        level: Level::Info,
        text: "plan complete".into(),
    });
    // In time order, as a run writes them (Meta has no time and stays first).
    recs.sort_by(|a, b| {
        a.time()
            .unwrap_or(-1.0)
            .total_cmp(&b.time().unwrap_or(-1.0))
    });
    Synthetic { records: recs, end }
}

fn write_log(dir: &Path, recs: &[Record], flush_every: usize) -> PathBuf {
    let run = dir.join("runs").join("20261213-000000");
    std::fs::create_dir_all(&run).unwrap();
    let p = run.join("run.mcap");
    let mut w = RunLogWriter::create(
        &p,
        RunLogOptions {
            flush_every_records: flush_every,
            ..RunLogOptions::default()
        },
    )
    .unwrap();
    for r in recs {
        w.write(r).unwrap();
    }
    w.finish().unwrap();
    p
}

fn report_json(run: &Path, out: Option<&Path>) -> (serde_json::Value, String) {
    let mut c = roomba();
    c.arg("report").arg(run).arg("--json");
    if let Some(o) = out {
        c.arg("--out").arg(o);
    }
    let o = c.output().unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(o.status.success(), "{stderr}");
    (serde_json::from_slice(&o.stdout).unwrap(), stderr)
}

fn assert_pictures(dir: &Path) {
    for f in ["coverage.png", "slam.png", "errors.png"] {
        let b = std::fs::read(dir.join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
        assert!(b.starts_with(b"\x89PNG\r\n\x1a\n"), "{f} is not a PNG");
        let img = opencv::imgcodecs::imread(
            dir.join(f).to_str().unwrap(),
            opencv::imgcodecs::IMREAD_COLOR,
        )
        .unwrap();
        assert!(opencv::prelude::MatTraitConst::cols(&img) > 300, "{f}");
    }
    let b = std::fs::read(dir.join("slam.gif")).unwrap();
    assert!(b.starts_with(b"GIF89a"), "slam.gif is not a GIF");
    let mut dec = gif::DecodeOptions::new()
        .read_info(std::io::Cursor::new(b))
        .unwrap();
    let mut frames = 0;
    while dec.read_next_frame().unwrap().is_some() {
        frames += 1;
    }
    assert!(
        (10..=roomba::report::slam::GIF_FRAMES).contains(&frames),
        "{frames} frames"
    );
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap();
    assert!(s["coverage_free"].is_number());
}

fn close(v: &serde_json::Value, want: f64, tol: f64, key: &str) {
    let got = v[key]
        .as_f64()
        .unwrap_or_else(|| panic!("{key} = {}", v[key]));
    assert!((got - want).abs() <= tol, "{key}: {got} != {want}");
}

#[test]
fn report_figures_equal_the_known_errors() {
    let d = tempfile::tempdir().unwrap();
    let s = synthetic(true);
    let log = write_log(d.path(), &s.records, 200);
    let (v, _) = report_json(log.parent().unwrap(), None);
    // ROOMBA_KEEP_REPORT=DIR keeps a copy of the pictures to look at.
    if let Ok(keep) = std::env::var("ROOMBA_KEEP_REPORT") {
        let _ = report_json(log.parent().unwrap(), Some(Path::new(&keep)));
    }
    // Known values, to rounding of the interpolation.
    close(&v, 0.05, 1e-12, "pose_rmse_m");
    close(&v, 0.02f64.to_degrees(), 1e-9, "yaw_rmse_deg");
    close(&v, 3.0, 1e-9, "nees_mean");
    close(
        &v,
        (0.5f64 * (0.01 * 0.01 + 0.02 * 0.02)).sqrt(),
        1e-12,
        "landmark_rmse_m",
    );
    close(&v, 900.0, 1e-9, "latency_p99_ms");
    assert_eq!(v["collisions"], 1);
    close(&v, s.end, 1e-12, "duration_s");
    let len: f64 = waypoints().windows(2).map(|w| w[0].distance(&w[1])).sum();
    close(&v, len, 1e-12, "path_length_m");
    assert_eq!(v["waypoints_reached"], 5);
    assert_eq!(v["plan_complete"], true);
    assert_eq!(v["truncated"], false);
    assert_eq!(v["trajectory"], "truth");
    assert_eq!(v["landmark_truth"], "simulation");
    assert_pictures(log.parent().unwrap());
}

#[test]
fn coverage_equals_roomba_coverage_of_the_same_path() {
    let d = tempfile::tempdir().unwrap();
    let s = synthetic(true);
    let log = write_log(d.path(), &s.records, 200);
    let out = d.path().join("out");
    let (v, _) = report_json(&log, Some(&out));
    assert!(out.join("coverage.png").exists());
    let plan = d.path().join("plan.csv");
    std::fs::write(&plan, PLAN).unwrap();
    let o = roomba()
        .arg("coverage")
        .arg(&plan)
        .arg("--config")
        .arg(config_path())
        .arg("--json")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let c: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["coverage_free"], c["coverage_free"]);
    assert_eq!(v["coverage_reachable"], c["coverage_reachable"]);
    assert!(v["coverage_free"].as_f64().unwrap() > 0.1);
}

#[test]
fn truncated_log_is_reported_and_said_to_be_truncated() {
    let d = tempfile::tempdir().unwrap();
    let s = synthetic(true);
    let log = write_log(d.path(), &s.records, 50);
    let bytes = std::fs::read(&log).unwrap();
    std::fs::write(&log, &bytes[..bytes.len() * 6 / 10]).unwrap();
    let (v, stderr) = report_json(&log, None);
    assert_eq!(v["truncated"], true);
    assert!(stderr.contains("truncated"), "{stderr}");
    let dur = v["duration_s"].as_f64().unwrap();
    assert!(dur > 5.0 && dur < s.end, "{dur}");
    // What is there is still measured right.
    close(&v, 0.05, 1e-12, "pose_rmse_m");
    assert_eq!(v["plan_complete"], false);
    assert_pictures(log.parent().unwrap());
    // The printed table says so too.
    let o = roomba().arg("report").arg(&log).output().unwrap();
    let table = String::from_utf8_lossy(&o.stdout);
    assert!(table.contains("TRUNCATED"), "{table}");
    assert!(table.contains("coverage (free)"), "{table}");
}

#[test]
fn robot_run_without_truth_reports_the_estimate() {
    let d = tempfile::tempdir().unwrap();
    let s = synthetic(false);
    let log = write_log(d.path(), &s.records, 200);
    let (v, _) = report_json(&log, None);
    assert!(v["pose_rmse_m"].is_null());
    assert!(v["nees_mean"].is_null());
    assert_eq!(v["trajectory"], "estimate");
    assert_eq!(v["landmark_truth"], "config");
    close(
        &v,
        (0.5f64 * (0.01 * 0.01 + 0.02 * 0.02)).sqrt(),
        1e-12,
        "landmark_rmse_m",
    );
    assert_pictures(log.parent().unwrap());
}

#[test]
fn latency_comes_from_the_detection_records_not_the_stats() {
    let d = tempfile::tempdir().unwrap();
    let mut s = synthetic(true);
    s.records.push(Record::Stats {
        t: s.end,
        json: r#"{"latency_p50_ms": 905.0, "latency_p99_ms": 931.5, "drops": 2}"#.into(),
    });
    let log = write_log(d.path(), &s.records, 200);
    let data = RunData::from_log(&read_run_log(&log).unwrap()).unwrap();
    let sum = data.summary(&data.coverage_map().summary());
    // One definition: arrival minus capture of each detection record. A runner's own
    // statistics object is kept as it was logged, and figures no latency.
    assert!((sum.latency_p99_ms.unwrap() - 900.0).abs() < 1e-9);
    assert!((sum.latency_p50_ms.unwrap() - 900.0).abs() < 1e-9);
    assert_eq!(sum.pipeline_stats.unwrap()["drops"], 2);
}

#[test]
fn bad_inputs_are_errors_not_panics() {
    let d = tempfile::tempdir().unwrap();
    let missing = roomba()
        .arg("report")
        .arg(d.path().join("nope"))
        .output()
        .unwrap();
    assert!(!missing.status.success());
    assert!(String::from_utf8_lossy(&missing.stderr).contains("nope"));
    let junk = d.path().join("junk.mcap");
    std::fs::write(&junk, b"definitely not an mcap file").unwrap();
    let o = roomba().arg("report").arg(&junk).output().unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("not an MCAP"));
    // A log without its meta record cannot rebuild the world.
    let p = d.path().join("nometa.mcap");
    let mut w = RunLogWriter::create(&p, RunLogOptions::default()).unwrap();
    w.write(&Record::Truth {
        t: 0.0,
        pose: Pose2::identity(),
    })
    .unwrap();
    w.finish().unwrap();
    let o = roomba().arg("report").arg(&p).output().unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("no meta record"));
    let _ = RunLogReader::from_bytes(&p, vec![]).read_all().unwrap();
}
