//! Under load: with both cores kept busy by a load generator, a threaded rendered run
//! still completes, drops camera frames oldest-first (the detector only ever sees newer
//! frames), and reports its control-period p99 and drop counts within the configured
//! bounds (`[pipeline] max_period_p99`, `max_frame_drop_fraction`).

use roomba::config::Config;
use roomba::drive::MotorCalib;
use roomba::planning::Waypoint;
use roomba::runlog::Record;
use roomba::runtime::sim_devices::sim_devices;
use roomba::runtime::threaded::{run_threaded, EStop, Shutdown, StageFaults, ThreadedSetup};
use roomba::runtime::{plan_start, RunOutcome};
use roomba::vision::CameraModel;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

const ROOM: &str = concat!(
    include_str!("../data/small_room.toml"),
    r#"[sim]
camera = "render"
fps = 30.0
# Full-resolution detection: slower than the camera once the cores are busy, so the
# frame queue must drop.
[vision]
quad_decimate = 1.0
[pipeline]
timeout = 120.0
# The bounds this test holds the run to: 3 periods (the default is 2), because here
# the simulator's physics and renderer compete for the same two busy cores.
max_period_p99 = 0.15
max_frame_drop_fraction = 0.85
"#
);

/// Busy threads, one per core, until dropped.
struct Load {
    stop: Arc<AtomicBool>,
    threads: Vec<std::thread::JoinHandle<u64>>,
}

impl Load {
    fn start(n: usize) -> Load {
        let stop = Arc::new(AtomicBool::new(false));
        let threads = (0..n)
            .map(|_| {
                let stop = stop.clone();
                std::thread::spawn(move || {
                    let mut x = 0u64;
                    while !stop.load(Ordering::Relaxed) {
                        x = std::hint::black_box(
                            x.wrapping_mul(6364136223846793005).wrapping_add(1),
                        );
                    }
                    x
                })
            })
            .collect();
        Load { stop, threads }
    }
}

impl Drop for Load {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

#[test]
fn under_load_frames_drop_oldest_first_and_the_loops_stay_within_bounds() {
    let cfg = Config::parse(ROOM, Path::new("room.toml")).unwrap();
    let cam = CameraModel::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("calib/camera.toml"))
        .unwrap();
    let wp = |x: f64, y: f64| Waypoint {
        x,
        y,
        theta: Some(0.0),
    };
    let plan = vec![
        wp(0.45, 0.45),
        wp(1.05, 0.45),
        wp(1.05, 1.05),
        wp(0.45, 1.05),
    ];
    let start = plan_start(&plan);
    let setup = ThreadedSetup {
        config: &cfg,
        camera: cam.clone(),
        calib: MotorCalib::default(),
        plan,
        start,
        t0: 0.0,
        faults: StageFaults::default(),
        resume: None,
        stop_after: None,
    };
    let cores = std::thread::available_parallelism().map_or(2, |n| n.get());
    let load = Load::start(cores);
    let devices = sim_devices(&cfg, &cam, start, 1.0).unwrap();
    let mut records: Vec<Record> = Vec::new();
    let run = run_threaded(
        &setup,
        devices,
        &Shutdown::default(),
        &EStop::default(),
        &mut records,
        &mut |_| {},
    )
    .unwrap();
    drop(load);
    let st = &run.stats;
    eprintln!("{}\n{:?}", st.lines().join("\n"), st.counters);
    assert_eq!(run.outcome, RunOutcome::Done);
    // Reported: a period p99 for each control loop and a count for each queue.
    for name in ["ekf", "follower", "driver"] {
        let l = st.loops.iter().find(|l| l.name == name).unwrap();
        assert!(l.iterations > 100 && l.period_p99_ms.is_finite(), "{l:?}");
    }
    for q in ["frames", "detections", "estimates"] {
        assert!(st.drops.contains_key(q), "{q} drops not reported");
    }
    assert!(st.bounds_ok, "{:?}", st.violations);
    // What the filter learnt of the camera and the base is in the statistics and in
    // the run log's stats record (the summary table prints it from there).
    let (k, sk) = st.learnt.range_scale.expect("the range scale");
    assert!(k.is_finite() && sk > 0.0 && sk < 0.01, "{k} {sk}");
    assert!(st.learnt.twist_bias.is_some());
    assert!(st.learnt.line().is_some_and(|l| l.contains("camera range")));
    let logged = records.iter().any(|r| {
        matches!(r, Record::Stats { json, .. } if json.contains("\"learnt\"") && json.contains("range_scale"))
    });
    assert!(logged, "the stats record carries what was learnt");
    let dropped = st.drops["frames"];
    assert!(
        dropped > 0,
        "the load dropped no frames: the policy is untested"
    );
    // Oldest-first: the detections reaching the EKF come from ever newer frames.
    let seqs: Vec<u64> = records
        .iter()
        .filter_map(|r| match r {
            Record::Detections { frame_seq, .. } => Some(*frame_seq),
            _ => None,
        })
        .collect();
    assert!(seqs.len() > 50);
    assert!(
        seqs.windows(2).all(|w| w[1] > w[0]),
        "a stale frame was detected after a newer one"
    );
}
