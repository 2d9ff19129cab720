//! The camera model: intrinsics, OpenCV distortion and the camera's mount on the robot,
//! loaded and validated from `calib/camera.toml`; projection of camera-frame points to
//! distorted pixels and the `base_link` <-> camera transforms.
//!
//! # Frames
//! * `base_link` (REP-103): x forward, y left, z up, origin on the floor under the
//!   robot's centre.
//! * camera *body* frame (`camera_link`, REP-103 style): origin at the optical centre,
//!   x along the optical axis, y left, z up. `[mount]` in `calib/camera.toml` gives this
//!   frame in `base_link` as x, y, z (m) and roll, pitch, yaw (rad, fixed axes X-Y-Z, i.e.
//!   `R = Rz(yaw) * Ry(pitch) * Rx(roll)`, as URDF/ROS). A level camera looking forward
//!   has roll = pitch = yaw = 0; a camera tilted down by 10 degrees has pitch = +0.1745
//!   (positive pitch turns x towards -z).
//! * camera *optical* frame (`camera`, OpenCV): z forward along the optical axis, x right,
//!   y down in the image. Every pixel-space computation (projection, `solvePnP`) is in
//!   this frame. Relative to the body frame it is the fixed rotation
//!   [`OPTICAL_IN_BODY`] (ROS's `camera_optical_frame`, rpy = (-pi/2, 0, -pi/2)).
//!
//! [`CameraModel::base_from_camera`] maps optical-frame points into `base_link`.

use super::error::VisionError;
use crate::settings::{check, load_toml, parse_validated, FieldError};
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector2, Vector3};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Columns are the optical frame's x (right), y (down), z (forward) axes expressed in the
/// camera body frame (x forward, y left, z up).
pub const OPTICAL_IN_BODY: [[f64; 3]; 3] = [
    // row-major: body x = optical z, body y = -optical x, body z = -optical y
    [0.0, 0.0, 1.0],
    [-1.0, 0.0, 0.0],
    [0.0, -1.0, 0.0],
];

/// Points closer than this to the camera plane (optical z, m) are not projected: the
/// pinhole model divides by z, and a point behind or at the lens has no image.
pub const MIN_DEPTH: f64 = 1e-3;

/// Largest accepted image side, px: guards against a corrupt file allocating gigabytes
/// in the renderer and the detector.
pub const MAX_IMAGE_SIDE: u32 = 8192;

/// Largest accepted |distortion coefficient|: real lenses stay far below; beyond this
/// the file is almost certainly garbage.
pub const MAX_DISTORTION: f64 = 100.0;

/// Largest accepted camera offset from the robot origin, m (a small robot).
pub const MAX_MOUNT_OFFSET: f64 = 2.0;

/// Radial distortion r^2 beyond which a projected point is refused: the polynomial
/// model folds back on itself far outside the calibrated field of view, so a point out
/// there would be drawn at a wrong, plausible-looking pixel.
pub const MAX_NORMALIZED_R2: f64 = 4.0;

/// The camera mount: the camera body frame in `base_link`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Mount {
    /// Forward offset of the optical centre from the robot origin, m.
    pub x: f64,
    /// Leftward offset, m.
    pub y: f64,
    /// Height of the optical centre above the floor, m.
    pub z: f64,
    /// Rotation about the body x axis (optical axis), rad.
    #[serde(default)]
    pub roll: f64,
    /// Rotation about the body y axis; positive tilts the camera down, rad.
    #[serde(default)]
    pub pitch: f64,
    /// Rotation about z; positive turns the camera to the left, rad.
    #[serde(default)]
    pub yaw: f64,
}

/// `calib/camera.toml` as written.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawCamera {
    /// False in a placeholder file (the shipped one: guessed intrinsics and mount);
    /// absent means measured (a file written before the key existed came from
    /// `roomba calibrate camera`).
    #[serde(default = "measured_when_absent")]
    pub measured: bool,
    /// Image width the intrinsics were calibrated for, px.
    pub width: u32,
    /// Image height, px.
    pub height: u32,
    /// Focal length along x, px.
    pub fx: f64,
    /// Focal length along y, px.
    pub fy: f64,
    /// Principal point x, px.
    pub cx: f64,
    /// Principal point y, px.
    pub cy: f64,
    /// OpenCV distortion `[k1, k2, p1, p2, k3]`; zeros if omitted.
    #[serde(default = "zero_distortion")]
    pub distortion: Vec<f64>,
    /// RMS reprojection error of the calibration that produced this file, px (informative).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rms: Option<f64>,
    /// The camera body frame in `base_link`.
    pub mount: Mount,
}

/// A file without `measured` predates the key: `roomba calibrate camera` wrote it.
fn measured_when_absent() -> bool {
    true
}

fn zero_distortion() -> Vec<f64> {
    vec![0.0; 5]
}

/// A validated pinhole camera with OpenCV (Brown-Conrady) distortion, mounted on the robot.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraModel {
    /// The values were measured (`roomba calibrate camera`), not a placeholder.
    pub measured: bool,
    /// Image width, px.
    pub width: u32,
    /// Image height, px.
    pub height: u32,
    /// Focal length along x, px.
    pub fx: f64,
    /// Focal length along y, px.
    pub fy: f64,
    /// Principal point x, px.
    pub cx: f64,
    /// Principal point y, px.
    pub cy: f64,
    /// `[k1, k2, p1, p2, k3]` (OpenCV order).
    pub distortion: [f64; 5],
    /// Calibration RMS, px, if known.
    pub rms: Option<f64>,
    /// The mount as written (kept so the model can be saved back unchanged).
    pub mount: Mount,
    /// Cached optical frame in `base_link` (derived from `mount`).
    base_from_camera: Isometry3<f64>,
}

impl RawCamera {
    /// Check ranges; errors name the key relative to the file's root.
    pub fn validate(&self) -> Result<CameraModel, FieldError> {
        let side = |key: &str, v: u32| {
            if (1..=MAX_IMAGE_SIDE).contains(&v) {
                Ok(v)
            } else {
                Err(FieldError::new(
                    key,
                    format!("must be an image side in [1, {MAX_IMAGE_SIDE}] px, got {v}"),
                ))
            }
        };
        let width = side("width", self.width)?;
        let height = side("height", self.height)?;
        let fx = check::positive("fx", self.fx, "px")?;
        let fy = check::positive("fy", self.fy, "px")?;
        let cx = check::in_range("cx", self.cx, 0.0, f64::from(width), "px")?;
        let cy = check::in_range("cy", self.cy, 0.0, f64::from(height), "px")?;
        let distortion = check::array::<5>(
            "distortion",
            &self.distortion,
            "five finite numbers [k1, k2, p1, p2, k3]",
        )?;
        if let Some(k) = distortion.iter().find(|k| k.abs() > MAX_DISTORTION) {
            return Err(FieldError::new(
                "distortion",
                format!("coefficients must lie in [-{MAX_DISTORTION}, {MAX_DISTORTION}], got {k}"),
            ));
        }
        let rms = match self.rms {
            Some(r) => Some(check::non_negative("rms", r, "px")?),
            None => None,
        };
        let m = &self.mount;
        let off = MAX_MOUNT_OFFSET;
        check::in_range("mount.x", m.x, -off, off, "m")?;
        check::in_range("mount.y", m.y, -off, off, "m")?;
        check::in_range("mount.z", m.z, 0.0, off, "m")?;
        let pi = std::f64::consts::PI;
        check::in_range("mount.roll", m.roll, -pi, pi, "rad")?;
        check::in_range("mount.pitch", m.pitch, -pi / 2.0, pi / 2.0, "rad")?;
        check::in_range("mount.yaw", m.yaw, -pi, pi, "rad")?;
        Ok(CameraModel {
            measured: self.measured,
            width,
            height,
            fx,
            fy,
            cx,
            cy,
            distortion,
            rms,
            mount: *m,
            base_from_camera: mount_isometry(m),
        })
    }
}

/// The optical frame in `base_link` for a mount.
fn mount_isometry(m: &Mount) -> Isometry3<f64> {
    let body = Rotation3::from_euler_angles(m.roll, m.pitch, m.yaw);
    let o = OPTICAL_IN_BODY;
    let optical = Rotation3::from_matrix_unchecked(Matrix3::new(
        o[0][0], o[0][1], o[0][2], o[1][0], o[1][1], o[1][2], o[2][0], o[2][1], o[2][2],
    ));
    Isometry3::from_parts(
        Translation3::new(m.x, m.y, m.z),
        UnitQuaternion::from_rotation_matrix(&(body * optical)),
    )
}

impl CameraModel {
    /// A model from explicit values (validated like a file). Used by the simulator and
    /// tests to build cameras without a file.
    pub fn new(raw: &RawCamera) -> Result<CameraModel, VisionError> {
        raw.validate().map_err(VisionError::CalibInvalid)
    }

    /// Read and validate `calib/camera.toml` (or any file of that shape). Errors name the
    /// file, the line and the key.
    pub fn load(path: &Path) -> Result<CameraModel, VisionError> {
        Ok(load_toml(path, "camera calibration", |raw: RawCamera| {
            raw.validate()
        })?)
    }

    /// Parse and validate TOML `text`, reporting errors against `path`.
    pub fn parse(text: &str, path: &Path) -> Result<CameraModel, VisionError> {
        Ok(parse_validated(text, path, |raw: RawCamera| {
            raw.validate()
        })?)
    }

    /// The serde form (to save after calibration).
    pub fn to_raw(&self) -> RawCamera {
        RawCamera {
            measured: self.measured,
            width: self.width,
            height: self.height,
            fx: self.fx,
            fy: self.fy,
            cx: self.cx,
            cy: self.cy,
            distortion: self.distortion.to_vec(),
            rms: self.rms,
            mount: self.mount,
        }
    }

    /// The same camera with other intrinsics (e.g. a fresh calibration), keeping the mount.
    pub fn with_intrinsics(
        &self,
        fx: f64,
        fy: f64,
        cx: f64,
        cy: f64,
        distortion: [f64; 5],
        rms: Option<f64>,
    ) -> Result<CameraModel, VisionError> {
        let mut raw = self.to_raw();
        raw.fx = fx;
        raw.fy = fy;
        raw.cx = cx;
        raw.cy = cy;
        raw.distortion = distortion.to_vec();
        raw.rms = rms;
        Self::new(&raw)
    }

    /// The 3x3 camera matrix K.
    pub fn k(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    /// True when all distortion coefficients are zero (projection is a pure pinhole).
    pub fn is_undistorted(&self) -> bool {
        self.distortion.iter().all(|&k| k == 0.0)
    }

    /// The optical frame in `base_link`: `p_base = base_from_camera() * p_cam`.
    pub fn base_from_camera(&self) -> Isometry3<f64> {
        self.base_from_camera
    }

    /// `base_link` in the optical frame: `p_cam = camera_from_base() * p_base`.
    pub fn camera_from_base(&self) -> Isometry3<f64> {
        self.base_from_camera.inverse()
    }

    /// Apply the distortion model to normalized image coordinates (x/z, y/z).
    pub fn distort_normalized(&self, n: Vector2<f64>) -> Vector2<f64> {
        let [k1, k2, p1, p2, k3] = self.distortion;
        let (x, y) = (n.x, n.y);
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        Vector2::new(
            x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
            y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
        )
    }

    /// Normalized coordinates to pixels (no distortion).
    pub fn normalized_to_pixel(&self, n: Vector2<f64>) -> Vector2<f64> {
        Vector2::new(self.fx * n.x + self.cx, self.fy * n.y + self.cy)
    }

    /// Pixels to normalized coordinates (no distortion).
    pub fn pixel_to_normalized(&self, p: Vector2<f64>) -> Vector2<f64> {
        Vector2::new((p.x - self.cx) / self.fx, (p.y - self.cy) / self.fy)
    }

    /// Project a point in the optical frame to its ideal (undistorted) pixel; `None`
    /// behind the camera.
    pub fn project_ideal(&self, p_cam: &Vector3<f64>) -> Option<Vector2<f64>> {
        if p_cam.z.is_nan() || p_cam.z < MIN_DEPTH {
            return None;
        }
        Some(self.normalized_to_pixel(Vector2::new(p_cam.x / p_cam.z, p_cam.y / p_cam.z)))
    }

    /// Project a point in the optical frame to its distorted pixel (what the sensor
    /// sees), as OpenCV `projectPoints` does. `None` behind the camera or so far off
    /// axis that the distortion polynomial is not trustworthy ([`MAX_NORMALIZED_R2`]).
    /// The pixel may lie outside the image; see [`CameraModel::in_image`].
    pub fn project(&self, p_cam: &Vector3<f64>) -> Option<Vector2<f64>> {
        if p_cam.z.is_nan() || p_cam.z < MIN_DEPTH {
            return None;
        }
        let n = Vector2::new(p_cam.x / p_cam.z, p_cam.y / p_cam.z);
        if !self.is_undistorted() && n.norm_squared() > MAX_NORMALIZED_R2 {
            return None;
        }
        Some(self.normalized_to_pixel(self.distort_normalized(n)))
    }

    /// Project a point given in `base_link`.
    pub fn project_base(&self, p_base: &Vector3<f64>) -> Option<Vector2<f64>> {
        self.project(&(self.camera_from_base() * nalgebra::Point3::from(*p_base)).coords)
    }

    /// Remove distortion from a pixel: the ideal pixel that [`CameraModel::project`]
    /// would have distorted onto it. Fixed-point iteration as OpenCV's `undistortPoints`
    /// (the vision stage itself uses OpenCV's; this one serves the renderer and tests).
    pub fn undistort_pixel(&self, p: Vector2<f64>) -> Vector2<f64> {
        /// Iterations: converges to < 1e-6 px for ordinary lenses within the image.
        const ITERATIONS: usize = 20;
        let d = self.pixel_to_normalized(p);
        let [k1, k2, p1, p2, k3] = self.distortion;
        let mut n = d;
        for _ in 0..ITERATIONS {
            let (x, y) = (n.x, n.y);
            let r2 = x * x + y * y;
            let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
            let dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
            let dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
            n = Vector2::new((d.x - dx) / radial, (d.y - dy) / radial);
        }
        self.normalized_to_pixel(n)
    }

    /// True when the pixel lies inside the image (pixel centres at integer coordinates,
    /// the image spans [-0.5, width - 0.5]).
    pub fn in_image(&self, p: &Vector2<f64>) -> bool {
        p.x >= -0.5
            && p.y >= -0.5
            && p.x <= f64::from(self.width) - 0.5
            && p.y <= f64::from(self.height) - 0.5
    }

    /// The optical frame in `map` for a robot at `robot` (floor pose): what the
    /// simulator renders from.
    pub fn camera_in_map(&self, robot: &crate::geometry::Pose2) -> Isometry3<f64> {
        floor_pose_to_isometry(robot, 0.0) * self.base_from_camera
    }

    /// OpenCV camera matrix (3x3, f64).
    pub fn camera_matrix_mat(&self) -> Result<opencv::core::Mat, VisionError> {
        let k = self.k();
        let rows = [
            [k[(0, 0)], k[(0, 1)], k[(0, 2)]],
            [k[(1, 0)], k[(1, 1)], k[(1, 2)]],
            [k[(2, 0)], k[(2, 1)], k[(2, 2)]],
        ];
        Ok(opencv::core::Mat::from_slice_2d(&rows)?)
    }

    /// OpenCV distortion vector (1x5, f64).
    pub fn dist_coeffs_mat(&self) -> Result<opencv::core::Mat, VisionError> {
        Ok(opencv::core::Mat::from_slice_2d(&[self.distortion])?)
    }

    /// The model as TOML text in the `calib/camera.toml` layout, with a header comment.
    pub fn to_toml(&self) -> Result<String, VisionError> {
        let body =
            toml::to_string(&self.to_raw()).map_err(|e| VisionError::CalibWrite(e.to_string()))?;
        Ok(format!("{CAMERA_TOML_HEADER}{body}"))
    }
}

/// Comment written at the top of a saved `camera.toml`.
pub const CAMERA_TOML_HEADER: &str = "\
# Camera intrinsics (OpenCV pinhole, px) and distortion [k1, k2, p1, p2, k3] for an image
# of width x height px; [mount] is the camera body frame (x along the optical axis, y left,
# z up) in base_link: x, y, z in m, roll, pitch, yaw in rad (R = Rz(yaw) Ry(pitch) Rx(roll);
# positive pitch looks down). The OpenCV optical frame (z forward, x right, y down) is
# derived from it.
";

/// A floor pose (x, y, yaw) lifted to 3D at height `z` (rotation about the vertical only).
pub fn floor_pose_to_isometry(p: &crate::geometry::Pose2, z: f64) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(p.x, p.y, z),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), p.yaw),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn raw() -> RawCamera {
        RawCamera {
            measured: true,
            width: 640,
            height: 480,
            fx: 500.0,
            fy: 500.0,
            cx: 319.5,
            cy: 239.5,
            distortion: vec![-0.1, 0.02, 0.001, -0.001, 0.0],
            rms: None,
            mount: Mount {
                x: 0.1,
                y: 0.0,
                z: 0.1,
                roll: 0.0,
                pitch: 0.0,
                yaw: 0.0,
            },
        }
    }

    #[test]
    fn optical_axis_points_forward_in_base_link() {
        let cam = CameraModel::new(&raw()).unwrap();
        let t = cam.base_from_camera();
        let z = t.rotation * Vector3::z();
        let x = t.rotation * Vector3::x();
        let y = t.rotation * Vector3::y();
        assert!((z - Vector3::x()).norm() < 1e-12, "optical z is base x");
        assert!(
            (x + Vector3::y()).norm() < 1e-12,
            "optical x is base -y (right)"
        );
        assert!(
            (y + Vector3::z()).norm() < 1e-12,
            "optical y is base -z (down)"
        );
        // A point 1 m ahead of the camera at its height lands on the principal point.
        let p = cam.project_base(&Vector3::new(1.1, 0.0, 0.1)).unwrap();
        assert!((p - Vector2::new(319.5, 239.5)).norm() < 1e-9);
        // A point to the left (base +y) lands left in the image (smaller u).
        assert!(cam.project_base(&Vector3::new(1.1, 0.2, 0.1)).unwrap().x < 319.5);
        // A point above lands higher in the image (smaller v).
        assert!(cam.project_base(&Vector3::new(1.1, 0.0, 0.3)).unwrap().y < 239.5);
    }

    #[test]
    fn positive_pitch_looks_down() {
        let mut r = raw();
        r.mount.pitch = 0.2;
        let cam = CameraModel::new(&r).unwrap();
        let z = cam.base_from_camera().rotation * Vector3::z();
        assert!(z.z < -0.19 && z.x > 0.97);
    }

    #[test]
    fn undistort_inverts_distort() {
        let cam = CameraModel::new(&raw()).unwrap();
        for &(x, y, z) in &[(0.3, -0.2, 1.0), (-0.5, 0.35, 1.2), (0.0, 0.0, 2.0)] {
            let p = Vector3::new(x, y, z);
            let d = cam.project(&p).unwrap();
            let u = cam.undistort_pixel(d);
            let ideal = cam.project_ideal(&p).unwrap();
            assert!((u - ideal).norm() < 1e-6, "{u} vs {ideal}");
        }
    }

    #[test]
    fn behind_camera_is_not_projected() {
        let cam = CameraModel::new(&raw()).unwrap();
        assert!(cam.project(&Vector3::new(0.0, 0.0, -1.0)).is_none());
        assert!(cam.project(&Vector3::new(0.0, 0.0, f64::NAN)).is_none());
    }

    #[test]
    fn toml_round_trip_and_errors_name_the_key() {
        let cam = CameraModel::new(&raw()).unwrap();
        let text = cam.to_toml().unwrap();
        let back = CameraModel::parse(&text, Path::new("c.toml")).unwrap();
        assert_eq!(back, cam);
        let bad = text.replace("fx = 500.0", "fx = -3.0");
        let err = CameraModel::parse(&bad, Path::new("c.toml")).unwrap_err();
        let msg = err.to_string();
        assert!(
            msg.contains("c.toml:") && msg.contains("fx") && msg.contains("-3"),
            "{msg}"
        );
        let err = CameraModel::parse("width = 3", Path::new("c.toml")).unwrap_err();
        assert!(
            matches!(
                err,
                VisionError::CalibFile(crate::settings::ConfigError::Parse { .. })
            ),
            "{err}"
        );
    }

    #[test]
    fn shipped_calibration_is_valid() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("calib/camera.toml");
        let cam = CameraModel::load(&path).unwrap();
        assert_eq!((cam.width, cam.height), (640, 480));
        assert!(cam.mount.z > 0.05 && cam.mount.z < 0.2);
        assert!(!cam.measured, "the shipped file is a placeholder");
    }

    #[test]
    fn measured_round_trips_and_absent_means_measured() {
        let cam = CameraModel::new(&raw()).unwrap();
        let text = cam.to_toml().unwrap();
        assert!(text.contains("measured = true"), "{text}");
        let old = text.replace("measured = true\n", "");
        assert_ne!(old, text);
        assert!(
            CameraModel::parse(&old, Path::new("c.toml"))
                .unwrap()
                .measured
        );
        let placeholder = text.replace("measured = true", "measured = false");
        assert!(
            !CameraModel::parse(&placeholder, Path::new("c.toml"))
                .unwrap()
                .measured
        );
    }
}
