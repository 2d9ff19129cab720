//! The simulated camera: what the robot's camera sees from a true pose. Rendered mode
//! draws 640x480 gray frames (textured floor, walls and obstacles by ray casting; tags
//! from `apriltag_to_image` warped into place with OpenCV `warpPerspective`; the lens
//! distortion applied with one `remap`; motion blur over the exposure, optional blur
//! and noise). Fast mode synthesises the detections from geometry instead (projected
//! corners plus noise, then the vision library's corners-to-measurement path,
//! covariance model included). Both see through the TRUE camera (the calibration plus
//! the `[sim]` intrinsics, distortion and mount errors), while detections are measured
//! through the calibrated one, as the vision stage measures them. Both use one
//! visibility rule: a tag is seen
//! only when all its corners are in front of the camera, it faces the camera, and no
//! obstacle blocks the line of sight to any corner.

use super::detections::DetectionErrors;
use super::noise::{self, NoiseSource};
use super::physics::TruthSample;
use super::timing::{Capture, FrameTiming};
use super::SimError;
use crate::geometry::{Pose2, Rect};
use crate::msg::TagMeasurement;
use crate::time::Time;
use crate::vision::pose::PoseEstimator;
use crate::vision::render::{Renderer as VisionRenderer, SceneTag};
use crate::vision::VisionParams;
use crate::vision::{tag_corners, tag_frame_from_floor, CameraModel, TagBitmap, TagFamily};
use crate::world::{TagPlacement, World};
use nalgebra::{Isometry3, Point3, Vector2, Vector3};
use opencv::core::{self as cv, Mat, Scalar, Size, CV_8UC1};
use opencv::imgproc;
use opencv::prelude::*;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// Gray level of the floor texture's mean.
const FLOOR_GRAY: f32 = 95.0;
/// Gray level of the walls' mean.
const WALL_GRAY: f32 = 170.0;
/// Gray level of the obstacles' sides.
const OBSTACLE_GRAY: f32 = 135.0;
/// Gray level of the obstacles' tops.
const OBSTACLE_TOP_GRAY: f32 = 190.0;
/// Gray level above the walls (the rest of the room).
const BEYOND_GRAY: u8 = 215;
/// Texture contrast: gray levels per unit of normalised texture noise. Low enough that
/// the texture never forms tag-like quads, high enough that frames are not flat.
const TEXTURE_CONTRAST: f32 = 40.0;
/// Texture side, texels (power of two for cheap wrapping).
const TEXTURE_SIDE: usize = 256;
/// Texels per metre of the floor and wall textures.
const TEXELS_PER_M: f32 = 100.0;
/// Per-wall brightness offsets (walls y=0, x=W, y=H, x=0): lighting differs per wall.
const WALL_SHADE: [f32; 4] = [0.0, -12.0, 8.0, -6.0];
/// Line-of-sight checks stop this short of the tag (m), so a tag on an obstacle face is
/// not occluded by its own obstacle.
const OCCLUSION_EPS: f64 = 0.01;
/// Canvas pixels per background pixel along each axis: the textured room is ray-cast at
/// this coarser resolution and upscaled (tags are warped at full resolution after): a
/// quarter of the rays, and only the background's texture is softened.
const BACKGROUND_SCALE: i32 = 2;
/// Length of the pre-drawn pixel noise table (a prime, so offsets do not repeat rows).
const NOISE_TABLE_LEN: usize = 1_000_003;
/// Fast mode: a tag seen more obliquely than this is not detected (the real detector
/// loses tags beyond ~75 degrees).
pub const FAST_MAX_VIEW_ANGLE: f64 = 75.0 * std::f64::consts::PI / 180.0;
/// Fast mode: a tag whose shortest projected edge is below this many pixels is not
/// detected (tag36h11 needs ~2 px per cell over its 8 cells).
pub const FAST_MIN_EDGE_PX: f64 = 16.0;

/// The static 3D scene the camera looks at.
#[derive(Debug, Clone)]
pub struct Scene {
    /// The room, obstacles and tags.
    pub world: World,
    /// Wall height, m.
    pub wall_height: f64,
    /// Obstacle height, m.
    pub obstacle_height: f64,
}

/// A tag the camera can see, with its geometry in the optical frame.
#[derive(Debug, Clone, Copy)]
pub struct VisibleTag {
    /// Index into `world.tags`.
    pub index: usize,
    /// The tag frame in the optical frame.
    pub cam_from_tag: Isometry3<f64>,
    /// Distance from the camera to the tag centre, m.
    pub range: f64,
    /// Angle between the tag's outward normal and the direction to the camera, rad.
    pub view_angle: f64,
}

impl Scene {
    /// The scene of `world` with these heights.
    pub fn new(world: &World, wall_height: f64, obstacle_height: f64) -> Self {
        Self {
            world: world.clone(),
            wall_height,
            obstacle_height,
        }
    }

    /// True when the segment `a`-`b` (map, 3D) passes through an obstacle box.
    pub fn occluded(&self, a: &Vector3<f64>, b: &Vector3<f64>) -> bool {
        let d = b - a;
        let len = d.norm();
        if len <= OCCLUSION_EPS {
            return false;
        }
        let t_max = 1.0 - OCCLUSION_EPS / len;
        self.world.obstacles.iter().any(|o| {
            ray_box(o, self.obstacle_height, a, &d).is_some_and(|(t0, t1)| t0 < t_max && t1 > 0.0)
        })
    }

    /// The tags visible from a camera at `map_from_cam` (optical frame in `map`),
    /// farthest first. `corners_of` gives the tag-frame corners that must all be in
    /// front of the camera and in plain sight.
    pub fn visible_tags(
        &self,
        map_from_cam: &Isometry3<f64>,
        corners_of: impl Fn(usize, &TagPlacement) -> [Vector3<f64>; 4],
    ) -> Vec<VisibleTag> {
        let cam_from_map = map_from_cam.inverse();
        let eye = map_from_cam.translation.vector;
        let mut out = Vec::new();
        for (index, tag) in self.world.tags.iter().enumerate() {
            let map_from_tag = tag_frame_from_floor(&tag.pose, tag.height);
            let centre = map_from_tag.translation.vector;
            let to_eye = eye - centre;
            let range = to_eye.norm();
            let normal = Vector3::new(tag.pose.yaw.cos(), tag.pose.yaw.sin(), 0.0);
            let cos = normal.dot(&to_eye) / range.max(f64::MIN_POSITIVE);
            if cos.is_nan() || cos <= 0.0 {
                continue; // facing away (or the camera is on the tag)
            }
            let corners = corners_of(index, tag).map(|c| (map_from_tag * Point3::from(c)).coords);
            let in_front = corners
                .iter()
                .all(|c| (cam_from_map * Point3::from(*c)).z >= crate::vision::camera::MIN_DEPTH);
            if !in_front {
                continue;
            }
            if corners.iter().any(|c| self.occluded(&eye, c)) {
                continue;
            }
            out.push(VisibleTag {
                index,
                cam_from_tag: cam_from_map * map_from_tag,
                range,
                view_angle: cos.clamp(-1.0, 1.0).acos(),
            });
        }
        out.sort_by(|a, b| b.range.total_cmp(&a.range));
        out
    }
}

/// Entry and exit ray parameters of the obstacle box `o` (height `h`) for the ray
/// `a + t d`, if the line meets it.
fn ray_box(o: &Rect, h: f64, a: &Vector3<f64>, d: &Vector3<f64>) -> Option<(f64, f64)> {
    let p = o.pose();
    let la = p.inverse_transform_point(Vector2::new(a.x, a.y));
    let (s, c) = p.yaw.sin_cos();
    let ld = Vector2::new(c * d.x + s * d.y, -s * d.x + c * d.y);
    let half = o.half();
    let mut t0 = f64::NEG_INFINITY;
    let mut t1 = f64::INFINITY;
    for (orig, dir, lo, hi) in [
        (la.x, ld.x, -half.x, half.x),
        (la.y, ld.y, -half.y, half.y),
        (a.z, d.z, 0.0, h),
    ] {
        if dir.abs() < 1e-12 {
            if orig < lo || orig > hi {
                return None;
            }
        } else {
            let (ta, tb) = ((lo - orig) / dir, (hi - orig) / dir);
            t0 = t0.max(ta.min(tb));
            t1 = t1.min(ta.max(tb));
        }
    }
    (t0 <= t1).then_some((t0, t1))
}

/// A wrapping, smoothed random texture with zero mean and unit-ish spread.
fn texture(rng: &mut ChaCha8Rng) -> Vec<f32> {
    let n = TEXTURE_SIDE;
    let mut t: Vec<f32> = (0..n * n).map(|_| rng.gen::<f32>() - 0.5).collect();
    // Three passes of a wrapping 5-tap box blur in each direction: a soft mottle.
    for _ in 0..3 {
        let mut u = vec![0.0f32; n * n];
        for y in 0..n {
            for x in 0..n {
                let mut s = 0.0;
                for k in 0..5 {
                    s += t[y * n + (x + n + k - 2) % n];
                }
                u[y * n + x] = s / 5.0;
            }
        }
        for y in 0..n {
            for x in 0..n {
                let mut s = 0.0;
                for k in 0..5 {
                    s += u[((y + n + k - 2) % n) * n + x];
                }
                t[y * n + x] = s / 5.0;
            }
        }
    }
    let sd = (t.iter().map(|v| v * v).sum::<f32>() / (n * n) as f32)
        .sqrt()
        .max(1e-6);
    t.iter().map(|v| v / sd * 0.5).collect()
}

fn texel(tex: &[f32], u: f32, v: f32) -> f32 {
    let m = TEXTURE_SIDE as i64 - 1;
    let x = ((u * TEXELS_PER_M) as i64) & m;
    let y = ((v * TEXELS_PER_M) as i64) & m;
    tex[(y as usize) * TEXTURE_SIDE + x as usize]
}

fn cv_err(e: opencv::Error) -> SimError {
    SimError::Render(e.to_string())
}

/// Rendered-mode camera: draws frames from true poses. The tags, the ideal canvas and
/// the distortion resampling are the vision library's renderer; this adds the room
/// (ray-cast floor, walls and obstacles), the visibility rules, blur and noise.
pub struct Renderer {
    /// Tag warping and distortion (shared with the vision tests and benches).
    tags_renderer: VisionRenderer,
    /// What it looks at.
    scene: Scene,
    /// Optical-frame ray (x/z, y/z) of each canvas pixel, row-major.
    rays: Vec<[f32; 2]>,
    /// The background at 1 / BACKGROUND_SCALE resolution, before upscaling.
    background: Mat,
    /// Floor texture.
    floor_tex: Vec<f32>,
    /// Wall texture.
    wall_tex: Vec<f32>,
    /// Tag bitmaps by index into `world.tags`.
    bitmaps: Vec<TagBitmap>,
    /// The ideal canvas being drawn.
    canvas: Mat,
    /// Gaussian blur sigma, px (0 = none).
    blur: f64,
    /// Pre-drawn pixel noise, gray levels (empty when noise is off).
    noise_table: Vec<i8>,
    /// Picks where in the table each frame's noise starts.
    pixel_rng: ChaCha8Rng,
}

impl std::fmt::Debug for Renderer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Renderer")
            .field("tags", &self.bitmaps.len())
            .field("blur", &self.blur)
            .finish_non_exhaustive()
    }
}

fn vision_err(e: crate::vision::VisionError) -> SimError {
    SimError::Render(e.to_string())
}

impl Renderer {
    /// A renderer for `camera` looking at `scene`.
    pub fn new(
        camera: &CameraModel,
        scene: &Scene,
        family: TagFamily,
        blur: f64,
        pixel_noise: f64,
        seed: u64,
    ) -> Result<Self, SimError> {
        let tags_renderer = VisionRenderer::new(camera).map_err(vision_err)?;
        let canvas = tags_renderer.blank_canvas(0).map_err(vision_err)?;
        let (cw, ch) = (canvas.cols(), canvas.rows());
        // The canvas's top-left pixel in ideal-image pixels: where the optical axis
        // lands on the canvas versus in the ideal image.
        let axis = tags_renderer
            .project_to_canvas(&Vector3::new(0.0, 0.0, 1.0))
            .ok_or_else(|| SimError::Render("optical axis does not project".into()))?;
        let origin = Vector2::new(camera.cx, camera.cy) - axis;
        // Background pixels: BACKGROUND_SCALE x BACKGROUND_SCALE canvas pixels each, the
        // ray through the block's centre.
        let k = BACKGROUND_SCALE;
        let (bw, bh) = ((cw + k - 1) / k, (ch + k - 1) / k);
        let mut rays = Vec::with_capacity((bw * bh).max(0) as usize);
        let half = 0.5 * f64::from(k - 1);
        for v in 0..bh {
            for u in 0..bw {
                let c = Vector2::new(f64::from(u * k) + half, f64::from(v * k) + half);
                let n = camera.pixel_to_normalized(c + origin);
                rays.push([n.x as f32, n.y as f32]);
            }
        }
        let background =
            Mat::new_rows_cols_with_default(bh, bw, CV_8UC1, Scalar::all(0.0)).map_err(cv_err)?;
        let mut tex_rng = noise::rng(seed, NoiseSource::Texture);
        let floor_tex = texture(&mut tex_rng);
        let wall_tex = texture(&mut tex_rng);
        let bitmaps = scene
            .world
            .tags
            .iter()
            .map(|t| TagBitmap::new(family, t.id).map_err(vision_err))
            .collect::<Result<Vec<_>, _>>()?;
        let noise_table = if pixel_noise > 0.0 {
            let mut r = noise::rng(seed, NoiseSource::Pixels);
            (0..NOISE_TABLE_LEN)
                .map(|_| {
                    (noise::normal(&mut r) * pixel_noise)
                        .round()
                        .clamp(-127.0, 127.0) as i8
                })
                .collect()
        } else {
            Vec::new()
        };
        let mut pixel_rng = noise::rng(seed, NoiseSource::Pixels);
        pixel_rng.set_word_pos(1 << 40); // past the table's draws
        Ok(Renderer {
            tags_renderer,
            scene: scene.clone(),
            rays,
            background,
            floor_tex,
            wall_tex,
            bitmaps,
            canvas,
            blur,
            noise_table,
            pixel_rng,
        })
    }

    /// The camera drawn with.
    pub fn camera(&self) -> &CameraModel {
        self.tags_renderer.camera()
    }

    /// Render the frame seen from robot pose `robot`: `width * height` gray bytes.
    pub fn render(&mut self, robot: &Pose2) -> Result<Vec<u8>, SimError> {
        self.render_moving(robot, robot)
    }

    /// Render a frame exposed while the robot moved from `from` to `to`: drawn from
    /// the mid-exposure pose and blurred along the image motion of the visible tags
    /// (one straight kernel per frame: their mean motion).
    pub fn render_moving(&mut self, from: &Pose2, to: &Pose2) -> Result<Vec<u8>, SimError> {
        let robot = &mid_pose(from, to);
        let map_from_cam = self.camera().camera_in_map(robot);
        self.draw_background(&map_from_cam)?;
        let visible = self
            .scene
            .visible_tags(&map_from_cam, |i, t| self.bitmaps[i].outer_corners(t.size));
        for v in &visible {
            let tag = SceneTag {
                bitmap: &self.bitmaps[v.index],
                size: self.scene.world.tags[v.index].size,
                camera_from_tag: v.cam_from_tag,
            };
            self.tags_renderer
                .draw_tag(&mut self.canvas, &tag)
                .map_err(vision_err)?;
        }
        let mut out = self
            .tags_renderer
            .finish(&self.canvas)
            .map_err(vision_err)?;
        let motion = self.image_motion(from, to, &visible);
        if motion.norm() >= MIN_MOTION_BLUR_PX {
            out = motion_blur(&out, motion)?;
        }
        if self.blur > 0.0 {
            let mut b = Mat::default();
            imgproc::gaussian_blur(
                &out,
                &mut b,
                Size::new(0, 0),
                self.blur,
                self.blur,
                cv::BORDER_REPLICATE,
            )
            .map_err(cv_err)?;
            out = b;
        }
        let mut px = out.data_bytes().map_err(cv_err)?.to_vec();
        if !self.noise_table.is_empty() {
            // The table is longer than a frame: a random start, wrapping once at most.
            let start = self.pixel_rng.gen_range(0..self.noise_table.len());
            let table = self.noise_table[start..].iter().chain(&self.noise_table);
            for (p, d) in px.iter_mut().zip(table) {
                *p = (i16::from(*p) + i16::from(*d)).clamp(0, 255) as u8;
            }
        }
        Ok(px)
    }

    /// Mean image displacement (px) of the visible tags' centres (or, with none in
    /// view, of a point 1.5 m ahead) between the camera at `from` and at `to`.
    fn image_motion(&self, from: &Pose2, to: &Pose2, visible: &[VisibleTag]) -> Vector2<f64> {
        if from == to {
            return Vector2::zeros();
        }
        let cam = self.camera();
        let (a, b) = (cam.camera_in_map(from), cam.camera_in_map(to));
        let shift = |p: Vector3<f64>| -> Option<Vector2<f64>> {
            let pa = cam.project(&(a.inverse() * Point3::from(p)).coords)?;
            let pb = cam.project(&(b.inverse() * Point3::from(p)).coords)?;
            Some(pb - pa)
        };
        let mut sum = Vector2::zeros();
        let mut n = 0.0;
        for v in visible {
            let t = &self.scene.world.tags[v.index];
            if let Some(d) = shift(tag_frame_from_floor(&t.pose, t.height).translation.vector) {
                sum += d;
                n += 1.0;
            }
        }
        if n == 0.0 {
            let ahead = a * Point3::new(0.0, 0.0, 1.5);
            if let Some(d) = shift(ahead.coords) {
                return d;
            }
            return Vector2::zeros();
        }
        sum / n
    }

    /// Ray-cast floor, walls and obstacles into the ideal canvas.
    fn draw_background(&mut self, map_from_cam: &Isometry3<f64>) -> Result<(), SimError> {
        let r = map_from_cam.rotation.to_rotation_matrix();
        let r = r.matrix().map(|v| v as f32);
        let o = map_from_cam.translation.vector.map(|v| v as f32);
        let (wx, wy) = (
            self.scene.world.width as f32,
            self.scene.world.height as f32,
        );
        let wall_h = self.scene.wall_height as f32;
        let obs_h = self.scene.obstacle_height as f32;
        let obstacles: Vec<([f32; 2], [f32; 2], [f32; 2])> = self
            .scene
            .world
            .obstacles
            .iter()
            .map(|ob| {
                let (s, c) = ob.yaw.sin_cos();
                (
                    [ob.center.x as f32, ob.center.y as f32],
                    [c as f32, s as f32],
                    [ob.half().x as f32, ob.half().y as f32],
                )
            })
            .collect();
        let data = self.background.data_bytes_mut().map_err(cv_err)?;
        for (px, ray) in data.iter_mut().zip(&self.rays) {
            let d = r * nalgebra::Vector3::new(ray[0], ray[1], 1.0);
            // Room: the ray leaves through exactly one wall plane (the camera is inside).
            let (tx, wall_x) = if d.x > 1e-6 {
                ((wx - o.x) / d.x, 1usize)
            } else if d.x < -1e-6 {
                (-o.x / d.x, 3)
            } else {
                (f32::INFINITY, 1)
            };
            let (ty, wall_y) = if d.y > 1e-6 {
                ((wy - o.y) / d.y, 2usize)
            } else if d.y < -1e-6 {
                (-o.y / d.y, 0)
            } else {
                (f32::INFINITY, 0)
            };
            let (mut t, wall) = if tx < ty { (tx, wall_x) } else { (ty, wall_y) };
            let mut shade = {
                let z = o.z + t * d.z;
                let along = if wall == 1 || wall == 3 {
                    o.y + t * d.y
                } else {
                    o.x + t * d.x
                };
                if z < 0.0 {
                    t = -o.z / d.z;
                    let (fx, fy) = (o.x + t * d.x, o.y + t * d.y);
                    FLOOR_GRAY + TEXTURE_CONTRAST * texel(&self.floor_tex, fx, fy)
                } else if z > wall_h {
                    f32::from(BEYOND_GRAY)
                } else {
                    WALL_GRAY
                        + WALL_SHADE[wall]
                        + TEXTURE_CONTRAST * texel(&self.wall_tex, along + 3.7 * wall as f32, z)
                }
            };
            for (oc, cs, half) in &obstacles {
                // The ray in the obstacle's frame.
                let (ax, ay) = (o.x - oc[0], o.y - oc[1]);
                let la = [cs[0] * ax + cs[1] * ay, -cs[1] * ax + cs[0] * ay];
                let ld = [cs[0] * d.x + cs[1] * d.y, -cs[1] * d.x + cs[0] * d.y];
                let mut t0 = f32::NEG_INFINITY;
                let mut t1 = f32::INFINITY;
                let mut face = 0usize;
                let mut hit = true;
                for (k, (orig, dir, lo, hi)) in [
                    (la[0], ld[0], -half[0], half[0]),
                    (la[1], ld[1], -half[1], half[1]),
                    (o.z, d.z, 0.0, obs_h),
                ]
                .into_iter()
                .enumerate()
                {
                    if dir.abs() < 1e-9 {
                        if orig < lo || orig > hi {
                            hit = false;
                        }
                    } else {
                        let (ta, tb) = ((lo - orig) / dir, (hi - orig) / dir);
                        let enter = ta.min(tb);
                        if enter > t0 {
                            t0 = enter;
                            face = k;
                        }
                        t1 = t1.min(ta.max(tb));
                    }
                }
                if hit && t0 <= t1 && t0 > 0.0 && t0 < t {
                    t = t0;
                    let (hx, hy, hz) = (la[0] + t * ld[0], la[1] + t * ld[1], o.z + t * d.z);
                    shade = match face {
                        2 => {
                            OBSTACLE_TOP_GRAY
                                + 0.5 * TEXTURE_CONTRAST * texel(&self.floor_tex, hx, hy)
                        }
                        0 => {
                            OBSTACLE_GRAY + TEXTURE_CONTRAST * texel(&self.wall_tex, hy + 11.0, hz)
                        }
                        _ => {
                            OBSTACLE_GRAY - 10.0
                                + TEXTURE_CONTRAST * texel(&self.wall_tex, hx + 17.0, hz)
                        }
                    };
                }
            }
            *px = shade.clamp(0.0, 255.0) as u8;
        }
        let size = self.canvas.size().map_err(cv_err)?;
        imgproc::resize(
            &self.background,
            &mut self.canvas,
            size,
            0.0,
            0.0,
            imgproc::INTER_LINEAR,
        )
        .map_err(cv_err)?;
        Ok(())
    }
}

/// Halfway from `a` to `b` (yaw along the shorter way); `a` itself when they are equal.
pub fn mid_pose(a: &Pose2, b: &Pose2) -> Pose2 {
    Pose2::new(
        0.5 * (a.x + b.x),
        0.5 * (a.y + b.y),
        a.yaw + 0.5 * crate::geometry::wrap_angle(b.yaw - a.yaw),
    )
}

/// Image motion below this (px over the exposure) is not blurred.
const MIN_MOTION_BLUR_PX: f64 = 0.5;
/// Longest motion-blur kernel, px (a frame smeared further is lost anyway).
const MAX_MOTION_BLUR_PX: f64 = 40.0;

/// `img` smeared along `d` (px): a normalised line kernel, anti-aliased.
fn motion_blur(img: &Mat, d: Vector2<f64>) -> Result<Mat, SimError> {
    let len = d.norm().min(MAX_MOTION_BLUR_PX);
    let d = d.normalize() * len;
    let side = (len.ceil() as i32) | 1;
    let mut k = Mat::new_rows_cols_with_default(side, side, cv::CV_32FC1, Scalar::all(0.0))
        .map_err(cv_err)?;
    // Fixed-point endpoints (4 fractional bits) keep the direction of short lines.
    let c = f64::from(side - 1) / 2.0;
    let fix = |v: f64| (v * 16.0).round() as i32;
    imgproc::line(
        &mut k,
        cv::Point::new(fix(c - d.x / 2.0), fix(c - d.y / 2.0)),
        cv::Point::new(fix(c + d.x / 2.0), fix(c + d.y / 2.0)),
        Scalar::all(1.0),
        1,
        imgproc::LINE_AA,
        4,
    )
    .map_err(cv_err)?;
    let total = cv::sum_elems(&k).map_err(cv_err)?[0];
    if total <= 0.0 {
        return Ok(img.clone());
    }
    let mut kn = Mat::default();
    k.convert_to(&mut kn, cv::CV_32FC1, 1.0 / total, 0.0)
        .map_err(cv_err)?;
    let mut out = Mat::default();
    imgproc::filter_2d(
        img,
        &mut out,
        -1,
        &kn,
        cv::Point::new(-1, -1),
        0.0,
        cv::BORDER_REPLICATE,
    )
    .map_err(cv_err)?;
    Ok(out)
}

/// Fast-mode camera: detections synthesised from geometry. The noisy corners go
/// through the vision library's undistortion, IPPE pose, acceptance checks and
/// covariance model, exactly as a detection's corners do in the vision stage.
pub struct Synthesizer {
    /// The true camera (projection and the image bounds); the estimator measures with
    /// the calibrated one.
    camera: CameraModel,
    /// What it looks at.
    scene: Scene,
    /// Corner noise, px (1 sigma): the truth, which the vision covariance model
    /// (`[vision] pixel_noise`) may or may not match.
    sigma: f64,
    /// Corner noise stream.
    rng: ChaCha8Rng,
    /// The vision library's pose estimator for this camera.
    estimator: PoseEstimator,
    /// Acceptance limits and covariance model (`[vision]`).
    vision: VisionParams,
}

impl std::fmt::Debug for Synthesizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Synthesizer")
            .field("sigma", &self.sigma)
            .finish_non_exhaustive()
    }
}

impl Synthesizer {
    /// A synthesiser for `camera` in `scene` with true corner noise `sigma` px,
    /// measuring with the `[vision]` settings (the true camera is the calibrated one).
    pub fn new(
        camera: &CameraModel,
        scene: &Scene,
        sigma: f64,
        seed: u64,
        vision: &VisionParams,
    ) -> Result<Self, SimError> {
        Self::with_cameras(camera, camera, scene, sigma, seed, vision)
    }

    /// A synthesiser whose corners are projected through the `truth` camera and
    /// measured through the `calibrated` one, as the vision stage measures them.
    pub fn with_cameras(
        truth: &CameraModel,
        calibrated: &CameraModel,
        scene: &Scene,
        sigma: f64,
        seed: u64,
        vision: &VisionParams,
    ) -> Result<Self, SimError> {
        Ok(Self {
            camera: truth.clone(),
            scene: scene.clone(),
            sigma,
            rng: noise::rng(seed, NoiseSource::Corners),
            // The stage's own polish, so its poses are the stage's.
            estimator: PoseEstimator::new(calibrated)
                .map_err(vision_err)?
                .with_polish(vision.polish_iterations),
            vision: vision.clone(),
        })
    }

    /// The noiseless detection-square corners (distorted pixels, detector order) of
    /// every tag the detector would find from robot pose `robot`, with the tag's index.
    pub fn corners(&self, robot: &Pose2) -> Vec<(usize, [Vector2<f64>; 4])> {
        let map_from_cam = self.camera.camera_in_map(robot);
        let mut out = Vec::new();
        for v in self
            .scene
            .visible_tags(&map_from_cam, |_, t| tag_corners(t.size))
        {
            if v.view_angle > FAST_MAX_VIEW_ANGLE {
                continue;
            }
            let tag = &self.scene.world.tags[v.index];
            let mut px = [Vector2::zeros(); 4];
            let mut ok = true;
            for (p, c) in px.iter_mut().zip(tag_corners(tag.size)) {
                match self
                    .camera
                    .project(&(v.cam_from_tag * Point3::from(c)).coords)
                {
                    Some(q) if self.camera.in_image(&q) => *p = q,
                    _ => ok = false,
                }
            }
            let min_edge = (0..4)
                .map(|i| (px[i] - px[(i + 1) % 4]).norm())
                .fold(f64::INFINITY, f64::min);
            if ok && min_edge >= FAST_MIN_EDGE_PX {
                out.push((v.index, px));
            }
        }
        out
    }

    /// The measurement the vision stage makes of tag `id` (edge `size`) from corners
    /// `px` (distorted pixels, detector order); `None` when it would reject it.
    pub fn measure(
        &self,
        id: u32,
        px: &[Vector2<f64>; 4],
        size: f64,
    ) -> Result<Option<TagMeasurement>, SimError> {
        let v = &self.vision;
        let pose = self
            .estimator
            .solve_distorted(px, size, v.covariance.pixel_noise)
            .map_err(vision_err)?;
        // The vision stage's own decision (ambiguity, distance, view angle).
        Ok(crate::vision::stage::decide(&self.estimator, v, id, size, pose.as_ref()).ok())
    }

    /// The measurements a detection from robot pose `robot` would give: the visible
    /// tags' projected corners plus Gaussian noise, measured as the vision stage does.
    pub fn detect(&mut self, robot: &Pose2) -> Result<Vec<TagMeasurement>, SimError> {
        let mut out = Vec::new();
        for (index, clean) in self.corners(robot) {
            let (id, size) = {
                let t = &self.scene.world.tags[index];
                (t.id, t.size)
            };
            let mut noisy = clean;
            for c in noisy.iter_mut() {
                c.x += self.sigma * noise::normal(&mut self.rng);
                c.y += self.sigma * noise::normal(&mut self.rng);
            }
            if let Some(m) = self.measure(id, &noisy, size)? {
                out.push(m);
            }
        }
        Ok(out)
    }
}

/// Frames and detections kept for the consumer at most: a sensor edge keeps the
/// newest, and a run that never reads the camera must not grow without bound.
pub const MAX_UNREAD_OUTPUTS: usize = 32;

/// One rendered gray frame.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SimFrame {
    /// Capture sequence number (gaps are dropped frames).
    pub seq: u64,
    /// Width, px.
    pub width: u32,
    /// Height, px.
    pub height: u32,
    /// Row-major gray bytes, `width * height`.
    pub data: Vec<u8>,
}

impl SimFrame {
    /// The frame as the detector takes it (borrowed, no copy).
    pub fn gray(&self) -> Result<crate::vision::GrayImage<'_>, crate::vision::VisionError> {
        crate::vision::GrayImage::new(self.width, self.height, &self.data)
    }

    /// The frame as an OpenCV gray `Mat` (a copy), for the vision stage's
    /// `process`.
    pub fn to_mat(&self) -> Result<Mat, SimError> {
        crate::vision::tag::gray_mat_from_pixels(self.width as i32, self.height as i32, &self.data)
            .map_err(vision_err)
    }
}

/// The camera device of the simulator: captures at the configured rate from the true
/// pose through the true camera (intrinsics, distortion and mount off the calibrated
/// ones), stamps and delivers each output as [`FrameTiming`] decides (stamp offset and
/// jitter, per-frame delay, independent and burst losses), and adds the detector's
/// errors to synthesised detections.
#[derive(Debug)]
pub struct SimCamera {
    /// Render frames or synthesise detections.
    mode: super::CameraMode,
    /// Capture period, ns.
    period_nanos: u64,
    /// Next capture time, ns.
    next_capture: u64,
    /// Next sequence number.
    seq: u64,
    /// Exposure time, s (each ends at its capture instant).
    exposure: f64,
    /// Frames waiting for delivery or to be read (capture order), with delivery time.
    frames: std::collections::VecDeque<(Time, crate::time::Stamped<SimFrame>)>,
    /// Detections waiting for delivery or to be read, with delivery time.
    detections: std::collections::VecDeque<(Time, crate::time::Stamped<crate::msg::TagDetections>)>,
    /// Rendered mode.
    renderer: Option<Renderer>,
    /// Fast mode (also the geometry oracle in rendered mode).
    synth: Synthesizer,
    /// Stamps, delays and losses.
    timing: FrameTiming,
    /// Missed, false and wrong detections.
    errors: DetectionErrors,
    /// Captures lost (fault and bursts).
    dropped: u64,
    /// Captures lost in bursts.
    burst_lost: u64,
    /// Outputs discarded because nobody read them in time.
    overflowed: u64,
}

/// The true pose at `t` from the physics samples (the one at or before it).
pub fn pose_at(truth: &[TruthSample], t: Time) -> Option<Pose2> {
    let k = truth.partition_point(|s| s.time <= t + 1e-12);
    truth.get(k.checked_sub(1)?).map(|s| s.pose)
}

impl SimCamera {
    /// The camera `camera` (the calibration) in `world` with the `[sim]` settings;
    /// fast mode measures with the `[vision]` settings.
    pub fn new(
        params: &super::SimParams,
        camera: &CameraModel,
        world: &World,
        vision: &VisionParams,
    ) -> Result<Self, SimError> {
        let scene = Scene::new(world, params.wall_height, params.obstacle_height);
        let truth = params.camera_truth.true_camera(camera)?;
        let renderer = match params.camera {
            super::CameraMode::Render => Some(Renderer::new(
                &truth,
                &scene,
                TagFamily::Tag36h11,
                params.blur,
                params.pixel_noise,
                params.seed,
            )?),
            super::CameraMode::Fast => None,
        };
        Ok(Self {
            mode: params.camera,
            period_nanos: (1e9 / params.fps).round() as u64,
            next_capture: 0,
            seq: 0,
            exposure: params.camera_truth.exposure,
            frames: Default::default(),
            detections: Default::default(),
            renderer,
            synth: Synthesizer::with_cameras(
                &truth,
                camera,
                &scene,
                params.corner_noise,
                params.seed,
                vision,
            )?,
            timing: FrameTiming::new(params),
            errors: DetectionErrors::new(params.detection, params.seed, world, camera, vision)?,
            dropped: 0,
            burst_lost: 0,
            overflowed: 0,
        })
    }

    /// Render or fast.
    pub fn mode(&self) -> super::CameraMode {
        self.mode
    }

    /// The renderer (rendered mode, the true camera), e.g. to draw a frame from any pose.
    pub fn renderer(&mut self) -> Option<&mut Renderer> {
        self.renderer.as_mut()
    }

    /// The detection synthesiser (geometry oracle in both modes).
    pub fn synthesizer(&mut self) -> &mut Synthesizer {
        &mut self.synth
    }

    /// The detector's errors (applied to rendered frames' detections by whoever runs
    /// the detector; already applied to synthesised ones).
    pub fn detection_errors(&self) -> &DetectionErrors {
        &self.errors
    }

    /// Capture if one is due at `t_nanos`; `truth` holds the physics samples up to
    /// now (the exposure spans the last `exposure` seconds).
    pub fn tick(&mut self, t_nanos: u64, truth: &[TruthSample]) -> Result<(), SimError> {
        if t_nanos < self.next_capture {
            return Ok(());
        }
        while self.next_capture <= t_nanos {
            self.next_capture += self.period_nanos;
        }
        let t = t_nanos as f64 * 1e-9;
        let Some(end) = pose_at(truth, t) else {
            return Ok(());
        };
        let start = pose_at(truth, t - self.exposure).unwrap_or(end);
        let seq = self.seq;
        self.seq += 1;
        let (stamp, delivery) = match self.timing.capture(t) {
            Capture::Delivered { stamp, delivery } => (stamp, delivery),
            Capture::Dropped => {
                self.dropped += 1;
                return Ok(());
            }
            Capture::Burst => {
                self.dropped += 1;
                self.burst_lost += 1;
                return Ok(());
            }
        };
        match self.renderer.as_mut() {
            Some(r) => {
                let data = r.render_moving(&start, &end)?;
                let cam = r.camera();
                self.frames.push_back((
                    delivery,
                    crate::time::Stamped::new(
                        stamp,
                        SimFrame {
                            seq,
                            width: cam.width,
                            height: cam.height,
                            data,
                        },
                    ),
                ));
                if self.frames.len() > MAX_UNREAD_OUTPUTS {
                    self.frames.pop_front();
                    self.overflowed += 1;
                }
            }
            None => {
                let mut tags = self.synth.detect(&mid_pose(&start, &end))?;
                self.errors.apply(seq, &mut tags)?;
                self.detections.push_back((
                    delivery,
                    crate::time::Stamped::new(
                        stamp,
                        crate::msg::TagDetections {
                            frame_seq: seq,
                            tags,
                        },
                    ),
                ));
                if self.detections.len() > MAX_UNREAD_OUTPUTS {
                    self.detections.pop_front();
                    self.overflowed += 1;
                }
            }
        }
        Ok(())
    }

    /// Frames whose delivery time has come by `now`, oldest first.
    pub fn take_frames(&mut self, now: crate::time::Time) -> Vec<crate::time::Stamped<SimFrame>> {
        let n = self
            .frames
            .iter()
            .take_while(|(d, _)| *d <= now + DELIVERY_SLACK)
            .count();
        self.frames.drain(..n).map(|(_, f)| f).collect()
    }

    /// Detections (fast mode) whose delivery time has come by `now`, oldest first.
    pub fn take_detections(
        &mut self,
        now: crate::time::Time,
    ) -> Vec<crate::time::Stamped<crate::msg::TagDetections>> {
        let n = self
            .detections
            .iter()
            .take_while(|(d, _)| *d <= now + DELIVERY_SLACK)
            .count();
        self.detections.drain(..n).map(|(_, d)| d).collect()
    }

    /// Captures lost, to the frame-drop fault or in bursts.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }

    /// Captures lost in bursts.
    pub fn burst_lost(&self) -> u64 {
        self.burst_lost
    }

    /// Outputs discarded because they were not read.
    pub fn overflowed(&self) -> u64 {
        self.overflowed
    }
}

/// Rounding slack when comparing delivery times, s (the clock is integer ns).
const DELIVERY_SLACK: f64 = 1e-9;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;
    use std::path::Path;

    fn config(extra: &str) -> Config {
        let text = format!("{}\n[sim]\n{extra}", include_str!("../../config.toml"));
        Config::parse(&text, Path::new("t.toml")).unwrap()
    }

    fn calibrated() -> CameraModel {
        CameraModel::parse(include_str!("../../calib/camera.toml"), Path::new("c.toml")).unwrap()
    }

    /// Sum of absolute horizontal and vertical gray differences of a 640x480 frame.
    fn gradients(px: &[u8]) -> (f64, f64) {
        let (w, h) = (640usize, 480usize);
        let (mut gx, mut gy) = (0.0, 0.0);
        for y in 0..h - 1 {
            for x in 0..w - 1 {
                let p = f64::from(px[y * w + x]);
                gx += (f64::from(px[y * w + x + 1]) - p).abs();
                gy += (f64::from(px[(y + 1) * w + x]) - p).abs();
            }
        }
        (gx, gy)
    }

    #[test]
    fn a_turning_robot_blurs_the_frame_along_the_image_motion() {
        let cfg = config("blur = 0.0\npixel_noise = 0.0\n");
        let scene = Scene::new(&cfg.world, cfg.sim.wall_height, cfg.sim.obstacle_height);
        let mut r = Renderer::new(&calibrated(), &scene, TagFamily::Tag36h11, 0.0, 0.0, 1).unwrap();
        let at = Pose2::new(0.8, 0.3, 2.6);
        let still = r.render(&at).unwrap();
        // Turning 1 rad/s over a 20 ms exposure: ~10 px of horizontal image motion.
        let from = Pose2::new(at.x, at.y, at.yaw - 0.01);
        let to = Pose2::new(at.x, at.y, at.yaw + 0.01);
        let moving = r.render_moving(&from, &to).unwrap();
        assert_ne!(still, moving);
        let (sx, sy) = gradients(&still);
        let (mx, my) = gradients(&moving);
        // Smeared horizontally: the horizontal contrast drops much more than the vertical.
        assert!(mx < 0.85 * sx, "horizontal {sx} -> {mx}");
        assert!(my > 0.9 * sy, "vertical {sy} -> {my}");
        assert!(mx / sx < my / sy - 0.1, "{mx}/{sx} vs {my}/{sy}");
        // Standing still (start = end): the sharp frame.
        assert_eq!(r.render_moving(&at, &at).unwrap(), still);
    }

    #[test]
    fn fast_mode_projects_through_the_true_camera_and_measures_through_the_calibration() {
        // The realistic camera errors (the shipped defaults are off for now).
        let cfg = config(
            "intrinsics_error = [0.012, 0.008, 2.5, -1.8]\n\
             mount_error = [0.004, -0.003, 0.002, 0.003, 0.017, -0.012]\n",
        );
        let scene = Scene::new(&cfg.world, cfg.sim.wall_height, cfg.sim.obstacle_height);
        let cal = calibrated();
        let truth = cfg.sim.camera_truth.true_camera(&cal).unwrap();
        let exact = Synthesizer::new(&cal, &scene, 0.0, 1, &cfg.vision).unwrap();
        let off = Synthesizer::with_cameras(&truth, &cal, &scene, 0.0, 1, &cfg.vision).unwrap();
        let at = Pose2::new(0.8, 0.3, 2.6);
        let (a, b) = (exact.corners(&at), off.corners(&at));
        assert!(!a.is_empty() && a.len() == b.len());
        for ((i, pa), (j, pb)) in a.iter().zip(&b) {
            assert_eq!(i, j);
            let d = (pa[0] - pb[0]).norm();
            assert!(d > 2.0, "tag {i}: the true image differs by {d} px");
        }
        // Measured through the calibration, the tag is where the mismatch puts it:
        // off its true pose relative to the robot (the exact camera: within noise-free
        // solver accuracy).
        let tag = &cfg.world.tags[a[0].0];
        let want = at.between(&tag.pose);
        let err = |s: &Synthesizer, px: &[Vector2<f64>; 4]| {
            let m = s.measure(tag.id, px, tag.size).unwrap().unwrap();
            (m.rel.translation() - want.translation()).norm()
        };
        assert!(err(&exact, &a[0].1) < 0.002);
        assert!(err(&off, &b[0].1) > 0.005, "{}", err(&off, &b[0].1));
    }

    #[test]
    fn synthesised_detections_carry_the_detector_errors() {
        let ids = |extra: &str| -> (usize, Vec<u32>) {
            let cfg = config(&format!(
                "camera = \"fast\"\nstart_pose = [0.8, 0.3, 2.6]\n{extra}"
            ));
            let mut sim = cfg.simulator().unwrap();
            sim.attach_camera(&calibrated()).unwrap();
            let mut d = Vec::new();
            for k in 1..=30 {
                sim.advance_to(f64::from(k)).unwrap();
                d.extend(sim.take_detections());
            }
            let ids = d.iter().flat_map(|x| &x.value.tags).map(|m| m.id).collect();
            (d.len(), ids)
        };
        let (frames, clean) = ids("miss_rate = 0.0\nfalse_rate = 0.0\nwrong_id_rate = 0.0\n");
        let n0 = clean.len();
        assert!(frames > 250 && n0 >= frames, "{frames} frames, {n0} tags");
        let in_view: std::collections::BTreeSet<u32> = clean.iter().copied().collect();
        let others = |v: &[u32]| v.iter().filter(|id| !in_view.contains(id)).count();
        let (_, missed) = ids("miss_rate = 0.3\nfalse_rate = 0.0\nwrong_id_rate = 0.0\n");
        assert!(
            (missed.len() as f64) < 0.85 * n0 as f64,
            "misses: {} of {n0}",
            missed.len()
        );
        let (_, wrong) = ids("miss_rate = 0.0\nfalse_rate = 0.0\nwrong_id_rate = 0.2\n");
        assert_eq!(wrong.len(), n0, "a wrong decode keeps the detection");
        assert!(
            others(&wrong) as f64 > 0.1 * n0 as f64,
            "wrong decodes: {}",
            others(&wrong)
        );
        let (_, phantoms) = ids("miss_rate = 0.0\nfalse_rate = 0.5\nwrong_id_rate = 0.0\n");
        assert!(
            others(&phantoms) > 50,
            "false detections of other ids: {}",
            others(&phantoms)
        );
    }
}
