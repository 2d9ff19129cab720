//! `[vision]` config section: detector settings, pose acceptance and the measurement
//! covariance model; the serde form and its validated parameters.

use super::apriltag::{DetectorParams, TagFamily, MAX_HAMMING_LIMIT};
use crate::settings::{check, FieldError, Section};
use serde::Deserialize;

/// `[vision]` as written (every key optional).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RawVision {
    /// "tag36h11" (default), "tag25h9" or "tagStandard41h12".
    pub family: String,
    /// Quad detection on the image decimated by this factor (1 = full resolution).
    pub quad_decimate: f64,
    /// Blur (>0) or sharpen (<0) sigma before quad detection, px; 0 = off.
    pub quad_sigma: f64,
    /// Worker threads inside the C detector.
    pub nthreads: u32,
    /// Snap quad edges to image gradients at full resolution.
    pub refine_edges: bool,
    /// Sharpening of the sampled code bits.
    pub decode_sharpening: f64,
    /// Largest number of corrected bit errors accepted (0..=2).
    pub max_hamming: u32,
    /// Smallest decision margin accepted.
    pub min_decision_margin: f64,
    /// Largest accepted IPPE ambiguity ratio (best / second reprojection error, with
    /// `pixel_noise` added to both); 1 = accept everything.
    pub max_ambiguity: f64,
    /// Most Gauss-Newton iterations polishing each IPPE solution on the corner
    /// reprojection error (0 = IPPE as it is; default 6; a solution stops earlier where
    /// the next step would move its corners by under 0.02 px). The polish brings IPPE's
    /// closed-form pose to the least-squares one, which lowers the rotation error under
    /// corner noise and steadies head-on views, at a small fraction of the detector's
    /// CPU.
    pub polish_iterations: u32,
    /// Corner noise, px (1 sigma), the base of the covariance model.
    pub pixel_noise: f64,
    /// Growth of corner noise with the view angle theta: noise * (1 + gain (1/cos theta - 1)).
    pub view_angle_gain: f64,
    /// Multiplier on the first-order covariance (unmodelled errors: blur, rolling
    /// shutter, calibration).
    pub cov_scale: f64,
    /// Floor on the position sigma, m (extrinsic calibration error).
    pub min_sigma_xy: f64,
    /// Floor on the yaw sigma, rad.
    pub min_sigma_yaw: f64,
    /// Tags farther than this from the camera are dropped, m.
    pub max_distance: f64,
    /// Tags whose normal is more than this away from the line of sight are dropped, rad.
    pub max_view_angle: f64,
    /// Size of tags seen but not listed in `[world]` (SLAM), m.
    pub default_tag_size: f64,
    /// `[vision.camera]`: the webcam device and capture settings.
    pub camera: RawCameraSource,
}

impl Default for RawVision {
    fn default() -> Self {
        Self {
            family: "tag36h11".into(),
            quad_decimate: 2.0,
            quad_sigma: 0.0,
            nthreads: 1,
            refine_edges: true,
            decode_sharpening: 0.25,
            max_hamming: 1,
            min_decision_margin: 30.0,
            max_ambiguity: 0.6,
            polish_iterations: crate::vision::pose::DEFAULT_POLISH_ITERATIONS,
            pixel_noise: 0.5,
            view_angle_gain: 0.3,
            cov_scale: 2.0,
            min_sigma_xy: 0.01,
            min_sigma_yaw: 0.02,
            max_distance: 4.0,
            max_view_angle: 1.309,
            default_tag_size: crate::world::DEFAULT_TAG_SIZE,
            camera: RawCameraSource::default(),
        }
    }
}

/// How a measurement's covariance is built (see `pose::measurement_covariance`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CovarianceModel {
    /// Corner noise, px (1 sigma).
    pub pixel_noise: f64,
    /// Growth of corner noise with the view angle.
    pub view_angle_gain: f64,
    /// Multiplier on the first-order covariance.
    pub cov_scale: f64,
    /// Floor on the x and y sigma, m.
    pub min_sigma_xy: f64,
    /// Floor on the yaw sigma, rad.
    pub min_sigma_yaw: f64,
}

/// Validated `[vision]` parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct VisionParams {
    /// The C detector's settings.
    pub detector: DetectorParams,
    /// Largest accepted ambiguity ratio.
    pub max_ambiguity: f64,
    /// Gauss-Newton polish iterations on the IPPE solutions.
    pub polish_iterations: u32,
    /// Covariance model.
    pub covariance: CovarianceModel,
    /// Distance cut, m.
    pub max_distance: f64,
    /// Viewing angle cut, rad.
    pub max_view_angle: f64,
    /// Size of unlisted tags, m.
    pub default_tag_size: f64,
    /// Webcam settings.
    pub camera: CameraSourceParams,
}

impl Section for RawVision {
    type Params = VisionParams;
    fn validate(&self) -> Result<VisionParams, FieldError> {
        let family =
            TagFamily::parse(&self.family).map_err(|e| FieldError::new("family", e.to_string()))?;
        let quad_decimate = check::in_range("quad_decimate", self.quad_decimate, 1.0, 8.0, "")?;
        let quad_sigma = check::in_range("quad_sigma", self.quad_sigma, -5.0, 5.0, "px")?;
        if !(1..=64).contains(&self.nthreads) {
            return Err(FieldError::new(
                "nthreads",
                format!("must be an integer in [1, 64], got {}", self.nthreads),
            ));
        }
        let decode_sharpening =
            check::in_range("decode_sharpening", self.decode_sharpening, 0.0, 10.0, "")?;
        if self.max_hamming > MAX_HAMMING_LIMIT {
            return Err(FieldError::new(
                "max_hamming",
                format!(
                    "must be an integer in [0, {MAX_HAMMING_LIMIT}] (3 needs a decode table of hundreds of MB), got {}",
                    self.max_hamming
                ),
            ));
        }
        let min_decision_margin = check::in_range(
            "min_decision_margin",
            self.min_decision_margin,
            0.0,
            255.0,
            "",
        )?;
        let max_ambiguity = check::in_range("max_ambiguity", self.max_ambiguity, 0.0, 1.0, "")?;
        if self.polish_iterations > crate::vision::pose::MAX_POLISH_ITERATIONS {
            return Err(FieldError::new(
                "polish_iterations",
                format!(
                    "must be an integer in [0, {}], got {}",
                    crate::vision::pose::MAX_POLISH_ITERATIONS,
                    self.polish_iterations
                ),
            ));
        }
        let pixel_noise = check::in_range("pixel_noise", self.pixel_noise, 0.01, 10.0, "px")?;
        let view_angle_gain =
            check::in_range("view_angle_gain", self.view_angle_gain, 0.0, 10.0, "")?;
        let cov_scale = check::in_range("cov_scale", self.cov_scale, 0.1, 100.0, "")?;
        let min_sigma_xy = check::in_range("min_sigma_xy", self.min_sigma_xy, 0.0, 1.0, "m")?;
        let min_sigma_yaw = check::in_range("min_sigma_yaw", self.min_sigma_yaw, 0.0, 1.0, "rad")?;
        let max_distance = check::in_range("max_distance", self.max_distance, 0.05, 50.0, "m")?;
        let max_view_angle = check::in_range(
            "max_view_angle",
            self.max_view_angle,
            0.0,
            std::f64::consts::FRAC_PI_2,
            "rad",
        )?;
        let default_tag_size =
            check::in_range("default_tag_size", self.default_tag_size, 0.005, 2.0, "m")?;
        let camera = self.camera.validate().map_err(|e| e.within("camera"))?;
        Ok(VisionParams {
            camera,
            detector: DetectorParams {
                family,
                quad_decimate: quad_decimate as f32,
                quad_sigma: quad_sigma as f32,
                nthreads: self.nthreads,
                refine_edges: self.refine_edges,
                decode_sharpening,
                max_hamming: self.max_hamming,
                min_decision_margin: min_decision_margin as f32,
            },
            max_ambiguity,
            polish_iterations: self.polish_iterations,
            covariance: CovarianceModel {
                pixel_noise,
                view_angle_gain,
                cov_scale,
                min_sigma_xy,
                min_sigma_yaw,
            },
            max_distance,
            max_view_angle,
            default_tag_size,
        })
    }
}

/// Pixel format requested from the webcam.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
pub enum Fourcc {
    /// Motion JPEG: full frame rate at 640x480 over USB 2, decoded on the host.
    #[serde(rename = "MJPG")]
    Mjpg,
    /// Raw YUV 4:2:2: no decode cost, but limited by USB bandwidth.
    #[serde(rename = "YUYV")]
    Yuyv,
}

impl Fourcc {
    /// The four characters.
    pub fn chars(self) -> [char; 4] {
        match self {
            Fourcc::Mjpg => ['M', 'J', 'P', 'G'],
            Fourcc::Yuyv => ['Y', 'U', 'Y', 'V'],
        }
    }
}

/// `[vision.camera]` as written: the webcam device and its capture settings (the image
/// size comes from `calib/camera.toml`, which is only valid at that size).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RawCameraSource {
    /// `/dev/videoN` or a device index ("0").
    pub device: String,
    /// "MJPG" or "YUYV".
    pub fourcc: Fourcc,
    /// Requested frame rate, Hz.
    pub fps: f64,
    /// Longest wait for one frame before `Timeout`, s.
    pub read_timeout: f64,
    /// A gap between frames longer than this is reported as `Stalled`, s.
    pub stall_timeout: f64,
    /// Capture-to-grab latency assumed when the driver gives no timestamp, s.
    pub capture_offset: f64,
    /// Driver timestamps implying a frame older than this are not trusted, s.
    pub max_timestamp_age: f64,
}

impl Default for RawCameraSource {
    fn default() -> Self {
        Self {
            device: "/dev/video0".into(),
            fourcc: Fourcc::Mjpg,
            fps: 30.0,
            read_timeout: 1.0,
            stall_timeout: 0.5,
            capture_offset: 0.03,
            max_timestamp_age: 1.0,
        }
    }
}

/// Validated webcam settings.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraSourceParams {
    /// Device path or index.
    pub device: String,
    /// Pixel format.
    pub fourcc: Fourcc,
    /// Frame rate, Hz.
    pub fps: f64,
    /// Read timeout, s.
    pub read_timeout: f64,
    /// Stall limit, s.
    pub stall_timeout: f64,
    /// Fallback latency, s.
    pub capture_offset: f64,
    /// Largest trusted timestamp age, s.
    pub max_timestamp_age: f64,
}

impl Section for RawCameraSource {
    type Params = CameraSourceParams;
    fn validate(&self) -> Result<CameraSourceParams, FieldError> {
        if self.device.trim().is_empty() {
            return Err(FieldError::new(
                "device",
                "must be a device path like /dev/video0 or an index, got an empty string",
            ));
        }
        let fps = check::in_range("fps", self.fps, 1.0, 240.0, "Hz")?;
        let read_timeout = check::in_range("read_timeout", self.read_timeout, 0.05, 30.0, "s")?;
        let stall_timeout = check::in_range("stall_timeout", self.stall_timeout, 0.01, 30.0, "s")?;
        let capture_offset = check::in_range("capture_offset", self.capture_offset, 0.0, 2.0, "s")?;
        let max_timestamp_age =
            check::in_range("max_timestamp_age", self.max_timestamp_age, 0.01, 10.0, "s")?;
        Ok(CameraSourceParams {
            device: self.device.trim().to_string(),
            fourcc: self.fourcc,
            fps,
            read_timeout,
            stall_timeout,
            capture_offset,
            max_timestamp_age,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate() {
        let p = RawVision::default().validate().unwrap();
        assert_eq!(p.detector.family, TagFamily::Tag36h11);
        assert_eq!(p.detector, DetectorParams::default());
    }

    #[test]
    fn errors_name_key_and_value() {
        let raw: RawVision = toml::from_str("family = \"tag99\"").unwrap();
        let e = raw.validate().unwrap_err();
        assert_eq!(e.key, "family");
        assert!(e.message.contains("tag99"), "{}", e.message);
        let raw: RawVision = toml::from_str("max_hamming = 3").unwrap();
        let e = raw.validate().unwrap_err();
        assert!(e.key == "max_hamming" && e.message.contains('3'));
        let raw: RawVision = toml::from_str("quad_decimate = 0.5").unwrap();
        assert_eq!(raw.validate().unwrap_err().key, "quad_decimate");
        let raw: RawVision = toml::from_str("polish_iterations = 99").unwrap();
        let e = raw.validate().unwrap_err();
        assert!(
            e.key == "polish_iterations" && e.message.contains("99"),
            "{e:?}"
        );
        assert!(toml::from_str::<RawVision>("bogus = 1").is_err());
        let raw: RawVision = toml::from_str("[camera]\nfps = -1").unwrap();
        assert_eq!(raw.validate().unwrap_err().key, "camera.fps");
    }
}
