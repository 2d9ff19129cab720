//! Pictures (placeholder until it lands).
