//! Run-log tests: every record kind round-trips bit-identical through MCAP, a log cut
//! at any offset reads up to its last complete chunk, the Foxglove channels are there.

use nalgebra::Matrix3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use roomba::geometry::Pose2;
use roomba::msg::{PoseEstimate, TagMeasurement, Twist, WheelPwm};
use roomba::runlog::{
    read_run_log, Level, Record, RunLogOptions, RunLogReader, RunLogWriter, KINDS,
};
use std::path::Path;

/// A float that exercises the encoding: awkward digits, subnormals, signed zero.
fn awkward(rng: &mut ChaCha8Rng) -> f64 {
    match rng.gen_range(0..6) {
        0 => -0.0,
        1 => f64::MIN_POSITIVE / rng.gen_range(2.0..1e6),
        2 => f64::from_bits(rng.gen::<u64>() & !(0x7ff << 52) | (0x3ff << 52)) - 1.0,
        3 => rng.gen_range(-1e300..1e300),
        4 => 0.1 + 0.2,
        _ => rng.gen_range(-10.0..10.0),
    }
}

fn pose(rng: &mut ChaCha8Rng) -> Pose2 {
    Pose2 {
        x: awkward(rng),
        y: awkward(rng),
        yaw: awkward(rng),
    }
}

fn mat(rng: &mut ChaCha8Rng) -> Matrix3<f64> {
    Matrix3::from_fn(|_, _| awkward(rng))
}

/// One record of every kind, with awkward numbers.
fn every_kind(rng: &mut ChaCha8Rng, t: f64) -> Vec<Record> {
    vec![
        Record::Meta {
            config_toml: "[world]\nwidth = 2.5 # ünïcode\n".into(),
            plan_csv: "x,y,theta\n0.3,0.3,\n".into(),
            camera_toml: String::new(),
            mode: "lockstep".into(),
            seed: Some(u64::MAX),
            started: "2026-12-13T01:02:03Z".into(),
            motors_toml: String::new(),
            start: None,
            randomized: None,
            resumed: None,
        },
        Record::Detections {
            t_capture: t - 0.9,
            t_arrival: t,
            frame_seq: rng.gen(),
            tags: (0..3)
                .map(|i| TagMeasurement {
                    id: i,
                    rel: pose(rng),
                    cov: mat(rng),
                    lens: nalgebra::Vector3::zeros(),
                })
                .collect(),
        },
        Record::Estimate {
            t,
            estimate: PoseEstimate {
                pose: pose(rng),
                cov: mat(rng),
            },
        },
        Record::Landmarks {
            t,
            tags: (0..4).map(|i| (i, pose(rng), mat(rng))).collect(),
        },
        Record::Command {
            t,
            twist: Twist::new(awkward(rng), awkward(rng), awkward(rng)),
        },
        Record::Pwm {
            t,
            pwm: WheelPwm([rng.gen(), -255, 255, i16::MIN]),
        },
        Record::Truth { t, pose: pose(rng) },
        Record::TrueTags {
            t,
            tags: vec![(7, pose(rng)), (8, pose(rng))],
        },
        Record::Collision {
            t,
            pose: pose(rng),
            with: "obstacle 1".into(),
        },
        Record::Event {
            t,
            level: Level::Warn,
            text: "line one\nline \"two\"".into(),
        },
        Record::Progress {
            t,
            index: 3,
            total: 40,
            remaining_m: awkward(rng),
        },
        Record::Stats {
            t,
            json: r#"{"latency_p99_ms": 912.5}"#.into(),
        },
        Record::Frame {
            t,
            width: 4,
            height: 2,
            png: (0..=255u8).collect(),
        },
    ]
}

/// Bit-level identity: equal as values and equal in their lossless text (which tells
/// -0.0 from 0.0; ryu's shortest digits are unique per bit pattern).
fn assert_identical(a: &[Record], b: &[Record]) {
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(b) {
        assert_eq!(x, y);
        assert_eq!(
            serde_json::to_string(x).unwrap(),
            serde_json::to_string(y).unwrap()
        );
    }
}

fn write(path: &Path, recs: &[Record], opts: RunLogOptions, finish: bool) {
    let mut w = RunLogWriter::create(path, opts).unwrap();
    for r in recs {
        w.write(r).unwrap();
    }
    if finish {
        w.finish().unwrap();
    } else {
        // Simulate a killed process: what reached the file stays, nothing else is
        // written (no drop-time footer).
        w.flush().unwrap();
        std::mem::forget(w);
    }
}

#[test]
fn every_kind_round_trips_bit_identical() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("run.mcap");
    let mut recs = Vec::new();
    for k in 0..20 {
        recs.extend(every_kind(&mut rng, k as f64 * 0.05));
    }
    let kinds: std::collections::BTreeSet<&str> = recs.iter().map(|r| r.kind()).collect();
    assert_eq!(kinds.len(), KINDS.len(), "the test covers every kind");
    for compress in [true, false] {
        write(
            &p,
            &recs,
            RunLogOptions {
                compress,
                ..RunLogOptions::default()
            },
            true,
        );
        let log = read_run_log(&p).unwrap();
        assert_eq!(log.truncated, None);
        assert_identical(&recs, &log.records);
    }
    // A run directory works as well as the file.
    let log = read_run_log(d.path()).unwrap();
    assert_eq!(log.records.len(), recs.len());
}

#[test]
fn non_finite_values_survive() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("run.mcap");
    let recs = vec![Record::Truth {
        t: 1.0,
        pose: Pose2 {
            x: f64::INFINITY,
            y: f64::NEG_INFINITY,
            yaw: -0.0,
        },
    }];
    write(&p, &recs, RunLogOptions::default(), true);
    assert_identical(&recs, &read_run_log(&p).unwrap().records);
    let nan = vec![Record::Command {
        t: 0.0,
        twist: Twist::new(f64::NAN, 0.0, 0.0),
    }];
    write(&p, &nan, RunLogOptions::default(), true);
    match &read_run_log(&p).unwrap().records[0] {
        Record::Command { twist, .. } => assert!(twist.vx.is_nan()),
        other => panic!("{other:?}"),
    }
}

fn stream(n: usize) -> Vec<Record> {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut v = vec![every_kind(&mut rng, 0.0).remove(0)];
    for k in 0..n {
        let t = k as f64 * 0.01;
        v.push(Record::Truth {
            t,
            pose: pose(&mut rng),
        });
        v.push(Record::Estimate {
            t,
            estimate: PoseEstimate {
                pose: pose(&mut rng),
                cov: mat(&mut rng),
            },
        });
    }
    v
}

#[test]
fn truncated_log_reads_up_to_its_last_complete_chunk() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("run.mcap");
    let recs = stream(300);
    let opts = RunLogOptions {
        flush_every_records: 25,
        ..RunLogOptions::default()
    };
    write(&p, &recs, opts, true);
    let full = std::fs::read(&p).unwrap();
    let mut previous = 0;
    let mut seen_counts = std::collections::BTreeSet::new();
    // Every offset near the start, then a stride through the rest.
    let offsets: Vec<usize> = (0..200).chain((200..full.len()).step_by(97)).collect();
    for &cut in &offsets {
        let r = RunLogReader::from_bytes(&p, full[..cut].to_vec());
        let log = r.read_all().unwrap_or_else(|e| panic!("cut at {cut}: {e}"));
        assert!(
            log.truncated.is_some(),
            "cut at {cut} of {} not flagged",
            full.len()
        );
        let n = log.records.len();
        // A prefix of what was written, never a garbled record, never shrinking.
        assert_identical(&recs[..n], &log.records);
        assert!(n >= previous, "cut at {cut}: {n} < {previous}");
        previous = n;
        seen_counts.insert(n);
    }
    // The chunk boundaries are every 25 records: many distinct prefixes appear, and a
    // cut just before the summary loses nothing but the footer.
    assert!(seen_counts.len() > 10, "{seen_counts:?}");
    assert!(
        seen_counts.contains(&1),
        "the Meta record is flushed at once"
    );
    let summary_cut = full.len() - 30;
    let log = RunLogReader::from_bytes(&p, full[..summary_cut].to_vec())
        .read_all()
        .unwrap();
    assert_eq!(log.records.len(), recs.len());
}

#[test]
fn killed_writer_leaves_a_readable_file() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("run.mcap");
    let recs = stream(100);
    write(
        &p,
        &recs,
        RunLogOptions {
            flush_every_records: 10,
            ..RunLogOptions::default()
        },
        false,
    );
    let log = read_run_log(&p).unwrap();
    assert!(log.truncated.is_some());
    assert_identical(&recs, &log.records);
}

#[test]
fn chunks_close_every_second_of_run_time() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("run.mcap");
    // 0.01 s apart, 2 records each: 1 s of run time is ~200 records, far fewer than
    // the record bound.
    let recs = stream(500);
    let mut w = RunLogWriter::create(
        &p,
        RunLogOptions {
            flush_every_records: 1_000_000,
            flush_every_s: 1.0,
            ..RunLogOptions::default()
        },
    )
    .unwrap();
    for r in &recs {
        w.write(r).unwrap();
    }
    // Killed at 4.99 s: the first four seconds were flushed.
    std::mem::forget(w);
    let log = read_run_log(&p).unwrap();
    let last_t = log
        .records
        .iter()
        .filter_map(|r| r.time())
        .fold(0.0, f64::max);
    assert!((3.9..4.99).contains(&last_t), "{last_t}");
}

#[test]
fn foxglove_channels_use_well_known_schemas() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("run.mcap");
    write(
        &p,
        &every_kind(&mut rng, 1.0),
        RunLogOptions::default(),
        true,
    );
    let bytes = std::fs::read(&p).unwrap();
    let mut topics = std::collections::BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let schema = m
            .channel
            .schema
            .as_ref()
            .map(|s| s.name.clone())
            .unwrap_or_default();
        assert_eq!(m.channel.message_encoding, "json");
        let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
        topics.insert(m.channel.topic.clone(), (schema, v));
    }
    for (topic, schema) in [
        ("/estimate", "foxglove.PoseInFrame"),
        ("/truth", "foxglove.PoseInFrame"),
        ("/tf", "foxglove.FrameTransform"),
        ("/landmarks", "foxglove.SceneUpdate"),
        ("/true_tags", "foxglove.SceneUpdate"),
        ("/log", "foxglove.Log"),
        ("/camera/image", "foxglove.CompressedImage"),
    ] {
        assert_eq!(
            topics.get(topic).map(|t| t.0.as_str()),
            Some(schema),
            "{topic}"
        );
    }
    let tf = &topics["/tf"].1;
    assert_eq!(tf["parent_frame_id"], "map");
    assert!(tf["timestamp"]["sec"].as_u64() == Some(1));
    let ents = topics["/landmarks"].1["entities"].as_array().unwrap();
    assert_eq!(ents.len(), 4);
    for k in KINDS {
        assert!(topics.contains_key(&format!("/roomba/{k}")), "{k}");
    }
}
