//! Where to put the robot down for `roomba calibrate`: in front of a tag, at the spot
//! of the world with the most free floor round it.

use crate::geometry::{wrap_angle, Pose2};
use crate::world::World;
use nalgebra::Vector2;
use std::f64::consts::PI;

/// How far off its tag's normal [`calibration_pose_oblique`] puts the robot, rad
/// (25 deg).
pub const CALIBRATION_VIEW_ANGLE: f64 = 0.436;
/// How far in front of its tag [`calibration_pose`] puts the robot, m: the middle of
/// the 0.4-1.0 m the ladder wants.
pub const CALIBRATION_DISTANCE: f64 = 0.7;
/// Free floor [`calibration_pose`] needs round the robot's centre, m: its radius and
/// a ladder step.
pub const CALIBRATION_CLEARANCE: f64 = 0.4;

/// Facing a tag of `world` from [`CALIBRATION_DISTANCE`] along its normal, at the spot
/// with the most room around it (the ladder drives about 0.3 m each way and turns):
/// the tag's id and the pose. `None` when no tag has [`CALIBRATION_CLEARANCE`] of free
/// floor there.
pub fn calibration_pose(world: &World) -> Option<(u32, Pose2)> {
    calibration_pose_at(world, &[0.0])
}

/// The spot to calibrate from again when the one of [`calibration_pose`] was refused:
/// [`CALIBRATION_VIEW_ANGLE`] off a tag's normal, to either side, the same distance
/// out. Seen head-on, a tag's orientation is ill-determined (IPPE's two solutions
/// mirror each other about the line of sight) and a camera whose focal lengths differ
/// makes a frontal square look turned, so the robot's position from it swings round
/// the tag as the robot strafes; seen from the side it does not. `None` when no such
/// spot has [`CALIBRATION_CLEARANCE`] of free floor.
pub fn calibration_pose_oblique(world: &World) -> Option<(u32, Pose2)> {
    calibration_pose_at(world, &[-CALIBRATION_VIEW_ANGLE, CALIBRATION_VIEW_ANGLE])
}

/// The spot with the most room among those `angles` off each tag's normal.
fn calibration_pose_at(world: &World, angles: &[f64]) -> Option<(u32, Pose2)> {
    world
        .tags
        .iter()
        .flat_map(|t| {
            angles.iter().map(move |off| {
                let dir = t.pose.yaw + off;
                let (s, c) = dir.sin_cos();
                let p =
                    Vector2::new(t.pose.x, t.pose.y) + CALIBRATION_DISTANCE * Vector2::new(c, s);
                (t, p, wrap_angle(dir + PI))
            })
        })
        .filter_map(|(t, p, facing)| {
            let room = world.clearance(p);
            (room >= CALIBRATION_CLEARANCE).then_some((room, t.id, Pose2::new(p.x, p.y, facing)))
        })
        .max_by(|a, b| a.0.total_cmp(&b.0).then(b.1.cmp(&a.1)))
        .map(|(_, id, pose)| (id, pose))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::RawWorld;
    use serde::Deserialize;

    fn world(text: &str) -> World {
        #[derive(Deserialize)]
        struct File {
            world: RawWorld,
        }
        let f: File = toml::from_str(text).unwrap();
        f.world.validate().unwrap()
    }

    #[test]
    fn the_calibration_pose_faces_the_tag_with_the_most_room() {
        // Tag 0 faces a wall 0.9 m away; tag 1 has the room's middle in front of it.
        let w = world(
            "[world]\nwidth = 3.0\nheight = 1.6\n\
             [[world.tags]]\nid = 0\npose = [0.5, 0.0, 1.5708]\n\
             [[world.tags]]\nid = 1\npose = [0.0, 0.8, 0.0]\n",
        );
        let (id, p) = calibration_pose(&w).unwrap();
        assert_eq!(id, 1);
        assert!((p.x - CALIBRATION_DISTANCE).abs() < 1e-9 && (p.y - 0.8).abs() < 1e-9);
        assert!(wrap_angle(p.yaw - PI).abs() < 1e-9, "{p:?}");
        // An obstacle in front of every tag: nowhere to calibrate.
        let w = world(
            "[world]\nwidth = 3.0\nheight = 1.6\n\
             [[world.obstacles]]\ncenter = [0.8, 0.8]\nsize = [0.4, 1.6]\n\
             [[world.tags]]\nid = 1\npose = [0.0, 0.8, 0.0]\n",
        );
        assert_eq!(calibration_pose(&w), None);
    }

    #[test]
    fn the_oblique_calibration_pose_is_25_degrees_off_the_normal_or_none() {
        let w = world(
            "[world]\nwidth = 3.0\nheight = 2.0\n\
             [[world.tags]]\nid = 1\npose = [0.0, 1.0, 0.0]\n",
        );
        let (id, p) = calibration_pose_oblique(&w).unwrap();
        assert_eq!(id, 1);
        let tag = Vector2::new(0.0, 1.0);
        let off = p.translation() - tag;
        assert!((off.norm() - CALIBRATION_DISTANCE).abs() < 1e-9, "{p:?}");
        assert!(
            (off.y.atan2(off.x).abs() - CALIBRATION_VIEW_ANGLE).abs() < 1e-9,
            "{p:?}"
        );
        let to_tag = tag - p.translation();
        assert!(wrap_angle(p.yaw - to_tag.y.atan2(to_tag.x)).abs() < 1e-9);
        // A 1.2 m corridor: 25 degrees off, 0.7 m out, is 0.3 m from a side wall.
        let narrow = world(
            "[world]\nwidth = 3.0\nheight = 1.2\n\
             [[world.tags]]\nid = 0\npose = [0.0, 0.6, 0.0]\n",
        );
        assert!(calibration_pose_oblique(&narrow).is_none());
        assert!(calibration_pose(&narrow).is_some());
    }
}
