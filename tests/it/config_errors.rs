//! A table of broken config files, each with the message it must produce (file, line,
//! key path, what was expected).

use roomba::config::Config;
use std::path::Path;

const GOOD: &str = r#"[world]
width = 2.5
height = 2.5

[[world.obstacles]]
center = [1.25, 1.25]
size = [0.4, 0.4]

[[world.tags]]
id = 0
pose = [0.6, 0.0, 1.5708]

[robot]
radius = 0.125
footprint = [0.19, 0.16]

[planner]
row_spacing = 0.1
"#;

fn err(text: &str) -> String {
    Config::parse(text, Path::new("config.toml"))
        .unwrap_err()
        .to_string()
}

#[test]
fn the_good_config_loads() {
    let c = Config::parse(GOOD, Path::new("config.toml")).unwrap();
    assert_eq!(c.world.obstacles.len(), 1);
    assert_eq!(c.world.tags[0].size, roomba::world::DEFAULT_TAG_SIZE);
}

#[test]
fn the_shipped_config_loads() {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("config.toml");
    let c = Config::load(&p).unwrap();
    assert!(c.world.tags.len() >= 12);
}

#[test]
fn bad_configs_name_file_line_key_and_expectation() {
    let cases: Vec<(String, &str)> = vec![
        (
            GOOD.replace("size = [0.4, 0.4]", "size = [0.4, -1]"),
            "config.toml:7: world.obstacles[0].size: must be two positive numbers (m), got [0.4, -1.0]",
        ),
        (
            GOOD.replace("width = 2.5", "width = nan"),
            "config.toml:2: world.width: must be a positive number (m), got NaN",
        ),
        (
            GOOD.replace("radius = 0.125", "radiuss = 0.125"),
            "config.toml:14: unknown field `radiuss`, expected `radius` or `footprint`",
        ),
        (
            GOOD.replace("height = 2.5", "height = \"tall\""),
            "config.toml:3: invalid type: string \"tall\", expected f64",
        ),
        (
            GOOD.replace("footprint = [0.19, 0.16]", "footprint = [0.19]"),
            "config.toml:15: robot.footprint: must be two positive numbers [length, width] (m), got [0.19]",
        ),
        (
            GOOD.replace("row_spacing = 0.1", "row_spacing = 0"),
            "config.toml:18: planner.row_spacing: must be a number in [0.005, 10] (m), got 0",
        ),
        (
            GOOD.replace("row_spacing = 0.1", "second_pass = \"twice\""),
            "config.toml:18: unknown variant `twice`, expected `none` or `mirrored`",
        ),
        (
            GOOD.replace("pose = [0.6, 0.0, 1.5708]", "pose = [3.6, 0.0, 1.5708]"),
            "config.toml:11: world.tags[0].pose: must lie in the room [0, 2.5] x [0, 2.5] (m, 0.05 m tolerance), got [3.6, 0.0, 1.5708]",
        ),
        (
            format!("{GOOD}\n[[world.tags]]\nid = 0\npose = [1.0, 0.0, 1.5708]\n"),
            "world.tags[1].id: must be unique, got 0 again (also tags[0])",
        ),
        (
            GOOD.replace("center = [1.25, 1.25]", "center = [9.0, 1.25]"),
            "config.toml:6: world.obstacles[0].center: must lie inside the room [0, 2.5] x [0, 2.5] (m), got [9.0, 1.25]",
        ),
        (
            GOOD.replace("[robot]", "[robot\n"),
            "config.toml:13:",
        ),
        (
            GOOD.replace("[world]\nwidth = 2.5\nheight = 2.5\n", ""),
            "missing field `width`",
        ),
        (
            GOOD.replace("id = 0", "id = 900"),
            "world.tags[0].id: must be a tag36h11 id in 0..=586, got 900",
        ),
        (
            format!("{GOOD}\n[bogus]\nx = 1\n"),
            "unknown field `bogus`",
        ),
    ];
    for (text, want) in cases {
        let got = err(&text);
        assert!(got.contains(want), "\nwant: {want}\n got: {got}");
        assert!(got.starts_with("config.toml:"), "no file name in: {got}");
    }
}

#[test]
fn unreadable_file_is_named() {
    let e = Config::load(Path::new("/nonexistent/roomba.toml"))
        .unwrap_err()
        .to_string();
    assert!(
        e.starts_with("/nonexistent/roomba.toml: cannot read config"),
        "{e}"
    );
}

/// Negative and NaN timeouts, wrong types and unknown keys in the stage sections, each
/// named by file, line, key path and the range expected (appended to the shipped config,
/// so the line is the appended one).
#[test]
fn bad_stage_settings_name_file_line_key_and_expectation() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("config.toml");
    let good = std::fs::read_to_string(&path).unwrap();
    // Two blank lines, the section header, then the key.
    let line = good.lines().count() + 4;
    let cases = [
        (
            "[drive]\ncmd_timeout = -0.5",
            "drive.cmd_timeout: must be a number in [0.01, 10] (s), got -0.5",
        ),
        (
            "[drive]\ncmd_timeout = nan",
            "drive.cmd_timeout: must be a number in [0.01, 10] (s), got NaN",
        ),
        (
            "[drive]\nbanner_timeout = -1.0",
            "drive.banner_timeout: must be a number in [0, 30] (s), got -1",
        ),
        (
            "[drive]\nack_timeout = -0.1",
            "drive.ack_timeout: must be a number in [0, 60] (s), got -0.1",
        ),
        (
            "[drive]\nreconnect_backoff = -1.0",
            "drive.reconnect_backoff: must be a number in [0.01, 60] (s), got -1",
        ),
        (
            "[drive]\nfault_after = -2",
            "invalid value: integer `-2`, expected u32",
        ),
        (
            "[drive]\nrate = \"fast\"",
            "invalid type: string \"fast\", expected f64",
        ),
        (
            "[drive]\nspeed = 1",
            "unknown field `speed`, expected one of `wheel_radius`",
        ),
        (
            "[pipeline]\ntimeout = -3.0",
            "pipeline.timeout: must be a non-negative number (s), got -3",
        ),
        (
            "[pipeline]\nfirst_fix_timeout = -1.0",
            "pipeline.first_fix_timeout: must be a non-negative number (s), got -1",
        ),
        (
            "[sim.faults]\nreconnect_after = -1.0",
            "sim.faults.reconnect_after: must be a number in [0, 3600] (s), got -1",
        ),
        (
            "[control]\nbogus = 1",
            "unknown field `bogus`, expected one of `position`",
        ),
    ];
    for (extra, want) in cases {
        let text = format!("{good}\n\n{extra}\n");
        let got = Config::parse(&text, Path::new("config.toml"))
            .map(|_| ())
            .unwrap_err()
            .to_string();
        let want = format!("config.toml:{line}: {want}");
        assert!(got.starts_with(&want), "\nwant: {want}\n got: {got}");
    }
}
