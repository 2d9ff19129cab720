//! The simulated camera: a rendered frame of a tag at a known pose is found by the real
//! detector and its pose recovered within 1 cm / 1 deg at 1 m; tags behind the camera,
//! facing away or occluded are not drawn; frames keep their capture time and arrive
//! after the configured delay; fast mode synthesises the same tags with honest noise.

use roomba::config::Config;
use roomba::geometry::{wrap_angle, Pose2};
use roomba::sim::camera::{Renderer, Scene, Synthesizer};
use roomba::sim::Simulator;
use roomba::vision::stage::{Observation, VisionStage};
use roomba::vision::tag::gray_mat_from_pixels;
use roomba::vision::{CameraModel, TagFamily};
use std::path::Path;

/// The bound on the recovered tag position at 1 m, m.
const POS_TOL: f64 = 0.01;
/// The bound on the recovered tag yaw at 1 m, rad.
const YAW_TOL: f64 = 1.0 * std::f64::consts::PI / 180.0;

/// The simulator's timing made exact (the stamp is the mid-exposure time and every
/// frame takes the configured delay); the unit tests of `sim::timing` cover the jitter.
/// The true camera is the calibrated one.
const EXACT_CAMERA: &str = "intrinsics_error = [0.0, 0.0, 0.0, 0.0]\n\
    distortion_error = [0.0, 0.0, 0.0, 0.0, 0.0]\nmount_error = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]\n";
const EXACT_TIMING: &str = "stamp_offset = 0.0\nstamp_jitter = 0.0\ndelay_jitter = 0.0\n";

fn config(extra: &str) -> Config {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("config.toml");
    let text = std::fs::read_to_string(&path).unwrap();
    Config::parse(&format!("{text}\n{extra}"), &path).unwrap()
}

fn camera() -> CameraModel {
    CameraModel::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("calib/camera.toml")).unwrap()
}

fn renderer(cfg: &Config) -> Renderer {
    let scene = Scene::new(&cfg.world, cfg.sim.wall_height, cfg.sim.obstacle_height);
    Renderer::new(
        &camera(),
        &scene,
        TagFamily::Tag36h11,
        cfg.sim.blur,
        cfg.sim.pixel_noise,
        cfg.sim.seed,
    )
    .unwrap()
}

/// The real vision stage (detector, undistortion, IPPE, checks) of the default config.
fn stage() -> VisionStage {
    config("").vision_stage(&camera()).unwrap()
}

fn observe(px: &[u8]) -> Vec<Observation> {
    let img = gray_mat_from_pixels(640, 480, px).unwrap();
    stage().observe(&img).unwrap()
}

fn detect(px: &[u8]) -> Vec<u32> {
    observe(px).iter().map(|o| o.detection.id).collect()
}

/// The robot at `robot` looks at tag `id`; the real detector finds it and the vision
/// stage's pose gives the tag's floor pose in base_link within the bounds.
fn check_recovered(cfg: &Config, r: &mut Renderer, robot: Pose2, id: u32, yaw_tol: f64) -> f64 {
    let px = r.render(&robot).unwrap();
    let obs = observe(&px);
    let o = obs
        .iter()
        .find(|o| o.detection.id == id)
        .unwrap_or_else(|| panic!("tag {id} detected from {robot:?}"));
    let tag = cfg.world.tag(id).unwrap();
    let got = o.outcome.as_ref().expect("accepted").rel;
    let want = robot.between(&tag.pose);
    let pos_err = (got.translation() - want.translation()).norm();
    let yaw_err = wrap_angle(got.yaw - want.yaw).abs();
    assert!(
        pos_err < POS_TOL,
        "tag {id} from {robot:?}: position error {pos_err:.4} m ({got:?} vs {want:?})"
    );
    assert!(
        yaw_err < yaw_tol,
        "tag {id} from {robot:?}: yaw error {:.3} deg",
        yaw_err.to_degrees()
    );
    want.translation().norm()
}

/// The camera 1 m from tag 11 (on the left wall at (0, 0.6), facing +x), 40 degrees
/// off its normal and looking at it; the base is 0.09 m behind the camera.
fn oblique_pose() -> Pose2 {
    let a = 40f64.to_radians();
    let yaw = (-a.sin()).atan2(-a.cos());
    let cam = nalgebra::Vector2::new(a.cos(), 0.6 + a.sin());
    let base = cam - 0.09 * nalgebra::Vector2::new(yaw.cos(), yaw.sin());
    Pose2::new(base.x, base.y, yaw)
}

#[test]
fn rendered_tag_detected_and_pose_recovered_at_one_metre() {
    let cfg = config("");
    let mut r = renderer(&cfg);
    // Head-on at 1 m the detector finds it (whether IPPE can tell the tilt apart is
    // the vision stage's judgement: it flags such views ambiguous).
    let px = r
        .render(&Pose2::new(1.09, 0.6, std::f64::consts::PI))
        .unwrap();
    assert!(detect(&px).contains(&11));
    // Seen 40 degrees off its normal from 1 m, facing it: the camera at
    // (cos 40, 0.6 + sin 40), the base 0.09 m behind it.
    let d = check_recovered(&cfg, &mut r, oblique_pose(), 11, YAW_TOL);
    assert!((d - 1.09).abs() < 1e-6, "{d}");
    // Off-axis in the image and at an angle, about 1 m.
    check_recovered(&cfg, &mut r, Pose2::new(0.8, 0.3, 2.6), 11, YAW_TOL);
    check_recovered(&cfg, &mut r, Pose2::new(0.8, 0.3, 2.6), 10, YAW_TOL);
}

#[test]
fn hidden_tags_are_not_drawn() {
    let cfg = config("");
    let mut r = renderer(&cfg);
    // Facing +x from near the left wall: tag 10 is behind the camera.
    let px = r.render(&Pose2::new(0.5, 1.25, 0.0)).unwrap();
    let ids = detect(&px);
    assert!(
        !ids.contains(&10) && !ids.contains(&9) && !ids.contains(&11),
        "{ids:?}"
    );
    // The obstacle (1.05..1.45) hides tag 4 on the right wall; its own face tag 14 shows.
    assert!(ids.contains(&14), "{ids:?}");
    assert!(!ids.contains(&4), "occluded by the obstacle: {ids:?}");
    // Looking at the obstacle's -x face from behind the obstacle is impossible; looking
    // at the back of tag 14 (from +x, facing -x) sees tag 12's face instead.
    let px = r
        .render(&Pose2::new(2.1, 1.25, std::f64::consts::PI))
        .unwrap();
    let ids = detect(&px);
    assert!(ids.contains(&12) && !ids.contains(&14), "{ids:?}");
    // The geometry rule agrees with the renderer.
    let scene = Scene::new(&cfg.world, cfg.sim.wall_height, cfg.sim.obstacle_height);
    let cam = camera();
    let vis: Vec<u32> = scene
        .visible_tags(&cam.camera_in_map(&Pose2::new(0.5, 1.25, 0.0)), |_, t| {
            roomba::vision::tag_corners(t.size)
        })
        .iter()
        .map(|v| cfg.world.tags[v.index].id)
        .collect();
    assert!(
        vis.contains(&14) && !vis.contains(&4) && !vis.contains(&10),
        "{vis:?}"
    );
}

#[test]
fn frames_keep_capture_time_and_arrive_after_the_delay() {
    let cfg = config(&format!("[sim]\nfps = 10\ndelay = 0.9\n{EXACT_TIMING}"));
    let mut sim = cfg.simulator().unwrap();
    sim.attach_camera(&camera()).unwrap();
    sim.advance_to(0.85).unwrap();
    assert!(sim.take_frames().is_empty(), "nothing before the delay");
    sim.advance_to(1.2).unwrap();
    let f = sim.take_frames();
    assert!(!f.is_empty());
    for fr in &f {
        assert!(fr.stamp + 0.9 <= sim.now() + 1e-9);
        assert_eq!(fr.value.data.len(), 640 * 480);
    }
    // Captures at 10 Hz from t = 0: 0.0, 0.1, 0.2 and 0.3 are delivered by 1.2.
    let stamps: Vec<f64> = f.iter().map(|s| s.stamp).collect();
    assert_eq!(stamps.len(), 4, "{stamps:?}");
    for w in stamps.windows(2) {
        assert!((w[1] - w[0] - 0.1).abs() < 1e-9);
    }
    assert_eq!(f[0].value.seq, 0);
}

#[test]
fn same_seed_same_frames() {
    let cfg = config("");
    let pose = Pose2::new(1.2, 0.6, 1.0);
    let a = renderer(&cfg).render(&pose).unwrap();
    let b = renderer(&cfg).render(&pose).unwrap();
    assert!(a == b);
    let c = renderer(&config("[sim]\nseed = 5\n"))
        .render(&pose)
        .unwrap();
    assert!(a != c);
}

#[test]
fn fast_mode_matches_rendered_detection_and_its_covariance_is_honest() {
    // The vision covariance model set to the injected noise and nothing else, so the
    // NEES checks the first-order propagation itself.
    let cfg = config(
        "[sim]\ncamera = \"fast\"\ncorner_noise = 0.5\n\
         [vision]\npixel_noise = 0.5\nview_angle_gain = 0.0\ncov_scale = 1.0\n\
         min_sigma_xy = 0.0\nmin_sigma_yaw = 0.0\n",
    );
    let scene = Scene::new(&cfg.world, cfg.sim.wall_height, cfg.sim.obstacle_height);
    let cam = camera();
    let mut synth = Synthesizer::new(&cam, &scene, cfg.sim.corner_noise, 3, &cfg.vision).unwrap();
    let mut r = renderer(&config(""));
    let poses = [
        Pose2::new(0.5, 1.25, 0.0),
        Pose2::new(1.09, 0.6, std::f64::consts::PI),
        Pose2::new(2.0, 0.4, -1.2),
        Pose2::new(1.8, 2.0, 0.7),
    ];
    for pose in poses {
        let fast: std::collections::BTreeSet<u32> = synth
            .corners(&pose)
            .iter()
            .map(|(i, _)| cfg.world.tags[*i].id)
            .collect();
        let rendered: std::collections::BTreeSet<u32> =
            detect(&r.render(&pose).unwrap()).into_iter().collect();
        assert!(
            fast.is_subset(&rendered),
            "fast mode never sees what the detector cannot: {fast:?} vs {rendered:?} from {pose:?}"
        );
    }
    // Normalised errors: the covariance propagated from the corner noise explains the
    // errors (mean NEES of 3 dof near 3).
    let pose = oblique_pose();
    let want = pose.between(&cfg.world.tag(11).unwrap().pose);
    let mut nees = 0.0;
    let n = 300;
    for _ in 0..n {
        let m = synth.detect(&pose).unwrap();
        let m = m.iter().find(|m| m.id == 11).unwrap();
        let e = nalgebra::Vector3::new(
            m.rel.x - want.x,
            m.rel.y - want.y,
            wrap_angle(m.rel.yaw - want.yaw),
        );
        nees += (e.transpose() * m.cov.try_inverse().unwrap() * e)[0];
    }
    let mean = nees / f64::from(n);
    assert!(mean > 2.0 && mean < 4.5, "mean NEES {mean}");
}

#[test]
fn fast_mode_simulator_delivers_delayed_detections() {
    let cfg = config(&format!(
        "[sim]\ncamera = \"fast\"\nstart_pose = [0.8, 0.3, 2.6]\n{EXACT_TIMING}"
    ));
    let mut sim = cfg.simulator().unwrap();
    sim.attach_camera(&camera()).unwrap();
    sim.advance_to(1.0).unwrap();
    let d = sim.take_detections();
    assert_eq!(d.len(), 2, "captures at 0.0 and 0.1 delivered by t = 1.0");
    assert!(d[0].value.tags.iter().any(|m| m.id == 11));
    assert!(sim.take_frames().is_empty());
}

/// The true pose at time `t` (the physics step at or before it).
fn truth_at(sim: &Simulator, t: f64) -> Pose2 {
    let s = sim.truth();
    let i = s.partition_point(|x| x.time <= t + 1e-9);
    s[i.saturating_sub(1)].pose
}

#[test]
fn lockstep_frames_measure_the_pose_at_their_capture_time() {
    // The exact camera too: this checks the timing, not the calibration's errors.
    let cfg = config(&format!(
        "[sim]\nstart_pose = [0.8, 0.3, 2.6]\n{EXACT_TIMING}{EXACT_CAMERA}"
    ));
    let mut sim = cfg.simulator().unwrap();
    sim.attach_camera(&camera()).unwrap();
    let mut stage = cfg.vision_stage(&camera()).unwrap();
    // Turn slowly on the spot: the view changes between capture and delivery.
    sim.set_wheel_pwm(roomba::msg::WheelPwm([-60, 60, -60, 60]));
    let mut checked = 0;
    while sim.now() < 2.5 {
        sim.advance(0.05).unwrap();
        for f in sim.take_frames() {
            assert!(
                sim.now() - f.stamp >= cfg.sim.delay - 1e-9,
                "delivered late enough"
            );
            let d = stage
                .process(f.stamp, f.value.seq, &f.value.to_mat().unwrap())
                .unwrap();
            let at = truth_at(&sim, d.stamp);
            for m in &d.value.tags {
                let want = at.between(&sim.world().tag(m.id).unwrap().pose);
                let err = (m.rel.translation() - want.translation()).norm();
                assert!(
                    err < 0.03,
                    "tag {} at capture {:.3}: {err:.3} m",
                    m.id,
                    d.stamp
                );
                checked += 1;
            }
        }
    }
    assert!(checked >= 10, "{checked} measurements checked");
}

#[test]
fn fast_mode_same_seed_same_detections() {
    let run = |seed: u64| {
        let cfg = config(&format!(
            "[sim]\ncamera = \"fast\"\nseed = {seed}\nstart_pose = [0.8, 0.3, 2.6]\n"
        ));
        let mut sim = cfg.simulator().unwrap();
        sim.attach_camera(&camera()).unwrap();
        sim.set_wheel_pwm(roomba::msg::WheelPwm([-70, 80, -70, 80]));
        sim.advance_to(3.0).unwrap();
        let d = sim.take_detections();
        format!("{d:?}")
    };
    let a = run(11);
    assert!(a.contains("TagMeasurement"));
    assert_eq!(a, run(11));
    assert_ne!(a, run(12));
}

#[test]
fn dropped_frames_leave_sequence_gaps() {
    let cfg = config("[sim]\ncamera = \"fast\"\n[sim.faults]\ndrop_frames = 0.3\n");
    let mut sim = cfg.simulator().unwrap();
    sim.attach_camera(&camera()).unwrap();
    let mut d = Vec::new();
    for k in 1..=21 {
        sim.advance_to(f64::from(k) - 0.1).unwrap();
        d.extend(sim.take_detections());
    }
    assert_eq!(sim.camera().unwrap().overflowed(), 0);
    let dropped = sim.camera().unwrap().dropped();
    // Captures 0..=200 are due by 20.9 s; 201..=209 are still in flight, dropped or not.
    let missing = 201 - d.len() as u64;
    assert!(
        missing <= dropped && dropped <= missing + 9,
        "every capture delivered or dropped: {missing} missing, {dropped} dropped"
    );
    assert!(dropped > 30 && dropped < 100, "{dropped} of 201");
    let seqs: Vec<u64> = d.iter().map(|x| x.value.frame_seq).collect();
    assert!(seqs.windows(2).all(|w| w[1] > w[0]));
    assert!(
        seqs.windows(2).any(|w| w[1] > w[0] + 1),
        "gaps show the drops"
    );
}
