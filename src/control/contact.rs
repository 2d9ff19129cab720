//! Contact detection from the estimate's own evidence: the wheels commanded to drive
//! the base a good distance while the estimate, held by the tags, stayed in one place.
//! And the way out: back along the direction the robot was driving, then hold still
//! for the tags to settle the estimate.

use crate::geometry::Pose2;
use crate::msg::Twist;
use crate::time::Time;
use nalgebra::Vector2;
use std::collections::VecDeque;

/// Window over which commanded and estimated motion are compared, s: longer than the
/// localization delay (0.9 s), over which the extrapolated estimate runs ahead of a
/// stopped robot before the tags pull it back.
pub const CONTACT_WINDOW: f64 = 4.0;

/// Commanded travel over the window below which nothing is judged, m.
const MIN_COMMANDED: f64 = 0.3;

/// The estimate moved at most this share of the commanded travel: a contact.
const STUCK_SHARE: f64 = 0.25;

/// Back-off speed, m/s, and how long, s: 7.5 cm back along the way the robot came.
pub const BACKOFF_SPEED: f64 = 0.05;
/// See [`BACKOFF_SPEED`].
pub const BACKOFF_TIME: f64 = 1.5;
/// Still after the back-off, s, for the tags to settle the estimate.
pub const BACKOFF_HOLD: f64 = 1.0;

/// A contact the watch found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Contact {
    /// Travel commanded over the window, m.
    pub commanded: f64,
    /// How far the estimate got from where the window began, at most, m.
    pub moved: f64,
    /// The mean commanded direction of travel in `map` (unit).
    pub heading: Vector2<f64>,
}

/// Compares the travel the follower commanded with where the estimate went.
#[derive(Debug, Clone, Default)]
pub struct ContactWatch {
    /// `(t, estimated position, commanded map-frame velocity)`, oldest first.
    samples: VecDeque<(Time, Vector2<f64>, Vector2<f64>)>,
}

impl ContactWatch {
    /// Forget the window (after a back-off, a stop, a jump of the estimate).
    pub fn clear(&mut self) {
        self.samples.clear();
    }

    /// One control step at `t`: the estimate the twist `cmd` was computed from.
    /// Returns the contact when the window holds the evidence of one.
    pub fn step(&mut self, t: Time, pose: &Pose2, cmd: &Twist) -> Option<Contact> {
        if !pose.is_finite() {
            self.clear();
            return None;
        }
        let (s, c) = pose.yaw.sin_cos();
        let v = Vector2::new(c * cmd.vx - s * cmd.vy, s * cmd.vx + c * cmd.vy);
        self.samples.push_back((t, pose.translation(), v));
        while self
            .samples
            .front()
            .is_some_and(|f| t - f.0 > CONTACT_WINDOW)
        {
            self.samples.pop_front();
        }
        let (t0, p0, _) = *self.samples.front()?;
        if t - t0 < CONTACT_WINDOW - 1e-9 {
            return None;
        }
        let mut commanded = 0.0;
        let mut along = Vector2::zeros();
        for w in self.samples.iter().zip(self.samples.iter().skip(1)) {
            let dt = w.1 .0 - w.0 .0;
            commanded += w.0 .2.norm() * dt;
            along += w.0 .2 * dt;
        }
        if commanded < MIN_COMMANDED {
            return None;
        }
        let moved = self
            .samples
            .iter()
            .map(|s| (s.1 - p0).norm())
            .fold(0.0, f64::max);
        if moved > STUCK_SHARE * commanded || along.norm() < 1e-9 {
            return None;
        }
        Some(Contact {
            commanded,
            moved,
            heading: along / along.norm(),
        })
    }
}

/// The body twist that backs a robot at `pose` off along `-heading` (map frame).
pub fn backoff_twist(pose: &Pose2, heading: &Vector2<f64>) -> Twist {
    let (s, c) = pose.yaw.sin_cos();
    let back = -heading * BACKOFF_SPEED;
    Twist::new(c * back.x + s * back.y, -s * back.x + c * back.y, 0.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(watch: &mut ContactWatch, speed: f64, moving: bool) -> Option<Contact> {
        let mut found = None;
        for k in 0..=100 {
            let t = 0.05 * f64::from(k);
            let x = if moving {
                speed * t
            } else {
                0.02 * (t * 7.0).sin()
            };
            let pose = Pose2::new(1.0 + x, 1.0, 0.0);
            found = found.or(watch.step(t, &pose, &Twist::new(speed, 0.0, 0.0)));
        }
        found
    }

    #[test]
    fn driving_on_is_not_a_contact_standing_still_while_commanded_is() {
        assert_eq!(run(&mut ContactWatch::default(), 0.2, true), None);
        let c = run(&mut ContactWatch::default(), 0.2, false).expect("a contact");
        assert!((c.commanded - 0.8).abs() < 0.02 && c.moved < 0.05, "{c:?}");
        assert!((c.heading - Vector2::new(1.0, 0.0)).norm() < 1e-9);
        // Turning in place (no travel commanded) is never judged.
        let mut w = ContactWatch::default();
        for k in 0..=100 {
            let t = 0.05 * f64::from(k);
            let r = w.step(t, &Pose2::new(1.0, 1.0, t), &Twist::new(0.0, 0.0, 1.0));
            assert_eq!(r, None);
        }
    }

    #[test]
    fn a_u_turn_at_a_row_end_is_not_a_contact() {
        // 0.4 m along, 0.14 m across, back 0.4 m at 0.17 m/s: the estimate follows.
        let mut w = ContactWatch::default();
        let legs = [(0.4, 0.0), (0.0, 0.14), (-0.4, 0.0)];
        let (mut t, mut p): (f64, Vector2<f64>) = (0.0, Vector2::new(1.0, 1.0));
        for (dx, dy) in legs {
            let d: Vector2<f64> = Vector2::new(dx, dy);
            let n = (d.norm() / 0.17 / 0.05).ceil() as usize;
            let v = d / (n as f64 * 0.05);
            for _ in 0..n {
                let pose = Pose2::new(p.x, p.y, 0.0);
                assert_eq!(w.step(t, &pose, &Twist::new(v.x, v.y, 0.0)), None, "at {t}");
                p += v * 0.05;
                t += 0.05;
            }
        }
    }

    #[test]
    fn the_backoff_drives_back_along_the_way_the_robot_came() {
        let pose = Pose2::new(0.0, 0.0, std::f64::consts::FRAC_PI_2);
        // Driving +x in the map while facing +y: back off towards -x, i.e. body +y.
        let tw = backoff_twist(&pose, &Vector2::new(1.0, 0.0));
        assert!(
            tw.vx.abs() < 1e-12 && (tw.vy - BACKOFF_SPEED).abs() < 1e-12,
            "{tw:?}"
        );
        assert_eq!(tw.wz, 0.0);
    }
}
