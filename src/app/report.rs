//! `roomba report RUN`: read a run log, write its pictures and summary, print the table
//! (or the summary as JSON).

use crate::report::write_report;
use crate::runlog::read_run_log;
use std::path::PathBuf;
use std::process::ExitCode;

/// Arguments of `roomba report`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// A run directory (`runs/<timestamp>`) or its `run.mcap`.
    pub run: PathBuf,
    /// Where to write the pictures and summary.json (default: the run's directory).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Print the summary as JSON instead of the table.
    #[arg(long)]
    pub json: bool,
}

/// Run `roomba report`.
pub fn run(args: &Args) -> anyhow::Result<ExitCode> {
    let log = read_run_log(&args.run)?;
    let out = match &args.out {
        Some(o) => o.clone(),
        None => log
            .path
            .parent()
            .map(|p| p.to_path_buf())
            .unwrap_or_else(|| PathBuf::from(".")),
    };
    if let Some(reason) = &log.truncated {
        eprintln!(
            "roomba: warning: {}: truncated run log, reporting what is there: {reason}",
            log.path.display()
        );
    }
    let (summary, files) = write_report(&log, &out)?;
    if args.json {
        println!("{}", serde_json::to_string(&summary)?);
    } else {
        print!("{}", summary.table());
        for p in [
            &files.coverage_png,
            &files.slam_png,
            &files.slam_gif,
            &files.errors_png,
            &files.summary_json,
        ] {
            println!("wrote                  {}", p.display());
        }
    }
    Ok(ExitCode::SUCCESS)
}
