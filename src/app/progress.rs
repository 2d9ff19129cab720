//! The live progress bar of a threaded run (`roomba run`, `roomba sim --speed`):
//! waypoint k/N, floor covered so far (from the estimated poses), position sigma and
//! the time left. Drawn on stderr only when it is a terminal.

use crate::config::Config;
use crate::geometry::Pose2;
use crate::metrics::coverage::CoverageMap;
use crate::runtime::threaded::LiveStatus;
use crate::runtime::RunOutcome;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// The bar and the coverage map it measures with.
pub struct ProgressDisplay {
    /// The bar (hidden when stderr is not a terminal or display is off).
    bar: ProgressBar,
    /// Floor covered by the estimated footprint so far.
    coverage: CoverageMap,
    /// The previous pose added to the map.
    last: Option<Pose2>,
    /// Updates since the last coverage summary (the summary scans the whole grid).
    since_summary: u32,
    /// Last covered fraction of the reachable floor.
    covered: f64,
}

/// Coverage is re-summarised every this many updates (~1 s at the 100 ms status rate).
const SUMMARY_EVERY: u32 = 10;

impl ProgressDisplay {
    /// A display for a run of `cfg`'s world; `enabled = false` hides it.
    pub fn new(enabled: bool, cfg: &Config) -> Self {
        let bar = ProgressBar::with_draw_target(
            Some(0),
            if enabled {
                ProgressDrawTarget::stderr()
            } else {
                ProgressDrawTarget::hidden()
            },
        );
        let style =
            ProgressStyle::with_template("{spinner} [{bar:30}] waypoint {pos}/{len}  {msg}")
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("=> ");
        bar.set_style(style);
        Self {
            bar,
            coverage: CoverageMap::new(
                &cfg.world,
                &cfg.robot,
                cfg.robot.radius + cfg.planner.margin,
                cfg.coverage.cell.max(0.02),
                None,
            ),
            last: None,
            since_summary: SUMMARY_EVERY,
            covered: 0.0,
        }
    }

    /// Show `s`.
    pub fn update(&mut self, s: &LiveStatus) {
        self.bar.set_length(s.total as u64);
        self.bar.set_position(s.reached as u64);
        if s.localized {
            let pair: Vec<Pose2> = self.last.into_iter().chain([s.pose]).collect();
            self.coverage.add_trajectory(&pair);
            self.last = Some(s.pose);
        }
        self.since_summary += 1;
        if self.since_summary >= SUMMARY_EVERY {
            self.since_summary = 0;
            self.covered = self.coverage.summary().coverage_reachable;
        }
        let eta = if s.eta.is_finite() {
            format!("{:.0} s", s.eta)
        } else {
            "-".into()
        };
        let msg = if s.localized {
            format!(
                "covered {:.1} %  sigma {:.1} cm  ETA {eta}",
                100.0 * self.covered,
                100.0 * s.sigma
            )
        } else {
            "waiting for the first tag".into()
        };
        self.bar.set_message(msg);
    }

    /// Leave the bar with the outcome.
    pub fn finish(&self, outcome: &RunOutcome) {
        self.bar.finish_with_message(format!("{outcome}"));
    }
}
