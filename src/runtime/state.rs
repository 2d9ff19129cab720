//! The shared timestamped state buffer: the EKF writes its estimates, any stage (the
//! follower, the recorder, the progress display) asks for the pose at a time. A cheap
//! clone handle over one lock held only for a push or a lookup.

use crate::msg::PoseEstimate;
use crate::time::Time;
use std::collections::VecDeque;
use std::sync::{Arc, RwLock};

/// Estimates of the last `window` seconds.
#[derive(Debug, Clone)]
pub struct StateBuffer {
    /// `(time, estimate)`, oldest first.
    inner: Arc<RwLock<VecDeque<(Time, PoseEstimate)>>>,
    /// How long estimates are kept, s.
    window: f64,
}

impl StateBuffer {
    /// A buffer keeping `window` seconds.
    pub fn new(window: f64) -> Self {
        Self {
            inner: Arc::new(RwLock::new(VecDeque::new())),
            window,
        }
    }

    /// Add the estimate at `t` (times must increase; an older one is ignored).
    pub fn push(&self, t: Time, e: PoseEstimate) {
        let mut g = match self.inner.write() {
            Ok(g) => g,
            Err(p) => p.into_inner(),
        };
        if g.back().is_some_and(|(tb, _)| *tb >= t) {
            return;
        }
        g.push_back((t, e));
        while g.front().is_some_and(|(tf, _)| t - *tf > self.window) {
            g.pop_front();
        }
    }

    /// The newest estimate.
    pub fn latest(&self) -> Option<(Time, PoseEstimate)> {
        let g = match self.inner.read() {
            Ok(g) => g,
            Err(p) => p.into_inner(),
        };
        g.back().copied()
    }

    /// The estimate valid at `t`: the newest at or before it, `None` before the window.
    pub fn at(&self, t: Time) -> Option<(Time, PoseEstimate)> {
        let g = match self.inner.read() {
            Ok(g) => g,
            Err(p) => p.into_inner(),
        };
        let k = g.partition_point(|(ts, _)| *ts <= t);
        if k == 0 {
            None
        } else {
            Some(g[k - 1])
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Pose2;
    use nalgebra::Matrix3;

    fn e(x: f64) -> PoseEstimate {
        PoseEstimate {
            pose: Pose2::new(x, 0.0, 0.0),
            cov: Matrix3::identity(),
        }
    }

    #[test]
    fn keeps_the_window_and_answers_by_time() {
        let b = StateBuffer::new(1.0);
        for k in 0..30 {
            b.push(k as f64 * 0.1, e(k as f64));
        }
        b.push(0.5, e(-1.0));
        let (t, last) = b.latest().unwrap();
        assert!((t - 2.9).abs() < 1e-12 && last.pose.x == 29.0);
        assert_eq!(b.at(2.55).unwrap().1.pose.x, 25.0);
        assert!(b.at(1.0).is_none());
        let c = b.clone();
        c.push(3.0, e(30.0));
        assert_eq!(b.latest().unwrap().1.pose.x, 30.0);
    }
}
