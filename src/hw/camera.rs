//! Camera sources: [`OpenCvCamera`] (a V4L2 webcam through OpenCV `VideoCapture`) and
//! [`FileCamera`] (a video file or an image folder, for replay and tests). Both deliver
//! gray frames stamped with their capture time through [`FrameSource`].
//!
//! # Capture time
//! OpenCV's V4L2 backend reports the driver's buffer timestamp as `CAP_PROP_POS_MSEC`
//! (`CLOCK_MONOTONIC` for UVC webcams). Right after each grab the camera reads
//! `CLOCK_MONOTONIC` and the pipeline clock; the frame's age (monotonic now minus buffer
//! time) taken off the pipeline clock's now is its capture time. When the backend gives
//! no usable timestamp (zero, negative or implausibly old age), the grab time minus the
//! configured `capture_offset` is used instead ([`StampSource`] says which).
//!
//! # Timeouts
//! OpenCV's V4L2 backend waits in `select()` for `OPENCV_VIDEOIO_V4L_SELECT_TIMEOUT`
//! seconds (default 10) and does not implement `CAP_PROP_READ_TIMEOUT_MSEC`. The camera
//! sets that variable (whole seconds, rounded up from `read_timeout`) before the first
//! capture is opened, so a dead camera is reported as [`CameraError::Timeout`] within
//! about `read_timeout` rather than after 10 s; a camera that delivers again after a gap
//! longer than `stall_timeout` is reported once as [`CameraError::Stalled`] (the frame
//! that ended the gap is kept and returned by the next call).

use crate::time::{Clock, Stamped, Time};
pub use crate::vision::{CameraSourceParams, Fourcc, RawCameraSource};
use opencv::core::{Mat, CV_8UC1, CV_8UC3, CV_8UC4};
use opencv::imgcodecs;
use opencv::imgproc;
use opencv::prelude::*;
use opencv::videoio::{self, VideoCapture};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Errors of the camera sources.
#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    /// The device or file could not be opened.
    #[error("camera {source_name}: cannot open: {reason}")]
    Open {
        /// Device path, index or file.
        source_name: String,
        /// Why.
        reason: String,
    },
    /// The device refused the requested mode.
    #[error("camera {source_name}: asked for {asked}, the device gives {got}")]
    ModeRejected {
        /// Device.
        source_name: String,
        /// What was requested.
        asked: String,
        /// What the device reports.
        got: String,
    },
    /// No frame arrived within the read timeout.
    #[error("camera {source_name}: no frame within {waited:.2} s")]
    Timeout {
        /// Device.
        source_name: String,
        /// How long the read blocked, s.
        waited: f64,
    },
    /// The device vanished or fails at once (unplugged, reset by the kernel): it must
    /// be closed and opened again.
    #[error("camera {source_name}: lost: {reason}")]
    Lost {
        /// Device.
        source_name: String,
        /// Why it counts as lost.
        reason: String,
    },
    /// Frames resumed after a gap longer than the stall timeout.
    #[error("camera {source_name}: stalled, {gap:.2} s without a frame (limit {limit:.2} s)")]
    Stalled {
        /// Device.
        source_name: String,
        /// The gap, s.
        gap: f64,
        /// The configured limit, s.
        limit: f64,
    },
    /// A frame could not be read or decoded.
    #[error("camera {source_name}: bad frame {seq}: {reason}")]
    BadFrame {
        /// Device or file.
        source_name: String,
        /// Frame number.
        seq: u64,
        /// Why.
        reason: String,
    },
    /// The timestamp sidecar CSV is unusable.
    #[error("{path}:{line}: {message}")]
    Timestamps {
        /// The CSV.
        path: PathBuf,
        /// 1-based line.
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// An OpenCV call failed.
    #[error("opencv: {0}")]
    OpenCv(#[from] opencv::Error),
}

/// One camera frame.
#[derive(Debug, Clone)]
pub struct Frame {
    /// Sequence number from the source (0, 1, 2, ...), to spot drops downstream.
    pub seq: u64,
    /// The image, 8-bit gray.
    pub image: Mat,
}

/// Anything that delivers stamped gray frames.
pub trait FrameSource: Send {
    /// The next frame; `Ok(None)` at the end of a finite source (files).
    fn next_frame(&mut self) -> Result<Option<Stamped<Frame>>, CameraError>;
}

/// OpenCV's integer code of a pixel format.
pub fn fourcc_code(f: Fourcc) -> Result<i32, CameraError> {
    let [a, b, c, d] = f.chars();
    Ok(videoio::VideoWriter::fourcc(a, b, c, d)?)
}

/// Render an OpenCV FOURCC code as text.
fn fourcc_text(code: i32) -> String {
    (0..4)
        .map(|i| char::from(((code >> (8 * i)) & 0xff) as u8))
        .collect()
}

/// Where a frame's stamp came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StampSource {
    /// The driver's buffer timestamp, mapped onto the pipeline clock.
    Driver,
    /// Grab time minus the configured offset.
    GrabTime,
}

/// Maps a driver timestamp onto the pipeline clock (pure: all times passed in).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StampMapper {
    /// Fallback latency, s.
    pub capture_offset: f64,
    /// Largest trusted age, s.
    pub max_age: f64,
}

impl StampMapper {
    /// The capture time of a frame grabbed at pipeline time `now`, when the monotonic
    /// clock read `mono_now` (s) and the driver stamped the buffer `driver_ms` (ms on
    /// the same monotonic clock; <= 0 when unknown).
    pub fn stamp(&self, now: Time, mono_now: f64, driver_ms: f64) -> (Time, StampSource) {
        let age = mono_now - driver_ms / 1000.0;
        if driver_ms > 0.0 && age.is_finite() && (0.0..=self.max_age).contains(&age) {
            (now - age, StampSource::Driver)
        } else {
            (now - self.capture_offset, StampSource::GrabTime)
        }
    }
}

/// Detects gaps between frames longer than a limit (pure: times passed in).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StallDetector {
    /// Largest acceptable gap, s.
    pub limit: f64,
    /// Time of the previous frame.
    last: Option<Time>,
}

impl StallDetector {
    /// A detector with gap limit `limit` s.
    pub fn new(limit: f64) -> Self {
        Self { limit, last: None }
    }

    /// Record a frame at `t`; returns the gap if it exceeded the limit.
    pub fn frame(&mut self, t: Time) -> Option<f64> {
        let gap = self.last.map(|l| t - l);
        self.last = Some(t);
        gap.filter(|g| *g > self.limit)
    }
}

/// Convert any 8-bit frame to gray (copy-free for gray input).
fn to_gray(img: Mat, name: &str, seq: u64) -> Result<Mat, CameraError> {
    let code = match img.typ() {
        t if t == CV_8UC1 => return Ok(img),
        t if t == CV_8UC3 => imgproc::COLOR_BGR2GRAY,
        t if t == CV_8UC4 => imgproc::COLOR_BGRA2GRAY,
        t => {
            return Err(CameraError::BadFrame {
                source_name: name.to_string(),
                seq,
                reason: format!("unsupported pixel type {t}"),
            })
        }
    };
    let mut g = Mat::default();
    imgproc::cvt_color_def(&img, &mut g, code)?;
    Ok(g)
}

/// Seconds on `CLOCK_MONOTONIC` (the clock UVC drivers stamp buffers with).
fn monotonic_seconds() -> f64 {
    let t = rustix::time::clock_gettime(rustix::time::ClockId::Monotonic);
    t.tv_sec as f64 + t.tv_nsec as f64 * 1e-9
}

/// Make OpenCV's V4L2 `select()` give up after `timeout` s (rounded up to whole
/// seconds, at least 1). OpenCV reads the variable once, at the first capture; an
/// explicit setting in the environment wins. Called before any capture thread exists.
fn set_v4l_select_timeout(timeout: f64) {
    const VAR: &str = "OPENCV_VIDEOIO_V4L_SELECT_TIMEOUT";
    if std::env::var_os(VAR).is_none() {
        let secs = timeout.ceil().max(1.0) as u64;
        std::env::set_var(VAR, secs.to_string());
    }
}

/// A failed grab that took less than this fraction of the read timeout did not wait
/// for a frame: the device is gone or broken, not slow.
const LOST_FRACTION: f64 = 0.5;

/// Whether the device node of `device` (a path, or an index `N` for `/dev/videoN`)
/// still exists.
fn device_present(device: &str) -> bool {
    match device.parse::<u32>() {
        Ok(n) => Path::new(&format!("/dev/video{n}")).exists(),
        Err(_) => Path::new(device).exists(),
    }
}

/// What a failed grab means (pure): the device is lost when its node has vanished or
/// the grab failed at once (OpenCV's V4L2 backend returns false immediately on a
/// vanished device), a timeout when it waited about the read timeout for a frame.
pub fn grab_failure(device: &str, present: bool, waited: f64, read_timeout: f64) -> CameraError {
    if !present {
        CameraError::Lost {
            source_name: device.to_string(),
            reason: "the device node has vanished (unplugged?)".into(),
        }
    } else if waited < LOST_FRACTION * read_timeout {
        CameraError::Lost {
            source_name: device.to_string(),
            reason: format!(
                "grab failed at once ({waited:.3} s, the read timeout is {read_timeout:.2} s)"
            ),
        }
    } else {
        CameraError::Timeout {
            source_name: device.to_string(),
            waited,
        }
    }
}

/// A V4L2 webcam through OpenCV, set to the calibrated size, the configured FOURCC and
/// frame rate, and a one-frame buffer so every grab returns a fresh frame.
pub struct OpenCvCamera {
    /// The capture.
    cap: VideoCapture,
    /// Settings.
    params: CameraSourceParams,
    /// Pipeline clock (stamps are on it).
    clock: Arc<dyn Clock>,
    /// Driver-to-pipeline time mapping.
    mapper: StampMapper,
    /// Gap detection.
    stall: StallDetector,
    /// A good frame held back while a stall is reported.
    pending: Option<Stamped<Frame>>,
    /// Next sequence number.
    seq: u64,
    /// Where the last stamp came from.
    last_stamp_source: Option<StampSource>,
}

impl OpenCvCamera {
    /// Open the device at `width` x `height` (from the calibration).
    pub fn open(
        params: &CameraSourceParams,
        width: u32,
        height: u32,
        clock: Arc<dyn Clock>,
    ) -> Result<OpenCvCamera, CameraError> {
        set_v4l_select_timeout(params.read_timeout);
        let name = params.device.clone();
        let mut cap = match name.parse::<i32>() {
            Ok(index) => VideoCapture::new(index, videoio::CAP_V4L2)?,
            Err(_) => VideoCapture::from_file(&name, videoio::CAP_V4L2)?,
        };
        if !cap.is_opened()? {
            return Err(CameraError::Open {
                source_name: name,
                reason: "VideoCapture(V4L2) did not open (missing device, busy, or no permission)"
                    .into(),
            });
        }
        let code = fourcc_code(params.fourcc)?;
        cap.set(videoio::CAP_PROP_FOURCC, f64::from(code))?;
        cap.set(videoio::CAP_PROP_FRAME_WIDTH, f64::from(width))?;
        cap.set(videoio::CAP_PROP_FRAME_HEIGHT, f64::from(height))?;
        cap.set(videoio::CAP_PROP_FPS, params.fps)?;
        cap.set(videoio::CAP_PROP_BUFFERSIZE, 1.0)?;
        let got_w = cap.get(videoio::CAP_PROP_FRAME_WIDTH)?;
        let got_h = cap.get(videoio::CAP_PROP_FRAME_HEIGHT)?;
        if got_w as u32 != width || got_h as u32 != height {
            return Err(CameraError::ModeRejected {
                source_name: name,
                asked: format!("{width}x{height}"),
                got: format!("{got_w}x{got_h}"),
            });
        }
        let got_code = cap.get(videoio::CAP_PROP_FOURCC)? as i32;
        if got_code != code {
            return Err(CameraError::ModeRejected {
                source_name: name,
                asked: fourcc_text(code),
                got: fourcc_text(got_code),
            });
        }
        let got_fps = cap.get(videoio::CAP_PROP_FPS)?;
        if (got_fps - params.fps).abs() > 0.5 {
            tracing::warn!(device = %name, asked = params.fps, got = got_fps, "camera frame rate differs");
        }
        if cap.get(videoio::CAP_PROP_BUFFERSIZE)? > 1.0 {
            tracing::warn!(device = %name, "camera buffer size could not be set to 1: frames may be stale");
        }
        Ok(OpenCvCamera {
            cap,
            mapper: StampMapper {
                capture_offset: params.capture_offset,
                max_age: params.max_timestamp_age,
            },
            stall: StallDetector::new(params.stall_timeout),
            params: params.clone(),
            clock,
            pending: None,
            seq: 0,
            last_stamp_source: None,
        })
    }

    /// Where the last frame's stamp came from (driver timestamp or grab time).
    pub fn last_stamp_source(&self) -> Option<StampSource> {
        self.last_stamp_source
    }
}

impl FrameSource for OpenCvCamera {
    fn next_frame(&mut self) -> Result<Option<Stamped<Frame>>, CameraError> {
        if let Some(f) = self.pending.take() {
            return Ok(Some(f));
        }
        let name = self.params.device.clone();
        let started = self.clock.now();
        let grabbed = self.cap.grab();
        let now = self.clock.now();
        let mono = monotonic_seconds();
        match grabbed {
            Ok(true) => {}
            Ok(false) => {
                return Err(grab_failure(
                    &name,
                    device_present(&name),
                    now - started,
                    self.params.read_timeout,
                ))
            }
            Err(e) => {
                return Err(CameraError::Lost {
                    source_name: name,
                    reason: format!("grab failed: {e}"),
                })
            }
        }
        let driver_ms = self.cap.get(videoio::CAP_PROP_POS_MSEC)?;
        let mut raw = Mat::default();
        if !self.cap.retrieve(&mut raw, 0)? || raw.empty() {
            return Err(CameraError::BadFrame {
                source_name: name,
                seq: self.seq,
                reason: "retrieve returned no image (corrupt MJPEG?)".into(),
            });
        }
        let image = to_gray(raw, &name, self.seq)?;
        let (stamp, src) = self.mapper.stamp(now, mono, driver_ms);
        self.last_stamp_source = Some(src);
        let frame = Stamped::new(
            stamp,
            Frame {
                seq: self.seq,
                image,
            },
        );
        self.seq += 1;
        if let Some(gap) = self.stall.frame(stamp) {
            self.pending = Some(frame);
            return Err(CameraError::Stalled {
                source_name: name,
                gap,
                limit: self.params.stall_timeout,
            });
        }
        Ok(Some(frame))
    }
}

/// Image file extensions a folder source reads (lower case).
pub const IMAGE_EXTENSIONS: [&str; 7] = ["png", "jpg", "jpeg", "bmp", "pgm", "ppm", "tif"];

/// What a [`FileCamera`] reads.
enum FileInput {
    /// A video through OpenCV.
    Video(VideoCapture),
    /// Image files in name order.
    Images(Vec<PathBuf>),
}

/// Frames from a video file or an image folder, stamped from a sidecar CSV (`seq,stamp`
/// per line, header optional, stamps in seconds, increasing) or from the frame rate.
pub struct FileCamera {
    /// What is read.
    input: FileInput,
    /// The path, for messages.
    name: String,
    /// Stamps by frame, if a sidecar was given.
    stamps: Option<Vec<Time>>,
    /// Frame rate for stamps without a sidecar, Hz.
    fps: f64,
    /// Next frame.
    seq: u64,
}

/// Frame rate assumed for an image folder (or a video that reports none) without a
/// sidecar, Hz: the webcam's usual rate.
pub const DEFAULT_FILE_FPS: f64 = 30.0;

impl FileCamera {
    /// Open `path` (video file or folder of images). `fps` overrides the rate used for
    /// stamps; `timestamps` is the sidecar CSV (by default `<path>.csv` if it exists,
    /// for a folder `<folder>/timestamps.csv`).
    pub fn open(
        path: &Path,
        fps: Option<f64>,
        timestamps: Option<&Path>,
    ) -> Result<FileCamera, CameraError> {
        let name = path.display().to_string();
        let open_err = |reason: String| CameraError::Open {
            source_name: name.clone(),
            reason,
        };
        if let Some(f) = fps {
            if !(f.is_finite() && f > 0.0) {
                return Err(open_err(format!("fps must be positive, got {f}")));
            }
        }
        let (input, native_fps, default_sidecar) = if path.is_dir() {
            let mut files: Vec<PathBuf> = std::fs::read_dir(path)
                .map_err(|e| open_err(e.to_string()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| {
                    p.extension()
                        .and_then(|e| e.to_str())
                        .map(|e| IMAGE_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()))
                        .unwrap_or(false)
                })
                .collect();
            files.sort();
            if files.is_empty() {
                return Err(open_err("no image files in the folder".into()));
            }
            (FileInput::Images(files), None, path.join("timestamps.csv"))
        } else if path.is_file() {
            let cap = VideoCapture::from_file(&name, videoio::CAP_ANY)?;
            if !cap.is_opened()? {
                return Err(open_err("OpenCV cannot decode it as a video".into()));
            }
            let f = cap.get(videoio::CAP_PROP_FPS)?;
            let mut side = path.as_os_str().to_owned();
            side.push(".csv");
            (
                FileInput::Video(cap),
                (f.is_finite() && f > 0.0).then_some(f),
                PathBuf::from(side),
            )
        } else {
            return Err(open_err("no such file or folder".into()));
        };
        let sidecar = match timestamps {
            Some(p) => Some(p.to_path_buf()),
            None => default_sidecar.is_file().then_some(default_sidecar),
        };
        let stamps = match sidecar {
            Some(p) => Some(read_stamps(&p)?),
            None => None,
        };
        Ok(FileCamera {
            input,
            name,
            stamps,
            fps: fps.or(native_fps).unwrap_or(DEFAULT_FILE_FPS),
            seq: 0,
        })
    }

    /// The stamp of frame `seq`.
    fn stamp(&self, seq: u64) -> Result<Time, CameraError> {
        match &self.stamps {
            Some(s) => s.get(seq as usize).copied().ok_or(CameraError::BadFrame {
                source_name: self.name.clone(),
                seq,
                reason: format!("the timestamp file lists only {} frames", s.len()),
            }),
            None => Ok(seq as f64 / self.fps),
        }
    }
}

impl FrameSource for FileCamera {
    fn next_frame(&mut self) -> Result<Option<Stamped<Frame>>, CameraError> {
        let seq = self.seq;
        let image = match &mut self.input {
            FileInput::Video(cap) => {
                let mut m = Mat::default();
                if !cap.read(&mut m)? || m.empty() {
                    return Ok(None);
                }
                m
            }
            FileInput::Images(files) => {
                let Some(p) = files.get(seq as usize) else {
                    return Ok(None);
                };
                let m = imgcodecs::imread(p, imgcodecs::IMREAD_GRAYSCALE)?;
                if m.empty() {
                    return Err(CameraError::BadFrame {
                        source_name: p.display().to_string(),
                        seq,
                        reason: "not a readable image".into(),
                    });
                }
                m
            }
        };
        let image = to_gray(image, &self.name, seq)?;
        let stamp = self.stamp(seq)?;
        self.seq += 1;
        Ok(Some(Stamped::new(stamp, Frame { seq, image })))
    }
}

/// Longest single sleep while a [`PacedFile`] waits for a frame's time, wall s: the
/// clock is read again after each (a clock that jumps is followed).
const PACE_SLICE: std::time::Duration = std::time::Duration::from_millis(20);

/// A [`FileCamera`] played in real time on the pipeline clock: the first frame is
/// delivered at once and stamped with the clock's now, every later one when the clock
/// has advanced by its stamp's offset from the first (the file's frame rate or its
/// sidecar stamps), and stamped with that time. The size of every frame is checked
/// against the size the camera calibration is for.
pub struct PacedFile {
    /// The file source.
    inner: FileCamera,
    /// The pipeline clock the stamps are put on.
    clock: Arc<dyn Clock>,
    /// Pipeline time minus file time, fixed at the first frame.
    offset: Option<f64>,
    /// A frame read ahead (the first, read to check the size at open).
    pending: Option<Stamped<Frame>>,
    /// The size the frames must have, px.
    size: (u32, u32),
}

impl PacedFile {
    /// Play `inner` on `clock`; the first frame is read now and must be `width` x
    /// `height` px ([`CameraError::ModeRejected`] otherwise, [`CameraError::Open`] when
    /// the source holds no frame).
    pub fn new(
        mut inner: FileCamera,
        width: u32,
        height: u32,
        clock: Arc<dyn Clock>,
    ) -> Result<PacedFile, CameraError> {
        let first = inner.next_frame()?.ok_or_else(|| CameraError::Open {
            source_name: inner.name.clone(),
            reason: "it holds no frame".into(),
        })?;
        let s = PacedFile {
            inner,
            clock,
            offset: None,
            pending: None,
            size: (width, height),
        };
        s.check_size(&first)?;
        Ok(PacedFile {
            pending: Some(first),
            ..s
        })
    }

    /// A frame of another size than the calibration's is refused.
    fn check_size(&self, f: &Stamped<Frame>) -> Result<(), CameraError> {
        let got = (f.value.image.cols() as u32, f.value.image.rows() as u32);
        if got == self.size {
            return Ok(());
        }
        Err(CameraError::ModeRejected {
            source_name: self.inner.name.clone(),
            asked: format!(
                "{}x{} (the camera calibration's size)",
                self.size.0, self.size.1
            ),
            got: format!("{}x{} (frame {})", got.0, got.1, f.value.seq),
        })
    }
}

impl FrameSource for PacedFile {
    fn next_frame(&mut self) -> Result<Option<Stamped<Frame>>, CameraError> {
        let f = match self.pending.take() {
            Some(f) => f,
            None => match self.inner.next_frame()? {
                Some(f) => f,
                None => return Ok(None),
            },
        };
        self.check_size(&f)?;
        let offset = *self.offset.get_or_insert(self.clock.now() - f.stamp);
        let due = f.stamp + offset;
        loop {
            let left = due - self.clock.now();
            if left.is_nan() || left <= 0.0 {
                break;
            }
            std::thread::sleep(std::time::Duration::from_secs_f64(left).min(PACE_SLICE));
        }
        Ok(Some(Stamped::new(due, f.value)))
    }
}

/// The camera a command opens: the webcam of `[vision.camera]` (`params`) when
/// `source` is `None`, otherwise the video file or image folder at `source` played
/// at its frame rate ([`FileCamera`], its sidecar stamps if any) in real time on
/// `clock` ([`PacedFile`]). Either way the frames are `width` x `height` px (the
/// camera calibration's size: the webcam is opened at it, a file's frames must have
/// it) and stamped on `clock`. This is what `--camera-source PATH`
/// (`app::camera_source::CameraSourceArg`) selects.
pub fn open_source(
    source: Option<&Path>,
    params: &CameraSourceParams,
    width: u32,
    height: u32,
    clock: Arc<dyn Clock>,
) -> Result<Box<dyn FrameSource>, CameraError> {
    Ok(match source {
        None => Box::new(OpenCvCamera::open(params, width, height, clock)?),
        Some(path) => Box::new(PacedFile::new(
            FileCamera::open(path, None, None)?,
            width,
            height,
            clock,
        )?),
    })
}

/// Read a `seq,stamp` CSV (header optional); stamps must be finite and increasing and
/// `seq` must count 0, 1, 2, ...
pub fn read_stamps(path: &Path) -> Result<Vec<Time>, CameraError> {
    let err = |line: usize, message: String| CameraError::Timestamps {
        path: path.to_path_buf(),
        line,
        message,
    };
    let text = std::fs::read_to_string(path).map_err(|e| err(0, e.to_string()))?;
    let mut out: Vec<Time> = Vec::new();
    for (i, l) in text.lines().enumerate() {
        let line = i + 1;
        let l = l.trim();
        if l.is_empty() || l.starts_with('#') {
            continue;
        }
        let fields: Vec<&str> = l.split(',').map(str::trim).collect();
        if fields.len() != 2 {
            return Err(err(line, format!("expected `seq,stamp`, got {l:?}")));
        }
        let (Ok(seq), Ok(t)) = (fields[0].parse::<u64>(), fields[1].parse::<f64>()) else {
            if out.is_empty() && line == 1 {
                continue; // header
            }
            return Err(err(
                line,
                format!("expected an integer and a number, got {l:?}"),
            ));
        };
        if seq != out.len() as u64 {
            return Err(err(
                line,
                format!("expected frame {}, got {seq}", out.len()),
            ));
        }
        if !t.is_finite() || out.last().is_some_and(|&p| t <= p) {
            return Err(err(
                line,
                format!("stamps must be finite and increasing, got {t}"),
            ));
        }
        out.push(t);
    }
    if out.is_empty() {
        return Err(err(0, "no timestamps".into()));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::settings::Section;
    use crate::time::SimClock;

    #[test]
    fn driver_stamps_are_mapped_and_bad_ones_fall_back() {
        let m = StampMapper {
            capture_offset: 0.03,
            max_age: 1.0,
        };
        // Buffer stamped 40 ms before the monotonic read: captured 40 ms before now.
        let (t, s) = m.stamp(100.0, 5000.0, 5000.0 * 1000.0 - 40.0);
        assert!((t - 99.96).abs() < 1e-9 && s == StampSource::Driver);
        for bad in [0.0, -1.0, 5000.0 * 1000.0 + 10.0, 4000.0 * 1000.0, f64::NAN] {
            let (t, s) = m.stamp(100.0, 5000.0, bad);
            assert!(
                (t - 99.97).abs() < 1e-9 && s == StampSource::GrabTime,
                "{bad}"
            );
        }
    }

    #[test]
    fn stall_detector_reports_long_gaps_once() {
        let clock = SimClock::new();
        let mut d = StallDetector::new(0.5);
        assert_eq!(d.frame(clock.now()), None);
        clock.advance(0.033);
        assert_eq!(d.frame(clock.now()), None);
        clock.advance(0.8);
        let g = d.frame(clock.now()).unwrap();
        assert!((g - 0.8).abs() < 1e-9);
        clock.advance(0.033);
        assert_eq!(d.frame(clock.now()), None);
    }

    #[test]
    fn a_grab_that_fails_at_once_or_on_a_vanished_node_is_lost() {
        assert!(matches!(
            grab_failure("/dev/video0", false, 1.0, 1.0),
            CameraError::Lost { .. }
        ));
        let e = grab_failure("/dev/video0", true, 0.001, 1.0);
        assert!(
            matches!(e, CameraError::Lost { .. }) && e.to_string().contains("at once"),
            "{e}"
        );
        assert!(matches!(
            grab_failure("/dev/video0", true, 1.0, 1.0),
            CameraError::Timeout { .. }
        ));
        assert!(!device_present("/dev/video-does-not-exist"));
        assert!(!device_present("987"));
    }

    #[test]
    fn missing_device_is_a_typed_error() {
        let p = RawCameraSource {
            device: "/dev/video-does-not-exist".into(),
            ..RawCameraSource::default()
        }
        .validate()
        .unwrap();
        let clock: Arc<dyn Clock> = Arc::new(SimClock::new());
        match OpenCvCamera::open(&p, 640, 480, clock) {
            Err(CameraError::Open { source_name, .. }) => {
                assert!(source_name.contains("video-does"))
            }
            Err(e) => panic!("unexpected error {e}"),
            Ok(_) => panic!("opened a missing device"),
        }
    }

    #[test]
    fn settings_are_validated() {
        let e = RawCameraSource {
            fps: 0.0,
            ..RawCameraSource::default()
        }
        .validate()
        .unwrap_err();
        assert_eq!(e.key, "fps");
        assert!(toml::from_str::<RawCameraSource>("fourcc = \"H264\"").is_err());
        assert_eq!(fourcc_text(fourcc_code(Fourcc::Mjpg).unwrap()), "MJPG");
    }

    #[test]
    fn stamp_csv_errors_name_the_line() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.csv");
        std::fs::write(&p, "seq,stamp\n0,1.0\n1,1.5\n").unwrap();
        assert_eq!(read_stamps(&p).unwrap(), vec![1.0, 1.5]);
        std::fs::write(&p, "seq,stamp\n0,1.0\n1,0.5\n").unwrap();
        match read_stamps(&p) {
            Err(CameraError::Timestamps { line, .. }) => assert_eq!(line, 3),
            other => panic!("{other:?}"),
        }
        std::fs::write(&p, "0,1.0\n2,2.0\n").unwrap();
        assert!(read_stamps(&p).unwrap_err().to_string().contains(":2:"));
    }
}
