//! Offline coverage planning: occupancy grid with exact clearance, boustrophedon
//! sweep, perimeter pass, A* reconnection, RDP simplification, the plan CSV.

mod config;

pub use config::{HeadingMode, PlannerParams, RawPlanner, SecondPass};
