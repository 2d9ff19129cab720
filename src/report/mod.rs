//! Pictures from a run log: `coverage.png`, `slam.png`, `slam.gif`, `errors.png` and
//! `summary.json`, drawn from the records' figures (`metrics`).

pub mod draw;
pub mod slam;

use crate::metrics::summary::{MetricsError, RunData, RunSummary};
use crate::runlog::RunLog;
use draw::DrawError;
use std::path::{Path, PathBuf};

/// Errors building a report.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    /// The figures could not be gathered from the log.
    #[error(transparent)]
    Metrics(#[from] MetricsError),
    /// A picture could not be drawn or written.
    #[error(transparent)]
    Draw(#[from] DrawError),
    /// A file could not be written.
    #[error("{path}: {reason}")]
    Write {
        /// The file.
        path: PathBuf,
        /// Why.
        reason: String,
    },
}

/// The files a report wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct ReportFiles {
    /// Coverage map.
    pub coverage_png: PathBuf,
    /// SLAM map.
    pub slam_png: PathBuf,
    /// SLAM map over time.
    pub slam_gif: PathBuf,
    /// Pose errors and sigma over time.
    pub errors_png: PathBuf,
    /// The summary.
    pub summary_json: PathBuf,
}

/// Build the report of `log` into `out`: every picture and `summary.json`.
pub fn write_report(log: &RunLog, out: &Path) -> Result<(RunSummary, ReportFiles), ReportError> {
    let data = RunData::from_log(log)?;
    std::fs::create_dir_all(out).map_err(|e| ReportError::Write {
        path: out.to_path_buf(),
        reason: e.to_string(),
    })?;
    let map = data.coverage_map();
    let before = data.coverage_map_before_touch_up();
    let summary = data.summary_with(
        &map.summary(),
        before.as_ref().map(|m| m.summary()).as_ref(),
    );
    let files = ReportFiles {
        coverage_png: out.join("coverage.png"),
        slam_png: out.join("slam.png"),
        slam_gif: out.join("slam.gif"),
        errors_png: out.join("errors.png"),
        summary_json: out.join("summary.json"),
    };
    let truncated = if summary.truncated {
        " (TRUNCATED LOG)"
    } else {
        ""
    };
    let caption = format!(
        "coverage {:.1} % of free floor, {:.1} % of reachable ({} trajectory){truncated}",
        100.0 * summary.coverage_free,
        100.0 * summary.coverage_reachable,
        summary.trajectory
    );
    draw::coverage_png(
        &data.config.world,
        &map,
        before.as_ref(),
        &caption,
        &files.coverage_png,
    )?;
    slam::slam_png(&data, &summary, &files.slam_png)?;
    slam::slam_gif(&data, &files.slam_gif)?;
    slam::errors_png(&data, &files.errors_png)?;
    let text = serde_json::to_string_pretty(&summary).map_err(|e| ReportError::Write {
        path: files.summary_json.clone(),
        reason: e.to_string(),
    })?;
    std::fs::write(&files.summary_json, text + "\n").map_err(|e| ReportError::Write {
        path: files.summary_json.clone(),
        reason: e.to_string(),
    })?;
    Ok((summary, files))
}
