//! `[drive]` config section: base geometry, port map and wheel signs, the serial
//! driver's timing, and the minimum-motion policy of the deadband compensation.

use crate::settings::{check, FieldError, Section};
use serde::Deserialize;
use std::path::PathBuf;

/// One value per wheel, as written in TOML (`{ fl = .., fr = .., bl = .., br = .. }`).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PerWheel<T> {
    /// Front left.
    pub fl: T,
    /// Front right.
    pub fr: T,
    /// Back left.
    pub bl: T,
    /// Back right.
    pub br: T,
}

impl<T: Copy> PerWheel<T> {
    /// In the crate's wheel order FL, FR, BL, BR (that of `msg::WheelPwm`).
    pub fn to_array(&self) -> [T; 4] {
        [self.fl, self.fr, self.bl, self.br]
    }
}

/// `[drive]` as written (every key optional; defaults in docs/config.md).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RawDrive {
    /// Wheel radius, m.
    pub wheel_radius: f64,
    /// Half the distance between front and back axles, m.
    pub half_length: f64,
    /// Half the distance between left and right wheel contact points, m.
    pub half_width: f64,
    /// MegaPi port of each wheel's motor.
    pub ports: PerWheel<u8>,
    /// +1 or -1 per wheel: the on-wire PWM is `sign * pwm` where a positive `pwm` rolls
    /// that wheel forward. The defaults (left wheels mirrored) reproduce the rb5 mixing.
    pub signs: PerWheel<i8>,
    /// Serial device, e.g. a `/dev/serial/by-id/...` link.
    pub serial_path: PathBuf,
    /// Baud rate (the MegaPi firmware uses 115200).
    pub baud: u32,
    /// Rate at which all four motors are re-sent, Hz (the board has no watchdog).
    pub rate: f64,
    /// A command older than this is replaced by zeros, s.
    pub cmd_timeout: f64,
    /// How long to wait for the `Version:` banner after opening, s.
    pub banner_timeout: f64,
    /// First wait before reopening a lost port, s (doubles each failure).
    pub reconnect_backoff: f64,
    /// Longest wait between reopen attempts, s.
    pub reconnect_backoff_max: f64,
    /// Consecutive failures (open, write, lost port) after which the driver latches a fault.
    pub fault_after: u32,
    /// Treat the link as lost when the board has acknowledged nothing for this long, s
    /// (the firmware acks every RUN; a hung board keeps its last PWM). 0 disables the
    /// check, for boards or simulators that do not ack.
    pub ack_timeout: f64,
    /// The `ack_timeout` switched on when `ack_timeout` is 0 and the banner shows
    /// Firmware_for_MegaPi (`Version: 0e.01...`, which acks every RUN), s; 0 never.
    pub auto_ack_timeout: f64,
    /// After a banner mid-run (the board rebooted: a brown-out), send nothing for this
    /// long, then a reset and zeros; the wheels are commanded again only after it, s.
    pub reboot_pause: f64,
    /// Motor calibration file (gain, deadband, PID), relative to the working directory.
    pub calib_file: PathBuf,
    /// Commands whose fastest wheel is below this are treated as "stop", rad/s: keeps
    /// the deadband compensation from kicking the wheels at rest (no chatter).
    pub rest_wheel_speed: f64,
    /// A moving command is scaled up (direction kept) so its fastest wheel reaches at
    /// least this, rad/s: small moves overcome stiction and complete instead of stalling.
    pub min_wheel_speed: f64,
}

impl Default for RawDrive {
    fn default() -> Self {
        Self {
            wheel_radius: 0.03,
            half_length: 0.066,
            half_width: 0.056,
            ports: PerWheel {
                fl: 11,
                fr: 2,
                bl: 3,
                br: 10,
            },
            signs: PerWheel {
                fl: -1,
                fr: 1,
                bl: -1,
                br: 1,
            },
            serial_path: PathBuf::from("/dev/ttyUSB0"),
            baud: 115_200,
            rate: 20.0,
            cmd_timeout: 0.3,
            banner_timeout: 3.0,
            reconnect_backoff: 0.5,
            reconnect_backoff_max: 5.0,
            fault_after: 5,
            ack_timeout: 0.0,
            auto_ack_timeout: 1.0,
            reboot_pause: 1.0,
            calib_file: PathBuf::from("calib/motors.toml"),
            rest_wheel_speed: 0.05,
            min_wheel_speed: 1.5,
        }
    }
}

/// Whether `port` is one the MegaPi firmware drives as a DC motor (1-4 and 9-12); any
/// other number is silently ignored by the board, so that wheel would never turn.
pub fn is_dc_motor_port(port: u8) -> bool {
    matches!(port, 1..=4 | 9..=12)
}

/// Validated `[drive]` parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct DriveParams {
    /// Wheel radius, m.
    pub wheel_radius: f64,
    /// Half wheelbase (front-back), m.
    pub half_length: f64,
    /// Half track (left-right), m.
    pub half_width: f64,
    /// Port per wheel, order FL, FR, BL, BR.
    pub ports: [u8; 4],
    /// Mounting sign per wheel (+1 / -1), order FL, FR, BL, BR.
    pub signs: [i8; 4],
    /// Serial device path.
    pub serial_path: PathBuf,
    /// Baud rate.
    pub baud: u32,
    /// Re-send rate, Hz.
    pub rate: f64,
    /// Stale-command timeout, s.
    pub cmd_timeout: f64,
    /// Banner wait, s.
    pub banner_timeout: f64,
    /// First reconnect backoff, s.
    pub reconnect_backoff: f64,
    /// Largest reconnect backoff, s.
    pub reconnect_backoff_max: f64,
    /// Failures before the fault latches.
    pub fault_after: u32,
    /// Silence after which the link counts as lost, s (0 = never).
    pub ack_timeout: f64,
    /// Ack timeout switched on by a Firmware_for_MegaPi banner, s (0 = never).
    pub auto_ack_timeout: f64,
    /// Quiet pause after a reboot banner mid-run, s.
    pub reboot_pause: f64,
    /// Motor calibration file.
    pub calib_file: PathBuf,
    /// Rest threshold on the fastest wheel, rad/s.
    pub rest_wheel_speed: f64,
    /// Minimum fastest-wheel speed of a moving command, rad/s.
    pub min_wheel_speed: f64,
}

impl DriveParams {
    /// Re-send period, s.
    pub fn period(&self) -> f64 {
        1.0 / self.rate
    }
}

impl Default for DriveParams {
    fn default() -> Self {
        // The defaults pass validation (tested below), so no check is skipped here.
        RawDrive::default().params()
    }
}

impl RawDrive {
    /// The parameters as written, without checks (only after `validate`'s checks, or
    /// for the defaults).
    fn params(&self) -> DriveParams {
        DriveParams {
            wheel_radius: self.wheel_radius,
            half_length: self.half_length,
            half_width: self.half_width,
            ports: self.ports.to_array(),
            signs: self.signs.to_array(),
            serial_path: self.serial_path.clone(),
            baud: self.baud,
            rate: self.rate,
            cmd_timeout: self.cmd_timeout,
            banner_timeout: self.banner_timeout,
            reconnect_backoff: self.reconnect_backoff,
            reconnect_backoff_max: self.reconnect_backoff_max,
            fault_after: self.fault_after,
            ack_timeout: self.ack_timeout,
            auto_ack_timeout: self.auto_ack_timeout,
            reboot_pause: self.reboot_pause,
            calib_file: self.calib_file.clone(),
            rest_wheel_speed: self.rest_wheel_speed,
            min_wheel_speed: self.min_wheel_speed,
        }
    }
}

impl Section for RawDrive {
    type Params = DriveParams;
    fn validate(&self) -> Result<DriveParams, FieldError> {
        check::in_range("wheel_radius", self.wheel_radius, 0.005, 0.5, "m")?;
        check::in_range("half_length", self.half_length, 0.01, 1.0, "m")?;
        check::in_range("half_width", self.half_width, 0.01, 1.0, "m")?;
        let ports = self.ports.to_array();
        for (i, name) in ["fl", "fr", "bl", "br"].iter().enumerate() {
            if !is_dc_motor_port(ports[i]) {
                return Err(FieldError::new(
                    format!("ports.{name}"),
                    format!(
                        "must be a MegaPi DC motor port (1-4 or 9-12), got {}",
                        ports[i]
                    ),
                ));
            }
            if ports[..i].contains(&ports[i]) {
                return Err(FieldError::new(
                    format!("ports.{name}"),
                    format!("must differ from the other wheels' ports, got {ports:?}"),
                ));
            }
        }
        let signs = self.signs.to_array();
        for (i, name) in ["fl", "fr", "bl", "br"].iter().enumerate() {
            if signs[i] != 1 && signs[i] != -1 {
                return Err(FieldError::new(
                    format!("signs.{name}"),
                    format!("must be 1 or -1, got {}", signs[i]),
                ));
            }
        }
        if self.serial_path.as_os_str().is_empty() {
            return Err(FieldError::new(
                "serial_path",
                "must be a device path, got an empty string",
            ));
        }
        if !(1200..=4_000_000).contains(&self.baud) {
            return Err(FieldError::new(
                "baud",
                format!("must be a baud rate in [1200, 4000000], got {}", self.baud),
            ));
        }
        let rate = check::in_range("rate", self.rate, 1.0, 200.0, "Hz")?;
        let cmd_timeout = check::in_range("cmd_timeout", self.cmd_timeout, 0.01, 10.0, "s")?;
        if cmd_timeout < 1.0 / rate {
            return Err(FieldError::new(
                "cmd_timeout",
                format!(
                    "must be at least one send period (1/rate = {} s), got {cmd_timeout}",
                    1.0 / rate
                ),
            ));
        }
        check::in_range("banner_timeout", self.banner_timeout, 0.0, 30.0, "s")?;
        let reconnect_backoff =
            check::in_range("reconnect_backoff", self.reconnect_backoff, 0.01, 60.0, "s")?;
        check::in_range(
            "reconnect_backoff_max",
            self.reconnect_backoff_max,
            reconnect_backoff,
            600.0,
            "s, at least reconnect_backoff",
        )?;
        if self.fault_after == 0 {
            return Err(FieldError::new(
                "fault_after",
                format!("must be at least 1 failure, got {}", self.fault_after),
            ));
        }
        let ack_timeout = check::in_range("ack_timeout", self.ack_timeout, 0.0, 60.0, "s")?;
        if ack_timeout > 0.0 && ack_timeout < 2.0 / rate {
            return Err(FieldError::new(
                "ack_timeout",
                format!(
                    "must be 0 (off) or at least two send periods ({} s), got {ack_timeout}",
                    2.0 / rate
                ),
            ));
        }
        let auto = check::in_range("auto_ack_timeout", self.auto_ack_timeout, 0.0, 60.0, "s")?;
        if auto > 0.0 && auto < 2.0 / rate {
            return Err(FieldError::new(
                "auto_ack_timeout",
                format!(
                    "must be 0 (off) or at least two send periods ({} s), got {auto}",
                    2.0 / rate
                ),
            ));
        }
        check::in_range("reboot_pause", self.reboot_pause, 0.0, 30.0, "s")?;
        let rest_wheel_speed =
            check::non_negative("rest_wheel_speed", self.rest_wheel_speed, "rad/s")?;
        check::in_range(
            "min_wheel_speed",
            self.min_wheel_speed,
            rest_wheel_speed,
            100.0,
            "rad/s, at least rest_wheel_speed",
        )?;
        Ok(self.params())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate() {
        let p = RawDrive::default().validate().unwrap();
        assert_eq!(p.ports, [11, 2, 3, 10]);
        assert_eq!(p.signs, [-1, 1, -1, 1]);
        assert_eq!(p, DriveParams::default());
        assert!((p.period() - 0.05).abs() < 1e-12);
    }

    #[test]
    fn bad_values_name_the_key() {
        let mut r = RawDrive::default();
        r.signs.bl = 2;
        assert_eq!(r.validate().unwrap_err().key, "signs.bl");
        let mut r = RawDrive::default();
        r.ports.br = 2;
        let e = r.validate().unwrap_err();
        assert_eq!(e.key, "ports.br");
        assert!(e.message.contains("[11, 2, 3, 2]"), "{e}");
        let r = RawDrive {
            cmd_timeout: 0.01,
            ..RawDrive::default()
        };
        assert_eq!(r.validate().unwrap_err().key, "cmd_timeout");
        let r: RawDrive = toml::from_str("rate = -3.0").unwrap();
        let e = r.validate().unwrap_err();
        assert!(e.message.contains("-3"), "{e}");
    }

    #[test]
    fn only_dc_motor_ports_are_accepted() {
        for bad in [0u8, 5, 8, 13, 255] {
            let mut r = RawDrive::default();
            r.ports.fr = bad;
            let e = r.validate().unwrap_err();
            assert_eq!(e.key, "ports.fr");
            assert!(e.message.contains(&format!("got {bad}")), "{e}");
            assert!(e.message.contains("1-4 or 9-12"), "{e}");
        }
        let r: RawDrive = toml::from_str("ports = { fl = 9, fr = 12, bl = 1, br = 4 }").unwrap();
        assert_eq!(r.validate().unwrap().ports, [9, 12, 1, 4]);
    }

    #[test]
    fn toml_tables_parse() {
        let r: RawDrive =
            toml::from_str("ports = { fl = 1, fr = 2, bl = 3, br = 4 }\nbaud = 9600").unwrap();
        assert_eq!(r.validate().unwrap().ports, [1, 2, 3, 4]);
        assert!(toml::from_str::<RawDrive>("nope = 1").is_err());
    }
}
