//! `roomba detect IMAGE...`: run the vision stage on image files and print, per tag, the
//! detection (id, hamming, margin, corners), the pose in the camera frame and the
//! measurement in `base_link` (or why it was rejected), as text or JSON.

use crate::config::Config;
use crate::settings::Section;
use crate::vision::{CameraModel, Observation, TagSizes, VisionParams, VisionStage};
use anyhow::Context;
use opencv::imgcodecs;
use opencv::prelude::*;
use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

/// Arguments of `roomba detect`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Image files (any format OpenCV reads).
    #[arg(required = true)]
    pub images: Vec<PathBuf>,
    /// Print JSON (one document with every image) instead of text.
    #[arg(long)]
    pub json: bool,
    /// Camera calibration.
    #[arg(long, default_value = "calib/camera.toml")]
    pub camera: PathBuf,
    /// Config file for `[vision]` and the world's tag sizes (defaults if absent).
    #[arg(long, short)]
    pub config: Option<PathBuf>,
    /// Override `vision.quad_decimate`.
    #[arg(long)]
    pub decimate: Option<f64>,
    /// Override `vision.quad_sigma`.
    #[arg(long)]
    pub sigma: Option<f64>,
    /// Override `vision.family`.
    #[arg(long)]
    pub family: Option<String>,
    /// Override `vision.min_decision_margin`.
    #[arg(long)]
    pub min_margin: Option<f64>,
    /// Override `vision.max_hamming`.
    #[arg(long)]
    pub max_hamming: Option<u32>,
    /// Tag size for every tag, m (overrides the world's sizes).
    #[arg(long)]
    pub tag_size: Option<f64>,
}

/// The vision settings and tag sizes: from `--config` (or `./config.toml` when it
/// exists), else defaults; then the command-line overrides, validated like the file.
fn settings(args: &Args) -> anyhow::Result<(VisionParams, TagSizes)> {
    let default_cfg = Path::new("config.toml");
    let path = match &args.config {
        Some(p) => Some(p.as_path()),
        None => default_cfg.is_file().then_some(default_cfg),
    };
    let (mut raw, world) = match path {
        Some(p) => {
            // Validate the whole file first (located errors), then re-read [vision] raw
            // to apply the overrides.
            let cfg = Config::load(p)?;
            let text = std::fs::read_to_string(p)?;
            let full: crate::config::RawConfig = toml::from_str(&text)?;
            (full.vision, Some(cfg.world))
        }
        None => (crate::vision::RawVision::default(), None),
    };
    if let Some(d) = args.decimate {
        raw.quad_decimate = d;
    }
    if let Some(s) = args.sigma {
        raw.quad_sigma = s;
    }
    if let Some(f) = &args.family {
        raw.family = f.clone();
    }
    if let Some(m) = args.min_margin {
        raw.min_decision_margin = m;
    }
    if let Some(h) = args.max_hamming {
        raw.max_hamming = h;
    }
    let params = raw
        .validate()
        .map_err(|e| anyhow::anyhow!("vision.{e} (after command-line overrides)"))?;
    let sizes = match (args.tag_size, world) {
        (Some(s), _) => {
            anyhow::ensure!(
                s.is_finite() && s > 0.0,
                "--tag-size must be a positive number (m), got {s}"
            );
            TagSizes::uniform(s)
        }
        (None, Some(w)) => TagSizes::from_world(&w, params.default_tag_size),
        (None, None) => TagSizes::uniform(params.default_tag_size),
    };
    Ok((params, sizes))
}

/// One observation as JSON.
fn observation_json(o: &Observation) -> Value {
    let d = &o.detection;
    let pose = o.pose.map(|p| {
        let t = p.camera_from_tag.translation.vector;
        let r = p.camera_from_tag.rotation.scaled_axis();
        json!({
            "translation": [t.x, t.y, t.z],
            "rotation_vector": [r.x, r.y, r.z],
            "distance": p.distance(),
            "view_angle_deg": p.view_angle().to_degrees(),
            "reprojection_error_px": p.error,
            "alternative_error_px": if p.alternative_error.is_finite() { json!(p.alternative_error) } else { Value::Null },
            "ambiguity": p.ambiguity,
        })
    });
    let measurement = match &o.outcome {
        Ok(m) => json!({
            "x": m.rel.x, "y": m.rel.y, "yaw": m.rel.yaw,
            "cov": [[m.cov[(0,0)], m.cov[(0,1)], m.cov[(0,2)]],
                    [m.cov[(1,0)], m.cov[(1,1)], m.cov[(1,2)]],
                    [m.cov[(2,0)], m.cov[(2,1)], m.cov[(2,2)]]],
        }),
        Err(r) => json!({ "rejected": r.to_string() }),
    };
    json!({
        "id": d.id,
        "hamming": d.hamming,
        "decision_margin": d.decision_margin,
        "size": o.size,
        "corners": d.corners.iter().map(|c| [c.x, c.y]).collect::<Vec<_>>(),
        "center": [d.center.x, d.center.y],
        "homography": d.homography().map(|h| (0..3).map(|i| [h[(i,0)], h[(i,1)], h[(i,2)]]).collect::<Vec<_>>()),
        "camera_pose": pose,
        "base_link": measurement,
    })
}

/// One observation as text lines.
fn observation_text(o: &Observation) -> String {
    let d = &o.detection;
    let corners: Vec<String> = d
        .corners
        .iter()
        .map(|c| format!("({:.2}, {:.2})", c.x, c.y))
        .collect();
    let mut s = format!(
        "  tag {}: hamming {}, margin {:.1}, centre ({:.2}, {:.2}), corners {}\n",
        d.id,
        d.hamming,
        d.decision_margin,
        d.center.x,
        d.center.y,
        corners.join(" ")
    );
    if let Some(p) = o.pose {
        let t = p.camera_from_tag.translation.vector;
        s += &format!(
            "    camera: t = ({:.3}, {:.3}, {:.3}) m, distance {:.3} m, view angle {:.1} deg, reprojection {:.2} px, ambiguity {:.2}\n",
            t.x, t.y, t.z, p.distance(), p.view_angle().to_degrees(), p.error, p.ambiguity
        );
    }
    match &o.outcome {
        Ok(m) => {
            s += &format!(
                "    base_link: x {:.3} m, y {:.3} m, yaw {:.1} deg; sigma {:.3} m, {:.3} m, {:.1} deg\n",
                m.rel.x,
                m.rel.y,
                m.rel.yaw.to_degrees(),
                m.cov[(0, 0)].sqrt(),
                m.cov[(1, 1)].sqrt(),
                m.cov[(2, 2)].sqrt().to_degrees()
            )
        }
        Err(r) => s += &format!("    rejected: {r}\n"),
    }
    s
}

/// Run the detector on every image; unreadable ones are reported and make the exit
/// code non-zero, the others are still processed.
pub fn run(args: &Args) -> anyhow::Result<ExitCode> {
    let camera = CameraModel::load(&args.camera)?;
    let (params, sizes) = settings(args)?;
    let mut stage = VisionStage::new(&params, &camera, sizes).context("building the detector")?;
    let mut failures = 0usize;
    let mut docs = Vec::new();
    for path in &args.images {
        let result = imgcodecs::imread(path, imgcodecs::IMREAD_GRAYSCALE)
            .map_err(anyhow::Error::from)
            .and_then(|img| {
                anyhow::ensure!(!img.empty(), "cannot read image (missing or not an image)");
                Ok(stage.observe(&img)?)
            });
        match result {
            Ok(obs) => {
                if args.json {
                    docs.push(json!({
                        "file": path.display().to_string(),
                        "tags": obs.iter().map(observation_json).collect::<Vec<_>>(),
                    }));
                } else {
                    println!("{}: {} tag(s)", path.display(), obs.len());
                    for o in &obs {
                        print!("{}", observation_text(o));
                    }
                }
            }
            Err(e) => {
                failures += 1;
                eprintln!("roomba: {}: {e:#}", path.display());
                if args.json {
                    docs.push(
                        json!({ "file": path.display().to_string(), "error": format!("{e:#}") }),
                    );
                }
            }
        }
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&Value::Array(docs))?);
    }
    Ok(if failures == 0 {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}
