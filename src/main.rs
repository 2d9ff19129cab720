//! The `roomba` binary: parse the command line, set up tracing, dispatch to `app`,
//! turn the outcome into an exit code. Nothing else lives here.

use clap::{Parser, Subcommand};
use std::process::ExitCode;

/// A mecanum-wheeled robot vacuum: plan, run, simulate, calibrate, report.
#[derive(Parser, Debug)]
#[command(name = "roomba", version, about)]
struct Cli {
    /// Log filter (tracing EnvFilter syntax), e.g. `info` or `roomba=debug`.
    #[arg(long, global = true, default_value = "warn", env = "ROOMBA_LOG")]
    log: String,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Plan the coverage path of the configured world (writes plan.csv and plan.png).
    Plan(roomba::app::plan::Args),
    /// Evaluate the coverage of a plan CSV as if followed exactly.
    Coverage(roomba::app::coverage::Args),
    /// Follow a plan in the simulator (rendered camera, virtual MegaPi on a pty).
    Sim(roomba::app::sim::Args),
    /// Identify the motors and tune the PID gains (`--sim` in the simulator), or
    /// `calibrate camera` for the intrinsics; writes calib/*.toml atomically.
    Calibrate(roomba::app::calibrate::Args),
    /// Validate a config file and print the world it describes.
    CheckConfig(roomba::app::check_config::Args),
    /// Detect AprilTags in images: ids, corners, camera-frame pose, base_link measurement.
    Detect(roomba::app::detect::Args),
    /// Follow a plan on the robot: real camera, real MegaPi (Ctrl-C stops the wheels).
    Run(roomba::app::run::Args),
    /// Re-run the EKF and follower on a run log; checks the estimates are bit-identical.
    Replay(roomba::app::replay::Args),
    /// Report a run log: coverage.png, slam.png, slam.gif, errors.png, summary.json.
    Report(roomba::app::report::Args),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::new(&cli.log))
        .with_writer(std::io::stderr)
        .init();
    let result: anyhow::Result<ExitCode> = match cli.command {
        Command::Plan(a) => roomba::app::plan::run(&a),
        Command::Coverage(a) => roomba::app::coverage::run(&a),
        Command::Sim(a) => roomba::app::sim::run(&a),
        Command::Calibrate(a) => roomba::app::calibrate::run(&a),
        Command::CheckConfig(a) => roomba::app::check_config::run(&a),
        Command::Detect(a) => roomba::app::detect::run(&a),
        Command::Report(a) => roomba::app::report::run(&a),
        Command::Run(a) => roomba::app::run::run(&a),
        Command::Replay(a) => roomba::app::replay::run(&a),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("roomba: error: {}", error_chain(&e));
            ExitCode::FAILURE
        }
    }
}

/// The error and its causes on one line, each cause once: many of our errors already
/// quote their cause in their own message (`{path}: {source}`), so a cause whose text
/// is already in the line is not repeated.
fn error_chain(e: &anyhow::Error) -> String {
    let mut line = String::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if line.contains(&text) {
            continue;
        }
        if !line.is_empty() {
            line.push_str(": ");
        }
        line.push_str(&text);
    }
    line
}
