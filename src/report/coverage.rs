//! The coverage evaluator: which floor cells the robot's rotated footprint passed over
//! along a trajectory (the seed's definition: a cell is covered if its centre lies
//! inside the footprint at some pose), against free and reachable floor.

use crate::config::Robot;
use crate::geometry::{wrap_angle, Pose2};
use crate::planning::grid::{squared_edt, Grid};
use crate::world::World;
use nalgebra::Vector2;
use serde::Serialize;

/// What a cell of the evaluation grid is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CellClass {
    /// Outside the room or inside an obstacle.
    Obstacle,
    /// Free floor that no safe pose of the robot can cover.
    Unreachable,
    /// Free floor that some safe pose can cover.
    Reachable,
}

/// Figures of a coverage evaluation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CoverageSummary {
    /// Free cells (room minus obstacles).
    pub free_cells: usize,
    /// Reachable cells.
    pub reachable_cells: usize,
    /// Covered free cells.
    pub covered_cells: usize,
    /// Covered reachable cells.
    pub covered_reachable_cells: usize,
    /// Cells covered on two or more separate visits.
    pub overlap_cells: usize,
    /// covered / free, 0..1.
    pub coverage_free: f64,
    /// covered reachable / reachable, 0..1.
    pub coverage_reachable: f64,
    /// overlap / covered, 0..1.
    pub overlap: f64,
    /// Evaluation cell edge, m.
    pub cell: f64,
}

/// An evaluation grid accumulating footprint visits.
#[derive(Debug, Clone)]
pub struct CoverageMap {
    /// Cells along x.
    pub nx: usize,
    /// Cells along y.
    pub ny: usize,
    /// Cell edge, m.
    pub cell: f64,
    /// Class of each cell.
    pub class: Vec<CellClass>,
    /// Separate visits per cell (a visit is a run of consecutive poses covering it).
    pub visits: Vec<u16>,
    /// Index of the last pose that covered each cell (`u32::MAX`: never), to tell a
    /// continuing visit from a new one.
    last: Vec<u32>,
    /// Index of the next pose.
    pose_index: u32,
    /// Footprint half length (along body x), m.
    half_len: f64,
    /// Footprint half width (along body y), m.
    half_wid: f64,
}

impl CoverageMap {
    /// An empty map of `world` at `cell`, with reachability for a robot that keeps
    /// `safe_dist` from walls and obstacles. When `start` is given, only the safe cells
    /// connected to it count as places the robot can be.
    pub fn new(
        world: &World,
        robot: &Robot,
        safe_dist: f64,
        cell: f64,
        start: Option<Vector2<f64>>,
    ) -> CoverageMap {
        let grid = Grid::new(world, cell);
        let (nx, ny) = (grid.nx, grid.ny);
        let mut safe = grid.safe_mask(safe_dist);
        if let Some(s) = start {
            safe = connected_component(nx, ny, &safe, grid.cell_at(s).map(|c| grid.index(c)));
        }
        // A cell is reachable if it lies within the footprint's half-diagonal of a
        // safe cell centre: rotating the footprint there brings its corner over it.
        let reach = (robot.length * 0.5).hypot(robot.width * 0.5);
        let d2 = squared_edt(nx, ny, &safe);
        let reach_cells2 = (reach / cell).powi(2) + 1e-9;
        let class = (0..nx * ny)
            .map(|k| {
                if grid.occupied[k] {
                    CellClass::Obstacle
                } else if d2[k] <= reach_cells2 {
                    CellClass::Reachable
                } else {
                    CellClass::Unreachable
                }
            })
            .collect();
        CoverageMap {
            nx,
            ny,
            cell,
            class,
            visits: vec![0; nx * ny],
            last: vec![u32::MAX; nx * ny],
            pose_index: 0,
            half_len: robot.length * 0.5,
            half_wid: robot.width * 0.5,
        }
    }

    /// Mark the cells under the footprint at `pose`.
    pub fn add_pose(&mut self, pose: &Pose2) {
        if !pose.is_finite() {
            return;
        }
        let idx = self.pose_index;
        self.pose_index = self.pose_index.saturating_add(1);
        let (s, c) = pose.yaw.sin_cos();
        let (hl, hw) = (self.half_len, self.half_wid);
        let corners = [(-hl, -hw), (hl, -hw), (hl, hw), (-hl, hw)]
            .map(|(x, y)| Vector2::new(pose.x + c * x - s * y, pose.y + s * x + c * y));
        let ymin = corners.iter().map(|p| p.y).fold(f64::INFINITY, f64::min);
        let ymax = corners
            .iter()
            .map(|p| p.y)
            .fold(f64::NEG_INFINITY, f64::max);
        let cell = self.cell;
        let j0 = ((ymin / cell - 0.5).ceil().max(0.0)) as usize;
        let j1 = (ymax / cell - 0.5).floor();
        if j1 < 0.0 {
            return;
        }
        let j1 = (j1 as usize).min(self.ny.saturating_sub(1));
        for j in j0..=j1 {
            let y = (j as f64 + 0.5) * cell;
            // Intersect the horizontal line with the convex quadrilateral.
            let mut xl = f64::INFINITY;
            let mut xr = f64::NEG_INFINITY;
            for e in 0..4 {
                let a = corners[e];
                let b = corners[(e + 1) % 4];
                if (a.y <= y && b.y >= y) || (b.y <= y && a.y >= y) {
                    if (b.y - a.y).abs() < 1e-15 {
                        xl = xl.min(a.x.min(b.x));
                        xr = xr.max(a.x.max(b.x));
                    } else {
                        let x = a.x + (y - a.y) * (b.x - a.x) / (b.y - a.y);
                        xl = xl.min(x);
                        xr = xr.max(x);
                    }
                }
            }
            if xl > xr {
                continue;
            }
            let i0 = ((xl / cell - 0.5).ceil().max(0.0)) as usize;
            let i1 = (xr / cell - 0.5).floor();
            if i1 < 0.0 {
                continue;
            }
            let i1 = (i1 as usize).min(self.nx.saturating_sub(1));
            let row = j * self.nx;
            if i0 > i1 {
                continue;
            }
            for k in row + i0..=row + i1 {
                let l = self.last[k];
                if l == u32::MAX || l.saturating_add(1) < idx {
                    self.visits[k] = self.visits[k].saturating_add(1);
                }
                self.last[k] = idx;
            }
        }
    }

    /// Mark a trajectory, densified so consecutive footprints are at most half a cell
    /// apart at any point of the footprint (no cell is skipped between poses).
    pub fn add_trajectory(&mut self, poses: &[Pose2]) {
        let reach = self.half_len.hypot(self.half_wid);
        let step = 0.5 * self.cell;
        let mut prev: Option<Pose2> = None;
        for p in poses {
            if !p.is_finite() {
                continue;
            }
            if let Some(a) = prev {
                let dpos = a.distance(p);
                let dyaw = wrap_angle(p.yaw - a.yaw);
                let n = ((dpos.max(dyaw.abs() * reach)) / step).ceil() as usize;
                for k in 1..n {
                    let t = k as f64 / n as f64;
                    self.add_pose(&Pose2::new(
                        a.x + (p.x - a.x) * t,
                        a.y + (p.y - a.y) * t,
                        a.yaw + dyaw * t,
                    ));
                }
            }
            self.add_pose(p);
            prev = Some(*p);
        }
    }

    /// The figures.
    pub fn summary(&self) -> CoverageSummary {
        let mut free = 0;
        let mut reachable = 0;
        let mut covered = 0;
        let mut covered_r = 0;
        let mut overlap = 0;
        for (k, c) in self.class.iter().enumerate() {
            if *c == CellClass::Obstacle {
                continue;
            }
            free += 1;
            let v = self.visits[k];
            if *c == CellClass::Reachable {
                reachable += 1;
                if v > 0 {
                    covered_r += 1;
                }
            }
            if v > 0 {
                covered += 1;
            }
            if v > 1 {
                overlap += 1;
            }
        }
        let frac = |a: usize, b: usize| if b == 0 { 0.0 } else { a as f64 / b as f64 };
        CoverageSummary {
            free_cells: free,
            reachable_cells: reachable,
            covered_cells: covered,
            covered_reachable_cells: covered_r,
            overlap_cells: overlap,
            coverage_free: frac(covered, free),
            coverage_reachable: frac(covered_r, reachable),
            overlap: frac(overlap, covered),
            cell: self.cell,
        }
    }
}

/// The cells of `mask` 4-connected to `seed` (all of `mask` when there is no seed or
/// the seed is not in the mask: then the nearest mask cell is not guessed).
fn connected_component(nx: usize, ny: usize, mask: &[bool], seed: Option<usize>) -> Vec<bool> {
    let Some(s) = seed.filter(|&s| mask[s]) else {
        return mask.to_vec();
    };
    let mut keep = vec![false; nx * ny];
    let mut stack = vec![s];
    keep[s] = true;
    while let Some(k) = stack.pop() {
        let (i, j) = (k % nx, k / nx);
        let mut n = Vec::with_capacity(4);
        if i > 0 {
            n.push(k - 1);
        }
        if i + 1 < nx {
            n.push(k + 1);
        }
        if j > 0 {
            n.push(k - nx);
        }
        if j + 1 < ny {
            n.push(k + nx);
        }
        for q in n {
            if mask[q] && !keep[q] {
                keep[q] = true;
                stack.push(q);
            }
        }
    }
    keep
}

/// Poses along a waypoint list as if followed exactly: position and heading are
/// interpolated linearly between waypoints (a waypoint without theta keeps the heading).
pub fn poses_from_waypoints(w: &[crate::planning::Waypoint]) -> Vec<Pose2> {
    let mut heading = w.iter().find_map(|p| p.theta).unwrap_or(0.0);
    w.iter()
        .map(|p| {
            if let Some(t) = p.theta {
                heading = t;
            }
            Pose2::new(p.x, p.y, heading)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn room() -> (World, Robot) {
        (
            World {
                width: 1.0,
                height: 1.0,
                obstacles: vec![],
                tags: vec![],
            },
            Robot {
                radius: 0.125,
                length: 0.19,
                width: 0.16,
            },
        )
    }

    #[test]
    fn one_pose_covers_its_footprint() {
        let (w, r) = room();
        let mut m = CoverageMap::new(&w, &r, 0.175, 0.01, None);
        m.add_pose(&Pose2::new(0.5, 0.5, 0.0));
        let s = m.summary();
        // 0.19 x 0.16 m at 1 cm: 19 x 16 cell centres (or 20 x 16 depending on edges).
        assert!(
            (300..=340).contains(&s.covered_cells),
            "{}",
            s.covered_cells
        );
        assert_eq!(s.overlap_cells, 0);
    }

    #[test]
    fn rotated_pose_covers_same_area() {
        let (w, r) = room();
        let mut m = CoverageMap::new(&w, &r, 0.175, 0.005, None);
        m.add_pose(&Pose2::new(0.5, 0.5, 0.7));
        let area = m.summary().covered_cells as f64 * 0.005 * 0.005;
        assert!((area - 0.19 * 0.16).abs() < 0.002, "{area}");
    }

    #[test]
    fn two_passes_overlap_but_one_continuous_pass_does_not() {
        let (w, r) = room();
        let mut m = CoverageMap::new(&w, &r, 0.175, 0.01, None);
        m.add_trajectory(&[Pose2::new(0.2, 0.5, 0.0), Pose2::new(0.8, 0.5, 0.0)]);
        assert_eq!(m.summary().overlap_cells, 0);
        m.add_trajectory(&[Pose2::new(0.8, 0.5, 0.0), Pose2::new(0.2, 0.5, 0.0)]);
        let s = m.summary();
        assert!(s.overlap_cells > 0);
        assert!(s.overlap > 0.9);
    }

    #[test]
    fn reachable_band_is_half_diagonal_past_the_safe_set() {
        let (w, r) = room();
        let m = CoverageMap::new(&w, &r, 0.175, 0.01, None);
        // Row of cells at y = 0.5: safe from x = 0.175, reach 0.124 -> reachable from ~0.051.
        let j = 50;
        let first = (0..m.nx)
            .find(|&i| m.class[j * m.nx + i] == CellClass::Reachable)
            .unwrap();
        let x = (first as f64 + 0.5) * 0.01;
        assert!((x - 0.055).abs() <= 0.011, "{x}");
    }

    #[test]
    fn nan_poses_are_ignored() {
        let (w, r) = room();
        let mut m = CoverageMap::new(&w, &r, 0.175, 0.01, None);
        m.add_trajectory(&[Pose2::new(f64::NAN, 0.5, 0.0)]);
        assert_eq!(m.summary().covered_cells, 0);
    }
}
