//! `roomba run --plan plan.csv`: the robot. Checks every input (config, plan, motor and
//! camera calibration, the camera device, the serial port) before any thread starts or
//! any wheel turns, then runs the threaded pipeline on the real devices, logs the run
//! to `runs/<timestamp>/run.mcap`, reports it and prints the figures.

use crate::app::camera_source::CameraSourceArg;
use crate::app::coverage::load_checked_plan;
use crate::app::progress::ProgressDisplay;
use crate::app::run_folder::{start_live, RunFolder};
use crate::config::Config;
use crate::drive::MotorCalib;
use crate::hw::camera::{open_source, FrameSource};
use crate::hw::serial::{Connector, SerialConnector};
use crate::runlog::sink::{Sink, Tee};
use crate::runlog::Record;
use crate::runtime::resume::{resume_from_file, resume_line};
use crate::runtime::start_pose;
use crate::runtime::threaded::{
    run_threaded, CameraFeed, Devices, EStop, Shutdown, ThreadedSetup, Timebase, WallTime,
};
use crate::runtime::RunOutcome;
use crate::time::{Clock, MonotonicClock};
use crate::vision::CameraModel;
use anyhow::Context;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;

/// Arguments of `roomba run`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The plan CSV to follow (from `roomba plan`).
    #[arg(long)]
    pub plan: PathBuf,
    /// The config file.
    #[arg(long, short, default_value = "config.toml")]
    pub config: PathBuf,
    /// Camera calibration (intrinsics and mount), from `roomba calibrate camera`.
    #[arg(long, default_value = "calib/camera.toml")]
    pub camera: PathBuf,
    /// Motor calibration, from `roomba calibrate` (default `[drive] calib_file`).
    #[arg(long)]
    pub motors: Option<PathBuf>,
    /// The MegaPi's serial port (default `[drive] serial_path`).
    #[arg(long)]
    pub port: Option<PathBuf>,
    /// Output folder (default `runs/<timestamp>`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Print the summary as one JSON object (and no progress bar).
    #[arg(long)]
    pub json: bool,
    /// Serve the run live to Foxglove (WebSocket) on ADDR. Bound to 127.0.0.1:8765
    /// (this machine only) unless told: `--live 0.0.0.0:8765` serves the robot's network.
    #[arg(long, value_name = "ADDR", num_args = 0..=1,
          default_missing_value = crate::runtime::live::DEFAULT_ADDR)]
    pub live: Option<SocketAddr>,
    /// Drive even with placeholder calibrations (`measured = false`, as shipped): the
    /// guessed intrinsics, mount and motor gains make the estimates and moves wrong.
    #[arg(long)]
    pub allow_uncalibrated: bool,
    /// Continue the interrupted run logged at RUN (its `run.mcap` or folder): its map,
    /// the floor it swept, the plan's first waypoint not yet reached. Leave the robot
    /// where it stopped (or put it back there): it starts from the pose the run ended
    /// with, as a weak prior. Refused when RUN followed another plan, ran in another
    /// room, was done, or ends before its first map.
    #[arg(long, value_name = "RUN")]
    pub resume: Option<PathBuf>,
    /// The camera: the webcam, or `--camera-source PATH` (a rehearsal from a file).
    #[command(flatten)]
    pub camera_source: CameraSourceArg,
}

/// Run `roomba run`.
pub fn run(args: &Args) -> anyhow::Result<ExitCode> {
    // Everything that can be wrong is checked here, before a thread or a motor starts.
    let mut cfg = Config::load(&args.config)?;
    if let Some(port) = &args.port {
        cfg.drive.serial_path = port.clone();
    }
    let plan = load_checked_plan(&cfg, &args.plan)?;
    let resume = match &args.resume {
        Some(run) => Some(resume_from_file(run, &cfg, &plan.waypoints)?),
        None => None,
    };
    if let Some(r) = &resume {
        eprintln!("{}", resume_line(r, plan.waypoints.len()));
    }
    let motors_path = args
        .motors
        .clone()
        .unwrap_or_else(|| cfg.drive.calib_file.clone());
    let motors = MotorCalib::load_file(&motors_path).with_context(|| {
        format!(
            "refusing to move without a valid motor calibration (run `roomba calibrate` to make {})",
            motors_path.display()
        )
    })?;
    let camera = CameraModel::load(&args.camera).with_context(|| {
        format!(
            "refusing to move without a valid camera calibration (run `roomba calibrate camera` to make {})",
            args.camera.display()
        )
    })?;
    check_measured(
        &[
            (motors.measured, &motors_path, "roomba calibrate"),
            (
                camera.measured,
                &args.camera,
                "roomba calibrate camera --images DIR",
            ),
        ],
        args.allow_uncalibrated,
    )?;
    let calib = motors.calib;
    let mut probe = SerialConnector::new(&cfg.drive.serial_path, cfg.drive.baud);
    drop(
        probe
            .connect()
            .context("refusing to start: the motor board's serial port cannot be opened")?,
    );
    let clock = MonotonicClock::new();
    let shared: Arc<dyn Clock> = Arc::new(clock.clone());
    let first = args
        .camera_source
        .open(
            &cfg.vision.camera,
            camera.width,
            camera.height,
            shared.clone(),
        )
        .context("refusing to start: the camera cannot be opened")?;

    // The live view last: it is dropped (and so stopped) on every way out from here.
    let live =
        start_live(args.live, &cfg).context("refusing to start: the live view cannot be served")?;

    let started = std::time::SystemTime::now();
    let folder = RunFolder::create(args.out.as_deref(), started)?;
    let timebase = Arc::new(WallTime::new(clock));
    let t0 = timebase.now();
    let start = start_pose(resume.as_ref(), &plan.waypoints);
    let motors_toml = std::fs::read_to_string(&motors_path).unwrap_or_default();
    let meta = Record::meta_from_files(
        &args.config,
        &args.plan,
        Some(&args.camera),
        "run",
        None,
        started,
    )?
    .with_run_start(motors_toml, t0, start)
    .with_resumed(resume.clone());
    let mut sink = Tee::new(folder.sink()?, live);
    sink.put(meta);

    let params = cfg.vision.camera.clone();
    let (w, h) = (camera.width, camera.height);
    let source = args.camera_source.camera_source.clone();
    let mut first = Some(first);
    let open = move || -> Result<Box<dyn FrameSource>, crate::hw::camera::CameraError> {
        match first.take() {
            Some(cam) => Ok(cam),
            None => open_source(source.as_deref(), &params, w, h, shared.clone()),
        }
    };
    let devices = Devices {
        timebase,
        camera: CameraFeed::Source(Box::new(open)),
        serial: SerialConnector::new(&cfg.drive.serial_path, cfg.drive.baud),
        frame_period: 1.0 / cfg.vision.camera.fps,
        sim: None,
        detection_errors: None,
    };
    let setup = ThreadedSetup {
        config: &cfg,
        camera,
        calib,
        plan: plan.waypoints,
        start,
        t0,
        faults: Default::default(),
        resume,
        stop_after: None,
    };
    let shutdown = Shutdown::default();
    shutdown.on_signals()?;
    let estop = EStop::default();
    estop.on_signals()?;
    let mut bar = ProgressDisplay::new(!args.json, &cfg);
    let result = run_threaded(&setup, devices, &shutdown, &estop, &mut sink, &mut |s| {
        bar.update(s)
    });
    let (log, live) = sink.into_parts();
    if let Some(live) = live {
        live.close();
    }
    let run = match result {
        Ok(r) => r,
        Err(e) => {
            // Keep what was logged; the run's error is the one to report.
            let _ = log.finish();
            return Err(e.into());
        }
    };
    bar.finish(&run.outcome);
    folder.finish(
        log,
        args.json,
        Some(&run.stats),
        &[format!("outcome                {}", run.outcome)],
    )?;
    Ok(if run.outcome == RunOutcome::Done {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(2)
    })
}

/// Refuse placeholder calibrations (`measured = false`) unless `allow`: each is
/// `(measured, file, the command that makes a real one)`. Allowed ones are warned of.
fn check_measured(files: &[(bool, &Path, &str)], allow: bool) -> anyhow::Result<()> {
    let placeholders: Vec<String> = files
        .iter()
        .filter(|(measured, _, _)| !measured)
        .map(|(_, path, cmd)| {
            format!(
                "{} is a placeholder (measured = false): `{cmd}` makes a measured one",
                path.display()
            )
        })
        .collect();
    if placeholders.is_empty() {
        return Ok(());
    }
    if allow {
        for p in &placeholders {
            tracing::warn!("--allow-uncalibrated: {p}");
            eprintln!("roomba: warning: driving uncalibrated: {p}");
        }
        return Ok(());
    }
    anyhow::bail!(
        "refusing to move with placeholder calibrations: {} (or pass --allow-uncalibrated to drive with them anyway)",
        placeholders.join("; ")
    )
}
