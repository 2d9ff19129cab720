//! `--randomize R`: `roomba sim` and `roomba calibrate --sim` draw the same robot,
//! camera and room for the same R whatever `--seed` says, print the draw as a `[sim]`
//! block, and the run log's meta record keeps it.

use roomba::runlog::{read_run_log, Record};
use std::path::{Path, PathBuf};
use std::process::Command;

fn repo(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

/// The `[sim]` block a command printed (from its header to its last comment line).
fn block(stdout: &str) -> String {
    let start = stdout.find("# --randomize").expect("the draw is printed");
    let rest = &stdout[start..];
    let end = rest.find("# placement and survey").expect("block end");
    let line_end = rest[end..].find('\n').map_or(rest.len(), |k| end + k);
    rest[..line_end].to_string()
}

fn sim(dir: &Path, plan: &Path, r: &str, seed: &str, out: &str) -> String {
    let o = Command::new(env!("CARGO_BIN_EXE_roomba"))
        .current_dir(repo(""))
        .args(["sim", "--fast", "--randomize", r, "--seed", seed, "--plan"])
        .arg(plan)
        .arg("--out")
        .arg(dir.join(out))
        .output()
        .unwrap();
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// `roomba calibrate --sim --fast --dry-run` with `args`, from the repository.
fn calibrate(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_roomba"))
        .current_dir(repo(""))
        .args(["calibrate", "--sim", "--fast", "--dry-run"])
        .args(args)
        .output()
        .unwrap()
}

#[test]
fn the_draw_is_printed_the_same_in_both_commands_and_kept_in_the_meta_record() {
    let dir = tempfile::tempdir().unwrap();
    let plan = dir.path().join("plan.csv");
    std::fs::write(&plan, "x,y,theta\n0.6,1.25,0\n0.7,1.25,\n").unwrap();
    let a = block(&sim(dir.path(), &plan, "3", "1", "a"));
    assert!(a.starts_with("# --randomize 3"), "{a}");
    assert!(a.contains("\n[sim]\ngain = ["), "{a}");
    // Another noise seed: the same robot; another R: another one.
    assert_eq!(block(&sim(dir.path(), &plan, "3", "9", "b")), a);
    assert_ne!(block(&sim(dir.path(), &plan, "4", "1", "c")), a);
    let log = read_run_log(&dir.path().join("a").join("run.mcap")).unwrap();
    let stored = log.records.iter().find_map(|r| match r {
        Record::Meta { randomized, .. } => Some(randomized.clone()),
        _ => None,
    });
    assert_eq!(
        stored,
        Some(Some(a.clone())),
        "the meta record keeps the draw"
    );
    // Calibration prints the same draw (whether or not it then finds the robot).
    let o = calibrate(&["--pose", "0.6,1.25,0", "--randomize", "3"]);
    assert_eq!(block(&String::from_utf8_lossy(&o.stdout)), a);
}

#[test]
fn a_calibration_refused_head_on_is_retried_off_the_tags_normal() {
    // A camera whose fx and fy are 2.4 % apart (a poor chessboard calibration; the
    // randomized ones keep them within 0.3 %): from the tag with the most room, seen
    // head-on, its strafe reads far from forward and the fit is refused; put down
    // again 25 degrees off a tag's normal, it calibrates.
    let dir = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(repo("config.toml")).unwrap()
        + "\n[sim]\nintrinsics_error = [-0.012, 0.012, 0.0, 0.0]\n";
    let path = dir.path().join("aspect.toml");
    std::fs::write(&path, &text).unwrap();
    let o = calibrate(&["--config", path.to_str().unwrap()]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{out}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let refused = out.find("refused from there: the calibration measured wheels.strafe");
    let again = out.find("put down again facing tag");
    assert!(refused.is_some() && again > refused, "{out}");
    // The written strafe efficiency is one rollers have: the truth's within 0.15 (the
    // aspect error still reads in it from 25 degrees off the normal, 0.835 for 0.94).
    let cfg = roomba::config::Config::parse(&text, &path).unwrap();
    let truth = (1.0 - cfg.sim.slip[1]) / (1.0 - cfg.sim.slip[0]);
    let strafe: f64 = out
        .lines()
        .find_map(|l| l.strip_prefix("rollers  strafe efficiency "))
        .and_then(|l| l.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .expect("a rollers line");
    assert!((strafe - truth).abs() < 0.15, "{strafe} for {truth}: {out}");
}
