//! The live view against a running threaded simulation: a real WebSocket client
//! (tungstenite, Foxglove's protocol) connects while the run goes, subscribes, and
//! decodes the pose, the scene and the coverage it is sent; the run log beside it gets
//! every record, and closing the sink closes the client's connection.

use crate::foxglove_client::{decode, FoxgloveClient, MessageData};
use foxglove::messages::{Grid, PoseInFrame, SceneUpdate};
use roomba::config::Config;
use roomba::drive::MotorCalib;
use roomba::planning::Waypoint;
use roomba::runlog::sink::Tee;
use roomba::runlog::{nanos, Record};
use roomba::runtime::live::{topics, LiveSink, OBSTACLE_CELL};
use roomba::runtime::sim_devices::sim_devices;
use roomba::runtime::threaded::{run_threaded, EStop, Shutdown, ThreadedSetup};
use roomba::runtime::{plan_start, RunOutcome};
use roomba::sim::CameraMode;
use roomba::vision::CameraModel;
use std::path::Path;
use std::time::Duration;

/// The small test room with one obstacle in the middle of the loop.
const ROOM: &str = concat!(
    include_str!("../data/small_room.toml"),
    r#"[[world.obstacles]]
center = [0.75, 0.75]
size = [0.2, 0.1]
[pipeline]
timeout = 120.0
"#
);

/// Every wait of the client: generous for a loaded machine, still bounded.
const T: Duration = Duration::from_secs(30);

/// Simulated seconds per wall second: the ~20 s loop lasts long enough to join it.
const SPEED: f64 = 2.0;

fn wp(x: f64, y: f64) -> Waypoint {
    Waypoint {
        x,
        y,
        theta: Some(0.0),
    }
}

/// Asks the run to stop when dropped, so a failing assertion does not wait it out.
struct StopOnDrop<'a>(&'a Shutdown);

impl Drop for StopOnDrop<'_> {
    fn drop(&mut self) {
        self.0
            .request(RunOutcome::Aborted("live view test done".into()));
    }
}

fn has(m: &[MessageData], sub: u32, ok: impl Fn(&MessageData) -> bool) -> bool {
    m.iter().any(|d| d.subscription_id == sub && ok(d))
}

/// A scene update carrying the room's obstacle and at least one tag.
fn full_scene(d: &MessageData) -> bool {
    let s: SceneUpdate = decode(&d.payload);
    s.entities.iter().any(|e| e.id == "obstacle/0")
        && s.entities.iter().any(|e| e.id.starts_with("tag/"))
}

#[test]
fn a_client_joining_a_running_sim_gets_pose_scene_and_coverage() {
    let _serial = crate::pipeline_threaded::ONE_AT_A_TIME
        .lock()
        .unwrap_or_else(|p| p.into_inner());
    let mut cfg = Config::parse(ROOM, Path::new("room.toml")).unwrap();
    cfg.sim.camera = CameraMode::Fast;
    let cam = CameraModel::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("calib/camera.toml"))
        .unwrap();
    let plan = vec![
        wp(0.45, 0.45),
        wp(1.05, 0.45),
        wp(1.05, 1.05),
        wp(0.45, 1.05),
        wp(0.45, 0.6),
    ];
    let start = plan_start(&plan);
    let setup = ThreadedSetup {
        config: &cfg,
        camera: cam.clone(),
        calib: MotorCalib::default(),
        plan,
        start,
        t0: 0.0,
        faults: Default::default(),
        resume: None,
        stop_after: None,
    };
    let devices = sim_devices(&cfg, &cam, start, SPEED).unwrap();
    let live = LiveSink::start("127.0.0.1:0".parse().unwrap(), &cfg).unwrap();
    let (port, watch) = (live.port(), live.watch());
    let shutdown = Shutdown::default();
    let estop = EStop::default();

    std::thread::scope(|s| {
        let runner = s.spawn(|| {
            let mut sink = Tee::new(Vec::<Record>::new(), live);
            let run = run_threaded(&setup, devices, &shutdown, &estop, &mut sink, &mut |_| {});
            let (records, live) = sink.into_parts();
            live.close();
            (run, records)
        });
        let stop = StopOnDrop(&shutdown);

        let mut client = FoxgloveClient::connect(port, &topics::ALL, T);
        assert_eq!(client.server_info["name"], "roomba");
        for (topic, schema) in [
            (topics::POSE, "foxglove.PoseInFrame"),
            (topics::TF, "foxglove.FrameTransform"),
            (topics::POSE_ELLIPSE, "foxglove.SceneUpdate"),
            (topics::SCENE, "foxglove.SceneUpdate"),
            (topics::CAMERA, "foxglove.CompressedImage"),
            (topics::COVERAGE, "foxglove.Grid"),
            (topics::LOG, "foxglove.Log"),
        ] {
            let ch = &client.channels[topic];
            assert_eq!(
                (ch.schema_name.as_str(), ch.encoding.as_str()),
                (schema, "protobuf")
            );
        }
        client.subscribe(&[(1, topics::POSE), (2, topics::SCENE), (3, topics::COVERAGE)]);
        assert!(
            watch.wait_for_subscriptions(3, T),
            "the server saw {} subscriptions",
            watch.subscriptions()
        );
        // The scene went out before this client joined; it is sent again on subscribe.
        let got = client.collect_until(T, |m| {
            has(m, 1, |_| true) && has(m, 2, full_scene) && has(m, 3, |_| true)
        });
        assert!(
            !runner.is_finished(),
            "the run ended before the client had its data"
        );
        drop(stop);

        let pose_msg = got.iter().find(|d| d.subscription_id == 1).unwrap();
        let pose: PoseInFrame = decode(&pose_msg.payload);
        assert_eq!(pose.frame_id, "map");
        let ts = pose.timestamp.unwrap();
        assert_eq!(ts.total_nanos(), pose_msg.log_time);
        let p = pose.pose.unwrap().position.unwrap();
        assert!(p.x.is_finite() && p.y.is_finite(), "{p:?}");
        let (w, h) = (cfg.world.width, cfg.world.height);
        assert!(
            (0.0..=w).contains(&p.x) && (0.0..=h).contains(&p.y),
            "{p:?} outside the room"
        );

        let scene: SceneUpdate = decode(
            &got.iter()
                .find(|d| d.subscription_id == 2 && full_scene(d))
                .unwrap()
                .payload,
        );
        let obstacle = scene
            .entities
            .iter()
            .find(|e| e.id == "obstacle/0")
            .unwrap();
        let size = obstacle.cubes[0].size.unwrap();
        assert_eq!((size.x, size.y), (0.2, 0.1));
        let pos = obstacle.cubes[0].pose.unwrap().position.unwrap();
        assert_eq!((pos.x, pos.y), (0.75, 0.75));
        let tags = scene
            .entities
            .iter()
            .filter(|e| e.id.starts_with("tag/"))
            .count();
        assert_eq!(tags, cfg.world.tags.len());
        assert_eq!(
            scene
                .entities
                .iter()
                .filter(|e| e.id.starts_with("wall/"))
                .count(),
            4
        );

        let grid: Grid = decode(&got.iter().find(|d| d.subscription_id == 3).unwrap().payload);
        assert_eq!(grid.fields[0].name, "visits");
        let cols = grid.column_count as usize;
        assert!(cols > 0 && grid.data.len() % cols == 0);
        assert!(
            grid.data.contains(&OBSTACLE_CELL),
            "no obstacle cell in the grid"
        );

        // Closing the sink (the runner does when the run ends) closes the connection.
        assert!(
            client.wait_closed(T),
            "the server did not close the connection"
        );
        let (run, records) = runner.join().unwrap();
        let run = run.unwrap();
        assert!(
            matches!(run.outcome, RunOutcome::Aborted(_) | RunOutcome::Done),
            "{:?}",
            run.outcome
        );
        // The same records reached the run log: the pose sent is one of its estimates.
        assert!(records
            .iter()
            .any(|r| matches!(r, Record::Estimate { t, .. } if nanos(*t) == pose_msg.log_time)));
    });
}
