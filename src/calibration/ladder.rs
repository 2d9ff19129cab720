//! The PWM ladder: per motion axis, steps of rising PWM, each measured as the pose change seen from a tag.

use super::*;
use crate::drive::{AxisCalib, Mecanum};
use crate::geometry::{wrap_angle, Pose2};
use crate::msg::{Twist, WheelPwm};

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

    /// Position in [`Axis::ALL`].
    pub fn index(self) -> usize {
        match self {
            Axis::Forward => 0,
            Axis::Strafe => 1,
            Axis::Rotate => 2,
        }
    }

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
                    target: 0.2,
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
pub(super) const MOVING_WHEEL_SPEED: f64 = 0.5;

/// The part of a step's on-time a robot may spend not yet moving (stiction, the
/// wheels' lag, the driver's first frame), s: a longer step is extrapolated from a
/// shorter one assuming it, so it never goes further than predicted.
const ASSUMED_DEAD_TIME: f64 = 0.3;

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
    // Where the ladder starts, turned to face its tag (a robot put down by hand, or
    // turned by the last axis, may look at it from the edge of the view): a pair that
    // ends far from here (forth and back do not cancel on a robot whose wheels are
    // stronger one way, or whose radius is off) is followed by a way back, so the robot
    // does not walk out of the tag's view.
    let start = rig.observe()?.ok_or_else(|| CalibError::NoTag {
        when: format!("before the {} ladder", axis.name()),
    })?;
    // There first, then back; but a forward ladder that starts near its tag backs away
    // first, or its fastest step would end too close to the tag to see it.
    let (home, near) = face_tag(rig, start)?;
    let order = if axis == Axis::Forward && near {
        [-1.0, 1.0]
    } else {
        [1.0, -1.0]
    };
    // (|PWM|, speed along the axis, m/s or rad/s, and yaw rate, rad/s) of the last
    // pair that moved.
    let mut last_moving: Option<(f64, f64, f64)> = None;
    // A step that would go further than the tag's view allows is held shorter:
    // along the axis, and (driving straight or sideways) in the turn a mismatched
    // base makes on the way, so a robot unlike the default one keeps its tag in view.
    let reach = match axis {
        Axis::Forward => MAX_STEP_TRAVEL,
        Axis::Strafe => MAX_STEP_SIDEWAYS,
        Axis::Rotate => MAX_STEP_TURN,
    };
    let capped = |hold: f64, along: f64, turn: f64| {
        let mut h = hold;
        if along > 0.0 {
            h = h.min(reach / along);
        }
        if axis != Axis::Rotate && turn > 0.0 {
            h = h.min(MAX_STEP_SIDE_TURN / turn);
        }
        h.max(MIN_HOLD.min(plan.hold))
    };
    for (k, &mag) in plan.pwm.iter().enumerate() {
        if !(mag.is_finite() && mag > 0.0 && mag <= 255.0) {
            return Err(CalibError::Invalid {
                key: "pwm",
                message: format!("ladder PWM must be in (0, 255], got {mag}"),
            });
        }
        // Speeds grow with PWM: the last pair's, scaled.
        let hold = match last_moving {
            Some((p, v, w)) => capped(plan.hold, v * mag / p, w * mag / p),
            None => plan.hold,
        };
        // There and back, so the robot ends each pair where it started.
        let mut pair = [(0.0, 0.0, Twist::default()); 2];
        let mut end = Pose2::identity();
        for (slot, sign) in pair.iter_mut().zip(order) {
            let Step {
                measured: step,
                after,
                ..
            } = measure_step(rig, kin, axis, sign * mag, hold, k)?;
            *slot = step;
            end = after;
        }
        let short = pair
            .iter()
            .filter(|(speed, moved, _)| speed.abs() >= MOVING_WHEEL_SPEED && *moved > 0.0)
            .map(|(_, moved, _)| *moved)
            .fold(f64::INFINITY, f64::min);
        let mut held = hold;
        if short < plan.target && hold < plan.max_hold {
            // Once, long enough to clear the target (rest-to-rest motion is proportional
            // to the on-time); again forth then back, so the robot never wanders off.
            // Moved ∝ (on-time - dead time): a robot that sticks before it moves goes
            // further in a longer step than the on-time alone says.
            let dead = ASSUMED_DEAD_TIME.min(0.5 * hold);
            let turn = pair.iter().map(|s| s.2.wz.abs()).fold(0.0, f64::max);
            let rate = 1.0 / (hold - dead);
            held = capped(
                (dead + (hold - dead) * RETRY_MARGIN * plan.target / short).min(plan.max_hold),
                short * rate,
                turn * hold * rate,
            )
            .max(hold);
            let hold = held;
            for (slot, sign) in pair.iter_mut().zip(order) {
                let Step {
                    measured: step,
                    after,
                    ..
                } = measure_step(rig, kin, axis, sign * mag, hold, k)?;
                *slot = step;
                end = after;
            }
        }
        let moved = pair[0].1.min(pair[1].1);
        if pair
            .iter()
            .all(|(speed, _, _)| speed.abs() >= MOVING_WHEEL_SPEED)
            && held > 0.0
        {
            let turn = pair.iter().map(|s| s.2.wz.abs()).fold(0.0, f64::max);
            last_moving = Some((mag, moved / held, turn));
        }
        return_home(rig, &home, end, k)?;
        for ((speed, _, twist), sign) in pair.into_iter().zip(order) {
            samples.push(Sample {
                pwm: sign * mag,
                speed,
                twist,
            });
        }
    }
    Ok(samples)
}

/// Turn from `start` to face the tag (the way home, [`facing_tag`]): the pose turned
/// there, and whether the tag is nearer than [`BACK_FIRST_WITHIN`] (forward moves then
/// back away first).
pub(super) fn face_tag(rig: &mut dyn Rig, start: Pose2) -> Result<(Pose2, bool), CalibError> {
    let home = facing_tag(rig, start);
    return_home(rig, &home, start, 0)?;
    let near = rig
        .tag_position()
        .is_some_and(|tag| (tag - home.translation()).norm() < BACK_FIRST_WITHIN);
    Ok((home, near))
}

/// `at` turned to face the tag the rig measured it against, when the rig knows where
/// that tag stands; else `at`.
fn facing_tag(rig: &dyn Rig, at: Pose2) -> Pose2 {
    match rig.tag_position() {
        Some(tag) => {
            let d = tag - at.translation();
            Pose2::new(at.x, at.y, at.yaw + wrap_angle(d.y.atan2(d.x) - at.yaw))
        }
        None => at,
    }
}

/// Longest travel of one ladder step, m (the default robot's fastest step, 0.27 m at
/// PWM 180, stays just under it), and longest turn, rad.
const MAX_STEP_TRAVEL: f64 = 0.28;
/// See [`MAX_STEP_TRAVEL`].
const MAX_STEP_TURN: f64 = 0.4;
/// Longest sideways travel of one strafe step, m: across the line of sight, the tag
/// moves in the image by about this over its distance.
const MAX_STEP_SIDEWAYS: f64 = 0.18;
/// Longest turn of one forward or strafe step, rad.
const MAX_STEP_SIDE_TURN: f64 = 0.2;

/// A forward ladder whose tag is nearer than this, m, drives each pair backward first.
const BACK_FIRST_WITHIN: f64 = 0.8;

/// Shortest hold the step-length rule gives, s (the wheels' lag is about 0.1 s).
const MIN_HOLD: f64 = 0.25;

/// Off the ladder's start by more than this after a pair, the robot is brought back:
/// m, rad. A robot whose forth and back cancel never is, and its ladder is as before.
const HOME_TOLERANCE_M: f64 = 0.04;
/// See [`HOME_TOLERANCE_M`].
const HOME_TOLERANCE_RAD: f64 = 0.1;

/// Correction pulses per axis of the way home.
const HOME_PULSES: usize = 4;

/// PWM of the way home (above every deadband the ladder has seen), and the longest
/// pulse, s.
const HOME_PWM: i16 = 90;
/// See [`HOME_PWM`].
const HOME_MAX_PULSE: f64 = 0.6;

/// Bring the robot from `now` back near `home` (the ladder's start, both seen from
/// the tags) when it has drifted: turn first (the tag stays in view), then forward,
/// then sideways, in short pulses each measured from the tag. A way home that loses
/// the tag ends quietly: the next step's own check says so.
pub(super) fn return_home(
    rig: &mut dyn Rig,
    home: &Pose2,
    now: Pose2,
    k: usize,
) -> Result<(), CalibError> {
    let far = |p: &Pose2| {
        let d = p.between(home);
        d.translation().norm() > HOME_TOLERANCE_M || wrap_angle(d.yaw).abs() > HOME_TOLERANCE_RAD
    };
    if !far(&now) {
        return Ok(());
    }
    let mut now = now;
    for axis in [Axis::Rotate, Axis::Forward, Axis::Strafe] {
        let tol = match axis {
            Axis::Rotate => HOME_TOLERANCE_RAD,
            _ => HOME_TOLERANCE_M,
        };
        // Speed of a pulse: measured by the first, refined by each.
        let mut rate: Option<f64> = None;
        for _ in 0..HOME_PULSES {
            let off = axis.displacement(&now.between(home));
            if off.abs() <= 0.5 * tol {
                break;
            }
            let hold = match rate {
                Some(v) if v > 0.0 => (0.8 * off.abs() / v).clamp(0.05, HOME_MAX_PULSE),
                _ => 0.15,
            };
            let p = HOME_PWM * off.signum() as i16;
            let pat = axis.pattern();
            let on = rig.drive(WheelPwm(std::array::from_fn(|i| pat[i] * p)), hold)?;
            let Some(after) = rig.observe()? else {
                return Ok(());
            };
            let moved = axis.displacement(&now.between(&after)).abs();
            if on > 0.0 && moved > 0.0 {
                rate = Some(moved / on);
            }
            tracing::debug!(
                "{} ladder after step {}: way home, PWM {p} for {hold:.2} s moved {moved:.3}",
                axis.name(),
                k + 1
            );
            now = after;
        }
    }
    Ok(())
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
) -> Result<Step, CalibError> {
    let step = |what: &str| format!("{what} {} step {} (PWM {pwm})", axis.name(), k + 1);
    let before = rig.observe()?.ok_or_else(|| CalibError::NoTag {
        when: step("before"),
    })?;
    // Lossless: |pwm| ≤ 255 (checked by the caller).
    let p = pwm.round() as i16;
    let pat = axis.pattern();
    let on = drive_on(
        rig,
        WheelPwm(std::array::from_fn(|i| pat[i] * p)),
        hold,
        || step("during"),
    )?;
    let after = rig.observe()?.ok_or_else(|| CalibError::NoTag {
        when: step("after"),
    })?;
    let delta = before.between(&after);
    tracing::debug!(
        "{}: on {on:.2} s, from ({:.3}, {:.3}, {:.3}) to ({:.3}, {:.3}, {:.3})",
        step("ladder"),
        before.x,
        before.y,
        before.yaw,
        after.x,
        after.y,
        after.yaw
    );
    Ok(Step {
        measured: (
            axis.wheel_speed(kin, &delta, on),
            axis.displacement(&delta).abs(),
            twist_of_motion(&delta, on),
        ),
        after,
    })
}

/// Drive `pwm` for `hold` on `rig` and return the on-time it reports, which must be a
/// positive duration (`when` names the step in the error otherwise).
pub(super) fn drive_on(
    rig: &mut dyn Rig,
    pwm: WheelPwm,
    hold: f64,
    when: impl FnOnce() -> String,
) -> Result<f64, CalibError> {
    let on = rig.drive(pwm, hold)?;
    if !(on.is_finite() && on > 0.0) {
        return Err(CalibError::Rig {
            when: when(),
            message: format!("reported an on-time of {on} s"),
        });
    }
    Ok(on)
}

/// One measured ladder step.
struct Step {
    /// The wheel speed that explains the motion, the distance (or angle) moved along
    /// the axis, and the mean body twist.
    measured: (f64, f64, Twist),
    /// The pose seen after it.
    after: Pose2,
}

/// Where the constant body `twist` held for `duration` takes the robot, in its start
/// body frame: the SE(2) exponential, the inverse of [`twist_of_motion`].
#[cfg(test)]
pub(super) fn motion_of_twist(twist: &Twist, duration: f64) -> Pose2 {
    let (x, y, th) = (
        twist.vx * duration,
        twist.vy * duration,
        twist.wz * duration,
    );
    // (x, y) through V(th) = [a -b; b a].
    let (a, b) = if th.abs() < 1e-9 {
        (1.0 - th * th / 6.0, th / 2.0)
    } else {
        (th.sin() / th, (1.0 - th.cos()) / th)
    };
    Pose2::new(a * x - b * y, b * x + a * y, th)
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
