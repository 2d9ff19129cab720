//! The calibration rig: what the procedure needs of the robot (observe a pose from a tag, apply PWM then stop and settle), and `DriverRig`, the rig over the real serial driver.

use super::*;
use crate::geometry::Pose2;
use crate::hw::serial::{Connector, MotorDriver, TickOutcome};
use crate::hw::signals::{signal_name, StopSignal};
use crate::msg::WheelPwm;
use crate::time::Time;
use nalgebra::Vector2;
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
    /// The capture-to-pose delay measured while observing, s, if the rig measures it
    /// (the robot does; the simulator's is configured). Default: none.
    fn measured_delay(&self) -> Option<f64> {
        None
    }
    /// Where the tag the last observation was measured against stands, in the frame of
    /// [`Rig::observe`]'s poses, if the rig knows: the ladder turns to face it before
    /// each axis. Default: unknown.
    fn tag_position(&self) -> Option<Vector2<f64>> {
        None
    }
}

/// A pulse's motion below both of these counts as "the wheel did not turn": m, rad
/// (tag-pose noise at rest is a few mm and a fraction of a degree).
const CHECK_MIN_MOVE: f64 = 0.003;
/// See [`CHECK_MIN_MOVE`].
const CHECK_MIN_TURN: f64 = 0.01;

/// The first check before any ladder: each wheel alone gets a short low-PWM pulse
/// forward, which must move the robot (a mecanum wheel alone moves the base diagonally
/// and turns it), then the same pulse back. A wheel that does not turn (unplugged,
/// wrong port, flat battery) fails it by name before the ladder drives hard.
pub fn check_wheels(
    rig: &mut dyn Rig,
    ports: [u8; 4],
    pwm: i16,
    hold: f64,
) -> Result<(), CalibError> {
    const NAMES: [&str; 4] = ["FL", "FR", "BL", "BR"];
    for (i, wheel) in NAMES.iter().enumerate() {
        let no_tag = |when: &str| CalibError::NoTag {
            when: format!("{when} the {wheel} wheel's check"),
        };
        let before = rig.observe()?.ok_or_else(|| no_tag("before"))?;
        let mut p = [0i16; 4];
        p[i] = pwm;
        rig.drive(WheelPwm(p), hold)?;
        let after = rig.observe()?.ok_or_else(|| no_tag("after"))?;
        let delta = before.inverse().compose(&after);
        let moved = delta.translation().norm();
        let turned = crate::geometry::wrap_angle(delta.yaw).abs();
        if !(moved > CHECK_MIN_MOVE || turned > CHECK_MIN_TURN) {
            return Err(CalibError::WheelCheck {
                wheel,
                port: ports[i],
                pwm,
                hold,
                moved_mm: 1000.0 * moved,
                turned_deg: turned.to_degrees(),
            });
        }
        p[i] = -pwm;
        rig.drive(WheelPwm(p), hold)?;
    }
    Ok(())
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
    /// Called on every tick while a step's PWM is on: a reason to cut the step short
    /// (it moved too far, the tag is too close), if any. Default: none.
    fn step_limit(&mut self) -> Result<Option<String>, CalibError> {
        Ok(None)
    }
    /// The capture-to-pose delay measured so far, s (see [`Rig::measured_delay`]).
    fn measured_delay(&self) -> Option<f64> {
        None
    }
    /// See [`Rig::tag_position`].
    fn tag_position(&self) -> Option<Vector2<f64>> {
        None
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

impl<C: Connector, E: RigEnv> DriverRig<'_, C, E> {
    /// Undo a cut-short step: the same PWM reversed for as long as it was on (no
    /// limit checks: it moves away from where the limit tripped), then stop and settle.
    fn back_off(&mut self, pwm: WheelPwm, held: f64) -> Result<(), CalibError> {
        let back = WheelPwm(pwm.0.map(|p| -p));
        let end = self.env.now() + held.max(0.0);
        let give_up = end + self.settle + self.connect_timeout;
        let mut off = None;
        loop {
            self.check_stop()?;
            let now = self.env.now();
            let want = if now < end - TIME_EPS {
                back
            } else {
                WheelPwm::STOP
            };
            self.driver.command(now, want);
            let outcome = self.driver.tick(now);
            self.env.on_tick(outcome)?;
            if outcome == TickOutcome::Sent(WheelPwm::STOP)
                && off.is_none()
                && now >= end - TIME_EPS
            {
                off = Some(now);
            }
            match off {
                Some(b) if now >= b + self.settle - TIME_EPS => return Ok(()),
                _ if now > give_up => {
                    let _ = self.driver.stop();
                    return Err(rig_error("backing off", "the back-off did not finish"));
                }
                _ => {}
            }
            self.advance(now)?;
        }
    }
}

fn rig_error(when: &str, e: impl fmt::Display) -> CalibError {
    CalibError::Rig {
        when: when.into(),
        message: e.to_string(),
    }
}

impl<C: Connector, E: RigEnv> Rig for DriverRig<'_, C, E> {
    fn measured_delay(&self) -> Option<f64> {
        self.env.measured_delay()
    }

    fn tag_position(&self) -> Option<Vector2<f64>> {
        self.env.tag_position()
    }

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
        let mut tripped: Option<(String, f64)> = None;
        loop {
            self.check_stop()?;
            let now = self.env.now();
            if let (Some(a), None, None) = (on, off, &tripped) {
                if let Some(reason) = self.env.step_limit()? {
                    tracing::warn!("ladder step {:?} cut short: {reason}", pwm.0);
                    tripped = Some((reason, now - a));
                }
            }
            let want = if tripped.is_none() && (on.is_none() || now < end - TIME_EPS) {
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
                (Some(a), Some(b)) if now >= b + self.settle - TIME_EPS => {
                    if let Some((reason, held)) = tripped {
                        self.back_off(pwm, held)?;
                        return Err(CalibError::StepLimit { pwm: pwm.0, reason });
                    }
                    return Ok(b - a);
                }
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
