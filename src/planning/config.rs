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

/// When the perimeter pass is driven.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PerimeterOrder {
    /// Before the sweep (the classic headland first).
    First,
    /// After the sweep: the pass closest to the walls is driven once the map, the
    /// camera's range scale and the base's twist error have converged over the whole
    /// sweep, not on the surveyed tags alone.
    Last,
}

/// Default perimeter clearance beyond the radius, m. The perimeter pass leaves a band
/// this wide along every wall and obstacle face uncovered, so it is as small as the
/// localization allows (the seed's 0.05 m left a large share of a small room's floor).
pub const DEFAULT_PERIMETER_MARGIN: f64 = 0.02;

/// Default strip two neighbouring rows share, m. Measured in the simulator (see
/// docs/benchmarks.md, "Row overlap"), rows 1 cm to either side of their ideal line
/// still cover all the reachable floor, and each centimetre of overlap costs about 4 %
/// of the path; 2 cm is twice the pose RMSE of a default run.
pub const DEFAULT_ROW_OVERLAP: f64 = 0.02;

/// Most touch-up rounds accepted (each round plans over what the last one missed; a
/// patch still missed after a few is one the robot cannot sweep).
pub const MAX_TOUCH_UP_ROUNDS: u32 = 10;

/// `[planner]` as written.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RawPlanner {
    /// Grid cell edge, m.
    pub resolution: f64,
    /// Clearance beyond the robot radius, m.
    pub margin: f64,
    /// Largest distance between sweep rows, m; when absent it follows from the
    /// footprint and `row_overlap`.
    pub row_spacing: Option<f64>,
    /// Width of the strip two neighbouring rows both sweep, m: the allowance for the
    /// robot's lateral error, which would otherwise leave an uncovered line between
    /// rows.
    pub row_overlap: f64,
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
    /// "first" or "last": the perimeter pass before or after the sweep.
    pub perimeter_order: PerimeterOrder,
    /// Clearance beyond the robot radius of the perimeter pass, m (at most `margin`).
    /// The perimeter is driven with a footprint corner towards the wall, which a yaw
    /// error moves along the wall rather than into it, so it can go closer than the
    /// sweep: the band of floor it leaves along every wall is this wide.
    pub perimeter_margin: f64,
    /// Where the robot starts, [x, y] m; the plan begins at the safe point nearest to it.
    pub start: Option<Vec<f64>>,
    /// After the plan, go back over the floor the robot's own estimate says it missed.
    pub touch_up: bool,
    /// Missed patches smaller than this are left, m².
    pub touch_up_min_area: f64,
    /// Most touch-up rounds (each plans over what is still missed).
    pub touch_up_rounds: u32,
    /// Gaps in the plan's own sweep narrower than twice this count as its floor, m.
    pub touch_up_reach: f64,
}

impl Default for RawPlanner {
    fn default() -> Self {
        Self {
            resolution: 0.01,
            margin: 0.05,
            row_spacing: None,
            row_overlap: DEFAULT_ROW_OVERLAP,
            simplify_tolerance: 0.01,
            second_pass: SecondPass::None,
            heading: HeadingMode::Travel,
            fixed_heading: 0.0,
            perimeter: true,
            perimeter_order: PerimeterOrder::Last,
            perimeter_margin: DEFAULT_PERIMETER_MARGIN,
            start: None,
            touch_up: true,
            touch_up_min_area: 0.002,
            touch_up_rounds: 2,
            touch_up_reach: 0.1,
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
    /// Largest distance between sweep rows, m, when set by hand (rows are spread
    /// evenly, so it is an upper bound).
    pub row_spacing: Option<f64>,
    /// Strip neighbouring rows share, m, when `row_spacing` is not set.
    pub row_overlap: f64,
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
    /// The perimeter pass before or after the sweep.
    pub perimeter_order: PerimeterOrder,
    /// Clearance beyond the radius of the perimeter pass, m (<= margin).
    pub perimeter_margin: f64,
    /// Start position, m.
    pub start: Option<[f64; 2]>,
    /// Touch up the missed floor after the plan.
    pub touch_up: bool,
    /// Smallest patch touched up, m².
    pub touch_up_min_area: f64,
    /// Most touch-up rounds.
    pub touch_up_rounds: u32,
    /// Half the widest gap of the plan's sweep that is touched up, m.
    pub touch_up_reach: f64,
}

impl PlannerParams {
    /// The footprint's extent across the rows of a sweep for `robot` (rows along x
    /// when `along_x`), at the heading it keeps on them, m.
    pub fn across_rows(&self, robot: &crate::world::Robot, along_x: bool) -> f64 {
        // Angle between the body x axis and the rows.
        let rel = match self.heading {
            HeadingMode::Travel => 0.0,
            HeadingMode::Fixed if along_x => self.fixed_heading,
            HeadingMode::Fixed => self.fixed_heading - std::f64::consts::FRAC_PI_2,
        };
        let (s, c) = rel.sin_cos();
        s.abs() * robot.length + c.abs() * robot.width
    }

    /// The largest distance between rows of a sweep: `row_spacing` when set, else the
    /// footprint across the rows less `row_overlap`.
    pub fn row_spacing_for(&self, robot: &crate::world::Robot, along_x: bool) -> f64 {
        self.row_spacing
            .unwrap_or_else(|| self.across_rows(robot, along_x) - self.row_overlap)
    }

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
            row_overlap: self.row_overlap,
            simplify_tolerance: self.simplify_tolerance,
            second_pass: self.second_pass,
            heading: self.heading,
            fixed_heading: self.fixed_heading,
            perimeter: self.perimeter,
            perimeter_order: self.perimeter_order,
            perimeter_margin: self.perimeter_margin,
            start: self.start.as_ref().and_then(|v| {
                if v.len() == 2 {
                    Some([v[0], v[1]])
                } else {
                    None
                }
            }),
            touch_up: self.touch_up,
            touch_up_min_area: self.touch_up_min_area,
            touch_up_rounds: self.touch_up_rounds,
            touch_up_reach: self.touch_up_reach,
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
        if let Some(r) = self.row_spacing {
            check::in_range("row_spacing", r, 0.005, 10.0, "m")?;
            if r < self.resolution {
                return Err(FieldError::new(
                    "row_spacing",
                    format!(
                        "must be at least one grid cell (resolution = {} m), got {r}",
                        self.resolution
                    ),
                ));
            }
        }
        check::in_range("row_overlap", self.row_overlap, 0.0, 1.0, "m")?;
        check::in_range(
            "touch_up_min_area",
            self.touch_up_min_area,
            0.0,
            100.0,
            "m²",
        )?;
        check::in_range("touch_up_reach", self.touch_up_reach, 0.0, 100.0, "m")?;
        if self.touch_up_rounds > MAX_TOUCH_UP_ROUNDS {
            return Err(FieldError::new(
                "touch_up_rounds",
                format!(
                    "must be at most {MAX_TOUCH_UP_ROUNDS}, got {}",
                    self.touch_up_rounds
                ),
            ));
        }
        check::non_negative("simplify_tolerance", self.simplify_tolerance, "m")?;
        check::finite("fixed_heading", self.fixed_heading, "rad")?;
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

    #[test]
    fn perimeter_order_is_first_or_last() {
        assert_eq!(
            RawPlanner::default().validate().unwrap().perimeter_order,
            PerimeterOrder::Last
        );
        let r: RawPlanner = toml::from_str("perimeter_order = \"last\"").unwrap();
        assert_eq!(r.validate().unwrap().perimeter_order, PerimeterOrder::Last);
        let e = toml::from_str::<RawPlanner>("perimeter_order = \"middle\"").unwrap_err();
        let m = e.to_string();
        assert!(
            m.contains("perimeter_order") && m.contains("`first`"),
            "{m}"
        );
    }
}
