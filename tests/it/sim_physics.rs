//! Simulator physics against the true parameters: straight, strafe and rotate PWM give
//! the expected twist within the noise, sub-deadband commands give no motion, walls
//! and obstacles stop the robot and are reported, and a seed reproduces a run exactly.

use roomba::config::Config;
use roomba::drive::Mecanum;
use roomba::geometry::Pose2;
use roomba::msg::{Twist, WheelPwm};
use roomba::sim::{Obstruction, Simulator};
use std::path::Path;

/// The wheel lag (<= 0.12 s) has settled after this long, s.
const SETTLE: f64 = 0.8;
/// Averaging window, s: many noise correlation times (0.2 s), so the average is
/// within ~1.5 % of the mean.
const WINDOW: f64 = 3.0;
/// Relative tolerance on the mean twist: speed noise 3 % and slip noise 2 % (1 sigma,
/// correlated over 0.2 s) averaged over the window give < 1.5 %; 5 % is > 3 sigma.
const REL_TOL: f64 = 0.05;

fn config(extra: &str) -> Config {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("config.toml");
    let text = std::fs::read_to_string(&path).unwrap();
    Config::parse(&format!("{text}\n{extra}"), &path).unwrap()
}

/// The twist the true model predicts for physical PWM `pwm`: each wheel's deadband,
/// gain, reverse gain, radius error and the shared saturating curve (the battery sag
/// over these few seconds is under 0.01 %).
fn expected(cfg: &Config, pwm: [i16; 4]) -> Twist {
    let p = &cfg.sim;
    let c = p.saturation / (1.0 - p.saturation);
    let w: [f64; 4] = std::array::from_fn(|i| {
        let t = &p.wheels[i];
        let x = f64::from(pwm[i]);
        let excess = (x.abs() - t.deadband).max(0.0);
        let span = 255.0 - t.deadband;
        // `pwm` is physical: positive turns the wheel forward.
        let gain = if x < 0.0 {
            t.gain * t.reverse_gain
        } else {
            t.gain
        };
        x.signum() * gain * excess / (1.0 + c * excess / span) * (1.0 + t.radius_error)
    });
    let k = Mecanum {
        wheel_radius: p.wheel_radius,
        lever: p.half_length + p.half_width,
    }
    .forward(&w);
    Twist::new(
        k.vx * (1.0 - p.slip[0]),
        k.vy * (1.0 - p.slip[1]),
        k.wz * (1.0 - p.slip[2]),
    )
}

/// Mean true twist over [SETTLE, SETTLE + WINDOW] under constant `pwm`.
fn measured(sim: &mut Simulator, pwm: [i16; 4]) -> Twist {
    sim.set_wheel_pwm(WheelPwm(pwm));
    sim.advance(SETTLE).unwrap();
    let from = sim.truth().len();
    sim.advance(WINDOW).unwrap();
    let s = &sim.truth()[from..];
    let n = s.len() as f64;
    Twist::new(
        s.iter().map(|t| t.twist.vx).sum::<f64>() / n,
        s.iter().map(|t| t.twist.vy).sum::<f64>() / n,
        s.iter().map(|t| t.twist.wz).sum::<f64>() / n,
    )
}

fn assert_close(got: Twist, want: Twist, what: &str) {
    let scale = want.vx.abs().max(want.vy.abs()).max(want.wz.abs() * 0.122);
    for (g, w, axis, lever) in [
        (got.vx, want.vx, "vx", 1.0),
        (got.vy, want.vy, "vy", 1.0),
        (got.wz, want.wz, "wz", 0.122),
    ] {
        assert!(
            ((g - w) * lever).abs() <= REL_TOL * scale,
            "{what}: {axis} = {g:.4}, expected {w:.4} (got {got:?}, want {want:?})"
        );
    }
}

fn centred_sim(extra: &str) -> (Config, Simulator) {
    let cfg = config(extra);
    let mut sim = cfg.simulator().unwrap();
    sim.set_true_pose(Pose2::new(0.5, 0.5, 0.0)).unwrap();
    (cfg, sim)
}

#[test]
fn straight_strafe_rotate_give_expected_twist() {
    for (what, pwm, axis) in [
        ("straight", [150, 150, 150, 150], 0),
        ("strafe", [-150, 150, 150, -150], 1),
        ("rotate", [-150, 150, -150, 150], 2),
    ] {
        let (cfg, mut sim) = centred_sim("");
        let got = measured(&mut sim, pwm);
        let want = expected(&cfg, pwm);
        let main = [want.vx, want.vy, want.wz][axis];
        assert!(main > 0.05, "{what}: the commanded axis moves ({want:?})");
        assert_close(got, want, what);
        assert!(sim.collisions().is_empty(), "{what}: no collision");
    }
}

#[test]
fn below_deadband_no_motion() {
    let (cfg, mut sim) = centred_sim("");
    let below = cfg
        .sim
        .wheels
        .iter()
        .map(|w| w.deadband)
        .fold(f64::INFINITY, f64::min)
        .floor() as i16;
    let start = sim.true_pose();
    for pwm in [
        [below; 4],
        [-below, below, below, -below],
        [-below, below, -below, below],
    ] {
        sim.set_wheel_pwm(WheelPwm(pwm));
        sim.advance(2.0).unwrap();
    }
    assert_eq!(sim.true_pose(), start, "a stalled motor does not creep");
    assert_eq!(sim.physics().wheel_speeds(), [0.0; 4]);
}

#[test]
fn wall_collision_detected_and_robot_stops_at_wall() {
    let (cfg, mut sim) = centred_sim("");
    sim.set_true_pose(Pose2::new(0.5, 2.0, 0.0)).unwrap();
    // Full speed backwards into the left wall (x = 0).
    sim.set_wheel_pwm(WheelPwm([-255; 4]));
    sim.advance(6.0).unwrap();
    let c = sim.collisions();
    assert_eq!(c.len(), 1, "one contact, counted once: {c:?}");
    assert_eq!(c[0].with, Obstruction::Wall);
    assert!(c[0].time > 0.5 && c[0].time < 4.0, "{:?}", c[0]);
    let (lo, _) = sim.physics().footprint_at(&c[0].pose).aabb();
    assert!(lo.x.abs() < 1e-3, "logged where it touched: {:?}", c[0]);
    let half = cfg.robot.length / 2.0;
    let p = sim.true_pose();
    // Rotation from uneven wheels can tilt the footprint; its AABB touches the wall.
    let fp = sim.physics().footprint_at(&p);
    let (lo, _) = fp.aabb();
    assert!(lo.x >= 0.0, "never through the wall: {p:?}");
    assert!(lo.x < 1e-3, "stopped at the wall: {p:?}");
    assert!(p.x >= half * 0.99 - 1e-9);
    for t in sim.truth() {
        let (lo, hi) = sim.physics().footprint_at(&t.pose).aabb();
        assert!(lo.x >= 0.0 && lo.y >= 0.0 && hi.x <= 2.5 && hi.y <= 2.5);
    }
}

#[test]
fn obstacle_collision_detected() {
    let (_, mut sim) = centred_sim("");
    // In line with the central obstacle (x in [1.05, 1.45]), drive forward into it.
    sim.set_true_pose(Pose2::new(0.5, 1.25, 0.0)).unwrap();
    sim.set_wheel_pwm(WheelPwm([200; 4]));
    sim.advance(5.0).unwrap();
    let c = sim.collisions();
    assert!(!c.is_empty());
    assert_eq!(c[0].with, Obstruction::Obstacle(0));
    let fp = sim.physics().footprint_at(&sim.true_pose());
    assert!(!fp.intersects(&sim.world().obstacles[0]));
    assert!(
        sim.true_pose().x > 0.9,
        "reached the obstacle: {:?}",
        sim.true_pose()
    );
}

fn trajectory_bytes(seed: u64) -> Vec<u8> {
    let (_, mut sim) = centred_sim(&format!("[sim]\nseed = {seed}\n"));
    for (i, pwm) in [
        [120, 130, 120, 130],
        [-160, 160, 160, -160],
        [-90, 200, -90, 200],
    ]
    .iter()
    .enumerate()
    {
        sim.set_wheel_pwm(WheelPwm(*pwm));
        sim.advance_to(1.5 * (i + 1) as f64).unwrap();
    }
    sim.truth().iter().flat_map(|t| t.to_le_bytes()).collect()
}

#[test]
fn same_seed_same_inputs_byte_identical_truth() {
    let a = trajectory_bytes(42);
    let b = trajectory_bytes(42);
    assert_eq!(a.len(), b.len());
    assert!(a == b, "same seed, same trajectory bytes");
    assert!(a != trajectory_bytes(43), "the seed matters");
}

#[test]
fn physics_runs_at_configured_rate_and_clock_follows() {
    let (_, mut sim) = centred_sim("[sim]\nphysics_rate = 250\n");
    sim.advance_to(1.0).unwrap();
    assert_eq!(sim.truth().len(), 251);
    assert!((sim.now() - 1.0).abs() < 1e-9);
    let clock = sim.clock();
    sim.advance(0.5).unwrap();
    assert!((roomba::time::Clock::now(&clock) - 1.5).abs() < 1e-9);
}

#[test]
fn a_robot_touching_a_wall_can_turn_slide_and_back_away() {
    let (_, mut sim) = centred_sim("");
    // Nose against the right wall at x = 2.5 (footprint half length 0.095).
    sim.set_true_pose(Pose2::new(2.3, 1.0, 0.0)).unwrap();
    sim.set_wheel_pwm(WheelPwm([150; 4]));
    sim.advance(2.0).unwrap();
    assert_eq!(sim.collisions().len(), 1, "touched once");
    let at_wall = sim.true_pose();
    let (_, hi) = sim.physics().footprint_at(&at_wall).aabb();
    assert!(
        hi.x > 2.5 - 1e-3 && hi.x <= 2.5,
        "pressed on the wall: {at_wall:?}"
    );
    // Still pushing on the wall, turn in place: the wall takes only the push.
    sim.set_wheel_pwm(WheelPwm([-150, 150, -150, 150]));
    sim.advance(1.5).unwrap();
    let turned = sim.true_pose();
    assert!(
        roomba::geometry::wrap_angle(turned.yaw - at_wall.yaw).abs() > 0.3,
        "turned at the wall: {at_wall:?} -> {turned:?}"
    );
    // Diagonal into the wall: the part along the wall remains (slides along +y).
    sim.set_true_pose(Pose2::new(2.3, 1.0, 0.0)).unwrap();
    sim.set_wheel_pwm(WheelPwm([150; 4]));
    sim.advance(2.0).unwrap();
    let y0 = sim.true_pose().y;
    sim.set_wheel_pwm(WheelPwm([0, 200, 200, 0]));
    sim.advance(1.0).unwrap();
    assert!(sim.true_pose().y > y0 + 0.05, "slid along the wall");
    // And it can drive away.
    sim.set_wheel_pwm(WheelPwm([-150; 4]));
    sim.advance(1.0).unwrap();
    let away = sim.true_pose();
    let (_, hi) = sim.physics().footprint_at(&away).aabb();
    assert!(hi.x < 2.4, "backed away: {away:?}");
    // Never through the wall, and each contact counted once (two approaches: turning
    // and sliding while pressed on the wall is the same contact).
    for t in sim.truth() {
        let (lo, hi) = sim.physics().footprint_at(&t.pose).aabb();
        assert!(lo.x >= 0.0 && lo.y >= 0.0 && hi.x <= 2.5 && hi.y <= 2.5);
    }
    assert_eq!(sim.collisions().len(), 2, "{:?}", sim.collisions());
}

#[test]
fn contacts_name_the_penetrating_points_and_their_exits() {
    let (_, sim) = centred_sim("");
    // Footprint 0.19 x 0.16 at x = 2.41 pokes 5 mm through the right wall.
    let c = sim.physics().contacts(&Pose2::new(2.41, 1.0, 0.0));
    assert_eq!(c.len(), 2, "{c:?}");
    for k in &c {
        assert!(
            (k.point.x - 2.505).abs() < 1e-9 && k.normal.x == -1.0,
            "{k:?}"
        );
    }
    // Against the obstacle's -x face (x = 1.05), robot nose in by 5 mm.
    let c = sim
        .physics()
        .contacts(&Pose2::new(1.05 - 0.095 + 0.005, 1.25, 0.0));
    assert_eq!(c.len(), 2, "{c:?}");
    assert!(c.iter().all(|k| k.normal.x == -1.0), "{c:?}");
    assert!(sim
        .physics()
        .contacts(&Pose2::new(0.5, 0.5, 0.0))
        .is_empty());
}
