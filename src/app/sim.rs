//! `roomba sim`: follow a plan in the simulator (rendered camera with the real detector,
//! virtual MegaPi on a pseudo-terminal answering the real serial driver), then print
//! and save the run's figures and pictures.

use crate::app::coverage::load_checked_plan;
use crate::config::Config;
use crate::drive::MotorCalib;
use crate::estimation::DelayMode;
use crate::pipeline::{run_lockstep, RunSummary, SimSetup};
use crate::report::run_report::write_report;
use crate::report::runlog::from_trace::records_from_trace;
use crate::report::runlog::{read_run_log, Record, RunLogOptions, RunLogWriter};
use crate::sim::CameraMode;
use crate::vision::CameraModel;
use anyhow::Context;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

/// The EKF's delay handling, as chosen on the command line.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum DelayArg {
    /// Roll back to the capture time and replay (default).
    Replay,
    /// The seed's fixed lag plus forward prediction.
    LaggedForward,
    /// No compensation.
    None,
}

/// Arguments of `roomba sim`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The plan CSV to follow.
    #[arg(long)]
    pub plan: PathBuf,
    /// The config file (world, stages, `[sim]` truth).
    #[arg(long, short, default_value = "config.toml")]
    pub config: PathBuf,
    /// Camera calibration (intrinsics and mount).
    #[arg(long, default_value = "calib/camera.toml")]
    pub camera: PathBuf,
    /// Nominal motor calibration.
    #[arg(long, default_value = "calib/motors.toml")]
    pub motors: PathBuf,
    /// Drive every stage in simulated time, one control period at a time (the only
    /// mode of this build; deterministic).
    #[arg(long, default_value_t = true)]
    pub lockstep: bool,
    /// Render camera frames and run the real detector (default from `[sim] camera`).
    #[arg(long, conflicts_with = "fast")]
    pub render: bool,
    /// Synthesize detections from geometry instead of rendering (long experiments).
    #[arg(long)]
    pub fast: bool,
    /// Seed of every noise source (default `[sim] seed`).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Override `[ekf] delay_mode`.
    #[arg(long, value_enum)]
    pub delay_mode: Option<DelayArg>,
    /// Output folder (default `runs/<timestamp>`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Print the summary as one JSON object.
    #[arg(long)]
    pub json: bool,
}

/// Run `roomba sim`.
pub fn run(args: &Args) -> anyhow::Result<ExitCode> {
    let mut cfg = Config::load(&args.config)?;
    let plan = load_checked_plan(&cfg, &args.plan)?;
    let camera = CameraModel::load(&args.camera)?;
    let calib = MotorCalib::load(&args.motors)?;
    if args.fast {
        cfg.sim.camera = CameraMode::Fast;
    } else if args.render {
        cfg.sim.camera = CameraMode::Render;
    }
    if let Some(seed) = args.seed {
        cfg.sim.seed = seed;
    }
    if let Some(m) = args.delay_mode {
        cfg.ekf.delay_mode = match m {
            DelayArg::Replay => DelayMode::Replay,
            DelayArg::LaggedForward => DelayMode::LaggedForward,
            DelayArg::None => DelayMode::None,
        };
    }
    let started = std::time::SystemTime::now();
    let log_path = match &args.out {
        Some(dir) => {
            std::fs::create_dir_all(dir)
                .with_context(|| format!("{}: cannot create the run folder", dir.display()))?;
            dir.join(crate::report::runlog::RUN_LOG_FILE)
        }
        None => crate::report::runlog::new_run_dir(Path::new("runs"), started)?,
    };
    let out = log_path
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_else(|| PathBuf::from("."));
    let mode = match cfg.sim.camera {
        CameraMode::Render => "sim-lockstep-render",
        CameraMode::Fast => "sim-lockstep-fast",
    };
    let meta = Record::meta_from_files(
        &args.config,
        &args.plan,
        Some(&args.camera),
        mode,
        Some(cfg.sim.seed),
        started,
    )?;
    let setup = SimSetup {
        config: &cfg,
        camera,
        calib,
        plan: plan.waypoints,
    };
    let trace = run_lockstep(&setup)?;
    let summary = trace.summary();
    // The run log, then the report built from it (pictures and summary.json).
    let mut log = RunLogWriter::create(&log_path, RunLogOptions::default())?;
    for rec in records_from_trace(&trace, meta) {
        log.write(&rec)?;
    }
    log.finish()?;
    write_report(&read_run_log(&log_path)?, &out)?;
    if args.json {
        println!("{}", serde_json::to_string(&summary)?);
    } else {
        print_summary(&summary, &out);
    }
    Ok(if summary.plan_complete && summary.collisions == 0 {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(2)
    })
}

/// The printed table.
pub fn print_summary(s: &RunSummary, out: &Path) {
    println!("outcome            {}", s.outcome);
    println!(
        "duration           {:.1} s, {:.1} m driven",
        s.duration_s, s.path_length_m
    );
    println!(
        "waypoints          {}/{}",
        s.waypoints_reached, s.waypoints_total
    );
    println!(
        "coverage           {:.2} % of free floor, {:.2} % of reachable (overlap {:.1} %)",
        100.0 * s.coverage_free,
        100.0 * s.coverage_reachable,
        100.0 * s.overlap
    );
    println!("collisions         {}", s.collisions);
    println!(
        "pose error         {:.4} m RMSE, {:.2} deg yaw RMSE, NEES {:.2}",
        s.pose_rmse_m, s.yaw_rmse_deg, s.nees_mean
    );
    println!(
        "landmarks          {:.4} m RMSE ({} initialised)",
        s.landmark_rmse_m, s.landmarks_initialized
    );
    println!(
        "measurements       {} applied, {} gated, {} rejected",
        s.measurements_applied, s.measurements_gated, s.measurements_rejected
    );
    println!(
        "latency            p50 {:.0} ms, p99 {:.0} ms (capture to EKF)",
        s.latency_p50_ms, s.latency_p99_ms
    );
    println!(
        "driver             {} cycles, {} stale",
        s.driver_cycles, s.driver_stale_cycles
    );
    println!("run folder         {}", out.display());
}
