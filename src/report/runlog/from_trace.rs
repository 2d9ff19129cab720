//! A finished run's in-memory trace (`pipeline::RunTrace`) as run-log records, for a
//! run that did not stream its records: `roomba report` then works on it like on any
//! streamed log. The records come out in time order, `meta` first.

use super::{Level, Record};
use crate::pipeline::RunTrace;
use crate::sim::Obstruction;

/// What was hit, as the log writes it.
pub fn obstruction_name(o: &Obstruction) -> String {
    match o {
        Obstruction::Wall => "wall".to_string(),
        Obstruction::Obstacle(i) => format!("obstacle {i}"),
    }
}

/// Every record of `trace`, after `meta`. In simulation (the trace has ground truth)
/// the true tags are logged; the trace's own summary goes in a final `stats` record.
pub fn records_from_trace(trace: &RunTrace, meta: Record) -> Vec<Record> {
    let mut v = vec![meta];
    let end = trace
        .truth
        .last()
        .map(|s| s.time)
        .into_iter()
        .chain(trace.estimates.last().map(|e| e.0))
        .fold(0.0, f64::max);
    let sim = !trace.truth.is_empty();
    if sim {
        v.push(Record::TrueTags {
            t: 0.0,
            tags: trace.true_tags.iter().map(|t| (t.id, t.pose)).collect(),
        });
    }
    v.extend(trace.truth.iter().map(|s| Record::Truth {
        t: s.time,
        pose: s.pose,
    }));
    v.extend(trace.estimates.iter().map(|(t, e)| Record::Estimate {
        t: *t,
        estimate: *e,
    }));
    v.extend(
        trace
            .detections
            .iter()
            .map(|(c, a, d, _)| Record::Detections {
                t_capture: *c,
                t_arrival: *a,
                frame_seq: d.frame_seq,
                tags: d.tags.clone(),
            }),
    );
    v.extend(
        trace
            .commands
            .iter()
            .map(|(t, tw, _)| Record::Command { t: *t, twist: *tw }),
    );
    v.extend(
        trace
            .sent_pwm
            .iter()
            .map(|(t, p)| Record::Pwm { t: *t, pwm: *p }),
    );
    let total = trace.plan.len();
    v.extend(trace.progress.iter().map(|(t, i, rem)| Record::Progress {
        t: *t,
        index: (*i).min(total),
        total,
        remaining_m: *rem,
    }));
    v.extend(trace.events.iter().map(|(t, text)| Record::Event {
        t: *t,
        level: Level::Info,
        text: text.clone(),
    }));
    v.extend(trace.collisions.iter().map(|c| Record::Collision {
        t: c.time,
        pose: c.pose,
        with: obstruction_name(&c.with),
    }));
    v.push(Record::Landmarks {
        t: end,
        tags: trace
            .landmarks
            .iter()
            .map(|l| (l.id, l.pose, l.cov))
            .collect(),
    });
    v.push(Record::Progress {
        t: end,
        index: trace.reached.min(total),
        total,
        remaining_m: trace.progress.last().map_or(0.0, |p| p.2),
    });
    if let Ok(json) = serde_json::to_string(&trace.summary()) {
        v.push(Record::Stats { t: end, json });
    }
    // Stable: records of one time keep the order above (truth before its estimate).
    v[1..].sort_by(|a, b| a.time().unwrap_or(0.0).total_cmp(&b.time().unwrap_or(0.0)));
    v
}
