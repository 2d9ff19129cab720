//! What passes between the threaded stages: the newest-kept sensor queue (`Newest`),
//! the blocking send of a backpressure edge, the frame-arrival cell the stall watch
//! reads, and the named messages the channels carry.

use super::shutdown::Shutdown;
use super::POLL;
use crate::msg::PoseEstimate;
use crate::time::Time;
use crossbeam_channel::{bounded, Receiver, SendTimeoutError, Sender};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

/// A bounded sensor queue that keeps the newest items: a push into a full queue drops
/// the oldest item and counts it.
pub struct Newest<T> {
    /// Producer side.
    tx: Sender<T>,
    /// Held so the producer can evict the oldest item.
    rx: Receiver<T>,
    /// Items dropped.
    dropped: Arc<AtomicU64>,
}

impl<T> Clone for Newest<T> {
    fn clone(&self) -> Self {
        Self {
            tx: self.tx.clone(),
            rx: self.rx.clone(),
            dropped: self.dropped.clone(),
        }
    }
}

impl<T> Newest<T> {
    /// A queue of `capacity` (>= 1).
    pub fn new(capacity: usize) -> (Self, Receiver<T>) {
        let (tx, rx) = bounded(capacity.max(1));
        (
            Self {
                tx,
                rx: rx.clone(),
                dropped: Arc::new(AtomicU64::new(0)),
            },
            rx,
        )
    }

    /// Push, evicting the oldest when full.
    pub fn push(&self, v: T) {
        let mut v = v;
        loop {
            match self.tx.try_send(v) {
                Ok(()) => return,
                Err(crossbeam_channel::TrySendError::Full(back)) => {
                    if self.rx.try_recv().is_ok() {
                        self.dropped.fetch_add(1, Ordering::Relaxed);
                    }
                    v = back;
                }
                Err(crossbeam_channel::TrySendError::Disconnected(_)) => return,
            }
        }
    }

    /// Items dropped so far.
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }
}

/// Send on a backpressure edge: block while the queue is full, but give up when the
/// run is ending. Returns false when the item was not delivered.
pub(super) fn send_blocking<T>(tx: &Sender<T>, v: T, shutdown: &Shutdown) -> bool {
    let mut v = v;
    loop {
        match tx.send_timeout(v, POLL) {
            Ok(()) => return true,
            Err(SendTimeoutError::Timeout(back)) => {
                if shutdown.requested() {
                    return false;
                }
                v = back;
            }
            Err(SendTimeoutError::Disconnected(_)) => return false,
        }
    }
}

/// The arrival time (pipeline clock, ns) of the newest camera frame and the frames
/// counted so far: written by the camera stage (or the simulator in fast mode), read
/// by the EKF's stall watch (which measures the delivered rate from them).
#[derive(Debug, Clone, Default)]
pub struct FrameArrival(Arc<AtomicU64>, Arc<AtomicU64>);

impl FrameArrival {
    /// A frame arrived at `t`.
    pub fn set(&self, t: Time) {
        if t.is_finite() && t >= 0.0 {
            self.0.fetch_max((t * 1e9).round() as u64, Ordering::SeqCst);
            self.1.fetch_add(1, Ordering::SeqCst);
        }
    }
    /// Frames counted so far.
    pub fn count(&self) -> u64 {
        self.1.load(Ordering::SeqCst)
    }
    /// The newest arrival, `None` before the first frame.
    pub fn get(&self) -> Option<Time> {
        match self.0.load(Ordering::SeqCst) {
            0 => None,
            n => Some(n as f64 * 1e-9),
        }
    }
}

/// What the EKF hands the follower every tick (the estimates queue keeps only the
/// newest: the follower steps on the freshest state, never a backlog).
#[derive(Debug, Clone, Copy)]
pub(super) struct EstimateMsg {
    /// The EKF tick the estimate is for, s (pipeline clock).
    pub t: Time,
    /// The pose estimate at `t`.
    pub estimate: PoseEstimate,
    /// A tag has localized the robot (until then the follower holds still).
    pub fixed: bool,
    /// The camera is delivering frames (the stall watch's verdict; the follower holds
    /// still while blind).
    pub camera_ok: bool,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn newest_queue_drops_the_oldest_and_counts() {
        let (q, rx) = Newest::new(2);
        for k in 0..5 {
            q.push(k);
        }
        assert_eq!(q.dropped(), 3);
        assert_eq!(rx.try_iter().collect::<Vec<_>>(), vec![3, 4]);
    }
}
