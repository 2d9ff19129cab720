//! `roomba calibrate` on the robot: the calibration procedure drives the MegaPi through
//! the serial driver in real time, and the robot's pose comes from the USB camera and
//! the detector looking at a fixed tag. Safer than the simulator's rig: stop signals,
//! a first check that each wheel turns, limits on every step, poses in one tag's frame
//! unless the tags are surveyed, and the delay it tunes for measured, not configured.

use crate::calibration::{
    calibrate, check_wheels, sightings, CalibError, CalibPlan, CalibReport, DriverRig, RigEnv,
    Sighting, TagLock,
};
use crate::config::Config;
use crate::geometry::Pose2;
use crate::hw::camera::{open_source, CameraError, Frame, FrameSource};
use crate::hw::serial::{install_panic_stop, MotorDriver, SerialConnector};
use crate::hw::signals::StopSignal;
use crate::msg::TagDetections;
use crate::time::{Clock, MonotonicClock, Stamped, Time};
use crate::vision::{CameraModel, VisionStage};
use nalgebra::Vector2;
use std::sync::Arc;
use std::time::Duration;

/// Time to let the wheels spin down after each ladder step, s.
const SETTLE: f64 = 0.8;
/// Longest wait for the MegaPi to answer after opening the port, s.
const CONNECT_TIMEOUT: f64 = 5.0;
/// Frames read and discarded before an observation, so the one used was captured
/// after the robot came to rest (the capture buffer holds at most this many).
const STALE_FRAMES: usize = 2;
/// Default of [`RobotOptions::max_step`]: the ladder's steps are meant to move
/// ~0.1-0.25 m.
pub const MAX_STEP_DISTANCE: f64 = 0.3;
/// Default of [`RobotOptions::min_range`].
pub const MIN_TAG_RANGE: f64 = 0.25;
/// The first check's pulse per wheel: PWM (physical direction) and length, s. Low,
/// but above the deadband of the MegaPi's geared motors.
pub const CHECK_PWM: i16 = 90;
/// See [`CHECK_PWM`].
pub const CHECK_HOLD: f64 = 0.5;

/// How the robot's poses are measured.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotOptions {
    /// The `[world]` tag placements are surveyed: measure in the map frame (the ladder
    /// may pass from one tag to the next). Otherwise in the frame of the first tag seen.
    pub tags_surveyed: bool,
    /// Read the frames from this video file or image folder instead of the webcam of
    /// `[vision.camera]` (a bench rehearsal).
    pub camera_source: Option<std::path::PathBuf>,
    /// A step is cut short (then backed off) once the robot is this far from where it
    /// started the step, m.
    pub max_step: f64,
    /// ... or once the nearest tag is nearer than this, m (the robot must not run into
    /// the tag's wall).
    pub min_range: f64,
}

impl Default for RobotOptions {
    fn default() -> Self {
        Self {
            tags_surveyed: false,
            camera_source: None,
            max_step: MAX_STEP_DISTANCE,
            min_range: MIN_TAG_RANGE,
        }
    }
}

/// The robot's camera as a [`RigEnv`]: poses from the detector on real frames in wall
/// time, the step limits, and the capture-to-pose delay. `roomba calibrate` and
/// `roomba check-hw` drive through it.
pub struct CameraEnv {
    clock: MonotonicClock,
    /// `None`: no camera (`check-hw --ask` without one): no pose, no step limit.
    camera: Option<Box<dyn FrameSource>>,
    vision: VisionStage,
    world: crate::world::World,
    options: RobotOptions,
    /// The tag the calibration measures against.
    lock: TagLock,
    /// The pose at rest before the current step (the last observation).
    rest: Option<Pose2>,
    /// The capture stamp of the frame last detected, until its pose is taken.
    captured: Option<Time>,
    /// Capture stamp to pose available, per frame that gave a pose, s.
    delays: Vec<f64>,
}

fn rig_err(when: &str, e: impl std::fmt::Display) -> CalibError {
    CalibError::Rig {
        when: when.to_string(),
        message: e.to_string(),
    }
}

impl RigEnv for CameraEnv {
    fn now(&self) -> Time {
        self.clock.now()
    }

    fn wait_until(&mut self, t: Time) -> Result<(), CalibError> {
        let dt = t - self.clock.now();
        if dt > 0.0 {
            std::thread::sleep(Duration::from_secs_f64(dt));
        }
        Ok(())
    }

    fn observe(&mut self) -> Result<Option<Pose2>, CalibError> {
        let mut lock = self.lock.clone();
        let pose = lock.observe(|| self.observe_once());
        self.lock = lock;
        let pose = pose?;
        self.rest = pose;
        Ok(pose)
    }

    fn step_limit(&mut self) -> Result<Option<String>, CalibError> {
        let Some(dets) = self.detect(0)? else {
            return Ok(None);
        };
        let Some(m) = dets
            .tags
            .iter()
            .filter(|m| m.rel.is_finite())
            .min_by(|a, b| {
                a.rel
                    .translation()
                    .norm()
                    .total_cmp(&b.rel.translation().norm())
            })
        else {
            return Ok(None);
        };
        let range = m.rel.translation().norm();
        let limit = self.options.min_range;
        if range < limit {
            return Ok(Some(format!(
                "tag {} is {range:.2} m away (limit {limit} m)",
                m.id
            )));
        }
        let seen = self.sightings(&dets);
        let now = self.lock.pose_of_frame(&seen);
        if let (Some(rest), Some(now)) = (self.rest, now) {
            let moved = (now.translation() - rest.translation()).norm();
            let limit = self.options.max_step;
            if moved > limit {
                return Ok(Some(format!(
                    "moved {moved:.2} m in one step (limit {limit} m)"
                )));
            }
        }
        Ok(None)
    }

    fn tag_position(&self) -> Option<Vector2<f64>> {
        self.lock
            .tag_position(self.options.tags_surveyed.then_some(&self.world))
    }

    fn measured_delay(&self) -> Option<f64> {
        let mut d = self.delays.clone();
        if d.is_empty() {
            return None;
        }
        d.sort_by(f64::total_cmp);
        Some(d[d.len() / 2])
    }
}

/// Consecutive camera timeouts (or stalls) tolerated while waiting for one frame.
const MAX_TIMEOUTS: usize = 10;

impl CameraEnv {
    /// Frames from `camera` (stamping on `clock`; `None` for none), detections from
    /// `vision`, poses as `options` say (the map of `world` if the tags are surveyed).
    pub fn new(
        clock: MonotonicClock,
        camera: Option<Box<dyn FrameSource>>,
        vision: VisionStage,
        world: crate::world::World,
        options: RobotOptions,
    ) -> Self {
        Self {
            clock,
            camera,
            vision,
            world,
            lock: TagLock::new(options.tags_surveyed),
            options,
            rest: None,
            captured: None,
            delays: Vec::new(),
        }
    }

    /// The next frame; a few timeouts are waited out (an auto-exposing webcam).
    fn next_frame(&mut self) -> Result<Option<Stamped<Frame>>, CalibError> {
        let Some(camera) = self.camera.as_mut() else {
            return Ok(None);
        };
        let mut timeouts = 0;
        loop {
            match camera.next_frame() {
                Err(CameraError::Timeout { .. } | CameraError::Stalled { .. })
                    if timeouts < MAX_TIMEOUTS =>
                {
                    timeouts += 1;
                }
                other => return other.map_err(|e| rig_err("reading the camera", e)),
            }
        }
    }

    /// The detections of a camera frame, after discarding `stale` buffered ones; its
    /// capture stamp is kept for [`Self::pose`]'s delay.
    fn detect(&mut self, stale: usize) -> Result<Option<TagDetections>, CalibError> {
        let mut last = None;
        for _ in 0..=stale {
            last = self.next_frame()?;
        }
        let Some(frame) = last else {
            if self.camera.is_none() {
                return Ok(None);
            }
            return Err(rig_err(
                "reading the camera",
                "the camera delivered no frame (a video or folder that ended?)",
            ));
        };
        let dets = self
            .vision
            .process(frame.stamp, frame.value.seq, &frame.value.image)
            .map_err(|e| rig_err("detecting", e))?;
        self.captured = Some(frame.stamp);
        Ok(Some(dets.value))
    }

    /// Every tag's view of the robot in one frame's detections: in the map frame if
    /// the tags are surveyed, else each in its own tag's frame.
    fn sightings(&mut self, dets: &TagDetections) -> Vec<Sighting> {
        let world = self.options.tags_surveyed.then_some(&self.world);
        let seen = sightings(world, dets);
        // The delay the follower will live with: from the frame's capture stamp to the
        // pose it gives being available (detection and pose included).
        if let (false, Some(stamp)) = (seen.is_empty(), self.captured.take()) {
            let delay = self.clock.now() - stamp;
            if delay.is_finite() && delay >= 0.0 {
                self.delays.push(delay);
            }
        }
        seen
    }

    /// One fresh camera frame's sightings.
    fn observe_once(&mut self) -> Result<Vec<Sighting>, CalibError> {
        match self.detect(STALE_FRAMES)? {
            Some(dets) => Ok(self.sightings(&dets)),
            None => Ok(Vec::new()),
        }
    }
}

/// Calibrate the real robot (it must face a tag 0.6-1.0 m away) with the configured
/// camera.
pub fn calibrate_on_robot(
    cfg: &Config,
    camera: &CameraModel,
    plan: &CalibPlan,
    options: RobotOptions,
) -> Result<CalibReport, CalibError> {
    // Before anything can move: a stop signal ends the ladder with stop frames.
    let stop = StopSignal::install().map_err(|e| rig_err("installing the signal handlers", e))?;
    let clock = MonotonicClock::new();
    let shared: Arc<dyn Clock> = Arc::new(clock.clone());
    let cam = open_source(
        options.camera_source.as_deref(),
        &cfg.vision.camera,
        camera.width,
        camera.height,
        shared,
    )
    .map_err(|e| rig_err("opening the camera", e))?;
    calibrate_with_camera(cfg, camera, cam, clock, plan, options, stop)
}

/// [`calibrate_on_robot`] with a camera already open (stamping on `clock`) and the stop
/// flag installed.
pub fn calibrate_with_camera(
    cfg: &Config,
    camera: &CameraModel,
    source: Box<dyn FrameSource>,
    clock: MonotonicClock,
    plan: &CalibPlan,
    options: RobotOptions,
    stop: StopSignal,
) -> Result<CalibReport, CalibError> {
    let vision = cfg.vision_stage(camera)?;
    let mut driver = MotorDriver::new(
        &cfg.drive,
        SerialConnector::new(&cfg.drive.serial_path, cfg.drive.baud),
    );
    install_panic_stop(driver.stop_handle());
    let env = CameraEnv::new(clock, Some(source), vision, cfg.world.clone(), options);
    let mut rig = DriverRig {
        driver: &mut driver,
        env,
        settle: SETTLE,
        connect_timeout: CONNECT_TIMEOUT,
        stop,
    };
    let result = check_wheels(&mut rig, cfg.drive.ports, CHECK_PWM, CHECK_HOLD)
        .and_then(|()| calibrate(&mut rig, &cfg.drive, &cfg.control, plan));
    // Every exit path leaves the wheels stopped (Drop sends stop frames too).
    let _ = driver.stop();
    result
}
