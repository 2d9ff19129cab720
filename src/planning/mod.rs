//! Offline coverage planning: occupancy grid with exact clearance, perimeter loops,
//! boustrophedon sweep, A* reconnection, RDP simplification, touch-up of missed floor,
//! the plan CSV.

pub mod astar;
mod config;
pub mod contour;
pub mod grid;
pub mod plan_file;
pub mod planner;
pub mod simplify;
pub mod touch_up;

pub use config::{HeadingMode, PerimeterOrder, PlannerParams, RawPlanner, SecondPass};
pub use plan_file::{write_plan, PlanError, PlanFile, Waypoint};
pub use planner::{plan, Leg, LegKind, Plan, PlanStats, Planner, PlanningError};
pub use touch_up::{link, touch_up, TouchUp};
