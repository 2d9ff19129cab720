//! `roomba plan` (placeholder until it lands).
