//! Filter consistency by Monte Carlo (Bar-Shalom's NEES / NIS tests): with the true
//! noise equal to the modelled noise, the run-averaged NEES of the robot pose and the
//! average NIS lie inside their 95 % chi-square bounds; a filter told the wrong
//! measurement noise fails the same checks (negative control).

use crate::estimation_support;

use estimation_support::{drive, simulate, wall_tags, Delivery, Run, FRAME_TICKS};
use roomba::estimation::{DelayMode, EkfParams};
use roomba::geometry::{wrap_angle, Pose2};
use std::collections::BTreeMap;

/// Monte Carlo runs (each a different noise realisation of the same drive).
const RUNS: u64 = 40;
/// Degrees of freedom of a pose error and of a tag measurement.
const DOF: f64 = 3.0;
/// Standard normal quantile of 0.975: two-sided 95 % bounds.
const Z975: f64 = 1.959_963_985;
/// Share of time steps whose run-averaged NEES must fall inside the per-step 95 %
/// bounds: 95 % expected, less the slack successive, correlated steps need.
const MIN_SHARE_INSIDE: f64 = 0.85;

/// Chi-square quantile (Wilson-Hilferty; relative error < 1e-3 for k >= 30).
fn chi2_quantile(k: f64, z: f64) -> f64 {
    let a = 2.0 / (9.0 * k);
    k * (1.0 - a + z * a.sqrt()).powi(3)
}

/// 95 % bounds of the mean of `n` chi-square(DOF) samples.
fn bounds(n: f64) -> (f64, f64) {
    (
        chi2_quantile(DOF * n, -Z975) / n,
        chi2_quantile(DOF * n, Z975) / n,
    )
}

/// What the checks found.
#[derive(Debug)]
struct Stats {
    /// Time-averaged, run-averaged NEES.
    mean_nees: f64,
    /// Bounds for a run-average of RUNS samples.
    nees_bounds: (f64, f64),
    /// Share of steps with the run-averaged NEES inside the bounds.
    share_inside: f64,
    /// Average NIS over every applied update.
    mean_nis: f64,
    /// Bounds for that average.
    nis_bounds: (f64, f64),
}

impl Stats {
    fn consistent(&self) -> bool {
        let inside = |v: f64, (lo, hi): (f64, f64)| v >= lo && v <= hi;
        inside(self.mean_nees, self.nees_bounds)
            && self.share_inside >= MIN_SHARE_INSIDE
            && inside(self.mean_nis, self.nis_bounds)
    }
}

fn monte_carlo(told_scale: f64, delivery: Delivery) -> Stats {
    let params = EkfParams {
        delay_mode: DelayMode::Replay,
        // The synthetic base drives each command at once.
        wheel_lag: 0.0,
        initial_sigma: estimation_support::START_SIGMA,
        ..EkfParams::default()
    };
    let tags = wall_tags(2.5, 2.5, 3);
    let start = Pose2::new(0.5, 0.5, 0.0);
    let mut nees_sum: BTreeMap<usize, f64> = BTreeMap::new();
    let (mut nis_sum, mut nis_n) = (0.0, 0usize);
    for seed in 0..RUNS {
        let run: Run = simulate(
            1000 + seed,
            start,
            params.initial_sigma,
            &tags,
            &params.noise,
            1.0,
            told_scale,
        );
        let (est, _, nis) = drive(&run, &params, delivery);
        for (k, (e, t)) in est.iter().zip(&run.truth).enumerate() {
            // Evaluate at the frames, after the update, from the second frame on
            // (at t = 0 the start pose is exact up to its prior).
            if k % FRAME_TICKS != 0 || k == 0 {
                continue;
            }
            let err = nalgebra::Vector3::new(
                t.x - e.pose.x,
                t.y - e.pose.y,
                wrap_angle(t.yaw - e.pose.yaw),
            );
            let inv = e.cov.try_inverse().expect("pose covariance invertible");
            *nees_sum.entry(k).or_default() += (err.transpose() * inv * err)[(0, 0)];
        }
        nis_sum += nis.iter().map(|(_, v)| v).sum::<f64>();
        nis_n += nis.len();
    }
    let nees_bounds = bounds(RUNS as f64);
    let steps = nees_sum.len() as f64;
    let avg: Vec<f64> = nees_sum.values().map(|s| s / RUNS as f64).collect();
    let inside = avg
        .iter()
        .filter(|v| **v >= nees_bounds.0 && **v <= nees_bounds.1)
        .count() as f64;
    Stats {
        mean_nees: avg.iter().sum::<f64>() / steps,
        nees_bounds,
        share_inside: inside / steps,
        mean_nis: nis_sum / nis_n as f64,
        nis_bounds: bounds(nis_n as f64),
    }
}

#[test]
fn nees_and_nis_inside_chi_square_bounds() {
    let s = monte_carlo(1.0, Delivery::Fixed(0));
    eprintln!("true noise: {s:?}");
    assert!(s.consistent(), "{s:?}");
}

#[test]
fn replay_of_late_measurements_stays_consistent() {
    // Measurements 0.9 s late under `replay`: the estimate now is the exact posterior
    // given the data up to 0.9 s ago plus the motion since, and says so.
    let s = monte_carlo(1.0, Delivery::Fixed(45));
    eprintln!("0.9 s late, replay: {s:?}");
    assert!(s.consistent(), "{s:?}");
}

#[test]
fn wrong_noise_fails_the_same_check() {
    // The filter is told the tags are twice as precise as they are.
    let s = monte_carlo(0.5, Delivery::Fixed(0));
    eprintln!("measurement noise under-stated 2x: {s:?}");
    assert!(!s.consistent(), "negative control passed: {s:?}");
    assert!(
        s.mean_nis > s.nis_bounds.1 && s.mean_nees > s.nees_bounds.1,
        "{s:?}"
    );
}

#[test]
fn chi2_quantile_matches_tables() {
    // chi-square(100): 0.025 -> 74.22, 0.975 -> 129.56.
    assert!((chi2_quantile(100.0, -Z975) - 74.22).abs() < 0.05);
    assert!((chi2_quantile(100.0, Z975) - 129.56).abs() < 0.05);
}
