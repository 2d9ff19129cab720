//! roomba: a mecanum-wheeled robot vacuum runtime. Offline coverage planning, a
//! delay-compensated EKF SLAM on AprilTag landmarks, a waypoint follower driving a
//! Makeblock MegaPi over serial, and a simulator that runs the same stages.
//!
//! # The one dependency rule
//! A module uses only modules listed above it (`tests/it/layers.rs` reads every
//! `crate::…` path outside unit tests and fails on one that points down the list):
//!
//! ```text
//! basics       files (atomic writes), geometry, time (Clock, Stamped), msg
//! settings     how every settings file is read and checked (load_toml, FieldError)
//! world        room, obstacles, tag placements, robot body
//! planning     grid + clearance, sweep, A*, RDP, touch-up, CSV  ┐ pure libraries:
//! estimation   EKF SLAM, motion/measurement models, delay        │ no threads,
//! control      PID, path follower, wall guard, look for a tag    │ no channels,
//! drive        mecanum kinematics, MegaPi protocol, motor model  │ no clock reads
//! vision       apriltag wrapper, camera model, tag pose, stage,  ┘
//!              views predicted from the map
//! hw           real devices: OpenCV camera, MegaPi serial driver
//! sim          simulated robot, camera, room, virtual MegaPi
//! config       the aggregate Config of config.toml
//! calibration  motor ladder, fits, check drive, PID tuning, observation rigs, chessboard
//! runlog       records, MCAP writer/reader, Foxglove schemas, sinks (file, live)
//! metrics      coverage evaluation and the one run summary, from records
//! runtime      the stages, lock-step and threaded runners, replay, resume, statistics
//! report       pictures from a run log
//! app          one file per subcommand; main.rs parses and dispatches
//! ```

// Declared in the order of the rule; a blank line keeps rustfmt from sorting them.
pub mod files;

pub mod geometry;

pub mod time;

pub mod msg;

pub mod settings;

pub mod world;

pub mod planning;

pub mod estimation;

pub mod control;

pub mod drive;

pub mod vision;

pub mod hw;

pub mod sim;

pub mod config;

pub mod calibration;

pub mod runlog;

pub mod metrics;

pub mod runtime;

pub mod report;

pub mod app;
