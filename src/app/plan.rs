//! `roomba plan`: plan the coverage path of the configured world, write the CSV and
//! the pictures, print the figures.

use crate::config::Config;
use crate::metrics::coverage::{poses_from_waypoints, CoverageMap};
use crate::planning::{plan, write_plan};
use crate::report::draw;
use anyhow::Context;
use serde::Serialize;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

/// Arguments of `roomba plan`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The config file with the world.
    #[arg(long, short, visible_alias = "world", default_value = "config.toml")]
    pub config: PathBuf,
    /// Where to write the plan CSV.
    #[arg(long, short, default_value = "plan.csv")]
    pub output: PathBuf,
    /// Plan picture (PNG); defaults to the output's name with `.png`.
    #[arg(long)]
    pub png: Option<PathBuf>,
    /// Also write the plan picture as SVG.
    #[arg(long)]
    pub svg: Option<PathBuf>,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    pub json: bool,
}

/// The figures `roomba plan --json` prints.
#[derive(Debug, Serialize)]
pub struct PlanSummary {
    /// Number of waypoints.
    pub waypoints: usize,
    /// Path length, m.
    pub path_length_m: f64,
    /// Changes of travel direction > 10 deg.
    pub turns: usize,
    /// Rotations in place.
    pub rotations: usize,
    /// Sweep rows.
    pub rows: usize,
    /// Boustrophedon cells.
    pub cells: usize,
    /// Perimeter loops.
    pub perimeter_loops: usize,
    /// Fraction of free floor the plan covers if followed exactly.
    pub planned_coverage_free: f64,
    /// Fraction of reachable floor the plan covers if followed exactly.
    pub planned_coverage_reachable: f64,
    /// Fraction of covered floor covered twice or more.
    pub planned_overlap: f64,
    /// Largest distance between sweep rows, m.
    pub row_spacing_m: f64,
    /// Strip of floor two neighbouring rows both sweep at that spacing, m.
    pub row_overlap_m: f64,
    /// Required clearance, m.
    pub safe_distance_m: f64,
    /// Time to plan, ms.
    pub plan_ms: f64,
    /// Written files.
    pub csv: String,
    /// Written picture.
    pub png: String,
}

/// Run `roomba plan`.
pub fn run(args: &Args) -> anyhow::Result<ExitCode> {
    let cfg = Config::load(&args.config)?;
    let t0 = Instant::now();
    let p = plan(&cfg.world, &cfg.robot, &cfg.planner)
        .with_context(|| format!("planning {}", args.config.display()))?;
    let plan_ms = t0.elapsed().as_secs_f64() * 1e3;
    write_plan(&args.output, &p.waypoints)?;
    let start = p.waypoints.first().map(|w| w.pos());
    let mut cov = CoverageMap::new(
        &cfg.world,
        &cfg.robot,
        p.safe_dist,
        cfg.coverage.cell,
        start,
    );
    cov.add_trajectory(&poses_from_waypoints(&p.waypoints));
    let c = cov.summary();
    let png = args
        .png
        .clone()
        .unwrap_or_else(|| args.output.with_extension("png"));
    let caption = format!(
        "{} waypoints, {:.1} m, planned coverage {:.1} % of free floor, {:.1} % of reachable",
        p.waypoints.len(),
        p.stats.path_length_m,
        100.0 * c.coverage_free,
        100.0 * c.coverage_reachable
    );
    draw::plan_png(&cfg.world, &p, &caption, &png)?;
    if let Some(svg) = &args.svg {
        std::fs::write(svg, draw::plan_svg(&cfg.world, &p))
            .with_context(|| format!("{}: cannot write SVG", svg.display()))?;
    }
    let s = PlanSummary {
        waypoints: p.stats.waypoints,
        path_length_m: p.stats.path_length_m,
        turns: p.stats.turns,
        rotations: p.stats.rotations,
        rows: p.stats.rows,
        cells: p.stats.cells,
        perimeter_loops: p.stats.loops,
        planned_coverage_free: c.coverage_free,
        planned_coverage_reachable: c.coverage_reachable,
        planned_overlap: c.overlap,
        row_spacing_m: p.row_spacing,
        row_overlap_m: p.row_overlap,
        safe_distance_m: p.safe_dist,
        plan_ms,
        csv: args.output.display().to_string(),
        png: png.display().to_string(),
    };
    if args.json {
        println!("{}", serde_json::to_string(&s)?);
    } else {
        println!(
            "plan        {} ({} waypoints, {} rows in {} cells, {} perimeter loops)",
            s.csv, s.waypoints, s.rows, s.cells, s.perimeter_loops
        );
        println!(
            "length      {:.2} m, {} turns, {} rotations in place",
            s.path_length_m, s.turns, s.rotations
        );
        println!("coverage    {:.2} % of free floor, {:.2} % of reachable floor (planned), overlap {:.1} %", 100.0 * s.planned_coverage_free, 100.0 * s.planned_coverage_reachable, 100.0 * s.planned_overlap);
        if s.row_overlap_m >= 0.0 {
            println!(
                "rows        at most {:.3} m apart: neighbours share {:.1} cm",
                s.row_spacing_m,
                100.0 * s.row_overlap_m
            );
        } else {
            println!(
                "rows        at most {:.3} m apart: {:.1} cm left between neighbours",
                s.row_spacing_m,
                -100.0 * s.row_overlap_m
            );
        }
        println!(
            "clearance   {:.3} m (radius {} + margin {})",
            s.safe_distance_m, cfg.robot.radius, cfg.planner.margin
        );
        println!("picture     {}", s.png);
        println!("time        {:.1} ms", s.plan_ms);
    }
    Ok(ExitCode::SUCCESS)
}
