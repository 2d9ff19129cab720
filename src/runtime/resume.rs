//! Resuming an interrupted run (`--resume RUN`): what the log of the run before says
//! of the landmark map, the floor swept and the plan's progress, checked against the
//! config and plan of the run that continues it. The stages start from the result
//! (`EstimatorStage::resumed`, `ControlStage::resume`), and it is stored in the new
//! log's `Meta`, so the new log stands on its own.

use super::PipelineError;
use crate::config::Config;
use crate::metrics::summary::{RunData, RUN_ENDED};
use crate::planning::Waypoint;
use crate::runlog::{Record, Resumed, RunLog};
use crate::world::World;
use std::path::Path;

/// Two plan coordinates closer than this are the same waypoint, m or rad (a plan
/// written back by another tool may round its last digit).
const SAME_WAYPOINT: f64 = 1e-6;

/// What the run logged in `log` leaves to do for `cfg` and `plan`: refused, naming
/// what does not match, when the log cannot be resumed (no map yet, another plan or
/// world, a run that was done).
pub fn resume_from(
    log: &RunLog,
    cfg: &Config,
    plan: &[Waypoint],
) -> Result<Resumed, PipelineError> {
    let refuse = |why: String| PipelineError::CannotResume {
        log: log.path.clone(),
        why,
    };
    let data = RunData::from_log(log).map_err(|e| refuse(e.to_string()))?;
    if let Some(what) = world_difference(&data.config.world, &cfg.world) {
        return Err(refuse(format!(
            "it ran in another room: {what} (the log's [world] against the config's)"
        )));
    }
    if cfg.coverage.cell != data.config.coverage.cell {
        return Err(refuse(format!(
            "its [coverage] cell is {} m, the config's {} m",
            data.config.coverage.cell, cfg.coverage.cell
        )));
    }
    let logged = data.plan.as_ref().map_or(&[][..], |p| &p.waypoints[..]);
    if let Some(what) = plan_difference(logged, plan) {
        return Err(refuse(format!("it followed another plan: {what}")));
    }
    if let Some(outcome) = data
        .events
        .iter()
        .rev()
        .find_map(|e| e.2.strip_prefix(RUN_ENDED))
        .filter(|o| *o == "done")
    {
        return Err(refuse(format!(
            "the run was {outcome}: there is nothing left to resume"
        )));
    }
    let cut = || {
        data.truncated
            .as_ref()
            .map_or(String::new(), |t| format!(" ({t})"))
    };
    let Some(landmarks) = log.records.iter().rev().find_map(|r| match r {
        Record::Landmarks { tags, .. } => Some(tags.clone()),
        _ => None,
    }) else {
        return Err(refuse(format!(
            "the log ends before its first landmark map, after {} records{}",
            log.records.len(),
            cut()
        )));
    };
    let Some(&(_, last)) = data.estimates.last() else {
        return Err(refuse(format!("the log has no pose estimate{}", cut())));
    };
    let prior = data.resumed.as_ref();
    // A tag the run before had mapped but this one never saw is still on the map.
    let mut landmarks = landmarks;
    for t in prior.map_or(&[][..], |p| &p.landmarks[..]) {
        if landmarks.iter().all(|l| l.0 != t.0) {
            landmarks.push(*t);
        }
    }
    let next = data
        .progress
        .map_or(0, |(reached, _)| reached)
        .min(plan.len());
    let estimates: Vec<_> = data.estimates.iter().map(|e| e.1.pose).collect();
    let swept_estimate = data.estimated_map_of(&estimates).to_cells();
    let covered = data.coverage_map();
    let swept_truth = data.has_truth().then(|| covered.to_cells());
    let summary = data.summary(&covered.summary());
    let log_path = std::path::absolute(&log.path).unwrap_or_else(|_| log.path.clone());
    Ok(Resumed {
        log: log_path.display().to_string(),
        started: data.started.clone(),
        runs: prior.map_or(0, |p| p.runs) + 1,
        next_waypoint: next,
        estimate: last,
        true_pose: data.truth.last().map(|(_, p)| [p.x, p.y, p.yaw]),
        landmarks,
        prior_duration_s: prior.map_or(0.0, |p| p.prior_duration_s) + summary.duration_s,
        prior_path_length_m: prior.map_or(0.0, |p| p.prior_path_length_m) + summary.path_length_m,
        prior_collisions: prior.map_or(0, |p| p.prior_collisions) + summary.collisions,
        swept_estimate,
        swept_truth,
    })
}

/// Read the log at `path` (a `run.mcap` or its run folder) and [`resume_from`] it.
pub fn resume_from_file(
    path: &Path,
    cfg: &Config,
    plan: &[Waypoint],
) -> Result<Resumed, PipelineError> {
    let log = crate::runlog::read_run_log(path).map_err(|e| PipelineError::CannotResume {
        log: path.to_path_buf(),
        why: e.to_string(),
    })?;
    resume_from(&log, cfg, plan)
}

/// One line for the person resuming: from where, what is left.
pub fn resume_line(r: &Resumed, plan_len: usize) -> String {
    format!(
        "resuming {} at waypoint {} of {plan_len} ({} run(s) before, {:.1} s): {} landmarks on the map",
        r.log,
        r.next_waypoint,
        r.runs,
        r.prior_duration_s,
        r.landmarks.len()
    )
}

/// The first way the room `b` differs from `a`, in words; `None` when they match.
fn world_difference(a: &World, b: &World) -> Option<String> {
    if a == b {
        return None;
    }
    if (a.width, a.height) != (b.width, b.height) {
        return Some(format!(
            "{} x {} m, not {} x {} m",
            a.width, a.height, b.width, b.height
        ));
    }
    if a.obstacles != b.obstacles {
        return Some(format!(
            "its {} obstacles are not the config's {}",
            a.obstacles.len(),
            b.obstacles.len()
        ));
    }
    for t in &a.tags {
        match b.tags.iter().find(|u| u.id == t.id) {
            None => return Some(format!("tag {} is not in the config", t.id)),
            Some(u) if u != t => {
                return Some(format!(
                    "tag {} is at ({}, {}, {} rad) there, ({}, {}, {} rad) in the config",
                    t.id, t.pose.x, t.pose.y, t.pose.yaw, u.pose.x, u.pose.y, u.pose.yaw
                ))
            }
            Some(_) => {}
        }
    }
    match b.tags.iter().find(|u| a.tags.iter().all(|t| t.id != u.id)) {
        Some(u) => Some(format!("the config's tag {} is not in it", u.id)),
        None => Some("its tags are listed in another order".into()),
    }
}

/// The first way plan `b` differs from the logged plan `a`, in words (waypoint `k` is
/// on line `k + 2` of a plan CSV); `None` when they match.
fn plan_difference(a: &[Waypoint], b: &[Waypoint]) -> Option<String> {
    if a.len() != b.len() {
        return Some(format!(
            "{} waypoints in the log, {} in the plan given",
            a.len(),
            b.len()
        ));
    }
    let near = |p: f64, q: f64| (p - q).abs() <= SAME_WAYPOINT;
    a.iter().zip(b).enumerate().find_map(|(k, (p, q))| {
        let theta = match (p.theta, q.theta) {
            (Some(s), Some(t)) => near(s, t),
            (None, None) => true,
            _ => false,
        };
        (!(near(p.x, q.x) && near(p.y, q.y) && theta)).then(|| {
            let show = |w: &Waypoint| match w.theta {
                Some(t) => format!("({}, {}, {t})", w.x, w.y),
                None => format!("({}, {})", w.x, w.y),
            };
            format!(
                "waypoint {k} (plan line {}) is {} in the log, {} in the plan given",
                k + 2,
                show(p),
                show(q)
            )
        })
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn wp(x: f64, y: f64, theta: Option<f64>) -> Waypoint {
        Waypoint { x, y, theta }
    }

    #[test]
    fn plans_that_differ_are_named_by_line() {
        let a = vec![wp(0.5, 0.5, Some(0.0)), wp(1.0, 0.5, None)];
        assert_eq!(plan_difference(&a, &a), None);
        let mut b = a.clone();
        b[1].x += 1e-7;
        assert_eq!(plan_difference(&a, &b), None, "rounding is the same plan");
        b[1].x = 1.1;
        let d = plan_difference(&a, &b).unwrap();
        assert!(
            d.contains("waypoint 1 (plan line 3)") && d.contains("1.1"),
            "{d}"
        );
        b = a.clone();
        b[0].theta = None;
        assert!(plan_difference(&a, &b).unwrap().contains("waypoint 0"));
        let d = plan_difference(&a, &a[..1]).unwrap();
        assert!(d.contains("2 waypoints in the log, 1"), "{d}");
    }
}
