//! Where to look: which of the map's tags the camera would see whole from a floor pose,
//! and the heading a robot turning in place should take to bring the best of them into
//! view (predicted from the surveyed tags, for a robot too unsure to drive on).

use super::camera::CameraModel;
use super::tag::{tag_corners, tag_frame_from_floor};
use crate::geometry::{wrap_angle, Pose2, Rect};
use crate::world::{TagPlacement, World};
use nalgebra::{Point3, Vector2};

/// A predicted view keeps its tag this many pixels inside the image: the detector
/// needs the whole quad and its white border, and the prediction has the robot's own
/// error in it.
const EDGE_MARGIN_PX: f64 = 24.0;

/// Views predicted beyond this share of `[vision] max_distance` are not chosen: far
/// tags give a poor fix, and an unsure robot's prediction of them is poor too.
const RANGE_SHARE: f64 = 0.8;

/// Views steeper than this are not chosen (rad, 60 deg): a tag seen that obliquely
/// gives a poor orientation and is often not decoded.
const STEEPEST_VIEW: f64 = 1.047;

/// The last centimetres of a sight line end on the tag's own obstacle face: they do not
/// count as an occlusion, m.
const SIGHT_END: f64 = 0.03;

/// A heading to turn to and the tag it should bring into view.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LookTarget {
    /// The robot's heading to turn to, rad.
    pub yaw: f64,
    /// The tag's id.
    pub tag: u32,
    /// Camera-to-tag distance, m.
    pub range: f64,
    /// Angle between the tag's normal and the line of sight, rad.
    pub view_angle: f64,
}

/// Predicts views of the map's tags through the calibrated camera.
#[derive(Debug, Clone)]
pub struct ViewPredictor {
    /// The camera (intrinsics and mount).
    camera: CameraModel,
    /// Room, obstacles (occluders) and surveyed tags.
    world: World,
    /// Farthest view chosen, m.
    max_range: f64,
    /// Steepest view chosen, rad.
    max_view_angle: f64,
}

impl ViewPredictor {
    /// A predictor for `camera` in `world`, choosing views within `max_distance` and
    /// `max_view_angle` (`[vision]`'s limits) and the tighter ones above.
    pub fn new(
        camera: &CameraModel,
        world: &World,
        max_distance: f64,
        max_view_angle: f64,
    ) -> Self {
        Self {
            camera: camera.clone(),
            world: world.clone(),
            max_range: RANGE_SHARE * max_distance,
            max_view_angle: max_view_angle.min(STEEPEST_VIEW),
        }
    }

    /// Whether the camera of a robot at `robot` sees `tag` whole, unoccluded, within the
    /// range and view-angle limits: `(range, view angle)` when it does.
    pub fn sees(&self, robot: &Pose2, tag: &TagPlacement) -> Option<(f64, f64)> {
        let map_from_cam = self.camera.camera_in_map(robot);
        let cam_from_map = map_from_cam.inverse();
        let eye = map_from_cam.translation.vector;
        let map_from_tag = tag_frame_from_floor(&tag.pose, tag.height);
        let centre = map_from_tag.translation.vector;
        let to_eye = eye - centre;
        let range = to_eye.norm();
        let normal = nalgebra::Vector3::new(tag.pose.yaw.cos(), tag.pose.yaw.sin(), 0.0);
        let cos = normal.dot(&to_eye) / range.max(f64::MIN_POSITIVE);
        if cos.is_nan() || cos <= 0.0 || range > self.max_range {
            return None;
        }
        let view_angle = cos.clamp(-1.0, 1.0).acos();
        if view_angle > self.max_view_angle {
            return None;
        }
        let (w, h) = (f64::from(self.camera.width), f64::from(self.camera.height));
        let eye2 = Vector2::new(eye.x, eye.y);
        for c in tag_corners(tag.size) {
            let m = map_from_tag * Point3::from(c);
            let px = self.camera.project(&(cam_from_map * m).coords)?;
            let inside = px.x >= EDGE_MARGIN_PX
                && px.y >= EDGE_MARGIN_PX
                && px.x <= w - EDGE_MARGIN_PX
                && px.y <= h - EDGE_MARGIN_PX;
            if !inside || self.occluded(eye2, Vector2::new(m.x, m.y)) {
                return None;
            }
        }
        Some((range, view_angle))
    }

    /// The heading, nearest in turn and cost, that brings a tag into view from `robot`'s
    /// position: for each tag, the heading that centres it (the camera's offset from the
    /// turn axis taken into account), kept when the tag is then seen whole. Cost: the
    /// turn (a half turn counts as much as the longest range) plus the range and the
    /// view angle, each as a share of its limit. Only turns of at most `max_turn` rad.
    /// `None` when no tag can be seen from here at such a heading.
    pub fn best_look(&self, robot: &Pose2, max_turn: f64) -> Option<LookTarget> {
        let mount = self.camera.base_from_camera();
        let axis = mount.rotation * nalgebra::Vector3::z();
        let axis_yaw = axis.y.atan2(axis.x);
        let offset = Vector2::new(mount.translation.vector.x, mount.translation.vector.y);
        let mut best: Option<(f64, LookTarget)> = None;
        for tag in &self.world.tags {
            let to_tag = tag.pose.translation() - robot.translation();
            if to_tag.norm().is_nan() || to_tag.norm() <= 0.0 {
                continue;
            }
            // Centre the tag: the optical axis through it, from where the camera is
            // once turned (two passes converge for any offset smaller than the range).
            let mut yaw = to_tag.y.atan2(to_tag.x) - axis_yaw;
            for _ in 0..2 {
                let cam = robot.translation() + rotate(offset, yaw);
                let d = tag.pose.translation() - cam;
                yaw = d.y.atan2(d.x) - axis_yaw;
            }
            let yaw = wrap_angle(yaw);
            let pose = Pose2::new(robot.x, robot.y, yaw);
            let Some((range, view_angle)) = self.sees(&pose, tag) else {
                continue;
            };
            let turn = wrap_angle(yaw - robot.yaw).abs();
            if turn > max_turn {
                continue;
            }
            let cost = turn / std::f64::consts::PI
                + range / self.max_range
                + view_angle / self.max_view_angle;
            if best.is_none_or(|(c, _)| cost < c) {
                best = Some((
                    cost,
                    LookTarget {
                        yaw,
                        tag: tag.id,
                        range,
                        view_angle,
                    },
                ));
            }
        }
        best.map(|(_, t)| t)
    }

    /// True when an obstacle stands on the floor line from `eye` to `to` (obstacles are
    /// taken as taller than any tag).
    fn occluded(&self, eye: Vector2<f64>, to: Vector2<f64>) -> bool {
        let d = to - eye;
        let len = d.norm();
        if len <= SIGHT_END {
            return false;
        }
        let end = 1.0 - SIGHT_END / len;
        self.world
            .obstacles
            .iter()
            .any(|o| segment_enters(o, eye, d, end))
    }
}

fn rotate(v: Vector2<f64>, yaw: f64) -> Vector2<f64> {
    let (s, c) = yaw.sin_cos();
    Vector2::new(c * v.x - s * v.y, s * v.x + c * v.y)
}

/// True when the segment `a + t d`, `t` in `[0, end]`, meets the rectangle `o` (slab
/// clipping in its frame).
fn segment_enters(o: &Rect, a: Vector2<f64>, d: Vector2<f64>, end: f64) -> bool {
    let p = o.pose();
    let la = p.inverse_transform_point(a);
    let ld = rotate(d, -p.yaw);
    let h = o.half();
    let (mut t0, mut t1) = (0.0f64, end);
    for (orig, dir, half) in [(la.x, ld.x, h.x), (la.y, ld.y, h.y)] {
        if dir.abs() < 1e-12 {
            if orig.abs() > half {
                return false;
            }
            continue;
        }
        let (mut ta, mut tb) = ((-half - orig) / dir, (half - orig) / dir);
        if ta > tb {
            std::mem::swap(&mut ta, &mut tb);
        }
        t0 = t0.max(ta);
        t1 = t1.min(tb);
        if t0 > t1 {
            return false;
        }
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vision::camera::{Mount, RawCamera};

    fn camera() -> CameraModel {
        CameraModel::new(&RawCamera {
            measured: true,
            width: 640,
            height: 480,
            fx: 500.0,
            fy: 500.0,
            cx: 320.0,
            cy: 240.0,
            distortion: vec![0.0; 5],
            rms: None,
            mount: Mount {
                x: 0.09,
                y: 0.0,
                z: 0.12,
                roll: 0.0,
                pitch: 0.0,
                yaw: 0.0,
            },
        })
        .unwrap()
    }

    fn tag(id: u32, x: f64, y: f64, yaw: f64) -> TagPlacement {
        TagPlacement {
            id,
            pose: Pose2::new(x, y, yaw),
            size: 0.162,
            height: 0.12,
        }
    }

    /// A 3 x 3 m room with one tag in the middle of the right wall (facing -x) and
    /// one on the top wall (facing -y).
    fn room(obstacles: Vec<Rect>) -> World {
        World {
            width: 3.0,
            height: 3.0,
            obstacles,
            tags: vec![
                tag(1, 3.0, 1.5, std::f64::consts::PI),
                tag(2, 1.5, 3.0, -std::f64::consts::FRAC_PI_2),
            ],
        }
    }

    #[test]
    fn a_tag_is_seen_whole_in_front_and_not_behind_beside_too_far_or_too_near() {
        let v = ViewPredictor::new(&camera(), &room(vec![]), 4.0, 1.309);
        let right = &room(vec![]).tags[0];
        // 1.5 m in front, head-on.
        let (range, angle) = v.sees(&Pose2::new(1.5, 1.5, 0.0), right).unwrap();
        assert!(
            (range - 1.41).abs() < 0.01 && angle < 1e-9,
            "{range} {angle}"
        );
        // Facing away, or turned so far that it is out of the image.
        assert!(v
            .sees(&Pose2::new(1.5, 1.5, std::f64::consts::PI), right)
            .is_none());
        assert!(v.sees(&Pose2::new(1.5, 1.5, 0.6), right).is_none());
        // So near that it does not fit; behind the tag's wall plane.
        assert!(v.sees(&Pose2::new(2.85, 1.5, 0.0), right).is_none());
        // Beyond 80 % of max_distance.
        let short = ViewPredictor::new(&camera(), &room(vec![]), 1.5, 1.309);
        assert!(short.sees(&Pose2::new(1.5, 1.5, 0.0), right).is_none());
        // Seen at 65 deg off its normal: too steep.
        assert!(v.sees(&Pose2::new(2.3, 0.0 + 0.01, 1.14), right).is_none());
    }

    #[test]
    fn an_obstacle_on_the_line_of_sight_hides_the_tag() {
        let block = Rect::new(Vector2::new(2.2, 1.5), Vector2::new(0.2, 0.4), 0.3);
        let v = ViewPredictor::new(&camera(), &room(vec![block]), 4.0, 1.309);
        assert!(v
            .sees(&Pose2::new(1.5, 1.5, 0.0), &room(vec![]).tags[0])
            .is_none());
        // A tag on the obstacle's own face is not hidden by it.
        let mut w = room(vec![block]);
        let face = block.pose().transform_point(Vector2::new(-0.1, 0.0));
        w.tags = vec![tag(7, face.x, face.y, 0.3 + std::f64::consts::PI)];
        let v = ViewPredictor::new(&camera(), &w, 4.0, 1.309);
        assert!(v.sees(&Pose2::new(1.2, 1.4, 0.3), &w.tags[0]).is_some());
    }

    #[test]
    fn the_best_look_centres_the_nearest_cheapest_tag_and_none_when_none_is_seen() {
        let v = ViewPredictor::new(&camera(), &room(vec![]), 4.0, 1.309);
        // From (2.0, 1.0) facing down: the right wall's tag (1.1 m) is the cheaper
        // turn and the nearer tag; the heading centres it in the image.
        let robot = Pose2::new(2.0, 1.0, -std::f64::consts::FRAC_PI_2);
        let t = v.best_look(&robot, std::f64::consts::PI).unwrap();
        assert_eq!(t.tag, 1);
        let seen = Pose2::new(robot.x, robot.y, t.yaw);
        let cam = camera().camera_in_map(&seen);
        let c = cam.inverse() * Point3::new(3.0, 1.5, 0.12);
        assert!((c.x / c.z).abs() < 1e-6, "tag centred: {}", c.x / c.z);
        assert!(v.sees(&seen, &room(vec![]).tags[0]).is_some());
        // Facing the top wall's tag already: no turn is cheaper.
        let t = v
            .best_look(
                &Pose2::new(1.5, 1.2, std::f64::consts::FRAC_PI_2),
                std::f64::consts::PI,
            )
            .unwrap();
        assert_eq!(t.tag, 2);
        // Turns limited to 10 deg: from facing down, no tag; from facing the top
        // wall's tag, that one.
        assert!(v.best_look(&robot, 0.17).is_none());
        let up = Pose2::new(1.5, 1.2, std::f64::consts::FRAC_PI_2);
        assert_eq!(v.best_look(&up, 0.17).map(|t| t.tag), Some(2));
        // A room without tags, or every tag hidden: nothing to look at.
        let mut bare = room(vec![]);
        bare.tags.clear();
        let v = ViewPredictor::new(&camera(), &bare, 4.0, 1.309);
        assert!(v.best_look(&robot, std::f64::consts::PI).is_none());
    }
}
