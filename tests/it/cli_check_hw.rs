//! `roomba check-hw` against a folder of rendered frames (`--camera-source`) and a
//! virtual MegaPi on a pseudo-terminal (`--port`): the camera rows (size, rate, the tag
//! in view and its distance), the board's banner, and each wheel pulsed alone on its
//! own port, confirmed by the user (`--ask`, answered on stdin), ending with every
//! motor at zero; a "no" names the sign to flip.

use crate::support::tag_frames;
use roomba::drive::megapi::Frame;
use roomba::settings::Section;
use roomba::sim::megapi::VirtualMegaPi;
use roomba::sim::RawFaults;
use std::io::Write;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// Run check-hw with `answers` on stdin while the virtual board answers; the output,
/// the exit status and every motor frame the board decoded.
fn check_hw(ask: bool, answers: &str) -> (bool, String, Vec<(u8, i16)>) {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("frames");
    std::fs::create_dir(&src).unwrap();
    tag_frames(&src, 400);
    let mut board = VirtualMegaPi::new(&RawFaults::default().validate().unwrap(), 1, None).unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_roomba"))
        .arg("check-hw")
        .args(ask.then_some("--ask"))
        .args(["--pulse", "0.2", "--camera-seconds", "1"])
        .arg("--camera-source")
        .arg(&src)
        .arg("--port")
        .arg(board.path())
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    child
        .stdin
        .take()
        .unwrap()
        .write_all(answers.as_bytes())
        .unwrap();
    // The board answers until the command ends (bounded: a hung check fails the test).
    let t0 = Instant::now();
    let status = loop {
        board.poll(t0.elapsed().as_secs_f64());
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(t0.elapsed() < Duration::from_secs(60), "check-hw hung");
        std::thread::yield_now();
    };
    board.poll(t0.elapsed().as_secs_f64());
    let out = child.wait_with_output().unwrap();
    let text =
        String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr);
    let runs = board
        .frame_log()
        .filter_map(|(_, f)| match f {
            Frame::MotorRun { port, speed } => Some((*port, *speed)),
            _ => None,
        })
        .collect();
    (status.success(), text, runs)
}

#[test]
fn every_wheel_is_pulsed_alone_and_confirmed() {
    let (ok, text, runs) = check_hw(true, "y\ny\ny\ny\n");
    assert!(ok, "{text}");
    assert!(
        text.contains("camera resolution") && text.contains("640x480"),
        "{text}"
    );
    assert!(
        text.contains("3 at 0.8"),
        "the tag and its distance: {text}"
    );
    assert!(text.contains("board firmware"), "{text}");
    assert!(
        text.contains("all ") && text.contains("checks passed"),
        "{text}"
    );
    // config.toml: FL 11 (sign -1), FR 2, BL 3 (sign -1), BR 10; each wheel alone at the
    // pulse PWM (90) on its port, the others at zero.
    for (port, sign) in [(11u8, -1i16), (2, 1), (3, -1), (10, 1)] {
        assert!(
            runs.contains(&(port, 90 * sign)),
            "port {port} never ran at {}: {runs:?}",
            90 * sign
        );
    }
    let alone = runs.iter().filter(|(_, s)| *s != 0).map(|(p, _)| *p);
    assert!(
        alone.clone().all(|p| [11, 2, 3, 10].contains(&p)),
        "{runs:?}"
    );
    // The last frame of every port is zero: the wheels are stopped.
    for port in [11u8, 2, 3, 10] {
        let last = runs.iter().rev().find(|(p, _)| *p == port).map(|r| r.1);
        assert_eq!(last, Some(0), "port {port} was left at {last:?}");
    }
}

#[test]
fn a_wheel_that_turned_backwards_names_its_sign() {
    let (ok, text, _) = check_hw(true, "y\nn\ny\ny\n");
    assert!(!ok, "{text}");
    assert!(text.contains("drive.signs.fr"), "{text}");
}

#[test]
fn without_ask_the_camera_judges_and_a_still_view_is_no_motion() {
    // The frames never change: every pulse must be judged "nothing moved", naming the
    // wheel's port key, and the wheels must still end at zero.
    let (ok, text, runs) = check_hw(false, "");
    assert!(!ok, "{text}");
    for key in ["fl", "fr", "bl", "br"] {
        assert!(
            text.contains(&format!("drive.ports.{key}")),
            "no fix named for {key}: {text}"
        );
    }
    assert_eq!(text.matches("(nothing)").count(), 4, "{text}");
    for port in [11u8, 2, 3, 10] {
        assert!(
            runs.iter().any(|r| r.0 == port && r.1 != 0),
            "port {port} never pulsed"
        );
        let last = runs.iter().rev().find(|(p, _)| *p == port).map(|r| r.1);
        assert_eq!(last, Some(0), "port {port} was left at {last:?}");
    }
}
