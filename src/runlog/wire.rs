//! Lossless JSON forms of the values inside a run-log `Record`: every `f64` is written
//! with its shortest round-trip digits (serde_json's ryu; parsed back with the
//! `float_roundtrip` feature), non-finite values as the strings `"NaN"`, `"inf"` and
//! `"-inf"`, so a record read back is bit-identical to the one written (NaN payloads
//! aside: every NaN reads back as `f64::NAN`).

use crate::geometry::Pose2;
use crate::msg::{PoseEstimate, TagMeasurement, Twist, WheelPwm};
use base64::Engine as _;
use nalgebra::Matrix3;
use serde::de::Error as _;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

/// An `f64` in its lossless JSON form.
#[derive(Debug, Clone, Copy)]
pub struct F(pub f64);

impl Serialize for F {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let v = self.0;
        if v.is_finite() {
            s.serialize_f64(v)
        } else if v.is_nan() {
            s.serialize_str("NaN")
        } else if v > 0.0 {
            s.serialize_str("inf")
        } else {
            s.serialize_str("-inf")
        }
    }
}

/// What a number may look like on the wire.
#[derive(Deserialize)]
#[serde(untagged)]
enum NumOrText {
    Num(f64),
    Text(String),
}

impl<'de> Deserialize<'de> for F {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<F, D::Error> {
        match NumOrText::deserialize(d)? {
            NumOrText::Num(v) => Ok(F(v)),
            NumOrText::Text(t) => match t.as_str() {
                "NaN" => Ok(F(f64::NAN)),
                "inf" => Ok(F(f64::INFINITY)),
                "-inf" => Ok(F(f64::NEG_INFINITY)),
                other => Err(D::Error::custom(format!(
                    "expected a number, \"NaN\", \"inf\" or \"-inf\", got {other:?}"
                ))),
            },
        }
    }
}

/// `#[serde(with = "wire::num")]` for a plain `f64` field.
pub mod num {
    use super::F;
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    /// Write `v` losslessly.
    pub fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        F(*v).serialize(s)
    }

    /// Read a lossless `f64`.
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        F::deserialize(d).map(|f| f.0)
    }
}

/// A pose on the wire.
#[derive(Serialize, Deserialize)]
pub struct WPose {
    x: F,
    y: F,
    yaw: F,
}

impl From<&Pose2> for WPose {
    fn from(p: &Pose2) -> Self {
        WPose {
            x: F(p.x),
            y: F(p.y),
            yaw: F(p.yaw),
        }
    }
}

impl From<WPose> for Pose2 {
    fn from(w: WPose) -> Self {
        // A struct literal, not Pose2::new: wrapping the yaw again could change its bits.
        Pose2 {
            x: w.x.0,
            y: w.y.0,
            yaw: w.yaw.0,
        }
    }
}

/// A 3x3 matrix on the wire, row-major.
#[derive(Serialize, Deserialize)]
pub struct WMat([[F; 3]; 3]);

impl From<&Matrix3<f64>> for WMat {
    fn from(m: &Matrix3<f64>) -> Self {
        WMat(std::array::from_fn(|r| {
            std::array::from_fn(|c| F(m[(r, c)]))
        }))
    }
}

impl From<WMat> for Matrix3<f64> {
    fn from(w: WMat) -> Self {
        Matrix3::from_fn(|r, c| w.0[r][c].0)
    }
}

/// A twist on the wire.
#[derive(Serialize, Deserialize)]
pub struct WTwist {
    vx: F,
    vy: F,
    wz: F,
}

impl From<&Twist> for WTwist {
    fn from(t: &Twist) -> Self {
        WTwist {
            vx: F(t.vx),
            vy: F(t.vy),
            wz: F(t.wz),
        }
    }
}

impl From<WTwist> for Twist {
    fn from(w: WTwist) -> Self {
        Twist::new(w.vx.0, w.vy.0, w.wz.0)
    }
}

/// Wheel PWM on the wire: `[fl, fr, bl, br]`.
#[derive(Serialize, Deserialize)]
pub struct WPwm([i16; 4]);

impl From<&WheelPwm> for WPwm {
    fn from(p: &WheelPwm) -> Self {
        WPwm(p.0)
    }
}

impl From<WPwm> for WheelPwm {
    fn from(w: WPwm) -> Self {
        WheelPwm(w.0)
    }
}

/// A pose estimate on the wire.
#[derive(Serialize, Deserialize)]
pub struct WEstimate {
    pose: WPose,
    cov: WMat,
}

impl From<&PoseEstimate> for WEstimate {
    fn from(e: &PoseEstimate) -> Self {
        WEstimate {
            pose: (&e.pose).into(),
            cov: (&e.cov).into(),
        }
    }
}

impl From<WEstimate> for PoseEstimate {
    fn from(w: WEstimate) -> Self {
        PoseEstimate {
            pose: w.pose.into(),
            cov: w.cov.into(),
        }
    }
}

/// One tag measurement on the wire.
#[derive(Serialize, Deserialize)]
pub struct WTag {
    id: u32,
    rel: WPose,
    cov: WMat,
    /// The lens sensitivity (absent in logs from before it: zero).
    #[serde(default)]
    lens: [f64; 3],
}

/// Tag measurements on the wire.
#[derive(Serialize, Deserialize)]
pub struct WTags(Vec<WTag>);

impl From<&Vec<TagMeasurement>> for WTags {
    fn from(v: &Vec<TagMeasurement>) -> Self {
        WTags(
            v.iter()
                .map(|m| WTag {
                    id: m.id,
                    rel: (&m.rel).into(),
                    cov: (&m.cov).into(),
                    lens: m.lens.into(),
                })
                .collect(),
        )
    }
}

impl From<WTags> for Vec<TagMeasurement> {
    fn from(w: WTags) -> Self {
        w.0.into_iter()
            .map(|t| TagMeasurement {
                id: t.id,
                rel: t.rel.into(),
                cov: t.cov.into(),
                lens: t.lens.into(),
            })
            .collect()
    }
}

/// One landmark estimate on the wire.
#[derive(Serialize, Deserialize)]
pub struct WLandmark {
    id: u32,
    pose: WPose,
    cov: WMat,
}

/// Landmark estimates on the wire.
#[derive(Serialize, Deserialize)]
pub struct WLandmarks(Vec<WLandmark>);

impl From<&Vec<(u32, Pose2, Matrix3<f64>)>> for WLandmarks {
    fn from(v: &Vec<(u32, Pose2, Matrix3<f64>)>) -> Self {
        WLandmarks(
            v.iter()
                .map(|(id, p, c)| WLandmark {
                    id: *id,
                    pose: p.into(),
                    cov: c.into(),
                })
                .collect(),
        )
    }
}

impl From<WLandmarks> for Vec<(u32, Pose2, Matrix3<f64>)> {
    fn from(w: WLandmarks) -> Self {
        w.0.into_iter()
            .map(|l| (l.id, l.pose.into(), l.cov.into()))
            .collect()
    }
}

/// One true tag on the wire.
#[derive(Serialize, Deserialize)]
pub struct WTrueTag {
    id: u32,
    pose: WPose,
}

/// True tags on the wire.
#[derive(Serialize, Deserialize)]
pub struct WTrueTags(Vec<WTrueTag>);

impl From<&Vec<(u32, Pose2)>> for WTrueTags {
    fn from(v: &Vec<(u32, Pose2)>) -> Self {
        WTrueTags(
            v.iter()
                .map(|(id, p)| WTrueTag {
                    id: *id,
                    pose: p.into(),
                })
                .collect(),
        )
    }
}

impl From<WTrueTags> for Vec<(u32, Pose2)> {
    fn from(w: WTrueTags) -> Self {
        w.0.into_iter().map(|t| (t.id, t.pose.into())).collect()
    }
}

/// Bytes on the wire: standard base64 text.
#[derive(Serialize, Deserialize)]
pub struct WBytes(String);

impl From<&Vec<u8>> for WBytes {
    fn from(v: &Vec<u8>) -> Self {
        WBytes(base64::engine::general_purpose::STANDARD.encode(v))
    }
}

impl WBytes {
    fn decode(self) -> Result<Vec<u8>, base64::DecodeError> {
        base64::engine::general_purpose::STANDARD.decode(self.0)
    }
}

/// `#[serde(with = "wire::bytes")]` for a `Vec<u8>` field (base64 text).
pub mod bytes {
    use super::WBytes;
    use serde::de::Error as _;
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    /// Write the bytes as base64.
    pub fn serialize<S: Serializer>(v: &Vec<u8>, s: S) -> Result<S::Ok, S::Error> {
        WBytes::from(v).serialize(s)
    }

    /// Read base64 bytes.
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<u8>, D::Error> {
        WBytes::deserialize(d)?
            .decode()
            .map_err(|e| D::Error::custom(format!("bad base64: {e}")))
    }
}

/// A `with` module for a field of type `$t` through the wire type `$w`.
macro_rules! via {
    ($name:ident, $t:ty, $w:ty) => {
        #[doc = concat!("`#[serde(with = \"wire::", stringify!($name), "\")]`: `", stringify!($t), "` through `", stringify!($w), "`.")]
        pub mod $name {
            use super::*;

            /// Write the field through its wire form.
            pub fn serialize<S: Serializer>(v: &$t, s: S) -> Result<S::Ok, S::Error> {
                <$w>::from(v).serialize(s)
            }

            /// Read the field from its wire form.
            pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<$t, D::Error> {
                <$w>::deserialize(d).map(Into::into)
            }
        }
    };
}

via!(pose, Pose2, WPose);
via!(twist, Twist, WTwist);
via!(pwm, WheelPwm, WPwm);
via!(estimate, PoseEstimate, WEstimate);
via!(tags, Vec<TagMeasurement>, WTags);
via!(landmarks, Vec<(u32, Pose2, Matrix3<f64>)>, WLandmarks);
via!(true_tags, Vec<(u32, Pose2)>, WTrueTags);

#[cfg(test)]
mod tests {
    use super::*;

    fn round(v: f64) -> f64 {
        let s = serde_json::to_string(&F(v)).unwrap();
        serde_json::from_str::<F>(&s).unwrap().0
    }

    #[test]
    fn tricky_values_round_trip_bit_identical() {
        for v in [
            0.0,
            -0.0,
            0.1 + 0.2,
            f64::MIN_POSITIVE,
            f64::MIN_POSITIVE / 3.0,
            f64::MAX,
            f64::MIN,
            f64::EPSILON,
            1e-300,
            std::f64::consts::PI,
            f64::INFINITY,
            f64::NEG_INFINITY,
        ] {
            assert_eq!(round(v).to_bits(), v.to_bits(), "{v:e}");
        }
        assert!(round(f64::NAN).is_nan());
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(2000))]
        #[test]
        fn any_finite_bit_pattern_round_trips(bits in proptest::prelude::any::<u64>()) {
            let v = f64::from_bits(bits);
            if !v.is_nan() {
                proptest::prop_assert_eq!(round(v).to_bits(), bits);
            }
        }
    }

    #[test]
    fn garbage_numbers_are_errors() {
        assert!(serde_json::from_str::<F>("\"lots\"").is_err());
        assert!(serde_json::from_str::<F>("[1]").is_err());
    }
}
