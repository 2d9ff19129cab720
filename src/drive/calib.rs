//! The motor calibration file `calib/motors.toml`: per-axis gain and deadband with the
//! fit residual, and the follower's PID gains; parsed with located, validated errors.

use super::DriveError;
use crate::control::PidGains;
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

/// The whole file.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MotorCalib {
    /// Driving along body x.
    pub forward: AxisCalib,
    /// Driving along body y.
    pub strafe: AxisCalib,
    /// Turning in place (gain in wheel rad/s per PWM, like the others).
    pub rotate: AxisCalib,
    /// Follower gains; absent until `roomba calibrate` has tuned them.
    #[serde(default)]
    pub pid: Option<PidCalib>,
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
            pid: None,
        }
    }
}

/// Largest believable deadband: beyond this most of the PWM range would be dead.
const MAX_DEADBAND: f64 = 200.0;

impl MotorCalib {
    /// Read and validate `path`.
    pub fn load(path: &Path) -> Result<Self, DriveError> {
        let text = std::fs::read_to_string(path).map_err(|source| DriveError::CalibRead {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(&text, path)
    }

    /// Parse and validate `text` (reported against `path`).
    pub fn parse(text: &str, path: &Path) -> Result<Self, DriveError> {
        let c: MotorCalib = toml::from_str(text).map_err(|e| DriveError::CalibParse {
            path: path.to_path_buf(),
            line: e
                .span()
                .map(|s| crate::config::line_of(text, s.start))
                .unwrap_or(0),
            message: e.message().lines().next().unwrap_or("").to_string(),
        })?;
        c.validate()
            .map_err(|(key, message)| DriveError::CalibInvalid {
                path: path.to_path_buf(),
                line: crate::config::locate(text, &key).unwrap_or(0),
                key,
                message,
            })?;
        Ok(c)
    }

    /// Check every value; the error is (key, what was expected and found).
    pub fn validate(&self) -> Result<(), (String, String)> {
        for (name, a) in [
            ("forward", &self.forward),
            ("strafe", &self.strafe),
            ("rotate", &self.rotate),
        ] {
            if !(a.gain.is_finite() && a.gain > 0.0) {
                return Err((
                    format!("{name}.gain"),
                    format!("must be a positive number (rad/s per PWM), got {}", a.gain),
                ));
            }
            if !(a.deadband.is_finite() && (0.0..=MAX_DEADBAND).contains(&a.deadband)) {
                return Err((
                    format!("{name}.deadband"),
                    format!(
                        "must be a number in [0, {MAX_DEADBAND}] (PWM), got {}",
                        a.deadband
                    ),
                ));
            }
            if !(a.residual.is_finite() && a.residual >= 0.0) {
                return Err((
                    format!("{name}.residual"),
                    format!("must be a non-negative number (rad/s), got {}", a.residual),
                ));
            }
        }
        if let Some(p) = &self.pid {
            for (name, g) in [("position", &p.position), ("heading", &p.heading)] {
                if !g.is_valid() {
                    return Err((
                        format!("pid.{name}"),
                        format!("gains must be finite and non-negative, got {g:?}"),
                    ));
                }
            }
            if !(p.delay.is_finite() && p.delay >= 0.0) {
                return Err((
                    "pid.delay".into(),
                    format!("must be a non-negative number (s), got {}", p.delay),
                ));
            }
        }
        Ok(())
    }

    /// The file's text, with a header saying what wrote it.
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
        out.push_str("# residual: RMS fit residual, wheel rad/s.\n");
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

    #[test]
    fn shipped_default_file_is_valid() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("calib/motors.toml");
        MotorCalib::load(&path).unwrap();
    }
}
