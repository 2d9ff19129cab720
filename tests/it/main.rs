//! The integration tests, in one binary (each test binary links OpenCV: one link, not
//! forty). A module per area and file; the panic-hook test is its own binary
//! (`tests/panic_stop.rs`) because a panic hook is process-wide.

mod cli_plan;
mod cli_run;
mod config_errors;
mod config_reference;
mod control_calibrate;
mod control_follower;
mod drive_calibrate_pty;
mod drive_kinematics;
mod drive_megapi;
mod drive_serial;
mod estimation_bias;
mod estimation_consistency;
mod estimation_delay;
mod estimation_dense;
mod estimation_spd;
mod estimation_support;
mod estimation_wheel_lag;
mod faults_bad_files;
mod faults_cli;
mod faults_data_safety;
mod faults_drive;
mod faults_estimation;
mod faults_never_panic;
mod foxglove_client;
mod layers;
mod live_view;
mod pipeline_calibrate_sim;
mod pipeline_load;
mod pipeline_lockstep;
mod pipeline_replay;
mod pipeline_threaded;
mod planning_props;
mod report_cli;
mod report_lockstep;
mod report_runlog;
mod report_sim;
mod sim_camera;
mod sim_megapi;
mod sim_physics;
mod vision_calibration;
mod vision_camera;
mod vision_detect_cli;
mod vision_pose;
mod vision_robust;
