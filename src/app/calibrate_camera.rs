//! `roomba calibrate camera --images DIR --board 9x6 --square 0.025`: chessboard
//! calibration of the camera intrinsics; prints the RMS reprojection error and writes
//! `calib/camera.toml` atomically (temp file, fsync, rename), keeping the mount.

use crate::calibration::chessboard::{calibrate, find_corners, Board, DEFAULT_MIN_VIEWS};
use crate::hw::camera::IMAGE_EXTENSIONS;
use crate::vision::camera::{CameraModel, Mount, RawCamera};
use anyhow::{bail, Context};
use opencv::core::Size;
use opencv::imgcodecs;
use opencv::prelude::*;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

/// Arguments of `roomba calibrate camera`.
#[derive(clap::Args, Debug)]
pub struct CameraArgs {
    /// Folder of chessboard pictures (png, jpg, ...), all the same size.
    #[arg(long)]
    pub images: PathBuf,
    /// Inner corners, COLSxROWS.
    #[arg(long, default_value = "9x6")]
    pub board: String,
    /// Square edge, m.
    #[arg(long, default_value_t = 0.025)]
    pub square: f64,
    /// Where to write the calibration.
    #[arg(long, short, default_value = "calib/camera.toml")]
    pub output: PathBuf,
    /// Existing calibration whose `[mount]` is kept (default: the output file if it
    /// exists, else the camera at the robot's front, 10 cm up, looking forward).
    #[arg(long)]
    pub camera: Option<PathBuf>,
    /// Fewest usable views accepted.
    #[arg(long, default_value_t = DEFAULT_MIN_VIEWS)]
    pub min_views: usize,
}

/// The mount used when no calibration exists yet (as in the shipped `calib/camera.toml`).
const DEFAULT_MOUNT: Mount = Mount {
    x: 0.09,
    y: 0.0,
    z: 0.10,
    roll: 0.0,
    pitch: 0.0,
    yaw: 0.0,
};

/// Image files of `dir`, in name order.
fn image_files(dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("{}: cannot list the folder", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension()
                .and_then(|e| e.to_str())
                .is_some_and(|e| IMAGE_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()))
        })
        .collect();
    files.sort();
    Ok(files)
}

/// Write `text` to `path` atomically with the one atomic writer,
/// [`crate::files::write_atomic`] (temp file, fsync, rename, fsync the directory),
/// creating the folder first. A crash leaves either the old or the new file.
pub fn write_atomic(path: &Path, text: &str) -> anyhow::Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("{}: cannot create", dir.display()))?;
    }
    crate::files::write_atomic(path, text.as_bytes()).with_context(|| {
        format!(
            "{}: cannot write the camera calibration; the previous file is unchanged",
            path.display()
        )
    })
}

/// Run the calibration.
pub fn run_camera(args: &CameraArgs) -> anyhow::Result<ExitCode> {
    let board = Board::parse(&args.board, args.square)?;
    let files = image_files(&args.images)?;
    if files.is_empty() {
        bail!("{}: no images found", args.images.display());
    }
    let mut size: Option<Size> = None;
    let mut views = Vec::new();
    for f in &files {
        let img = imgcodecs::imread(f, imgcodecs::IMREAD_GRAYSCALE)?;
        if img.empty() {
            eprintln!("roomba: {}: cannot read image, skipped", f.display());
            continue;
        }
        let s = img.size()?;
        match size {
            None => size = Some(s),
            Some(first) if first != s => {
                eprintln!(
                    "roomba: {}: {}x{} differs from the first image's {}x{}, skipped",
                    f.display(),
                    s.width,
                    s.height,
                    first.width,
                    first.height
                );
                continue;
            }
            Some(_) => {}
        }
        match find_corners(&img, &board)? {
            Some(c) => views.push(c),
            None => eprintln!(
                "roomba: {}: the whole {}x{} board was not found, skipped",
                f.display(),
                board.cols,
                board.rows
            ),
        }
    }
    let Some(size) = size else {
        bail!(
            "{}: none of the images could be read",
            args.images.display()
        );
    };
    let cal = calibrate(&views, &board, size, args.min_views)?;
    let base = match &args.camera {
        Some(p) => Some(CameraModel::load(p)?),
        None if args.output.is_file() => CameraModel::load(&args.output).ok(),
        None => None,
    };
    let mount = base.map(|b| b.mount).unwrap_or(DEFAULT_MOUNT);
    let model = CameraModel::new(&RawCamera {
        measured: true,
        width: size.width as u32,
        height: size.height as u32,
        fx: cal.fx,
        fy: cal.fy,
        cx: cal.cx,
        cy: cal.cy,
        distortion: cal.distortion.to_vec(),
        rms: Some(cal.rms),
        mount,
    })
    .context("the calibration result is out of range")?;
    write_atomic(&args.output, &model.to_toml()?)?;
    println!(
        "calibrated from {} of {} images: fx {:.2} fy {:.2} cx {:.2} cy {:.2} px, distortion {:?}, RMS reprojection error {:.3} px -> {}",
        cal.views,
        files.len(),
        cal.fx,
        cal.fy,
        cal.cx,
        cal.cy,
        cal.distortion,
        cal.rms,
        args.output.display()
    );
    Ok(ExitCode::SUCCESS)
}
