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
    /// How much room the guard's sigmas still lack after the shift, m: the largest,
    /// over the walls and obstacles within reach, of the sigmas across one less its
    /// slack and less what the shift gained from it. Zero where they fit; positive in
    /// a gap narrower than the sigmas (the pushes cancel) or past the largest shift.
    pub short: f64,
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
    /// The same at a turn in place, where every corner of the footprint sweeps the
    /// robot's whole circle, and the wall ahead is as near as the one beside.
    turn_sigmas: f64,
    /// Largest shift from one wall or obstacle, m: the guard never keeps the robot
    /// further off a wall than this beyond its plan (the sweep's own margin).
    max_push: f64,
    /// The sigmas driving (not turning) once the sigma across a wall is `unsure_sigma`,
    /// from `sigmas` at half of it ([`WallGuard::unsure`]).
    unsure_sigmas: f64,
    /// See `unsure_sigmas`, m.
    unsure_sigma: f64,
}

impl WallGuard {
    /// A guard for a robot of `radius` in `world` keeping `sigmas` sigmas of slack
    /// (`turn_sigmas` about a turn in place), shifting by at most `max_push`.
    pub fn new(world: &World, radius: f64, sigmas: f64, turn_sigmas: f64, max_push: f64) -> Self {
        Self {
            world: world.clone(),
            radius,
            sigmas,
            turn_sigmas,
            max_push,
            unsure_sigmas: sigmas,
            unsure_sigma: f64::INFINITY,
        }
    }

    /// The same guard keeping `unsure_sigmas` sigmas, driving, once the sigma across a
    /// wall is `unsure_sigma` (from its `sigmas` at half of it, linearly). The error
    /// of a robot that sure stays that small until the next fix; one whose sigma has
    /// grown is one whose tags are behind it, and its error grows on before the next.
    pub fn unsure(mut self, unsure_sigmas: f64, unsure_sigma: f64) -> Self {
        self.unsure_sigmas = unsure_sigmas;
        self.unsure_sigma = unsure_sigma;
        self
    }

    /// The sigmas kept for a sigma of `sigma` across a wall.
    fn sigmas_for(&self, sigma: f64, turning: bool) -> f64 {
        if turning {
            return self.turn_sigmas;
        }
        let half = 0.5 * self.unsure_sigma;
        let grown = ((sigma - half) / half).clamp(0.0, 1.0);
        if grown.is_nan() {
            return self.sigmas;
        }
        self.sigmas + (self.unsure_sigmas - self.sigmas) * grown
    }

    /// The robot's radius it guards, m.
    pub fn radius(&self) -> f64 {
        self.radius
    }

    /// What the guard makes of `est`: the estimate to steer by. Each wall and obstacle
    /// within reach asks for a shift: how far `sigmas` sigmas of the position
    /// uncertainty across it (along its normal) exceed the slack (the distance to it
    /// less the radius), at most `max_push`. The pose moves by the sum of those
    /// shifts towards them, so the follower, steering it back onto the plan, takes
    /// the robot away from them. In a corner both walls push (the nearest alone would
    /// leave the robot on the other one); between two walls their pushes cancel at
    /// the middle, so the guard never takes the robot from one wall towards the
    /// other. Far from walls, or when certain, the estimate is unchanged. Where even
    /// the room is too little, the guard only narrows the risk: the follower's
    /// `max_position_sigma` is what stops a lost robot. `turning`: the robot is at
    /// (or about to make) a turn in place, so `turn_sigmas` count instead.
    pub fn steer_by(&self, est: &PoseEstimate, turning: bool) -> Guarded {
        let none = Guarded {
            steer: *est,
            push: 0.0,
            short: 0.0,
        };
        let p = est.pose.translation();
        let base = if turning {
            self.turn_sigmas
        } else {
            self.sigmas
        };
        if base <= 0.0 || !p.x.is_finite() || !p.y.is_finite() {
            return none;
        }
        let clearance = self.world.clearance(p);
        // Cheap exit: even the largest sigma fits with the room to spare.
        let sigma = est.position_sigma();
        let sigmas = self.sigmas_for(sigma, turning);
        let exceeds = (sigmas * sigma).partial_cmp(&(clearance - self.radius))
            == Some(std::cmp::Ordering::Greater);
        if !exceeds || clearance <= 0.0 {
            return none;
        }
        let cov = est.cov.fixed_view::<2, 2>(0, 0);
        let mut shift = Vector2::<f64>::zeros();
        // Only what is within reach can ask for a shift: no sigma along any direction
        // exceeds the total one.
        let reach = self.radius + sigmas * sigma;
        self.for_each_boundary(p, reach, |distance, away| {
            let sigma_along = away.dot(&(cov * away)).max(0.0).sqrt();
            let k = self.sigmas_for(sigma_along, turning);
            let want = (k * sigma_along - (distance - self.radius)).clamp(0.0, self.max_push);
            shift -= away * want;
        });
        // The shift moves the steered pose towards the walls: the robot, steered back,
        // gains `-shift · away` of room from each.
        let mut short = 0.0f64;
        self.for_each_boundary(p, reach, |distance, away| {
            let sigma_along = away.dot(&(cov * away)).max(0.0).sqrt();
            let k = self.sigmas_for(sigma_along, turning);
            short = short.max(k * sigma_along - (distance - self.radius) + shift.dot(&away));
        });
        let mut steer = *est;
        steer.pose.x += shift.x;
        steer.pose.y += shift.y;
        Guarded {
            steer,
            push: shift.norm(),
            short,
        }
    }

    /// Whether `est` keeps `sigmas` sigmas of its position uncertainty across every wall
    /// and obstacle as it stands, unshifted (before a turn that is not the plan's, which
    /// no guard has moved off the walls).
    pub fn fits(&self, est: &PoseEstimate, sigmas: f64) -> bool {
        let p = est.pose.translation();
        if !p.x.is_finite() || !p.y.is_finite() || self.world.clearance(p) <= self.radius {
            return false;
        }
        let cov = est.cov.fixed_view::<2, 2>(0, 0);
        let reach = self.radius + sigmas * est.position_sigma();
        let mut fits = true;
        self.for_each_boundary(p, reach, |distance, away| {
            let sigma_along = away.dot(&(cov * away)).max(0.0).sqrt();
            fits &= sigmas * sigma_along <= distance - self.radius;
        });
        fits
    }

    /// The sigmas kept from walls while driving and sure (`wall_sigmas`).
    pub fn sigmas(&self) -> f64 {
        self.sigmas
    }

    /// Each wall and obstacle nearer `p` than `reach`: `f` of the distance to it and the
    /// unit direction away from it (an obstacle's from a central difference of its
    /// distance; none for one that `p` is inside or on). No allocation: this runs at
    /// the control rate.
    fn for_each_boundary(&self, p: Vector2<f64>, reach: f64, mut f: impl FnMut(f64, Vector2<f64>)) {
        let (w, h) = (self.world.width, self.world.height);
        for (distance, away) in [
            (p.x, Vector2::new(1.0, 0.0)),
            (p.y, Vector2::new(0.0, 1.0)),
            (w - p.x, Vector2::new(-1.0, 0.0)),
            (h - p.y, Vector2::new(0.0, -1.0)),
        ] {
            if distance < reach {
                f(distance, away);
            }
        }
        let step = GRADIENT_STEP;
        for o in &self.world.obstacles {
            let d = |dx: f64, dy: f64| o.distance(p + Vector2::new(dx, dy));
            let distance = d(0.0, 0.0);
            if distance >= reach {
                continue;
            }
            let grad = Vector2::new(d(step, 0.0) - d(-step, 0.0), d(0.0, step) - d(0.0, -step));
            if let Some(away) = grad.try_normalize(1e-12) {
                f(distance, away);
            }
        }
    }
}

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
        let g = WallGuard::new(&room(), 0.125, 2.0, 2.0, 0.05);
        // 2 cm of slack to the bottom wall, 2 sigma = 5 cm: 3 cm towards the wall.
        let r = g.steer_by(&est(1.0, 0.145, 0.025), false);
        let (s, push) = (r.steer, r.push);
        assert!((push - 0.03).abs() < 1e-6, "{push}");
        assert!((s.pose.y - 0.115).abs() < 1e-6 && (s.pose.x - 1.0).abs() < 1e-6);
        assert_eq!(s.pose.yaw, 0.3);
        assert_eq!(s.cov, est(1.0, 0.145, 0.025).cov);
        // Only the sigma across the wall counts: certain in y, unsure along x.
        let mut e = est(1.0, 0.145, 0.005);
        e.cov[(0, 0)] = 0.1 * 0.1;
        assert_eq!(g.steer_by(&e, false).push, 0.0);
        // The shift is capped.
        assert!((g.steer_by(&est(1.0, 0.145, 0.2), false).push - 0.05).abs() < 1e-9);
    }

    #[test]
    fn an_unsure_robot_keeps_more_sigmas_a_sure_one_the_same() {
        // 2.5 sigmas while sure, 3.5 once the sigma is 3 cm, rising from 1.5 cm.
        let g = WallGuard::new(&room(), 0.125, 2.5, 4.0, 0.2).unsure(3.5, 0.03);
        let plain = WallGuard::new(&room(), 0.125, 2.5, 4.0, 0.2);
        // Sure (1 cm, 2 cm of slack to the bottom wall): as without it.
        let sure = est(1.0, 0.145, 0.01);
        assert_eq!(g.steer_by(&sure, false), plain.steer_by(&sure, false));
        assert!((g.steer_by(&sure, false).push - 0.005).abs() < 1e-9);
        // Unsure (3 cm): 3.5 sigmas, 10.5 - 2 cm = 8.5 cm, against 5.5 cm.
        let unsure = est(1.0, 0.145, 0.03);
        assert!((g.steer_by(&unsure, false).push - 0.085).abs() < 1e-9);
        assert!((plain.steer_by(&unsure, false).push - 0.055).abs() < 1e-9);
        // Half way (2.25 cm): 3 sigmas.
        let between = est(1.0, 0.145, 0.0225);
        assert!((g.steer_by(&between, false).push - (3.0 * 0.0225 - 0.02)).abs() < 1e-9);
        // A turn in place keeps its own sigmas.
        assert_eq!(g.steer_by(&unsure, true), plain.steer_by(&unsure, true));
    }

    #[test]
    fn far_from_walls_or_certain_nothing_changes() {
        let g = WallGuard::new(&room(), 0.125, 2.0, 2.0, 0.05);
        let none = |e: PoseEstimate| Guarded {
            steer: e,
            push: 0.0,
            short: 0.0,
        };
        // Far from walls; by a wall with 2 sigma plus the room to spare.
        for e in [est(1.0, 1.0, 0.1), est(1.0, 0.195, 0.009)] {
            assert_eq!(g.steer_by(&e, false), none(e));
        }
        // Certain enough by a wall: no shift.
        assert_eq!(g.steer_by(&est(1.0, 0.145, 0.009), false).push, 0.0);
        let off = WallGuard::new(&room(), 0.125, 0.0, 0.0, 0.05);
        assert_eq!(off.steer_by(&est(1.0, 0.145, 0.1), false).push, 0.0);
        let r = g.steer_by(&est(f64::NAN, 0.1, 0.1), false);
        assert_eq!(r.push, 0.0);
    }

    /// The room with an obstacle from x = 0.32: a corridor 0.32 m wide along x = 0.
    fn corridor() -> World {
        let mut w = room();
        w.obstacles.push(crate::geometry::Rect::new(
            Vector2::new(1.16, 1.0),
            Vector2::new(1.68, 1.0),
            0.0,
        ));
        w
    }

    #[test]
    fn between_two_walls_the_pushes_cancel_at_the_middle() {
        // A corridor 0.32 m wide: x in [0, 0.32] beside an obstacle from x = 0.32.
        let g = WallGuard::new(&corridor(), 0.125, 2.0, 2.0, 0.05);
        // At x = 0.15 (the middle 1 cm away), sigma 3 cm: the wall asks 3.5 cm, the
        // obstacle 1.5 cm the other way.
        let r = g.steer_by(&est(0.15, 1.0, 0.03), false);
        assert!((r.push - 0.02).abs() < 1e-6, "{r:?}");
        assert!((r.steer.pose.x - 0.13).abs() < 1e-6, "{r:?}");
        // At the middle, nothing; just past it, the other way.
        assert!(g.steer_by(&est(0.16, 1.0, 0.03), false).push < 1e-6);
        let r = g.steer_by(&est(0.165, 1.0, 0.03), false);
        assert!(
            (r.push - 0.01).abs() < 1e-6 && r.steer.pose.x > 0.165,
            "{r:?}"
        );
        // Steered from a plan at x = 0.15, the robot settles where the steered pose is
        // on the plan: between the plan and the middle, never past it.
        let mut x = 0.15;
        for _ in 0..100 {
            x += 0.2 * (0.15 - g.steer_by(&est(x, 1.0, 0.03), false).steer.pose.x);
        }
        assert!(x > 0.15 && x < 0.16, "{x}");
    }

    #[test]
    fn what_the_shift_cannot_make_room_for_is_short() {
        let g = WallGuard::new(&room(), 0.125, 2.0, 2.0, 0.05);
        // 2 cm of slack, 2 x 2.5 cm asked: the 3 cm shift makes the room.
        assert!(g.steer_by(&est(1.0, 0.145, 0.025), false).short.abs() < 1e-9);
        // 2 x 10 cm asked: 18 cm, of which the largest shift makes 5.
        let r = g.steer_by(&est(1.0, 0.145, 0.1), false);
        assert!((r.short - 0.13).abs() < 1e-9, "{r:?}");
        // At the middle of a 0.32 m corridor the pushes cancel: each side lacks
        // 2 x 3 cm less its 3.5 cm of slack.
        let g = WallGuard::new(&corridor(), 0.125, 2.0, 2.0, 0.05);
        let r = g.steer_by(&est(0.16, 1.0, 0.03), false);
        assert!(r.push < 1e-6 && (r.short - 0.025).abs() < 1e-6, "{r:?}");
        // Sure enough there: nothing short.
        assert_eq!(g.steer_by(&est(0.16, 1.0, 0.01), false).short, 0.0);
    }

    #[test]
    fn the_sigmas_fit_where_the_slack_holds_them_unshifted() {
        let g = WallGuard::new(&room(), 0.125, 2.0, 3.0, 0.05);
        // 2 cm of slack: 3 x 0.6 cm fits, 3 x 0.7 cm does not.
        assert!(g.fits(&est(1.0, 0.145, 0.006), 3.0));
        assert!(!g.fits(&est(1.0, 0.145, 0.007), 3.0));
        // Far from walls anything fits; touching or not finite, nothing.
        assert!(g.fits(&est(1.0, 1.0, 0.1), 3.0));
        assert!(!g.fits(&est(1.0, 0.1, 0.001), 3.0));
        assert!(!g.fits(&est(f64::NAN, 1.0, 0.001), 3.0));
    }

    #[test]
    fn a_turn_in_place_keeps_its_own_slack() {
        let g = WallGuard::new(&room(), 0.125, 2.0, 3.0, 0.05);
        // 2 cm of slack, sigma 1.5 cm: driving asks 3 - 2 = 1 cm, turning 4.5 - 2.
        let e = est(1.0, 0.145, 0.015);
        assert!((g.steer_by(&e, false).push - 0.01).abs() < 1e-9);
        let r = g.steer_by(&e, true);
        assert!((r.push - 0.025).abs() < 1e-9, "{r:?}");
        assert!((r.steer.pose.y - 0.12).abs() < 1e-9, "{r:?}");
        // Off at a turn only.
        let off = WallGuard::new(&room(), 0.125, 2.0, 0.0, 0.05);
        assert_eq!(off.steer_by(&e, true).push, 0.0);
        assert!(off.steer_by(&e, false).push > 0.0);
    }

    #[test]
    fn in_a_corner_both_walls_push() {
        let g = WallGuard::new(&room(), 0.125, 2.0, 2.0, 0.05);
        // On the diagonal each wall asks 6 - 2 = 4 cm.
        let r = g.steer_by(&est(0.145, 0.145, 0.03), false);
        assert!((r.steer.pose.x - 0.105).abs() < 1e-6, "{r:?}");
        assert!((r.steer.pose.y - 0.105).abs() < 1e-6, "{r:?}");
        // Off it, each wall by its own slack: the nearer one more.
        let r = g.steer_by(&est(0.14, 0.16, 0.03), false);
        assert!((r.steer.pose.x - (0.14 - 0.045)).abs() < 1e-6, "{r:?}");
        assert!((r.steer.pose.y - (0.16 - 0.025)).abs() < 1e-6, "{r:?}");
    }

    #[test]
    fn an_obstacle_pushes_along_its_own_normal() {
        // A square rotated 45 degrees: beside its face the push is along the face's
        // normal, not an axis.
        let mut w = room();
        w.obstacles.push(crate::geometry::Rect::new(
            Vector2::new(1.0, 1.0),
            Vector2::new(0.4, 0.4),
            std::f64::consts::FRAC_PI_4,
        ));
        let g = WallGuard::new(&w, 0.125, 2.0, 2.0, 0.05);
        let n = Vector2::new(1.0, 1.0) / 2f64.sqrt();
        let p = Vector2::new(1.0, 1.0) + n * (0.2 + 0.145);
        let r = g.steer_by(&est(p.x, p.y, 0.025), false);
        let moved = Vector2::new(r.steer.pose.x, r.steer.pose.y) - p;
        assert!((moved + n * 0.03).norm() < 1e-5, "{moved:?}");
    }
}
