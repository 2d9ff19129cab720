//! `[ekf]` config section: the serde form and its validated parameters (noise model,
//! gate, landmark mode and survey prior, start prior, delay compensation mode and
//! history window).

use super::motion::BIAS_DIM;
use crate::settings::{check, FieldError, Section};
use serde::Deserialize;

/// How a measurement that arrives late (capture-to-arrival delay) is used.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DelayMode {
    /// Exact: roll back to the capture time, update there, replay controls and later
    /// measurements up to now (robot_localization's `smooth_lagged_data`).
    Replay,
    /// The seed's compromise: the filter runs `lag` seconds behind, takes each
    /// measurement on arrival as if captured `lag` ago, and its output is
    /// forward-predicted to now with the last commanded velocity.
    LaggedForward,
    /// No compensation: a measurement is applied on arrival as if it were current.
    None,
}

/// Where the landmarks come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LandmarkMode {
    /// SLAM: a tag of `[[world.tags]]` enters with its surveyed pose as the prior
    /// (`landmark_prior`), any other tag is initialised at first sight from the
    /// measurement.
    Slam,
    /// Localization: the tags of `[[world.tags]]` are the map; unknown tags are rejected.
    Localization,
}

/// How the world's (surveyed) tags enter the filter, in both modes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LandmarkPrior {
    /// In the state with a diagonal prior covariance (`landmark_sigma`, the survey's
    /// uncertainty); refined online. Localization puts them all in at the start, SLAM
    /// adds each at its first sight (the same thing: an unseen tag is uncorrelated
    /// with everything), so the state only grows with the tags seen.
    Covariance,
    /// Held fixed outside the state (treated as exact); the state is the robot only.
    Fixed,
}

/// `[ekf]` as written (every key optional; defaults documented in docs/ekf.md).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RawEkf {
    /// "replay" | "lagged_forward" | "none".
    pub delay_mode: DelayMode,
    /// Fixed lag of `lagged_forward`, s (the seed's 0.9 s).
    pub lag: f64,
    /// Length of the state history kept for rollback, s.
    pub history: f64,
    /// How far past the newest filter time a measurement stamp may lie, s.
    pub max_future: f64,
    /// Time constant of the base's first-order response to a command, s (0 = the
    /// commanded twist at once).
    pub wheel_lag: f64,
    /// Mahalanobis gate: chi-square threshold on 3 degrees of freedom.
    pub gate_chi2: f64,
    /// Relocalize after this many frames in a row whose every known tag was gated,
    /// all placing the robot at one pose (0: never).
    pub relocalize_after: u32,
    /// "slam" | "localization".
    pub landmarks: LandmarkMode,
    /// "covariance" | "fixed": how the world's tags enter (both modes).
    pub landmark_prior: LandmarkPrior,
    /// Survey 1-sigma of a world tag [across its face, along it, yaw], m, m, rad.
    pub landmark_sigma: Vec<f64>,
    /// 1-sigma of the start pose [x, y, yaw], m, m, rad: how well the robot is put
    /// down at the plan's start.
    pub initial_sigma: Vec<f64>,
    /// Position variance per metre driven, m²/m, along each body axis.
    pub q_lin_per_m: f64,
    /// Position variance per radian turned, m²/rad.
    pub q_lin_per_rad: f64,
    /// Extra position variance per metre driven sideways (the body y part of the
    /// motion), m²/m: strafing and the diagonal lean on the rollers and on two wheels.
    pub q_side_per_m: f64,
    /// Yaw variance per metre driven, rad²/m.
    pub q_yaw_per_m: f64,
    /// Yaw variance per radian turned, rad²/rad.
    pub q_yaw_per_rad: f64,
    /// Variance growth at standstill [x, y, yaw], m²/s, m²/s, rad²/s.
    pub q_floor: Vec<f64>,
    /// Estimate the body-twist error of the base (docs/ekf.md, "Twist bias").
    pub estimate_twist_bias: bool,
    /// Prior 1-sigma of the twist error [scale vx, scale vy, scale wz, yaw per m
    /// forward, yaw per m leftward, crab, shear] (1, 1, 1, rad/m, rad/m, rad, 1).
    pub bias_prior_sigma: Vec<f64>,
    /// Random-walk 1-sigma of the same seven per √s.
    pub bias_walk_sigma: Vec<f64>,
    /// Prior 1-sigma of the camera's range scale κ (docs/ekf.md, "Range scale"):
    /// every measured tag position is (1 + κ) times the true one. 0 turns it off.
    pub range_scale_sigma: f64,
    /// Prior 1-sigma of the camera's lateral scale λ (docs/ekf.md, "Range scale"):
    /// every measured tag position across the optical axis is (1 + λ) times the true
    /// one, as when fx and fy are off their calibration by different fractions. 0
    /// turns it off.
    pub lateral_scale_sigma: f64,
    /// Prior 1-sigma of the lens' k1 error μ (docs/ekf.md, "Range scale"): the true
    /// radial distortion k1 less the calibrated one, which moves tags seen towards
    /// the image's edge along its radius, frame after frame. 0 turns it off.
    pub lens_k1_sigma: f64,
}

/// Default extra position variance per metre driven sideways, m²/m.
const DEFAULT_Q_SIDE_PER_M: f64 = 0.0;

/// Default wheel lag, s: the MegaPi's geared DC motors reach 63 % of a new speed in
/// about 0.1 s, the time constant the motor calibration tunes for (`CalibPlan::tau`).
const DEFAULT_WHEEL_LAG: f64 = 0.1;

/// Longest wheel lag accepted, s: a base that takes seconds to answer a command is a
/// misconfiguration (or a units slip, ms for s).
const MAX_WHEEL_LAG: f64 = 2.0;

/// Default survey 1-sigma of a world tag [across its face, along it, yaw]: a tag
/// taped flat on a wall is on the wall (5 mm: its card, and the wall's own place in
/// the room as taped), and placed along it with a tape, 2 cm and 2 degrees.
const DEFAULT_LANDMARK_SIGMA: [f64; 3] = [0.005, 0.02, 0.035];
/// Default start pose 1-sigma: the robot is put down by hand near the plan's start,
/// 10 cm and 10 degrees (a weak prior: the first tag fix places it in the room).
const DEFAULT_INITIAL_SIGMA: [f64; 3] = [0.10, 0.10, 0.175];
/// What `landmark_sigma`'s three numbers are.
const LANDMARK_SIGMAS: &str = "[across the tag's face, along it, yaw]";
/// What a pose sigma's three numbers are.
const POSE_SIGMAS: &str = "[x, y, yaw]";
/// Largest position sigma of a prior, m: beyond a room's size it says nothing.
const MAX_PRIOR_SIGMA_XY: f64 = 10.0;
/// Largest yaw sigma of a prior, rad (π: the heading is unknown).
const MAX_PRIOR_SIGMA_YAW: f64 = std::f64::consts::PI;
/// Default standstill variance rate: about 0.3 mm and 0.02 degrees per sqrt(s).
const DEFAULT_Q_FLOOR: [f64; 3] = [1e-7, 1e-7, 1e-7];
/// Default prior 1-sigma of the twist error: a calibrated base is within about 5 %
/// on each axis and curves by under 0.1 rad per metre driven; its diagonal wheel
/// pairs agree within about 3 %.
const DEFAULT_BIAS_PRIOR_SIGMA: [f64; BIAS_DIM] = [0.05, 0.05, 0.05, 0.1, 0.1, 0.03, 0.03];
/// Default random walk of the twist error per √s: slow (battery sag, carpet), about
/// 1 % and 0.02 rad/m per minute (0.0013 · √60 ≈ 0.01).
const DEFAULT_BIAS_WALK_SIGMA: [f64; BIAS_DIM] =
    [0.0013, 0.0013, 0.0013, 0.0026, 0.0026, 0.0004, 0.0013];

/// Default prior 1-sigma of the range scale: a chessboard calibration leaves the focal
/// length within a percent or two. A wider prior inflates the position sigma until
/// κ has converged, and the wall guard then keeps the first passes off the walls
/// (docs/benchmarks.md, "The crab, the range scale and the perimeter last").
const DEFAULT_RANGE_SCALE_SIGMA: f64 = 0.01;
/// Default prior 1-sigma of the lateral scale: a chessboard calibration leaves fx and
/// fy each within a percent or so, and λ is about their difference.
const DEFAULT_LATERAL_SCALE_SIGMA: f64 = 0.01;
/// Default prior 1-sigma of the lens' k1 error: what a chessboard calibration of a
/// webcam's wide lens leaves of k1 (a few hundredths).
const DEFAULT_LENS_K1_SIGMA: f64 = 0.02;
/// Largest k1-error sigma accepted: a lens 0.2 off in k1 is not calibrated.
const MAX_LENS_K1_SIGMA: f64 = 0.2;
/// Largest range-scale sigma accepted: a camera 20 % off in range is not calibrated.
const MAX_RANGE_SCALE_SIGMA: f64 = 0.2;

/// Largest `relocalize_after`: a minute of frames at 30 fps.
const MAX_RELOCALIZE_AFTER: u32 = 1800;

impl Default for RawEkf {
    fn default() -> Self {
        Self {
            delay_mode: DelayMode::Replay,
            lag: 0.9,
            history: 1.5,
            max_future: 0.25,
            wheel_lag: DEFAULT_WHEEL_LAG,
            // chi-square, 3 dof, 99.9 %: one good measurement in a thousand is gated.
            gate_chi2: 16.27,
            // Half a second at 10 fps: longer than a burst of false detections.
            relocalize_after: 5,
            range_scale_sigma: DEFAULT_RANGE_SCALE_SIGMA,
            lateral_scale_sigma: DEFAULT_LATERAL_SCALE_SIGMA,
            lens_k1_sigma: DEFAULT_LENS_K1_SIGMA,
            landmarks: LandmarkMode::Slam,
            landmark_prior: LandmarkPrior::Covariance,
            landmark_sigma: DEFAULT_LANDMARK_SIGMA.to_vec(),
            initial_sigma: DEFAULT_INITIAL_SIGMA.to_vec(),
            // Tuned on the closed loop (docs/ekf.md, "Consistency"): with the twist
            // error estimated, what is left of odometry on the shipped robot is about
            // 1 cm per √m and 2 degrees per √rad. Robots the calibration knows less
            // well (a rug, a drifting diagonal pair) are over 2 cm per √m blind, so
            // the position part is 2.2 cm per √m: the demo's NEES stays in [1, 6].
            q_lin_per_m: 0.0005,
            q_lin_per_rad: 0.00002,
            q_side_per_m: DEFAULT_Q_SIDE_PER_M,
            q_yaw_per_m: 0.0004,
            q_yaw_per_rad: 0.0015,
            q_floor: DEFAULT_Q_FLOOR.to_vec(),
            estimate_twist_bias: true,
            bias_prior_sigma: DEFAULT_BIAS_PRIOR_SIGMA.to_vec(),
            bias_walk_sigma: DEFAULT_BIAS_WALK_SIGMA.to_vec(),
        }
    }
}

/// The process noise model: variance grows with the commanded motion (distance driven
/// and angle turned over the step) plus a small floor per second.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProcessNoise {
    /// Position variance per metre driven, m²/m (each body axis).
    pub lin_per_m: f64,
    /// Position variance per radian turned, m²/rad.
    pub lin_per_rad: f64,
    /// Extra position variance per metre driven sideways, m²/m.
    pub side_per_m: f64,
    /// Yaw variance per metre driven, rad²/m.
    pub yaw_per_m: f64,
    /// Yaw variance per radian turned, rad²/rad.
    pub yaw_per_rad: f64,
    /// Variance rate at standstill [x, y, yaw], per second.
    pub floor: [f64; 3],
}

/// The twist-error state (docs/ekf.md, "Twist bias"): seven numbers β with
/// vx' = (1 + β₀) vx + (β₆ − β₅) vy, vy' = (1 + β₁) vy + (β₆ + β₅) vx,
/// wz' = (1 + β₂) wz + β₃ vx + β₄ vy.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TwistBiasParams {
    /// Prior 1-sigma of β.
    pub prior_sigma: [f64; BIAS_DIM],
    /// Random-walk 1-sigma of β per √s.
    pub walk_sigma: [f64; BIAS_DIM],
}

/// Validated `[ekf]` parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct EkfParams {
    /// Delay compensation mode.
    pub delay_mode: DelayMode,
    /// Lag of `lagged_forward`, s.
    pub lag: f64,
    /// History window, s.
    pub history: f64,
    /// Tolerance for stamps past the newest filter time, s.
    pub max_future: f64,
    /// Time constant of the base's response to a command, s (0 = none): the motion
    /// model drives each command through this first-order lag.
    pub wheel_lag: f64,
    /// Chi-square gate (3 dof).
    pub gate_chi2: f64,
    /// Frames gated in a row, agreeing on one pose, before the robot is relocalized
    /// from them (0: never).
    pub relocalize_after: u32,
    /// SLAM or localization.
    pub landmarks: LandmarkMode,
    /// How the world's tags enter the filter.
    pub landmark_prior: LandmarkPrior,
    /// Survey 1-sigma of world tags [x, y, yaw].
    pub landmark_sigma: [f64; 3],
    /// Start pose 1-sigma [x, y, yaw].
    pub initial_sigma: [f64; 3],
    /// Process noise coefficients.
    pub noise: ProcessNoise,
    /// The twist-error state, when `estimate_twist_bias` is on.
    pub twist_bias: Option<TwistBiasParams>,
    /// Prior 1-sigma of the range scale κ, when estimated (`range_scale_sigma` > 0).
    pub range_scale: Option<f64>,
    /// Prior 1-sigma of the lateral scale λ, when estimated (`lateral_scale_sigma` > 0).
    pub lateral_scale: Option<f64>,
    /// Prior 1-sigma of the lens' k1 error μ, when estimated (`lens_k1_sigma` > 0).
    pub lens_k1: Option<f64>,
}

impl Default for EkfParams {
    fn default() -> Self {
        let raw = RawEkf::default();
        // The defaults are valid by construction (checked by a unit test).
        EkfParams {
            delay_mode: raw.delay_mode,
            lag: raw.lag,
            history: raw.history,
            max_future: raw.max_future,
            wheel_lag: raw.wheel_lag,
            gate_chi2: raw.gate_chi2,
            relocalize_after: raw.relocalize_after,
            landmarks: raw.landmarks,
            landmark_prior: raw.landmark_prior,
            landmark_sigma: DEFAULT_LANDMARK_SIGMA,
            initial_sigma: DEFAULT_INITIAL_SIGMA,
            noise: ProcessNoise {
                lin_per_m: raw.q_lin_per_m,
                lin_per_rad: raw.q_lin_per_rad,
                side_per_m: raw.q_side_per_m,
                yaw_per_m: raw.q_yaw_per_m,
                yaw_per_rad: raw.q_yaw_per_rad,
                floor: DEFAULT_Q_FLOOR,
            },
            twist_bias: raw.estimate_twist_bias.then_some(TwistBiasParams {
                prior_sigma: DEFAULT_BIAS_PRIOR_SIGMA,
                walk_sigma: DEFAULT_BIAS_WALK_SIGMA,
            }),
            range_scale: (raw.range_scale_sigma > 0.0).then_some(raw.range_scale_sigma),
            lateral_scale: (raw.lateral_scale_sigma > 0.0).then_some(raw.lateral_scale_sigma),
            lens_k1: (raw.lens_k1_sigma > 0.0).then_some(raw.lens_k1_sigma),
        }
    }
}

/// Longest history the filter keeps, s: beyond a minute the snapshots cost memory
/// for measurements no camera pipeline delivers that late.
const MAX_HISTORY: f64 = 60.0;

/// N non-negative finite numbers.
fn sigmas<const N: usize>(key: &str, v: &[f64], what: &str) -> Result<[f64; N], FieldError> {
    let a = check::array::<N>(key, v, what)?;
    if a.iter().any(|s| *s < 0.0) {
        return Err(FieldError::new(key, format!("must be {what}, got {v:?}")));
    }
    Ok(a)
}

/// A pose prior's 1-sigma [x, y, yaw]: each in [0, 10] m or [0, π] rad, and all
/// positive when `positive` (a zero variance in the state makes P singular).
fn pose_sigmas(key: &str, v: &[f64], positive: bool, names: &str) -> Result<[f64; 3], FieldError> {
    let what = if positive {
        format!("three positive numbers {names}")
    } else {
        format!("three non-negative numbers {names}")
    };
    let a = sigmas::<3>(key, v, &format!("{what} (m, m, rad)"))?;
    let limits = [MAX_PRIOR_SIGMA_XY, MAX_PRIOR_SIGMA_XY, MAX_PRIOR_SIGMA_YAW];
    if a.iter().zip(limits).any(|(s, hi)| *s > hi) {
        return Err(FieldError::new(
            key,
            format!(
                "must be {what}, at most {MAX_PRIOR_SIGMA_XY} m and {MAX_PRIOR_SIGMA_YAW:.4} rad, got {v:?}"
            ),
        ));
    }
    if positive && a.contains(&0.0) {
        return Err(FieldError::new(key, format!("must be {what}, got {v:?}")));
    }
    Ok(a)
}

impl Section for RawEkf {
    type Params = EkfParams;
    fn validate(&self) -> Result<EkfParams, FieldError> {
        let history = check::in_range("history", self.history, 0.01, MAX_HISTORY, "s")?;
        let lag = check::in_range("lag", self.lag, 0.0, MAX_HISTORY, "s")?;
        let max_future = check::in_range("max_future", self.max_future, 0.0, MAX_HISTORY, "s")?;
        let wheel_lag = check::in_range("wheel_lag", self.wheel_lag, 0.0, MAX_WHEEL_LAG, "s")?;
        let gate_chi2 =
            check::in_range("gate_chi2", self.gate_chi2, 0.1, 1e12, "chi-square, 3 dof")?;
        // In the state (covariance prior) a tag's survey sigma must be positive; held
        // fixed it is not used.
        let landmark_sigma = if self.landmark_prior == LandmarkPrior::Covariance {
            pose_sigmas(
                "landmark_sigma",
                &self.landmark_sigma,
                true,
                LANDMARK_SIGMAS,
            )
            .map_err(|e| {
                FieldError::new(
                    e.key,
                    format!(
                        "{} with landmark_prior = \"covariance\" (use \"fixed\" for exact tags)",
                        e.message
                    ),
                )
            })?
        } else {
            pose_sigmas(
                "landmark_sigma",
                &self.landmark_sigma,
                false,
                LANDMARK_SIGMAS,
            )?
        };
        let initial_sigma = pose_sigmas("initial_sigma", &self.initial_sigma, false, POSE_SIGMAS)?;
        let floor = sigmas(
            "q_floor",
            &self.q_floor,
            "three non-negative variance rates [x, y, yaw] (m²/s, m²/s, rad²/s)",
        )?;
        let noise = ProcessNoise {
            lin_per_m: check::non_negative("q_lin_per_m", self.q_lin_per_m, "m²/m")?,
            lin_per_rad: check::non_negative("q_lin_per_rad", self.q_lin_per_rad, "m²/rad")?,
            side_per_m: check::non_negative("q_side_per_m", self.q_side_per_m, "m²/m")?,
            yaw_per_m: check::non_negative("q_yaw_per_m", self.q_yaw_per_m, "rad²/m")?,
            yaw_per_rad: check::non_negative("q_yaw_per_rad", self.q_yaw_per_rad, "rad²/rad")?,
            floor,
        };
        let prior_sigma = sigmas(
            "bias_prior_sigma",
            &self.bias_prior_sigma,
            "seven non-negative numbers [scale vx, scale vy, scale wz, rad/m forward, rad/m leftward, crab rad, shear]",
        )?;
        let walk_sigma = sigmas(
            "bias_walk_sigma",
            &self.bias_walk_sigma,
            "seven non-negative numbers per √s [scale vx, scale vy, scale wz, rad/m forward, rad/m leftward, crab rad, shear]",
        )?;
        if self.estimate_twist_bias && prior_sigma.iter().chain(&walk_sigma).all(|s| *s == 0.0) {
            return Err(FieldError::new(
                "bias_prior_sigma",
                format!(
                    "must not be all zero with bias_walk_sigma all zero too when estimate_twist_bias = true (the bias could never move), got {:?}",
                    self.bias_prior_sigma
                ),
            ));
        }
        if self.relocalize_after > MAX_RELOCALIZE_AFTER {
            return Err(FieldError::new(
                "relocalize_after",
                format!(
                    "must be at most {MAX_RELOCALIZE_AFTER} frames (0 turns it off), got {}",
                    self.relocalize_after
                ),
            ));
        }
        let range_scale_sigma = check::in_range(
            "range_scale_sigma",
            self.range_scale_sigma,
            0.0,
            MAX_RANGE_SCALE_SIGMA,
            "a fraction; 0 turns the range-scale state off",
        )?;
        let lateral_scale_sigma = check::in_range(
            "lateral_scale_sigma",
            self.lateral_scale_sigma,
            0.0,
            MAX_RANGE_SCALE_SIGMA,
            "a fraction; 0 turns the lateral-scale state off",
        )?;
        let lens_k1_sigma = check::in_range(
            "lens_k1_sigma",
            self.lens_k1_sigma,
            0.0,
            MAX_LENS_K1_SIGMA,
            "the k1 coefficient's error; 0 turns the lens state off",
        )?;
        Ok(EkfParams {
            delay_mode: self.delay_mode,
            lag,
            history,
            max_future,
            wheel_lag,
            gate_chi2,
            relocalize_after: self.relocalize_after,
            landmarks: self.landmarks,
            landmark_prior: self.landmark_prior,
            landmark_sigma,
            initial_sigma,
            noise,
            twist_bias: self.estimate_twist_bias.then_some(TwistBiasParams {
                prior_sigma,
                walk_sigma,
            }),
            range_scale: (range_scale_sigma > 0.0).then_some(range_scale_sigma),
            lateral_scale: (lateral_scale_sigma > 0.0).then_some(lateral_scale_sigma),
            lens_k1: (lens_k1_sigma > 0.0).then_some(lens_k1_sigma),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate_to_default_params() {
        assert_eq!(RawEkf::default().validate().unwrap(), EkfParams::default());
    }

    #[test]
    fn range_and_lateral_scale_sigmas_are_bounded_and_zero_turns_each_off() {
        let p = RawEkf::default().validate().unwrap();
        assert_eq!(p.range_scale, Some(DEFAULT_RANGE_SCALE_SIGMA));
        assert_eq!(p.lateral_scale, Some(DEFAULT_LATERAL_SCALE_SIGMA));
        let r: RawEkf = toml::from_str("range_scale_sigma = 0.0").unwrap();
        let v = r.validate().unwrap();
        assert_eq!(
            (v.range_scale, v.lateral_scale),
            (None, Some(DEFAULT_LATERAL_SCALE_SIGMA))
        );
        let r: RawEkf = toml::from_str("lateral_scale_sigma = 0.0").unwrap();
        let v = r.validate().unwrap();
        assert_eq!(
            (v.range_scale, v.lateral_scale),
            (Some(DEFAULT_RANGE_SCALE_SIGMA), None)
        );
        let r: RawEkf = toml::from_str("lens_k1_sigma = 0.0").unwrap();
        assert_eq!(r.validate().unwrap().lens_k1, None);
        for key in ["range_scale_sigma", "lateral_scale_sigma", "lens_k1_sigma"] {
            for bad in ["0.5", "-0.01", "nan"] {
                let r: RawEkf = toml::from_str(&format!("{key} = {bad}")).unwrap();
                let e = r.validate().unwrap_err();
                assert_eq!(e.key, key, "{bad}");
            }
        }
    }

    #[test]
    fn sideways_noise_is_off_by_default_and_names_its_key() {
        assert_eq!(EkfParams::default().noise.side_per_m, 0.0);
        let raw: RawEkf = toml::from_str("q_side_per_m = 0.003").unwrap();
        assert_eq!(raw.validate().unwrap().noise.side_per_m, 0.003);
        for bad in ["-0.001", "nan"] {
            let raw: RawEkf = toml::from_str(&format!("q_side_per_m = {bad}")).unwrap();
            let e = raw.validate().unwrap_err();
            assert_eq!(e.key, "q_side_per_m", "{bad}");
        }
    }

    #[test]
    fn relocalize_after_is_bounded_and_names_its_key() {
        let raw: RawEkf = toml::from_str("relocalize_after = 0").unwrap();
        assert_eq!(raw.validate().unwrap().relocalize_after, 0);
        let raw: RawEkf = toml::from_str("relocalize_after = 5000").unwrap();
        let e = raw.validate().unwrap_err();
        assert_eq!(e.key, "relocalize_after");
        assert!(
            e.message.contains("5000") && e.message.contains("1800"),
            "{}",
            e.message
        );
        assert!(toml::from_str::<RawEkf>("relocalize_after = -1").is_err());
    }

    #[test]
    fn parses_modes_and_names_bad_keys() {
        let raw: RawEkf = toml::from_str(
            "delay_mode = \"lagged_forward\"\nlag = 0.5\nlandmarks = \"localization\"\nlandmark_prior = \"fixed\"",
        )
        .unwrap();
        let p = raw.validate().unwrap();
        assert_eq!(p.delay_mode, DelayMode::LaggedForward);
        assert_eq!(p.lag, 0.5);
        assert_eq!(p.landmark_prior, LandmarkPrior::Fixed);

        let raw: RawEkf = toml::from_str("history = -1.0").unwrap();
        let e = raw.validate().unwrap_err();
        assert_eq!(e.key, "history");
        assert!(e.message.contains("-1"), "{e}");

        for bad in ["wheel_lag = -0.1", "wheel_lag = 100.0", "wheel_lag = nan"] {
            let raw: RawEkf = toml::from_str(bad).unwrap();
            let e = raw.validate().unwrap_err();
            assert_eq!(e.key, "wheel_lag", "{bad}: {e}");
        }
        let raw: RawEkf = toml::from_str("wheel_lag = 0.0").unwrap();
        assert_eq!(raw.validate().unwrap().wheel_lag, 0.0);

        let raw: RawEkf = toml::from_str("q_floor = [1e-6, -1.0, 0.0]").unwrap();
        assert_eq!(raw.validate().unwrap_err().key, "q_floor");

        let raw: RawEkf =
            toml::from_str("landmarks = \"localization\"\nlandmark_sigma = [0.0, 0.1, 0.1]")
                .unwrap();
        assert_eq!(raw.validate().unwrap_err().key, "landmark_sigma");
        // The survey prior is used in SLAM mode too; held fixed it may be zero.
        let raw: RawEkf = toml::from_str("landmark_sigma = [0.02, 0.0, 0.03]").unwrap();
        let e = raw.validate().unwrap_err();
        assert_eq!(e.key, "landmark_sigma");
        assert!(e.message.contains("covariance"), "{e}");
        assert!(e.message.contains("across the tag's face"), "{e}");
        let raw: RawEkf =
            toml::from_str("landmark_prior = \"fixed\"\nlandmark_sigma = [0.0, 0.0, 0.0]").unwrap();
        assert_eq!(raw.validate().unwrap().landmark_prior, LandmarkPrior::Fixed);
        for bad in [
            "landmark_sigma = [0.02, 0.02, 4.0]",
            "landmark_sigma = [11.0, 0.02, 0.03]",
            "initial_sigma = [0.1, 0.1, 3.2]",
            "initial_sigma = [0.1, -0.1, 0.1]",
            "initial_sigma = [0.1, 0.1]",
        ] {
            let raw: RawEkf = toml::from_str(bad).unwrap();
            let e = raw.validate().unwrap_err();
            assert!(bad.starts_with(&e.key), "{bad}: {e}");
            let shown = bad
                .split('=')
                .nth(1)
                .unwrap()
                .trim()
                .trim_matches(['[', ']']);
            let first = shown.split(',').next().unwrap();
            assert!(e.message.contains(first), "{bad}: {e}");
        }
        let raw: RawEkf = toml::from_str("initial_sigma = [0.0, 0.0, 0.0]").unwrap();
        assert_eq!(raw.validate().unwrap().initial_sigma, [0.0; 3]);

        let raw: RawEkf =
            toml::from_str("estimate_twist_bias = true\nbias_walk_sigma = [0.001, 0.001]").unwrap();
        let e = raw.validate().unwrap_err();
        assert_eq!(e.key, "bias_walk_sigma");
        assert!(e.message.contains("0.001"), "{e}");
        // A config written for the six-entry twist error names the seven it needs.
        let raw: RawEkf = toml::from_str(
            "estimate_twist_bias = true\nbias_prior_sigma = [0.05, 0.05, 0.05, 0.1, 0.1, 0.03]",
        )
        .unwrap();
        let e = raw.validate().unwrap_err();
        assert_eq!(e.key, "bias_prior_sigma");
        assert!(
            e.message.contains("seven") && e.message.contains("shear"),
            "{e}"
        );
        let raw: RawEkf = toml::from_str("estimate_twist_bias = true").unwrap();
        let tb = raw.validate().unwrap().twist_bias.unwrap();
        assert_eq!(tb.prior_sigma, DEFAULT_BIAS_PRIOR_SIGMA);

        assert!(toml::from_str::<RawEkf>("delay_mode = \"later\"").is_err());
        assert!(toml::from_str::<RawEkf>("gate = 3.0").is_err());
    }
}
