//! Reports: the coverage evaluator, pictures and run summaries.

pub mod coverage;
pub mod draw;
