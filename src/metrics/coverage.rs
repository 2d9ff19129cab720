//! The coverage evaluator: which floor cells the robot's rotated footprint passed over
//! along a trajectory (the seed's definition: a cell is covered if its centre lies
//! inside the footprint at some pose), against free and reachable floor.

use super::summary::MetricsError;
use crate::geometry::{wrap_angle, Pose2};
use crate::planning::grid::{component_of, squared_edt, Grid};
use crate::runlog::Cells;
use crate::world::Robot;
use crate::world::World;
use nalgebra::Vector2;
use serde::Serialize;

/// Below this |cos| or |sin| a footprint axis counts as parallel to a grid axis.
const SLAB_EPS: f64 = 1e-12;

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
    /// Index of the last pose that covered each cell (0: never; pose k has index
    /// k + 2), to tell a continuing visit from a new one without a branch.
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
            last: vec![0; nx * ny],
            pose_index: 0,
            half_len: robot.length * 0.5,
            half_wid: robot.width * 0.5,
        }
    }

    /// Centre of the cell of flat index `k`, m.
    pub fn centre(&self, k: usize) -> Vector2<f64> {
        Vector2::new(
            ((k % self.nx) as f64 + 0.5) * self.cell,
            ((k / self.nx) as f64 + 0.5) * self.cell,
        )
    }

    /// Mark the cells under the footprint at `pose`.
    ///
    /// Row by row: for a cell row at height y the footprint's x-range is the
    /// intersection of its two slabs (|(q-p).u| <= half length, |(q-p).v| <= half
    /// width), a few multiplications per row, then a tight loop over the cells.
    pub fn add_pose(&mut self, pose: &Pose2) {
        if !pose.is_finite() {
            return;
        }
        // Index k + 2: a never-covered cell (0) and the previous pose (idx - 1) are
        // told apart by one comparison, `last + 1 < idx`.
        let idx = self.pose_index.saturating_add(2);
        self.pose_index = self.pose_index.saturating_add(1);
        let (s, c) = pose.yaw.sin_cos();
        let (hl, hw) = (self.half_len, self.half_wid);
        // Extent in y: |s|*hl + |c|*hw.
        let ey = s.abs() * hl + c.abs() * hw;
        let cell = self.cell;
        let inv = 1.0 / cell;
        let j0 = ((pose.y - ey) * inv - 0.5).ceil().max(0.0);
        let j1 = ((pose.y + ey) * inv - 0.5)
            .floor()
            .min(self.ny as f64 - 1.0);
        if j1 < j0 {
            return;
        }
        let nx_max = self.nx as f64 - 1.0;
        // Each slab's dx-range is linear in dy: centre slope*dy, half-width h. With
        // the axis (nearly) vertical the slab does not bound x; it bounds dy instead.
        let slab_x = |k: f64, along: f64, h: f64| -> Option<(f64, f64)> {
            (k.abs() > SLAB_EPS).then(|| (-along / k, h / k.abs()))
        };
        let s1 = slab_x(c, s, hl); // -hl <= dx*c + dy*s <= hl
        let s2 = slab_x(-s, c, hw); // -hw <= -dx*s + dy*c <= hw
        for j in j0 as usize..=j1 as usize {
            let dy = (j as f64 + 0.5) * cell - pose.y;
            let (mut lo, mut hi) = (f64::NEG_INFINITY, f64::INFINITY);
            match s1 {
                Some((m, h)) => {
                    lo = lo.max(m * dy - h);
                    hi = hi.min(m * dy + h);
                }
                None if (dy * s).abs() > hl => continue,
                None => {}
            }
            match s2 {
                Some((m, h)) => {
                    lo = lo.max(m * dy - h);
                    hi = hi.min(m * dy + h);
                }
                None if (dy * c).abs() > hw => continue,
                None => {}
            }
            if lo > hi {
                continue;
            }
            let i0 = ((pose.x + lo) * inv - 0.5).ceil().max(0.0);
            let i1 = ((pose.x + hi) * inv - 0.5).floor().min(nx_max);
            if i1 < i0 {
                continue;
            }
            let row = j * self.nx;
            let (a, b) = (row + i0 as usize, row + i1 as usize);
            // Branch-free, so the compiler vectorizes it.
            for (l, v) in self.last[a..=b]
                .iter_mut()
                .zip(self.visits[a..=b].iter_mut())
            {
                *v = v.saturating_add(u16::from(l.saturating_add(1) < idx));
                *l = idx;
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

    /// The visit counts, run-length coded (what a resumed run's log keeps of the
    /// floor the runs before it swept).
    pub fn to_cells(&self) -> Cells {
        let mut runs: Vec<[u32; 2]> = Vec::new();
        for &v in &self.visits {
            match runs.last_mut() {
                Some(r) if r[0] == u32::from(v) && r[1] < u32::MAX => r[1] += 1,
                _ => runs.push([u32::from(v), 1]),
            }
        }
        Cells {
            nx: self.nx,
            ny: self.ny,
            cell: self.cell,
            runs,
        }
    }

    /// Add the visits of `cells` (from [`CoverageMap::to_cells`] of the same grid):
    /// the floor swept before counts as swept here.
    pub fn add_cells(&mut self, cells: &Cells) -> Result<(), MetricsError> {
        let bad = |reason: String| Err(MetricsError::PriorFloor { reason });
        if cells.nx != self.nx || cells.ny != self.ny || (cells.cell - self.cell).abs() > 1e-12 {
            return bad(format!(
                "a {} x {} grid of {} m cells, this run's is {} x {} of {} m \
                 (a different room or [coverage] cell)",
                cells.nx, cells.ny, cells.cell, self.nx, self.ny, self.cell
            ));
        }
        let total: u64 = cells.runs.iter().map(|r| u64::from(r[1])).sum();
        if total != self.visits.len() as u64 {
            return bad(format!(
                "its runs cover {total} cells, the grid has {}",
                self.visits.len()
            ));
        }
        let mut k = 0;
        for &[count, len] in &cells.runs {
            let add = u16::try_from(count).unwrap_or(u16::MAX);
            for v in &mut self.visits[k..k + len as usize] {
                *v = v.saturating_add(add);
            }
            k += len as usize;
        }
        Ok(())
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

/// The cells of `mask` 4-connected to `seed`; all of `mask` when there is no seed or
/// the seed is not in the mask (the nearest mask cell is not guessed).
fn connected_component(nx: usize, ny: usize, mask: &[bool], seed: Option<usize>) -> Vec<bool> {
    match seed.filter(|&s| mask[s]) {
        Some(s) => component_of(nx, ny, mask, s),
        None => mask.to_vec(),
    }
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

    #[test]
    fn visits_round_trip_through_cells_and_add_up() {
        let w = World {
            width: 1.0,
            height: 0.8,
            obstacles: vec![],
            tags: vec![],
        };
        let robot = Robot {
            radius: 0.125,
            length: 0.19,
            width: 0.16,
        };
        let mut a = CoverageMap::new(&w, &robot, 0.1, 0.02, None);
        a.add_trajectory(&[Pose2::new(0.3, 0.3, 0.0), Pose2::new(0.7, 0.3, 0.0)]);
        a.add_pose(&Pose2::new(0.5, 0.3, 0.0));
        let cells = a.to_cells();
        assert!(cells.runs.len() < a.visits.len() / 4, "run-length coded");
        let mut b = CoverageMap::new(&w, &robot, 0.1, 0.02, None);
        b.add_cells(&cells).unwrap();
        assert_eq!(b.visits, a.visits);
        // Added to what is there: a second visit is overlap.
        b.add_cells(&cells).unwrap();
        assert!(b.visits.iter().zip(&a.visits).all(|(x, y)| *x == 2 * *y));
        // Another grid is refused, saying which.
        let mut c = CoverageMap::new(&w, &robot, 0.1, 0.01, None);
        let e = c.add_cells(&cells).unwrap_err().to_string();
        assert!(e.contains("0.02 m cells") && e.contains("0.01"), "{e}");
        let mut short = cells.clone();
        short.runs.pop();
        assert!(b.add_cells(&short).is_err());
    }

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
        // The footprint at the turn-around point is one continuous visit.
        assert!(s.overlap > 0.6 && s.overlap < 0.9, "{}", s.overlap);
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

    proptest::proptest! {
        #[test]
        fn scanline_matches_point_in_rectangle(x in 0.0..1.0f64, y in 0.0..1.0f64, yaw in -4.0..4.0f64) {
            let (w, r) = room();
            let mut m = CoverageMap::new(&w, &r, 0.175, 0.01, None);
            let p = Pose2::new(x, y, yaw);
            m.add_pose(&p);
            let rect = crate::geometry::Rect::new(p.translation(), Vector2::new(r.length, r.width), p.yaw);
            for j in 0..m.ny {
                for i in 0..m.nx {
                    let c = Vector2::new((i as f64 + 0.5) * 0.01, (j as f64 + 0.5) * 0.01);
                    // Centres within 1e-9 of the outline may go either way.
                    let q = rect.pose().inverse_transform_point(c);
                    let edge = ((q.x.abs() - r.length / 2.0).abs() < 1e-9) || ((q.y.abs() - r.width / 2.0).abs() < 1e-9);
                    if !edge {
                        proptest::prop_assert_eq!(m.visits[j * m.nx + i] > 0, rect.contains(c), "cell ({}, {})", i, j);
                    }
                }
            }
        }
    }

    #[test]
    fn nan_poses_are_ignored() {
        let (w, r) = room();
        let mut m = CoverageMap::new(&w, &r, 0.175, 0.01, None);
        m.add_trajectory(&[Pose2::new(f64::NAN, 0.5, 0.0)]);
        assert_eq!(m.summary().covered_cells, 0);
    }
}
