//! The camera stage: read frames, reject duplicate or backward stamps, reopen a
//! failed source with exponential backoff.

use super::channels::{FrameArrival, Newest};
use super::stage::{warn, StageEnv, StageReport};
use super::POLL;
use crate::hw::camera::{CameraError, Frame, FrameSource};
use crate::runlog::sink::{event, Sink};
use crate::runtime::PipelineError;
use crate::time::Stamped;

/// First and largest pause before reopening a camera that failed, s (pipeline clock).
const CAMERA_BACKOFF: (f64, f64) = (0.2, 3.0);

/// What the camera stage is given.
pub(super) struct CameraLoop<'a> {
    /// Clock, shutdown, faults.
    pub env: StageEnv<'a>,
    /// To the detector (the newest frames kept).
    pub frames: Newest<Stamped<Frame>>,
    /// Where each frame's arrival is noted for the EKF's stall watch.
    pub arrival: &'a FrameArrival,
}

/// The camera stage: frames from the source `open` gives until the run ends or the
/// source does.
pub(super) fn camera_loop(
    ctx: &CameraLoop<'_>,
    mut open: Box<dyn FnMut() -> Result<Box<dyn FrameSource>, CameraError> + Send>,
    sink: &mut dyn Sink,
) -> Result<StageReport, PipelineError> {
    let CameraLoop {
        env: StageEnv {
            tb,
            shutdown,
            faults,
        },
        frames,
        arrival,
    } = ctx;
    let mut rep = StageReport::default();
    let mut source: Option<Box<dyn FrameSource>> = None;
    let mut backoff = CAMERA_BACKOFF.0;
    let mut last_stamp = f64::NEG_INFINITY;
    while !shutdown.requested() {
        faults.check("camera", tb.now())?;
        let src = match source.as_mut() {
            Some(s) => s,
            None => match open() {
                Ok(s) => {
                    backoff = CAMERA_BACKOFF.0;
                    source.insert(s)
                }
                Err(e) => {
                    rep.count("camera_open_failures");
                    sink.put(warn(tb.now(), &format!("{e}; retrying in {backoff:.1} s")));
                    let until = tb.now() + backoff;
                    while !shutdown.requested() && tb.now() < until {
                        std::thread::sleep(tb.wall_until(until).min(POLL));
                    }
                    backoff = (backoff * 2.0).min(CAMERA_BACKOFF.1);
                    continue;
                }
            },
        };
        match src.next_frame() {
            Ok(Some(f)) => {
                if f.stamp.is_nan() || f.stamp <= last_stamp {
                    rep.count("frames_bad_stamp");
                    continue;
                }
                last_stamp = f.stamp;
                arrival.set(tb.now());
                rep.count("frames");
                frames.push(f);
            }
            Ok(None) => {
                sink.put(event(tb.now(), "camera: end of the frame source"));
                break;
            }
            Err(e @ (CameraError::Timeout { .. } | CameraError::Stalled { .. })) => {
                rep.count("camera_stalls");
                sink.put(warn(tb.now(), &e.to_string()));
            }
            Err(e @ CameraError::BadFrame { .. }) => {
                rep.count("camera_bad_frames");
                tracing::warn!("{e}");
            }
            Err(e) => {
                rep.count("camera_errors");
                sink.put(warn(tb.now(), &format!("{e}; reopening")));
                source = None;
            }
        }
    }
    Ok(rep)
}
