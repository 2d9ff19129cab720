//! CLI edge faults: a closed stdout (`roomba plan | head -1`) ends the command cleanly
//! (exit 0, no panic message) instead of `println!` panicking on the broken pipe.
//! The reader end is closed before the command can write: the config is read from
//! stdin, which the test feeds only after closing stdout's reader.

use std::io::Write;
use std::path::Path;
use std::process::{Command, Output, Stdio};

/// Run `roomba args` (config from stdin) with its stdout reader already closed.
fn with_closed_stdout(args: &[&str]) -> Output {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let config = std::fs::read_to_string(root.join("config.toml")).unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_roomba"))
        .args(args)
        .current_dir(root)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let mut stdin = child.stdin.take().unwrap();
    stdin.write_all(config.as_bytes()).unwrap();
    drop(stdin);
    child.wait_with_output().unwrap()
}

fn assert_clean(o: &Output) {
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "exit {:?}: {stderr}", o.status);
    assert!(
        !stderr.contains("panicked") && !stderr.contains("failed printing"),
        "{stderr}"
    );
}

#[test]
fn closed_stdout_ends_check_config_cleanly() {
    assert_clean(&with_closed_stdout(&[
        "check-config",
        "--config",
        "/dev/stdin",
    ]));
}

#[test]
fn closed_stdout_ends_plan_cleanly_after_writing_the_plan() {
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("plan.csv");
    let csv_arg = csv.display().to_string();
    for json in [false, true] {
        let mut args = vec!["plan", "--config", "/dev/stdin", "-o", &csv_arg];
        if json {
            args.push("--json");
        }
        assert_clean(&with_closed_stdout(&args));
        let text = std::fs::read_to_string(&csv).unwrap();
        assert!(text.starts_with("x,y,theta\n") && text.lines().count() > 10);
    }
}

#[test]
fn errors_still_fail_with_a_closed_stdout() {
    let o = with_closed_stdout(&["check-config", "--config", "/nonexistent/config.toml"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("/nonexistent/config.toml"));
}
