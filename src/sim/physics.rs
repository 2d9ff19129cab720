//! Robot physics: port PWM -> wheel speed (per-wheel gain, deadband, first-order lag,
//! correlated noise) -> mecanum forward kinematics (the drive's `Mecanum` with the true geometry) -> slip -> pose, integrated at a
//! fixed rate, with footprint-rectangle collisions against walls and obstacles that
//! are detected, counted, logged and never passed through. A robot in contact keeps
//! the part of its motion that does not push into what it touches (frictionless
//! contact: the twist is projected onto the non-penetrating directions), so it can
//! slide along, turn and back away from a wall.

use super::config::{SimParams, WheelTruth};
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
}

impl Wheel {
    /// Steady-state forward speed for a port PWM: zero in the deadband, then linear.
    fn steady_speed(&self, pwm: i16) -> f64 {
        let p = f64::from(pwm.clamp(-PWM_LIMIT, PWM_LIMIT));
        let excess = p.abs() - self.truth.deadband;
        if excess <= 0.0 {
            0.0
        } else {
            self.truth.sign * p.signum() * self.truth.gain * excess
        }
    }

    fn step(&mut self, pwm: i16, dt: f64, noise_frac: f64) -> f64 {
        let n = self.noise.step(dt);
        let target = self.steady_speed(pwm) * (1.0 + noise_frac * n);
        let alpha = if self.truth.time_constant > 0.0 {
            1.0 - (-dt / self.truth.time_constant).exp()
        } else {
            1.0
        };
        self.speed += (target - self.speed) * alpha;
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
        let mut w = [0.0; 4];
        for (i, wheel) in self.wheels.iter_mut().enumerate() {
            w[i] = wheel.step(self.pwm[i], dt, self.speed_noise);
        }
        let k = self.geometry.forward(&w);
        let s: [f64; 3] = std::array::from_fn(|i| {
            let n = self.slip_noise[i].step(dt);
            (1.0 - self.slip[i] + self.slip_sigma * n).clamp(0.0, 1.0)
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
        assert_eq!(w.steady_speed(38), 0.0);
        assert_eq!(w.steady_speed(-30), 0.0);
        let g = params.wheels[1].gain;
        assert!((w.steady_speed(138) - 100.0 * g).abs() < 1e-12);
        assert!((w.steady_speed(1000) - (255.0 - 38.0) * g).abs() < 1e-12);
    }

    #[test]
    fn rejects_blocked_start() {
        let params = RawSim::default().validate().unwrap();
        let robot = crate::world::RawRobot::default().validate().unwrap();
        assert!(Physics::new(&params, &robot, &world(), Pose2::new(0.01, 1.0, 0.0)).is_err());
        assert!(Physics::new(&params, &robot, &world(), Pose2::new(f64::NAN, 1.0, 0.0)).is_err());
    }
}
