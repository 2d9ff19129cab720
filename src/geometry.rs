//! Geometry shared by every stage: SE(2) poses, angle wrapping, rotated rectangles and
//! point/segment distances, in the `map` frame (REP-103: x forward, y left, yaw CCW).

use nalgebra::{Matrix3, Vector2, Vector3};
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// Wrap an angle into (-pi, pi]. Non-finite input is returned unchanged so callers
/// can reject it (wrapping would hide a NaN behind a plausible number).
pub fn wrap_angle(a: f64) -> f64 {
    if !a.is_finite() {
        return a;
    }
    let mut r = a.rem_euclid(2.0 * PI);
    if r > PI {
        r -= 2.0 * PI;
    }
    r
}

/// A planar pose: position (m) and heading (rad) of a frame in its parent.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Pose2 {
    /// x in the parent frame, m.
    pub x: f64,
    /// y in the parent frame, m.
    pub y: f64,
    /// Heading, rad, counter-clockwise from the parent's x axis, wrapped.
    pub yaw: f64,
}

impl Pose2 {
    /// A pose; the yaw is wrapped.
    pub fn new(x: f64, y: f64, yaw: f64) -> Self {
        Self {
            x,
            y,
            yaw: wrap_angle(yaw),
        }
    }

    /// The identity pose.
    pub fn identity() -> Self {
        Self::default()
    }

    /// From `[x, y, yaw]`.
    pub fn from_vector(v: &Vector3<f64>) -> Self {
        Self::new(v[0], v[1], v[2])
    }

    /// As `[x, y, yaw]`.
    pub fn to_vector(&self) -> Vector3<f64> {
        Vector3::new(self.x, self.y, self.yaw)
    }

    /// The position.
    pub fn translation(&self) -> Vector2<f64> {
        Vector2::new(self.x, self.y)
    }

    /// `self ⊕ other`: `other` expressed in `self`'s frame, taken to the parent.
    pub fn compose(&self, other: &Pose2) -> Pose2 {
        let (s, c) = self.yaw.sin_cos();
        Pose2::new(
            self.x + c * other.x - s * other.y,
            self.y + s * other.x + c * other.y,
            self.yaw + other.yaw,
        )
    }

    /// The inverse transform.
    pub fn inverse(&self) -> Pose2 {
        let (s, c) = self.yaw.sin_cos();
        Pose2::new(-c * self.x - s * self.y, s * self.x - c * self.y, -self.yaw)
    }

    /// `self⁻¹ ⊕ other`: `other` expressed in `self`'s frame.
    pub fn between(&self, other: &Pose2) -> Pose2 {
        self.inverse().compose(other)
    }

    /// A point given in this pose's frame, expressed in the parent frame.
    pub fn transform_point(&self, p: Vector2<f64>) -> Vector2<f64> {
        let (s, c) = self.yaw.sin_cos();
        Vector2::new(self.x + c * p.x - s * p.y, self.y + s * p.x + c * p.y)
    }

    /// A point given in the parent frame, expressed in this pose's frame.
    pub fn inverse_transform_point(&self, p: Vector2<f64>) -> Vector2<f64> {
        let (s, c) = self.yaw.sin_cos();
        let d = p - self.translation();
        Vector2::new(c * d.x + s * d.y, -s * d.x + c * d.y)
    }

    /// The homogeneous 3x3 matrix of this transform.
    pub fn to_matrix(&self) -> Matrix3<f64> {
        let (s, c) = self.yaw.sin_cos();
        Matrix3::new(c, -s, self.x, s, c, self.y, 0.0, 0.0, 1.0)
    }

    /// True when every component is finite.
    pub fn is_finite(&self) -> bool {
        self.x.is_finite() && self.y.is_finite() && self.yaw.is_finite()
    }

    /// Euclidean distance between the positions.
    pub fn distance(&self, other: &Pose2) -> f64 {
        (self.translation() - other.translation()).norm()
    }
}

/// A rectangle of size `size` centred on `center`, rotated by `yaw`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rect {
    /// Centre, m.
    pub center: Vector2<f64>,
    /// Full extent along its own x and y axes, m.
    pub size: Vector2<f64>,
    /// Rotation, rad.
    pub yaw: f64,
}

impl Rect {
    /// A rotated rectangle.
    pub fn new(center: Vector2<f64>, size: Vector2<f64>, yaw: f64) -> Self {
        Self { center, size, yaw }
    }

    /// The rectangle's own frame in the parent.
    pub fn pose(&self) -> Pose2 {
        Pose2::new(self.center.x, self.center.y, self.yaw)
    }

    /// Half extents.
    pub fn half(&self) -> Vector2<f64> {
        self.size * 0.5
    }

    /// Corners counter-clockwise, starting at (-hx, -hy) in the rectangle's frame.
    pub fn corners(&self) -> [Vector2<f64>; 4] {
        let h = self.half();
        let p = self.pose();
        [
            p.transform_point(Vector2::new(-h.x, -h.y)),
            p.transform_point(Vector2::new(h.x, -h.y)),
            p.transform_point(Vector2::new(h.x, h.y)),
            p.transform_point(Vector2::new(-h.x, h.y)),
        ]
    }

    /// True when `p` lies inside or on the boundary.
    pub fn contains(&self, p: Vector2<f64>) -> bool {
        let q = self.pose().inverse_transform_point(p);
        let h = self.half();
        q.x.abs() <= h.x && q.y.abs() <= h.y
    }

    /// Distance from `p` to the rectangle (0 inside).
    pub fn distance(&self, p: Vector2<f64>) -> f64 {
        let q = self.pose().inverse_transform_point(p);
        let h = self.half();
        let dx = (q.x.abs() - h.x).max(0.0);
        let dy = (q.y.abs() - h.y).max(0.0);
        (dx * dx + dy * dy).sqrt()
    }

    /// Axis-aligned bounding box: (min, max).
    pub fn aabb(&self) -> (Vector2<f64>, Vector2<f64>) {
        let c = self.corners();
        let mut lo = c[0];
        let mut hi = c[0];
        for p in &c[1..] {
            lo = lo.inf(p);
            hi = hi.sup(p);
        }
        (lo, hi)
    }

    /// True when the two rectangles overlap (separating axis theorem).
    pub fn intersects(&self, other: &Rect) -> bool {
        let a = self.corners();
        let b = other.corners();
        let axes = [a[1] - a[0], a[3] - a[0], b[1] - b[0], b[3] - b[0]];
        for axis in axes {
            let n = axis.norm();
            if n == 0.0 {
                continue;
            }
            let axis = axis / n;
            let (amin, amax) = project(&a, axis);
            let (bmin, bmax) = project(&b, axis);
            if amax < bmin || bmax < amin {
                return false;
            }
        }
        true
    }
}

fn project(pts: &[Vector2<f64>; 4], axis: Vector2<f64>) -> (f64, f64) {
    let mut lo = f64::INFINITY;
    let mut hi = f64::NEG_INFINITY;
    for p in pts {
        let d = p.dot(&axis);
        lo = lo.min(d);
        hi = hi.max(d);
    }
    (lo, hi)
}

/// Distance from point `p` to segment `a`-`b`.
pub fn point_segment_distance(p: Vector2<f64>, a: Vector2<f64>, b: Vector2<f64>) -> f64 {
    let ab = b - a;
    let len2 = ab.norm_squared();
    if len2 == 0.0 {
        return (p - a).norm();
    }
    let t = ((p - a).dot(&ab) / len2).clamp(0.0, 1.0);
    (p - (a + ab * t)).norm()
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn wrap_angle_range() {
        assert!((wrap_angle(3.0 * PI) - PI).abs() < 1e-12);
        assert!((wrap_angle(-PI) - PI).abs() < 1e-12);
        assert!(wrap_angle(0.1) == 0.1);
        assert!(wrap_angle(f64::NAN).is_nan());
    }

    #[test]
    fn rect_contains_and_distance() {
        let r = Rect::new(Vector2::new(1.0, 1.0), Vector2::new(0.4, 0.2), PI / 2.0);
        assert!(r.contains(Vector2::new(1.0, 1.19)));
        assert!(!r.contains(Vector2::new(1.19, 1.0)));
        assert!((r.distance(Vector2::new(1.3, 1.0)) - 0.2).abs() < 1e-12);
        assert_eq!(r.distance(Vector2::new(1.0, 1.0)), 0.0);
    }

    #[test]
    fn rect_intersection() {
        let a = Rect::new(Vector2::new(0.0, 0.0), Vector2::new(1.0, 1.0), 0.0);
        let b = Rect::new(Vector2::new(1.2, 0.0), Vector2::new(1.0, 1.0), PI / 4.0);
        let c = Rect::new(Vector2::new(2.0, 0.0), Vector2::new(1.0, 1.0), 0.0);
        assert!(a.intersects(&b));
        assert!(!a.intersects(&c));
    }

    #[test]
    fn segment_distance() {
        let d = point_segment_distance(
            Vector2::new(0.5, 1.0),
            Vector2::new(0.0, 0.0),
            Vector2::new(1.0, 0.0),
        );
        assert!((d - 1.0).abs() < 1e-12);
    }

    proptest! {
        #[test]
        fn compose_inverse_is_identity(x in -10.0..10.0f64, y in -10.0..10.0f64, t in -7.0..7.0f64,
                                       px in -5.0..5.0f64, py in -5.0..5.0f64) {
            let p = Pose2::new(x, y, t);
            let id = p.compose(&p.inverse());
            prop_assert!(id.x.abs() < 1e-9 && id.y.abs() < 1e-9 && id.yaw.abs() < 1e-9);
            let q = Vector2::new(px, py);
            let back = p.inverse_transform_point(p.transform_point(q));
            prop_assert!((back - q).norm() < 1e-9);
        }

        #[test]
        fn wrapped_angles_are_in_range(a in -1e6..1e6f64) {
            let w = wrap_angle(a);
            prop_assert!(w > -PI - 1e-12 && w <= PI + 1e-12);
            prop_assert!((w.sin() - a.sin()).abs() < 1e-6 && (w.cos() - a.cos()).abs() < 1e-6);
        }
    }
}
