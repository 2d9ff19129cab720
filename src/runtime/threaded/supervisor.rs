//! The supervisor, on the runner's own thread while the stages run: the live status
//! it hands to a progress display (`LiveStatus`), and the watch that ends the run
//! when a stage thread ends on its own.

use super::shutdown::Shutdown;
use crate::geometry::Pose2;
use crate::runtime::RunOutcome;
use crate::time::Time;
use std::sync::Mutex;
use std::time::Duration;

/// How often the supervisor updates the live status (progress bar), wall s.
const STATUS_PERIOD: Duration = Duration::from_millis(100);

/// The live figures the supervisor hands to a progress display.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LiveStatus {
    /// Pipeline time, s.
    pub t: Time,
    /// Waypoints reached.
    pub reached: usize,
    /// Waypoints in the plan.
    pub total: usize,
    /// Estimated time left, s.
    pub eta: f64,
    /// Path left, m.
    pub remaining: f64,
    /// 1-sigma position uncertainty along its worst axis, m (`PoseEstimate::position_sigma`,
    /// the figure the follower gates on).
    pub sigma: f64,
    /// Latest pose estimate.
    pub pose: Pose2,
    /// A tag has localized the robot.
    pub localized: bool,
}

/// Until the run is ending: show the live status every period, and end the run when
/// `first_finished` names a stage thread that has ended (a stage that leaves while
/// the run goes on would leave the others waiting on it).
pub(super) fn supervise(
    shutdown: &Shutdown,
    live: &Mutex<LiveStatus>,
    status: &mut dyn FnMut(&LiveStatus),
    first_finished: impl Fn() -> Option<&'static str>,
) {
    while !shutdown.requested() {
        std::thread::sleep(STATUS_PERIOD);
        if let Some(name) = first_finished() {
            shutdown.request(RunOutcome::Aborted(format!(
                "{name} stage ended unexpectedly"
            )));
        }
        let st = match live.lock() {
            Ok(g) => *g,
            Err(p) => *p.into_inner(),
        };
        status(&st);
    }
}
