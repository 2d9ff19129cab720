//! The wall guard: near a wall or an obstacle, the follower steers by the pose the
//! robot may be at, as far towards it as its position uncertainty allows, so an
//! uncertain robot keeps off the walls instead of hugging them at the planned margin.

use crate::msg::PoseEstimate;
use crate::world::World;
use nalgebra::Vector2;

/// Step of the central difference that gives the direction away from the nearest
/// wall or obstacle, m (well below any clearance that matters, well above rounding).
const GRADIENT_STEP: f64 = 1e-3;

/// The guard's view of one estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Guarded {
    /// The estimate to steer by.
    pub steer: PoseEstimate,
    /// How far it was moved towards the nearest wall, m.
    pub push: f64,
}

/// Shifts the estimate the follower steers by towards the nearest wall or obstacle.
#[derive(Debug, Clone)]
pub struct WallGuard {
    /// The room and its obstacles.
    world: World,
    /// Robot radius, m: the footprint's reach in any direction.
    radius: f64,
    /// How many sigmas of position uncertainty, along the direction to the nearest
    /// wall, must fit into the slack between the robot and the wall (0: no guard).
    sigmas: f64,
    /// Largest shift, m: the guard never keeps the robot further off a wall than this
    /// beyond its plan (the sweep's own margin).
    max_push: f64,
}

impl WallGuard {
    /// A guard for a robot of `radius` in `world` keeping `sigmas` sigmas of slack,
    /// shifting by at most `max_push`.
    pub fn new(world: &World, radius: f64, sigmas: f64, max_push: f64) -> Self {
        Self {
            world: world.clone(),
            radius,
            sigmas,
            max_push,
        }
    }

    /// What the guard makes of `est`: the estimate to steer by. The shift is how far `sigmas` sigmas along the direction
    /// to the nearest wall exceed the slack (the clearance less the radius), capped
    /// at `max_push` and at the middle between two walls; the pose moves that far
    /// towards the wall, so the follower, steering it back onto the plan, takes the
    /// robot away from it. Far from walls, or when certain, the estimate is unchanged.
    /// Where even the room is too little, the guard only narrows the risk: the
    /// follower's `max_position_sigma` is what stops a lost robot.
    pub fn steer_by(&self, est: &PoseEstimate) -> Guarded {
        let none = Guarded {
            steer: *est,
            push: 0.0,
        };
        let p = est.pose.translation();
        if self.sigmas <= 0.0 || !p.x.is_finite() || !p.y.is_finite() {
            return none;
        }
        let clearance = self.world.clearance(p);
        let slack = clearance - self.radius;
        // Cheap exit: even the largest sigma fits with the room to spare.
        let sigma = est.position_sigma();
        let exceeds = (self.sigmas * sigma).partial_cmp(&(slack - self.max_push))
            == Some(std::cmp::Ordering::Greater);
        if !exceeds || clearance <= 0.0 {
            return none;
        }
        let h = GRADIENT_STEP;
        let c = |dx: f64, dy: f64| self.world.clearance(p + Vector2::new(dx, dy));
        let grad = Vector2::new(c(h, 0.0) - c(-h, 0.0), c(0.0, h) - c(0.0, -h));
        let Some(away) = grad.try_normalize(1e-12) else {
            return none;
        };
        let cov = est.cov.fixed_view::<2, 2>(0, 0);
        let sigma_along = away.dot(&(cov * away)).max(0.0).sqrt();
        let room = self.room_away(p, away, self.max_push);
        let want = (self.sigmas * sigma_along - slack).clamp(0.0, room);
        let mut steer = *est;
        steer.pose.x -= away.x * want;
        steer.pose.y -= away.y * want;
        Guarded { steer, push: want }
    }

    /// How far, up to `want`, the robot can move from `p` along `away` with its
    /// clearance still rising: between two walls, no further than the middle, so the
    /// guard never pushes the robot from one wall towards the other (and the shift
    /// stays continuous where the nearest wall changes sides); out of a corner, as far
    /// as it likes.
    fn room_away(&self, p: Vector2<f64>, away: Vector2<f64>, want: f64) -> f64 {
        let at = |d: f64| self.world.clearance(p + away * d);
        let rising = |d: f64| at(d) > at(d - RISE_STEP);
        if rising(want) {
            return want;
        }
        // Clearance along the ray rises up to the middle, then falls: bisect for where
        // it stops rising.
        let (mut lo, mut hi) = (0.0, want);
        for _ in 0..MIDDLE_BISECTIONS {
            let mid = 0.5 * (lo + hi);
            if rising(mid) {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        lo
    }
}

/// Step over which the clearance must grow for the robot to be still moving away
/// from the walls, m.
const RISE_STEP: f64 = 1e-3;

/// Bisection steps for the middle between two walls (5 cm / 2^8 = 0.2 mm).
const MIDDLE_BISECTIONS: usize = 8;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Pose2;
    use nalgebra::Matrix3;

    fn room() -> World {
        World {
            width: 2.0,
            height: 2.0,
            obstacles: vec![],
            tags: vec![],
        }
    }

    fn est(x: f64, y: f64, sigma: f64) -> PoseEstimate {
        PoseEstimate {
            pose: Pose2::new(x, y, 0.3),
            cov: Matrix3::from_diagonal(&nalgebra::Vector3::new(
                sigma * sigma,
                sigma * sigma,
                0.01,
            )),
        }
    }

    #[test]
    fn an_uncertain_robot_by_a_wall_steers_as_if_nearer_to_it() {
        let g = WallGuard::new(&room(), 0.125, 2.0, 0.05);
        // 2 cm of slack to the bottom wall, 2 sigma = 5 cm: 3 cm towards the wall.
        let r = g.steer_by(&est(1.0, 0.145, 0.025));
        let (s, push) = (r.steer, r.push);
        assert!((push - 0.03).abs() < 1e-6, "{push}");
        assert!((s.pose.y - 0.115).abs() < 1e-6 && (s.pose.x - 1.0).abs() < 1e-6);
        assert_eq!(s.pose.yaw, 0.3);
        assert_eq!(s.cov, est(1.0, 0.145, 0.025).cov);
        // Only the sigma across the wall counts: certain in y, unsure along x.
        let mut e = est(1.0, 0.145, 0.005);
        e.cov[(0, 0)] = 0.1 * 0.1;
        assert_eq!(g.steer_by(&e).push, 0.0);
        // The shift is capped.
        assert!((g.steer_by(&est(1.0, 0.145, 0.2)).push - 0.05).abs() < 1e-9);
    }

    #[test]
    fn far_from_walls_or_certain_nothing_changes() {
        let g = WallGuard::new(&room(), 0.125, 2.0, 0.05);
        let none = |e: PoseEstimate| Guarded {
            steer: e,
            push: 0.0,
        };
        // Far from walls; by a wall with 2 sigma plus the room to spare.
        for e in [est(1.0, 1.0, 0.1), est(1.0, 0.195, 0.009)] {
            assert_eq!(g.steer_by(&e), none(e));
        }
        // Certain enough by a wall: no shift.
        assert_eq!(g.steer_by(&est(1.0, 0.145, 0.009)).push, 0.0);
        let off = WallGuard::new(&room(), 0.125, 0.0, 0.05);
        assert_eq!(off.steer_by(&est(1.0, 0.145, 0.1)).push, 0.0);
        let r = g.steer_by(&est(f64::NAN, 0.1, 0.1));
        assert_eq!(r.push, 0.0);
    }

    #[test]
    fn between_two_walls_it_stops_at_the_middle() {
        // A corridor 0.32 m wide: x in [0, 0.32] beside an obstacle from x = 0.32.
        let mut w = room();
        w.obstacles.push(crate::geometry::Rect::new(
            Vector2::new(1.16, 1.0),
            Vector2::new(1.68, 1.0),
            0.0,
        ));
        let g = WallGuard::new(&w, 0.125, 2.0, 0.05);
        // At x = 0.15 (clearance 0.15, the middle 1 cm away), sigma 3 cm wants a
        // 3.5 cm shift; the middle allows 1 cm.
        let r = g.steer_by(&est(0.15, 1.0, 0.03));
        assert!((r.push - 0.01).abs() < 5e-4, "{r:?}");
        assert!((r.steer.pose.x - 0.14).abs() < 5e-4, "{r:?}");
        // At the middle, nothing; just past it, a shift the other way that is small.
        assert!(g.steer_by(&est(0.16, 1.0, 0.03)).push < 5e-4);
        let r = g.steer_by(&est(0.165, 1.0, 0.03));
        assert!(r.push < 0.006 && r.steer.pose.x > 0.165, "{r:?}");
    }

    #[test]
    fn out_of_a_corner_the_room_is_not_cut_at_the_diagonal() {
        let g = WallGuard::new(&room(), 0.125, 2.0, 0.05);
        // On the corner's diagonal the clearance still rises along either wall normal.
        let r = g.steer_by(&est(0.145, 0.145, 0.03));
        assert!((r.push - 0.04).abs() < 1e-3, "{r:?}");
    }

    #[test]
    fn in_a_corner_it_pushes_towards_the_nearer_wall() {
        let g = WallGuard::new(&room(), 0.125, 2.0, 0.05);
        let r = g.steer_by(&est(0.14, 0.16, 0.03));
        let (s, push) = (r.steer, r.push);
        assert!(push > 0.0);
        assert!(s.pose.x < 0.14 && (s.pose.y - 0.16).abs() < 1e-6, "{s:?}");
    }
}
