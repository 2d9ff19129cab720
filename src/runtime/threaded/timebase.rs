//! The clock the threaded stages run on: the `Timebase` trait and the robot's
//! `WallTime` (the simulator brings its own, see `runtime::sim_devices`).

use crate::time::Time;
use std::time::Duration;

/// The clock the stages run on and how they wait for it.
pub trait Timebase: Send + Sync {
    /// Now, s.
    fn now(&self) -> Time;
    /// Wall time until `t` is due (zero when it is).
    fn wall_until(&self, t: Time) -> Duration;
    /// Sleep until `t` is due.
    fn sleep_until(&self, t: Time) {
        let d = self.wall_until(t);
        if !d.is_zero() {
            std::thread::sleep(d);
        }
    }
}

/// The robot's clock: CLOCK_MONOTONIC since the start of the process.
#[derive(Debug, Clone, Default)]
pub struct WallTime {
    /// The clock.
    clock: crate::time::MonotonicClock,
}

impl WallTime {
    /// Stages run on `clock` (share it with the camera, which stamps with it).
    pub fn new(clock: crate::time::MonotonicClock) -> Self {
        Self { clock }
    }
}

impl Timebase for WallTime {
    fn now(&self) -> Time {
        crate::time::Clock::now(&self.clock)
    }
    fn wall_until(&self, t: Time) -> Duration {
        Duration::from_secs_f64((t - self.now()).clamp(0.0, 3600.0))
    }
}
