//! Property tests of the coverage planner over random rooms with random obstacles, and
//! the default world's acceptance figures.

use nalgebra::Vector2;
use proptest::prelude::*;
use roomba::config::Config;
use roomba::geometry::{point_segment_distance, Rect};
use roomba::metrics::coverage::{poses_from_waypoints, CoverageMap};
use roomba::planning::{
    plan, HeadingMode, LegKind, PerimeterOrder, Planner, PlannerParams, SecondPass,
};
use roomba::world::Robot;
use roomba::world::World;
use std::path::Path;

fn robot() -> Robot {
    Robot {
        radius: 0.125,
        length: 0.19,
        width: 0.16,
    }
}

/// Exact distance from `p` to the nearest wall or obstacle.
fn exact_clearance(w: &World, p: Vector2<f64>) -> f64 {
    let walls = p.x.min(p.y).min(w.width - p.x).min(w.height - p.y);
    w.obstacles
        .iter()
        .map(|o| o.distance(p))
        .fold(walls, f64::min)
}

/// Smallest exact clearance along the plan's segments, sampled every 2 mm.
fn min_segment_clearance(w: &World, pts: &[Vector2<f64>]) -> f64 {
    let mut m = f64::INFINITY;
    for s in pts.windows(2) {
        let n = (((s[1] - s[0]).norm() / 0.002).ceil() as usize).max(1);
        for k in 0..=n {
            let p = s[0] + (s[1] - s[0]) * (k as f64 / n as f64);
            m = m.min(exact_clearance(w, p));
        }
    }
    m
}

fn random_world() -> impl Strategy<Value = World> {
    (
        1.2..3.5f64,
        1.2..3.5f64,
        proptest::collection::vec(
            (
                0.0..1.0f64,
                0.0..1.0f64,
                0.08..0.6f64,
                0.08..0.6f64,
                -1.6..1.6f64,
            ),
            0..4,
        ),
    )
        .prop_map(|(w, h, obs)| World {
            width: w,
            height: h,
            obstacles: obs
                .into_iter()
                .map(|(u, v, sx, sy, yaw)| {
                    Rect::new(Vector2::new(u * w, v * h), Vector2::new(sx, sy), yaw)
                })
                .collect(),
            tags: vec![],
        })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, .. ProptestConfig::default() })]

    #[test]
    fn plans_stay_safe_and_cover_the_reachable_floor(world in random_world(), fixed in any::<bool>(), mirrored in any::<bool>()) {
        let params = PlannerParams {
            resolution: 0.02,
            heading: if fixed { HeadingMode::Fixed } else { HeadingMode::Travel },
            second_pass: if mirrored { SecondPass::Mirrored } else { SecondPass::None },
            ..PlannerParams::default()
        };
        let r = robot();
        let planner = match Planner::new(&world, &r, &params) {
            Ok(p) => p,
            Err(_) => return Ok(()), // no safe space at all: nothing to plan
        };
        let grid = planner.grid.clone();
        let safe_dist = planner.safe_dist;
        // The perimeter pass may go closer than the sweep (its own clearance).
        let least = planner.perimeter_dist;
        prop_assert!(least <= safe_dist);
        let p = planner.plan().unwrap();
        prop_assert!(!p.waypoints.is_empty());
        // Every waypoint and every sampled segment point is in the safe set.
        let safe_mask = grid.safe_mask(least);
        let in_safe = |q: Vector2<f64>| grid.cell_at(q).map(|c| safe_mask[grid.index(c)]).unwrap_or(false);
        let pts: Vec<_> = p.waypoints.iter().map(|w| w.pos()).collect();
        for (k, q) in pts.iter().enumerate() {
            prop_assert!(in_safe(*q), "waypoint {k} {q:?} outside the safe set");
        }
        for s in pts.windows(2) {
            let n = (((s[1] - s[0]).norm() / 0.005).ceil() as usize).max(1);
            for k in 0..=n {
                let q = s[0] + (s[1] - s[0]) * (k as f64 / n as f64);
                prop_assert!(in_safe(q), "segment {:?}->{:?} leaves the safe set at {q:?}", s[0], s[1]);
            }
        }
        // Exact geometry: never closer than radius + perimeter margin - resolution.
        let m = min_segment_clearance(&world, &pts);
        prop_assert!(m >= least - params.resolution, "clearance {m} < {}", least - params.resolution);
        // Rows and the links between them keep the sweep clearance: only the perimeter
        // and the moves in and out of it use the band between the two.
        for leg in p.legs.iter().filter(|l| l.kind == LegKind::Row) {
            let m = min_segment_clearance(&world, &leg.points);
            prop_assert!(m >= safe_dist - params.resolution, "row clearance {m}");
        }
        // Every reachable cell is covered (cells on the 2 cm planning grid are coarse,
        // so a sliver along curved outlines may be missed: allow 1 %).
        let mut cov = CoverageMap::new(&world, &r, safe_dist, 0.02, pts.first().copied());
        cov.add_trajectory(&poses_from_waypoints(&p.waypoints));
        let s = cov.summary();
        if s.reachable_cells > 0 && !fixed {
            prop_assert!(s.coverage_reachable >= 0.99, "reachable coverage {}", s.coverage_reachable);
        }
        // (With a fixed heading the footprint's corner cannot be turned towards the walls,
        // so part of the reachable band is out of its reach by design: only safety is
        // asserted for it above.)
    }
}

#[test]
fn default_world_meets_the_acceptance_figures() {
    let cfg = Config::load(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("config.toml")
            .as_path(),
    )
    .unwrap();
    let p = plan(&cfg.world, &cfg.robot, &cfg.planner).unwrap();
    let pts: Vec<_> = p.waypoints.iter().map(|w| w.pos()).collect();
    let m = min_segment_clearance(&cfg.world, &pts);
    let bound = cfg.planner.waypoint_clearance(cfg.robot.radius) - cfg.planner.resolution;
    assert!(m >= bound, "closest approach {m} m < {bound} m");
    for leg in p.legs.iter().filter(|l| l.kind == LegKind::Row) {
        let m = min_segment_clearance(&cfg.world, &leg.points);
        let bound = cfg.robot.radius + cfg.planner.margin - cfg.planner.resolution;
        assert!(m >= bound, "row clearance {m} m < {bound} m");
    }
    let mut cov = CoverageMap::new(
        &cfg.world,
        &cfg.robot,
        p.safe_dist,
        cfg.coverage.cell,
        pts.first().copied(),
    );
    cov.add_trajectory(&poses_from_waypoints(&p.waypoints));
    let s = cov.summary();
    assert!(
        s.coverage_reachable >= 0.995,
        "planned reachable coverage {}",
        s.coverage_reachable
    );
    // The perimeter at 2 cm leaves a 2 cm band along the 11.6 m of walls and faces.
    assert!(
        s.coverage_free >= 0.95,
        "planned free coverage {}",
        s.coverage_free
    );
    // Every waypoint carries a heading, and heading changes happen in place.
    assert!(p.waypoints.iter().all(|w| w.theta.is_some()));
}

#[test]
fn mirrored_second_pass_reverses_the_first() {
    let cfg = Config::load(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("config.toml")
            .as_path(),
    )
    .unwrap();
    let one = plan(&cfg.world, &cfg.robot, &cfg.planner).unwrap();
    let params = PlannerParams {
        second_pass: SecondPass::Mirrored,
        ..cfg.planner.clone()
    };
    let two = plan(&cfg.world, &cfg.robot, &params).unwrap();
    assert!((two.stats.path_length_m - 2.0 * one.stats.path_length_m).abs() < 1e-6);
    let last = two.waypoints.last().unwrap();
    assert!(
        (last.pos() - one.waypoints[0].pos()).norm() < 1e-9,
        "the mirrored pass ends where the first began"
    );
}

#[test]
fn rows_cut_by_an_obstacle_are_swept_on_both_sides() {
    let world = World {
        width: 2.0,
        height: 1.5,
        obstacles: vec![Rect::new(
            Vector2::new(1.0, 0.75),
            Vector2::new(0.3, 0.3),
            0.0,
        )],
        tags: vec![],
    };
    let params = PlannerParams {
        perimeter: false,
        ..PlannerParams::default()
    };
    let p = plan(&world, &robot(), &params).unwrap();
    // Some row waypoint lies left of the obstacle and some right of it at the same y.
    let y = 0.75;
    let near: Vec<_> = p
        .waypoints
        .iter()
        .filter(|w| (w.y - y).abs() < 0.06)
        .collect();
    assert!(near.iter().any(|w| w.x < 0.8) && near.iter().any(|w| w.x > 1.2));
    for w in &p.waypoints {
        let d = point_segment_distance(w.pos(), Vector2::new(0.85, 0.75), Vector2::new(1.15, 0.75));
        assert!(d > 0.15);
    }
}

#[test]
fn long_links_face_their_travel_direction() {
    // A transfer held sideways along a wall sees no tag; long links face where they go.
    let cfg = Config::load(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("config.toml")
            .as_path(),
    )
    .unwrap();
    let p = plan(&cfg.world, &cfg.robot, &cfg.planner).unwrap();
    let mut checked = 0;
    for leg in p.legs.iter().filter(|l| l.kind == LegKind::Link) {
        for s in leg.points.windows(2) {
            let d = s[1] - s[0];
            if d.norm() < 0.3 {
                continue;
            }
            let travel = d.y.atan2(d.x);
            let end = p
                .waypoints
                .iter()
                .find(|w| (w.pos() - s[1]).norm() < 1e-9)
                .unwrap();
            let err = roomba::geometry::wrap_angle(end.theta.unwrap() - travel).abs();
            assert!(
                err < 1e-6,
                "link {:?} -> {:?} heading {:?}",
                s[0],
                s[1],
                end.theta
            );
            checked += 1;
        }
    }
    assert!(checked > 0, "the default plan has long links");
}

#[test]
fn short_links_turn_the_heading_on_the_way_without_rotating_in_place() {
    // Between two rows the base turns while it drives the link (through the link's
    // own direction at its middle), so no row end rotates in place.
    let cfg = Config::load(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("config.toml")
            .as_path(),
    )
    .unwrap();
    let p = plan(&cfg.world, &cfg.robot, &cfg.planner).unwrap();
    let w = &p.waypoints;
    let mut turning_links = 0;
    for leg in p.legs.iter().filter(|l| l.kind == LegKind::Link) {
        let (a, b) = (leg.points[0], *leg.points.last().unwrap());
        let d = b - a;
        if d.norm() >= 0.3 || d.norm() < 1e-6 {
            continue;
        }
        let at = |q: Vector2<f64>| {
            w.iter()
                .rposition(|x| (x.pos() - q).norm() < 1e-9)
                .map(|i| (i, w[i].theta.unwrap()))
        };
        let (Some((ia, ha)), Some((ib, hb))) = (at(a), at(b)) else {
            continue;
        };
        if roomba::geometry::wrap_angle(hb - ha).abs() < 1e-3 {
            continue;
        }
        turning_links += 1;
        // No rotation in place at either end: a's last waypoint is followed by a move,
        // and b is reached with the next row's heading.
        assert!(
            (w[ia + 1].pos() - a).norm() > 1e-6,
            "rotation in place at {a:?}"
        );
        assert!(
            w.get(ib + 1).is_none_or(|n| (n.pos() - b).norm() > 1e-6),
            "rotation in place at {b:?}"
        );
        // Every heading step on the link is at most a quarter turn, and when the link
        // turns the base right round, the middle faces the link's side.
        for k in ia..ib {
            let step = roomba::geometry::wrap_angle(w[k + 1].theta.unwrap() - w[k].theta.unwrap());
            assert!(
                step.abs() <= std::f64::consts::FRAC_PI_2 + 1e-6,
                "step {step} at {k}"
            );
        }
        if roomba::geometry::wrap_angle(hb - ha).abs() > 3.0 {
            let travel = d.y.atan2(d.x);
            let off = |x: &roomba::planning::Waypoint| {
                roomba::geometry::wrap_angle(x.theta.unwrap() - travel).abs()
            };
            assert!(
                w[ia + 1..ib]
                    .iter()
                    .all(|x| off(x) < std::f64::consts::FRAC_PI_2 + 1e-6),
                "a half turn away from the travel direction {travel}"
            );
        }
    }
    assert!(turning_links >= 10, "{turning_links} links turn the base");
}

#[test]
fn a_living_room_with_rotated_obstacles_plans_within_its_own_clearance() {
    // The grid's clearance is exact to a cell only; around rotated obstacles traced
    // points used to fall a millimetre short, and the plan check refused the plan.
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let cfg = Config::load(&root.join("tests/data/living_room.toml")).unwrap();
    let p = plan(&cfg.world, &cfg.robot, &cfg.planner).unwrap();
    let required = cfg.robot.radius + cfg.planner.margin.min(cfg.planner.perimeter_margin);
    for (i, w) in p.waypoints.iter().enumerate() {
        let c = cfg.world.clearance(w.pos());
        assert!(
            c >= required - 1e-9,
            "waypoint {i} {:?}: clearance {c} < {required}",
            w.pos()
        );
    }
    assert!(p.waypoints.len() > 800 && p.stats.path_length_m > 200.0);
}

#[test]
fn rows_are_spaced_by_the_footprint_less_the_overlap_unless_set() {
    let w = World {
        width: 2.5,
        height: 2.0,
        obstacles: vec![],
        tags: vec![],
    };
    let rows_of = |p: &PlannerParams| {
        let plan = plan(&w, &robot(), p).unwrap();
        let mut ys: Vec<f64> = plan
            .legs
            .iter()
            .filter(|l| l.kind == LegKind::Row)
            .map(|l| l.points[0].y)
            .collect();
        ys.sort_by(f64::total_cmp);
        (plan, ys)
    };
    // Travel heading: 0.16 m across the rows less 2 cm.
    let (p, ys) = rows_of(&PlannerParams::default());
    assert!((p.row_spacing - 0.14).abs() < 1e-12 && (p.row_overlap - 0.02).abs() < 1e-12);
    let gaps: Vec<f64> = ys.windows(2).map(|g| g[1] - g[0]).collect();
    assert!(gaps.iter().all(|&g| g <= 0.14 + 1e-9), "{gaps:?}");
    // More overlap, more rows; a hand-set spacing wins over the overlap.
    let more = PlannerParams {
        row_overlap: 0.06,
        ..PlannerParams::default()
    };
    let (p, dense) = rows_of(&more);
    assert!((p.row_spacing - 0.10).abs() < 1e-12 && dense.len() > ys.len());
    let set = PlannerParams {
        row_spacing: Some(0.10),
        row_overlap: 0.0,
        ..PlannerParams::default()
    };
    assert_eq!(rows_of(&set).1.len(), dense.len());
    // A fixed heading across the rows sweeps with the footprint's length.
    let fixed = PlannerParams {
        heading: HeadingMode::Fixed,
        fixed_heading: std::f64::consts::FRAC_PI_2,
        ..PlannerParams::default()
    };
    assert!((rows_of(&fixed).0.row_spacing - 0.17).abs() < 1e-9);
    // An overlap as wide as the footprint leaves no rows: an error naming the key.
    let e = Planner::new(
        &w,
        &robot(),
        &PlannerParams {
            row_overlap: 0.16,
            ..PlannerParams::default()
        },
    )
    .err()
    .unwrap()
    .to_string();
    assert!(e.contains("planner.row_overlap = 0.16"), "{e}");
}

#[test]
fn touch_up_sweeps_each_missed_patch_and_ignores_crumbs() {
    let cfg = Config::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("config.toml")).unwrap();
    let (w, r, p) = (&cfg.world, &cfg.robot, &cfg.planner);
    // A 3 cm strip missed between two rows, a spot by the obstacle, and a crumb.
    let cells = |x0: f64, x1: f64, y0: f64, y1: f64| {
        let mut v = Vec::new();
        let mut x = x0;
        while x < x1 {
            let mut y = y0;
            while y < y1 {
                v.push(Vector2::new(x, y));
                y += 0.01;
            }
            x += 0.01;
        }
        v
    };
    let mut missed = cells(0.40, 2.10, 0.700, 0.730);
    missed.extend(cells(1.70, 1.76, 1.10, 1.16));
    let crumb = cells(0.50, 0.52, 2.00, 2.02);
    missed.extend(crumb.iter().copied());
    let from = Vector2::new(2.2, 2.2);
    let t = roomba::planning::touch_up(w, r, p, &missed, from, 0.002).unwrap();
    assert_eq!(t.patches, 2, "{t:?}");
    assert!(
        (t.area_m2 - (170.0 * 3.0 + 36.0) * 1e-4).abs() < 1e-3,
        "{t:?}"
    );
    // Driven exactly, the waypoints sweep every missed cell of both patches.
    let mut cov = CoverageMap::new(w, r, r.radius + p.margin, 0.01, Some(from));
    cov.add_trajectory(&poses_from_waypoints(&t.waypoints));
    let swept = |q: &Vector2<f64>| {
        let k = (q.y / 0.01).floor() as usize * cov.nx + (q.x / 0.01).floor() as usize;
        cov.visits[k] > 0
    };
    let left: Vec<_> = missed
        .iter()
        .filter(|q| !crumb.contains(q) && !swept(q))
        .collect();
    assert!(
        left.is_empty(),
        "{} cells left, e.g. {:?}",
        left.len(),
        left.first()
    );
    // Nearest patch first: the spot by the obstacle comes before the far strip.
    let first_sweep = t.waypoints[1].pos();
    assert!(
        (first_sweep - Vector2::new(1.73, 1.13)).norm() < 0.2,
        "{first_sweep:?}"
    );
    // Every segment keeps the perimeter clearance.
    let pts: Vec<_> = t.waypoints.iter().map(|w| w.pos()).collect();
    let m = min_segment_clearance(w, &pts[1..]);
    assert!(
        m >= r.radius + p.perimeter_margin - p.resolution,
        "clearance {m}"
    );
    // Nothing missed (or only crumbs): nothing to drive.
    let none = roomba::planning::touch_up(w, r, p, &crumb, from, 0.002).unwrap();
    assert!(none.waypoints.is_empty() && none.patches == 0, "{none:?}");
}

#[test]
fn a_detour_goes_round_the_obstacle_in_the_way_and_is_straight_when_nothing_is() {
    let cfg = Config::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("config.toml")).unwrap();
    let (w, r, p) = (&cfg.world, &cfg.robot, &cfg.planner);
    // Across the 0.4 m obstacle in the middle of the room.
    let (from, to) = (Vector2::new(0.7, 1.25), Vector2::new(1.8, 1.25));
    let d = roomba::planning::link(w, r, p, from, to).unwrap();
    assert!(d.len() > 2, "{d:?}");
    assert_eq!((d[0], *d.last().unwrap()), (from, to));
    let m = min_segment_clearance(w, &d);
    assert!(
        m >= r.radius + p.perimeter_margin - p.resolution,
        "clearance {m}"
    );
    // Nothing in the way: the straight segment.
    let clear = roomba::planning::link(w, r, p, from, Vector2::new(0.7, 2.0)).unwrap();
    assert_eq!(clear, vec![from, Vector2::new(0.7, 2.0)]);
}

#[test]
fn the_perimeter_comes_before_or_after_the_sweep_and_the_start_faces_the_room() {
    let cfg = Config::load(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("config.toml")
            .as_path(),
    )
    .unwrap();
    let kinds = |p: &roomba::planning::Plan| -> (usize, usize, usize, usize) {
        let pos = |k: LegKind| p.legs.iter().position(|l| l.kind == k).unwrap();
        let rpos = |k: LegKind| p.legs.iter().rposition(|l| l.kind == k).unwrap();
        (
            pos(LegKind::Row),
            rpos(LegKind::Row),
            pos(LegKind::Perimeter),
            rpos(LegKind::Perimeter),
        )
    };
    // The default: the sweep first, the perimeter once the estimate has converged.
    assert_eq!(cfg.planner.perimeter_order, PerimeterOrder::Last);
    let last = plan(&cfg.world, &cfg.robot, &cfg.planner).unwrap();
    let params = PlannerParams {
        perimeter_order: PerimeterOrder::First,
        ..cfg.planner.clone()
    };
    let first = plan(&cfg.world, &cfg.robot, &params).unwrap();
    let (_, last_row, first_perimeter, _) = kinds(&last);
    assert!(last_row < first_perimeter, "{last_row} {first_perimeter}");
    let (first_row, _, _, last_perimeter) = kinds(&first);
    assert!(last_perimeter < first_row, "{last_perimeter} {first_row}");
    // The same floor either way, and the same clearance from the walls.
    let cover = |p: &roomba::planning::Plan| {
        let mut cov = CoverageMap::new(&cfg.world, &cfg.robot, p.safe_dist, 0.01, None);
        cov.add_trajectory(&poses_from_waypoints(&p.waypoints));
        cov.summary().coverage_reachable
    };
    assert!((cover(&last) - cover(&first)).abs() < 0.005);
    assert!((last.perimeter_dist - first.perimeter_dist).abs() < 1e-12);

    // The robot is put down at the start facing the middle of the room (the default
    // room is symmetric about its diagonal: 45 degrees from the corner), then turns
    // in place to its first row.
    let (w0, w1) = (last.waypoints[0], last.waypoints[1]);
    assert!((w0.pos() - w1.pos()).norm() < 1e-12);
    let to_middle = Vector2::new(1.25, 1.25) - w0.pos();
    let facing = to_middle.y.atan2(to_middle.x);
    assert!((w0.theta.unwrap() - facing).abs() < 0.02, "{:?}", w0.theta);
    let row = last.legs[last_row].points[1] - last.legs[last_row].points[0];
    assert!(roomba::geometry::wrap_angle(w1.theta.unwrap() - row.y.atan2(row.x)).abs() < 1e-6);
    // A fixed heading keeps its heading at the start.
    let fixed = PlannerParams {
        heading: HeadingMode::Fixed,
        ..cfg.planner.clone()
    };
    let p = plan(&cfg.world, &cfg.robot, &fixed).unwrap();
    assert!(p.waypoints[0].theta.unwrap().abs() < 1e-12);
}

#[test]
fn the_perimeter_pass_looks_along_a_narrow_gap_not_at_its_side() {
    // A 0.35 m gap between an obstacle and the left wall: the heading that points the
    // footprint's corner at the obstacle faces the wall 0.15 m away, and the robot
    // would drive the gap blind; it faces along the gap instead. Along the open walls
    // the pass keeps facing the room.
    let world = World {
        width: 3.0,
        height: 2.4,
        obstacles: vec![Rect::new(
            Vector2::new(0.6, 1.2),
            Vector2::new(0.5, 1.2),
            0.0,
        )],
        tags: vec![],
    };
    let p = plan(&world, &robot(), &PlannerParams::default()).unwrap();
    // Every segment through the gap, and the heading it is driven at (its end's).
    let gap: Vec<_> = p
        .waypoints
        .windows(2)
        .filter(|s| {
            let (a, b) = (s[0], s[1]);
            a.x < 0.3 && b.x < 0.3 && a.y.min(b.y) < 1.0 && a.y.max(b.y) > 1.4
        })
        .collect();
    assert!(!gap.is_empty(), "the pass goes through the gap");
    for s in &gap {
        let theta = s[1].theta.unwrap();
        assert!(
            theta.sin().abs() > 0.99,
            "through the gap at x = {:.3} the heading {theta:.3} faces a side",
            s[1].x
        );
    }
    // The right wall's pass (0.145 m off it) faces the room: the corner heading, off
    // the wall's normal.
    let right: Vec<_> = p
        .waypoints
        .windows(2)
        .filter(|s| s.iter().all(|w| (w.x - 2.855).abs() < 0.006) && (s[1].y - s[0].y).abs() > 1.0)
        .collect();
    assert!(!right.is_empty());
    for s in right {
        let c = s[1].theta.unwrap().cos();
        assert!(c < -0.5 && c > -0.95, "right wall heading {:?}", s[1].theta);
    }
}
