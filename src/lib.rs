//! roomba: a mecanum-wheeled robot vacuum runtime. Offline coverage planning, a
//! delay-compensated EKF SLAM on AprilTag landmarks, a waypoint follower driving a
//! Makeblock MegaPi over serial, and a simulator that runs the same stages.
//!
//! Pure cores (`planning`, `vision`, `estimation`, `control`, `drive`) hold no threads,
//! channels or clocks; `pipeline` alone owns threads; `app` holds the subcommands.

pub mod app;
pub mod calibrate;
pub mod config;
pub mod control;
pub mod drive;
pub mod estimation;
pub mod files;
pub mod geometry;
pub mod hw;
pub mod msg;
pub mod pipeline;
pub mod planning;
pub mod report;
pub mod sim;
pub mod time;
pub mod vision;
pub mod world;
