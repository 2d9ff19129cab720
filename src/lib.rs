//! roomba: a mecanum-wheeled robot vacuum runtime. Offline coverage planning, a
//! delay-compensated EKF SLAM on AprilTag landmarks, a waypoint follower driving a
//! Makeblock MegaPi over serial, and a simulator that runs the same stages.
//!
//! # The one dependency rule
//! A module uses only modules listed above it (a test in `tests/it/layers.rs` reads
//! every `use crate::…` and fails on an upward import):
//!
//! ```text
//! basics       time (Clock, Stamped), msg, geometry, files (atomic writes)
//! settings     how every settings file is read and checked (load_toml, FieldError)
//! world        room, obstacles, tag placements, robot body
//! planning     grid + clearance, sweep, A*, RDP, plan CSV      ┐ pure libraries:
//! estimation   EKF SLAM, motion/measurement models, delay       │ no threads,
//! control      PID, path follower                               │ no channels,
//! drive        mecanum kinematics, MegaPi protocol, motor model │ no clock reads
//! vision       apriltag wrapper, camera model, tag pose, stage  ┘
//! hw           real devices: OpenCV camera, MegaPi serial driver
//! sim          simulated robot, camera, room, virtual MegaPi
//! config       the aggregate Config of config.toml
//! calibration  motor ladder, fits, PID tuning, observation rigs, chessboard
//! runlog       records, MCAP writer/reader, Foxglove schemas, sinks (file, live)
//! metrics      coverage evaluation and the one run summary, from records
//! runtime      the stages, lock-step and threaded runners, replay, statistics
//! report       pictures from a run log
//! app          one file per subcommand; main.rs parses and dispatches
//! ```

// Declared in the order of the rule (a comment between tiers keeps rustfmt from sorting).
// basics
pub mod files;
pub mod geometry;
pub mod msg;
pub mod time;
// config helpers
pub mod settings;
// pure libraries
pub mod world;
// (world first: the libraries below use it)
pub mod control;
pub mod drive;
pub mod estimation;
pub mod planning;
pub mod vision;
// devices
pub mod hw;
// (hw first: the simulator answers the real serial driver)
pub mod sim;
// the aggregate config and calibration
pub mod config;
// (config first: calibration is built from it)
pub mod calibration;
// run log and metrics
pub mod runlog;
// (runlog first: the metrics read records)
pub mod metrics;
// runners
pub mod runtime;
// pictures
pub mod report;
// subcommands
pub mod app;
