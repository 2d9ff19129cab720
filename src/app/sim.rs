//! `roomba sim`: follow a plan in the simulator (rendered camera with the real detector,
//! virtual MegaPi on a pseudo-terminal answering the real serial driver), then print
//! and save the run's figures and pictures.

use crate::app::coverage::load_checked_plan;
use crate::app::progress::ProgressDisplay;
use crate::app::run_folder::{start_live, RunFolder};
use crate::config::Config;
use crate::drive::MotorCalib;
use crate::estimation::DelayMode;
use crate::geometry::Pose2;
use crate::runlog::sink::{Sink, Tee};
use crate::runlog::Record;
use crate::runtime::resume::{resume_from_file, resume_line};
use crate::runtime::sim_devices::{sim_devices, sim_devices_at};
use crate::runtime::start_pose;
use crate::runtime::threaded::{run_threaded, EStop, Shutdown, ThreadedSetup};
use crate::runtime::{run_lockstep_recorded, SimSetup};
use crate::sim::randomize::randomize;
use crate::sim::CameraMode;
use crate::vision::CameraModel;
use std::net::SocketAddr;
use std::path::PathBuf;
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
    /// Drive every stage in simulated time, one control period at a time
    /// (deterministic; the default unless `--speed` is given).
    #[arg(long, conflicts_with = "speed")]
    pub lockstep: bool,
    /// Run the threaded pipeline against the simulator paced at X times real time
    /// (1 = real time), the virtual MegaPi answering on its pty.
    #[arg(long, value_name = "X")]
    pub speed: Option<f64>,
    /// Render camera frames and run the real detector (default from `[sim] camera`).
    #[arg(long, conflicts_with = "fast")]
    pub render: bool,
    /// Synthesize detections from geometry instead of rendering (long experiments).
    #[arg(long)]
    pub fast: bool,
    /// Seed of every noise source (default `[sim] seed`).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Domain randomization: draw every mismatch of the simulated robot, camera and
    /// room from its documented range with the seed R (independent of `--seed`; the
    /// same R in `roomba calibrate --sim` is the same robot). The draw is printed and
    /// stored in the run log.
    #[arg(long, value_name = "R")]
    pub randomize: Option<u64>,
    /// Continue the interrupted run logged at RUN (its `run.mcap` or folder): its map,
    /// the floor it swept and the plan's first waypoint it had not reached; the
    /// simulated robot stands where it left it. Refused when RUN followed another
    /// plan, ran in another room, was done, or ends before its first map.
    #[arg(long, value_name = "RUN")]
    pub resume: Option<PathBuf>,
    /// End the run after this much simulated time as if it were interrupted (stop
    /// frames sent, log closed), so that it can be resumed.
    #[arg(long, value_name = "SECONDS")]
    pub stop_after: Option<f64>,
    /// Override `[ekf] delay_mode`.
    #[arg(long, value_enum)]
    pub delay_mode: Option<DelayArg>,
    /// Output folder (default `runs/<timestamp>`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Print the summary as one JSON object.
    #[arg(long)]
    pub json: bool,
    /// Serve the run live to Foxglove (WebSocket) on ADDR, best with `--speed` (a
    /// lock-step run outpaces any viewer). Bound to 127.0.0.1:8765 (this machine only)
    /// unless told: `--live 0.0.0.0:8765` serves the network.
    #[arg(long, value_name = "ADDR", num_args = 0..=1,
          default_missing_value = crate::runtime::live::DEFAULT_ADDR)]
    pub live: Option<SocketAddr>,
}

/// Largest `--speed`: beyond it the rendered camera and the detector cannot keep up
/// on the robot's class of CPU and the run measures the machine, not the robot.
const MAX_SPEED: f64 = 20.0;

/// Run `roomba sim`.
pub fn run(args: &Args) -> anyhow::Result<ExitCode> {
    let mut cfg = Config::load(&args.config)?;
    let plan = load_checked_plan(&cfg, &args.plan)?;
    let camera = CameraModel::load(&args.camera)?;
    let calib = MotorCalib::load(&args.motors)?;
    if let Some(x) = args.speed {
        if !(x.is_finite() && x > 0.0 && x <= MAX_SPEED) {
            anyhow::bail!("--speed: expected a factor of real time in (0, {MAX_SPEED}], got {x}");
        }
    }
    if let Some(s) = args.stop_after {
        if !(s.is_finite() && s > 0.0) {
            anyhow::bail!("--stop-after: expected a positive number of seconds, got {s}");
        }
    }
    let resume = match &args.resume {
        Some(run) => Some(resume_from_file(run, &cfg, &plan.waypoints)?),
        None => None,
    };
    if let Some(r) = &resume {
        eprintln!("{}", resume_line(r, plan.waypoints.len()));
    }
    if args.fast {
        cfg.sim.camera = CameraMode::Fast;
    } else if args.render {
        cfg.sim.camera = CameraMode::Render;
    }
    if let Some(seed) = args.seed {
        cfg.sim.seed = seed;
    }
    let drawn = args.randomize.map(|r| {
        let (w, h) = (cfg.world.width, cfg.world.height);
        randomize(&mut cfg.sim, r, w, h)
    });
    if let Some(d) = &drawn {
        // Beside a JSON summary on stdout, the block goes to stderr.
        if args.json {
            eprintln!("{d}");
        } else {
            println!("{d}");
        }
    }
    if let Some(m) = args.delay_mode {
        cfg.ekf.delay_mode = match m {
            DelayArg::Replay => DelayMode::Replay,
            DelayArg::LaggedForward => DelayMode::LaggedForward,
            DelayArg::None => DelayMode::None,
        };
    }
    // Dropped (and so stopped) on every way out of this function.
    let live = start_live(args.live, &cfg)?;
    let started = std::time::SystemTime::now();
    let folder = RunFolder::create(args.out.as_deref(), started)?;
    let camera_mode = match cfg.sim.camera {
        CameraMode::Render => "render",
        CameraMode::Fast => "fast",
    };
    let mode = match args.speed {
        None => format!("sim-lockstep-{camera_mode}"),
        Some(x) => format!("sim-threaded-{camera_mode}-x{x}"),
    };
    let start = start_pose(resume.as_ref(), &plan.waypoints);
    let motors_toml = std::fs::read_to_string(&args.motors).unwrap_or_default();
    let meta = Record::meta_from_files(
        &args.config,
        &args.plan,
        Some(&args.camera),
        &mode,
        Some(cfg.sim.seed),
        started,
    )?
    .with_run_start(motors_toml, 0.0, start)
    .with_randomized(drawn)
    .with_resumed(resume.clone());
    let mut sink = Tee::new(folder.sink()?, live);
    sink.put(meta);
    let stats = match args.speed {
        None => {
            let setup = SimSetup {
                config: &cfg,
                camera,
                calib,
                plan: plan.waypoints,
                resume,
                stop_after: args.stop_after,
            };
            run_lockstep_recorded(&setup, &mut sink)?;
            None
        }
        Some(speed) => {
            let setup = ThreadedSetup {
                config: &cfg,
                camera: camera.clone(),
                calib,
                plan: plan.waypoints,
                start,
                t0: 0.0,
                faults: Default::default(),
                stop_after: args.stop_after,
                resume: resume.clone(),
            };
            // The simulated robot stands where the run resumed left it.
            let devices = match resume.as_ref().and_then(|r| r.true_pose) {
                Some([x, y, yaw]) => sim_devices_at(&cfg, &camera, Pose2::new(x, y, yaw), speed)?,
                None => sim_devices(&cfg, &camera, start, speed)?,
            };
            let shutdown = Shutdown::default();
            shutdown.on_signals()?;
            let estop = EStop::default();
            estop.on_signals()?;
            let mut bar = ProgressDisplay::new(!args.json, &cfg);
            let run = run_threaded(&setup, devices, &shutdown, &estop, &mut sink, &mut |s| {
                bar.update(s)
            })?;
            bar.finish(&run.outcome);
            Some(run.stats)
        }
    };
    let (log, live) = sink.into_parts();
    if let Some(live) = live {
        live.close();
    }
    let summary = folder.finish(log, args.json, stats.as_ref(), &[])?;
    Ok(if summary.plan_complete && summary.collisions == 0 {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(2)
    })
}
