//! The run's stages as plain structs shared by the lock-step and the threaded runners:
//! the estimator stage (EKF with the run's first-fix bookkeeping) and the control
//! stage (follower, the start's localization bound, lost-localization search turn,
//! motor model, the run's end rules).
//! No threads, channels or clock reads: every call is given its time.

use super::PipelineError;
use super::RunOutcome;
use crate::config::{Config, PipelineParams};
use crate::control::contact::{
    backoff_twist, BACKOFF_HOLD, BACKOFF_SPEED, BACKOFF_TIME, CONTACT_WINDOW,
};
use crate::control::{
    expected_duration, ContactWatch, ControlParams, FollowStatus, Follower, FollowerOutput,
    Guarded, LookParams, LookStep, Looker, StopReason, WallGuard, LOOK_EVENT,
};
use crate::drive::{MotorCalib, MotorCommand, MotorModel, PidCalib};
use crate::estimation::{Estimator, UpdateOutcome};
use crate::geometry::Pose2;
use crate::metrics::coverage::{poses_from_waypoints, CellClass, CoverageMap};
use crate::metrics::summary::{TOUCH_UP_EVENT, TOUCH_UP_STARTED};
use crate::msg::{PoseEstimate, TagDetections, Twist};
use crate::planning::grid::squared_edt;
use crate::planning::{link, touch_up, PlannerParams, Waypoint};
use crate::runlog::Resumed;
use crate::time::{Stamped, Time};
use crate::vision::{CameraModel, ViewPredictor};
use crate::world::{Robot, World};
use nalgebra::{Matrix3, Vector2, Vector3};

/// Yaw rate of the search turn when localization is lost, rad/s: slow enough for the
/// camera to detect tags sweeping past (a tag stays in view for ~1 s at 0.5 rad/s).
pub const RECOVERY_YAW_RATE: f64 = 0.5;

/// What a resumed run adds to the pose covariance the run before ended with, 1-sigma
/// (x m, y m, yaw rad): the base coasting after its last estimate (a turn at a row end
/// goes on for a few degrees once the wheels are stopped), and a nudge.
pub const RESUME_SIGMA: [f64; 3] = [0.02, 0.02, 0.1];

/// Turn rate of a look for a tag, rad/s (at most `[control] max_yaw_rate`): the
/// rate the search turn's camera is known to keep tags sharp at, doubled, since a
/// look turns to a tag it knows of instead of sweeping for one.
const LOOK_YAW_RATE: f64 = 1.0;

/// How far ahead along the path a look checks the room, m: the guard's lack there,
/// at the sigma of now, starts a look too (before a squeeze rather than in it).
const LOOK_AHEAD: f64 = 0.3;

/// Largest turn of a look where the robot does not keep the wall guard's sigmas as it
/// stands, rad (45 deg): the footprint's corners sweep out to its circle only about
/// them, and a short turn sweeps little of it.
const TIGHT_LOOK_TURN: f64 = 0.785;

/// Event text when the follower gave a waypoint up for lack of progress.
pub const STUCK_EVENT: &str = "stuck";
/// Time without progress after which a waypoint is given up, s (a row of the 6 m
/// living room takes 35 s, but every second of it shortens the distance left).
pub const STUCK_AFTER: f64 = 30.0;
/// Progress is the distance left shrinking by this, m.
const STUCK_PROGRESS: f64 = 0.05;

/// Event text when the filter relocalized the robot (followed by why and how far).
pub const RELOCALIZED: &str = "relocalized";

/// The delay-compensated EKF as a pipeline stage. Its inputs, in the order they are
/// applied, fully determine its outputs: that order is what the run log records and
/// what `roomba replay` re-applies.
pub struct EstimatorStage {
    /// The estimator (history buffer, delay handling, EKF).
    est: Estimator,
    /// A tag has been fused or mapped: the robot may move.
    fixed: bool,
    /// The last relocalization reported, if not yet taken: its event text.
    relocalized: Option<String>,
    /// `[ekf] relocalize_after`, for the event's text.
    relocalize_after: u32,
    /// The estimate of the last tick (how far a relocalization moved it).
    last: Option<PoseEstimate>,
}

impl EstimatorStage {
    /// The estimator for a run starting at `start` at time `t0`.
    pub fn new(cfg: &Config, t0: Time, start: Pose2) -> Result<Self, PipelineError> {
        Ok(Self {
            est: Estimator::new(&cfg.ekf, &cfg.world, t0, start)?,
            fixed: false,
            relocalized: None,
            relocalize_after: cfg.ekf.relocalize_after,
            last: None,
        })
    }

    /// The estimator for a run resuming `from` at time `t0`: on the map the run
    /// before estimated, at the pose it ended with and its covariance widened by
    /// [`RESUME_SIGMA`], localized as that run was (the robot may drive on at once, as
    /// it would have without the interruption; a robot moved by hand is the start
    /// prior's case, not this one).
    pub fn resumed(cfg: &Config, t0: Time, from: &Resumed) -> Result<Self, PipelineError> {
        let e = &from.estimate;
        let widen = Matrix3::from_diagonal(&Vector3::from(RESUME_SIGMA.map(|s| s * s)));
        Ok(Self {
            est: Estimator::with_map(
                &cfg.ekf,
                &cfg.world,
                t0,
                e.pose,
                Some(e.cov + widen),
                &from.landmarks,
            )?,
            fixed: true,
            relocalized: None,
            relocalize_after: cfg.ekf.relocalize_after,
            last: None,
        })
    }

    /// The twist in force from `t` on (what the motor model expects the base to do).
    pub fn control(&mut self, t: Time, twist: Twist) -> Result<(), PipelineError> {
        Ok(self.est.set_control(t, twist)?)
    }

    /// Fuse one frame's detections (stamped with the capture time).
    pub fn detections(
        &mut self,
        det: &Stamped<TagDetections>,
    ) -> Result<Vec<UpdateOutcome>, PipelineError> {
        let n = self.est.counters().relocalized;
        let out = self.est.add_detections(det)?;
        if self.est.counters().relocalized > n {
            // Against the estimate of the last tick: no pose query per frame for it.
            let before = self.last.unwrap_or_else(|| self.est.latest());
            let after = self.est.latest();
            self.relocalized = Some(format!(
                "{RELOCALIZED}: every tag in view gated for {} frames (a contact, or an estimate \
                 that diverged); the estimate moved {:.3} m and {:.1} deg to where the tags put it",
                self.relocalize_after,
                before.pose.distance(&after.pose),
                crate::geometry::wrap_angle(after.pose.yaw - before.pose.yaw)
                    .abs()
                    .to_degrees()
            ));
        }
        Ok(out)
    }

    /// The event text of a relocalization since the last call, if there was one.
    pub fn take_relocalization(&mut self) -> Option<String> {
        self.relocalized.take()
    }

    /// Bring the filter up to `t` and return the estimate the follower steers by.
    pub fn tick(&mut self, t: Time) -> Result<PoseEstimate, PipelineError> {
        self.est.advance_to(t)?;
        let c = self.est.counters();
        self.fixed |= c.applied + c.initialized > 0;
        let e = self.est.latest();
        self.last = Some(e);
        Ok(e)
    }

    /// True once a tag has localized the robot.
    pub fn fixed(&self) -> bool {
        self.fixed
    }

    /// The estimator (landmarks, counters, pose queries).
    pub fn estimator(&self) -> &Estimator {
        &self.est
    }
}

/// Frames missing for this many frame periods mean the camera has stalled (one lost
/// frame is noise; three in a row is a device problem).
pub const STALL_FRAME_PERIODS: f64 = 3.0;

/// Event text when the camera stalls (followed by the age); read back by replay.
pub const CAMERA_STALLED: &str = "camera stalled";

/// Event text when frames come back after a stall; read back by replay.
pub const CAMERA_RESUMED: &str = "camera resumed";

/// Weight of each new frame interval in the measured frame period (an exponential
/// average over about ten intervals).
const PERIOD_SMOOTHING: f64 = 0.1;

/// Frame intervals longer than this are gaps, not the camera's rate, s (a webcam
/// slower than 1 Hz is not delivering).
const MAX_FRAME_PERIOD: f64 = 1.0;

/// Watches the age of the newest frame: the EKF then predicts only, and the control
/// stage holds still instead of search-turning once the uncertainty passes its bound.
/// The limit is [`STALL_FRAME_PERIODS`] periods of the rate the camera delivers (an
/// exponential average of the intervals between frames), never less than that many
/// configured periods: a webcam that auto-exposes down to 7.5 fps is slow, not
/// stalled.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraWatch {
    /// The configured frame period, s (the floor of the measured one).
    nominal: f64,
    /// The measured frame period, s, once two frames have arrived.
    measured: Option<f64>,
    /// Arrival time of the newest frame and the frames counted up to it.
    last: Option<(Time, u64)>,
    /// Currently stalled.
    stalled: bool,
}

impl CameraWatch {
    /// A watch for a camera configured to deliver a frame every `frame_period` s.
    pub fn new(frame_period: f64) -> Self {
        Self {
            nominal: frame_period,
            measured: None,
            last: None,
            stalled: false,
        }
    }

    /// One more frame arrived at `t`.
    pub fn frame(&mut self, t: Time) {
        let total = self.last.map_or(1, |(_, n)| n + 1);
        self.frames(t, total);
    }

    /// `total` frames have arrived so far, the newest at `t` (a reader that polls the
    /// newest arrival sees several frames at once).
    pub fn frames(&mut self, t: Time, total: u64) {
        let Some((lt, ln)) = self.last else {
            self.last = Some((t, total));
            return;
        };
        if !(t > lt && total > ln) {
            return;
        }
        let per = (t - lt) / (total - ln) as f64;
        if per <= MAX_FRAME_PERIOD {
            self.measured = Some(match self.measured {
                Some(m) => m + PERIOD_SMOOTHING * (per - m),
                None => per,
            });
        }
        self.last = Some((t, total));
    }

    /// The measured frame period, s (None before two frames).
    pub fn measured_period(&self) -> Option<f64> {
        self.measured
    }

    /// The age beyond which the camera counts as stalled, s.
    pub fn limit(&self) -> f64 {
        STALL_FRAME_PERIODS * self.measured.unwrap_or(self.nominal).max(self.nominal)
    }

    /// Check at `now`; returns the event text on a change (stalled or resumed).
    pub fn check(&mut self, now: Time) -> Option<String> {
        let (last, _) = self.last?;
        let age = now - last;
        let limit = self.limit();
        let stalled = age > limit;
        if stalled == self.stalled {
            return None;
        }
        self.stalled = stalled;
        Some(if stalled {
            format!("{CAMERA_STALLED}: no frame for {age:.2} s (limit {limit:.2} s)")
        } else {
            CAMERA_RESUMED.to_string()
        })
    }

    /// True unless stalled.
    pub fn ok(&self) -> bool {
        !self.stalled
    }
}

/// Event text when the start's wait for a fix turns to look for tags.
pub const SEARCH_EVENT: &str = "searching";

/// Event text when the control stage finds a contact (followed by the evidence).
pub const CONTACT_EVENT: &str = "contact";

/// Contacts on the way to one waypoint before it is given up for the next.
const MAX_CONTACTS_PER_WAYPOINT: u32 = 3;

/// The run-level limits the control stage enforces.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RunLimits {
    /// Abort when no tag was seen within this time; 0 waits forever, s.
    pub first_fix_timeout: f64,
    /// Abort when the follower has been stopped this long, s.
    pub stopped_abort: f64,
    /// After the plan is complete, hold still this long before ending, s.
    pub settle: f64,
    /// End with `Timeout` at this time, s.
    pub timeout: f64,
    /// End as if interrupted at this time (`roomba sim --stop-after`), s.
    pub stop_after: Option<f64>,
}

impl RunLimits {
    /// From `[pipeline]`, for `plan` (the time limit follows from its expected
    /// duration unless `[pipeline] timeout` is set).
    pub fn from_config(cfg: &Config, plan: &[Waypoint]) -> Self {
        let p = &cfg.pipeline;
        let expected = expected_duration(&cfg.control, plan);
        Self {
            first_fix_timeout: p.first_fix_timeout,
            stopped_abort: p.stopped_abort,
            settle: p.settle,
            timeout: p.time_limit(expected),
            stop_after: None,
        }
    }
}

/// The start of the outcome of a run ended by `--stop-after` (an interruption).
pub const STOPPED_AFTER: &str = "interrupted (--stop-after";

/// One control step's result.
#[derive(Debug, Clone, PartialEq)]
pub struct ControlStep {
    /// The wheel command and the twist the motor model expects from it.
    pub cmd: MotorCommand,
    /// The follower's state.
    pub status: FollowStatus,
    /// Waypoints reached so far.
    pub reached: usize,
    /// Waypoints in the plan.
    pub total: usize,
    /// Path length left, m.
    pub remaining: f64,
    /// Estimated time left, s.
    pub eta: f64,
    /// Things a person should read, in order.
    pub events: Vec<String>,
    /// Set when the run is over.
    pub end: Option<RunOutcome>,
}

/// The follower with the run's rules: hold still until localized (a tag fused and the
/// position sigma at or below `[control] localize_sigma`), search-turn when lost, end
/// when done (after settling), stopped too long, or out of time.
pub struct ControlStage {
    /// The waypoint follower.
    follower: Follower,
    /// Keeps an uncertain robot off the walls.
    guard: WallGuard,
    /// Twist to PWM through the motor calibration.
    motor: MotorModel,
    /// The run's limits.
    limits: RunLimits,
    /// Waypoints reached so far.
    reached: usize,
    /// Waypoints in the plan and the touch-ups so far.
    total: usize,
    /// Waypoints before the current follower's (the plan's, when touching up).
    base: usize,
    /// Since when the follower has been stopped (for the abort rule).
    stopped_since: Option<Time>,
    /// When the plan was completed.
    done_at: Option<Time>,
    /// Last progress, for steps where the follower does not run.
    remaining: f64,
    /// Last time-left estimate, s.
    eta: f64,
    /// The floor the estimate says the footprint has swept, for the touch-up.
    swept: Option<Swept>,
    /// What the touch-up (and a resumed run's follower) plans and drives with.
    setup: FollowSetup,
    /// The tuned gains, for the touch-up's follower.
    gains: Option<PidCalib>,
    /// The start's bound on the position sigma, m (`[control] localize_sigma`).
    localize_sigma: f64,
    /// Latched once the robot has been localized well enough to start.
    localized: bool,
    /// When the first control step ran (the start of the wait for a fix).
    first_step: Option<Time>,
    /// `[control] search_turn_after`, s (0: never).
    search_turn_after: f64,
    /// The start's search turn has been announced.
    searching: bool,
    /// Commanded against estimated travel: the evidence of a contact.
    contact: ContactWatch,
    /// The back-off under way: when it began and the direction backed away from.
    backoff: Option<(Time, Vector2<f64>)>,
    /// Contacts on the way to the current waypoint: (follower index, count).
    contacts: (usize, u32),
    /// After a back-off, the way round what was hit to the waypoint being driven to.
    detour: Option<Follower>,
    /// When the distance left last shrank by [`STUCK_PROGRESS`], and to what.
    progressed: Option<(Time, f64)>,
    /// Where the map says the camera sees tags from, for a look.
    views: Option<ViewPredictor>,
    /// Looks for a tag when the guard lacks room.
    look: Looker,
}

/// The parts of the config the stage plans and builds followers with after its start.
struct FollowSetup {
    /// The room (the touch-up's planner).
    world: World,
    /// The robot body.
    robot: Robot,
    /// `[planner]`: the touch-up's keys and clearances.
    planner: PlannerParams,
    /// `[control]`: the followers' limits.
    control: ControlParams,
    /// `[pipeline]`: the time limit of a touch-up.
    pipeline: PipelineParams,
}

/// The estimated sweep and the touch-up rounds.
struct Swept {
    /// Cells under the estimated footprint so far.
    map: CoverageMap,
    /// The reachable cells the plan meant to sweep: within reach of its footprint.
    intended: Vec<bool>,
    /// The last estimated pose added.
    last: Option<Pose2>,
    /// Touch-up rounds started.
    rounds: u32,
}

/// The reachable floor the plan is about: the footprint swept along `plan` followed
/// exactly, with every gap narrower than twice `reach` closed (a morphological
/// closing, walls and obstacles counting as closed). A coverage plan's gaps between
/// rows are inside it; the floor around a plan for one corner is not.
fn intended_floor(map: &CoverageMap, plan: &[Waypoint], reach: f64) -> Vec<bool> {
    let mut planned = map.clone();
    planned.add_trajectory(&poses_from_waypoints(plan));
    let r2 = (reach / map.cell).powi(2) + 1e-9;
    let swept: Vec<bool> = planned.visits.iter().map(|&v| v > 0).collect();
    let near = squared_edt(map.nx, map.ny, &swept);
    // Dilated by `reach`, with the floor no one can sweep taken as swept.
    let open: Vec<bool> = (0..swept.len())
        .map(|k| near[k] > r2 && map.class[k] == CellClass::Reachable)
        .collect();
    // Eroded back: farther than `reach` from anything left open.
    let far = squared_edt(map.nx, map.ny, &open);
    (0..swept.len())
        .map(|k| map.class[k] == CellClass::Reachable && (swept[k] || far[k] > r2))
        .collect()
}

impl ControlStage {
    /// A follower that commands and gets nowhere (held by the wall guard in a gap the
    /// estimate says is too narrow, or against what it cannot see) would hold the run
    /// until its time limit: after [`STUCK_AFTER`] without the distance left shrinking,
    /// the waypoint is given up (the touch-up comes back for the floor it leaves).
    fn watch_progress(&mut self, t: Time, status: &FollowStatus, events: &mut Vec<String>) {
        let holding = matches!(
            status,
            FollowStatus::Done | FollowStatus::Stopped(StopReason::Uncertain { .. })
        );
        match self.progressed {
            // Shorter, or a new path (the touch-up's) that starts longer.
            Some((_, best)) if (self.remaining - best).abs() > STUCK_PROGRESS => {
                self.progressed = Some((t, self.remaining));
            }
            Some((since, _)) if !holding && t - since > STUCK_AFTER => {
                let index = self.base + self.follower.index();
                if self.follower.skip() {
                    events.push(format!(
                        "{STUCK_EVENT}: no progress for {STUCK_AFTER:.0} s; waypoint {index} skipped"
                    ));
                }
                self.progressed = Some((t, self.remaining));
            }
            Some(_) if holding => self.progressed = Some((t, self.remaining)),
            Some(_) => {}
            None => self.progressed = Some((t, self.remaining)),
        }
    }

    /// The stage for `plan`, with the calibration's tuned gains when it has them and
    /// `camera` (the calibrated one) to predict which tags a look would see (without
    /// one, the robot never looks).
    pub fn new(
        cfg: &Config,
        calib: &MotorCalib,
        camera: Option<&CameraModel>,
        plan: &[Waypoint],
        limits: RunLimits,
    ) -> Result<Self, PipelineError> {
        let mut follower = Follower::new(&cfg.control, plan)?;
        if let Some(pid) = calib.pid {
            follower.set_gains(pid.position, pid.heading);
        }
        let swept = cfg.planner.touch_up.then(|| {
            let map = CoverageMap::new(
                &cfg.world,
                &cfg.robot,
                cfg.robot.radius + cfg.planner.margin,
                cfg.coverage.cell,
                plan.first().map(|w| w.pos()),
            );
            let intended = intended_floor(&map, plan, cfg.planner.touch_up_reach);
            Swept {
                map,
                intended,
                last: None,
                rounds: 0,
            }
        });
        Ok(Self {
            follower,
            guard: WallGuard::new(
                &cfg.world,
                cfg.robot.radius,
                cfg.control.wall_sigmas,
                cfg.control.turn_wall_sigmas,
                cfg.planner.margin,
            )
            .unsure(cfg.control.unsure_wall_sigmas, cfg.control.unsure_sigma),
            motor: MotorModel::new(&cfg.drive, calib),
            limits,
            reached: 0,
            total: plan.len(),
            base: 0,
            stopped_since: None,
            done_at: None,
            remaining: f64::NAN,
            eta: f64::NAN,
            swept,
            setup: FollowSetup {
                world: cfg.world.clone(),
                robot: cfg.robot.clone(),
                planner: cfg.planner.clone(),
                control: cfg.control.clone(),
                pipeline: cfg.pipeline.clone(),
            },
            gains: calib.pid,
            // Above the follower's own bound it would start only to stop at once.
            localize_sigma: cfg
                .control
                .localize_sigma
                .min(cfg.control.max_position_sigma),
            localized: false,
            first_step: None,
            search_turn_after: cfg.control.search_turn_after,
            searching: false,
            contact: ContactWatch::default(),
            backoff: None,
            contacts: (0, 0),
            detour: None,
            progressed: None,
            views: camera.map(|c| {
                ViewPredictor::new(
                    c,
                    &cfg.world,
                    cfg.vision.max_distance,
                    cfg.vision.max_view_angle,
                )
            }),
            look: Looker::new(LookParams {
                short: cfg.control.look_short,
                hold: cfg.control.look_hold,
                every: cfg.control.look_every,
                yaw_rate: LOOK_YAW_RATE.min(cfg.control.max_yaw_rate),
                kp: cfg.control.heading.kp,
            }),
        })
    }

    /// The follower's (or the detour's) step on the guarded estimate `g`.
    fn follow(&mut self, t: Time, g: &Guarded, events: &mut Vec<String>) -> FollowerOutput {
        if let Some(d) = &mut self.detour {
            let out = d.process(t, &g.steer);
            if out.status == FollowStatus::Done {
                self.detour = None;
            } else {
                // The detour ends at the plan's waypoint: the plan goes on from there.
                self.progressed = None;
                return FollowerOutput {
                    status: match out.status {
                        FollowStatus::Settling => FollowStatus::Following,
                        s => s,
                    },
                    reached: None,
                    ..out
                };
            }
        }
        let out = self.follower.process(t, &g.steer);
        if let Some(k) = out.reached {
            self.reached = self.reached.max(self.base + k + 1);
        }
        self.remaining = out.progress.distance_remaining;
        self.eta = out.progress.eta;
        self.watch_progress(t, &out.status, events);
        out
    }

    /// The look for a tag, when one is under way or due: its twist (the follower and
    /// any detour paused), or `None` to follow. Due where the guard lacks more room
    /// (`short`: here, or [`LOOK_AHEAD`] on at today's sigma) than `[control]
    /// look_short` (about a turn in place of the plan too, with the
    /// turn's sigmas: a blind turn by a wall is where an unsure robot touches it),
    /// towards the tag the map says is cheapest to see from here.
    fn look_step(
        &mut self,
        t: Time,
        estimate: &PoseEstimate,
        short: f64,
        camera_ok: bool,
        events: &mut Vec<String>,
    ) -> Option<Twist> {
        if !self.look.active() {
            // A stalled camera sees no tag, wherever it is turned.
            if !self.look.due(estimate.pose.translation(), short) || !camera_ok {
                return None;
            }
            // Where the robot does not keep the guard's sigmas as it stands, a turn
            // sweeps its circle's edge by the wall: only a short one.
            let max_turn = if self.guard.fits(estimate, self.guard.sigmas()) {
                std::f64::consts::PI
            } else {
                TIGHT_LOOK_TURN
            };
            let Some(v) = self
                .views
                .as_ref()
                .and_then(|v| v.best_look(&estimate.pose, max_turn))
            else {
                self.look.skip();
                return None;
            };
            let sigma = estimate.position_sigma();
            self.look.begin(t, estimate.pose.yaw, v.yaw, sigma);
            events.push(format!(
                "{LOOK_EVENT}: the wall guard lacks {:.1} cm of room (here or {LOOK_AHEAD} m on) at position sigma {:.1} cm; \
                 turning {:.0} deg to tag {} at {:.2} m",
                short * 100.0,
                sigma * 100.0,
                crate::geometry::wrap_angle(v.yaw - estimate.pose.yaw).to_degrees(),
                v.tag,
                v.range
            ));
        }
        match self.look.step(t, estimate, short) {
            LookStep::Drive(twist) => {
                self.follower.pause();
                if let Some(d) = &mut self.detour {
                    d.pause();
                }
                // The camera stalled mid-look: hold still (the look's own time limits
                // run).
                Some(if camera_ok { twist } else { Twist::default() })
            }
            LookStep::Done(text) => {
                events.push(text);
                self.progressed = None;
                None
            }
        }
    }

    /// Continue a run resumed `from` (see [`Resumed`]): drive from the plan's first
    /// waypoint not yet reached (the rows before it are not driven again), with the
    /// floor the runs before estimated they swept counted as swept for the touch-up.
    /// `plan` is the whole plan the stage was built for.
    pub fn resume(&mut self, from: &Resumed, plan: &[Waypoint]) -> Result<(), PipelineError> {
        let next = from.next_waypoint.min(plan.len().saturating_sub(1));
        let mut follower = Follower::new(&self.setup.control, &plan[next..])?;
        if let Some(pid) = self.gains {
            follower.set_gains(pid.position, pid.heading);
        }
        self.follower = follower;
        self.base = next;
        self.reached = from.next_waypoint.min(plan.len());
        if let Some(s) = &mut self.swept {
            s.map
                .add_cells(&from.swept_estimate)
                .map_err(|e| PipelineError::Stage(format!("resume: {e}")))?;
        }
        Ok(())
    }

    /// The detour from the estimate to the waypoint being driven to, through the
    /// planner's safe set, when the straight way is not safe (a contact pushed the
    /// robot off its path, or the waypoint lies round what it hit). Returns its event.
    fn plan_detour(&mut self, estimate: &PoseEstimate) -> Option<String> {
        let target = self.follower.target()?;
        let s = &self.setup;
        let pts = link(
            &s.world,
            &s.robot,
            &s.planner,
            estimate.pose.translation(),
            target.pos(),
        )
        .ok()?;
        if pts.len() <= 2 {
            return None;
        }
        let mut wps: Vec<Waypoint> = pts[1..]
            .iter()
            .map(|p| Waypoint {
                x: p.x,
                y: p.y,
                theta: None,
            })
            .collect();
        if let Some(last) = wps.last_mut() {
            *last = target;
        }
        let mut f = Follower::new(&s.control, &wps).ok()?;
        if let Some(pid) = self.gains {
            f.set_gains(pid.position, pid.heading);
        }
        let length: f64 = pts.windows(2).map(|w| (w[1] - w[0]).norm()).sum();
        self.detour = Some(f);
        Some(format!(
            "detour: {} points, {length:.2} m round to waypoint {}",
            wps.len(),
            self.base + self.follower.index()
        ))
    }

    /// Mark the floor under the estimated footprint (densified from the last pose).
    fn sweep(&mut self, estimate: &PoseEstimate) {
        if let Some(s) = &mut self.swept {
            let p = estimate.pose;
            match s.last {
                Some(a) => s.map.add_trajectory(&[a, p]),
                None => s.map.add_pose(&p),
            }
            s.last = Some(p);
        }
    }

    /// At the end of the plan (or of a touch-up), plan the next touch-up round over
    /// the reachable floor the estimate says was missed. Returns its event text, or
    /// `None` when there is nothing (more) to do and the run may end.
    fn next_touch_up(&mut self, estimate: &PoseEstimate) -> Option<(String, bool)> {
        let s = self.swept.as_mut()?;
        let p = &self.setup.planner;
        if s.rounds >= p.touch_up_rounds {
            return None;
        }
        s.rounds += 1;
        let missed: Vec<_> = (0..s.map.class.len())
            .filter(|&k| s.intended[k] && s.map.visits[k] == 0)
            .map(|k| s.map.centre(k))
            .collect();
        let round = s.rounds;
        let plan = match touch_up(
            &self.setup.world,
            &self.setup.robot,
            p,
            &missed,
            estimate.pose.translation(),
            p.touch_up_min_area,
        ) {
            Ok(plan) => plan,
            Err(e) => return Some((format!("{TOUCH_UP_EVENT} {round}: not planned: {e}"), false)),
        };
        if plan.waypoints.is_empty() {
            return Some((
                format!(
                    "{TOUCH_UP_EVENT} {round}: nothing missed (no patch of {} m² or more)",
                    p.touch_up_min_area
                ),
                false,
            ));
        }
        let Ok(mut follower) = Follower::new(&self.setup.control, &plan.waypoints) else {
            return None;
        };
        if let Some(pid) = self.gains {
            follower.set_gains(pid.position, pid.heading);
        }
        if self.setup.pipeline.timeout <= 0.0 {
            // The limit follows the plan: the touch-up gets its own share.
            self.limits.timeout += self.setup.pipeline.time_limit(follower.expected_duration());
        }
        self.follower = follower;
        self.base = self.total;
        self.reached = self.total;
        self.total += plan.waypoints.len();
        Some((
            format!(
                "{TOUCH_UP_EVENT} {round}: {}{TOUCH_UP_STARTED}{:.4} m² missed, {:.2} m to drive",
                plan.patches, plan.area_m2, plan.path_length_m
            ),
            true,
        ))
    }

    /// One control period at `t` with the estimate at `t`; `fixed` once a tag has been
    /// fused; `camera_ok` unless the camera has stalled (then an uncertain robot holds
    /// still: turning to look for tags only helps when frames arrive).
    pub fn step(
        &mut self,
        t: Time,
        estimate: &PoseEstimate,
        fixed: bool,
        camera_ok: bool,
    ) -> ControlStep {
        let mut events = Vec::new();
        let mut end = None;
        let first_step = *self.first_step.get_or_insert(t);
        // The start pose is only a weak prior: the wheels stay at zero until the tags
        // have placed the robot in the room, however long the first fix takes.
        let sigma = estimate.position_sigma();
        if !self.localized && fixed && sigma <= self.localize_sigma {
            self.localized = true;
            events.push(format!(
                "localized: position sigma {:.1} cm (bound {:.1} cm)",
                sigma * 100.0,
                self.localize_sigma * 100.0
            ));
        }
        let (twist, status) = if self.done_at.is_some() {
            (Twist::default(), FollowStatus::Done)
        } else if !self.localized {
            if self.limits.first_fix_timeout > 0.0 && t > self.limits.first_fix_timeout {
                let why = if fixed {
                    format!(
                        "position sigma {sigma:.3} m still above [control] localize_sigma {} m",
                        self.localize_sigma
                    )
                } else {
                    "no tag seen".to_string()
                };
                end = Some(RunOutcome::Aborted(format!(
                    "no localization fix within {} s: {why}",
                    self.limits.first_fix_timeout
                )));
            }
            // No fix yet (no tag in view, or only far ones): turn in place to find
            // nearer tags. Only a turn: the footprint stays inside the robot's circle,
            // which the plan's start clears, and the robot translates only once
            // localized.
            let search = self.search_turn_after > 0.0
                && t - first_step >= self.search_turn_after
                && camera_ok
                && end.is_none();
            if search && !self.searching {
                self.searching = true;
                events.push(format!(
                    "{SEARCH_EVENT}: not localized after {} s (position sigma {:.1} cm), turning in place to find tags",
                    self.search_turn_after,
                    sigma * 100.0
                ));
            }
            let twist = if search {
                Twist::new(0.0, 0.0, RECOVERY_YAW_RATE)
            } else {
                Twist::default()
            };
            (twist, FollowStatus::Settling)
        } else if let Some((since, heading)) = self.backoff {
            // Backing off a contact, then still for the tags to settle the estimate.
            let dt = t - since;
            if dt >= BACKOFF_TIME + BACKOFF_HOLD {
                self.backoff = None;
                self.contact.clear();
                if let Some(e) = self.plan_detour(estimate) {
                    events.push(e);
                }
            }
            let twist = if dt < BACKOFF_TIME {
                backoff_twist(&estimate.pose, &heading)
            } else {
                Twist::default()
            };
            (twist, FollowStatus::Stopped(StopReason::Contact))
        } else {
            self.sweep(estimate);
            // A turn in place sweeps the whole circle: from a radius before it, the
            // guard keeps its turn slack.
            let here = estimate.pose.translation();
            let reach = self.guard.radius();
            let turning = match &self.detour {
                Some(d) => d.turning_near(here, reach),
                None => self.follower.turning_near(here, reach),
            };
            let g = self.guard.steer_by(estimate, turning);
            // What the guard will lack a little further on at today's sigma: a look
            // comes before a squeeze, where a turn may still be made, not in it.
            // Worked out only where it can matter: a look under way, or one that may
            // begin (the camera running, far enough from the last).
            let wanted = self.look.active() || (camera_ok && self.look.may_look(here));
            let ahead = wanted
                .then(|| match &self.detour {
                    Some(d) => d.point_ahead(here, LOOK_AHEAD),
                    None => self.follower.point_ahead(here, LOOK_AHEAD),
                })
                .flatten()
                .map_or(0.0, |q| {
                    let mut there = *estimate;
                    there.pose.x = q.x;
                    there.pose.y = q.y;
                    self.guard.steer_by(&there, false).short
                });
            let out = match self.look_step(t, estimate, g.short.max(ahead), camera_ok, &mut events)
            {
                Some(twist) => FollowerOutput {
                    twist,
                    status: FollowStatus::Stopped(StopReason::Looking),
                    progress: self.follower.progress_at(estimate),
                    reached: None,
                },
                None => self.follow(t, &g, &mut events),
            };
            // Lost: turn in place (always safe: the footprint stays inside the robot's
            // circle) until the camera finds a tag and the follower resumes.
            let twist = match out.status {
                FollowStatus::Stopped(StopReason::Uncertain { .. }) if camera_ok => {
                    Twist::new(0.0, 0.0, RECOVERY_YAW_RATE)
                }
                _ => out.twist,
            };
            match self.contact.step(t, &estimate.pose, &twist) {
                Some(c) => {
                    let index = self.follower.index();
                    let n = if self.contacts.0 == index {
                        self.contacts.1 + 1
                    } else {
                        1
                    };
                    self.contacts = (index, n);
                    events.push(format!(
                        "{CONTACT_EVENT}: {:.2} m commanded in {CONTACT_WINDOW} s, the estimate \
                         moved {:.2} m; backing off {:.0} cm",
                        c.commanded,
                        c.moved,
                        100.0 * BACKOFF_SPEED * BACKOFF_TIME
                    ));
                    if n >= MAX_CONTACTS_PER_WAYPOINT && self.follower.skip() {
                        events.push(format!(
                            "waypoint {} skipped after {n} contacts on the way to it",
                            self.base + index
                        ));
                        self.contacts = (self.follower.index(), 0);
                    }
                    self.backoff = Some((t, c.heading));
                    // The contact handling is progress of its own kind.
                    self.progressed = None;
                    (Twist::default(), FollowStatus::Stopped(StopReason::Contact))
                }
                None => (twist, out.status),
            }
        };
        let cmd = self.motor.command(&twist);
        match status {
            FollowStatus::Done if self.done_at.is_none() => {
                if self.swept.as_ref().is_none_or(|s| s.rounds == 0) {
                    events.push("plan complete".to_string());
                }
                match self.next_touch_up(estimate) {
                    Some((text, started)) => {
                        events.push(text);
                        if !started {
                            self.done_at = Some(t);
                        }
                    }
                    None => self.done_at = Some(t),
                }
            }
            FollowStatus::Stopped(reason) => {
                let since = match self.stopped_since {
                    Some(s) => s,
                    None => {
                        events.push(format!("follower stopped: {reason}"));
                        self.stopped_since = Some(t);
                        t
                    }
                };
                if t - since > self.limits.stopped_abort && end.is_none() {
                    end = Some(RunOutcome::Aborted(format!(
                        "follower stopped for {:.0} s: {reason}",
                        t - since
                    )));
                }
            }
            _ => {
                if self.stopped_since.take().is_some() {
                    events.push("follower resumed".to_string());
                }
            }
        }
        if end.is_none() {
            if let Some(d) = self.done_at {
                if t - d >= self.limits.settle {
                    end = Some(RunOutcome::Done);
                }
            }
        }
        if end.is_none() && t >= self.limits.timeout {
            end = Some(RunOutcome::Timeout);
        }
        if let Some(s) = self.limits.stop_after.filter(|s| end.is_none() && t >= *s) {
            end = Some(RunOutcome::Aborted(format!("{STOPPED_AFTER} {s} s)")));
        }
        ControlStep {
            cmd,
            status,
            reached: self.reached,
            total: self.total,
            remaining: self.remaining,
            eta: self.eta,
            events,
            end,
        }
    }

    /// Waypoints reached so far.
    pub fn reached(&self) -> usize {
        self.reached
    }

    /// Waypoints of the plan and of the touch-ups planned so far.
    pub fn total(&self) -> usize {
        self.total
    }

    /// True once the robot has been localized well enough to start moving.
    pub fn localized(&self) -> bool {
        self.localized
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Matrix3;
    use std::path::Path;

    fn cfg() -> Config {
        Config::parse(
            "[world]\nwidth = 2.0\nheight = 2.0\n[pipeline]\nfirst_fix_timeout = 5.0\nsettle = 0.5\n[planner]\ntouch_up = false\n",
            Path::new("t.toml"),
        )
        .unwrap()
    }

    fn plan() -> Vec<Waypoint> {
        vec![
            Waypoint {
                x: 1.0,
                y: 1.0,
                theta: Some(0.0),
            },
            Waypoint {
                x: 1.2,
                y: 1.0,
                theta: Some(0.0),
            },
        ]
    }

    fn camera() -> CameraModel {
        CameraModel::load(Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/calib/camera.toml"
        )))
        .unwrap()
    }

    fn stage(c: &Config) -> ControlStage {
        ControlStage::new(
            c,
            &MotorCalib::default(),
            Some(&camera()),
            &plan(),
            RunLimits::from_config(c, &plan()),
        )
        .unwrap()
    }

    fn est(x: f64) -> PoseEstimate {
        PoseEstimate {
            pose: Pose2::new(x, 1.0, 0.0),
            cov: Matrix3::identity() * 1e-6,
        }
    }

    #[test]
    fn camera_watch_flags_three_missing_periods_and_the_return() {
        let mut w = CameraWatch::new(0.1);
        assert_eq!(w.check(5.0), None, "no frame yet: nothing to judge");
        w.frame(1.0);
        assert_eq!(w.check(1.29), None);
        assert!(w.check(1.31).unwrap().starts_with(CAMERA_STALLED));
        assert!(!w.ok());
        assert_eq!(w.check(1.5), None, "reported once");
        w.frame(1.6);
        assert_eq!(w.check(1.6).as_deref(), Some(CAMERA_RESUMED));
        assert!(w.ok());
    }

    #[test]
    fn stall_limit_follows_the_delivered_rate_with_the_configured_floor() {
        // Configured 30 fps, delivering 7.5 fps (auto-exposure): slow, not stalled.
        let mut w = CameraWatch::new(1.0 / 30.0);
        let slow = 1.0 / 7.5;
        let mut t = 0.0;
        for k in 0..40 {
            t += slow;
            w.frame(t);
            // From the second frame on, the rate is measured.
            if k >= 1 {
                assert_eq!(
                    w.check(t + 0.99 * slow),
                    None,
                    "flagged between frames at {t}"
                );
            }
        }
        assert!((w.measured_period().unwrap() - slow).abs() < 1e-6);
        assert!((w.limit() - 3.0 * slow).abs() < 1e-6);
        // A real gap is still a stall.
        assert!(w.check(t + 3.5 * slow).unwrap().starts_with(CAMERA_STALLED));
        // A gap longer than a second is not taken as the rate.
        w.frame(t + 5.0);
        assert!((w.measured_period().unwrap() - slow).abs() < 1e-6);
        // Faster than configured: the configured period is the floor.
        let mut w = CameraWatch::new(0.1);
        for k in 1..=20 {
            w.frames(k as f64 * 0.05, 2 * k);
        }
        assert!((w.measured_period().unwrap() - 0.025).abs() < 1e-9);
        assert!((w.limit() - 0.3).abs() < 1e-9);
    }

    #[test]
    fn holds_still_until_fixed_then_aborts_at_the_first_fix_timeout() {
        let c = cfg();
        let mut s = stage(&c);
        let step = s.step(1.0, &est(1.0), false, true);
        assert_eq!(step.cmd.pwm, crate::msg::WheelPwm::STOP);
        assert_eq!(step.end, None);
        let step = s.step(5.5, &est(1.0), false, true);
        assert!(
            matches!(step.end, Some(RunOutcome::Aborted(ref r)) if r.contains("no localization fix"))
        );
    }

    #[test]
    fn not_localized_it_turns_in_place_to_find_tags_then_still_aborts_in_time() {
        let mut c = cfg();
        c.control.search_turn_after = 1.0;
        let mut s = stage(&c);
        // A far tag fused, the sigma above the bound: still, then a turn in place.
        let far = est_sigma(0.08);
        let step = s.step(0.0, &far, true, true);
        assert_eq!(step.cmd.pwm, crate::msg::WheelPwm::STOP);
        let step = s.step(0.95, &far, true, true);
        assert_eq!(step.cmd.pwm, crate::msg::WheelPwm::STOP);
        let step = s.step(1.0, &far, true, true);
        let e = step.cmd.expected;
        assert!(e.wz > 0.0 && e.vx == 0.0 && e.vy == 0.0, "{e:?}");
        assert_ne!(step.cmd.pwm, crate::msg::WheelPwm::STOP);
        assert!(
            step.events.iter().any(|e| e.starts_with(SEARCH_EVENT)),
            "{:?}",
            step.events
        );
        assert_eq!(step.status, FollowStatus::Settling);
        // No frames (a stalled camera): turning finds nothing, so it holds still.
        let step = s.step(1.5, &far, true, false);
        assert_eq!(step.cmd.pwm, crate::msg::WheelPwm::STOP);
        // The first-fix timeout still ends the run, the wheels stopped.
        let step = s.step(5.5, &far, true, true);
        assert!(
            matches!(step.end, Some(RunOutcome::Aborted(_))),
            "{:?}",
            step.end
        );
        assert_eq!(step.cmd.pwm, crate::msg::WheelPwm::STOP);
        // Turned off: still throughout.
        c.control.search_turn_after = 0.0;
        let mut s = stage(&c);
        for k in 0..50 {
            let step = s.step(0.1 * f64::from(k), &far, true, true);
            assert_eq!(step.cmd.pwm, crate::msg::WheelPwm::STOP);
        }
    }

    fn est_sigma(sigma: f64) -> PoseEstimate {
        PoseEstimate {
            pose: Pose2::new(1.0, 1.0, 0.0),
            cov: Matrix3::from_diagonal(&nalgebra::Vector3::new(sigma * sigma, 1e-6, 1e-4)),
        }
    }

    #[test]
    fn holds_the_wheels_at_zero_until_the_position_sigma_is_under_the_bound() {
        let c = cfg();
        let bound = c.control.localize_sigma;
        let mut s = stage(&c);
        // A tag fused, but the estimate is not sure enough yet: still, no end.
        for k in 0..20 {
            let step = s.step(0.1 * f64::from(k), &est_sigma(2.0 * bound), true, true);
            assert_eq!(step.cmd.pwm, crate::msg::WheelPwm::STOP);
            assert_eq!(step.status, FollowStatus::Settling);
            assert_eq!(step.end, None);
        }
        assert!(!s.localized());
        // Under the bound: latched, and the follower drives.
        let step = s.step(2.1, &est_sigma(0.9 * bound), true, true);
        assert!(s.localized());
        assert!(
            step.events.iter().any(|e| e.starts_with("localized")),
            "{:?}",
            step.events
        );
        assert_eq!(step.status, FollowStatus::Following);
        // Later growth of the sigma is the follower's business, not a new start.
        let step = s.step(2.2, &est_sigma(2.0 * bound), true, true);
        assert!(s.localized());
        assert!(step.events.iter().all(|e| !e.starts_with("localized")));
        // Never under the bound: the run ends at the first-fix timeout, saying why.
        let mut s = stage(&c);
        let step = s.step(5.5, &est_sigma(2.0 * bound), true, true);
        assert_eq!(step.cmd.pwm, crate::msg::WheelPwm::STOP);
        match step.end {
            Some(RunOutcome::Aborted(r)) => {
                assert!(r.contains("localize_sigma") && r.contains("0.100"), "{r}")
            }
            e => panic!("{e:?}"),
        }
        // The sigma alone is not enough: without a tag fused the robot never starts.
        let mut s = stage(&c);
        let step = s.step(1.0, &est_sigma(0.001), false, true);
        assert_eq!(step.status, FollowStatus::Settling);
        assert!(!s.localized());
    }

    #[test]
    fn an_unsure_robot_by_a_wall_turns_to_a_tag_holds_for_a_fix_and_drives_on() {
        // Along the bottom wall at the plan's 5 cm margin, a tag on the right wall.
        let c = Config::parse(
            "[world]\nwidth = 2.0\nheight = 2.0\n[[world.tags]]\nid = 3\npose = [2.0, 1.0, 3.14159]\n\
             [pipeline]\nfirst_fix_timeout = 5.0\n[planner]\ntouch_up = false\n",
            Path::new("t.toml"),
        )
        .unwrap();
        let plan = [(0.6, 0.175), (1.6, 0.175)].map(|(x, y)| Waypoint {
            x,
            y,
            theta: Some(0.0),
        });
        let limits = RunLimits::from_config(&c, &plan);
        let mut s =
            ControlStage::new(&c, &MotorCalib::default(), Some(&camera()), &plan, limits).unwrap();
        let at = |yaw: f64, sigma: f64| PoseEstimate {
            pose: Pose2::new(0.6, 0.175, yaw),
            cov: Matrix3::from_diagonal(&Vector3::new(sigma * sigma, sigma * sigma, 1e-4)),
        };
        // Sure: it follows, no look.
        let step = s.step(0.0, &at(0.0, 0.005), true, true);
        assert_eq!(step.status, FollowStatus::Following, "{:?}", step.events);
        // 4 cm unsure, 3.5 sigmas of it where 5 cm of slack and a 5 cm shift make 10:
        // it looks, turning in place towards the tag (up and to the right).
        let step = s.step(0.05, &at(0.0, 0.04), true, true);
        let look = step.events.iter().find(|e| e.starts_with(LOOK_EVENT));
        assert!(
            look.is_some_and(|e| e.contains("tag 3")),
            "{:?}",
            step.events
        );
        assert_eq!(step.status, FollowStatus::Stopped(StopReason::Looking));
        let tw = step.cmd.expected;
        assert!(
            tw.vx.abs() < 1e-9 && tw.vy.abs() < 1e-9 && tw.wz > 0.0,
            "{tw:?}"
        );
        // The camera stalls mid-turn: it holds still, still looking.
        let step = s.step(0.07, &at(0.0, 0.04), true, false);
        assert_eq!(step.cmd.pwm, crate::msg::WheelPwm::STOP);
        assert_eq!(step.status, FollowStatus::Stopped(StopReason::Looking));
        // Turned (the tag centred about 30 deg up): holds still while unsure.
        let yaw = ViewPredictor::new(&camera(), &c.world, 4.0, 1.3)
            .best_look(&at(0.0, 0.04).pose, TIGHT_LOOK_TURN)
            .unwrap()
            .yaw;
        assert!(yaw > 0.3 && yaw < 0.8, "{yaw}");
        for k in 0..10 {
            let step = s.step(0.1 + 0.1 * f64::from(k), &at(yaw, 0.04), true, true);
            assert_eq!(step.cmd.pwm, crate::msg::WheelPwm::STOP, "{k}");
            assert_eq!(step.status, FollowStatus::Stopped(StopReason::Looking));
        }
        // The fix: it turns back in place, then the look ends and the follower drives on.
        let step = s.step(1.2, &at(yaw, 0.005), true, true);
        assert_eq!(step.status, FollowStatus::Stopped(StopReason::Looking));
        let tw = step.cmd.expected;
        assert!(
            tw.vx.abs() < 1e-9 && tw.vy.abs() < 1e-9 && tw.wz < 0.0,
            "{tw:?}"
        );
        let step = s.step(1.25, &at(0.0, 0.005), true, true);
        let done = |e: &String| e.contains("done") && e.contains("4.0 cm -> 0.5 cm");
        assert!(step.events.iter().any(done), "{:?}", step.events);
        assert_ne!(step.status, FollowStatus::Stopped(StopReason::Looking));
        let mut moved = false;
        for k in 0..10 {
            let step = s.step(1.3 + 0.05 * f64::from(k), &at(0.0, 0.005), true, true);
            moved |= step.cmd.expected.vx.abs() > 1e-3;
        }
        assert!(moved);
        // With the camera stalled, no look begins.
        let mut stalled =
            ControlStage::new(&c, &MotorCalib::default(), Some(&camera()), &plan, limits).unwrap();
        stalled.step(0.0, &at(0.0, 0.005), true, true);
        let step = stalled.step(0.05, &at(0.0, 0.04), true, false);
        assert!(step.events.iter().all(|e| !e.starts_with(LOOK_EVENT)));
        // Without a camera to predict views with, it never looks.
        let mut blind = ControlStage::new(&c, &MotorCalib::default(), None, &plan, limits).unwrap();
        blind.step(0.0, &at(0.0, 0.005), true, true);
        let step = blind.step(0.05, &at(0.0, 0.04), true, true);
        assert!(step.events.iter().all(|e| !e.starts_with(LOOK_EVENT)));
    }

    #[test]
    fn stop_after_ends_the_run_as_interrupted() {
        let c = cfg();
        let mut s = ControlStage::new(
            &c,
            &MotorCalib::default(),
            None,
            &plan(),
            RunLimits {
                stop_after: Some(0.5),
                ..RunLimits::from_config(&c, &plan())
            },
        )
        .unwrap();
        assert_eq!(s.step(0.45, &est(1.0), true, true).end, None);
        match s.step(0.5, &est(1.0), true, true).end {
            Some(RunOutcome::Aborted(r)) => assert!(r.starts_with(STOPPED_AFTER), "{r}"),
            e => panic!("{e:?}"),
        }
    }

    #[test]
    fn a_follower_that_gets_nowhere_gives_the_waypoint_up_after_the_stuck_time() {
        let c = cfg();
        let stuck = |remaining: &dyn Fn(f64) -> f64, status: FollowStatus| {
            let mut s = stage(&c);
            let mut events = Vec::new();
            let mut t = 0.0;
            while t < STUCK_AFTER + 1.0 {
                s.remaining = remaining(t);
                s.watch_progress(t, &status, &mut events);
                t += 0.5;
            }
            (s.follower.index(), events)
        };
        // Held where it is while commanding: given up once, after STUCK_AFTER.
        let (index, events) = stuck(&|_| 1.0, FollowStatus::Following);
        assert_eq!(index, 1, "{events:?}");
        assert_eq!(events.len(), 1, "{events:?}");
        assert!(events[0].starts_with(STUCK_EVENT), "{events:?}");
        // Slow but getting there, or holding for its uncertainty: kept.
        let (index, events) = stuck(&|t| 1.0 - 0.01 * t, FollowStatus::Following);
        assert_eq!((index, events.len()), (0, 0), "{events:?}");
        let uncertain = FollowStatus::Stopped(StopReason::Uncertain {
            sigma: 0.1,
            bound: 0.05,
        });
        let (index, events) = stuck(&|_| 1.0, uncertain);
        assert_eq!((index, events.len()), (0, 0), "{events:?}");
    }

    #[test]
    fn a_robot_that_does_not_move_while_commanded_backs_off_then_gives_up_the_waypoint() {
        let c = cfg();
        let line = vec![
            Waypoint {
                x: 0.5,
                y: 1.0,
                theta: Some(0.0),
            },
            Waypoint {
                x: 1.5,
                y: 1.0,
                theta: Some(0.0),
            },
            Waypoint {
                x: 1.5,
                y: 1.5,
                theta: Some(0.0),
            },
        ];
        let mut s = ControlStage::new(
            &c,
            &MotorCalib::default(),
            None,
            &line,
            RunLimits::from_config(&c, &line),
        )
        .unwrap();
        // The robot reached the first waypoint and is stuck 0.3 m on, the tags holding
        // the estimate there while the follower drives on.
        let mut t = 0.0;
        let mut x = 0.5;
        while s.reached() == 0 {
            t += 0.05;
            s.step(t, &est(x), true, true);
            x = 0.5;
        }
        let mut contacts = Vec::new();
        let mut skipped = None;
        let mut backing = 0;
        while t < 40.0 && skipped.is_none() {
            t += 0.05;
            let step = s.step(t, &est(0.8), true, true);
            if step.status == FollowStatus::Stopped(StopReason::Contact) {
                // Backing off means backwards along the row (-x), then still.
                assert!(step.cmd.expected.vx <= 1e-9, "{:?}", step.cmd.expected);
                backing += 1;
            }
            for e in &step.events {
                if e.starts_with(CONTACT_EVENT) {
                    contacts.push(t);
                } else if e.contains("skipped") {
                    skipped = Some(e.clone());
                }
            }
            assert_eq!(step.end, None, "{:?}", step.end);
        }
        assert_eq!(
            contacts.len(),
            MAX_CONTACTS_PER_WAYPOINT as usize,
            "{contacts:?}"
        );
        // Each needs a whole window of evidence after the back-off before it.
        assert!(contacts[0] >= CONTACT_WINDOW);
        for w in contacts.windows(2) {
            assert!(
                w[1] - w[0] >= BACKOFF_TIME + BACKOFF_HOLD + CONTACT_WINDOW - 0.1,
                "{w:?}"
            );
        }
        // The loop ends at the third contact: two whole back-offs before it.
        assert!(backing as f64 * 0.05 >= 2.0 * (BACKOFF_TIME + BACKOFF_HOLD) - 0.2);
        assert!(skipped
            .unwrap()
            .contains("waypoint 1 skipped after 3 contacts"));
    }

    #[test]
    fn done_ends_after_settling_and_reports_once() {
        let c = cfg();
        let mut s = stage(&c);
        let mut t = 0.0;
        let mut done_events = 0;
        let mut end = None;
        while end.is_none() && t < 10.0 {
            t += 0.05;
            // The robot sits on the waypoint it is driving to.
            let x = if s.reached() == 0 { 1.0 } else { 1.2 };
            let step = s.step(t, &est(x), true, true);
            done_events += step.events.iter().filter(|e| *e == "plan complete").count();
            end = step.end;
        }
        assert_eq!(end, Some(RunOutcome::Done));
        assert_eq!(done_events, 1);
        assert_eq!(s.reached(), 2);
    }
}
