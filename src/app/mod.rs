//! One function per subcommand: parse the validated inputs, run, print. `main.rs` only dispatches here.

pub mod calibrate;
pub mod calibrate_camera;
pub mod camera_source;
pub mod capture;
pub mod check_config;
pub mod check_hw;
pub mod coverage;
pub mod detect;
pub mod plan;
pub mod progress;
pub mod replay;
pub mod report;
pub mod run;
pub mod run_folder;
pub mod sim;
pub mod stop;
