//! `roomba coverage`: evaluate a plan CSV as if followed exactly.

use crate::config::Config;
use crate::metrics::coverage::{poses_from_waypoints, CoverageMap};
use crate::planning::PlanFile;
use crate::report::draw;
use std::path::PathBuf;
use std::process::ExitCode;

/// Arguments of `roomba coverage`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The plan CSV (`x,y,theta`).
    pub plan: PathBuf,
    /// The config file with the world.
    #[arg(long, short, default_value = "config.toml")]
    pub config: PathBuf,
    /// Coverage map picture (PNG).
    #[arg(long)]
    pub png: Option<PathBuf>,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Load a plan file and check it against the world: every waypoint inside the room
/// with the safe clearance. Used by `coverage`, `sim` and `run`.
pub fn load_checked_plan(cfg: &Config, path: &std::path::Path) -> anyhow::Result<PlanFile> {
    let plan = PlanFile::load(path)?;
    let required = cfg.planner.waypoint_clearance(cfg.robot.radius);
    plan.check(path, cfg.world.width, cfg.world.height, required, &|p| {
        cfg.world.clearance(p)
    })?;
    Ok(plan)
}

/// Run `roomba coverage`.
pub fn run(args: &Args) -> anyhow::Result<ExitCode> {
    let cfg = Config::load(&args.config)?;
    let plan = load_checked_plan(&cfg, &args.plan)?;
    let safe = cfg.robot.radius + cfg.planner.margin;
    let start = plan.waypoints.first().map(|w| w.pos());
    let mut map = CoverageMap::new(&cfg.world, &cfg.robot, safe, cfg.coverage.cell, start);
    map.add_trajectory(&poses_from_waypoints(&plan.waypoints));
    let s = map.summary();
    if let Some(png) = &args.png {
        let caption = format!(
            "coverage {:.1} % of free floor, {:.1} % of reachable, overlap {:.1} %",
            100.0 * s.coverage_free,
            100.0 * s.coverage_reachable,
            100.0 * s.overlap
        );
        draw::coverage_png(&cfg.world, &map, None, &caption, png)?;
    }
    if args.json {
        println!("{}", serde_json::to_string(&s)?);
    } else {
        println!("free floor       {:>8} cells", s.free_cells);
        println!("reachable floor  {:>8} cells", s.reachable_cells);
        println!(
            "covered          {:.2} % of free, {:.2} % of reachable",
            100.0 * s.coverage_free,
            100.0 * s.coverage_reachable
        );
        println!(
            "overlap          {:.2} % of covered cells visited twice or more",
            100.0 * s.overlap
        );
        if let Some(png) = &args.png {
            println!("picture          {}", png.display());
        }
    }
    Ok(ExitCode::SUCCESS)
}
