//! Planner and coverage benchmarks: the default world at 1 cm, a 10 m x 10 m room
//! with 10 obstacles at 2 cm, coverage of 100 000 poses at 1 cm; each beside a
//! baseline measured in the same run (brute-force clearance, naive footprint test).

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use nalgebra::Vector2;
use roomba::config::Config;
use roomba::geometry::{Pose2, Rect};
use roomba::metrics::coverage::CoverageMap;
use roomba::planning::grid::Grid;
use roomba::planning::{plan, PlannerParams};
use roomba::world::Robot;
use roomba::world::World;
use std::path::Path;

fn default_config() -> Config {
    Config::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("config.toml")).expect("config.toml")
}

fn big_world() -> World {
    let mut obstacles = Vec::new();
    for k in 0..10 {
        let x = 1.5 + (k % 5) as f64 * 1.75;
        let y = 2.5 + (k / 5) as f64 * 5.0;
        obstacles.push(Rect::new(
            Vector2::new(x, y),
            Vector2::new(0.5 + 0.05 * k as f64, 0.4),
            0.15 * k as f64,
        ));
    }
    World {
        width: 10.0,
        height: 10.0,
        obstacles,
        tags: vec![],
    }
}

/// Baseline clearance: the exact distance from every cell centre to every wall and
/// obstacle (what the feature transform avoids).
fn brute_clearance(w: &World, res: f64) -> Vec<f64> {
    let nx = (w.width / res).ceil() as usize;
    let ny = (w.height / res).ceil() as usize;
    let mut out = vec![0.0; nx * ny];
    for j in 0..ny {
        for i in 0..nx {
            let p = Vector2::new((i as f64 + 0.5) * res, (j as f64 + 0.5) * res);
            out[j * nx + i] = w.clearance(p);
        }
    }
    out
}

fn poses(n: usize, w: &World) -> Vec<Pose2> {
    // A lawnmower trajectory with rotations, 100 000 poses 1.3 cm apart.
    let mut out = Vec::with_capacity(n);
    let (mut x, mut y, mut dir) = (0.2, 0.2, 1.0);
    for k in 0..n {
        x += 0.013 * dir;
        if x > w.width - 0.2 || x < 0.2 {
            dir = -dir;
            y += 0.1;
            if y > w.height - 0.2 {
                y = 0.2;
            }
        }
        out.push(Pose2::new(x, y, 0.001 * k as f64));
    }
    out
}

/// Baseline coverage: test every cell of each footprint's bounding box.
fn naive_coverage(w: &World, r: &Robot, poses: &[Pose2], cell: f64) -> usize {
    let nx = (w.width / cell).ceil() as usize;
    let ny = (w.height / cell).ceil() as usize;
    let mut hit = vec![false; nx * ny];
    for p in poses {
        let rect = Rect::new(p.translation(), Vector2::new(r.length, r.width), p.yaw);
        let (lo, hi) = rect.aabb();
        let i0 = (lo.x / cell).floor().max(0.0) as usize;
        let j0 = (lo.y / cell).floor().max(0.0) as usize;
        let i1 = ((hi.x / cell).ceil() as usize).min(nx);
        let j1 = ((hi.y / cell).ceil() as usize).min(ny);
        for j in j0..j1 {
            for i in i0..i1 {
                if rect.contains(Vector2::new(
                    (i as f64 + 0.5) * cell,
                    (j as f64 + 0.5) * cell,
                )) {
                    hit[j * nx + i] = true;
                }
            }
        }
    }
    hit.iter().filter(|&&h| h).count()
}

fn bench(c: &mut Criterion) {
    let cfg = default_config();
    let mut g = c.benchmark_group("plan");
    g.sample_size(20);
    g.bench_function("default_world_1cm", |b| {
        b.iter(|| plan(black_box(&cfg.world), &cfg.robot, &cfg.planner).expect("plan"))
    });
    let big = big_world();
    let params = PlannerParams {
        resolution: 0.02,
        ..cfg.planner.clone()
    };
    g.bench_function("room_10x10m_10_obstacles_2cm", |b| {
        b.iter(|| plan(black_box(&big), &cfg.robot, &params).expect("plan"))
    });
    g.finish();

    let mut g = c.benchmark_group("clearance_10x10m_2cm");
    g.sample_size(20);
    g.bench_function("feature_transform", |b| {
        b.iter(|| Grid::new(black_box(&big), 0.02))
    });
    g.bench_function("baseline_brute_force", |b| {
        b.iter(|| brute_clearance(black_box(&big), 0.02))
    });
    g.finish();

    let traj = poses(100_000, &cfg.world);
    let mut g = c.benchmark_group("coverage_1e5_poses_1cm");
    g.sample_size(10);
    // The map of the world (grid, clearance, reachability) is built once per world;
    // what is timed is evaluating the poses and summarising.
    let empty = CoverageMap::new(&cfg.world, &cfg.robot, 0.175, 0.01, None);
    g.bench_function("scanline", |b| {
        b.iter_batched(
            || empty.clone(),
            |mut m| {
                for p in &traj {
                    m.add_pose(p);
                }
                m.summary()
            },
            criterion::BatchSize::LargeInput,
        )
    });
    g.bench_function("baseline_naive_point_in_rect", |b| {
        b.iter(|| naive_coverage(&cfg.world, &cfg.robot, black_box(&traj), 0.01))
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
