//! What a run produced, kept in memory as it goes (estimates, detections, commands,
//! events, and in simulation the ground truth), and the figures computed from it.

use crate::config::{Config, Robot};
use crate::estimation::{Counters, Estimator, Landmark, UpdateOutcome};
use crate::geometry::{wrap_angle, Pose2};
use crate::hw::serial::DriverStats;
use crate::msg::{PoseEstimate, TagDetections, Twist, WheelPwm};
use crate::planning::Waypoint;
use crate::report::coverage::{CoverageMap, CoverageSummary};
use crate::report::run_report::landmark_rmse;
use crate::sim::{CollisionEvent, Simulator, TruthSample};
use crate::time::Time;
use crate::world::{TagPlacement, World};
use serde::Serialize;

/// How a run ended.
#[derive(Debug, Clone, PartialEq)]
pub enum RunOutcome {
    /// The plan was completed.
    Done,
    /// The time limit was reached first.
    Timeout,
    /// Stopped early, with the reason.
    Aborted(String),
}

impl std::fmt::Display for RunOutcome {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            RunOutcome::Done => write!(f, "done"),
            RunOutcome::Timeout => write!(f, "timeout"),
            RunOutcome::Aborted(r) => write!(f, "aborted: {r}"),
        }
    }
}

/// Everything recorded during one run.
#[derive(Debug, Clone)]
pub struct RunTrace {
    /// The world the run happened in.
    pub world: World,
    /// The robot body (coverage footprint, safe distance).
    pub robot: Robot,
    /// Required clearance, m.
    pub safe_dist: f64,
    /// Coverage cell, m.
    pub coverage_cell: f64,
    /// The plan followed.
    pub plan: Vec<Waypoint>,
    /// Where the robot started.
    pub start: Pose2,
    /// EKF output at each control tick.
    pub estimates: Vec<(Time, PoseEstimate)>,
    /// Detections: capture time, arrival time, tags, what the EKF did with each.
    pub detections: Vec<(Time, Time, TagDetections, Vec<UpdateOutcome>)>,
    /// Commanded (expected) twist and PWM at each control tick.
    pub commands: Vec<(Time, Twist, WheelPwm)>,
    /// PWM the driver actually wrote, when it wrote.
    pub sent_pwm: Vec<(Time, WheelPwm)>,
    /// Follower progress: time, waypoint index, distance remaining.
    pub progress: Vec<(Time, usize, f64)>,
    /// Waypoints reached.
    pub reached: usize,
    /// Notable events.
    pub events: Vec<(Time, String)>,
    /// Ground truth (simulation only).
    pub truth: Vec<TruthSample>,
    /// Collisions (simulation only).
    pub collisions: Vec<CollisionEvent>,
    /// Final landmark estimates.
    pub landmarks: Vec<Landmark>,
    /// True tags (simulation) or the configured ones.
    pub true_tags: Vec<TagPlacement>,
    /// EKF counters at the end.
    pub counters: Counters,
    /// Serial driver statistics.
    pub driver: DriverStats,
    /// How it ended.
    pub outcome: RunOutcome,
}

/// The figures of a run (`roomba sim --json`, `summary.json`).
#[derive(Debug, Clone, Serialize)]
pub struct RunSummary {
    /// "done", "timeout" or "aborted: ...".
    pub outcome: String,
    /// Covered fraction of the free floor (true footprint in simulation).
    pub coverage_free: f64,
    /// Covered fraction of the reachable floor.
    pub coverage_reachable: f64,
    /// Fraction of covered cells visited twice or more.
    pub overlap: f64,
    /// Collisions with walls or obstacles.
    pub collisions: usize,
    /// Run time, s.
    pub duration_s: f64,
    /// Distance travelled (true path in simulation), m.
    pub path_length_m: f64,
    /// RMS position error of the estimate against the truth, m.
    pub pose_rmse_m: f64,
    /// RMS yaw error, degrees.
    pub yaw_rmse_deg: f64,
    /// RMS position error of the final tag estimates, m.
    pub landmark_rmse_m: f64,
    /// Mean normalised estimation error squared (3 dof; 3 is consistent).
    pub nees_mean: f64,
    /// Capture-to-EKF latency, median, ms.
    pub latency_p50_ms: f64,
    /// Capture-to-EKF latency, 99th percentile, ms.
    pub latency_p99_ms: f64,
    /// Waypoints reached.
    pub waypoints_reached: usize,
    /// Waypoints in the plan.
    pub waypoints_total: usize,
    /// True when the plan was completed.
    pub plan_complete: bool,
    /// Tag measurements applied by the EKF.
    pub measurements_applied: u64,
    /// Tags initialised.
    pub landmarks_initialized: u64,
    /// Measurements rejected by the Mahalanobis gate.
    pub measurements_gated: u64,
    /// Measurements rejected for other reasons (NaN, too old, ...).
    pub measurements_rejected: u64,
    /// Frames the driver sent.
    pub driver_cycles: u64,
    /// Driver cycles that sent zeros because the command was stale.
    pub driver_stale_cycles: u64,
}

impl RunTrace {
    /// An empty trace for a run of `plan` from `start`.
    pub fn new(cfg: &Config, plan: &[Waypoint], start: Pose2) -> Self {
        RunTrace {
            world: cfg.world.clone(),
            robot: cfg.robot.clone(),
            safe_dist: cfg.robot.radius + cfg.planner.margin,
            coverage_cell: cfg.coverage.cell,
            plan: plan.to_vec(),
            start,
            estimates: Vec::new(),
            detections: Vec::new(),
            commands: Vec::new(),
            sent_pwm: Vec::new(),
            progress: Vec::new(),
            reached: 0,
            events: Vec::new(),
            truth: Vec::new(),
            collisions: Vec::new(),
            landmarks: Vec::new(),
            true_tags: cfg.world.tags.clone(),
            counters: Counters::default(),
            driver: DriverStats::default(),
            outcome: RunOutcome::Timeout,
        }
    }

    /// Note an event.
    pub fn event(&mut self, t: Time, text: &str) {
        tracing::info!(t, "{text}");
        self.events.push((t, text.to_string()));
    }

    /// Copy the end state out of the simulator and the estimator.
    pub fn finish(
        &mut self,
        sim: &Simulator,
        est: &Estimator,
        outcome: RunOutcome,
        driver: DriverStats,
    ) {
        self.truth = sim.truth().to_vec();
        self.collisions = sim.collisions().to_vec();
        self.true_tags = sim.true_tags().to_vec();
        self.landmarks = est.landmarks();
        self.counters = *est.counters();
        self.driver = driver;
        self.outcome = outcome;
    }

    /// The true pose at `t` (nearest physics step), if there is ground truth.
    pub fn truth_at(&self, t: Time) -> Option<Pose2> {
        if self.truth.is_empty() {
            return None;
        }
        let k = self.truth.partition_point(|s| s.time < t);
        let nearer_before = k == self.truth.len()
            || (k > 0 && (t - self.truth[k - 1].time) < (self.truth[k].time - t));
        let k = if nearer_before { k - 1 } else { k };
        Some(self.truth[k].pose)
    }

    /// Coverage of the run: the true trajectory in simulation, else the estimates.
    pub fn coverage(&self) -> (CoverageMap, CoverageSummary) {
        let poses: Vec<Pose2> = if self.truth.is_empty() {
            self.estimates.iter().map(|(_, e)| e.pose).collect()
        } else {
            self.truth.iter().map(|s| s.pose).collect()
        };
        let start = Some(self.start.translation());
        let mut map = CoverageMap::new(
            &self.world,
            &self.robot,
            self.safe_dist,
            self.coverage_cell,
            start,
        );
        map.add_trajectory(&poses);
        let s = map.summary();
        (map, s)
    }

    /// The figures.
    pub fn summary(&self) -> RunSummary {
        let (_, cov) = self.coverage();
        let (mut se, mut se_yaw, mut n, mut nees, mut n_nees) = (0.0, 0.0, 0usize, 0.0, 0usize);
        for (t, e) in &self.estimates {
            let Some(truth) = self.truth_at(*t) else {
                break;
            };
            let err = nalgebra::Vector3::new(
                e.pose.x - truth.x,
                e.pose.y - truth.y,
                wrap_angle(e.pose.yaw - truth.yaw),
            );
            se += err.x * err.x + err.y * err.y;
            se_yaw += err.z * err.z;
            n += 1;
            if let Some(inv) = e.cov.try_inverse() {
                let v = (err.transpose() * inv * err)[(0, 0)];
                if v.is_finite() {
                    nees += v;
                    n_nees += 1;
                }
            }
        }
        let rms = |s: f64, n: usize| {
            if n == 0 {
                f64::NAN
            } else {
                (s / n as f64).sqrt()
            }
        };
        let landmark_rmse_m = landmark_rmse(self.landmarks.iter().filter_map(|l| {
            let t = self.true_tags.iter().find(|t| t.id == l.id)?;
            Some((l.pose, t.pose))
        }))
        .unwrap_or(f64::NAN);
        let mut lat: Vec<f64> = self
            .detections
            .iter()
            .map(|(c, a, _, _)| (a - c) * 1e3)
            .collect();
        lat.sort_by(f64::total_cmp);
        let pct = |q: f64| {
            if lat.is_empty() {
                f64::NAN
            } else {
                lat[((lat.len() - 1) as f64 * q).round() as usize]
            }
        };
        let path: f64 = if self.truth.is_empty() {
            self.estimates
                .windows(2)
                .map(|w| w[0].1.pose.distance(&w[1].1.pose))
                .sum()
        } else {
            self.truth
                .windows(2)
                .map(|w| w[0].pose.distance(&w[1].pose))
                .sum()
        };
        let duration = self
            .truth
            .last()
            .map(|s| s.time)
            .or(self.estimates.last().map(|e| e.0))
            .unwrap_or(0.0);
        let c = &self.counters;
        RunSummary {
            outcome: self.outcome.to_string(),
            coverage_free: cov.coverage_free,
            coverage_reachable: cov.coverage_reachable,
            overlap: cov.overlap,
            collisions: self.collisions.len(),
            duration_s: duration,
            path_length_m: path,
            pose_rmse_m: rms(se, n),
            yaw_rmse_deg: rms(se_yaw, n).to_degrees(),
            landmark_rmse_m,
            nees_mean: if n_nees == 0 {
                f64::NAN
            } else {
                nees / n_nees as f64
            },
            latency_p50_ms: pct(0.5),
            latency_p99_ms: pct(0.99),
            waypoints_reached: self.reached,
            waypoints_total: self.plan.len(),
            plan_complete: self.outcome == RunOutcome::Done,
            measurements_applied: c.applied,
            landmarks_initialized: c.initialized,
            measurements_gated: c.gated,
            measurements_rejected: c.rejected_nan
                + c.rejected_invalid
                + c.unknown_tag
                + c.too_old
                + c.too_new,
            driver_cycles: self.driver.cycles,
            driver_stale_cycles: self.driver.stale_cycles,
        }
    }
}
