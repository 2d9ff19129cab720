//! `[control]` config section: the waypoint follower's PID gains, limits, look-ahead,
//! arrival tolerances and the localization-uncertainty bound.

use super::PidGains;
use crate::settings::{check, FieldError, Section};
use serde::Deserialize;

/// Default start bound on the position sigma, m: what a first look at two or three
/// surveyed tags (2 cm each) from the start gives, and within the planner's 5 cm
/// margin, so the first waypoints cannot touch a wall.
const DEFAULT_LOCALIZE_SIGMA: f64 = 0.05;

/// Smallest start bound accepted, m: a millimetre is below what tags give.
const MIN_LOCALIZE_SIGMA: f64 = 0.001;

/// Largest start bound accepted, m: a metre off is not localized in any room.
const MAX_LOCALIZE_SIGMA: f64 = 1.0;

/// `[control]` as written (every key optional; defaults in docs/config.md).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RawControl {
    /// Position loop gains: body speed (m/s) per metre of error. `calib/motors.toml`'s
    /// `[pid]` overrides these once `roomba calibrate` has tuned them.
    pub position: PidGains,
    /// Heading loop gains: yaw rate (rad/s) per radian of error.
    pub heading: PidGains,
    /// Largest translational speed, m/s.
    pub max_speed: f64,
    /// Largest translational acceleration, m/s².
    pub max_accel: f64,
    /// Largest yaw rate, rad/s.
    pub max_yaw_rate: f64,
    /// Largest yaw acceleration, rad/s².
    pub max_yaw_accel: f64,
    /// Distance ahead of the robot's projection on the segment that it steers to, m.
    pub lookahead: f64,
    /// Integral gain on the cross-track error while driving a segment, 1/s²: the
    /// sideways speed per metre-second off the line that takes a base which drifts
    /// sideways back onto it (0: pure pursuit alone).
    pub cross_track_ki: f64,
    /// A waypoint is reached within this distance, m.
    pub arrival_tolerance: f64,
    /// How far the base may stray from a corner of the path it drives through without
    /// stopping, m: sets the speed it passes the corner at.
    pub corner_tolerance: f64,
    /// A waypoint's heading is reached within this, rad.
    pub heading_tolerance: f64,
    /// Stop (and say why) when the 1-sigma position uncertainty exceeds this, m.
    pub max_position_sigma: f64,
    /// Near a wall, this many sigmas of the position uncertainty across the wall must
    /// fit between the robot and the wall; where they do not, the follower keeps the
    /// robot off the wall by the difference (at most `[planner] margin`, never past
    /// the middle between two walls). 0 turns the guard off.
    pub wall_sigmas: f64,
    /// The same within the robot's radius of a turn in place and during it, where the
    /// footprint sweeps its whole circle and the wall ahead counts as much as the one
    /// beside. 0 turns the guard off there.
    pub turn_wall_sigmas: f64,
    /// The sigmas the guard keeps (driving, not turning) once the position sigma across
    /// the wall reaches `unsure_sigma`, from `wall_sigmas` at half of it, linearly: an
    /// unsure robot is one whose tags are behind it, whose error grows before the next
    /// fix; a sure one keeps `wall_sigmas` and the floor along the walls.
    pub unsure_wall_sigmas: f64,
    /// See `unsure_wall_sigmas`, m.
    pub unsure_sigma: f64,
    /// Once the guard lacks more than this much room (its sigmas do not fit where the
    /// robot is, even shifted), the robot stops, turns in place to where the map says
    /// a tag is in view and holds for a fix before driving on, m.
    pub look_short: f64,
    /// Longest hold of such a look at its heading, s (0: never look).
    pub look_hold: f64,
    /// Drive at least this far between two looks, m.
    pub look_every: f64,
    /// At the start, hold the wheels at zero until the 1-sigma position uncertainty is
    /// at or below this (the first tag fixes have placed the robot in the room), m;
    /// never above `max_position_sigma` (else it would start only to stop at once).
    pub localize_sigma: f64,
    /// Not yet localized this long after the start, the robot turns in place (its
    /// footprint stays inside its circle) until the camera finds tags near enough to
    /// place it, s; 0 keeps it still until `[pipeline] first_fix_timeout`.
    pub search_turn_after: f64,
    /// At the last waypoint, hold still this long and re-check the (possibly delayed)
    /// estimate before declaring the plan done, s; a late correction is then acted on.
    /// Make it longer than the uncompensated part of the localization delay.
    pub settle_time: f64,
}

impl Default for RawControl {
    fn default() -> Self {
        Self {
            position: PidGains::new(1.5, 0.0, 0.0),
            heading: PidGains::new(2.0, 0.0, 0.0),
            max_speed: 0.25,
            max_accel: 0.5,
            max_yaw_rate: 1.5,
            max_yaw_accel: 4.0,
            lookahead: 0.15,
            cross_track_ki: 1.0,
            arrival_tolerance: 0.01,
            corner_tolerance: 0.01,
            heading_tolerance: 0.05,
            max_position_sigma: 0.15,
            wall_sigmas: 2.5,
            turn_wall_sigmas: 4.0,
            unsure_wall_sigmas: 3.5,
            unsure_sigma: 0.03,
            look_short: 0.01,
            look_hold: 3.0,
            look_every: 0.5,
            localize_sigma: DEFAULT_LOCALIZE_SIGMA,
            // A third of the default first-fix timeout: the first frames have had time
            // to place a robot that sees a tag, and the turn has time to find one.
            search_turn_after: 10.0,
            settle_time: 0.3,
        }
    }
}

/// Validated `[control]` parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct ControlParams {
    /// Position loop gains.
    pub position: PidGains,
    /// Heading loop gains.
    pub heading: PidGains,
    /// m/s.
    pub max_speed: f64,
    /// m/s².
    pub max_accel: f64,
    /// rad/s.
    pub max_yaw_rate: f64,
    /// rad/s².
    pub max_yaw_accel: f64,
    /// m.
    pub lookahead: f64,
    /// 1/s².
    pub cross_track_ki: f64,
    /// m.
    pub arrival_tolerance: f64,
    /// m.
    pub corner_tolerance: f64,
    /// rad.
    pub heading_tolerance: f64,
    /// m.
    pub max_position_sigma: f64,
    /// Sigmas of slack to keep from walls.
    pub wall_sigmas: f64,
    /// Sigmas of slack to keep from walls at a turn in place.
    pub turn_wall_sigmas: f64,
    /// Sigmas of slack to keep from walls once unsure.
    pub unsure_wall_sigmas: f64,
    /// m.
    pub unsure_sigma: f64,
    /// Room the guard may lack before the robot looks for a tag, m.
    pub look_short: f64,
    /// Longest hold of a look, s (0: never look).
    pub look_hold: f64,
    /// Distance between two looks, m.
    pub look_every: f64,
    /// m.
    pub localize_sigma: f64,
    /// s.
    pub search_turn_after: f64,
    /// s.
    pub settle_time: f64,
}

impl Default for ControlParams {
    fn default() -> Self {
        RawControl::default().params()
    }
}

impl RawControl {
    /// The values as written; only used after the checks (or for the defaults).
    fn params(&self) -> ControlParams {
        ControlParams {
            position: self.position,
            heading: self.heading,
            max_speed: self.max_speed,
            max_accel: self.max_accel,
            max_yaw_rate: self.max_yaw_rate,
            max_yaw_accel: self.max_yaw_accel,
            lookahead: self.lookahead,
            cross_track_ki: self.cross_track_ki,
            arrival_tolerance: self.arrival_tolerance,
            corner_tolerance: self.corner_tolerance,
            heading_tolerance: self.heading_tolerance,
            max_position_sigma: self.max_position_sigma,
            wall_sigmas: self.wall_sigmas,
            turn_wall_sigmas: self.turn_wall_sigmas,
            unsure_wall_sigmas: self.unsure_wall_sigmas,
            unsure_sigma: self.unsure_sigma,
            look_short: self.look_short,
            look_hold: self.look_hold,
            look_every: self.look_every,
            localize_sigma: self.localize_sigma,
            search_turn_after: self.search_turn_after,
            settle_time: self.settle_time,
        }
    }
}

impl Section for RawControl {
    type Params = ControlParams;
    fn validate(&self) -> Result<ControlParams, FieldError> {
        for (key, g) in [("position", &self.position), ("heading", &self.heading)] {
            check::in_range(&format!("{key}.kp"), g.kp, 0.0, 100.0, "1/s")?;
            check::in_range(&format!("{key}.ki"), g.ki, 0.0, 100.0, "1/s²")?;
            check::in_range(&format!("{key}.kd"), g.kd, 0.0, 100.0, "dimensionless")?;
        }
        check::in_range("max_speed", self.max_speed, 0.01, 2.0, "m/s")?;
        check::in_range("max_accel", self.max_accel, 0.01, 10.0, "m/s²")?;
        check::in_range("max_yaw_rate", self.max_yaw_rate, 0.05, 10.0, "rad/s")?;
        check::in_range("max_yaw_accel", self.max_yaw_accel, 0.05, 50.0, "rad/s²")?;
        check::in_range("lookahead", self.lookahead, 0.0, 2.0, "m")?;
        check::in_range("cross_track_ki", self.cross_track_ki, 0.0, 10.0, "1/s²")?;
        check::in_range("arrival_tolerance", self.arrival_tolerance, 0.001, 0.5, "m")?;
        check::in_range("corner_tolerance", self.corner_tolerance, 0.001, 0.2, "m")?;
        check::in_range(
            "heading_tolerance",
            self.heading_tolerance,
            0.001,
            1.0,
            "rad",
        )?;
        check::positive("max_position_sigma", self.max_position_sigma, "m")?;
        check::in_range("wall_sigmas", self.wall_sigmas, 0.0, 10.0, "sigmas")?;
        check::in_range(
            "turn_wall_sigmas",
            self.turn_wall_sigmas,
            0.0,
            10.0,
            "sigmas",
        )?;
        check::in_range(
            "unsure_wall_sigmas",
            self.unsure_wall_sigmas,
            self.wall_sigmas,
            10.0,
            "sigmas (at least wall_sigmas)",
        )?;
        check::in_range("unsure_sigma", self.unsure_sigma, 0.001, 1.0, "m")?;
        check::in_range("look_short", self.look_short, 0.0, 1.0, "m")?;
        check::in_range("look_hold", self.look_hold, 0.0, 60.0, "s")?;
        check::in_range("look_every", self.look_every, 0.0, 100.0, "m")?;
        check::in_range(
            "localize_sigma",
            self.localize_sigma,
            MIN_LOCALIZE_SIGMA,
            MAX_LOCALIZE_SIGMA,
            "m",
        )?;
        check::in_range("settle_time", self.settle_time, 0.0, 10.0, "s")?;
        check::in_range(
            "search_turn_after",
            self.search_turn_after,
            0.0,
            3600.0,
            "s",
        )?;
        Ok(self.params())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate_and_errors_name_keys() {
        assert_eq!(
            RawControl::default().validate().unwrap(),
            ControlParams::default()
        );
        let r: RawControl = toml::from_str("position = { kp = -1.0 }").unwrap();
        let e = r.validate().unwrap_err();
        assert_eq!(e.key, "position.kp");
        assert!(e.message.contains("-1"), "{e}");
        let r: RawControl = toml::from_str("lookahead = 5.0").unwrap();
        assert_eq!(r.validate().unwrap_err().key, "lookahead");
        for bad in ["-0.1", "11.0", "nan"] {
            let r: RawControl = toml::from_str(&format!("cross_track_ki = {bad}")).unwrap();
            assert_eq!(r.validate().unwrap_err().key, "cross_track_ki", "{bad}");
        }
        assert!(toml::from_str::<RawControl>("speed = 1").is_err());
        for (bad, shown) in [("0.0", "0"), ("2.0", "2"), ("nan", "NaN")] {
            let r: RawControl = toml::from_str(&format!("localize_sigma = {bad}")).unwrap();
            let e = r.validate().unwrap_err();
            assert_eq!(e.key, "localize_sigma", "{bad}: {e}");
            assert!(e.message.contains(shown), "{e}");
        }
        let r: RawControl = toml::from_str("localize_sigma = 0.15").unwrap();
        assert_eq!(r.validate().unwrap().localize_sigma, 0.15);
        // The unsure sigmas are at least the sure ones; the unsure sigma a length.
        let r: RawControl = toml::from_str("wall_sigmas = 3.0\nunsure_wall_sigmas = 2.0").unwrap();
        let e = r.validate().unwrap_err();
        assert_eq!(e.key, "unsure_wall_sigmas");
        assert!(
            e.message.contains('2') && e.message.contains("wall_sigmas"),
            "{e}"
        );
        for bad in ["0.0", "nan", "2.0"] {
            let r: RawControl = toml::from_str(&format!("unsure_sigma = {bad}")).unwrap();
            assert_eq!(r.validate().unwrap_err().key, "unsure_sigma", "{bad}");
        }
        for (key, bad) in [
            ("look_short", "-0.01"),
            ("look_short", "nan"),
            ("look_hold", "61.0"),
            ("look_hold", "-1.0"),
            ("look_every", "inf"),
        ] {
            let r: RawControl = toml::from_str(&format!("{key} = {bad}")).unwrap();
            let e = r.validate().unwrap_err();
            assert_eq!(e.key, key, "{bad}: {e}");
        }
    }
}
