//! The motor model and deadband compensation: a body twist becomes four wheel PWMs
//! through the per-wheel calibration (each wheel's own curve for the way it turns,
//! inverted: `PWM = sign(w) × (deadband + x(|w|))`, the strafe and yaw parts scaled up
//! by the rollers' efficiencies, the request first taken through the inverse of the
//! base's measured errors at cruising speed, `[body]`, when the file has them), or, for a per-axis file, a line with gain and
//! deadband blended over the axes a wheel serves; with the minimum-motion policy
//! (small moves are lifted above stiction, near-zero commands are exact zeros) and
//! direction-preserving desaturation.

use super::calib::{AxisCalib, BodyCalib, MotorCalib, WheelCalib, WheelCurve};
use super::kinematics::Mecanum;
use super::DriveParams;
use crate::msg::{Twist, WheelPwm};

/// Largest PWM the board takes.
pub const PWM_MAX: f64 = 255.0;

/// A wheel whose share of the fastest wheel's speed is below this is meant to stand
/// still (e.g. two wheels of a diagonal move): it gets 0, not a deadband kick that
/// would bend the direction of motion. 2 % is far below any deliberate mix.
const IDLE_WHEEL_FRACTION: f64 = 0.02;

/// What the compensation decided for one command.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotorCommand {
    /// The PWMs to send (physical direction; the port map applies mounting signs).
    pub pwm: WheelPwm,
    /// The twist the robot is expected to make under the calibration: the request
    /// after minimum-motion lifting, desaturation and rounding. Zero when at rest. This,
    /// not the request, is what the motion model should integrate.
    pub expected: Twist,
    /// The request was lifted to the minimum motion speed.
    pub lifted: bool,
    /// The request was scaled down to fit ±255 PWM.
    pub saturated: bool,
}

/// Calibrated inverse motor model of the base.
#[derive(Debug, Clone, PartialEq)]
pub struct MotorModel {
    /// Base geometry.
    kin: Mecanum,
    /// Calibration per axis: forward, strafe, rotate (used when `wheels` is absent).
    axes: [AxisCalib; 3],
    /// Calibration per wheel, FL, FR, BL, BR, when the file has it.
    wheels: Option<[WheelCalib; 4]>,
    /// The wheels' shared curvature (0 for a per-axis file: lines).
    curvature: f64,
    /// Body speed per kinematic speed on each axis (forward, strafe, rotate), relative
    /// to forward: the inverse divides by it so the body moves as asked. All 1 for a
    /// per-axis file, whose gains already include it.
    efficiency: [f64; 3],
    /// The base's own errors at cruising speed, when the file has them: the wheels are
    /// asked for the command whose motion is the request.
    body: Option<BodyCalib>,
    /// Fastest-wheel speed under which a command is a stop, rad/s.
    rest_wheel_speed: f64,
    /// Fastest-wheel speed a moving command is lifted to, rad/s.
    min_wheel_speed: f64,
}

impl MotorModel {
    /// From `[drive]` and a validated calibration.
    pub fn new(p: &DriveParams, calib: &MotorCalib) -> Self {
        Self {
            kin: Mecanum::new(p),
            axes: [calib.forward, calib.strafe, calib.rotate],
            wheels: calib.wheels.map(|w| w.to_array()),
            curvature: calib.wheels.map_or(0.0, |w| w.curvature),
            efficiency: calib.wheels.map_or([1.0; 3], |w| [1.0, w.strafe, w.rotate]),
            body: calib.body,
            rest_wheel_speed: p.rest_wheel_speed,
            min_wheel_speed: p.min_wheel_speed,
        }
    }

    /// The kinematics this model uses.
    pub fn kinematics(&self) -> &Mecanum {
        &self.kin
    }

    /// Compensate `twist` into wheel PWMs. A non-finite twist is treated as a stop.
    pub fn command(&self, twist: &Twist) -> MotorCommand {
        let stop = MotorCommand {
            pwm: WheelPwm::STOP,
            expected: Twist::default(),
            lifted: false,
            saturated: false,
        };
        if !twist.is_finite() {
            return stop;
        }
        let cols = self.kin.axis_columns();
        let want = [twist.vx, twist.vy, twist.wz];
        let u = match &self.body {
            Some(b) => b.command_for(want).unwrap_or(want),
            None => want,
        };
        // Contribution of each axis to each wheel's speed, rad/s.
        let mut c = [[0.0; 4]; 3];
        for a in 0..3 {
            for i in 0..4 {
                c[a][i] = cols[a][i] * u[a] / self.efficiency[a];
            }
        }
        let speeds = wheel_sums(&c);
        let wmax = speeds.iter().fold(0.0f64, |m, w| m.max(w.abs()));
        if wmax < self.rest_wheel_speed || wmax == 0.0 {
            return stop;
        }
        let mut scale = 1.0;
        let lifted = wmax < self.min_wheel_speed;
        if lifted {
            scale = self.min_wheel_speed / wmax;
        }
        // Per wheel, its own curve; for a per-axis file, the line of the axes it
        // serves, weighted by how much of its speed each axis asks for (a pure-axis
        // motion uses that axis' values).
        let mut curves = [WheelCurve {
            gain: 1.0,
            deadband: 0.0,
            curvature: 0.0,
        }; 4];
        let mut want = [0.0; 4];
        for i in 0..4 {
            let weight: f64 = (0..3).map(|a| c[a][i].abs()).sum();
            if weight <= 0.0 {
                continue;
            }
            curves[i] = match &self.wheels {
                // The wheel's curve for the way it is to turn.
                Some(w) => w[i].curve(speeds[i] >= 0.0, self.curvature),
                None => {
                    let (mut gain, mut deadband) = (0.0, 0.0);
                    for (a, axis) in self.axes.iter().enumerate() {
                        let share = c[a][i].abs() / weight;
                        gain += share * axis.gain;
                        deadband += share * axis.deadband;
                    }
                    WheelCurve {
                        gain,
                        deadband,
                        curvature: 0.0,
                    }
                }
            };
            want[i] = speeds[i] * scale;
        }
        let active: [bool; 4] =
            std::array::from_fn(|i| speeds[i].abs() >= IDLE_WHEEL_FRACTION * wmax);
        // Desaturate: shrink every wheel's speed alike so the one with the least room
        // runs at full PWM (the direction of motion is kept).
        let mut shrink: f64 = 1.0;
        for i in 0..4 {
            if active[i] && want[i] != 0.0 {
                shrink = shrink.min(curves[i].top_speed() / want[i].abs());
            }
        }
        let saturated = shrink < 1.0;
        let mut pwm = [0i16; 4];
        for i in 0..4 {
            if active[i] && want[i] != 0.0 {
                let cv = &curves[i];
                let mag = (cv.deadband + cv.excess_for(want[i] * shrink)).min(PWM_MAX);
                // Lossless: mag is in [0, 255].
                pwm[i] = (want[i].signum() * mag).round() as i16;
            }
        }
        let k = scale * shrink;
        MotorCommand {
            pwm: WheelPwm(pwm),
            expected: Twist::new(twist.vx * k, twist.vy * k, twist.wz * k),
            lifted,
            saturated,
        }
    }

    /// Wheel speeds (rad/s) the calibration predicts for a PWM on an axis: the forward
    /// model `w = gain × (|pwm| - deadband)` with the sign of `pwm`, 0 inside the deadband.
    pub fn axis_speed(axis: &AxisCalib, pwm: f64) -> f64 {
        let over = pwm.abs() - axis.deadband;
        if over <= 0.0 {
            0.0
        } else {
            pwm.signum() * axis.gain * over
        }
    }
}

/// Sum the per-axis contributions into one speed per wheel.
fn wheel_sums(c: &[[f64; 4]; 3]) -> [f64; 4] {
    std::array::from_fn(|i| c[0][i] + c[1][i] + c[2][i])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model() -> MotorModel {
        MotorModel::new(&DriveParams::default(), &MotorCalib::default())
    }

    #[test]
    fn rest_is_exact_zero() {
        let m = model();
        let c = m.command(&Twist::new(0.001, 0.0, 0.0));
        assert_eq!(c.pwm, WheelPwm::STOP);
        assert_eq!(c.expected, Twist::default());
        let c = m.command(&Twist::new(f64::NAN, 0.0, 0.0));
        assert_eq!(c.pwm, WheelPwm::STOP);
    }

    #[test]
    fn a_base_that_curves_is_asked_to_turn_the_other_way() {
        use crate::drive::BodyCalib;
        // Curving right 0.3 rad per metre forward, crabbing 4 % to the right.
        let body = BodyCalib {
            forward: [0.98, -0.04, -0.3],
            ..BodyCalib::EXACT
        };
        let with = MotorModel::new(
            &DriveParams::default(),
            &MotorCalib {
                body: Some(body),
                ..MotorCalib::default()
            },
        );
        let want = Twist::new(0.2, 0.0, 0.0);
        let c = with.command(&want);
        // The wheels get what the plain model gives for the command that makes `want`.
        let u = body.command_for([want.vx, want.vy, want.wz]).unwrap();
        assert!(u[1] > 0.0 && u[2] > 0.05, "{u:?}");
        assert_eq!(c.pwm, model().command(&Twist::new(u[0], u[1], u[2])).pwm);
        // What the motion model integrates is still the request.
        assert_eq!(c.expected, want);
        // The right wheels (FR, BR) faster than the left ones: the turn to the left.
        let p = c.pwm.0;
        assert!(p[1] + p[3] > p[0] + p[2] + 8, "{p:?}");
        assert_eq!(with.command(&Twist::default()).pwm, WheelPwm::STOP);
    }

    #[test]
    fn forward_pwm_is_deadband_plus_linear() {
        let m = model();
        let cal = MotorCalib::default().forward;
        let v = 0.2; // m/s: wheel 6.67 rad/s, above the lift
        let c = m.command(&Twist::new(v, 0.0, 0.0));
        let want = cal.deadband + v / 0.03 / cal.gain;
        for p in c.pwm.0 {
            assert!((f64::from(p) - want).abs() <= 0.5, "{p} vs {want}");
        }
        assert!(!c.lifted && !c.saturated);
    }

    #[test]
    fn small_moves_are_lifted_keeping_direction() {
        let m = model();
        let c = m.command(&Twist::new(0.01, 0.01, 0.0));
        assert!(c.lifted);
        // Diagonal: FL and BR stand still, FR and BL turn.
        assert_eq!(c.pwm.0[0], 0);
        assert_eq!(c.pwm.0[3], 0);
        assert!(c.pwm.0[1] > 0 && c.pwm.0[1] == c.pwm.0[2]);
        assert!((c.expected.vx - c.expected.vy).abs() < 1e-12);
        let w = m.kinematics().inverse(&c.expected);
        let fastest = w.iter().fold(0.0f64, |a, b| a.max(b.abs()));
        assert!((fastest - DriveParams::default().min_wheel_speed).abs() < 1e-9);
    }

    #[test]
    fn per_wheel_inverse_uses_each_wheels_line_and_the_efficiencies() {
        use crate::drive::{WheelCalib, WheelsCalib};
        let wheel = |gain, deadband| WheelCalib {
            gain,
            deadband,
            reverse: None,
        };
        let calib = MotorCalib {
            wheels: Some(WheelsCalib {
                fl: wheel(0.060, 44.0),
                fr: wheel(0.068, 38.0),
                bl: wheel(0.064, 49.0),
                br: wheel(0.057, 41.0),
                strafe: 0.9,
                rotate: 0.95,
                residual: 0.0,
                curvature: 0.0,
            }),
            ..MotorCalib::default()
        };
        let p = DriveParams::default();
        let m = MotorModel::new(&p, &calib);
        let w = calib.wheels.unwrap().to_array();
        // Straight ahead: every wheel at the same speed, each through its own line.
        let c = m.command(&Twist::new(0.2, 0.0, 0.0));
        let speed = 0.2 / p.wheel_radius;
        for (i, wi) in w.iter().enumerate() {
            let want = wi.deadband + speed / wi.gain;
            assert!((f64::from(c.pwm.0[i]) - want).abs() <= 0.5, "{i}: {c:?}");
        }
        // Strafe: the wheel speeds are raised by 1 / efficiency.
        let c = m.command(&Twist::new(0.0, 0.1, 0.0));
        let speed = 0.1 / p.wheel_radius / 0.9;
        let want = w[1].deadband + speed / w[1].gain;
        assert!((f64::from(c.pwm.0[1]) - want).abs() <= 0.5, "{c:?}");
        assert!(c.pwm.0[0] < 0 && c.pwm.0[3] < 0);
        assert!((c.expected.vy - 0.1).abs() < 1e-12);
        // A wheel weaker backwards: driving back, it runs on its reverse line.
        let mut weak = calib;
        if let Some(ws) = weak.wheels.as_mut() {
            ws.fl.reverse = Some(crate::drive::WheelLine {
                gain: 0.05,
                deadband: 50.0,
            });
        }
        let m = MotorModel::new(&p, &weak);
        let back = m.command(&Twist::new(-0.2, 0.0, 0.0));
        let want = -(50.0 + 0.2 / p.wheel_radius / 0.05);
        assert!((f64::from(back.pwm.0[0]) - want).abs() <= 0.5, "{back:?}");
        let ahead = m.command(&Twist::new(0.2, 0.0, 0.0));
        let want = w[0].deadband + 0.2 / p.wheel_radius / w[0].gain;
        assert!((f64::from(ahead.pwm.0[0]) - want).abs() <= 0.5, "{ahead:?}");
    }

    #[test]
    fn a_bent_curve_asks_more_pwm_than_its_line_and_desaturates_in_speed() {
        use crate::drive::{WheelCalib, WheelsCalib};
        let wheel = WheelCalib {
            gain: 0.06,
            deadband: 44.0,
            reverse: None,
        };
        let wheels = |curvature| MotorCalib {
            wheels: Some(WheelsCalib {
                fl: wheel,
                fr: wheel,
                bl: wheel,
                br: wheel,
                strafe: 1.0,
                rotate: 1.0,
                residual: 0.0,
                curvature,
            }),
            ..MotorCalib::default()
        };
        let p = DriveParams::default();
        let line = MotorModel::new(&p, &wheels(0.0));
        let bent = MotorModel::new(&p, &wheels(0.2));
        let curve = wheel.curve(true, 0.2);
        for v in [0.1, 0.2, 0.3] {
            let (a, b) = (
                line.command(&Twist::new(v, 0.0, 0.0)),
                bent.command(&Twist::new(v, 0.0, 0.0)),
            );
            assert!(b.pwm.0[0] > a.pwm.0[0], "{v}: {a:?} {b:?}");
            // The curve at the PWM sent gives the speed asked for (to the rounding).
            let got = curve.speed(f64::from(b.pwm.0[0])) * p.wheel_radius;
            assert!((got - v).abs() < 0.002, "{v}: {got}");
            assert!(!b.saturated);
        }
        // Beyond the bent curve's top speed: full PWM, the expected twist its top.
        let c = bent.command(&Twist::new(0.5, 0.0, 0.0));
        assert!(
            c.saturated && c.pwm.0.iter().all(|x| x.abs() == 255),
            "{c:?}"
        );
        let top = curve.top_speed() * p.wheel_radius;
        assert!((c.expected.vx - top).abs() < 1e-9, "{c:?} vs {top}");
    }

    #[test]
    fn saturation_keeps_direction() {
        let m = model();
        let c = m.command(&Twist::new(5.0, 0.0, 5.0));
        assert!(c.saturated);
        assert!(c.pwm.0.iter().all(|p| p.abs() <= 255));
        assert!(c.pwm.0.iter().any(|p| p.abs() == 255));
        assert!((c.expected.vx / c.expected.wz - 1.0).abs() < 1e-12);
    }
}
