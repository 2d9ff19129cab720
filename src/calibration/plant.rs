//! A first-order model of the mecanum base (PWM → wheel speed through gain, deadband
//! and lag → body twist → pose): what the calibration identifies, used to tune the PID
//! gains on a simulated closed loop and to test the follower without hardware.

use crate::control::{Follower, FollowerOutput};
use crate::drive::megapi::MAX_SPEED;
use crate::drive::{Mecanum, MotorModel};
use crate::geometry::{wrap_angle, Pose2};
use crate::msg::{PoseEstimate, Twist, WheelPwm};
use crate::time::Time;
use nalgebra::Matrix3;
use std::collections::VecDeque;

/// One wheel's motor as identified: `w = gain × (|pwm| - deadband)`, lagged by `tau`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotorParams {
    /// Wheel rad/s per PWM above the deadband.
    pub gain: f64,
    /// PWM below which the wheel does not turn.
    pub deadband: f64,
    /// First-order time constant of the wheel speed, s.
    pub tau: f64,
}

impl MotorParams {
    /// Steady-state wheel speed for a PWM (rad/s).
    pub fn steady_speed(&self, pwm: f64) -> f64 {
        let p = pwm.clamp(-f64::from(MAX_SPEED), f64::from(MAX_SPEED));
        let over = p.abs() - self.deadband;
        if over <= 0.0 {
            0.0
        } else {
            p.signum() * self.gain * over
        }
    }
}

/// The simulated base: four identical motors on a mecanum base.
#[derive(Debug, Clone, PartialEq)]
pub struct BasePlant {
    /// Geometry.
    kin: Mecanum,
    /// Motor model per wheel, order FL, FR, BL, BR.
    motors: [MotorParams; 4],
    /// Current wheel speeds, rad/s.
    wheels: [f64; 4],
    /// Current pose in `map`.
    pose: Pose2,
    /// Fraction of the kinematic (strafe, yaw) motion the rollers deliver: mecanum
    /// rollers slip sideways, which is why the calibration is per axis.
    efficiency: (f64, f64),
}

impl BasePlant {
    /// A plant at rest at `pose`, without roller slip.
    pub fn new(kin: Mecanum, motors: [MotorParams; 4], pose: Pose2) -> Self {
        Self {
            kin,
            motors,
            wheels: [0.0; 4],
            pose,
            efficiency: (1.0, 1.0),
        }
    }

    /// The same plant whose rollers deliver only `strafe` of the kinematic sideways
    /// speed and `rotate` of the yaw rate (both in (0, 1]).
    pub fn with_slip(mut self, strafe: f64, rotate: f64) -> Self {
        self.efficiency = (strafe, rotate);
        self
    }

    /// Body twist from the current wheel speeds, slip included.
    fn body_twist(&self) -> Twist {
        let t = self.kin.forward(&self.wheels);
        Twist::new(t.vx, t.vy * self.efficiency.0, t.wz * self.efficiency.1)
    }

    /// Apply `pwm` (physical direction) for `dt` seconds.
    pub fn step(&mut self, pwm: &WheelPwm, dt: f64) {
        if !(dt.is_finite() && dt > 0.0) {
            return;
        }
        let before = self.body_twist();
        for i in 0..4 {
            let m = &self.motors[i];
            let target = m.steady_speed(f64::from(pwm.0[i]));
            let alpha = if m.tau > 0.0 {
                1.0 - (-dt / m.tau).exp()
            } else {
                1.0
            };
            self.wheels[i] += (target - self.wheels[i]) * alpha;
        }
        let after = self.body_twist();
        // Trapezoidal twist over the step, integrated at the mid-step heading.
        let t = Twist::new(
            0.5 * (before.vx + after.vx),
            0.5 * (before.vy + after.vy),
            0.5 * (before.wz + after.wz),
        );
        let mid = self.pose.yaw + 0.5 * t.wz * dt;
        let (s, c) = mid.sin_cos();
        self.pose = Pose2::new(
            self.pose.x + (c * t.vx - s * t.vy) * dt,
            self.pose.y + (s * t.vx + c * t.vy) * dt,
            wrap_angle(self.pose.yaw + t.wz * dt),
        );
    }

    /// Pose in `map`.
    pub fn pose(&self) -> Pose2 {
        self.pose
    }

    /// Current body twist.
    pub fn twist(&self) -> Twist {
        self.body_twist()
    }

    /// Current wheel speeds, rad/s.
    pub fn wheel_speeds(&self) -> [f64; 4] {
        self.wheels
    }
}

/// Follower → motor model → plant, stepped at the control rate. The follower sees
/// the true pose `delay` seconds late, forward-predicted to now with the twists the
/// motor model expected (what a delay-compensating estimator does with its motion
/// model): the error left is what the plant did differently from the calibration.
#[derive(Debug, Clone)]
pub struct ClosedLoop {
    /// The controller under test.
    pub follower: Follower,
    /// Deadband compensation as calibrated.
    pub motors: MotorModel,
    /// The true base.
    pub plant: BasePlant,
    /// Localization delay, s.
    pub delay: f64,
    /// Control period, s.
    pub period: f64,
    /// Plant sub-steps per control period.
    pub substeps: u32,
    /// Position sigma reported with every estimate, m.
    pub sigma: f64,
    /// Simulated time, s.
    pub t: Time,
    /// (time, true pose at that time, expected twist commanded from then on).
    history: VecDeque<(Time, Pose2, Twist)>,
    /// The PWM being applied.
    pub pwm: WheelPwm,
}

impl ClosedLoop {
    /// A loop at t = 0.
    pub fn new(
        follower: Follower,
        motors: MotorModel,
        plant: BasePlant,
        delay: f64,
        period: f64,
    ) -> Self {
        Self {
            follower,
            motors,
            plant,
            delay: delay.max(0.0),
            period,
            substeps: 10,
            sigma: 0.01,
            t: 0.0,
            history: VecDeque::new(),
            pwm: WheelPwm::STOP,
        }
    }

    /// The pose the follower sees now: the newest true pose at least `delay` old,
    /// dead-reckoned forward with the expected twists commanded since.
    fn seen(&self) -> Pose2 {
        let cutoff = self.t - self.delay + 1e-9;
        let Some(k) = self.history.iter().rposition(|(t, _, _)| *t <= cutoff) else {
            return self.history.front().map_or(self.plant.pose(), |h| h.1);
        };
        let mut pose = self.history[k].1;
        for (_, _, tw) in self.history.iter().skip(k) {
            let d = Pose2::new(
                tw.vx * self.period,
                tw.vy * self.period,
                tw.wz * self.period,
            );
            pose = pose.compose(&d);
        }
        pose
    }

    /// One control period: read the (delayed, predicted) pose, command, integrate the plant.
    pub fn step(&mut self) -> FollowerOutput {
        self.history
            .push_back((self.t, self.plant.pose(), Twist::default()));
        let est = PoseEstimate {
            pose: self.seen(),
            cov: Matrix3::from_diagonal_element(self.sigma * self.sigma),
        };
        let out = self.follower.process(self.t, &est);
        let cmd = self.motors.command(&out.twist);
        self.pwm = cmd.pwm;
        if let Some(last) = self.history.back_mut() {
            last.2 = cmd.expected;
        }
        let h = self.period / f64::from(self.substeps.max(1));
        for _ in 0..self.substeps.max(1) {
            self.plant.step(&self.pwm, h);
        }
        self.t += self.period;
        while self.history.len() > 1 && self.history[1].0 <= self.t - self.delay - self.period {
            self.history.pop_front();
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::drive::DriveParams;

    #[test]
    fn deadband_and_steady_state() {
        let m = MotorParams {
            gain: 0.07,
            deadband: 40.0,
            tau: 0.1,
        };
        assert_eq!(m.steady_speed(30.0), 0.0);
        assert!((m.steady_speed(-140.0) + 7.0).abs() < 1e-12);
        let kin = Mecanum::new(&DriveParams::default());
        let mut p = BasePlant::new(kin, [m; 4], Pose2::identity());
        for _ in 0..200 {
            p.step(&WheelPwm([140; 4]), 0.01);
        }
        // 2 s at 7 rad/s × 0.03 m ≈ 0.42 m less the lag (~tau × v).
        let x = p.pose().x;
        assert!((x - (0.42 - 0.1 * 0.21)).abs() < 0.01, "{x}");
        assert!(p.pose().y.abs() < 1e-12);
    }
}
