//! Offline coverage planning: occupancy grid with exact clearance, perimeter loops,
//! boustrophedon sweep, A* reconnection, RDP simplification, the plan CSV.

pub mod astar;
mod config;
pub mod contour;
pub mod grid;
pub mod plan_file;
pub mod planner;
pub mod simplify;

pub use config::{HeadingMode, PlannerParams, RawPlanner, SecondPass};
pub use plan_file::{write_plan, PlanError, PlanFile, Waypoint};
pub use planner::{plan, Leg, LegKind, Plan, PlanStats, Planner, PlanningError};
