//! Points in the body frame on the wire.

use iceoryx2::prelude::*;
use wavecrab_gait::Vec3;

/// A point in the body frame, mm.
#[derive(
    Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, serde::Serialize, serde::Deserialize, schemars::JsonSchema,
)]
#[repr(C)]
pub struct PointMm {
    /// x, forward.
    #[serde(deserialize_with = "crate::nan::f64")]
    #[schemars(with = "Option<f64>")]
    pub x: f64,
    /// y, left.
    #[serde(deserialize_with = "crate::nan::f64")]
    #[schemars(with = "Option<f64>")]
    pub y: f64,
    /// z, up.
    #[serde(deserialize_with = "crate::nan::f64")]
    #[schemars(with = "Option<f64>")]
    pub z: f64,
}

impl From<Vec3> for PointMm {
    fn from(v: Vec3) -> Self {
        Self { x: v.x, y: v.y, z: v.z }
    }
}

impl From<PointMm> for Vec3 {
    fn from(p: PointMm) -> Self {
        Vec3::new(p.x, p.y, p.z)
    }
}

impl PointMm {
    /// Whether every coordinate is finite.
    pub fn is_finite(&self) -> bool {
        self.x.is_finite() && self.y.is_finite() && self.z.is_finite()
    }
}
