//! The EKF SLAM core: robot pose plus tag landmarks, O(n) predict, O(n²) update that
//! touches only H's two non-zero blocks, landmark initialisation with the full
//! cross-covariances, gating and rejection of bad measurements.
//!
//! Layout: `x = [robot x, y, yaw, tag₀ x, y, yaw, tag₁ …]`; `P` is stored dense and
//! column-major (nalgebra) but only its lower triangle (row >= column) is
//! authoritative: the symmetric update then costs half the products, the robot's
//! cross-covariances `P[j, 0..3]` are three contiguous column slices, and
//! [`Ekf::covariance`] hands out the full symmetric matrix.

use super::config::{EkfParams, LandmarkMode, LandmarkPrior, ProcessNoise, TwistBiasParams};
use super::measurement::{self, Invalid};
use super::motion::BIAS_DIM;
use super::{motion, Error};
use crate::geometry::{wrap_angle, Pose2};
use crate::msg::{PoseEstimate, TagMeasurement, Twist};
use crate::world::World;
use nalgebra::{DMatrix, Matrix3, SMatrix, Vector3};
use std::sync::Arc;

/// Largest measurement variance accepted, m² and rad² (a 100 m / 100 rad sigma, a
/// measurement that carries no information in a room): larger values would only
/// make P ill-conditioned beyond what f64 resolves when a tag is placed with them.
pub const MAX_MEASUREMENT_VARIANCE: f64 = 1e4;

/// Number of state entries per pose (x, y, yaw).
const POSE_DIM: usize = 3;

/// Why a measurement was not used.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RejectReason {
    /// NaN or infinity in the pose, the covariance or the stamp.
    NonFinite,
    /// The covariance (or the innovation covariance) is not symmetric positive definite.
    NotPositiveDefinite,
    /// A variance above [`MAX_MEASUREMENT_VARIANCE`].
    CovarianceTooLarge,
    /// Applying it would make a variance non-positive (numerically degenerate).
    WouldLosePositiveDefiniteness,
    /// Localization mode and the tag is not in the world.
    UnknownTag {
        /// The tag id.
        id: u32,
    },
    /// Captured before the history window.
    TooOld {
        /// The capture time, s.
        stamp: f64,
        /// The oldest time still in the history, s.
        oldest: f64,
    },
    /// Captured further past the newest filter time than `max_future`.
    TooNew {
        /// The capture time, s.
        stamp: f64,
        /// The newest filter time, s.
        newest: f64,
    },
}

/// What one measurement did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum UpdateOutcome {
    /// Fused; `nis` is the normalised innovation squared (chi-square, 3 dof).
    Applied {
        /// yᵀ S⁻¹ y.
        nis: f64,
    },
    /// A new tag, placed from this measurement.
    Initialized,
    /// Outside the Mahalanobis gate; the state is untouched.
    Gated {
        /// The squared Mahalanobis distance that exceeded the gate.
        d2: f64,
    },
    /// Unusable; the state is untouched.
    Rejected {
        /// Why.
        reason: RejectReason,
    },
    /// The robot was put where this measurement of a known tag says it is (a
    /// relocalization after the estimate diverged): its pose and covariance follow
    /// from the tag's and the measurement's alone.
    Relocalized,
}

impl UpdateOutcome {
    /// True when the state (x or P) changed.
    pub fn changed_state(&self) -> bool {
        matches!(
            self,
            UpdateOutcome::Applied { .. } | UpdateOutcome::Initialized | UpdateOutcome::Relocalized
        )
    }
}

/// A landmark as the map reports it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Landmark {
    /// Tag id.
    pub id: u32,
    /// Estimated pose in `map`.
    pub pose: Pose2,
    /// Marginal covariance of (x, y, yaw); zero for a fixed tag.
    pub cov: Matrix3<f64>,
    /// True for a localization-mode tag held fixed (not estimated).
    pub fixed: bool,
}

/// The estimated twist error of the base (docs/ekf.md, "Twist bias"): the base drives
/// vx' = (1 + scale[0]) vx, vy' = (1 + scale[1]) vy and
/// wz' = (1 + scale[2]) wz + yaw_per_m[0] vx + yaw_per_m[1] vy for the command
/// (vx, vy, wz), its (vx, vy) turned by the small angle `crab` and sheared by `shear`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TwistBias {
    /// Relative speed errors along vx, vy and wz (0.02 = 2 % fast).
    pub scale: [f64; 3],
    /// Yaw rate per forward and per leftward speed, rad/m: the curve of a commanded
    /// straight line or strafe.
    pub yaw_per_m: [f64; 2],
    /// The angle, rad, by which the base moves off the commanded direction (a camera
    /// mount yawed off its calibration turns every measured motion so).
    pub crab: f64,
    /// The diagonal wheel pairs' speed difference: vx gains `shear` vy and vy gains
    /// `shear` vx, so a body diagonal (two wheels driven) runs 1 ± shear times its
    /// command while straight lines and strafes are unchanged.
    pub shear: f64,
    /// Marginal 1-sigma of the seven, in the same order (scale, yaw_per_m, crab, shear).
    pub sigma: [f64; BIAS_DIM],
}

impl TwistBias {
    fn new(b: [f64; BIAS_DIM], sigma: [f64; BIAS_DIM]) -> Self {
        TwistBias {
            scale: [b[0], b[1], b[2]],
            yaw_per_m: [b[3], b[4]],
            crab: b[5],
            shear: b[6],
            sigma,
        }
    }
}

/// The estimated quantities: mean, covariance, and which tag sits in which slot.
/// This is what the history snapshots (no scratch space, no parameters). No
/// `PartialEq`: the stale upper triangle of `p` would make equality meaningless.
#[derive(Debug, Clone)]
pub(crate) struct State {
    /// Mean, R + 3·N entries.
    pub(crate) x: Vec<f64>,
    /// Covariance, (R + 3·N)²; only the lower triangle is maintained.
    pub(crate) p: DMatrix<f64>,
    /// Tag id of each landmark slot, in order of initialisation.
    pub(crate) ids: Vec<u32>,
    /// R: entries of the robot block (the pose, then the twist error if estimated).
    pub(crate) rdim: usize,
}

impl State {
    /// Copy `other` into `self`, reusing the allocations when the sizes match.
    pub(crate) fn assign_from(&mut self, other: &State) {
        self.x.clone_from(&other.x);
        self.ids.clone_from(&other.ids);
        self.rdim = other.rdim;
        if self.p.shape() == other.p.shape() {
            self.p.copy_from(&other.p);
        } else {
            self.p = other.p.clone();
        }
    }

    /// Overwrite the robot part (mean and the first R rows/columns of P) with a
    /// snapshot of the same dimension.
    pub(crate) fn overlay(&mut self, snap: &RobotSnapshot) {
        let n = self.x.len();
        let r = self.rdim;
        if snap.x.len() != r || snap.cols.len() != r * n {
            // A snapshot of another dimension cannot be overlaid (never happens: the
            // history keeps full states wherever the dimension changes).
            return;
        }
        self.x[..r].copy_from_slice(&snap.x);
        // The lower triangle of the first R columns is all of the robot's rows and
        // columns.
        self.p.as_mut_slice()[..r * n].copy_from_slice(&snap.cols);
    }

    /// The twist error β, if estimated.
    pub(crate) fn bias(&self) -> Option<[f64; BIAS_DIM]> {
        bias_of(&self.x[..self.rdim])
    }

    /// The robot pose estimate.
    pub(crate) fn pose(&self) -> PoseEstimate {
        PoseEstimate {
            pose: Pose2 {
                x: self.x[0],
                y: self.x[1],
                yaw: self.x[2],
            },
            cov: block(self.p.as_slice(), self.x.len(), 0),
        }
    }
}

/// The symmetric 3x3 diagonal block of P at offset `o`, from its lower triangle.
fn block(data: &[f64], n: usize, o: usize) -> Matrix3<f64> {
    let mut m = Matrix3::zeros();
    for b in 0..POSE_DIM {
        for a in b..POSE_DIM {
            let v = data[(o + b) * n + o + a];
            m[(a, b)] = v;
            m[(b, a)] = v;
        }
    }
    m
}

/// β from the robot part of a mean (pose, then β when estimated).
fn bias_of(robot: &[f64]) -> Option<[f64; BIAS_DIM]> {
    let b = robot.get(POSE_DIM..POSE_DIM + BIAS_DIM)?;
    let mut out = [0.0; BIAS_DIM];
    out.copy_from_slice(b);
    Some(out)
}

/// The robot part of a state: all that a predict step changes.
#[derive(Debug, Clone, Default)]
pub(crate) struct RobotSnapshot {
    /// Robot mean (x, y, yaw, then β when estimated): R entries.
    pub(crate) x: Vec<f64>,
    /// The first R columns of P (column-major, R·n entries).
    pub(crate) cols: Vec<f64>,
}

impl RobotSnapshot {
    /// Capture the robot part of `state`, reusing the allocation.
    pub(crate) fn capture(&mut self, state: &State) {
        let n = state.x.len();
        let r = state.rdim;
        self.x.clear();
        self.x.extend_from_slice(&state.x[..r]);
        self.cols.clear();
        self.cols.extend_from_slice(&state.p.as_slice()[..r * n]);
    }

    /// The twist error β it holds, if estimated.
    pub(crate) fn bias(&self) -> Option<[f64; BIAS_DIM]> {
        bias_of(&self.x)
    }

    /// The robot pose estimate it holds.
    pub(crate) fn pose(&self) -> PoseEstimate {
        let n = self.cols.len() / self.x.len().max(1);
        let cov = block(&self.cols, n, 0);
        PoseEstimate {
            pose: Pose2 {
                x: self.x[0],
                y: self.x[1],
                yaw: self.x[2],
            },
            cov,
        }
    }
}

/// Predict a robot-only estimate (pose and its 3x3 covariance) over one constant-twist
/// step: used to answer pose queries between and past the stored states.
pub fn predict_pose(est: &PoseEstimate, dt: f64, tw: &Twist, noise: &ProcessNoise) -> PoseEstimate {
    if dt <= 0.0 {
        return *est;
    }
    let st = motion::step(&est.pose, tw, dt, noise);
    let cov = st.f * est.cov * st.f.transpose() + st.q;
    PoseEstimate {
        pose: st.pose,
        cov: (cov + cov.transpose()) * 0.5,
    }
}

/// The survey covariance of a tag at `pose` from `sigma` = [across its face, along
/// it, yaw] (`[ekf] landmark_sigma`): a tag taped on a wall or an obstacle face lies
/// on that face, so its position is known far better along the face's normal (the
/// tag's x axis) than along the face, where the tape measure placed it.
pub fn survey_covariance(pose: &Pose2, sigma: [f64; 3]) -> Matrix3<f64> {
    motion::turned_covariance(pose.yaw, sigma.map(|v| v * v))
}

/// The EKF SLAM filter.
#[derive(Debug, Clone)]
pub struct Ekf {
    /// Mean, covariance, landmark slots.
    state: State,
    /// `landmark_prior = "fixed"`: the world's tags, outside the state.
    fixed: Arc<Vec<(u32, Pose2)>>,
    /// SLAM with the covariance prior: the tags not yet in the state with a prior;
    /// each enters with its pose and covariance at its first sight. The world's tags
    /// at their surveyed pose and `landmark_sigma`; a resumed run's map at what the
    /// run before it estimated.
    survey: Arc<Vec<(u32, Pose2, Matrix3<f64>)>>,
    /// Localization mode: unknown tags are rejected instead of initialised.
    localization: bool,
    /// Chi-square gate on 3 dof.
    gate_chi2: f64,
    /// Process noise coefficients.
    noise: ProcessNoise,
    /// The twist-error model, when estimated (β sits at x[3..3 + BIAS_DIM]).
    bias: Option<TwistBiasParams>,
    /// Indices of the camera's states, when estimated, after β in the robot block:
    /// [κ (scales x, along the axis), λ (scales y, across it), μ (the lens' k1 error,
    /// each measurement moving by μ times its own lens sensitivity)].
    scales: [Option<usize>; 3],
    /// Scratch: B = P Hᵀ L⁻ᵀ (n x 3, column-major) where S = L Lᵀ, reused across
    /// updates (no allocation per update once it has grown).
    b: Vec<f64>,
    /// P's diagonal, bit-identical to it while `diag_ok`: the update's positivity
    /// check reads it contiguously instead of striding through P (n cache lines).
    diag: Vec<f64>,
    /// Scratch: the diagonal after the update being checked (swapped in on success).
    diag_next: Vec<f64>,
    /// Scratch: P's tag columns above the tag's block, gathered by the update.
    gather: Vec<f64>,
    /// False after the state was replaced from outside (history rollback): `diag` is
    /// then rebuilt from P on the next update.
    diag_ok: bool,
}

impl Ekf {
    /// A filter at `start` with the `[ekf]` initial covariance. The world's tags are
    /// held fixed (`landmark_prior = "fixed"`), or are priors: in localization mode
    /// all in the state from the start, in SLAM mode each added at its first sight.
    pub fn new(params: &EkfParams, world: &World, start: Pose2) -> Result<Ekf, Error> {
        if !start.is_finite() {
            return Err(Error::NonFinitePose {
                x: start.x,
                y: start.y,
                yaw: start.yaw,
            });
        }
        let start = Pose2::new(start.x, start.y, start.yaw);
        let localization = params.landmarks == LandmarkMode::Localization;
        let covariance = params.landmark_prior == LandmarkPrior::Covariance;
        let in_state = localization && covariance;
        let surveyed = || {
            world
                .tags
                .iter()
                .map(|t| (t.id, Pose2::new(t.pose.x, t.pose.y, t.pose.yaw)))
                .collect::<Vec<_>>()
        };
        let fixed = if covariance { Vec::new() } else { surveyed() };
        let survey = if covariance && !localization {
            surveyed()
                .into_iter()
                .map(|(id, pose)| (id, pose, survey_covariance(&pose, params.landmark_sigma)))
                .collect()
        } else {
            Vec::new()
        };
        let tags: Vec<_> = if in_state {
            world.tags.iter().collect()
        } else {
            Vec::new()
        };
        let scale_priors = [params.range_scale, params.lateral_scale, params.lens_k1];
        let mut rdim = POSE_DIM + params.twist_bias.map_or(0, |_| BIAS_DIM);
        let scales = scale_priors.map(|prior| {
            prior.map(|_| {
                rdim += 1;
                rdim - 1
            })
        });
        let n = rdim + POSE_DIM * tags.len();
        let mut x = Vec::with_capacity(n);
        x.extend_from_slice(&[start.x, start.y, start.yaw]);
        let mut p = DMatrix::zeros(n, n);
        for a in 0..POSE_DIM {
            p[(a, a)] = params.initial_sigma[a].powi(2);
        }
        if let Some(tb) = &params.twist_bias {
            // β starts at zero (the calibration is trusted) with its prior spread.
            x.extend_from_slice(&[0.0; BIAS_DIM]);
            for (k, s) in tb.prior_sigma.iter().enumerate() {
                p[(POSE_DIM + k, POSE_DIM + k)] = s * s;
            }
        }
        for (k, sigma) in scales.iter().zip(scale_priors) {
            if let (Some(k), Some(sigma)) = (k, sigma) {
                // κ, λ and μ start at zero (the camera calibration is trusted) with
                // their priors.
                x.push(0.0);
                p[(*k, *k)] = sigma * sigma;
            }
        }
        for (k, t) in tags.iter().enumerate() {
            let pose = Pose2::new(t.pose.x, t.pose.y, t.pose.yaw);
            x.extend_from_slice(&[pose.x, pose.y, pose.yaw]);
            let i = rdim + POSE_DIM * k;
            p.fixed_view_mut::<3, 3>(i, i)
                .copy_from(&survey_covariance(&pose, params.landmark_sigma));
        }
        Ok(Ekf {
            state: State {
                x,
                p,
                ids: tags.iter().map(|t| t.id).collect(),
                rdim,
            },
            fixed: Arc::new(fixed),
            survey: Arc::new(survey),
            localization,
            gate_chi2: params.gate_chi2,
            noise: params.noise,
            bias: params.twist_bias,
            scales,
            b: Vec::new(),
            diag: Vec::new(),
            diag_next: Vec::new(),
            gather: Vec::new(),
            diag_ok: false,
        })
    }

    /// State dimension n = R + 3·(landmarks in the state).
    pub fn dim(&self) -> usize {
        self.state.x.len()
    }

    /// R, the robot block's size: 3 (x, y, yaw), 7 more with the twist error β, one
    /// more with each of the range scale κ, the lateral scale λ and the lens' μ.
    pub fn robot_dim(&self) -> usize {
        self.state.rdim
    }

    /// The estimated twist error β with its marginal 1-sigma, if estimated
    /// (`[ekf] estimate_twist_bias`).
    pub fn twist_bias(&self) -> Option<TwistBias> {
        let b = self.state.bias()?;
        let n = self.dim();
        let p = self.state.p.as_slice();
        let sigma = std::array::from_fn(|k| {
            let i = POSE_DIM + k;
            p[i * n + i].max(0.0).sqrt()
        });
        Some(TwistBias::new(b, sigma))
    }

    /// The camera's estimated range scale κ and its 1-sigma, if estimated
    /// (`[ekf] range_scale_sigma`): the camera measures a tag's distance along its
    /// optical axis (forward, base_link x) (1 + κ) times the true one. A focal length
    /// off its calibration scales the depth PnP finds, not the bearing.
    pub fn range_scale(&self) -> Option<(f64, f64)> {
        self.entry_with_sigma(self.scales[0])
    }

    /// State entry `i` and its marginal 1-sigma, when there.
    fn entry_with_sigma(&self, i: Option<usize>) -> Option<(f64, f64)> {
        let k = i?;
        let n = self.dim();
        Some((
            self.state.x[k],
            self.state.p.as_slice()[k * n + k].max(0.0).sqrt(),
        ))
    }

    /// The camera's estimated lateral scale λ and its 1-sigma, if estimated
    /// (`[ekf] lateral_scale_sigma`): the camera measures a tag's offset across its
    /// optical axis (base_link y) (1 + λ) times the true one. fx and fy off their
    /// calibration by different fractions do that: the depth follows fy (a tag's
    /// height does not foreshorten as it turns, its width does), the offset across
    /// follows fx / fy.
    pub fn lateral_scale(&self) -> Option<(f64, f64)> {
        self.entry_with_sigma(self.scales[1])
    }

    /// The lens' estimated k1 error μ (the true radial distortion k1 less the
    /// calibrated one) and its 1-sigma, if estimated (`[ekf] lens_k1_sigma`): each
    /// measurement is off by μ times its own lens sensitivity
    /// ([`TagMeasurement::lens`]), which is largest for tags near the image's edge.
    pub fn lens_k1(&self) -> Option<(f64, f64)> {
        self.entry_with_sigma(self.scales[2])
    }

    /// (1 + κ, 1 + λ): each 1 without its state.
    fn scale_factors(&self) -> (f64, f64) {
        let at = |i: Option<usize>| i.map_or(1.0, |k| 1.0 + self.state.x[k]);
        (at(self.scales[0]), at(self.scales[1]))
    }

    /// μ, 0 without its state.
    fn lens_error(&self) -> f64 {
        self.scales[2].map_or(0.0, |k| self.state.x[k])
    }

    /// A measurement and its covariance in true distances, ((rel - μ lens)_x / (1 + κ),
    /// (rel - μ lens)_y / (1 + λ)), for the places that invert it (initialisation,
    /// relocalization) and so take κ, λ and μ as known.
    fn descaled(
        &self,
        rel: &Pose2,
        r: &Matrix3<f64>,
        lens: &Vector3<f64>,
    ) -> (Pose2, Matrix3<f64>) {
        let (f, g) = self.scale_factors();
        let mu = self.lens_error();
        if f == 1.0 && g == 1.0 && mu == 0.0 {
            return (*rel, *r);
        }
        let d = Matrix3::from_diagonal(&Vector3::new(1.0 / f, 1.0 / g, 1.0));
        let z = Vector3::new(rel.x, rel.y, rel.yaw) - lens * mu;
        (Pose2::new(z.x / f, z.y / g, wrap_angle(z.z)), d * r * d)
    }

    /// The mean `[robot x, y, yaw, (β,) (κ,) (λ,) (μ,) tag x, y, yaw, …]`.
    pub fn mean(&self) -> &[f64] {
        &self.state.x
    }

    /// The full covariance (n x n, exactly symmetric): a copy, O(n²).
    pub fn covariance(&self) -> DMatrix<f64> {
        let mut p = self.state.p.clone();
        let n = p.nrows();
        let data = p.as_mut_slice();
        for j in 0..n {
            for i in 0..j {
                data[j * n + i] = data[i * n + j];
            }
        }
        p
    }

    /// Tag ids of the landmark slots, in state order.
    pub fn landmark_ids(&self) -> &[u32] {
        &self.state.ids
    }

    /// The process noise coefficients in use.
    pub fn noise(&self) -> &ProcessNoise {
        &self.noise
    }

    /// The robot pose with its marginal covariance.
    pub fn pose(&self) -> PoseEstimate {
        self.state.pose()
    }

    /// One landmark (estimated or fixed) by tag id.
    pub fn landmark(&self, id: u32) -> Option<Landmark> {
        if let Some(slot) = self.slot(id) {
            return Some(self.landmark_at(slot));
        }
        self.fixed_pose(id).map(|pose| Landmark {
            id,
            pose,
            cov: Matrix3::zeros(),
            fixed: true,
        })
    }

    /// Replace the start's pose covariance (before the first update): a resumed run
    /// starts as sure of its pose as the run before ended. `cov` must be finite and
    /// positive definite.
    pub fn set_pose_covariance(&mut self, cov: &Matrix3<f64>) -> Result<(), Error> {
        let cov = (cov + cov.transpose()) * 0.5;
        if cov.iter().any(|v| !v.is_finite()) || cov.cholesky().is_none() {
            return Err(Error::BadStartCovariance {
                vx: cov[(0, 0)],
                vy: cov[(1, 1)],
                vyaw: cov[(2, 2)],
            });
        }
        for a in 0..POSE_DIM {
            for b in 0..POSE_DIM {
                self.state.p[(a, b)] = cov[(a, b)];
            }
        }
        self.diag_ok = false;
        Ok(())
    }

    /// Start from a map an earlier run estimated (`roomba sim|run --resume`): each
    /// `(id, pose, marginal covariance)` becomes that tag's prior, replacing its
    /// survey. In SLAM it enters at its first sight; in localization mode a tag
    /// already in the state takes the prior's mean and covariance (a tag outside the
    /// world is not used there); a tag held fixed stays as surveyed. The tags enter
    /// uncorrelated: the earlier run's cross-covariances are not in its log, which
    /// keeps each tag's own uncertainty and loses only what the map knew of their
    /// relative placement. Call before the first update. Returns the tags adopted.
    pub fn adopt_map(&mut self, map: &[(u32, Pose2, Matrix3<f64>)]) -> Result<usize, Error> {
        let mut adopted = 0;
        for (id, pose, cov) in map {
            let (id, pose) = (*id, *pose);
            let cov = (cov + cov.transpose()) * 0.5;
            let bad = || Error::BadMapPrior {
                id,
                x: pose.x,
                y: pose.y,
                yaw: pose.yaw,
                vx: cov[(0, 0)],
                vy: cov[(1, 1)],
                vyaw: cov[(2, 2)],
            };
            if !pose.is_finite() || cov.iter().any(|v| !v.is_finite()) || cov.cholesky().is_none() {
                return Err(bad());
            }
            if self.fixed_pose(id).is_some() {
                continue;
            }
            if let Some(slot) = self.slot(id) {
                let o = self.offset(slot);
                self.state.x[o..o + POSE_DIM].copy_from_slice(&[pose.x, pose.y, pose.yaw]);
                let n = self.dim();
                for j in 0..n {
                    for a in 0..POSE_DIM {
                        self.state.p[(o + a, j)] = 0.0;
                        self.state.p[(j, o + a)] = 0.0;
                    }
                }
                for a in 0..POSE_DIM {
                    for b in 0..POSE_DIM {
                        self.state.p[(o + a, o + b)] = cov[(a, b)];
                    }
                }
                self.diag_ok = false;
                adopted += 1;
            } else if !self.localization {
                let survey = Arc::make_mut(&mut self.survey);
                survey.retain(|(i, _, _)| *i != id);
                survey.push((id, pose, cov));
                adopted += 1;
            }
        }
        Ok(adopted)
    }

    /// Every landmark: the estimated ones in state order, then the fixed ones.
    pub fn landmarks(&self) -> Vec<Landmark> {
        let mut out: Vec<Landmark> = (0..self.state.ids.len())
            .map(|s| self.landmark_at(s))
            .collect();
        out.extend(self.fixed.iter().map(|&(id, pose)| Landmark {
            id,
            pose,
            cov: Matrix3::zeros(),
            fixed: true,
        }));
        out
    }

    /// Offset of landmark slot `slot` in the state.
    fn offset(&self, slot: usize) -> usize {
        self.state.rdim + POSE_DIM * slot
    }

    fn landmark_at(&self, slot: usize) -> Landmark {
        let o = self.offset(slot);
        Landmark {
            id: self.state.ids[slot],
            pose: Pose2 {
                x: self.state.x[o],
                y: self.state.x[o + 1],
                yaw: self.state.x[o + 2],
            },
            cov: block(self.state.p.as_slice(), self.dim(), o),
            fixed: false,
        }
    }

    fn slot(&self, id: u32) -> Option<usize> {
        self.state.ids.iter().position(|&i| i == id)
    }

    fn fixed_pose(&self, id: u32) -> Option<Pose2> {
        self.fixed.iter().find(|(i, _)| *i == id).map(|(_, p)| *p)
    }

    fn survey_prior(&self, id: u32) -> Option<(Pose2, Matrix3<f64>)> {
        self.survey
            .iter()
            .find(|(i, _, _)| *i == id)
            .map(|(_, p, c)| (*p, *c))
    }

    /// The snapshot-able part (for the history).
    pub(crate) fn state(&self) -> &State {
        &self.state
    }

    /// Replace the estimated part (history rollback).
    pub(crate) fn state_mut(&mut self) -> &mut State {
        self.diag_ok = false;
        &mut self.state
    }

    /// Predict over `dt` seconds of the constant body twist `tw`: exact SE(2)
    /// exponential for the mean; P_rr ← F P_rr Fᵀ + Q and P_rl ← F P_rl, O(n).
    pub fn predict(&mut self, dt: f64, tw: &Twist) -> Result<(), Error> {
        super::check_dt(dt)?;
        super::check_twist(tw)?;
        if dt == 0.0 {
            return Ok(());
        }
        let pose = Pose2 {
            x: self.state.x[0],
            y: self.state.x[1],
            yaw: self.state.x[2],
        };
        if let (Some(tb), Some(b)) = (self.bias, self.state.bias()) {
            self.predict_biased(&pose, dt, tw, &b, &tb);
            return Ok(());
        }
        let st = motion::step(&pose, tw, dt, &self.noise);
        let n = self.dim();
        let (f02, f12) = (st.f[(0, 2)], st.f[(1, 2)]);
        let prr = block(self.state.p.as_slice(), n, 0);
        let data = self.state.p.as_mut_slice();
        // Robot-landmark block P[j, 0..3] ← P[j, 0..3] Fᵀ: rows 3.. of the first three
        // columns; F has the form [[1, 0, a], [0, 1, b], [0, 0, 1]].
        let (c01, c2) = data.split_at_mut(2 * n);
        let (c0, c1) = c01.split_at_mut(n);
        let rows = c0[POSE_DIM..n].iter_mut().zip(&mut c1[POSE_DIM..n]);
        for ((p0, p1), p2) in rows.zip(&c2[POSE_DIM..n]) {
            *p0 += f02 * p2;
            *p1 += f12 * p2;
        }
        let prr = st.f * prr * st.f.transpose() + st.q;
        for b in 0..POSE_DIM {
            for a in b..POSE_DIM {
                data[b * n + a] = 0.5 * (prr[(a, b)] + prr[(b, a)]);
            }
        }
        if self.diag_ok {
            for a in 0..POSE_DIM {
                self.diag[a] = data[a * n + a];
            }
        }
        self.state.x[0] = st.pose.x;
        self.state.x[1] = st.pose.y;
        self.state.x[2] = st.pose.yaw;
        Ok(())
    }

    /// [`Ekf::predict`] with the twist error β in the state: the pose moves by the
    /// corrected twist, F = [[F_pose, ∂pose/∂β], [0, I]] over the robot block, β
    /// walks by `walk_sigma² dt`; still O(n) (the robot columns only).
    fn predict_biased(
        &mut self,
        pose: &Pose2,
        dt: f64,
        tw: &Twist,
        b: &[f64; BIAS_DIM],
        tb: &TwistBiasParams,
    ) {
        const R: usize = POSE_DIM + BIAS_DIM;
        let st = motion::step(pose, &motion::biased_twist(tw, b), dt, &self.noise);
        let fb = motion::bias_jacobian(pose.yaw, tw, b, dt);
        let n = self.dim();
        let (f02, f12) = (st.f[(0, 2)], st.f[(1, 2)]);
        let data = self.state.p.as_mut_slice();
        let mut prr = SMatrix::<f64, R, R>::zeros();
        for c in 0..R {
            for r in c..R {
                let v = data[c * n + r];
                prr[(r, c)] = v;
                prr[(c, r)] = v;
            }
        }
        // Robot-landmark rows j >= R of the pose columns:
        // P[j, pose] ← F_pose P[j, pose] + ∂pose/∂β P[j, β] (β's columns unchanged).
        let (pose_cols, rest) = data.split_at_mut(POSE_DIM * n);
        let (c0, c12) = pose_cols.split_at_mut(n);
        let (c1, c2) = c12.split_at_mut(n);
        let beta = &rest[..BIAS_DIM * n];
        let betas: [&[f64]; BIAS_DIM] = std::array::from_fn(|k| &beta[k * n + R..(k + 1) * n]);
        predict_rows(
            [&mut c0[R..], &mut c1[R..], &mut c2[R..]],
            betas,
            [f02, f12],
            &fb,
        );
        // F = I + E with E non-zero only in the pose rows: E[0, 2] = a, E[1, 2] = b,
        // E[0..3, 3..R] = ∂pose/∂β. So F P Fᵀ changes only the pose rows and
        // columns: M = F P (pose rows), then M Fᵀ (pose columns), O(3·R·R).
        let mut e = [[0.0; R]; POSE_DIM];
        e[0][2] = f02;
        e[1][2] = f12;
        for (a, row) in e.iter_mut().enumerate() {
            for k in 0..BIAS_DIM {
                row[POSE_DIM + k] = fb[(a, k)];
            }
        }
        let mut m = prr;
        for (a, ea) in e.iter().enumerate() {
            for c in 0..R {
                let mut acc = 0.0;
                for (k, eak) in ea.iter().enumerate().skip(2) {
                    acc += eak * prr[(k, c)];
                }
                m[(a, c)] += acc;
            }
        }
        let mut out = m;
        for (a, ea) in e.iter().enumerate() {
            for r in 0..R {
                let mut acc = 0.0;
                for (k, eak) in ea.iter().enumerate().skip(2) {
                    acc += m[(r, k)] * eak;
                }
                out[(r, a)] += acc;
            }
        }
        for a in 0..POSE_DIM {
            for c in 0..POSE_DIM {
                out[(a, c)] += st.q[(a, c)];
            }
        }
        for (k, s) in tb.walk_sigma.iter().enumerate() {
            out[(POSE_DIM + k, POSE_DIM + k)] += s * s * dt;
        }
        for c in 0..R {
            for r in c..R {
                data[c * n + r] = 0.5 * (out[(r, c)] + out[(c, r)]);
            }
        }
        if self.diag_ok {
            for a in 0..R {
                self.diag[a] = data[a * n + a];
            }
        }
        self.state.x[0] = st.pose.x;
        self.state.x[1] = st.pose.y;
        self.state.x[2] = st.pose.yaw;
    }

    /// Fuse one tag measurement (pose of the tag in `base_link`). A tag seen for the
    /// first time is initialised (SLAM); a rejected or gated measurement leaves the
    /// state untouched.
    pub fn update(&mut self, m: &TagMeasurement) -> UpdateOutcome {
        let r = match usable_covariance(m) {
            Ok(r) => r,
            Err(refused) => return refused,
        };
        let rel = Pose2::new(m.rel.x, m.rel.y, m.rel.yaw);
        if let Some(slot) = self.slot(m.id) {
            let o = self.offset(slot);
            let tag = Pose2 {
                x: self.state.x[o],
                y: self.state.x[o + 1],
                yaw: self.state.x[o + 2],
            };
            self.correct(&rel, &r, &m.lens, &tag, Some(o))
        } else if let Some(tag) = self.fixed_pose(m.id) {
            self.correct(&rel, &r, &m.lens, &tag, None)
        } else if let Some((tag, cov)) = self.survey_prior(m.id) {
            self.first_sight_of_surveyed(m.id, &tag, &cov, &rel, &r, &m.lens)
        } else if self.localization {
            rejected(RejectReason::UnknownTag { id: m.id })
        } else {
            self.initialize(m.id, &rel, &r, &m.lens)
        }
    }

    /// A tag the filter knows (in the state, held fixed, or with a prior) and how
    /// well: its pose and the trace of its position covariance, m² (0 when fixed).
    pub fn known_tag(&self, id: u32) -> Option<(Pose2, f64)> {
        if let Some(slot) = self.slot(id) {
            let o = self.offset(slot);
            let n = self.dim();
            let p = block(self.state.p.as_slice(), n, o);
            let x = &self.state.x;
            return Some((Pose2::new(x[o], x[o + 1], x[o + 2]), p[(0, 0)] + p[(1, 1)]));
        }
        if let Some(tag) = self.fixed_pose(id) {
            return Some((tag, 0.0));
        }
        self.survey_prior(id)
            .map(|(tag, cov)| (tag, cov[(0, 0)] + cov[(1, 1)]))
    }

    /// Put the robot where the measurement `m` of a known tag says it is, forgetting
    /// what the filter believed of the robot: robot = tag ⊕ rel⁻¹, with
    /// P_rr = G_t P_tt G_tᵀ + G_z R G_zᵀ and the robot's cross-covariances G_t P_t·
    /// (the robot is now a function of the tag and the measurement). The map is
    /// untouched. A surveyed tag not yet in the state enters it first with its prior.
    /// What the filter does when its estimate has diverged (a contact that stopped or
    /// pushed the robot while the wheels turned): every tag in view is gated, and
    /// would stay gated. `Rejected` when the tag is unknown or the measurement unusable.
    pub fn relocalize(&mut self, m: &TagMeasurement) -> UpdateOutcome {
        let r = match usable_covariance(m) {
            Ok(r) => r,
            Err(refused) => return refused,
        };
        let (tag, o) = if let Some(slot) = self.slot(m.id) {
            let o = self.offset(slot);
            let x = &self.state.x;
            (Pose2::new(x[o], x[o + 1], x[o + 2]), Some(o))
        } else if let Some(tag) = self.fixed_pose(m.id) {
            (tag, None)
        } else if let Some((tag, cov)) = self.survey_prior(m.id) {
            let n = self.dim();
            self.state.p.resize_mut(n + POSE_DIM, n + POSE_DIM, 0.0);
            for a in 0..POSE_DIM {
                for b in 0..POSE_DIM {
                    self.state.p[(n + a, n + b)] = cov[(a, b)];
                }
            }
            self.state.x.extend_from_slice(&[tag.x, tag.y, tag.yaw]);
            self.state.ids.push(m.id);
            (tag, Some(n))
        } else {
            return rejected(RejectReason::UnknownTag { id: m.id });
        };
        let (rel, r) = self.descaled(&m.rel, &r, &m.lens);
        let (robot, g_tag, g_meas) = robot_from_tag_jacobians(&tag, &rel);
        let n = self.dim();
        let data = self.state.p.as_mut_slice();
        // P read from its lower triangle (the authoritative half).
        let get = |d: &[f64], i: usize, j: usize| if i >= j { d[j * n + i] } else { d[i * n + j] };
        let ptt = match o {
            Some(o) => block(data, n, o),
            None => Matrix3::zeros(),
        };
        let prr = g_tag * ptt * g_tag.transpose() + g_meas * r * g_meas.transpose();
        let prr = (prr + prr.transpose()) * 0.5;
        if !robot.is_finite() || prr.iter().any(|v| !v.is_finite()) {
            return rejected(RejectReason::NonFinite);
        }
        for j in POSE_DIM..n {
            let v = match o {
                Some(o) => {
                    g_tag * Vector3::new(get(data, o, j), get(data, o + 1, j), get(data, o + 2, j))
                }
                None => Vector3::zeros(),
            };
            for a in 0..POSE_DIM {
                data[j * n + a] = v[a];
                data[a * n + j] = v[a];
            }
        }
        for a in 0..POSE_DIM {
            for b in 0..POSE_DIM {
                data[b * n + a] = prr[(a, b)];
            }
        }
        self.state.x[..POSE_DIM].copy_from_slice(&[robot.x, robot.y, robot.yaw]);
        self.diag_ok = false;
        UpdateOutcome::Relocalized
    }

    /// The EKF correction with H = [H_r at 0, H_l at `lm` (absent for a fixed tag)].
    ///
    /// S comes from the six rows of T = P Hᵀ at H's blocks; one O(n) pass then builds
    /// B = T L⁻ᵀ (S = L Lᵀ) row by row straight from P's lower triangle, and the one
    /// O(n²) pass is P ← P − B Bᵀ on the lower triangle ([`downdate`]).
    fn correct(
        &mut self,
        z: &Pose2,
        r: &Matrix3<f64>,
        lens: &Vector3<f64>,
        tag: &Pose2,
        lm: Option<usize>,
    ) -> UpdateOutcome {
        let n = self.dim();
        let robot = Pose2 {
            x: self.state.x[0],
            y: self.state.x[1],
            yaw: self.state.x[2],
        };
        let pred = measurement::predict(&robot, tag);
        // With the range and lateral scales, h_x = (1 + κ) h_x(robot, tag) and
        // h_y = (1 + λ) h_y(robot, tag): the pose and tag blocks' x and y rows scale
        // by 1 + κ and 1 + λ, κ's column is (h_x, 0, 0) and λ's (0, h_y, 0). The lens
        // adds μ times the measurement's own sensitivity, μ's column.
        let (f, g) = self.scale_factors();
        let fd = Matrix3::from_diagonal(&Vector3::new(f, g, 1.0));
        let hz = Vector3::new(f * pred.h[0], g * pred.h[1], pred.h[2]) + lens * self.lens_error();
        let y = measurement::innovation(z, &hz);
        let [kappa, lambda, mu] = self.scales;
        let h = Blocks {
            hr: fd * pred.h_robot,
            hl: fd * pred.h_tag,
            lm,
            hs: [
                kappa.map_or([0.0; 3], |_| [pred.h[0], 0.0, 0.0]),
                lambda.map_or([0.0; 3], |_| [0.0, pred.h[1], 0.0]),
                mu.map_or([0.0; 3], |_| [lens.x, lens.y, lens.z]),
            ],
            ks: self.scales,
        };
        let p = self.state.p.as_slice();
        // S = H T + R, from the rows of T at H's non-zero columns only.
        let mut s = *r;
        let blocks = [(0, &h.hr), (lm.unwrap_or(0), &h.hl)];
        let used = if lm.is_some() { 2 } else { 1 };
        for (off, hb) in &blocks[..used] {
            for k in 0..POSE_DIM {
                let t = h.row_at(p, n, off + k);
                for c in 0..POSE_DIM {
                    for (a, ta) in t.iter().enumerate() {
                        s[(c, a)] += hb[(c, k)] * ta;
                    }
                }
            }
        }
        for (k, hs) in h.ks.iter().zip(h.hs) {
            if let Some(k) = *k {
                let t = h.row_at(p, n, k);
                for (c, hc) in hs.iter().enumerate() {
                    for (a, ta) in t.iter().enumerate() {
                        s[(c, a)] += hc * ta;
                    }
                }
            }
        }
        let s = (s + s.transpose()) * 0.5;
        let l = match s.cholesky() {
            Some(ch) => ch.l(),
            None => return rejected(RejectReason::NotPositiveDefinite),
        };
        if l.iter().any(|v| !v.is_finite()) {
            return rejected(RejectReason::NonFinite);
        }
        // u = L⁻¹ y, so yᵀ S⁻¹ y = |u|².
        let u0 = y[0] / l[(0, 0)];
        let u1 = (y[1] - l[(1, 0)] * u0) / l[(1, 1)];
        let u2 = (y[2] - l[(2, 0)] * u0 - l[(2, 1)] * u1) / l[(2, 2)];
        let d2 = u0 * u0 + u1 * u1 + u2 * u2;
        if !d2.is_finite() {
            return rejected(RejectReason::NonFinite);
        }
        if d2 > self.gate_chi2 {
            return UpdateOutcome::Gated { d2 };
        }
        // B = T L⁻ᵀ, so K S Kᵀ = B Bᵀ and K y = B u.
        let solve = LowerSolve {
            i00: 1.0 / l[(0, 0)],
            i11: 1.0 / l[(1, 1)],
            i22: 1.0 / l[(2, 2)],
            l10: l[(1, 0)],
            l20: l[(2, 0)],
            l21: l[(2, 1)],
        };
        if !self.diag_ok {
            self.diag.clear();
            self.diag.extend(p.iter().step_by(n + 1));
            self.diag_ok = true;
        }
        self.b.resize(POSE_DIM * n, 0.0);
        self.diag_next.resize(n, 0.0);
        let out = BRows {
            b: &mut self.b,
            diag: &self.diag,
            next: &mut self.diag_next,
            solve: &solve,
            gather: &mut self.gather,
            ok: true,
        };
        // The state stays untouched if the update would make a variance non-positive.
        if !fill_b(p, n, self.state.rdim, &h, out) {
            return rejected(RejectReason::WouldLosePositiveDefiniteness);
        }
        let (b0, rest) = self.b.split_at(n);
        let (b1, b2) = rest.split_at(n);
        downdate(self.state.p.as_mut_slice(), n, b0, b1, b2);
        let rows = b0.iter().zip(b1).zip(b2);
        for (x, ((r0, r1), r2)) in self.state.x.iter_mut().zip(rows) {
            *x += r0 * u0 + r1 * u1 + r2 * u2;
        }
        // The yaws: the robot's, then every tag's.
        let rdim = self.state.rdim;
        self.state.x[2] = wrap_fast(self.state.x[2]);
        for yaw in self.state.x[rdim..].iter_mut().skip(2).step_by(POSE_DIM) {
            *yaw = wrap_fast(*yaw);
        }
        // The downdate subtracted exactly what `fill_b` did from each diagonal entry.
        std::mem::swap(&mut self.diag, &mut self.diag_next);
        UpdateOutcome::Applied { nis: d2 }
    }

    /// The cached diagonal, when valid (tests check it against P).
    #[cfg(test)]
    fn cached_diagonal(&self) -> Option<&[f64]> {
        self.diag_ok.then_some(&self.diag[..])
    }

    /// A tag with a prior seen for the first time (SLAM): it enters the state at its
    /// prior pose with the prior covariance and no correlation (nothing has
    /// observed it yet, exactly as if it had been in the state from the start), and
    /// the measurement is then fused as a correction. That is what ties the robot and
    /// the map to the room's frame rather than to where the robot was put down. A
    /// gated or refused measurement takes the tag out again: the state is as before.
    fn first_sight_of_surveyed(
        &mut self,
        id: u32,
        tag: &Pose2,
        cov: &Matrix3<f64>,
        rel: &Pose2,
        r: &Matrix3<f64>,
        lens: &Vector3<f64>,
    ) -> UpdateOutcome {
        let n = self.dim();
        let m = n + POSE_DIM;
        self.state.p.resize_mut(m, m, 0.0);
        for a in 0..POSE_DIM {
            for b in 0..POSE_DIM {
                self.state.p[(n + a, n + b)] = cov[(a, b)];
            }
        }
        if self.diag_ok {
            self.diag
                .extend_from_slice(&[cov[(0, 0)], cov[(1, 1)], cov[(2, 2)]]);
        }
        self.state.x.extend_from_slice(&[tag.x, tag.y, tag.yaw]);
        self.state.ids.push(id);
        let out = self.correct(rel, r, lens, tag, Some(n));
        if !out.changed_state() {
            self.state.p.resize_mut(n, n, 0.0);
            self.state.x.truncate(n);
            self.state.ids.pop();
            self.diag.truncate(n);
        }
        out
    }

    /// Add a tag at robot ⊕ rel with P_ll = G_r P_rr G_rᵀ + G_z R G_zᵀ and the
    /// cross-covariances P_l· = G_r P_r· (with the robot and every other tag).
    fn initialize(
        &mut self,
        id: u32,
        rel: &Pose2,
        r: &Matrix3<f64>,
        lens: &Vector3<f64>,
    ) -> UpdateOutcome {
        let (rel, r) = self.descaled(rel, r, lens);
        let (rel, r) = (&rel, &r); // the rest reads them by reference, as passed in
        let robot = Pose2 {
            x: self.state.x[0],
            y: self.state.x[1],
            yaw: self.state.x[2],
        };
        let placed = measurement::place(&robot, rel);
        let n = self.dim();
        let m = n + POSE_DIM;
        let gr = placed.g_robot;
        let prr = block(self.state.p.as_slice(), n, 0);
        let pll = gr * prr * gr.transpose() + placed.g_meas * r * placed.g_meas.transpose();
        let pll = (pll + pll.transpose()) * 0.5;
        if pll.iter().any(|v| !v.is_finite()) {
            return rejected(RejectReason::NonFinite);
        }
        self.state.p.resize_mut(m, m, 0.0);
        let data = self.state.p.as_mut_slice();
        // New rows P[n + a, j] = (G_r P[0..3, j])_a for every old column j; P[0..3, j]
        // read from the lower triangle (row j of the robot columns, or the robot block).
        for j in 0..n {
            let c = if j < POSE_DIM {
                block_column(&prr, j)
            } else {
                Vector3::new(data[j], data[m + j], data[2 * m + j])
            };
            let v = gr * c;
            for a in 0..POSE_DIM {
                data[j * m + n + a] = v[a];
            }
        }
        for b in 0..POSE_DIM {
            for a in 0..POSE_DIM {
                data[(n + b) * m + n + a] = pll[(a, b)];
            }
        }
        if self.diag_ok {
            for a in 0..POSE_DIM {
                self.diag.push(data[(n + a) * m + n + a]);
            }
        }
        self.state
            .x
            .extend_from_slice(&[placed.tag.x, placed.tag.y, placed.tag.yaw]);
        self.state.ids.push(id);
        UpdateOutcome::Initialized
    }
}

/// The covariance the filter uses for `m`, or the refusal of an unusable one.
fn usable_covariance(m: &TagMeasurement) -> Result<Matrix3<f64>, UpdateOutcome> {
    let r = match measurement::effective_covariance(&m.rel, &m.cov) {
        Ok(r) => r,
        Err(Invalid::NonFinite) => return Err(rejected(RejectReason::NonFinite)),
        Err(Invalid::NotPositiveDefinite) => {
            return Err(rejected(RejectReason::NotPositiveDefinite))
        }
    };
    if r.diagonal().amax() > MAX_MEASUREMENT_VARIANCE {
        return Err(rejected(RejectReason::CovarianceTooLarge));
    }
    // The lens sensitivity enters the prediction and the inversions: a NaN there
    // would reach the state through a new tag's placement.
    if !m.lens.iter().all(|v| v.is_finite()) {
        return Err(rejected(RejectReason::NonFinite));
    }
    Ok(r)
}

/// The robot pose at which a tag at `tag` is seen at `rel` (in `base_link`):
/// tag ⊕ rel⁻¹.
pub(crate) fn robot_from_tag(tag: &Pose2, rel: &Pose2) -> Pose2 {
    robot_from_tag_jacobians(tag, rel).0
}

/// [`robot_from_tag`] with its Jacobians in the tag's pose and in `rel`.
pub fn robot_from_tag_jacobians(tag: &Pose2, rel: &Pose2) -> (Pose2, Matrix3<f64>, Matrix3<f64>) {
    let (dx, dy, dth) = (rel.x, rel.y, rel.yaw);
    let phi = tag.yaw - dth;
    let (s, c) = phi.sin_cos();
    let robot = Pose2::new(
        tag.x - c * dx + s * dy,
        tag.y - s * dx - c * dy,
        wrap_angle(phi),
    );
    let g_tag = Matrix3::new(
        1.0,
        0.0,
        s * dx + c * dy,
        0.0,
        1.0,
        -c * dx + s * dy,
        0.0,
        0.0,
        1.0,
    );
    let g_meas = Matrix3::new(
        -c,
        s,
        -(s * dx + c * dy),
        -s,
        -c,
        c * dx - s * dy,
        0.0,
        0.0,
        -1.0,
    );
    (robot, g_tag, g_meas)
}

/// H's non-zero blocks: ∂h/∂robot at the robot pose, ∂h/∂tag at `lm`, and ∂h/∂κ,
/// ∂h/∂λ (the x row and the y row only) and ∂h/∂μ (one column each) at `ks`.
struct Blocks {
    /// ∂h/∂robot (columns 0..3).
    hr: Matrix3<f64>,
    /// ∂h/∂tag (columns lm..lm + 3).
    hl: Matrix3<f64>,
    /// Offset of the tag's block; `None` for a fixed tag (not in the state).
    lm: Option<usize>,
    /// The columns ∂h/∂κ = (h_x, 0, 0), ∂h/∂λ = (0, h_y, 0) and ∂h/∂μ (the
    /// measurement's lens sensitivity), each zero without its state.
    hs: [[f64; 3]; 3],
    /// Indices of [κ, λ, μ], when estimated.
    ks: [Option<usize>; 3],
}

impl Blocks {
    /// Row of T = P Hᵀ from the robot columns `pr` = P[i, 0..3] and the tag columns
    /// `pl` = P[i, lm..lm + 3] of that row (zero for a fixed tag). Uses the structure
    /// of the tag measurement's Jacobians (tested in `measurement`): H_l = Rᵀ ⊕ 1 and
    /// H_r = [−Rᵀ ⊕ −1 | (dy, −dx) in column 2], so
    /// t = (Rᵀ (pl − pr)_xy + pr_yaw (dy, −dx), pl_yaw − pr_yaw): 13 flops, not 33.
    /// `pk` = (P[i, κ], P[i, λ], P[i, μ]) adds the camera states' columns (zero
    /// without them). The scales multiply both blocks' x and y rows alike, so the
    /// structure holds.
    #[inline(always)]
    fn row(&self, pr: [f64; 3], pl: [f64; 3], pk: [f64; 3]) -> [f64; 3] {
        let (hr, hl, hs) = (&self.hr, &self.hl, &self.hs);
        let e0 = pl[0] - pr[0];
        let e1 = pl[1] - pr[1];
        let cam = |row: usize| hs[0][row] * pk[0] + hs[1][row] * pk[1] + hs[2][row] * pk[2];
        [
            hl[(0, 0)] * e0 + hl[(0, 1)] * e1 + hr[(0, 2)] * pr[2] + cam(0),
            hl[(1, 0)] * e0 + hl[(1, 1)] * e1 + hr[(1, 2)] * pr[2] + cam(1),
            pl[2] - pr[2] + cam(2),
        ]
    }

    /// Row `i` of T for any `i`, each entry read from P's lower triangle (the slow
    /// path for the rows inside H's blocks and the robot block).
    fn row_at(&self, p: &[f64], n: usize, i: usize) -> [f64; 3] {
        let at = |j: usize| if i >= j { p[j * n + i] } else { p[i * n + j] };
        let pr = [at(0), at(1), at(2)];
        let pl = match self.lm {
            Some(o) => [at(o), at(o + 1), at(o + 2)],
            None => [0.0; 3],
        };
        let pk = self.ks.map(|k| k.map_or(0.0, at));
        self.row(pr, pl, pk)
    }
}

/// Forward substitution with the Cholesky factor L of S: v = L⁻¹ t (a row of
/// B = T L⁻ᵀ is L⁻¹ applied to the same row of T).
struct LowerSolve {
    /// 1 / L[0, 0].
    i00: f64,
    /// 1 / L[1, 1].
    i11: f64,
    /// 1 / L[2, 2].
    i22: f64,
    /// L[1, 0].
    l10: f64,
    /// L[2, 0].
    l20: f64,
    /// L[2, 1].
    l21: f64,
}

impl LowerSolve {
    #[inline(always)]
    fn solve(&self, t: [f64; 3]) -> [f64; 3] {
        let v0 = t[0] * self.i00;
        let v1 = (t[1] - self.l10 * v0) * self.i11;
        let v2 = (t[2] - self.l20 * v0 - self.l21 * v1) * self.i22;
        [v0, v1, v2]
    }
}

/// B = P Hᵀ L⁻ᵀ (n x 3, column-major in `b`) in one pass over the rows, reading P's
/// lower triangle where it lies: P[i, 0..3] down the robot columns, and P[i, lm..]
/// along row i of column i above the tag's block (three adjacent entries) or down
/// the tag's columns below it. Only the six rows inside H's blocks take the slow path.
/// The same pass computes the new diagonal P[i, i] − |B[i, ·]|²: false if an entry
/// would not be positive (or is NaN).
fn fill_b(p: &[f64], n: usize, rdim: usize, h: &Blocks, mut out: BRows) -> bool {
    let (r0, rest) = p.split_at(n);
    let (r1, rest) = rest.split_at(n);
    let r2 = &rest[..n];
    // P[i, κ], P[i, λ] and P[i, μ] below the robot block lie down their columns; without
    // one any column does (its factor is zero).
    let column = |i: Option<usize>| i.map_or(r0, |k| &p[k * n..(k + 1) * n]);
    let kc = h.ks.map(column);
    // The robot block (pose, β, κ): the slow path, whatever lies where.
    for i in 0..rdim {
        out.put(i, h.row_at(p, n, i));
    }
    match h.lm {
        None => {
            for i in rdim..n {
                out.put(
                    i,
                    h.row(
                        [r0[i], r1[i], r2[i]],
                        [0.0; 3],
                        [kc[0][i], kc[1][i], kc[2][i]],
                    ),
                );
            }
        }
        Some(o) => {
            // Above the tag's block P[i, o..o + 3] lies along row i: gather those
            // triples into contiguous columns, then both runs go through the same
            // vectorised loop.
            let mut g = std::mem::take(out.gather);
            g.clear();
            g.resize(POSE_DIM * o, 0.0);
            let (g0, rest) = g.split_at_mut(o);
            let (g1, g2) = rest.split_at_mut(o);
            for i in rdim..o {
                let c = &p[i * n + o..i * n + o + POSE_DIM];
                (g0[i], g1[i], g2[i]) = (c[0], c[1], c[2]);
            }
            let gl = [&g[..o], &g[o..2 * o], &g[2 * o..3 * o]];
            out.run(h, rdim..o, [r0, r1, r2], gl, kc);
            *out.gather = g;
            for i in o..o + POSE_DIM {
                out.put(i, h.row_at(p, n, i));
            }
            let (l0, rest) = p[o * n..].split_at(n);
            let (l1, rest) = rest.split_at(n);
            out.run(h, o + POSE_DIM..n, [r0, r1, r2], [l0, l1, &rest[..n]], kc);
        }
    }
    out.ok
}

/// Where [`fill_b`] writes: B, the new diagonal, and the check so far.
struct BRows<'a> {
    /// B (n x 3, column-major).
    b: &'a mut [f64],
    /// P's diagonal before the update.
    diag: &'a [f64],
    /// P's diagonal after it.
    next: &'a mut [f64],
    /// The forward substitution with S's factor.
    solve: &'a LowerSolve,
    /// Scratch for the tag columns above the tag's block (3 x lm).
    gather: &'a mut Vec<f64>,
    /// False once a new diagonal entry would not be positive.
    ok: bool,
}

impl BRows<'_> {
    /// Row `i` of B from row `i` of T, the new diagonal entry
    /// P[i, i] − |B[i, ·]|² (in the order the downdate subtracts it), and its check.
    #[inline(always)]
    fn put(&mut self, i: usize, t: [f64; 3]) {
        let [v0, v1, v2] = self.solve.solve(t);
        let n = self.next.len();
        self.b[i] = v0;
        self.b[n + i] = v1;
        self.b[2 * n + i] = v2;
        let d = self.diag[i] - (v0 * v0 + v1 * v1 + v2 * v2);
        self.next[i] = d;
        // Also false for NaN; an infinite shrink makes `d` -inf.
        self.ok &= d > 0.0;
    }

    /// Rows `rows` of B, with `r`, `l` and `k` the robot, tag and (κ, λ) columns of
    /// P indexed by row (entries outside `rows` are not read).
    fn run(
        &mut self,
        h: &Blocks,
        rows: std::ops::Range<usize>,
        r: [&[f64]; 3],
        l: [&[f64]; 3],
        k: [&[f64]; 3],
    ) {
        let n = self.next.len();
        let rg = rows.clone();
        let (b0, rest) = self.b.split_at_mut(n);
        let (b1, b2) = rest.split_at_mut(n);
        let bad = b_run(
            r.map(|c| &c[rg.clone()]),
            l.map(|c| &c[rg.clone()]),
            k.map(|c| &c[rg.clone()]),
            &mut b0[rg.clone()],
            &mut b1[rg.clone()],
            &mut b2[rg.clone()],
            &self.diag[rg.clone()],
            &mut self.next[rows],
            h,
            self.solve,
        );
        self.ok &= bad == 0;
    }
}

/// The bulk of [`fill_b`]: B's rows and the new diagonal over a run of rows whose
/// robot and tag columns are contiguous. Returns how many new diagonal entries are
/// not positive (or NaN). Not inlined, so the slices arrive as distinct arguments
/// and the loop vectorises without run-time aliasing checks (each `&mut` its own
/// parameter: inside an array it would carry no `noalias`). Compiled for the
/// baseline and for AVX2 like [`downdate`], without FMA.
#[multiversion::multiversion(targets("x86_64+avx+avx2"))]
#[allow(clippy::too_many_arguments)]
fn b_run(
    r: [&[f64]; 3],
    l: [&[f64]; 3],
    k: [&[f64]; 3],
    b0: &mut [f64],
    b1: &mut [f64],
    b2: &mut [f64],
    diag: &[f64],
    next: &mut [f64],
    h: &Blocks,
    solve: &LowerSolve,
) -> usize {
    let len = next.len();
    let (b0, b1, b2, diag) = (&mut b0[..len], &mut b1[..len], &mut b2[..len], &diag[..len]);
    let (r0, r1, r2) = (&r[0][..len], &r[1][..len], &r[2][..len]);
    let (l0, l1, l2) = (&l[0][..len], &l[1][..len], &l[2][..len]);
    let (k0, k1, k2) = (&k[0][..len], &k[1][..len], &k[2][..len]);
    let mut bad = 0;
    for i in 0..len {
        let t = h.row(
            [r0[i], r1[i], r2[i]],
            [l0[i], l1[i], l2[i]],
            [k0[i], k1[i], k2[i]],
        );
        let [v0, v1, v2] = solve.solve(t);
        b0[i] = v0;
        b1[i] = v1;
        b2[i] = v2;
        let d = diag[i] - (v0 * v0 + v1 * v1 + v2 * v2);
        next[i] = d;
        bad += usize::from(d.is_nan() || d <= 0.0);
    }
    bad
}

/// The robot-landmark rows of the pose columns in the augmented predict:
/// P[j, pose] ← F_pose P[j, pose] + ∂pose/∂β P[j, β], one pass reading each row's
/// seven β entries once. Not inlined, so the slices arrive as distinct arguments and
/// the loop vectorises.
#[inline(never)]
fn predict_rows(
    pose: [&mut [f64]; 3],
    beta: [&[f64]; BIAS_DIM],
    f2: [f64; 2],
    fb: &SMatrix<f64, 3, BIAS_DIM>,
) {
    let [c0, c1, c2] = pose;
    let len = c0.len();
    let (c1, c2) = (&mut c1[..len], &mut c2[..len]);
    let [b0, b1, b2, b3, b4, b5, b6] = beta.map(|s| &s[..len]);
    let g: [[f64; BIAS_DIM]; 3] = std::array::from_fn(|a| std::array::from_fn(|k| fb[(a, k)]));
    for i in 0..len {
        let b = [b0[i], b1[i], b2[i], b3[i], b4[i], b5[i], b6[i]];
        let dot = |r: &[f64; BIAS_DIM]| {
            r[0] * b[0]
                + r[1] * b[1]
                + r[2] * b[2]
                + r[3] * b[3]
                + r[4] * b[4]
                + r[5] * b[5]
                + r[6] * b[6]
        };
        let yaw = c2[i];
        c0[i] += f2[0] * yaw + dot(&g[0]);
        c1[i] += f2[1] * yaw + dot(&g[1]);
        c2[i] = yaw + dot(&g[2]);
    }
}

/// Columns of P updated together by [`downdate`].
const DOWNDATE_COLS: usize = 4;

/// P ← P − B Bᵀ on the lower triangle of the column-major n x n `data`, with
/// B = [b0 b1 b2] (n x 3). Four columns at a time: one pass down B's rows feeds all
/// four, so each row of B is loaded once per four columns instead of once per
/// column. Each P entry is read and written once. A block's pass starts at its first
/// column's diagonal, so it also rewrites the six entries above the diagonal inside
/// the block's 4 x 4 diagonal square: P's upper triangle is not maintained, and one
/// uniform loop beats a scalar triangle per block.
///
/// Compiled twice, for the x86-64 baseline (2-wide SSE2) and for AVX2 (4-wide), and
/// chosen once per call at run time; the block loop lives inside, so the dispatch,
/// the call and the broadcast of each block's constants are paid once per update, not
/// once per block (docs/benchmarks.md has the cost). No FMA: the AVX2 path does
/// the same multiplies and adds in the same order, so every machine computes the
/// same bits (replay and the determinism tests rely on it).
#[multiversion::multiversion(targets("x86_64+avx+avx2"))]
fn downdate(data: &mut [f64], n: usize, b0: &[f64], b1: &[f64], b2: &[f64]) {
    let mut blocks = data.chunks_exact_mut(DOWNDATE_COLS * n);
    let mut j = 0;
    for block in &mut blocks {
        let (p0, rest) = block.split_at_mut(n);
        let (p1, rest) = rest.split_at_mut(n);
        let (p2, p3) = rest.split_at_mut(n);
        let c = [
            [b0[j], b1[j], b2[j]],
            [b0[j + 1], b1[j + 1], b2[j + 1]],
            [b0[j + 2], b1[j + 2], b2[j + 2]],
            [b0[j + 3], b1[j + 3], b2[j + 3]],
        ];
        downdate4(
            &mut p0[j..],
            &mut p1[j..],
            &mut p2[j..],
            &mut p3[j..],
            [&b0[j..], &b1[j..], &b2[j..]],
            &c,
        );
        j += DOWNDATE_COLS;
    }
    for col in blocks.into_remainder().chunks_exact_mut(n) {
        let c = [b0[j], b1[j], b2[j]];
        let rows = b0[j..].iter().zip(&b1[j..]).zip(&b2[j..]);
        for (v, ((x0, x1), x2)) in col[j..].iter_mut().zip(rows) {
            *v -= x0 * c[0] + x1 * c[1] + x2 * c[2];
        }
        j += 1;
    }
}

/// The body of a [`downdate`] block: `p_k[i] -= b[·][i] · c[k]` for every row i.
/// Each column is its own `&mut` parameter, so when this is inlined LLVM keeps their
/// `noalias` as scope metadata and vectorises without run-time overlap tests (inside
/// an array argument the references carry no `noalias`, and LLVM then emitted 28
/// overlap tests per block).
#[inline(always)]
fn downdate4(
    p0: &mut [f64],
    p1: &mut [f64],
    p2: &mut [f64],
    p3: &mut [f64],
    b: [&[f64]; 3],
    c: &[[f64; 3]; 4],
) {
    let len = b[0].len();
    let (x0s, x1s, x2s) = (b[0], &b[1][..len], &b[2][..len]);
    let (p0, p1, p2, p3) = (
        &mut p0[..len],
        &mut p1[..len],
        &mut p2[..len],
        &mut p3[..len],
    );
    for i in 0..len {
        let (x0, x1, x2) = (x0s[i], x1s[i], x2s[i]);
        p0[i] -= x0 * c[0][0] + x1 * c[0][1] + x2 * c[0][2];
        p1[i] -= x0 * c[1][0] + x1 * c[1][1] + x2 * c[1][2];
        p2[i] -= x0 * c[2][0] + x1 * c[2][1] + x2 * c[2][2];
        p3[i] -= x0 * c[3][0] + x1 * c[3][1] + x2 * c[3][2];
    }
}

/// Column `j` of a 3x3 matrix.
fn block_column(m: &Matrix3<f64>, j: usize) -> Vector3<f64> {
    Vector3::new(m[(0, j)], m[(1, j)], m[(2, j)])
}

/// `wrap_angle` for values that are usually already in range: the check is much
/// cheaper than the floating-point remainder, and an in-range angle stays bit-exact.
fn wrap_fast(a: f64) -> f64 {
    if a > -std::f64::consts::PI && a <= std::f64::consts::PI {
        a
    } else {
        wrap_angle(a)
    }
}

fn rejected(reason: RejectReason) -> UpdateOutcome {
    UpdateOutcome::Rejected { reason }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::TagPlacement;
    use nalgebra::Vector2;
    use std::f64::consts::FRAC_PI_2;

    fn meas(id: u32, x: f64, y: f64, yaw: f64, var: f64) -> TagMeasurement {
        TagMeasurement {
            id,
            rel: Pose2::new(x, y, yaw),
            cov: Matrix3::from_diagonal_element(var),
            lens: nalgebra::Vector3::zeros(),
        }
    }

    /// The filter without the twist-error and camera-scale states (these tests count
    /// state entries).
    fn base_params() -> EkfParams {
        EkfParams {
            twist_bias: None,
            range_scale: None,
            lateral_scale: None,
            lens_k1: None,
            ..EkfParams::default()
        }
    }

    fn world() -> World {
        World {
            width: 3.0,
            height: 3.0,
            obstacles: vec![],
            tags: vec![
                TagPlacement {
                    id: 4,
                    pose: Pose2::new(2.0, 0.0, 3.0),
                    size: 0.16,
                    height: 0.1,
                },
                TagPlacement {
                    id: 9,
                    pose: Pose2::new(0.0, 2.0, 0.0),
                    size: 0.16,
                    height: 0.1,
                },
            ],
        }
    }

    fn is_spd(p: &DMatrix<f64>) -> bool {
        p == &p.transpose() && p.clone().cholesky().is_some()
    }

    #[test]
    fn slam_initializes_then_updates_and_shrinks_covariance() {
        let mut ekf = Ekf::new(&base_params(), &world(), Pose2::identity()).unwrap();
        assert_eq!(
            ekf.update(&meas(3, 1.0, 0.5, 3.0, 1e-4)),
            UpdateOutcome::Initialized
        );
        assert_eq!(ekf.dim(), 6);
        let lm = ekf.landmark(3).unwrap();
        assert!((lm.pose.x - 1.0).abs() < 1e-12 && (lm.pose.y - 0.5).abs() < 1e-12);
        // The tag inherits the robot's uncertainty: its covariance exceeds R and is
        // correlated with the robot.
        assert!(lm.cov[(0, 0)] > 1e-4);
        assert!(ekf.covariance()[(0, 3)] > 0.0);
        ekf.predict(0.5, &Twist::new(0.2, 0.0, 0.1)).unwrap();
        let before = ekf.pose().cov.trace();
        match ekf.update(&meas(3, 0.9, 0.45, 2.95, 1e-4)) {
            UpdateOutcome::Applied { nis } => assert!(nis >= 0.0),
            o => panic!("{o:?}"),
        }
        assert!(ekf.pose().cov.trace() < before);
        assert!(is_spd(&ekf.covariance()));
    }

    #[test]
    fn bad_measurements_never_touch_the_state() {
        let mut ekf = Ekf::new(&base_params(), &world(), Pose2::identity()).unwrap();
        ekf.update(&meas(3, 1.0, 0.5, 3.0, 1e-4));
        let before = (ekf.mean().to_vec(), ekf.covariance());
        let nan = meas(3, f64::NAN, 0.5, 3.0, 1e-4);
        let inf = meas(3, 1.0, 0.5, 3.0, f64::INFINITY);
        let neg = meas(3, 1.0, 0.5, 3.0, -1e-4);
        let huge = meas(3, 1.0, 0.5, 3.0, 1e9);
        let far = meas(3, 5.0, 0.5, 3.0, 1e-6);
        let nf = RejectReason::NonFinite;
        assert_eq!(ekf.update(&nan), rejected(nf));
        assert_eq!(ekf.update(&inf), rejected(nf));
        assert_eq!(
            ekf.update(&neg),
            rejected(RejectReason::NotPositiveDefinite)
        );
        assert_eq!(
            ekf.update(&huge),
            rejected(RejectReason::CovarianceTooLarge)
        );
        assert!(matches!(ekf.update(&far), UpdateOutcome::Gated { d2 } if d2 > 16.0));
        assert_eq!((ekf.mean().to_vec(), ekf.covariance()), before);
        assert!(ekf.predict(-0.1, &Twist::default()).is_err());
        assert!(ekf.predict(0.1, &Twist::new(f64::NAN, 0.0, 0.0)).is_err());
        assert_eq!((ekf.mean().to_vec(), ekf.covariance()), before);
    }

    #[test]
    fn localization_prior_and_fixed() {
        let mut params = EkfParams {
            landmarks: LandmarkMode::Localization,
            ..base_params()
        };
        let start = Pose2::new(1.0, 1.0, 0.0);
        let mut ekf = Ekf::new(&params, &world(), start).unwrap();
        assert_eq!(ekf.dim(), 9);
        assert_eq!(ekf.landmark_ids(), &[4, 9]);
        assert_eq!(
            ekf.update(&meas(7, 1.0, 0.0, 0.0, 1e-4)),
            rejected(RejectReason::UnknownTag { id: 7 })
        );
        // Tag 4 at (2, 0) seen from (1, 1, 0): rel (1, -1, 3).
        assert!(matches!(
            ekf.update(&meas(4, 1.0, -1.0, 3.0, 1e-4)),
            UpdateOutcome::Applied { .. }
        ));

        params.landmark_prior = LandmarkPrior::Fixed;
        let mut ekf = Ekf::new(&params, &world(), start).unwrap();
        assert_eq!(ekf.dim(), 3);
        assert!(ekf.landmark(9).unwrap().fixed);
        ekf.predict(1.0, &Twist::new(0.0, 0.0, 0.0)).unwrap();
        let before = ekf.pose().cov;
        // Seen 2 cm off in x: the robot moves back towards the consistent pose.
        assert!(matches!(
            ekf.update(&meas(4, 0.98, -1.0, 3.0, 1e-4)),
            UpdateOutcome::Applied { .. }
        ));
        assert!(ekf.pose().pose.x > 1.0 && ekf.pose().cov[(0, 0)] < before[(0, 0)]);
        assert_eq!(ekf.landmark(4).unwrap().pose, Pose2::new(2.0, 0.0, 3.0));
    }

    /// The measurement of `tag` from `robot` (exact).
    fn seen(id: u32, robot: &Pose2, tag: &Pose2, var: f64) -> TagMeasurement {
        let h = measurement::predict(robot, tag).h;
        meas(id, h[0], h[1], h[2], var)
    }

    #[test]
    fn slam_first_fix_on_a_surveyed_tag_puts_the_robot_in_the_room() {
        // Put down 5 cm and 5 degrees off the plan's start, which the filter starts at.
        let start = Pose2::new(1.0, 1.0, 0.0);
        let truth = Pose2::new(1.04, 0.97, 0.087);
        let w = world();
        let mut ekf = Ekf::new(&base_params(), &w, start).unwrap();
        assert_eq!(ekf.dim(), 3, "surveyed tags enter at their first sight");
        let before = ekf.pose().position_sigma();
        for t in &w.tags {
            let o = ekf.update(&seen(t.id, &truth, &t.pose, 1e-6));
            assert!(matches!(o, UpdateOutcome::Applied { .. }), "{o:?}");
        }
        assert_eq!(ekf.landmark_ids(), &[4, 9]);
        // One look at each, linearised 5 degrees off: within a few millimetres.
        let p = ekf.pose();
        let err = (p.pose.translation() - truth.translation()).norm();
        assert!(err < 5e-3, "{err} m from the truth");
        assert!((p.pose.yaw - truth.yaw).abs() < 5e-3, "{}", p.pose.yaw);
        assert!(p.position_sigma() < 0.4 * before, "{}", p.position_sigma());
        // The map stays at the survey (exact here): the robot moved, not the tags.
        for t in &w.tags {
            let lm = ekf.landmark(t.id).unwrap();
            assert!((lm.pose.translation() - t.pose.translation()).norm() < 5e-3);
            assert!(!lm.fixed);
        }
        assert!(is_spd(&ekf.covariance()));
        // A tag not in the survey is still placed from the robot.
        assert_eq!(
            ekf.update(&meas(3, 1.0, 0.5, 3.0, 1e-4)),
            UpdateOutcome::Initialized
        );
        assert_eq!(ekf.dim(), 12);
    }

    #[test]
    fn a_tag_s_survey_is_tight_across_its_face_and_loose_along_it() {
        let sigma = [0.005, 0.02, 0.035];
        // Facing +x (on the x = 0 wall): x is across, y along.
        let c = survey_covariance(&Pose2::new(0.0, 1.0, 0.0), sigma);
        assert!((c[(0, 0)] - 0.005f64.powi(2)).abs() < 1e-15);
        assert!((c[(1, 1)] - 0.02f64.powi(2)).abs() < 1e-15);
        assert!(c[(0, 1)].abs() < 1e-15 && (c[(2, 2)] - 0.035f64.powi(2)).abs() < 1e-15);
        // Facing -y (on the top wall): y is across.
        let c = survey_covariance(&Pose2::new(1.0, 3.0, -FRAC_PI_2), sigma);
        assert!((c[(1, 1)] - 0.005f64.powi(2)).abs() < 1e-12);
        assert!((c[(0, 0)] - 0.02f64.powi(2)).abs() < 1e-12);
        // On a rotated obstacle face: the variance along the normal is the across one.
        let yaw = 0.6f64;
        let c = survey_covariance(&Pose2::new(1.0, 1.0, yaw), sigma);
        let n = Vector2::new(yaw.cos(), yaw.sin());
        let xy = c.fixed_view::<2, 2>(0, 0);
        assert!((n.dot(&(xy * n)) - 0.005f64.powi(2)).abs() < 1e-12);
        assert!(is_spd(&DMatrix::from_column_slice(3, 3, c.as_slice())));
    }

    #[test]
    fn a_first_sight_of_a_wall_tag_knows_the_wall_better_than_where_along_it() {
        // The robot put down 10 cm off (its start prior), seeing only the x = 0 wall's
        // tag: its distance to that wall comes out to the tag's across-face sigma and
        // the measurement, its place along the wall only to the tape's 2 cm.
        let w = World {
            tags: vec![TagPlacement {
                id: 9,
                pose: Pose2::new(0.0, 2.0, 0.0),
                size: 0.16,
                height: 0.1,
            }],
            ..world()
        };
        let truth = Pose2::new(1.0, 2.0, std::f64::consts::PI);
        let mut ekf = Ekf::new(&base_params(), &w, truth).unwrap();
        let o = ekf.update(&seen(9, &truth, &w.tags[0].pose, 1e-6));
        assert!(matches!(o, UpdateOutcome::Applied { .. }), "{o:?}");
        let cov = ekf.pose().cov;
        let (sx, sy) = (cov[(0, 0)].sqrt(), cov[(1, 1)].sqrt());
        assert!(sx < 0.008, "across the wall {sx} m");
        assert!(sy > 0.015, "along the wall {sy} m");
    }

    #[test]
    fn an_adopted_map_replaces_the_survey_and_enters_at_first_sight() {
        let w = world();
        let truth = Pose2::new(1.0, 1.0, 0.0);
        let tight = Matrix3::from_diagonal_element(1e-6);
        // Tag 4 mapped 1 cm off its survey by a run before; tag 7 found by it.
        let t4 = Pose2::new(2.0, 0.01, 3.0);
        let t7 = Pose2::new(3.0, 1.5, 3.1);
        let mut ekf = Ekf::new(&base_params(), &w, truth).unwrap();
        assert_eq!(ekf.adopt_map(&[(4, t4, tight), (7, t7, tight)]).unwrap(), 2);
        assert_eq!(ekf.dim(), 3, "priors enter at their first sight");
        for (id, tag) in [(4, t4), (7, t7)] {
            let o = ekf.update(&seen(id, &truth, &tag, 1e-4));
            assert!(matches!(o, UpdateOutcome::Applied { .. }), "{id}: {o:?}");
            let lm = ekf.landmark(id).unwrap();
            assert!((lm.pose.translation() - tag.translation()).norm() < 1e-3);
            assert!(lm.cov[(0, 0)] <= 1e-6 + 1e-12, "{}", lm.cov);
        }
        assert!(is_spd(&ekf.covariance()));
        // In localization mode the tags already in the state take the prior; a tag
        // outside the world is not used.
        let loc = EkfParams {
            landmarks: LandmarkMode::Localization,
            ..base_params()
        };
        let mut ekf = Ekf::new(&loc, &w, truth).unwrap();
        assert_eq!(ekf.adopt_map(&[(4, t4, tight), (7, t7, tight)]).unwrap(), 1);
        let lm = ekf.landmark(4).unwrap();
        assert_eq!(lm.pose, t4);
        assert_eq!(lm.cov, tight);
        assert!(is_spd(&ekf.covariance()));
        // A covariance that is no covariance is an error naming the tag.
        let e = ekf
            .adopt_map(&[(9, t7, Matrix3::from_diagonal_element(-1.0))])
            .unwrap_err();
        assert!(e.to_string().contains("tag 9"), "{e}");
        assert!(ekf
            .adopt_map(&[(9, Pose2::new(f64::NAN, 0.0, 0.0), tight)])
            .is_err());
    }

    #[test]
    fn relocalizing_puts_the_robot_where_the_tag_says_and_keeps_the_map() {
        let w = world();
        let truth = Pose2::new(1.2, 0.8, 0.3);
        let mut ekf = Ekf::new(&base_params(), &w, truth).unwrap();
        // Map both tags, then move the filter's robot far off by hand.
        for t in &w.tags {
            ekf.update(&seen(t.id, &truth, &t.pose, 1e-4));
        }
        let map: Vec<_> = w.tags.iter().map(|t| ekf.landmark(t.id).unwrap()).collect();
        ekf.state.x[0] += 0.5;
        ekf.state.x[2] -= 0.4;
        let o = ekf.relocalize(&seen(4, &truth, &map[0].pose, 1e-4));
        assert_eq!(o, UpdateOutcome::Relocalized);
        let p = ekf.pose();
        assert!(p.pose.distance(&truth) < 0.01 && (p.pose.yaw - truth.yaw).abs() < 0.01);
        // As sure as the tag and one look at it allow, correlated with that tag.
        assert!(
            p.position_sigma() > 0.005 && p.position_sigma() < 0.05,
            "{}",
            p.position_sigma()
        );
        assert!(is_spd(&ekf.covariance()));
        for (t, before) in w.tags.iter().zip(&map) {
            assert_eq!(
                ekf.landmark(t.id).unwrap().pose,
                before.pose,
                "the map is kept"
            );
        }
        // An unknown tag is refused.
        assert!(matches!(
            ekf.relocalize(&meas(77, 1.0, 0.0, 0.0, 1e-4)),
            UpdateOutcome::Rejected {
                reason: RejectReason::UnknownTag { id: 77 }
            }
        ));
    }

    /// The robot at rest at (1, 1), heading +x, sees exact fixed tags facing it (at the
    /// places `at`, by id) 200 times each, as `seen` makes each view of a tag from its
    /// true measurement: the filter with `p` and how many views it refused.
    fn at_rest_before_fixed_tags(
        p: &EkfParams,
        at: &[(u32, f64, f64)],
        seen: impl Fn(u32, Vector3<f64>) -> TagMeasurement,
    ) -> (Ekf, usize) {
        let w = World {
            tags: at
                .iter()
                .map(|&(id, x, y)| TagPlacement {
                    id,
                    pose: Pose2::new(x, y, std::f64::consts::PI),
                    size: 0.16,
                    height: 0.1,
                })
                .collect(),
            ..world()
        };
        let p = EkfParams {
            landmark_prior: LandmarkPrior::Fixed,
            ..p.clone()
        };
        let mut ekf = Ekf::new(&p, &w, AT_REST).unwrap();
        let mut refused = 0;
        for _ in 0..200 {
            for t in &w.tags {
                let m = seen(t.id, measurement::predict(&AT_REST, &t.pose).h);
                refused += usize::from(!ekf.update(&m).changed_state());
            }
        }
        (ekf, refused)
    }

    /// Where [`at_rest_before_fixed_tags`] puts the robot.
    const AT_REST: Pose2 = Pose2 {
        x: 1.0,
        y: 1.0,
        yaw: 0.0,
    };

    #[test]
    fn a_camera_long_in_range_is_estimated_not_taken_as_the_robot_off() {
        // Two tags ahead at 1 m and 2 m; the camera measures every distance along its
        // axis 1.5 % long. Moving the robot back would explain one tag, not both: κ
        // explains both, and the robot stays where it is.
        let kappa = 0.015;
        let run = |p: &EkfParams| {
            at_rest_before_fixed_tags(p, &[(1, 2.0, 1.0), (2, 3.0, 1.5)], |id, h| {
                meas(id, (1.0 + kappa) * h[0], h[1], h[2], 1e-5)
            })
        };
        let with = EkfParams {
            range_scale: Some(0.02),
            ..base_params()
        };
        let (ekf, refused) = run(&with);
        assert_eq!(refused, 0);
        let (k, sigma) = ekf.range_scale().unwrap();
        assert!((k - kappa).abs() < 0.001, "kappa {k} sigma {sigma}");
        assert!(sigma < 0.005, "{sigma}");
        assert!(
            ekf.pose().pose.distance(&AT_REST) < 0.002,
            "{:?}",
            ekf.pose()
        );
        // Without the state, the robot is placed wrong by about the error at 1-2 m.
        let (ekf, _) = run(&base_params());
        assert!(ekf.range_scale().is_none());
        assert!(
            ekf.pose().pose.distance(&AT_REST) > 0.01,
            "{:?}",
            ekf.pose()
        );
    }

    #[test]
    fn a_camera_wide_across_its_axis_is_estimated_and_kept_apart_from_the_range() {
        // Two tags ahead, one to the left and one to the right; the camera measures
        // every offset across its axis 1.5 % wide (fx and fy off their calibration by
        // different fractions), every distance along it true. No pose explains both
        // offsets: λ does, and κ stays at zero.
        let lambda = 0.015;
        let run = |p: &EkfParams| {
            at_rest_before_fixed_tags(p, &[(1, 2.0, 1.6), (2, 3.0, 0.2)], |id, h| {
                meas(id, h[0], (1.0 + lambda) * h[1], h[2], 1e-5)
            })
        };
        let with = EkfParams {
            range_scale: Some(0.02),
            lateral_scale: Some(0.02),
            ..base_params()
        };
        let (ekf, refused) = run(&with);
        assert_eq!(refused, 0);
        let (l, sigma) = ekf.lateral_scale().unwrap();
        assert!((l - lambda).abs() < 0.001, "lambda {l} sigma {sigma}");
        assert!(sigma < 0.005, "{sigma}");
        let (k, _) = ekf.range_scale().unwrap();
        assert!(k.abs() < 0.001, "kappa {k}");
        assert!(
            ekf.pose().pose.distance(&AT_REST) < 0.002,
            "{:?}",
            ekf.pose()
        );
        // Without the state, the robot is placed wrong and views are refused.
        let (ekf, refused) = run(&base_params());
        assert!(ekf.lateral_scale().is_none());
        let off = ekf.pose().pose.distance(&AT_REST) + ekf.pose().pose.yaw.abs();
        assert!(off > 0.005, "{:?}", ekf.pose());
        assert!(refused > 0);
    }

    #[test]
    fn a_lens_off_its_k1_is_estimated_from_tags_at_the_image_edge() {
        // Three tags: one ahead (no lens sensitivity), two at the image's edges (each
        // moved sideways and turned by its own sensitivity, as a lens with k1 0.02
        // below the calibrated one moves them). No robot pose explains the three, and
        // the filter refuses views; μ does, and the robot stays where it is.
        let mu = -0.02;
        let lens = |id| match id {
            1 => Vector3::zeros(),
            2 => Vector3::new(-0.2, 0.45, 2.0),
            _ => Vector3::new(-0.2, -0.45, -2.0),
        };
        let run = |p: &EkfParams| {
            at_rest_before_fixed_tags(
                p,
                &[(1, 2.5, 1.0), (2, 2.0, 1.9), (3, 2.0, 0.1)],
                |id, h| {
                    let z = h + lens(id) * mu;
                    TagMeasurement {
                        lens: lens(id),
                        ..meas(id, z[0], z[1], z[2], 1e-5)
                    }
                },
            )
        };
        let with = EkfParams {
            lens_k1: Some(0.05),
            ..base_params()
        };
        let (ekf, refused) = run(&with);
        assert_eq!(refused, 0);
        let (m, sigma) = ekf.lens_k1().unwrap();
        assert!((m - mu).abs() < 0.001, "mu {m} sigma {sigma}");
        assert!(sigma < 0.005, "{sigma}");
        assert!(
            ekf.pose().pose.distance(&AT_REST) < 0.002,
            "{:?}",
            ekf.pose()
        );
        // Without the state, the views at the edges are refused.
        let (ekf, refused) = run(&base_params());
        assert!(ekf.lens_k1().is_none());
        assert!(refused > 100, "{refused}");
    }

    #[test]
    fn a_measurement_with_a_non_finite_lens_sensitivity_is_refused_and_changes_nothing() {
        let p = EkfParams {
            lens_k1: Some(0.02),
            ..base_params()
        };
        let mut ekf = Ekf::new(&p, &world(), Pose2::new(1.0, 1.0, 0.0)).unwrap();
        let before = (ekf.mean().to_vec(), ekf.covariance());
        for bad in [f64::NAN, f64::INFINITY] {
            for id in [4, 77] {
                let m = TagMeasurement {
                    lens: Vector3::new(0.1, bad, 0.0),
                    ..meas(id, 1.0, 0.0, 3.0, 1e-4)
                };
                assert!(!ekf.update(&m).changed_state(), "{id} {bad}");
                assert!(!ekf.relocalize(&m).changed_state(), "{id} {bad}");
            }
        }
        assert_eq!((ekf.mean().to_vec(), ekf.covariance()), before);
    }

    #[test]
    fn a_resumed_start_covariance_replaces_the_initial_sigma() {
        let mut ekf = Ekf::new(&base_params(), &world(), Pose2::new(1.0, 1.0, 0.0)).unwrap();
        let cov = Matrix3::from_diagonal(&Vector3::new(4e-4, 9e-4, 1e-2));
        ekf.set_pose_covariance(&cov).unwrap();
        assert_eq!(ekf.pose().cov, cov);
        assert!(ekf.set_pose_covariance(&Matrix3::zeros()).is_err());
        assert!(ekf
            .set_pose_covariance(&Matrix3::from_diagonal_element(f64::INFINITY))
            .is_err());
    }

    #[test]
    fn a_gated_first_sight_of_a_surveyed_tag_leaves_the_state_as_it_was() {
        let mut ekf = Ekf::new(&base_params(), &world(), Pose2::new(1.0, 1.0, 0.0)).unwrap();
        ekf.update(&meas(3, 1.0, 0.5, 3.0, 1e-4));
        // Warm the cached diagonal, then a view of tag 4 three metres off.
        ekf.predict(0.1, &Twist::default()).unwrap();
        let (x, p) = (ekf.mean().to_vec(), ekf.covariance());
        let far = seen(4, &Pose2::new(4.0, 1.0, 0.0), &world().tags[0].pose, 1e-6);
        assert!(matches!(ekf.update(&far), UpdateOutcome::Gated { .. }));
        assert_eq!((ekf.mean().to_vec(), ekf.covariance()), (x, p));
        assert_eq!(ekf.landmark_ids(), &[3]);
        assert!(ekf.landmark(4).is_none());
        // The same tag seen where it is enters normally afterwards.
        let ok = seen(4, &Pose2::new(1.0, 1.0, 0.0), &world().tags[0].pose, 1e-6);
        assert!(matches!(ekf.update(&ok), UpdateOutcome::Applied { .. }));
        assert_eq!(ekf.landmark_ids(), &[3, 4]);
        assert!(ekf.cached_diagonal().is_some());
    }

    #[test]
    fn slam_with_fixed_survey_holds_world_tags_and_maps_the_rest() {
        let params = EkfParams {
            landmark_prior: LandmarkPrior::Fixed,
            ..base_params()
        };
        let truth = Pose2::new(1.03, 1.02, -0.05);
        let mut ekf = Ekf::new(&params, &world(), Pose2::new(1.0, 1.0, 0.0)).unwrap();
        let tag = world().tags[0].pose;
        assert!(matches!(
            ekf.update(&seen(4, &truth, &tag, 1e-6)),
            UpdateOutcome::Applied { .. }
        ));
        assert_eq!(ekf.dim(), 3);
        assert!(ekf.landmark(4).unwrap().fixed);
        assert_eq!(
            ekf.update(&meas(3, 1.0, 0.5, 3.0, 1e-4)),
            UpdateOutcome::Initialized
        );
    }

    #[test]
    fn cached_diagonal_is_bit_identical_to_p() {
        // The views below are arbitrary, not of one world: no gate, so every one of
        // them goes through the update that maintains the cache.
        let params = EkfParams {
            gate_chi2: 1e12,
            ..base_params()
        };
        let mut ekf = Ekf::new(&params, &world(), Pose2::identity()).unwrap();
        let check = |ekf: &Ekf| {
            if let Some(d) = ekf.cached_diagonal() {
                let p = ekf.covariance();
                let want: Vec<f64> = (0..ekf.dim()).map(|i| p[(i, i)]).collect();
                assert_eq!(d, &want[..]);
            }
        };
        for k in 0..60u32 {
            let a = f64::from(k) * 0.7;
            ekf.update(&meas(
                k % 9,
                1.0 + 0.1 * a.cos(),
                0.3 * a.sin(),
                a.sin(),
                1e-3,
            ));
            check(&ekf);
            ekf.predict(0.05, &Twist::new(0.2, 0.05, 0.4)).unwrap();
            check(&ekf);
            if k % 17 == 0 {
                let snap = ekf.state().clone();
                ekf.state_mut().assign_from(&snap);
                assert!(ekf.cached_diagonal().is_none());
            }
        }
        assert!(ekf.cached_diagonal().is_some());
    }

    #[test]
    fn predict_is_exact_and_grows_covariance() {
        let mut ekf = Ekf::new(&base_params(), &world(), Pose2::identity()).unwrap();
        ekf.update(&meas(1, 1.0, 0.0, 0.0, 1e-4));
        let c0 = ekf.covariance();
        // A quarter turn on a circle of radius 0.5 m: ends at (0.5, 0.5, pi/2).
        let w = std::f64::consts::FRAC_PI_2;
        ekf.predict(1.0, &Twist::new(0.5 * w, 0.0, w)).unwrap();
        let p = ekf.pose().pose;
        assert!((p.x - 0.5).abs() < 1e-12 && (p.y - 0.5).abs() < 1e-12);
        assert!(ekf.covariance()[(0, 0)] > c0[(0, 0)]);
        // The landmark block itself is untouched by a predict.
        assert_eq!(
            ekf.covariance().fixed_view::<3, 3>(3, 3),
            c0.fixed_view::<3, 3>(3, 3)
        );
        assert!(is_spd(&ekf.covariance()));
    }
}
