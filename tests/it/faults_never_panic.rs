//! Never-panics suite (issue 8, item 12), run by `make test` on the stable toolchain:
//! random bytes, random strings and mutated valid files thrown at every parser of
//! outside input — config (parse and validate), plan CSV (parse and check), motor and
//! camera calibrations, the MegaPi frame decoder, the reply decoder, and the virtual
//! board behind a real pty. Each returns a value or an error; none panics, and the
//! decoders keep bounded buffers and resynchronise. The same entry points are the
//! cargo-fuzz targets in `fuzz/` (nightly).

use proptest::prelude::*;
use roomba::config::Config;
use roomba::drive::megapi::{encode_motor_run, Decoder, Frame, ReplyDecoder, MAX_FRAME_LEN};
use roomba::drive::MotorCalib;
use roomba::planning::PlanFile;
use roomba::vision::CameraModel;
use std::path::Path;

fn repo(p: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

fn shipped(p: &str) -> Vec<u8> {
    std::fs::read(repo(p)).unwrap()
}

/// One edit of a file: insert, delete or overwrite a byte at a position (taken modulo
/// the length).
#[derive(Debug, Clone)]
enum Edit {
    Insert(usize, u8),
    Delete(usize),
    Overwrite(usize, u8),
}

/// Bytes that matter to the parsers more often than uniform noise would hit them.
fn interesting_byte() -> impl Strategy<Value = u8> {
    prop_oneof![
        3 => any::<u8>(),
        1 => prop::sample::select(b"=[]{}\",.#\n-+0123456789eEnaif\r\t ".to_vec()),
    ]
}

fn edits() -> impl Strategy<Value = Vec<Edit>> {
    prop::collection::vec(
        prop_oneof![
            (any::<usize>(), interesting_byte()).prop_map(|(p, b)| Edit::Insert(p, b)),
            any::<usize>().prop_map(Edit::Delete),
            (any::<usize>(), interesting_byte()).prop_map(|(p, b)| Edit::Overwrite(p, b)),
        ],
        1..12,
    )
}

fn mutate(file: &[u8], edits: &[Edit]) -> String {
    let mut b = file.to_vec();
    for e in edits {
        let n = b.len().max(1);
        match *e {
            Edit::Insert(p, x) => b.insert(p % (b.len() + 1), x),
            Edit::Delete(p) if !b.is_empty() => {
                b.remove(p % n);
            }
            Edit::Overwrite(p, x) if !b.is_empty() => b[p % n] = x,
            _ => {}
        }
    }
    String::from_utf8_lossy(&b).into_owned()
}

/// Every file-parsing entry point on `text`; results are ignored, panics fail the test.
fn parse_everything(text: &str) {
    let cfg = Config::parse(text, Path::new("fuzz/config.toml"));
    let world = Config::load(&repo("config.toml")).unwrap();
    if let Ok(plan) = PlanFile::parse(text, Path::new("fuzz/plan.csv")) {
        let c = cfg.as_ref().unwrap_or(&world);
        let _ = plan.check(
            Path::new("fuzz/plan.csv"),
            c.world.width,
            c.world.height,
            0.175,
            &|q| c.world.clearance(q),
        );
    }
    let _ = MotorCalib::parse(text, Path::new("fuzz/motors.toml"));
    let _ = CameraModel::parse(text, Path::new("fuzz/camera.toml"));
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    #[test]
    fn random_text_never_panics_a_parser(text in ".{0,400}") {
        parse_everything(&text);
    }

    #[test]
    fn random_bytes_never_panic_a_parser(bytes in prop::collection::vec(any::<u8>(), 0..400)) {
        parse_everything(&String::from_utf8_lossy(&bytes));
    }

    #[test]
    fn mutated_config_never_panics(e in edits()) {
        parse_everything(&mutate(&shipped("config.toml"), &e));
    }

    #[test]
    fn mutated_calibrations_never_panic(e in edits()) {
        parse_everything(&mutate(&shipped("calib/motors.toml"), &e));
        parse_everything(&mutate(&shipped("calib/camera.toml"), &e));
    }

    #[test]
    fn mutated_plan_never_panics(e in edits()) {
        let plan = b"x,y,theta\n0.3,0.3,0\n0.6,0.3,\n0.6,0.6,1.5708\n2.2,2.2,-3.1\n";
        parse_everything(&mutate(plan, &e));
    }

    #[test]
    fn the_frame_decoder_never_panics_stays_bounded_and_resyncs(
        chunks in prop::collection::vec(prop::collection::vec(
            prop_oneof![3 => any::<u8>(), 1 => Just(0xFFu8), 1 => Just(0x55u8)], 0..64), 0..16),
        port in 1u8..16,
        speed in -255i16..=255,
    ) {
        let mut d = Decoder::new();
        for c in &chunks {
            let _ = d.push(c).count();
            prop_assert!(d.pending() <= 3 + usize::from(MAX_FRAME_LEN));
        }
        // Whatever came before, repeated good frames get through: a torn frame can
        // swallow at most MAX_FRAME_LEN bytes before the decoder resyncs.
        let good = encode_motor_run(0, port, speed);
        let reps = usize::from(MAX_FRAME_LEN) / good.len() + 2;
        let frames: Vec<Frame> = d.push(&good.repeat(reps)).collect();
        prop_assert!(frames.contains(&Frame::MotorRun { port, speed }), "{:?}", frames);
    }

    #[test]
    fn the_reply_decoder_never_panics(chunks in prop::collection::vec(prop::collection::vec(any::<u8>(), 0..200), 0..16)) {
        let mut d = ReplyDecoder::new();
        for c in &chunks {
            let _ = d.push(c).count();
        }
    }
}

mod board {
    //! The virtual MegaPi's parser behind its real pty.
    use super::*;
    use std::io::Write;
    use std::time::Duration;

    /// Wall time allowed for the kernel to hand bytes across the pty.
    const PTY_TIMEOUT: Duration = Duration::from_secs(2);

    proptest! {
        #![proptest_config(ProptestConfig { cases: 12, ..ProptestConfig::default() })]

        #[test]
        fn random_bytes_to_the_virtual_board_never_panic_it(
            noise in prop::collection::vec(any::<u8>(), 0..600),
            speed in -255i16..=255,
        ) {
            let cfg = Config::load(&repo("config.toml")).unwrap();
            let mut sim = cfg.simulator().unwrap();
            let path = sim.attach_megapi(None).unwrap();
            let mut host = serialport::new(path.to_string_lossy(), 115_200)
                .timeout(Duration::ZERO)
                .open_native()
                .unwrap();
            sim.step().unwrap();
            let port = cfg.drive.ports[1];
            let good = encode_motor_run(0, port, speed);
            let mut bytes = noise.clone();
            bytes.extend(good.repeat(usize::from(MAX_FRAME_LEN) / good.len() + 2));
            host.write_all(&bytes).unwrap();
            prop_assert!(sim.sync_megapi(bytes.len() as u64, PTY_TIMEOUT));
            prop_assert_eq!(sim.port_pwm(port), speed);
        }
    }
}
