//! EKF SLAM on AprilTag landmarks with delay compensation (pure: no threads, no clock reads).

mod config;

pub use config::{EkfParams, RawEkf};
