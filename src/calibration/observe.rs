//! The robot's pose at rest from tag detections: each tag's view of it per frame, and one tag held across frames and steps so that a step's start and end are measured against the same tag.

use crate::estimation::robot_from_tag_jacobians;
use crate::geometry::{wrap_angle, Pose2};
use crate::msg::TagDetections;
use crate::world::World;
use nalgebra::Vector2;

/// Frames taken per observation at rest; the median pose of the chosen tag is used,
/// so a missed, false or misread detection does not end or skew the calibration.
pub const OBSERVATIONS: usize = 5;

/// Frames looked at beyond [`OBSERVATIONS`] when those saw no tag: frames are lost in
/// bursts, and a burst is not a robot out of view.
pub const MORE_OBSERVATIONS: usize = 15;

/// Frames a tag must be seen in for its pose to be used: a median of three rejects one
/// outlier, and a false detection is rarely seen twice in the same place.
pub const MIN_SIGHTINGS: usize = 3;

/// A held tag is kept while it places the robot within this factor of the best tag's
/// sigma: passing to another costs the two tags' survey errors in one step.
pub const HOLD_SIGMA_RATIO: f64 = 2.0;

/// One tag's view of the robot's pose in one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sighting {
    /// The tag.
    pub id: u32,
    /// The robot's pose: in the map frame if the tag is surveyed, else in the tag's own
    /// frame.
    pub pose: Pose2,
    /// Standard deviation of that position, m, from the measurement's covariance: a
    /// far tag's orientation error swings the robot round it by range × angle.
    pub sigma: f64,
}

/// Every tag's view of the robot in one frame's detections. With `world` (the tags are
/// surveyed), the tags it places, each as `tag ⊕ rel⁻¹` in the map frame; without,
/// every tag in its own frame.
pub fn sightings(world: Option<&World>, dets: &TagDetections) -> Vec<Sighting> {
    dets.tags
        .iter()
        .filter(|m| m.rel.is_finite())
        .filter_map(|m| {
            let tag = match world {
                Some(w) => w.tag(m.id)?.pose,
                None => Pose2::identity(),
            };
            let (pose, _, g) = robot_from_tag_jacobians(&tag, &m.rel);
            let cov = g * m.cov * g.transpose();
            let sigma = (cov[(0, 0)] + cov[(1, 1)]).sqrt();
            sigma.is_finite().then_some(Sighting {
                id: m.id,
                pose,
                sigma,
            })
        })
        .collect()
}

/// The tag the calibration measures against: the one that places the robot most
/// precisely. Surveyed tags are in one frame, so it may pass to another tag, but it
/// stays with its tag while that one is seen and places the robot within
/// [`HOLD_SIGMA_RATIO`] of the best: each tag's survey error (a few cm, a few degrees)
/// then cancels between a step's start and end. Unsurveyed tags each have their own
/// frame, so the first tag chosen is kept.
#[derive(Debug, Clone, PartialEq)]
pub struct TagLock {
    tag: Option<u32>,
    may_switch: bool,
}

impl TagLock {
    /// A lock on no tag yet; `surveyed`: the sightings are in the map frame.
    pub fn new(surveyed: bool) -> Self {
        Self {
            tag: None,
            may_switch: surveyed,
        }
    }

    /// The tag held, once one was seen.
    pub fn tag(&self) -> Option<u32> {
        self.tag
    }

    /// Where the held tag stands in the frame of the poses: placed by `world` when the
    /// tags are surveyed, else the origin of its own frame.
    pub fn tag_position(&self, world: Option<&World>) -> Option<Vector2<f64>> {
        let id = self.tag?;
        match world {
            Some(w) => w.tag(id).map(|t| t.pose.translation()),
            None => Some(Vector2::zeros()),
        }
    }

    /// The pose of one frame's sightings by the tag held (else, when it may pass on or
    /// holds none, the most precise), without changing the lock.
    pub fn pose_of_frame(&self, seen: &[Sighting]) -> Option<Pose2> {
        if let Some(s) = seen.iter().find(|s| Some(s.id) == self.tag) {
            return Some(s.pose);
        }
        if self.tag.is_some() && !self.may_switch {
            return None;
        }
        seen.iter()
            .min_by(|a, b| a.sigma.total_cmp(&b.sigma))
            .map(|s| s.pose)
    }

    /// Observe [`OBSERVATIONS`] frames with `once` (more, up to
    /// [`MORE_OBSERVATIONS`], until some tag is seen in [`MIN_SIGHTINGS`] of them),
    /// choose the tag, and return the median of its poses; `None` if no tag was seen
    /// that often (a lone sighting may be a false detection).
    pub fn observe<E>(
        &mut self,
        mut once: impl FnMut() -> Result<Vec<Sighting>, E>,
    ) -> Result<Option<Pose2>, E> {
        let mut frames: Vec<Vec<Sighting>> = Vec::with_capacity(OBSERVATIONS);
        for k in 0..OBSERVATIONS + MORE_OBSERVATIONS {
            if k >= OBSERVATIONS && !Self::usable(&frames).is_empty() {
                break;
            }
            let seen = once()?;
            if !seen.is_empty() {
                frames.push(seen);
            }
        }
        Ok(self.choose(&frames))
    }

    /// (id, frames seen in, median sigma) of each tag seen in at least
    /// [`MIN_SIGHTINGS`] of `frames`.
    fn usable(frames: &[Vec<Sighting>]) -> Vec<(u32, usize, f64)> {
        let mut ids: Vec<u32> = frames.iter().flatten().map(|s| s.id).collect();
        ids.sort_unstable();
        ids.dedup();
        ids.into_iter()
            .filter_map(|id| {
                let sigmas: Vec<f64> = frames
                    .iter()
                    .filter_map(|f| f.iter().find(|s| s.id == id))
                    .map(|s| s.sigma)
                    .collect();
                (sigmas.len() >= MIN_SIGHTINGS).then(|| (id, sigmas.len(), median(sigmas)))
            })
            .collect()
    }

    /// The median pose of the chosen tag over `frames` (each one frame's sightings).
    fn choose(&mut self, frames: &[Vec<Sighting>]) -> Option<Pose2> {
        let usable = Self::usable(frames);
        let best = usable.iter().min_by(|a, b| a.2.total_cmp(&b.2))?;
        let held = self
            .tag
            .map(|t| (t, usable.iter().find(|u| u.0 == t).map(|u| u.2)));
        let id = match held {
            Some((t, Some(sigma))) if sigma <= HOLD_SIGMA_RATIO * best.2 => t,
            Some((t, _)) if !self.may_switch => t,
            _ => best.0,
        };
        let poses: Vec<Pose2> = frames
            .iter()
            .filter_map(|f| f.iter().find(|s| s.id == id))
            .map(|s| s.pose)
            .collect();
        if poses.len() < MIN_SIGHTINGS {
            return None;
        }
        let pose = median_pose(&poses)?;
        self.tag = Some(id);
        Some(pose)
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::INFINITY)
}

/// Component-wise median of poses (yaw unwrapped around the first), `None` if empty.
pub fn median_pose(poses: &[Pose2]) -> Option<Pose2> {
    let first = poses.first()?;
    let yaw0 = first.yaw;
    Some(Pose2::new(
        median(poses.iter().map(|p| p.x).collect()),
        median(poses.iter().map(|p| p.y).collect()),
        yaw0 + median(poses.iter().map(|p| wrap_angle(p.yaw - yaw0)).collect()),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn seen(id: u32, x: f64, sigma: f64) -> Sighting {
        Sighting {
            id,
            pose: Pose2::new(x, 0.0, 0.0),
            sigma,
        }
    }

    fn observe(lock: &mut TagLock, frames: Vec<Vec<Sighting>>) -> Option<Pose2> {
        let mut it = frames.into_iter();
        lock.observe(|| Ok::<_, ()>(it.next().unwrap_or_default()))
            .unwrap()
    }

    #[test]
    fn the_most_precise_tag_is_chosen_and_held_while_within_the_ratio() {
        let mut lock = TagLock::new(true);
        // Tag 1 places the robot to 1 cm, tag 2 (far, its survey 10 cm off) to 5 cm;
        // a false sighting of tag 3, precise but seen once, is not used.
        let frames = vec![
            vec![seen(1, 0.30, 0.01), seen(2, 0.40, 0.05)],
            vec![seen(2, 0.45, 0.05), seen(3, 0.9, 0.005)],
            vec![seen(1, 0.31, 0.01), seen(2, 0.38, 0.05)],
            vec![seen(1, 0.29, 0.01), seen(2, 0.41, 0.05)],
            vec![seen(1, 0.30, 0.01)],
        ];
        let p = observe(&mut lock, frames).unwrap();
        assert!((p.x - 0.30).abs() < 1e-12, "{p:?}");
        assert_eq!(lock.tag(), Some(1));
        // Tag 4 now places it a little better (within twice tag 1's sigma): tag 1 is
        // held, so a step's start and end share the tag.
        let frames = vec![
            vec![seen(1, 0.50, 0.012), seen(4, 0.60, 0.008)],
            vec![seen(1, 0.51, 0.012), seen(4, 0.61, 0.008)],
            vec![seen(1, 0.50, 0.012), seen(4, 0.60, 0.008)],
        ];
        assert!((observe(&mut lock, frames).unwrap().x - 0.50).abs() < 1e-12);
        assert_eq!(lock.tag(), Some(1));
        // Far better (a third of the sigma): it passes to tag 4.
        let frames = vec![
            vec![seen(1, 0.50, 0.03), seen(4, 0.60, 0.008)],
            vec![seen(1, 0.51, 0.03), seen(4, 0.61, 0.008)],
            vec![seen(1, 0.50, 0.03), seen(4, 0.60, 0.008)],
        ];
        assert!((observe(&mut lock, frames).unwrap().x - 0.60).abs() < 1e-12);
        assert_eq!(lock.tag(), Some(4));
    }

    #[test]
    fn a_lost_surveyed_tag_passes_on_but_an_unsurveyed_one_is_kept() {
        let frames = || {
            vec![
                vec![seen(2, 0.60, 0.02), seen(3, 0.7, 0.05)],
                vec![seen(2, 0.61, 0.02), seen(1, 0.50, 0.01)],
                vec![seen(1, 0.50, 0.01), seen(2, 0.60, 0.02)],
                vec![seen(2, 0.60, 0.02), seen(3, 0.7, 0.05)],
                vec![seen(1, 0.52, 0.01), seen(3, 0.7, 0.05)],
            ]
        };
        let mut lock = TagLock::new(true);
        lock.tag = Some(5);
        assert!((observe(&mut lock, frames()).unwrap().x - 0.50).abs() < 1e-12);
        assert_eq!(lock.tag(), Some(1));
        let mut lock = TagLock::new(false);
        lock.tag = Some(2);
        assert!((observe(&mut lock, frames()).unwrap().x - 0.60).abs() < 1e-12);
        assert_eq!(lock.tag(), Some(2));
        lock.tag = Some(5);
        assert_eq!(observe(&mut lock, frames()), None);
        assert_eq!(lock.pose_of_frame(&frames()[0]), None);
        assert_eq!(
            TagLock::new(true).pose_of_frame(&frames()[1]).unwrap().x,
            0.50
        );
    }

    #[test]
    fn frames_lost_in_a_burst_are_waited_out_and_nothing_seen_is_none() {
        let mut lock = TagLock::new(true);
        let mut frames = vec![vec![]; OBSERVATIONS + 4];
        frames.push(vec![seen(5, 0.2, 0.6)]);
        frames.push(vec![seen(5, 0.3, 0.6)]);
        frames.push(vec![seen(5, 0.25, 0.6)]);
        let p = observe(&mut lock, frames).unwrap();
        assert!((p.x - 0.25).abs() < 1e-12);
        assert_eq!(observe(&mut TagLock::new(true), vec![]), None);
    }

    #[test]
    fn median_pose_unwraps_the_yaw() {
        let p = median_pose(&[
            Pose2::new(0.0, 0.0, 3.1),
            Pose2::new(1.0, 2.0, -3.1),
            Pose2::new(2.0, 1.0, 3.12),
        ])
        .unwrap();
        assert_eq!((p.x, p.y), (1.0, 1.0));
        assert!((wrap_angle(p.yaw) - 3.12).abs() < 1e-9, "{p:?}");
    }
}
