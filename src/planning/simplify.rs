//! Ramer-Douglas-Peucker simplification that never simplifies a segment into the
//! unsafe set: a chord is kept only if it is within tolerance and safe.

use crate::geometry::point_segment_distance;
use nalgebra::Vector2;

/// Simplify the open polyline `pts` to within `tol`, keeping its end points, accepting
/// a chord only if `safe(a, b)`. Consecutive input points are assumed safe to join.
pub fn rdp(
    pts: &[Vector2<f64>],
    tol: f64,
    safe: &mut dyn FnMut(Vector2<f64>, Vector2<f64>) -> bool,
) -> Vec<Vector2<f64>> {
    if pts.len() <= 2 {
        return pts.to_vec();
    }
    let mut keep = vec![false; pts.len()];
    keep[0] = true;
    keep[pts.len() - 1] = true;
    // Explicit stack: A* paths can have thousands of points.
    let mut stack = vec![(0usize, pts.len() - 1)];
    while let Some((a, b)) = stack.pop() {
        if b <= a + 1 {
            continue;
        }
        let mut worst = a + 1;
        let mut worst_d = -1.0;
        for k in a + 1..b {
            let d = point_segment_distance(pts[k], pts[a], pts[b]);
            if d > worst_d {
                worst_d = d;
                worst = k;
            }
        }
        if worst_d > tol || !safe(pts[a], pts[b]) {
            keep[worst] = true;
            stack.push((a, worst));
            stack.push((worst, b));
        }
    }
    pts.iter()
        .zip(keep)
        .filter_map(|(p, k)| k.then_some(*p))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn rdp_stays_within_tolerance(ys in proptest::collection::vec(-1.0..1.0f64, 2..60), tol in 0.0..0.5f64) {
            let pts: Vec<_> = ys.iter().enumerate().map(|(i, &y)| Vector2::new(i as f64 * 0.1, y)).collect();
            let out = rdp(&pts, tol, &mut |_, _| true);
            prop_assert_eq!(out[0], pts[0]);
            prop_assert_eq!(*out.last().unwrap(), *pts.last().unwrap());
            // Every dropped point lies within tol of the simplified polyline.
            for p in &pts {
                let d = out.windows(2).map(|w| point_segment_distance(*p, w[0], w[1])).fold(f64::INFINITY, f64::min);
                prop_assert!(d <= tol + 1e-12, "point {p:?} at {d} > {tol}");
            }
        }
    }

    #[test]
    fn unsafe_chords_are_split() {
        let pts = vec![
            Vector2::new(0.0, 0.0),
            Vector2::new(1.0, 0.001),
            Vector2::new(2.0, 0.0),
        ];
        let out = rdp(&pts, 0.1, &mut |_, _| true);
        assert_eq!(out.len(), 2);
        let out = rdp(&pts, 0.1, &mut |a, b| (b - a).norm() < 1.5);
        assert_eq!(out.len(), 3);
    }
}
