//! A report on a log of a real simulated run: the simulator (fast camera, 0.9 s delay)
//! drives the robot on equal wheel PWMs (an arc across the room, see the sim's wiring) while the delay-compensated EKF maps the tags; every
//! record goes through `RunLogWriter`, and `write_report` must find the figures the run
//! really had (latency = the configured delay, no collisions, small errors).

use roomba::config::Config;
use roomba::estimation::Estimator;
use roomba::msg::WheelPwm;
use roomba::report::write_report;
use roomba::runlog::{read_run_log, Record, RunLogOptions, RunLogWriter};
use roomba::vision::camera::CameraModel;
use std::path::Path;

#[test]
fn report_of_a_simulated_drive() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let base = std::fs::read_to_string(root.join("config.toml")).unwrap();
    // Exact frame timing, so the latency the report finds is the configured delay.
    let text = format!(
        "{base}\n[sim]\ncamera = \"fast\"\nstamp_offset = 0.0\nstamp_jitter = 0.0\ndelay_jitter = 0.0\n"
    );
    let cfg = Config::parse(&text, &root.join("config.toml")).unwrap();
    let mut sim = cfg.simulator().unwrap();
    sim.attach_camera(&CameraModel::load(&root.join("calib/camera.toml")).unwrap())
        .unwrap();
    let start = sim.true_pose();
    let mut est = Estimator::new(&cfg.ekf, &cfg.world, sim.now(), start).unwrap();
    let d = tempfile::tempdir().unwrap();
    let path = d.path().join("run.mcap");
    let mut w = RunLogWriter::create(&path, RunLogOptions::default()).unwrap();
    w.write(&Record::Meta {
        config_toml: text.clone(),
        plan_csv: String::new(),
        camera_toml: String::new(),
        mode: "lockstep".into(),
        seed: Some(cfg.sim.seed),
        started: "2026-12-13T00:00:00Z".into(),
        motors_toml: String::new(),
        start: None,
        randomized: None,
        resumed: None,
    })
    .unwrap();
    w.write(&Record::TrueTags {
        t: 0.0,
        tags: sim.true_tags().iter().map(|t| (t.id, t.pose)).collect(),
    })
    .unwrap();
    let pwm = WheelPwm([110; 4]);
    let dt = 0.05;
    for k in 0..400 {
        let t = sim.now();
        sim.set_wheel_pwm(pwm);
        // The true body twist as the control: this test is about the log and report.
        est.set_control(t, sim.physics().twist()).unwrap();
        sim.advance(dt).unwrap();
        let now = sim.now();
        for det in sim.take_detections() {
            est.add_detections(&det).unwrap();
            w.write(&Record::Detections {
                t_capture: det.stamp,
                t_arrival: now,
                frame_seq: det.value.frame_seq,
                tags: det.value.tags.clone(),
            })
            .unwrap();
        }
        est.advance_to(now).unwrap();
        w.write(&Record::Pwm { t: now, pwm }).unwrap();
        w.write(&Record::Truth {
            t: now,
            pose: sim.true_pose(),
        })
        .unwrap();
        w.write(&Record::Estimate {
            t: now,
            estimate: est.pose_at(now).unwrap_or_else(|| est.latest()),
        })
        .unwrap();
        if k % 10 == 9 {
            let tags = est
                .landmarks()
                .iter()
                .map(|l| (l.id, l.pose, l.cov))
                .collect();
            w.write(&Record::Landmarks { t: now, tags }).unwrap();
        }
    }
    for c in sim.collisions() {
        w.write(&Record::Collision {
            t: c.time,
            pose: c.pose,
            with: format!("{:?}", c.with),
        })
        .unwrap();
    }
    w.finish().unwrap();
    let log = read_run_log(&path).unwrap();
    let (s, files) = write_report(&log, d.path()).unwrap();
    assert_eq!(s.collisions, 0);
    assert!(s.truncated_reason.is_none());
    assert!((s.duration_s - 20.0).abs() < 0.06, "{}", s.duration_s);
    assert!(
        s.landmarks_mapped >= 4,
        "{} tags mapped",
        s.landmarks_mapped
    );
    assert_eq!(s.landmarks_compared, s.landmarks_mapped);
    let p99 = s.latency_p99_ms.unwrap();
    assert!(
        (p99 - 900.0).abs() <= 1e3 * dt + 1e-6,
        "latency p99 {p99} ms"
    );
    let pose = s.pose_rmse_m.unwrap();
    let lm = s.landmark_rmse_m.unwrap();
    assert!(pose < 0.05 && lm < 0.10, "pose {pose} m, landmarks {lm} m");
    let nees = s.nees_mean.unwrap();
    assert!(nees.is_finite() && nees > 0.0, "{nees}");
    assert!(s.coverage_free > 0.0 && s.path_length_m > 0.0);
    if let Ok(keep) = std::env::var("ROOMBA_KEEP_REPORT") {
        write_report(&log, Path::new(&keep)).unwrap();
    }
    for f in [
        &files.coverage_png,
        &files.slam_png,
        &files.slam_gif,
        &files.errors_png,
    ] {
        assert!(std::fs::metadata(f).unwrap().len() > 1000, "{f:?}");
    }
}
