//! `roomba calibrate`: identify the motors (gain and deadband per motion axis) and tune
//! the follower's PID gains, on the robot or in the simulator, and write
//! `calib/motors.toml` atomically; `roomba calibrate camera` for the intrinsics.

use crate::app::calibrate_camera::{run_camera, CameraArgs};
use crate::app::camera_source::CameraSourceArg;
use crate::calibration::robot_rig::{
    calibrate_on_robot, RobotOptions, MAX_STEP_DISTANCE, MIN_TAG_RANGE,
};
use crate::calibration::sim_rig::calibrate_in_sim;
use crate::calibration::spot::{
    calibration_pose, calibration_pose_oblique, CALIBRATION_VIEW_ANGLE,
};
use crate::calibration::{save, CalibPlan};
use crate::config::Config;
use crate::geometry::Pose2;
use crate::sim::randomize::randomize;
use crate::sim::CameraMode;
use crate::vision::CameraModel;
use std::path::PathBuf;
use std::process::ExitCode;

/// Longest hold of one ladder step, s.
const MAX_HOLD: f64 = 1.2;
/// Highest ladder PWM on the robot (the simulator's ladder goes to 180): the top steps
/// add little to the fit and most of the risk.
const ROBOT_MAX_PWM: f64 = 120.0;

/// What to calibrate besides the motors.
#[derive(clap::Subcommand, Debug)]
pub enum Target {
    /// Camera intrinsics from chessboard images.
    Camera(CameraArgs),
}

/// Arguments of `roomba calibrate`.
#[derive(clap::Args, Debug)]
#[command(args_conflicts_with_subcommands = true)]
pub struct Args {
    /// Calibrate something else than the motors.
    #[command(subcommand)]
    pub target: Option<Target>,
    /// The config file.
    #[arg(long, short, default_value = "config.toml")]
    pub config: PathBuf,
    /// Camera calibration (intrinsics and mount).
    #[arg(long, default_value = "calib/camera.toml")]
    pub camera: PathBuf,
    /// Calibrate the simulated robot (virtual MegaPi, rendered camera) instead.
    #[arg(long)]
    pub sim: bool,
    /// In the simulator, synthesize detections instead of rendering frames.
    #[arg(long, requires = "sim")]
    pub fast: bool,
    /// In the simulator, where the robot is put down (x,y,yaw; it must face a tag);
    /// default: 0.7 m in front of the tag with the most free floor round that spot.
    #[arg(
        long,
        requires = "sim",
        value_delimiter = ',',
        allow_negative_numbers = true
    )]
    pub pose: Option<Vec<f64>>,
    /// In the simulator, domain randomization: the robot, camera and room drawn with
    /// the seed R, as `roomba sim --randomize R` draws them (printed).
    #[arg(long, value_name = "R", requires = "sim")]
    pub randomize: Option<u64>,
    /// On the robot: the `[world]` tag placements are surveyed, so poses are measured
    /// in the map frame and a step may pass from one tag to another. Without it, every
    /// pose is in the frame of the first tag seen, which must stay in view.
    #[arg(long, conflicts_with = "sim")]
    pub tags_surveyed: bool,
    /// On the robot: a step is cut short, stopped and backed off once the robot has
    /// moved this far from where the step began, m.
    #[arg(long, conflicts_with = "sim", default_value_t = MAX_STEP_DISTANCE, value_parser = positive_metres, allow_negative_numbers = true)]
    pub max_step: f64,
    /// On the robot: ... or once the nearest tag is nearer than this, m.
    #[arg(long, conflicts_with = "sim", default_value_t = MIN_TAG_RANGE, value_parser = positive_metres, allow_negative_numbers = true)]
    pub min_range: f64,
    /// On the robot: the MegaPi's serial port (default `[drive] serial_path`).
    #[arg(long, conflicts_with = "sim")]
    pub port: Option<PathBuf>,
    /// On the robot: where the camera frames come from.
    #[command(flatten)]
    pub camera_source: CameraSourceArg,
    /// Where to write the calibration (default `[drive] calib_file`).
    #[arg(long, short)]
    pub output: Option<PathBuf>,
    /// Print the result without writing it.
    #[arg(long)]
    pub dry_run: bool,
}

/// A distance flag: a finite number of metres in (0, 5].
fn positive_metres(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && v > 0.0 && v <= 5.0 => Ok(v),
        Ok(v) => Err(format!("expected metres in (0, 5], got {v}")),
        Err(_) => Err(format!("expected metres in (0, 5], got {s:?}")),
    }
}

/// `roomba calibrate --sim` without `--pose`: put down facing the tag with the most
/// room (else at `[sim] start_pose`); refused there, put down again off a tag's
/// normal, as a person would (seen head-on, a tag's orientation is ill-determined),
/// and retried once.
fn calibrate_sim_unplaced(
    cfg: &Config,
    camera: &CameraModel,
    plan: &CalibPlan,
) -> anyhow::Result<crate::calibration::CalibReport> {
    let Some((id, p)) = calibration_pose(&cfg.world) else {
        let [x, y, yaw] = cfg.sim.start_pose;
        return Ok(calibrate_in_sim(cfg, camera, Pose2::new(x, y, yaw), plan)?);
    };
    println!(
        "put down facing tag {id}: ({:.2}, {:.2}, {:.2})",
        p.x, p.y, p.yaw
    );
    let e = match calibrate_in_sim(cfg, camera, p, plan) {
        Ok(report) => return Ok(report),
        Err(e) => e,
    };
    let Some((id, p)) = calibration_pose_oblique(&cfg.world) else {
        return Err(e.into());
    };
    println!("refused from there: {e}");
    println!(
        "put down again facing tag {id} from {:.0} degrees off its normal: ({:.2}, {:.2}, {:.2})",
        CALIBRATION_VIEW_ANGLE.to_degrees(),
        p.x,
        p.y,
        p.yaw
    );
    Ok(calibrate_in_sim(cfg, camera, p, plan)?)
}

/// Run `roomba calibrate`.
pub fn run(args: &Args) -> anyhow::Result<ExitCode> {
    if let Some(Target::Camera(c)) = &args.target {
        return run_camera(c);
    }
    let mut cfg = Config::load(&args.config)?;
    let camera = CameraModel::load(&args.camera)?;
    // In the simulator the delay is the configured one; on the robot it is measured
    // while calibrating (capture stamp to pose) and `[sim]` is never read.
    let mut plan = CalibPlan::default();
    if args.sim {
        plan.delay = cfg.sim.delay;
    }
    // Short holds keep the tag in view when the wheels are mismatched (a slow
    // left side turns the robot while it creeps forward).
    for axis in plan.axes.iter_mut() {
        axis.max_hold = axis.max_hold.min(MAX_HOLD);
    }
    if args.sim && args.camera_source.path().is_some() {
        anyhow::bail!("--camera-source is for the robot; the simulator renders its own frames");
    }
    let report = if args.sim {
        if args.fast {
            cfg.sim.camera = CameraMode::Fast;
        }
        if let Some(r) = args.randomize {
            let (w, h) = (cfg.world.width, cfg.world.height);
            println!("{}", randomize(&mut cfg.sim, r, w, h));
        }
        match &args.pose {
            Some(v) if v.len() == 3 && v.iter().all(|x| x.is_finite()) => {
                calibrate_in_sim(&cfg, &camera, Pose2::new(v[0], v[1], v[2]), &plan)?
            }
            Some(v) => anyhow::bail!("--pose: expected three finite numbers x,y,yaw, got {v:?}"),
            None => calibrate_sim_unplaced(&cfg, &camera, &plan)?,
        }
    } else {
        for axis in plan.axes.iter_mut() {
            axis.pwm.retain(|p| *p < ROBOT_MAX_PWM);
            axis.pwm.push(ROBOT_MAX_PWM);
        }
        if let Some(port) = &args.port {
            cfg.drive.serial_path = port.clone();
        }
        let options = RobotOptions {
            tags_surveyed: args.tags_surveyed,
            camera_source: args.camera_source.camera_source.clone(),
            max_step: args.max_step,
            min_range: args.min_range,
        };
        calibrate_on_robot(&cfg, &camera, &plan, options)?
    };
    print!("{report}");
    let out = args
        .output
        .clone()
        .unwrap_or_else(|| cfg.drive.calib_file.clone());
    let text = save(&report, &out, args.dry_run)?;
    if args.dry_run {
        println!("--- {} (dry run, not written) ---\n{text}", out.display());
    } else {
        println!("wrote {}", out.display());
    }
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser, Debug)]
    struct Cli {
        #[command(flatten)]
        args: Args,
    }

    #[test]
    fn step_limits_default_to_the_constants_and_refuse_nonsense() {
        let a = Cli::try_parse_from(["calibrate"]).unwrap().args;
        assert_eq!(a.max_step, MAX_STEP_DISTANCE);
        assert_eq!(a.min_range, MIN_TAG_RANGE);
        let a = Cli::try_parse_from(["calibrate", "--max-step", "0.15", "--min-range", "0.4"])
            .unwrap()
            .args;
        assert_eq!((a.max_step, a.min_range), (0.15, 0.4));
        for bad in ["-0.1", "0", "NaN", "inf", "9", "far"] {
            let e = Cli::try_parse_from(["calibrate", "--max-step", bad])
                .unwrap_err()
                .to_string();
            assert!(
                e.contains("--max-step") && e.contains("expected metres in (0, 5]"),
                "{bad}: {e}"
            );
        }
        let e = Cli::try_parse_from(["calibrate", "--sim", "--port", "/dev/ttyUSB0"])
            .unwrap_err()
            .to_string();
        assert!(e.contains("--port"), "{e}");
    }
}
