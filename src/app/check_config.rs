//! `roomba check-config`: validate a config file and summarise it.

use crate::config::Config;
use std::path::PathBuf;
use std::process::ExitCode;

/// Arguments of `roomba check-config`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The config file.
    #[arg(long, short, default_value = "config.toml")]
    pub config: PathBuf,
}

/// Load, validate, print a one-line summary.
pub fn run(args: &Args) -> anyhow::Result<ExitCode> {
    let cfg = Config::load(&args.config)?;
    println!(
        "{}: ok: room {} x {} m, {} obstacles, {} tags",
        args.config.display(),
        cfg.world.width,
        cfg.world.height,
        cfg.world.obstacles.len(),
        cfg.world.tags.len()
    );
    Ok(ExitCode::SUCCESS)
}
