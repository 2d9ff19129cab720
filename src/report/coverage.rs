//! The coverage evaluator (placeholder until it lands).
