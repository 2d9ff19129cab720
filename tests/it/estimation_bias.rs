//! The twist-error state (`[ekf] estimate_twist_bias`): on a scripted drive whose base
//! drives a biased twist (scaled axes, curving when commanded straight), with tag
//! measurements delivered 0.9 s late under `replay`, the estimate with the state is
//! clearly better than without it (the forward prediction over the last 0.9 s uses
//! the corrected twist), it recovers the bias, and it stays consistent (NEES).

use crate::estimation_support;

use estimation_support::{
    drive, gauss, odometry, rmse, script, simulate_script, wall_tags, Delivery, Run, DELAY_TICKS,
    TICK,
};
use roomba::estimation::motion::BIAS_DIM;
use roomba::estimation::{motion, DelayMode, EkfParams, TwistBiasParams};
use roomba::geometry::{wrap_angle, Pose2};
use roomba::msg::{PoseEstimate, Twist};

/// Noise realisations averaged.
const SEEDS: u64 = 12;
/// The base's true twist error: vx 4 % fast, vy 3 % slow, turns 6 % short, and it
/// curves 0.15 rad per metre commanded straight and -0.1 rad per metre strafed.
const TRUE_BIAS: [f64; BIAS_DIM] = [0.04, -0.03, -0.06, 0.15, -0.1, 0.0, 0.0];
/// The same base whose motion is also turned 0.02 rad off the commanded direction
/// (what a camera mount yawed 1.1 degrees off its calibration looks like).
const CRAB_BIAS: [f64; BIAS_DIM] = [0.04, -0.03, -0.06, 0.15, -0.1, 0.02, 0.0];
/// A base whose two diagonal wheel pairs differ (the shear): driven along one body
/// diagonal it makes 80 % of the command, along the other 120 %, while its straight
/// lines are right and its strafes 3 % slow (what a perimeter pass on two wheels met
/// in the simulator's randomized robots).
const SHEAR_BIAS: [f64; BIAS_DIM] = [0.0, -0.03, 0.0, 0.0, 0.0, 0.0, -0.2];
/// With the state, the RMSEs must be at most this share of those without it.
const MAX_RATIO: f64 = 0.7;
/// Standard normal quantile of 0.975: two-sided 95 % bounds.
const Z975: f64 = 1.959_963_985;

fn params(bias: bool) -> EkfParams {
    let defaults = EkfParams {
        twist_bias: None,
        ..EkfParams::default()
    };
    let tb = roomba::estimation::RawEkf {
        estimate_twist_bias: true,
        ..Default::default()
    };
    let tb: Option<TwistBiasParams> = {
        use roomba::settings::Section;
        tb.validate().ok().and_then(|p| p.twist_bias)
    };
    EkfParams {
        delay_mode: DelayMode::Replay,
        noise: odometry(),
        twist_bias: if bias { tb } else { None },
        // The synthetic base drives each command at once.
        wheel_lag: 0.0,
        initial_sigma: estimation_support::START_SIGMA,
        // The synthetic camera measures true distances: the test isolates β.
        range_scale: None,
        lateral_scale: None,
        ..defaults
    }
}

/// A drive along `sc` whose base has the twist error `truth` at the start, then
/// random-walking with the filter's own `bias_walk_sigma` (so the truth follows the
/// filter's model).
fn run(seed: u64, truth: [f64; BIAS_DIM], sc: &[(f64, Twist)]) -> Run {
    use rand::SeedableRng;
    let tags = wall_tags(2.5, 2.5, 3);
    let p = params(true);
    let walk = p.twist_bias.expect("bias params").walk_sigma;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7000 + seed);
    let mut b = truth;
    simulate_script(
        seed,
        Pose2::new(0.5, 0.5, 0.0),
        // The true start drawn from the filter's start prior: in SLAM that
        // uncertainty is never observed (the map is anchored to the start), so a
        // truth exactly at the believed start would make any filter look conservative.
        p.initial_sigma,
        &tags,
        &odometry(),
        (1.0, 1.0),
        sc,
        |tw: &Twist| {
            let out = motion::biased_twist(tw, &b);
            for (bk, s) in b.iter_mut().zip(&walk) {
                *bk += s * TICK.sqrt() * gauss(&mut rng);
            }
            out
        },
    )
}

/// Pose NEES of each step.
fn nees(est: &[PoseEstimate], truth: &[Pose2]) -> Vec<f64> {
    est.iter()
        .zip(truth)
        .map(|(e, t)| {
            let d = nalgebra::Vector3::new(
                e.pose.x - t.x,
                e.pose.y - t.y,
                wrap_angle(e.pose.yaw - t.yaw),
            );
            match e.cov.try_inverse() {
                Some(inv) => (d.transpose() * inv * d)[(0, 0)],
                None => f64::INFINITY,
            }
        })
        .collect()
}

/// Over SEEDS drives of a base with the error `truth`: the mean RMSEs without and
/// with the state [position m, yaw rad, final |yaw error| rad], the mean estimated
/// bias, the time-averaged mean NEES with the state and that without it.
fn compare(truth: [f64; BIAS_DIM]) -> ([[f64; 3]; 2], [f64; BIAS_DIM], Vec<f64>, f64) {
    compare_with(truth, &script(), [params(false), params(true)])
}

/// [`compare`] along the script `sc`, with the filters `[off, on]` (`on` estimates β).
fn compare_with(
    truth: [f64; BIAS_DIM],
    sc: &[(f64, Twist)],
    filters: [EkfParams; 2],
) -> ([[f64; 3]; 2], [f64; BIAS_DIM], Vec<f64>, f64) {
    let mut sum = [[0.0; 3]; 2];
    let mut nees_sum: Vec<f64> = Vec::new();
    let mut bias_sum = [0.0; BIAS_DIM];
    let mut nees_off = 0.0;
    for seed in 0..SEEDS {
        let r = run(seed, truth, sc);
        for (i, p) in filters.iter().enumerate() {
            let on = i == 1;
            let (est, e, _) = drive(&r, p, Delivery::Fixed(DELAY_TICKS));
            let (pos, a) = rmse(&est, &r.truth);
            let last = est.len() - 1;
            let yaw_end = wrap_angle(est[last].pose.yaw - r.truth[last].yaw).abs();
            sum[i][0] += pos / SEEDS as f64;
            sum[i][1] += a / SEEDS as f64;
            sum[i][2] += yaw_end / SEEDS as f64;
            let v = nees(&est, &r.truth);
            if on {
                let tb = e.twist_bias().expect("bias estimated");
                let b = [
                    tb.scale[0],
                    tb.scale[1],
                    tb.scale[2],
                    tb.yaw_per_m[0],
                    tb.yaw_per_m[1],
                    tb.crab,
                    tb.shear,
                ];
                eprintln!("seed {seed}: estimated bias {b:.3?} sigma {:.3?}", tb.sigma);
                for k in 0..BIAS_DIM {
                    bias_sum[k] += b[k] / SEEDS as f64;
                }
                if nees_sum.is_empty() {
                    nees_sum = vec![0.0; v.len()];
                }
                for (s, x) in nees_sum.iter_mut().zip(&v) {
                    *s += x / SEEDS as f64;
                }
            } else {
                // Off is off: a filter without the state reports none.
                assert_eq!(e.twist_bias().is_none(), p.twist_bias.is_none());
                nees_off += tail_mean(&v) / SEEDS as f64;
            }
        }
    }
    (sum, bias_sum, nees_sum, nees_off)
}

#[test]
fn twist_bias_state_removes_the_replay_lag() {
    let (sum, bias_sum, nees_sum, nees_off) = compare(TRUE_BIAS);
    let [off, on] = sum;
    eprintln!(
        "0.9 s late, replay, mean of {SEEDS} seeds (position RMSE m, yaw RMSE rad, final |yaw error| rad): without twist bias {off:.4?}, with {on:.4?}"
    );
    eprintln!("mean estimated bias {bias_sum:.3?}, true {TRUE_BIAS:?}");
    assert!(on[0] <= MAX_RATIO * off[0], "position: {on:?} vs {off:?}");
    assert!(on[1] <= MAX_RATIO * off[1], "yaw: {on:?} vs {off:?}");
    assert!(on[2] <= MAX_RATIO * off[2], "final yaw: {on:?} vs {off:?}");
    // The bias is recovered: the curve and the turn scale the error is made of.
    assert!((bias_sum[3] - TRUE_BIAS[3]).abs() < 0.05, "{bias_sum:?}");
    assert!((bias_sum[2] - TRUE_BIAS[2]).abs() < 0.03, "{bias_sum:?}");
    // Consistency: the time-averaged, seed-averaged NEES inside the 95 % bounds of a
    // mean of SEEDS chi-square(3) samples (Wilson-Hilferty quantiles), after the first
    // frames have fixed the start.
    let skip = (2.0 / TICK) as usize;
    let tail = &nees_sum[skip..];
    let mean = tail.iter().sum::<f64>() / tail.len() as f64;
    let k = 3.0 * SEEDS as f64;
    let q = |z: f64| {
        let a = 2.0 / (9.0 * k);
        k * (1.0 - a + z * a.sqrt()).powi(3) / SEEDS as f64
    };
    let (lo, hi) = (q(-Z975), q(Z975));
    eprintln!("mean NEES with twist bias {mean:.2} (95 % bounds [{lo:.2}, {hi:.2}]), without {nees_off:.2}");
    assert!(mean >= lo && mean <= hi, "NEES {mean} outside [{lo}, {hi}]");
}

/// The time-averaged NEES after the first 2 s.
fn tail_mean(nees: &[f64]) -> f64 {
    let tail = &nees[(2.0 / TICK) as usize..];
    tail.iter().sum::<f64>() / tail.len() as f64
}

#[test]
fn a_base_moving_off_the_commanded_direction_is_estimated() {
    let (sum, bias_sum, nees_sum, nees_off) = compare(CRAB_BIAS);
    let [off, on] = sum;
    let nees = tail_mean(&nees_sum);
    eprintln!(
        "crab: without {off:.4?}, with {on:.4?}; estimated {bias_sum:.3?}, true {CRAB_BIAS:?}; NEES {nees:.2} (without {nees_off:.2})"
    );
    // The crab is recovered, the estimate is better for it, and it stays consistent
    // where the filter without the state is not.
    assert!((bias_sum[5] - CRAB_BIAS[5]).abs() < 0.005, "{bias_sum:?}");
    assert!(on[0] < off[0] && on[1] < off[1], "{on:?} vs {off:?}");
    assert!((1.0..6.0).contains(&nees), "NEES {nees}");
    assert!(nees_off > 6.0, "NEES without the state {nees_off}");
}

/// Rows, both body diagonals, strafes and turns in the 2.5 m room from (0.5, 0.5, 0):
/// the perimeter pass's diagonal (corner to the wall) drives two wheels of four.
fn diagonal_script() -> Vec<(f64, Twist)> {
    let q = std::f64::consts::FRAC_PI_2;
    let stop = Twist::new(0.0, 0.0, 0.0);
    vec![
        (1.0, stop),
        (5.0, Twist::new(0.2, 0.0, 0.0)),
        (6.0, Twist::new(0.1, 0.1, 0.0)),
        (q / 0.8, Twist::new(0.0, 0.0, 0.8)),
        (6.0, Twist::new(-0.1, 0.1, 0.0)),
        (q / 0.8, Twist::new(0.0, 0.0, -0.8)),
        (6.0, Twist::new(-0.1, 0.1, 0.0)),
        (3.0, Twist::new(0.2, 0.0, 0.0)),
        (3.0, Twist::new(0.0, 0.2, 0.0)),
        (6.0, Twist::new(-0.1, -0.1, 0.0)),
        (1.0, stop),
    ]
}

#[test]
fn a_base_whose_diagonals_run_apart_is_estimated() {
    // Against the same filter without the shear (its prior and walk zero: the model
    // before the shear was in it), along rows and both body diagonals.
    let on = params(true);
    let mut off = on.clone();
    if let Some(tb) = off.twist_bias.as_mut() {
        tb.prior_sigma[6] = 0.0;
        tb.walk_sigma[6] = 0.0;
    }
    let (sum, bias_sum, nees_sum, nees_off) =
        compare_with(SHEAR_BIAS, &diagonal_script(), [off, on]);
    let [off, on] = sum;
    let nees = tail_mean(&nees_sum);
    eprintln!(
        "shear: without {off:.4?}, with {on:.4?}; estimated {bias_sum:.3?}, true {SHEAR_BIAS:?}; NEES {nees:.2} (without {nees_off:.2})"
    );
    // The shear is recovered (not taken for the axis scales), the estimate is better
    // for it, and it stays consistent where the filter without it is not.
    assert!((bias_sum[6] - SHEAR_BIAS[6]).abs() < 0.03, "{bias_sum:?}");
    assert!(bias_sum[0].abs() < 0.03, "{bias_sum:?}");
    assert!(on[0] <= MAX_RATIO * off[0], "position: {on:?} vs {off:?}");
    assert!((1.0..6.0).contains(&nees), "NEES {nees}");
    assert!(nees_off > 6.0, "NEES without the shear {nees_off}");
}
