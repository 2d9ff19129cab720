//! Motor calibration and PID tuning (the library behind `roomba calibrate`) and the
//! camera's chessboard calibration: one home for everything that measures the robot.
//!
//! - `ladder`: a PWM ladder per motion axis measured from a tag in view;
//! - `check_drive`: the fitted model asked for the cruising speed each way of each
//!   translation axis, the base's remaining errors measured from the tag (`[body]`);
//! - `fit`: a least-squares fit of gain and deadband per axis with its residual, and a
//!   joint fit of every wheel's own gain and deadband and the rollers' strafe and yaw
//!   efficiencies from the same steps (the forward, strafe and rotate patterns
//!   together make every wheel observable);
//! - `tune` and `plant`: PID gains from the identified first-order-plus-delay model
//!   (SIMC start, refined by a search on the simulated closed loop), a step test
//!   reporting overshoot and settling;
//! - `rig`: the procedure is written against [`Rig`] ("observe the robot's pose from a
//!   tag", "apply this PWM for T seconds, then stop and settle"); `sim_rig` (virtual
//!   MegaPi plus simulated camera) and `robot_rig` (USB camera, real MegaPi) implement it;
//! - `observe`: the robot's pose at rest, the median over frames of one tag's view,
//!   the tag held from a step's start to its end;
//! - `chessboard`: camera intrinsics from chessboard views;
//! - `spot`: where in the world to put the robot down to calibrate;
//! - here: the whole procedure ([`calibrate`]) and the atomic write of `calib/motors.toml`.

mod check_drive;
pub mod chessboard;
mod fit;
mod ladder;
mod observe;
pub mod plant;
mod rig;
pub mod robot_rig;
pub mod sim_rig;
pub mod spot;
mod tune;

pub use check_drive::{check_drive, fit_body, CheckMove};
pub use fit::{fit_axis, fit_wheels, identify, screen};
pub use ladder::{
    measure_axis, twist_of_motion, Axis, AxisFit, AxisPlan, CalibPlan, Sample, MIN_MOVING_STEPS,
};
pub use observe::{
    median_pose, sightings, Sighting, TagLock, MIN_SIGHTINGS, MORE_OBSERVATIONS, OBSERVATIONS,
};
pub use rig::{check_wheels, DriverRig, Rig, RigEnv};
pub use tune::{step_test, tune, StepResult, Tuning};

use crate::control::ControlParams;
use crate::drive::{DriveParams, Mecanum, MotorCalib, WheelsCalib};
use std::fmt;
use std::path::{Path, PathBuf};

/// Errors of the calibration procedure, with the values involved.
#[derive(Debug, thiserror::Error)]
pub enum CalibError {
    /// No tag in view when a measurement was needed.
    #[error("no AprilTag in view {when}: place the robot facing a tag 0.4-1.0 m away and retry")]
    NoTag {
        /// Which measurement.
        when: String,
    },
    /// A stop signal (Ctrl-C, SIGTERM, SIGHUP, SIGQUIT) ended the calibration; the
    /// rig sent the stop frames before returning this.
    #[error("interrupted by {signal}: wheels stopped")]
    Interrupted {
        /// The signal's name.
        signal: &'static str,
    },
    /// A ladder step tripped a limit (moved too far, or came too close to the tag): it
    /// was cut short, the robot stopped and backed off by the same drive reversed.
    #[error("step at PWM {pwm:?} aborted: {reason}; the robot stopped and backed off. Place it farther from the tag (0.6-1.0 m) and retry")]
    StepLimit {
        /// The step's PWM (FL, FR, BL, BR).
        pwm: [i16; 4],
        /// Which limit, with the value seen.
        reason: String,
    },
    /// A wheel did not move the robot in the first check before the ladder.
    #[error("wheel check: the {wheel} wheel (port {port}) did not move the robot at PWM {pwm} for {hold} s (moved {moved_mm:.1} mm, {turned_deg:.1} deg): check its cable, [drive] ports and the battery")]
    WheelCheck {
        /// Which wheel (FL, FR, BL, BR).
        wheel: &'static str,
        /// Its port.
        port: u8,
        /// The pulse's PWM.
        pwm: i16,
        /// The pulse's length, s.
        hold: f64,
        /// Translation seen, mm.
        moved_mm: f64,
        /// Rotation seen, degrees.
        turned_deg: f64,
    },
    /// The rig failed (serial, camera, simulator).
    #[error("calibration rig failed {when}: {message}")]
    Rig {
        /// Which step.
        when: String,
        /// The rig's message.
        message: String,
    },
    /// Too few ladder steps produced motion to fit a line.
    #[error("{axis}: only {moving} of {total} ladder steps moved the robot; need at least {MIN_MOVING_STEPS} (raise the ladder's PWM)")]
    TooFewMoving {
        /// Axis name.
        axis: &'static str,
        /// Steps that moved.
        moving: usize,
        /// Steps tried.
        total: usize,
    },
    /// The fit is not physical (negative gain, deadband outside the PWM range).
    #[error("{axis}: fit is not physical: gain {gain} rad/s per PWM, deadband {deadband} PWM")]
    BadFit {
        /// Axis name.
        axis: &'static str,
        /// Fitted gain.
        gain: f64,
        /// Fitted deadband.
        deadband: f64,
    },
    /// The robot moved against the commanded direction.
    #[error("{axis}: PWM {pwm} moved the robot the wrong way ({speed:.3} wheel rad/s): check [drive] signs and ports")]
    WrongDirection {
        /// Axis name.
        axis: &'static str,
        /// The PWM.
        pwm: f64,
        /// Measured wheel speed.
        speed: f64,
    },
    /// A bad plan or model parameter.
    /// The fitted calibration has a value `calib/motors.toml` does not accept (e.g. a
    /// roller efficiency beyond what rollers do): nothing is written.
    #[error("the calibration measured {field}: not written; check the tag's placement and the floor, and retry")]
    Implausible {
        /// The key, what was expected and what was found.
        field: crate::settings::FieldError,
    },
    #[error("invalid calibration setting {key}: {message}")]
    Invalid {
        /// Setting.
        key: &'static str,
        /// What was expected and found.
        message: String,
    },
    /// Writing the calibration file failed; the old file is untouched.
    #[error("{path}: cannot write calibration ({step}): {source}; the previous file is unchanged")]
    Write {
        /// Target file.
        path: PathBuf,
        /// Which step failed.
        step: &'static str,
        /// Why.
        source: std::io::Error,
    },
    /// Serialization of the file failed.
    #[error("{0}")]
    Drive(#[from] crate::drive::DriveError),
    /// The simulator (the observation rig in simulation) failed.
    #[error(transparent)]
    Sim(#[from] crate::sim::SimError),
    /// The vision stage failed.
    #[error(transparent)]
    Vision(#[from] crate::vision::VisionError),
    /// A chessboard spec, view or calibration is not usable.
    #[error("chessboard: {0}")]
    Chessboard(String),
    /// An OpenCV call of the chessboard calibration failed.
    #[error("opencv: {0}")]
    OpenCv(#[from] opencv::Error),
}

/// Everything a calibration run found, printable for the user.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibReport {
    /// Per-axis fits with their samples.
    pub fits: [AxisFit; 3],
    /// The joint per-wheel fit of the same samples.
    pub wheels: WheelsCalib,
    /// The check drive's moves (its fit is `calib.body`).
    pub moves: Vec<CheckMove>,
    /// PID tuning and step tests.
    pub tuning: Tuning,
    /// The file contents to write.
    pub calib: MotorCalib,
}

impl fmt::Display for CalibReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for fit in &self.fits {
            let c = &fit.calib;
            writeln!(
                f,
                "{:<8} gain {:.5} rad/s per PWM  deadband {:.1} PWM  residual {:.3} rad/s ({} steps)",
                fit.axis.name(),
                c.gain,
                c.deadband,
                c.residual,
                fit.samples.len()
            )?;
        }
        let w = &self.wheels;
        for (name, c) in ["FL", "FR", "BL", "BR"].iter().zip(w.to_array()) {
            let (rg, rd) = c.line(false);
            writeln!(
                f,
                "wheel {name} gain {:.5} rad/s per PWM  deadband {:.1} PWM  (backward {:.5}, {:.1})",
                c.gain, c.deadband, rg, rd
            )?;
        }
        writeln!(
            f,
            "rollers  strafe efficiency {:.3}  rotate efficiency {:.3}  residual {:.3} rad/s",
            w.strafe, w.rotate, w.residual
        )?;
        // What the bend costs at full PWM: the line would promise this much more.
        writeln!(
            f,
            "curve    {:.1} % below the line at full PWM{}",
            100.0 * w.curvature,
            if w.curvature > 0.0 {
                ""
            } else {
                " (straight: the steps ask for no bend)"
            }
        )?;
        if let Some(b) = &self.calib.body {
            writeln!(
                f,
                "check    at {:.2} m/s ({} moves), per m/s asked for: along, across, turn",
                b.speed,
                self.moves.len()
            )?;
            for (name, col, along) in [
                ("forward", b.forward, 0),
                ("backward", b.backward, 0),
                ("left", b.left, 1),
                ("right", b.right, 1),
            ] {
                writeln!(
                    f,
                    "  {name:<8} {:6.1} %  {:+5.1} %  {:+.3} rad/m",
                    100.0 * col[along],
                    100.0 * col[1 - along],
                    col[2]
                )?;
            }
        }
        let t = &self.tuning;
        let loops = [
            (
                "position",
                t.pid.position.kp,
                t.simc.0,
                &t.position_step,
                "m",
                t.position_ok,
            ),
            (
                "heading",
                t.pid.heading.kp,
                t.simc.1,
                &t.heading_step,
                "rad",
                t.heading_ok,
            ),
        ];
        for (name, kp, simc, step, unit, ok) in loops {
            let spec = if ok {
                ""
            } else {
                "  (no gain met the overshoot spec: SIMC kept)"
            };
            writeln!(
                f,
                "{name:<8} kp {kp:.3} (SIMC {simc:.3}): step {:.2} {unit} overshoot {:.1} % settling {:.2} s{spec}",
                step.step,
                100.0 * step.overshoot,
                step.settling,
            )?;
        }
        Ok(())
    }
}

/// The whole procedure: ladders, fits, tuning. Nothing is written.
pub fn calibrate(
    rig: &mut dyn Rig,
    drive: &DriveParams,
    control: &ControlParams,
    plan: &CalibPlan,
) -> Result<CalibReport, CalibError> {
    let fits = identify(rig, drive, plan)?;
    // The delay the rig measured (on the robot: capture stamp to pose) over the plan's.
    let measured;
    let plan = match rig.measured_delay() {
        Some(d) => {
            tracing::info!("tuning for the measured capture-to-pose delay {d:.3} s");
            measured = CalibPlan {
                delay: d,
                ..plan.clone()
            };
            &measured
        }
        None => plan,
    };
    let wheels = fit_wheels(&Mecanum::new(drive), &fits)?;
    let mut calib = MotorCalib {
        forward: fits[0].calib,
        strafe: fits[1].calib,
        rotate: fits[2].calib,
        wheels: Some(wheels),
        body: None,
        pid: None,
    };
    // What the wheels do together at the speed the plan is driven at: the few per
    // cent each wheel's fit is off add up to a base that curves or crabs.
    let (body, moves) = check_drive(rig, drive, &calib, control.max_speed)?;
    calib.body = Some(body);
    let tuning = tune(drive, control, &calib, plan)?;
    calib.pid = Some(tuning.pid);
    // What `roomba run` would refuse to load is not a calibration.
    calib
        .validate()
        .map_err(|field| CalibError::Implausible { field })?;
    Ok(CalibReport {
        fits,
        wheels,
        moves,
        tuning,
        calib,
    })
}

/// Write `report`'s calibration to `path` atomically (unless `dry_run`) and return the
/// file's text, which the CLI prints either way.
pub fn save(report: &CalibReport, path: &Path, dry_run: bool) -> Result<String, CalibError> {
    let text = report
        .calib
        .to_toml("calib/motors.toml: written by `roomba calibrate`")?;
    if !dry_run {
        write_atomic(path, text.as_bytes())?;
    }
    Ok(text)
}

/// Replace `path` with `bytes` so that a crash or error at any point leaves either the
/// old file or the new one, never a torn one ([`crate::files::write_atomic`]).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), CalibError> {
    crate::files::write_atomic(path, bytes).map_err(|e| CalibError::Write {
        path: path.to_path_buf(),
        step: e.step,
        source: e.source,
    })
}
