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

/// What the pose of an image can be based on, by its size against the calibration's.
enum Fit {
    /// The calibration's own size.
    Calibrated,
    /// Another size of the same aspect: the intrinsics scaled by this factor.
    Scaled(f64),
    /// Another aspect: ids, corners, hamming and margin only, no pose.
    DetectOnly,
}

/// How an image of `w` x `h` px relates to the calibration.
fn fit(camera: &CameraModel, w: u32, h: u32) -> Fit {
    if (w, h) == (camera.width, camera.height) {
        return Fit::Calibrated;
    }
    let (sx, sy) = (
        f64::from(w) / f64::from(camera.width),
        f64::from(h) / f64::from(camera.height),
    );
    if (sx / sy - 1.0).abs() < 0.01 {
        Fit::Scaled(sx)
    } else {
        Fit::DetectOnly
    }
}

/// `camera` at `w` x `h`: intrinsics scaled by `s` (pixel centres stay centres).
fn scaled_camera(camera: &CameraModel, w: u32, h: u32, s: f64) -> anyhow::Result<CameraModel> {
    let mut raw = camera.to_raw();
    raw.width = w;
    raw.height = h;
    raw.fx *= s;
    raw.fy *= s;
    raw.cx = (raw.cx + 0.5) * s - 0.5;
    raw.cy = (raw.cy + 0.5) * s - 0.5;
    Ok(CameraModel::new(&raw)?)
}

/// Run the detector on every image; unreadable ones are reported and make the exit
/// code non-zero, the others are still processed. An image of another size than the
/// calibration still gets its ids, corners, hamming and margin: its pose comes from the
/// intrinsics scaled to its size when the aspect matches (said so), else none (a note).
pub fn run(args: &Args) -> anyhow::Result<ExitCode> {
    let camera = CameraModel::load(&args.camera)?;
    let (params, sizes) = settings(args)?;
    let mut stage =
        VisionStage::new(&params, &camera, sizes.clone()).context("building the detector")?;
    let mut other: Option<((u32, u32), VisionStage)> = None;
    let mut failures = 0usize;
    let mut docs = Vec::new();
    for path in &args.images {
        let result = imgcodecs::imread(path, imgcodecs::IMREAD_GRAYSCALE)
            .map_err(anyhow::Error::from)
            .and_then(|img| {
                anyhow::ensure!(!img.empty(), "cannot read image (missing or not an image)");
                let (w, h) = (img.cols().max(0) as u32, img.rows().max(0) as u32);
                let f = fit(&camera, w, h);
                let obs = match f {
                    Fit::Calibrated => stage.observe(&img)?,
                    Fit::Scaled(_) | Fit::DetectOnly => {
                        if other.as_ref().is_none_or(|(size, _)| *size != (w, h)) {
                            // Another aspect: any camera of this size detects the same
                            // tags (the decode does not use the intrinsics); its poses
                            // are not reported.
                            let s = match f {
                                Fit::Scaled(s) => s,
                                _ => f64::from(w) / f64::from(camera.width),
                            };
                            let cam = scaled_camera(&camera, w, h, s)?;
                            let st = VisionStage::new(&params, &cam, sizes.clone())
                                .context("building the detector")?;
                            other = Some(((w, h), st));
                        }
                        match other.as_mut() {
                            Some((_, st)) => st.observe(&img)?,
                            None => Vec::new(),
                        }
                    }
                };
                let note = match f {
                    Fit::Calibrated => None,
                    Fit::Scaled(s) => Some(format!(
                        "the image is {w}x{h}, the calibration {}x{}: poses use its intrinsics scaled by {s:.4}",
                        camera.width, camera.height
                    )),
                    Fit::DetectOnly => Some(format!(
                        "the image is {w}x{h}, the calibration {}x{} (another aspect): ids, corners, hamming and margin only, no pose",
                        camera.width, camera.height
                    )),
                };
                Ok((obs, note, matches!(f, Fit::DetectOnly)))
            });
        match result {
            Ok((mut obs, note, detect_only)) => {
                if detect_only {
                    for o in &mut obs {
                        o.pose = None;
                    }
                }
                if args.json {
                    let tags: Vec<Value> = obs
                        .iter()
                        .map(|o| {
                            let mut v = observation_json(o);
                            if detect_only {
                                v["base_link"] = Value::Null;
                            }
                            v
                        })
                        .collect();
                    docs.push(json!({
                        "file": path.display().to_string(),
                        "note": note,
                        "tags": tags,
                    }));
                } else {
                    println!("{}: {} tag(s)", path.display(), obs.len());
                    if let Some(n) = &note {
                        println!("  note: {n}");
                    }
                    for o in &obs {
                        let text = observation_text(o);
                        if detect_only {
                            // Only the detection lines: no pose, no base_link measurement.
                            for l in text.lines().filter(|l| {
                                !l.trim_start().starts_with("base_link")
                                    && !l.trim_start().starts_with("rejected")
                            }) {
                                println!("{l}");
                            }
                        } else {
                            print!("{text}");
                        }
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
