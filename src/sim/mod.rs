//! The simulator: world, robot physics, rendered camera, virtual MegaPi, simulated clock.
//! Its truth differs from every model the runtime holds: motors, geometry, floor,
//! camera (intrinsics, mount, timing, losses), detections, where the robot is put
//! down ([`Simulator::place_robot`]) and where the tags really are (the surveyed
//! `[world]` poses plus errors: [`Simulator::true_tags`]).
//!
//! [`Simulator`] is stepped by its caller (the lock-step runner calls
//! [`Simulator::advance_to`]; the threaded `roomba sim` paces it against the monotonic
//! clock with a [`Pacer`]). It owns a [`SimClock`] that every other stage reads, so
//! time moves only when the simulation does.
//!
//! Lock-step use: `Simulator::new(&config)`, `attach_megapi(None)` (hand the returned
//! path to the real serial driver), `attach_camera(&camera_model)`; then per cycle
//! `advance_to(t)`, `take_frames()` (rendered mode, for the vision stage) or
//! `take_detections()` (fast mode), and the driver's `tick(sim.now())`. Ground truth:
//! `truth()`, `true_tags()`, `collisions()`.

pub mod camera;
mod config;
pub mod detections;
pub mod megapi;
mod noise;
mod physics;
pub mod randomize;
pub mod timing;

pub use config::{
    CameraMode, CameraTruth, DetectionTruth, FaultParams, PlacementTruth, RawFaults, RawSim, Rug,
    SimParams, WheelTruth, OFF_UNTIL_THE_RUNTIME_COPES,
};
pub use noise::{NoiseSource, OuNoise};
pub use physics::{
    integrate, CollisionEvent, Contact, Obstruction, Physics, TruthSample, PWM_LIMIT,
};

use crate::drive::megapi::Frame;
use crate::geometry::Pose2;
use crate::msg::TagDetections;
use crate::msg::WheelPwm;
use crate::time::Stamped;
use crate::time::{Clock, SimClock, Time};
use crate::vision::CameraModel;
use crate::vision::VisionParams;
use crate::world::{Robot, TagPlacement, World};
use camera::{SimCamera, SimFrame};
use megapi::{BoardEvent, VirtualMegaPi};
use std::path::{Path, PathBuf};

/// Errors of the simulator.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// The robot cannot be placed there.
    #[error("sim: cannot place the robot at ({:.3}, {:.3}, {:.3}): {reason}", pose.x, pose.y, pose.yaw)]
    StartPose {
        /// The pose asked for.
        pose: Pose2,
        /// Why not.
        reason: &'static str,
    },
    /// A time that is not finite was asked for.
    #[error("sim: cannot advance to t = {0} s")]
    BadTime(f64),
    /// A port the robot has no wheel on.
    #[error("sim: no wheel on MegaPi port {0}")]
    NoSuchPort(u8),
    /// The pseudo-terminal could not be created or configured.
    #[error("sim: virtual MegaPi pty: {0}")]
    Pty(String),
    /// The virtual board did not read what the driver wrote in time.
    #[error("sim: virtual MegaPi read {received} of {sent} bytes within {timeout:?}")]
    BoardStuck {
        /// Bytes the board read.
        received: u64,
        /// Bytes the driver wrote.
        sent: u64,
        /// How long it was given (wall time).
        timeout: std::time::Duration,
    },
    /// Rendering or synthesising camera output failed (OpenCV, tag bitmaps).
    #[error("sim: camera: {0}")]
    Render(String),
    /// The stable link to the pty could not be made.
    #[error("sim: virtual MegaPi link {}: {source}", path.display())]
    Link {
        /// The link path.
        path: std::path::PathBuf,
        /// Why.
        source: std::io::Error,
    },
}

/// The simulated robot in its world, stepped by its caller.
#[derive(Debug)]
pub struct Simulator {
    /// Validated `[sim]`.
    params: SimParams,
    /// `[vision]`: fast mode measures its synthetic corners with these settings.
    vision: crate::vision::VisionParams,
    /// The world (room, obstacles, true tags).
    world: World,
    /// Simulated time; clones handed to the stages all see it.
    clock: SimClock,
    /// Physics steps taken (time is `steps * dt`, exact).
    steps: u64,
    /// Physics step in nanoseconds (the clock's unit).
    dt_nanos: u64,
    /// The robot body.
    physics: Physics,
    /// Ground truth at every physics step.
    truth: Vec<TruthSample>,
    /// PWM by MegaPi port (index = port), as the board holds it.
    port_pwm: [i16; 16],
    /// The virtual MegaPi on its pty, when attached.
    board: Option<VirtualMegaPi>,
    /// Frames for ports no wheel is wired to (a wiring mismatch worth reporting).
    unknown_port_frames: u64,
    /// The camera, when attached.
    camera: Option<SimCamera>,
}

impl Simulator {
    /// A simulator of `world` and the robot body `robot`, the truth as `params` says,
    /// the rendered camera as `vision` detects (tag family), with the robot at
    /// `[sim] start_pose`.
    pub fn new(
        params: &SimParams,
        world: &World,
        robot: &Robot,
        vision: &VisionParams,
    ) -> Result<Self, SimError> {
        let params = params.clone();
        let [x, y, yaw] = params.start_pose;
        let start = Pose2::new(x, y, yaw);
        let physics = Physics::new(&params, robot, world, start)?;
        let world = &surveyed_off(world, &params);
        let dt_nanos = (params.dt() * 1e9).round() as u64;
        let mut sim = Simulator {
            params,
            vision: vision.clone(),
            world: world.clone(),
            clock: SimClock::new(),
            steps: 0,
            dt_nanos,
            physics,
            truth: Vec::new(),
            port_pwm: [0; 16],
            board: None,
            unknown_port_frames: 0,
            camera: None,
        };
        sim.truth.push(sim.physics.truth(0.0));
        Ok(sim)
    }

    /// [`Simulator::sync_megapi`] for a lock-step runner: an error when a plugged board
    /// has not read all `sent` bytes within `timeout` (an unplugged one reads nothing).
    pub fn require_synced(
        &mut self,
        sent: u64,
        timeout: std::time::Duration,
    ) -> Result<(), SimError> {
        if self.sync_megapi(sent, timeout) {
            return Ok(());
        }
        match self.board.as_ref() {
            Some(board) if board.is_plugged() => Err(SimError::BoardStuck {
                received: board.stats().bytes_received,
                sent,
                timeout,
            }),
            _ => Ok(()),
        }
    }

    /// The simulated clock (clone it for the stages).
    pub fn clock(&self) -> SimClock {
        self.clock.clone()
    }

    /// Simulated time now, s.
    pub fn now(&self) -> Time {
        self.clock.now()
    }

    /// Validated parameters.
    pub fn params(&self) -> &SimParams {
        &self.params
    }

    /// The world.
    pub fn world(&self) -> &World {
        &self.world
    }

    /// The physics step, s.
    pub fn dt(&self) -> f64 {
        self.dt_nanos as f64 * 1e-9
    }

    /// Set a MegaPi port's PWM, as a decoded DC-motor-run frame does.
    pub fn set_port_pwm(&mut self, port: u8, pwm: i16) -> Result<(), SimError> {
        let i = self
            .params
            .wheels
            .iter()
            .position(|w| w.port == port)
            .ok_or(SimError::NoSuchPort(port))?;
        let pwm = pwm.clamp(-PWM_LIMIT, PWM_LIMIT);
        self.port_pwm[usize::from(port)] = pwm;
        let mut wheels = self.physics.wheel_pwm();
        wheels[i] = pwm;
        self.physics.set_wheel_pwm(wheels);
        Ok(())
    }

    /// Stop every motor (the board's reset).
    pub fn stop_all(&mut self) {
        self.port_pwm = [0; 16];
        self.physics.set_wheel_pwm([0; 4]);
    }

    /// Set the wheels' physical PWM (positive rolls the wheel forward, the drive's
    /// `WheelPwm` convention) in the order FL, FR, BL, BR, through the true wiring and
    /// mounting signs; for tests and experiments that bypass the serial link.
    pub fn set_wheel_pwm(&mut self, pwm: WheelPwm) {
        let mut wire = [0i16; 4];
        for (i, (w, p)) in self.params.wheels.iter().zip(pwm.0).enumerate() {
            let p = p.clamp(-PWM_LIMIT, PWM_LIMIT);
            wire[i] = if w.sign < 0.0 { -p } else { p };
            self.port_pwm[usize::from(w.port)] = wire[i];
        }
        self.physics.set_wheel_pwm(wire);
    }

    /// PWM held on `port`.
    pub fn port_pwm(&self, port: u8) -> i16 {
        self.port_pwm.get(usize::from(port)).copied().unwrap_or(0)
    }

    /// Attach a virtual MegaPi on a pseudo-terminal; returns the path the serial
    /// driver opens (`link`, or a fresh temp path). Polled at every physics step.
    pub fn attach_megapi(&mut self, link: Option<&Path>) -> Result<PathBuf, SimError> {
        let board = VirtualMegaPi::new(&self.params.faults, self.params.seed, link)?;
        let path = board.path().to_path_buf();
        self.board = Some(board);
        Ok(path)
    }

    /// The virtual MegaPi, when attached (fault injection: `unplug`/`plug`; stats).
    pub fn megapi(&mut self) -> Option<&mut VirtualMegaPi> {
        self.board.as_mut()
    }

    /// Frames the board got for ports no wheel is wired to.
    pub fn unknown_port_frames(&self) -> u64 {
        self.unknown_port_frames
    }

    /// Poll the board now and apply what it decoded (also done at every step).
    pub fn poll_megapi(&mut self) {
        let now = self.now();
        let Some(board) = self.board.as_mut() else {
            return;
        };
        for ev in board.poll(now) {
            match ev {
                BoardEvent::Booted | BoardEvent::Frame(Frame::Reset) => self.stop_all(),
                BoardEvent::Frame(Frame::MotorRun { port, speed }) => {
                    if self.set_port_pwm(port, speed).is_err() {
                        self.unknown_port_frames += 1;
                        tracing::warn!(port, speed, "sim: MegaPi motor run for an unwired port");
                    }
                }
                BoardEvent::Frame(other) => {
                    tracing::debug!(?other, "sim: MegaPi frame ignored (no such device)");
                }
            }
        }
    }

    /// Attach the camera `camera` (intrinsics, distortion, mount: `calib/camera.toml`)
    /// in the `[sim] camera` mode; it captures from the first step on.
    pub fn attach_camera(&mut self, camera: &CameraModel) -> Result<(), SimError> {
        let mut cam = SimCamera::new(&self.params, camera, &self.world, &self.vision)?;
        cam.tick(self.steps * self.dt_nanos, &self.truth)?;
        self.camera = Some(cam);
        Ok(())
    }

    /// The camera, when attached.
    pub fn camera(&mut self) -> Option<&mut SimCamera> {
        self.camera.as_mut()
    }

    /// Frames (rendered mode) delivered by now: capture time in the stamp, delivered
    /// `[sim] delay` after it. Empty without a camera or in fast mode.
    pub fn take_frames(&mut self) -> Vec<Stamped<SimFrame>> {
        let now = self.now();
        self.camera
            .as_mut()
            .map(|c| c.take_frames(now))
            .unwrap_or_default()
    }

    /// Detections (fast mode) delivered by now, stamped with their capture time.
    pub fn take_detections(&mut self) -> Vec<Stamped<TagDetections>> {
        let now = self.now();
        self.camera
            .as_mut()
            .map(|c| c.take_detections(now))
            .unwrap_or_default()
    }

    /// Poll the MegaPi until it has received `total` bytes since it was attached, or
    /// `timeout` of wall time has passed; returns whether they all arrived. The pty
    /// hands bytes over asynchronously (the kernel's flip-buffer work), so a lock-step
    /// runner that knows how much it wrote calls this to act on exactly those bytes at
    /// this simulated instant, independent of scheduling. Without a board: `true`.
    pub fn sync_megapi(&mut self, total: u64, timeout: std::time::Duration) -> bool {
        let start = std::time::Instant::now();
        loop {
            self.poll_megapi();
            let Some(board) = self.board.as_ref() else {
                return true;
            };
            if !board.is_plugged() || board.stats().bytes_received >= total {
                return board.stats().bytes_received >= total;
            }
            if start.elapsed() > timeout {
                return false;
            }
            std::thread::yield_now();
        }
    }

    /// One physics step: poll the MegaPi, integrate, capture if a frame is due.
    pub fn step(&mut self) -> Result<(), SimError> {
        self.poll_megapi();
        self.steps += 1;
        let nanos = self.steps * self.dt_nanos;
        let t = nanos as f64 * 1e-9;
        self.physics.step(self.dt(), t);
        self.clock.set(t);
        self.truth.push(self.physics.truth(t));
        if let Some(cam) = self.camera.as_mut() {
            cam.tick(nanos, &self.truth)?;
        }
        Ok(())
    }

    /// Step until simulated time reaches `t` (to the physics step at or before it).
    pub fn advance_to(&mut self, t: Time) -> Result<(), SimError> {
        if !t.is_finite() {
            return Err(SimError::BadTime(t));
        }
        let target = (t.max(0.0) * 1e9).round() as u64;
        while (self.steps + 1) * self.dt_nanos <= target {
            self.step()?;
        }
        Ok(())
    }

    /// Paced stepping for a real-time run: advance to the simulated time `pacer` maps
    /// `wall_now` to, and return how many wall seconds the caller may sleep before the
    /// next physics step is due.
    pub fn advance_paced(&mut self, pacer: &Pacer, wall_now: Time) -> Result<f64, SimError> {
        self.advance_to(pacer.target(wall_now))?;
        let next = ((self.steps + 1) * self.dt_nanos) as f64 * 1e-9;
        Ok(pacer.wall_until(next, wall_now))
    }

    /// Step for `dt` seconds.
    pub fn advance(&mut self, dt: f64) -> Result<(), SimError> {
        let now = (self.steps * self.dt_nanos) as f64 * 1e-9;
        self.advance_to(now + dt)
    }

    /// True pose now.
    pub fn true_pose(&self) -> Pose2 {
        self.physics.pose()
    }

    /// Place the robot (resets contact state; ground truth continues).
    pub fn set_true_pose(&mut self, pose: Pose2) -> Result<(), SimError> {
        self.physics.set_pose(pose)?;
        // The sample of this instant is the new pose: a placement is not a motion
        // (the coverage sweep and the capture poses read the truth).
        let t = self.now();
        if let Some(last) = self.truth.last_mut() {
            if last.time == t {
                *last = self.physics.truth(t);
            }
        }
        Ok(())
    }

    /// Put the robot down by hand at `nominal` (e.g. the plan's start): the true pose
    /// is `nominal` plus an error within `[sim] placement_error` (uniform over the disc
    /// and the yaw interval), drawn from the mismatch seed; a draw whose footprint is
    /// not free is drawn again closer in. Returns where it really stands.
    pub fn place_robot(&mut self, nominal: Pose2) -> Result<Pose2, SimError> {
        let pl = self.params.placement;
        let mut rng = noise::rng(self.params.mismatch_seed(), NoiseSource::Placement);
        for k in 0..PLACEMENT_TRIES {
            // Each retry shrinks the error: the nominal pose itself comes last.
            let scale = 1.0 - f64::from(k) / f64::from(PLACEMENT_TRIES - 1);
            let r = pl.start_xy * scale * rand::Rng::gen::<f64>(&mut rng).sqrt();
            let a = rand::Rng::gen_range(&mut rng, -std::f64::consts::PI..std::f64::consts::PI);
            let dyaw = pl.start_yaw * scale * rand::Rng::gen_range(&mut rng, -1.0..=1.0);
            let pose = Pose2::new(
                nominal.x + r * a.cos(),
                nominal.y + r * a.sin(),
                nominal.yaw + dyaw,
            );
            if pose.is_finite() && self.physics.obstruction(&pose).is_none() {
                self.set_true_pose(pose)?;
                return Ok(pose);
            }
        }
        self.set_true_pose(nominal)?;
        Ok(nominal)
    }

    /// Apply the detector's errors (`[sim]` miss, false and wrong-id rates) to the
    /// detections the vision stage made of a rendered frame of this simulator.
    /// Synthesised detections (fast mode) already carry them.
    pub fn corrupt_detections(&self, det: &mut Stamped<TagDetections>) -> Result<(), SimError> {
        match self.camera.as_ref() {
            Some(c) => c
                .detection_errors()
                .apply(det.value.frame_seq, &mut det.value.tags),
            None => Ok(()),
        }
    }

    /// Ground truth at every physics step since the start.
    pub fn truth(&self) -> &[TruthSample] {
        &self.truth
    }

    /// The true tags: the surveyed `[world]` poses plus the survey errors.
    pub fn true_tags(&self) -> &[TagPlacement] {
        &self.world.tags
    }

    /// Collisions so far, with time and pose.
    pub fn collisions(&self) -> &[CollisionEvent] {
        self.physics.collisions()
    }

    /// The physics (wheel speeds, footprint checks).
    pub fn physics(&self) -> &Physics {
        &self.physics
    }
}

/// Draws of the hand placement before the nominal pose itself is used.
const PLACEMENT_TRIES: u32 = 8;

/// `world` with its tags where they really are: each moved along its wall (the face
/// it is on) and turned, uniformly within `[sim] tag_survey_error`, from the mismatch
/// seed. The runtime keeps reading the surveyed poses of `[world]`.
pub fn surveyed_off(world: &World, params: &SimParams) -> World {
    let pl = params.placement;
    let mut w = world.clone();
    if pl.tag_xy == 0.0 && pl.tag_yaw == 0.0 {
        return w;
    }
    let mut rng = noise::rng(params.mismatch_seed(), NoiseSource::TagSurvey);
    for t in w.tags.iter_mut() {
        let along = pl.tag_xy * rand::Rng::gen_range(&mut rng, -1.0..=1.0);
        let dyaw = pl.tag_yaw * rand::Rng::gen_range(&mut rng, -1.0..=1.0);
        let (s, c) = t.pose.yaw.sin_cos();
        t.pose = Pose2::new(
            t.pose.x - s * along,
            t.pose.y + c * along,
            t.pose.yaw + dyaw,
        );
    }
    w
}

/// Maps wall-clock time onto simulated time at a speed factor, for running the
/// simulator against the monotonic clock: the sim thread calls
/// `sim.advance_to(pacer.target(wall.now()))` then sleeps until its next period.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pacer {
    /// Simulated seconds per wall second (1 = real time).
    speed: f64,
    /// Wall time at the start, s.
    wall_origin: Time,
    /// Simulated time at the start, s.
    sim_origin: Time,
}

impl Pacer {
    /// A pacer starting now: `wall_origin` on the wall clock is `sim_origin` in the sim.
    pub fn new(speed: f64, wall_origin: Time, sim_origin: Time) -> Result<Self, SimError> {
        if !(speed.is_finite() && speed > 0.0) {
            return Err(SimError::BadTime(speed));
        }
        Ok(Self {
            speed,
            wall_origin,
            sim_origin,
        })
    }

    /// A pacer starting at the current time of `wall` and of `sim`.
    pub fn start(speed: f64, wall: &dyn Clock, sim: &SimClock) -> Result<Self, SimError> {
        Self::new(speed, wall.now(), sim.now())
    }

    /// The simulated time that wall time `wall_now` corresponds to.
    pub fn target(&self, wall_now: Time) -> Time {
        self.sim_origin + (wall_now - self.wall_origin).max(0.0) * self.speed
    }

    /// Wall seconds until simulated time `sim_t` is due (0 when already due).
    pub fn wall_until(&self, sim_t: Time, wall_now: Time) -> f64 {
        let due = self.wall_origin + (sim_t - self.sim_origin) / self.speed;
        (due - wall_now).max(0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;

    fn new_sim(c: &Config) -> Result<Simulator, SimError> {
        Simulator::new(&c.sim, &c.world, &c.robot, &c.vision)
    }

    fn config(extra: &str) -> Config {
        let text = format!(
            "[world]\nwidth = 2.0\nheight = 2.0\n[sim]\nstart_pose = [1.0, 1.0, 0.0]\n{extra}"
        );
        Config::parse(&text, Path::new("test.toml")).unwrap()
    }

    #[test]
    fn placing_the_robot_rewrites_the_truth_of_that_instant() {
        let mut sim = new_sim(&config("")).unwrap();
        let p = Pose2::new(0.4, 0.6, 0.7);
        sim.set_true_pose(p).unwrap();
        assert_eq!(sim.truth().len(), 1);
        assert_eq!(sim.truth()[0].pose, p);
        sim.advance(0.1).unwrap();
        assert_eq!(
            sim.truth()[0].pose,
            p,
            "placement only rewrites its own instant"
        );
    }

    #[test]
    fn advance_to_stops_at_the_step_at_or_before_the_target() {
        let mut s = new_sim(&config("")).unwrap();
        s.advance_to(0.0101).unwrap();
        assert_eq!(s.truth().len(), 5, "t = 0 plus 4 steps of 2.5 ms");
        assert!((s.now() - 0.01).abs() < 1e-12);
        s.advance_to(0.005).unwrap();
        assert!((s.now() - 0.01).abs() < 1e-12, "never backwards");
        assert!(s.advance_to(f64::NAN).is_err());
    }

    #[test]
    fn ports_map_onto_wheels_through_the_true_wiring() {
        let mut s = new_sim(&config("")).unwrap();
        // FL is on port 11 with sign -1: physical +100 is -100 on the wire.
        s.set_wheel_pwm(WheelPwm([100, 0, 0, 0]));
        assert_eq!(s.port_pwm(11), -100);
        assert_eq!(s.physics().wheel_pwm(), [-100, 0, 0, 0]);
        s.set_port_pwm(2, 300).unwrap();
        assert_eq!(s.port_pwm(2), 255);
        assert!(matches!(
            s.set_port_pwm(1, 10),
            Err(SimError::NoSuchPort(1))
        ));
        s.stop_all();
        assert_eq!(s.physics().wheel_pwm(), [0; 4]);
    }

    #[test]
    fn pacer_maps_wall_time_to_sim_time() {
        let p = Pacer::new(4.0, 10.0, 2.0).unwrap();
        assert_eq!(p.target(10.0), 2.0);
        assert_eq!(p.target(9.0), 2.0, "before the start: the start");
        assert!((p.target(10.5) - 4.0).abs() < 1e-12);
        assert!((p.wall_until(6.0, 10.5) - 0.5).abs() < 1e-12);
        assert_eq!(p.wall_until(3.0, 10.5), 0.0);
        assert!(Pacer::new(0.0, 0.0, 0.0).is_err());
        assert!(Pacer::new(f64::INFINITY, 0.0, 0.0).is_err());
        // Driven by a (simulated) wall clock, the simulator follows at the speed factor.
        let wall = SimClock::new();
        let mut s = new_sim(&config("")).unwrap();
        let p = Pacer::start(2.0, &wall, &s.clock()).unwrap();
        wall.advance(0.25);
        let sleep = s.advance_paced(&p, wall.now()).unwrap();
        assert!((s.now() - 0.5).abs() < 1e-9);
        assert!(
            (sleep - s.dt() / 2.0).abs() < 1e-9,
            "half a step of wall time: {sleep}"
        );
    }

    #[test]
    fn the_robot_is_put_down_near_the_nominal_start_within_bounds_per_seed() {
        let nominal = Pose2::new(1.0, 1.0, 0.3);
        // The realistic hand placement (the shipped default is off for now).
        let place = |extra: &str| {
            let mut sim = new_sim(&config(&format!(
                "placement_error = [0.05, 0.087]\n{extra}"
            )))
            .unwrap();
            let p = sim.place_robot(nominal).unwrap();
            assert_eq!(sim.true_pose(), p);
            assert_eq!(sim.truth()[0].pose, p, "the truth starts there");
            p
        };
        let mut dist = Vec::new();
        for seed in 1..40 {
            let p = place(&format!("seed = {seed}\n"));
            let d = (p.translation() - nominal.translation()).norm();
            let dyaw = crate::geometry::wrap_angle(p.yaw - nominal.yaw).abs();
            assert!(
                d <= 0.05 + 1e-12 && dyaw <= 0.087 + 1e-12,
                "seed {seed}: {p:?}"
            );
            assert_eq!(p, place(&format!("seed = {seed}\n")), "deterministic");
            dist.push(d);
        }
        assert!(
            dist.iter().all(|d| *d > 0.0),
            "never exactly the plan's start"
        );
        assert!(
            dist.iter().any(|d| *d > 0.03),
            "the whole range is used: {dist:?}"
        );
        assert_ne!(place("seed = 1\n"), place("seed = 2\n"));
        // Off: exactly the nominal pose.
        let mut sim = new_sim(&config("placement_error = [0.0, 0.0]\n")).unwrap();
        assert_eq!(sim.place_robot(nominal).unwrap(), nominal);
        // Near a wall the draw stays free (a blocked one is drawn again closer in).
        let mut sim = new_sim(&config("placement_error = [0.2, 0.2]\n")).unwrap();
        let p = sim.place_robot(Pose2::new(0.11, 1.0, 0.0)).unwrap();
        assert!(sim.physics().obstruction(&p).is_none(), "{p:?}");
    }

    #[test]
    fn the_tags_are_off_their_surveyed_poses_along_their_walls() {
        let text = format!(
            "{}\n[sim]\nstart_pose = [0.5, 0.5, 0.0]\ntag_survey_error = [0.02, 0.035]\n",
            include_str!("../../config.toml")
        );
        let cfg = Config::parse(&text, Path::new("t.toml")).unwrap();
        let sim = new_sim(&cfg).unwrap();
        let mut moved = 0;
        for (t, s) in sim.true_tags().iter().zip(&cfg.world.tags) {
            assert_eq!(t.id, s.id);
            let d = t.pose.translation() - s.pose.translation();
            let normal = nalgebra::Vector2::new(s.pose.yaw.cos(), s.pose.yaw.sin());
            assert!(
                d.dot(&normal).abs() < 1e-9,
                "along the wall: {t:?} vs {s:?}"
            );
            assert!(d.norm() <= 0.02 + 1e-12);
            let dyaw = crate::geometry::wrap_angle(t.pose.yaw - s.pose.yaw).abs();
            assert!(dyaw <= 0.035 + 1e-12);
            if d.norm() > 1e-3 {
                moved += 1;
            }
        }
        assert!(moved >= 12, "{moved} of 16 tags moved");
        let again = new_sim(&cfg).unwrap();
        assert_eq!(again.true_tags(), sim.true_tags(), "deterministic per seed");
        let mut off = cfg.clone();
        off.sim.placement.tag_xy = 0.0;
        off.sim.placement.tag_yaw = 0.0;
        assert_eq!(new_sim(&off).unwrap().true_tags(), &cfg.world.tags[..]);
        let mut other = cfg.clone();
        other.sim.mismatch_seed = Some(9);
        assert_ne!(new_sim(&other).unwrap().true_tags(), sim.true_tags());
    }

    #[test]
    fn simulator_can_move_to_its_own_thread() {
        fn assert_send<T: Send>() {}
        assert_send::<Simulator>();
    }

    #[test]
    fn bad_start_pose_is_an_error_not_a_panic() {
        let e = new_sim(&config("")).map(|_| ());
        assert!(e.is_ok());
        let text = "[world]\nwidth = 2.0\nheight = 2.0\n[sim]\nstart_pose = [0.0, 0.0, 0.0]\n";
        let cfg = Config::parse(text, Path::new("t.toml")).unwrap();
        let e = new_sim(&cfg).unwrap_err();
        assert!(e.to_string().contains("cannot place"), "{e}");
    }
}
