//! Properties of the mecanum kinematics and the deadband compensation.

use proptest::prelude::*;
use roomba::drive::{DriveParams, Mecanum, MotorCalib, MotorModel};
use roomba::msg::{Twist, WheelPwm};

fn twist() -> impl Strategy<Value = Twist> {
    (-1.0f64..1.0, -1.0f64..1.0, -4.0f64..4.0).prop_map(|(vx, vy, wz)| Twist::new(vx, vy, wz))
}

proptest! {
    #[test]
    fn inverse_then_forward_is_identity(t in twist()) {
        let m = Mecanum::new(&DriveParams::default());
        let back = m.forward(&m.inverse(&t));
        prop_assert!((back.vx - t.vx).abs() < 1e-9);
        prop_assert!((back.vy - t.vy).abs() < 1e-9);
        prop_assert!((back.wz - t.wz).abs() < 1e-9);
    }

    #[test]
    fn compensation_is_bounded_and_keeps_direction(t in twist()) {
        let p = DriveParams::default();
        let model = MotorModel::new(&p, &MotorCalib::default());
        let c = model.command(&t);
        prop_assert!(c.pwm.0.iter().all(|v| v.abs() <= 255));
        if c.pwm == WheelPwm::STOP {
            // Only commands below the rest threshold stop.
            let w = model.kinematics().inverse(&t);
            let fastest = w.iter().fold(0.0f64, |a, b| a.max(b.abs()));
            prop_assert!(fastest < p.rest_wheel_speed);
        } else {
            // The expected twist is the request scaled by one positive factor.
            let k = [c.expected.vx / t.vx, c.expected.vy / t.vy, c.expected.wz / t.wz];
            let ks: Vec<f64> = k.into_iter().filter(|v| v.is_finite()).collect();
            prop_assert!(ks.iter().all(|v| *v > 0.0));
            prop_assert!(ks.windows(2).all(|w| (w[0] - w[1]).abs() < 1e-9 * w[0].abs().max(1.0)));
            // Each moving wheel turns the way the kinematics say and clears the deadband.
            let w = model.kinematics().inverse(&c.expected);
            let fastest = w.iter().fold(0.0f64, |a, b| a.max(b.abs()));
            prop_assert!(fastest >= p.min_wheel_speed - 1e-9);
            for (pwm, wi) in c.pwm.0.iter().zip(w) {
                if *pwm != 0 {
                    prop_assert_eq!(f64::from(*pwm).signum(), wi.signum());
                    prop_assert!(f64::from(pwm.abs()) >= 39.5);
                }
            }
        }
    }
}
