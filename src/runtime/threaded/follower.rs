//! The follower stage: one control step per estimate; wheel commands to the driver,
//! the expected twist back to the EKF, progress to the log and the live status.

use super::channels::{send_blocking, EstimateMsg};
use super::stage::{StageEnv, StageReport};
use super::supervisor::LiveStatus;
use super::POLL;
use crate::msg::{Twist, WheelPwm};
use crate::runlog::sink::{event, Sink};
use crate::runlog::Record;
use crate::runtime::stages::ControlStage;
use crate::runtime::stats::LoopStats;
use crate::runtime::PipelineError;
use crate::time::Stamped;
use crossbeam_channel::{Receiver, RecvTimeoutError, Sender};
use std::sync::Mutex;

/// What the follower stage is given. The senders are owned so that they hang up when
/// this stage ends: the driver then leaves its loop and sends its stop frames.
pub(super) struct FollowerLoop<'a> {
    /// Clock, shutdown, faults.
    pub env: StageEnv<'a>,
    /// The control period, s (the loop statistics' unit).
    pub period: f64,
    /// From the EKF.
    pub estimates: Receiver<EstimateMsg>,
    /// To the driver (backpressure).
    pub commands: Sender<Stamped<WheelPwm>>,
    /// The twist each command is expected to produce, to the EKF (backpressure).
    pub controls: Sender<Stamped<Twist>>,
    /// What the supervisor shows.
    pub live: &'a Mutex<LiveStatus>,
}

/// The follower stage: step on every estimate until the plan ends, the run ends or a
/// neighbour hangs up.
pub(super) fn follower_loop(
    ctx: &FollowerLoop<'_>,
    control: &mut ControlStage,
    sink: &mut dyn Sink,
) -> Result<StageReport, PipelineError> {
    let FollowerLoop {
        env: StageEnv {
            tb,
            shutdown,
            faults,
        },
        period,
        estimates,
        commands,
        controls,
        live,
    } = ctx;
    let mut loops = LoopStats::new("follower", *period);
    let mut last_reached = usize::MAX;
    while !shutdown.requested() {
        let EstimateMsg {
            t,
            estimate,
            fixed,
            camera_ok,
        } = match estimates.recv_timeout(POLL) {
            Ok(e) => e,
            Err(RecvTimeoutError::Timeout) => continue,
            Err(RecvTimeoutError::Disconnected) => break,
        };
        loops.tick(tb.now(), t);
        faults.check("follower", t)?;
        let step = control.step(t, &estimate, fixed, camera_ok);
        for e in &step.events {
            sink.put(event(t, e));
        }
        if step.reached != last_reached {
            last_reached = step.reached;
            sink.put(Record::Progress {
                t,
                index: step.reached.min(step.total),
                total: step.total,
                remaining_m: if step.remaining.is_finite() {
                    step.remaining
                } else {
                    0.0
                },
            });
        }
        if let Ok(mut g) = live.lock() {
            *g = LiveStatus {
                t,
                reached: step.reached,
                total: step.total,
                eta: step.eta,
                remaining: step.remaining,
                sigma: estimate.position_sigma(),
                pose: estimate.pose,
                localized: fixed,
            };
        }
        if let Some(end) = step.end {
            shutdown.request(end);
            break;
        }
        // A command the driver did not get is not reported to the EKF either.
        if !send_blocking(commands, Stamped::new(t, step.cmd.pwm), shutdown)
            || !send_blocking(controls, Stamped::new(t, step.cmd.expected), shutdown)
        {
            break;
        }
    }
    Ok(StageReport {
        loops: Some(loops),
        ..StageReport::default()
    })
}
