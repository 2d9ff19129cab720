//! 8-connected A* on the safe grid: octile heuristic, no corner cutting.

use super::grid::Cell;
use std::cmp::Ordering;
use std::collections::BinaryHeap;

/// Cost of a diagonal step in cell units.
const DIAG: f64 = std::f64::consts::SQRT_2;

/// A search over a `nx` x `ny` grid where `passable[j*nx+i]` marks usable cells.
pub struct AStar<'a> {
    nx: usize,
    ny: usize,
    passable: &'a [bool],
    /// g-cost per cell for the current search (reused between searches).
    g: Vec<f64>,
    /// Parent index per cell, `usize::MAX` for none.
    parent: Vec<usize>,
    /// Search id that last touched each cell, so buffers need no clearing.
    stamp: Vec<u32>,
    search: u32,
}

#[derive(PartialEq)]
struct Node {
    f: f64,
    h: f64,
    k: usize,
}

impl Eq for Node {}

impl Ord for Node {
    fn cmp(&self, o: &Self) -> Ordering {
        // Min-heap on f, then on h (prefer nodes nearer the goal), then on index so
        // the result is deterministic.
        o.f.total_cmp(&self.f)
            .then_with(|| o.h.total_cmp(&self.h))
            .then_with(|| o.k.cmp(&self.k))
    }
}

impl PartialOrd for Node {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}

/// Octile distance between two cells, in cell units.
pub fn octile(a: Cell, b: Cell) -> f64 {
    let dx = a.0.abs_diff(b.0) as f64;
    let dy = a.1.abs_diff(b.1) as f64;
    let (lo, hi) = if dx < dy { (dx, dy) } else { (dy, dx) };
    hi - lo + DIAG * lo
}

impl<'a> AStar<'a> {
    /// A searcher over `passable`.
    pub fn new(nx: usize, ny: usize, passable: &'a [bool]) -> Self {
        let n = nx * ny;
        Self {
            nx,
            ny,
            passable,
            g: vec![f64::INFINITY; n],
            parent: vec![usize::MAX; n],
            stamp: vec![0; n],
            search: 0,
        }
    }

    fn ok(&self, i: isize, j: isize) -> bool {
        i >= 0
            && j >= 0
            && (i as usize) < self.nx
            && (j as usize) < self.ny
            && self.passable[j as usize * self.nx + i as usize]
    }

    /// The cheapest path from `start` to `goal` (both included) and its cost in cell
    /// units, or `None` when either end is blocked or no path exists.
    pub fn find(&mut self, start: Cell, goal: Cell) -> Option<(Vec<Cell>, f64)> {
        let nx = self.nx;
        let si = start.1 * nx + start.0;
        let gi = goal.1 * nx + goal.0;
        if start.0 >= nx || goal.0 >= nx || start.1 >= self.ny || goal.1 >= self.ny {
            return None;
        }
        if !self.passable[si] || !self.passable[gi] {
            return None;
        }
        self.search = self.search.wrapping_add(1);
        if self.search == 0 {
            self.stamp.iter_mut().for_each(|s| *s = u32::MAX);
            self.search = 1;
        }
        let sid = self.search;
        let mut open = BinaryHeap::new();
        self.stamp[si] = sid;
        self.g[si] = 0.0;
        self.parent[si] = usize::MAX;
        let h0 = octile(start, goal);
        open.push(Node {
            f: h0,
            h: h0,
            k: si,
        });
        while let Some(Node { f, k, .. }) = open.pop() {
            let g = self.g[k];
            if f > g + octile((k % nx, k / nx), goal) + 1e-9 {
                continue; // stale entry
            }
            if k == gi {
                let mut path = vec![goal];
                let mut c = k;
                while self.parent[c] != usize::MAX {
                    c = self.parent[c];
                    path.push((c % nx, c / nx));
                }
                path.reverse();
                return Some((path, g));
            }
            let (ci, cj) = ((k % nx) as isize, (k / nx) as isize);
            for (di, dj) in [
                (1, 0),
                (-1, 0),
                (0, 1),
                (0, -1),
                (1, 1),
                (1, -1),
                (-1, 1),
                (-1, -1),
            ] {
                let (ni, nj) = (ci + di, cj + dj);
                if !self.ok(ni, nj) {
                    continue;
                }
                let step = if di != 0 && dj != 0 {
                    // No corner cutting: both orthogonal neighbours must be free.
                    if !self.ok(ci + di, cj) || !self.ok(ci, cj + dj) {
                        continue;
                    }
                    DIAG
                } else {
                    1.0
                };
                let nk = nj as usize * nx + ni as usize;
                let ng = g + step;
                if self.stamp[nk] != sid || ng < self.g[nk] - 1e-12 {
                    self.stamp[nk] = sid;
                    self.g[nk] = ng;
                    self.parent[nk] = k;
                    let h = octile((ni as usize, nj as usize), goal);
                    open.push(Node {
                        f: ng + h,
                        h,
                        k: nk,
                    });
                }
            }
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Reference: Dijkstra with the same moves and costs.
    fn dijkstra(nx: usize, ny: usize, pass: &[bool], s: Cell, t: Cell) -> Option<f64> {
        let mut d = vec![f64::INFINITY; nx * ny];
        let mut done = vec![false; nx * ny];
        d[s.1 * nx + s.0] = 0.0;
        loop {
            let mut best = None;
            for k in 0..nx * ny {
                if !done[k] && d[k].is_finite() && best.is_none_or(|b: usize| d[k] < d[b]) {
                    best = Some(k);
                }
            }
            let k = best?;
            if k == t.1 * nx + t.0 {
                return Some(d[k]);
            }
            done[k] = true;
            let (ci, cj) = ((k % nx) as isize, (k / nx) as isize);
            let ok = |i: isize, j: isize| {
                i >= 0
                    && j >= 0
                    && (i as usize) < nx
                    && (j as usize) < ny
                    && pass[j as usize * nx + i as usize]
            };
            for di in -1..=1isize {
                for dj in -1..=1isize {
                    if (di, dj) == (0, 0) || !ok(ci + di, cj + dj) {
                        continue;
                    }
                    if di != 0 && dj != 0 && (!ok(ci + di, cj) || !ok(ci, cj + dj)) {
                        continue;
                    }
                    let c = if di != 0 && dj != 0 { DIAG } else { 1.0 };
                    let nk = (cj + dj) as usize * nx + (ci + di) as usize;
                    d[nk] = d[nk].min(d[k] + c);
                }
            }
        }
    }

    proptest! {
        #[test]
        fn astar_cost_equals_dijkstra(nx in 2usize..12, ny in 2usize..12, seed in any::<u64>()) {
            let mut s = seed;
            let mut pass: Vec<bool> = (0..nx * ny).map(|_| {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                (s >> 33) % 4 != 0
            }).collect();
            pass[0] = true;
            pass[nx * ny - 1] = true;
            let goal = (nx - 1, ny - 1);
            let mut a = AStar::new(nx, ny, &pass);
            let got = a.find((0, 0), goal);
            let want = dijkstra(nx, ny, &pass, (0, 0), goal);
            match (got, want) {
                (Some((path, c)), Some(w)) => {
                    prop_assert!((c - w).abs() < 1e-9, "astar {c} dijkstra {w}");
                    prop_assert_eq!(path[0], (0, 0));
                    prop_assert_eq!(*path.last().unwrap(), goal);
                    for p in &path { prop_assert!(pass[p.1 * nx + p.0]); }
                }
                (None, None) => {}
                (g, w) => prop_assert!(false, "astar {:?} vs dijkstra {:?}", g.map(|x| x.1), w),
            }
        }
    }

    #[test]
    fn no_corner_cutting() {
        // . #
        // # .   the diagonal between the two free cells is not allowed.
        let pass = vec![true, false, false, true];
        let mut a = AStar::new(2, 2, &pass);
        assert!(a.find((0, 0), (1, 1)).is_none());
    }
}
