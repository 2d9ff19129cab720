//! The SLAM pictures of a run: `slam.png` (estimated and true trajectories, tag
//! estimates with 95 % ellipses, true tags, room and obstacles), `slam.gif` (the same
//! map over time) and `errors.png` (pose error with its 1- and 3-sigma bands).

use super::ReportError;
use crate::geometry::{Pose2, Rect};
use crate::metrics::summary::{RunData, RunSummary};
use crate::report::draw::{self, colour, Band, Bgr, Canvas, Line, Panel};
use crate::runlog::foxglove::ellipse_95;
use crate::time::Time;
use nalgebra::Vector2;
use std::path::Path;

/// Estimated trajectory and landmarks (BGR).
const ESTIMATE: Bgr = [200, 90, 20];
/// True trajectory.
const TRUTH: Bgr = [40, 150, 40];
/// Collision marker.
const COLLISION: Bgr = [0, 0, 220];
/// 1-sigma band.
const SIGMA1: Bgr = [235, 205, 170];
/// 3-sigma band.
const SIGMA3: Bgr = [248, 235, 222];
/// Frames in `slam.gif` at most (about 8 s at 10 frames a second).
pub const GIF_FRAMES: usize = 80;
/// Delay between GIF frames, centiseconds.
const GIF_DELAY_CS: u16 = 10;
/// Levels per channel of the GIF's fixed palette (a 6x6x6 colour cube): the pictures
/// are a few flat colours, and a fixed palette is ~50x faster than quantizing each
/// frame (NeuQuant took 0.1 s a frame, most of a fast run's wall time).
const GIF_LEVELS: u8 = 6;
/// Longest room side in the GIF, px (smaller than the PNGs to keep the file small).
const GIF_SIZE_PX: f64 = 420.0;
/// Trajectory points closer than this are merged when drawing, m (well below a pixel).
const DRAW_STEP_M: f64 = 0.002;

/// Positions along a trajectory, thinned to `DRAW_STEP_M`.
fn thin(poses: impl Iterator<Item = Pose2>) -> Vec<Vector2<f64>> {
    let mut out: Vec<Vector2<f64>> = Vec::new();
    for p in poses.filter(|p| p.is_finite()) {
        let q = p.translation();
        if out.last().is_none_or(|l| (l - q).norm() >= DRAW_STEP_M) {
            out.push(q);
        }
    }
    out
}

/// The robot footprint outline at `pose`.
fn footprint(cv: &mut Canvas, d: &RunData, pose: &Pose2, c: Bgr) -> Result<(), ReportError> {
    if !pose.is_finite() {
        return Ok(());
    }
    let r = Rect::new(
        pose.translation(),
        Vector2::new(d.config.robot.length, d.config.robot.width),
        pose.yaw,
    );
    cv.outline(&r.corners(), c, 2)?;
    let nose = pose.transform_point(Vector2::new(d.config.robot.length * 0.5, 0.0));
    cv.polyline(&[pose.translation(), nose], c, 2)?;
    Ok(())
}

/// Draw the map as it stood at time `t` (`None`: the end of the run).
fn draw_map(cv: &mut Canvas, d: &RunData, t: Option<Time>) -> Result<(), ReportError> {
    draw::draw_room(cv, &d.config.world, None)?;
    // True tags: the config's bars are drawn by draw_room; simulation truth on top.
    for (_, p) in &d.true_tags {
        cv.circle(p.translation(), 3, colour::TAG, true)?;
    }
    let until = t.unwrap_or(f64::INFINITY);
    let truth = thin(d.truth.iter().filter(|p| p.0 <= until).map(|p| p.1));
    let est = thin(
        d.estimates
            .iter()
            .filter(|e| e.0 <= until)
            .map(|e| e.1.pose),
    );
    // The estimate under the truth: where they agree the truth shows.
    cv.polyline(&est, ESTIMATE, 1)?;
    cv.polyline(&truth, TRUTH, 1)?;
    let tags = match t {
        Some(t) => d.landmarks_at(t),
        None => d.landmarks.last().map(|l| &l.1),
    };
    for (_, p, cov) in tags.into_iter().flatten() {
        if !p.is_finite() {
            continue;
        }
        let (a, b, ang) = ellipse_95(cov);
        cv.ellipse(p.translation(), (a, b), ang, ESTIMATE, 1)?;
        let n = Vector2::new(p.yaw.cos(), p.yaw.sin()) * 0.05;
        cv.polyline(&[p.translation(), p.translation() + n], ESTIMATE, 1)?;
        cv.circle(p.translation(), 2, ESTIMATE, true)?;
    }
    for (tc, p, _) in &d.collisions {
        if *tc <= until {
            cv.circle(p.translation(), 5, COLLISION, false)?;
        }
    }
    if let Some(t) = t {
        if let Some(p) = d.truth_at(t) {
            footprint(cv, d, &p, TRUTH)?;
        }
        let k = d.estimates.partition_point(|e| e.0 <= t);
        if let Some(e) = k.checked_sub(1).map(|k| &d.estimates[k]) {
            footprint(cv, d, &e.1.pose, ESTIMATE)?;
        }
    }
    Ok(())
}

/// `slam.png`: the final map with both trajectories.
pub fn slam_png(d: &RunData, s: &RunSummary, path: &Path) -> Result<(), ReportError> {
    let w = &d.config.world;
    let mut cv = Canvas::new(w.width, w.height, draw::default_scale(w))?;
    draw_map(&mut cv, d, None)?;
    let fmt = |v: Option<f64>| v.map_or("n/a".to_string(), |m| format!("{:.1} cm", m * 100.0));
    let legend = if d.has_truth() {
        "blue: estimate + tag 95% ellipses, green: truth, purple: true tags"
    } else {
        "blue: estimate + tag 95% ellipses, purple: surveyed tags"
    };
    cv.caption(&format!(
        "{legend}; pose RMSE {}, landmark RMSE {}{}",
        fmt(s.pose_rmse_m),
        fmt(s.landmark_rmse_m),
        if s.truncated { " (TRUNCATED LOG)" } else { "" }
    ))?;
    cv.save(path)?;
    Ok(())
}

/// `slam.gif`: the map at up to `GIF_FRAMES` evenly spaced times.
pub fn slam_gif(d: &RunData, path: &Path) -> Result<(), ReportError> {
    let w = &d.config.world;
    let scale = GIF_SIZE_PX / w.width.max(w.height);
    let (t0, t1) = d.span.unwrap_or((0.0, 0.0));
    let n = GIF_FRAMES.min(d.estimates.len().max(d.truth.len())).max(1);
    let gif_err = |e: String| ReportError::Write {
        path: path.to_path_buf(),
        reason: e,
    };
    let file = std::fs::File::create(path).map_err(|e| gif_err(e.to_string()))?;
    let mut enc: Option<gif::Encoder<std::io::BufWriter<std::fs::File>>> = None;
    let mut writer = Some(std::io::BufWriter::new(file));
    for k in 0..n {
        let t = if n == 1 {
            t1
        } else {
            t0 + (t1 - t0) * k as f64 / (n - 1) as f64
        };
        let mut cv = Canvas::new(w.width, w.height, scale)?;
        draw_map(&mut cv, d, Some(t))?;
        cv.caption(&format!("t = {:.1} s", t - t0))?;
        let (fw, fh, bgr) = cv.bgr()?;
        if enc.is_none() {
            let Some(wr) = writer.take() else {
                return Err(gif_err("GIF writer lost".into()));
            };
            let mut e = gif::Encoder::new(wr, fw, fh, &cube_palette())
                .map_err(|e| gif_err(e.to_string()))?;
            e.set_repeat(gif::Repeat::Infinite)
                .map_err(|e| gif_err(e.to_string()))?;
            enc = Some(e);
        }
        let mut frame = gif::Frame {
            width: fw,
            height: fh,
            buffer: std::borrow::Cow::Owned(cube_indices(&bgr)),
            ..gif::Frame::default()
        };
        frame.delay = if k + 1 == n {
            GIF_DELAY_CS * 20
        } else {
            GIF_DELAY_CS
        };
        if let Some(e) = enc.as_mut() {
            e.write_frame(&frame).map_err(|e| gif_err(e.to_string()))?;
        }
    }
    if let Some(e) = enc {
        let mut wr = e.into_inner().map_err(|e| gif_err(e.to_string()))?;
        std::io::Write::flush(&mut wr).map_err(|e| gif_err(e.to_string()))?;
    }
    Ok(())
}

/// The fixed GIF palette: every colour of a `GIF_LEVELS`-level cube, RGB.
fn cube_palette() -> Vec<u8> {
    let step = 255 / (GIF_LEVELS - 1);
    let mut p = Vec::with_capacity(3 * usize::from(GIF_LEVELS).pow(3));
    for r in 0..GIF_LEVELS {
        for g in 0..GIF_LEVELS {
            for b in 0..GIF_LEVELS {
                p.extend_from_slice(&[r * step, g * step, b * step]);
            }
        }
    }
    p
}

/// Each BGR pixel's index in [`cube_palette`]: the nearest level per channel.
fn cube_indices(bgr: &[u8]) -> Vec<u8> {
    let step = 255 / u16::from(GIF_LEVELS - 1);
    let mut level = [0u8; 256];
    for (c, l) in level.iter_mut().enumerate() {
        let c = u16::try_from(c).unwrap_or(255);
        *l = u8::try_from((c + step / 2) / step).unwrap_or(GIF_LEVELS - 1);
    }
    let n = GIF_LEVELS;
    bgr.chunks_exact(3)
        .map(|p| {
            let (b, g, r) = (
                level[usize::from(p[0])],
                level[usize::from(p[1])],
                level[usize::from(p[2])],
            );
            (r * n + g) * n + b
        })
        .collect()
}

/// `errors.png`: x, y and yaw error of the estimate against the truth with the
/// +-1 and +-3 sigma bands of its covariance; without truth, the sigma bands alone.
pub fn errors_png(d: &RunData, path: &Path) -> Result<(), ReportError> {
    let t0 = d.span.map_or(0.0, |s| s.0);
    let errs = d.pose_errors();
    let (ts, errors, sigmas): (Vec<f64>, Vec<[f64; 3]>, Vec<[f64; 3]>) = if d.has_truth() {
        (
            errs.iter().map(|e| e.t - t0).collect(),
            errs.iter()
                .map(|e| [e.err.x, e.err.y, e.err.z.to_degrees()])
                .collect(),
            errs.iter()
                .map(|e| [e.sigma.x, e.sigma.y, e.sigma.z.to_degrees()])
                .collect(),
        )
    } else {
        let sig = |e: &crate::msg::PoseEstimate, i: usize| e.cov[(i, i)].max(0.0).sqrt();
        (
            d.estimates.iter().map(|e| e.0 - t0).collect(),
            vec![],
            d.estimates
                .iter()
                .map(|e| [sig(&e.1, 0), sig(&e.1, 1), sig(&e.1, 2).to_degrees()])
                .collect(),
        )
    };
    let titles = ["x error (m)", "y error (m)", "yaw error (deg)"];
    let panels: Vec<Panel> = (0..3)
        .map(|i| {
            let band = |k: f64, c: Bgr| Band {
                xs: ts.clone(),
                lo: sigmas.iter().map(|s| -k * s[i]).collect(),
                hi: sigmas.iter().map(|s| k * s[i]).collect(),
                colour: c,
            };
            let lines = if errors.is_empty() {
                vec![]
            } else {
                vec![Line {
                    xs: ts.clone(),
                    ys: errors.iter().map(|e| e[i]).collect(),
                    colour: ESTIMATE,
                    thickness: 1,
                }]
            };
            Panel {
                title: titles[i].to_string(),
                bands: vec![band(3.0, SIGMA3), band(1.0, SIGMA1)],
                lines,
            }
        })
        .collect();
    let caption = if d.has_truth() {
        "estimate minus truth (blue), 1-sigma and 3-sigma of the estimate's covariance (shaded)"
    } else {
        "no ground truth on the robot: 1-sigma and 3-sigma of the estimate's covariance (shaded)"
    };
    draw::panels_png(&panels, "time (s)", caption, path)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_gif_palette_maps_its_own_colours_to_themselves_and_others_near() {
        let pal = cube_palette();
        assert_eq!(pal.len(), 3 * 216);
        let bgr: Vec<u8> = pal
            .chunks_exact(3)
            .flat_map(|c| [c[2], c[1], c[0]])
            .collect();
        let idx = cube_indices(&bgr);
        assert_eq!(idx, (0..=215u8).collect::<Vec<_>>());
        // Any colour lands within half a level (25.5) of itself on every channel.
        for bgr in [[235u8, 205, 170], [10, 250, 128], [255, 0, 77]] {
            let i = usize::from(cube_indices(&bgr)[0]);
            let rgb = &pal[3 * i..3 * i + 3];
            for (c, want) in [bgr[2], bgr[1], bgr[0]].into_iter().enumerate() {
                assert!(
                    (i32::from(rgb[c]) - i32::from(want)).abs() <= 26,
                    "{bgr:?} -> {rgb:?}"
                );
            }
        }
    }
}
