//! The Foxglove view of a run log: each record kind that a Foxglove well-known schema
//! fits is also written as that schema's JSON (`foxglove.PoseInFrame`,
//! `foxglove.FrameTransform`, `foxglove.SceneUpdate`, `foxglove.Log`,
//! `foxglove.CompressedImage`), so a run opens in Foxglove's 3D, Log and Image panels.
//! These channels are for looking at; reading a log back uses the exact `/roomba/*`
//! channels only.

use super::Record;
use crate::geometry::Pose2;
use nalgebra::Matrix3;
use serde_json::{json, Value};

/// Fixed frame of every pose (REP-105).
pub const MAP_FRAME: &str = "map";
/// The robot body frame.
pub const BASE_FRAME: &str = "base_link";
/// The simulated true body frame (a second robot in the 3D panel).
pub const TRUTH_FRAME: &str = "base_link_truth";
/// Chi-square quantile of 2 degrees of freedom at 95 %: the landmark ellipse scale.
pub const CHI2_2DOF_95: f64 = 5.991_464_547_107_979;
/// Tag height drawn in Foxglove, m (the tags are drawn as thin upright plates).
const TAG_DRAW_HEIGHT: f64 = 0.1;
/// Tag plate thickness drawn in Foxglove, m.
const TAG_DRAW_THICKNESS: f64 = 0.01;
/// Covariance ellipse disc thickness drawn in Foxglove, m.
const ELLIPSE_THICKNESS: f64 = 0.002;

/// One Foxglove topic: its name and schema.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Topic {
    /// MCAP topic.
    pub name: &'static str,
    /// Foxglove schema name.
    pub schema: &'static str,
}

/// Estimated robot pose.
pub const ESTIMATE: Topic = Topic {
    name: "/estimate",
    schema: "foxglove.PoseInFrame",
};
/// Simulated true robot pose.
pub const TRUTH: Topic = Topic {
    name: "/truth",
    schema: "foxglove.PoseInFrame",
};
/// map -> base_link (estimate) and map -> base_link_truth (simulation).
pub const TF: Topic = Topic {
    name: "/tf",
    schema: "foxglove.FrameTransform",
};
/// Landmark estimates with 95 % ellipses.
pub const LANDMARKS: Topic = Topic {
    name: "/landmarks",
    schema: "foxglove.SceneUpdate",
};
/// True tags.
pub const TRUE_TAGS: Topic = Topic {
    name: "/true_tags",
    schema: "foxglove.SceneUpdate",
};
/// Events and collisions.
pub const LOG: Topic = Topic {
    name: "/log",
    schema: "foxglove.Log",
};
/// Downsampled camera frames.
pub const IMAGE: Topic = Topic {
    name: "/camera/image",
    schema: "foxglove.CompressedImage",
};

/// Foxglove time of `t` seconds (negative and non-finite times clamp to 0).
pub fn stamp(t: f64) -> Value {
    let ns = super::nanos(t);
    json!({ "sec": ns / 1_000_000_000, "nsec": ns % 1_000_000_000 })
}

fn pose3(p: &Pose2, z: f64) -> Value {
    let (s, c) = (0.5 * p.yaw).sin_cos();
    json!({
        "position": { "x": p.x, "y": p.y, "z": z },
        "orientation": { "x": 0.0, "y": 0.0, "z": s, "w": c },
    })
}

fn colour(r: f64, g: f64, b: f64, a: f64) -> Value {
    json!({ "r": r, "g": g, "b": b, "a": a })
}

/// The 95 % ellipse of the x-y block of `cov`: semi-axes (major, minor) and the major
/// axis direction, rad. Negative or NaN variances give zero axes.
pub fn ellipse_95(cov: &Matrix3<f64>) -> (f64, f64, f64) {
    let (a, b, d) = (cov[(0, 0)], cov[(0, 1)], cov[(1, 1)]);
    let tr = 0.5 * (a + d);
    let disc = (0.25 * (a - d) * (a - d) + b * b).max(0.0).sqrt();
    let l1 = (tr + disc).max(0.0);
    let l2 = (tr - disc).max(0.0);
    let angle = 0.5 * (2.0 * b).atan2(a - d);
    let k = CHI2_2DOF_95;
    let f = |l: f64| if l.is_finite() { (k * l).sqrt() } else { 0.0 };
    (f(l1), f(l2), if angle.is_finite() { angle } else { 0.0 })
}

fn entity(
    t: f64,
    id: String,
    cubes: Vec<Value>,
    cylinders: Vec<Value>,
    label: String,
    at: &Pose2,
) -> Value {
    json!({
        "timestamp": stamp(t),
        "frame_id": MAP_FRAME,
        "id": id,
        "lifetime": { "sec": 0, "nsec": 0 },
        "frame_locked": false,
        "metadata": [],
        "arrows": [], "spheres": [], "lines": [], "triangles": [], "models": [],
        "cubes": cubes,
        "cylinders": cylinders,
        "texts": [{
            "pose": pose3(at, TAG_DRAW_HEIGHT * 1.5),
            "billboard": true, "font_size": 14.0, "scale_invariant": true,
            "color": colour(0.1, 0.1, 0.1, 1.0), "text": label,
        }],
    })
}

fn tag_cube(p: &Pose2, c: Value) -> Value {
    json!({
        "pose": pose3(p, TAG_DRAW_HEIGHT * 0.5),
        "size": { "x": TAG_DRAW_THICKNESS, "y": TAG_DRAW_HEIGHT, "z": TAG_DRAW_HEIGHT },
        "color": c,
    })
}

/// The Foxglove messages of one record (none for kinds no schema fits).
pub fn messages(rec: &Record) -> Vec<(Topic, Value)> {
    match rec {
        Record::Estimate { t, estimate } => vec![
            (
                ESTIMATE,
                json!({ "timestamp": stamp(*t), "frame_id": MAP_FRAME, "pose": pose3(&estimate.pose, 0.0) }),
            ),
            (TF, transform(*t, BASE_FRAME, &estimate.pose)),
        ],
        Record::Truth { t, pose } => vec![
            (
                TRUTH,
                json!({ "timestamp": stamp(*t), "frame_id": MAP_FRAME, "pose": pose3(pose, 0.0) }),
            ),
            (TF, transform(*t, TRUTH_FRAME, pose)),
        ],
        Record::Landmarks { t, tags } => {
            let entities: Vec<Value> = tags
                .iter()
                .map(|(id, p, cov)| {
                    let (major, minor, angle) = ellipse_95(cov);
                    let disc = json!({
                        "pose": pose3(&Pose2 { x: p.x, y: p.y, yaw: angle }, 0.0),
                        "size": { "x": 2.0 * major, "y": 2.0 * minor, "z": ELLIPSE_THICKNESS },
                        "bottom_scale": 1.0, "top_scale": 1.0,
                        "color": colour(0.2, 0.4, 0.9, 0.35),
                    });
                    entity(
                        *t,
                        format!("tag-{id}"),
                        vec![tag_cube(p, colour(0.2, 0.4, 0.9, 1.0))],
                        vec![disc],
                        format!("{id}"),
                        p,
                    )
                })
                .collect();
            vec![(LANDMARKS, json!({ "deletions": [], "entities": entities }))]
        }
        Record::TrueTags { t, tags } => {
            let entities: Vec<Value> = tags
                .iter()
                .map(|(id, p)| {
                    entity(
                        *t,
                        format!("true-tag-{id}"),
                        vec![tag_cube(p, colour(0.6, 0.15, 0.6, 1.0))],
                        vec![],
                        format!("{id} (true)"),
                        p,
                    )
                })
                .collect();
            vec![(TRUE_TAGS, json!({ "deletions": [], "entities": entities }))]
        }
        Record::Event { t, level, text } => vec![(LOG, log(*t, level.foxglove(), text))],
        Record::Collision { t, pose, with } => vec![(
            LOG,
            log(
                *t,
                super::Level::Warn.foxglove(),
                &format!(
                    "collision with {with} at ({:.3}, {:.3}, {:.3} rad)",
                    pose.x, pose.y, pose.yaw
                ),
            ),
        )],
        Record::Frame { t, png, .. } => vec![(
            IMAGE,
            json!({
                "timestamp": stamp(*t),
                "frame_id": "camera",
                "format": "png",
                "data": base64::Engine::encode(&base64::engine::general_purpose::STANDARD, png),
            }),
        )],
        Record::Meta { .. }
        | Record::Detections { .. }
        | Record::Command { .. }
        | Record::Pwm { .. }
        | Record::Progress { .. }
        | Record::Stats { .. } => vec![],
    }
}

fn transform(t: f64, child: &str, p: &Pose2) -> Value {
    let (s, c) = (0.5 * p.yaw).sin_cos();
    json!({
        "timestamp": stamp(t),
        "parent_frame_id": MAP_FRAME,
        "child_frame_id": child,
        "translation": { "x": p.x, "y": p.y, "z": 0.0 },
        "rotation": { "x": 0.0, "y": 0.0, "z": s, "w": c },
    })
}

fn log(t: f64, level: u8, text: &str) -> Value {
    json!({
        "timestamp": stamp(t),
        "level": level,
        "message": text,
        "name": "roomba",
        "file": "",
        "line": 0,
    })
}

// JSON Schema text for each Foxglove schema used, built from small pieces so the field
// lists stay readable. Foxglove reads `contentEncoding: base64` to decode byte fields.

fn obj(props: &[(&str, Value)]) -> Value {
    let mut m = serde_json::Map::new();
    for (k, v) in props {
        m.insert((*k).to_string(), v.clone());
    }
    let required: Vec<&str> = props.iter().map(|(k, _)| *k).collect();
    json!({ "type": "object", "properties": m, "required": required })
}

fn number() -> Value {
    json!({ "type": "number" })
}

fn string() -> Value {
    json!({ "type": "string" })
}

fn time() -> Value {
    obj(&[
        ("sec", json!({ "type": "integer", "minimum": 0 })),
        (
            "nsec",
            json!({ "type": "integer", "minimum": 0, "maximum": 999_999_999 }),
        ),
    ])
}

fn xyz() -> Value {
    obj(&[("x", number()), ("y", number()), ("z", number())])
}

fn quat() -> Value {
    obj(&[
        ("x", number()),
        ("y", number()),
        ("z", number()),
        ("w", number()),
    ])
}

fn pose_schema() -> Value {
    obj(&[("position", xyz()), ("orientation", quat())])
}

fn color_schema() -> Value {
    obj(&[
        ("r", number()),
        ("g", number()),
        ("b", number()),
        ("a", number()),
    ])
}

fn array(items: Value) -> Value {
    json!({ "type": "array", "items": items })
}

fn scene_entity() -> Value {
    obj(&[
        ("timestamp", time()),
        ("frame_id", string()),
        ("id", string()),
        ("lifetime", time()),
        ("frame_locked", json!({ "type": "boolean" })),
        (
            "metadata",
            array(obj(&[("key", string()), ("value", string())])),
        ),
        ("arrows", array(json!({ "type": "object" }))),
        (
            "cubes",
            array(obj(&[
                ("pose", pose_schema()),
                ("size", xyz()),
                ("color", color_schema()),
            ])),
        ),
        ("spheres", array(json!({ "type": "object" }))),
        (
            "cylinders",
            array(obj(&[
                ("pose", pose_schema()),
                ("size", xyz()),
                ("bottom_scale", number()),
                ("top_scale", number()),
                ("color", color_schema()),
            ])),
        ),
        ("lines", array(json!({ "type": "object" }))),
        ("triangles", array(json!({ "type": "object" }))),
        (
            "texts",
            array(obj(&[
                ("pose", pose_schema()),
                ("billboard", json!({ "type": "boolean" })),
                ("font_size", number()),
                ("scale_invariant", json!({ "type": "boolean" })),
                ("color", color_schema()),
                ("text", string()),
            ])),
        ),
        ("models", array(json!({ "type": "object" }))),
    ])
}

/// The JSON Schema text of a Foxglove schema used here.
pub fn schema_text(schema: &str) -> String {
    let mut v = match schema {
        "foxglove.PoseInFrame" => obj(&[
            ("timestamp", time()),
            ("frame_id", string()),
            ("pose", pose_schema()),
        ]),
        "foxglove.FrameTransform" => obj(&[
            ("timestamp", time()),
            ("parent_frame_id", string()),
            ("child_frame_id", string()),
            ("translation", xyz()),
            ("rotation", quat()),
        ]),
        "foxglove.SceneUpdate" => obj(&[
            ("deletions", array(json!({ "type": "object" }))),
            ("entities", array(scene_entity())),
        ]),
        "foxglove.Log" => obj(&[
            ("timestamp", time()),
            (
                "level",
                json!({ "type": "integer", "minimum": 0, "maximum": 5 }),
            ),
            ("message", string()),
            ("name", string()),
            ("file", string()),
            ("line", json!({ "type": "integer", "minimum": 0 })),
        ]),
        "foxglove.CompressedImage" => obj(&[
            ("timestamp", time()),
            ("frame_id", string()),
            (
                "data",
                json!({ "type": "string", "contentEncoding": "base64" }),
            ),
            ("format", string()),
        ]),
        _ => json!({ "type": "object" }),
    };
    if let Value::Object(m) = &mut v {
        m.insert("title".into(), Value::String(schema.to_string()));
    }
    v.to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ellipse_of_a_diagonal_covariance() {
        let c = Matrix3::from_diagonal(&nalgebra::Vector3::new(0.04, 0.01, 0.0));
        let (a, b, ang) = ellipse_95(&c);
        assert!((a - (CHI2_2DOF_95 * 0.04).sqrt()).abs() < 1e-12);
        assert!((b - (CHI2_2DOF_95 * 0.01).sqrt()).abs() < 1e-12);
        assert!(ang.abs() < 1e-12);
        let r = Matrix3::new(0.01, 0.0, 0.0, 0.0, 0.04, 0.0, 0.0, 0.0, 0.0);
        assert!((ellipse_95(&r).2.abs() - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
    }

    #[test]
    fn stamp_splits_seconds() {
        assert_eq!(stamp(1.5), json!({"sec": 1, "nsec": 500_000_000}));
        assert_eq!(stamp(-3.0), json!({"sec": 0, "nsec": 0}));
    }

    #[test]
    fn schemas_are_json_with_titles() {
        for t in [ESTIMATE, TF, LANDMARKS, LOG, IMAGE] {
            let v: Value = serde_json::from_str(&schema_text(t.schema)).unwrap();
            assert_eq!(v["title"], t.schema);
        }
    }
}
