//! The sparse EKF against the dense reference (full matrices, textbook equations) on
//! random sequences of predicts, initialisations, updates and gated measurements:
//! identical means and covariances to 1e-9.

use crate::estimation_support;

use estimation_support::{gauss, uniform, DenseCovUpdate, DenseEkf, DenseOutcome};
use nalgebra::{Matrix3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use roomba::estimation::{
    Ekf, EkfParams, LandmarkMode, LandmarkPrior, TwistBiasParams, UpdateOutcome,
};
use roomba::geometry::{wrap_angle, Pose2};
use roomba::msg::{TagMeasurement, Twist};
use roomba::world::{TagPlacement, World};

/// Agreement required between the two implementations: they compute the same
/// equations in a different order, so they differ by accumulated rounding only.
const TOL: f64 = 1e-8;

fn empty_world() -> World {
    World {
        width: 5.0,
        height: 5.0,
        obstacles: vec![],
        tags: vec![],
    }
}

fn assert_same(ekf: &Ekf, dense: &DenseEkf, step: usize) {
    assert_eq!(ekf.landmark_ids(), dense.ids.as_slice(), "step {step}");
    let n = ekf.dim();
    assert_eq!(n, dense.x.len());
    for i in 0..n {
        let d = ekf.mean()[i] - dense.x[i];
        let d = if dense.is_angle(i) { wrap_angle(d) } else { d };
        assert!(
            d.abs() < TOL,
            "step {step}: x[{i}] {} vs {}",
            ekf.mean()[i],
            dense.x[i]
        );
    }
    let p = ekf.covariance();
    for j in 0..n {
        for i in 0..n {
            let d = (p[(i, j)] - dense.p[(i, j)]).abs();
            assert!(
                d < TOL,
                "step {step}: P[{i},{j}] {} vs {}",
                p[(i, j)],
                dense.p[(i, j)]
            );
        }
    }
}

/// A measurement of slot `id` consistent with the current estimate (plus noise), or a
/// wild one that the gate must refuse, or a first sighting.
fn random_measurement(rng: &mut ChaCha8Rng, dense: &DenseEkf, id: u32) -> TagMeasurement {
    let sd = uniform(rng, 0.005, 0.05);
    let var = sd * sd;
    let mut cov = Matrix3::from_diagonal(&Vector3::new(
        var,
        var * uniform(rng, 0.5, 2.0),
        var * uniform(rng, 1.0, 10.0),
    ));
    let off = 0.3 * var;
    cov[(0, 1)] = off;
    cov[(1, 0)] = off;
    let rel = match dense.ids.iter().position(|&i| i == id) {
        Some(slot) => {
            let o = dense.rdim() + 3 * slot;
            let robot = Pose2::new(dense.x[0], dense.x[1], dense.x[2]);
            let tag = Pose2::new(dense.x[o], dense.x[o + 1], dense.x[o + 2]);
            let r = robot.between(&tag);
            let wild = rng.gen_bool(0.1);
            let k = if wild { 30.0 } else { 1.0 };
            Pose2::new(
                r.x + k * sd * gauss(rng),
                r.y + k * sd * gauss(rng),
                r.yaw + k * sd * gauss(rng),
            )
        }
        None => Pose2::new(
            uniform(rng, 0.3, 2.5),
            uniform(rng, -1.5, 1.5),
            uniform(rng, -3.1, 3.1),
        ),
    };
    // A lens sensitivity of the size a tag near the image's edge has.
    let lens = Vector3::new(
        uniform(rng, -0.5, 0.5),
        uniform(rng, -0.2, 0.2),
        uniform(rng, -3.0, 3.0),
    );
    TagMeasurement {
        lens,
        ..TagMeasurement::new(id, rel, cov)
    }
}

fn run_sequence(seed: u64, max_tags: u32, steps: usize, params: &EkfParams) {
    run_sequence_with(seed, max_tags, steps, params, DenseCovUpdate::Joseph);
}

fn run_sequence_with(
    seed: u64,
    max_tags: u32,
    steps: usize,
    params: &EkfParams,
    cov_update: DenseCovUpdate,
) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let start = Pose2::new(
        uniform(&mut rng, -1.0, 1.0),
        uniform(&mut rng, -1.0, 1.0),
        2.9,
    );
    let mut ekf = Ekf::new(params, &empty_world(), start).unwrap();
    let p0 = Matrix3::from_diagonal(&Vector3::from(params.initial_sigma.map(|s| s * s)));
    let mut dense = DenseEkf::new(start, p0, params.noise, params.gate_chi2);
    dense.cov_update = cov_update;
    if let Some(tb) = &params.twist_bias {
        dense.add_twist_bias(tb.prior_sigma, tb.walk_sigma);
    }
    if let Some(sigma) = params.range_scale {
        dense.add_range_scale(sigma);
    }
    if let Some(sigma) = params.lateral_scale {
        dense.add_lateral_scale(sigma);
    }
    if let Some(sigma) = params.lens_k1 {
        dense.add_lens_k1(sigma);
    }
    let (mut applied, mut gated) = (0, 0);
    for step in 0..steps {
        if rng.gen_bool(0.5) {
            let tw = Twist::new(
                uniform(&mut rng, -0.4, 0.4),
                uniform(&mut rng, -0.4, 0.4),
                uniform(&mut rng, -2.0, 2.0),
            );
            let dt = uniform(&mut rng, 0.0, 0.3);
            ekf.predict(dt, &tw).unwrap();
            dense.predict(dt, &tw);
        } else {
            let id = rng.gen_range(0..max_tags);
            let m = random_measurement(&mut rng, &dense, id);
            let a = ekf.update(&m);
            let b = dense.update(&m);
            match (a, b) {
                (UpdateOutcome::Applied { nis }, DenseOutcome::Applied(d2)) => {
                    assert!((nis - d2).abs() < 1e-6 * d2.max(1.0), "step {step}");
                    applied += 1;
                }
                (UpdateOutcome::Gated { d2 }, DenseOutcome::Gated(e2)) => {
                    assert!((d2 - e2).abs() < 1e-6 * e2, "step {step}");
                    gated += 1;
                }
                (UpdateOutcome::Initialized, DenseOutcome::Initialized) => {}
                (a, b) => panic!("step {step}: sparse {a:?}, dense {b:?}"),
            }
        }
        assert_same(&ekf, &dense, step);
    }
    assert!(applied > steps / 10, "too few updates exercised: {applied}");
    assert!(gated > 0, "the gate was never exercised");
}

#[test]
fn the_careful_dense_baseline_equals_the_sparse_filter_too() {
    // The O(n² m) baseline of the bench (`P -= K S Kᵀ`) is the same filter.
    for seed in 0..3 {
        run_sequence_with(
            seed,
            12,
            400,
            &EkfParams::default(),
            DenseCovUpdate::Careful,
        );
    }
}

#[test]
fn sparse_equals_dense_on_random_sequences() {
    for seed in 0..6 {
        run_sequence(seed, 12, 400, &EkfParams::default());
    }
}

#[test]
fn sparse_equals_dense_without_the_range_scale() {
    let params = EkfParams {
        range_scale: None,
        ..EkfParams::default()
    };
    for seed in 0..3 {
        run_sequence(300 + seed, 12, 400, &params);
    }
}

#[test]
fn sparse_equals_dense_with_the_lateral_scale_alone() {
    let params = EkfParams {
        range_scale: None,
        lateral_scale: Some(0.02),
        ..EkfParams::default()
    };
    for seed in 0..3 {
        run_sequence(300 + seed, 12, 400, &params);
    }
}

#[test]
fn sparse_equals_dense_with_the_lens_alone() {
    let params = EkfParams {
        range_scale: None,
        lateral_scale: None,
        lens_k1: Some(0.05),
        ..EkfParams::default()
    };
    for seed in 0..3 {
        run_sequence(400 + seed, 12, 400, &params);
    }
}

#[test]
fn sparse_equals_dense_with_many_landmarks() {
    run_sequence(99, 40, 500, &EkfParams::default());
}

/// The augmented state: β (twist error) in the robot block, so predict has the
/// ∂pose/∂β cross term and β's random walk, and the update's blocks sit after it.
fn bias_params() -> EkfParams {
    EkfParams {
        twist_bias: Some(TwistBiasParams {
            prior_sigma: [0.05, 0.04, 0.06, 0.1, 0.08, 0.03, 0.05],
            walk_sigma: [0.01, 0.01, 0.02, 0.02, 0.03, 0.01, 0.01],
        }),
        ..EkfParams::default()
    }
}

#[test]
fn sparse_equals_dense_with_twist_bias() {
    for seed in 0..4 {
        run_sequence(100 + seed, 12, 400, &bias_params());
    }
    run_sequence(199, 30, 400, &bias_params());
}

#[test]
fn localization_with_twist_bias_equals_dense() {
    let mut rng = ChaCha8Rng::seed_from_u64(17);
    let params = EkfParams {
        landmarks: LandmarkMode::Localization,
        ..bias_params()
    };
    let tags = world_tags();
    let world = World {
        tags: tags.clone(),
        ..empty_world()
    };
    let start = Pose2::new(1.0, 0.5, 0.3);
    let mut ekf = Ekf::new(&params, &world, start).unwrap();
    assert_eq!(ekf.robot_dim(), 13, "pose, β, κ, λ, μ");
    let p0 = Matrix3::from_diagonal(&Vector3::from(params.initial_sigma.map(|s| s * s)));
    let mut dense = DenseEkf::new(start, p0, params.noise, params.gate_chi2);
    let tb = params.twist_bias.unwrap();
    dense.add_twist_bias(tb.prior_sigma, tb.walk_sigma);
    if let Some(sigma) = params.range_scale {
        dense.add_range_scale(sigma);
    }
    if let Some(sigma) = params.lateral_scale {
        dense.add_lateral_scale(sigma);
    }
    if let Some(sigma) = params.lens_k1 {
        dense.add_lens_k1(sigma);
    }
    for t in &tags {
        dense.add_prior(t.id, t.pose, survey_prior(&t.pose, params.landmark_sigma));
    }
    assert_same(&ekf, &dense, 0);
    for step in 0..300 {
        if step % 2 == 0 {
            let tw = Twist::new(
                uniform(&mut rng, -0.3, 0.3),
                uniform(&mut rng, -0.2, 0.2),
                uniform(&mut rng, -1.0, 1.0),
            );
            ekf.predict(0.05, &tw).unwrap();
            dense.predict(0.05, &tw);
        } else {
            let id = 10 + rng.gen_range(0..6);
            let m = random_measurement(&mut rng, &dense, id);
            let a = ekf.update(&m);
            let b = dense.update(&m);
            assert_eq!(
                a.changed_state(),
                matches!(b, DenseOutcome::Applied(_)),
                "step {step}"
            );
        }
        assert_same(&ekf, &dense, step);
    }
    assert!(ekf.twist_bias().is_some());
}

fn world_tags() -> Vec<TagPlacement> {
    (0..6)
        .map(|i| TagPlacement {
            id: 10 + i,
            pose: Pose2::new(i as f64 * 0.4, 2.0 - i as f64 * 0.3, 0.5 * i as f64),
            size: 0.16,
            height: 0.1,
        })
        .collect()
}

/// A measurement of a fixed tag: noisy relative pose from the current estimate.
fn fixed_measurement(
    rng: &mut ChaCha8Rng,
    dense: &DenseEkf,
    tag: &Pose2,
    id: u32,
) -> TagMeasurement {
    let robot = Pose2::new(dense.x[0], dense.x[1], dense.x[2]);
    let r = robot.between(tag);
    let sd = uniform(rng, 0.005, 0.05);
    TagMeasurement {
        id,
        rel: Pose2::new(
            r.x + sd * gauss(rng),
            r.y + sd * gauss(rng),
            r.yaw + sd * gauss(rng),
        ),
        cov: Matrix3::from_diagonal(&Vector3::new(sd * sd, sd * sd, 2.0 * sd * sd)),
        lens: nalgebra::Vector3::zeros(),
    }
}

#[test]
fn localization_fixed_equals_dense() {
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let params = EkfParams {
        landmarks: LandmarkMode::Localization,
        landmark_prior: LandmarkPrior::Fixed,
        ..EkfParams::default()
    };
    let tags = world_tags();
    let world = World {
        tags: tags.clone(),
        ..empty_world()
    };
    let start = Pose2::new(1.0, 0.5, 0.3);
    let mut ekf = Ekf::new(&params, &world, start).unwrap();
    let p0 = Matrix3::from_diagonal(&Vector3::from(params.initial_sigma.map(|s| s * s)));
    let mut dense = DenseEkf::new(start, p0, params.noise, params.gate_chi2);
    if let Some(tb) = &params.twist_bias {
        dense.add_twist_bias(tb.prior_sigma, tb.walk_sigma);
    }
    if let Some(sigma) = params.range_scale {
        dense.add_range_scale(sigma);
    }
    if let Some(sigma) = params.lateral_scale {
        dense.add_lateral_scale(sigma);
    }
    if let Some(sigma) = params.lens_k1 {
        dense.add_lens_k1(sigma);
    }
    dense.fixed = tags.iter().map(|t| (t.id, t.pose)).collect();
    let mut applied = 0;
    for step in 0..300 {
        if step % 2 == 0 {
            let tw = Twist::new(
                0.2,
                uniform(&mut rng, -0.1, 0.1),
                uniform(&mut rng, -1.0, 1.0),
            );
            ekf.predict(0.05, &tw).unwrap();
            dense.predict(0.05, &tw);
        } else {
            let k = rng.gen_range(0..tags.len());
            let m = fixed_measurement(&mut rng, &dense, &tags[k].pose, tags[k].id);
            let a = ekf.update(&m);
            let b = dense.update(&m);
            assert_eq!(
                a.changed_state(),
                matches!(b, DenseOutcome::Applied(_)),
                "step {step}"
            );
            applied += usize::from(a.changed_state());
        }
        assert_eq!(ekf.dim(), ekf.robot_dim());
        assert_same(&ekf, &dense, step);
    }
    assert!(applied > 100, "{applied}");
}

#[test]
fn localization_prior_equals_dense() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let params = EkfParams {
        landmarks: LandmarkMode::Localization,
        ..EkfParams::default()
    };
    let tags = world_tags();
    let world = World {
        tags: tags.clone(),
        ..empty_world()
    };
    let start = Pose2::new(1.0, 0.5, 0.3);
    let mut ekf = Ekf::new(&params, &world, start).unwrap();
    let p0 = Matrix3::from_diagonal(&Vector3::from(params.initial_sigma.map(|s| s * s)));
    let mut dense = DenseEkf::new(start, p0, params.noise, params.gate_chi2);
    if let Some(tb) = &params.twist_bias {
        dense.add_twist_bias(tb.prior_sigma, tb.walk_sigma);
    }
    if let Some(sigma) = params.range_scale {
        dense.add_range_scale(sigma);
    }
    if let Some(sigma) = params.lateral_scale {
        dense.add_lateral_scale(sigma);
    }
    if let Some(sigma) = params.lens_k1 {
        dense.add_lens_k1(sigma);
    }
    for t in &tags {
        dense.add_prior(t.id, t.pose, survey_prior(&t.pose, params.landmark_sigma));
    }
    assert_same(&ekf, &dense, 0);
    for step in 0..300 {
        if step % 2 == 0 {
            let tw = Twist::new(
                0.2,
                uniform(&mut rng, -0.1, 0.1),
                uniform(&mut rng, -1.0, 1.0),
            );
            ekf.predict(0.05, &tw).unwrap();
            dense.predict(0.05, &tw);
        } else {
            let id = 10 + rng.gen_range(0..6);
            let m = random_measurement(&mut rng, &dense, id);
            let a = ekf.update(&m);
            let b = dense.update(&m);
            assert_eq!(
                a.changed_state(),
                matches!(b, DenseOutcome::Applied(_)),
                "step {step}"
            );
        }
        assert_same(&ekf, &dense, step);
    }
}

/// A tag's survey prior in `map`, built here from its rotation: `sigma` = [across the
/// tag's face (its x axis), along it, yaw].
fn survey_prior(pose: &Pose2, sigma: [f64; 3]) -> Matrix3<f64> {
    let r = nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), pose.yaw);
    let local = Matrix3::from_diagonal(&Vector3::from(sigma.map(|s| s * s)));
    r.matrix() * local * r.matrix().transpose()
}
