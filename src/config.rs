//! Configuration in two steps: `RawConfig` (serde, `deny_unknown_fields`, exactly what
//! the TOML says) and the validated `Config` (units and ranges checked), with errors that
//! name the file, the line, the key path and what was expected.
//!
//! Each stage owns its own section: `estimation::RawEkf`, `vision::RawVision`, … each
//! implement [`Section`], so a module's keys, defaults and checks live beside the code
//! that uses them and this file only assembles them.

use crate::world::{RawWorld, World};
use serde::Deserialize;
use std::fmt;
use std::path::{Path, PathBuf};

/// What was wrong with one key, before the file and line are known. `key` is relative
/// to the section being validated; [`FieldError::within`] prefixes the section path.
#[derive(Debug, Clone, PartialEq)]
pub struct FieldError {
    /// Key path, e.g. `obstacles[0].size`.
    pub key: String,
    /// What was expected and what was found, e.g. `must be two positive numbers (m), got [0.4, -1]`.
    pub message: String,
}

impl FieldError {
    /// An error for `key`.
    pub fn new(key: impl Into<String>, message: impl Into<String>) -> Self {
        Self {
            key: key.into(),
            message: message.into(),
        }
    }

    /// The same error seen from the enclosing section `prefix`.
    pub fn within(mut self, prefix: &str) -> Self {
        self.key = if self.key.is_empty() {
            prefix.to_string()
        } else if self.key.starts_with('[') {
            format!("{prefix}{}", self.key)
        } else {
            format!("{prefix}.{}", self.key)
        };
        self
    }
}

impl fmt::Display for FieldError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.key, self.message)
    }
}

/// A config section: the serde form validates into the stage's parameters.
pub trait Section {
    /// The validated, unit-checked parameters the stage is built from.
    type Params;
    /// Check ranges and units; errors carry the key relative to this section.
    fn validate(&self) -> Result<Self::Params, FieldError>;
}

/// Helpers for the range checks every section repeats.
pub mod check {
    use super::FieldError;

    /// A finite number > 0.
    pub fn positive(key: &str, v: f64, unit: &str) -> Result<f64, FieldError> {
        if v.is_finite() && v > 0.0 {
            Ok(v)
        } else {
            Err(FieldError::new(
                key,
                format!("must be a positive number ({unit}), got {v}"),
            ))
        }
    }

    /// A finite number >= 0.
    pub fn non_negative(key: &str, v: f64, unit: &str) -> Result<f64, FieldError> {
        if v.is_finite() && v >= 0.0 {
            Ok(v)
        } else {
            Err(FieldError::new(
                key,
                format!("must be a non-negative number ({unit}), got {v}"),
            ))
        }
    }

    /// A finite number in `[lo, hi]`.
    pub fn in_range(key: &str, v: f64, lo: f64, hi: f64, unit: &str) -> Result<f64, FieldError> {
        if v.is_finite() && v >= lo && v <= hi {
            Ok(v)
        } else {
            Err(FieldError::new(
                key,
                format!("must be a number in [{lo}, {hi}] ({unit}), got {v}"),
            ))
        }
    }

    /// Any finite number.
    pub fn finite(key: &str, v: f64, unit: &str) -> Result<f64, FieldError> {
        if v.is_finite() {
            Ok(v)
        } else {
            Err(FieldError::new(
                key,
                format!("must be a finite number ({unit}), got {v}"),
            ))
        }
    }

    /// A list of exactly `N` finite numbers.
    pub fn array<const N: usize>(key: &str, v: &[f64], what: &str) -> Result<[f64; N], FieldError> {
        if v.len() == N && v.iter().all(|x| x.is_finite()) {
            let mut out = [0.0; N];
            out.copy_from_slice(v);
            Ok(out)
        } else {
            Err(FieldError::new(key, format!("must be {what}, got {v:?}")))
        }
    }
}

/// Errors loading a config file.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("{path}: cannot read config: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// TOML syntax, a wrong type, a missing or an unknown key.
    #[error("{path}:{line}: {message}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// 1-based line.
        line: usize,
        /// The parser's message, first line.
        message: String,
    },
    /// A value out of range, with its key path.
    #[error("{path}:{line}: {error}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// 1-based line of the key (0 when it could not be located).
        line: usize,
        /// Which key and what was expected.
        error: FieldError,
    },
}

/// The robot body as the planner and the coverage evaluator see it.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawRobot {
    /// m, the robot as a circle (seed: 12.5 cm).
    pub radius: f64,
    /// [length along x, width along y], m (seed: 0.19 x 0.16).
    pub footprint: Vec<f64>,
}

impl Default for RawRobot {
    fn default() -> Self {
        Self {
            radius: 0.125,
            footprint: vec![0.19, 0.16],
        }
    }
}

/// Validated robot body.
#[derive(Debug, Clone, PartialEq)]
pub struct Robot {
    /// Bounding circle radius, m.
    pub radius: f64,
    /// Footprint length along body x, m.
    pub length: f64,
    /// Footprint width along body y, m.
    pub width: f64,
}

impl Section for RawRobot {
    type Params = Robot;
    fn validate(&self) -> Result<Robot, FieldError> {
        let radius = check::positive("radius", self.radius, "m")?;
        let [length, width] = check::array::<2>(
            "footprint",
            &self.footprint,
            "two positive numbers [length, width] (m)",
        )?;
        if length <= 0.0 || width <= 0.0 {
            return Err(FieldError::new(
                "footprint",
                format!(
                    "must be two positive numbers [length, width] (m), got {:?}",
                    self.footprint
                ),
            ));
        }
        Ok(Robot {
            radius,
            length,
            width,
        })
    }
}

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
    pub robot: RawRobot,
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
    pub pipeline: crate::pipeline::RawPipeline,
}

/// The validated configuration every stage is built from.
#[derive(Debug, Clone)]
pub struct Config {
    /// Where it was read from (for messages and relative paths).
    pub source: PathBuf,
    /// Room, obstacles, tags.
    pub world: World,
    /// Robot body.
    pub robot: Robot,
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
    pub pipeline: crate::pipeline::PipelineParams,
}

impl Config {
    /// Read and validate a config file.
    pub fn load(path: &Path) -> Result<Config, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(&text, path)
    }

    /// Parse and validate `text`, reporting errors against `path`.
    pub fn parse(text: &str, path: &Path) -> Result<Config, ConfigError> {
        let raw: RawConfig = toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: path.to_path_buf(),
            line: e.span().map(|s| line_of(text, s.start)).unwrap_or(0),
            message: first_line(e.message()),
        })?;
        raw.validate(path.to_path_buf())
            .map_err(|error| ConfigError::Invalid {
                path: path.to_path_buf(),
                line: locate(text, &error.key).unwrap_or(0),
                error,
            })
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

fn first_line(s: &str) -> String {
    s.lines().next().unwrap_or("").trim().to_string()
}

/// 1-based line of byte `offset` in `text`.
pub fn line_of(text: &str, offset: usize) -> usize {
    let end = offset.min(text.len());
    text.as_bytes()[..end]
        .iter()
        .filter(|&&b| b == b'\n')
        .count()
        + 1
}

/// One step of a key path: a table key or an array index.
enum Step<'a> {
    Key(&'a str),
    Index(usize),
}

fn steps(path: &str) -> Vec<Step<'_>> {
    let mut out = Vec::new();
    for part in path.split('.') {
        let (name, rest) = match part.find('[') {
            Some(i) => (&part[..i], &part[i..]),
            None => (part, ""),
        };
        if !name.is_empty() {
            out.push(Step::Key(name));
        }
        for idx in rest.split('[').filter(|s| !s.is_empty()) {
            if let Ok(i) = idx.trim_end_matches(']').parse() {
                out.push(Step::Index(i));
            }
        }
    }
    out
}

/// A position in a parsed TOML document while walking a key path.
#[derive(Clone, Copy)]
enum Node<'a> {
    Item(&'a toml_edit::Item),
    Table(&'a toml_edit::Table),
    Value(&'a toml_edit::Value),
}

impl<'a> Node<'a> {
    /// The child at `step` and the byte offset where it is written, if known.
    fn child(self, step: &Step<'_>) -> Option<(Node<'a>, Option<usize>)> {
        match (self, step) {
            (Node::Item(it), Step::Key(k)) => {
                let (key, child) = it.as_table_like()?.get_key_value(k)?;
                Some((Node::Item(child), key.span().map(|s| s.start)))
            }
            (Node::Table(t), Step::Key(k)) => {
                let (key, child) = t.get_key_value(k)?;
                Some((Node::Item(child), key.span().map(|s| s.start)))
            }
            (Node::Value(v), Step::Key(k)) => {
                let (key, child) = v.as_inline_table()?.get_key_value(k)?;
                Some((Node::Item(child), key.span().map(|s| s.start)))
            }
            (Node::Item(it), Step::Index(i)) => {
                if let Some(aot) = it.as_array_of_tables() {
                    let t = aot.get(*i)?;
                    // A [[table]] has no span of its own; its first key's line is close.
                    let at = t.span().map(|s| s.start).or_else(|| {
                        t.iter()
                            .next()
                            .and_then(|(k, _)| t.key(k))
                            .and_then(|k| k.span())
                            .map(|s| s.start)
                    });
                    Some((Node::Table(t), at))
                } else {
                    Node::Value(it.as_value()?).child(step)
                }
            }
            (Node::Value(v), Step::Index(i)) => {
                let e = v.as_array()?.get(*i)?;
                Some((Node::Value(e), e.span().map(|s| s.start)))
            }
            (Node::Table(_), Step::Index(_)) => None,
        }
    }
}

/// The line where the key path `path` (e.g. `world.obstacles[0].size`) is written in
/// the TOML `text`, or that of the deepest enclosing key that is; `None` if not even
/// the first key is present.
pub fn locate(text: &str, path: &str) -> Option<usize> {
    let doc = toml_edit::ImDocument::parse(text).ok()?;
    let mut node = Node::Item(doc.as_item());
    let mut best = None;
    for step in steps(path) {
        match node.child(&step) {
            Some((child, at)) => {
                if let Some(at) = at {
                    best = Some(line_of(text, at));
                }
                node = child;
            }
            None => break,
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    const SRC: &str = "[world]\nwidth = 2.5\nheight = 2.5\n\n[[world.obstacles]]\ncenter = [1.0, 1.0]\nsize = [0.4, -1]\n\n[[world.obstacles]]\ncenter = [2.0, 2.0]\nsize = [0.1, 0.1]\n";

    #[test]
    fn locates_nested_keys() {
        assert_eq!(locate(SRC, "world.width"), Some(2));
        assert_eq!(locate(SRC, "world.obstacles[0].size"), Some(7));
        assert_eq!(locate(SRC, "world.obstacles[1].center"), Some(10));
        assert_eq!(locate(SRC, "world.obstacles[1].center[1]"), Some(10));
        assert_eq!(locate(SRC, "world.nothing"), Some(1));
        assert_eq!(locate(SRC, "robot.radius"), None);
    }

    #[test]
    fn line_of_counts_newlines() {
        assert_eq!(line_of("a\nb\nc", 0), 1);
        assert_eq!(line_of("a\nb\nc", 2), 2);
        assert_eq!(line_of("a\nb\nc", 100), 3);
    }

    #[test]
    fn field_error_prefix() {
        let e = FieldError::new("size", "bad")
            .within("obstacles[0]")
            .within("world");
        assert_eq!(e.key, "world.obstacles[0].size");
        let e = FieldError::new("[2]", "bad").within("obstacles");
        assert_eq!(e.key, "obstacles[2]");
    }
}
