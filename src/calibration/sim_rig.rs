//! `roomba calibrate` against the simulator: the calibration procedure drives the real
//! serial driver into the virtual MegaPi, time advances by stepping the physics, and
//! the robot's pose comes from the camera (rendered frame and the real detector, or
//! synthesized detections in fast mode) looking at a fixed tag. No SLAM, no truth.

use crate::hw::serial::CountingConnector;
use std::time::Duration;

use crate::calibration::{
    calibrate, sightings, CalibError, CalibPlan, CalibReport, DriverRig, RigEnv, Sighting, TagLock,
};
use crate::config::Config;
use crate::geometry::Pose2;
use crate::hw::serial::{MotorDriver, SerialConnector, TickOutcome};
use crate::msg::TagDetections;
use crate::sim::{CameraMode, Simulator};
use crate::time::Time;
use crate::vision::{CameraModel, VisionStage};
use nalgebra::Vector2;
use opencv::core::Mat;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

/// How long (wall time) calibration waits for bytes the driver wrote to reach the
/// virtual board through the kernel's pty before declaring the link stuck. The
/// transfer is a kernel copy; this bound only turns a wedged pty into an error.
const PTY_SYNC_TIMEOUT: Duration = Duration::from_secs(2);

/// Time to let the wheels spin down after each ladder step, s (several time constants).
const SETTLE: f64 = 0.6;
/// Longest wait for the driver to connect to the virtual board, s.
const CONNECT_TIMEOUT: f64 = 3.0;

/// The simulator as a calibration rig environment.
struct SimRigEnv<'a> {
    sim: &'a mut Simulator,
    vision: Option<VisionStage>,
    sent: Arc<AtomicU64>,
    /// The tag the calibration measures against.
    lock: TagLock,
    seq: u64,
}

fn rig_err(when: &str, e: impl std::fmt::Display) -> CalibError {
    CalibError::Rig {
        when: when.to_string(),
        message: e.to_string(),
    }
}

impl RigEnv for SimRigEnv<'_> {
    fn now(&self) -> Time {
        self.sim.now()
    }

    fn wait_until(&mut self, t: Time) -> Result<(), CalibError> {
        // The first physics step at or after `t` (steps are discrete).
        let dt = self.sim.dt();
        let mut k = (t / dt).ceil();
        while k * dt < t {
            k += 1.0;
        }
        while self.sim.now() < t {
            self.sim
                .advance_to(k * dt)
                .map_err(|e| rig_err("stepping the simulator", e))?;
            k += 1.0;
        }
        Ok(())
    }

    fn observe(&mut self) -> Result<Option<Pose2>, CalibError> {
        let mut lock = self.lock.clone();
        let pose = lock.observe(|| self.observe_once());
        self.lock = lock;
        // What the tag said against where the robot is (the simulator's truth, in the
        // world frame; the tag's frame differs from it by the tag's survey error).
        if let (Ok(Some(seen)), true) = (&pose, tracing::enabled!(tracing::Level::DEBUG)) {
            let t = self.sim.true_pose();
            tracing::debug!(
                "observed ({:.3}, {:.3}, {:.3}), truth ({:.3}, {:.3}, {:.3})",
                seen.x,
                seen.y,
                seen.yaw,
                t.x,
                t.y,
                t.yaw
            );
        }
        pose
    }

    fn tag_position(&self) -> Option<Vector2<f64>> {
        let world = self.sim.world();
        self.lock
            .tag_position((!world.tags.is_empty()).then_some(world))
    }

    fn on_tick(&mut self, _outcome: TickOutcome) -> Result<(), CalibError> {
        self.sim
            .require_synced(self.sent.load(Ordering::SeqCst), PTY_SYNC_TIMEOUT)
            .map_err(|e| rig_err("syncing the virtual MegaPi", e))
    }
}

impl SimRigEnv<'_> {
    /// One camera frame's sightings.
    fn observe_once(&mut self) -> Result<Vec<Sighting>, CalibError> {
        let pose = self.sim.true_pose();
        let tags = match self.vision.as_mut() {
            Some(vision) => {
                let cam = self.sim.camera().and_then(|c| c.renderer());
                let Some(r) = cam else {
                    return Err(rig_err("observing", "no rendered camera attached"));
                };
                let (w, h) = (r.camera().width as i32, r.camera().height as i32);
                let bytes = r.render(&pose).map_err(|e| rig_err("rendering", e))?;
                let mat = Mat::new_rows_cols_with_data(h, w, &bytes)
                    .map_err(|e| rig_err("rendering", e))?;
                self.seq += 1;
                let t = self.sim.now();
                let mut det = vision
                    .process(t, self.seq, &mat)
                    .map_err(|e| rig_err("detecting", e))?;
                self.sim
                    .corrupt_detections(&mut det)
                    .map_err(|e| rig_err("detecting", e))?;
                det.value.tags
            }
            None => {
                let Some(cam) = self.sim.camera() else {
                    return Err(rig_err("observing", "no camera attached"));
                };
                self.seq += 1;
                let mut tags = cam
                    .synthesizer()
                    .detect(&pose)
                    .map_err(|e| rig_err("synthesizing", e))?;
                cam.detection_errors()
                    .apply(self.seq, &mut tags)
                    .map_err(|e| rig_err("synthesizing", e))?;
                tags
            }
        };
        let dets = TagDetections {
            frame_seq: self.seq,
            tags,
        };
        let world = self.sim.world();
        let surveyed = (!world.tags.is_empty()).then_some(world);
        Ok(sightings(surveyed, &dets))
    }
}

/// Calibrate the simulated robot from `start` (which must face a tag) with the
/// camera `camera`; returns the report (nothing is written here).
pub fn calibrate_in_sim(
    cfg: &Config,
    camera: &CameraModel,
    start: Pose2,
    plan: &CalibPlan,
) -> Result<CalibReport, CalibError> {
    let mut sim = cfg.simulator()?;
    // Put down by hand near `start`: calibration measures where it really stands.
    sim.place_robot(start)?;
    let port = sim.attach_megapi(None)?;
    sim.attach_camera(camera)?;
    let vision = match cfg.sim.camera {
        CameraMode::Render => Some(cfg.vision_stage(camera)?),
        CameraMode::Fast => None,
    };
    let sent = Arc::new(AtomicU64::new(0));
    let connector = CountingConnector {
        inner: SerialConnector::new(&port, cfg.drive.baud),
        sent: sent.clone(),
    };
    let mut driver = MotorDriver::new(&cfg.drive, connector);
    // The virtual board dies with the process, but the path is the robot's: a panic
    // writes the stop frames here as it does in `roomba run`.
    crate::hw::serial::install_panic_stop(driver.stop_handle());
    let lock = TagLock::new(!sim.world().tags.is_empty());
    let env = SimRigEnv {
        sim: &mut sim,
        vision,
        sent,
        lock,
        seq: 0,
    };
    let mut rig = DriverRig {
        driver: &mut driver,
        env,
        settle: SETTLE,
        connect_timeout: CONNECT_TIMEOUT,
        // The virtual board ends with the process: no signal handler needed.
        stop: crate::hw::signals::StopSignal::default(),
    };
    let report = calibrate(&mut rig, &cfg.drive, &cfg.control, plan)?;
    // Every exit path leaves the wheels stopped.
    let _ = driver.stop();
    Ok(report)
}
