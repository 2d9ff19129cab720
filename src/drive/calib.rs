//! The motor calibration file `calib/motors.toml`: per-wheel gain and deadband with the
//! per-axis roller efficiencies (`[wheels]`), the per-axis summary (`[forward]`,
//! `[strafe]`, `[rotate]`, all a file from before per-wheel calibration has), the
//! body's own errors at cruising speed (`[body]`) and the follower's PID gains;
//! parsed with located, validated errors.

use super::motor::PWM_MAX;
use super::DriveError;
use crate::control::PidGains;
use crate::settings::{load_toml, parse_validated, FieldError};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// One motion axis (forward, strafe or rotate) as the calibration identified it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AxisCalib {
    /// Wheel angular speed per PWM unit above the deadband, rad/s per PWM.
    pub gain: f64,
    /// PWM below which the wheels do not turn.
    pub deadband: f64,
    /// RMS residual of the least-squares fit, wheel rad/s (0 when not measured).
    #[serde(default)]
    pub residual: f64,
}

/// One wheel's motor as the calibration identified it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WheelCalib {
    /// Forward-equivalent wheel speed per PWM unit above the deadband, rad/s per PWM:
    /// the wheel speed that explains the body's forward motion (forward roller slip
    /// included), so `[wheels]` alone inverts a forward command exactly.
    pub gain: f64,
    /// PWM magnitude below which this wheel does not turn.
    pub deadband: f64,
    /// Turning backwards, when fitted apart: a motor and gearbox are rarely as strong
    /// one way as the other. Absent (a file from before): the same line both ways.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reverse: Option<WheelLine>,
}

/// One way of one wheel: speed `gain × (|pwm| - deadband)` above its deadband.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WheelLine {
    /// Wheel speed per PWM unit above the deadband, rad/s per PWM.
    pub gain: f64,
    /// PWM magnitude below which the wheel does not turn this way.
    pub deadband: f64,
}

impl WheelCalib {
    /// (gain, deadband) for turning forward (`true`) or backward.
    pub fn line(&self, forward: bool) -> (f64, f64) {
        match (forward, self.reverse) {
            (false, Some(r)) => (r.gain, r.deadband),
            _ => (self.gain, self.deadband),
        }
    }

    /// The curve for turning forward (`true`) or backward, with the wheels' shared
    /// `curvature` ([`WheelsCalib::curvature`]).
    pub fn curve(&self, forward: bool, curvature: f64) -> WheelCurve {
        let (gain, deadband) = self.line(forward);
        WheelCurve {
            gain,
            deadband,
            curvature,
        }
    }
}

/// One way of one wheel as a curve: speed `gain × x × (1 − curvature × x / span)` for
/// `x = |pwm| − deadband` above the deadband, `span = 255 − deadband`. Curvature 0 is
/// the straight line; a motor whose speed flattens towards full PWM (back-EMF, a
/// sagging supply) bends below it, by `curvature` of the line's speed at full PWM.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WheelCurve {
    /// Slope at the deadband, rad/s per PWM.
    pub gain: f64,
    /// PWM magnitude below which the wheel does not turn.
    pub deadband: f64,
    /// Fraction of the line's full-PWM speed the curve has lost there, in
    /// [0, [`MAX_CURVATURE`]] (below 0.5 the curve rises all the way to 255).
    pub curvature: f64,
}

/// Largest curvature: at 0.5 the curve would stop rising at full PWM.
pub const MAX_CURVATURE: f64 = 0.45;

impl WheelCurve {
    /// PWM above the deadband to full PWM.
    pub fn span(&self) -> f64 {
        (PWM_MAX - self.deadband).max(1.0)
    }

    /// Wheel speed magnitude (rad/s) at PWM magnitude `pwm`: 0 inside the deadband.
    pub fn speed(&self, pwm: f64) -> f64 {
        let x = (pwm.abs().min(PWM_MAX) - self.deadband).max(0.0);
        self.gain * x * (1.0 - self.curvature * x / self.span())
    }

    /// Speed magnitude at full PWM, rad/s.
    pub fn top_speed(&self) -> f64 {
        self.speed(PWM_MAX)
    }

    /// PWM above the deadband that turns the wheel at `speed` (magnitude, rad/s): the
    /// curve inverted, capped at full PWM. The root is written without dividing by
    /// the curvature, so a straight line is `speed / gain` exactly.
    pub fn excess_for(&self, speed: f64) -> f64 {
        let w = speed.abs();
        let disc = (1.0 - 4.0 * self.curvature * w / (self.gain * self.span())).max(0.0);
        (2.0 * w / (self.gain * (1.0 + disc.sqrt()))).min(self.span())
    }
}

/// Per-wheel calibration: four motors that differ (gain and deadband each), and how
/// much of the kinematic strafe and yaw the rollers deliver relative to forward. A
/// per-axis calibration cannot represent a wheel that is faster than its neighbours,
/// which makes a commanded straight line curve.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WheelsCalib {
    /// Front left.
    pub fl: WheelCalib,
    /// Front right.
    pub fr: WheelCalib,
    /// Back left.
    pub bl: WheelCalib,
    /// Back right.
    pub br: WheelCalib,
    /// Body strafe speed per kinematic strafe speed, relative to forward (mecanum
    /// rollers slip more sideways).
    pub strafe: f64,
    /// Body yaw rate per kinematic yaw rate, relative to forward.
    pub rotate: f64,
    /// RMS misfit of the joint fit, body speed at the wheel expressed as wheel rad/s.
    #[serde(default)]
    pub residual: f64,
    /// How the wheels' speed flattens towards full PWM, shared by the four
    /// ([`WheelCurve::curvature`]); 0 or absent (a file from before): straight lines.
    #[serde(default)]
    pub curvature: f64,
}

impl WheelsCalib {
    /// The wheels in the crate's order FL, FR, BL, BR.
    pub fn to_array(&self) -> [WheelCalib; 4] {
        [self.fl, self.fr, self.bl, self.br]
    }

    /// The per-axis summary of these wheels: mean gain times the axis' efficiency,
    /// mean deadband (what a per-axis model would use).
    pub fn axes(&self) -> [AxisCalib; 3] {
        let w = self.to_array();
        let gain = w.iter().map(|w| w.gain).sum::<f64>() / 4.0;
        let deadband = w.iter().map(|w| w.deadband).sum::<f64>() / 4.0;
        [1.0, self.strafe, self.rotate].map(|e| AxisCalib {
            gain: gain * e,
            deadband,
            residual: self.residual,
        })
    }
}

/// The base's own errors at cruising speed, as `roomba calibrate`'s check drive
/// measured them after the wheel fit: for each way of each translation axis, the body
/// twist the base made per m/s the fitted model was asked for (vx m/s, vy m/s, wz
/// rad/s per m/s). The wheel fit gets each wheel within a few per cent; what those
/// few per cent do together (a base that curves 0.3 rad per metre, or crabs as it
/// strafes) is what a robot driving blind along a wall cannot afford, and is measured
/// here directly. An exact base is `forward = backward = [1, 0, 0]`, `left = right =
/// [0, 1, 0]`; the motor model asks for the command whose motion is the request.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BodyCalib {
    /// Per m/s asked for forward (+x).
    pub forward: [f64; 3],
    /// Per m/s asked for backward (-x), signed as a forward command's: an exact base
    /// gives `[1, 0, 0]` here too.
    pub backward: [f64; 3],
    /// Per m/s asked for to the left (+y).
    pub left: [f64; 3],
    /// Per m/s asked for to the right (-y), signed as a left command's.
    pub right: [f64; 3],
    /// The speed the check drove at, m/s.
    pub speed: f64,
}

impl BodyCalib {
    /// The exact base: motion as asked.
    pub const EXACT: BodyCalib = BodyCalib {
        forward: [1.0, 0.0, 0.0],
        backward: [1.0, 0.0, 0.0],
        left: [0.0, 1.0, 0.0],
        right: [0.0, 1.0, 0.0],
        speed: 0.0,
    };

    /// The motion (vx, vy, wz) the base makes for the command `u` (vx, vy, wz): each
    /// translation axis' column for the way it is driven; the yaw as commanded (the
    /// rotate efficiency already holds the turn in place).
    pub fn motion(&self, u: [f64; 3]) -> [f64; 3] {
        let cx = if u[0] >= 0.0 {
            self.forward
        } else {
            self.backward
        };
        let cy = if u[1] >= 0.0 { self.left } else { self.right };
        std::array::from_fn(|k| cx[k] * u[0] + cy[k] * u[1] + if k == 2 { u[2] } else { 0.0 })
    }

    /// The command whose [`BodyCalib::motion`] is `want`; `None` only where a
    /// translation block is singular (a validated file never is). The motion is linear
    /// in each quadrant of the command (the columns of the ways it goes) and
    /// continuous across them, so the command is the solution of the quadrant it
    /// lands in: `want`'s own first (a near-exact base's), then the others.
    pub fn command_for(&self, want: [f64; 3]) -> Option<[f64; 3]> {
        let solve = |sx: bool, sy: bool| -> Option<[f64; 3]> {
            let cx = if sx { self.forward } else { self.backward };
            let cy = if sy { self.left } else { self.right };
            let det = cx[0] * cy[1] - cy[0] * cx[1];
            if det.is_nan() || det.abs() <= 1e-9 {
                return None;
            }
            let ux = (want[0] * cy[1] - cy[0] * want[1]) / det;
            let uy = (cx[0] * want[1] - want[0] * cx[1]) / det;
            Some([ux, uy, want[2] - cx[2] * ux - cy[2] * uy])
        };
        let (sx, sy) = (want[0] >= 0.0, want[1] >= 0.0);
        let mut first = None;
        for (qx, qy) in [(sx, sy), (!sx, sy), (sx, !sy), (!sx, !sy)] {
            let u = solve(qx, qy)?;
            if (u[0] >= 0.0) == qx && (u[1] >= 0.0) == qy {
                return Some(u);
            }
            first.get_or_insert(u);
        }
        // Only at a quadrant's edge, within rounding of it.
        first
    }
}

/// A `[body]` speed along the axis driven outside this, per m/s asked for, is not a
/// base the wheel fit came near but a failed check.
pub const BODY_ALONG_RANGE: std::ops::RangeInclusive<f64> = 0.5..=1.5;
/// Largest `[body]` motion across the axis driven, m/s per m/s (a 19 degree crab).
pub const BODY_MAX_ACROSS: f64 = 0.35;
/// Largest `[body]` turn per metre driven, rad/m.
pub const BODY_MAX_YAW: f64 = 2.0;

impl BodyCalib {
    /// Check every value; the error names `body.<key>` and what was expected.
    pub fn validate(&self) -> Result<(), FieldError> {
        if !(self.speed.is_finite() && self.speed > 0.0 && self.speed <= 2.0) {
            return Err(FieldError::new(
                "body.speed",
                format!("must be a speed in (0, 2] (m/s), got {}", self.speed),
            ));
        }
        for (name, col, along) in [
            ("forward", self.forward, 0),
            ("backward", self.backward, 0),
            ("left", self.left, 1),
            ("right", self.right, 1),
        ] {
            let key = format!("body.{name}");
            if !col.iter().all(|v| v.is_finite()) {
                return Err(FieldError::new(
                    key,
                    format!("must be three finite numbers [vx, vy, wz], got {col:?}"),
                ));
            }
            if !BODY_ALONG_RANGE.contains(&col[along]) {
                return Err(FieldError::new(
                    key,
                    format!(
                        "its speed along the axis must be in [{}, {}] per m/s asked for, got {} ({col:?})",
                        BODY_ALONG_RANGE.start(),
                        BODY_ALONG_RANGE.end(),
                        col[along]
                    ),
                ));
            }
            let across = col[1 - along];
            if across.abs() > BODY_MAX_ACROSS {
                return Err(FieldError::new(
                    key,
                    format!(
                        "its speed across the axis must be within +-{BODY_MAX_ACROSS} per m/s asked for, got {across} ({col:?})"
                    ),
                ));
            }
            if col[2].abs() > BODY_MAX_YAW {
                return Err(FieldError::new(
                    key,
                    format!(
                        "its turn must be within +-{BODY_MAX_YAW} rad per metre, got {} ({col:?})",
                        col[2]
                    ),
                ));
            }
        }
        Ok(())
    }
}

/// Roller efficiencies outside this range are not a slipping wheel but a failed fit.
const EFFICIENCY_RANGE: std::ops::RangeInclusive<f64> = 0.2..=1.5;

/// The follower's loop gains as tuned by the calibration.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PidCalib {
    /// Position loop: body velocity (m/s) per metre of error.
    pub position: PidGains,
    /// Heading loop: yaw rate (rad/s) per radian of error.
    pub heading: PidGains,
    /// Localization delay the gains were tuned for, s.
    #[serde(default)]
    pub delay: f64,
}

/// The whole file's values (whether they were measured is [`MotorCalibFile`]'s).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(from = "RawMotorCalib")]
pub struct MotorCalib {
    /// Driving along body x.
    pub forward: AxisCalib,
    /// Driving along body y.
    pub strafe: AxisCalib,
    /// Turning in place (gain in wheel rad/s per PWM, like the others).
    pub rotate: AxisCalib,
    /// Per-wheel motors; absent in a file written before per-wheel calibration, in
    /// which case the motor model blends the per-axis values (and a straight command
    /// curves as far as the wheels differ).
    #[serde(default)]
    pub wheels: Option<WheelsCalib>,
    /// The base's errors at cruising speed from the check drive; absent in a file
    /// written before it (the wheels alone then).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub body: Option<BodyCalib>,
    /// Follower gains; absent until `roomba calibrate` has tuned them.
    #[serde(default)]
    pub pid: Option<PidCalib>,
}

/// `calib/motors.toml` as written: the values and the `measured` key.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawMotorCalib {
    /// False in a placeholder file (the shipped one); absent means measured (a file
    /// written before the key existed was written by `roomba calibrate`).
    #[serde(default = "measured_when_absent")]
    measured: bool,
    /// As [`MotorCalib::forward`].
    forward: AxisCalib,
    /// As [`MotorCalib::strafe`].
    strafe: AxisCalib,
    /// As [`MotorCalib::rotate`].
    rotate: AxisCalib,
    /// As [`MotorCalib::wheels`].
    #[serde(default)]
    wheels: Option<WheelsCalib>,
    /// As [`MotorCalib::body`].
    #[serde(default)]
    body: Option<BodyCalib>,
    /// As [`MotorCalib::pid`].
    #[serde(default)]
    pid: Option<PidCalib>,
}

/// A file without `measured` predates the key, and only `roomba calibrate` wrote those.
fn measured_when_absent() -> bool {
    true
}

impl From<RawMotorCalib> for MotorCalib {
    fn from(r: RawMotorCalib) -> Self {
        Self {
            forward: r.forward,
            strafe: r.strafe,
            rotate: r.rotate,
            wheels: r.wheels,
            body: r.body,
            pid: r.pid,
        }
    }
}

/// A motor calibration file as loaded: its values and whether they were measured
/// (`measured = false` marks a placeholder, such as the shipped `calib/motors.toml`,
/// which `roomba run` refuses unless `--allow-uncalibrated`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotorCalibFile {
    /// The values.
    pub calib: MotorCalib,
    /// The file's `measured` key (true when absent).
    pub measured: bool,
}

impl Default for MotorCalib {
    /// A plausible uncalibrated MegaPi with TT-class gear motors: ~15 rad/s at full PWM
    /// and a deadband of ~16 % (the seed's motors stalled below that).
    fn default() -> Self {
        Self {
            forward: AxisCalib {
                gain: 0.07,
                deadband: 40.0,
                residual: 0.0,
            },
            strafe: AxisCalib {
                gain: 0.06,
                deadband: 45.0,
                residual: 0.0,
            },
            rotate: AxisCalib {
                gain: 0.065,
                deadband: 42.0,
                residual: 0.0,
            },
            wheels: None,
            body: None,
            pid: None,
        }
    }
}

/// Largest believable deadband: beyond this most of the PWM range would be dead.
const MAX_DEADBAND: f64 = 200.0;

impl MotorCalib {
    /// Read and validate `path`.
    pub fn load(path: &Path) -> Result<Self, DriveError> {
        Ok(load_toml(path, "motor calibration", |c: MotorCalib| {
            c.validate().map(|()| c)
        })?)
    }

    /// Read and validate `path`, with its `measured` key.
    pub fn load_file(path: &Path) -> Result<MotorCalibFile, DriveError> {
        Ok(load_toml(path, "motor calibration", |r: RawMotorCalib| {
            let calib = MotorCalib::from(r);
            calib.validate().map(|()| MotorCalibFile {
                calib,
                measured: r.measured,
            })
        })?)
    }

    /// Parse and validate `text` (reported against `path`).
    pub fn parse(text: &str, path: &Path) -> Result<Self, DriveError> {
        Ok(parse_validated(text, path, |c: MotorCalib| {
            c.validate().map(|()| c)
        })?)
    }

    /// Check every value; the error names the key and what was expected and found.
    pub fn validate(&self) -> Result<(), FieldError> {
        for (name, a) in [
            ("forward", &self.forward),
            ("strafe", &self.strafe),
            ("rotate", &self.rotate),
        ] {
            if !(a.gain.is_finite() && a.gain > 0.0) {
                return Err(FieldError::new(
                    format!("{name}.gain"),
                    format!("must be a positive number (rad/s per PWM), got {}", a.gain),
                ));
            }
            if !(a.deadband.is_finite() && (0.0..=MAX_DEADBAND).contains(&a.deadband)) {
                return Err(FieldError::new(
                    format!("{name}.deadband"),
                    format!(
                        "must be a number in [0, {MAX_DEADBAND}] (PWM), got {}",
                        a.deadband
                    ),
                ));
            }
            if !(a.residual.is_finite() && a.residual >= 0.0) {
                return Err(FieldError::new(
                    format!("{name}.residual"),
                    format!("must be a non-negative number (rad/s), got {}", a.residual),
                ));
            }
        }
        if let Some(w) = &self.wheels {
            let names = ["fl", "fr", "bl", "br"];
            for (name, c) in names.iter().zip(w.to_array()) {
                if !(c.gain.is_finite() && c.gain > 0.0) {
                    return Err(FieldError::new(
                        format!("wheels.{name}.gain"),
                        format!("must be a positive number (rad/s per PWM), got {}", c.gain),
                    ));
                }
                if !(c.deadband.is_finite() && (0.0..=MAX_DEADBAND).contains(&c.deadband)) {
                    return Err(FieldError::new(
                        format!("wheels.{name}.deadband"),
                        format!(
                            "must be a number in [0, {MAX_DEADBAND}] (PWM), got {}",
                            c.deadband
                        ),
                    ));
                }
                if let Some(r) = c.reverse {
                    if !(r.gain.is_finite() && r.gain > 0.0) {
                        return Err(FieldError::new(
                            format!("wheels.{name}.reverse.gain"),
                            format!("must be a positive number (rad/s per PWM), got {}", r.gain),
                        ));
                    }
                    if !(r.deadband.is_finite() && (0.0..=MAX_DEADBAND).contains(&r.deadband)) {
                        return Err(FieldError::new(
                            format!("wheels.{name}.reverse.deadband"),
                            format!(
                                "must be a number in [0, {MAX_DEADBAND}] (PWM), got {}",
                                r.deadband
                            ),
                        ));
                    }
                }
            }
            for (name, e) in [("strafe", w.strafe), ("rotate", w.rotate)] {
                if !(e.is_finite() && EFFICIENCY_RANGE.contains(&e)) {
                    return Err(FieldError::new(
                        format!("wheels.{name}"),
                        format!(
                            "must be an efficiency in [{}, {}] (relative to forward), got {e}",
                            EFFICIENCY_RANGE.start(),
                            EFFICIENCY_RANGE.end()
                        ),
                    ));
                }
            }
            if !(w.residual.is_finite() && w.residual >= 0.0) {
                return Err(FieldError::new(
                    "wheels.residual",
                    format!("must be a non-negative number (rad/s), got {}", w.residual),
                ));
            }
            if !(w.curvature.is_finite() && (0.0..=MAX_CURVATURE).contains(&w.curvature)) {
                return Err(FieldError::new(
                    "wheels.curvature",
                    format!(
                        "must be a number in [0, {MAX_CURVATURE}] (fraction of the line's speed at full PWM), got {}",
                        w.curvature
                    ),
                ));
            }
        }
        if let Some(b) = &self.body {
            b.validate()?;
        }
        if let Some(p) = &self.pid {
            for (name, g) in [("position", &p.position), ("heading", &p.heading)] {
                if !g.is_valid() {
                    return Err(FieldError::new(
                        format!("pid.{name}"),
                        format!("gains must be finite and non-negative, got {g:?}"),
                    ));
                }
            }
            if !(p.delay.is_finite() && p.delay >= 0.0) {
                return Err(FieldError::new(
                    "pid.delay",
                    format!("must be a non-negative number (s), got {}", p.delay),
                ));
            }
        }
        Ok(())
    }

    /// The text of a measured calibration's file (`measured = true`: this is what
    /// `roomba calibrate` writes), with a header saying what wrote it.
    pub fn to_toml(&self, header: &str) -> Result<String, DriveError> {
        let body = toml::to_string(self).map_err(|e| DriveError::CalibWrite {
            message: e.to_string(),
        })?;
        let mut out = String::new();
        for line in header.lines() {
            out.push_str("# ");
            out.push_str(line);
            out.push('\n');
        }
        out.push_str("# gain: wheel rad/s per PWM above the deadband; deadband: PWM;\n");
        out.push_str("# residual: RMS fit residual, wheel rad/s. [wheels]: per wheel (used by\n");
        out.push_str(
            "# the motor model when present), strafe/rotate: roller efficiency vs forward;\n",
        );
        out.push_str("# [forward] [strafe] [rotate]: the per-axis summary.\n");
        out.push_str("measured = true\n\n");
        out.push_str(&body);
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_through_toml() {
        let c = MotorCalib {
            pid: Some(PidCalib {
                position: PidGains::new(1.5, 0.1, 0.0),
                heading: PidGains::new(2.0, 0.0, 0.1),
                delay: 0.9,
            }),
            ..MotorCalib::default()
        };
        let text = c.to_toml("test").unwrap();
        assert_eq!(MotorCalib::parse(&text, Path::new("m.toml")).unwrap(), c);
    }

    #[test]
    fn errors_name_key_and_line() {
        let text = "[forward]\ngain = 0.07\ndeadband = -3\n[strafe]\ngain = 0.06\ndeadband = 45\n[rotate]\ngain = 0.06\ndeadband = 45\n";
        let e = MotorCalib::parse(text, Path::new("m.toml")).unwrap_err();
        let s = e.to_string();
        assert!(
            s.contains("m.toml:3") && s.contains("forward.deadband") && s.contains("-3"),
            "{s}"
        );
        let e = MotorCalib::parse("[forward]\ngain = 1\n", Path::new("m.toml")).unwrap_err();
        assert!(e.to_string().contains("m.toml"), "{e}");
    }

    /// A base that curves right going forward and crabs strafing left.
    const BODY: BodyCalib = BodyCalib {
        forward: [0.97, -0.03, -0.31],
        backward: [1.02, 0.01, -0.12],
        left: [0.08, 0.91, 0.05],
        right: [0.02, 0.95, -0.2],
        speed: 0.25,
    };

    #[test]
    fn body_round_trip_and_errors() {
        let c = MotorCalib {
            body: Some(BODY),
            ..MotorCalib::default()
        };
        let text = c.to_toml("test").unwrap();
        assert!(text.contains("[body]"), "{text}");
        assert_eq!(MotorCalib::parse(&text, Path::new("m.toml")).unwrap(), c);
        // A file from before the check drive reads, without one.
        let plain = MotorCalib::default().to_toml("test").unwrap();
        assert!(!plain.contains("[body]"));
        assert_eq!(
            MotorCalib::parse(&plain, Path::new("m.toml")).unwrap().body,
            None
        );
        for (from, to, key, what) in [
            (
                "left = [0.08, 0.91, 0.05]",
                "left = [0.08, 0.41, 0.05]",
                "body.left",
                "0.41",
            ),
            (
                "forward = [0.97, -0.03, -0.31]",
                "forward = [0.97, -0.5, -0.31]",
                "body.forward",
                "-0.5",
            ),
            (
                "right = [0.02, 0.95, -0.2]",
                "right = [0.02, 0.95, -2.5]",
                "body.right",
                "-2.5",
            ),
            ("speed = 0.25", "speed = 0.0", "body.speed", "0"),
        ] {
            assert!(text.contains(from), "{from} in {text}");
            let e = MotorCalib::parse(&text.replace(from, to), Path::new("m.toml")).unwrap_err();
            let e = e.to_string();
            assert!(e.contains(key) && e.contains(what), "{to}: {e}");
        }
        let short = text.replace("left = [0.08, 0.91, 0.05]", "left = [0.08, 0.91]");
        assert!(MotorCalib::parse(&short, Path::new("m.toml")).is_err());
    }

    proptest::proptest! {
        #[test]
        fn a_body_command_makes_the_motion_asked_for(
            vx in -0.4f64..0.4, vy in -0.4f64..0.4, wz in -2.0f64..2.0,
        ) {
            let want = [vx, vy, wz];
            let u = BODY.command_for(want).unwrap();
            let got = BODY.motion(u);
            for k in 0..3 {
                proptest::prop_assert!((got[k] - want[k]).abs() < 1e-9, "{want:?} -> {u:?} -> {got:?}");
            }
            // The exact base asks for what it is asked for.
            proptest::prop_assert_eq!(BodyCalib::EXACT.command_for(want).unwrap(), want);
        }
    }

    #[test]
    fn per_wheel_round_trip_and_errors() {
        let w = WheelCalib {
            gain: 0.06,
            deadband: 44.0,
            reverse: None,
        };
        let fr = WheelCalib {
            gain: 0.0712,
            reverse: Some(WheelLine {
                gain: 0.0655,
                deadband: 47.5,
            }),
            ..w
        };
        assert_eq!(fr.line(true), (0.0712, 44.0));
        assert_eq!(fr.line(false), (0.0655, 47.5));
        assert_eq!(
            w.line(false),
            (0.06, 44.0),
            "no reverse line: the same both ways"
        );
        let c = MotorCalib {
            wheels: Some(WheelsCalib {
                fl: w,
                fr,
                bl: w,
                br: w,
                strafe: 0.93,
                rotate: 0.97,
                residual: 0.1,
                curvature: 0.12,
            }),
            ..MotorCalib::default()
        };
        let text = c.to_toml("test").unwrap();
        assert_eq!(MotorCalib::parse(&text, Path::new("m.toml")).unwrap(), c);
        let axes = c.wheels.unwrap().axes();
        assert!((axes[0].gain - 0.0628).abs() < 1e-12);
        assert!((axes[1].gain - 0.0628 * 0.93).abs() < 1e-12);
        let bad = text.replace("strafe = 0.93", "strafe = 3.0");
        let e = MotorCalib::parse(&bad, Path::new("m.toml")).unwrap_err();
        assert!(e.to_string().contains("wheels.strafe"), "{e}");
        let bad = text.replace("gain = 0.0712", "gain = -0.0712");
        let e = MotorCalib::parse(&bad, Path::new("m.toml")).unwrap_err();
        assert!(e.to_string().contains("wheels.fr.gain"), "{e}");
        let bad = text.replace("curvature = 0.12", "curvature = 0.6");
        let e = MotorCalib::parse(&bad, Path::new("m.toml")).unwrap_err();
        assert!(e.to_string().contains("wheels.curvature"), "{e}");
        let old = text.replace("curvature = 0.12\n", "");
        assert_eq!(
            MotorCalib::parse(&old, Path::new("m.toml"))
                .unwrap()
                .wheels
                .unwrap()
                .curvature,
            0.0,
            "a file from before the key: straight lines"
        );
        let bad = text.replace("deadband = 47.5", "deadband = 300.0");
        let e = MotorCalib::parse(&bad, Path::new("m.toml")).unwrap_err();
        assert!(e.to_string().contains("wheels.fr.reverse.deadband"), "{e}");
    }

    #[test]
    fn a_curve_is_inverted_exactly_and_a_straight_one_is_the_line() {
        let line = WheelCurve {
            gain: 0.06,
            deadband: 44.0,
            curvature: 0.0,
        };
        assert_eq!(line.speed(30.0), 0.0, "inside the deadband");
        assert!((line.speed(144.0) - 6.0).abs() < 1e-12);
        assert!((line.excess_for(6.0) - 100.0).abs() < 1e-12);
        assert!((line.excess_for(-6.0) - 100.0).abs() < 1e-12);
        let bent = WheelCurve {
            curvature: 0.2,
            ..line
        };
        // At full PWM the curve has lost `curvature` of the line's speed.
        assert!((bent.top_speed() - 0.8 * line.top_speed()).abs() < 1e-12);
        for pwm in [50.0, 90.0, 140.0, 200.0, 255.0] {
            let w = bent.speed(pwm);
            assert!(w < line.speed(pwm), "{pwm}: below the line");
            let back = bent.deadband + bent.excess_for(w);
            assert!((back - pwm).abs() < 1e-9, "{pwm} -> {w} -> {back}");
        }
        // Faster than the top: capped at full PWM.
        assert!((bent.deadband + bent.excess_for(100.0) - 255.0).abs() < 1e-12);
    }

    #[test]
    fn shipped_default_file_is_valid_and_says_it_is_a_placeholder() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("calib/motors.toml");
        MotorCalib::load(&path).unwrap();
        assert!(!MotorCalib::load_file(&path).unwrap().measured);
    }

    #[test]
    fn measured_is_written_true_and_absent_means_measured() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.toml");
        let text = MotorCalib::default().to_toml("test").unwrap();
        std::fs::write(&path, &text).unwrap();
        assert!(MotorCalib::load_file(&path).unwrap().measured);
        let old = text.replace("measured = true\n", "");
        assert_ne!(old, text);
        std::fs::write(&path, &old).unwrap();
        assert!(MotorCalib::load_file(&path).unwrap().measured);
        std::fs::write(&path, text.replace("measured = true", "measured = false")).unwrap();
        let f = MotorCalib::load_file(&path).unwrap();
        assert!(!f.measured);
        assert_eq!(f.calib, MotorCalib::default());
        let e =
            MotorCalib::parse(&text.replace("measured = true", "measured = 3"), &path).unwrap_err();
        // The line of the key and what was expected.
        let e = e.to_string();
        assert!(e.contains("m.toml:") && e.contains("boolean"), "{e}");
    }
}
