//! Fuzz target: plan CSV parsing, then the room and clearance check against the
//! default 2.5 m room with one obstacle (what `roomba sim` does before moving).
#![no_main]

use libfuzzer_sys::fuzz_target;
use nalgebra::Vector2;
use roomba::geometry::Rect;
use roomba::planning::PlanFile;
use roomba::world::World;
use std::path::Path;

/// The robot radius plus the planner margin of the default config, m.
const SAFE_DISTANCE: f64 = 0.175;

fuzz_target!(|data: &[u8]| {
    let text = String::from_utf8_lossy(data);
    let path = Path::new("fuzz/plan.csv");
    if let Ok(plan) = PlanFile::parse(&text, path) {
        let world = World {
            width: 2.5,
            height: 2.5,
            obstacles: vec![Rect::new(
                Vector2::new(1.25, 1.25),
                Vector2::new(0.4, 0.4),
                0.0,
            )],
            tags: vec![],
        };
        let _ = plan.check(path, world.width, world.height, SAFE_DISTANCE, &|p| {
            world.clearance(p)
        });
    }
});
