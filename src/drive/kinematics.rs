//! Mecanum kinematics of the base (body twist ↔ wheel angular speeds) and the port map
//! that turns physical wheel commands into MegaPi (port, signed speed) pairs and back.

use super::DriveParams;
use crate::msg::{Twist, WheelPwm};

/// Wheel indices in the crate's order (that of [`WheelPwm`]).
pub const FL: usize = 0;
/// Front right.
pub const FR: usize = 1;
/// Back left.
pub const BL: usize = 2;
/// Back right.
pub const BR: usize = 3;

/// Geometry of an X-configured mecanum base. Wheel speeds are "physical": positive rolls
/// that wheel (and the robot) forward, whatever the motor's mounting.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Mecanum {
    /// Wheel radius, m.
    pub wheel_radius: f64,
    /// `half_length + half_width`, m: the lever arm of a wheel for yaw.
    pub lever: f64,
}

impl Mecanum {
    /// From the `[drive]` geometry.
    pub fn new(p: &DriveParams) -> Self {
        Self {
            wheel_radius: p.wheel_radius,
            lever: p.half_length + p.half_width,
        }
    }

    /// Inverse kinematics: body twist → wheel angular speeds (rad/s), order FL, FR, BL, BR.
    pub fn inverse(&self, t: &Twist) -> [f64; 4] {
        let r = self.wheel_radius;
        let k = self.lever * t.wz;
        [
            (t.vx - t.vy - k) / r,
            (t.vx + t.vy + k) / r,
            (t.vx + t.vy - k) / r,
            (t.vx - t.vy + k) / r,
        ]
    }

    /// Forward kinematics (least squares over the four wheels): wheel speeds (rad/s) →
    /// body twist. Exact inverse of [`Mecanum::inverse`] for consistent wheel speeds.
    pub fn forward(&self, w: &[f64; 4]) -> Twist {
        let q = self.wheel_radius / 4.0;
        Twist {
            vx: q * (w[FL] + w[FR] + w[BL] + w[BR]),
            vy: q * (-w[FL] + w[FR] + w[BL] - w[BR]),
            wz: q / self.lever * (-w[FL] + w[FR] - w[BL] + w[BR]),
        }
    }

    /// Wheel speed per unit of each motion axis: column `a` of the inverse Jacobian,
    /// `inverse(e_a)`, for a = forward (vx), strafe (vy), rotate (wz).
    pub fn axis_columns(&self) -> [[f64; 4]; 3] {
        [
            self.inverse(&Twist::new(1.0, 0.0, 0.0)),
            self.inverse(&Twist::new(0.0, 1.0, 0.0)),
            self.inverse(&Twist::new(0.0, 0.0, 1.0)),
        ]
    }
}

/// The rb5 mixing of DESIGN.md, on-wire values for (straight, slide, rot), order FL, FR,
/// BL, BR: `fl = rot - straight + slide`, `fr = rot + straight + slide`,
/// `bl = rot - straight - slide`, `br = rot + straight - slide`. With the default signs
/// (left wheels -1) it equals `signs * inverse(twist)` up to scale; kept as the
/// reference the port map is tested against.
pub fn rb5_mix(straight: f64, slide: f64, rot: f64) -> [f64; 4] {
    [
        rot - straight + slide,
        rot + straight + slide,
        rot - straight - slide,
        rot + straight - slide,
    ]
}

/// Which MegaPi port drives which wheel, and in which direction.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PortMap {
    /// Port per wheel, order FL, FR, BL, BR.
    pub ports: [u8; 4],
    /// Mounting sign per wheel: on-wire speed = sign × physical PWM.
    pub signs: [i8; 4],
}

impl PortMap {
    /// From `[drive]`.
    pub fn new(p: &DriveParams) -> Self {
        Self {
            ports: p.ports,
            signs: p.signs,
        }
    }

    /// The (port, on-wire speed) pair for each wheel, order FL, FR, BL, BR.
    pub fn to_wire(&self, pwm: &WheelPwm) -> [(u8, i16); 4] {
        let mut out = [(0u8, 0i16); 4];
        for (i, o) in out.iter_mut().enumerate() {
            *o = (
                self.ports[i],
                pwm.0[i].saturating_mul(i16::from(self.signs[i])),
            );
        }
        out
    }

    /// The wheel a port drives and the physical PWM for an on-wire speed (for the
    /// simulator's virtual board); `None` for a port no wheel uses.
    pub fn from_wire(&self, port: u8, speed: i16) -> Option<(usize, i16)> {
        let i = self.ports.iter().position(|&p| p == port)?;
        Some((i, speed.saturating_mul(i16::from(self.signs[i]))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn base() -> Mecanum {
        Mecanum::new(&DriveParams::default())
    }

    #[test]
    fn round_trip() {
        let m = base();
        let t = Twist::new(0.2, -0.1, 0.7);
        let back = m.forward(&m.inverse(&t));
        assert!((back.vx - t.vx).abs() < 1e-12);
        assert!((back.vy - t.vy).abs() < 1e-12);
        assert!((back.wz - t.wz).abs() < 1e-12);
    }

    #[test]
    fn signs_reproduce_rb5_mixing() {
        let m = base();
        let map = PortMap::new(&DriveParams::default());
        for (vx, vy, wz) in [
            (1.0, 0.0, 0.0),
            (0.0, 1.0, 0.0),
            (0.0, 0.0, 1.0),
            (0.3, -0.2, 0.5),
        ] {
            let w = m.inverse(&Twist::new(vx, vy, wz));
            let wire: Vec<f64> = (0..4).map(|i| f64::from(map.signs[i]) * w[i]).collect();
            // Straight = vx / r, slide = vy / r, rot = lever * wz / r.
            let r = m.wheel_radius;
            let mix = rb5_mix(vx / r, vy / r, m.lever * wz / r);
            for i in 0..4 {
                assert!((wire[i] - mix[i]).abs() < 1e-9, "{wire:?} vs {mix:?}");
            }
        }
    }

    #[test]
    fn port_map_round_trip() {
        let map = PortMap::new(&DriveParams::default());
        let pwm = WheelPwm([10, -20, 30, -40]);
        let wire = map.to_wire(&pwm);
        assert_eq!(wire, [(11, -10), (2, -20), (3, -30), (10, -40)]);
        for (i, (port, speed)) in wire.iter().enumerate() {
            assert_eq!(map.from_wire(*port, *speed), Some((i, pwm.0[i])));
        }
        assert_eq!(map.from_wire(1, 5), None);
    }
}
