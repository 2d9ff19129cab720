//! `--camera-source PATH`, shared by every command that opens the camera: the webcam
//! of `[vision.camera]` by default, or a video file or image folder played at its
//! frame rate (a bench rehearsal, or a test of the real command path without a webcam).
//!
//! A command adds it with `#[command(flatten)] pub camera_source: CameraSourceArg` and
//! opens its camera with [`CameraSourceArg::open`] (or `hw::camera::open_source`).

use crate::hw::camera::{open_source, CameraError, CameraSourceParams, FrameSource};
use crate::time::Clock;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Where the camera frames come from (flatten into a command's arguments).
#[derive(clap::Args, Debug, Clone, Default, PartialEq, Eq)]
pub struct CameraSourceArg {
    /// Read the camera frames from a video file or an image folder (name order),
    /// played at its frame rate (a `<video>.csv` or `<folder>/timestamps.csv` with
    /// `seq,stamp` lines gives the stamps) instead of the webcam of
    /// `[vision.camera]`. The frames must have the camera calibration's size.
    #[arg(long, value_name = "PATH")]
    pub camera_source: Option<PathBuf>,
}

impl CameraSourceArg {
    /// The file source, `None` for the webcam.
    pub fn path(&self) -> Option<&Path> {
        self.camera_source.as_deref()
    }

    /// Open the camera chosen: `width` x `height` px (the calibration's size), frames
    /// stamped on `clock`; see [`open_source`].
    pub fn open(
        &self,
        params: &CameraSourceParams,
        width: u32,
        height: u32,
        clock: Arc<dyn Clock>,
    ) -> Result<Box<dyn FrameSource>, CameraError> {
        open_source(self.path(), params, width, height, clock)
    }

    /// What the camera is, for messages: the file's path or the webcam device.
    pub fn describe(&self, params: &CameraSourceParams) -> String {
        match self.path() {
            Some(p) => p.display().to_string(),
            None => params.device.clone(),
        }
    }
}
