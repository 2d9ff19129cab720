//! The run folder shared by `roomba run` and `roomba sim`: where the run log goes
//! (`--out DIR` or `runs/<timestamp>/`), the log's streaming sink, and the report and
//! printed figures once the run has ended; and the live view (`--live`) beside the log.

use crate::config::Config;
use crate::metrics::summary::RunSummary;
use crate::report::write_report;
use crate::runlog::sink::LogSink;
use crate::runlog::{new_run_dir, read_run_log, RunLogOptions, RunLogWriter, RUN_LOG_FILE};
use crate::runtime::live::LiveSink;
use crate::runtime::stats::PipelineStats;
use anyhow::Context;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::SystemTime;

/// The live view on `addr` (none without), its URL printed on stderr once it serves.
/// Call before anything moves: an address that cannot be served is an error.
pub fn start_live(addr: Option<SocketAddr>, cfg: &Config) -> anyhow::Result<Option<LiveSink>> {
    let Some(addr) = addr else {
        return Ok(None);
    };
    let live = LiveSink::start(addr, cfg)?;
    eprintln!("live view: {} (open it in Foxglove)", live.url());
    Ok(Some(live))
}

/// A run's folder and log file.
pub struct RunFolder {
    /// `run.mcap` inside the folder.
    pub log_path: PathBuf,
    /// The folder (pictures and summary.json go here).
    pub dir: PathBuf,
}

impl RunFolder {
    /// `out`, created if needed, or a new `runs/<timestamp>` for a run started at
    /// `started`.
    pub fn create(out: Option<&Path>, started: SystemTime) -> anyhow::Result<RunFolder> {
        let log_path = match out {
            Some(dir) => {
                std::fs::create_dir_all(dir)
                    .with_context(|| format!("{}: cannot create the run folder", dir.display()))?;
                dir.join(RUN_LOG_FILE)
            }
            None => new_run_dir(Path::new("runs"), started)?,
        };
        let dir = log_path
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_else(|| PathBuf::from("."));
        Ok(RunFolder { log_path, dir })
    }

    /// The streaming sink over a new log in this folder.
    pub fn sink(&self) -> anyhow::Result<LogSink> {
        Ok(LogSink::new(RunLogWriter::create(
            &self.log_path,
            RunLogOptions::default(),
        )?))
    }

    /// Close the log, write the report from it, print the summary (JSON or the table
    /// with the pipeline's statistics and `extra` lines); returns the summary.
    pub fn finish(
        &self,
        sink: LogSink,
        json: bool,
        stats: Option<&PipelineStats>,
        extra: &[String],
    ) -> anyhow::Result<RunSummary> {
        if let Err((e, lost)) = sink.finish() {
            anyhow::bail!("{e} ({lost} records after it were not stored)");
        }
        let (summary, _) = write_report(&read_run_log(&self.log_path)?, &self.dir)?;
        if json {
            println!("{}", serde_json::to_string(&summary)?);
        } else {
            print!("{}", summary.table());
            for line in stats.map(PipelineStats::lines).unwrap_or_default() {
                println!("{line}");
            }
            for line in extra {
                println!("{line}");
            }
            println!("run folder             {}", self.dir.display());
        }
        Ok(summary)
    }
}
