//! proptest: P stays exactly symmetric and positive definite, and every refused input
//! leaves the state untouched, over random sequences of predicts and measurements that
//! include NaN, infinity, negative, asymmetric, huge, tiny and zero covariances.

use nalgebra::{DMatrix, Matrix3, Vector3};
use proptest::prelude::*;
use roomba::estimation::{Ekf, EkfParams, UpdateOutcome};
use roomba::geometry::Pose2;
use roomba::msg::{TagMeasurement, Twist};
use roomba::world::World;

/// Kinds of measurement covariance the sequence draws from.
#[derive(Debug, Clone, Copy)]
enum CovKind {
    Normal,
    Huge(f64),
    Tiny(f64),
    Zero,
    Nan,
    Inf,
    Negative,
    Asymmetric,
    Correlated,
}

#[derive(Debug, Clone)]
enum Op {
    Predict {
        dt: f64,
        tw: Twist,
    },
    BadPredict {
        dt: f64,
        tw: Twist,
    },
    Measure {
        id: u32,
        noise: [f64; 3],
        near: bool,
        nan_pose: bool,
        cov: CovKind,
        sd: f64,
    },
}

fn cov_kind() -> impl Strategy<Value = CovKind> {
    prop_oneof![
        6 => Just(CovKind::Normal),
        1 => (1e2..1e300f64).prop_map(CovKind::Huge),
        2 => (1e-300..1e-8f64).prop_map(CovKind::Tiny),
        1 => Just(CovKind::Zero),
        1 => Just(CovKind::Nan),
        1 => Just(CovKind::Inf),
        1 => Just(CovKind::Negative),
        1 => Just(CovKind::Asymmetric),
        2 => Just(CovKind::Correlated),
    ]
}

fn op() -> impl Strategy<Value = Op> {
    let tw = (-1.0..1.0f64, -1.0..1.0f64, -3.0..3.0f64).prop_map(|(a, b, c)| Twist::new(a, b, c));
    prop_oneof![
        4 => (0.0..0.5f64, tw.clone()).prop_map(|(dt, tw)| Op::Predict { dt, tw }),
        1 => prop_oneof![
            Just((f64::NAN, Twist::default())),
            Just((-0.1, Twist::default())),
            Just((0.1, Twist::new(f64::NAN, 0.0, 0.0))),
            Just((0.1, Twist::new(0.0, f64::INFINITY, 0.0))),
            Just((f64::INFINITY, Twist::default())),
        ]
        .prop_map(|(dt, tw)| Op::BadPredict { dt, tw }),
        6 => (
            0u32..8,
            prop::array::uniform3(-3.0..3.0f64),
            prop::bool::weighted(0.8),
            prop::bool::weighted(0.05),
            cov_kind(),
            0.001..0.2f64,
        )
            .prop_map(|(id, noise, near, nan_pose, cov, sd)| Op::Measure {
                id,
                noise,
                near,
                nan_pose,
                cov,
                sd
            }),
    ]
}

fn covariance(kind: CovKind, sd: f64) -> Matrix3<f64> {
    let v = sd * sd;
    let d = Matrix3::from_diagonal(&Vector3::new(v, v, 4.0 * v));
    match kind {
        CovKind::Normal => d,
        CovKind::Huge(h) => Matrix3::from_diagonal_element(h),
        CovKind::Tiny(t) => Matrix3::from_diagonal_element(t),
        CovKind::Zero => Matrix3::zeros(),
        CovKind::Nan => d + Matrix3::from_element(f64::NAN),
        CovKind::Inf => Matrix3::from_diagonal_element(f64::INFINITY),
        CovKind::Negative => -d,
        CovKind::Asymmetric => {
            let mut m = d;
            m[(0, 1)] = 0.5 * v;
            m
        }
        CovKind::Correlated => {
            // Nearly singular: x and y almost perfectly correlated.
            let mut m = d;
            m[(0, 1)] = 0.999_999 * v;
            m[(1, 0)] = 0.999_999 * v;
            m
        }
    }
}

fn assert_spd(p: &DMatrix<f64>) -> Result<(), TestCaseError> {
    prop_assert!(p.iter().all(|v| v.is_finite()), "non-finite P");
    // The filter keeps the lower triangle; what it hands out must be symmetric.
    prop_assert!(p == &p.transpose(), "P not exactly symmetric");
    prop_assert!(
        p.clone().cholesky().is_some(),
        "P not positive definite: {}",
        p
    );
    Ok(())
}

fn world() -> World {
    World {
        width: 3.0,
        height: 3.0,
        obstacles: vec![],
        tags: vec![],
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    #[test]
    fn covariance_stays_spd(ops in prop::collection::vec(op(), 1..150)) {
        let mut ekf = Ekf::new(&EkfParams::default(), &world(), Pose2::new(1.0, 1.0, 0.5)).unwrap();
        for op in ops {
            let before = (ekf.mean().to_vec(), ekf.covariance().clone());
            match op {
                Op::Predict { dt, tw } => ekf.predict(dt, &tw).unwrap(),
                Op::BadPredict { dt, tw } => {
                    prop_assert!(ekf.predict(dt, &tw).is_err());
                    prop_assert_eq!(&(ekf.mean().to_vec(), ekf.covariance().clone()), &before);
                }
                Op::Measure { id, noise, near, nan_pose, cov, sd } => {
                    let rel = match ekf.landmark(id) {
                        Some(l) if near => {
                            let r = ekf.pose().pose.between(&l.pose);
                            Pose2::new(r.x + sd * noise[0], r.y + sd * noise[1], r.yaw + sd * noise[2])
                        }
                        _ => Pose2::new(noise[0], noise[1], noise[2]),
                    };
                    let rel = if nan_pose { Pose2 { x: f64::NAN, ..rel } } else { rel };
                    let m = TagMeasurement::new(id, rel, covariance(cov, sd));
                    let o = ekf.update(&m);
                    if !o.changed_state() {
                        prop_assert_eq!(&(ekf.mean().to_vec(), ekf.covariance().clone()), &before);
                    }
                    if matches!(cov, CovKind::Nan | CovKind::Inf | CovKind::Negative | CovKind::Asymmetric) || nan_pose {
                        prop_assert!(matches!(o, UpdateOutcome::Rejected { .. }), "{:?} accepted", cov);
                    }
                }
            }
            assert_spd(&ekf.covariance())?;
            prop_assert!(ekf.mean().iter().all(|v| v.is_finite()));
        }
    }
}
