//! The detector stage: AprilTag detection on each camera frame, and the downsampled
//! frames the run log keeps.

use super::channels::Newest;
use super::stage::{StageEnv, StageReport};
use super::POLL;
use crate::config::Config;
use crate::hw::camera::Frame;
use crate::msg::TagDetections;
use crate::runlog::sink::{log_frame, Sink};
use crate::runtime::PipelineError;
use crate::sim::detections::DetectionErrors;
use crate::time::Stamped;
use crate::vision::CameraModel;
use crossbeam_channel::{Receiver, RecvTimeoutError};

/// What the detector stage is given.
pub(super) struct DetectorLoop<'a> {
    /// Clock, shutdown, faults.
    pub env: StageEnv<'a>,
    /// Validated configuration (the vision stage, frame logging).
    pub config: &'a Config,
    /// The detector's intrinsics.
    pub camera: &'a CameraModel,
    /// From the camera.
    pub frames: Receiver<Stamped<Frame>>,
    /// To the EKF (the newest detections kept).
    pub detections: Newest<Stamped<TagDetections>>,
    /// In simulation, the simulated detector's errors added to what it found.
    pub errors: Option<DetectionErrors>,
}

/// The detector stage: detect on every frame until the run ends; a frame the
/// detector fails on is counted, not fatal.
pub(super) fn detector_loop(
    ctx: &DetectorLoop<'_>,
    sink: &mut dyn Sink,
) -> Result<StageReport, PipelineError> {
    let DetectorLoop {
        env: StageEnv {
            tb,
            shutdown,
            faults,
        },
        config,
        camera,
        frames,
        detections,
        errors,
    } = ctx;
    let p = &config.pipeline;
    let mut vision = config.vision_stage(camera)?;
    let mut rep = StageReport::default();
    loop {
        faults.check("detector", tb.now())?;
        match frames.recv_timeout(POLL) {
            Ok(f) => {
                log_frame(sink, p, f.value.seq, f.stamp, &f.value.image);
                match vision.process(f.stamp, f.value.seq, &f.value.image) {
                    Ok(mut d) => {
                        if let Some(e) = errors {
                            e.apply(d.value.frame_seq, &mut d.value.tags)?;
                        }
                        detections.push(d)
                    }
                    Err(e) => {
                        rep.count("detector_errors");
                        tracing::warn!("detector: frame {}: {e}", f.value.seq);
                    }
                }
            }
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => break,
        }
        if shutdown.requested() {
            break;
        }
    }
    Ok(rep)
}
