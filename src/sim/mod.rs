//! The simulator: world, robot physics, rendered camera, virtual MegaPi, simulated clock.

mod config;

pub use config::{RawSim, SimParams};
