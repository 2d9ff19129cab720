//! The EKF stage: at a fixed rate, apply the follower's controls, then the
//! detections, then predict to now; the only writer of the `Command`, `Detections`
//! and `Estimate` records, in the order it applied them (what `roomba replay`
//! re-applies).

use super::channels::{EstimateMsg, FrameArrival, Newest};
use super::stage::{warn, StageEnv, StageReport};
use crate::msg::{TagDetections, Twist};
use crate::runlog::sink::{landmarks_record, Sink};
use crate::runlog::Record;
use crate::runtime::stages::{CameraWatch, EstimatorStage};
use crate::runtime::state::StateBuffer;
use crate::runtime::stats::LoopStats;
use crate::runtime::PipelineError;
use crate::time::{Stamped, Time};
use crossbeam_channel::Receiver;

/// How often the EKF logs the landmark map, s.
const LANDMARK_LOG_PERIOD: f64 = 1.0;

/// What the EKF stage is given.
pub(super) struct EkfLoop<'a> {
    /// Clock, shutdown, faults.
    pub env: StageEnv<'a>,
    /// The loop period, s.
    pub period: f64,
    /// The estimator's start time, s (the first tick is one period after it).
    pub t0: Time,
    /// The camera's configured frame period, s (the stall watch's floor; it measures
    /// the delivered rate).
    pub frame_period: f64,
    /// The newest frame arrival, for the stall watch.
    pub arrival: &'a FrameArrival,
    /// The follower's expected twists. Owned so that it hangs up when this stage
    /// ends, which ends the follower.
    pub controls: Receiver<Stamped<Twist>>,
    /// From the detector (or the simulator in fast mode).
    pub detections: Receiver<Stamped<TagDetections>>,
    /// The shared state buffer every estimate goes into.
    pub state: StateBuffer,
    /// To the follower (only the newest kept).
    pub estimates: Newest<EstimateMsg>,
}

/// The EKF stage: one tick per period until the run ends.
pub(super) fn ekf_loop(
    ctx: &EkfLoop<'_>,
    ekf: &mut EstimatorStage,
    sink: &mut dyn Sink,
) -> Result<StageReport, PipelineError> {
    let EkfLoop {
        env: StageEnv {
            tb,
            shutdown,
            faults,
        },
        period,
        t0,
        frame_period,
        arrival,
        controls,
        detections,
        state,
        estimates,
    } = ctx;
    let (period, t0) = (*period, *t0);
    let mut loops = LoopStats::new("ekf", period);
    let mut next = t0;
    let mut landmarks_at = t0;
    let mut last_t = t0;
    let mut watch = CameraWatch::new(*frame_period);
    while !shutdown.requested() {
        next += period;
        tb.sleep_until(next);
        let t = tb.now();
        // A simulator running behind its pacer has not moved time on.
        if t <= last_t {
            continue;
        }
        last_t = t;
        faults.check("ekf", t)?;
        loops.tick(t, next);
        for c in controls.try_iter() {
            ekf.control(c.stamp, c.value)?;
            sink.put(Record::Command {
                t: c.stamp,
                twist: c.value,
            });
        }
        for d in detections.try_iter() {
            ekf.detections(&d)?;
            sink.put(Record::Detections {
                t_capture: d.stamp,
                t_arrival: t,
                frame_seq: d.value.frame_seq,
                tags: d.value.tags.clone(),
            });
            if let Some(e) = ekf.take_relocalization() {
                tracing::warn!("{e}");
                sink.put(warn(t, &e));
            }
        }
        if let Some(a) = arrival.get() {
            watch.frames(a, arrival.count());
        }
        if let Some(e) = watch.check(t) {
            tracing::warn!("{e}");
            sink.put(warn(t, &e));
        }
        let estimate = ekf.tick(t)?;
        state.push(t, estimate);
        sink.put(Record::Estimate { t, estimate });
        estimates.push(EstimateMsg {
            t,
            estimate,
            fixed: ekf.fixed(),
            camera_ok: watch.ok(),
        });
        if t - landmarks_at >= LANDMARK_LOG_PERIOD {
            landmarks_at = t;
            sink.put(landmarks_record(t, ekf.estimator()));
        }
    }
    let t = tb.now();
    sink.put(landmarks_record(t, ekf.estimator()));
    let c = *ekf.estimator().counters();
    let mut rep = StageReport {
        loops: Some(loops),
        learnt: Some(ekf.estimator().learnt()),
        ..StageReport::default()
    };
    rep.counters.insert("measurements_applied", c.applied);
    rep.counters.insert("landmarks_initialized", c.initialized);
    rep.counters.insert("measurements_gated", c.gated);
    rep.counters.insert(
        "measurements_rejected",
        c.rejected_nan + c.rejected_invalid + c.unknown_tag + c.too_old + c.too_new,
    );
    Ok(rep)
}
