//! The wheel lag in the motion model (`[ekf] wheel_lag`): on the scripted drive of
//! `estimation_delay` (straights, strafes, turns in place, an arc) whose base answers
//! every command through a 0.1 s first-order lag, with tag measurements delivered
//! 0.9 s late under `replay`, the filter that models the lag tracks the live pose
//! clearly better than one that assumes the command is driven at once (which runs
//! ahead of the robot at every start and behind it at every stop, and only learns of
//! it 0.9 s later).

use crate::estimation_support;

use estimation_support::{
    drive, odometry, rmse, simulate_driving, wall_tags, Delivery, DELAY_TICKS, TICK,
};
use roomba::estimation::{DelayMode, EkfParams};
use roomba::geometry::Pose2;
use roomba::msg::Twist;

/// Noise realisations averaged.
const SEEDS: u64 = 6;
/// The true base's time constant, s (the default `wheel_lag`).
const TRUE_LAG: f64 = 0.1;
/// Modelling the lag must bring both RMSEs to at most this share of those without.
const MAX_RATIO: f64 = 0.7;

fn params(wheel_lag: f64) -> EkfParams {
    EkfParams {
        delay_mode: DelayMode::Replay,
        noise: odometry(),
        twist_bias: None,
        wheel_lag,
        ..EkfParams::default()
    }
}

/// A base that answers commands through a first-order lag: over each tick it drives
/// the exact mean of its response, and its twist decays toward the command.
fn lagging_base() -> impl FnMut(&Twist) -> Twist {
    let mut w = Twist::default();
    let decay = (-TICK / TRUE_LAG).exp();
    let mean = TRUE_LAG / TICK * (1.0 - decay);
    move |cmd: &Twist| {
        let blend = |k: f64| {
            Twist::new(
                cmd.vx + (w.vx - cmd.vx) * k,
                cmd.vy + (w.vy - cmd.vy) * k,
                cmd.wz + (w.wz - cmd.wz) * k,
            )
        };
        let driven = blend(mean);
        w = blend(decay);
        driven
    }
}

#[test]
fn modelling_the_wheel_lag_tracks_a_lagging_base_better() {
    let tags = wall_tags(2.5, 2.5, 3);
    let start = Pose2::new(0.5, 0.5, 0.0);
    let (mut with, mut without) = ((0.0, 0.0), (0.0, 0.0));
    for seed in 0..SEEDS {
        let run = simulate_driving(
            seed,
            start,
            [0.0; 3],
            &tags,
            &odometry(),
            1.0,
            1.0,
            lagging_base(),
        );
        let delivery = Delivery::Fixed(DELAY_TICKS);
        let (a, _, _) = drive(&run, &params(TRUE_LAG), delivery);
        let (b, _, _) = drive(&run, &params(0.0), delivery);
        let (ra, rb) = (rmse(&a, &run.truth), rmse(&b, &run.truth));
        eprintln!("seed {seed}: with the lag {ra:?}, without {rb:?} (position m, yaw rad)");
        with = (with.0 + ra.0 / SEEDS as f64, with.1 + ra.1 / SEEDS as f64);
        without = (
            without.0 + rb.0 / SEEDS as f64,
            without.1 + rb.1 / SEEDS as f64,
        );
    }
    eprintln!("mean RMSE with the lag {with:?}, without {without:?}");
    assert!(
        with.0 <= MAX_RATIO * without.0,
        "position: {with:?} vs {without:?}"
    );
    assert!(
        with.1 <= MAX_RATIO * without.1,
        "yaw: {with:?} vs {without:?}"
    );
}
