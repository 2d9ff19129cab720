//! A PID controller with output limit, anti-windup and derivative on the measured
//! error rate, stepped with an explicit `dt` (no clock reads).

use serde::{Deserialize, Serialize};

/// Proportional, integral and derivative gains (units: output per error unit, per
/// error·s, per error/s).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PidGains {
    /// Proportional gain.
    pub kp: f64,
    /// Integral gain.
    #[serde(default)]
    pub ki: f64,
    /// Derivative gain.
    #[serde(default)]
    pub kd: f64,
}

impl PidGains {
    /// Gains.
    pub fn new(kp: f64, ki: f64, kd: f64) -> Self {
        Self { kp, ki, kd }
    }

    /// All finite and non-negative (a negative gain would make the loop unstable).
    pub fn is_valid(&self) -> bool {
        [self.kp, self.ki, self.kd]
            .iter()
            .all(|g| g.is_finite() && *g >= 0.0)
    }
}

/// One PID loop on a scalar error.
#[derive(Debug, Clone, PartialEq)]
pub struct Pid {
    /// Gains.
    pub gains: PidGains,
    /// |output| limit; the integrator stops growing while the output is clamped.
    limit: f64,
    /// Integral of the error, error·s.
    integral: f64,
    /// Previous error, for the derivative; `None` right after a reset (no kick).
    prev: Option<f64>,
}

impl Pid {
    /// A loop with output limited to ±`limit`.
    pub fn new(gains: PidGains, limit: f64) -> Self {
        Self {
            gains,
            limit: limit.abs(),
            integral: 0.0,
            prev: None,
        }
    }

    /// Forget the integral and the previous error (on waypoint switch or stop).
    pub fn reset(&mut self) {
        self.integral = 0.0;
        self.prev = None;
    }

    /// The output for `error` after `dt` seconds. A non-positive or non-finite `dt`
    /// skips the integral and derivative terms (pure P).
    pub fn update(&mut self, error: f64, dt: f64) -> f64 {
        let g = self.gains;
        let step = dt.is_finite() && dt > 0.0;
        let deriv = match (self.prev, step) {
            (Some(p), true) => (error - p) / dt,
            _ => 0.0,
        };
        self.prev = Some(error);
        let trial = if step {
            self.integral + error * dt
        } else {
            self.integral
        };
        let out = g.kp * error + g.ki * trial + g.kd * deriv;
        // Conditional integration: keep the new integral only if it does not push the
        // output further past the limit (anti-windup).
        if out.abs() <= self.limit || out.signum() != error.signum() {
            self.integral = trial;
        }
        let out = g.kp * error + g.ki * self.integral + g.kd * deriv;
        out.clamp(-self.limit, self.limit)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn proportional_and_limit() {
        let mut p = Pid::new(PidGains::new(2.0, 0.0, 0.0), 1.0);
        assert_eq!(p.update(0.25, 0.05), 0.5);
        assert_eq!(p.update(3.0, 0.05), 1.0);
        assert_eq!(p.update(-3.0, 0.05), -1.0);
    }

    #[test]
    fn integral_does_not_wind_up() {
        let mut p = Pid::new(PidGains::new(1.0, 1.0, 0.0), 1.0);
        for _ in 0..1000 {
            p.update(5.0, 0.1);
        }
        // Error flips: the output leaves saturation at once instead of after 500 s.
        assert!(p.update(-0.5, 0.1) < 0.5);
    }

    #[test]
    fn derivative_has_no_kick_after_reset() {
        let mut p = Pid::new(PidGains::new(0.0, 0.0, 1.0), 10.0);
        assert_eq!(p.update(1.0, 0.1), 0.0);
        assert!((p.update(1.5, 0.1) - 5.0).abs() < 1e-9);
        p.reset();
        assert_eq!(p.update(-3.0, 0.1), 0.0);
        assert_eq!(p.update(1.0, 0.0), 0.0, "dt = 0 is pure P");
    }
}
