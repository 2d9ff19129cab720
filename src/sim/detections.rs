//! The detector's own errors, added to what a simulated frame yields in both camera
//! modes (after the real detector in rendered mode, in the synthesiser in fast mode):
//! missed tags (more often far away and seen obliquely), false detections (a world
//! tag id reported where no tag is) and wrong decodes (a visible tag reported under
//! another world id). Decisions are drawn per frame from the seed and the frame's
//! sequence number, so they do not depend on who applies them or in which order.

use super::camera::{Scene, Synthesizer};
use super::config::DetectionTruth;
use super::noise::{self, NoiseSource};
use super::SimError;
use crate::geometry::Pose2;
use crate::msg::TagMeasurement;
use crate::vision::{tag_corners, tag_frame_from_floor, CameraModel, VisionParams};
use crate::world::World;
use nalgebra::{Point3, Vector2};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A miss is never more likely than this, however far or oblique the tag.
const MAX_MISS: f64 = 0.95;
/// Below this cosine of the view angle the miss probability stops growing (75 deg).
const MIN_VIEW_COS: f64 = 0.26;
/// Range of a false detection's phantom tag, m.
const PHANTOM_RANGE: (f64, f64) = (0.4, 2.5);
/// Bearing of the phantom off the optical axis, rad (inside the ~65 deg field).
const PHANTOM_BEARING: f64 = 0.45;
/// How far the phantom turns away from facing the camera, rad.
const PHANTOM_TURN: f64 = 0.6;
/// Corner noise of a phantom, px (1 sigma).
const PHANTOM_CORNER_NOISE: f64 = 0.5;

/// Missed, false and wrong detections, deterministic per seed and frame.
pub struct DetectionErrors {
    /// The rates.
    truth: DetectionTruth,
    /// Seed of the draws.
    seed: u64,
    /// The world's tags (id, edge, centre height), for false and wrong ids.
    tags: Vec<(u32, f64, f64)>,
    /// The calibrated camera: a phantom's corners are measured as the detector would.
    camera: CameraModel,
    /// Measures a phantom's corners (the vision stage's path).
    measurer: Synthesizer,
}

impl std::fmt::Debug for DetectionErrors {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DetectionErrors")
            .field("truth", &self.truth)
            .finish_non_exhaustive()
    }
}

impl DetectionErrors {
    /// The errors `truth` for the tags of `world`, measured through `camera` (the
    /// calibrated one) with the `[vision]` settings.
    pub fn new(
        truth: DetectionTruth,
        seed: u64,
        world: &World,
        camera: &CameraModel,
        vision: &VisionParams,
    ) -> Result<Self, SimError> {
        let scene = Scene::new(world, 0.5, 0.3);
        Ok(Self {
            truth,
            seed,
            tags: world
                .tags
                .iter()
                .map(|t| (t.id, t.size, t.height))
                .collect(),
            camera: camera.clone(),
            measurer: Synthesizer::new(camera, &scene, 0.0, seed, vision)?,
        })
    }

    /// Whether every rate is zero.
    pub fn is_off(&self) -> bool {
        self.truth.miss_rate == 0.0
            && self.truth.false_rate == 0.0
            && self.truth.wrong_id_rate == 0.0
    }

    /// The miss probability of a measurement (range and view angle from `rel`).
    pub fn miss_probability(&self, rel: &Pose2) -> f64 {
        let t = rel.translation();
        let range = t.norm();
        if range <= 0.0 {
            return self.truth.miss_rate.min(MAX_MISS);
        }
        // The tag's outward normal against the direction from the tag to the robot.
        let cos = -(rel.yaw.cos() * t.x + rel.yaw.sin() * t.y) / range;
        (self.truth.miss_rate * range / cos.max(MIN_VIEW_COS)).min(MAX_MISS)
    }

    /// Apply the errors to frame `seq`'s measurements.
    pub fn apply(&self, seq: u64, tags: &mut Vec<TagMeasurement>) -> Result<(), SimError> {
        if self.is_off() {
            return Ok(());
        }
        let mut rng =
            ChaCha8Rng::seed_from_u64(self.seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ seq);
        rng.set_stream(noise::stream(NoiseSource::Detections));
        if self.truth.miss_rate > 0.0 {
            tags.retain(|m| rng.gen::<f64>() >= self.miss_probability(&m.rel));
        }
        if self.truth.wrong_id_rate > 0.0 && self.tags.len() > 1 {
            for m in tags.iter_mut() {
                if rng.gen::<f64>() < self.truth.wrong_id_rate {
                    // Another world id, uniformly.
                    let others: Vec<u32> = self
                        .tags
                        .iter()
                        .map(|t| t.0)
                        .filter(|id| *id != m.id)
                        .collect();
                    m.id = others[rng.gen_range(0..others.len())];
                }
            }
        }
        if self.truth.false_rate > 0.0
            && !self.tags.is_empty()
            && rng.gen::<f64>() < self.truth.false_rate
        {
            let (id, size, height) = self.tags[rng.gen_range(0..self.tags.len())];
            if let Some(m) = self.phantom(&mut rng, id, size, height)? {
                tags.retain(|t| t.id != id);
                tags.push(m);
            }
        }
        Ok(())
    }

    /// A false detection of tag `id`: a tag of its size somewhere in view, measured
    /// as the detector would measure it (`None` when the vision checks reject it).
    fn phantom(
        &self,
        rng: &mut ChaCha8Rng,
        id: u32,
        size: f64,
        height: f64,
    ) -> Result<Option<TagMeasurement>, SimError> {
        let range = rng.gen_range(PHANTOM_RANGE.0..PHANTOM_RANGE.1);
        let bearing = rng.gen_range(-PHANTOM_BEARING..PHANTOM_BEARING);
        let turn = rng.gen_range(-PHANTOM_TURN..PHANTOM_TURN);
        let cam = self.camera.mount;
        let rel = Pose2::new(
            cam.x + range * bearing.cos(),
            cam.y + range * bearing.sin(),
            bearing + std::f64::consts::PI + turn,
        );
        let cam_from_tag = self.camera.camera_from_base() * tag_frame_from_floor(&rel, height);
        let mut px = [Vector2::zeros(); 4];
        for (p, c) in px.iter_mut().zip(tag_corners(size)) {
            match self
                .camera
                .project(&(cam_from_tag * Point3::from(c)).coords)
            {
                Some(q) if self.camera.in_image(&q) => {
                    *p = q + Vector2::new(
                        PHANTOM_CORNER_NOISE * noise::normal(rng),
                        PHANTOM_CORNER_NOISE * noise::normal(rng),
                    )
                }
                _ => return Ok(None),
            }
        }
        self.measurer.measure(id, &px, size)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;
    use std::path::Path;

    fn errors(extra: &str) -> (Config, DetectionErrors) {
        let text = format!("{}\n[sim]\n{extra}", include_str!("../../config.toml"));
        let cfg = Config::parse(&text, Path::new("t.toml")).unwrap();
        let cam = CameraModel::parse(include_str!("../../calib/camera.toml"), Path::new("c.toml"))
            .unwrap();
        let e = DetectionErrors::new(cfg.sim.detection, 7, &cfg.world, &cam, &cfg.vision).unwrap();
        (cfg, e)
    }

    fn seen(id: u32, x: f64, yaw: f64) -> TagMeasurement {
        TagMeasurement {
            id,
            rel: Pose2::new(x, 0.0, yaw),
            cov: nalgebra::Matrix3::identity() * 1e-4,
            lens: nalgebra::Vector3::zeros(),
        }
    }

    #[test]
    fn misses_are_more_likely_far_and_oblique_and_at_the_rate() {
        let (_, e) = errors("miss_rate = 0.1\nfalse_rate = 0.0\nwrong_id_rate = 0.0\n");
        let pi = std::f64::consts::PI;
        assert!((e.miss_probability(&Pose2::new(1.0, 0.0, pi)) - 0.1).abs() < 1e-12);
        assert!((e.miss_probability(&Pose2::new(2.0, 0.0, pi)) - 0.2).abs() < 1e-12);
        let oblique = e.miss_probability(&Pose2::new(1.0, 0.0, pi - 1.0));
        assert!((oblique - 0.1 / 1f64.cos()).abs() < 1e-12);
        let n = 20_000;
        let mut kept = 0;
        for seq in 0..n {
            let mut tags = vec![seen(3, 1.0, pi)];
            e.apply(seq, &mut tags).unwrap();
            kept += tags.len();
        }
        let rate = 1.0 - kept as f64 / n as f64;
        assert!((rate - 0.1).abs() < 0.01, "miss rate {rate}");
    }

    #[test]
    fn false_detections_report_a_world_id_where_it_is_not() {
        let (cfg, e) = errors("miss_rate = 0.0\nfalse_rate = 0.2\nwrong_id_rate = 0.0\n");
        let n = 5000;
        let mut false_ones = 0;
        for seq in 0..n {
            let mut tags = Vec::new();
            e.apply(seq, &mut tags).unwrap();
            for m in &tags {
                assert!(cfg.world.tag(m.id).is_some(), "a world id: {m:?}");
                assert!(m.rel.is_finite() && m.cov.iter().all(|c| c.is_finite()));
                let r = m.rel.translation().norm();
                assert!(r > 0.3 && r < 2.8, "in view: {m:?}");
            }
            false_ones += tags.len();
        }
        let rate = false_ones as f64 / n as f64;
        // Some phantoms fall outside the image or fail the vision checks.
        assert!(rate > 0.1 && rate <= 0.21, "false detection rate {rate}");
        // Deterministic per frame.
        let once = |seq| {
            let mut t = Vec::new();
            e.apply(seq, &mut t).unwrap();
            format!("{t:?}")
        };
        assert_eq!(once(17), once(17));
    }

    #[test]
    fn wrong_decodes_relabel_a_visible_tag() {
        let (cfg, e) = errors("miss_rate = 0.0\nfalse_rate = 0.0\nwrong_id_rate = 0.3\n");
        let n = 5000;
        let mut wrong = 0;
        for seq in 0..n {
            let mut tags = vec![seen(3, 1.0, std::f64::consts::PI)];
            e.apply(seq, &mut tags).unwrap();
            assert_eq!(tags.len(), 1);
            assert!(cfg.world.tag(tags[0].id).is_some());
            assert_eq!(tags[0].rel, Pose2::new(1.0, 0.0, std::f64::consts::PI));
            if tags[0].id != 3 {
                wrong += 1;
            }
        }
        let rate = wrong as f64 / n as f64;
        assert!((rate - 0.3).abs() < 0.03, "wrong decode rate {rate}");
    }
}
