//! The check drive: after the wheel fit, the fitted model is asked for the cruising
//! speed forward, backward, left and right in front of the tag, each move measured
//! from the tag at rest before and after, and the base's errors per m/s
//! asked for ([`BodyCalib`]) are what the motor model undoes.
//!
//! What it cannot see: a tag seen nearly head-on gives its orientation to a degree or
//! two, and with a bias where the lens is not what `calib/camera.toml` says (fx and fy
//! 2 % apart tilt it by 2-4 degrees, more the further the tag). A move towards the tag
//! then seems to turn by the change of that bias. The tag's centre alone cannot tell a
//! turn from a sideways drift, and from two distances the base's own variation from
//! one move to the next (a rug's edge, the wheels' lag) swamps the difference
//! (measured: docs/benchmarks.md, "The camera's aspect and the check drive"): the
//! check trusts the camera's calibration, as the ladder does.

use super::ladder::{drive_on, face_tag, return_home, twist_of_motion, Axis};
use super::*;
use crate::drive::{BodyCalib, MotorModel};
use crate::geometry::Pose2;
use crate::msg::Twist;
use nalgebra::Vector3;

/// Travel of one forward or backward move, m: long enough that the tag's pose noise
/// is a few per cent of what is measured, short enough that a base curving 1 rad/m
/// keeps its tag in view.
const CHECK_TRAVEL: f64 = 0.2;
/// Travel of one sideways move, m (the tag moves across the view).
const CHECK_SIDEWAYS: f64 = 0.15;
/// Rounds of the four moves; each way's column is the mean of its moves.
const CHECK_ROUNDS: usize = 2;

/// Observations (each the median of a few frames) whose median places the robot
/// before and after a move: a head-on tag's orientation varies by a degree or two
/// from frame to frame, 0.1-0.2 rad/m over a move; the median of this many brings it
/// to a few hundredths.
const CHECK_LOOKS: usize = 4;

/// One measured move of the check drive.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CheckMove {
    /// The axis driven ([`Axis::Forward`] or [`Axis::Strafe`]).
    pub axis: Axis,
    /// The command along it, m/s, signed (what the model expected to make of it, after
    /// lifting and desaturation).
    pub asked: f64,
    /// How long the PWM was on, s.
    pub on: f64,
    /// The robot's pose at rest before and after, as the rig observes it.
    pub before: Pose2,
    /// See [`CheckMove::before`].
    pub after: Pose2,
}

impl CheckMove {
    /// The body twist that explains the poses (SE(2) logarithm over the on-time).
    pub fn made(&self) -> Twist {
        twist_of_motion(&self.before.between(&self.after), self.on)
    }
}

/// The median of [`CHECK_LOOKS`] observations, `None` when fewer than half saw a tag.
fn look(rig: &mut dyn Rig) -> Result<Option<Pose2>, CalibError> {
    let mut seen = Vec::with_capacity(CHECK_LOOKS);
    for _ in 0..CHECK_LOOKS {
        if let Some(p) = rig.observe()? {
            seen.push(p);
        }
    }
    if 2 * seen.len() < CHECK_LOOKS {
        return Ok(None);
    }
    Ok(median_pose(&seen))
}

/// Drive the check on `rig` at `speed` through the motor model of `calib` (without
/// any `[body]` it has): [`CHECK_ROUNDS`] rounds of forward and back, then left and
/// right, from where the robot stands turned to face its tag (the ladder's start: the
/// spot was chosen for its moves, which these do not exceed), each pair followed by
/// the ladder's way home; returns the fitted errors and the moves.
pub fn check_drive(
    rig: &mut dyn Rig,
    drive: &DriveParams,
    calib: &MotorCalib,
    speed: f64,
) -> Result<(BodyCalib, Vec<CheckMove>), CalibError> {
    if !(speed.is_finite() && speed > 0.0) {
        return Err(CalibError::Invalid {
            key: "speed",
            message: format!("the check drive needs a positive speed (m/s), got {speed}"),
        });
    }
    let model = MotorModel::new(
        drive,
        &MotorCalib {
            body: None,
            ..*calib
        },
    );
    let start = look(rig)?.ok_or_else(|| CalibError::NoTag {
        when: "before the check drive".into(),
    })?;
    let (home, near) = face_tag(rig, start)?;
    let mut moves = Vec::with_capacity(4 * CHECK_ROUNDS);
    for round in 0..CHECK_ROUNDS {
        for axis in [Axis::Forward, Axis::Strafe] {
            let (travel, order) = match axis {
                Axis::Forward if near => (CHECK_TRAVEL, [-1.0, 1.0]),
                Axis::Forward => (CHECK_TRAVEL, [1.0, -1.0]),
                _ => (CHECK_SIDEWAYS, [1.0, -1.0]),
            };
            let mut end = home;
            for sign in order {
                let m = check_move(rig, &model, axis, sign * speed, travel)?;
                let made = m.made();
                tracing::debug!(
                    "check drive round {}: {} {:+.3} m/s for {:.2} s made ({:+.4}, {:+.4}, {:+.4})",
                    round + 1,
                    axis.name(),
                    m.asked,
                    m.on,
                    made.vx,
                    made.vy,
                    made.wz
                );
                end = m.after;
                moves.push(m);
            }
            return_home(rig, &home, end, round)?;
        }
    }
    Ok((fit_body(&moves, speed)?, moves))
}

/// One move: look, drive the model's PWM for `travel` at `asked` m/s, look.
fn check_move(
    rig: &mut dyn Rig,
    model: &MotorModel,
    axis: Axis,
    asked: f64,
    travel: f64,
) -> Result<CheckMove, CalibError> {
    let twist = match axis {
        Axis::Forward => Twist::new(asked, 0.0, 0.0),
        _ => Twist::new(0.0, asked, 0.0),
    };
    let cmd = model.command(&twist);
    let asked = match axis {
        Axis::Forward => cmd.expected.vx,
        _ => cmd.expected.vy,
    };
    let what = |when: &str| {
        format!(
            "{when} the check drive's {} {} move",
            if twist.vx + twist.vy > 0.0 { "+" } else { "-" },
            axis.name()
        )
    };
    if asked == 0.0 || !asked.is_finite() {
        return Err(CalibError::Rig {
            when: what("planning"),
            message: format!("the fitted model makes no motion of {twist:?}"),
        });
    }
    let before = look(rig)?.ok_or_else(|| CalibError::NoTag {
        when: what("before"),
    })?;
    let on = drive_on(rig, cmd.pwm, travel / asked.abs(), || what("during"))?;
    let after = look(rig)?.ok_or_else(|| CalibError::NoTag {
        when: what("after"),
    })?;
    Ok(CheckMove {
        axis,
        asked,
        on,
        before,
        after,
    })
}

/// The errors per m/s asked for from the moves: for each way (forward, backward,
/// left, right), the mean over its moves of the twist the poses say, divided by the
/// signed command. Every way must have a move; the result must pass
/// [`BodyCalib::validate`] (else the check drive, not the base, is what went wrong:
/// nothing is written).
pub fn fit_body(moves: &[CheckMove], speed: f64) -> Result<BodyCalib, CalibError> {
    const WAYS: [&str; 4] = ["forward", "backward", "left", "right"];
    let way = |m: &CheckMove| match (m.axis, m.asked >= 0.0) {
        (Axis::Forward, true) => Some(0),
        (Axis::Forward, false) => Some(1),
        (Axis::Strafe, true) => Some(2),
        (Axis::Strafe, false) => Some(3),
        (Axis::Rotate, _) => None,
    };
    let mut cols = [[0.0; 3]; 4];
    for (k, col) in cols.iter_mut().enumerate() {
        let mut sum = Vector3::zeros();
        let mut n = 0usize;
        for m in moves.iter().filter(|m| way(m) == Some(k)) {
            if !(m.asked.is_finite() && m.asked != 0.0 && m.on.is_finite() && m.on > 0.0) {
                continue;
            }
            let t = m.made();
            sum += Vector3::new(t.vx, t.vy, t.wz) / m.asked;
            n += 1;
        }
        if n == 0 {
            return Err(CalibError::Rig {
                when: "fitting the check drive".into(),
                message: format!("no {} move was measured", WAYS[k]),
            });
        }
        *col = (sum / n as f64).into();
    }
    let body = BodyCalib {
        forward: cols[0],
        backward: cols[1],
        left: cols[2],
        right: cols[3],
        speed,
    };
    body.validate()
        .map_err(|field| CalibError::Implausible { field })?;
    Ok(body)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibration::ladder::motion_of_twist;

    /// A move on a base whose twist per m/s asked for is `col`, from `before`.
    fn mv(axis: Axis, asked: f64, col: [f64; 3], before: Pose2) -> CheckMove {
        let on = 0.8;
        let t = Twist::new(col[0] * asked, col[1] * asked, col[2] * asked);
        CheckMove {
            axis,
            asked,
            on,
            before,
            after: before.compose(&motion_of_twist(&t, on)),
        }
    }

    const BASE: [[f64; 3]; 4] = [
        [0.98, -0.04, -0.45],
        [1.01, -0.02, -0.30],
        [0.02, 0.88, 0.15],
        [0.03, 0.91, 0.05],
    ];

    fn moves() -> Vec<CheckMove> {
        let mut out = Vec::new();
        for x in [0.7, 0.95] {
            let at = Pose2::new(x, 1.5, std::f64::consts::PI);
            for (axis, asked, col) in [
                (Axis::Forward, 0.25, BASE[0]),
                (Axis::Forward, -0.25, BASE[1]),
                (Axis::Strafe, 0.25, BASE[2]),
                (Axis::Strafe, -0.25, BASE[3]),
            ] {
                out.push(mv(axis, asked, col, at));
            }
        }
        out
    }

    #[test]
    fn each_way_is_what_its_moves_made_per_m_s_asked_for() {
        let b = fit_body(&moves(), 0.25).unwrap();
        for (got, want) in [b.forward, b.backward, b.left, b.right].iter().zip(BASE) {
            assert!(
                got.iter().zip(want).all(|(a, w)| (a - w).abs() < 1e-9),
                "{got:?} for {want:?}"
            );
        }
        assert_eq!(b.speed, 0.25);
        // Two moves of a way that differ: their mean.
        let mut two = moves();
        two[4] = mv(
            Axis::Forward,
            0.25,
            [1.0, 0.0, -0.25],
            Pose2::new(0.95, 1.5, 3.1),
        );
        let b = fit_body(&two, 0.25).unwrap();
        assert!((b.forward[2] - (-0.35)).abs() < 1e-9, "{:?}", b.forward);
    }

    #[test]
    fn the_model_then_undoes_it() {
        let b = fit_body(&moves(), 0.25).unwrap();
        // A forward request is asked for turning left, and the base then goes straight.
        let u = b.command_for([0.25, 0.0, 0.0]).unwrap();
        assert!(u[2] > 0.1, "{u:?}");
        let m = b.motion(u);
        assert!(m
            .iter()
            .zip([0.25, 0.0, 0.0])
            .all(|(a, w)| (a - w).abs() < 1e-12));
        // The exponential and the logarithm are each other's inverse.
        let t = Twist::new(0.2, -0.03, 0.4);
        let back = twist_of_motion(&motion_of_twist(&t, 0.9), 0.9);
        assert!((back.vx - t.vx).abs() + (back.vy - t.vy).abs() + (back.wz - t.wz).abs() < 1e-12);
    }

    #[test]
    fn a_missing_way_or_a_check_beyond_belief_is_refused() {
        let all = moves();
        let forward_only: Vec<CheckMove> = all
            .iter()
            .filter(|m| m.axis == Axis::Forward && m.asked > 0.0)
            .copied()
            .collect();
        let e = fit_body(&forward_only, 0.25).unwrap_err();
        assert!(e.to_string().contains("no backward move"), "{e}");
        // Strafing left at 40 % of what was asked for: not a base the wheel fit came near.
        let mut slow = all.clone();
        for m in slow
            .iter_mut()
            .filter(|m| m.axis == Axis::Strafe && m.asked > 0.0)
        {
            *m = mv(Axis::Strafe, 0.25, [0.0, 0.4, 0.0], m.before);
        }
        let e = fit_body(&slow, 0.25).unwrap_err().to_string();
        assert!(e.contains("body.left") && e.contains("0.4"), "{e}");
    }
}
