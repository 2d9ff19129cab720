//! Estimator-level faults (issue 8, items 8-11), through the public APIs of vision,
//! estimation, control and drive:
//!
//! - outlier tags: a detection 1 m off is gated by the EKF; a tag decoded with too many
//!   bit errors (hamming) or too little contrast (decision margin) is dropped by the
//!   detector's judge; in each case the state does not move (bit for bit), while the
//!   same tag without the fault is used (the control);
//! - numerical safety: random sequences of controls, advances and measurements with NaN,
//!   infinite, negative and zero values through Estimator -> Follower -> MotorModel: the
//!   state stays finite, P symmetric positive definite, the commands finite and bounded,
//!   and a non-finite estimate gives a zero command;
//! - consistency's negative control with a bias: a filter whose odometry reads 25 %
//!   fast (a wrong motor calibration) fails the NIS test that the unbiased one passes;
//! - late data: one measurement late inside the window is replayed to the on-time
//!   state; one beyond it is rejected, counted, and leaves the state alone; two frames of
//!   one stream delivered out of order give the in-order state.

use crate::estimation_support;

use estimation_support::{drive, simulate, wall_tags, Delivery, Run};
use nalgebra::{DMatrix, Isometry3, Matrix3, Translation3, UnitQuaternion};
use opencv::core::Mat;
use opencv::prelude::*;
use proptest::prelude::*;
use roomba::config::Config;
use roomba::control::Follower;
use roomba::drive::{MotorCalib, MotorModel, RawDrive};
use roomba::estimation::{EkfParams, Estimator, RejectReason, UpdateOutcome};
use roomba::geometry::Pose2;
use roomba::msg::{PoseEstimate, TagDetections, TagMeasurement, Twist};
use roomba::planning::Waypoint;
use roomba::settings::Section;
use roomba::time::{Stamped, Time};
use roomba::vision::{
    CameraModel, RawVision, Renderer, SceneTag, TagBitmap, TagFamily, TagSizes, VisionStage,
};
use roomba::world::World;
use std::path::Path;

/// The firmware's PWM range: no command may leave it.
const PWM_LIMIT: i16 = 255;

fn repo(p: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

fn empty_world() -> World {
    World {
        width: 3.0,
        height: 3.0,
        obstacles: vec![],
        tags: vec![],
    }
}

/// The filter's complete state, for bit-for-bit comparison.
fn snapshot(e: &Estimator) -> (Vec<u64>, Vec<u64>) {
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    (bits(e.ekf().mean()), bits(e.ekf().covariance().as_slice()))
}

/// A tag measurement with 2 cm / 3 deg noise.
fn meas(id: u32, rel: Pose2) -> TagMeasurement {
    TagMeasurement {
        id,
        rel,
        cov: Matrix3::from_diagonal(&nalgebra::Vector3::new(4e-4, 4e-4, 2.7e-3)),
        lens: nalgebra::Vector3::zeros(),
    }
}

#[test]
fn a_tag_one_metre_off_is_gated_and_the_state_does_not_move() {
    let start = Pose2::new(1.0, 1.0, 0.0);
    let mut e = Estimator::new(&EkfParams::default(), &empty_world(), 0.0, start).unwrap();
    let tag = Pose2::new(2.0, 1.2, std::f64::consts::PI);
    let rel = start.between(&tag);
    let d = |t: Time, m: TagMeasurement| {
        Stamped::new(
            t,
            TagDetections {
                frame_seq: 0,
                tags: vec![m],
            },
        )
    };
    e.advance_to(0.1).unwrap();
    assert_eq!(
        e.add_detections(&d(0.1, meas(7, rel))).unwrap(),
        vec![UpdateOutcome::Initialized]
    );
    e.advance_to(0.2).unwrap();
    assert!(matches!(
        e.add_detections(&d(0.2, meas(7, rel))).unwrap()[0],
        UpdateOutcome::Applied { .. }
    ));
    for (late, off) in [
        (0.0, Pose2::new(1.0, 0.0, 0.0)),
        (0.0, Pose2::new(0.0, -1.0, 0.0)),
        (0.3, Pose2::new(-0.7, 0.7, 0.0)),
    ] {
        e.advance_to(0.5).unwrap();
        let before = snapshot(&e);
        let counters = *e.counters();
        let bad = Pose2::new(rel.x + off.x, rel.y + off.y, rel.yaw);
        let out = e.add_detections(&d(0.5 - late, meas(7, bad))).unwrap();
        assert!(
            matches!(out[0], UpdateOutcome::Gated { d2 } if d2 > 100.0),
            "{out:?}"
        );
        assert_eq!(snapshot(&e), before, "state moved (late {late})");
        assert_eq!(e.counters().gated, counters.gated + 1);
    }
}

/// A stage with the shipped camera and `[vision]` plus `raw` changes.
fn stage(raw: RawVision) -> VisionStage {
    let cam = CameraModel::load(&repo("calib/camera.toml")).unwrap();
    VisionStage::new(&raw.validate().unwrap(), &cam, TagSizes::uniform(0.162)).unwrap()
}

/// Tag 42 seen 0.8 m ahead, face on, drawn from `bitmap`.
fn frame(bitmap: &TagBitmap, background: u8) -> Mat {
    let cam = CameraModel::load(&repo("calib/camera.toml")).unwrap();
    let t = Isometry3::from_parts(
        Translation3::new(0.02, -0.01, 0.8),
        UnitQuaternion::identity(),
    );
    Renderer::new(&cam)
        .unwrap()
        .render(
            background,
            &[SceneTag {
                bitmap,
                size: 0.162,
                camera_from_tag: t,
            }],
        )
        .unwrap()
}

/// The tag with `cells` of its data bits inverted (cells of the 10x10 bitmap).
fn flipped(cells: &[(usize, usize)]) -> TagBitmap {
    let bm = TagBitmap::new(TagFamily::Tag36h11, 42).unwrap();
    let mut image = bm.image.try_clone().unwrap();
    let cols = image.cols() as usize;
    let px = image.data_bytes_mut().unwrap();
    for &(r, c) in cells {
        px[r * cols + c] = 255 - px[r * cols + c];
    }
    TagBitmap {
        info: bm.info,
        image,
    }
}

/// The tag drawn in grey levels `lo`..`hi` instead of black and white.
fn faint(lo: f64, hi: f64) -> TagBitmap {
    let bm = TagBitmap::new(TagFamily::Tag36h11, 42).unwrap();
    let mut image = Mat::default();
    bm.image
        .convert_to(&mut image, -1, (hi - lo) / 255.0, lo)
        .unwrap();
    TagBitmap {
        info: bm.info,
        image,
    }
}

/// Feed one frame through the stage into a fresh SLAM estimator: (measurements made,
/// whether the state changed bit for bit).
fn through_estimator(s: &mut VisionStage, img: &Mat) -> (usize, bool) {
    let mut e = Estimator::new(
        &EkfParams::default(),
        &empty_world(),
        0.0,
        Pose2::new(1.0, 1.0, 0.0),
    )
    .unwrap();
    e.advance_to(0.1).unwrap();
    let before = snapshot(&e);
    let det = s.process(0.1, 1, img).unwrap();
    let n = det.value.tags.len();
    e.add_detections(&det).unwrap();
    (n, snapshot(&e) != before)
}

#[test]
fn tags_with_high_hamming_or_low_margin_are_rejected_and_the_state_does_not_move() {
    let mut strict = stage(RawVision::default());
    // The control: the clean tag is measured and initialises a landmark.
    let clean = TagBitmap::new(TagFamily::Tag36h11, 42).unwrap();
    assert_eq!(
        through_estimator(&mut strict, &frame(&clean, 128)),
        (1, true)
    );
    // Two data bits wrong: beyond `max_hamming = 1`, dropped; accepted (as 42, two bits
    // corrected) by a stage that tolerates two, so it is the hamming judge that rejects.
    let two_bits = flipped(&[(3, 3), (6, 5)]);
    let img = frame(&two_bits, 128);
    assert_eq!(through_estimator(&mut strict, &img), (0, false));
    let mut lenient = stage(RawVision {
        max_hamming: 2,
        ..RawVision::default()
    });
    let seen = lenient.observe(&img).unwrap();
    assert_eq!(seen.len(), 1);
    assert_eq!((seen[0].detection.id, seen[0].detection.hamming), (42, 2));
    // A faint tag: below `min_decision_margin`, dropped; seen by a stage that accepts
    // any margin, so it is the margin judge that rejects.
    let faint_tag = faint(120.0, 135.0);
    let img = frame(&faint_tag, 125);
    assert_eq!(through_estimator(&mut strict, &img), (0, false));
    let mut any_margin = stage(RawVision {
        min_decision_margin: 0.0,
        ..RawVision::default()
    });
    let seen = any_margin.observe(&img).unwrap();
    assert_eq!(seen.len(), 1, "the faint tag is detectable");
    let margin = f64::from(seen[0].detection.decision_margin);
    assert!(
        margin < RawVision::default().min_decision_margin,
        "margin {margin}"
    );
}

/// One step of the random sequence.
#[derive(Debug, Clone)]
enum Op {
    Control(Twist),
    Advance(f64),
    Measure {
        stamp_back: f64,
        id: u32,
        rel: [f64; 3],
        var: f64,
    },
}

/// Values that break naive arithmetic.
fn nasty() -> impl Strategy<Value = f64> {
    prop_oneof![
        4 => -2.0..2.0f64,
        1 => Just(f64::NAN),
        1 => Just(f64::INFINITY),
        1 => Just(f64::NEG_INFINITY),
        1 => Just(0.0),
        1 => Just(-1e-3),
        1 => Just(1e300),
    ]
}

/// Commanded speeds: the base's range and beyond, and non-finite values. (Finite but
/// absurd twists and advances, 1e300 m/s or 1e300 s, are left out: the estimator
/// accepts them and its process noise overflows; reported to its owner with issue 8.)
fn speed() -> impl Strategy<Value = f64> {
    prop_oneof![
        4 => -2.0..2.0f64,
        1 => Just(f64::NAN),
        1 => Just(f64::INFINITY),
        1 => Just(f64::NEG_INFINITY),
        1 => Just(0.0),
        1 => -50.0..50.0f64,
    ]
}

fn op() -> impl Strategy<Value = Op> {
    prop_oneof![
        2 => (speed(), speed(), speed()).prop_map(|(a, b, c)| Op::Control(Twist::new(a, b, c))),
        3 => prop_oneof![
            8 => 0.0..0.2f64,
            1 => 0.2..5.0f64,
            1 => Just(f64::NAN),
            1 => Just(f64::INFINITY),
            1 => Just(-0.1),
        ]
        .prop_map(Op::Advance),
        4 => (prop_oneof![4 => 0.0..1.0f64, 1 => nasty()], 0u32..4, [nasty(), nasty(), nasty()], prop_oneof![3 => 1e-4..0.1f64, 1 => nasty()])
            .prop_map(|(stamp_back, id, rel, var)| Op::Measure { stamp_back, id, rel, var }),
    ]
}

fn assert_spd(p: &DMatrix<f64>) -> Result<(), TestCaseError> {
    prop_assert!(p.iter().all(|v| v.is_finite()), "non-finite P");
    prop_assert!(p == &p.transpose(), "P not symmetric");
    prop_assert!(p.clone().cholesky().is_some(), "P not positive definite");
    Ok(())
}

/// The follower and motor model of the shipped config, on a short plan.
fn control_chain() -> (Follower, MotorModel) {
    let cfg = Config::load(&repo("config.toml")).unwrap();
    let plan = [
        Waypoint {
            x: 1.0,
            y: 1.0,
            theta: None,
        },
        Waypoint {
            x: 1.5,
            y: 1.0,
            theta: Some(0.5),
        },
    ];
    let calib = MotorCalib::load(&repo("calib/motors.toml")).unwrap();
    (
        Follower::new(&cfg.control, &plan).unwrap(),
        MotorModel::new(&RawDrive::default().validate().unwrap(), &calib),
    )
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 128, ..ProptestConfig::default() })]

    #[test]
    fn nan_and_inf_never_reach_the_state_or_the_wheels(ops in prop::collection::vec(op(), 1..80)) {
        let mut e = Estimator::new(&EkfParams::default(), &empty_world(), 0.0, Pose2::new(1.0, 1.0, 0.0)).unwrap();
        let (mut follower, motor) = control_chain();
        for op in ops {
            // Errors are fine (bad input is refused); panics and NaN state are not.
            match op {
                Op::Control(tw) => { let _ = e.set_control(e.now(), tw); }
                Op::Advance(dt) => { let _ = e.advance_to(e.now() + dt); }
                Op::Measure { stamp_back, id, rel, var } => {
                    let m = TagMeasurement {
                        id,
                        rel: Pose2::new(rel[0], rel[1], rel[2]),
                        cov: Matrix3::from_diagonal_element(var),
                        lens: nalgebra::Vector3::zeros(),
                    };
                    let _ = e.add_measurement(Stamped::new(e.now() - stamp_back, m));
                }
            }
            prop_assert!(e.ekf().mean().iter().all(|v| v.is_finite()));
            assert_spd(&e.ekf().covariance())?;
            let est = e.latest();
            prop_assert!(est.pose.is_finite());
            let out = follower.process(e.now(), &est);
            let tw = out.twist;
            prop_assert!(tw.vx.is_finite() && tw.vy.is_finite() && tw.wz.is_finite(), "{tw:?}");
            let cmd = motor.command(&tw);
            prop_assert!(cmd.pwm.0.iter().all(|p| p.abs() <= PWM_LIMIT), "{:?}", cmd.pwm);
            let x = cmd.expected;
            prop_assert!(x.vx.is_finite() && x.vy.is_finite() && x.wz.is_finite());
        }
    }

    #[test]
    fn a_corrupt_estimate_or_twist_gives_a_zero_command(v in nasty(), which in 0usize..6) {
        prop_assume!(!v.is_finite() || v <= 0.0);
        let (mut follower, motor) = control_chain();
        let mut est = PoseEstimate {
            pose: Pose2::new(1.0, 1.0, 0.0),
            cov: Matrix3::from_diagonal_element(1e-4),
        };
        match which {
            0 => est.pose.x = v,
            1 => est.pose.yaw = v,
            2 => est.cov[(0, 0)] = v,
            3 => est.cov = Matrix3::from_element(v),
            _ => {}
        }
        let tw = if which >= 4 {
            // The follower is bypassed: a corrupt twist straight into the motor model.
            let t = Twist::new(if which == 4 { v } else { 0.1 }, 0.0, if which == 5 { v } else { 0.0 });
            prop_assume!(!v.is_finite());
            t
        } else {
            let out = follower.process(0.0, &est);
            let bad_pose = !est.pose.is_finite();
            let bad_cov = !est.cov.iter().all(|c| c.is_finite());
            if bad_pose || bad_cov {
                prop_assert_eq!(out.twist, Twist::default(), "{:?}", out.status);
            }
            out.twist
        };
        let cmd = motor.command(&tw);
        prop_assert!(cmd.pwm.0.iter().all(|p| p.abs() <= PWM_LIMIT));
        if !(tw.vx.is_finite() && tw.vy.is_finite() && tw.wz.is_finite()) {
            prop_assert_eq!(cmd.pwm.0, [0; 4]);
        }
    }
}

/// Normal approximation of the two-sided 95 % bounds of a mean of `n` chi-square(3)
/// samples (mean 3, variance 6 / n); `n` is in the thousands here.
fn nis_bounds(n: usize) -> (f64, f64) {
    let half = 1.96 * (6.0 / n as f64).sqrt();
    (3.0 - half, 3.0 + half)
}

/// Mean NIS over `runs` Monte Carlo runs in which the filter is told the commanded
/// linear speed times `gain` (a motor calibration off by `gain`: a biased odometry).
fn mean_nis(runs: u64, gain: f64) -> (f64, usize) {
    // Without the twist-error state: with it (the default) the filter learns exactly
    // this scale error and stays consistent (`tests/estimation_bias.rs`); the negative
    // control is a filter that cannot explain the bias.
    let params = EkfParams {
        twist_bias: None,
        // The synthetic base drives each command at once.
        wheel_lag: 0.0,
        ..EkfParams::default()
    };
    let tags = wall_tags(2.5, 2.5, 3);
    let (mut sum, mut n) = (0.0, 0usize);
    for seed in 0..runs {
        let mut run: Run = simulate(
            2000 + seed,
            Pose2::new(0.5, 0.5, 0.0),
            params.initial_sigma,
            &tags,
            &params.noise,
            1.0,
            1.0,
        );
        for c in &mut run.commands {
            c.vx *= gain;
            c.vy *= gain;
        }
        let (_, _, nis) = drive(&run, &params, Delivery::Fixed(0));
        sum += nis.iter().map(|(_, v)| v).sum::<f64>();
        n += nis.len();
    }
    (sum / n as f64, n)
}

#[test]
fn a_biased_run_fails_the_nis_test_that_an_unbiased_one_passes() {
    let (unbiased, n) = mean_nis(6, 1.0);
    let (lo, hi) = nis_bounds(n);
    assert!(
        unbiased >= lo && unbiased <= hi,
        "unbiased NIS {unbiased} outside [{lo}, {hi}]"
    );
    let (biased, n) = mean_nis(6, 1.25);
    let (_, hi) = nis_bounds(n);
    assert!(biased > hi, "biased NIS {biased} not above {hi}");
}

/// An estimator that has driven forward at 0.2 m/s for 2 s seeing tag 3 every
/// 0.1 s, except the frames `skip` (captured, delivered by the caller).
fn driven(skip: &[usize]) -> (Estimator, Vec<Stamped<TagDetections>>) {
    let tag = Pose2::new(2.5, 1.0, std::f64::consts::PI);
    let mut e = Estimator::new(
        &EkfParams::default(),
        &empty_world(),
        0.0,
        Pose2::new(1.0, 1.0, 0.0),
    )
    .unwrap();
    let tw = Twist::new(0.2, 0.0, 0.0);
    let mut held = Vec::new();
    for k in 0..=100 {
        let t = f64::from(k) * 0.02;
        e.advance_to(t).unwrap();
        if k % 5 == 0 {
            let truth = Pose2::new(1.0 + 0.2 * t, 1.0, 0.0);
            let d = Stamped::new(
                t,
                TagDetections {
                    frame_seq: k as u64,
                    tags: vec![meas(3, truth.between(&tag))],
                },
            );
            if skip.contains(&(k as usize)) {
                held.push(d);
            } else {
                e.add_detections(&d).unwrap();
            }
        }
        e.set_control(t, tw).unwrap();
    }
    (e, held)
}

#[test]
fn late_inside_the_window_is_replayed_beyond_it_rejected_and_counted() {
    let (on_time, _) = driven(&[]);
    // Frame at 1.5 s delivered at 2.0 s (0.5 s late, inside the 1.5 s window).
    let (mut late, held) = driven(&[75]);
    let rollbacks = late.counters().rollbacks;
    let out = late.add_detections(&held[0]).unwrap();
    assert!(matches!(out[0], UpdateOutcome::Applied { .. }), "{out:?}");
    assert_eq!(late.counters().rollbacks, rollbacks + 1);
    assert_eq!(
        snapshot(&late),
        snapshot(&on_time),
        "replay gives the on-time state"
    );
    // Frame at 0.2 s delivered at 2.0 s: 1.8 s late, beyond the window.
    let (mut old, held) = driven(&[10]);
    let before = snapshot(&old);
    let too_old = old.counters().too_old;
    let out = old.add_detections(&held[0]).unwrap();
    assert!(
        matches!(
            out[0],
            UpdateOutcome::Rejected {
                reason: RejectReason::TooOld { .. }
            }
        ),
        "{out:?}"
    );
    assert_eq!(old.counters().too_old, too_old + 1);
    assert_eq!(
        snapshot(&old),
        before,
        "a rejected late measurement changes nothing"
    );
}

#[test]
fn out_of_order_frames_of_one_stream_give_the_in_order_state() {
    let (in_order, _) = driven(&[]);
    // Frames at 1.6 s and 1.8 s both held, then delivered newest first.
    let (mut swapped, held) = driven(&[80, 90]);
    assert_eq!(held.len(), 2);
    swapped.add_detections(&held[1]).unwrap();
    swapped.add_detections(&held[0]).unwrap();
    assert_eq!(snapshot(&swapped), snapshot(&in_order));
    assert_eq!(swapped.counters().applied, in_order.counters().applied);
}
