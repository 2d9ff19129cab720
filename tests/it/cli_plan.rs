//! The `roomba plan` and `roomba coverage` commands end to end, through the binary:
//! outputs, JSON figures, and bad plan files rejected with file and line.

use std::path::{Path, PathBuf};
use std::process::Command;

fn roomba() -> Command {
    Command::new(env!("CARGO_BIN_EXE_roomba"))
}

fn config() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("config.toml")
}

#[test]
fn plan_writes_csv_pictures_and_json() {
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("plan.csv");
    let svg = dir.path().join("plan.svg");
    let out = roomba()
        .args(["plan", "--config"])
        .arg(config())
        .arg("-o")
        .arg(&csv)
        .arg("--svg")
        .arg(&svg)
        .arg("--json")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for key in [
        "waypoints",
        "path_length_m",
        "turns",
        "planned_coverage_free",
        "planned_coverage_reachable",
        "plan_ms",
    ] {
        assert!(v.get(key).is_some(), "missing {key} in {v}");
    }
    assert!(v["planned_coverage_reachable"].as_f64().unwrap() >= 0.995);
    let png = std::fs::read(dir.path().join("plan.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    let svg = std::fs::read_to_string(&svg).unwrap();
    assert!(svg.starts_with("<svg") && svg.contains("<polyline"));
    let text = std::fs::read_to_string(&csv).unwrap();
    assert!(text.starts_with("x,y,theta\n"));
    assert_eq!(
        text.lines().count() - 1,
        v["waypoints"].as_u64().unwrap() as usize
    );

    // The written plan evaluates to the same figure through `roomba coverage`.
    let out = roomba()
        .arg("coverage")
        .arg(&csv)
        .arg("--config")
        .arg(config())
        .arg("--json")
        .arg("--png")
        .arg(dir.path().join("cov.png"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let c: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let a = c["coverage_reachable"].as_f64().unwrap();
    let b = v["planned_coverage_reachable"].as_f64().unwrap();
    assert!((a - b).abs() < 0.002, "{a} vs {b}");
}

#[test]
fn bad_plan_files_are_rejected_with_file_and_line() {
    let dir = tempfile::tempdir().unwrap();
    let cases = [
        ("x,y\n0.5,0.5\n", ":1: expected the header `x,y,theta`"),
        (
            "x,y,theta\n0.5,0.5,0\n0.5,NaN,0\n",
            ":3: column `y`: expected a finite number, got `NaN`",
        ),
        ("x,y,theta\n0.5,0.5\n", ":2: expected 3 fields"),
        (
            "x,y,theta\n0.5,0.5,0\n1.25,1.25,0\n",
            ":3: waypoint (1.25, 1.25) has clearance 0.000 m, below the safe distance 0.145 m",
        ),
        (
            "x,y,theta\n0.5,0.5,0\n3.0,0.5,\n",
            ":3: waypoint (3, 0.5) is outside the room",
        ),
        (
            "x,y,theta\n0.5,0.05,0\n",
            ":2: waypoint (0.5, 0.05) has clearance 0.050 m",
        ),
        ("x,y,theta\n", "the plan has no waypoints"),
        (
            "x,y,theta\n0.5,0.5,abc\n",
            ":2: column `theta`: expected a finite number, got `abc`",
        ),
    ];
    for (k, (text, want)) in cases.iter().enumerate() {
        let p = dir.path().join(format!("bad{k}.csv"));
        std::fs::write(&p, text).unwrap();
        let out = roomba()
            .arg("coverage")
            .arg(&p)
            .arg("--config")
            .arg(config())
            .output()
            .unwrap();
        assert!(!out.status.success(), "case {k} accepted");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(want), "case {k}: want `{want}` in `{err}`");
        assert!(
            err.contains(&format!("bad{k}.csv")),
            "case {k}: file not named in `{err}`"
        );
    }
}

#[test]
fn bad_config_exits_non_zero_with_location() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("c.toml");
    std::fs::write(&p, "[world]\nwidth = -2\nheight = 1\n").unwrap();
    let out = roomba()
        .arg("plan")
        .arg("--config")
        .arg(&p)
        .arg("-o")
        .arg(dir.path().join("p.csv"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("c.toml:2: world.width: must be a positive number (m), got -2"),
        "{err}"
    );
    assert!(
        !dir.path().join("p.csv").exists(),
        "no plan written on bad config"
    );
}
