//! Shared by the estimation tests and the EKF bench: a dense reference EKF (full
//! matrices, the textbook equations, O(n³)), and a synthetic world (tags, scripted
//! trajectories, noisy truth and tag measurements from a seeded RNG).
#![allow(dead_code)]

use nalgebra::{DMatrix, DVector, Matrix3, Vector3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use roomba::estimation::motion::BIAS_DIM;
use roomba::estimation::{ProcessNoise, MEASUREMENT_VARIANCE_FLOOR};
use roomba::geometry::{wrap_angle, Pose2};
use roomba::msg::{TagMeasurement, Twist};

/// The seed's measured capture-to-detection delay, in ticks of [`TICK`] (0.9 s).
pub const DELAY_TICKS: usize = 45;

/// A calibrated base (what `roomba calibrate` is for): about 1 cm of drift per metre
/// driven and 1.6 % of each turn. The delay, bias and wheel-lag tests give it to both
/// the synthetic truth and the filter, so the filter is consistent.
pub fn odometry() -> ProcessNoise {
    ProcessNoise {
        lin_per_m: 1e-4,
        lin_per_rad: 1e-5,
        side_per_m: 0.0,
        yaw_per_m: 1e-4,
        yaw_per_rad: 2.5e-4,
        floor: [1e-7; 3],
    }
}

/// What the dense reference did with a measurement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DenseOutcome {
    /// Fused, with its NIS.
    Applied(f64),
    /// A new landmark.
    Initialized,
    /// Outside the gate.
    Gated(f64),
}

/// How a [`DenseEkf`] updates its covariance.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DenseCovUpdate {
    /// The textbook Joseph form: the full n x n `I - K H`, then
    /// `(I - K H) P (I - K H)ᵀ + K R Kᵀ`: O(n³).
    #[default]
    Joseph,
    /// A dense EKF written with care: `P -= K S Kᵀ` from `P Hᵀ` formed once, with H
    /// still dense (no use of its two blocks): O(n² m) for m = 3 measurement rows.
    Careful,
}

/// A dense EKF SLAM written from the textbook: full F, full H, Joseph form (or the
/// careful dense form, [`DenseCovUpdate::Careful`]).
#[derive(Debug, Clone)]
pub struct DenseEkf {
    /// Mean.
    pub x: DVector<f64>,
    /// Covariance.
    pub p: DMatrix<f64>,
    /// Landmark ids by slot.
    pub ids: Vec<u32>,
    /// Process noise.
    pub noise: ProcessNoise,
    /// Chi-square gate.
    pub gate: f64,
    /// Tags held fixed (localization with exact tags): not in the state.
    pub fixed: Vec<(u32, Pose2)>,
    /// Random-walk sigmas of the twist error β (x[3..9]) when it is in the state.
    pub bias_walk: Option<[f64; BIAS_DIM]>,
    /// How the covariance is updated.
    pub cov_update: DenseCovUpdate,
    /// The camera's range scale κ is in the state, after β.
    pub range_scale: bool,
    /// The camera's lateral scale λ is in the state, after κ.
    pub lateral_scale: bool,
    /// The lens' k1 error μ is in the state, last in the robot block.
    pub lens_k1: bool,
}

fn rot(yaw: f64) -> Matrix3<f64> {
    let (s, c) = yaw.sin_cos();
    Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
}

impl DenseEkf {
    /// Robot at `start` with covariance `p0`, no landmarks.
    pub fn new(start: Pose2, p0: Matrix3<f64>, noise: ProcessNoise, gate: f64) -> Self {
        let mut p = DMatrix::zeros(3, 3);
        p.copy_from(&p0);
        DenseEkf {
            x: DVector::from_vec(vec![start.x, start.y, start.yaw]),
            p,
            ids: Vec::new(),
            noise,
            gate,
            fixed: Vec::new(),
            bias_walk: None,
            cov_update: DenseCovUpdate::Joseph,
            range_scale: false,
            lateral_scale: false,
            lens_k1: false,
        }
    }

    /// Put the twist error β in the state (before any landmark): zero mean, prior
    /// sigmas `prior`, random walk `walk` per √s.
    pub fn add_twist_bias(&mut self, prior: [f64; BIAS_DIM], walk: [f64; BIAS_DIM]) {
        assert_eq!(self.x.len(), 3, "add β before the landmarks");
        self.x = self.x.clone().insert_rows(3, BIAS_DIM, 0.0);
        let mut p = DMatrix::zeros(3 + BIAS_DIM, 3 + BIAS_DIM);
        p.view_mut((0, 0), (3, 3)).copy_from(&self.p);
        for k in 0..BIAS_DIM {
            p[(3 + k, 3 + k)] = prior[k] * prior[k];
        }
        self.p = p;
        self.bias_walk = Some(walk);
    }

    /// Put the range scale κ in the state (after β, before any landmark): zero mean,
    /// prior sigma `sigma`, constant. A measurement's x (along the camera's axis) is
    /// (1 + κ) times the true one.
    pub fn add_range_scale(&mut self, sigma: f64) {
        assert!(!self.lateral_scale && !self.lens_k1, "add κ before λ and μ");
        self.push_constant(sigma, "κ");
        self.range_scale = true;
    }

    /// One more robot-block entry, zero mean, prior sigma `sigma`, constant.
    fn push_constant(&mut self, sigma: f64, name: &str) {
        let n = self.x.len();
        assert_eq!(n, self.rdim(), "add {name} before the landmarks");
        self.x = self.x.clone().insert_rows(n, 1, 0.0);
        let mut p = DMatrix::zeros(n + 1, n + 1);
        p.view_mut((0, 0), (n, n)).copy_from(&self.p);
        p[(n, n)] = sigma * sigma;
        self.p = p;
    }

    /// Put the lateral scale λ in the state (after κ, before any landmark): zero
    /// mean, prior sigma `sigma`, constant. A measurement's y (across the camera's
    /// axis) is (1 + λ) times the true one.
    pub fn add_lateral_scale(&mut self, sigma: f64) {
        assert!(!self.lens_k1, "add λ before μ");
        self.push_constant(sigma, "λ");
        self.lateral_scale = true;
    }

    /// Put the lens' k1 error μ in the state (after λ, before any landmark): zero mean,
    /// prior sigma `sigma`, constant. A measurement is off by μ times its lens
    /// sensitivity.
    pub fn add_lens_k1(&mut self, sigma: f64) {
        self.push_constant(sigma, "μ");
        self.lens_k1 = true;
    }

    /// Entries of the robot block: 3, 3 + BIAS_DIM with β, one more with κ, one more with λ.
    pub fn rdim(&self) -> usize {
        let b = if self.bias_walk.is_some() {
            3 + BIAS_DIM
        } else {
            3
        };
        b + usize::from(self.range_scale)
            + usize::from(self.lateral_scale)
            + usize::from(self.lens_k1)
    }

    /// Index of κ in the state, when there.
    fn kappa_index(&self) -> Option<usize> {
        self.range_scale
            .then(|| self.rdim() - 1 - usize::from(self.lateral_scale) - usize::from(self.lens_k1))
    }

    /// Index of λ in the state, when there.
    fn lambda_index(&self) -> Option<usize> {
        self.lateral_scale
            .then(|| self.rdim() - 1 - usize::from(self.lens_k1))
    }

    /// Index of μ in the state, when there.
    fn mu_index(&self) -> Option<usize> {
        self.lens_k1.then(|| self.rdim() - 1)
    }

    /// μ times the measurement's lens sensitivity (zero without μ).
    fn lens_offset(&self, m: &TagMeasurement) -> Vector3<f64> {
        m.lens * self.mu_index().map_or(0.0, |k| self.x[k])
    }

    /// (1 + κ, 1 + λ), each 1 without its state.
    fn scale_factors(&self) -> (f64, f64) {
        let at = |i: Option<usize>| i.map_or(1.0, |k| 1.0 + self.x[k]);
        (at(self.kappa_index()), at(self.lambda_index()))
    }

    /// True for the state entries that are angles (robot yaw, tag yaws).
    pub fn is_angle(&self, i: usize) -> bool {
        i == 2 || (i >= self.rdim() && (i - self.rdim()) % 3 == 2)
    }

    /// Add a landmark with a prior (localization with covariance).
    pub fn add_prior(&mut self, id: u32, pose: Pose2, cov: Matrix3<f64>) {
        let n = self.x.len();
        self.x = self.x.clone().insert_rows(n, 3, 0.0);
        self.x[n] = pose.x;
        self.x[n + 1] = pose.y;
        self.x[n + 2] = pose.yaw;
        let mut p = DMatrix::zeros(n + 3, n + 3);
        p.view_mut((0, 0), (n, n)).copy_from(&self.p);
        p.view_mut((n, n), (3, 3)).copy_from(&cov);
        self.p = p;
        self.ids.push(id);
    }

    /// Predict with the exponential map, dense F (n x n) and G Q Gᵀ. With β in the
    /// state the base drives vx (1 + β₀) + (β₆ − β₅) vy, vy (1 + β₁) + (β₆ + β₅) vx,
    /// wz (1 + β₂) + β₃ vx + β₄ vy,
    /// and F gets ∂pose/∂β (derived here from the closed form, independently of the
    /// library's series and chain rule).
    pub fn predict(&mut self, dt: f64, cmd: &Twist) {
        let n = self.x.len();
        let yaw = self.x[2];
        let tw = match self.bias_walk {
            Some(_) => {
                let b: [f64; BIAS_DIM] = std::array::from_fn(|k| self.x[3 + k]);
                // β₅ turns the commanded (vx, vy) by a small angle, β₆ shears it.
                Twist::new(
                    cmd.vx * (1.0 + b[0]) + (b[6] - b[5]) * cmd.vy,
                    cmd.vy * (1.0 + b[1]) + (b[6] + b[5]) * cmd.vx,
                    cmd.wz * (1.0 + b[2]) + b[3] * cmd.vx + b[4] * cmd.vy,
                )
            }
            None => *cmd,
        };
        let th = tw.wz * dt;
        // Exact integration of a constant body twist, and its derivative in the twist.
        let (vx, vy, w) = (tw.vx, tw.vy, tw.wz);
        let (bx, by, jd) = if th.abs() < 1e-9 {
            let jd = Matrix3::new(
                dt,
                -th * dt / 2.0,
                -vy * dt * dt / 2.0,
                th * dt / 2.0,
                dt,
                vx * dt * dt / 2.0,
                0.0,
                0.0,
                dt,
            );
            (tw.vx * dt, tw.vy * dt, jd)
        } else {
            let (s, c) = th.sin_cos();
            let bx = (vx * s - vy * (1.0 - c)) / w;
            let by = (vx * (1.0 - c) + vy * s) / w;
            let jd = Matrix3::new(
                s / w,
                -(1.0 - c) / w,
                (vx * dt * c - vy * dt * s) / w - bx / w,
                (1.0 - c) / w,
                s / w,
                (vx * dt * s + vy * dt * c) / w - by / w,
                0.0,
                0.0,
                dt,
            );
            (bx, by, jd)
        };
        let r = rot(yaw);
        let d = r * Vector3::new(bx, by, th);
        let mut f = DMatrix::<f64>::identity(n, n);
        f[(0, 2)] = -d[1];
        f[(1, 2)] = d[0];
        if self.bias_walk.is_some() {
            // ∂twist/∂β, then ∂pose/∂β = R ∂d/∂twist ∂twist/∂β.
            let mut jt = nalgebra::SMatrix::<f64, 3, BIAS_DIM>::zeros();
            jt[(0, 0)] = cmd.vx;
            jt[(1, 1)] = cmd.vy;
            jt[(2, 2)] = cmd.wz;
            jt[(2, 3)] = cmd.vx;
            jt[(2, 4)] = cmd.vy;
            jt[(0, 5)] = -cmd.vy;
            jt[(1, 5)] = cmd.vx;
            jt[(0, 6)] = cmd.vy;
            jt[(1, 6)] = cmd.vx;
            let fb = r * jd * jt;
            f.view_mut((0, 3), (3, BIAS_DIM)).copy_from(&fb);
        }
        let dist = (tw.vx * tw.vx + tw.vy * tw.vy).sqrt() * dt;
        let turn = th.abs();
        let nz = &self.noise;
        let lin = nz.lin_per_m * dist + nz.lin_per_rad * turn;
        let qb = Matrix3::from_diagonal(&Vector3::new(
            lin + nz.floor[0] * dt,
            lin + nz.floor[1] * dt,
            nz.yaw_per_m * dist + nz.yaw_per_rad * turn + nz.floor[2] * dt,
        ));
        let q3 = r * qb * r.transpose();
        let rd = self.rdim();
        let mut q = DMatrix::<f64>::zeros(n, n);
        q.view_mut((0, 0), (3, 3)).copy_from(&q3);
        if let Some(walk) = self.bias_walk {
            for k in 0..BIAS_DIM {
                q[(3 + k, 3 + k)] = walk[k] * walk[k] * dt;
            }
        }
        debug_assert!(rd <= n);
        self.p = &f * &self.p * f.transpose() + q;
        self.x[0] += d[0];
        self.x[1] += d[1];
        self.x[2] = wrap_angle(yaw + th);
    }

    /// Update (or initialise) with one measurement; R gets the library's floor.
    pub fn update(&mut self, m: &TagMeasurement) -> DenseOutcome {
        let rm =
            (m.cov + m.cov.transpose()) * 0.5 + Matrix3::identity() * MEASUREMENT_VARIANCE_FLOOR;
        let n = self.x.len();
        let (rx, ry, ryaw) = (self.x[0], self.x[1], self.x[2]);
        let fixed = self.fixed.iter().find(|(i, _)| *i == m.id).map(|(_, p)| *p);
        let slot = self.ids.iter().position(|&i| i == m.id);
        let (f, g) = self.scale_factors();
        if slot.is_none() && fixed.is_none() {
            // Initialise: x' = [x; robot ⊕ z], P' = J P Jᵀ + Jz R Jzᵀ, with z's x and y
            // in true distance (less μ's offset, divided by 1 + κ and 1 + λ, all taken
            // as known).
            let r = rot(ryaw);
            let z = Vector3::new(m.rel.x, m.rel.y, m.rel.yaw) - self.lens_offset(m);
            let t = r * Vector3::new(z.x / f, z.y / g, z.z);
            let dz = Matrix3::from_diagonal(&Vector3::new(1.0 / f, 1.0 / g, 1.0));
            let rm = dz * rm * dz;
            let mut j = DMatrix::<f64>::zeros(n + 3, n);
            j.view_mut((0, 0), (n, n)).fill_with_identity();
            j.view_mut((n, 0), (3, 3)).fill_with_identity();
            j[(n, 2)] = -t[1];
            j[(n + 1, 2)] = t[0];
            let mut jz = DMatrix::<f64>::zeros(n + 3, 3);
            jz.view_mut((n, 0), (3, 3)).copy_from(&r);
            let mut rd = DMatrix::zeros(3, 3);
            rd.copy_from(&rm);
            self.p = &j * &self.p * j.transpose() + &jz * rd * jz.transpose();
            self.x = self.x.clone().insert_rows(n, 3, 0.0);
            self.x[n] = rx + t[0];
            self.x[n + 1] = ry + t[1];
            self.x[n + 2] = wrap_angle(ryaw + z.z);
            self.ids.push(m.id);
            return DenseOutcome::Initialized;
        }
        let (lx, ly, lyaw) = match (slot, fixed) {
            (Some(slot), _) => {
                let o = self.rdim() + 3 * slot;
                (self.x[o], self.x[o + 1], self.x[o + 2])
            }
            (None, Some(f)) => (f.x, f.y, f.yaw),
            (None, None) => unreachable!("handled above"),
        };
        let rt = rot(ryaw).transpose();
        let e = rt * Vector3::new(lx - rx, ly - ry, 0.0);
        // h_x = (1 + κ) e_x, h_y = (1 + λ) e_y: the x and y rows scale, ∂h_x/∂κ = e_x
        // and ∂h_y/∂λ = e_y.
        let h = Vector3::new(f * e[0], g * e[1], wrap_angle(lyaw - ryaw)) + self.lens_offset(m);
        let mut hm = DMatrix::<f64>::zeros(3, n);
        let (s, c) = ryaw.sin_cos();
        hm.view_mut((0, 0), (3, 3))
            .copy_from(&Matrix3::new(-c, -s, e[1], s, -c, -e[0], 0.0, 0.0, -1.0));
        if let Some(slot) = slot {
            hm.view_mut((0, self.rdim() + 3 * slot), (3, 3))
                .copy_from(&rt);
        }
        for j in 0..n {
            hm[(0, j)] *= f;
            hm[(1, j)] *= g;
        }
        if let Some(k) = self.kappa_index() {
            hm[(0, k)] = e[0];
        }
        if let Some(k) = self.lambda_index() {
            hm[(1, k)] = e[1];
        }
        if let Some(k) = self.mu_index() {
            for row in 0..3 {
                hm[(row, k)] = m.lens[row];
            }
        }
        let y = Vector3::new(m.rel.x - h[0], m.rel.y - h[1], wrap_angle(m.rel.yaw - h[2]));
        let mut rd = DMatrix::zeros(3, 3);
        rd.copy_from(&rm);
        // P Hᵀ once (n x 3): the careful form builds S and K from it.
        let pht = &self.p * hm.transpose();
        let s_mat = &hm * &pht + &rd;
        let s_inv = s_mat.clone().try_inverse().expect("S invertible");
        let yd = DVector::from_column_slice(y.as_slice());
        let d2 = (yd.transpose() * &s_inv * &yd)[(0, 0)];
        if d2 > self.gate {
            return DenseOutcome::Gated(d2);
        }
        let k = &pht * &s_inv;
        self.x += &k * &yd;
        for i in 0..self.x.len() {
            if self.is_angle(i) {
                self.x[i] = wrap_angle(self.x[i]);
            }
        }
        match self.cov_update {
            DenseCovUpdate::Joseph => {
                let a = DMatrix::<f64>::identity(n, n) - &k * &hm;
                self.p = &a * &self.p * a.transpose() + &k * rd * k.transpose();
            }
            DenseCovUpdate::Careful => {
                // K S Kᵀ = P Hᵀ Kᵀ: one n x 3 by 3 x n product, then symmetrised.
                self.p -= &pht * k.transpose();
                let sym = (&self.p + self.p.transpose()) * 0.5;
                self.p = sym;
            }
        }
        DenseOutcome::Applied(d2)
    }
}

/// Tags on the walls of a `w` x `h` room (facing in), `per_wall` per wall, ids from 0.
pub fn wall_tags(w: f64, h: f64, per_wall: usize) -> Vec<(u32, Pose2)> {
    let mut out = Vec::new();
    let mut id = 0;
    for k in 0..per_wall {
        let f = (k as f64 + 0.5) / per_wall as f64;
        for pose in [
            Pose2::new(f * w, 0.0, std::f64::consts::FRAC_PI_2),
            Pose2::new(w, f * h, std::f64::consts::PI),
            Pose2::new((1.0 - f) * w, h, -std::f64::consts::FRAC_PI_2),
            Pose2::new(0.0, (1.0 - f) * h, 0.0),
        ] {
            out.push((id, pose));
            id += 1;
        }
    }
    out
}

/// Camera half field of view, rad (a typical USB webcam: about 70 degrees total).
pub const HALF_FOV: f64 = 0.6;
/// Farthest a tag is detected, m.
pub const MAX_RANGE: f64 = 2.5;
/// Largest angle between the tag normal and the line to the camera, rad.
pub const MAX_VIEW_ANGLE: f64 = 1.2;

/// True when the camera at `robot` (looking along +x) sees `tag`.
pub fn visible(robot: &Pose2, tag: &Pose2) -> bool {
    let rel = robot.between(tag);
    let range = rel.x.hypot(rel.y);
    let bearing = rel.y.atan2(rel.x);
    let to_robot = (robot.y - tag.y).atan2(robot.x - tag.x);
    rel.x > 0.1
        && range < MAX_RANGE
        && bearing.abs() < HALF_FOV
        && wrap_angle(to_robot - tag.yaw).abs() < MAX_VIEW_ANGLE
}

/// Measurement covariance growing with range: sigma 1 cm + 1 cm/m, yaw 0.03 rad + 0.02 rad/m.
pub fn meas_cov(range: f64, scale: f64) -> Matrix3<f64> {
    let sxy = (0.01 + 0.01 * range) * scale;
    let syaw = (0.03 + 0.02 * range) * scale;
    Matrix3::from_diagonal(&Vector3::new(sxy * sxy, sxy * sxy, syaw * syaw))
}

/// A standard normal sample.
pub fn gauss(rng: &mut ChaCha8Rng) -> f64 {
    StandardNormal.sample(rng)
}

/// A measurement of `tag` from the true `robot`, noise drawn from `meas_cov(range, 1)`;
/// the reported covariance is `meas_cov(range, told_scale)`.
pub fn measure(
    rng: &mut ChaCha8Rng,
    robot: &Pose2,
    id: u32,
    tag: &Pose2,
    told_scale: f64,
) -> TagMeasurement {
    let rel = robot.between(tag);
    let range = rel.x.hypot(rel.y);
    let c = meas_cov(range, 1.0);
    let noisy = Pose2::new(
        rel.x + c[(0, 0)].sqrt() * gauss(rng),
        rel.y + c[(1, 1)].sqrt() * gauss(rng),
        rel.yaw + c[(2, 2)].sqrt() * gauss(rng),
    );
    TagMeasurement {
        id,
        rel: noisy,
        cov: meas_cov(range, told_scale),
        lens: nalgebra::Vector3::zeros(),
    }
}

/// One step of the true robot: the commanded displacement plus body-frame noise
/// drawn from the process model scaled by `scale` (the filter's own model at 1).
pub fn truth_step(
    rng: &mut ChaCha8Rng,
    pose: &Pose2,
    tw: &Twist,
    dt: f64,
    noise: &ProcessNoise,
    scale: f64,
) -> Pose2 {
    use roomba::estimation::motion;
    let d = motion::displacement(tw, dt);
    let [qx, qy, qyaw] = motion::body_variances(tw, dt, noise);
    let w = Pose2 {
        x: d.x + (qx * scale).sqrt() * gauss(rng),
        y: d.y + (qy * scale).sqrt() * gauss(rng),
        yaw: d.yaw + (qyaw * scale).sqrt() * gauss(rng),
    };
    pose.compose(&w)
}

/// A scripted drive in a 2.5 m room from (0.5, 0.5, 0): straights, strafes,
/// rotations and an arc, as (duration s, twist).
pub fn script() -> Vec<(f64, Twist)> {
    let q = std::f64::consts::FRAC_PI_2;
    vec![
        (1.0, Twist::new(0.0, 0.0, 0.0)),
        (7.0, Twist::new(0.2, 0.0, 0.0)),
        (q / 0.8, Twist::new(0.0, 0.0, 0.8)),
        (6.0, Twist::new(0.2, 0.0, 0.0)),
        (5.0, Twist::new(0.0, 0.2, 0.0)),
        (2.0 * q / 0.8, Twist::new(0.0, 0.0, -0.8)),
        (3.0, Twist::new(0.0, -0.25, 0.0)),
        (4.0, Twist::new(0.2, 0.0, 0.0)),
        (q / 0.8, Twist::new(0.0, 0.0, 0.8)),
        (4.0, Twist::new(0.15, 0.05, 0.2)),
        (3.0, Twist::new(0.0, 0.0, -0.6)),
        (1.0, Twist::new(0.0, 0.0, 0.0)),
    ]
}

/// The commanded twist at time `t` of a script (zero after its end).
pub fn command_at(script: &[(f64, Twist)], t: f64) -> Twist {
    let mut start = 0.0;
    for (dur, tw) in script {
        if t < start + dur {
            return *tw;
        }
        start += dur;
    }
    Twist::default()
}

/// Total duration of a script, s.
pub fn duration(script: &[(f64, Twist)]) -> f64 {
    script.iter().map(|(d, _)| d).sum()
}

/// A uniform sample in [lo, hi).
pub fn uniform(rng: &mut ChaCha8Rng, lo: f64, hi: f64) -> f64 {
    rng.gen_range(lo..hi)
}

/// Control and estimator period of the scenario runs, s (the pipeline's 50 Hz).
pub const TICK: f64 = 0.02;
/// Camera frames every this many ticks (10 Hz).
pub const FRAME_TICKS: usize = 5;

/// One camera frame: the tick it was captured at and what it saw.
#[derive(Debug, Clone)]
pub struct Frame {
    /// Capture tick.
    pub tick: usize,
    /// Measurements of the visible tags.
    pub tags: Vec<TagMeasurement>,
}

/// A simulated run: the truth at every tick, the commands, the camera frames.
#[derive(Debug, Clone)]
pub struct Run {
    /// True pose at each tick.
    pub truth: Vec<Pose2>,
    /// Command in force from each tick to the next.
    pub commands: Vec<Twist>,
    /// Frames in capture order.
    pub frames: Vec<Frame>,
    /// Where the filter believes the robot starts (the truth starts off it by a draw
    /// from the filter's start prior).
    pub believed_start: Pose2,
}

/// The start prior of the synthetic runs, m, m, rad. Their world lists no surveyed
/// tags, so the map is anchored to the start pose: known to a centimetre, as before
/// the weak hand-placement default (a 10 degree anchor makes pure EKF SLAM
/// inconsistent through the linearisation alone).
pub const START_SIGMA: [f64; 3] = [0.01, 0.01, 0.01];

/// Simulate `script` from `start` among `tags`: the true start is `start` plus a
/// draw with the 1-sigma `start_sigma`, truth noise from `noise` x `proc_scale`,
/// measurement noise from `meas_cov(range, 1)`, reported covariance
/// `meas_cov(range, told_scale)`.
pub fn simulate(
    seed: u64,
    start: Pose2,
    start_sigma: [f64; 3],
    tags: &[(u32, Pose2)],
    noise: &ProcessNoise,
    proc_scale: f64,
    told_scale: f64,
) -> Run {
    simulate_driving(
        seed,
        start,
        start_sigma,
        tags,
        noise,
        proc_scale,
        told_scale,
        |tw| *tw,
    )
}

/// [`simulate`] with a base that drives `drives(command)` instead of the command
/// (a twist error the filter does not know).
#[allow(clippy::too_many_arguments)]
pub fn simulate_driving(
    seed: u64,
    start: Pose2,
    start_sigma: [f64; 3],
    tags: &[(u32, Pose2)],
    noise: &ProcessNoise,
    proc_scale: f64,
    told_scale: f64,
    drives: impl FnMut(&Twist) -> Twist,
) -> Run {
    simulate_script(
        seed,
        start,
        start_sigma,
        tags,
        noise,
        (proc_scale, told_scale),
        &script(),
        drives,
    )
}

/// [`simulate_driving`] along the script `sc`; `scales` is (process, measurement).
#[allow(clippy::too_many_arguments)]
pub fn simulate_script(
    seed: u64,
    start: Pose2,
    start_sigma: [f64; 3],
    tags: &[(u32, Pose2)],
    noise: &ProcessNoise,
    (proc_scale, told_scale): (f64, f64),
    sc: &[(f64, Twist)],
    mut drives: impl FnMut(&Twist) -> Twist,
) -> Run {
    use rand::SeedableRng;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let believed_start = start;
    let start = Pose2::new(
        start.x + start_sigma[0] * gauss(&mut rng),
        start.y + start_sigma[1] * gauss(&mut rng),
        start.yaw + start_sigma[2] * gauss(&mut rng),
    );
    let ticks = (duration(sc) / TICK).round() as usize;
    let mut truth = Vec::with_capacity(ticks + 1);
    let mut commands = Vec::with_capacity(ticks + 1);
    let mut frames = Vec::new();
    let mut pose = start;
    for k in 0..=ticks {
        let t = k as f64 * TICK;
        truth.push(pose);
        if k % FRAME_TICKS == 0 {
            let seen = tags
                .iter()
                .filter(|(_, tag)| visible(&pose, tag))
                .map(|(id, tag)| measure(&mut rng, &pose, *id, tag, told_scale))
                .collect();
            frames.push(Frame {
                tick: k,
                tags: seen,
            });
        }
        let tw = command_at(sc, t);
        commands.push(tw);
        pose = truth_step(&mut rng, &pose, &drives(&tw), TICK, noise, proc_scale);
    }
    Run {
        truth,
        commands,
        frames,
        believed_start,
    }
}

/// How frames reach the estimator.
#[derive(Debug, Clone, Copy)]
pub enum Delivery {
    /// Every frame arrives `n` ticks after capture.
    Fixed(usize),
    /// Each frame arrives after its own random delay of up to `n` ticks (seeded),
    /// so arrivals are out of order.
    Jittered(usize, u64),
}

/// Drive an estimator through `run`: at each tick advance, deliver the frames that
/// arrived, set the command; returns the estimate after each tick and the estimator
/// (with every frame delivered by the end) and the NIS of each update of a known tag.
pub fn drive(
    run: &Run,
    params: &roomba::estimation::EkfParams,
    delivery: Delivery,
) -> (
    Vec<roomba::msg::PoseEstimate>,
    roomba::estimation::Estimator,
    Vec<(usize, f64)>,
) {
    use rand::SeedableRng;
    use roomba::estimation::{Estimator, UpdateOutcome};
    use roomba::msg::TagDetections;
    use roomba::time::Stamped;
    let world = roomba::world::World {
        width: 10.0,
        height: 10.0,
        obstacles: vec![],
        tags: vec![],
    };
    let mut est = Estimator::new(params, &world, 0.0, run.believed_start).expect("estimator");
    let arrival: Vec<usize> = match delivery {
        Delivery::Fixed(n) => run.frames.iter().map(|f| f.tick + n).collect(),
        Delivery::Jittered(n, seed) => {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            run.frames
                .iter()
                .map(|f| f.tick + rng.gen_range(0..=n))
                .collect()
        }
    };
    let last = run.truth.len() - 1;
    let mut order: Vec<usize> = (0..run.frames.len()).collect();
    order.sort_by_key(|&i| (arrival[i].min(last), i));
    let mut next = 0;
    let mut out = Vec::with_capacity(run.truth.len());
    let mut nis = Vec::new();
    for k in 0..=last {
        let t = k as f64 * TICK;
        est.advance_to(t).expect("advance");
        while next < order.len() && arrival[order[next]].min(last) <= k {
            let f = &run.frames[order[next]];
            let d = Stamped::new(
                f.tick as f64 * TICK,
                TagDetections {
                    frame_seq: order[next] as u64,
                    tags: f.tags.clone(),
                },
            );
            for o in est.add_detections(&d).expect("detections") {
                // A gated measurement's d2 is its NIS too: leaving it out would
                // truncate the chi-square tail and bias the average low.
                if let UpdateOutcome::Applied { nis: v } | UpdateOutcome::Gated { d2: v } = o {
                    nis.push((f.tick, v));
                }
            }
            next += 1;
        }
        est.set_control(t, run.commands[k]).expect("control");
        out.push(est.latest());
    }
    (out, est, nis)
}

/// Root-mean-square position and yaw errors of `est` against `truth`.
pub fn rmse(est: &[roomba::msg::PoseEstimate], truth: &[Pose2]) -> (f64, f64) {
    let n = est.len() as f64;
    let (mut p, mut a) = (0.0, 0.0);
    for (e, t) in est.iter().zip(truth) {
        p += (e.pose.x - t.x).powi(2) + (e.pose.y - t.y).powi(2);
        a += wrap_angle(e.pose.yaw - t.yaw).powi(2);
    }
    ((p / n).sqrt(), (a / n).sqrt())
}
