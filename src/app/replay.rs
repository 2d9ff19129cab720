//! `roomba replay RUN`: re-run the EKF and the follower on a run's recorded detections
//! and commands; succeed only when every estimate and command is bit-identical.

use crate::runtime::replay::replay_file;
use std::path::PathBuf;
use std::process::ExitCode;

/// Arguments of `roomba replay`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// A run directory (`runs/<timestamp>`) or its `run.mcap`.
    pub run: PathBuf,
    /// Print the result as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Run `roomba replay`.
pub fn run(args: &Args) -> anyhow::Result<ExitCode> {
    let rep = replay_file(&args.run)?;
    if args.json {
        println!("{}", serde_json::to_string(&rep)?);
    } else {
        println!(
            "estimates          {}/{} bit-identical",
            rep.estimates_identical, rep.estimates
        );
        println!(
            "commands           {}/{} bit-identical",
            rep.commands_identical, rep.commands
        );
        println!("detections         {} re-applied", rep.detections);
        if rep.truncated {
            println!("log                truncated (killed run): replayed what is there");
        }
        if let Some(m) = &rep.first_mismatch {
            println!("first difference   {m}");
        }
    }
    Ok(if rep.identical() {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    })
}
