//! Simulated seconds per wall-clock second on the default world: physics only (the
//! baseline), fast mode (synthesised detections), rendered mode (640x480 frames), and
//! rendered mode plus the real AprilTag detector on every frame. Each iteration
//! simulates one second of the robot turning on the spot, so the view keeps changing;
//! the throughput is 1 s / the median iteration time.

use criterion::{criterion_group, criterion_main, Criterion};
use roomba::config::Config;
use roomba::msg::WheelPwm;
use roomba::sim::Simulator;
use roomba::vision::{CameraModel, Detector, DetectorParams};
use std::hint::black_box;
use std::path::Path;
use std::time::Duration;

/// Simulated time per iteration, s.
const SIM_SECONDS: f64 = 1.0;
/// Turning on the spot: every wheel well above its deadband.
const TURN: WheelPwm = WheelPwm([-120, 120, -120, 120]);

fn sim(mode: Option<&str>) -> Simulator {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let path = root.join("config.toml");
    let mut text = std::fs::read_to_string(&path).expect("config.toml");
    if let Some(m) = mode {
        text.push_str(&format!(
            "\n[sim]\ncamera = \"{m}\"\nstart_pose = [0.6, 0.6, 0.0]\n"
        ));
    } else {
        text.push_str("\n[sim]\nstart_pose = [0.6, 0.6, 0.0]\n");
    }
    let cfg = Config::parse(&text, &path).expect("default world");
    let mut s = cfg.simulator().expect("simulator");
    if mode.is_some() {
        let cam = CameraModel::load(&root.join("calib/camera.toml")).expect("camera.toml");
        s.attach_camera(&cam).expect("camera");
    }
    s.set_wheel_pwm(TURN);
    s
}

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("sim_1s");
    g.sample_size(10).measurement_time(Duration::from_secs(8));

    let mut physics = sim(None);
    g.bench_function("physics_only", |b| {
        b.iter(|| {
            physics.advance(SIM_SECONDS).expect("advance");
            black_box(physics.true_pose())
        })
    });

    let mut fast = sim(Some("fast"));
    g.bench_function("fast", |b| {
        b.iter(|| {
            fast.advance(SIM_SECONDS).expect("advance");
            black_box(fast.take_detections().len())
        })
    });

    let mut rendered = sim(Some("render"));
    g.bench_function("rendered", |b| {
        b.iter(|| {
            rendered.advance(SIM_SECONDS).expect("advance");
            black_box(rendered.take_frames().len())
        })
    });

    let mut with_det = sim(Some("render"));
    let mut det = Detector::new(&DetectorParams::default()).expect("detector");
    g.bench_function("rendered_plus_detector", |b| {
        b.iter(|| {
            with_det.advance(SIM_SECONDS).expect("advance");
            let mut n = 0;
            for f in with_det.take_frames() {
                let img = f.value.gray().expect("frame");
                n += det.detect(&img).expect("detect").len();
            }
            black_box(n)
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
