//! The run's timing statistics: capture-to-EKF latency, loop periods and jitter per
//! periodic stage, queue drops and stage counters; printed at the end and logged as
//! the run's final `stats` record.

use crate::estimation::Learnt;
use crate::time::Time;
use serde::Serialize;
use std::collections::BTreeMap;

/// A series of samples (s) with percentiles.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Series {
    /// The samples.
    v: Vec<f64>,
}

impl Series {
    /// Add a sample (non-finite ones are ignored).
    pub fn push(&mut self, x: f64) {
        if x.is_finite() {
            self.v.push(x);
        }
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.v.len()
    }

    /// True without samples.
    pub fn is_empty(&self) -> bool {
        self.v.is_empty()
    }

    /// The `q` quantile (nearest rank), `None` without samples.
    pub fn quantile(&self, q: f64) -> Option<f64> {
        if self.v.is_empty() {
            return None;
        }
        let mut s = self.v.clone();
        s.sort_by(f64::total_cmp);
        let k = ((s.len() - 1) as f64 * q.clamp(0.0, 1.0)).round() as usize;
        Some(s[k])
    }

    /// Largest sample.
    pub fn max(&self) -> Option<f64> {
        self.v.iter().copied().reduce(f64::max)
    }
}

/// Periods and lateness of one periodic stage.
#[derive(Debug, Clone, PartialEq)]
pub struct LoopStats {
    /// Stage name.
    name: &'static str,
    /// The period it aims for, s.
    nominal: f64,
    /// Time between consecutive iterations, s.
    periods: Series,
    /// How late each iteration started against its deadline, s.
    late: Series,
    /// Previous iteration's start.
    last: Option<Time>,
}

impl LoopStats {
    /// Statistics for a loop meant to run every `nominal` s.
    pub fn new(name: &'static str, nominal: f64) -> Self {
        Self {
            name,
            nominal,
            periods: Series::default(),
            late: Series::default(),
            last: None,
        }
    }

    /// An iteration started at `now` for the deadline `due`.
    pub fn tick(&mut self, now: Time, due: Time) {
        if let Some(l) = self.last {
            self.periods.push(now - l);
        }
        self.last = Some(now);
        self.late.push((now - due).max(0.0));
    }

    /// The figures.
    pub fn summary(&self) -> LoopSummary {
        let ms = |x: Option<f64>| x.map_or(f64::NAN, |v| v * 1e3);
        let jitter = {
            let mut dev = Series::default();
            for p in &self.periods.v {
                dev.push((p - self.nominal).abs());
            }
            dev
        };
        LoopSummary {
            name: self.name.to_string(),
            iterations: self.periods.len() as u64 + u64::from(self.last.is_some()),
            nominal_ms: self.nominal * 1e3,
            period_p50_ms: ms(self.periods.quantile(0.5)),
            period_p99_ms: ms(self.periods.quantile(0.99)),
            period_max_ms: ms(self.periods.max()),
            jitter_p99_ms: ms(jitter.quantile(0.99)),
            late_p99_ms: ms(self.late.quantile(0.99)),
        }
    }
}

/// One loop's figures, ms.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LoopSummary {
    /// Stage.
    pub name: String,
    /// Iterations run.
    pub iterations: u64,
    /// Intended period.
    pub nominal_ms: f64,
    /// Median period.
    pub period_p50_ms: f64,
    /// 99th percentile period.
    pub period_p99_ms: f64,
    /// Longest period.
    pub period_max_ms: f64,
    /// 99th percentile of |period - nominal|.
    pub jitter_p99_ms: f64,
    /// 99th percentile of the start's lateness against its deadline.
    pub late_p99_ms: f64,
}

/// Everything the pipeline measured about itself.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct PipelineStats {
    /// Periodic loops.
    pub loops: Vec<LoopSummary>,
    /// Items dropped by each newest-kept queue.
    pub drops: BTreeMap<String, u64>,
    /// Stage counters, `stage.counter`.
    pub counters: BTreeMap<String, u64>,
    /// Fraction of captured frames the frame queue dropped.
    pub frame_drop_fraction: Option<f64>,
    /// Every figure within the configured bounds (`[pipeline] max_period_p99`,
    /// `max_frame_drop_fraction`).
    pub bounds_ok: bool,
    /// What exceeded its bound.
    pub violations: Vec<String>,
    /// What the filter learnt of the robot and the camera.
    pub learnt: Learnt,
}

impl PipelineStats {
    /// Judge the figures against the bounds; fills `bounds_ok` and `violations`.
    pub fn check_bounds(&mut self, max_period_p99: f64, max_frame_drop_fraction: f64) {
        self.violations.clear();
        for l in &self.loops {
            if l.period_p99_ms > max_period_p99 * 1e3 {
                self.violations.push(format!(
                    "{} loop period p99 {:.1} ms exceeds the bound {:.1} ms",
                    l.name,
                    l.period_p99_ms,
                    max_period_p99 * 1e3
                ));
            }
        }
        let frames = self.counters.get("camera.frames").copied().unwrap_or(0);
        let dropped = self.drops.get("frames").copied().unwrap_or(0);
        self.frame_drop_fraction = (frames > 0).then(|| dropped as f64 / frames as f64);
        if let Some(f) = self.frame_drop_fraction {
            if f > max_frame_drop_fraction {
                self.violations.push(format!(
                    "{:.1} % of frames dropped, bound {:.1} %",
                    100.0 * f,
                    100.0 * max_frame_drop_fraction
                ));
            }
        }
        self.bounds_ok = self.violations.is_empty();
    }

    /// The printed table.
    pub fn lines(&self) -> Vec<String> {
        let mut out = Vec::new();
        for l in &self.loops {
            out.push(format!(
                "loop {:<13} {} runs, period p50 {:.1} / p99 {:.1} / max {:.1} ms (nominal {:.1}), jitter p99 {:.1} ms",
                l.name,
                l.iterations,
                l.period_p50_ms,
                l.period_p99_ms,
                l.period_max_ms,
                l.nominal_ms,
                l.jitter_p99_ms
            ));
        }
        let drops: Vec<String> = self.drops.iter().map(|(k, v)| format!("{k} {v}")).collect();
        out.push(format!("dropped            {}", drops.join(", ")));
        for v in &self.violations {
            out.push(format!("OUT OF BOUNDS      {v}"));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_and_jitter() {
        let mut l = LoopStats::new("x", 0.05);
        let mut t = 0.0;
        for k in 0..100 {
            t += if k == 50 { 0.08 } else { 0.05 };
            l.tick(t, t);
        }
        let s = l.summary();
        assert_eq!(s.iterations, 100);
        assert!((s.period_p50_ms - 50.0).abs() < 1e-6);
        assert!((s.period_max_ms - 80.0).abs() < 1e-6);
        let mut q = Series::default();
        q.push(f64::NAN);
        assert!(q.is_empty());
        assert_eq!(q.quantile(0.5), None);
    }
}
