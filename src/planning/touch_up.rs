//! Touch-up planning: short sweeps over the floor a run missed, from where the robot
//! is, nearest patch first, joined by the planner's own safe links; and the same links
//! as detours, from wherever a contact left the robot back to its path.

use super::astar::AStar;
use super::grid::{component_of, feature_transform, label_components, Cell};
use super::planner::{stats, Leg, LegKind, Planner, PlanningError};
use super::{PlannerParams, Waypoint};
use crate::world::{Robot, World};
use nalgebra::Vector2;

/// The touch-up of one round.
#[derive(Debug, Clone, PartialEq)]
pub struct TouchUp {
    /// Waypoints from the robot's position over every patch (empty: nothing to do).
    pub waypoints: Vec<Waypoint>,
    /// Patches of missed floor at least the minimum area.
    pub patches: usize,
    /// Their area, m².
    pub area_m2: f64,
    /// Area of those patches no footprint pose can be sure to sweep (closer to a
    /// wall than the footprint's inscribed circle reaches from the perimeter band), m².
    pub unreachable_m2: f64,
    /// Path length of the touch-up, m.
    pub path_length_m: f64,
}

impl Planner<'_> {
    /// Plan sweeps over the `missed` floor (centres of missed cells) from `from`,
    /// ignoring patches smaller than `min_area` m².
    ///
    /// Each patch is swept by footprint centres in the perimeter band's safe set:
    /// for each missed cell not yet swept, the safe centre nearest to it, which sweeps
    /// every missed cell within the footprint's inscribed circle whatever the heading
    /// (so the sweep does not depend on how the links turn the robot). Centres are
    /// visited nearest first, patch by patch, so a strip left between two rows becomes
    /// one straight pass along it.
    pub fn touch_up(
        mut self,
        missed: &[Vector2<f64>],
        from: Vector2<f64>,
        min_area: f64,
    ) -> Result<TouchUp, PlanningError> {
        let (nx, ny, res) = (self.grid.nx, self.grid.ny, self.grid.res);
        let start = self.nearest_in(&self.perimeter_safe, from)?;
        self.perimeter_safe = component_of(nx, ny, &self.perimeter_safe, self.grid.index(start));
        // Links between sweep points keep the sweep's clearance where they can.
        self.safe = match self.nearest_in(&self.safe, from) {
            Ok(c) => component_of(nx, ny, &self.safe, self.grid.index(c)),
            Err(_) => vec![false; nx * ny],
        };
        let mut mask = vec![false; nx * ny];
        for p in missed {
            if let Some(c) = self.grid.cell_at(*p) {
                mask[self.grid.index(c)] = true;
            }
        }
        let (label, sizes) = label_components(nx, ny, &mask);
        let cell_area = res * res;
        let mut patches: Vec<Vec<usize>> = vec![Vec::new(); sizes.len()];
        for (k, &l) in label.iter().enumerate() {
            if l != u32::MAX && sizes[l as usize] as f64 * cell_area >= min_area {
                patches[l as usize].push(k);
            }
        }
        patches.retain(|p| !p.is_empty());
        let area_m2 = patches.iter().map(|p| p.len() as f64 * cell_area).sum();
        // The nearest band cell of every cell, and how far it is.
        let (d2, nearest) = feature_transform(nx, ny, &self.perimeter_safe);
        let reach = 0.5 * self.robot.length.min(self.robot.width);
        let reach_cells2 = (reach / res - 0.5).max(0.0).powi(2);
        let mut unreachable = 0usize;
        let mut per_patch: Vec<Vec<Vector2<f64>>> = Vec::new();
        for patch in &patches {
            let mut done = vec![false; patch.len()];
            let mut centres = Vec::new();
            for i in 0..patch.len() {
                if done[i] {
                    continue;
                }
                let k = patch[i];
                if d2[k] > reach_cells2 {
                    done[i] = true;
                    unreachable += 1;
                    continue;
                }
                let c = self.grid.center(self.grid.cell_of_index(nearest[k]));
                for (j, &q) in patch.iter().enumerate() {
                    let p = self.grid.center(self.grid.cell_of_index(q));
                    if !done[j] && (p - c).norm() <= reach - 0.5 * res {
                        done[j] = true;
                    }
                }
                done[i] = true;
                centres.push(c);
            }
            if !centres.is_empty() {
                per_patch.push(centres);
            }
        }
        // Nearest patch first; within it, nearest centre first.
        let mut cur = self.grid.center(start);
        let mut legs = vec![Leg {
            kind: LegKind::Link,
            points: vec![cur],
        }];
        while !per_patch.is_empty() {
            let near = |ps: &Vec<Vector2<f64>>| {
                ps.iter()
                    .map(|p| (p - cur).norm_squared())
                    .fold(f64::INFINITY, f64::min)
            };
            let (pi, _) = per_patch
                .iter()
                .enumerate()
                .map(|(i, ps)| (i, near(ps)))
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .unwrap_or((0, 0.0));
            let mut centres = per_patch.swap_remove(pi);
            while !centres.is_empty() {
                let (ci, _) = centres
                    .iter()
                    .enumerate()
                    .map(|(i, p)| (i, (p - cur).norm_squared()))
                    .min_by(|a, b| a.1.total_cmp(&b.1))
                    .unwrap_or((0, 0.0));
                cur = centres.swap_remove(ci);
                legs.push(Leg {
                    kind: LegKind::Row,
                    points: vec![cur],
                });
            }
        }
        let waypoints = if legs.len() > 1 {
            self.assemble(legs, cur, false).1
        } else {
            Vec::new()
        };
        let path_length_m = stats(&waypoints, 0, 0, 0).path_length_m;
        Ok(TouchUp {
            waypoints,
            patches: patches.len(),
            area_m2,
            unreachable_m2: unreachable as f64 * cell_area,
            path_length_m,
        })
    }

    /// A safe way from `from` to `to` through the perimeter band's safe set (the most
    /// the planner allows near walls): the straight segment when it is safe, else A*
    /// simplified, from the safe cell nearest `from` to the one nearest `to`. Starts
    /// at `from` and ends at `to`.
    pub fn link(
        &self,
        from: Vector2<f64>,
        to: Vector2<f64>,
    ) -> Result<Vec<Vector2<f64>>, PlanningError> {
        let mask = &self.perimeter_safe;
        if self.segment_in(mask, from, to) {
            return Ok(vec![from, to]);
        }
        let a = self.grid.center(self.nearest_in(mask, from)?);
        let b = self.grid.center(self.nearest_in(mask, to)?);
        let mut astar = AStar::new(self.grid.nx, self.grid.ny, mask);
        let mut pts = self.connect(mask, &mut astar, a, b);
        if pts.first().is_some_and(|p| (p - from).norm() > 1e-9) {
            pts.insert(0, from);
        }
        match pts.last_mut() {
            Some(last) => *last = to,
            None => pts.push(to),
        }
        Ok(pts)
    }

    /// The cell of `mask` nearest to `p` (the robot may stand a little outside the
    /// perimeter band after a pass).
    fn nearest_in(&self, mask: &[bool], p: Vector2<f64>) -> Result<Cell, PlanningError> {
        let best = (0..mask.len())
            .filter(|&k| mask[k])
            .map(|k| {
                let c = self.grid.cell_of_index(k);
                (k, (self.grid.center(c) - p).norm_squared())
            })
            .min_by(|a, b| a.1.total_cmp(&b.1));
        best.map(|(k, _)| self.grid.cell_of_index(k))
            .ok_or(PlanningError::NoSafeSpace {
                safe_dist: self.perimeter_dist,
            })
    }
}

/// A safe way from `from` to `to` in `world` (see [`Planner::link`]).
pub fn link(
    world: &World,
    robot: &Robot,
    params: &PlannerParams,
    from: Vector2<f64>,
    to: Vector2<f64>,
) -> Result<Vec<Vector2<f64>>, PlanningError> {
    Planner::new(world, robot, params)?.link(from, to)
}

/// Plan the touch-up of `missed` floor in `world` from `from`.
pub fn touch_up(
    world: &World,
    robot: &Robot,
    params: &PlannerParams,
    missed: &[Vector2<f64>],
    from: Vector2<f64>,
    min_area: f64,
) -> Result<TouchUp, PlanningError> {
    Planner::new(world, robot, params)?.touch_up(missed, from, min_area)
}
