//! Motor calibration and PID tuning (the library behind `roomba calibrate`): a PWM
//! ladder per motion axis measured from a tag in view, a least-squares fit of gain and
//! deadband per axis with its residual, a joint fit of every wheel's own gain and
//! deadband and the rollers' strafe and yaw efficiencies from the same steps (the
//! forward, strafe and rotate patterns together make every wheel observable), PID gains from the identified first-order-plus-delay
//! model (SIMC start, refined by a search on the simulated closed loop), a step test
//! reporting overshoot and settling, and the atomic write of `calib/motors.toml`.
//!
//! The procedure is written against [`Rig`]: "observe the robot's pose from a tag" and
//! "apply this PWM for T seconds, then stop and settle". The simulator (virtual MegaPi
//! plus rendered camera) and the real robot both implement it in the app layer.

use crate::control::plant::ClosedLoop;
use crate::control::{BasePlant, ControlParams, FollowStatus, Follower, MotorParams, PidGains};
use crate::drive::{
    AxisCalib, DriveParams, Mecanum, MotorCalib, MotorModel, PidCalib, WheelCalib, WheelsCalib,
};
use crate::geometry::{wrap_angle, Pose2};
use crate::hw::serial::{Connector, MotorDriver, TickOutcome};
use crate::msg::{TagDetections, Twist, WheelPwm};
use crate::planning::Waypoint;
use crate::time::Time;
use nalgebra::{DMatrix, DVector};
use std::fmt;
use std::path::{Path, PathBuf};

/// Errors of the calibration procedure, with the values involved.
#[derive(Debug, thiserror::Error)]
pub enum CalibError {
    /// No tag in view when a measurement was needed.
    #[error("no AprilTag in view {when}: place the robot facing a tag 0.4-1.0 m away and retry")]
    NoTag {
        /// Which measurement.
        when: String,
    },
    /// The rig failed (serial, camera, simulator).
    #[error("calibration rig failed {when}: {message}")]
    Rig {
        /// Which step.
        when: String,
        /// The rig's message.
        message: String,
    },
    /// Too few ladder steps produced motion to fit a line.
    #[error("{axis}: only {moving} of {total} ladder steps moved the robot; need at least {MIN_MOVING_STEPS} (raise the ladder's PWM)")]
    TooFewMoving {
        /// Axis name.
        axis: &'static str,
        /// Steps that moved.
        moving: usize,
        /// Steps tried.
        total: usize,
    },
    /// The fit is not physical (negative gain, deadband outside the PWM range).
    #[error("{axis}: fit is not physical: gain {gain} rad/s per PWM, deadband {deadband} PWM")]
    BadFit {
        /// Axis name.
        axis: &'static str,
        /// Fitted gain.
        gain: f64,
        /// Fitted deadband.
        deadband: f64,
    },
    /// The robot moved against the commanded direction.
    #[error("{axis}: PWM {pwm} moved the robot the wrong way ({speed:.3} wheel rad/s): check [drive] signs and ports")]
    WrongDirection {
        /// Axis name.
        axis: &'static str,
        /// The PWM.
        pwm: f64,
        /// Measured wheel speed.
        speed: f64,
    },
    /// A bad plan or model parameter.
    #[error("invalid calibration setting {key}: {message}")]
    Invalid {
        /// Setting.
        key: &'static str,
        /// What was expected and found.
        message: String,
    },
    /// Writing the calibration file failed; the old file is untouched.
    #[error("{path}: cannot write calibration ({step}): {source}; the previous file is unchanged")]
    Write {
        /// Target file.
        path: PathBuf,
        /// Which step failed.
        step: &'static str,
        /// Why.
        source: std::io::Error,
    },
    /// Serialization of the file failed.
    #[error("{0}")]
    Drive(#[from] crate::drive::DriveError),
}

/// What the procedure needs from the robot or the simulator.
pub trait Rig {
    /// The robot's pose (`base_link`) in a fixed frame, from the tag in view (e.g.
    /// `rel.inverse()` of a `TagMeasurement`), with the robot at rest; `None` if no tag
    /// is visible. No SLAM is involved.
    fn observe(&mut self) -> Result<Option<Pose2>, CalibError>;
    /// Apply `pwm` (physical direction, FL FR BL BR) for about `duration` seconds, then
    /// stop and wait until the robot is at rest again. Returns the time the PWM was
    /// actually applied (a driver sending at a fixed rate rounds to its period).
    fn drive(&mut self, pwm: WheelPwm, duration: f64) -> Result<f64, CalibError>;
}

/// The robot's pose in the frame of one tag, from a frame's detections: the tag `id`
/// if given (keep the same tag for a whole ladder), else the nearest one. For
/// [`Rig::observe`]: the tag is fixed, so this pose moves exactly as the robot does.
pub fn pose_from_tags(dets: &TagDetections, id: Option<u32>) -> Option<(u32, Pose2)> {
    dets.tags
        .iter()
        .filter(|m| id.is_none_or(|want| m.id == want) && m.rel.is_finite())
        .min_by(|a, b| {
            a.rel
                .translation()
                .norm()
                .total_cmp(&b.rel.translation().norm())
        })
        .map(|m| (m.id, m.rel.inverse()))
}

/// Time, waiting and the tag pose for a [`DriverRig`]: on the robot `wait_until`
/// sleeps and `observe` asks the camera; in the simulator `wait_until` steps the
/// physics (and the virtual MegaPi) and `observe` renders and detects.
pub trait RigEnv {
    /// Current time on the pipeline's clock, s.
    fn now(&self) -> Time;
    /// Let time pass until `t`; returns at once if `t` is not in the future.
    fn wait_until(&mut self, t: Time) -> Result<(), CalibError>;
    /// The robot's pose from the tag in view, at rest (see [`Rig::observe`]).
    fn observe(&mut self) -> Result<Option<Pose2>, CalibError>;
    /// Called after every driver tick with what it did, so a simulated board can take
    /// the frames just sent before time moves on (lock-step). Default: nothing.
    fn on_tick(&mut self, outcome: TickOutcome) -> Result<(), CalibError> {
        let _ = outcome;
        Ok(())
    }
}

/// A [`Rig`] that drives through the real MegaPi driver (watchdog, fixed-rate resend):
/// the same code path on the robot and on the simulator's virtual board.
pub struct DriverRig<'a, C: Connector, E: RigEnv> {
    /// The motor driver (connected on first use).
    pub driver: &'a mut MotorDriver<C>,
    /// Clock, waiting and tag poses.
    pub env: E,
    /// Time to wait after stopping for the wheels to spin down, s.
    pub settle: f64,
    /// Longest wait for the driver to connect, s.
    pub connect_timeout: f64,
}

/// Slack when comparing times that are sums of periods, s.
const TIME_EPS: f64 = 1e-9;

impl<C: Connector, E: RigEnv> DriverRig<'_, C, E> {
    /// Tick the driver until it is running (banner or banner timeout passed).
    fn connect(&mut self) -> Result<(), CalibError> {
        let give_up = self.env.now() + self.connect_timeout;
        while !self.driver.is_running() {
            let now = self.env.now();
            let outcome = self.driver.tick(now);
            self.env.on_tick(outcome)?;
            if let Some(f) = self.driver.fault() {
                return Err(rig_error("while connecting to the MegaPi", f));
            }
            if self.driver.is_running() {
                break;
            }
            if now > give_up {
                return Err(CalibError::Rig {
                    when: "while connecting to the MegaPi".into(),
                    message: format!("not running after {} s", self.connect_timeout),
                });
            }
            self.advance(now)?;
        }
        Ok(())
    }

    /// Wait for the driver's next deadline; an environment whose clock does not move
    /// past a due deadline would make the rig spin, so that is an error.
    fn advance(&mut self, now: Time) -> Result<(), CalibError> {
        let due = self.driver.next_deadline();
        self.env.wait_until(due)?;
        if due > now && self.env.now() < due {
            return Err(CalibError::Rig {
                when: "waiting for the motor driver".into(),
                message: format!(
                    "the clock stayed at {} s, before the deadline {due} s",
                    self.env.now()
                ),
            });
        }
        Ok(())
    }
}

fn rig_error(when: &str, e: impl fmt::Display) -> CalibError {
    CalibError::Rig {
        when: when.into(),
        message: e.to_string(),
    }
}

impl<C: Connector, E: RigEnv> Rig for DriverRig<'_, C, E> {
    fn observe(&mut self) -> Result<Option<Pose2>, CalibError> {
        self.env.observe()
    }

    fn drive(&mut self, pwm: WheelPwm, duration: f64) -> Result<f64, CalibError> {
        if pwm == WheelPwm::STOP {
            return Err(CalibError::Invalid {
                key: "pwm",
                message: "a ladder step must not be all zeros".into(),
            });
        }
        self.connect()?;
        // Start on a send boundary, so the on-time is a whole number of periods.
        self.env.wait_until(self.driver.next_deadline())?;
        let end = self.env.now() + duration;
        let give_up = end + self.settle + self.connect_timeout;
        let (mut on, mut off) = (None, None);
        loop {
            let now = self.env.now();
            let want = if on.is_none() || now < end - TIME_EPS {
                pwm
            } else {
                WheelPwm::STOP
            };
            self.driver.command(now, want);
            let outcome = self.driver.tick(now);
            self.env.on_tick(outcome)?;
            match outcome {
                TickOutcome::Sent(p) if p == pwm && on.is_none() => on = Some(now),
                TickOutcome::Sent(p) if p == WheelPwm::STOP && on.is_some() && off.is_none() => {
                    off = Some(now)
                }
                TickOutcome::Disconnected | TickOutcome::AwaitingBanner => {
                    return Err(rig_error(
                        "during a ladder step",
                        self.driver
                            .fault()
                            .map_or("the MegaPi link was lost".to_string(), |f| f.to_string()),
                    ));
                }
                _ => {}
            }
            match (on, off) {
                (Some(a), Some(b)) if now >= b + self.settle - TIME_EPS => return Ok(b - a),
                _ if now > give_up => {
                    return Err(CalibError::Rig {
                        when: "during a ladder step".into(),
                        message: format!("the step did not finish by t = {give_up:.2} s"),
                    })
                }
                _ => {}
            }
            self.advance(now)?;
        }
    }
}

/// A motion axis of the base.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Axis {
    /// Along body x.
    Forward,
    /// Along body y (left positive).
    Strafe,
    /// Yaw, counter-clockwise positive.
    Rotate,
}

impl Axis {
    /// All three, in file order.
    pub const ALL: [Axis; 3] = [Axis::Forward, Axis::Strafe, Axis::Rotate];

    /// Name as in `motors.toml`.
    pub fn name(self) -> &'static str {
        match self {
            Axis::Forward => "forward",
            Axis::Strafe => "strafe",
            Axis::Rotate => "rotate",
        }
    }

    /// Wheel PWM pattern for a positive motion on this axis (the signs of the inverse
    /// kinematics' column).
    pub fn pattern(self) -> [i16; 4] {
        match self {
            Axis::Forward => [1, 1, 1, 1],
            Axis::Strafe => [-1, 1, 1, -1],
            Axis::Rotate => [-1, 1, -1, 1],
        }
    }

    /// Motion along this axis in `delta` (m, or rad for rotate).
    pub fn displacement(self, delta: &Pose2) -> f64 {
        match self {
            Axis::Forward => delta.x,
            Axis::Strafe => delta.y,
            Axis::Rotate => wrap_angle(delta.yaw),
        }
    }

    /// Wheel speed (rad/s) that explains a measured motion `delta` (in the start body
    /// frame) over `duration` on this axis.
    pub fn wheel_speed(self, kin: &Mecanum, delta: &Pose2, duration: f64) -> f64 {
        let r = kin.wheel_radius;
        match self {
            Axis::Forward => delta.x / duration / r,
            Axis::Strafe => delta.y / duration / r,
            Axis::Rotate => wrap_angle(delta.yaw) / duration * kin.lever / r,
        }
    }
}

/// Ladder for one axis: PWM magnitudes (each driven forward then back, so the robot
/// stays near the tag) and the hold time.
#[derive(Debug, Clone, PartialEq)]
pub struct AxisPlan {
    /// PWM magnitudes, ascending.
    pub pwm: Vec<f64>,
    /// First hold per step, s.
    pub hold: f64,
    /// A step that moved less than this (m, or rad for rotate) is driven again, held
    /// longer in proportion, so slow steps near the deadband are not lost in the tag
    /// pose noise (they decide the deadband estimate).
    pub target: f64,
    /// Longest hold, s (keeps the robot near its tag).
    pub max_hold: f64,
}

/// The whole ladder plus the model facts the tuning needs.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibPlan {
    /// Forward, strafe, rotate ladders.
    pub axes: [AxisPlan; 3],
    /// Wheel speed time constant assumed by the tuning, s. A first-order lag does not
    /// change a rest-to-rest displacement (the distance lost while speeding up is made
    /// up while coasting down), so at-rest tag observations cannot see it; it comes
    /// from the motor datasheet or a logged step.
    pub tau: f64,
    /// Measured localization delay (capture to estimate), s.
    pub delay: f64,
    /// Largest step-test overshoot the tuning accepts, as a fraction of the step.
    pub max_overshoot: f64,
    /// Relative model error the gains must tolerate: the step test runs on a plant with
    /// gain × (1 ∓ mismatch) and deadband × (1 ± mismatch) and takes the worse.
    pub mismatch: f64,
}

impl Default for CalibPlan {
    fn default() -> Self {
        // Forward/strafe: ≤ 0.45 m/s × 0.6 s ≈ 0.27 m per step. Rotate: shorter holds so
        // the tag stays in view (≤ ~25° per step).
        let lin = AxisPlan {
            pwm: vec![50.0, 65.0, 80.0, 100.0, 125.0, 150.0, 180.0],
            hold: 0.6,
            target: 0.12,
            max_hold: 3.0,
        };
        Self {
            axes: [
                lin.clone(),
                lin,
                AxisPlan {
                    pwm: vec![50.0, 60.0, 70.0, 85.0, 100.0, 120.0],
                    hold: 0.25,
                    target: 0.3,
                    max_hold: 2.0,
                },
            ],
            tau: 0.1,
            delay: 0.1,
            max_overshoot: 0.05,
            mismatch: 0.1,
        }
    }
}

/// Steps whose wheel speed is below this are taken as "did not move" (tag-pose noise
/// of a few mm over a sub-second hold is ~0.2 rad/s of wheel speed).
const MOVING_WHEEL_SPEED: f64 = 0.5;

/// A re-driven slow step aims this much past the target, so noise on the first
/// measurement does not leave it just short.
const RETRY_MARGIN: f64 = 1.1;

/// A line needs two points; three give a residual with one degree of freedom.
pub const MIN_MOVING_STEPS: usize = 3;

/// One ladder measurement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// Signed PWM applied.
    pub pwm: f64,
    /// Measured wheel speed, rad/s (signed).
    pub speed: f64,
    /// The constant body twist that explains the measured rest-to-rest motion over the
    /// on-time (SE(2) logarithm of the motion, divided by the on-time), in the body
    /// frame at the step's start: what the per-wheel fit uses.
    pub twist: Twist,
}

/// The fit of one axis.
#[derive(Debug, Clone, PartialEq)]
pub struct AxisFit {
    /// Which axis.
    pub axis: Axis,
    /// Gain, deadband and RMS residual.
    pub calib: AxisCalib,
    /// Every measurement.
    pub samples: Vec<Sample>,
}

/// Run the ladder of `axis` on the rig. Refuses if no tag is visible.
pub fn measure_axis(
    rig: &mut dyn Rig,
    kin: &Mecanum,
    axis: Axis,
    plan: &AxisPlan,
) -> Result<Vec<Sample>, CalibError> {
    if !(plan.hold.is_finite() && plan.hold > 0.0 && plan.max_hold >= plan.hold) {
        return Err(CalibError::Invalid {
            key: "hold",
            message: format!(
                "must be a positive duration (s) no longer than max_hold, got hold {} max_hold {}",
                plan.hold, plan.max_hold
            ),
        });
    }
    if !(plan.target.is_finite() && plan.target >= 0.0) {
        return Err(CalibError::Invalid {
            key: "target",
            message: format!("must be a non-negative distance, got {}", plan.target),
        });
    }
    let mut samples = Vec::with_capacity(plan.pwm.len() * 2);
    for (k, &mag) in plan.pwm.iter().enumerate() {
        if !(mag.is_finite() && mag > 0.0 && mag <= 255.0) {
            return Err(CalibError::Invalid {
                key: "pwm",
                message: format!("ladder PWM must be in (0, 255], got {mag}"),
            });
        }
        // Forth then back, so the robot ends each pair where it started.
        let mut pair = [(0.0, 0.0, Twist::default()); 2];
        for (slot, sign) in pair.iter_mut().zip([1.0, -1.0]) {
            *slot = measure_step(rig, kin, axis, sign * mag, plan.hold, k)?;
        }
        let short = pair
            .iter()
            .filter(|(speed, moved, _)| speed.abs() >= MOVING_WHEEL_SPEED && *moved > 0.0)
            .map(|(_, moved, _)| *moved)
            .fold(f64::INFINITY, f64::min);
        if short < plan.target && plan.hold < plan.max_hold {
            // Once, long enough to clear the target (rest-to-rest motion is proportional
            // to the on-time); again forth then back, so the robot never wanders off.
            let hold = (plan.hold * RETRY_MARGIN * plan.target / short).min(plan.max_hold);
            for (slot, sign) in pair.iter_mut().zip([1.0, -1.0]) {
                *slot = measure_step(rig, kin, axis, sign * mag, hold, k)?;
            }
        }
        for ((speed, _, twist), sign) in pair.into_iter().zip([1.0, -1.0]) {
            samples.push(Sample {
                pwm: sign * mag,
                speed,
                twist,
            });
        }
    }
    Ok(samples)
}

/// One ladder step: observe, drive `pwm` for `hold`, observe; the wheel speed that
/// explains the motion, the distance (or angle) moved along the axis and the mean body
/// twist.
fn measure_step(
    rig: &mut dyn Rig,
    kin: &Mecanum,
    axis: Axis,
    pwm: f64,
    hold: f64,
    k: usize,
) -> Result<(f64, f64, Twist), CalibError> {
    let step = |what: &str| format!("{what} {} step {} (PWM {pwm})", axis.name(), k + 1);
    let before = rig.observe()?.ok_or_else(|| CalibError::NoTag {
        when: step("before"),
    })?;
    // Lossless: |pwm| ≤ 255 (checked by the caller).
    let p = pwm.round() as i16;
    let pat = axis.pattern();
    let on = rig.drive(WheelPwm(std::array::from_fn(|i| pat[i] * p)), hold)?;
    if !(on.is_finite() && on > 0.0) {
        return Err(CalibError::Rig {
            when: step("during"),
            message: format!("reported an on-time of {on} s"),
        });
    }
    let after = rig.observe()?.ok_or_else(|| CalibError::NoTag {
        when: step("after"),
    })?;
    let delta = before.between(&after);
    Ok((
        axis.wheel_speed(kin, &delta, on),
        axis.displacement(&delta).abs(),
        twist_of_motion(&delta, on),
    ))
}

/// The constant body twist that moves the robot by `delta` (start body frame) in
/// `duration`: the SE(2) logarithm divided by the time. Exact for an arc, which a
/// rest-to-rest step whose wheels keep their speed ratios is.
pub fn twist_of_motion(delta: &Pose2, duration: f64) -> Twist {
    let th = wrap_angle(delta.yaw);
    // (x, y) = V(th) (vx, vy) T with V = [a -b; b a].
    let (a, b) = if th.abs() < 1e-9 {
        (1.0 - th * th / 6.0, th / 2.0)
    } else {
        (th.sin() / th, (1.0 - th.cos()) / th)
    };
    let det = a * a + b * b;
    let vx = (a * delta.x + b * delta.y) / det;
    let vy = (-b * delta.x + a * delta.y) / det;
    Twist::new(vx / duration, vy / duration, th / duration)
}

/// Rounds of the alternating per-wheel fit (wheel lines given the efficiencies, then
/// efficiencies given the lines); it converges to 1e-6 in a handful.
const WHEEL_FIT_ROUNDS: usize = 30;
/// The alternating fit stops when no efficiency moved more than this.
const WHEEL_FIT_TOLERANCE: f64 = 1e-9;
/// A component's weight is capped at that of a misfit this fraction of the overall one,
/// so one nearly exact component cannot take the whole fit.
const MIN_WEIGHT_SIGMA_FRACTION: f64 = 0.05;
/// A step is used by the per-wheel fit only if its PWM exceeds every wheel's fitted
/// deadband by this much: below it a wheel stands still and the line does not hold.
const ABOVE_DEADBAND: f64 = 2.0;

/// Joint least-squares fit of each wheel's line `w_i = gain_i × (|pwm| - deadband_i)`
/// and the strafe and yaw efficiencies from every ladder step of the three axes.
///
/// A step with pattern `P` (the axis' signs) and PWM `p` turns wheel `i` at
/// `P_i sgn(p) w_i(|p|)`; the body moves at `E J⁺ ω` with `J⁺` the mecanum forward
/// kinematics and `E = diag(1, strafe, rotate)`. The forward, strafe and rotate
/// patterns multiplied into the rows of `J⁺` give all four Hadamard vectors, so the
/// four wheels are separable (the single pattern of one axis sees only three combinations
/// of them). Rows are in body speed at the wheel (m/s; the yaw row times the lever).
pub fn fit_wheels(kin: &Mecanum, fits: &[AxisFit]) -> Result<WheelsCalib, CalibError> {
    let lever = kin.lever;
    // (pattern × sign, |pwm|, measured twist) of every step that moved.
    let steps: Vec<([f64; 4], f64, [f64; 3])> = fits
        .iter()
        .flat_map(|f| {
            let pat = f.axis.pattern().map(f64::from);
            f.samples
                .iter()
                .filter(|s| s.speed.abs() >= MOVING_WHEEL_SPEED && s.twist.is_finite())
                .map(move |s| {
                    let sg = s.pwm.signum();
                    (
                        pat.map(|x| x * sg),
                        s.pwm.abs(),
                        [s.twist.vx, s.twist.vy, s.twist.wz * lever],
                    )
                })
        })
        .collect();
    // Rows of J⁺ per unit wheel speed, in m/s at the wheel.
    let jp = {
        let q = kin.wheel_radius / 4.0;
        [[q, q, q, q], [-q, q, q, -q], [-q, q, -q, q]]
    };
    let mut eff = [1.0; 3];
    let mut sigma = [1.0; 3]; // misfit per component (x, y, yaw × lever), for the weights
    let mut lines = [(0.0, 0.0); 4]; // (gain, deadband)
    let mut floor = 0.0; // PWM a step must exceed to be used
    let bad = |gain: f64, deadband: f64| CalibError::BadFit {
        axis: "wheels",
        gain,
        deadband,
    };
    let mut residual = 0.0;
    for _ in 0..WHEEL_FIT_ROUNDS {
        let used: Vec<_> = steps.iter().filter(|s| s.1 > floor).collect();
        if used.len() < 2 * MIN_MOVING_STEPS {
            return Err(CalibError::TooFewMoving {
                axis: "wheels",
                moving: used.len(),
                total: steps.len(),
            });
        }
        // Lines given the efficiencies: unknowns (a_i, b_i), w_i = a_i |p| + b_i.
        let n = used.len() * 3;
        let mut a = DMatrix::<f64>::zeros(n, 8);
        let mut y = DVector::<f64>::zeros(n);
        for (k, (pat, p, v)) in used.iter().enumerate() {
            for c in 0..3 {
                let r = 3 * k + c;
                let wt = 1.0 / sigma[c];
                y[r] = wt * v[c];
                for i in 0..4 {
                    let m = wt * eff[c] * jp[c][i] * pat[i];
                    a[(r, i)] = m * p;
                    a[(r, 4 + i)] = m;
                }
            }
        }
        let theta = a
            .clone()
            .svd(true, true)
            .solve(&y, 1e-12)
            .map_err(|_| bad(f64::NAN, f64::NAN))?;
        for i in 0..4 {
            let gain = theta[i];
            let deadband = -theta[4 + i] / gain;
            if !(gain.is_finite() && gain > 0.0 && deadband.is_finite()) {
                return Err(bad(gain, deadband));
            }
            lines[i] = (gain, deadband);
        }
        // Efficiencies given the lines: per axis, measured = e × kinematic.
        let mut moved: f64 = 0.0;
        for c in 1..3 {
            let (mut num, mut den) = (0.0, 0.0);
            for (pat, p, v) in &used {
                let u: f64 = (0..4)
                    .map(|i| jp[c][i] * pat[i] * lines[i].0 * (p - lines[i].1))
                    .sum();
                num += v[c] * u;
                den += u * u;
            }
            if den <= 0.0 {
                return Err(bad(f64::NAN, f64::NAN));
            }
            moved = moved.max((num / den - eff[c]).abs());
            eff[c] = num / den;
        }
        let mut sq_c = [0.0; 3];
        for (pat, p, v) in &used {
            for c in 0..3 {
                let u: f64 = (0..4)
                    .map(|i| jp[c][i] * pat[i] * lines[i].0 * (p - lines[i].1))
                    .sum();
                sq_c[c] += (v[c] - eff[c] * u).powi(2);
            }
        }
        let sq: f64 = sq_c.iter().sum();
        residual = (sq / n as f64).sqrt() / kin.wheel_radius;
        // Feasible weighted least squares: each component weighted by its own misfit
        // (the tag gives yaw far more precisely than position, per metre at the wheel).
        let rms = (sq / n as f64).sqrt();
        for c in 0..3 {
            sigma[c] = (sq_c[c] / used.len() as f64)
                .sqrt()
                .max(MIN_WEIGHT_SIGMA_FRACTION * rms)
                .max(f64::MIN_POSITIVE);
        }
        let new_floor = lines.iter().map(|l| l.1).fold(0.0, f64::max) + ABOVE_DEADBAND;
        let floor_moved = (new_floor - floor).abs() > 0.5;
        floor = floor.max(new_floor);
        if moved < WHEEL_FIT_TOLERANCE && !floor_moved {
            break;
        }
    }
    for &(gain, deadband) in &lines {
        if !(0.0..255.0).contains(&deadband) {
            return Err(bad(gain, deadband));
        }
    }
    let wheel = |i: usize| WheelCalib {
        gain: lines[i].0,
        deadband: lines[i].1,
    };
    Ok(WheelsCalib {
        fl: wheel(0),
        fr: wheel(1),
        bl: wheel(2),
        br: wheel(3),
        strafe: eff[1],
        rotate: eff[2],
        residual,
    })
}

/// Least-squares fit of `|speed| = gain × (|pwm| - deadband)` over the steps that
/// moved; the residual is the RMS misfit in wheel rad/s.
pub fn fit_axis(axis: Axis, samples: &[Sample]) -> Result<AxisCalib, CalibError> {
    let mut pts = Vec::new();
    for s in samples {
        if s.speed.abs() < MOVING_WHEEL_SPEED {
            continue;
        }
        if s.speed.signum() != s.pwm.signum() {
            return Err(CalibError::WrongDirection {
                axis: axis.name(),
                pwm: s.pwm,
                speed: s.speed,
            });
        }
        pts.push((s.pwm.abs(), s.speed.abs()));
    }
    if pts.len() < MIN_MOVING_STEPS {
        return Err(CalibError::TooFewMoving {
            axis: axis.name(),
            moving: pts.len(),
            total: samples.len(),
        });
    }
    let n = pts.len() as f64;
    let mx = pts.iter().map(|p| p.0).sum::<f64>() / n;
    let my = pts.iter().map(|p| p.1).sum::<f64>() / n;
    let sxx: f64 = pts.iter().map(|p| (p.0 - mx).powi(2)).sum();
    let sxy: f64 = pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    if sxx <= 0.0 {
        return Err(CalibError::TooFewMoving {
            axis: axis.name(),
            moving: 1,
            total: samples.len(),
        });
    }
    let gain = sxy / sxx;
    let intercept = my - gain * mx;
    let deadband = -intercept / gain;
    if !(gain.is_finite() && gain > 0.0 && deadband.is_finite() && (0.0..255.0).contains(&deadband))
    {
        return Err(CalibError::BadFit {
            axis: axis.name(),
            gain,
            deadband,
        });
    }
    let residual = (pts
        .iter()
        .map(|p| (p.1 - (gain * p.0 + intercept)).powi(2))
        .sum::<f64>()
        / n)
        .sqrt();
    Ok(AxisCalib {
        gain,
        deadband,
        residual,
    })
}

/// Ladder and fit for every axis.
pub fn identify(
    rig: &mut dyn Rig,
    drive: &DriveParams,
    plan: &CalibPlan,
) -> Result<[AxisFit; 3], CalibError> {
    let kin = Mecanum::new(drive);
    let mut fits = Vec::with_capacity(3);
    for (axis, ap) in Axis::ALL.into_iter().zip(plan.axes.iter()) {
        let samples = measure_axis(rig, &kin, axis, ap)?;
        let calib = fit_axis(axis, &samples)?;
        fits.push(AxisFit {
            axis,
            calib,
            samples,
        });
    }
    let mut it = fits.into_iter();
    match (it.next(), it.next(), it.next()) {
        (Some(a), Some(b), Some(c)) => Ok([a, b, c]),
        _ => Err(CalibError::Invalid {
            key: "axes",
            message: "expected three axes".into(),
        }),
    }
}

/// Result of a simulated step of the follower.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepResult {
    /// Step size (m for position, rad for heading).
    pub step: f64,
    /// Largest excursion past the goal, as a fraction of the step.
    pub overshoot: f64,
    /// Time after which the error stays within 2 % of the step (or the arrival
    /// tolerance, if larger), s; infinite if it never settles.
    pub settling: f64,
    /// The follower reported the waypoint reached.
    pub arrived: bool,
}

/// Step sizes of the tuning step test: a typical coverage leg and a quarter turn.
const STEP_DISTANCE: f64 = 0.3;
/// See [`STEP_DISTANCE`].
const STEP_ANGLE: f64 = std::f64::consts::FRAC_PI_2;
/// Simulated duration of a step test, s.
const STEP_TEST_TIME: f64 = 12.0;
/// Control period of the simulated loop (the pipeline's 20 Hz), s.
const TUNE_PERIOD: f64 = 0.05;
/// Settling band as a fraction of the step (the usual 2 % criterion).
const SETTLE_FRACTION: f64 = 0.02;

/// The identified base as a plant: each wheel's own line and the rollers' efficiencies
/// when the calibration has them, else the mean gain and deadband of the three axes.
fn model_plant(drive: &DriveParams, calib: &MotorCalib, tau: f64, error: f64) -> BasePlant {
    let kin = Mecanum::new(drive);
    if let Some(w) = &calib.wheels {
        let motors = w.to_array().map(|c| MotorParams {
            gain: (1.0 - error) * c.gain,
            deadband: (1.0 + error) * c.deadband,
            tau,
        });
        return BasePlant::new(kin, motors, Pose2::identity()).with_slip(w.strafe, w.rotate);
    }
    let axes = [calib.forward, calib.strafe, calib.rotate];
    let m = MotorParams {
        gain: (1.0 - error) * axes.iter().map(|a| a.gain).sum::<f64>() / 3.0,
        deadband: (1.0 + error) * axes.iter().map(|a| a.deadband).sum::<f64>() / 3.0,
        tau,
    };
    BasePlant::new(kin, [m; 4], Pose2::identity())
}

/// Simulate a step of the follower with `control`'s gains on the identified model with
/// `plan.delay`, on the two mismatched plants of `plan.mismatch`, and return the worse:
/// a straight step (`rotate = false`) or a turn in place.
pub fn step_test(
    drive: &DriveParams,
    control: &ControlParams,
    calib: &MotorCalib,
    plan: &CalibPlan,
    rotate: bool,
) -> StepResult {
    let a = step_once(drive, control, calib, plan, rotate, plan.mismatch);
    let b = step_once(drive, control, calib, plan, rotate, -plan.mismatch);
    StepResult {
        step: a.step,
        overshoot: a.overshoot.max(b.overshoot),
        settling: a.settling.max(b.settling),
        arrived: a.arrived && b.arrived,
    }
}

/// One simulated step on the model with relative gain error `error`.
fn step_once(
    drive: &DriveParams,
    control: &ControlParams,
    calib: &MotorCalib,
    plan: &CalibPlan,
    rotate: bool,
    error: f64,
) -> StepResult {
    let (goal, step) = if rotate {
        (
            Waypoint {
                x: 0.0,
                y: 0.0,
                theta: Some(STEP_ANGLE),
            },
            STEP_ANGLE,
        )
    } else {
        (
            Waypoint {
                x: STEP_DISTANCE,
                y: 0.0,
                theta: Some(0.0),
            },
            STEP_DISTANCE,
        )
    };
    // Settle long enough for the delayed estimate to show where the robot really is.
    let mut control = control.clone();
    control.settle_time = control.settle_time.max(plan.delay + 3.0 * plan.tau);
    let control = &control;
    let follower = match Follower::new(control, &[goal]) {
        Ok(f) => f,
        Err(_) => {
            return StepResult {
                step,
                overshoot: f64::INFINITY,
                settling: f64::INFINITY,
                arrived: false,
            }
        }
    };
    let mut l = ClosedLoop::new(
        follower,
        MotorModel::new(drive, calib),
        model_plant(drive, calib, plan.tau, error),
        plan.delay,
        TUNE_PERIOD,
    );
    let band = if rotate {
        (SETTLE_FRACTION * step).max(control.heading_tolerance)
    } else {
        (SETTLE_FRACTION * step).max(control.arrival_tolerance)
    };
    let mut over: f64 = 0.0;
    let mut settled_at = 0.0;
    let mut arrived = false;
    while l.t < STEP_TEST_TIME {
        let out = l.step();
        arrived |= out.status == FollowStatus::Done;
        let pose = l.plant.pose();
        let progress = if rotate { pose.yaw } else { pose.x };
        over = over.max(progress - step);
        if (progress - step).abs() > band {
            settled_at = l.t;
        }
    }
    StepResult {
        step,
        overshoot: over.max(0.0) / step,
        settling: if settled_at >= STEP_TEST_TIME - TUNE_PERIOD {
            f64::INFINITY
        } else {
            settled_at
        },
        arrived,
    }
}

/// Tuned gains with their step tests.
#[derive(Debug, Clone, PartialEq)]
pub struct Tuning {
    /// Position and heading gains.
    pub pid: PidCalib,
    /// SIMC's starting proportional gains (position, heading).
    pub simc: (f64, f64),
    /// Step test of the chosen position gains.
    pub position_step: StepResult,
    /// Step test of the chosen heading gains.
    pub heading_step: StepResult,
    /// A position gain met the overshoot spec (else SIMC's gain is kept, and said so).
    pub position_ok: bool,
    /// A heading gain met the overshoot spec.
    pub heading_ok: bool,
}

/// Multipliers of the SIMC gain tried by the closed-loop search.
const SEARCH_FACTORS: [f64; 9] = [0.5, 0.7, 0.85, 1.0, 1.2, 1.5, 2.0, 2.5, 3.0];

/// PID gains from the identified model. The loop from commanded velocity to position
/// is an integrator behind the wheel lag `tau` and the localization delay: SIMC for an
/// integrating process, `Kc = 1 / (τc + θ)` with `θ = delay + tau` and `τc = θ`, gives
/// the start; the search then takes the fastest-settling gain on the simulated closed
/// loop whose overshoot stays within `max_overshoot`.
pub fn tune(
    drive: &DriveParams,
    control: &ControlParams,
    calib: &MotorCalib,
    plan: &CalibPlan,
) -> Result<Tuning, CalibError> {
    if !(plan.tau.is_finite() && plan.tau >= 0.0) {
        return Err(CalibError::Invalid {
            key: "tau",
            message: format!("must be a non-negative time constant (s), got {}", plan.tau),
        });
    }
    if !(plan.mismatch.is_finite() && (0.0..0.5).contains(&plan.mismatch)) {
        return Err(CalibError::Invalid {
            key: "mismatch",
            message: format!("must be a fraction in [0, 0.5), got {}", plan.mismatch),
        });
    }
    if !(plan.delay.is_finite() && plan.delay >= 0.0) {
        return Err(CalibError::Invalid {
            key: "delay",
            message: format!("must be a non-negative delay (s), got {}", plan.delay),
        });
    }
    let theta = plan.delay + plan.tau + 0.5 * TUNE_PERIOD;
    let simc = 1.0 / (2.0 * theta);
    let search = |rotate: bool| -> (f64, StepResult, bool) {
        let mut best: Option<(f64, StepResult)> = None;
        for f in SEARCH_FACTORS {
            let kp = simc * f;
            let mut c = control.clone();
            if rotate {
                c.heading = PidGains::new(kp, 0.0, 0.0);
            } else {
                c.position = PidGains::new(kp, 0.0, 0.0);
            }
            let r = step_test(drive, &c, calib, plan, rotate);
            let ok = r.arrived && r.overshoot <= plan.max_overshoot && r.settling.is_finite();
            let better = match &best {
                None => true,
                Some((_, b)) => ok && r.settling < b.settling,
            };
            if ok && better {
                best = Some((kp, r));
            }
        }
        match best {
            Some((kp, r)) => (kp, r, true),
            None => {
                let mut c = control.clone();
                if rotate {
                    c.heading = PidGains::new(simc, 0.0, 0.0);
                } else {
                    c.position = PidGains::new(simc, 0.0, 0.0);
                }
                (simc, step_test(drive, &c, calib, plan, rotate), false)
            }
        }
    };
    let (kp_pos, position_step, position_ok) = search(false);
    let (kp_yaw, heading_step, heading_ok) = search(true);
    Ok(Tuning {
        pid: PidCalib {
            position: PidGains::new(kp_pos, 0.0, 0.0),
            heading: PidGains::new(kp_yaw, 0.0, 0.0),
            delay: plan.delay,
        },
        simc: (simc, simc),
        position_step,
        heading_step,
        position_ok,
        heading_ok,
    })
}

/// Everything a calibration run found, printable for the user.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibReport {
    /// Per-axis fits with their samples.
    pub fits: [AxisFit; 3],
    /// The joint per-wheel fit of the same samples.
    pub wheels: WheelsCalib,
    /// PID tuning and step tests.
    pub tuning: Tuning,
    /// The file contents to write.
    pub calib: MotorCalib,
}

impl fmt::Display for CalibReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for fit in &self.fits {
            let c = &fit.calib;
            writeln!(
                f,
                "{:<8} gain {:.5} rad/s per PWM  deadband {:.1} PWM  residual {:.3} rad/s ({} steps)",
                fit.axis.name(),
                c.gain,
                c.deadband,
                c.residual,
                fit.samples.len()
            )?;
        }
        let w = &self.wheels;
        for (name, c) in ["FL", "FR", "BL", "BR"].iter().zip(w.to_array()) {
            writeln!(
                f,
                "wheel {name} gain {:.5} rad/s per PWM  deadband {:.1} PWM",
                c.gain, c.deadband
            )?;
        }
        writeln!(
            f,
            "rollers  strafe efficiency {:.3}  rotate efficiency {:.3}  residual {:.3} rad/s",
            w.strafe, w.rotate, w.residual
        )?;
        let t = &self.tuning;
        let loops = [
            (
                "position",
                t.pid.position.kp,
                t.simc.0,
                &t.position_step,
                "m",
                t.position_ok,
            ),
            (
                "heading",
                t.pid.heading.kp,
                t.simc.1,
                &t.heading_step,
                "rad",
                t.heading_ok,
            ),
        ];
        for (name, kp, simc, step, unit, ok) in loops {
            let spec = if ok {
                ""
            } else {
                "  (no gain met the overshoot spec: SIMC kept)"
            };
            writeln!(
                f,
                "{name:<8} kp {kp:.3} (SIMC {simc:.3}): step {:.2} {unit} overshoot {:.1} % settling {:.2} s{spec}",
                step.step,
                100.0 * step.overshoot,
                step.settling,
            )?;
        }
        Ok(())
    }
}

/// The whole procedure: ladders, fits, tuning. Nothing is written.
pub fn calibrate(
    rig: &mut dyn Rig,
    drive: &DriveParams,
    control: &ControlParams,
    plan: &CalibPlan,
) -> Result<CalibReport, CalibError> {
    let fits = identify(rig, drive, plan)?;
    let wheels = fit_wheels(&Mecanum::new(drive), &fits)?;
    let mut calib = MotorCalib {
        forward: fits[0].calib,
        strafe: fits[1].calib,
        rotate: fits[2].calib,
        wheels: Some(wheels),
        pid: None,
    };
    let tuning = tune(drive, control, &calib, plan)?;
    calib.pid = Some(tuning.pid);
    Ok(CalibReport {
        fits,
        wheels,
        tuning,
        calib,
    })
}

/// Write `report`'s calibration to `path` atomically (unless `dry_run`) and return the
/// file's text, which the CLI prints either way.
pub fn save(report: &CalibReport, path: &Path, dry_run: bool) -> Result<String, CalibError> {
    let text = report
        .calib
        .to_toml("calib/motors.toml: written by `roomba calibrate`")?;
    if !dry_run {
        write_atomic(path, text.as_bytes())?;
    }
    Ok(text)
}

/// Replace `path` with `bytes` so that a crash or error at any point leaves either the
/// old file or the new one, never a torn one ([`crate::files::write_atomic`]).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), CalibError> {
    crate::files::write_atomic(path, bytes).map_err(|e| CalibError::Write {
        path: path.to_path_buf(),
        step: e.step,
        source: e.source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msg::TagMeasurement;
    use nalgebra::Matrix3;

    #[test]
    fn pose_from_tags_picks_the_asked_or_nearest_tag() {
        let tag = |id, x: f64| TagMeasurement {
            id,
            rel: Pose2::new(x, 0.0, std::f64::consts::PI),
            cov: Matrix3::identity(),
        };
        let dets = TagDetections {
            frame_seq: 1,
            tags: vec![tag(4, 1.0), tag(7, 0.5)],
        };
        let (id, p) = pose_from_tags(&dets, None).unwrap();
        assert_eq!(id, 7);
        // Tag 0.5 m ahead facing the robot: the robot is 0.5 m in front of the tag.
        assert!((p.x - 0.5).abs() < 1e-12 && p.y.abs() < 1e-12);
        assert_eq!(pose_from_tags(&dets, Some(4)).unwrap().0, 4);
        assert!(pose_from_tags(&dets, Some(9)).is_none());
        assert!(pose_from_tags(&TagDetections::default(), None).is_none());
    }
}
