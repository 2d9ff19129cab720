//! The path follower: drives the plan as one path with a speed profile, stopping only
//! where it must. Where the path goes on, a waypoint is passed at the speed its corner,
//! the heading change of the segments beside it and the braking distance to the next
//! stop allow (a backward pass over the plan), steering at a look-ahead point that does
//! not cut sharp corners; the heading turns along a segment while the base translates
//! (mecanum). It stops, with the position PID on the waypoint and the arrival
//! tolerances, at the end and where the plan rotates in place; it slows as the position
//! sigma grows and holds still (saying why) past its bound. Progress: index, distance
//! remaining, ETA.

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

/// Below this fraction of the sigma bound the follower drives at full speed; above it
/// the speed falls linearly to [`SLOW_FLOOR`] of it at the bound.
const SLOW_FROM: f64 = 0.5;
/// See [`SLOW_FROM`].
const SLOW_FLOOR: f64 = 0.25;

/// A heading change along a segment may use this fraction of the yaw-rate limit (the
/// rest is left to the heading loop and the yaw acceleration).
const TURN_RATE_SHARE: f64 = 0.7;

/// Largest cross-track correction of the integral loop, as a share of `max_speed`: a
/// base that drifts sideways by more than this is not one the calibration describes.
const CROSS_TRACK_LIMIT: f64 = 0.2;

/// The last stretch to a stop is never slower than braking at this share of the
/// acceleration limit (with room for the error a delayed estimate carries).
const BRAKE_SHARE: f64 = 0.25;

/// The base answers a command this late (wheel lag, a control period, what the
/// estimate's delay compensation leaves), s: every braking curve and corner speed
/// leaves room for it.
const REACTION: f64 = 0.15;
/// Braking curves use this share of the acceleration limit (the rest is margin for a
/// base that brakes less well than it was calibrated).
const PROFILE_ACCEL_SHARE: f64 = 0.5;

/// The highest speed from which the base stops within `d` at deceleration `a` after
/// reacting for [`REACTION`] s, ending at `v_end`: `v τ + (v² - v_end²) / (2a) = d`.
fn braking_speed(d: f64, a: f64, v_end: f64) -> f64 {
    let d = d.max(0.0);
    let at = a * REACTION;
    (at * at + v_end * v_end + 2.0 * a * d).sqrt() - at
}

/// Expected extra time of each stop (the last centimetres to the tolerance), s.
const STOP_TIME: f64 = 0.5;

/// Corners sharper than this stop the look-ahead at the corner (the base would cut
/// it), rad (20 deg).
const SHARP_CORNER: f64 = 0.35;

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
    /// Backing off a contact (the run's control stage drives the back-off).
    Contact,
    /// Turned to look for a tag, holding for a fix (the run's control stage drives
    /// the look).
    Looking,
}

impl std::fmt::Display for StopReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            StopReason::Uncertain { sigma, bound } => write!(
                f,
                "position uncertainty {sigma:.3} m exceeds the bound {bound:.3} m"
            ),
            StopReason::InvalidPose => write!(f, "pose estimate is not finite"),
            StopReason::Contact => write!(f, "backing off a contact"),
            StopReason::Looking => write!(f, "looking for a tag"),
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
    /// Speed at which waypoint i may be passed, m/s (0: stop there, within the arrival
    /// tolerances), from its corner, its segments' turns and braking for the next stop.
    pass_speed: Vec<f64>,
    /// Speed cap of the segment into waypoint i (its heading change must fit), m/s.
    seg_cap: Vec<f64>,
    /// `sin(φ/2)` of the turn φ the path makes at waypoint i.
    half_turn: Vec<f64>,
    /// Expected time from waypoint i to the end along the profile, s.
    time_after: Vec<f64>,
    /// Expected time of the segment into waypoint i, s.
    seg_time: Vec<f64>,
    /// When the follower first drove (for the measured pace).
    started: Option<Time>,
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
    /// Integral loop on the cross-track error while on the way (pure pursuit alone
    /// leaves a base that drifts sideways off the line by drift x look-ahead / speed).
    pid_track: Pid,
    /// Last commanded body twist (for the acceleration limits).
    last: Twist,
    /// Time of the previous step.
    last_now: Option<Time>,
    /// Holding for uncertainty.
    stopped: Option<StopReason>,
    /// When the robot entered the last waypoint's tolerance (settling since).
    settling_since: Option<Time>,
    /// The rotation in place under way, if any.
    spin: Option<Spin>,
}

/// A rotation in place: its timed heading profile.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Spin {
    /// The waypoint it turns to.
    index: usize,
    /// When it began.
    t0: Time,
    /// The heading it began at, rad.
    from: f64,
    /// The turn, rad (signed).
    delta: f64,
}

/// Position and rate at `t` along a trapezoidal profile over `dist` with the peak rate
/// `vmax` and the acceleration `a` (a triangle when `dist` is short).
fn trapezoid(dist: f64, vmax: f64, a: f64, t: f64) -> (f64, f64) {
    if !(dist > 0.0 && vmax > 0.0 && a > 0.0) || t.is_nan() || t <= 0.0 {
        return (0.0, 0.0);
    }
    let peak = vmax.min((a * dist).sqrt());
    let ta = peak / a;
    let cruise = (dist - peak * ta) / peak;
    let total = 2.0 * ta + cruise;
    if t < ta {
        (0.5 * a * t * t, a * t)
    } else if t < ta + cruise {
        (0.5 * peak * ta + peak * (t - ta), peak)
    } else if t < total {
        let r = total - t;
        (dist - 0.5 * a * r * r, a * r)
    } else {
        (dist, 0.0)
    }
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
        let headings = headings_of(waypoints);
        let mut length_after = vec![0.0; n];
        for i in (0..n.saturating_sub(1)).rev() {
            length_after[i] =
                length_after[i + 1] + (waypoints[i + 1].pos() - waypoints[i].pos()).norm();
        }
        let (pass_speed, seg_cap, half_turn) = speed_profile(params, waypoints, &headings);
        let seg_time = segment_times(params, waypoints, &headings, &pass_speed, &seg_cap);
        let mut time_after = vec![0.0; n];
        for i in (0..n.saturating_sub(1)).rev() {
            time_after[i] = time_after[i + 1] + seg_time[i + 1];
        }
        let p = params;
        Ok(Self {
            params: p.clone(),
            waypoints: waypoints.to_vec(),
            headings,
            length_after,
            pass_speed,
            seg_cap,
            half_turn,
            time_after,
            seg_time,
            started: None,
            index: 0,
            seg_start: None,
            hold: None,
            pid_x: Pid::new(p.position, p.max_speed),
            pid_y: Pid::new(p.position, p.max_speed),
            pid_yaw: Pid::new(p.heading, p.max_yaw_rate),
            pid_track: Pid::new(
                PidGains::new(0.0, p.cross_track_ki, 0.0),
                CROSS_TRACK_LIMIT * p.max_speed,
            ),
            last: Twist::default(),
            last_now: None,
            stopped: None,
            settling_since: None,
            spin: None,
        })
    }

    /// Replace the loop gains (e.g. with those `roomba calibrate` tuned).
    pub fn set_gains(&mut self, position: PidGains, heading: PidGains) {
        self.pid_x.gains = position;
        self.pid_y.gains = position;
        self.pid_yaw.gains = heading;
    }

    /// Progress along the plan from `est` (for steps where something else drives,
    /// such as a look for a tag).
    pub fn progress_at(&self, est: &PoseEstimate) -> Progress {
        self.progress(est.pose.translation(), est.pose.yaw)
    }

    /// Index of the waypoint being driven to.
    pub fn index(&self) -> usize {
        self.index
    }

    /// The waypoint being driven to (`None` once past the last).
    pub fn target(&self) -> Option<Waypoint> {
        self.waypoints.get(self.index).copied()
    }

    /// Give up the waypoint being driven to and drive to the next (a waypoint that
    /// contacts keep the robot from); the last one is kept. Returns whether it moved on.
    pub fn skip(&mut self) -> bool {
        if self.index + 1 < self.waypoints.len() {
            self.advance();
            true
        } else {
            false
        }
    }

    /// Something else drives the base for now (a look): the follower starts again from
    /// rest where it is, with its loops reset and no rotation in place half done.
    pub fn pause(&mut self) {
        self.spin = None;
        self.reset_loops();
        self.last = Twist::default();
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
        self.started.get_or_insert(now);
        self.seg_start.get_or_insert(p);
        let hold = *self.hold.get_or_insert(pose.yaw);

        let mut reached = None;
        // Waypoints the path goes on through are passed once the robot is level with
        // them (several in one step on short segments).
        while self.index + 1 < self.waypoints.len()
            && self.pass_speed[self.index] > 0.0
            && self.passed(p)
        {
            reached = Some(self.index);
            self.advance();
        }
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
                    self.reset_loops();
                    return FollowerOutput {
                        twist: Twist::default(),
                        status: FollowStatus::Settling,
                        progress: self.progress(p, pose.yaw),
                        reached,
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
        let i = self.index;
        let start = self.seg_start.unwrap_or(p);
        let goal = self.waypoints[i].pos();
        let seg = goal - start;
        let len = seg.norm();
        // Where along the segment the robot is (0 at its start, 1 at the waypoint).
        let (u, along) = if len > MIN_SEGMENT {
            let t = seg / len;
            let s = (p - start).dot(&t).clamp(0.0, len);
            (s / len, len - s)
        } else {
            (1.0, 0.0)
        };
        // Slower as the localization gets less sure.
        let bound = self.params.max_position_sigma;
        let sure = ((bound - sigma) / (bound * (1.0 - SLOW_FROM))).clamp(SLOW_FLOOR, 1.0);
        let stop_here = self.pass_speed[i] <= 0.0;
        let mut v = if stop_here && (goal - p).norm() <= self.params.lookahead {
            // The last stretch to a stop: the position loop on the waypoint itself,
            // never slower than braking at [`BRAKE_SHARE`] of the acceleration limit
            // would be (a low-gain loop alone creeps to the tolerance).
            let e = goal - p;
            let mut v = Vector2::new(self.pid_x.update(e.x, dt), self.pid_y.update(e.y, dt));
            let brake = braking_speed(
                e.norm() - 0.5 * self.params.arrival_tolerance,
                BRAKE_SHARE * self.params.max_accel,
                0.0,
            );
            let cap = self
                .params
                .max_speed
                .min(braking_speed(
                    e.norm(),
                    PROFILE_ACCEL_SHARE * self.params.max_accel,
                    0.0,
                ))
                .min(self.seg_cap[i])
                * sure;
            let speed = v.norm();
            if e.norm() > 1e-9 && speed < brake.min(cap) {
                v = e * (brake.min(cap) / e.norm());
            }
            let speed = v.norm();
            if speed > cap && speed > 0.0 {
                v * (cap / speed)
            } else {
                v
            }
        } else {
            // On the way: the profile's speed towards the look-ahead point.
            let v_end = self.pass_speed[i];
            let to_switch = (along - self.early(i)).max(0.0);
            let speed = self.seg_cap[i].min(braking_speed(
                to_switch,
                PROFILE_ACCEL_SHARE * self.params.max_accel,
                v_end,
            )) * sure;
            let aim = self.look_ahead(start, p);
            let d = aim - p;
            let mut v = if d.norm() > 1e-9 {
                d * (speed / d.norm())
            } else {
                Vector2::zeros()
            };
            if len > MIN_SEGMENT && speed > 0.0 {
                // Left of the line is positive; the integral pushes back across it.
                let t = seg / len;
                let left = Vector2::new(-t.y, t.x);
                v -= left * self.pid_track.update((p - start).dot(&left), dt);
            }
            v
        };
        if !v.iter().all(|c| c.is_finite()) {
            v = Vector2::zeros();
        }
        // The heading: turned along the segment as the base goes (a rotation in place
        // turns straight to the target).
        let hold_now = self.hold.unwrap_or(hold);
        let to = self.headings[i].unwrap_or(hold_now);
        let from = if i > 0 {
            self.headings[i - 1].unwrap_or(hold_now)
        } else {
            hold_now
        };
        let turn = wrap_angle(to - from);
        let (target_heading, wz_ff) = if len > MIN_SEGMENT && turn.abs() > 0.0 {
            let along_speed = v.dot(&(seg / len)).max(0.0);
            (wrap_angle(from + turn * u), turn / len * along_speed)
        } else if len <= MIN_SEGMENT {
            // A rotation in place follows a timed profile from the heading it began
            // at (feedforward, so a low-gain heading loop does not creep to the end).
            let spin = match self.spin {
                Some(sp) if sp.index == i => sp,
                _ => {
                    let sp = Spin {
                        index: i,
                        t0: now,
                        from: pose.yaw,
                        delta: wrap_angle(to - pose.yaw),
                    };
                    self.spin = Some(sp);
                    sp
                }
            };
            let (angle, rate) = trapezoid(
                spin.delta.abs(),
                self.params.max_yaw_rate * TURN_RATE_SHARE,
                self.params.max_yaw_accel * TURN_RATE_SHARE,
                now - spin.t0,
            );
            let sign = spin.delta.signum();
            (wrap_angle(spin.from + sign * angle), sign * rate)
        } else {
            (to, 0.0)
        };
        let (s, c) = pose.yaw.sin_cos();
        let body = Vector2::new(c * v.x + s * v.y, -s * v.x + c * v.y);
        let e_yaw = wrap_angle(target_heading - pose.yaw);
        let wz = (wz_ff + self.pid_yaw.update(e_yaw, dt))
            .clamp(-self.params.max_yaw_rate, self.params.max_yaw_rate);
        let twist = self.limit_accel(Twist::new(body.x, body.y, wz), dt);
        self.last = twist;
        FollowerOutput {
            twist,
            status: FollowStatus::Following,
            progress: self.progress(p, pose.yaw),
            reached,
        }
    }

    /// At a turn in place, or within `within` of the waypoint where one starts: there
    /// the footprint sweeps its whole circle (the wall guard keeps more slack).
    pub fn turning_near(&self, p: Vector2<f64>, within: f64) -> bool {
        let i = self.index;
        let Some(w) = self.waypoints.get(i) else {
            return false;
        };
        let start = self.seg_start.unwrap_or(p);
        if (w.pos() - start).norm() <= MIN_SEGMENT {
            return true;
        }
        let Some(next) = self.waypoints.get(i + 1) else {
            return false;
        };
        let turns =
            heading_turn(self.headings[i], self.headings[i + 1]) > self.params.heading_tolerance;
        turns && (next.pos() - w.pos()).norm() <= MIN_SEGMENT && (w.pos() - p).norm() <= within
    }

    /// The point `d` further along the path from `p`: towards the waypoint being driven
    /// to, then along the plan (its last waypoint once the plan is shorter). `None`
    /// once past the last.
    pub fn point_ahead(&self, p: Vector2<f64>, d: f64) -> Option<Vector2<f64>> {
        let mut from = p;
        let mut left = d.max(0.0);
        for w in self.waypoints.get(self.index..)? {
            let to = w.pos();
            let seg = (to - from).norm();
            if seg >= left && seg > 0.0 {
                return Some(from + (to - from) * (left / seg));
            }
            left -= seg;
            from = to;
        }
        self.waypoints.get(self.index).map(|_| from)
    }

    /// Close enough to a waypoint the path goes on through to steer for the next
    /// segment: within the arrival tolerance, or level with it less the distance the
    /// first half of the change of direction takes at the pass speed ([`Self::early`]),
    /// so the turn is centred on the corner.
    fn passed(&self, p: Vector2<f64>) -> bool {
        let i = self.index;
        let goal = self.waypoints[i].pos();
        let start = self.seg_start.unwrap_or(p);
        let seg = goal - start;
        let len = seg.norm();
        if (goal - p).norm() < self.params.arrival_tolerance {
            return true;
        }
        len > MIN_SEGMENT && (goal - p).dot(&(seg / len)) <= self.early(i)
    }

    /// How far before waypoint `i` the base starts steering for the next segment, m:
    /// half the change of direction at the pass speed `v` takes `v T / 2` with
    /// `T = 2 v sin(φ/2) / a`.
    fn early(&self, i: usize) -> f64 {
        let v = self.pass_speed[i];
        v * v * self.half_turn[i] / self.params.max_accel
    }

    /// The point `lookahead` further along the path than the robot's projection on
    /// the current segment, carried over waypoints that are passed, but never past a
    /// sharp corner or a stop.
    fn look_ahead(&self, start: Vector2<f64>, p: Vector2<f64>) -> Vector2<f64> {
        let mut i = self.index;
        let goal = self.waypoints[i].pos();
        let seg = goal - start;
        let len = seg.norm();
        if len <= MIN_SEGMENT {
            return goal;
        }
        let t = seg / len;
        let s = (p - start).dot(&t).clamp(0.0, len);
        let mut left = self.params.lookahead;
        let mut from = start + t * s;
        let mut dir = t;
        let mut to = goal;
        loop {
            let d = (to - from).norm();
            if left <= d {
                return from + dir * left;
            }
            left -= d;
            // Carry on into the next segment only through a gentle corner.
            if i + 1 >= self.waypoints.len() || self.pass_speed[i] <= 0.0 {
                return to;
            }
            let next = self.waypoints[i + 1].pos();
            let nd = next - to;
            if nd.norm() <= MIN_SEGMENT || dir.angle(&nd) > SHARP_CORNER {
                return to;
            }
            from = to;
            dir = nd / nd.norm();
            to = next;
            i += 1;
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
        self.reset_loops();
    }

    /// Forget every loop's integral and previous error.
    fn reset_loops(&mut self) {
        self.pid_x.reset();
        self.pid_y.reset();
        self.pid_yaw.reset();
        self.pid_track.reset();
    }

    /// Zero twist with a reason; loops reset so nothing winds up while waiting.
    fn hold_still(&mut self, reason: StopReason, p: Option<Vector2<f64>>) -> FollowerOutput {
        if self.stopped.is_none() {
            tracing::warn!("follower stopped: {reason}");
        }
        self.stopped = Some(reason);
        self.spin = None;
        self.reset_loops();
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
        // The rest of the current segment: its expected time by the share left (of
        // its length, or of its turn in place); from the start pose, at full speed.
        let i = self.index;
        let current = if i == 0 {
            here / self.params.max_speed + turn_here / (self.params.max_yaw_rate * TURN_RATE_SHARE)
        } else {
            let len = (self.waypoints[i].pos() - self.waypoints[i - 1].pos()).norm();
            let turn = heading_turn(self.headings[i - 1], self.headings[i]);
            let share = if len > MIN_SEGMENT {
                here / len
            } else if turn > 0.0 {
                turn_here / turn
            } else {
                1.0
            };
            self.seg_time[i] * share.clamp(0.0, 1.0)
        };
        let planned = current + self.time_after[i];
        // The plan's expected time left, scaled by the pace measured so far (once a
        // tenth of the plan is done, so the start's acceleration does not dominate).
        let total_time = self.time_after.first().copied().unwrap_or(0.0);
        let done = total_time - planned;
        let pace = match (self.started, self.last_now) {
            (Some(t0), Some(now)) if done > 0.1 * total_time && done > 0.0 => {
                ((now - t0) / done).clamp(0.2, 20.0)
            }
            _ => 1.0,
        };
        Progress {
            index: self.index,
            total,
            distance_remaining,
            eta: planned * pace,
        }
    }

    /// The plan's expected duration along the speed profile, s (what the run's time
    /// limit is set from).
    pub fn expected_duration(&self) -> f64 {
        self.time_after.first().copied().unwrap_or(0.0)
    }
}

/// How far the heading turns from `from` to `to`, rad (0 when either is held).
fn heading_turn(from: Option<f64>, to: Option<f64>) -> f64 {
    match (from, to) {
        (Some(a), Some(b)) => wrap_angle(b - a).abs(),
        _ => 0.0,
    }
}

/// The heading in force at each waypoint: its own theta, else the last one before.
fn headings_of(waypoints: &[Waypoint]) -> Vec<Option<f64>> {
    let mut carry = None;
    waypoints
        .iter()
        .map(|w| {
            carry = w.theta.or(carry);
            carry
        })
        .collect()
}

/// The expected time to follow `waypoints` along the speed profile, s: what
/// [`Follower::expected_duration`] gives without building a follower (a run's time
/// limit is set from it). 0 for a plan the follower would refuse.
pub fn expected_duration(params: &ControlParams, waypoints: &[Waypoint]) -> f64 {
    let finite = waypoints
        .iter()
        .all(|w| w.x.is_finite() && w.y.is_finite() && w.theta.is_none_or(f64::is_finite));
    if waypoints.is_empty() || !finite {
        return 0.0;
    }
    let headings = headings_of(waypoints);
    let (pass_speed, seg_cap, _) = speed_profile(params, waypoints, &headings);
    let seg_time = segment_times(params, waypoints, &headings, &pass_speed, &seg_cap);
    // Summed from the end, as the follower's time-after table is (bit-identical).
    seg_time[1..].iter().rev().fold(0.0, |acc, t| acc + t)
}

/// The speed each waypoint may be passed at and each segment's cap, m/s, and each
/// corner's `sin(φ/2)`: a waypoint is a stop (0) at the start, at the end and beside a
/// rotation in place; a corner turning the path by `φ` is passed at the speed whose
/// overshoot (changing direction at the acceleration limit, after the reaction time)
/// stays within the corner tolerance; a segment that turns the heading by `Δθ` over `L` is capped at `L ω / Δθ`; then a
/// backward pass brakes for every slower waypoint ahead.
fn speed_profile(
    params: &ControlParams,
    waypoints: &[Waypoint],
    headings: &[Option<f64>],
) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let n = waypoints.len();
    let vmax = params.max_speed;
    let a = params.max_accel;
    let omega = params.max_yaw_rate * TURN_RATE_SHARE;
    let seg_vec = |i: usize| waypoints[i].pos() - waypoints[i - 1].pos();
    let mut seg_cap = vec![vmax; n];
    for i in 1..n {
        let len = seg_vec(i).norm();
        let turn = heading_turn(headings[i - 1], headings[i]);
        if len > MIN_SEGMENT && turn > params.heading_tolerance {
            seg_cap[i] = vmax.min(len * omega / turn);
        }
    }
    let mut pass = vec![0.0; n];
    let mut half_turn = vec![0.0; n];
    for i in 1..n.saturating_sub(1) {
        let (a_in, a_out) = (seg_vec(i), seg_vec(i + 1));
        if a_in.norm() <= MIN_SEGMENT || a_out.norm() <= MIN_SEGMENT {
            continue; // a rotation in place on one side: stop
        }
        let phi = a_in.angle(&a_out);
        let half = (0.5 * phi).sin();
        half_turn[i] = half;
        // The overshoot past the corner, `v² s / a + v τ s` with `s = sin(φ/2)` (the
        // change of direction, then the reaction), kept to the corner tolerance.
        let corner = if half > 1e-9 {
            let (q, l) = (half / a, REACTION * half);
            ((l * l + 4.0 * q * params.corner_tolerance).sqrt() - l) / (2.0 * q)
        } else {
            f64::INFINITY
        };
        pass[i] = vmax.min(corner).min(seg_cap[i]).min(seg_cap[i + 1]);
    }
    // Brake for what comes.
    for i in (1..n.saturating_sub(1)).rev() {
        let l = seg_vec(i + 1).norm();
        pass[i] = pass[i].min(braking_speed(l, PROFILE_ACCEL_SHARE * a, pass[i + 1]));
    }
    (pass, seg_cap, half_turn)
}

/// Expected time of each segment (into waypoint i) along the profile, s: a trapezoid
/// from the pass speed before to the one after under the segment's cap, or a timed
/// rotation in place, plus [`STOP_TIME`] at each stop.
fn segment_times(
    params: &ControlParams,
    waypoints: &[Waypoint],
    headings: &[Option<f64>],
    pass: &[f64],
    seg_cap: &[f64],
) -> Vec<f64> {
    let n = waypoints.len();
    let a = params.max_accel;
    let mut out = vec![0.0; n];
    for i in 1..n {
        let len = (waypoints[i].pos() - waypoints[i - 1].pos()).norm();
        let turn = heading_turn(headings[i - 1], headings[i]);
        let stop = if pass[i] <= 0.0 { STOP_TIME } else { 0.0 };
        out[i] = stop
            + if len <= MIN_SEGMENT {
                let w = params.max_yaw_rate * TURN_RATE_SHARE;
                let al = params.max_yaw_accel * TURN_RATE_SHARE;
                let peak = w.min((al * turn).sqrt());
                if peak > 0.0 {
                    2.0 * peak / al + (turn - peak * peak / al) / peak
                } else {
                    0.0
                }
            } else {
                let (v0, v1, vc) = (pass[i - 1], pass[i], seg_cap[i]);
                let peak = vc.min(((2.0 * a * len + v0 * v0 + v1 * v1) / 2.0).sqrt());
                let ramps =
                    (peak * peak - v0 * v0) / (2.0 * a) + (peak * peak - v1 * v1) / (2.0 * a);
                if peak > 0.0 {
                    (peak - v0).max(0.0) / a
                        + (peak - v1).max(0.0) / a
                        + (len - ramps).max(0.0) / peak
                } else {
                    0.0
                }
            };
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_trapezoid_reaches_its_distance_within_its_limits() {
        for (dist, vmax, a) in [(3.0f64, 1.0f64, 2.0f64), (0.1, 1.0, 2.0), (1.0, 0.5, 0.5)] {
            let peak = vmax.min((a * dist).sqrt());
            let total = 2.0 * peak / a + (dist - peak * peak / a) / peak;
            let mut last = (0.0, 0.0);
            let dt = 1e-3;
            let mut t = 0.0;
            while t < total + 0.5 {
                let (s, v) = trapezoid(dist, vmax, a, t);
                assert!(v <= vmax + 1e-9 && s <= dist + 1e-9 && s >= last.0 - 1e-12);
                assert!((v - last.1).abs() <= a * dt + 1e-9, "acceleration at {t}");
                // The rate is the derivative of the position.
                assert!((s - last.0 - 0.5 * (v + last.1) * dt).abs() < 1e-6);
                last = (s, v);
                t += dt;
            }
            assert_eq!(last, (dist, 0.0));
        }
        assert_eq!(trapezoid(0.0, 1.0, 1.0, 1.0), (0.0, 0.0));
        assert_eq!(trapezoid(1.0, 1.0, 1.0, f64::NAN), (0.0, 0.0));
    }

    #[test]
    fn the_point_ahead_follows_the_path_round_its_corners_to_its_end() {
        let wps = [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0)].map(|(x, y)| Waypoint { x, y, theta: None });
        let f = Follower::new(&ControlParams::default(), &wps).unwrap();
        let p = Vector2::new(-0.5, 0.0);
        // Towards the first waypoint, then along the plan, round its corner.
        assert!((f.point_ahead(p, 0.3).unwrap() - Vector2::new(-0.2, 0.0)).norm() < 1e-12);
        assert!((f.point_ahead(p, 2.0).unwrap() - Vector2::new(1.0, 0.5)).norm() < 1e-12);
        // Past the plan's end: its last waypoint.
        assert!((f.point_ahead(p, 9.0).unwrap() - Vector2::new(1.0, 1.0)).norm() < 1e-12);
        assert_eq!(f.point_ahead(p, 0.0), Some(p));
    }

    #[test]
    fn a_turn_in_place_is_seen_from_a_radius_before_it() {
        let params = ControlParams::default();
        let w = |x: f64, y: f64, theta: Option<f64>| Waypoint { x, y, theta };
        let plan = vec![
            w(0.2, 0.2, Some(0.0)),
            w(1.0, 0.2, Some(0.0)),
            w(1.0, 0.2, Some(1.5)),
            w(1.0, 0.9, Some(1.5)),
            w(1.0, 1.5, Some(1.5)),
        ];
        let mut f = Follower::new(&params, &plan).unwrap();
        let at = |x: f64, y: f64, yaw: f64| PoseEstimate {
            pose: crate::geometry::Pose2::new(x, y, yaw),
            cov: nalgebra::Matrix3::from_diagonal_element(1e-6),
        };
        // At the start: the first waypoint is where the robot is, a turn of nothing.
        f.process(0.0, &at(0.2, 0.2, 0.0));
        assert_eq!(f.index(), 1);
        // On the way to the corner: far from it no, within the radius yes.
        assert!(!f.turning_near(Vector2::new(0.5, 0.2), 0.125));
        assert!(f.turning_near(Vector2::new(0.9, 0.2), 0.125));
        // Turning at the corner.
        f.process(1.0, &at(1.0, 0.2, 0.0));
        assert_eq!(f.index(), 2);
        assert!(f.turning_near(Vector2::new(1.0, 0.2), 0.125));
        // On a straight leg whose end only goes on: no turn anywhere.
        f.process(2.0, &at(1.0, 0.2, 1.5));
        assert_eq!(f.index(), 3);
        assert!(!f.turning_near(Vector2::new(1.0, 0.85), 0.125));
    }

    #[test]
    fn the_free_expected_duration_is_the_followers_to_the_bit() {
        let params = ControlParams::default();
        let w = |x: f64, y: f64, theta: Option<f64>| Waypoint { x, y, theta };
        let plan = vec![
            w(0.2, 0.2, Some(0.0)),
            w(1.0, 0.2, None),
            w(1.0, 0.2, Some(1.5)),
            w(1.0, 0.9, None),
            w(0.3, 1.4, Some(3.0)),
        ];
        let f = Follower::new(&params, &plan).unwrap();
        assert!(f.expected_duration() > 5.0);
        assert_eq!(
            expected_duration(&params, &plan).to_bits(),
            f.expected_duration().to_bits()
        );
        assert_eq!(expected_duration(&params, &[]), 0.0);
        assert_eq!(expected_duration(&params, &[w(f64::NAN, 0.0, None)]), 0.0);
    }
}
