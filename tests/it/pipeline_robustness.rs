//! The reduced robustness matrix: `scripts/robustness` itself, on two randomized
//! robots in two rooms, the default one and the 1.5 m one (each calibrated with `roomba calibrate --sim --randomize R`,
//! then run with `roomba sim --randomize R`, fast camera, lock-step).

use std::process::Command;

/// The totals line's figures: (runs, done, calibration failures, runs with a
/// collision, median reachable coverage %, median pose RMSE cm).
fn totals(out: &str) -> (u32, u32, u32, u32, f64, f64) {
    let line = out
        .lines()
        .find(|l| l.starts_with("totals:"))
        .unwrap_or_else(|| panic!("no totals line in:\n{out}"));
    let nums: Vec<f64> = line
        .split(|c: char| !(c.is_ascii_digit() || c == '.'))
        .filter(|s| !s.is_empty() && *s != ".")
        .filter_map(|s| s.parse().ok())
        .collect();
    // runs, done, done %, calibration failures, collided, collisions, median reach %,
    // median pose cm.
    assert_eq!(nums.len(), 8, "{line}");
    (
        nums[0] as u32,
        nums[1] as u32,
        nums[3] as u32,
        nums[4] as u32,
        nums[6],
        nums[7],
    )
}

#[test]
fn a_reduced_matrix_of_randomized_robots_is_done_covering_the_rooms() {
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new("scripts/robustness")
        .args(["--seeds", "1-2", "--worlds", "default,small_room", "--out"])
        .arg(dir.path())
        .env("ROOMBA", env!("CARGO_BIN_EXE_roomba"))
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    let err = String::from_utf8_lossy(&out.stderr);
    // One row per run, each with the world and R.
    for (w, r) in [
        ("default", 1),
        ("default", 2),
        ("small_room", 1),
        ("small_room", 2),
    ] {
        assert!(
            text.lines()
                .any(|l| l.starts_with(&format!("| {w} | {r} | done |"))),
            "{w} R={r} not done:\n{text}\n{err}"
        );
    }
    // Each row ends with its first contact set against the estimate then, or none.
    for l in text.lines().filter(|l| l.contains(" | done |")) {
        let last = l
            .trim_end_matches('|')
            .rsplit('|')
            .next()
            .unwrap_or("")
            .trim();
        assert!(
            last == "none" || (last.contains(" sigma") && last.contains(" s since a tag")),
            "no first contact in: {l}"
        );
    }
    let (runs, done, calib, _collided, reach, pose) = totals(&text);
    assert_eq!((runs, done, calib), (4, 4, 0), "{text}");
    assert!(
        reach >= 98.0,
        "median reachable coverage {reach} %:\n{text}"
    );
    assert!(pose <= 3.0, "median pose RMSE {pose} cm:\n{text}");
    // Not yet held: no collision. Each of these runs touches a wall, at the 2 cm
    // perimeter clearance, with the camera's calibration and mount errors
    // (docs/benchmarks.md, "Robots it does not know").
    // Each robot's draw is in its calibration log and its run log's folder.
    for r in [1, 2] {
        let log =
            std::fs::read_to_string(dir.path().join(format!("small_room/r{r}/calibrate.log")))
                .unwrap();
        assert!(log.contains(&format!("# --randomize {r}")), "{log}");
        assert!(dir
            .path()
            .join(format!("small_room/r{r}/run/run.mcap"))
            .exists());
    }
}

#[test]
fn the_matrix_refuses_bad_arguments_before_running_anything() {
    let dir = tempfile::tempdir().unwrap();
    for args in [
        vec!["--seeds", "5-2"],
        vec!["--seeds", "x"],
        vec!["--worlds", "nowhere"],
        vec!["--frobnicate"],
    ] {
        let out = Command::new("scripts/robustness")
            .args(&args)
            .arg("--out")
            .arg(dir.path())
            .env("ROOMBA", env!("CARGO_BIN_EXE_roomba"))
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(2), "{args:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("robustness:"), "{args:?}: {err}");
    }
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
}
