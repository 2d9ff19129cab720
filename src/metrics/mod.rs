//! What a run achieved, from its records: the coverage evaluator (the planner's and the
//! run's footprint on the floor grid) and the one run summary.

pub mod coverage;
pub mod summary;
