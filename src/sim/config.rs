//! `[sim]` config section: the simulator's TRUE robot (wheel gains, deadbands, lags,
//! noise, slip, wiring), its camera (rate, delay, render or fast mode, blur and noise)
//! and the faults it injects; the serde form and its validated parameters.
//!
//! The true values are deliberately different from the nominal calibration so that
//! `roomba calibrate` has something to find and the controller is tested against a
//! plant it does not know exactly.

use crate::settings::{check, FieldError, Section};
use serde::Deserialize;

/// Lowest physics rate accepted, Hz: the wheel lags (~0.1 s) and a 0.3 m/s robot
/// moving 1.5 mm per step need at least this to integrate and collide faithfully.
pub const MIN_PHYSICS_RATE: f64 = 200.0;
/// Highest physics rate accepted, Hz (beyond it the simulation only gets slower).
pub const MAX_PHYSICS_RATE: f64 = 20_000.0;
/// Valid MegaPi DC motor ports (M1..M4 = 1..4 with 9..12 their second channel on the
/// board's connectors; the rb5 robot uses 2, 3, 10, 11).
pub const MEGAPI_PORTS: std::ops::RangeInclusive<u8> = 1..=12;

/// How the simulated camera produces what the detector stage consumes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CameraMode {
    /// 640x480 gray frames rendered with OpenCV, detected by the real detector.
    Render,
    /// Detections synthesised from geometry (projected corners plus noise).
    Fast,
}

/// `[sim.faults]` as written.
#[derive(Debug, Clone, Deserialize)]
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
#[derive(Debug, Clone, Deserialize)]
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
    /// Injected faults.
    pub faults: RawFaults,
}

impl Default for RawSim {
    fn default() -> Self {
        Self {
            seed: 1,
            physics_rate: 400.0,
            start_pose: vec![0.3, 0.3, 0.0],
            wheel_radius: 0.03,
            half_length: 0.066,
            half_width: 0.056,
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
        let mut wheels = [WheelTruth {
            port: 0,
            sign: 1.0,
            gain: 0.0,
            deadband: 0.0,
            time_constant: 0.0,
        }; 4];
        for (i, w) in wheels.iter_mut().enumerate() {
            *w = WheelTruth {
                port: self.ports[i],
                sign: signs[i],
                gain: gain[i],
                deadband: deadband[i],
                time_constant: time_constant[i],
            };
        }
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
            faults: self.faults.validate().map_err(|e| e.within("faults"))?,
        })
    }
}

impl SimParams {
    /// Physics step, s.
    pub fn dt(&self) -> f64 {
        1.0 / self.physics_rate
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
