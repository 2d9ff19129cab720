//! `roomba replay`: re-run the EKF and the follower on a run log's recorded inputs (the
//! detections and the commands, in the order the EKF applied them) and compare every
//! estimate and every command with the recorded one, bit for bit.

use super::stages::{ControlStage, EstimatorStage, RunLimits, CAMERA_RESUMED, CAMERA_STALLED};
use super::PipelineError;
use crate::config::Config;
use crate::drive::MotorCalib;
use crate::geometry::Pose2;
use crate::msg::{PoseEstimate, TagDetections, Twist};
use crate::planning::PlanFile;
use crate::runlog::{Record, RunLog};
use crate::time::{Stamped, Time};
use crate::vision::CameraModel;
use serde::Serialize;
use std::collections::VecDeque;
use std::path::Path;

/// How many replayed estimates are kept for the follower's lookups: the follower
/// steps on an estimate a few control periods old at most (newest-kept queue of one).
const FOLLOWER_LOOKBACK: usize = 256;

/// What a replay found.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct ReplayReport {
    /// Estimates recomputed.
    pub estimates: usize,
    /// Estimates bit-identical to the recorded ones.
    pub estimates_identical: usize,
    /// Commands recomputed by the follower.
    pub commands: usize,
    /// Commands bit-identical to the recorded ones.
    pub commands_identical: usize,
    /// Detection records re-applied.
    pub detections: usize,
    /// The first difference: record index, time and what differed.
    pub first_mismatch: Option<String>,
    /// The log ended early (killed run); the replay covers what is there.
    pub truncated: bool,
}

impl ReplayReport {
    /// Every recomputed value matched.
    pub fn identical(&self) -> bool {
        self.estimates_identical == self.estimates && self.commands_identical == self.commands
    }
}

/// Errors of replay that are about the log, not the code.
fn bad(log: &RunLog, what: &str) -> PipelineError {
    PipelineError::Stage(format!("{}: {what}", log.path.display()))
}

/// The bits of an estimate (pose and covariance), for exact comparison.
fn bits(e: &PoseEstimate) -> [u64; 12] {
    let mut b = [0u64; 12];
    b[0] = e.pose.x.to_bits();
    b[1] = e.pose.y.to_bits();
    b[2] = e.pose.yaw.to_bits();
    for (k, v) in e.cov.iter().enumerate() {
        b[3 + k] = v.to_bits();
    }
    b
}

fn twist_bits(t: &Twist) -> [u64; 3] {
    [t.vx.to_bits(), t.vy.to_bits(), t.wz.to_bits()]
}

/// Replay `log`.
pub fn replay(log: &RunLog) -> Result<ReplayReport, PipelineError> {
    let Some((config_toml, plan_csv, motors_toml, camera_toml, start, resumed)) =
        log.records.iter().find_map(|r| match r {
            Record::Meta {
                config_toml,
                plan_csv,
                motors_toml,
                camera_toml,
                start,
                resumed,
                ..
            } => Some((
                config_toml,
                plan_csv,
                motors_toml,
                camera_toml,
                *start,
                resumed,
            )),
            _ => None,
        })
    else {
        return Err(bad(log, "no meta record: nothing to rebuild the run from"));
    };
    let Some([t0, x, y, yaw]) = start else {
        return Err(bad(
            log,
            "the meta record has no start pose (written before replay existed)",
        ));
    };
    let cfg = Config::parse(config_toml, &log.path.join("meta:config.toml"))
        .map_err(|e| bad(log, &format!("stored config: {e}")))?;
    let plan = PlanFile::parse(plan_csv, &log.path.join("meta:plan.csv"))
        .map_err(|e| bad(log, &format!("stored plan: {e}")))?;
    let calib = if motors_toml.trim().is_empty() {
        MotorCalib::default()
    } else {
        MotorCalib::parse(motors_toml, &log.path.join("meta:motors.toml"))
            .map_err(|e| bad(log, &format!("stored motor calibration: {e}")))?
    };
    let p = &cfg.pipeline;
    let base = RunLimits::from_config(&cfg, &plan.waypoints);
    let limits = RunLimits {
        timeout: t0 + base.timeout,
        first_fix_timeout: if p.first_fix_timeout > 0.0 {
            t0 + p.first_fix_timeout
        } else {
            0.0
        },
        ..base
    };
    // A resumed run starts from what its meta stored of the run before.
    let mut ekf = match resumed {
        Some(r) => EstimatorStage::resumed(&cfg, t0, r)?,
        None => EstimatorStage::new(&cfg, t0, Pose2::new(x, y, yaw))?,
    };
    // The camera the run predicted its looks for a tag with.
    let camera = if camera_toml.trim().is_empty() {
        None
    } else {
        Some(
            CameraModel::parse(camera_toml, &log.path.join("meta:camera.toml"))
                .map_err(|e| bad(log, &format!("stored camera calibration: {e}")))?,
        )
    };
    let mut control = ControlStage::new(&cfg, &calib, camera.as_ref(), &plan.waypoints, limits)?;
    if let Some(r) = resumed {
        control.resume(r, &plan.waypoints)?;
    }
    let mut recent: VecDeque<(Time, PoseEstimate, bool, bool)> = VecDeque::new();
    let mut camera_ok = true;
    let mut rep = ReplayReport {
        truncated: log.truncated.is_some(),
        ..ReplayReport::default()
    };
    let mismatch = |rep: &mut ReplayReport, text: String| {
        if rep.first_mismatch.is_none() {
            rep.first_mismatch = Some(text);
        }
    };
    for (index, r) in log.records.iter().enumerate() {
        match r {
            Record::Detections {
                t_capture,
                frame_seq,
                tags,
                ..
            } => {
                ekf.detections(&Stamped::new(
                    *t_capture,
                    TagDetections {
                        frame_seq: *frame_seq,
                        tags: tags.clone(),
                    },
                ))?;
                rep.detections += 1;
            }
            Record::Estimate { t, estimate } => {
                let e = ekf.tick(*t)?;
                rep.estimates += 1;
                if bits(&e) == bits(estimate) {
                    rep.estimates_identical += 1;
                } else {
                    mismatch(
                        &mut rep,
                        format!(
                            "record {index}: estimate at t = {t}: replayed {:?}, recorded {:?}",
                            e.pose, estimate.pose
                        ),
                    );
                }
                recent.push_back((*t, e, ekf.fixed(), camera_ok));
                if recent.len() > FOLLOWER_LOOKBACK {
                    recent.pop_front();
                }
            }
            Record::Command { t, twist } => {
                // The follower stepped on the estimate of time `t`: re-run that step.
                let Some(&(_, e, fixed, cam)) = recent.iter().rev().find(|(te, ..)| te == t) else {
                    mismatch(
                        &mut rep,
                        format!("record {index}: command at t = {t} has no estimate at that time"),
                    );
                    ekf.control(*t, *twist)?;
                    continue;
                };
                let step = control.step(*t, &e, fixed, cam);
                rep.commands += 1;
                if twist_bits(&step.cmd.expected) == twist_bits(twist) {
                    rep.commands_identical += 1;
                } else {
                    mismatch(
                        &mut rep,
                        format!(
                            "record {index}: command at t = {t}: replayed {:?}, recorded {:?}",
                            step.cmd.expected, twist
                        ),
                    );
                }
                // The recorded command is what the robot did: the EKF takes that one.
                ekf.control(*t, *twist)?;
            }
            Record::Event { text, .. } if text.starts_with(CAMERA_STALLED) => camera_ok = false,
            Record::Event { text, .. } if text.starts_with(CAMERA_RESUMED) => camera_ok = true,
            _ => {}
        }
    }
    Ok(rep)
}

/// Replay the run log at `path` (a `.mcap` file or a run folder).
pub fn replay_file(path: &Path) -> Result<ReplayReport, PipelineError> {
    let log = crate::runlog::read_run_log(path).map_err(|e| PipelineError::Stage(e.to_string()))?;
    replay(&log)
}
