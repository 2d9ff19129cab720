//! `roomba coverage` (placeholder until it lands).
