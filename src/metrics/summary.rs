//! The figures of a run, computed once, from its records: the records gathered into
//! the run's trajectories, landmark map and errors (`RunData`), and the one summary
//! (`RunSummary`: coverage, collisions, RMSEs, NEES, latency, path, progress) that
//! `roomba sim`, `roomba run`, `roomba report` and the tests all print or check.
//!
//! Conventions: the coverage trajectory is the true one in simulation (what the floor
//! saw), else the estimated one. Pose errors compare each estimate with the truth
//! linearly interpolated at the estimate's time (estimates outside the truth's span are
//! skipped). Landmark errors compare the last landmark estimates with the true tags
//! (simulation's `TrueTags`, else the config's surveyed tags) with no alignment: the
//! `map` frame is anchored by the start pose, so any offset is a real error.

use super::coverage::{CoverageMap, CoverageSummary};
use crate::config::Config;
use crate::estimation::Learnt;
use crate::geometry::{wrap_angle, Pose2};
use crate::msg::PoseEstimate;
use crate::planning::PlanFile;
use crate::runlog::{Cells, Level, Record, Resumed, RunLog, RunLogError};
use crate::time::Time;
use nalgebra::{Matrix3, Vector2, Vector3};
use serde::Serialize;
use std::path::PathBuf;

/// Errors gathering a run's figures from its records.
#[derive(Debug, thiserror::Error)]
pub enum MetricsError {
    /// The log could not be read.
    #[error(transparent)]
    Log(#[from] RunLogError),
    /// The log has no `Meta` record (it cannot rebuild the world).
    #[error("{path}: the run log has no meta record (a log cut before its first chunk, or not a roomba run)")]
    NoMeta {
        /// The log.
        path: PathBuf,
    },
    /// The config or plan stored in the log is invalid.
    #[error("{path}: the {what} stored in the run log is invalid: {reason}")]
    Stored {
        /// The log.
        path: PathBuf,
        /// `config` or `plan`.
        what: &'static str,
        /// Why.
        reason: String,
    },
    /// The floor a resumed run's log stores for the runs before it does not fit this
    /// run's coverage grid.
    #[error("the floor stored for the runs before: {reason}")]
    PriorFloor {
        /// What does not fit.
        reason: String,
    },
}

/// A pose with its time.
pub type Timed<T> = (Time, T);

/// A landmark map snapshot: `(id, pose, covariance)` per tag.
pub type LandmarkSet = Vec<(u32, Pose2, Matrix3<f64>)>;

/// Where the true tag poses came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TagTruth {
    /// The simulator's `TrueTags` record.
    Simulation,
    /// The config's surveyed tag placements.
    Config,
}

/// One estimate compared with the truth at its time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseError {
    /// Time, s.
    pub t: Time,
    /// Estimate minus truth: x, y (m), yaw (rad, wrapped).
    pub err: Vector3<f64>,
    /// 1-sigma of x, y (m) and yaw (rad) from the estimate's covariance.
    pub sigma: Vector3<f64>,
    /// Normalized estimation error squared (3 degrees of freedom), when the
    /// covariance is invertible.
    pub nees: Option<f64>,
}

/// What kind of run a log holds, from its `Meta` record.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RunInfo {
    /// `run`, `sim-lockstep-render`, ...
    pub mode: String,
    /// Simulator seed.
    pub seed: Option<u64>,
    /// Wall-clock start.
    pub started: String,
    /// The run it resumed (`--resume`), if any.
    pub resumed: Option<Resumed>,
}

/// The start of every touch-up event's text (`touch-up N: ...`), written by the
/// control stage when a round starts or finds nothing to do.
pub const TOUCH_UP_EVENT: &str = "touch-up";

/// In a touch-up event, the words that say a round started (`touch-up N: K patches,
/// ...`).
pub const TOUCH_UP_STARTED: &str = " patches, ";

/// What the touch-up after the plan did.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TouchUpSummary {
    /// Rounds started.
    pub rounds: usize,
    /// When the first round started, s from the run's start.
    pub started_s: f64,
    /// From then to the end, s.
    pub duration_s: f64,
    /// Path driven from then on, m.
    pub path_length_m: f64,
    /// Coverage of the reachable floor before the touch-up (truth in simulation).
    pub coverage_reachable_before: f64,
    /// Coverage of the free floor before the touch-up.
    pub coverage_free_before: f64,
    /// Coverage of the reachable floor at the end.
    pub coverage_reachable_after: f64,
    /// The estimate's own coverage of the reachable floor before the touch-up.
    pub estimated_reachable_before: f64,
    /// The estimate's own coverage at the end.
    pub estimated_reachable_after: f64,
}

/// Everything a report is drawn from, gathered from the records.
#[derive(Debug, Clone)]
pub struct RunData {
    /// The log file.
    pub path: PathBuf,
    /// The validated config the run used.
    pub config: Config,
    /// The plan the run followed (`None` when the stored plan is empty).
    pub plan: Option<PlanFile>,
    /// `run`, `sim`, `lockstep`.
    pub mode: String,
    /// Simulator seed.
    pub seed: Option<u64>,
    /// Wall-clock start.
    pub started: String,
    /// True poses (simulation), time-sorted.
    pub truth: Vec<Timed<Pose2>>,
    /// Pose estimates, time-sorted.
    pub estimates: Vec<Timed<PoseEstimate>>,
    /// Landmark map snapshots, time-sorted.
    pub landmarks: Vec<Timed<LandmarkSet>>,
    /// True tag poses and their source.
    pub true_tags: Vec<(u32, Pose2)>,
    /// Where `true_tags` came from.
    pub tag_truth: TagTruth,
    /// Collisions: time, true pose and what was hit.
    pub collisions: Vec<(Time, Pose2, String)>,
    /// Capture times of the frames in which a tag was detected, time-sorted.
    pub tag_frames: Vec<Time>,
    /// Detection latency, arrival minus capture, s, per frame.
    pub detection_latency: Vec<f64>,
    /// Frames with detections.
    pub detection_frames: usize,
    /// The last progress record: (waypoints reached, total).
    pub progress: Option<(usize, usize)>,
    /// The last statistics object.
    pub stats: Option<serde_json::Value>,
    /// Events: time, level, text.
    pub events: Vec<(Time, Level, String)>,
    /// First and last record time, s.
    pub span: Option<(Time, Time)>,
    /// Records in the log.
    pub records: usize,
    /// Why the log ends early, if it does.
    pub truncated: Option<String>,
    /// The run it resumed and the floor swept before (`--resume`), if any.
    pub resumed: Option<Resumed>,
}

/// A run's first contact, against the estimate the follower steered by just before
/// it: was the robot off by more than its filter said (over-confident), or was the
/// uncertainty known and the room too small for it?
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FirstContact {
    /// Time of the contact, s.
    pub t_s: f64,
    /// What was hit, e.g. `wall` or `obstacle 2`.
    pub with: String,
    /// Estimated position minus true position, m (its length).
    pub position_error_m: f64,
    /// The estimate's largest 1-sigma of position, m.
    pub position_sigma_m: f64,
    /// The position error in sigmas of the estimate's own covariance (Mahalanobis
    /// distance, 2 dof; 2.5 or more in one contact of a hundred for a consistent
    /// filter); `None` for a singular covariance.
    pub position_sigmas: Option<f64>,
    /// Estimated minus true yaw, degrees.
    pub yaw_error_deg: f64,
    /// The estimate's 1-sigma of yaw, degrees.
    pub yaw_sigma_deg: f64,
    /// Time since the capture of the last frame with a tag detected, s; `None` when
    /// none had one before the contact.
    pub since_tag_s: Option<f64>,
}

/// What a resumed run adds to its summary: the runs before it, and the whole job.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ResumeSummary {
    /// The log it resumed.
    pub from: String,
    /// Runs before this one.
    pub runs_before: u32,
    /// The plan waypoint this run started from.
    pub from_waypoint: usize,
    /// Time of the runs before, s.
    pub prior_duration_s: f64,
    /// This run's and the runs' before, s.
    pub total_duration_s: f64,
    /// Path of all the runs, m.
    pub total_path_length_m: f64,
    /// Contacts in all the runs.
    pub total_collisions: usize,
}

impl RunData {
    /// Gather a run log's records (the config and plan come from its `Meta` record).
    pub fn from_log(log: &RunLog) -> Result<RunData, MetricsError> {
        let path = log.path.clone();
        let Some((config_toml, plan_csv, mode, seed, started, resumed)) =
            log.records.iter().find_map(|r| match r {
                Record::Meta {
                    config_toml,
                    plan_csv,
                    mode,
                    seed,
                    started,
                    resumed,
                    ..
                } => Some((config_toml, plan_csv, mode, seed, started, resumed)),
                _ => None,
            })
        else {
            return Err(MetricsError::NoMeta { path });
        };
        let stored = |what, reason: String| MetricsError::Stored {
            path: path.clone(),
            what,
            reason,
        };
        let config = Config::parse(config_toml, &path.join("meta:config.toml"))
            .map_err(|e| stored("config", e.to_string()))?;
        let plan = if plan_csv.trim().is_empty() {
            None
        } else {
            Some(
                PlanFile::parse(plan_csv, &path.join("meta:plan.csv"))
                    .map_err(|e| stored("plan", e.to_string()))?,
            )
        };
        let run = RunInfo {
            mode: mode.clone(),
            seed: *seed,
            started: started.clone(),
            resumed: resumed.as_deref().cloned(),
        };
        let mut d = RunData::from_records(path.clone(), config, plan, run, &log.records);
        d.truncated = log.truncated.clone();
        // The floor stored for the runs before must fit this run's grid.
        if let Some(r) = &d.resumed {
            for cells in std::iter::once(&r.swept_estimate).chain(&r.swept_truth) {
                d.map_of(None, &[]).add_cells(cells)?;
            }
        }
        Ok(d)
    }

    /// Gather the records of a run of `plan` with `config` (a run kept in memory; a
    /// `Meta` record among them is skipped).
    pub fn from_records(
        path: PathBuf,
        config: Config,
        plan: Option<PlanFile>,
        run: RunInfo,
        records: &[Record],
    ) -> RunData {
        let mut d = RunData {
            path,
            tag_truth: TagTruth::Config,
            true_tags: config.world.tags.iter().map(|t| (t.id, t.pose)).collect(),
            config,
            plan,
            mode: run.mode,
            seed: run.seed,
            started: run.started,
            truth: vec![],
            estimates: vec![],
            landmarks: vec![],
            collisions: vec![],
            tag_frames: vec![],
            detection_latency: vec![],
            detection_frames: 0,
            progress: None,
            stats: None,
            events: vec![],
            span: None,
            records: records.len(),
            truncated: None,
            resumed: run.resumed,
        };
        for r in records {
            if let Some(t) = r.time().filter(|t| t.is_finite()) {
                d.span = Some(match d.span {
                    None => (t, t),
                    Some((a, b)) => (a.min(t), b.max(t)),
                });
            }
            match r {
                Record::Truth { t, pose } => d.truth.push((*t, *pose)),
                Record::Estimate { t, estimate } => d.estimates.push((*t, *estimate)),
                Record::Landmarks { t, tags } => d.landmarks.push((*t, tags.clone())),
                Record::TrueTags { tags, .. } => {
                    d.true_tags = tags.clone();
                    d.tag_truth = TagTruth::Simulation;
                }
                Record::Collision { t, pose, with } => d.collisions.push((*t, *pose, with.clone())),
                Record::Detections {
                    t_capture,
                    t_arrival,
                    tags,
                    ..
                } => {
                    d.detection_frames += 1;
                    if !tags.is_empty() && t_capture.is_finite() {
                        d.tag_frames.push(*t_capture);
                    }
                    let l = t_arrival - t_capture;
                    if l.is_finite() {
                        d.detection_latency.push(l);
                    }
                }
                Record::Progress { index, total, .. } => d.progress = Some((*index, *total)),
                Record::Stats { json, .. } => {
                    // Free-form: a malformed object is kept as text rather than lost.
                    d.stats = Some(
                        serde_json::from_str(json)
                            .unwrap_or_else(|_| serde_json::Value::String(json.clone())),
                    );
                }
                Record::Event { t, level, text } => d.events.push((*t, *level, text.clone())),
                Record::Meta { .. }
                | Record::Command { .. }
                | Record::Pwm { .. }
                | Record::Frame { .. } => {}
            }
        }
        d.truth.sort_by(|a, b| a.0.total_cmp(&b.0));
        d.estimates.sort_by(|a, b| a.0.total_cmp(&b.0));
        d.landmarks.sort_by(|a, b| a.0.total_cmp(&b.0));
        d.tag_frames.sort_by(f64::total_cmp);
        d
    }

    /// True in simulation (the log has ground truth).
    pub fn has_truth(&self) -> bool {
        !self.truth.is_empty()
    }

    /// The trajectory the floor saw: the true one when there is one, else the estimate.
    pub fn coverage_trajectory(&self) -> Vec<Pose2> {
        if self.has_truth() {
            self.truth.iter().map(|p| p.1).collect()
        } else {
            self.estimates.iter().map(|e| e.1.pose).collect()
        }
    }

    /// The coverage trajectory with its times (truth in simulation, else estimates).
    pub fn timed_trajectory(&self) -> Vec<Timed<Pose2>> {
        if self.has_truth() {
            self.truth.clone()
        } else {
            self.estimates.iter().map(|(t, e)| (*t, e.pose)).collect()
        }
    }

    /// The true pose at `t`, linearly interpolated (yaw along the shorter arc);
    /// `None` outside the truth's time span.
    pub fn truth_at(&self, t: Time) -> Option<Pose2> {
        interpolate(&self.truth, t)
    }

    /// Every estimate inside the truth's span compared with the truth.
    pub fn pose_errors(&self) -> Vec<PoseError> {
        self.estimates
            .iter()
            .filter_map(|(t, e)| {
                let truth = self.truth_at(*t)?;
                let err = Vector3::new(
                    e.pose.x - truth.x,
                    e.pose.y - truth.y,
                    wrap_angle(e.pose.yaw - truth.yaw),
                );
                let sigma = Vector3::new(
                    e.cov[(0, 0)].max(0.0).sqrt(),
                    e.cov[(1, 1)].max(0.0).sqrt(),
                    e.cov[(2, 2)].max(0.0).sqrt(),
                );
                let nees = e
                    .cov
                    .try_inverse()
                    .map(|inv| (err.transpose() * inv * err)[(0, 0)])
                    .filter(|n| n.is_finite() && *n >= 0.0);
                Some(PoseError {
                    t: *t,
                    err,
                    sigma,
                    nees,
                })
            })
            .collect()
    }

    /// The run's first contact against what the estimate said just before it; `None`
    /// without a contact, or without an estimate and truth before it.
    pub fn first_contact(&self) -> Option<FirstContact> {
        let (t, _, with) = self.collisions.iter().min_by(|a, b| a.0.total_cmp(&b.0))?;
        let k = self
            .estimates
            .partition_point(|e| e.0 <= *t)
            .checked_sub(1)?;
        let (te, e) = &self.estimates[k];
        let truth = self.truth_at(*te)?;
        let err = Vector2::new(e.pose.x - truth.x, e.pose.y - truth.y);
        let cov = e.cov.fixed_view::<2, 2>(0, 0).into_owned();
        let position_sigmas = cov
            .try_inverse()
            .map(|inv| (err.transpose() * inv * err)[(0, 0)])
            .filter(|m| m.is_finite() && *m >= 0.0)
            .map(f64::sqrt);
        let seen = self.tag_frames.partition_point(|c| c <= t);
        Some(FirstContact {
            t_s: *t,
            with: with.clone(),
            position_error_m: err.norm(),
            position_sigma_m: cov.symmetric_eigenvalues().max().max(0.0).sqrt(),
            position_sigmas,
            yaw_error_deg: wrap_angle(e.pose.yaw - truth.yaw).to_degrees(),
            yaw_sigma_deg: e.cov[(2, 2)].max(0.0).sqrt().to_degrees(),
            since_tag_s: seen.checked_sub(1).map(|i| t - self.tag_frames[i]),
        })
    }

    /// The latest landmark snapshot at or before `t`.
    pub fn landmarks_at(&self, t: Time) -> Option<&LandmarkSet> {
        let k = self.landmarks.partition_point(|l| l.0 <= t);
        k.checked_sub(1).map(|k| &self.landmarks[k].1)
    }

    /// The coverage map of the coverage trajectory, evaluated exactly as `roomba
    /// coverage` evaluates a plan (same grid, safe distance and start component).
    pub fn coverage_map(&self) -> CoverageMap {
        self.coverage_map_of(&self.coverage_trajectory())
    }

    /// The coverage map of any trajectory of this run (same grid and reachability),
    /// with the floor the runs before swept (truth when this run has it).
    pub fn coverage_map_of(&self, traj: &[Pose2]) -> CoverageMap {
        let prior = self
            .resumed
            .as_ref()
            .map(|r| match (&r.swept_truth, self.has_truth()) {
                (Some(t), true) => t,
                _ => &r.swept_estimate,
            });
        self.map_of(prior, traj)
    }

    /// The coverage map of estimated poses of this run, with the floor the runs before
    /// estimated they swept (what the robot itself believes).
    pub fn estimated_map_of(&self, traj: &[Pose2]) -> CoverageMap {
        self.map_of(self.resumed.as_ref().map(|r| &r.swept_estimate), traj)
    }

    /// The run's coverage grid with `prior` visits and `traj` added.
    fn map_of(&self, prior: Option<&Cells>, traj: &[Pose2]) -> CoverageMap {
        let cfg = &self.config;
        let safe = cfg.robot.radius + cfg.planner.margin;
        let start = self
            .plan
            .as_ref()
            .and_then(|p| p.waypoints.first().map(|w| w.pos()))
            .or_else(|| traj.first().map(|p| p.translation()));
        let mut map = CoverageMap::new(&cfg.world, &cfg.robot, safe, cfg.coverage.cell, start);
        if let Some(cells) = prior {
            // Checked to fit when the log was read; cells of another grid add nothing.
            let _ = map.add_cells(cells);
        }
        map.add_trajectory(traj);
        map
    }

    /// When the first touch-up round started and how many rounds started; `None`
    /// when no touch-up was planned.
    pub fn touch_up_start(&self) -> Option<(Time, usize)> {
        let started: Vec<Time> = self
            .events
            .iter()
            .filter(|e| e.2.starts_with(TOUCH_UP_EVENT) && e.2.contains(TOUCH_UP_STARTED))
            .map(|e| e.0)
            .collect();
        started.first().map(|&t| (t, started.len()))
    }

    /// The coverage map of the trajectory before the first touch-up round (`None`
    /// without one).
    pub fn coverage_map_before_touch_up(&self) -> Option<CoverageMap> {
        let (t0, _) = self.touch_up_start()?;
        let timed = self.timed_trajectory();
        let cut = timed.partition_point(|p| p.0 < t0);
        let before: Vec<Pose2> = timed[..cut].iter().map(|p| p.1).collect();
        Some(self.coverage_map_of(&before))
    }

    /// What the touch-up did: coverage before it (the same trajectory as the run's
    /// coverage, cut at its start) and the estimate's own view before and after.
    fn touch_up_summary(
        &self,
        after: &CoverageSummary,
        before: Option<&CoverageSummary>,
    ) -> Option<TouchUpSummary> {
        let (t0, rounds) = self.touch_up_start()?;
        let timed = self.timed_trajectory();
        let cut = timed.partition_point(|p| p.0 < t0);
        let b = match before {
            Some(b) => *b,
            None => self.coverage_map_before_touch_up()?.summary(),
        };
        let est: Vec<Pose2> = self.estimates.iter().map(|e| e.1.pose).collect();
        let est_cut = self.estimates.partition_point(|e| e.0 < t0);
        let eb = self.estimated_map_of(&est[..est_cut]).summary();
        let ea = self.estimated_map_of(&est).summary();
        let path_length_m = timed[cut.saturating_sub(1)..]
            .windows(2)
            .map(|w| w[0].1.distance(&w[1].1))
            .filter(|d| d.is_finite())
            .sum();
        Some(TouchUpSummary {
            rounds,
            started_s: t0 - self.span.map_or(0.0, |s| s.0),
            duration_s: self.span.map_or(0.0, |s| s.1) - t0,
            path_length_m,
            coverage_reachable_before: b.coverage_reachable,
            coverage_free_before: b.coverage_free,
            coverage_reachable_after: after.coverage_reachable,
            estimated_reachable_before: eb.coverage_reachable,
            estimated_reachable_after: ea.coverage_reachable,
        })
    }

    /// The summary figures, with the coverage of [`RunData::coverage_map`].
    pub fn run_summary(&self) -> RunSummary {
        self.summary(&self.coverage_map().summary())
    }

    /// The summary figures, with the coverage already evaluated.
    pub fn summary(&self, coverage: &CoverageSummary) -> RunSummary {
        self.summary_with(coverage, None)
    }

    /// [`RunData::summary`] with the coverage before the touch-up too, when the caller
    /// has already evaluated it (the report draws that map).
    pub fn summary_with(
        &self,
        coverage: &CoverageSummary,
        before_touch_up: Option<&CoverageSummary>,
    ) -> RunSummary {
        let errs = self.pose_errors();
        let rms = |v: &mut dyn Iterator<Item = f64>| {
            let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x * x, n + 1));
            (n > 0).then(|| (s / n as f64).sqrt())
        };
        let pose_rmse_m = rms(&mut errs.iter().map(|e| e.err.x.hypot(e.err.y)));
        let yaw_rmse_deg = rms(&mut errs.iter().map(|e| e.err.z)).map(f64::to_degrees);
        let nees: Vec<f64> = errs.iter().filter_map(|e| e.nees).collect();
        let nees_mean = (!nees.is_empty()).then(|| nees.iter().sum::<f64>() / nees.len() as f64);
        let final_tags = self.landmarks.last().map(|l| &l.1);
        let tag_pairs: Vec<(Pose2, Pose2)> = final_tags
            .into_iter()
            .flatten()
            .filter_map(|(id, p, _)| {
                let (_, tp) = self.true_tags.iter().find(|(tid, _)| tid == id)?;
                Some((*p, *tp))
            })
            .collect();
        let landmark_rmse_m = landmark_rmse(tag_pairs.iter().copied());
        let traj = self.coverage_trajectory();
        let path_length_m = traj
            .windows(2)
            .map(|w| w[0].distance(&w[1]))
            .filter(|d| d.is_finite())
            .sum();
        let time = TimeBreakdown::of(&self.timed_trajectory());
        // Capture to the EKF: each detection record's arrival minus its capture stamp.
        let latency_p50_ms = percentile(&self.detection_latency, 0.50).map(|s| s * 1e3);
        let latency_p99_ms = percentile(&self.detection_latency, 0.99).map(|s| s * 1e3);
        let (reached, total) = self
            .progress
            .unwrap_or((0, self.plan.as_ref().map_or(0, |p| p.waypoints.len())));
        let outcome = self
            .events
            .iter()
            .rev()
            .find_map(|(_, _, text)| text.strip_prefix(RUN_ENDED).map(str::to_string));
        RunSummary {
            outcome,
            mode: self.mode.clone(),
            seed: self.seed,
            started: self.started.clone(),
            trajectory: if self.has_truth() {
                "truth"
            } else {
                "estimate"
            },
            coverage_free: coverage.coverage_free,
            coverage_reachable: coverage.coverage_reachable,
            overlap: coverage.overlap,
            collisions: self.collisions.len(),
            duration_s: self.span.map_or(0.0, |(a, b)| b - a),
            path_length_m,
            time_moving_s: time.moving,
            time_rotating_s: time.rotating,
            time_stopped_s: time.stopped,
            mean_speed_mps: if time.moving > 0.0 {
                time.distance / time.moving
            } else {
                0.0
            },
            pose_rmse_m,
            yaw_rmse_deg,
            landmark_rmse_m,
            landmarks_mapped: final_tags.map_or(0, |t| t.len()),
            landmarks_compared: tag_pairs.len(),
            landmark_truth: self.tag_truth,
            nees_mean,
            nees_samples: nees.len(),
            latency_p50_ms,
            latency_p99_ms,
            detection_frames: self.detection_frames,
            estimates: self.estimates.len(),
            waypoints_reached: reached,
            waypoints_total: total,
            plan_complete: total > 0 && reached >= total,
            warnings: self.events.iter().filter(|e| e.1 == Level::Warn).count(),
            errors: self.events.iter().filter(|e| e.1 == Level::Error).count(),
            records: self.records,
            truncated: self.truncated.is_some(),
            truncated_reason: self.truncated.clone(),
            pipeline_stats: self.stats.clone(),
            touch_up: self.touch_up_summary(coverage, before_touch_up),
            first_contact: self.first_contact(),
            resumed: self.resumed.as_ref().map(|r| {
                let duration = self.span.map_or(0.0, |(a, b)| b - a);
                ResumeSummary {
                    from: r.log.clone(),
                    runs_before: r.runs,
                    from_waypoint: r.next_waypoint,
                    prior_duration_s: r.prior_duration_s,
                    total_duration_s: r.prior_duration_s + duration,
                    total_path_length_m: r.prior_path_length_m + path_length_m,
                    total_collisions: r.prior_collisions + self.collisions.len(),
                }
            }),
        }
    }
}

/// Where a run's time went, from its trajectory.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct TimeBreakdown {
    moving: f64,
    rotating: f64,
    stopped: f64,
    /// Distance covered while moving, m.
    distance: f64,
}

/// Below this speed the base is not translating, m/s.
const MOVING_SPEED: f64 = 0.01;
/// Below this yaw rate (and not translating) the base is still, rad/s.
const ROTATING_RATE: f64 = 0.05;

impl TimeBreakdown {
    /// Each interval between two poses counted as moving, rotating or stopped by its
    /// mean speed and yaw rate.
    fn of(traj: &[Timed<Pose2>]) -> Self {
        let mut b = Self::default();
        for w in traj.windows(2) {
            let dt = w[1].0 - w[0].0;
            if !(dt.is_finite() && dt > 0.0) {
                continue;
            }
            let d = w[0].1.distance(&w[1].1);
            let turn = wrap_angle(w[1].1.yaw - w[0].1.yaw).abs();
            if !(d.is_finite() && turn.is_finite()) {
                continue;
            }
            if d / dt > MOVING_SPEED {
                b.moving += dt;
                b.distance += d;
            } else if turn / dt > ROTATING_RATE {
                b.rotating += dt;
            } else {
                b.stopped += dt;
            }
        }
        b
    }
}

/// The event text a pipeline logs as its run ends, followed by the outcome.
pub const RUN_ENDED: &str = "run ended: ";

/// RMS horizontal distance between estimated and true tag positions, over the
/// `(estimate, truth)` pairs (`None` without any): the one definition the pipeline's
/// summary and the report both use, so the two agree to the bit.
pub fn landmark_rmse(pairs: impl IntoIterator<Item = (Pose2, Pose2)>) -> Option<f64> {
    let (s, n) = pairs.into_iter().fold((0.0, 0usize), |(s, n), (e, t)| {
        (
            s + (e.translation() - t.translation()).norm_squared(),
            n + 1,
        )
    });
    (n > 0).then(|| (s / n as f64).sqrt())
}

/// Nearest-rank percentile `q` in [0, 1] of `v` (`None` when empty).
pub fn percentile(v: &[f64], q: f64) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let rank = (q * s.len() as f64).ceil().max(1.0) as usize;
    Some(s[rank.min(s.len()) - 1])
}

/// `track` (time-sorted) at `t`, linearly interpolated; `None` outside its span.
pub fn interpolate(track: &[Timed<Pose2>], t: Time) -> Option<Pose2> {
    let (first, last) = (track.first()?, track.last()?);
    if !(t >= first.0 && t <= last.0) {
        return None;
    }
    let k = track.partition_point(|p| p.0 < t);
    if k == 0 {
        return Some(first.1);
    }
    let (a, b) = (&track[k - 1], &track[k]);
    let dt = b.0 - a.0;
    let f = if dt > 0.0 { (t - a.0) / dt } else { 1.0 };
    Some(Pose2::new(
        a.1.x + (b.1.x - a.1.x) * f,
        a.1.y + (b.1.y - a.1.y) * f,
        a.1.yaw + wrap_angle(b.1.yaw - a.1.yaw) * f,
    ))
}

/// The figures of one run (`summary.json`, `roomba report --json`). Figures that need
/// ground truth or data the log lacks are `null`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RunSummary {
    /// How the run ended (`done`, `timeout`, `aborted: ...`), from its last
    /// `run ended: ...` event; `None` for a log cut before the end.
    pub outcome: Option<String>,
    /// `run`, `sim` or `lockstep`.
    pub mode: String,
    /// Simulator seed.
    pub seed: Option<u64>,
    /// Wall-clock start.
    pub started: String,
    /// Which trajectory coverage and path length use: `truth` or `estimate`.
    pub trajectory: &'static str,
    /// Covered / free floor cells, 0..1.
    pub coverage_free: f64,
    /// Covered / reachable floor cells, 0..1.
    pub coverage_reachable: f64,
    /// Cells covered twice or more / covered, 0..1.
    pub overlap: f64,
    /// Collision events.
    pub collisions: usize,
    /// Last minus first record time, s.
    pub duration_s: f64,
    /// Length of the coverage trajectory, m.
    pub path_length_m: f64,
    /// Time spent translating (faster than 1 cm/s), s.
    pub time_moving_s: f64,
    /// Time spent turning in place (not translating, faster than 0.05 rad/s), s.
    pub time_rotating_s: f64,
    /// Time spent still (neither), s; the three add up to the trajectory's span.
    pub time_stopped_s: f64,
    /// Mean translational speed while moving, m/s.
    pub mean_speed_mps: f64,
    /// Position RMSE of the estimates against interpolated truth, m.
    pub pose_rmse_m: Option<f64>,
    /// Yaw RMSE, degrees.
    pub yaw_rmse_deg: Option<f64>,
    /// Position RMSE of the final tag estimates against the true tags (no alignment), m.
    pub landmark_rmse_m: Option<f64>,
    /// Tags in the final map.
    pub landmarks_mapped: usize,
    /// Tags compared (mapped and with a true pose).
    pub landmarks_compared: usize,
    /// Where the true tags came from.
    pub landmark_truth: TagTruth,
    /// Mean 3-DOF pose NEES (a consistent filter gives about 3).
    pub nees_mean: Option<f64>,
    /// Estimates that entered the NEES mean.
    pub nees_samples: usize,
    /// Capture-to-EKF latency (arrival minus capture of each detection record),
    /// median, ms.
    pub latency_p50_ms: Option<f64>,
    /// Capture-to-EKF latency, 99th percentile, ms.
    pub latency_p99_ms: Option<f64>,
    /// Detection records (frames).
    pub detection_frames: usize,
    /// Estimate records.
    pub estimates: usize,
    /// Waypoints reached (last progress record).
    pub waypoints_reached: usize,
    /// Waypoints in the plan.
    pub waypoints_total: usize,
    /// Every waypoint reached.
    pub plan_complete: bool,
    /// Warning events.
    pub warnings: usize,
    /// Error events.
    pub errors: usize,
    /// Records read.
    pub records: usize,
    /// The log was cut short (a killed run): the figures cover what is there.
    pub truncated: bool,
    /// Why it ends early.
    pub truncated_reason: Option<String>,
    /// The pipeline's last statistics object, as logged.
    pub pipeline_stats: Option<serde_json::Value>,
    /// What the touch-up after the plan did (none planned: `None`).
    pub touch_up: Option<TouchUpSummary>,
    /// The runs this one resumed (`--resume`; coverage counts their floor too).
    pub resumed: Option<ResumeSummary>,
    /// The first contact, with the estimate's error and uncertainty then (simulation).
    pub first_contact: Option<FirstContact>,
}

impl RunSummary {
    /// The printed table, one `name  value` line per figure.
    pub fn table(&self) -> String {
        let opt = |v: Option<f64>, unit: &str, prec: usize| match v {
            Some(x) => format!("{x:.prec$} {unit}"),
            None => "n/a".to_string(),
        };
        let mut rows: Vec<(&str, String)> = vec![
            (
                "outcome",
                self.outcome
                    .clone()
                    .unwrap_or_else(|| "unknown (log cut before the end)".into()),
            ),
            (
                "mode",
                format!(
                    "{} (seed {})",
                    self.mode,
                    self.seed.map_or("-".into(), |s| s.to_string())
                ),
            ),
            ("duration", format!("{:.1} s", self.duration_s)),
            (
                "time",
                format!(
                    "{:.1} s moving at {:.3} m/s, {:.1} s rotating, {:.1} s stopped",
                    self.time_moving_s,
                    self.mean_speed_mps,
                    self.time_rotating_s,
                    self.time_stopped_s
                ),
            ),
            (
                "path length",
                format!("{:.2} m ({})", self.path_length_m, self.trajectory),
            ),
            (
                "coverage (free)",
                format!("{:.2} %", 100.0 * self.coverage_free),
            ),
            (
                "coverage (reachable)",
                format!("{:.2} %", 100.0 * self.coverage_reachable),
            ),
            ("overlap", format!("{:.1} %", 100.0 * self.overlap)),
            (
                "touch-up",
                match &self.touch_up {
                    Some(u) => format!(
                        "{} rounds, {:.1} s, {:.2} m: reachable {:.2} % -> {:.2} % (estimate {:.2} % -> {:.2} %)",
                        u.rounds,
                        u.duration_s,
                        u.path_length_m,
                        100.0 * u.coverage_reachable_before,
                        100.0 * u.coverage_reachable_after,
                        100.0 * u.estimated_reachable_before,
                        100.0 * u.estimated_reachable_after
                    ),
                    None => "none".to_string(),
                },
            ),
            ("collisions", self.collisions.to_string()),
            (
                "first contact",
                match &self.first_contact {
                    Some(c) => format!(
                        "{:.1} s, {}: {:.1} cm off at {} (sigma {:.1} cm), yaw {:+.1} deg (sigma {:.1}), {}",
                        c.t_s,
                        c.with,
                        100.0 * c.position_error_m,
                        c.position_sigmas
                            .map_or("? sigma".to_string(), |m| format!("{m:.1} sigma")),
                        100.0 * c.position_sigma_m,
                        c.yaw_error_deg,
                        c.yaw_sigma_deg,
                        c.since_tag_s
                            .map_or("no tag seen before".to_string(), |s| format!(
                                "{s:.1} s since a tag"
                            ))
                    ),
                    None if self.collisions == 0 => "none".to_string(),
                    None => "no estimate before it".to_string(),
                },
            ),
            (
                "resumed",
                match &self.resumed {
                    Some(r) => format!(
                        "from {} at waypoint {} ({} run(s) before, {:.1} s): all runs {:.1} s, {:.2} m, {} collisions",
                        r.from,
                        r.from_waypoint,
                        r.runs_before,
                        r.prior_duration_s,
                        r.total_duration_s,
                        r.total_path_length_m,
                        r.total_collisions
                    ),
                    None => "no".to_string(),
                },
            ),
            (
                "waypoints",
                format!(
                    "{}/{}{}",
                    self.waypoints_reached,
                    self.waypoints_total,
                    if self.plan_complete {
                        " (complete)"
                    } else {
                        ""
                    }
                ),
            ),
            (
                "pose RMSE",
                opt(self.pose_rmse_m.map(|m| m * 100.0), "cm", 2),
            ),
            ("yaw RMSE", opt(self.yaw_rmse_deg, "deg", 2)),
            (
                "landmark RMSE",
                format!(
                    "{} ({} of {} tags, truth: {})",
                    opt(self.landmark_rmse_m.map(|m| m * 100.0), "cm", 2),
                    self.landmarks_compared,
                    self.landmarks_mapped,
                    match self.landmark_truth {
                        TagTruth::Simulation => "simulation",
                        TagTruth::Config => "config",
                    }
                ),
            ),
            ("NEES mean (3 dof)", opt(self.nees_mean, "", 2)),
            (
                "latency p50 / p99",
                format!(
                    "{} / {}",
                    opt(self.latency_p50_ms, "ms", 0),
                    opt(self.latency_p99_ms, "ms", 0),
                ),
            ),
            (
                "events",
                format!("{} warnings, {} errors", self.warnings, self.errors),
            ),
            ("records", self.records.to_string()),
        ];
        // What the filter learnt, from the runner's own statistics (both runners log it).
        let learnt = self
            .pipeline_stats
            .as_ref()
            .and_then(|v| v.get("learnt"))
            .and_then(|v| serde_json::from_value::<Learnt>(v.clone()).ok())
            .and_then(|l| l.line());
        if let Some(l) = learnt {
            rows.push(("filter learnt", l));
        }
        if let Some(r) = &self.truncated_reason {
            rows.push(("TRUNCATED", r.clone()));
        }
        let mut out = String::new();
        for (k, v) in rows {
            out.push_str(&format!("{k:<22} {v}\n"));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msg::TagMeasurement;

    /// The `Meta` record of a simulated run of `config_toml` with no plan.
    fn meta(config_toml: &str) -> Record {
        Record::Meta {
            config_toml: config_toml.into(),
            plan_csv: String::new(),
            camera_toml: String::new(),
            mode: "sim".into(),
            seed: None,
            started: String::new(),
            motors_toml: String::new(),
            start: None,
            randomized: None,
            resumed: None,
        }
    }

    #[test]
    fn time_is_split_into_moving_rotating_and_stopped() {
        // 2 s still, 4 s at 0.1 m/s, 3 s turning at 0.5 rad/s, 1 s still.
        let mut traj = vec![];
        let mut pose = Pose2::new(1.0, 1.0, 0.0);
        let mut t = 0.0;
        for k in 0..100 {
            traj.push((t, pose));
            let dt = 0.1;
            pose = match k {
                20..=59 => Pose2::new(pose.x + 0.1 * dt, pose.y, pose.yaw),
                60..=89 => Pose2::new(pose.x, pose.y, wrap_angle(pose.yaw + 0.5 * dt)),
                _ => pose,
            };
            t += dt;
        }
        let b = TimeBreakdown::of(&traj);
        let near = |a: f64, b: f64| (a - b).abs() < 1e-9;
        assert!(near(b.moving, 4.0) && near(b.rotating, 3.0), "{b:?}");
        assert!(near(b.stopped, 9.9 - 7.0), "{b:?}");
        assert!(near(b.distance / b.moving, 0.1), "{b:?}");
        // NaN poses and repeated stamps are skipped, not counted.
        let bad = vec![
            (0.0, pose),
            (0.0, pose),
            (0.1, Pose2::new(f64::NAN, 0.0, 0.0)),
        ];
        assert_eq!(TimeBreakdown::of(&bad), TimeBreakdown::default());
    }

    #[test]
    fn percentile_is_nearest_rank() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(percentile(&v, 0.99), Some(99.0));
        assert_eq!(percentile(&v, 0.5), Some(50.0));
        assert_eq!(percentile(&[3.0], 0.99), Some(3.0));
        assert_eq!(percentile(&[], 0.5), None);
    }

    #[test]
    fn yaw_error_wraps() {
        let recs = vec![
            meta("[world]\nwidth = 1.0\nheight = 1.0\n"),
            Record::Truth {
                t: 0.0,
                pose: Pose2::new(0.5, 0.5, -3.13),
            },
            Record::Truth {
                t: 1.0,
                pose: Pose2::new(0.5, 0.5, -3.13),
            },
            Record::Estimate {
                t: 0.5,
                estimate: PoseEstimate {
                    pose: Pose2::new(0.5, 0.5, 3.13),
                    cov: Matrix3::identity(),
                },
            },
        ];
        let log = RunLog {
            path: PathBuf::from("x"),
            records: recs,
            truncated: None,
        };
        let d = RunData::from_log(&log).unwrap();
        let e = d.pose_errors();
        assert_eq!(e.len(), 1);
        let want = 2.0 * std::f64::consts::PI - 6.26;
        assert!((e[0].err.z + want).abs() < 1e-9, "{}", e[0].err.z);
        assert!(d.plan.is_none());
    }

    #[test]
    fn the_first_contact_is_set_against_the_estimate_before_it() {
        let tag = TagMeasurement {
            id: 3,
            rel: Pose2::new(1.0, 0.0, 3.1),
            cov: Matrix3::identity() * 1e-4,
            lens: nalgebra::Vector3::zeros(),
        };
        let frame = |t: f64, tags: Vec<TagMeasurement>| Record::Detections {
            t_capture: t,
            t_arrival: t + 0.1,
            frame_seq: 0,
            tags,
        };
        // 3 cm off in x with sigma 1 cm across x and 2 cm along y: 3 sigma.
        let estimate = |t: f64| Record::Estimate {
            t,
            estimate: PoseEstimate {
                pose: Pose2::new(0.53, 0.2, 0.1),
                cov: Matrix3::from_diagonal(&Vector3::new(1e-4, 4e-4, 0.0004)),
            },
        };
        let truth = |t: f64| Record::Truth {
            t,
            pose: Pose2::new(0.5, 0.2, 0.1 - 0.02),
        };
        let recs = vec![
            meta("[world]\nwidth = 2.0\nheight = 2.0\n"),
            truth(0.0),
            truth(10.0),
            frame(1.0, vec![tag]),
            frame(2.0, vec![]),
            estimate(2.9),
            Record::Collision {
                t: 3.5,
                pose: Pose2::new(0.5, 0.2, 0.08),
                with: "wall".into(),
            },
            // Later ones are not the first; the estimate after it is not the one before.
            Record::Collision {
                t: 4.0,
                pose: Pose2::new(0.5, 0.2, 0.08),
                with: "obstacle 1".into(),
            },
            estimate(3.6),
        ];
        let log = RunLog {
            path: PathBuf::from("x"),
            records: recs,
            truncated: None,
        };
        let d = RunData::from_log(&log).unwrap();
        let c = d.first_contact().unwrap();
        let near = |a: f64, b: f64| (a - b).abs() < 1e-9;
        assert!(near(c.t_s, 3.5) && c.with == "wall", "{c:?}");
        assert!(near(c.position_error_m, 0.03), "{c:?}");
        assert!(near(c.position_sigmas.unwrap(), 3.0), "{c:?}");
        assert!(near(c.position_sigma_m, 0.02), "{c:?}");
        assert!(near(c.yaw_error_deg, 0.02f64.to_degrees()), "{c:?}");
        assert!(near(c.yaw_sigma_deg, 0.02f64.to_degrees()), "{c:?}");
        // The last frame with a tag was captured at 1 s; the one at 2 s saw none.
        assert!(near(c.since_tag_s.unwrap(), 2.5), "{c:?}");
        let table = d.run_summary().table();
        assert!(
            table.contains("3.0 sigma") && table.contains("2.5 s since a tag"),
            "{table}"
        );
        // No contact, none; a contact before any estimate, none either.
        let mut quiet = d.clone();
        quiet.collisions.clear();
        assert_eq!(quiet.first_contact(), None);
        let mut early = d.clone();
        early.collisions = vec![(1.0, Pose2::new(0.5, 0.2, 0.0), "wall".into())];
        assert_eq!(early.first_contact(), None);
    }

    #[test]
    fn interpolation_takes_the_short_arc() {
        let track = vec![
            (0.0, Pose2::new(0.0, 0.0, 3.0)),
            (1.0, Pose2::new(1.0, 2.0, -3.0)),
        ];
        let p = interpolate(&track, 0.5).unwrap();
        assert!((p.x - 0.5).abs() < 1e-12 && (p.y - 1.0).abs() < 1e-12);
        assert!(
            (p.yaw.abs() - std::f64::consts::PI).abs() < 1e-9,
            "{}",
            p.yaw
        );
        assert!(interpolate(&track, 1.5).is_none());
        assert!(interpolate(&track, -0.1).is_none());
        assert_eq!(interpolate(&track, 1.0).unwrap(), track[1].1);
    }
}
