//! Robot physics: port PWM -> wheel speed (per-wheel saturating curve above the
//! deadband, forward/reverse asymmetry, stiction, battery sag, first-order lag,
//! correlated noise) -> each wheel's true radius -> mecanum forward kinematics (the
//! drive's `Mecanum` with the true geometry) -> slip (more on the rug) -> pose,
//! integrated at a fixed rate, with footprint-rectangle collisions against walls and obstacles that
//! are detected, counted, logged and never passed through. A robot in contact keeps
//! the part of its motion that does not push into what it touches (frictionless
//! contact: the twist is projected onto the non-penetrating directions), so it can
//! slide along, turn and back away from a wall.

use super::config::{Rug, SimParams, WheelTruth};
use super::noise::{self, NoiseSource, OuNoise};
use crate::drive::Mecanum;
use crate::geometry::{Pose2, Rect};
use crate::msg::Twist;
use crate::time::Time;
use crate::world::Robot;
use crate::world::World;
use nalgebra::Vector2;

/// Largest PWM magnitude the MegaPi accepts.
pub const PWM_LIMIT: i16 = 255;
/// Bisection steps used to find how far the robot gets before touching: 2^-12 of a
/// physics step (well under a micrometre at robot speeds).
const CONTACT_BISECTIONS: u32 = 12;
/// Gauss-Seidel sweeps over the contacts when projecting the twist: a footprint touches
/// at most a few points, and each sweep satisfies every constraint once.
const CONTACT_SWEEPS: usize = 8;
/// A wheel with stiction slower than this (rad/s, 1.5 mm/s at the rim) and no drive
/// left is held by static friction: it stops and needs the breakaway PWM to start.
const STICK_SPEED: f64 = 0.05;
/// Gains never sag below this fraction of their fresh value (a flat battery stops
/// the robot long before; the bound keeps absurd `battery_sag` runs finite).
const MIN_SAG_FACTOR: f64 = 0.1;
/// Seconds per hour (`battery_sag` is per hour).
const HOUR: f64 = 3600.0;
/// Largest slip fraction, rug included (the `slip` key's own bound).
const MAX_SLIP: f64 = 0.9;

/// What the robot hit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Obstruction {
    /// A room wall.
    Wall,
    /// Obstacle `i` of the world.
    Obstacle(usize),
}

impl std::fmt::Display for Obstruction {
    /// What was hit, as the run log writes it.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Obstruction::Wall => write!(f, "wall"),
            Obstruction::Obstacle(i) => write!(f, "obstacle {i}"),
        }
    }
}

/// One collision: the moment the footprint first touched something.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CollisionEvent {
    /// Simulated time, s.
    pub time: Time,
    /// True pose at contact.
    pub pose: Pose2,
    /// What was hit.
    pub with: Obstruction,
}

/// The true state at one physics step, for evaluation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TruthSample {
    /// Simulated time, s.
    pub time: Time,
    /// True pose in `map`.
    pub pose: Pose2,
    /// True body velocity over the step just taken (zero while pushing on a wall).
    pub twist: Twist,
}

impl TruthSample {
    /// The sample as little-endian bytes (time, x, y, yaw, vx, vy, wz): byte-exact
    /// comparisons of trajectories for determinism checks.
    pub fn to_le_bytes(&self) -> [u8; 56] {
        let v = [
            self.time,
            self.pose.x,
            self.pose.y,
            self.pose.yaw,
            self.twist.vx,
            self.twist.vy,
            self.twist.wz,
        ];
        let mut out = [0u8; 56];
        for (chunk, x) in out.chunks_exact_mut(8).zip(v) {
            chunk.copy_from_slice(&x.to_le_bytes());
        }
        out
    }
}

/// One wheel's motor and its state.
#[derive(Debug, Clone)]
struct Wheel {
    /// True parameters.
    truth: WheelTruth,
    /// Forward wheel speed, rad/s.
    speed: f64,
    /// Correlated speed noise (unit variance).
    noise: OuNoise,
    /// Whether the wheel is turning (kinetic friction: the running deadband applies);
    /// a stopped one needs the breakaway PWM to start.
    turning: bool,
}

/// The shape of the PWM-to-speed curve shared by the wheels.
#[derive(Debug, Clone, Copy)]
struct Curve {
    /// `saturation / (1 - saturation)`: speed = gain * excess / (1 + c * excess / span),
    /// so the speed at full PWM is `1 - saturation` of the linear one.
    c: f64,
    /// Gain factor left by the battery sag now.
    sag: f64,
}

impl WheelTruth {
    /// This wheel's steady-state forward speed, rad/s, for a port PWM while it turns:
    /// zero in the deadband, then the saturating curve with `c` (`saturation / (1 -
    /// saturation)`) and the battery's gain factor `sag`, the reverse gain when it
    /// turns backwards. The rim's radius error is not in it.
    pub fn steady_speed(&self, pwm: i16, c: f64, sag: f64) -> f64 {
        let p = f64::from(pwm.clamp(-PWM_LIMIT, PWM_LIMIT));
        let excess = p.abs() - self.deadband;
        if excess <= 0.0 {
            return 0.0;
        }
        let span = (f64::from(PWM_LIMIT) - self.deadband).max(1.0);
        let dir = self.sign * p.signum();
        let gain = if dir < 0.0 {
            self.gain * self.reverse_gain
        } else {
            self.gain
        };
        dir * gain * sag * excess / (1.0 + c * excess / span)
    }
}

impl Wheel {
    /// Steady-state forward speed for a port PWM with a turning wheel (the truth's).
    fn steady_speed(&self, pwm: i16, curve: Curve) -> f64 {
        self.truth.steady_speed(pwm, curve.c, curve.sag)
    }

    fn step(&mut self, pwm: i16, dt: f64, noise_frac: f64, curve: Curve) -> f64 {
        let n = self.noise.step(dt);
        let sticky = self.truth.breakaway > self.truth.deadband;
        if sticky && !self.turning {
            if f64::from(pwm.clamp(-PWM_LIMIT, PWM_LIMIT)).abs() <= self.truth.breakaway {
                self.speed = 0.0;
                return 0.0;
            }
            self.turning = true;
        }
        let target = self.steady_speed(pwm, curve) * (1.0 + noise_frac * n);
        let alpha = if self.truth.time_constant > 0.0 {
            1.0 - (-dt / self.truth.time_constant).exp()
        } else {
            1.0
        };
        self.speed += (target - self.speed) * alpha;
        if sticky && target == 0.0 && self.speed.abs() < STICK_SPEED {
            self.speed = 0.0;
            self.turning = false;
        }
        self.speed
    }
}

/// The robot's body in the world and its integration.
#[derive(Debug, Clone)]
pub struct Physics {
    /// The room and its obstacles.
    world: World,
    /// Footprint length (body x) and width (body y), m.
    footprint: Vector2<f64>,
    /// True kinematics.
    geometry: Mecanum,
    /// The four wheels, FL, FR, BL, BR.
    wheels: [Wheel; 4],
    /// PWM currently applied to each wheel (the ports mapped onto wheels).
    pwm: [i16; 4],
    /// Fractional body velocity loss (forward, strafe, yaw).
    slip: [f64; 3],
    /// Random slip, one correlated noise per body axis.
    slip_noise: [OuNoise; 3],
    /// Random slip magnitude (fraction).
    slip_sigma: f64,
    /// Wheel speed noise (fraction).
    speed_noise: f64,
    /// `saturation / (1 - saturation)` of the PWM curve.
    saturation_c: f64,
    /// Gain lost per second of running (battery sag), fraction.
    sag_per_s: f64,
    /// The patch of higher slip, if any.
    rug: Option<Rug>,
    /// True pose.
    pose: Pose2,
    /// True body velocity over the last step.
    twist: Twist,
    /// Whether the footprint is touching something (a collision is counted when this
    /// turns true, not at every step spent pushing).
    in_contact: bool,
    /// Every collision so far.
    collisions: Vec<CollisionEvent>,
}

impl Physics {
    /// The robot at `start` in `world`. Fails when the footprint there is not free.
    pub fn new(
        params: &SimParams,
        robot: &Robot,
        world: &World,
        start: Pose2,
    ) -> Result<Self, super::SimError> {
        let wheels = std::array::from_fn(|i| Wheel {
            truth: params.wheels[i],
            speed: 0.0,
            noise: OuNoise::new(
                params.noise_correlation,
                noise::rng(params.seed, NoiseSource::Wheel(i as u8)),
            ),
            turning: false,
        });
        let mut slip_rng = noise::rng(params.seed, NoiseSource::Slip);
        let slip_noise = std::array::from_fn(|_| {
            let seed: u64 = rand::Rng::gen(&mut slip_rng);
            OuNoise::new(
                params.noise_correlation,
                rand::SeedableRng::seed_from_u64(seed),
            )
        });
        let p = Physics {
            world: world.clone(),
            footprint: Vector2::new(robot.length, robot.width),
            geometry: Mecanum {
                wheel_radius: params.wheel_radius,
                lever: params.half_length + params.half_width,
            },
            wheels,
            pwm: [0; 4],
            slip: params.slip,
            slip_noise,
            slip_sigma: params.slip_noise,
            speed_noise: params.speed_noise,
            saturation_c: params.saturation / (1.0 - params.saturation),
            sag_per_s: params.battery_sag / HOUR,
            rug: params.rug,
            pose: start,
            twist: Twist::default(),
            in_contact: false,
            collisions: Vec::new(),
        };
        if !start.is_finite() {
            return Err(super::SimError::StartPose {
                pose: start,
                reason: "not finite",
            });
        }
        if p.obstruction(&start).is_some() {
            return Err(super::SimError::StartPose {
                pose: start,
                reason: "the footprint there overlaps a wall or an obstacle",
            });
        }
        Ok(p)
    }

    /// Apply on-wire PWM (what each wheel's port receives; the mounting sign turns it
    /// into forward or backward rotation) to the wheels FL, FR, BL, BR, clamped to +-255.
    pub fn set_wheel_pwm(&mut self, pwm: [i16; 4]) {
        self.pwm = pwm.map(|p| p.clamp(-PWM_LIMIT, PWM_LIMIT));
    }

    /// The on-wire PWM the wheels are getting.
    pub fn wheel_pwm(&self) -> [i16; 4] {
        self.pwm
    }

    /// Forward wheel speeds, rad/s.
    pub fn wheel_speeds(&self) -> [f64; 4] {
        self.wheels.each_ref().map(|w| w.speed)
    }

    /// The true pose.
    pub fn pose(&self) -> Pose2 {
        self.pose
    }

    /// The true body velocity over the last step.
    pub fn twist(&self) -> Twist {
        self.twist
    }

    /// Place the robot (ground truth reset, e.g. at the start of an experiment).
    pub fn set_pose(&mut self, pose: Pose2) -> Result<(), super::SimError> {
        if !pose.is_finite() || self.obstruction(&pose).is_some() {
            return Err(super::SimError::StartPose {
                pose,
                reason: "not a free pose for the footprint",
            });
        }
        self.pose = pose;
        self.in_contact = false;
        Ok(())
    }

    /// Every collision so far.
    pub fn collisions(&self) -> &[CollisionEvent] {
        &self.collisions
    }

    /// The true kinematics.
    pub fn geometry(&self) -> Mecanum {
        self.geometry
    }

    /// The footprint at `pose`.
    pub fn footprint_at(&self, pose: &Pose2) -> Rect {
        Rect::new(pose.translation(), self.footprint, pose.yaw)
    }

    /// What the footprint at `pose` overlaps, if anything.
    pub fn obstruction(&self, pose: &Pose2) -> Option<Obstruction> {
        let fp = self.footprint_at(pose);
        let (lo, hi) = fp.aabb();
        if lo.x < 0.0 || lo.y < 0.0 || hi.x > self.world.width || hi.y > self.world.height {
            return Some(Obstruction::Wall);
        }
        self.world
            .obstacles
            .iter()
            .position(|o| o.intersects(&fp))
            .map(Obstruction::Obstacle)
    }

    /// Advance by one step of `dt` seconds ending at `t_end`.
    pub fn step(&mut self, dt: f64, t_end: Time) {
        let curve = Curve {
            c: self.saturation_c,
            sag: (1.0 - self.sag_per_s * t_end).max(MIN_SAG_FACTOR),
        };
        let mut w = [0.0; 4];
        for (i, wheel) in self.wheels.iter_mut().enumerate() {
            // The rim speed is the true radius's: scale onto the nominal-radius model.
            w[i] = wheel.step(self.pwm[i], dt, self.speed_noise, curve)
                * (1.0 + wheel.truth.radius_error);
        }
        let k = self.geometry.forward(&w);
        let on_rug = self
            .rug
            .filter(|r| r.contains(self.pose.x, self.pose.y))
            .map(|r| r.slip);
        let s: [f64; 3] = std::array::from_fn(|i| {
            let n = self.slip_noise[i].step(dt);
            let slip = (self.slip[i] + on_rug.map_or(0.0, |r| r[i])).min(MAX_SLIP);
            (1.0 - slip + self.slip_sigma * n).clamp(0.0, 1.0)
        });
        let body = Twist::new(k.vx * s[0], k.vy * s[1], k.wz * s[2]);
        let next = integrate(&self.pose, &body, dt);
        match self.obstruction(&next) {
            None => {
                self.pose = next;
                self.twist = body;
                self.in_contact = false;
            }
            Some(with) => {
                // Move as far as the footprint is free; then, for the rest of the step,
                // keep only the motion that does not push into what it touches.
                let (lo, hi) = self.free_fraction(&self.pose, &body, dt);
                let mut reached = integrate(&self.pose, &body, dt * lo);
                let touching = integrate(&self.pose, &body, dt * hi);
                let slide = self.project_on_contacts(&reached, &touching, &body);
                let rest = dt * (1.0 - lo);
                let (s_lo, _) = self.free_fraction(&reached, &slide, rest);
                reached = integrate(&reached, &slide, rest * s_lo);
                let k = rest * s_lo / dt;
                self.twist = Twist::new(
                    body.vx * lo + slide.vx * k,
                    body.vy * lo + slide.vy * k,
                    body.wz * lo + slide.wz * k,
                );
                self.pose = reached;
                if !self.in_contact {
                    self.in_contact = true;
                    let ev = CollisionEvent {
                        time: t_end,
                        pose: reached,
                        with,
                    };
                    tracing::warn!(
                        time = ev.time,
                        x = ev.pose.x,
                        y = ev.pose.y,
                        yaw = ev.pose.yaw,
                        with = ?ev.with,
                        "sim: collision"
                    );
                    self.collisions.push(ev);
                }
            }
        }
    }

    /// How far along `body` for `dt` from `from` the footprint stays free: the last
    /// free and the first obstructed fraction of the step, found by bisection.
    fn free_fraction(&self, from: &Pose2, body: &Twist, dt: f64) -> (f64, f64) {
        if self.obstruction(&integrate(from, body, dt)).is_none() {
            return (1.0, 1.0);
        }
        let (mut lo, mut hi) = (0.0, 1.0);
        for _ in 0..CONTACT_BISECTIONS {
            let mid = 0.5 * (lo + hi);
            if self.obstruction(&integrate(from, body, dt * mid)).is_some() {
                hi = mid;
            } else {
                lo = mid;
            }
        }
        (lo, hi)
    }

    /// Where the footprint at `pose` overlaps walls or obstacles: each penetrating
    /// point and the unit direction (map) that takes it out.
    pub fn contacts(&self, pose: &Pose2) -> Vec<Contact> {
        let fp = self.footprint_at(pose);
        let mut out = Vec::new();
        let (w, h) = (self.world.width, self.world.height);
        for c in fp.corners() {
            for (inside, n) in [
                (c.x < 0.0, Vector2::new(1.0, 0.0)),
                (c.x > w, Vector2::new(-1.0, 0.0)),
                (c.y < 0.0, Vector2::new(0.0, 1.0)),
                (c.y > h, Vector2::new(0.0, -1.0)),
            ] {
                if inside {
                    out.push(Contact {
                        point: c,
                        normal: n,
                    });
                }
            }
        }
        for o in &self.world.obstacles {
            // Robot corners inside the obstacle leave through its nearest face...
            for c in fp.corners() {
                if o.contains(c) {
                    out.push(Contact {
                        point: c,
                        normal: nearest_face_normal(o, c),
                    });
                }
            }
            // ...and obstacle corners inside the robot leave through the robot's.
            for c in o.corners() {
                if fp.contains(c) {
                    out.push(Contact {
                        point: c,
                        normal: -nearest_face_normal(&fp, c),
                    });
                }
            }
        }
        out
    }

    /// `body` (a twist at `at`) less its components that push into the contacts found
    /// at `touching` (the same motion just past contact): each contact point's
    /// velocity along its normal is made non-negative, removing the least motion in
    /// the kinetic-energy metric of a uniform rectangle (a frictionless contact).
    fn project_on_contacts(&self, at: &Pose2, touching: &Pose2, body: &Twist) -> Twist {
        let contacts = self.contacts(touching);
        if contacts.is_empty() {
            // Overlap without a penetrating corner (edges crossing): just stop.
            return Twist::default();
        }
        let (s, c) = at.yaw.sin_cos();
        let mut xi = [
            c * body.vx - s * body.vy,
            s * body.vx + c * body.vy,
            body.wz,
        ];
        // Inverse metric: 1 for translation, 1 / radius of gyration² for rotation.
        let gyration2 = (self.footprint.x.powi(2) + self.footprint.y.powi(2)) / 12.0;
        let inv_m = [1.0, 1.0, 1.0 / gyration2];
        for _ in 0..CONTACT_SWEEPS {
            for ct in &contacts {
                let r = ct.point - at.translation();
                let g = [
                    ct.normal.x,
                    ct.normal.y,
                    r.x * ct.normal.y - r.y * ct.normal.x,
                ];
                let gv: f64 = (0..3).map(|k| g[k] * xi[k]).sum();
                if gv < 0.0 {
                    let gmg: f64 = (0..3).map(|k| g[k] * g[k] * inv_m[k]).sum();
                    if gmg > 0.0 {
                        for k in 0..3 {
                            xi[k] -= gv / gmg * inv_m[k] * g[k];
                        }
                    }
                }
            }
        }
        Twist::new(c * xi[0] + s * xi[1], -s * xi[0] + c * xi[1], xi[2])
    }

    /// Truth at the end of the last step.
    pub fn truth(&self, time: Time) -> TruthSample {
        TruthSample {
            time,
            pose: self.pose,
            twist: self.twist,
        }
    }
}

/// One point where the footprint touches a wall or an obstacle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Contact {
    /// The penetrating point (a footprint or an obstacle corner), map, m.
    pub point: Vector2<f64>,
    /// Unit direction (map) in which the robot moves that point out of contact.
    pub normal: Vector2<f64>,
}

/// Outward normal (map) of the face of `r` nearest to the point `p` inside it.
fn nearest_face_normal(r: &Rect, p: Vector2<f64>) -> Vector2<f64> {
    let q = r.pose().inverse_transform_point(p);
    let h = r.half();
    let local = if h.x - q.x.abs() < h.y - q.y.abs() {
        Vector2::new(q.x.signum(), 0.0)
    } else {
        Vector2::new(0.0, q.y.signum())
    };
    let (s, c) = r.yaw.sin_cos();
    Vector2::new(c * local.x - s * local.y, s * local.x + c * local.y)
}

/// Exact SE(2) integration of a constant body twist over `dt`.
pub fn integrate(pose: &Pose2, t: &Twist, dt: f64) -> Pose2 {
    let th = t.wz * dt;
    let (dx, dy) = (t.vx * dt, t.vy * dt);
    // V(th) = [sin th / th, -(1 - cos th)/th; (1 - cos th)/th, sin th / th]
    let (a, b) = if th.abs() < 1e-9 {
        (1.0 - th * th / 6.0, th / 2.0)
    } else {
        (th.sin() / th, (1.0 - th.cos()) / th)
    };
    pose.compose(&Pose2::new(a * dx - b * dy, b * dx + a * dy, th))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::settings::Section;
    use crate::sim::RawSim;

    fn world() -> World {
        crate::world::RawWorld {
            width: 2.0,
            height: 2.0,
            tag_size: 0.16,
            tag_height: 0.12,
            obstacles: vec![],
            tags: vec![],
        }
        .validate()
        .unwrap()
    }

    #[test]
    fn integrate_arc_matches_circle() {
        let p = integrate(
            &Pose2::identity(),
            &Twist::new(1.0, 0.0, 1.0),
            std::f64::consts::PI,
        );
        assert!((p.x).abs() < 1e-9 && (p.y - 2.0).abs() < 1e-9);
    }

    #[test]
    fn deadband_then_linear() {
        let params = RawSim::default().validate().unwrap();
        let robot = crate::world::RawRobot::default().validate().unwrap();
        let ph = Physics::new(&params, &robot, &world(), Pose2::new(1.0, 1.0, 0.0)).unwrap();
        let w = &ph.wheels[1];
        // The linear curve (no saturation, fresh battery): deadband, then gain.
        let linear = Curve { c: 0.0, sag: 1.0 };
        assert_eq!(w.steady_speed(38, linear), 0.0);
        assert_eq!(w.steady_speed(-30, linear), 0.0);
        let g = params.wheels[1].gain;
        assert!((w.steady_speed(138, linear) - 100.0 * g).abs() < 1e-12);
        assert!((w.steady_speed(1000, linear) - (255.0 - 38.0) * g).abs() < 1e-12);
    }

    fn physics_with(extra: &str) -> (SimParams, Physics) {
        let raw: RawSim = toml::from_str(extra).unwrap();
        let params = raw.validate().unwrap();
        let robot = crate::world::RawRobot::default().validate().unwrap();
        let ph = Physics::new(&params, &robot, &world(), Pose2::new(1.0, 1.0, 0.0)).unwrap();
        (params, ph)
    }

    /// Steady wheel speeds (mean over 2 s after 1 s of settling) under `pwm`.
    fn settled_speeds(ph: &mut Physics, pwm: [i16; 4]) -> [f64; 4] {
        ph.set_wheel_pwm(pwm);
        let dt = 1.0 / 400.0;
        let mut t = 0.0;
        for _ in 0..400 {
            t += dt;
            ph.step(dt, t);
        }
        let mut sum = [0.0; 4];
        for _ in 0..800 {
            t += dt;
            ph.step(dt, t);
            for (s, w) in sum.iter_mut().zip(ph.wheel_speeds()) {
                *s += w / 800.0;
            }
        }
        sum
    }

    #[test]
    fn the_pwm_curve_saturates_towards_full_pwm() {
        let (p, ph) = physics_with("saturation = 0.2\nbattery_sag = 0.0\n");
        let w = &ph.wheels[1];
        let curve = Curve {
            c: ph.saturation_c,
            sag: 1.0,
        };
        let g = p.wheels[1].gain;
        let db = p.wheels[1].deadband;
        let full = w.steady_speed(255, curve);
        assert!((full - 0.8 * g * (255.0 - db)).abs() < 1e-9, "{full}");
        // Concave: each step of 20 PWM adds less speed than the one before.
        let v: Vec<f64> = (0..8)
            .map(|k| w.steady_speed(100 + 20 * k, curve))
            .collect();
        for d in v.windows(3) {
            assert!(d[1] > d[0] && d[2] - d[1] < d[1] - d[0], "{v:?}");
        }
        // Near the deadband it is the linear gain.
        let small = w.steady_speed((db + 2.0) as i16, curve);
        assert!((small / (2.0 * g) - 1.0).abs() < 0.02, "{small}");
    }

    #[test]
    fn reverse_gain_makes_each_wheel_asymmetric() {
        let (p, ph) = physics_with("saturation = 0.0\nreverse_gain = [0.8, 1.2, 1.0, 1.0]\n");
        let curve = Curve { c: 0.0, sag: 1.0 };
        for i in 0..2 {
            let w = &ph.wheels[i];
            // PWM on the wire: the mounting sign maps it onto wheel rotation.
            let fwd = w.steady_speed((150.0 * p.wheels[i].sign) as i16, curve);
            let rev = w.steady_speed((-150.0 * p.wheels[i].sign) as i16, curve);
            assert!(fwd > 0.0 && rev < 0.0);
            let want = p.wheels[i].reverse_gain;
            assert!((-rev / fwd - want).abs() < 1e-12, "wheel {i}: {fwd} {rev}");
        }
    }

    #[test]
    fn a_stopped_wheel_needs_the_breakaway_a_turning_one_only_the_deadband() {
        let (p, mut ph) = physics_with(
            "deadband = [40.0, 40.0, 40.0, 40.0]\nbreakaway = [60.0, 60.0, 60.0, 60.0]\n",
        );
        // PWM 50 (between deadband and breakaway) on a stopped wheel: it stays still.
        let at50 = p.wheels.map(|w| (50.0 * w.sign) as i16);
        assert_eq!(settled_speeds(&mut ph, at50), [0.0; 4]);
        assert_eq!(ph.pose(), Pose2::new(1.0, 1.0, 0.0), "no creep");
        // Started with 80, then back to 50: it keeps turning.
        settled_speeds(&mut ph, p.wheels.map(|w| (80.0 * w.sign) as i16));
        let running = settled_speeds(&mut ph, at50);
        for (i, v) in running.iter().enumerate() {
            let want = p.wheels[i].gain * 10.0;
            assert!(*v > 0.5 * want, "wheel {i} kept turning: {running:?}");
        }
        // Stopped (PWM 0), it is held again: 50 does not restart it.
        settled_speeds(&mut ph, [0; 4]);
        assert_eq!(settled_speeds(&mut ph, at50), [0.0; 4]);
    }

    #[test]
    fn battery_sag_lowers_the_gains_over_the_run() {
        let (p, ph) = physics_with("saturation = 0.0\nbattery_sag = 0.1\n");
        let w = &ph.wheels[1];
        let pwm = (150.0 * p.wheels[1].sign) as i16;
        let at = |t: f64| {
            let curve = Curve {
                c: 0.0,
                sag: (1.0 - ph.sag_per_s * t).max(MIN_SAG_FACTOR),
            };
            w.steady_speed(pwm, curve)
        };
        assert!((at(3600.0) / at(0.0) - 0.9).abs() < 1e-12);
        assert!((at(1800.0) / at(0.0) - 0.95).abs() < 1e-12);
    }

    /// Mean body twist (vx) over `secs` of full-forward PWM from `start`.
    fn mean_vx(ph: &mut Physics, p: &SimParams, start: Pose2, secs: f64) -> f64 {
        ph.set_pose(start).unwrap();
        ph.set_wheel_pwm(p.wheels.map(|w| (160.0 * w.sign) as i16));
        let dt = 1.0 / 400.0;
        let n = (secs / dt) as usize;
        let mut t = 0.0;
        let mut sum = 0.0;
        for k in 0..n {
            t += dt;
            ph.step(dt, t);
            // The second half: the wheel lags (<= 0.12 s) have settled.
            if k >= n / 2 {
                sum += ph.twist().vx;
            }
        }
        sum / (n - n / 2) as f64
    }

    #[test]
    fn wheel_radius_errors_scale_each_wheels_rim_speed() {
        let (p, mut ph) = physics_with(
            "radius_error = [0.0, 0.0, 0.0, 0.0]\nslip_noise = 0.0\nspeed_noise = 0.0\n",
        );
        let base = mean_vx(&mut ph, &p, Pose2::new(0.3, 1.0, 0.0), 1.6);
        let (p2, mut ph2) = physics_with(
            "radius_error = [0.05, 0.05, 0.05, 0.05]\nslip_noise = 0.0\nspeed_noise = 0.0\n",
        );
        let bigger = mean_vx(&mut ph2, &p2, Pose2::new(0.3, 1.0, 0.0), 1.6);
        assert!((bigger / base - 1.05).abs() < 1e-6, "{base} {bigger}");
    }

    #[test]
    fn the_true_geometry_sets_the_kinematics() {
        let quiet = "slip_noise = 0.0\nspeed_noise = 0.0\n";
        let nominal =
            format!("{quiet}wheel_radius = 0.03\nhalf_length = 0.066\nhalf_width = 0.056\n");
        let off =
            format!("{quiet}wheel_radius = 0.0306\nhalf_length = 0.0672\nhalf_width = 0.0551\n");
        let (p, mut a) = physics_with(&nominal);
        let (_, mut b) = physics_with(&off);
        // Forward: the rim speed scales with the radius.
        let (va, vb) = (
            mean_vx(&mut a, &p, Pose2::new(0.3, 1.0, 0.0), 1.6),
            mean_vx(&mut b, &p, Pose2::new(0.3, 1.0, 0.0), 1.6),
        );
        assert!((vb / va - 1.02).abs() < 1e-6, "{va} {vb}");
        // Turning in place: the yaw rate scales with radius / (half length + half width).
        let turn = |ph: &mut Physics| {
            ph.set_pose(Pose2::new(1.0, 1.0, 0.0)).unwrap();
            let pwm = [-150.0, 150.0, -150.0, 150.0];
            ph.set_wheel_pwm(std::array::from_fn(|i| (pwm[i] * p.wheels[i].sign) as i16));
            let dt = 1.0 / 400.0;
            let mut sum = 0.0;
            for k in 0..640 {
                ph.step(dt, 10.0 + k as f64 * dt);
                if k >= 320 {
                    sum += ph.twist().wz;
                }
            }
            sum / 320.0
        };
        let (wa, wb) = (turn(&mut a), turn(&mut b));
        let want = (0.0306 / 0.03) * (0.122 / 0.1223);
        assert!((wb / wa - want).abs() < 1e-3, "{wa} {wb} vs {want}");
    }

    #[test]
    fn the_rug_slips_more_than_the_floor() {
        let extra = "slip_noise = 0.0\nspeed_noise = 0.0\nslip = [0.04, 0.1, 0.06]\n\
                     rug = [0.0, 1.2, 2.0, 2.0]\nrug_slip = [0.2, 0.1, 0.1]\n";
        let (p, mut ph) = physics_with(extra);
        // Along y = 0.5 (off the rug) and y = 1.6 (on it), 1.6 s forward.
        let off = mean_vx(&mut ph, &p, Pose2::new(0.3, 0.5, 0.0), 1.6);
        let on = mean_vx(&mut ph, &p, Pose2::new(0.3, 1.6, 0.0), 1.6);
        let want = (1.0 - 0.24) / (1.0 - 0.04);
        assert!((on / off - want).abs() < 2e-3, "off {off}, on {on}");
    }

    #[test]
    fn rejects_blocked_start() {
        let params = RawSim::default().validate().unwrap();
        let robot = crate::world::RawRobot::default().validate().unwrap();
        assert!(Physics::new(&params, &robot, &world(), Pose2::new(0.01, 1.0, 0.0)).is_err());
        assert!(Physics::new(&params, &robot, &world(), Pose2::new(f64::NAN, 1.0, 0.0)).is_err());
    }
}
