//! The touch-up after the plan, end to end in lock-step (fast camera): a first pass
//! that leaves gaps is brought to the whole reachable floor from the robot's own
//! estimate, and a run that missed nothing drives nothing more.

use crate::pipeline_lockstep::calibrate_and_run;
use roomba::config::Config;
use roomba::geometry::Pose2;
use roomba::metrics::summary::TOUCH_UP_EVENT;
use roomba::runlog::Record;
use roomba::runtime::RunOutcome;
use roomba::sim::CameraMode;
use roomba::vision::CameraModel;
use std::path::Path;

fn default_world() -> (Config, CameraModel) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut cfg = Config::load(&root.join("config.toml")).unwrap();
    cfg.sim.camera = CameraMode::Fast;
    (
        cfg,
        CameraModel::load(&root.join("calib/camera.toml")).unwrap(),
    )
}

fn touch_up_events(records: &[Record]) -> Vec<String> {
    records
        .iter()
        .filter_map(|r| match r {
            Record::Event { text, .. } if text.starts_with(TOUCH_UP_EVENT) => Some(text.clone()),
            _ => None,
        })
        .collect()
}

#[test]
fn a_first_pass_with_gaps_is_touched_up_to_the_reachable_floor() {
    // Rows 19 cm apart for a 16 cm wide footprint: every pair leaves a 3 cm strip.
    let (mut cfg, camera) = default_world();
    cfg.planner.row_spacing = Some(0.19);
    let (run, s, _) = calibrate_and_run(&cfg, camera, Pose2::new(0.6, 1.25, 0.0));
    eprintln!("{}", s.table());
    assert_eq!(run.outcome, RunOutcome::Done, "{:?}", s.outcome);
    assert_eq!(s.collisions, 0);
    let u = s.touch_up.expect("a touch-up round");
    assert!(u.rounds >= 1, "{u:?}");
    assert!(u.coverage_reachable_before < 0.98, "{u:?}");
    // What the touch-up cannot reach is what the estimate's own 1-2 cm error hides
    // (it says 99.7 % swept): 99.41 % truly at 7c48162, 99.49 % without its larger
    // odometry noise; 99.5 % before the lateral scale and the cross-track integral.
    assert!(u.coverage_reachable_after >= 0.99, "{u:?}");
    assert_eq!(u.coverage_reachable_after, s.coverage_reachable);
    // The estimate's own view agrees that it was missed and then swept.
    assert!(u.estimated_reachable_before < 0.98 && u.estimated_reachable_after > 0.995);
    assert!(u.path_length_m > 1.0 && u.duration_s > 0.0, "{u:?}");
    // Every touch-up waypoint was reached, and the counts include them.
    assert!(s.plan_complete && s.waypoints_total > run_plan_len(&cfg));
    let events = touch_up_events(&run.records);
    assert!(events[0].starts_with("touch-up 1: "), "{events:?}");
}

fn run_plan_len(cfg: &Config) -> usize {
    roomba::planning::plan(&cfg.world, &cfg.robot, &cfg.planner)
        .unwrap()
        .waypoints
        .len()
}

#[test]
fn a_run_that_missed_nothing_touches_up_nothing() {
    let (cfg, camera) = default_world();
    let (run, s, _) = calibrate_and_run(&cfg, camera, Pose2::new(0.6, 1.25, 0.0));
    assert_eq!(run.outcome, RunOutcome::Done, "{:?}", s.outcome);
    assert_eq!(s.touch_up, None, "{:?}", s.touch_up);
    assert_eq!(s.waypoints_total, run_plan_len(&cfg));
    let events = touch_up_events(&run.records);
    assert_eq!(events.len(), 1, "{events:?}");
    assert!(events[0].contains("nothing missed"), "{events:?}");
    // Turned off, there is no round at all.
    let (mut off, camera) = default_world();
    off.planner.touch_up = false;
    off.planner.row_spacing = Some(0.19);
    let (run, s, _) = calibrate_and_run(&off, camera, Pose2::new(0.6, 1.25, 0.0));
    assert!(touch_up_events(&run.records).is_empty() && s.touch_up.is_none());
    assert!(s.coverage_reachable < 0.99, "{}", s.coverage_reachable);
}
