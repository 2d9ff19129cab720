//! Occupancy grid of the room with an exact Euclidean distance transform, giving each
//! cell its clearance and the safe set (clearance >= radius + margin).

use crate::world::World;
use nalgebra::Vector2;

/// A cell index (i along x, j along y).
pub type Cell = (usize, usize);

/// A regular grid over the room: cell (i, j) covers
/// `[i*res, (i+1)*res) x [j*res, (j+1)*res)`, its centre at `((i+0.5)*res, (j+0.5)*res)`.
#[derive(Debug, Clone)]
pub struct Grid {
    /// Cells along x.
    pub nx: usize,
    /// Cells along y.
    pub ny: usize,
    /// Cell edge, m.
    pub res: f64,
    /// True where the cell centre is outside the room or inside an obstacle.
    pub occupied: Vec<bool>,
    /// Clearance of each cell centre to the nearest wall or obstacle, m (0 when occupied).
    pub clearance: Vec<f64>,
}

impl Grid {
    /// Rasterize `world` at `res` and compute the clearance of every cell.
    pub fn new(world: &World, res: f64) -> Grid {
        let nx = ((world.width / res).ceil() as usize).max(1);
        let ny = ((world.height / res).ceil() as usize).max(1);
        let mut occupied = vec![false; nx * ny];
        // Which obstacle each occupied cell lies in (`NO_OBSTACLE` for walls).
        let mut label = vec![NO_OBSTACLE; nx * ny];
        for j in 0..ny {
            for i in 0..nx {
                let c = Vector2::new((i as f64 + 0.5) * res, (j as f64 + 0.5) * res);
                if c.x > world.width || c.y > world.height {
                    occupied[j * nx + i] = true;
                }
            }
        }
        for (n, o) in world.obstacles.iter().enumerate() {
            let (lo, hi) = o.aabb();
            let i0 = ((lo.x / res).floor().max(0.0)) as usize;
            let j0 = ((lo.y / res).floor().max(0.0)) as usize;
            let i1 = ((hi.x / res).ceil() as usize).min(nx);
            let j1 = ((hi.y / res).ceil() as usize).min(ny);
            for j in j0..j1 {
                for i in i0..i1 {
                    let c = Vector2::new((i as f64 + 0.5) * res, (j as f64 + 0.5) * res);
                    if o.contains(c) {
                        occupied[j * nx + i] = true;
                        if label[j * nx + i] == NO_OBSTACLE {
                            label[j * nx + i] = n as u32;
                        }
                    }
                }
            }
        }
        let clearance = exact_clearance(world, nx, ny, res, &occupied, &label);
        Grid {
            nx,
            ny,
            res,
            occupied,
            clearance,
        }
    }

    /// Flat index of a cell.
    pub fn index(&self, c: Cell) -> usize {
        c.1 * self.nx + c.0
    }

    /// The cell of flat index `k`.
    pub fn cell_of_index(&self, k: usize) -> Cell {
        (k % self.nx, k / self.nx)
    }

    /// Centre of a cell, m.
    pub fn center(&self, c: Cell) -> Vector2<f64> {
        Vector2::new((c.0 as f64 + 0.5) * self.res, (c.1 as f64 + 0.5) * self.res)
    }

    /// The cell containing `p`, if inside the grid.
    pub fn cell_at(&self, p: Vector2<f64>) -> Option<Cell> {
        if !(p.x.is_finite() && p.y.is_finite()) || p.x < 0.0 || p.y < 0.0 {
            return None;
        }
        let i = (p.x / self.res).floor() as usize;
        let j = (p.y / self.res).floor() as usize;
        (i < self.nx && j < self.ny).then_some((i, j))
    }

    /// Clearance of the cell containing `p` (0 outside the grid).
    pub fn clearance_at(&self, p: Vector2<f64>) -> f64 {
        self.cell_at(p)
            .map(|c| self.clearance[self.index(c)])
            .unwrap_or(0.0)
    }

    /// The safe mask for a required clearance `safe_dist`.
    pub fn safe_mask(&self, safe_dist: f64) -> Vec<bool> {
        self.clearance.iter().map(|&d| d >= safe_dist).collect()
    }
}

/// Label the 4-connected parts of `mask` (nx x ny): each cell's part (`u32::MAX`
/// outside the mask) and each part's size. 4-connectivity is exactly what 8-connected
/// A* without corner cutting can traverse.
pub fn label_components(nx: usize, ny: usize, mask: &[bool]) -> (Vec<u32>, Vec<usize>) {
    let mut label = vec![u32::MAX; nx * ny];
    let mut sizes = Vec::new();
    let mut stack = Vec::new();
    for k0 in 0..nx * ny {
        if !mask[k0] || label[k0] != u32::MAX {
            continue;
        }
        let l = sizes.len() as u32;
        let mut size = 0;
        label[k0] = l;
        stack.push(k0);
        while let Some(k) = stack.pop() {
            size += 1;
            let (i, j) = (k % nx, k / nx);
            let n = [
                (i > 0).then(|| k - 1),
                (i + 1 < nx).then(|| k + 1),
                (j > 0).then(|| k - nx),
                (j + 1 < ny).then(|| k + nx),
            ];
            for q in n.into_iter().flatten() {
                if mask[q] && label[q] == u32::MAX {
                    label[q] = l;
                    stack.push(q);
                }
            }
        }
        sizes.push(size);
    }
    (label, sizes)
}

/// The cells of `mask` 4-connected to cell `seed` (none if the seed is not in it).
pub fn component_of(nx: usize, ny: usize, mask: &[bool], seed: usize) -> Vec<bool> {
    let (label, _) = label_components(nx, ny, mask);
    let l = label.get(seed).copied().unwrap_or(u32::MAX);
    label.iter().map(|&x| l != u32::MAX && x == l).collect()
}

/// Label of occupied cells that are outside the room rather than in an obstacle.
const NO_OBSTACLE: u32 = u32::MAX;

/// A value larger than any squared cell distance, standing for "no source".
const FAR: f64 = 1e20;

/// Exact squared Euclidean distance transform (Felzenszwalb & Huttenlocher 2012) in
/// cell units: `out[k]` is the squared distance from cell k to the nearest cell with
/// `source[k]`, or a huge value when there is none. Linear in the number of cells.
pub fn squared_edt(nx: usize, ny: usize, source: &[bool]) -> Vec<f64> {
    feature_transform(nx, ny, source).0
}

/// The squared EDT and, per cell, the flat index of its nearest source cell.
pub fn feature_transform(nx: usize, ny: usize, source: &[bool]) -> (Vec<f64>, Vec<usize>) {
    let mut f: Vec<f64> = source.iter().map(|&s| if s { 0.0 } else { FAR }).collect();
    let n = nx.max(ny);
    let mut buf = Edt1d::new(n);
    // Columns (along y): nearest source row within each column.
    let mut near_j = vec![0usize; nx * ny];
    let mut col = vec![0.0; ny];
    for i in 0..nx {
        for j in 0..ny {
            col[j] = f[j * nx + i];
        }
        buf.transform(&col);
        for j in 0..ny {
            f[j * nx + i] = buf.d[j];
            near_j[j * nx + i] = buf.arg[j];
        }
    }
    // Rows (along x): the nearest column; its nearest row gives the source cell.
    let mut nearest = vec![0usize; nx * ny];
    let mut row = vec![0.0; nx];
    for j in 0..ny {
        row.copy_from_slice(&f[j * nx..(j + 1) * nx]);
        buf.transform(&row);
        for i in 0..nx {
            let p = buf.arg[i];
            f[j * nx + i] = buf.d[i];
            nearest[j * nx + i] = near_j[j * nx + p] * nx + p;
        }
    }
    (f, nearest)
}

/// Scratch space for the 1-D lower-envelope-of-parabolas transform.
struct Edt1d {
    /// Output: squared distance.
    d: Vec<f64>,
    /// Output: index of the nearest source.
    arg: Vec<usize>,
    v: Vec<usize>,
    z: Vec<f64>,
}

impl Edt1d {
    fn new(n: usize) -> Self {
        Self {
            d: vec![0.0; n],
            arg: vec![0; n],
            v: vec![0; n],
            z: vec![0.0; n + 1],
        }
    }

    fn transform(&mut self, f: &[f64]) {
        let n = f.len();
        if n == 0 {
            return;
        }
        let mut k = 0usize;
        self.v[0] = 0;
        self.z[0] = f64::NEG_INFINITY;
        self.z[1] = f64::INFINITY;
        for q in 1..n {
            loop {
                let p = self.v[k];
                let s =
                    ((f[q] + (q * q) as f64) - (f[p] + (p * p) as f64)) / (2.0 * (q - p) as f64);
                if s <= self.z[k] && k > 0 {
                    k -= 1;
                    continue;
                }
                if s <= self.z[k] {
                    // k == 0 and the new parabola dominates everywhere.
                    self.v[0] = q;
                    self.z[0] = f64::NEG_INFINITY;
                    self.z[1] = f64::INFINITY;
                } else {
                    k += 1;
                    self.v[k] = q;
                    self.z[k] = s;
                    self.z[k + 1] = f64::INFINITY;
                }
                break;
            }
        }
        k = 0;
        for q in 0..n {
            while self.z[k + 1] < q as f64 {
                k += 1;
            }
            let p = self.v[k];
            let dq = q as f64 - p as f64;
            self.d[q] = dq * dq + f[p];
            self.arg[q] = p;
        }
    }
}

/// Clearance of every free cell centre to the walls and obstacles of `world`, m.
///
/// The feature transform finds, for each free cell, the nearest occupied cell; the
/// clearance is the exact distance from the centre to the walls and to the obstacle
/// that cell lies in. Exact with one obstacle; where two obstacles are about equally
/// near, the nearest cell may lie in the farther one, which overestimates the
/// clearance by less than one cell diagonal there (and only there). Linear time.
fn exact_clearance(
    world: &World,
    nx: usize,
    ny: usize,
    res: f64,
    occupied: &[bool],
    label: &[u32],
) -> Vec<f64> {
    let (_, nearest) = feature_transform(nx, ny, occupied);
    let any = occupied.iter().any(|&o| o);
    let mut out = vec![0.0; nx * ny];
    for j in 0..ny {
        for i in 0..nx {
            let k = j * nx + i;
            if occupied[k] {
                continue;
            }
            let p = Vector2::new((i as f64 + 0.5) * res, (j as f64 + 0.5) * res);
            let mut c = p.x.min(p.y).min(world.width - p.x).min(world.height - p.y);
            if any {
                if let Some(o) = world.obstacles.get(label[nearest[k]] as usize) {
                    c = c.min(o.distance(p));
                }
            }
            out[k] = c.max(0.0);
        }
    }
    out
}

/// Clearance of every cell centre to the nearest occupied cell or wall, m.
///
/// The walls are a ring of occupied cells just outside the grid, so the distance from a
/// centre to the ring's centres minus half a cell is exactly the distance to the wall.
/// For obstacles the same half-cell correction makes the error at most half a cell.
pub fn clearance_field(nx: usize, ny: usize, res: f64, occupied: &[bool]) -> Vec<f64> {
    let (px, py) = (nx + 2, ny + 2);
    let mut src = vec![true; px * py];
    for j in 0..ny {
        for i in 0..nx {
            src[(j + 1) * px + (i + 1)] = occupied[j * nx + i];
        }
    }
    let d2 = squared_edt(px, py, &src);
    let mut out = vec![0.0; nx * ny];
    for j in 0..ny {
        for i in 0..nx {
            let k = j * nx + i;
            out[k] = if occupied[k] {
                0.0
            } else {
                (d2[(j + 1) * px + (i + 1)].sqrt() - 0.5) * res
            };
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn brute(nx: usize, ny: usize, src: &[bool]) -> Vec<f64> {
        let mut out = vec![FAR; nx * ny];
        for j in 0..ny {
            for i in 0..nx {
                for b in 0..ny {
                    for a in 0..nx {
                        if src[b * nx + a] {
                            let d = ((i as f64 - a as f64).powi(2) + (j as f64 - b as f64).powi(2))
                                .min(FAR);
                            out[j * nx + i] = out[j * nx + i].min(d);
                        }
                    }
                }
            }
        }
        out
    }

    proptest! {
        #[test]
        fn edt_matches_brute_force(nx in 1usize..14, ny in 1usize..14, seed in any::<u64>()) {
            let mut s = seed;
            let src: Vec<bool> = (0..nx * ny).map(|_| {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                (s >> 33) % 7 == 0
            }).collect();
            let a = squared_edt(nx, ny, &src);
            let b = brute(nx, ny, &src);
            if src.iter().any(|&x| x) {
                for k in 0..nx * ny {
                    prop_assert!((a[k] - b[k]).abs() < 1e-9, "cell {k}: {} vs {}", a[k], b[k]);
                }
            }
        }
    }

    #[test]
    fn components_are_four_connected() {
        // ##.
        // ..#   the diagonal touch does not join the two parts.
        let mask = [false, false, true, true, true, false];
        let (label, sizes) = label_components(3, 2, &mask);
        assert_eq!(sizes, vec![1, 2]);
        assert_eq!(label[2], 0);
        assert_eq!(label[3], label[4]);
        assert_eq!(
            component_of(3, 2, &mask, 4),
            vec![false, false, false, true, true, false]
        );
        assert_eq!(component_of(3, 2, &mask, 0), vec![false; 6]);
    }

    #[test]
    fn wall_clearance_is_exact() {
        let w = World {
            width: 1.0,
            height: 0.5,
            obstacles: vec![],
            tags: vec![],
        };
        let g = Grid::new(&w, 0.01);
        assert_eq!((g.nx, g.ny), (100, 50));
        let c = g.clearance[g.index((10, 25))];
        assert!((c - 0.105).abs() < 1e-9, "{c}");
        let c = g.clearance[g.index((50, 0))];
        assert!((c - 0.005).abs() < 1e-9, "{c}");
    }

    #[test]
    fn obstacle_clearance_is_exact() {
        let w = World {
            width: 2.0,
            height: 2.0,
            obstacles: vec![crate::geometry::Rect::new(
                Vector2::new(1.0, 1.0),
                Vector2::new(0.4, 0.3),
                0.3,
            )],
            tags: vec![],
        };
        let g = Grid::new(&w, 0.01);
        for k in 0..g.nx * g.ny {
            if g.occupied[k] {
                continue;
            }
            let p = g.center(g.cell_of_index(k));
            let exact = w.clearance(p);
            assert!(
                (g.clearance[k] - exact).abs() <= 1e-9,
                "at {p:?}: grid {} exact {exact}",
                g.clearance[k]
            );
        }
    }
}
