//! Threads, bounded channels, the state buffer and shutdown; the only module that owns threads.

mod config;

pub use config::{PipelineParams, RawPipeline};
