//! The `roomba` binary: parse the command line, set up tracing, dispatch to `app`,
//! turn the outcome into an exit code. Nothing else lives here.

use clap::{Parser, Subcommand};
use std::any::Any;
use std::panic::AssertUnwindSafe;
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
    /// Capture camera-calibration views live (`--chessboard DIR`): a frame is saved when
    /// the whole board is seen, still, and in a new part of the image.
    Capture(roomba::app::capture::Args),
    /// Check the camera, the board and each wheel (port and sign) before the first run.
    CheckHw(roomba::app::check_hw::Args),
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
    /// Stop the wheels now: zeros to every wheel port and a reset, on `--port` or [drive].
    Stop(roomba::app::stop::Args),
}

fn main() -> ExitCode {
    quiet_broken_pipe_panics();
    let cli = Cli::parse();
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::new(&cli.log))
        .with_writer(std::io::stderr)
        .init();
    // A closed stdout (`roomba plan | head -1`) makes `println!` panic: unwinding runs
    // every destructor (the motor driver's stop frames among them), then the process
    // exits cleanly, as `head` expects of a writer it stopped reading.
    let result = std::panic::catch_unwind(AssertUnwindSafe(|| dispatch(cli.command)));
    match result {
        Ok(Ok(code)) => code,
        Ok(Err(e)) if is_broken_pipe_error(&e) => ExitCode::SUCCESS,
        Ok(Err(e)) => {
            eprintln!("roomba: error: {}", error_chain(&e));
            ExitCode::FAILURE
        }
        Err(payload) if is_broken_pipe_panic(payload.as_ref()) => ExitCode::SUCCESS,
        Err(payload) => std::panic::resume_unwind(payload),
    }
}

/// Run one subcommand.
fn dispatch(command: Command) -> anyhow::Result<ExitCode> {
    match command {
        Command::Plan(a) => roomba::app::plan::run(&a),
        Command::Coverage(a) => roomba::app::coverage::run(&a),
        Command::Sim(a) => roomba::app::sim::run(&a),
        Command::Calibrate(a) => roomba::app::calibrate::run(&a),
        Command::Capture(a) => roomba::app::capture::run(&a),
        Command::CheckConfig(a) => roomba::app::check_config::run(&a),
        Command::CheckHw(a) => roomba::app::check_hw::run(&a),
        Command::Detect(a) => roomba::app::detect::run(&a),
        Command::Report(a) => roomba::app::report::run(&a),
        Command::Run(a) => roomba::app::run::run(&a),
        Command::Replay(a) => roomba::app::replay::run(&a),
        Command::Stop(a) => roomba::app::stop::run(&a),
    }
}

/// Keep the default panic message for every panic but the one `println!` raises on a
/// closed stdout (that one is a normal end, handled in `main`). Installed first, so
/// hooks chained later (the motor driver's panic stop) still run before it.
fn quiet_broken_pipe_panics() {
    let prev = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        if !is_broken_pipe_panic(info.payload()) {
            prev(info);
        }
    }));
}

/// The text of a broken-pipe I/O error as std prints it ("Broken pipe (os error 32)").
fn broken_pipe_text() -> String {
    std::io::Error::from_raw_os_error(nix::errno::Errno::EPIPE as i32).to_string()
}

/// Whether a panic payload is std's "failed printing to stdout: Broken pipe ...".
fn is_broken_pipe_panic(payload: &(dyn Any + Send)) -> bool {
    let text = payload
        .downcast_ref::<String>()
        .map(String::as_str)
        .or_else(|| payload.downcast_ref::<&str>().copied());
    text.is_some_and(|t| {
        t.starts_with("failed printing to stdout") && t.contains(&broken_pipe_text())
    })
}

/// Whether an error was caused by writing to a closed pipe.
fn is_broken_pipe_error(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.downcast_ref::<std::io::Error>()
            .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
    })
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
