//! EKF benchmarks: one tag update at N = 8, 16, 32, 64 landmarks against two dense
//! baselines on the same inputs (the textbook Joseph form with its n x n `I - K H`,
//! O(n³), and a careful dense `P -= K S Kᵀ`, O(n² m)), one predict, and delayed
//! updates at N = 32 that roll back 0.9 s over a 50 Hz history. Run:
//! `cargo bench --bench ekf_update`.
//!
//! Times are the benchmark thread's CPU time (`CLOCK_THREAD_CPUTIME_ID`), not wall
//! time: on a shared machine other processes would otherwise inflate every figure by
//! whatever share of the core they take.

#[path = "../tests/it/estimation_support.rs"]
mod estimation_support;

use criterion::measurement::{Measurement, ValueFormatter};
use criterion::{criterion_group, criterion_main, BatchSize, BenchmarkId, Criterion, Throughput};
use estimation_support::{DenseCovUpdate, DenseEkf};
use nalgebra::{DMatrix, DVector, Matrix3};
use roomba::estimation::{Ekf, EkfParams, Estimator};
use roomba::geometry::Pose2;
use roomba::msg::{TagDetections, TagMeasurement, Twist};
use roomba::time::Stamped;
use roomba::world::World;
use std::hint::black_box;
use std::time::Duration;

/// Criterion measurement: CPU time of the calling thread.
struct ThreadCpuTime;

fn thread_cpu_now() -> Duration {
    match nix::time::clock_gettime(nix::time::ClockId::CLOCK_THREAD_CPUTIME_ID) {
        Ok(ts) => Duration::new(ts.tv_sec() as u64, ts.tv_nsec() as u32),
        Err(e) => panic!("thread CPU clock unavailable: {e}"),
    }
}

impl Measurement for ThreadCpuTime {
    type Intermediate = Duration;
    type Value = Duration;
    fn start(&self) -> Duration {
        thread_cpu_now()
    }
    fn end(&self, i: Duration) -> Duration {
        thread_cpu_now().saturating_sub(i)
    }
    fn add(&self, v1: &Duration, v2: &Duration) -> Duration {
        *v1 + *v2
    }
    fn zero(&self) -> Duration {
        Duration::ZERO
    }
    fn to_f64(&self, v: &Duration) -> f64 {
        v.as_nanos() as f64
    }
    fn formatter(&self) -> &dyn ValueFormatter {
        &NanosFormatter
    }
}

/// Formats nanosecond values as ns / µs / ms like criterion's wall clock does.
struct NanosFormatter;

impl ValueFormatter for NanosFormatter {
    fn scale_values(&self, typical: f64, values: &mut [f64]) -> &'static str {
        let (div, unit) = if typical < 1e3 {
            (1.0, "ns")
        } else if typical < 1e6 {
            (1e3, "µs")
        } else if typical < 1e9 {
            (1e6, "ms")
        } else {
            (1e9, "s")
        };
        values.iter_mut().for_each(|v| *v /= div);
        unit
    }
    fn scale_throughputs(&self, _typical: f64, t: &Throughput, values: &mut [f64]) -> &'static str {
        let n = match t {
            Throughput::Bytes(n) | Throughput::BytesDecimal(n) | Throughput::Elements(n) => {
                *n as f64
            }
        };
        values.iter_mut().for_each(|v| *v = n * 1e9 / *v);
        "/s"
    }
    fn scale_for_machines(&self, _values: &mut [f64]) -> &'static str {
        "ns"
    }
}

type Crit = Criterion<ThreadCpuTime>;

/// Landmark counts of the update benchmark.
const SIZES: [usize; 4] = [8, 16, 32, 64];
/// Landmarks of the predict and delayed-update benchmarks.
const N_DELAYED: usize = 32;
/// Estimator period, s (50 Hz).
const TICK: f64 = 0.02;
/// Rollback depth, s (the seed's capture-to-detection delay).
const DELAY: f64 = 0.9;

fn world() -> World {
    World {
        width: 10.0,
        height: 10.0,
        obstacles: vec![],
        tags: vec![],
    }
}

/// A tag on a ring around the origin, id `i` of `n`.
fn ring(i: usize, n: usize) -> Pose2 {
    let a = i as f64 / n as f64 * std::f64::consts::TAU;
    Pose2::new(2.0 * a.cos(), 2.0 * a.sin(), a + std::f64::consts::PI)
}

fn measurement(robot: &Pose2, i: usize, n: usize) -> TagMeasurement {
    TagMeasurement {
        id: i as u32,
        rel: robot.between(&ring(i, n)),
        cov: Matrix3::from_diagonal_element(4e-4),
        lens: nalgebra::Vector3::zeros(),
    }
}

/// The default parameters without the twist-error state (robot block of 3, not 8).
fn pose_only() -> EkfParams {
    EkfParams {
        twist_bias: None,
        ..EkfParams::default()
    }
}

/// A filter with `n` landmarks, correlated by some motion and re-observations.
fn filled_ekf(n: usize) -> Ekf {
    filled_ekf_with(n, &EkfParams::default())
}

fn filled_ekf_with(n: usize, params: &EkfParams) -> Ekf {
    let mut ekf = Ekf::new(params, &world(), Pose2::identity()).expect("ekf");
    for i in 0..n {
        let robot = ekf.pose().pose;
        ekf.update(&measurement(&robot, i, n));
        ekf.predict(0.05, &Twist::new(0.1, 0.02, 0.3))
            .expect("predict");
    }
    for i in 0..n {
        let robot = ekf.pose().pose;
        ekf.update(&measurement(&robot, i, n));
    }
    ekf
}

/// The dense reference in exactly the sparse filter's state.
fn dense_copy(ekf: &Ekf) -> DenseEkf {
    let d = ekf.dim();
    DenseEkf {
        x: DVector::from_column_slice(ekf.mean()),
        p: DMatrix::from_column_slice(d, d, ekf.covariance().as_slice()),
        ids: ekf.landmark_ids().to_vec(),
        noise: *ekf.noise(),
        gate: EkfParams::default().gate_chi2,
        fixed: Vec::new(),
        // Only the update is benchmarked: β's walk matters for predict alone.
        bias_walk: ekf
            .twist_bias()
            .map(|_| [0.0; roomba::estimation::motion::BIAS_DIM]),
        cov_update: DenseCovUpdate::Joseph,
        range_scale: ekf.range_scale().is_some(),
        lateral_scale: ekf.lateral_scale().is_some(),
        lens_k1: ekf.lens_k1().is_some(),
    }
}

fn bench_update(c: &mut Crit) {
    let mut g = c.benchmark_group("update");
    for &n in &SIZES {
        let ekf = filled_ekf(n);
        let robot = ekf.pose().pose;
        let mut m = measurement(&robot, n / 2, n);
        m.rel.x += 0.01;
        let dense = dense_copy(&ekf);
        // The same measurement again and again on one filter: every call does the
        // full work (the state converges but the measurement keeps being applied).
        let mut sparse = ekf.clone();
        g.bench_with_input(BenchmarkId::new("sparse", n), &n, |b, _| {
            b.iter(|| black_box(sparse.update(black_box(&m))))
        });
        assert!(matches!(
            sparse.update(&m),
            roomba::estimation::UpdateOutcome::Applied { .. }
        ));
        let mut careful = dense.clone();
        careful.cov_update = DenseCovUpdate::Careful;
        let mut dense = dense.clone();
        g.bench_with_input(BenchmarkId::new("dense_reference", n), &n, |b, _| {
            b.iter(|| black_box(dense.update(black_box(&m))))
        });
        g.bench_with_input(BenchmarkId::new("dense_careful", n), &n, |b, _| {
            b.iter(|| black_box(careful.update(black_box(&m))))
        });
    }
    // The same without the twist-error state (`estimate_twist_bias = false`).
    for &n in &SIZES {
        let ekf = filled_ekf_with(n, &pose_only());
        let robot = ekf.pose().pose;
        let mut m = measurement(&robot, n / 2, n);
        m.rel.x += 0.01;
        let mut sparse = ekf.clone();
        g.bench_with_input(
            BenchmarkId::new("sparse_without_twist_bias", n),
            &n,
            |b, _| b.iter(|| black_box(sparse.update(black_box(&m)))),
        );
    }
    g.finish();
}

fn bench_predict(c: &mut Crit) {
    let mut ekf = filled_ekf(N_DELAYED);
    let tw = Twist::new(0.2, 0.05, 0.4);
    c.bench_function("predict/32", |b| {
        b.iter(|| ekf.predict(black_box(TICK), black_box(&tw)))
    });
    let mut ekf = filled_ekf_with(N_DELAYED, &pose_only());
    c.bench_function("predict_without_twist_bias/32", |b| {
        b.iter(|| ekf.predict(black_box(TICK), black_box(&tw)))
    });
}

/// An estimator with N_DELAYED landmarks and 2 s of 50 Hz history with changing
/// controls; with `frames`, also 10 Hz frames of 3 tags inside the history.
fn estimator_with_history(frames: bool) -> (Estimator, f64) {
    let n = N_DELAYED;
    let mut e =
        Estimator::new(&EkfParams::default(), &world(), 0.0, Pose2::identity()).expect("est");
    let all = TagDetections {
        frame_seq: 0,
        tags: (0..n)
            .map(|i| measurement(&Pose2::identity(), i, n))
            .collect(),
    };
    e.add_detections(&Stamped::new(0.0, all)).expect("init");
    let mut t = 0.0;
    for k in 1..=100 {
        t = k as f64 * TICK;
        e.advance_to(t).expect("advance");
        if frames && k % 5 == 0 {
            let robot = e.latest().pose;
            let tags = (0..3)
                .map(|j| measurement(&robot, (k + j) % n, n))
                .collect();
            let d = TagDetections {
                frame_seq: k as u64,
                tags,
            };
            e.add_detections(&Stamped::new(t, d)).expect("frame");
        }
        let tw = Twist::new(
            0.2,
            0.05 * (k as f64 * 0.1).sin(),
            0.5 * (k as f64 * 0.05).cos(),
        );
        e.set_control(t, tw).expect("control");
    }
    (e, t)
}

fn bench_delayed(c: &mut Crit) {
    let mut g = c.benchmark_group("delayed_update");
    for (name, frames) in [
        ("rollback_0.9s_50Hz", false),
        ("rollback_0.9s_50Hz_with_10Hz_frames", true),
    ] {
        let (est, now) = estimator_with_history(frames);
        let stamp = now - DELAY;
        let robot = est.pose_at(stamp).expect("in window").pose;
        let mut m = measurement(&robot, 7, N_DELAYED);
        m.rel.y += 0.01;
        g.bench_function(format!("{name}/32"), |b| {
            b.iter_batched_ref(
                || est.clone(),
                |e| black_box(e.add_measurement(Stamped::new(stamp, black_box(m)))),
                BatchSize::PerIteration,
            )
        });
    }
    g.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default().with_measurement(ThreadCpuTime);
    targets = bench_update, bench_predict, bench_delayed
}
criterion_main!(benches);
