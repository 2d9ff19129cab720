//! Data safety (issue 8, item 14): a process SIGKILLed while writing `calib/*.toml`
//! leaves either the old or the new file, never a torn one. The writer is this test
//! binary itself, re-executed as a child that rewrites a calibration in a loop with the
//! production writers (`calibration::write_atomic`, used by `roomba calibrate`, and
//! `app::calibrate_camera::write_atomic`, used by `roomba calibrate camera`); the parent
//! kills it 100 times at varied points and checks the file each time.

use roomba::drive::MotorCalib;
use roomba::vision::CameraModel;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

/// Set in the child's environment: the file to rewrite, and which writer to use.
const CHILD_FILE: &str = "ROOMBA_FAULTS_WRITER_FILE";
const CHILD_KIND: &str = "ROOMBA_FAULTS_WRITER_KIND";
/// The line the child prints once its first write is complete.
const READY: &str = "writer ready";
/// Kills per file kind (100 in all).
const KILLS_PER_KIND: u32 = 50;
/// Comment lines padding each version, so one write is long enough to be cut.
const PADDING_LINES: usize = 4000;

fn repo(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

/// The two versions of a file that the child alternates between.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Kind {
    Motors,
    Camera,
}

impl Kind {
    fn name(self) -> &'static str {
        match self {
            Kind::Motors => "motors",
            Kind::Camera => "camera",
        }
    }

    /// The old and the new text: valid files that differ in a value, padded.
    fn versions(self) -> [String; 2] {
        let pad = |text: String, tag: &str| {
            let mut t = text;
            for i in 0..PADDING_LINES {
                t.push_str(&format!("# {tag} padding line {i}\n"));
            }
            t
        };
        match self {
            Kind::Motors => {
                let base = MotorCalib::load(&repo("calib/motors.toml")).unwrap();
                let mut new = base;
                new.forward.gain *= 1.5;
                new.strafe.deadband += 3.0;
                [
                    pad(base.to_toml("old").unwrap(), "old"),
                    pad(new.to_toml("new").unwrap(), "new"),
                ]
            }
            Kind::Camera => {
                let text = std::fs::read_to_string(repo("calib/camera.toml")).unwrap();
                let new = text.replacen("fx = 500.0", "fx = 612.5", 1);
                assert_ne!(new, text);
                [pad(text, "old"), pad(new, "new")]
            }
        }
    }

    /// Rewrite `path` with `text` through the production writer.
    fn write(self, path: &Path, text: &str) {
        match self {
            Kind::Motors => roomba::calibration::write_atomic(path, text.as_bytes()).unwrap(),
            Kind::Camera => roomba::app::calibrate_camera::write_atomic(path, text).unwrap(),
        }
    }

    /// The file must parse as a calibration and be exactly one of the two versions.
    fn check(self, path: &Path, versions: &[String; 2], kill: u32) {
        let text = std::fs::read_to_string(path).unwrap();
        assert!(
            versions.contains(&text),
            "kill {kill}: {} is neither the old nor the new file ({} bytes)",
            path.display(),
            text.len()
        );
        match self {
            Kind::Motors => {
                MotorCalib::parse(&text, path).unwrap();
            }
            Kind::Camera => {
                CameraModel::parse(&text, path).unwrap();
            }
        }
    }
}

/// The child: only active when re-executed by the kill test (as a normal test it
/// returns at once). Writes the old and the new version alternately until killed.
#[test]
fn calibration_writer_child_process() {
    let (Ok(file), Ok(kind)) = (std::env::var(CHILD_FILE), std::env::var(CHILD_KIND)) else {
        return;
    };
    let kind = if kind == "camera" {
        Kind::Camera
    } else {
        Kind::Motors
    };
    let path = PathBuf::from(file);
    let versions = kind.versions();
    kind.write(&path, &versions[1]);
    println!("{READY}");
    loop {
        kind.write(&path, &versions[0]);
        kind.write(&path, &versions[1]);
    }
}

/// The child test's full name in this binary (`<module>::calibration_writer_child_process`,
/// the module path without the binary's crate name).
fn child_test_name() -> String {
    let module = module_path!().split_once("::").map_or("", |m| m.1);
    format!("{module}::calibration_writer_child_process")
}

#[test]
fn killed_calibration_writes_leave_the_old_or_the_new_file() {
    let dir = tempfile::tempdir().unwrap();
    let me = std::env::current_exe().unwrap();
    let mut interrupted = 0;
    for kind in [Kind::Motors, Kind::Camera] {
        let path = dir.path().join(format!("calib/{}.toml", kind.name()));
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        let versions = kind.versions();
        kind.write(&path, &versions[0]);
        for kill in 0..KILLS_PER_KIND {
            let mut child = Command::new(&me)
                .args([
                    "--exact",
                    &child_test_name(),
                    "--nocapture",
                    "--test-threads=1",
                ])
                .env(CHILD_FILE, &path)
                .env(CHILD_KIND, kind.name())
                .stdout(Stdio::piped())
                .stderr(Stdio::null())
                .spawn()
                .unwrap();
            let out = child.stdout.take().unwrap();
            let ready = BufReader::new(out)
                .lines()
                .map_while(Result::ok)
                .any(|l| l.contains(READY));
            assert!(ready, "child never became ready");
            // Vary the kill point over a few write cycles (0 to ~6 ms).
            std::thread::sleep(Duration::from_micros(u64::from(kill) * 127 % 6000));
            child.kill().unwrap();
            child.wait().unwrap();
            // A temporary file left beside the target: the kill landed inside a write.
            // Removed, so the next kill is counted on its own.
            let left = roomba::files::temp_files(&path);
            interrupted += usize::from(!left.is_empty());
            for t in left {
                std::fs::remove_file(t).unwrap();
            }
            kind.check(&path, &versions, kill);
        }
    }
    // The test must have cut writes in the middle, not only between them.
    assert!(
        interrupted >= 10,
        "only {interrupted} of {} kills landed inside a write",
        2 * KILLS_PER_KIND
    );
}
