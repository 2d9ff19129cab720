//! The coverage planner: perimeter loops (at the perimeter clearance) and
//! boustrophedon sweep cells over the safe set (at the sweep clearance), joined by
//! straight moves or A* + RDP, with headings chosen per leg.

use super::astar::AStar;
use super::contour::trace_boundaries;
use super::grid::{component_of, label_components, Cell, Grid};
use super::plan_file::Waypoint;
use super::simplify::rdp;
use super::{HeadingMode, PerimeterOrder, PlannerParams, SecondPass};
use crate::geometry::wrap_angle;
use crate::world::Robot;
use crate::world::World;
use nalgebra::Vector2;
use std::f64::consts::FRAC_PI_2;

/// Headings closer than this are the same heading (no rotation emitted), rad.
const SAME_HEADING: f64 = 1e-3;
/// A change of travel direction larger than this counts as a turn, rad (10 deg).
const TURN_ANGLE: f64 = 10.0 * std::f64::consts::PI / 180.0;
/// Nearer the middle of the floor than this, m, the start's heading is left as the
/// first leg's.
const FACE_ROOM_MIN_DISTANCE: f64 = 0.3;

/// Under this turn, rad, the start faces along its first leg.
const FACE_ROOM_MIN_TURN: f64 = 0.1;

/// A perimeter piece spanning less than this fraction of the robot's width is a
/// pocket: it gets a turn in place instead of a drive around it.
const SPIN_EXTENT: f64 = 0.5;

/// A link segment at least this long is driven facing its travel direction, m: a long
/// transfer along a wall held facing the wall sees no tag and drifts sideways; a
/// row-to-row step (0.1 m) keeps its heading.
const LINK_FACE_TRAVEL: f64 = 0.3;

/// A clearance gradient below this (per unit of probe distance; a distance field's
/// gradient is 1 next to a wall) is flat: no direction to the wall.
const MIN_GRADIENT: f64 = 0.25;

/// Along the perimeter pass the camera must see at least this far from the robot's
/// centre, m: in a gap narrower than that in front of the camera (between an obstacle
/// and a wall), the heading that faces the room faces the other side at a hand's
/// width, and the robot drives blind through the gap.
const PERIMETER_MIN_VIEW: f64 = 0.4;
/// Only a perimeter segment at least this long may change its heading for the view,
/// m: the staircase of short steps round a slanted outline keeps the heading the
/// clearance gradient gives it (a turn in place at every step would cost more than a
/// blind centimetre).
const PERIMETER_VIEW_MIN_LEN: f64 = 0.2;
/// The view is measured this far at most, m.
const PERIMETER_VIEW_CAP: f64 = 1.5;
/// Points along a perimeter segment where its view is measured.
const PERIMETER_VIEW_SAMPLES: usize = 5;

/// Two cell-boundary crossings closer than this (in units of the segment) are one
/// crossing through a cell corner.
const CORNER_EPS: f64 = 1e-9;

/// Errors of the planner.
#[derive(Debug, thiserror::Error)]
pub enum PlanningError {
    /// Nowhere in the room is far enough from walls and obstacles.
    #[error("no point of the room has the safe clearance {safe_dist:.3} m (robot radius + margin); the room is too small or too cluttered")]
    NoSafeSpace {
        /// Required clearance, m.
        safe_dist: f64,
    },
    /// The overlap leaves no distance between rows.
    #[error("planner.row_overlap = {overlap} m leaves rows {spacing:.3} m apart: it must be less than the footprint's {across:.3} m across the rows minus one grid cell")]
    RowOverlap {
        /// The overlap, m.
        overlap: f64,
        /// The spacing it gives, m.
        spacing: f64,
        /// The footprint across the rows, m.
        across: f64,
    },
    /// The start position cannot be used.
    #[error("planner.start = [{x}, {y}] must be a finite point inside the room")]
    BadStart {
        /// x, m.
        x: f64,
        /// y, m.
        y: f64,
    },
}

/// A sweep row: its cross coordinate `v` (cell index) and its safe intervals
/// `(u0, u1)` along the row (cell indices, inclusive).
type Row = (usize, Vec<(usize, usize)>);

/// What a leg of the path is for; it decides the heading along it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LegKind {
    /// Along the boundary of the safe set (walls, obstacle outlines).
    Perimeter,
    /// A sweep row.
    Row,
    /// A transfer between two other legs.
    Link,
    /// A full turn in place at one point: where the safe set is a pocket too small to
    /// drive around, turning the footprint sweeps everything reachable from there.
    Spin,
}

/// A polyline with a purpose.
#[derive(Debug, Clone, PartialEq)]
pub struct Leg {
    /// Purpose.
    pub kind: LegKind,
    /// Points in travel order, m.
    pub points: Vec<Vector2<f64>>,
}

/// Figures about a plan.
#[derive(Debug, Clone, PartialEq)]
pub struct PlanStats {
    /// Number of waypoints.
    pub waypoints: usize,
    /// Length of the path, m.
    pub path_length_m: f64,
    /// Changes of travel direction larger than 10 degrees.
    pub turns: usize,
    /// Rotations in place (consecutive waypoints at one position, different theta).
    pub rotations: usize,
    /// Sweep rows.
    pub rows: usize,
    /// Boustrophedon cells.
    pub cells: usize,
    /// Perimeter loops.
    pub loops: usize,
}

/// A coverage plan.
#[derive(Debug, Clone)]
pub struct Plan {
    /// The waypoints to follow (x, y, theta).
    pub waypoints: Vec<Waypoint>,
    /// The legs they came from, for pictures.
    pub legs: Vec<Leg>,
    /// Figures.
    pub stats: PlanStats,
    /// Required clearance of the sweep, m (robot radius + margin).
    pub safe_dist: f64,
    /// Clearance of the perimeter pass, m (robot radius + perimeter margin).
    pub perimeter_dist: f64,
    /// Largest distance between the sweep's rows, m (they are spread evenly).
    pub row_spacing: f64,
    /// The strip two neighbouring rows at that spacing both sweep, m.
    pub row_overlap: f64,
}

/// The planner's view of the room: grid, clearance, safe set.
pub struct Planner<'a> {
    pub(super) world: &'a World,
    pub(super) robot: &'a Robot,
    pub(super) params: &'a PlannerParams,
    /// The occupancy grid with clearance.
    pub grid: Grid,
    /// Safe cells of the start's connected component.
    pub safe: Vec<bool>,
    /// Required clearance, m.
    pub safe_dist: f64,
    /// Cells with the perimeter clearance in the start's component (a superset of
    /// `safe`): where the perimeter pass and the links to it may go.
    pub perimeter_safe: Vec<bool>,
    /// Clearance of the perimeter pass, m.
    pub perimeter_dist: f64,
}

impl<'a> Planner<'a> {
    /// Build the grid and safe set.
    pub fn new(
        world: &'a World,
        robot: &'a Robot,
        params: &'a PlannerParams,
    ) -> Result<Planner<'a>, PlanningError> {
        for along_x in [true, false] {
            let spacing = params.row_spacing_for(robot, along_x);
            if spacing < params.resolution {
                return Err(PlanningError::RowOverlap {
                    overlap: params.row_overlap,
                    spacing,
                    across: params.across_rows(robot, along_x),
                });
            }
        }
        let grid = Grid::new(world, params.resolution);
        let safe_dist = robot.radius + params.margin;
        let safe = grid.safe_mask(safe_dist);
        if !safe.iter().any(|&s| s) {
            return Err(PlanningError::NoSafeSpace { safe_dist });
        }
        let perimeter_dist = robot.radius + params.margin.min(params.perimeter_margin);
        let perimeter_safe = grid.safe_mask(perimeter_dist);
        Ok(Planner {
            world,
            robot,
            params,
            grid,
            safe,
            safe_dist,
            perimeter_safe,
            perimeter_dist,
        })
    }

    /// The requested start, snapped to the nearest safe cell; without a requested
    /// start, the safe cell nearest the origin within the largest connected part of
    /// the safe set (a pocket behind an obstacle is not a useful place to begin).
    fn start_cell(&self) -> Result<Cell, PlanningError> {
        if self.params.start.is_none() {
            if let Some(c) = self.largest_component_cell() {
                return Ok(c);
            }
        }
        let [x, y] = self.params.start.unwrap_or([0.0, 0.0]);
        if !x.is_finite()
            || !y.is_finite()
            || x < 0.0
            || y < 0.0
            || x > self.world.width
            || y > self.world.height
        {
            return Err(PlanningError::BadStart { x, y });
        }
        let p = Vector2::new(x, y);
        let mut best: Option<(f64, usize)> = None;
        for (k, &s) in self.safe.iter().enumerate() {
            if s {
                let d = (self.grid.center(self.grid.cell_of_index(k)) - p).norm_squared();
                if best.is_none_or(|(bd, _)| d < bd) {
                    best = Some((d, k));
                }
            }
        }
        best.map(|(_, k)| self.grid.cell_of_index(k))
            .ok_or(PlanningError::NoSafeSpace {
                safe_dist: self.safe_dist,
            })
    }

    /// The cell nearest the origin in the largest 4-connected part of the safe set.
    fn largest_component_cell(&self) -> Option<Cell> {
        let (label, sizes) = label_components(self.grid.nx, self.grid.ny, &self.safe);
        let l = (0..sizes.len()).max_by_key(|&l| (sizes[l], std::cmp::Reverse(l)))? as u32;
        (0..label.len())
            .filter(|&k| label[k] == l)
            .min_by(|&a, &b| {
                let pa = self.grid.center(self.grid.cell_of_index(a)).norm_squared();
                let pb = self.grid.center(self.grid.cell_of_index(b)).norm_squared();
                pa.total_cmp(&pb)
            })
            .map(|k| self.grid.cell_of_index(k))
    }

    /// Keep only the safe cells 4-connected to `start`: the robot cannot reach the others.
    fn restrict_to_component(&mut self, start: Cell) {
        self.safe = component_of(
            self.grid.nx,
            self.grid.ny,
            &self.safe,
            self.grid.index(start),
        );
        self.perimeter_safe = component_of(
            self.grid.nx,
            self.grid.ny,
            &self.perimeter_safe,
            self.grid.index(start),
        );
    }

    /// True when `p` lies in a safe cell.
    pub fn is_safe(&self, p: Vector2<f64>) -> bool {
        self.grid
            .cell_at(p)
            .map(|c| self.safe[self.grid.index(c)])
            .unwrap_or(false)
    }

    /// True when every cell the segment a-b touches is safe (exact grid traversal;
    /// where the segment passes exactly through a cell corner, both side cells count).
    pub fn segment_safe(&self, a: Vector2<f64>, b: Vector2<f64>) -> bool {
        self.segment_in(&self.safe, a, b)
    }

    /// True when every cell the segment a-b touches is set in `mask` (see
    /// [`Planner::segment_safe`]).
    pub(super) fn segment_in(&self, mask: &[bool], a: Vector2<f64>, b: Vector2<f64>) -> bool {
        let ok = |i: i64, j: i64| {
            i >= 0
                && j >= 0
                && (i as usize) < self.grid.nx
                && (j as usize) < self.grid.ny
                && mask[j as usize * self.grid.nx + i as usize]
        };
        let res = self.grid.res;
        let (x0, y0, x1, y1) = (a.x / res, a.y / res, b.x / res, b.y / res);
        if !(x0.is_finite() && y0.is_finite() && x1.is_finite() && y1.is_finite()) {
            return false;
        }
        let (mut i, mut j) = (x0.floor() as i64, y0.floor() as i64);
        let (ie, je) = (x1.floor() as i64, y1.floor() as i64);
        let (dx, dy) = (x1 - x0, y1 - y0);
        let sx: i64 = if dx > 0.0 { 1 } else { -1 };
        let sy: i64 = if dy > 0.0 { 1 } else { -1 };
        let next = |p: f64, d: f64, c: i64| {
            if d > 0.0 {
                ((c + 1) as f64 - p) / d
            } else if d < 0.0 {
                (p - c as f64) / -d
            } else {
                f64::INFINITY
            }
        };
        let mut tx = next(x0, dx, i);
        let mut ty = next(y0, dy, j);
        let ddx = if dx != 0.0 {
            1.0 / dx.abs()
        } else {
            f64::INFINITY
        };
        let ddy = if dy != 0.0 {
            1.0 / dy.abs()
        } else {
            f64::INFINITY
        };
        let max_steps = (ie - i).abs() + (je - j).abs() + 2;
        for _ in 0..=max_steps {
            if !ok(i, j) {
                return false;
            }
            if (i, j) == (ie, je) || tx.min(ty) > 1.0 {
                return true;
            }
            if (tx - ty).abs() < CORNER_EPS {
                if !ok(i + sx, j) || !ok(i, j + sy) {
                    return false;
                }
                i += sx;
                j += sy;
                tx += ddx;
                ty += ddy;
            } else if tx < ty {
                i += sx;
                tx += ddx;
            } else {
                j += sy;
                ty += ddy;
            }
        }
        ok(i, j)
    }

    /// A safe polyline from `a` to `b` (both cell centres of cells of `mask`, with
    /// `astar` searching `mask`): the straight segment when it is safe, otherwise A*
    /// simplified by RDP.
    pub(super) fn connect(
        &self,
        mask: &[bool],
        astar: &mut AStar<'_>,
        a: Vector2<f64>,
        b: Vector2<f64>,
    ) -> Vec<Vector2<f64>> {
        if self.segment_in(mask, a, b) {
            return vec![a, b];
        }
        let (Some(ca), Some(cb)) = (self.grid.cell_at(a), self.grid.cell_at(b)) else {
            return vec![a, b];
        };
        match astar.find(ca, cb) {
            Some((cells, _)) => {
                let pts: Vec<_> = cells.iter().map(|&c| self.grid.center(c)).collect();
                rdp(&pts, self.params.simplify_tolerance, &mut |p, q| {
                    self.segment_in(mask, p, q)
                })
            }
            // Same component by construction, so this does not happen; keep the
            // straight segment rather than lose the leg.
            None => vec![a, b],
        }
    }

    /// Perimeter legs: each boundary of the safe set, simplified. A boundary is a
    /// closed loop, unless it pinches through a single cell corner, where it is cut
    /// into open pieces (the robot cannot pass a corner between two unsafe cells).
    fn perimeter_loops(&self) -> Vec<(Vec<Vector2<f64>>, bool)> {
        let nx = self.grid.nx;
        let mask = &self.perimeter_safe;
        let safe = |c: Cell| mask[c.1 * nx + c.0];
        let mut out = Vec::new();
        for lp in trace_boundaries(self.grid.nx, self.grid.ny, mask) {
            // Replace diagonal steps by two orthogonal ones where a side cell is safe,
            // so no step cuts a corner; remember where neither is (a pinch).
            let mut cells: Vec<Cell> = Vec::with_capacity(lp.len() * 2);
            let mut breaks: Vec<usize> = Vec::new();
            let n = lp.len();
            for k in 0..n {
                let a = lp[k];
                cells.push(a);
                if n < 2 {
                    break;
                }
                let b = lp[(k + 1) % n];
                if a.0 != b.0 && a.1 != b.1 {
                    if safe((b.0, a.1)) {
                        cells.push((b.0, a.1));
                    } else if safe((a.0, b.1)) {
                        cells.push((a.0, b.1));
                    } else {
                        breaks.push(cells.len()); // cut between cells[len-1] and the next
                    }
                }
            }
            let pts: Vec<_> = cells.iter().map(|&c| self.grid.center(c)).collect();
            let tol = self.params.simplify_tolerance;
            let simplify =
                |p: &[Vector2<f64>]| rdp(p, tol, &mut |a, b| self.segment_in(mask, a, b));
            if pts.len() < 3 {
                out.push((pts, false));
                continue;
            }
            if breaks.is_empty() {
                // Split the closed loop at its start and the point farthest from it.
                let far = (0..pts.len())
                    .max_by(|&a, &b| {
                        (pts[a] - pts[0])
                            .norm_squared()
                            .total_cmp(&(pts[b] - pts[0]).norm_squared())
                    })
                    .unwrap_or(0);
                let mut first = simplify(&pts[..=far]);
                let mut second: Vec<_> = pts[far..].to_vec();
                second.push(pts[0]);
                second = simplify(&second);
                first.pop();
                first.extend(second);
                first.pop(); // the closing point; closed loops repeat no point
                out.push((first, true));
            } else {
                // Rotate so the sequence starts just after the first pinch, then cut.
                let start = breaks[0] % pts.len();
                let rotated: Vec<_> = pts[start..]
                    .iter()
                    .chain(pts[..start].iter())
                    .copied()
                    .collect();
                let cuts: Vec<usize> = breaks
                    .iter()
                    .map(|&b| (b + pts.len() - start) % pts.len())
                    .filter(|&c| c != 0)
                    .chain(std::iter::once(pts.len()))
                    .collect();
                let mut from = 0;
                for c in cuts {
                    if c > from {
                        out.push((simplify(&rotated[from..c]), false));
                    }
                    from = c;
                }
            }
        }
        out
    }

    /// Sweep rows: evenly spread lines across the shorter side, each split into the
    /// intervals of safe cells. Returns (rows along x?, rows of (v, u0, u1) intervals).
    fn rows(&self) -> (bool, Vec<Row>) {
        let along_x = self.world.width >= self.world.height;
        let (nu, nv) = if along_x {
            (self.grid.nx, self.grid.ny)
        } else {
            (self.grid.ny, self.grid.nx)
        };
        let safe_uv = |u: usize, v: usize| {
            let (i, j) = if along_x { (u, v) } else { (v, u) };
            self.safe[j * self.grid.nx + i]
        };
        let has = |v: usize| (0..nu).any(|u| safe_uv(u, v));
        let Some(v0) = (0..nv).find(|&v| has(v)) else {
            return (along_x, Vec::new());
        };
        let v1 = (0..nv).rev().find(|&v| has(v)).unwrap_or(v0);
        let span = (v1 - v0) as f64 * self.grid.res;
        let n = if v1 == v0 {
            1
        } else {
            (span / self.params.row_spacing_for(self.robot, along_x) - 1e-9).ceil() as usize + 1
        };
        let mut rows = Vec::new();
        let mut last = usize::MAX;
        for k in 0..n {
            let v = if n == 1 {
                v0
            } else {
                v0 + ((k as f64) * (v1 - v0) as f64 / (n - 1) as f64).round() as usize
            };
            if v == last {
                continue;
            }
            last = v;
            let mut ivs = Vec::new();
            let mut u = 0;
            while u < nu {
                if safe_uv(u, v) {
                    let s = u;
                    while u + 1 < nu && safe_uv(u + 1, v) {
                        u += 1;
                    }
                    ivs.push((s, u));
                }
                u += 1;
            }
            if !ivs.is_empty() {
                rows.push((v, ivs));
            }
        }
        (along_x, rows)
    }

    /// Boustrophedon decomposition: a cell is a run of consecutive rows whose intervals
    /// overlap one-to-one. Each cell is a list of (v, u0, u1).
    fn cells(rows: &[Row]) -> Vec<Vec<(usize, usize, usize)>> {
        let mut cells: Vec<Vec<(usize, usize, usize)>> = Vec::new();
        // Open cells: (cell index, last interval).
        let mut open: Vec<(usize, (usize, usize))> = Vec::new();
        let overlaps = |a: (usize, usize), b: (usize, usize)| a.0 <= b.1 && b.0 <= a.1;
        for (v, ivs) in rows {
            let mut next_open = Vec::new();
            for &iv in ivs {
                let touching: Vec<usize> = (0..open.len())
                    .filter(|&o| overlaps(open[o].1, iv))
                    .collect();
                let one_to_one = touching.len() == 1 && {
                    let o = open[touching[0]].1;
                    ivs.iter().filter(|&&other| overlaps(o, other)).count() == 1
                };
                if one_to_one {
                    let c = open[touching[0]].0;
                    cells[c].push((*v, iv.0, iv.1));
                    next_open.push((c, iv));
                } else {
                    cells.push(vec![(*v, iv.0, iv.1)]);
                    next_open.push((cells.len() - 1, iv));
                }
            }
            open = next_open;
        }
        cells
    }

    /// The perimeter loops from `cur`, nearest first, each entered at its nearest
    /// vertex, appended to `legs`; returns how many there were.
    fn perimeter_legs(&self, cur: &mut Vector2<f64>, legs: &mut Vec<Leg>) -> usize {
        let mut loops = if self.params.perimeter {
            self.perimeter_loops()
        } else {
            Vec::new()
        };
        let n_loops = loops.len();
        while !loops.is_empty() {
            let (li, vi, _) = loops
                .iter()
                .enumerate()
                .flat_map(|(li, (l, _))| l.iter().enumerate().map(move |(vi, p)| (li, vi, p)))
                .map(|(li, vi, p)| (li, vi, (p - *cur).norm_squared()))
                .min_by(|a, b| a.2.total_cmp(&b.2))
                .unwrap_or((0, 0, 0.0));
            let (lp, closed) = loops.remove(li);
            let pts: Vec<_> = if closed {
                // Enter at the nearest vertex and go all the way round.
                let mut p: Vec<_> = lp[vi..].iter().chain(lp[..vi].iter()).copied().collect();
                p.push(p[0]);
                p
            } else if vi * 2 >= lp.len() {
                // An open piece: drive it from the nearer end.
                lp.iter().rev().copied().collect()
            } else {
                lp
            };
            *cur = *pts.last().unwrap_or(cur);
            let extent = pts.iter().map(|p| (p - pts[0]).norm()).fold(0.0, f64::max);
            if extent < SPIN_EXTENT * self.robot.width {
                legs.push(Leg {
                    kind: LegKind::Spin,
                    points: vec![pts[0]],
                });
            } else {
                legs.push(Leg {
                    kind: LegKind::Perimeter,
                    points: pts,
                });
            }
        }

        n_loops
    }

    /// The sweep from `cur`, cell by cell (greedy nearest entry), appended to `legs`;
    /// returns the row direction and the numbers of rows and cells.
    fn sweep_legs(&self, cur: &mut Vector2<f64>, legs: &mut Vec<Leg>) -> (bool, usize, usize) {
        let (along_x, rows) = self.rows();
        let n_rows = rows.len();
        let mut cells = Self::cells(&rows);
        let n_cells = cells.len();
        let uv = |u: usize, v: usize| -> Vector2<f64> {
            if along_x {
                self.grid.center((u, v))
            } else {
                self.grid.center((v, u))
            }
        };
        while !cells.is_empty() {
            // Entry options: (cell, from the first row?, starting at low u?).
            let mut best: Option<(f64, usize, bool, bool)> = None;
            for (ci, c) in cells.iter().enumerate() {
                for first_row in [true, false] {
                    let r = if first_row { c[0] } else { c[c.len() - 1] };
                    for low in [true, false] {
                        let p = uv(if low { r.1 } else { r.2 }, r.0);
                        let d = (p - *cur).norm_squared();
                        if best.is_none_or(|b| d < b.0 - 1e-12) {
                            best = Some((d, ci, first_row, low));
                        }
                    }
                }
            }
            let Some((_, ci, first_row, mut low)) = best else {
                break;
            };
            let mut c = cells.remove(ci);
            if !first_row {
                c.reverse();
            }
            for (v, u0, u1) in c {
                let (a, b) = if low { (u0, u1) } else { (u1, u0) };
                let pts = if a == b {
                    vec![uv(a, v)]
                } else {
                    vec![uv(a, v), uv(b, v)]
                };
                *cur = *pts.last().unwrap_or(cur);
                legs.push(Leg {
                    kind: LegKind::Row,
                    points: pts,
                });
                low = !low;
            }
        }

        (along_x, n_rows, n_cells)
    }

    /// Plan the coverage path.
    pub fn plan(mut self) -> Result<Plan, PlanningError> {
        let start = self.start_cell()?;
        self.restrict_to_component(start);
        let mut cur = self.grid.center(start);
        // The plan begins at the start cell (in the sweep's safe set, so the robot is
        // placed with the full clearance), then moves out to the perimeter band.
        let mut legs: Vec<Leg> = vec![Leg {
            kind: LegKind::Link,
            points: vec![cur],
        }];

        let (along_x, n_rows, n_cells, n_loops) = match self.params.perimeter_order {
            PerimeterOrder::First => {
                let n_loops = self.perimeter_legs(&mut cur, &mut legs);
                let (along_x, n_rows, n_cells) = self.sweep_legs(&mut cur, &mut legs);
                (along_x, n_rows, n_cells, n_loops)
            }
            PerimeterOrder::Last => {
                let (along_x, n_rows, n_cells) = self.sweep_legs(&mut cur, &mut legs);
                let n_loops = self.perimeter_legs(&mut cur, &mut legs);
                (along_x, n_rows, n_cells, n_loops)
            }
        };

        let (joined, mut waypoints) =
            self.assemble(legs, cur, self.params.second_pass == SecondPass::Mirrored);
        self.face_the_room(&mut waypoints);
        let stats = stats(&waypoints, n_rows, n_cells, n_loops);
        Ok(Plan {
            waypoints,
            legs: joined,
            stats,
            safe_dist: self.safe_dist,
            perimeter_dist: self.perimeter_dist,
            row_spacing: self.params.row_spacing_for(self.robot, along_x),
            row_overlap: self.params.across_rows(self.robot, along_x)
                - self.params.row_spacing_for(self.robot, along_x),
        })
    }

    /// With `heading = "travel"`, the robot is put down facing the middle of the floor
    /// it will sweep, where most tags are in view, and turns to its first row once
    /// localized: facing along a wall from a corner, it sees only the far wall's tags,
    /// nearly head-on, which fix its heading and the distance to that wall poorly.
    fn face_the_room(&self, waypoints: &mut Vec<Waypoint>) {
        if self.params.heading != HeadingMode::Travel {
            return;
        }
        let Some(&first) = waypoints.first() else {
            return;
        };
        let (mut sum, mut n) = (Vector2::zeros(), 0usize);
        for (k, &s) in self.safe.iter().enumerate() {
            if s {
                sum += self.grid.center(self.grid.cell_of_index(k));
                n += 1;
            }
        }
        if n == 0 {
            return;
        }
        let to_middle = sum / n as f64 - Vector2::new(first.x, first.y);
        if to_middle.norm() < FACE_ROOM_MIN_DISTANCE {
            return;
        }
        let facing = to_middle.y.atan2(to_middle.x);
        let turn = first
            .theta
            .map_or(f64::INFINITY, |t| wrap_angle(facing - t).abs());
        if turn > FACE_ROOM_MIN_TURN {
            waypoints.insert(
                0,
                Waypoint {
                    theta: Some(facing),
                    ..first
                },
            );
        }
    }

    /// Join consecutive legs with safe links, give every waypoint its heading, append
    /// the mirrored pass when asked, and push points out to the exact clearance.
    /// `cur` stands in for an empty leg list.
    pub(super) fn assemble(
        &self,
        legs: Vec<Leg>,
        cur: Vector2<f64>,
        mirrored: bool,
    ) -> (Vec<Leg>, Vec<Waypoint>) {
        // Join consecutive legs: through the sweep's safe set, or where a leg ends in
        // the perimeter band, through the perimeter's.
        let mut astar = AStar::new(self.grid.nx, self.grid.ny, &self.safe);
        let mut astar_perimeter = AStar::new(self.grid.nx, self.grid.ny, &self.perimeter_safe);
        let mut joined: Vec<Leg> = Vec::with_capacity(legs.len() * 2);
        for leg in legs {
            if let (Some(prev), Some(&first)) = (
                joined.last().and_then(|l: &Leg| l.points.last().copied()),
                leg.points.first(),
            ) {
                if (prev - first).norm() > 1e-9 {
                    let points = if self.is_safe(prev) && self.is_safe(first) {
                        self.connect(&self.safe, &mut astar, prev, first)
                    } else {
                        self.connect(&self.perimeter_safe, &mut astar_perimeter, prev, first)
                    };
                    joined.push(Leg {
                        kind: LegKind::Link,
                        points,
                    });
                }
            }
            joined.push(leg);
        }
        if joined.is_empty() {
            joined.push(Leg {
                kind: LegKind::Row,
                points: vec![cur],
            });
        }
        let mut heading = self.first_heading(&joined);
        let mut waypoints = vec![Waypoint {
            x: joined[0].points[0].x,
            y: joined[0].points[0].y,
            theta: Some(heading),
        }];
        self.emit(&joined, &mut heading, &mut waypoints);
        if mirrored {
            let mirrored: Vec<Leg> = joined
                .iter()
                .rev()
                .map(|l| Leg {
                    kind: l.kind,
                    points: l.points.iter().rev().copied().collect(),
                })
                .collect();
            self.emit(&mirrored, &mut heading, &mut waypoints);
            joined.extend(mirrored);
        }
        // The grid's clearance is exact only to a cell: around a rotated obstacle a
        // traced point can fall a millimetre short of the perimeter distance, which
        // the plan check (exact geometry) refuses. Push such points out.
        let required = self.perimeter_dist.min(self.safe_dist);
        for w in waypoints.iter_mut() {
            push_clear(self.world, required, w);
        }
        (joined, waypoints)
    }

    /// The heading the robot should have at the start.
    fn first_heading(&self, legs: &[Leg]) -> f64 {
        if let Some(h) = legs
            .iter()
            .find_map(|l| self.segment_headings(l).into_iter().flatten().next())
        {
            return h;
        }
        match self.params.heading {
            HeadingMode::Fixed => wrap_angle(self.params.fixed_heading),
            HeadingMode::Travel => 0.0,
        }
    }

    /// Heading for each segment of a leg; `None` holds the current heading.
    fn segment_headings(&self, leg: &Leg) -> Vec<Option<f64>> {
        let segs = leg.points.windows(2);
        if self.params.heading == HeadingMode::Fixed {
            return segs
                .map(|_| Some(wrap_angle(self.params.fixed_heading)))
                .collect();
        }
        // The footprint corner's angle in the body frame: driving with that corner
        // pointing at the wall sweeps the widest band (half the diagonal).
        let corner = (0.5 * self.robot.width).atan2(0.5 * self.robot.length);
        segs.map(|w| {
            let d = w[1] - w[0];
            if d.norm() < 1e-12 {
                return None;
            }
            let travel = d.y.atan2(d.x);
            match leg.kind {
                LegKind::Row => Some(travel),
                // A long transfer faces where it goes, so the camera sees the tags
                // ahead; held sideways along a wall it would see none (and drift
                // sideways with any yaw error). A short step keeps the heading.
                LegKind::Link if d.norm() >= LINK_FACE_TRAVEL => Some(travel),
                LegKind::Link | LegKind::Spin => None,
                LegKind::Perimeter => {
                    let mid = (w[0] + w[1]) * 0.5;
                    let probe = 2.0 * self.grid.res;
                    let clr = |q: Vector2<f64>| self.grid.clearance_at(q);
                    // Towards the nearest wall: down the clearance gradient. Along a
                    // slanted outline the traced boundary is a staircase whose steps
                    // alternate direction; the gradient does not, so neither does the
                    // heading.
                    let (ex, ey) = (Vector2::new(probe, 0.0), Vector2::new(0.0, probe));
                    let grad =
                        Vector2::new(clr(mid + ex) - clr(mid - ex), clr(mid + ey) - clr(mid - ey));
                    if grad.norm() > MIN_GRADIENT * probe {
                        let to_wall = -grad / grad.norm();
                        // Wall on the right of travel: the rear-right corner points
                        // at it and the nose (camera) faces the room; else mirrored.
                        let s = if d.x * to_wall.y - d.y * to_wall.x < 0.0 {
                            1.0
                        } else {
                            -1.0
                        };
                        let wall = to_wall.y.atan2(to_wall.x);
                        let facing_room = wrap_angle(wall - std::f64::consts::PI - s * corner);
                        // In a narrow gap the room side is near too: the heading
                        // among the footprint's other corner towards the wall and the
                        // two along the gap that sees farthest.
                        if d.norm() < PERIMETER_VIEW_MIN_LEN {
                            return Some(facing_room);
                        }
                        let view = |yaw: f64| self.segment_view(w[0], w[1], yaw);
                        let room_view = view(facing_room);
                        if room_view >= PERIMETER_MIN_VIEW {
                            return Some(facing_room);
                        }
                        let others = [
                            wrap_angle(wall - std::f64::consts::PI + s * corner),
                            travel,
                            wrap_angle(travel + std::f64::consts::PI),
                        ];
                        let best = others.into_iter().map(|yaw| (view(yaw), yaw)).fold(
                            (room_view, facing_room),
                            |a, b| if b.0 > a.0 { b } else { a },
                        );
                        return Some(best.1);
                    }
                    // Flat clearance (no wall in reach): the side with less clearance.
                    let n_left = Vector2::new(-d.y, d.x) / d.norm();
                    let left = clr(mid + n_left * probe);
                    let right = clr(mid - n_left * probe);
                    let s = if right <= left { 1.0 } else { -1.0 };
                    Some(wrap_angle(travel + s * (FRAC_PI_2 - corner)))
                }
            }
        })
        .collect()
    }

    /// How far the camera sees along `yaw` from points along `a`-`b`: the median over
    /// [`PERIMETER_VIEW_SAMPLES`] points of the free distance from each (sphere tracing
    /// on the clearance field), at most [`PERIMETER_VIEW_CAP`], m.
    fn segment_view(&self, a: Vector2<f64>, b: Vector2<f64>, yaw: f64) -> f64 {
        let dir = Vector2::new(yaw.cos(), yaw.sin());
        let step = self.grid.res;
        let mut views: [f64; PERIMETER_VIEW_SAMPLES] = std::array::from_fn(|k| {
            let u = (k as f64 + 0.5) / PERIMETER_VIEW_SAMPLES as f64;
            let from = a + (b - a) * u;
            let mut d = 0.0;
            while d < PERIMETER_VIEW_CAP {
                let c = self.grid.clearance_at(from + dir * d);
                if c < step {
                    break;
                }
                d += c;
            }
            d.min(PERIMETER_VIEW_CAP)
        });
        views.sort_by(f64::total_cmp);
        views[PERIMETER_VIEW_SAMPLES / 2]
    }

    /// A leg whose heading may turn while it is driven: a link held at the heading
    /// (short, between rows), in the travel mode. The robot's circle clears every
    /// obstacle on any planned point, so the turn is safe anywhere on it.
    fn turns_in_link(&self, leg: &Leg, hs: &[Option<f64>]) -> bool {
        self.params.heading == HeadingMode::Travel
            && leg.kind == LegKind::Link
            && leg.points.len() >= 2
            && hs.iter().all(Option::is_none)
    }

    /// Emit link `leg` turning from `from` to `to` along it, half of the turn by its
    /// middle; a half turn (ambiguous either way) turns past the link's direction of
    /// travel, so the camera sweeps where the base goes.
    fn emit_turning_link(&self, leg: &Leg, from: f64, to: f64, out: &mut Vec<Waypoint>) {
        let pts = &leg.points;
        let Some((&first, &last)) = pts.first().zip(pts.last()) else {
            return;
        };
        let total: f64 = pts.windows(2).map(|w| (w[1] - w[0]).norm()).sum();
        let d = last - first;
        let turn = wrap_angle(to - from);
        if total < 1e-9 || turn.abs() < SAME_HEADING {
            for p in pts {
                push_waypoint(out, *p, from);
            }
            return;
        }
        // Through the travel direction when that is on the way (and always for a
        // half turn), else straight: the heading at the middle.
        let travel = d.y.atan2(d.x);
        let via = wrap_angle(travel - from);
        let signed = if turn.abs() > 0.75 * std::f64::consts::PI
            && via.abs() > SAME_HEADING
            && via.signum() != turn.signum()
        {
            // The other way round, past the direction of travel.
            turn - std::f64::consts::TAU * turn.signum()
        } else {
            turn
        };
        let mid = from + 0.5 * signed;
        let end = from + signed;
        // Headings proportional to the distance along the link, through `mid`.
        let heading_at = |s: f64| {
            let f = (s / total).clamp(0.0, 1.0);
            if f <= 0.5 {
                from + (mid - from) * 2.0 * f
            } else {
                mid + (end - mid) * (2.0 * f - 1.0)
            }
        };
        push_waypoint(out, first, from);
        let mut s = 0.0;
        let mut half_done = false;
        for w in pts.windows(2) {
            let len = (w[1] - w[0]).norm();
            if !half_done && s + len >= 0.5 * total && len > 1e-9 {
                let m = w[0] + (w[1] - w[0]) * ((0.5 * total - s) / len);
                push_waypoint(out, m, wrap_angle(mid));
                half_done = true;
            }
            s += len;
            push_waypoint(out, w[1], wrap_angle(heading_at(s)));
        }
    }

    /// Append the waypoints of `legs`, rotating in place where the heading changes.
    fn emit(&self, legs: &[Leg], heading: &mut f64, out: &mut Vec<Waypoint>) {
        for (k, leg) in legs.iter().enumerate() {
            let hs = self.segment_headings(leg);
            if self.turns_in_link(leg, &hs) {
                // A short link between rows: turn to the next leg's heading while
                // driving it (mecanum), through the link's own direction, instead of
                // stopping to rotate in place at its end.
                let next = legs[k + 1..]
                    .iter()
                    .find_map(|l| self.segment_headings(l).into_iter().flatten().next());
                if let Some(next) = next {
                    self.emit_turning_link(leg, *heading, next, out);
                    *heading = next;
                    continue;
                }
            }
            if leg.points.len() == 1 {
                push_waypoint(out, leg.points[0], *heading);
                if leg.kind == LegKind::Spin && self.params.heading == HeadingMode::Travel {
                    // Four quarter turns (each unambiguous) bring the heading back.
                    for _ in 0..4 {
                        *heading = wrap_angle(*heading + FRAC_PI_2);
                        push_waypoint(out, leg.points[0], *heading);
                    }
                }
            }
            for (w, h) in leg.points.windows(2).zip(hs) {
                let h = h.unwrap_or(*heading);
                if wrap_angle(h - *heading).abs() > SAME_HEADING {
                    push_waypoint(out, w[0], h);
                    *heading = h;
                }
                push_waypoint(out, w[1], *heading);
            }
        }
    }
}

/// Move `w` up the world's exact clearance until it has `required`: at most a few
/// small steps, each the shortfall.
fn push_clear(world: &World, required: f64, w: &mut Waypoint) {
    let target = required;
    for _ in 0..8 {
        let p = w.pos();
        let c = world.clearance(p);
        if c.is_nan() || c >= target - 1e-9 {
            return;
        }
        let h = 1e-4;
        let (ex, ey) = (Vector2::new(h, 0.0), Vector2::new(0.0, h));
        let g = Vector2::new(
            world.clearance(p + ex) - world.clearance(p - ex),
            world.clearance(p + ey) - world.clearance(p - ey),
        );
        let n = g.norm();
        if n.is_nan() || n <= 0.0 {
            return;
        }
        let q = p + g / n * (target - c);
        w.x = q.x;
        w.y = q.y;
    }
}

/// Append a waypoint unless it repeats the last one (same place and heading).
fn push_waypoint(out: &mut Vec<Waypoint>, p: Vector2<f64>, h: f64) {
    if let Some(last) = out.last() {
        let same_pos = (last.pos() - p).norm() < 1e-9;
        let same_h = last
            .theta
            .is_some_and(|t| wrap_angle(t - h).abs() < SAME_HEADING);
        if same_pos && same_h {
            return;
        }
    }
    out.push(Waypoint {
        x: p.x,
        y: p.y,
        theta: Some(h),
    });
}

/// Figures of a waypoint list.
pub fn stats(w: &[Waypoint], rows: usize, cells: usize, loops: usize) -> PlanStats {
    let mut length = 0.0;
    let mut turns = 0;
    let mut rotations = 0;
    let mut last_dir: Option<Vector2<f64>> = None;
    for pair in w.windows(2) {
        let d = pair[1].pos() - pair[0].pos();
        let n = d.norm();
        if n < 1e-9 {
            if let (Some(a), Some(b)) = (pair[0].theta, pair[1].theta) {
                if wrap_angle(a - b).abs() > SAME_HEADING {
                    rotations += 1;
                }
            }
            continue;
        }
        length += n;
        let dir = d / n;
        if let Some(ld) = last_dir {
            if ld.dot(&dir).clamp(-1.0, 1.0).acos() > TURN_ANGLE {
                turns += 1;
            }
        }
        last_dir = Some(dir);
    }
    PlanStats {
        waypoints: w.len(),
        path_length_m: length,
        turns,
        rotations,
        rows,
        cells,
        loops,
    }
}

/// Plan `world` for `robot` with `params`.
pub fn plan(world: &World, robot: &Robot, params: &PlannerParams) -> Result<Plan, PlanningError> {
    Planner::new(world, robot, params)?.plan()
}
