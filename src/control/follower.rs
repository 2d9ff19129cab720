//! The waypoint follower: tracks each plan segment through a look-ahead point (PID on
//! the position error in `map`, rotated into the body frame so the base strafes),
//! turns toward each waypoint's heading or holds it, limits speed and acceleration,
//! switches waypoints on arrival, stops and says why when localization is too
//! uncertain, and reports progress (index, distance remaining, ETA).

use super::pid::{Pid, PidGains};
use super::{ControlError, ControlParams};
use crate::geometry::wrap_angle;
use crate::msg::{PoseEstimate, Twist};
use crate::planning::Waypoint;
use crate::time::Time;
use nalgebra::Vector2;

/// Segments shorter than this are "rotate in place": there is no direction to track.
const MIN_SEGMENT: f64 = 1e-6;

/// Longest `dt` the loops integrate over: a stalled pipeline must not produce one
/// huge integral or acceleration step when it resumes.
const MAX_DT: f64 = 0.5;

/// Stopped for uncertainty, the follower resumes once the position sigma is back below
/// this fraction of the bound (hysteresis, so it does not toggle at the threshold).
const RESUME_FRACTION: f64 = 0.8;

/// Why the follower is holding still.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StopReason {
    /// The 1-sigma position uncertainty exceeds `max_position_sigma`.
    Uncertain {
        /// Current sigma, m.
        sigma: f64,
        /// The configured bound, m.
        bound: f64,
    },
    /// The pose estimate has NaN or infinite components.
    InvalidPose,
}

impl std::fmt::Display for StopReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            StopReason::Uncertain { sigma, bound } => write!(
                f,
                "position uncertainty {sigma:.3} m exceeds the bound {bound:.3} m"
            ),
            StopReason::InvalidPose => write!(f, "pose estimate is not finite"),
        }
    }
}

/// What the follower is doing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FollowStatus {
    /// Driving toward waypoint `Progress::index`.
    Following,
    /// At the last waypoint, holding still for `settle_time` to confirm the arrival.
    Settling,
    /// Holding still until the reason clears.
    Stopped(StopReason),
    /// Every waypoint reached.
    Done,
}

/// Where along the plan the robot is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Progress {
    /// Index of the waypoint being driven to (= number reached so far).
    pub index: usize,
    /// Number of waypoints in the plan.
    pub total: usize,
    /// Path length left: to the current waypoint, then along the remaining segments, m.
    pub distance_remaining: f64,
    /// Estimated time left at the speed and yaw-rate limits, s.
    pub eta: f64,
}

/// One control step's result.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FollowerOutput {
    /// Body twist to command (zero when stopped or done).
    pub twist: Twist,
    /// State.
    pub status: FollowStatus,
    /// Progress along the plan.
    pub progress: Progress,
    /// A waypoint was reached during this step.
    pub reached: Option<usize>,
}

/// The follower. Build it with the plan, call [`Follower::process`] at the control rate.
#[derive(Debug, Clone)]
pub struct Follower {
    /// Limits and tolerances.
    params: ControlParams,
    /// The plan.
    waypoints: Vec<Waypoint>,
    /// Heading target at each waypoint (its theta, or the previous target carried on).
    headings: Vec<Option<f64>>,
    /// Path length from waypoint i to the end, m.
    length_after: Vec<f64>,
    /// Heading change from waypoint i's target to the end, rad.
    turn_after: Vec<f64>,
    /// Waypoint being driven to.
    index: usize,
    /// Start of the current segment (the previous waypoint, or the pose at the start).
    seg_start: Option<Vector2<f64>>,
    /// Heading held while no waypoint says otherwise.
    hold: Option<f64>,
    /// Position loops on the map-frame x and y errors.
    pid_x: Pid,
    /// See `pid_x`.
    pid_y: Pid,
    /// Heading loop.
    pid_yaw: Pid,
    /// Last commanded body twist (for the acceleration limits).
    last: Twist,
    /// Time of the previous step.
    last_now: Option<Time>,
    /// Holding for uncertainty.
    stopped: Option<StopReason>,
    /// When the robot entered the last waypoint's tolerance (settling since).
    settling_since: Option<Time>,
}

impl Follower {
    /// A follower for `waypoints` (non-empty, finite), with the gains of `params`.
    pub fn new(params: &ControlParams, waypoints: &[Waypoint]) -> Result<Self, ControlError> {
        if waypoints.is_empty() {
            return Err(ControlError::EmptyPlan);
        }
        for (index, w) in waypoints.iter().enumerate() {
            if !(w.x.is_finite() && w.y.is_finite() && w.theta.is_none_or(f64::is_finite)) {
                return Err(ControlError::BadWaypoint {
                    index,
                    x: w.x,
                    y: w.y,
                    theta: w.theta,
                });
            }
        }
        let n = waypoints.len();
        let mut headings = Vec::with_capacity(n);
        let mut carry = None;
        for w in waypoints {
            carry = w.theta.or(carry);
            headings.push(carry);
        }
        let mut length_after = vec![0.0; n];
        let mut turn_after = vec![0.0; n];
        for i in (0..n.saturating_sub(1)).rev() {
            length_after[i] =
                length_after[i + 1] + (waypoints[i + 1].pos() - waypoints[i].pos()).norm();
            let turn = match (headings[i], headings[i + 1]) {
                (Some(a), Some(b)) => wrap_angle(b - a).abs(),
                _ => 0.0,
            };
            turn_after[i] = turn_after[i + 1] + turn;
        }
        let p = params;
        Ok(Self {
            params: p.clone(),
            waypoints: waypoints.to_vec(),
            headings,
            length_after,
            turn_after,
            index: 0,
            seg_start: None,
            hold: None,
            pid_x: Pid::new(p.position, p.max_speed),
            pid_y: Pid::new(p.position, p.max_speed),
            pid_yaw: Pid::new(p.heading, p.max_yaw_rate),
            last: Twist::default(),
            last_now: None,
            stopped: None,
            settling_since: None,
        })
    }

    /// Replace the loop gains (e.g. with those `roomba calibrate` tuned).
    pub fn set_gains(&mut self, position: PidGains, heading: PidGains) {
        self.pid_x.gains = position;
        self.pid_y.gains = position;
        self.pid_yaw.gains = heading;
    }

    /// Index of the waypoint being driven to.
    pub fn index(&self) -> usize {
        self.index
    }

    /// One control step at `now` with the current pose estimate.
    pub fn process(&mut self, now: Time, est: &PoseEstimate) -> FollowerOutput {
        let dt = match self.last_now {
            Some(t) if now > t => (now - t).min(MAX_DT),
            _ => 0.0,
        };
        self.last_now = Some(now);
        let pose = est.pose;
        if !pose.is_finite() {
            return self.hold_still(StopReason::InvalidPose, None);
        }
        let p = pose.translation();
        let sigma = est.position_sigma();
        let bound = self.params.max_position_sigma;
        let resume = match self.stopped {
            Some(_) => sigma < bound * RESUME_FRACTION,
            None => sigma <= bound,
        };
        if !resume || !sigma.is_finite() {
            return self.hold_still(StopReason::Uncertain { sigma, bound }, Some(p));
        }
        self.stopped = None;
        self.seg_start.get_or_insert(p);
        let hold = *self.hold.get_or_insert(pose.yaw);

        let mut reached = None;
        if self.index < self.waypoints.len() && self.arrived(p, pose.yaw) {
            if self.index + 1 < self.waypoints.len() {
                reached = Some(self.index);
                self.advance();
            } else {
                let since = *self.settling_since.get_or_insert(now);
                if now - since >= self.params.settle_time {
                    reached = Some(self.index);
                    self.advance();
                } else {
                    self.last = Twist::default();
                    self.pid_x.reset();
                    self.pid_y.reset();
                    self.pid_yaw.reset();
                    return FollowerOutput {
                        twist: Twist::default(),
                        status: FollowStatus::Settling,
                        progress: self.progress(p, pose.yaw),
                        reached: None,
                    };
                }
            }
        } else if self.index < self.waypoints.len() {
            self.settling_since = None;
        }
        if self.index >= self.waypoints.len() {
            self.last = Twist::default();
            return FollowerOutput {
                twist: Twist::default(),
                status: FollowStatus::Done,
                progress: self.progress(p, pose.yaw),
                reached,
            };
        }
        let start = self.seg_start.unwrap_or(p);
        let target_heading = self.headings[self.index].unwrap_or(self.hold.unwrap_or(hold));
        let goal = self.waypoints[self.index].pos();

        // Look-ahead point on the segment, never past its end.
        let seg = goal - start;
        let len = seg.norm();
        let aim = if len > MIN_SEGMENT {
            let u = seg / len;
            let s = (p - start).dot(&u).clamp(0.0, len);
            start + u * (s + self.params.lookahead).min(len)
        } else {
            goal
        };
        let e = aim - p;
        let mut v = Vector2::new(self.pid_x.update(e.x, dt), self.pid_y.update(e.y, dt));
        // Speed limit, and brake so the robot can stop at the waypoint.
        let to_goal = (goal - p).norm();
        let cap = self
            .params
            .max_speed
            .min((2.0 * self.params.max_accel * to_goal).sqrt());
        let speed = v.norm();
        if speed > cap && speed > 0.0 {
            v *= cap / speed;
        }
        let (s, c) = pose.yaw.sin_cos();
        let body = Vector2::new(c * v.x + s * v.y, -s * v.x + c * v.y);
        let e_yaw = wrap_angle(target_heading - pose.yaw);
        let wz = self.pid_yaw.update(e_yaw, dt);
        let twist = self.limit_accel(Twist::new(body.x, body.y, wz), dt);
        self.last = twist;
        FollowerOutput {
            twist,
            status: FollowStatus::Following,
            progress: self.progress(p, pose.yaw),
            reached,
        }
    }

    /// Within tolerance of the current waypoint (position, and heading if it has one).
    fn arrived(&self, p: Vector2<f64>, yaw: f64) -> bool {
        let w = &self.waypoints[self.index];
        let close = (w.pos() - p).norm() < self.params.arrival_tolerance;
        let heading_ok = match w.theta {
            Some(t) => wrap_angle(t - yaw).abs() < self.params.heading_tolerance,
            None => true,
        };
        close && heading_ok
    }

    /// Switch to the next waypoint.
    fn advance(&mut self) {
        let w = self.waypoints[self.index];
        self.seg_start = Some(w.pos());
        if let Some(t) = self.headings[self.index] {
            self.hold = Some(t);
        }
        self.index += 1;
        self.pid_x.reset();
        self.pid_y.reset();
        self.pid_yaw.reset();
    }

    /// Zero twist with a reason; loops reset so nothing winds up while waiting.
    fn hold_still(&mut self, reason: StopReason, p: Option<Vector2<f64>>) -> FollowerOutput {
        if self.stopped.is_none() {
            tracing::warn!("follower stopped: {reason}");
        }
        self.stopped = Some(reason);
        self.pid_x.reset();
        self.pid_y.reset();
        self.pid_yaw.reset();
        self.last = Twist::default();
        let progress = match p {
            Some(p) => self.progress(p, self.hold.unwrap_or(0.0)),
            None => Progress {
                index: self.index,
                total: self.waypoints.len(),
                distance_remaining: f64::NAN,
                eta: f64::NAN,
            },
        };
        FollowerOutput {
            twist: Twist::default(),
            status: FollowStatus::Stopped(reason),
            progress,
            reached: None,
        }
    }

    /// Apply the acceleration limits to a new twist against the last one.
    fn limit_accel(&self, t: Twist, dt: f64) -> Twist {
        let dv = Vector2::new(t.vx - self.last.vx, t.vy - self.last.vy);
        let max_dv = self.params.max_accel * dt;
        let dv = if dv.norm() > max_dv && dv.norm() > 0.0 {
            dv * (max_dv / dv.norm())
        } else {
            dv
        };
        let max_dw = self.params.max_yaw_accel * dt;
        let dw = (t.wz - self.last.wz).clamp(-max_dw, max_dw);
        Twist::new(self.last.vx + dv.x, self.last.vy + dv.y, self.last.wz + dw)
    }

    /// Progress from position `p` and heading `yaw`.
    fn progress(&self, p: Vector2<f64>, yaw: f64) -> Progress {
        let total = self.waypoints.len();
        if self.index >= total {
            return Progress {
                index: total,
                total,
                distance_remaining: 0.0,
                eta: 0.0,
            };
        }
        let here = (self.waypoints[self.index].pos() - p).norm();
        let distance_remaining = here + self.length_after[self.index];
        let turn_here = self.headings[self.index]
            .map(|t| wrap_angle(t - yaw).abs())
            .unwrap_or(0.0);
        let turn = turn_here + self.turn_after[self.index];
        Progress {
            index: self.index,
            total,
            distance_remaining,
            eta: distance_remaining / self.params.max_speed + turn / self.params.max_yaw_rate,
        }
    }
}
