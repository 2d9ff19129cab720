//! The calibration rig: what the procedure needs of the robot (observe a pose from a tag, apply PWM then stop and settle), and `DriverRig`, the rig over the real serial driver.

use super::*;
use crate::geometry::Pose2;
use crate::hw::serial::{Connector, MotorDriver, TickOutcome};
use crate::hw::signals::{signal_name, StopSignal};
use crate::msg::{TagDetections, WheelPwm};
use crate::time::Time;
use std::fmt;

/// What the procedure needs from the robot or the simulator.
pub trait Rig {
    /// The robot's pose (`base_link`) in a fixed frame, from the tag in view (e.g.
    /// `rel.inverse()` of a `TagMeasurement`), with the robot at rest; `None` if no tag
    /// is visible. No SLAM is involved.
    fn observe(&mut self) -> Result<Option<Pose2>, CalibError>;
    /// Apply `pwm` (physical direction, FL FR BL BR) for about `duration` seconds, then
    /// stop and wait until the robot is at rest again. Returns the time the PWM was
    /// actually applied (a driver sending at a fixed rate rounds to its period).
    fn drive(&mut self, pwm: WheelPwm, duration: f64) -> Result<f64, CalibError>;
}

/// The robot's pose in the frame of one tag, from a frame's detections: the tag `id`
/// if given (keep the same tag for a whole ladder), else the nearest one. For
/// [`Rig::observe`]: the tag is fixed, so this pose moves exactly as the robot does.
pub fn pose_from_tags(dets: &TagDetections, id: Option<u32>) -> Option<(u32, Pose2)> {
    dets.tags
        .iter()
        .filter(|m| id.is_none_or(|want| m.id == want) && m.rel.is_finite())
        .min_by(|a, b| {
            a.rel
                .translation()
                .norm()
                .total_cmp(&b.rel.translation().norm())
        })
        .map(|m| (m.id, m.rel.inverse()))
}

/// Time, waiting and the tag pose for a [`DriverRig`]: on the robot `wait_until`
/// sleeps and `observe` asks the camera; in the simulator `wait_until` steps the
/// physics (and the virtual MegaPi) and `observe` renders and detects.
pub trait RigEnv {
    /// Current time on the pipeline's clock, s.
    fn now(&self) -> Time;
    /// Let time pass until `t`; returns at once if `t` is not in the future.
    fn wait_until(&mut self, t: Time) -> Result<(), CalibError>;
    /// The robot's pose from the tag in view, at rest (see [`Rig::observe`]).
    fn observe(&mut self) -> Result<Option<Pose2>, CalibError>;
    /// Called after every driver tick with what it did, so a simulated board can take
    /// the frames just sent before time moves on (lock-step). Default: nothing.
    fn on_tick(&mut self, outcome: TickOutcome) -> Result<(), CalibError> {
        let _ = outcome;
        Ok(())
    }
}

/// A [`Rig`] that drives through the real MegaPi driver (watchdog, fixed-rate resend):
/// the same code path on the robot and on the simulator's virtual board.
pub struct DriverRig<'a, C: Connector, E: RigEnv> {
    /// The motor driver (connected on first use).
    pub driver: &'a mut MotorDriver<C>,
    /// Clock, waiting and tag poses.
    pub env: E,
    /// Time to wait after stopping for the wheels to spin down, s.
    pub settle: f64,
    /// Longest wait for the driver to connect, s.
    pub connect_timeout: f64,
    /// Set by the stop signals: checked before every driver tick (so within one
    /// driver period during a step's hold and settle) and before every observation;
    /// when set the rig sends the stop frames and returns [`CalibError::Interrupted`].
    pub stop: StopSignal,
}

/// Slack when comparing times that are sums of periods, s.
const TIME_EPS: f64 = 1e-9;

impl<C: Connector, E: RigEnv> DriverRig<'_, C, E> {
    /// Stop the wheels and fail if a stop signal arrived.
    fn check_stop(&mut self) -> Result<(), CalibError> {
        let Some(sig) = self.stop.raised() else {
            return Ok(());
        };
        if let Err(e) = self.driver.stop() {
            tracing::warn!("stop frames after {}: {e}", signal_name(sig));
        }
        Err(CalibError::Interrupted {
            signal: signal_name(sig),
        })
    }

    /// Tick the driver until it is running (banner or banner timeout passed).
    fn connect(&mut self) -> Result<(), CalibError> {
        let give_up = self.env.now() + self.connect_timeout;
        while !self.driver.is_running() {
            self.check_stop()?;
            let now = self.env.now();
            let outcome = self.driver.tick(now);
            self.env.on_tick(outcome)?;
            if let Some(f) = self.driver.fault() {
                return Err(rig_error("while connecting to the MegaPi", f));
            }
            if self.driver.is_running() {
                break;
            }
            if now > give_up {
                return Err(CalibError::Rig {
                    when: "while connecting to the MegaPi".into(),
                    message: format!("not running after {} s", self.connect_timeout),
                });
            }
            self.advance(now)?;
        }
        Ok(())
    }

    /// Wait for the driver's next deadline; an environment whose clock does not move
    /// past a due deadline would make the rig spin, so that is an error.
    fn advance(&mut self, now: Time) -> Result<(), CalibError> {
        let due = self.driver.next_deadline();
        self.env.wait_until(due)?;
        if due > now && self.env.now() < due {
            return Err(CalibError::Rig {
                when: "waiting for the motor driver".into(),
                message: format!(
                    "the clock stayed at {} s, before the deadline {due} s",
                    self.env.now()
                ),
            });
        }
        Ok(())
    }
}

fn rig_error(when: &str, e: impl fmt::Display) -> CalibError {
    CalibError::Rig {
        when: when.into(),
        message: e.to_string(),
    }
}

impl<C: Connector, E: RigEnv> Rig for DriverRig<'_, C, E> {
    fn observe(&mut self) -> Result<Option<Pose2>, CalibError> {
        self.check_stop()?;
        let pose = self.env.observe()?;
        self.check_stop()?;
        Ok(pose)
    }

    fn drive(&mut self, pwm: WheelPwm, duration: f64) -> Result<f64, CalibError> {
        if pwm == WheelPwm::STOP {
            return Err(CalibError::Invalid {
                key: "pwm",
                message: "a ladder step must not be all zeros".into(),
            });
        }
        self.check_stop()?;
        self.connect()?;
        // Start on a send boundary, so the on-time is a whole number of periods.
        self.env.wait_until(self.driver.next_deadline())?;
        self.check_stop()?;
        let end = self.env.now() + duration;
        let give_up = end + self.settle + self.connect_timeout;
        let (mut on, mut off) = (None, None);
        loop {
            self.check_stop()?;
            let now = self.env.now();
            let want = if on.is_none() || now < end - TIME_EPS {
                pwm
            } else {
                WheelPwm::STOP
            };
            self.driver.command(now, want);
            let outcome = self.driver.tick(now);
            self.env.on_tick(outcome)?;
            match outcome {
                TickOutcome::Sent(p) if p == pwm && on.is_none() => on = Some(now),
                TickOutcome::Sent(p) if p == WheelPwm::STOP && on.is_some() && off.is_none() => {
                    off = Some(now)
                }
                TickOutcome::Disconnected | TickOutcome::AwaitingBanner => {
                    return Err(rig_error(
                        "during a ladder step",
                        self.driver
                            .fault()
                            .map_or("the MegaPi link was lost".to_string(), |f| f.to_string()),
                    ));
                }
                _ => {}
            }
            match (on, off) {
                (Some(a), Some(b)) if now >= b + self.settle - TIME_EPS => return Ok(b - a),
                _ if now > give_up => {
                    return Err(CalibError::Rig {
                        when: "during a ladder step".into(),
                        message: format!("the step did not finish by t = {give_up:.2} s"),
                    })
                }
                _ => {}
            }
            self.advance(now)?;
        }
    }
}
