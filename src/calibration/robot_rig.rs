//! `roomba calibrate` on the robot: the calibration procedure drives the MegaPi through
//! the serial driver in real time, and the robot's pose comes from the USB camera and
//! the detector looking at a fixed tag.

use crate::calibration::{calibrate, CalibError, CalibPlan, CalibReport, DriverRig, RigEnv};
use crate::config::Config;
use crate::geometry::Pose2;
use crate::hw::camera::{FrameSource, OpenCvCamera};
use crate::hw::serial::{install_panic_stop, MotorDriver, SerialConnector};
use crate::hw::signals::StopSignal;
use crate::time::{Clock, MonotonicClock, Time};
use crate::vision::{CameraModel, VisionStage};
use std::sync::Arc;
use std::time::Duration;

/// Time to let the wheels spin down after each ladder step, s.
const SETTLE: f64 = 0.8;
/// Longest wait for the MegaPi to answer after opening the port, s.
const CONNECT_TIMEOUT: f64 = 5.0;
/// Frames read and discarded before an observation, so the one used was captured
/// after the robot came to rest (the capture buffer holds at most this many).
const STALE_FRAMES: usize = 2;

struct RobotRigEnv {
    clock: MonotonicClock,
    camera: OpenCvCamera,
    vision: VisionStage,
    world: crate::world::World,
    tag: Option<u32>,
}

fn rig_err(when: &str, e: impl std::fmt::Display) -> CalibError {
    CalibError::Rig {
        when: when.to_string(),
        message: e.to_string(),
    }
}

impl RigEnv for RobotRigEnv {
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
        super::sim_rig::median_of_observations(|| self.observe_once())
    }
}

impl RobotRigEnv {
    /// One fresh camera frame's pose, if a tag is in it.
    fn observe_once(&mut self) -> Result<Option<Pose2>, CalibError> {
        let mut last = None;
        for _ in 0..=STALE_FRAMES {
            last = self
                .camera
                .next_frame()
                .map_err(|e| rig_err("reading the camera", e))?;
        }
        let Some(frame) = last else {
            return Err(rig_err(
                "reading the camera",
                "the camera delivered no frame",
            ));
        };
        let dets = self
            .vision
            .process(frame.stamp, frame.value.seq, &frame.value.image)
            .map_err(|e| rig_err("detecting", e))?;
        Ok(super::sim_rig::observe_pose(
            &self.world,
            &dets.value,
            &mut self.tag,
        ))
    }
}

/// Calibrate the real robot (it must face a tag 0.4-1.0 m away).
pub fn calibrate_on_robot(
    cfg: &Config,
    camera: &CameraModel,
    plan: &CalibPlan,
) -> Result<CalibReport, CalibError> {
    // Before anything can move: a stop signal ends the ladder with stop frames.
    let stop = StopSignal::install().map_err(|e| rig_err("installing the signal handlers", e))?;
    let clock = MonotonicClock::new();
    let shared: Arc<dyn Clock> = Arc::new(clock.clone());
    let cam = OpenCvCamera::open(&cfg.vision.camera, camera.width, camera.height, shared)
        .map_err(|e| rig_err("opening the camera", e))?;
    let vision = cfg.vision_stage(camera)?;
    let mut driver = MotorDriver::new(
        &cfg.drive,
        SerialConnector::new(&cfg.drive.serial_path, cfg.drive.baud),
    );
    install_panic_stop(driver.stop_handle());
    let env = RobotRigEnv {
        clock,
        camera: cam,
        vision,
        world: cfg.world.clone(),
        tag: None,
    };
    let mut rig = DriverRig {
        driver: &mut driver,
        env,
        settle: SETTLE,
        connect_timeout: CONNECT_TIMEOUT,
        stop,
    };
    let result = calibrate(&mut rig, &cfg.drive, &cfg.control, plan);
    // Every exit path leaves the wheels stopped (Drop sends stop frames too).
    let _ = driver.stop();
    result
}
