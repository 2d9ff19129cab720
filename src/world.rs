//! The world: the rectangular room, its rectangular obstacles and the AprilTag
//! landmarks on walls and obstacle faces, read from `[world]` and validated; and the
//! robot body (`[robot]`) as the planner and the coverage evaluator see it.

use crate::geometry::{Pose2, Rect};
use crate::settings::{check, FieldError, Section};
use nalgebra::Vector2;
use serde::Deserialize;

/// Default black-square edge of a tag, m (the seed's printed tags).
pub const DEFAULT_TAG_SIZE: f64 = 0.162;
/// Default height of a tag's centre above the floor, m.
pub const DEFAULT_TAG_HEIGHT: f64 = 0.12;
/// How far a tag may sit outside the room and still count as "on the wall", m: tags
/// are measured by hand and taped to walls of finite thickness.
pub const TAG_WALL_TOLERANCE: f64 = 0.05;
/// Number of distinct codes in tag36h11 (ids 0..=586).
pub const TAG36H11_CODES: u32 = 587;

/// One obstacle as written.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawObstacle {
    /// Centre [x, y], m.
    pub center: Vec<f64>,
    /// Size [along its x, along its y], m.
    pub size: Vec<f64>,
    /// Rotation, rad.
    #[serde(default)]
    pub yaw: f64,
}

/// One tag as written.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawTag {
    /// Tag id in its family.
    pub id: u32,
    /// [x, y, yaw] of the tag centre and its outward normal, m and rad.
    pub pose: Vec<f64>,
    /// Black-square edge, m; `[world] tag_size` when absent.
    pub size: Option<f64>,
    /// Centre height above the floor, m; `[world] tag_height` when absent.
    pub height: Option<f64>,
}

/// `[world]` as written.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawWorld {
    /// Room extent along x, m (the room spans [0, width]).
    pub width: f64,
    /// Room extent along y, m.
    pub height: f64,
    /// Default tag edge, m.
    #[serde(default = "default_tag_size")]
    pub tag_size: f64,
    /// Default tag centre height, m.
    #[serde(default = "default_tag_height")]
    pub tag_height: f64,
    /// Rectangular obstacles.
    #[serde(default)]
    pub obstacles: Vec<RawObstacle>,
    /// AprilTag landmarks.
    #[serde(default)]
    pub tags: Vec<RawTag>,
}

fn default_tag_size() -> f64 {
    DEFAULT_TAG_SIZE
}

fn default_tag_height() -> f64 {
    DEFAULT_TAG_HEIGHT
}

/// A tag placed in the world.
#[derive(Debug, Clone, PartialEq)]
pub struct TagPlacement {
    /// Id in tag36h11.
    pub id: u32,
    /// Centre and outward normal in `map`.
    pub pose: Pose2,
    /// Black-square edge, m.
    pub size: f64,
    /// Centre height above the floor, m.
    pub height: f64,
}

/// The validated world.
#[derive(Debug, Clone, PartialEq)]
pub struct World {
    /// Room extent along x, m.
    pub width: f64,
    /// Room extent along y, m.
    pub height: f64,
    /// Obstacles as rotated rectangles.
    pub obstacles: Vec<Rect>,
    /// Tags, ids unique.
    pub tags: Vec<TagPlacement>,
}

impl RawWorld {
    /// Validate; keys in errors are relative to `[world]`.
    pub fn validate(&self) -> Result<World, FieldError> {
        let width = check::positive("width", self.width, "m")?;
        let height = check::positive("height", self.height, "m")?;
        let tag_size = check::positive("tag_size", self.tag_size, "m")?;
        let tag_height = check::non_negative("tag_height", self.tag_height, "m")?;
        let mut obstacles = Vec::with_capacity(self.obstacles.len());
        for (i, o) in self.obstacles.iter().enumerate() {
            let at = |e: FieldError| e.within(&format!("obstacles[{i}]"));
            let [cx, cy] =
                check::array::<2>("center", &o.center, "two numbers [x, y] (m)").map_err(at)?;
            let [sx, sy] =
                check::array::<2>("size", &o.size, "two positive numbers (m)").map_err(at)?;
            if sx <= 0.0 || sy <= 0.0 {
                return Err(at(FieldError::new(
                    "size",
                    format!("must be two positive numbers (m), got {:?}", o.size),
                )));
            }
            let yaw = check::finite("yaw", o.yaw, "rad").map_err(at)?;
            if !(0.0..=width).contains(&cx) || !(0.0..=height).contains(&cy) {
                return Err(at(FieldError::new(
                    "center",
                    format!(
                        "must lie inside the room [0, {width}] x [0, {height}] (m), got {:?}",
                        o.center
                    ),
                )));
            }
            obstacles.push(Rect::new(Vector2::new(cx, cy), Vector2::new(sx, sy), yaw));
        }
        let mut tags: Vec<TagPlacement> = Vec::with_capacity(self.tags.len());
        for (i, t) in self.tags.iter().enumerate() {
            let at = |e: FieldError| e.within(&format!("tags[{i}]"));
            if t.id >= TAG36H11_CODES {
                return Err(at(FieldError::new(
                    "id",
                    format!(
                        "must be a tag36h11 id in 0..={}, got {}",
                        TAG36H11_CODES - 1,
                        t.id
                    ),
                )));
            }
            if let Some(prev) = tags.iter().position(|p| p.id == t.id) {
                return Err(at(FieldError::new(
                    "id",
                    format!("must be unique, got {} again (also tags[{prev}])", t.id),
                )));
            }
            let [x, y, yaw] =
                check::array::<3>("pose", &t.pose, "three numbers [x, y, yaw] (m, m, rad)")
                    .map_err(at)?;
            let tol = TAG_WALL_TOLERANCE;
            if x < -tol || x > width + tol || y < -tol || y > height + tol {
                return Err(at(FieldError::new(
                    "pose",
                    format!("must lie in the room [0, {width}] x [0, {height}] (m, {tol} m tolerance), got {:?}", t.pose),
                )));
            }
            let size = match t.size {
                Some(s) => check::positive("size", s, "m").map_err(at)?,
                None => tag_size,
            };
            let h = match t.height {
                Some(s) => check::non_negative("height", s, "m").map_err(at)?,
                None => tag_height,
            };
            tags.push(TagPlacement {
                id: t.id,
                pose: Pose2::new(x, y, yaw),
                size,
                height: h,
            });
        }
        Ok(World {
            width,
            height,
            obstacles,
            tags,
        })
    }
}

impl World {
    /// The room as a rectangle.
    pub fn room(&self) -> Rect {
        Rect::new(
            Vector2::new(self.width / 2.0, self.height / 2.0),
            Vector2::new(self.width, self.height),
            0.0,
        )
    }

    /// True when `p` is inside the room and outside every obstacle.
    pub fn is_free(&self, p: Vector2<f64>) -> bool {
        p.x >= 0.0
            && p.y >= 0.0
            && p.x <= self.width
            && p.y <= self.height
            && !self.obstacles.iter().any(|o| o.contains(p))
    }

    /// Distance from `p` to the nearest wall or obstacle (0 when not free).
    pub fn clearance(&self, p: Vector2<f64>) -> f64 {
        if !self.is_free(p) {
            return 0.0;
        }
        let walls = p.x.min(p.y).min(self.width - p.x).min(self.height - p.y);
        self.obstacles
            .iter()
            .map(|o| o.distance(p))
            .fold(walls, f64::min)
    }

    /// The tag with `id`.
    pub fn tag(&self, id: u32) -> Option<&TagPlacement> {
        self.tags.iter().find(|t| t.id == id)
    }
}

/// The robot body as the planner and the coverage evaluator see it.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawRobot {
    /// m, the robot as a circle (seed: 12.5 cm).
    pub radius: f64,
    /// [length along x, width along y], m (seed: 0.19 x 0.16).
    pub footprint: Vec<f64>,
}

impl Default for RawRobot {
    fn default() -> Self {
        Self {
            radius: 0.125,
            footprint: vec![0.19, 0.16],
        }
    }
}

/// Validated robot body.
#[derive(Debug, Clone, PartialEq)]
pub struct Robot {
    /// Bounding circle radius, m.
    pub radius: f64,
    /// Footprint length along body x, m.
    pub length: f64,
    /// Footprint width along body y, m.
    pub width: f64,
}

impl Section for RawRobot {
    type Params = Robot;
    fn validate(&self) -> Result<Robot, FieldError> {
        let radius = check::positive("radius", self.radius, "m")?;
        let [length, width] = check::array::<2>(
            "footprint",
            &self.footprint,
            "two positive numbers [length, width] (m)",
        )?;
        if length <= 0.0 || width <= 0.0 {
            return Err(FieldError::new(
                "footprint",
                format!(
                    "must be two positive numbers [length, width] (m), got {:?}",
                    self.footprint
                ),
            ));
        }
        Ok(Robot {
            radius,
            length,
            width,
        })
    }
}
