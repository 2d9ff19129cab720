//! PID tuning on the identified model and the closed-loop step test.

use super::*;
use crate::calibration::plant::ClosedLoop;
use crate::calibration::plant::{BasePlant, MotorParams};
use crate::control::{ControlParams, FollowStatus, Follower, PidGains};
use crate::drive::{DriveParams, Mecanum, MotorCalib, MotorModel, PidCalib};
use crate::geometry::Pose2;
use crate::planning::Waypoint;

/// Result of a simulated step of the follower.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepResult {
    /// Step size (m for position, rad for heading).
    pub step: f64,
    /// Largest excursion past the goal, as a fraction of the step.
    pub overshoot: f64,
    /// Time after which the error stays within 2 % of the step (or the arrival
    /// tolerance, if larger), s; infinite if it never settles.
    pub settling: f64,
    /// The follower reported the waypoint reached.
    pub arrived: bool,
}

/// Step sizes of the tuning step test: a typical coverage leg and a quarter turn.
const STEP_DISTANCE: f64 = 0.3;
/// See [`STEP_DISTANCE`].
const STEP_ANGLE: f64 = std::f64::consts::FRAC_PI_2;
/// Simulated duration of a step test, s.
const STEP_TEST_TIME: f64 = 12.0;
/// Control period of the simulated loop (the pipeline's 20 Hz), s.
const TUNE_PERIOD: f64 = 0.05;
/// Settling band as a fraction of the step (the usual 2 % criterion).
const SETTLE_FRACTION: f64 = 0.02;

/// The identified base as a plant: each wheel's own line and the rollers' efficiencies
/// when the calibration has them, else the mean gain and deadband of the three axes.
fn model_plant(drive: &DriveParams, calib: &MotorCalib, tau: f64, error: f64) -> BasePlant {
    let kin = Mecanum::new(drive);
    if let Some(w) = &calib.wheels {
        let motors = w.to_array().map(|c| MotorParams {
            gain: (1.0 - error) * c.gain,
            deadband: (1.0 + error) * c.deadband,
            tau,
        });
        return BasePlant::new(kin, motors, Pose2::identity()).with_slip(w.strafe, w.rotate);
    }
    let axes = [calib.forward, calib.strafe, calib.rotate];
    let m = MotorParams {
        gain: (1.0 - error) * axes.iter().map(|a| a.gain).sum::<f64>() / 3.0,
        deadband: (1.0 + error) * axes.iter().map(|a| a.deadband).sum::<f64>() / 3.0,
        tau,
    };
    BasePlant::new(kin, [m; 4], Pose2::identity())
}

/// Simulate a step of the follower with `control`'s gains on the identified model with
/// `plan.delay`, on the two mismatched plants of `plan.mismatch`, and return the worse:
/// a straight step (`rotate = false`) or a turn in place.
pub fn step_test(
    drive: &DriveParams,
    control: &ControlParams,
    calib: &MotorCalib,
    plan: &CalibPlan,
    rotate: bool,
) -> StepResult {
    let a = step_once(drive, control, calib, plan, rotate, plan.mismatch);
    let b = step_once(drive, control, calib, plan, rotate, -plan.mismatch);
    StepResult {
        step: a.step,
        overshoot: a.overshoot.max(b.overshoot),
        settling: a.settling.max(b.settling),
        arrived: a.arrived && b.arrived,
    }
}

/// One simulated step on the model with relative gain error `error`.
fn step_once(
    drive: &DriveParams,
    control: &ControlParams,
    calib: &MotorCalib,
    plan: &CalibPlan,
    rotate: bool,
    error: f64,
) -> StepResult {
    let (goal, step) = if rotate {
        (
            Waypoint {
                x: 0.0,
                y: 0.0,
                theta: Some(STEP_ANGLE),
            },
            STEP_ANGLE,
        )
    } else {
        (
            Waypoint {
                x: STEP_DISTANCE,
                y: 0.0,
                theta: Some(0.0),
            },
            STEP_DISTANCE,
        )
    };
    // Settle long enough for the delayed estimate to show where the robot really is.
    let mut control = control.clone();
    control.settle_time = control.settle_time.max(plan.delay + 3.0 * plan.tau);
    let control = &control;
    let follower = match Follower::new(control, &[goal]) {
        Ok(f) => f,
        Err(_) => {
            return StepResult {
                step,
                overshoot: f64::INFINITY,
                settling: f64::INFINITY,
                arrived: false,
            }
        }
    };
    let mut l = ClosedLoop::new(
        follower,
        MotorModel::new(drive, calib),
        model_plant(drive, calib, plan.tau, error),
        plan.delay,
        TUNE_PERIOD,
    );
    let band = if rotate {
        (SETTLE_FRACTION * step).max(control.heading_tolerance)
    } else {
        (SETTLE_FRACTION * step).max(control.arrival_tolerance)
    };
    let mut over: f64 = 0.0;
    let mut settled_at = 0.0;
    let mut arrived = false;
    while l.t < STEP_TEST_TIME {
        let out = l.step();
        arrived |= out.status == FollowStatus::Done;
        let pose = l.plant.pose();
        let progress = if rotate { pose.yaw } else { pose.x };
        over = over.max(progress - step);
        if (progress - step).abs() > band {
            settled_at = l.t;
        }
    }
    StepResult {
        step,
        overshoot: over.max(0.0) / step,
        settling: if settled_at >= STEP_TEST_TIME - TUNE_PERIOD {
            f64::INFINITY
        } else {
            settled_at
        },
        arrived,
    }
}

/// Tuned gains with their step tests.
#[derive(Debug, Clone, PartialEq)]
pub struct Tuning {
    /// Position and heading gains.
    pub pid: PidCalib,
    /// SIMC's starting proportional gains (position, heading).
    pub simc: (f64, f64),
    /// Step test of the chosen position gains.
    pub position_step: StepResult,
    /// Step test of the chosen heading gains.
    pub heading_step: StepResult,
    /// A position gain met the overshoot spec (else SIMC's gain is kept, and said so).
    pub position_ok: bool,
    /// A heading gain met the overshoot spec.
    pub heading_ok: bool,
}

/// Multipliers of the SIMC gain tried by the closed-loop search.
const SEARCH_FACTORS: [f64; 9] = [0.5, 0.7, 0.85, 1.0, 1.2, 1.5, 2.0, 2.5, 3.0];

/// PID gains from the identified model. The loop from commanded velocity to position
/// is an integrator behind the wheel lag `tau` and the localization delay: SIMC for an
/// integrating process, `Kc = 1 / (τc + θ)` with `θ = delay + tau` and `τc = θ`, gives
/// the start; the search then takes the fastest-settling gain on the simulated closed
/// loop whose overshoot stays within `max_overshoot`.
pub fn tune(
    drive: &DriveParams,
    control: &ControlParams,
    calib: &MotorCalib,
    plan: &CalibPlan,
) -> Result<Tuning, CalibError> {
    if !(plan.tau.is_finite() && plan.tau >= 0.0) {
        return Err(CalibError::Invalid {
            key: "tau",
            message: format!("must be a non-negative time constant (s), got {}", plan.tau),
        });
    }
    if !(plan.mismatch.is_finite() && (0.0..0.5).contains(&plan.mismatch)) {
        return Err(CalibError::Invalid {
            key: "mismatch",
            message: format!("must be a fraction in [0, 0.5), got {}", plan.mismatch),
        });
    }
    if !(plan.delay.is_finite() && plan.delay >= 0.0) {
        return Err(CalibError::Invalid {
            key: "delay",
            message: format!("must be a non-negative delay (s), got {}", plan.delay),
        });
    }
    let theta = plan.delay + plan.tau + 0.5 * TUNE_PERIOD;
    let simc = 1.0 / (2.0 * theta);
    let search = |rotate: bool| -> (f64, StepResult, bool) {
        let mut best: Option<(f64, StepResult)> = None;
        for f in SEARCH_FACTORS {
            let kp = simc * f;
            let mut c = control.clone();
            if rotate {
                c.heading = PidGains::new(kp, 0.0, 0.0);
            } else {
                c.position = PidGains::new(kp, 0.0, 0.0);
            }
            let r = step_test(drive, &c, calib, plan, rotate);
            let ok = r.arrived && r.overshoot <= plan.max_overshoot && r.settling.is_finite();
            let better = match &best {
                None => true,
                Some((_, b)) => ok && r.settling < b.settling,
            };
            if ok && better {
                best = Some((kp, r));
            }
        }
        match best {
            Some((kp, r)) => (kp, r, true),
            None => {
                let mut c = control.clone();
                if rotate {
                    c.heading = PidGains::new(simc, 0.0, 0.0);
                } else {
                    c.position = PidGains::new(simc, 0.0, 0.0);
                }
                (simc, step_test(drive, &c, calib, plan, rotate), false)
            }
        }
    };
    let (kp_pos, position_step, position_ok) = search(false);
    let (kp_yaw, heading_step, heading_ok) = search(true);
    Ok(Tuning {
        pid: PidCalib {
            position: PidGains::new(kp_pos, 0.0, 0.0),
            heading: PidGains::new(kp_yaw, 0.0, 0.0),
            delay: plan.delay,
        },
        simc: (simc, simc),
        position_step,
        heading_step,
        position_ok,
        heading_ok,
    })
}
