//! Time: the injected `Clock` (monotonic on the robot, stepped in simulation) and
//! `Stamped<T>`, the envelope every message travels in.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Instant;

/// A point in time in seconds since the clock's epoch (the start of the process for
/// the monotonic clock, 0 for the simulated one). `f64` seconds keep the EKF maths
/// simple and stay exact to well under a microsecond for runs of days.
pub type Time = f64;

/// A source of "now". Stages never read the clock themselves: the pipeline reads it
/// and passes `now` in, so the same stages run in simulated lock-step and in real time.
pub trait Clock: Send + Sync {
    /// The current time, seconds since this clock's epoch; never decreases.
    fn now(&self) -> Time;
}

/// Wall-clock monotonic time since the clock was created.
#[derive(Debug, Clone)]
pub struct MonotonicClock {
    /// The instant taken as t = 0.
    epoch: Instant,
}

impl MonotonicClock {
    /// A clock whose epoch is now.
    pub fn new() -> Self {
        Self {
            epoch: Instant::now(),
        }
    }

    /// The `Instant` this clock calls t = 0, so device timestamps can be mapped onto it.
    pub fn epoch(&self) -> Instant {
        self.epoch
    }
}

impl Default for MonotonicClock {
    fn default() -> Self {
        Self::new()
    }
}

impl Clock for MonotonicClock {
    fn now(&self) -> Time {
        self.epoch.elapsed().as_secs_f64()
    }
}

/// Simulated time: it advances only when the simulation steps it. Cheap to clone;
/// every clone sees the same time. Stored as integer nanoseconds so stepping by a
/// fixed dt never accumulates rounding error (determinism across runs).
#[derive(Debug, Clone, Default)]
pub struct SimClock {
    /// Nanoseconds since the simulation's start.
    nanos: Arc<AtomicU64>,
}

impl SimClock {
    /// A simulated clock at t = 0.
    pub fn new() -> Self {
        Self::default()
    }

    /// Advance by `dt` seconds (negative or non-finite steps are ignored: time never
    /// runs backwards).
    pub fn advance(&self, dt: f64) {
        if dt.is_finite() && dt > 0.0 {
            let step = (dt * 1e9).round() as u64;
            self.nanos.fetch_add(step, Ordering::SeqCst);
        }
    }

    /// Advance by an exact number of nanoseconds.
    pub fn advance_nanos(&self, step: u64) {
        self.nanos.fetch_add(step, Ordering::SeqCst);
    }

    /// Jump to `t` if it is later than now.
    pub fn set(&self, t: Time) {
        if t.is_finite() && t >= 0.0 {
            let target = (t * 1e9).round() as u64;
            self.nanos.fetch_max(target, Ordering::SeqCst);
        }
    }

    /// Nanoseconds since the start.
    pub fn nanos(&self) -> u64 {
        self.nanos.load(Ordering::SeqCst)
    }
}

impl Clock for SimClock {
    fn now(&self) -> Time {
        self.nanos() as f64 * 1e-9
    }
}

/// A value with the time its data was valid (for a camera frame: the capture time).
/// Set once at the source and never re-stamped, so latency stays visible downstream.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stamped<T> {
    /// When the data was valid, seconds on the pipeline's clock.
    pub stamp: Time,
    /// The payload.
    pub value: T,
}

impl<T> Stamped<T> {
    /// Wrap `value`, valid at `stamp`.
    pub fn new(stamp: Time, value: T) -> Self {
        Self { stamp, value }
    }

    /// Transform the payload, keeping the stamp.
    pub fn map<U>(self, f: impl FnOnce(T) -> U) -> Stamped<U> {
        Stamped {
            stamp: self.stamp,
            value: f(self.value),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sim_clock_advances_only_when_stepped() {
        let c = SimClock::new();
        assert_eq!(c.now(), 0.0);
        let c2 = c.clone();
        c.advance(0.005);
        assert!((c2.now() - 0.005).abs() < 1e-12);
        c.advance(-1.0);
        c.advance(f64::NAN);
        assert!((c.now() - 0.005).abs() < 1e-12);
        c.set(0.001);
        assert!((c.now() - 0.005).abs() < 1e-12, "set never goes back");
        c.set(2.0);
        assert_eq!(c.now(), 2.0);
    }

    #[test]
    fn fixed_steps_do_not_accumulate_error() {
        let c = SimClock::new();
        for _ in 0..200_000 {
            c.advance(0.005);
        }
        assert_eq!(c.nanos(), 1_000_000_000_000);
    }

    #[test]
    fn monotonic_clock_never_decreases() {
        let c = MonotonicClock::new();
        let a = c.now();
        let b = c.now();
        assert!(b >= a && a >= 0.0);
    }

    #[test]
    fn stamped_map_keeps_stamp() {
        let s = Stamped::new(1.5, 2).map(|v| v * 3);
        assert_eq!(s, Stamped::new(1.5, 6));
    }
}
