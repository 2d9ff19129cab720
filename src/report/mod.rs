//! Reports: the coverage evaluator, pictures, run logs and run summaries.

pub mod coverage;
pub mod draw;
pub mod run_report;
pub mod runlog;
pub mod slam;
