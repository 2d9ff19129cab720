//! `[planner]` config section: the serde form and its validated parameters.

use crate::settings::{check, FieldError, Section};
use serde::Deserialize;

/// What to append after the first coverage pass.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SecondPass {
    /// One pass only.
    None,
    /// The seed's option 2: the whole pass again, reversed, so every row is driven in
    /// the opposite direction and systematic drift leaves gaps on the other side.
    Mirrored,
}

/// How the robot's heading is chosen along the path.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum HeadingMode {
    /// Face along each row (the camera sees the walls at both ends of every row).
    Travel,
    /// One constant heading (`fixed_heading`); the mecanum base strafes.
    Fixed,
}

/// Default perimeter clearance beyond the radius, m. The perimeter pass leaves a band
/// this wide along every wall and obstacle face uncovered, so it is as small as the
/// localization allows (the seed's 0.05 m left a large share of a small room's floor).
pub const DEFAULT_PERIMETER_MARGIN: f64 = 0.02;

/// `[planner]` as written.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RawPlanner {
    /// Grid cell edge, m.
    pub resolution: f64,
    /// Clearance beyond the robot radius, m.
    pub margin: f64,
    /// Distance between sweep rows, m.
    pub row_spacing: f64,
    /// Ramer-Douglas-Peucker tolerance, m.
    pub simplify_tolerance: f64,
    /// "none" or "mirrored".
    pub second_pass: SecondPass,
    /// "travel" or "fixed".
    pub heading: HeadingMode,
    /// Heading used when `heading = "fixed"`, rad.
    pub fixed_heading: f64,
    /// A pass along the walls and around each obstacle at the safe distance.
    pub perimeter: bool,
    /// Clearance beyond the robot radius of the perimeter pass, m (at most `margin`).
    /// The perimeter is driven with a footprint corner towards the wall, which a yaw
    /// error moves along the wall rather than into it, so it can go closer than the
    /// sweep: the band of floor it leaves along every wall is this wide.
    pub perimeter_margin: f64,
    /// Where the robot starts, [x, y] m; the plan begins at the safe point nearest to it.
    pub start: Option<Vec<f64>>,
}

impl Default for RawPlanner {
    fn default() -> Self {
        Self {
            resolution: 0.01,
            margin: 0.05,
            row_spacing: 0.10,
            simplify_tolerance: 0.01,
            second_pass: SecondPass::None,
            heading: HeadingMode::Travel,
            fixed_heading: 0.0,
            perimeter: true,
            perimeter_margin: DEFAULT_PERIMETER_MARGIN,
            start: None,
        }
    }
}

/// Validated planner parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct PlannerParams {
    /// Grid cell edge, m.
    pub resolution: f64,
    /// Clearance beyond the robot radius, m.
    pub margin: f64,
    /// Distance between sweep rows, m (an upper bound: rows are spread evenly).
    pub row_spacing: f64,
    /// RDP tolerance, m.
    pub simplify_tolerance: f64,
    /// Second pass policy.
    pub second_pass: SecondPass,
    /// Heading policy.
    pub heading: HeadingMode,
    /// Heading for the fixed policy, rad.
    pub fixed_heading: f64,
    /// Perimeter pass on/off.
    pub perimeter: bool,
    /// Clearance beyond the radius of the perimeter pass, m (<= margin).
    pub perimeter_margin: f64,
    /// Start position, m.
    pub start: Option<[f64; 2]>,
}

impl PlannerParams {
    /// The least clearance any waypoint of a plan has (robot radius plus the smaller
    /// margin in use): what a plan file is checked against.
    pub fn waypoint_clearance(&self, radius: f64) -> f64 {
        if self.perimeter {
            radius + self.margin.min(self.perimeter_margin)
        } else {
            radius + self.margin
        }
    }
}

impl Default for PlannerParams {
    fn default() -> Self {
        // The defaults are valid by construction.
        RawPlanner::default().params_unchecked()
    }
}

impl RawPlanner {
    fn params_unchecked(&self) -> PlannerParams {
        PlannerParams {
            resolution: self.resolution,
            margin: self.margin,
            row_spacing: self.row_spacing,
            simplify_tolerance: self.simplify_tolerance,
            second_pass: self.second_pass,
            heading: self.heading,
            fixed_heading: self.fixed_heading,
            perimeter: self.perimeter,
            perimeter_margin: self.perimeter_margin,
            start: self.start.as_ref().and_then(|v| {
                if v.len() == 2 {
                    Some([v[0], v[1]])
                } else {
                    None
                }
            }),
        }
    }
}

impl Section for RawPlanner {
    type Params = PlannerParams;
    fn validate(&self) -> Result<PlannerParams, FieldError> {
        check::in_range("resolution", self.resolution, 0.001, 0.2, "m")?;
        check::non_negative("margin", self.margin, "m")?;
        check::in_range(
            "perimeter_margin",
            self.perimeter_margin,
            0.0,
            self.margin,
            "m (at most `margin`)",
        )?;
        check::in_range("row_spacing", self.row_spacing, 0.005, 10.0, "m")?;
        check::non_negative("simplify_tolerance", self.simplify_tolerance, "m")?;
        check::finite("fixed_heading", self.fixed_heading, "rad")?;
        if self.row_spacing < self.resolution {
            return Err(FieldError::new(
                "row_spacing",
                format!(
                    "must be at least one grid cell (resolution = {} m), got {}",
                    self.resolution, self.row_spacing
                ),
            ));
        }
        if let Some(s) = &self.start {
            check::array::<2>("start", s, "two numbers [x, y] (m)")?;
        }
        Ok(self.params_unchecked())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn perimeter_margin_is_checked_against_margin() {
        let p = RawPlanner::default().validate().unwrap();
        assert!((p.waypoint_clearance(0.125) - 0.145).abs() < 1e-12);
        let r: RawPlanner = toml::from_str("margin = 0.05\nperimeter_margin = 0.08").unwrap();
        let e = r.validate().unwrap_err();
        assert_eq!(e.key, "perimeter_margin");
        assert!(
            e.message.contains("0.08") && e.message.contains("margin"),
            "{e}"
        );
        let r: RawPlanner = toml::from_str("perimeter = false").unwrap();
        assert!((r.validate().unwrap().waypoint_clearance(0.125) - 0.175).abs() < 1e-12);
    }
}
