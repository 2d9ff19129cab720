//! `roomba capture --chessboard DIR`: live capture of camera-calibration views. A frame
//! is saved when the whole board is seen, still, and in a new part of the image
//! (`calibration::chessboard::ViewSelector`), until enough views are kept; then
//! `roomba calibrate camera --images DIR` fits the intrinsics.

use crate::app::camera_source::CameraSourceArg;
use crate::calibration::chessboard::{corners_vec, find_corners, Board, ViewSelector, ViewVerdict};
use crate::config::Config;
use crate::hw::camera::CameraError;
use crate::time::{Clock, MonotonicClock};
use crate::vision::CameraModel;
use anyhow::{bail, Context};
use opencv::core::Vector;
use opencv::imgcodecs;
use opencv::prelude::*;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;

/// Arguments of `roomba capture`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Save chessboard views into this folder (created if needed).
    #[arg(long, value_name = "DIR")]
    pub chessboard: PathBuf,
    /// Inner corners of the board, COLSxROWS.
    #[arg(long, default_value = "9x6")]
    pub board: String,
    /// Stop after this many views.
    #[arg(long, default_value_t = 20)]
    pub views: usize,
    /// Give up after this many seconds of frames (by their stamps).
    #[arg(long, default_value_t = 300.0)]
    pub max_seconds: f64,
    /// Largest corner motion between two frames that counts as still, px.
    #[arg(long, default_value_t = 1.5)]
    pub still_px: f64,
    /// The config file (`[vision.camera]`: the device and its settings).
    #[arg(long, short, default_value = "config.toml")]
    pub config: PathBuf,
    /// Camera calibration: only its image size is used (the size to capture at).
    #[arg(long, default_value = "calib/camera.toml")]
    pub camera: PathBuf,
    /// `--camera-source PATH`: a video file or an image folder instead of the webcam.
    #[command(flatten)]
    pub camera_source: CameraSourceArg,
}

/// A new view's centre must move this far (fraction of the image), or its size or
/// aspect change by this factor: views spread over the image pin the distortion.
const MIN_SHIFT: f64 = 0.12;
const MIN_SCALE: f64 = 1.25;

/// Run `roomba capture`.
pub fn run(args: &Args) -> anyhow::Result<ExitCode> {
    let board = Board::parse(&args.board, 0.025)?;
    if args.views == 0 {
        bail!("--views: expected at least 1 view, got 0");
    }
    if !(args.still_px.is_finite() && args.still_px > 0.0) {
        bail!(
            "--still-px: expected a positive number of pixels, got {}",
            args.still_px
        );
    }
    if !(args.max_seconds.is_finite() && args.max_seconds > 0.0) {
        bail!(
            "--max-seconds: expected a positive time, got {}",
            args.max_seconds
        );
    }
    std::fs::create_dir_all(&args.chessboard)
        .with_context(|| format!("{}: cannot create the folder", args.chessboard.display()))?;
    let cfg = Config::load(&args.config)?;
    let camera = CameraModel::load(&args.camera)?;
    let clock: Arc<dyn Clock> = Arc::new(MonotonicClock::new());
    let mut source =
        args.camera_source
            .open(&cfg.vision.camera, camera.width, camera.height, clock)?;
    let mut selector = ViewSelector::new(args.still_px, MIN_SHIFT, MIN_SCALE);
    let (mut frames, mut with_board, mut first_stamp) = (0u64, 0u64, None);
    let mut saved: Vec<PathBuf> = Vec::new();
    loop {
        let frame = match source.next_frame() {
            Ok(Some(f)) => f,
            Ok(None) => break,
            // A slow or stalled webcam: keep waiting for the next frame.
            Err(e @ (CameraError::Timeout { .. } | CameraError::Stalled { .. })) => {
                tracing::warn!("{e}");
                continue;
            }
            Err(e) => return Err(e.into()),
        };
        frames += 1;
        let t0 = *first_stamp.get_or_insert(frame.stamp);
        if frame.stamp - t0 > args.max_seconds {
            break;
        }
        let image = &frame.value.image;
        let (w, h) = (image.cols().max(0) as u32, image.rows().max(0) as u32);
        let corners = find_corners(image, &board)?.map(|c: Vector<_>| corners_vec(&c));
        with_board += u64::from(corners.is_some());
        if selector.offer(corners.as_deref(), w, h) == ViewVerdict::Keep {
            let path = args.chessboard.join(format!("view_{:03}.png", saved.len()));
            save(&path, image)?;
            eprintln!("saved {} (frame {})", path.display(), frame.value.seq);
            saved.push(path);
            if saved.len() >= args.views {
                break;
            }
        }
    }
    println!(
        "captured {} views in {} ({} frames read, {} with the whole board)",
        saved.len(),
        args.chessboard.display(),
        frames,
        with_board
    );
    let cells = cells_covered(selector.kept());
    println!("image coverage   {cells} of 9 cells of a 3x3 grid hold a view's centre");
    if saved.len() < args.views {
        println!(
            "fewer views than asked ({} of {}): move the board to the corners and edges, tilt it, and hold it still",
            saved.len(),
            args.views
        );
    }
    println!(
        "next: roomba calibrate camera --images {} --board {} --square <edge in m>",
        args.chessboard.display(),
        args.board
    );
    Ok(if saved.is_empty() {
        ExitCode::from(2)
    } else {
        ExitCode::SUCCESS
    })
}

/// How many cells of a 3x3 grid over the image hold the centre of a kept view.
fn cells_covered(kept: &[crate::calibration::chessboard::ViewFootprint]) -> usize {
    let cell = |f: f64| ((f * 3.0).floor() as i64).clamp(0, 2);
    let mut seen: Vec<(i64, i64)> = kept.iter().map(|k| (cell(k.cx), cell(k.cy))).collect();
    seen.sort_unstable();
    seen.dedup();
    seen.len()
}

/// Write `image` as a PNG at `path`.
fn save(path: &Path, image: &opencv::core::Mat) -> anyhow::Result<()> {
    let ok = imgcodecs::imwrite(path, image, &Vector::new())
        .with_context(|| format!("{}: cannot write the view", path.display()))?;
    if !ok {
        bail!("{}: OpenCV could not write the view", path.display());
    }
    Ok(())
}
