//! Delay compensation over a state history: the `Estimator` keeps (time, state,
//! covariance) after every event over a window, the piecewise-constant controls, and
//! applies a late measurement at its capture time, then replays to the newest time.
//! Also the seed's lagged-and-forward-predicted mode and the no-compensation mode.
//!
//! The motion between events is what the base is expected to drive: each command
//! reached through the wheels' first-order lag (`[ekf] wheel_lag`), so a turn in place
//! does not run a tenth of a second ahead of the real robot at every start and stop.
//!
//! History layout: every record holds the robot part of the state (mean and the first
//! three columns of P, O(n)); records whose event changed the landmark part (an
//! applied or initialising measurement) and the oldest record also hold the full
//! state. A predict changes only the robot part, so any record's full state is the
//! nearest earlier full state with that record's robot part overlaid.

use super::config::{DelayMode, EkfParams, ProcessNoise};
use super::ekf::{
    predict_pose, robot_from_tag, Ekf, Landmark, RejectReason, RobotSnapshot, State, TwistBias,
    UpdateOutcome,
};
use super::Error;
use crate::geometry::{wrap_angle, Pose2};
use crate::msg::{PoseEstimate, TagDetections, TagMeasurement, Twist};
use crate::time::{Stamped, Time};
use crate::world::World;
use nalgebra::Matrix3;
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

/// What happened at a record's time (replayed verbatim after a rollback).
#[derive(Debug, Clone, PartialEq)]
enum Event {
    /// The initial state.
    Start,
    /// The filter was advanced to this time (a rollback point for late data).
    Advance,
    /// A tag measurement captured at this time.
    Measurement(TagMeasurement),
    /// The robot put where this measurement says it is (the estimate had diverged).
    Relocalize(TagMeasurement),
}

/// Two frames agree when the corrections they ask of the estimate (the implied robot
/// pose minus the estimate at the frame's capture, in the map frame) are within this
/// distance, m: the estimate's odometry carries the robot between frames, so a
/// diverged estimate is seen to be so while the robot drives or turns (a yaw error
/// only grows the position part by the distance driven times that error).
const RELOCALIZE_AGREE_M: f64 = 0.1;

/// ... and within this yaw, rad.
const RELOCALIZE_AGREE_RAD: f64 = 0.15;

/// The state after one event.
#[derive(Debug, Clone)]
struct Record {
    /// Filter time of the event, s.
    t: Time,
    /// The event, to replay it.
    event: Event,
    /// Robot mean and P's first three columns after the event.
    robot: RobotSnapshot,
    /// The full state after the event, when its landmark part differs from the
    /// previous record's (and always for the oldest record).
    full: Option<State>,
    /// The outcome of a measurement event (what the counters hold for it).
    outcome: Option<UpdateOutcome>,
}

/// What the estimator has done, for the run log and the health report. Each
/// measurement counts once, under the outcome it has in the current timeline: when a
/// rollback changes a later measurement's outcome (a gated one now passes, say), its
/// count moves, so late and on-time delivery of the same data give the same counts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
pub struct Counters {
    /// Measurements fused into a known tag.
    pub applied: u64,
    /// Tags initialised from their first measurement.
    pub initialized: u64,
    /// Measurements outside the Mahalanobis gate.
    pub gated: u64,
    /// Measurements with NaN or infinity (pose, covariance or stamp).
    pub rejected_nan: u64,
    /// Measurements with a covariance that is not SPD, too large, or would make P
    /// degenerate.
    pub rejected_invalid: u64,
    /// Localization mode: tags not in the world.
    pub unknown_tag: u64,
    /// Measurements captured before the history window.
    pub too_old: u64,
    /// Measurements stamped too far past the newest filter time.
    pub too_new: u64,
    /// Rollbacks performed (late measurements or late controls).
    pub rollbacks: u64,
    /// Measurement updates recomputed while replaying after a rollback.
    pub replayed_updates: u64,
    /// Relocalizations: the robot put where a tag said it was after frames whose
    /// every known tag was gated (the estimate had diverged).
    pub relocalized: u64,
}

impl Counters {
    /// The counter an outcome belongs to.
    fn slot(&mut self, o: &UpdateOutcome) -> &mut u64 {
        match o {
            UpdateOutcome::Applied { .. } => &mut self.applied,
            UpdateOutcome::Initialized => &mut self.initialized,
            UpdateOutcome::Gated { .. } => &mut self.gated,
            UpdateOutcome::Relocalized => &mut self.relocalized,
            UpdateOutcome::Rejected { reason } => match reason {
                RejectReason::NonFinite => &mut self.rejected_nan,
                RejectReason::NotPositiveDefinite
                | RejectReason::CovarianceTooLarge
                | RejectReason::WouldLosePositiveDefiniteness => &mut self.rejected_invalid,
                RejectReason::UnknownTag { .. } => &mut self.unknown_tag,
                RejectReason::TooOld { .. } => &mut self.too_old,
                RejectReason::TooNew { .. } => &mut self.too_new,
            },
        }
    }

    fn count(&mut self, o: &UpdateOutcome) {
        *self.slot(o) += 1;
    }

    fn uncount(&mut self, o: &UpdateOutcome) {
        let c = self.slot(o);
        *c = c.saturating_sub(1);
    }
}

/// The delay-compensating estimator: an [`Ekf`] over a history window. Pure: time
/// is passed in; the same calls give bit-identical results.
#[derive(Debug, Clone)]
pub struct Estimator {
    /// Delay compensation mode.
    mode: DelayMode,
    /// Lag of `lagged_forward`, s.
    lag: f64,
    /// History window, s.
    window: f64,
    /// Tolerance for stamps past the newest filter time, s.
    max_future: f64,
    /// Process noise (for pose queries between records).
    noise: ProcessNoise,
    /// The filter at the newest record's time.
    ekf: Ekf,
    /// Records in time order (stable for equal times); never empty, the first
    /// always holds a full state.
    records: VecDeque<Record>,
    /// Commanded twists, each in force from its stamp until the next, time order;
    /// the first is in force at the oldest record.
    controls: VecDeque<Control>,
    /// Time constant of the base's first-order response to a command, s (0: the
    /// commanded twist is driven at once).
    wheel_lag: f64,
    /// The newest time the caller has reported (`advance_to`, or a measurement
    /// stamp carried past it in `replay`).
    now: Time,
    /// The last commanded twist received (the seed's forward prediction uses it).
    last_twist: Twist,
    /// Outcome counters.
    counters: Counters,
    /// `[ekf] relocalize_after` (0: never).
    relocalize_after: u32,
    /// The corrections the frames gated in a row so far ask of the estimate.
    diverged: Vec<Pose2>,
    /// The room and its obstacles (no tags): a relocalization must put the robot on
    /// its floor.
    room: World,
}

impl Estimator {
    /// An estimator at time `t0` with the robot at `start`.
    pub fn new(params: &EkfParams, world: &World, t0: Time, start: Pose2) -> Result<Self, Error> {
        Self::with_map(params, world, t0, start, None, &[])
    }

    /// [`Estimator::new`] starting from the landmark `map` an earlier run estimated
    /// (see [`Ekf::adopt_map`]) and, when given, the pose covariance `start_cov` in
    /// place of `[ekf] initial_sigma`: what `--resume` continues with.
    pub fn with_map(
        params: &EkfParams,
        world: &World,
        t0: Time,
        start: Pose2,
        start_cov: Option<Matrix3<f64>>,
        map: &[(u32, Pose2, Matrix3<f64>)],
    ) -> Result<Self, Error> {
        if !t0.is_finite() {
            return Err(Error::NonFiniteTime { t: t0 });
        }
        let mut ekf = Ekf::new(params, world, start)?;
        if let Some(cov) = start_cov {
            ekf.set_pose_covariance(&cov)?;
        }
        ekf.adopt_map(map)?;
        let mut robot = RobotSnapshot::default();
        robot.capture(ekf.state());
        let first = Record {
            t: t0,
            event: Event::Start,
            robot,
            full: Some(ekf.state().clone()),
            outcome: None,
        };
        Ok(Estimator {
            mode: params.delay_mode,
            lag: params.lag,
            window: params.history,
            max_future: params.max_future,
            noise: params.noise,
            ekf,
            records: VecDeque::from([first]),
            controls: VecDeque::new(),
            wheel_lag: params.wheel_lag,
            now: t0,
            last_twist: Twist::default(),
            counters: Counters::default(),
            relocalize_after: params.relocalize_after,
            diverged: Vec::new(),
            room: World {
                tags: Vec::new(),
                ..world.clone()
            },
        })
    }

    /// The delay mode in use.
    pub fn mode(&self) -> DelayMode {
        self.mode
    }

    /// The newest time reported by the caller, s.
    pub fn now(&self) -> Time {
        self.now
    }

    /// The filter's own newest time, s (`now - lag` in `lagged_forward`).
    pub fn filter_time(&self) -> Time {
        self.head().t
    }

    /// The oldest time a query or a late measurement can reach, s.
    pub fn oldest(&self) -> Time {
        self.records[0].t.max(self.head().t - self.window)
    }

    /// The outcome counters.
    pub fn counters(&self) -> &Counters {
        &self.counters
    }

    /// The filter at its newest time (full state, for maps and tests).
    pub fn ekf(&self) -> &Ekf {
        &self.ekf
    }

    /// The estimated twist error of the base at the newest filter time, `None`
    /// unless `[ekf] estimate_twist_bias` is on.
    pub fn twist_bias(&self) -> Option<TwistBias> {
        self.ekf.twist_bias()
    }

    /// What the filter has learnt of the robot and the camera so far.
    pub fn learnt(&self) -> Learnt {
        Learnt {
            range_scale: self.ekf.range_scale(),
            lateral_scale: self.ekf.lateral_scale(),
            lens_k1: self.ekf.lens_k1(),
            twist_bias: self.twist_bias().map(|b| (b.scale, b.yaw_per_m, b.crab)),
            shear: self.twist_bias().map(|b| b.shear),
        }
    }

    /// The landmark map with marginal covariances (newest filter time).
    pub fn landmarks(&self) -> Vec<Landmark> {
        self.ekf.landmarks()
    }

    /// The commanded twist `tw` is in force from `t` on. In `replay`, a control
    /// stamped before the newest filter time rolls the filter back and replays;
    /// otherwise it takes effect at the newest filter time.
    pub fn set_control(&mut self, t: Time, tw: Twist) -> Result<(), Error> {
        if !t.is_finite() {
            return Err(Error::NonFiniteTime { t });
        }
        super::check_twist(&tw)?;
        if self.controls.back().is_none_or(|c| t >= c.t) {
            self.last_twist = tw;
        }
        let head = self.head().t;
        let replay = self.mode == DelayMode::Replay && t < head && t >= self.records[0].t;
        let at = if replay { t } else { t.max(head) };
        let i = self.controls.partition_point(|c| c.t <= at);
        self.controls.insert(
            i,
            Control {
                t: at,
                cmd: tw,
                start: Twist::default(),
            },
        );
        // The expected twist where each control from `i` on takes over (the ones
        // before are unchanged).
        for k in i..self.controls.len() {
            let start = match k.checked_sub(1).map(|j| self.controls[j]) {
                Some(prev) => prev.expected_at(self.controls[k].t, self.wheel_lag),
                None => Twist::default(),
            };
            self.controls[k].start = start;
        }
        if replay {
            let k = self.records.partition_point(|r| r.t <= at);
            self.counters.rollbacks += 1;
            self.restore(k - 1);
            self.replay_from(k)?;
        }
        Ok(())
    }

    /// Advance to time `t` (predicting with the controls in force). A `t` at or
    /// before the newest time is a no-op.
    pub fn advance_to(&mut self, t: Time) -> Result<(), Error> {
        if !t.is_finite() {
            return Err(Error::NonFiniteTime { t });
        }
        let target = match self.mode {
            DelayMode::LaggedForward => t - self.lag,
            DelayMode::Replay | DelayMode::None => t,
        };
        let head = self.head().t;
        if target > head {
            // Checked before anything moves: a step the filter refuses leaves the
            // estimator as it was.
            super::check_dt(target - head)?;
        }
        self.now = self.now.max(t);
        if target > head {
            self.append(target, Event::Advance)?;
        }
        Ok(())
    }

    /// Add one measurement stamped with its capture time.
    pub fn add_measurement(&mut self, m: Stamped<TagMeasurement>) -> Result<UpdateOutcome, Error> {
        let out = self.add_batch(m.stamp, std::slice::from_ref(&m.value))?;
        // add_batch returns exactly one outcome per measurement.
        Ok(out[0])
    }

    /// Add every tag of one frame (one rollback for the whole frame). Frames whose
    /// every known tag is gated, `[ekf] relocalize_after` in a row and all asking
    /// one correction of the estimate, are the estimate's own evidence that it has diverged
    /// (a contact stopped or pushed the robot while the wheels turned): the robot is
    /// then relocalized from the best-known tag of the last of them.
    pub fn add_detections(
        &mut self,
        d: &Stamped<TagDetections>,
    ) -> Result<Vec<UpdateOutcome>, Error> {
        let out = self.add_batch(d.stamp, &d.value.tags)?;
        self.watch_divergence(d.stamp, &d.value.tags, &out)?;
        Ok(out)
    }

    /// The divergence rule of [`Estimator::add_detections`].
    fn watch_divergence(
        &mut self,
        stamp: Time,
        ms: &[TagMeasurement],
        out: &[UpdateOutcome],
    ) -> Result<(), Error> {
        if self.relocalize_after == 0 {
            return Ok(());
        }
        if out.iter().any(|o| o.changed_state()) {
            self.diverged.clear();
            return Ok(());
        }
        // The best-known tag among the gated ones, and where it puts the robot. A tag
        // that puts it off the floor (outside the room or inside an obstacle) is a
        // misread or a false detection, not evidence.
        let best = ms
            .iter()
            .zip(out)
            .filter(|(_, o)| matches!(o, UpdateOutcome::Gated { .. }))
            .filter_map(|(m, _)| {
                let (tag, spread) = self.ekf.known_tag(m.id)?;
                let implied = robot_from_tag(&tag, &m.rel);
                self.room
                    .is_free(implied.translation())
                    .then_some((spread, *m, implied))
            })
            .min_by(|a, b| a.0.total_cmp(&b.0));
        let Some((_, m, implied)) = best else {
            return Ok(());
        };
        let Some(est) = self.pose_at(stamp) else {
            return Ok(());
        };
        let asked = Pose2::new(
            implied.x - est.pose.x,
            implied.y - est.pose.y,
            wrap_angle(implied.yaw - est.pose.yaw),
        );
        // Frames that disagree on the correction are noise (false detections), not
        // evidence.
        let agrees = self.diverged.iter().all(|p| {
            p.distance(&asked) <= RELOCALIZE_AGREE_M
                && wrap_angle(p.yaw - asked.yaw).abs() <= RELOCALIZE_AGREE_RAD
        });
        if !agrees {
            self.diverged.clear();
        }
        self.diverged.push(asked);
        if self.diverged.len() < self.relocalize_after as usize {
            return Ok(());
        }
        self.diverged.clear();
        self.insert_event(stamp, Event::Relocalize(m))
    }

    /// Insert `event` at `stamp` (after the records at that time) and replay the
    /// records after it.
    fn insert_event(&mut self, stamp: Time, event: Event) -> Result<(), Error> {
        let head = self.head().t;
        let t = match self.mode {
            DelayMode::Replay => stamp.max(self.oldest()),
            DelayMode::LaggedForward | DelayMode::None => head,
        };
        if t >= head {
            if let Some(o) = self.append(t, event)? {
                self.counters.count(&o);
            }
            return Ok(());
        }
        let k = self.records.partition_point(|r| r.t <= t);
        self.counters.rollbacks += 1;
        self.restore(k - 1);
        self.predict_span(self.records[k - 1].t, t)?;
        let o = self.apply(&event);
        let rec = self.record(t, event, o);
        self.records.insert(k, rec);
        if let Some(o) = &o {
            self.counters.count(o);
        }
        self.replay_from(k + 1)
    }

    fn add_batch(
        &mut self,
        stamp: Time,
        ms: &[TagMeasurement],
    ) -> Result<Vec<UpdateOutcome>, Error> {
        let head = self.head().t;
        let t = match self.mode {
            DelayMode::Replay => stamp,
            DelayMode::LaggedForward | DelayMode::None => head,
        };
        let refuse = if !stamp.is_finite() {
            Some(RejectReason::NonFinite)
        } else if t > self.now.max(head) + self.max_future {
            Some(RejectReason::TooNew {
                stamp,
                newest: self.now.max(head),
            })
        } else if t < self.oldest() {
            Some(RejectReason::TooOld {
                stamp,
                oldest: self.oldest(),
            })
        } else {
            None
        };
        if let Some(reason) = refuse {
            let o = UpdateOutcome::Rejected { reason };
            for _ in ms {
                self.counters.count(&o);
            }
            return Ok(vec![o; ms.len()]);
        }
        let mut out = Vec::with_capacity(ms.len());
        if ms.is_empty() {
            // An empty frame carries no information: nothing to insert or replay.
            return Ok(out);
        }
        if t >= head {
            for m in ms {
                out.push(self.append_measurement(t, m)?);
            }
            self.now = self.now.max(t);
        } else {
            let k = self.records.partition_point(|r| r.t <= t);
            self.counters.rollbacks += 1;
            self.restore(k - 1);
            self.predict_span(self.records[k - 1].t, t)?;
            for (i, m) in ms.iter().enumerate() {
                let o = self.ekf.update(m);
                let mut rec = Record {
                    t,
                    event: Event::Measurement(*m),
                    robot: RobotSnapshot::default(),
                    full: None,
                    outcome: Some(o),
                };
                snapshot(&self.ekf, &mut rec, o.changed_state());
                self.records.insert(k + i, rec);
                out.push(o);
            }
            self.replay_from(k + ms.len())?;
        }
        for o in &out {
            self.counters.count(o);
        }
        Ok(out)
    }

    /// The robot pose at `t`: from the history inside the window, extrapolated with
    /// the motion model past the newest time (`lagged_forward`: with the last
    /// commanded twist, as the seed did). `None` before the window or for a
    /// non-finite `t`.
    pub fn pose_at(&self, t: Time) -> Option<PoseEstimate> {
        if !t.is_finite() || t < self.oldest() {
            return None;
        }
        let head = self.head();
        if t >= head.t && self.mode == DelayMode::LaggedForward {
            let est = head.robot.pose();
            let tw = corrected(&self.last_twist, &head.robot);
            return Some(predict_pose(&est, t - head.t, &tw, &self.noise));
        }
        let k = self.records.partition_point(|r| r.t <= t) - 1;
        let rec = &self.records[k];
        let mut est = rec.robot.pose();
        for_each_segment(&self.controls, self.wheel_lag, rec.t, t, |dt, tw| {
            est = predict_pose(&est, dt, &corrected(tw, &rec.robot), &self.noise);
        });
        Some(est)
    }

    /// The estimate at the newest reported time.
    pub fn latest(&self) -> PoseEstimate {
        self.pose_at(self.now)
            .unwrap_or_else(|| self.head().robot.pose())
    }

    fn head(&self) -> &Record {
        // Never empty: the constructor pushes the start record and pruning keeps one.
        &self.records[self.records.len() - 1]
    }

    /// Predict the live filter from `ta` to `tb` through the control changes.
    fn predict_span(&mut self, ta: Time, tb: Time) -> Result<(), Error> {
        let mut res = Ok(());
        let ekf = &mut self.ekf;
        for_each_segment(&self.controls, self.wheel_lag, ta, tb, |dt, tw| {
            if res.is_ok() {
                res = ekf.predict(dt, tw);
            }
        });
        res
    }

    /// Predict to `t` (>= newest), apply `event`, record it, prune the window.
    fn append(&mut self, t: Time, event: Event) -> Result<Option<UpdateOutcome>, Error> {
        let head = self.head().t;
        self.predict_span(head, t)?;
        let o = self.apply(&event);
        self.push(t, event, o);
        Ok(o)
    }

    /// Predict to `t` (>= newest), fuse `m`, record it, prune the window.
    fn append_measurement(&mut self, t: Time, m: &TagMeasurement) -> Result<UpdateOutcome, Error> {
        let head = self.head().t;
        self.predict_span(head, t)?;
        let o = self.ekf.update(m);
        self.push(t, Event::Measurement(*m), Some(o));
        Ok(o)
    }

    /// The history record of the live filter's state after `event` (outcome `o`) at `t`.
    fn record(&self, t: Time, event: Event, o: Option<UpdateOutcome>) -> Record {
        let mut rec = Record {
            t,
            event,
            robot: RobotSnapshot::default(),
            full: None,
            outcome: o,
        };
        snapshot(&self.ekf, &mut rec, o.is_some_and(|o| o.changed_state()));
        rec
    }

    /// Record the live filter's state after `event` at `t`, prune the window.
    fn push(&mut self, t: Time, event: Event, o: Option<UpdateOutcome>) {
        let rec = self.record(t, event, o);
        self.records.push_back(rec);
        self.prune();
    }

    /// Apply a record's event to the live filter; `None` for events that only mark
    /// a time (the state is the prediction).
    fn apply(&mut self, event: &Event) -> Option<UpdateOutcome> {
        match event {
            Event::Measurement(m) => Some(self.ekf.update(m)),
            Event::Relocalize(m) => Some(self.ekf.relocalize(m)),
            Event::Start | Event::Advance => None,
        }
    }

    /// Put the live filter in the state after record `k`.
    fn restore(&mut self, k: usize) {
        let Some(j) = (0..=k).rev().find(|&j| self.records[j].full.is_some()) else {
            return;
        };
        if let Some(full) = &self.records[j].full {
            self.ekf.state_mut().assign_from(full);
        }
        if j < k {
            self.ekf.state_mut().overlay(&self.records[k].robot);
        }
    }

    /// Re-run records `k..` on the live filter (in the state after record `k - 1`).
    fn replay_from(&mut self, k: usize) -> Result<(), Error> {
        for i in k..self.records.len() {
            let (ta, tb) = (self.records[i - 1].t, self.records[i].t);
            self.predict_span(ta, tb)?;
            let event = self.records[i].event.clone();
            let o = self.apply(&event);
            if let Some(o) = &o {
                self.counters.replayed_updates += 1;
                if let Some(old) = &self.records[i].outcome {
                    self.counters.uncount(old);
                }
                self.counters.count(o);
            }
            snapshot(
                &self.ekf,
                &mut self.records[i],
                o.is_some_and(|o| o.changed_state()),
            );
            self.records[i].outcome = o;
        }
        Ok(())
    }

    /// Drop records older than the window, keeping one at or before its start; the
    /// new oldest record gets a full state.
    fn prune(&mut self) {
        let cutoff = self.head().t - self.window;
        while self.records.len() >= 2 && self.records[1].t <= cutoff {
            let Some(old) = self.records.pop_front() else {
                break;
            };
            let front = &mut self.records[0];
            if front.full.is_none() {
                if let Some(mut s) = old.full {
                    s.overlay(&front.robot);
                    front.full = Some(s);
                }
            }
        }
        debug_assert!(
            self.records[0].full.is_some(),
            "oldest record lacks a full state"
        );
        let t0 = self.records[0].t;
        while self.controls.len() >= 2 && self.controls[1].t <= t0 {
            self.controls.pop_front();
        }
    }
}

/// The commanded twist `tw` as the base drives it under the twist error held in
/// `robot` (unchanged when the error is not estimated). Pose queries predict the
/// pose only, with the 3 x 3 covariance: β's uncertainty is left out of the spread
/// over the few milliseconds between records and the short extrapolation past them.
fn corrected(tw: &Twist, robot: &RobotSnapshot) -> Twist {
    match robot.bias() {
        Some(b) => super::motion::biased_twist(tw, &b),
        None => *tw,
    }
}

/// Record the live filter's state into `rec` (full state only if it changed).
fn snapshot(ekf: &Ekf, rec: &mut Record, changed: bool) {
    rec.robot.capture(ekf.state());
    if changed {
        match &mut rec.full {
            Some(s) => s.assign_from(ekf.state()),
            None => rec.full = Some(ekf.state().clone()),
        }
    } else {
        rec.full = None;
    }
}

/// A commanded twist and where the base's response to it starts.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Control {
    /// In force from this time until the next control, s.
    t: Time,
    /// The commanded body twist.
    cmd: Twist,
    /// The twist the base is expected to drive at `t`: the previous command's
    /// response so far (zero before the first command: the robot starts at rest).
    start: Twist,
}

/// Pieces of a lag transient are at most this many time constants long (20 ms at
/// the default 0.1 s, the control tick): the pose moves by the exact arc of each
/// piece's mean twist, and over a fifth of a time constant the twist changes by under
/// a fifth of the step, so the arc's error is second order, far below the tag noise
/// (the unit test below bounds it over scripted starts, turns and strafes).
const LAG_PIECE: f64 = 0.2;

/// After this many time constants a transient is over (e^-15 ≈ 3e-7 of the step):
/// the rest of the control's interval is one piece.
const LAG_SETTLED: f64 = 15.0;

impl Control {
    /// Weight of the transient at `s`: e^(-(s - t) / lag), 0 without a lag.
    fn transient(&self, s: Time, lag: f64) -> f64 {
        if lag > 0.0 {
            (-(s - self.t).max(0.0) / lag).exp()
        } else {
            0.0
        }
    }

    /// `cmd + (start - cmd) k`.
    fn blend(&self, k: f64) -> Twist {
        let (c, s) = (&self.cmd, &self.start);
        Twist::new(
            c.vx + (s.vx - c.vx) * k,
            c.vy + (s.vy - c.vy) * k,
            c.wz + (s.wz - c.wz) * k,
        )
    }

    /// The twist the base is expected to drive at `s` (>= `t`) under this control.
    fn expected_at(&self, s: Time, lag: f64) -> Twist {
        self.blend(self.transient(s, lag))
    }

    /// The mean expected twist over `[a, b]` (`t <= a <= b`): the transient's exact
    /// integral, `lag (e^-(a-t)/lag - e^-(b-t)/lag) / (b - a)`.
    fn mean_over(&self, a: Time, b: Time, lag: f64) -> Twist {
        let len = b - a;
        if lag <= 0.0 || len <= lag * 1e-9 {
            return self.expected_at(a, lag);
        }
        self.blend(lag * (self.transient(a, lag) - self.transient(b, lag)) / len)
    }
}

/// Call `f(dt, twist)` for the pieces of `[ta, tb]`: the controls' intervals, each
/// driven with its expected twist ([`Control`], first-order `lag`), and split while a
/// transient lasts ([`LAG_PIECE`]) at multiples of `LAG_PIECE * lag` from the
/// control's start, so the split points do not depend on how a span is chunked.
/// Before the first control the base is at rest.
fn for_each_segment(
    controls: &VecDeque<Control>,
    lag: f64,
    ta: Time,
    tb: Time,
    mut f: impl FnMut(f64, &Twist),
) {
    let first = controls.partition_point(|c| c.t <= ta);
    let mut cur = ta;
    let mut idx = first.checked_sub(1);
    while cur < tb {
        let next = idx.map_or(first, |i| i + 1);
        let end = controls.get(next).map_or(tb, |c| c.t.min(tb));
        match idx.map(|i| &controls[i]) {
            None if end > cur => f(end - cur, &Twist::default()),
            None => {}
            Some(c) => {
                while cur < end {
                    let settled = lag <= 0.0 || cur - c.t >= LAG_SETTLED * lag;
                    let mut stop = end;
                    if !settled {
                        let piece = LAG_PIECE * lag;
                        let k = ((cur - c.t) / piece).floor() + 1.0;
                        stop = (c.t + k * piece).min(end);
                        if stop <= cur {
                            // `cur` sat on a boundary that the division rounded down.
                            stop = (c.t + (k + 1.0) * piece).min(end);
                        }
                        if stop <= cur {
                            // A time so large that a piece is below its resolution.
                            stop = end;
                        }
                    }
                    f(stop - cur, &c.mean_over(cur, stop, lag));
                    cur = stop;
                }
            }
        }
        cur = end;
        idx = Some(next);
    }
}

/// What the filter learnt of the robot and the camera by the end of a run, each with
/// its 1-sigma: on the robot this is where a focal length or a mount off its
/// calibration, or wheels off theirs, show.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Learnt {
    /// The camera's range scale κ and its sigma (absent when not estimated).
    pub range_scale: Option<(f64, f64)>,
    /// The camera's lateral scale λ and its sigma (absent when not estimated, and in
    /// the logs of runs from before it was).
    #[serde(default)]
    pub lateral_scale: Option<(f64, f64)>,
    /// The lens' k1 error μ and its sigma (absent when not estimated, and in the logs
    /// of runs from before it was).
    #[serde(default)]
    pub lens_k1: Option<(f64, f64)>,
    /// The twist error: speed scales (vx, vy, wz), yaw per metre (forward, left) and
    /// the crab, rad (absent when not estimated).
    pub twist_bias: Option<([f64; 3], [f64; 2], f64)>,
    /// The twist error's shear (absent when not estimated, and in the logs of runs
    /// from before it was).
    #[serde(default)]
    pub shear: Option<f64>,
}

impl Learnt {
    /// The summary table's line, when the filter estimated either.
    pub fn line(&self) -> Option<String> {
        let mut parts: Vec<String> = [
            ("camera range", self.range_scale),
            ("lateral", self.lateral_scale),
        ]
        .into_iter()
        .filter_map(|(name, v)| {
            v.map(|(k, s)| format!("{name} {:+.2} % (sigma {:.2} %)", 100.0 * k, 100.0 * s))
        })
        .collect();
        if let Some((k, s)) = self.lens_k1 {
            parts.push(format!("lens k1 {k:+.4} (sigma {s:.4})"));
        }
        if let Some((scale, yaw, crab)) = self.twist_bias {
            let mut speed = format!(
                "speed errors vx {:+.1} % vy {:+.1} % wz {:+.1} %, yaw {:+.3}/{:+.3} rad/m, crab {:+.2} deg",
                100.0 * scale[0],
                100.0 * scale[1],
                100.0 * scale[2],
                yaw[0],
                yaw[1],
                crab.to_degrees()
            );
            if let Some(shear) = self.shear {
                speed.push_str(&format!(", shear {:+.1} %", 100.0 * shear));
            }
            parts.push(speed);
        }
        (!parts.is_empty()).then(|| parts.join("; "))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimation::{MAX_PREDICT_DT, MAX_TWIST_SPEED};
    use nalgebra::{Matrix3, Vector2};

    #[test]
    fn the_learnt_line_names_what_was_estimated() {
        let none = Learnt {
            range_scale: None,
            lateral_scale: None,
            lens_k1: None,
            twist_bias: None,
            shear: None,
        };
        assert_eq!(none.line(), None);
        let some = Learnt {
            range_scale: Some((-0.0073, 0.0036)),
            lateral_scale: Some((0.0052, 0.0037)),
            lens_k1: Some((-0.0183, 0.0021)),
            twist_bias: Some(([-0.02, -0.025, 0.025], [0.0, -0.002], 0.0162)),
            shear: Some(-0.183),
        };
        assert_eq!(
            some.line().unwrap(),
            "camera range -0.73 % (sigma 0.36 %); lateral +0.52 % (sigma 0.37 %); lens k1 -0.0183 \
             (sigma 0.0021); speed errors vx -2.0 % vy -2.5 % wz +2.5 %, yaw +0.000/-0.002 rad/m, crab +0.93 deg, shear -18.3 %"
        );
        let lateral = Learnt {
            lateral_scale: Some((0.01, 0.001)),
            ..none
        };
        assert_eq!(lateral.line().unwrap(), "lateral +1.00 % (sigma 0.10 %)");
    }

    fn world() -> World {
        World {
            width: 3.0,
            height: 3.0,
            obstacles: vec![],
            tags: vec![],
        }
    }

    fn meas(id: u32, x: f64, y: f64) -> TagMeasurement {
        TagMeasurement {
            id,
            rel: Pose2::new(x, y, 0.0),
            cov: Matrix3::from_diagonal_element(1e-4),
            lens: nalgebra::Vector3::zeros(),
        }
    }

    fn est(mode: DelayMode) -> Estimator {
        let params = EkfParams {
            delay_mode: mode,
            // These tests check the piecewise-constant integration exactly.
            wheel_lag: 0.0,
            ..EkfParams::default()
        };
        Estimator::new(&params, &world(), 0.0, Pose2::identity()).unwrap()
    }

    #[test]
    fn advance_integrates_piecewise_controls() {
        let mut e = est(DelayMode::Replay);
        e.set_control(0.0, Twist::new(0.2, 0.0, 0.0)).unwrap();
        e.set_control(1.0, Twist::new(0.0, 0.1, 0.0)).unwrap();
        e.advance_to(2.0).unwrap();
        let p = e.latest().pose;
        assert!((p.x - 0.2).abs() < 1e-12 && (p.y - 0.1).abs() < 1e-12);
        // Mid-way query and extrapolation.
        let mid = e.pose_at(1.0).unwrap().pose;
        assert!((mid.x - 0.2).abs() < 1e-12 && mid.y.abs() < 1e-12);
        let ahead = e.pose_at(3.0).unwrap().pose;
        assert!((ahead.y - 0.2).abs() < 1e-12);
        // Advancing backwards is a no-op; non-finite time is an error.
        e.advance_to(1.0).unwrap();
        assert_eq!(e.now(), 2.0);
        assert!(e.advance_to(f64::NAN).is_err());
        assert!(e
            .set_control(2.0, Twist::new(f64::INFINITY, 0.0, 0.0))
            .is_err());
    }

    /// A filter that believes it is at the origin, sure of it to 1 mm, in a room of
    /// two surveyed tags; the robot is truly at `truth`.
    fn diverged(relocalize_after: u32) -> Estimator {
        let mut w = world();
        for (id, pose) in [
            (1, Pose2::new(2.0, 1.0, 3.1)),
            (2, Pose2::new(1.0, 3.0, -1.6)),
        ] {
            w.tags.push(crate::world::TagPlacement {
                id,
                pose,
                size: 0.16,
                height: 0.1,
            });
        }
        let params = EkfParams {
            initial_sigma: [1e-3, 1e-3, 1e-3],
            landmark_sigma: [1e-3, 1e-3, 1e-3],
            relocalize_after,
            ..EkfParams::default()
        };
        Estimator::new(&params, &w, 0.0, Pose2::identity()).unwrap()
    }

    /// A frame of tag `id` (at `tag`) seen exactly from `robot` at `t`.
    fn frame(t: Time, seq: u64, robot: &Pose2, tags: &[(u32, Pose2)]) -> Stamped<TagDetections> {
        let tags = tags
            .iter()
            .map(|(id, tag)| {
                let h = crate::estimation::measurement::predict(robot, tag).h;
                TagMeasurement {
                    id: *id,
                    rel: Pose2::new(h[0], h[1], h[2]),
                    cov: Matrix3::from_diagonal_element(1e-4),
                    lens: nalgebra::Vector3::zeros(),
                }
            })
            .collect();
        Stamped::new(
            t,
            TagDetections {
                frame_seq: seq,
                tags,
            },
        )
    }

    #[test]
    fn frames_gated_in_a_row_that_agree_relocalize_the_robot() {
        let truth = Pose2::new(0.4, 0.3, 0.2);
        let t1 = (1, Pose2::new(2.0, 1.0, 3.1));
        let mut e = diverged(5);
        for k in 0..4 {
            let t = 0.1 * f64::from(k + 1);
            e.advance_to(t).unwrap();
            let out = e
                .add_detections(&frame(t, k as u64, &truth, &[t1]))
                .unwrap();
            assert!(matches!(out[0], UpdateOutcome::Gated { .. }), "{out:?}");
        }
        assert_eq!(e.counters().relocalized, 0, "four frames are not enough");
        e.advance_to(0.5).unwrap();
        e.add_detections(&frame(0.5, 4, &truth, &[t1])).unwrap();
        assert_eq!(e.counters().relocalized, 1);
        let p = e.latest();
        assert!(p.pose.distance(&truth) < 1e-9, "{:?}", p.pose);
        assert!((p.pose.yaw - truth.yaw).abs() < 1e-9);
        assert!(p.position_sigma() > 1e-3 && p.position_sigma() < 0.05);
        // From there on the tags are fused again.
        e.advance_to(0.6).unwrap();
        let out = e
            .add_detections(&frame(
                0.6,
                5,
                &truth,
                &[t1, (2, Pose2::new(1.0, 3.0, -1.6))],
            ))
            .unwrap();
        assert!(
            out.iter()
                .all(|o| matches!(o, UpdateOutcome::Applied { .. })),
            "{out:?}"
        );
    }

    #[test]
    fn a_diverged_estimate_is_relocalized_while_the_robot_turns() {
        // Turning at 1 rad/s, the five frames' implied poses are 0.4 rad apart; the
        // correction each asks of the estimate (which turns with the robot) is one.
        let truth = |t: f64| Pose2::new(0.4, 0.3, 0.2 + t);
        let t1 = (1, Pose2::new(2.0, 1.0, 3.1));
        let mut e = diverged(5);
        e.set_control(0.0, Twist::new(0.0, 0.0, 1.0)).unwrap();
        for k in 0..5 {
            let t = 0.1 * f64::from(k + 1);
            e.advance_to(t).unwrap();
            e.add_detections(&frame(t, k as u64, &truth(t), &[t1]))
                .unwrap();
        }
        assert_eq!(e.counters().relocalized, 1);
        let p = e.latest().pose;
        assert!(p.distance(&truth(0.5)) < 0.01, "{p:?}");
        assert!(wrap_angle(p.yaw - truth(0.5).yaw).abs() < 0.01, "{p:?}");
    }

    #[test]
    fn gated_frames_that_disagree_or_a_rule_turned_off_relocalize_nothing() {
        let t1 = (1, Pose2::new(2.0, 1.0, 3.1));
        // Each frame places the robot somewhere else (false detections): no evidence.
        let mut e = diverged(3);
        for k in 0..12 {
            let t = 0.1 * f64::from(k + 1);
            let at = Pose2::new(0.4 + 0.3 * f64::from(k % 2), 0.3, 0.2);
            e.advance_to(t).unwrap();
            e.add_detections(&frame(t, k as u64, &at, &[t1])).unwrap();
        }
        assert_eq!(e.counters().relocalized, 0);
        // Off: never, however many.
        let mut e = diverged(0);
        let truth = Pose2::new(0.4, 0.3, 0.2);
        for k in 0..12 {
            let t = 0.1 * f64::from(k + 1);
            e.advance_to(t).unwrap();
            e.add_detections(&frame(t, k as u64, &truth, &[t1]))
                .unwrap();
        }
        assert_eq!(e.counters().relocalized, 0);
        assert_eq!(e.counters().gated, 12);
    }

    #[test]
    fn gated_frames_that_put_the_robot_off_the_floor_relocalize_nothing() {
        // A misread tag, the same every frame: it puts the robot outside the 3 m room,
        // then inside an obstacle. Neither is where a robot can be.
        let t1 = (1, Pose2::new(2.0, 1.0, 3.1));
        for (at, obstacles) in [
            (Pose2::new(3.4, 0.3, 0.2), vec![]),
            (
                Pose2::new(0.4, 0.3, 0.2),
                vec![crate::geometry::Rect::new(
                    Vector2::new(0.4, 0.3),
                    Vector2::new(0.2, 0.2),
                    0.0,
                )],
            ),
        ] {
            let mut e = diverged(3);
            e.room.obstacles = obstacles;
            for k in 0..12u32 {
                let t = 0.1 * f64::from(k + 1);
                e.advance_to(t).unwrap();
                e.add_detections(&frame(t, u64::from(k), &at, &[t1]))
                    .unwrap();
            }
            assert_eq!(e.counters().relocalized, 0, "{at:?}");
            assert_eq!(e.counters().gated, 12);
        }
    }

    #[test]
    fn a_late_relocalizing_frame_rolls_back_and_the_replay_keeps_it() {
        // The delayed frames arrive 0.5 s after capture, the robot driving on.
        let truth = Pose2::new(0.4, 0.3, 0.0);
        let t1 = (1, Pose2::new(2.0, 1.0, 3.1));
        let mut e = diverged(3);
        e.set_control(0.0, Twist::new(0.1, 0.0, 0.0)).unwrap();
        for k in 0..3 {
            let capture = 0.1 * f64::from(k + 1);
            let seen_from = Pose2::new(truth.x + 0.1 * capture, truth.y, 0.0);
            e.advance_to(capture + 0.5).unwrap();
            e.add_detections(&frame(capture, k as u64, &seen_from, &[t1]))
                .unwrap();
        }
        assert_eq!(e.counters().relocalized, 1);
        // At 0.8 s the robot is 0.08 m further along from where it truly was at 0.
        let p = e.latest().pose;
        assert!(
            (p.x - (truth.x + 0.08)).abs() < 2e-3 && (p.y - truth.y).abs() < 2e-3,
            "{p:?}"
        );
        // A later late control replays through the relocalization and keeps it.
        e.set_control(0.7, Twist::new(0.1, 0.0, 0.0)).unwrap();
        assert_eq!(e.counters().relocalized, 1);
        assert!(e.latest().pose.distance(&p) < 1e-9);
    }

    fn lagged(mode: DelayMode, lag: f64) -> Estimator {
        let params = EkfParams {
            delay_mode: mode,
            wheel_lag: lag,
            twist_bias: None,
            ..EkfParams::default()
        };
        Estimator::new(&params, &world(), 0.0, Pose2::identity()).unwrap()
    }

    /// Distance covered from rest by a first-order lag `tau` to speed `v` after `t`.
    fn lag_distance(v: f64, tau: f64, t: f64) -> f64 {
        v * (t - tau * (1.0 - (-t / tau).exp()))
    }

    #[test]
    fn wheel_lag_follows_the_first_order_response_exactly() {
        let tau = 0.1;
        // A straight start from rest, then a stop: the exact integral of the lag.
        let mut e = lagged(DelayMode::Replay, tau);
        e.set_control(0.0, Twist::new(0.3, 0.0, 0.0)).unwrap();
        for k in 1..=50 {
            e.advance_to(k as f64 * 0.02).unwrap();
        }
        let x1 = lag_distance(0.3, tau, 1.0);
        assert!(
            (e.latest().pose.x - x1).abs() < 1e-12,
            "{}",
            e.latest().pose.x
        );
        // At the stop the base still moves at v (1 - e^-10) and coasts down: it adds
        // exactly what it lost speeding up, minus the part of it already lost.
        let v1 = 0.3 * (1.0 - (-10.0f64).exp());
        e.set_control(1.0, Twist::default()).unwrap();
        e.advance_to(3.0).unwrap();
        let coast = v1 * tau * (1.0 - (-20.0f64).exp());
        assert!((e.latest().pose.x - (x1 + coast)).abs() < 1e-12);
        // A turn in place: the yaw lags the same way, and so does a query ahead.
        let mut r = lagged(DelayMode::Replay, tau);
        r.set_control(0.0, Twist::new(0.0, 0.0, 1.0)).unwrap();
        r.advance_to(0.05).unwrap();
        let ahead = r.pose_at(0.3).unwrap().pose.yaw;
        assert!(
            (ahead - lag_distance(1.0, tau, 0.3)).abs() < 1e-12,
            "{ahead}"
        );
        // Without a lag the command is driven at once.
        let mut z = lagged(DelayMode::Replay, 0.0);
        z.set_control(0.0, Twist::new(0.0, 0.0, 1.0)).unwrap();
        z.advance_to(0.3).unwrap();
        assert!((z.latest().pose.yaw - 0.3).abs() < 1e-12);
    }

    #[test]
    fn wheel_lag_does_not_depend_on_how_time_is_chunked() {
        let script = [
            (0.0, Twist::new(0.25, 0.0, 0.0)),
            (0.73, Twist::new(0.0, 0.0, 1.2)),
            (1.31, Twist::new(0.0, -0.2, 0.0)),
            (1.32, Twist::new(0.1, 0.1, -0.4)),
            (2.05, Twist::default()),
        ];
        let run = |ticks: &[f64]| {
            let mut e = lagged(DelayMode::Replay, 0.1);
            for (t, tw) in script {
                e.set_control(t, tw).unwrap();
            }
            for &t in ticks {
                e.advance_to(t).unwrap();
            }
            e.latest()
        };
        let one = run(&[3.0]);
        let many: Vec<f64> = (1..=150).map(|k| k as f64 * 0.02).collect();
        let fine = run(&many);
        // Both are the exact response to well within a micrometre (0.1 ms ticks).
        let finest = run(&(1..=30000).map(|k| k as f64 * 1e-4).collect::<Vec<_>>());
        for r in [&one, &fine] {
            let d = (r.pose.translation() - finest.pose.translation()).norm();
            assert!(d < 2e-5, "{d} m from the exact response");
        }
        let d = one.pose.translation() - fine.pose.translation();
        // The split points are the controls and the lag's own piece grid, plus the
        // 50 Hz ticks in the second run: the arcs differ at second order only, and
        // the yaw (a sum of exact integrals) not at all.
        assert!(d.norm() < 2e-5, "{d}");
        assert!((one.pose.yaw - fine.pose.yaw).abs() < 1e-9);
    }

    #[test]
    fn a_late_control_recomputes_the_lag_after_it() {
        let in_order = {
            let mut e = lagged(DelayMode::Replay, 0.1);
            e.set_control(0.0, Twist::new(0.2, 0.0, 0.0)).unwrap();
            e.set_control(0.4, Twist::new(0.0, 0.0, 0.8)).unwrap();
            e.set_control(0.8, Twist::new(0.1, 0.0, 0.0)).unwrap();
            for k in 1..=60 {
                e.advance_to(k as f64 * 0.02).unwrap();
            }
            e.latest()
        };
        let late = {
            let mut e = lagged(DelayMode::Replay, 0.1);
            e.set_control(0.0, Twist::new(0.2, 0.0, 0.0)).unwrap();
            e.set_control(0.8, Twist::new(0.1, 0.0, 0.0)).unwrap();
            for k in 1..=60 {
                e.advance_to(k as f64 * 0.02).unwrap();
            }
            // Arrives after the fact: the twist where 0.8 s takes over changes too.
            e.set_control(0.4, Twist::new(0.0, 0.0, 0.8)).unwrap();
            e.latest()
        };
        assert!((in_order.pose.translation() - late.pose.translation()).norm() < 1e-12);
        assert!((in_order.pose.yaw - late.pose.yaw).abs() < 1e-12);
    }

    #[test]
    fn wheel_lag_terminates_at_huge_times() {
        let params = EkfParams {
            wheel_lag: 0.1,
            ..EkfParams::default()
        };
        let mut e = Estimator::new(&params, &world(), 1e15, Pose2::identity()).unwrap();
        e.set_control(1e15, Twist::new(0.2, 0.0, 0.3)).unwrap();
        e.advance_to(1e15 + 10.0).unwrap();
        assert!(e.latest().pose.x.is_finite());
    }

    #[test]
    fn huge_steps_and_twists_are_refused_and_leave_the_state_as_it_was() {
        for mode in [DelayMode::Replay, DelayMode::LaggedForward, DelayMode::None] {
            let mut e = est(mode);
            e.set_control(0.0, Twist::new(0.2, 0.0, 0.1)).unwrap();
            e.advance_to(1.0).unwrap();
            let before = e.latest();
            let (now, records) = (e.now(), e.records.len());
            for t in [1e300, 1.0 + MAX_PREDICT_DT * 2.0] {
                let err = e.advance_to(t).unwrap_err();
                assert!(
                    matches!(err, Error::InvalidDt { .. }),
                    "{mode:?} {t}: {err}"
                );
            }
            for tw in [
                Twist::new(1e300, 0.0, 0.0),
                Twist::new(0.0, -MAX_TWIST_SPEED * 1.01, 0.0),
                Twist::new(0.0, 0.0, 1e9),
            ] {
                let err = e.set_control(1.0, tw).unwrap_err();
                assert!(
                    matches!(err, Error::TwistOutOfRange { .. }),
                    "{mode:?}: {err}"
                );
                assert!(err.to_string().contains("rad/s"), "{err}");
            }
            assert_eq!((e.now(), e.records.len()), (now, records), "{mode:?}");
            let after = e.latest();
            assert_eq!(after.pose, before.pose, "{mode:?}");
            assert_eq!(after.cov, before.cov, "{mode:?}");
            // Still usable: a day's idle step is allowed and stays finite.
            e.advance_to(1.0 + MAX_PREDICT_DT).unwrap();
            let p = e.latest();
            assert!(p.cov.iter().all(|v| v.is_finite()), "{mode:?}");
        }
    }

    #[test]
    fn window_rejects_too_old_and_too_new() {
        let mut e = est(DelayMode::Replay);
        for k in 1..=100 {
            e.advance_to(k as f64 * 0.02).unwrap();
        }
        let old = e
            .add_measurement(Stamped::new(0.2, meas(1, 1.0, 0.0)))
            .unwrap();
        assert!(matches!(
            old,
            UpdateOutcome::Rejected {
                reason: RejectReason::TooOld { .. }
            }
        ));
        let new = e
            .add_measurement(Stamped::new(3.0, meas(1, 1.0, 0.0)))
            .unwrap();
        assert!(matches!(
            new,
            UpdateOutcome::Rejected {
                reason: RejectReason::TooNew { .. }
            }
        ));
        let nan = e
            .add_measurement(Stamped::new(f64::NAN, meas(1, 1.0, 0.0)))
            .unwrap();
        assert!(matches!(
            nan,
            UpdateOutcome::Rejected {
                reason: RejectReason::NonFinite
            }
        ));
        let c = *e.counters();
        assert_eq!((c.too_old, c.too_new, c.rejected_nan), (1, 1, 1));
        assert!(e.pose_at(0.1).is_none());
        assert!(e.pose_at(0.6).is_some());
        // The window is bounded: about 1.5 s at 50 Hz.
        assert!(e.records.len() <= 77, "{}", e.records.len());
        assert!(e.records[0].full.is_some());
    }

    #[test]
    fn late_measurement_matches_on_time_bitwise() {
        let run = |late: bool| {
            let mut e = est(DelayMode::Replay);
            e.set_control(0.0, Twist::new(0.2, 0.05, 0.3)).unwrap();
            let mut pending = Vec::new();
            for k in 1..=60 {
                let t = k as f64 * 0.02;
                if k % 5 == 0 {
                    let m = Stamped::new(t - 0.01, meas(1 + k % 2, 1.0, 0.2));
                    if late {
                        pending.push(m);
                    } else {
                        e.add_measurement(m).unwrap();
                    }
                }
                e.advance_to(t).unwrap();
                if k == 40 {
                    e.set_control(t, Twist::new(-0.1, 0.0, -0.5)).unwrap();
                }
            }
            for m in pending.into_iter().rev() {
                e.add_measurement(m).unwrap();
            }
            (
                e.ekf().mean().to_vec(),
                e.ekf().covariance().clone(),
                e.counters().applied,
            )
        };
        let (a, b) = (run(false), run(true));
        assert_eq!(a.0, b.0);
        assert_eq!(a.1, b.1);
        assert_eq!(a.2, b.2);
    }

    #[test]
    fn lagged_forward_runs_behind_and_extrapolates_with_last_twist() {
        let mut e = est(DelayMode::LaggedForward);
        e.set_control(0.0, Twist::new(0.1, 0.0, 0.0)).unwrap();
        e.advance_to(2.0).unwrap();
        assert!((e.filter_time() - 1.1).abs() < 1e-12);
        // Filter at 1.1 s has x = 0.11; forward-predicted 0.9 s at 0.1 m/s.
        assert!((e.latest().pose.x - 0.2).abs() < 1e-12);
        let o = e
            .add_measurement(Stamped::new(1.5, meas(1, 1.0, 0.0)))
            .unwrap();
        assert_eq!(o, UpdateOutcome::Initialized);
        assert!((e.ekf().landmark(1).unwrap().pose.x - 1.11).abs() < 1e-12);
    }

    #[test]
    fn none_mode_applies_on_arrival() {
        let mut e = est(DelayMode::None);
        e.set_control(0.0, Twist::new(0.1, 0.0, 0.0)).unwrap();
        e.advance_to(2.0).unwrap();
        e.add_measurement(Stamped::new(1.0, meas(1, 1.0, 0.0)))
            .unwrap();
        assert!((e.ekf().landmark(1).unwrap().pose.x - 1.2).abs() < 1e-12);
        assert_eq!(e.counters().rollbacks, 0);
    }

    #[test]
    fn late_control_rolls_back_in_replay() {
        let mut e = est(DelayMode::Replay);
        e.advance_to(1.0).unwrap();
        e.set_control(0.5, Twist::new(0.2, 0.0, 0.0)).unwrap();
        assert!((e.latest().pose.x - 0.1).abs() < 1e-12);
        assert_eq!(e.counters().rollbacks, 1);
    }
}
