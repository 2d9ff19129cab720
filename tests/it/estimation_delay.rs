//! Delay compensation on a scripted drive (straights, strafes, rotations, an arc) with
//! synthetic tag measurements delivered 0.9 s late: `replay` against no delay,
//! `lagged_forward` (the seed) and `none`; late and out-of-order delivery under
//! `replay` against on-time delivery; determinism.

use crate::estimation_support;

use estimation_support::{drive, odometry, rmse, simulate, wall_tags, Delivery, DELAY_TICKS, TICK};
use roomba::estimation::{DelayMode, EkfParams};
use roomba::geometry::{wrap_angle, Pose2};

/// Final states of late and on-time delivery must agree to this (the bound;
/// the implementation is in fact bit-identical).
const SAME_STATE_TOL: f64 = 1e-9;
/// Seeds the RMSE comparison averages over (one run is one noise realisation).
const SEEDS: u64 = 8;

fn params(mode: DelayMode) -> EkfParams {
    EkfParams {
        delay_mode: mode,
        lag: DELAY_TICKS as f64 * TICK,
        noise: odometry(),
        // The synthetic base drives each command at once.
        wheel_lag: 0.0,
        initial_sigma: estimation_support::START_SIGMA,
        ..EkfParams::default()
    }
}

fn start() -> Pose2 {
    Pose2::new(0.5, 0.5, 0.0)
}

#[test]
fn replay_matches_no_delay_and_beats_lagged_forward() {
    let tags = wall_tags(2.5, 2.5, 3);
    let noise = odometry();
    let mut sum = [(0.0, 0.0); 4];
    for seed in 0..SEEDS {
        let run = simulate(seed, start(), [0.0; 3], &tags, &noise, 1.0, 1.0);
        let cases = [
            (DelayMode::Replay, 0),
            (DelayMode::Replay, DELAY_TICKS),
            (DelayMode::LaggedForward, DELAY_TICKS),
            (DelayMode::None, DELAY_TICKS),
        ];
        for (i, (mode, delay)) in cases.into_iter().enumerate() {
            let (est, e, _) = drive(&run, &params(mode), Delivery::Fixed(delay));
            let (p, a) = rmse(&est, &run.truth);
            eprintln!("seed {seed} {mode:?} delay {delay}: position RMSE {p:.4} m, yaw RMSE {a:.4} rad, {:?}", e.counters());
            sum[i].0 += p / SEEDS as f64;
            sum[i].1 += a / SEEDS as f64;
        }
    }
    let [none_delay, replay, lagged, none] = sum;
    eprintln!("mean position/yaw RMSE: no delay {none_delay:?}, replay {replay:?}, lagged_forward {lagged:?}, none {none:?}");
    assert!(
        replay.0 <= 1.1 * none_delay.0,
        "replay {replay:?} vs no delay {none_delay:?}"
    );
    assert!(
        replay.0 <= 0.5 * lagged.0,
        "replay {replay:?} vs lagged_forward {lagged:?}"
    );
    assert!(
        replay.1 <= 0.5 * lagged.1,
        "yaw: replay {replay:?} vs lagged_forward {lagged:?}"
    );
    assert!(replay.0 < none.0, "replay {replay:?} vs none {none:?}");
}

fn assert_same_final(a: &roomba::estimation::Estimator, b: &roomba::estimation::Estimator) {
    let (ea, eb) = (a.ekf(), b.ekf());
    assert_eq!(ea.landmark_ids(), eb.landmark_ids());
    for (i, (x, y)) in ea.mean().iter().zip(eb.mean()).enumerate() {
        let d = if i % 3 == 2 { wrap_angle(x - y) } else { x - y };
        assert!(d.abs() <= SAME_STATE_TOL, "x[{i}]: {x} vs {y}");
    }
    let d = (ea.covariance() - eb.covariance()).amax();
    assert!(d <= SAME_STATE_TOL, "P differs by {d}");
    assert_eq!(a.counters().applied, b.counters().applied);
    assert_eq!(a.counters().initialized, b.counters().initialized);
    assert_eq!(a.counters().gated, b.counters().gated);
}

#[test]
fn late_delivery_gives_the_on_time_final_state() {
    let tags = wall_tags(2.5, 2.5, 3);
    let run = simulate(11, start(), [0.0; 3], &tags, &odometry(), 1.0, 1.0);
    let p = params(DelayMode::Replay);
    let (_, on_time, _) = drive(&run, &p, Delivery::Fixed(0));
    let (_, late, _) = drive(&run, &p, Delivery::Fixed(DELAY_TICKS));
    assert!(late.counters().rollbacks > 100);
    assert_same_final(&on_time, &late);
    // Bit-identical in fact: the replay re-runs exactly the on-time sequence.
    assert_eq!(on_time.ekf().mean(), late.ekf().mean());
    assert_eq!(on_time.ekf().covariance(), late.ekf().covariance());
}

#[test]
fn out_of_order_delivery_gives_the_on_time_final_state() {
    let tags = wall_tags(2.5, 2.5, 3);
    let run = simulate(12, start(), [0.0; 3], &tags, &odometry(), 1.0, 1.0);
    let p = params(DelayMode::Replay);
    let (_, on_time, _) = drive(&run, &p, Delivery::Fixed(0));
    // Up to 1.2 s of random delay per frame: frames overtake each other.
    let (_, jittered, _) = drive(&run, &p, Delivery::Jittered(60, 5));
    assert_same_final(&on_time, &jittered);
}

#[test]
fn same_inputs_give_bit_identical_outputs() {
    let tags = wall_tags(2.5, 2.5, 3);
    let run = simulate(3, start(), [0.0; 3], &tags, &odometry(), 1.0, 1.0);
    for mode in [DelayMode::Replay, DelayMode::LaggedForward, DelayMode::None] {
        let (a, ea, _) = drive(&run, &params(mode), Delivery::Fixed(DELAY_TICKS));
        let (b, eb, _) = drive(&run, &params(mode), Delivery::Fixed(DELAY_TICKS));
        assert_eq!(a, b, "{mode:?}");
        assert_eq!(ea.ekf().covariance(), eb.ekf().covariance());
        assert_eq!(ea.counters(), eb.counters());
    }
}

#[test]
fn measurements_older_than_the_window_are_counted() {
    let tags = wall_tags(2.5, 2.5, 3);
    let run = simulate(4, start(), [0.0; 3], &tags, &odometry(), 1.0, 1.0);
    // 1.6 s of delay with the default 1.5 s window: every frame that arrives during
    // the run is too old (the harness hands the rest over at the last tick, 0 to
    // 1.6 s late, and those are used).
    let delay = 80;
    let (_, e, _) = drive(&run, &params(DelayMode::Replay), Delivery::Fixed(delay));
    let last = run.truth.len() - 1;
    let expired: u64 = run
        .frames
        .iter()
        .filter(|f| f.tick + delay <= last && last - f.tick > 75)
        .map(|f| f.tags.len() as u64)
        .sum();
    let c = e.counters();
    assert!(expired > 500, "{expired}");
    assert!(c.too_old >= expired, "{c:?} vs {expired} expired");
}
