//! `[pipeline]` config section: rates, channel capacities and the run's limits.

use crate::settings::{check, FieldError, Section};
use serde::Deserialize;

/// Added to a time limit set from the plan (first fix, settling, a slow start), s.
pub const TIME_LIMIT_SLACK: f64 = 60.0;

/// `[pipeline]` as written (every key optional).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RawPipeline {
    /// Follower and EKF output rate, Hz.
    pub control_rate: f64,
    /// Give up after this long (simulated seconds in `sim`, wall seconds in `run`);
    /// 0 sets it from the plan: `timeout_factor` times its expected duration plus a
    /// minute.
    pub timeout: f64,
    /// The time limit's multiple of the plan's expected duration (when `timeout` = 0).
    pub timeout_factor: f64,
    /// Abort when the follower has been stopped (lost localization) this long, s.
    pub stopped_abort: f64,
    /// Frames queue between camera and detector (sensor edge: newest kept).
    pub frame_queue: usize,
    /// Detections queue between detector and EKF (sensor edge: newest kept).
    pub detection_queue: usize,
    /// Commands queue between follower and motor driver (backpressure).
    pub command_queue: usize,
    /// How long the shared state buffer keeps estimates, s.
    pub state_window: f64,
    /// After the plan is done, keep simulating this long so the robot settles, s.
    pub settle: f64,
    /// Wait this long for the first localization fix before moving; 0 = forever, s.
    pub first_fix_timeout: f64,
    /// Bound on the 99th-percentile period of the EKF, follower and driver loops, s:
    /// the run reports a violation (warning event, `bounds_ok = false` in its stats).
    pub max_period_p99: f64,
    /// Bound on the fraction of camera frames the newest-kept queue may drop.
    pub max_frame_drop_fraction: f64,
    /// Log every Nth camera frame (downsampled PNG) in the run log; 0 = none.
    pub log_frame_every: u32,
    /// Width of the logged frames, px.
    pub log_frame_width: u32,
}

impl Default for RawPipeline {
    fn default() -> Self {
        Self {
            control_rate: 20.0,
            timeout: 0.0,
            timeout_factor: 3.0,
            stopped_abort: 60.0,
            frame_queue: 1,
            detection_queue: 4,
            command_queue: 8,
            state_window: 2.0,
            settle: 0.5,
            first_fix_timeout: 30.0,
            max_period_p99: 0.1,
            max_frame_drop_fraction: 0.5,
            log_frame_every: 10,
            log_frame_width: 160,
        }
    }
}

/// Validated `[pipeline]` parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct PipelineParams {
    /// Follower and EKF output rate, Hz.
    pub control_rate: f64,
    /// Run time limit, s; 0: from the plan ([`PipelineParams::time_limit`]).
    pub timeout: f64,
    /// Multiple of the plan's expected duration.
    pub timeout_factor: f64,
    /// Abort after the follower has been stopped this long, s.
    pub stopped_abort: f64,
    /// Frame queue capacity.
    pub frame_queue: usize,
    /// Detection queue capacity.
    pub detection_queue: usize,
    /// Command queue capacity.
    pub command_queue: usize,
    /// State buffer window, s.
    pub state_window: f64,
    /// Settling time after the plan, s.
    pub settle: f64,
    /// First-fix wait, s (0 = forever).
    pub first_fix_timeout: f64,
    /// Loop period p99 bound, s.
    pub max_period_p99: f64,
    /// Frame drop fraction bound.
    pub max_frame_drop_fraction: f64,
    /// Log every Nth frame; 0 = none.
    pub log_frame_every: u32,
    /// Logged frame width, px.
    pub log_frame_width: u32,
}

impl Default for PipelineParams {
    fn default() -> Self {
        // The defaults are valid by construction.
        let r = RawPipeline::default();
        PipelineParams {
            control_rate: r.control_rate,
            timeout: r.timeout,
            timeout_factor: r.timeout_factor,
            stopped_abort: r.stopped_abort,
            frame_queue: r.frame_queue,
            detection_queue: r.detection_queue,
            command_queue: r.command_queue,
            state_window: r.state_window,
            settle: r.settle,
            first_fix_timeout: r.first_fix_timeout,
            max_period_p99: r.max_period_p99,
            max_frame_drop_fraction: r.max_frame_drop_fraction,
            log_frame_every: r.log_frame_every,
            log_frame_width: r.log_frame_width,
        }
    }
}

impl PipelineParams {
    /// Control period, s.
    pub fn period(&self) -> f64 {
        1.0 / self.control_rate
    }

    /// The run's time limit for a plan expected to take `expected` s: `timeout` if set,
    /// else `timeout_factor` times the expectation plus [`TIME_LIMIT_SLACK`].
    pub fn time_limit(&self, expected: f64) -> f64 {
        if self.timeout > 0.0 {
            self.timeout
        } else {
            self.timeout_factor * expected.max(0.0) + TIME_LIMIT_SLACK
        }
    }
}

impl Section for RawPipeline {
    type Params = PipelineParams;
    fn validate(&self) -> Result<PipelineParams, FieldError> {
        let cap = |key: &str, v: usize| {
            if (1..=1024).contains(&v) {
                Ok(v)
            } else {
                Err(FieldError::new(
                    key,
                    format!("must be a queue capacity in 1..=1024, got {v}"),
                ))
            }
        };
        Ok(PipelineParams {
            control_rate: check::in_range("control_rate", self.control_rate, 1.0, 200.0, "Hz")?,
            timeout: check::non_negative("timeout", self.timeout, "s")?,
            timeout_factor: check::in_range(
                "timeout_factor",
                self.timeout_factor,
                1.0,
                100.0,
                "x",
            )?,
            stopped_abort: check::positive("stopped_abort", self.stopped_abort, "s")?,
            frame_queue: cap("frame_queue", self.frame_queue)?,
            detection_queue: cap("detection_queue", self.detection_queue)?,
            command_queue: cap("command_queue", self.command_queue)?,
            state_window: check::in_range("state_window", self.state_window, 0.1, 60.0, "s")?,
            settle: check::non_negative("settle", self.settle, "s")?,
            first_fix_timeout: check::non_negative(
                "first_fix_timeout",
                self.first_fix_timeout,
                "s",
            )?,
            max_period_p99: check::in_range(
                "max_period_p99",
                self.max_period_p99,
                0.001,
                10.0,
                "s",
            )?,
            max_frame_drop_fraction: check::in_range(
                "max_frame_drop_fraction",
                self.max_frame_drop_fraction,
                0.0,
                1.0,
                "(a fraction)",
            )?,
            log_frame_every: self.log_frame_every,
            log_frame_width: if (16..=4096).contains(&self.log_frame_width) {
                self.log_frame_width
            } else {
                return Err(FieldError::new(
                    "log_frame_width",
                    format!(
                        "must be a width in 16..=4096 px, got {}",
                        self.log_frame_width
                    ),
                ));
            },
        })
    }
}
