//! Boundary tracing of the safe set (Moore-neighbour tracing): one closed loop of
//! boundary cells per wall outline and per obstacle, for the perimeter pass.

use super::grid::Cell;

/// The 8 neighbour offsets, counter-clockwise starting east.
const DIRS: [(isize, isize); 8] = [
    (1, 0),
    (1, 1),
    (0, 1),
    (-1, 1),
    (-1, 0),
    (-1, -1),
    (0, -1),
    (1, -1),
];

/// Index of west in `DIRS`.
const WEST: usize = 4;

/// Trace every boundary of the set `mask` (nx x ny). Each loop is a list of cells in
/// tracing order; the last cell is adjacent to the first (the loop is closed
/// implicitly). Loops are returned in scan order (bottom row first), deterministic.
pub fn trace_boundaries(nx: usize, ny: usize, mask: &[bool]) -> Vec<Vec<Cell>> {
    let inside = |i: isize, j: isize| {
        i >= 0
            && j >= 0
            && (i as usize) < nx
            && (j as usize) < ny
            && mask[j as usize * nx + i as usize]
    };
    let mut traced = vec![false; nx * ny];
    let mut loops = Vec::new();
    for j in 0..ny {
        for i in 0..nx {
            let k = j * nx + i;
            if !mask[k] || traced[k] || inside(i as isize - 1, j as isize) {
                continue;
            }
            let lp = trace_one(&inside, (i, j), nx * ny * 4 + 8);
            for c in &lp {
                traced[c.1 * nx + c.0] = true;
            }
            loops.push(lp);
        }
    }
    loops
}

/// Moore-neighbour tracing from `start`, whose west neighbour is outside the set,
/// with Jacob's stopping criterion (back at the start about to repeat the first move).
fn trace_one(inside: &dyn Fn(isize, isize) -> bool, start: Cell, max_steps: usize) -> Vec<Cell> {
    let mut out = vec![start];
    let (si, sj) = (start.0 as isize, start.1 as isize);
    let mut cur = (si, sj);
    // Direction (index in DIRS) from the current cell to its backtrack neighbour.
    let mut back = WEST;
    let mut first_move: Option<(isize, isize)> = None;
    for _ in 0..max_steps {
        // Search clockwise from the backtrack direction for the next inside cell.
        let mut next = None;
        for s in 1..=8 {
            let d = (back + 8 - s) % 8;
            let (ni, nj) = (cur.0 + DIRS[d].0, cur.1 + DIRS[d].1);
            if inside(ni, nj) {
                // The cell checked just before (d + 1) is outside: it becomes the new
                // backtrack, seen from the new cell.
                let prev = (d + 1) % 8;
                let (bi, bj) = (cur.0 + DIRS[prev].0, cur.1 + DIRS[prev].1);
                let rel = (bi - ni, bj - nj);
                back = DIRS.iter().position(|&x| x == rel).unwrap_or(WEST);
                next = Some((ni, nj));
                break;
            }
        }
        let Some(n) = next else {
            return out; // an isolated cell
        };
        if cur == (si, sj) {
            match first_move {
                None => first_move = Some(n),
                Some(f) if f == n => {
                    out.pop(); // the start was pushed again on arrival
                    return out;
                }
                Some(_) => {}
            }
        }
        cur = n;
        out.push((n.0 as usize, n.1 as usize));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mask_from(rows: &[&str]) -> (usize, usize, Vec<bool>) {
        // rows[0] is the top row; the grid's j = 0 is the bottom.
        let ny = rows.len();
        let nx = rows[0].len();
        let mut m = vec![false; nx * ny];
        for (r, row) in rows.iter().enumerate() {
            for (i, ch) in row.chars().enumerate() {
                m[(ny - 1 - r) * nx + i] = ch == '#';
            }
        }
        (nx, ny, m)
    }

    #[test]
    fn square_ring_traced_once_with_hole() {
        let (nx, ny, m) = mask_from(&[
            ".......", //
            ".#####.", //
            ".#...#.", //
            ".#...#.", //
            ".#####.", //
            ".......",
        ]);
        let loops = trace_boundaries(nx, ny, &m);
        assert!(!loops.is_empty());
        let total: usize = loops.iter().map(|l| l.len()).sum();
        // All 14 ring cells appear in the traced loops.
        let mut seen = vec![false; nx * ny];
        for l in &loops {
            for c in l {
                seen[c.1 * nx + c.0] = true;
            }
        }
        assert_eq!(seen.iter().filter(|&&s| s).count(), 14);
        assert!(total >= 14);
        // Consecutive cells are 8-neighbours.
        for l in &loops {
            for w in l.windows(2) {
                assert!(w[0].0.abs_diff(w[1].0) <= 1 && w[0].1.abs_diff(w[1].1) <= 1);
            }
        }
    }

    #[test]
    fn solid_block_outline() {
        let (nx, ny, m) = mask_from(&["....", ".##.", ".##.", "...."]);
        let loops = trace_boundaries(nx, ny, &m);
        assert_eq!(loops.len(), 1);
        assert_eq!(loops[0].len(), 4);
    }

    #[test]
    fn single_cell() {
        let (nx, ny, m) = mask_from(&["...", ".#.", "..."]);
        let loops = trace_boundaries(nx, ny, &m);
        assert_eq!(loops, vec![vec![(1, 1)]]);
    }
}
