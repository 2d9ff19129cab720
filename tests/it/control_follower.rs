//! The waypoint follower closed around a simulated first-order base with a deadband of
//! the seed's size: 5 cm steps complete, overshoot stays bounded, square paths with
//! rotate-in-place corners reach every waypoint, the robot is quiet at rest, and the
//! follower stops (and says why) when localization is too uncertain.

use nalgebra::{Matrix3, Vector2};
use roomba::calibration::plant::ClosedLoop;
use roomba::calibration::plant::{BasePlant, MotorParams};
use roomba::control::{ControlParams, FollowStatus, Follower, StopReason};
use roomba::drive::{DriveParams, Mecanum, MotorCalib, MotorModel};
use roomba::geometry::Pose2;
use roomba::msg::{PoseEstimate, WheelPwm};
use roomba::planning::Waypoint;

/// Control period of the pipeline, s (20 Hz).
const PERIOD: f64 = 0.05;

/// The seed's motors stalled below roughly 16 % PWM: 40 of 255, as in calib/motors.toml.
const SEED_DEADBAND: f64 = 40.0;

/// True motor of the simulated base.
fn motor(deadband: f64) -> MotorParams {
    MotorParams {
        gain: 0.07,
        deadband,
        tau: 0.08,
    }
}

fn calib(deadband: f64) -> MotorCalib {
    let mut c = MotorCalib::default();
    for a in [&mut c.forward, &mut c.strafe, &mut c.rotate] {
        a.gain = 0.07;
        a.deadband = deadband;
    }
    c
}

fn wp(x: f64, y: f64, theta: Option<f64>) -> Waypoint {
    Waypoint { x, y, theta }
}

fn closed_loop(
    plan: &[Waypoint],
    drive: &DriveParams,
    cal: &MotorCalib,
    true_deadband: f64,
) -> ClosedLoop {
    let follower = Follower::new(&ControlParams::default(), plan).unwrap();
    let motors = MotorModel::new(drive, cal);
    let plant = BasePlant::new(
        Mecanum::new(drive),
        [motor(true_deadband); 4],
        Pose2::identity(),
    );
    ClosedLoop::new(follower, motors, plant, 0.0, PERIOD)
}

/// Run until done or `t_max`; returns the true poses after every step.
fn run(l: &mut ClosedLoop, t_max: f64) -> (bool, Vec<Pose2>) {
    let mut poses = Vec::new();
    while l.t < t_max {
        let out = l.step();
        poses.push(l.plant.pose());
        if out.status == FollowStatus::Done {
            return (true, poses);
        }
    }
    (false, poses)
}

fn step_test(dx: f64, dy: f64, true_deadband: f64) {
    let plan = [wp(dx, dy, None)];
    let mut l = closed_loop(
        &plan,
        &DriveParams::default(),
        &calib(SEED_DEADBAND),
        true_deadband,
    );
    let (done, poses) = run(&mut l, 10.0);
    assert!(done, "5 cm step ({dx}, {dy}) did not complete");
    // Let the wheels spin down, then check where the robot stopped.
    for _ in 0..20 {
        l.step();
    }
    let goal = Vector2::new(dx, dy);
    let end = l.plant.pose().translation();
    let tol = ControlParams::default().arrival_tolerance;
    assert!((end - goal).norm() < tol + 0.003, "stopped at {end:?}");
    // Overshoot: progress along the step direction beyond the goal.
    let u = goal / goal.norm();
    let over = poses
        .iter()
        .map(|p| p.translation().dot(&u) - goal.norm())
        .fold(f64::NEG_INFINITY, f64::max);
    assert!(over < 0.01, "overshoot {over} m");
    assert!(l.t < 5.0, "took {} s", l.t);
}

#[test]
fn five_cm_steps_complete_with_the_seed_deadband() {
    step_test(0.05, 0.0, SEED_DEADBAND);
    step_test(0.0, 0.05, SEED_DEADBAND);
    step_test(-0.05, 0.0, SEED_DEADBAND);
    step_test(0.035, -0.035, SEED_DEADBAND);
}

#[test]
fn five_cm_step_completes_when_stiction_exceeds_the_calibration() {
    // The true deadband is 25 % above the calibrated one: the minimum-motion lift still
    // carries the robot through.
    step_test(0.05, 0.0, SEED_DEADBAND * 1.25);
    step_test(0.0, 0.05, SEED_DEADBAND * 1.25);
}

#[test]
fn without_compensation_the_seed_stalls() {
    // The seed's situation: no deadband compensation, no minimum motion.
    let mut drive = DriveParams::default();
    drive.min_wheel_speed = drive.rest_wheel_speed;
    let plan = [wp(0.05, 0.0, None)];
    let mut l = closed_loop(&plan, &drive, &calib(0.0), SEED_DEADBAND);
    let (done, _) = run(&mut l, 10.0);
    assert!(!done, "uncompensated 5 cm move should stall");
    assert!(l.plant.pose().x < 0.05 - ControlParams::default().arrival_tolerance);
}

#[test]
fn square_with_rotations_reaches_every_waypoint() {
    use std::f64::consts::FRAC_PI_2;
    let plan = [
        wp(0.5, 0.0, None),
        wp(0.5, 0.0, Some(FRAC_PI_2)), // rotate in place
        wp(0.5, 0.5, None),
        wp(0.5, 0.5, Some(2.0 * FRAC_PI_2)),
        wp(0.0, 0.5, None),
        wp(0.0, 0.0, Some(0.0)),
    ];
    let mut l = closed_loop(
        &plan,
        &DriveParams::default(),
        &calib(SEED_DEADBAND),
        SEED_DEADBAND,
    );
    let p = ControlParams::default();
    let mut reached = Vec::new();
    let mut last_remaining = f64::INFINITY;
    let mut max_cross = 0.0f64;
    while l.t < 60.0 {
        let out = l.step();
        let pose = l.plant.pose();
        if let Some(i) = out.reached {
            reached.push(i);
            // The follower saw the pose before this step's motion: compare with that.
            let w = plan[i];
            let seen_err = (Vector2::new(w.x, w.y) - pose.translation()).norm();
            assert!(
                seen_err < p.arrival_tolerance + 0.02,
                "waypoint {i}: {seen_err}"
            );
            if let Some(th) = w.theta {
                let e = roomba::geometry::wrap_angle(th - pose.yaw).abs();
                assert!(e < p.heading_tolerance + 0.1, "waypoint {i} heading {e}");
            }
        }
        // Distance remaining never grows by more than one step's worth of noise.
        assert!(out.progress.distance_remaining <= last_remaining + 0.01);
        assert!(out.progress.eta.is_finite());
        last_remaining = out.progress.distance_remaining;
        // Cross-track error: distance to the nearest edge of the square.
        let q = pose.translation();
        let d = [q.y.abs(), (q.x - 0.5).abs(), (q.y - 0.5).abs(), q.x.abs()]
            .into_iter()
            .fold(f64::INFINITY, f64::min);
        max_cross = max_cross.max(d);
        if out.status == FollowStatus::Done {
            break;
        }
    }
    assert_eq!(reached, (0..plan.len()).collect::<Vec<_>>());
    assert!(max_cross < 0.03, "cross-track {max_cross}");
}

#[test]
fn quiet_at_rest_after_arrival() {
    let plan = [wp(0.2, 0.1, Some(0.3))];
    let mut l = closed_loop(
        &plan,
        &DriveParams::default(),
        &calib(SEED_DEADBAND),
        SEED_DEADBAND,
    );
    let (done, _) = run(&mut l, 20.0);
    assert!(done);
    let rest = l.plant.pose();
    for _ in 0..100 {
        let out = l.step();
        assert_eq!(out.status, FollowStatus::Done);
        assert_eq!(l.pwm, WheelPwm::STOP, "no chatter at rest");
    }
    assert!(rest.distance(&l.plant.pose()) < 0.005);
}

#[test]
fn stops_and_says_why_when_uncertain_then_resumes() {
    let p = ControlParams::default();
    let plan = [wp(1.0, 0.0, None)];
    let mut f = Follower::new(&p, &plan).unwrap();
    let est = |x: f64, sigma: f64| PoseEstimate {
        pose: Pose2::new(x, 0.0, 0.0),
        cov: Matrix3::from_diagonal_element(sigma * sigma),
    };
    let out = f.process(0.0, &est(0.0, 0.01));
    assert_eq!(out.status, FollowStatus::Following);
    let out = f.process(0.05, &est(0.0, 0.01));
    assert!(out.twist.vx > 0.0);
    let out = f.process(0.10, &est(0.0, 0.5));
    match out.status {
        FollowStatus::Stopped(StopReason::Uncertain { sigma, bound }) => {
            assert!((sigma - 0.5).abs() < 1e-9 && bound == p.max_position_sigma);
            let msg = StopReason::Uncertain { sigma, bound }.to_string();
            assert!(msg.contains("0.500") && msg.contains("bound"), "{msg}");
        }
        s => panic!("expected a stop, got {s:?}"),
    }
    assert_eq!(out.twist, Default::default());
    // Hysteresis: just under the bound is not enough to resume.
    let out = f.process(0.15, &est(0.0, p.max_position_sigma * 0.95));
    assert!(matches!(out.status, FollowStatus::Stopped(_)));
    let out = f.process(0.20, &est(0.0, 0.01));
    assert_eq!(out.status, FollowStatus::Following);
    let nan = PoseEstimate {
        pose: Pose2::new(f64::NAN, 0.0, 0.0),
        cov: Matrix3::identity(),
    };
    assert_eq!(
        f.process(0.25, &nan).status,
        FollowStatus::Stopped(StopReason::InvalidPose)
    );
    assert_eq!(f.process(0.30, &est(0.0, 0.01)).progress.index, 0);
}

#[test]
fn progress_and_bad_plans() {
    let p = ControlParams::default();
    let plan = [wp(1.0, 0.0, None), wp(1.0, 1.0, Some(1.0))];
    let mut f = Follower::new(&p, &plan).unwrap();
    let out = f.process(
        0.0,
        &PoseEstimate {
            pose: Pose2::identity(),
            cov: Matrix3::from_diagonal_element(1e-4),
        },
    );
    assert_eq!(out.progress.index, 0);
    assert_eq!(out.progress.total, 2);
    assert!((out.progress.distance_remaining - 2.0).abs() < 1e-9);
    // The plan's time along the profile (never faster than the speed limit), before
    // any pace is measured.
    assert!(out.progress.eta >= 2.0 / p.max_speed, "{:?}", out.progress);
    assert!(
        (out.progress.eta - (1.0 / p.max_speed + f.expected_duration())).abs() < 1e-9,
        "{:?}",
        out.progress
    );
    assert!(Follower::new(&p, &[]).is_err());
    let e = Follower::new(&p, &[wp(f64::NAN, 0.0, None)]).unwrap_err();
    assert!(e.to_string().contains("waypoint 0"), "{e}");
}

#[test]
fn square_completes_with_the_seeds_delay_and_a_miscalibrated_gain() {
    use std::f64::consts::FRAC_PI_2;
    let plan = [
        wp(0.5, 0.0, None),
        wp(0.5, 0.0, Some(FRAC_PI_2)),
        wp(0.5, 0.5, None),
        wp(0.0, 0.5, Some(0.0)),
        wp(0.0, 0.0, None),
    ];
    // The estimate is 0.9 s old, dead-reckoned to now with the expected twists; the
    // true gain is 10 % off the calibration either way. Settling at the end outlasts
    // the delay, so the last correction is seen.
    let params = ControlParams {
        settle_time: 1.0,
        ..ControlParams::default()
    };
    for gain_error in [0.9, 1.1] {
        let drive = DriveParams::default();
        let follower = Follower::new(&params, &plan).unwrap();
        let truth = MotorParams {
            gain: 0.07 * gain_error,
            ..motor(SEED_DEADBAND)
        };
        let plant = BasePlant::new(Mecanum::new(&drive), [truth; 4], Pose2::identity());
        let motors = MotorModel::new(&drive, &calib(SEED_DEADBAND));
        let mut l = ClosedLoop::new(follower, motors, plant, 0.9, PERIOD);
        let (done, _) = run(&mut l, 60.0);
        assert!(done, "gain error {gain_error}: not done by {} s", l.t);
        let end = l.plant.pose().translation().norm();
        assert!(
            end < params.arrival_tolerance + 0.003,
            "gain error {gain_error}: ended {end} m from the goal"
        );
    }
}

#[test]
fn the_eta_follows_the_pace_measured() {
    // Half of a 4 m straight done in 40 s, where the profile expects about 9 s: the
    // time left is the plan's, scaled by that pace.
    let p = ControlParams::default();
    let plan = [wp(0.0, 0.0, Some(0.0)), wp(4.0, 0.0, Some(0.0))];
    let at = |x: f64| PoseEstimate {
        pose: Pose2::new(x, 0.0, 0.0),
        cov: Matrix3::from_diagonal_element(1e-6),
    };
    let mut f = Follower::new(&p, &plan).unwrap();
    let first = f.process(0.0, &at(0.0));
    let expected = f.expected_duration();
    assert!(
        (first.progress.eta - expected).abs() < 0.5,
        "{first:?} vs {expected}"
    );
    // Half of the only segment is left: half of its expected time at pace 1.
    let at_pace_one = 0.5 * expected;
    let slow = f.process(40.0, &at(2.0)).progress.eta;
    let done = expected - at_pace_one;
    let pace = 40.0 / done;
    assert!(pace > 3.0, "pace {pace}");
    assert!(
        (slow - at_pace_one * pace).abs() < 0.05 * slow,
        "eta {slow} vs {at_pace_one} x {pace}"
    );
}

#[test]
fn a_growing_position_sigma_slows_the_base_before_it_stops_it() {
    // Mid-way along a long straight, the commanded speed at a small sigma, at 90 % of
    // the bound, and past the bound.
    let p = ControlParams::default();
    let plan = [wp(0.0, 0.0, Some(0.0)), wp(3.0, 0.0, Some(0.0))];
    let speed_at = |sigma: f64| {
        let mut f = Follower::new(&p, &plan).unwrap();
        let est = PoseEstimate {
            pose: Pose2::new(1.0, 0.0, 0.0),
            cov: Matrix3::from_diagonal_element(sigma * sigma),
        };
        // Let the acceleration limit settle at the speed asked for.
        let mut out = f.process(0.0, &est);
        for k in 1..40 {
            out = f.process(0.05 * f64::from(k), &est);
        }
        (out.twist.vx.hypot(out.twist.vy), out.status)
    };
    let (fast, _) = speed_at(0.01);
    let (slow, status) = speed_at(0.9 * p.max_position_sigma);
    let (stopped, held) = speed_at(1.1 * p.max_position_sigma);
    assert!((fast - p.max_speed).abs() < 1e-6, "{fast}");
    assert!(slow < 0.5 * fast && slow > 0.0, "{slow} vs {fast}");
    assert_eq!(status, FollowStatus::Following);
    assert_eq!(stopped, 0.0);
    assert!(matches!(held, FollowStatus::Stopped(_)), "{held:?}");
}

/// Largest distance off the line y = `y` over the second half of a drive along x, m.
fn off_the_line(poses: &[Pose2], x0: f64, x1: f64, y: f64) -> f64 {
    poses
        .iter()
        .filter(|p| p.x > 0.5 * (x0 + x1) && p.x < x1 - 0.1)
        .map(|p| (p.y - y).abs())
        .fold(0.0, f64::max)
}

#[test]
fn a_base_that_drifts_sideways_is_brought_back_onto_the_line() {
    // One diagonal pair of wheels 20 % stronger than the other: commanded forward, the
    // base also strafes. Pure pursuit alone settles off the line by drift x
    // look-ahead / speed; the cross-track integral takes it back onto it.
    let plan = [wp(0.2, 0.0, Some(0.0)), wp(2.2, 0.0, None)];
    let drive = DriveParams::default();
    let strong = MotorParams {
        gain: 0.07 * 1.2,
        ..motor(SEED_DEADBAND)
    };
    let weak = motor(SEED_DEADBAND);
    let drift = |ki: f64| {
        let params = ControlParams {
            cross_track_ki: ki,
            ..ControlParams::default()
        };
        let follower = Follower::new(&params, &plan).unwrap();
        let plant = BasePlant::new(
            Mecanum::new(&drive),
            [strong, weak, weak, strong],
            Pose2::identity(),
        );
        let motors = MotorModel::new(&drive, &calib(SEED_DEADBAND));
        let mut l = ClosedLoop::new(follower, motors, plant, 0.0, PERIOD);
        let (done, poses) = run(&mut l, 60.0);
        assert!(done, "ki {ki}: not done by {} s", l.t);
        off_the_line(&poses, 0.2, 2.2, 0.0)
    };
    let pursuit = drift(0.0);
    let integral = drift(ControlParams::default().cross_track_ki);
    assert!(pursuit > 0.005, "the base did not drift: {pursuit} m off");
    assert!(
        integral < 0.2 * pursuit && integral < 0.003,
        "{integral} m off with the integral, {pursuit} m without"
    );
}
