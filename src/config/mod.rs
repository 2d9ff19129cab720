//! The validated configuration of `config.toml` that every runner is built from: the
//! aggregate of each module's own section (`estimation::RawEkf`, `vision::RawVision`,
//! …, each beside the code that uses it) plus the two sections whose owners sit above
//! this module, `[coverage]` (the metrics) and `[pipeline]` (the runtime). Loading and
//! the error type are `settings`'.

mod pipeline;

pub use crate::settings::ConfigError;
use crate::settings::{check, load_toml, parse_validated, FieldError, Section};
use crate::world::{RawWorld, World};
pub use pipeline::{PipelineParams, RawPipeline};
use serde::Deserialize;
use std::path::{Path, PathBuf};

/// The coverage evaluator's settings.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RawCoverage {
    /// Evaluation cell edge, m.
    pub cell: f64,
}

impl Default for RawCoverage {
    fn default() -> Self {
        Self { cell: 0.01 }
    }
}

/// Validated coverage settings.
#[derive(Debug, Clone, PartialEq)]
pub struct CoverageParams {
    /// Cell edge, m.
    pub cell: f64,
}

impl Section for RawCoverage {
    type Params = CoverageParams;
    fn validate(&self) -> Result<CoverageParams, FieldError> {
        Ok(CoverageParams {
            cell: check::in_range("cell", self.cell, 0.001, 0.5, "m")?,
        })
    }
}

/// The whole file as written.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawConfig {
    /// Room, obstacles, tags.
    pub world: RawWorld,
    /// Robot body.
    #[serde(default)]
    pub robot: crate::world::RawRobot,
    /// Coverage planner.
    #[serde(default)]
    pub planner: crate::planning::RawPlanner,
    /// Coverage evaluator.
    #[serde(default)]
    pub coverage: RawCoverage,
    /// EKF SLAM and delay compensation.
    #[serde(default)]
    pub ekf: crate::estimation::RawEkf,
    /// Detector and measurement model.
    #[serde(default)]
    pub vision: crate::vision::RawVision,
    /// Kinematics, ports, serial driver.
    #[serde(default)]
    pub drive: crate::drive::RawDrive,
    /// Waypoint follower.
    #[serde(default)]
    pub control: crate::control::RawControl,
    /// Simulator: true robot parameters, camera rendering, faults.
    #[serde(default)]
    pub sim: crate::sim::RawSim,
    /// Threads, channels, rates.
    #[serde(default)]
    pub pipeline: RawPipeline,
}

/// The validated configuration every stage is built from.
#[derive(Debug, Clone)]
pub struct Config {
    /// Where it was read from (for messages and relative paths).
    pub source: PathBuf,
    /// Room, obstacles, tags.
    pub world: World,
    /// Robot body.
    pub robot: crate::world::Robot,
    /// Coverage planner.
    pub planner: crate::planning::PlannerParams,
    /// Coverage evaluator.
    pub coverage: CoverageParams,
    /// EKF SLAM and delay compensation.
    pub ekf: crate::estimation::EkfParams,
    /// Detector and measurement model.
    pub vision: crate::vision::VisionParams,
    /// Kinematics, ports, serial driver.
    pub drive: crate::drive::DriveParams,
    /// Waypoint follower.
    pub control: crate::control::ControlParams,
    /// Simulator: true robot parameters, camera rendering, faults.
    pub sim: crate::sim::SimParams,
    /// Threads, channels, rates.
    pub pipeline: PipelineParams,
}

impl Config {
    /// Read and validate a config file.
    pub fn load(path: &Path) -> Result<Config, ConfigError> {
        let source = path.to_path_buf();
        load_toml(path, "config", |raw: RawConfig| raw.validate(source))
    }

    /// Parse and validate `text`, reporting errors against `path`.
    pub fn parse(text: &str, path: &Path) -> Result<Config, ConfigError> {
        let source = path.to_path_buf();
        parse_validated(text, path, |raw: RawConfig| raw.validate(source))
    }
}

impl RawConfig {
    /// Validate every section; the first error wins (it names its full key path).
    pub fn validate(&self, source: PathBuf) -> Result<Config, FieldError> {
        let world = self.world.validate().map_err(|e| e.within("world"))?;
        let robot = self.robot.validate().map_err(|e| e.within("robot"))?;
        let planner = self.planner.validate().map_err(|e| e.within("planner"))?;
        let coverage = self.coverage.validate().map_err(|e| e.within("coverage"))?;
        let ekf = self.ekf.validate().map_err(|e| e.within("ekf"))?;
        let vision = self.vision.validate().map_err(|e| e.within("vision"))?;
        let drive = self.drive.validate().map_err(|e| e.within("drive"))?;
        let control = self.control.validate().map_err(|e| e.within("control"))?;
        let sim = self.sim.validate().map_err(|e| e.within("sim"))?;
        let pipeline = self.pipeline.validate().map_err(|e| e.within("pipeline"))?;
        Ok(Config {
            source,
            world,
            robot,
            planner,
            coverage,
            ekf,
            vision,
            drive,
            control,
            sim,
            pipeline,
        })
    }
}

impl Config {
    /// The simulator of this world and robot, with the `[sim]` truth.
    pub fn simulator(&self) -> Result<crate::sim::Simulator, crate::sim::SimError> {
        crate::sim::Simulator::new(&self.sim, &self.world, &self.robot, &self.vision)
    }

    /// The vision stage for this world's tags, with the camera calibration `camera`.
    pub fn vision_stage(
        &self,
        camera: &crate::vision::CameraModel,
    ) -> Result<crate::vision::VisionStage, crate::vision::VisionError> {
        crate::vision::VisionStage::for_world(&self.vision, &self.world, camera)
    }
}
