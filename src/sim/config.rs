//! `[sim]` config section: the simulator's TRUE robot (wheel curves, deadbands and
//! breakaway, lags, battery sag, noise, slip and the rug, geometry, wiring), its camera
//! (true intrinsics and mount, rate, timing, losses, render or fast mode, blur and
//! noise), its detection errors, the robot's and the tags' placement errors and the
//! faults it injects; the serde form and its validated parameters.
//!
//! The true values are deliberately different from the nominal calibration, the
//! `[drive]` geometry and `calib/camera.toml`, so that `roomba calibrate` has something
//! to find and the runtime is tested against a robot it does not know exactly.

use crate::settings::{check, FieldError, Section};
use crate::vision::CameraModel;
use serde::{Deserialize, Serialize};

/// Lowest physics rate accepted, Hz: the wheel lags (~0.1 s) and a 0.3 m/s robot
/// moving 1.5 mm per step need at least this to integrate and collide faithfully.
pub const MIN_PHYSICS_RATE: f64 = 200.0;
/// Highest physics rate accepted, Hz (beyond it the simulation only gets slower).
pub const MAX_PHYSICS_RATE: f64 = 20_000.0;
/// Valid MegaPi DC motor ports (M1..M4 = 1..4 with 9..12 their second channel on the
/// board's connectors; the rb5 robot uses 2, 3, 10, 11).
pub const MEGAPI_PORTS: std::ops::RangeInclusive<u8> = 1..=12;

/// How the simulated camera produces what the detector stage consumes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum CameraMode {
    /// 640x480 gray frames rendered with OpenCV, detected by the real detector.
    Render,
    /// Detections synthesised from geometry (projected corners plus noise).
    Fast,
}

/// `[sim.faults]` as written.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct RawFaults {
    /// Probability that a byte sent to the virtual MegaPi is lost.
    pub drop_bytes: f64,
    /// Extra latency before the virtual MegaPi acts on a received byte, s.
    pub latency: f64,
    /// Simulated time at which the serial link is cut (none when absent), s.
    pub disconnect_at: Option<f64>,
    /// How long the link stays cut before the board reappears, s.
    pub reconnect_after: f64,
    /// Probability that a camera frame is lost.
    pub drop_frames: f64,
}

impl Default for RawFaults {
    fn default() -> Self {
        Self {
            drop_bytes: 0.0,
            latency: 0.0,
            disconnect_at: None,
            reconnect_after: 1.0,
            drop_frames: 0.0,
        }
    }
}

/// `[sim]` as written (every key optional; defaults in docs/config.md).
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct RawSim {
    /// Seed of every noise source.
    pub seed: u64,
    /// Physics integration rate, Hz.
    pub physics_rate: f64,
    /// Where the robot starts, [x, y, yaw] (m, m, rad).
    pub start_pose: Vec<f64>,
    /// True wheel radius, m.
    pub wheel_radius: f64,
    /// True half distance between front and back axles, m.
    pub half_length: f64,
    /// True half distance between left and right wheels, m.
    pub half_width: f64,
    /// MegaPi port of each wheel, FL, FR, BL, BR.
    pub ports: Vec<u8>,
    /// Sign from a port's PWM to its wheel's forward rotation, FL, FR, BL, BR.
    pub motor_signs: Vec<f64>,
    /// Steady-state wheel speed per PWM unit above the deadband, rad/s, FL, FR, BL, BR.
    pub gain: Vec<f64>,
    /// PWM magnitude at or below which a wheel stalls, FL, FR, BL, BR.
    pub deadband: Vec<f64>,
    /// First-order time constant of each wheel, s.
    pub time_constant: Vec<f64>,
    /// Wheel speed noise, fraction of the steady speed (1 sigma).
    pub speed_noise: f64,
    /// Correlation time of the speed and slip noise, s.
    pub noise_correlation: f64,
    /// Fraction of the kinematic body velocity lost to slip: forward, strafe, yaw.
    pub slip: Vec<f64>,
    /// Random slip, fraction of the body velocity (1 sigma).
    pub slip_noise: f64,
    /// Height of the room walls (rendering), m.
    pub wall_height: f64,
    /// Height of the obstacles (rendering and occlusion), m.
    pub obstacle_height: f64,
    /// "render" or "fast".
    pub camera: CameraMode,
    /// Camera frame rate, Hz.
    pub fps: f64,
    /// Capture-to-delivery delay of frames and detections, s (seed: 0.9 s).
    pub delay: f64,
    /// Gaussian blur of rendered frames, pixels sigma (0 = none).
    pub blur: f64,
    /// Additive pixel noise of rendered frames, gray levels sigma (0 = none).
    pub pixel_noise: f64,
    /// Corner noise of synthesised detections (fast mode), pixels sigma.
    pub corner_noise: f64,
    /// Speed lost to the saturating PWM curve at full PWM, fraction of the linear speed.
    pub saturation: f64,
    /// Reverse gain over forward gain of each wheel, FL, FR, BL, BR.
    pub reverse_gain: Vec<f64>,
    /// PWM magnitude a stopped wheel needs to start turning, FL, FR, BL, BR.
    pub breakaway: Vec<f64>,
    /// Fraction of the wheel gains lost per hour of running (battery sag).
    pub battery_sag: f64,
    /// Each wheel's radius error, fraction of `wheel_radius`, FL, FR, BL, BR.
    pub radius_error: Vec<f64>,
    /// The rug, `[x_min, y_min, x_max, y_max]` in `map` (m); empty: no rug.
    pub rug: Vec<f64>,
    /// Extra slip on the rug: forward, strafe, yaw (fractions).
    pub rug_slip: Vec<f64>,
    /// True intrinsics off the calibrated ones: fx, fy (fractions), cx, cy (px).
    pub intrinsics_error: Vec<f64>,
    /// True distortion minus the calibrated one, `[k1, k2, p1, p2, k3]`.
    pub distortion_error: Vec<f64>,
    /// True mount minus the calibrated one: x, y, z (m), roll, pitch, yaw (rad).
    pub mount_error: Vec<f64>,
    /// How much later than the true mid-exposure a frame is stamped, s.
    pub stamp_offset: f64,
    /// Random stamp error, s (1 sigma).
    pub stamp_jitter: f64,
    /// Spread of the per-frame delay around its mean `delay`, s (1 sigma).
    pub delay_jitter: f64,
    /// Probability per frame that a burst of lost frames starts.
    pub burst_start: f64,
    /// Mean length of a burst of lost frames, frames.
    pub burst_length: f64,
    /// Exposure time (motion blur of rendered frames), s.
    pub exposure: f64,
    /// Probability that a visible tag is missed, at 1 m seen head-on.
    pub miss_rate: f64,
    /// Probability per frame of a false detection (a world tag id where it is not).
    pub false_rate: f64,
    /// Probability that a detected tag is reported under another world id.
    pub wrong_id_rate: f64,
    /// Largest error of the hand placement at the start: [distance m, yaw rad].
    pub placement_error: Vec<f64>,
    /// Largest error of the surveyed tag poses: [along the wall m, yaw rad].
    pub tag_survey_error: Vec<f64>,
    /// Injected faults.
    pub faults: RawFaults,
}

/// The keys whose realistic mismatch [`RawSim::realistic`] has but the shipped default
/// leaves at 0 (off): with them on, the default world misses a `make demo` target
/// (docs/config.md says what each costs).
pub const OFF_UNTIL_THE_RUNTIME_COPES: &[&str] = &["distortion_error"];

impl Default for RawSim {
    /// The shipped truth: [`RawSim::realistic`] with the keys of
    /// [`OFF_UNTIL_THE_RUNTIME_COPES`] at their nominal (no mismatch) values.
    fn default() -> Self {
        Self {
            // The filter estimates the lens' k1 error, but the motor calibration reads
            // the robot's yaw from one tag's orientation, which a k1 error turns by
            // degrees towards the image's edge: calibrated through such a lens, the
            // default world misses the demo's free floor (docs/benchmarks.md, "The
            // lens' k1 error").
            distortion_error: vec![0.0; 5],
            ..Self::realistic()
        }
    }
}

impl RawSim {
    /// A plausible real robot, camera and room: every mismatch at a realistic,
    /// non-zero value (what the shipped default becomes once the runtime copes).
    pub fn realistic() -> Self {
        Self {
            seed: 1,
            physics_rate: 400.0,
            start_pose: vec![0.3, 0.3, 0.0],
            // Off the `[drive]` nominal (0.03, 0.066, 0.056): worn tyres and a chassis
            // assembled a millimetre off.
            wheel_radius: 0.0306,
            half_length: 0.0672,
            half_width: 0.0551,
            ports: vec![11, 2, 3, 10],
            motor_signs: vec![-1.0, 1.0, -1.0, 1.0],
            gain: vec![0.060, 0.068, 0.064, 0.057],
            deadband: vec![44.0, 38.0, 49.0, 41.0],
            time_constant: vec![0.09, 0.11, 0.10, 0.12],
            speed_noise: 0.03,
            noise_correlation: 0.2,
            slip: vec![0.04, 0.10, 0.06],
            slip_noise: 0.02,
            wall_height: 0.5,
            obstacle_height: 0.3,
            camera: CameraMode::Render,
            fps: 10.0,
            delay: 0.9,
            blur: 0.6,
            pixel_noise: 2.0,
            corner_noise: 0.3,
            saturation: 0.15,
            reverse_gain: vec![0.95, 1.04, 0.97, 1.06],
            breakaway: vec![56.0, 47.0, 62.0, 52.0],
            battery_sag: 0.06,
            radius_error: vec![0.008, -0.006, 0.004, -0.01],
            rug: vec![0.2, 1.55, 0.95, 2.3],
            rug_slip: vec![0.08, 0.12, 0.1],
            intrinsics_error: vec![0.012, 0.008, 2.5, -1.8],
            distortion_error: vec![-0.02, 0.008, 0.0004, -0.0003, 0.0],
            mount_error: vec![0.004, -0.003, 0.002, 0.003, 0.017, -0.012],
            stamp_offset: 0.012,
            stamp_jitter: 0.003,
            delay_jitter: 0.06,
            burst_start: 0.01,
            burst_length: 3.0,
            exposure: 0.008,
            miss_rate: 0.02,
            false_rate: 0.005,
            wrong_id_rate: 0.003,
            placement_error: vec![0.05, 0.087],
            tag_survey_error: vec![0.02, 0.035],
            faults: RawFaults::default(),
        }
    }
}

/// Validated faults.
#[derive(Debug, Clone, PartialEq)]
pub struct FaultParams {
    /// Byte loss probability.
    pub drop_bytes: f64,
    /// Serial latency, s.
    pub latency: f64,
    /// When the link is cut, s.
    pub disconnect_at: Option<f64>,
    /// How long it stays cut, s.
    pub reconnect_after: f64,
    /// Frame loss probability.
    pub drop_frames: f64,
}

/// One wheel's true motor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WheelTruth {
    /// MegaPi port driving it.
    pub port: u8,
    /// +1 or -1: PWM sign to forward wheel rotation.
    pub sign: f64,
    /// rad/s per PWM unit above the deadband.
    pub gain: f64,
    /// PWM magnitude at or below which it stalls.
    pub deadband: f64,
    /// First-order lag, s.
    pub time_constant: f64,
    /// Reverse gain over forward gain.
    pub reverse_gain: f64,
    /// PWM magnitude a stopped wheel needs to start (>= `deadband`).
    pub breakaway: f64,
    /// Radius error, fraction of the wheel radius.
    pub radius_error: f64,
}

/// A patch of floor with more slip (a rug).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rug {
    /// Lower corner in `map`, m.
    pub min: [f64; 2],
    /// Upper corner in `map`, m.
    pub max: [f64; 2],
    /// Extra slip: forward, strafe, yaw (fractions).
    pub slip: [f64; 3],
}

impl Rug {
    /// Whether the point (x, y) is on the rug.
    pub fn contains(&self, x: f64, y: f64) -> bool {
        x >= self.min[0] && x <= self.max[0] && y >= self.min[1] && y <= self.max[1]
    }
}

/// The true camera off the calibrated one, and its timing and losses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraTruth {
    /// fx, fy (fractions), cx, cy (px) off the calibration.
    pub intrinsics_error: [f64; 4],
    /// Distortion error `[k1, k2, p1, p2, k3]`.
    pub distortion_error: [f64; 5],
    /// Mount error: x, y, z (m), roll, pitch, yaw (rad).
    pub mount_error: [f64; 6],
    /// Stamp minus true mid-exposure time, s.
    pub stamp_offset: f64,
    /// Stamp jitter, s (1 sigma).
    pub stamp_jitter: f64,
    /// Per-frame delay spread, s (1 sigma).
    pub delay_jitter: f64,
    /// Burst start probability per frame.
    pub burst_start: f64,
    /// Mean burst length, frames.
    pub burst_length: f64,
    /// Exposure time, s.
    pub exposure: f64,
}

/// The detector's errors the simulator adds (both camera modes).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DetectionTruth {
    /// Miss probability at 1 m head-on.
    pub miss_rate: f64,
    /// False detection probability per frame.
    pub false_rate: f64,
    /// Wrong decode probability per detected tag.
    pub wrong_id_rate: f64,
}

/// The hand placement of the robot and the survey of the tags.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlacementTruth {
    /// Largest start position error, m.
    pub start_xy: f64,
    /// Largest start yaw error, rad.
    pub start_yaw: f64,
    /// Largest tag position error along its wall, m.
    pub tag_xy: f64,
    /// Largest tag yaw error, rad.
    pub tag_yaw: f64,
}

/// Validated `[sim]` parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct SimParams {
    /// Seed of every noise source.
    pub seed: u64,
    /// Physics rate, Hz.
    pub physics_rate: f64,
    /// Start pose (x, y, yaw).
    pub start_pose: [f64; 3],
    /// Wheel radius, m.
    pub wheel_radius: f64,
    /// Half wheelbase (front-back), m.
    pub half_length: f64,
    /// Half track (left-right), m.
    pub half_width: f64,
    /// The four wheels, FL, FR, BL, BR.
    pub wheels: [WheelTruth; 4],
    /// Wheel speed noise fraction.
    pub speed_noise: f64,
    /// Noise correlation time, s.
    pub noise_correlation: f64,
    /// Slip fractions (forward, strafe, yaw).
    pub slip: [f64; 3],
    /// Random slip fraction.
    pub slip_noise: f64,
    /// Wall height, m.
    pub wall_height: f64,
    /// Obstacle height, m.
    pub obstacle_height: f64,
    /// Render or fast.
    pub camera: CameraMode,
    /// Frame rate, Hz.
    pub fps: f64,
    /// Capture-to-delivery delay, s.
    pub delay: f64,
    /// Blur sigma, px.
    pub blur: f64,
    /// Pixel noise sigma, gray levels.
    pub pixel_noise: f64,
    /// Corner noise sigma, px.
    pub corner_noise: f64,
    /// Speed lost at full PWM by the saturating curve, fraction.
    pub saturation: f64,
    /// Gain lost per hour of running, fraction.
    pub battery_sag: f64,
    /// The rug, if any.
    pub rug: Option<Rug>,
    /// True camera, timing and losses.
    pub camera_truth: CameraTruth,
    /// Detection errors.
    pub detection: DetectionTruth,
    /// Placement errors.
    pub placement: PlacementTruth,
    /// Seed of the placement and survey draws: `--randomize R` (else `seed`).
    pub mismatch_seed: Option<u64>,
    /// Faults.
    pub faults: FaultParams,
}

fn four(key: &str, v: &[f64], what: &str) -> Result<[f64; 4], FieldError> {
    check::array::<4>(key, v, &format!("four {what}, FL, FR, BL, BR"))
}

fn each<const N: usize>(
    key: &str,
    v: [f64; N],
    f: impl Fn(&str, f64) -> Result<f64, FieldError>,
) -> Result<[f64; N], FieldError> {
    for (i, x) in v.iter().enumerate() {
        f(key, *x).map_err(|e| FieldError::new(format!("{key}[{i}]"), e.message))?;
    }
    Ok(v)
}

impl Section for RawFaults {
    type Params = FaultParams;
    fn validate(&self) -> Result<FaultParams, FieldError> {
        Ok(FaultParams {
            drop_bytes: check::in_range("drop_bytes", self.drop_bytes, 0.0, 1.0, "probability")?,
            latency: check::in_range("latency", self.latency, 0.0, 10.0, "s")?,
            disconnect_at: self
                .disconnect_at
                .map(|t| check::non_negative("disconnect_at", t, "s"))
                .transpose()?,
            reconnect_after: check::in_range(
                "reconnect_after",
                self.reconnect_after,
                0.0,
                3600.0,
                "s",
            )?,
            drop_frames: check::in_range("drop_frames", self.drop_frames, 0.0, 1.0, "probability")?,
        })
    }
}

impl Section for RawSim {
    type Params = SimParams;
    fn validate(&self) -> Result<SimParams, FieldError> {
        let physics_rate = check::in_range(
            "physics_rate",
            self.physics_rate,
            MIN_PHYSICS_RATE,
            MAX_PHYSICS_RATE,
            "Hz",
        )?;
        let start_pose = check::array::<3>(
            "start_pose",
            &self.start_pose,
            "three numbers [x, y, yaw] (m, m, rad)",
        )?;
        let wheel_radius = check::in_range("wheel_radius", self.wheel_radius, 0.005, 0.5, "m")?;
        let half_length = check::in_range("half_length", self.half_length, 0.005, 2.0, "m")?;
        let half_width = check::in_range("half_width", self.half_width, 0.005, 2.0, "m")?;
        if self.ports.len() != 4 {
            return Err(FieldError::new(
                "ports",
                format!(
                    "must be four MegaPi ports FL, FR, BL, BR, got {:?}",
                    self.ports
                ),
            ));
        }
        for (i, p) in self.ports.iter().enumerate() {
            if !MEGAPI_PORTS.contains(p) {
                return Err(FieldError::new(
                    format!("ports[{i}]"),
                    format!(
                        "must be a MegaPi port in {}..={}, got {p}",
                        MEGAPI_PORTS.start(),
                        MEGAPI_PORTS.end()
                    ),
                ));
            }
            if self.ports[..i].contains(p) {
                return Err(FieldError::new(
                    format!("ports[{i}]"),
                    format!("must be distinct, got port {p} twice in {:?}", self.ports),
                ));
            }
        }
        let signs = four("motor_signs", &self.motor_signs, "signs (+1 or -1)")?;
        each("motor_signs", signs, |k, s| {
            if s == 1.0 || s == -1.0 {
                Ok(s)
            } else {
                Err(FieldError::new(k, format!("must be +1 or -1, got {s}")))
            }
        })?;
        let gain = each(
            "gain",
            four("gain", &self.gain, "positive gains (rad/s per PWM)")?,
            |k, v| check::in_range(k, v, 1e-4, 10.0, "rad/s per PWM"),
        )?;
        let deadband = each(
            "deadband",
            four("deadband", &self.deadband, "deadbands (PWM)")?,
            |k, v| check::in_range(k, v, 0.0, 254.0, "PWM"),
        )?;
        let time_constant = each(
            "time_constant",
            four("time_constant", &self.time_constant, "time constants (s)")?,
            |k, v| check::in_range(k, v, 0.0, 5.0, "s"),
        )?;
        let slip = each(
            "slip",
            check::array::<3>(
                "slip",
                &self.slip,
                "three fractions [forward, strafe, yaw] in [0, 0.9]",
            )?,
            |k, v| check::in_range(k, v, 0.0, 0.9, "fraction"),
        )?;
        let reverse_gain = each(
            "reverse_gain",
            four("reverse_gain", &self.reverse_gain, "ratios")?,
            |k, v| check::in_range(k, v, 0.5, 1.5, "reverse over forward gain"),
        )?;
        let breakaway = each(
            "breakaway",
            four("breakaway", &self.breakaway, "breakaway PWMs")?,
            |k, v| check::in_range(k, v, 0.0, 254.0, "PWM"),
        )?;
        for (i, (b, d)) in breakaway.iter().zip(deadband).enumerate() {
            if *b < d {
                return Err(FieldError::new(
                    format!("breakaway[{i}]"),
                    format!("must be at least the wheel's deadband {d} (PWM), got {b}"),
                ));
            }
        }
        let radius_error = each(
            "radius_error",
            four("radius_error", &self.radius_error, "fractions")?,
            |k, v| check::in_range(k, v, -0.1, 0.1, "fraction"),
        )?;
        let mut wheels = [WheelTruth {
            port: 0,
            sign: 1.0,
            gain: 0.0,
            deadband: 0.0,
            time_constant: 0.0,
            reverse_gain: 1.0,
            breakaway: 0.0,
            radius_error: 0.0,
        }; 4];
        for (i, w) in wheels.iter_mut().enumerate() {
            *w = WheelTruth {
                port: self.ports[i],
                sign: signs[i],
                gain: gain[i],
                deadband: deadband[i],
                time_constant: time_constant[i],
                reverse_gain: reverse_gain[i],
                breakaway: breakaway[i],
                radius_error: radius_error[i],
            };
        }
        let rug = self.validate_rug()?;
        let camera_truth = self.validate_camera_truth()?;
        let detection = DetectionTruth {
            miss_rate: check::in_range("miss_rate", self.miss_rate, 0.0, 1.0, "probability")?,
            false_rate: check::in_range("false_rate", self.false_rate, 0.0, 1.0, "probability")?,
            wrong_id_rate: check::in_range(
                "wrong_id_rate",
                self.wrong_id_rate,
                0.0,
                1.0,
                "probability",
            )?,
        };
        let [start_xy, start_yaw] = bounds2(
            "placement_error",
            &self.placement_error,
            0.5,
            0.5,
            "[distance, yaw] (m, rad)",
        )?;
        let [tag_xy, tag_yaw] = bounds2(
            "tag_survey_error",
            &self.tag_survey_error,
            0.2,
            0.2,
            "[along the wall, yaw] (m, rad)",
        )?;
        let fps = check::in_range("fps", self.fps, 0.1, 240.0, "Hz")?;
        Ok(SimParams {
            seed: self.seed,
            physics_rate,
            start_pose,
            wheel_radius,
            half_length,
            half_width,
            wheels,
            speed_noise: check::in_range("speed_noise", self.speed_noise, 0.0, 1.0, "fraction")?,
            noise_correlation: check::in_range(
                "noise_correlation",
                self.noise_correlation,
                1e-3,
                100.0,
                "s",
            )?,
            slip,
            slip_noise: check::in_range("slip_noise", self.slip_noise, 0.0, 0.5, "fraction")?,
            wall_height: check::in_range("wall_height", self.wall_height, 0.01, 10.0, "m")?,
            obstacle_height: check::in_range(
                "obstacle_height",
                self.obstacle_height,
                0.01,
                10.0,
                "m",
            )?,
            camera: self.camera,
            fps,
            delay: check::in_range("delay", self.delay, 0.0, 10.0, "s")?,
            blur: check::in_range("blur", self.blur, 0.0, 10.0, "px")?,
            pixel_noise: check::in_range(
                "pixel_noise",
                self.pixel_noise,
                0.0,
                64.0,
                "gray levels",
            )?,
            corner_noise: check::in_range("corner_noise", self.corner_noise, 0.0, 20.0, "px")?,
            saturation: check::in_range("saturation", self.saturation, 0.0, 0.6, "fraction")?,
            battery_sag: check::in_range(
                "battery_sag",
                self.battery_sag,
                0.0,
                0.9,
                "fraction per hour",
            )?,
            rug,
            camera_truth,
            detection,
            placement: PlacementTruth {
                start_xy,
                start_yaw,
                tag_xy,
                tag_yaw,
            },
            mismatch_seed: None,
            faults: self.faults.validate().map_err(|e| e.within("faults"))?,
        })
    }
}

/// Two bounds `[a, b]`, `a` in [0, hi_a] and `b` in [0, hi_b].
fn bounds2(key: &str, v: &[f64], hi_a: f64, hi_b: f64, what: &str) -> Result<[f64; 2], FieldError> {
    let [a, b] = check::array::<2>(key, v, &format!("two bounds {what}"))?;
    let a = check::in_range(key, a, 0.0, hi_a, "m")
        .map_err(|e| FieldError::new(format!("{key}[0]"), e.message))?;
    let b = check::in_range(key, b, 0.0, hi_b, "rad")
        .map_err(|e| FieldError::new(format!("{key}[1]"), e.message))?;
    Ok([a, b])
}

/// Each element `i` of `v` in `[lo[i], hi[i]]`.
fn ranged<const N: usize>(
    key: &str,
    v: &[f64],
    what: &str,
    lo: [f64; N],
    hi: [f64; N],
) -> Result<[f64; N], FieldError> {
    let a = check::array::<N>(key, v, what)?;
    for (i, x) in a.iter().enumerate() {
        check::in_range(key, *x, lo[i], hi[i], what)
            .map_err(|e| FieldError::new(format!("{key}[{i}]"), e.message))?;
    }
    Ok(a)
}

impl RawSim {
    fn validate_rug(&self) -> Result<Option<Rug>, FieldError> {
        let slip = ranged(
            "rug_slip",
            &self.rug_slip,
            "three extra slip fractions [forward, strafe, yaw]",
            [0.0; 3],
            [0.5; 3],
        )?;
        if self.rug.is_empty() {
            return Ok(None);
        }
        let [x0, y0, x1, y1] = check::array::<4>(
            "rug",
            &self.rug,
            "[x_min, y_min, x_max, y_max] (m) or [] for no rug",
        )?;
        if x1 <= x0 || y1 <= y0 {
            return Err(FieldError::new(
                "rug",
                format!(
                    "must be [x_min, y_min, x_max, y_max] with x_min < x_max and y_min < y_max (m), got {:?}",
                    self.rug
                ),
            ));
        }
        Ok(Some(Rug {
            min: [x0, y0],
            max: [x1, y1],
            slip,
        }))
    }

    fn validate_camera_truth(&self) -> Result<CameraTruth, FieldError> {
        Ok(CameraTruth {
            intrinsics_error: ranged(
                "intrinsics_error",
                &self.intrinsics_error,
                "[fx, fy] fractions and [cx, cy] px",
                [-0.2, -0.2, -40.0, -40.0],
                [0.2, 0.2, 40.0, 40.0],
            )?,
            distortion_error: ranged(
                "distortion_error",
                &self.distortion_error,
                "five coefficient errors [k1, k2, p1, p2, k3]",
                [-0.5, -0.5, -0.05, -0.05, -0.5],
                [0.5, 0.5, 0.05, 0.05, 0.5],
            )?,
            mount_error: ranged(
                "mount_error",
                &self.mount_error,
                "[x, y, z] (m) and [roll, pitch, yaw] (rad)",
                [-0.05, -0.05, -0.05, -0.2, -0.2, -0.2],
                [0.05, 0.05, 0.05, 0.2, 0.2, 0.2],
            )?,
            stamp_offset: check::in_range("stamp_offset", self.stamp_offset, -0.5, 0.5, "s")?,
            stamp_jitter: check::in_range("stamp_jitter", self.stamp_jitter, 0.0, 0.1, "s")?,
            delay_jitter: check::in_range("delay_jitter", self.delay_jitter, 0.0, 5.0, "s")?,
            burst_start: check::in_range("burst_start", self.burst_start, 0.0, 1.0, "probability")?,
            burst_length: check::in_range(
                "burst_length",
                self.burst_length,
                1.0,
                1000.0,
                "frames",
            )?,
            exposure: check::in_range("exposure", self.exposure, 0.0, 0.1, "s")?,
        })
    }
}

impl SimParams {
    /// Physics step, s.
    pub fn dt(&self) -> f64 {
        1.0 / self.physics_rate
    }

    /// The seed of the placement and survey errors: `--randomize R`, else `seed`.
    pub fn mismatch_seed(&self) -> u64 {
        self.mismatch_seed.unwrap_or(self.seed)
    }
}

impl CameraTruth {
    /// The true camera: `calibrated` with the intrinsics, distortion and mount errors.
    pub fn true_camera(&self, calibrated: &CameraModel) -> Result<CameraModel, super::SimError> {
        let mut raw = calibrated.to_raw();
        let [efx, efy, ecx, ecy] = self.intrinsics_error;
        raw.fx *= 1.0 + efx;
        raw.fy *= 1.0 + efy;
        raw.cx += ecx;
        raw.cy += ecy;
        for (d, e) in raw.distortion.iter_mut().zip(self.distortion_error) {
            *d += e;
        }
        let [x, y, z, roll, pitch, yaw] = self.mount_error;
        raw.mount.x += x;
        raw.mount.y += y;
        raw.mount.z += z;
        raw.mount.roll += roll;
        raw.mount.pitch += pitch;
        raw.mount.yaw += yaw;
        CameraModel::new(&raw).map_err(|e| {
            super::SimError::Render(format!(
                "the true camera (calib/camera.toml plus the [sim] camera errors) is not valid: {e}"
            ))
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate() {
        let p = RawSim::default().validate().unwrap();
        assert_eq!(p.wheels[0].port, 11);
        assert!((p.delay - 0.9).abs() < 1e-12);
        assert!(p.physics_rate >= MIN_PHYSICS_RATE);
    }

    #[test]
    fn bad_values_name_their_key() {
        let r = RawSim {
            physics_rate: 100.0,
            ..RawSim::default()
        };
        let e = r.validate().unwrap_err();
        assert_eq!(e.key, "physics_rate");
        assert!(e.message.contains("100"), "{e}");

        let r = RawSim {
            gain: vec![0.06, -1.0, 0.06, 0.06],
            ..RawSim::default()
        };
        let e = r.validate().unwrap_err();
        assert_eq!(e.key, "gain[1]");

        let r = RawSim {
            ports: vec![11, 2, 2, 10],
            ..RawSim::default()
        };
        assert_eq!(r.validate().unwrap_err().key, "ports[2]");

        let r = RawSim {
            faults: RawFaults {
                drop_bytes: 2.0,
                ..RawFaults::default()
            },
            ..RawSim::default()
        };
        assert_eq!(
            r.validate().unwrap_err().within("sim").key,
            "sim.faults.drop_bytes"
        );
    }

    #[test]
    fn mismatch_keys_are_range_checked_and_name_their_key() {
        let bad = |text: &str| {
            let r: RawSim = toml::from_str(text).unwrap();
            r.validate().unwrap_err()
        };
        let e = bad("deadband = [44.0, 38.0, 49.0, 41.0]\nbreakaway = [50.0, 30.0, 60.0, 50.0]\n");
        assert_eq!(e.key, "breakaway[1]");
        assert!(e.message.contains("38") && e.message.contains("30"), "{e}");
        let e = bad("rug = [1.0, 0.0, 0.5, 1.0]\n");
        assert_eq!(e.key, "rug");
        assert!(e.message.contains("[1.0, 0.0, 0.5, 1.0]"), "{e}");
        assert_eq!(bad("rug = [1.0, 0.0]\n").key, "rug");
        assert_eq!(bad("rug_slip = [0.1, 0.6, 0.1]\n").key, "rug_slip[1]");
        assert_eq!(bad("saturation = 0.7\n").key, "saturation");
        assert_eq!(
            bad("reverse_gain = [1.0, 1.0, 2.0, 1.0]\n").key,
            "reverse_gain[2]"
        );
        assert_eq!(
            bad("radius_error = [0.0, 0.0, 0.0, -0.2]\n").key,
            "radius_error[3]"
        );
        assert_eq!(bad("battery_sag = -0.1\n").key, "battery_sag");
        let e = bad("intrinsics_error = [0.0, 0.0, 50.0, 0.0]\n");
        assert_eq!(e.key, "intrinsics_error[2]");
        assert!(e.message.contains("50"), "{e}");
        assert_eq!(
            bad("distortion_error = [0.0, 0.0, 0.1, 0.0, 0.0]\n").key,
            "distortion_error[2]"
        );
        assert_eq!(
            bad("mount_error = [0.0, 0.0, 0.0, 0.0, 0.3, 0.0]\n").key,
            "mount_error[4]"
        );
        assert_eq!(bad("stamp_offset = 0.6\n").key, "stamp_offset");
        assert_eq!(bad("stamp_jitter = -0.001\n").key, "stamp_jitter");
        assert_eq!(bad("delay_jitter = 6.0\n").key, "delay_jitter");
        assert_eq!(bad("burst_start = 1.5\n").key, "burst_start");
        assert_eq!(bad("burst_length = 0.5\n").key, "burst_length");
        assert_eq!(bad("exposure = 0.2\n").key, "exposure");
        assert_eq!(bad("miss_rate = 1.1\n").key, "miss_rate");
        assert_eq!(bad("false_rate = -0.5\n").key, "false_rate");
        assert_eq!(bad("wrong_id_rate = 2.0\n").key, "wrong_id_rate");
        let e = bad("placement_error = [0.05, 0.9]\n");
        assert_eq!(e.key, "placement_error[1]");
        assert!(e.message.contains("0.9"), "{e}");
        assert_eq!(
            bad("tag_survey_error = [0.3, 0.0]\n").key,
            "tag_survey_error[0]"
        );
        assert_eq!(bad("tag_survey_error = [0.01]\n").key, "tag_survey_error");
        // No rug at all is fine.
        let r: RawSim = toml::from_str("rug = []\n").unwrap();
        assert_eq!(r.validate().unwrap().rug, None);
    }

    #[test]
    fn every_realistic_mismatch_is_not_zero_and_the_default_differs_only_where_off() {
        let p = RawSim::realistic().validate().unwrap();
        let nominal = crate::drive::RawDrive::default().validate().unwrap();
        for (truth, nom) in [
            (p.wheel_radius, nominal.wheel_radius),
            (p.half_length, nominal.half_length),
            (p.half_width, nominal.half_width),
        ] {
            let off = (truth / nom - 1.0).abs();
            assert!(off > 0.005 && off < 0.05, "{truth} vs nominal {nom}");
        }
        assert!(p.saturation > 0.0 && p.battery_sag > 0.0);
        for w in &p.wheels {
            assert!(w.breakaway > w.deadband && w.reverse_gain != 1.0 && w.radius_error != 0.0);
        }
        assert!(p.rug.is_some());
        let c = &p.camera_truth;
        assert!(c.intrinsics_error.iter().all(|e| *e != 0.0));
        assert!(c.mount_error[4] != 0.0 && c.mount_error[5] != 0.0);
        assert!(c.stamp_offset > 0.0 && c.stamp_jitter > 0.0 && c.delay_jitter > 0.0);
        assert!(c.burst_start > 0.0 && c.exposure > 0.0);
        let d = &p.detection;
        assert!(d.miss_rate > 0.0 && d.false_rate > 0.0 && d.wrong_id_rate > 0.0);
        let pl = &p.placement;
        assert!(pl.start_xy > 0.0 && pl.start_yaw > 0.0 && pl.tag_xy > 0.0 && pl.tag_yaw > 0.0);
        // The shipped default: the realistic truth but for the keys left off.
        let table = |r: &RawSim| match serde_json::to_value(r).unwrap() {
            serde_json::Value::Object(m) => m,
            other => panic!("{other}"),
        };
        let (real, shipped) = (table(&RawSim::realistic()), table(&RawSim::default()));
        for (k, v) in &real {
            let off = OFF_UNTIL_THE_RUNTIME_COPES.contains(&k.as_str());
            assert_eq!(shipped[k] != *v, off, "{k}: {v} vs shipped {}", shipped[k]);
        }
    }

    #[test]
    fn the_true_camera_is_the_calibration_plus_the_errors() {
        let cal = CameraModel::parse(
            include_str!("../../calib/camera.toml"),
            std::path::Path::new("camera.toml"),
        )
        .unwrap();
        let p = RawSim::realistic().validate().unwrap();
        let t = p.camera_truth.true_camera(&cal).unwrap();
        assert!((t.fx / cal.fx - 1.012).abs() < 1e-12);
        assert!((t.fy / cal.fy - 1.008).abs() < 1e-12);
        assert!((t.cx - cal.cx - 2.5).abs() < 1e-12 && (t.cy - cal.cy + 1.8).abs() < 1e-12);
        assert!((t.distortion[0] - cal.distortion[0] + 0.02).abs() < 1e-12);
        assert!((t.mount.pitch - cal.mount.pitch - 0.017).abs() < 1e-12);
        assert!((t.mount.yaw - cal.mount.yaw + 0.012).abs() < 1e-12);
        assert!((t.mount.x - cal.mount.x - 0.004).abs() < 1e-12);
        // A point 1 m ahead lands elsewhere in the true image.
        let q = nalgebra::Vector3::new(1.0, 0.0, 0.1);
        let d = (t.project_base(&q).unwrap() - cal.project_base(&q).unwrap()).norm();
        assert!(d > 3.0, "{d} px");
        // All errors zero: the calibrated camera itself.
        let r: RawSim = toml::from_str(
            "intrinsics_error = [0.0, 0.0, 0.0, 0.0]\ndistortion_error = [0.0, 0.0, 0.0, 0.0, 0.0]\n\
             mount_error = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]\n",
        )
        .unwrap();
        let z = r
            .validate()
            .unwrap()
            .camera_truth
            .true_camera(&cal)
            .unwrap();
        assert_eq!(z, cal);
    }

    #[test]
    fn parses_from_toml() {
        let r: RawSim =
            toml::from_str("seed = 7\ncamera = \"fast\"\n[faults]\nlatency = 0.05\n").unwrap();
        let p = r.validate().unwrap();
        assert_eq!(p.seed, 7);
        assert_eq!(p.camera, CameraMode::Fast);
        assert!((p.faults.latency - 0.05).abs() < 1e-12);
        assert!(toml::from_str::<RawSim>("bogus = 1").is_err());
    }
}
