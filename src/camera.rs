//! Pinhole cameras: intrinsics, projection and back-projection.
//!
//! Convention (OpenCV / Kinect): x right, y down, z forward, pixel centres at integer coordinates,
//! `u = fx * x / z + cx`, `v = fy * y / z + cy`.

use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};

/// Pinhole intrinsics in pixels. `width`/`height` are the image size when known (0 = unknown).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    #[serde(default)]
    pub width: u32,
    #[serde(default)]
    pub height: u32,
}

impl Intrinsics {
    /// Parse `fx,fy,cx,cy` (as given on the command line).
    pub fn parse(text: &str) -> Result<Self> {
        let parts: Vec<&str> = text.split(',').map(str::trim).collect();
        if parts.len() != 4 {
            return Err(Error::invalid_argument("intrinsics", text, "expected four numbers fx,fy,cx,cy"));
        }
        let mut v = [0.0f64; 4];
        for (slot, part) in v.iter_mut().zip(&parts) {
            *slot = part.parse::<f64>().map_err(|_| {
                Error::invalid_argument("intrinsics", text, format!("{part:?} is not a number"))
            })?;
        }
        let k = Intrinsics { fx: v[0], fy: v[1], cx: v[2], cy: v[3], width: 0, height: 0 };
        k.validate("intrinsics")?;
        Ok(k)
    }

    /// Focal lengths must be finite and positive, centres finite.
    pub fn validate(&self, field: &str) -> Result<()> {
        let ok = self.fx.is_finite() && self.fy.is_finite() && self.fx > 0.0 && self.fy > 0.0;
        if !ok || !self.cx.is_finite() || !self.cy.is_finite() {
            return Err(Error::invalid_argument(
                field,
                format!("{},{},{},{}", self.fx, self.fy, self.cx, self.cy),
                "focal lengths must be positive and all values finite",
            ));
        }
        Ok(())
    }

    pub fn with_size(mut self, width: u32, height: u32) -> Self {
        self.width = width;
        self.height = height;
        self
    }

    /// Back-project pixel (u, v) at depth z (metres) to a camera-frame point.
    #[inline]
    pub fn unproject(&self, u: f64, v: f64, z: f64) -> [f32; 3] {
        [((u - self.cx) * z / self.fx) as f32, ((v - self.cy) * z / self.fy) as f32, z as f32]
    }

    /// Project a camera-frame point to (u, v, z); `None` behind the camera.
    #[inline]
    pub fn project(&self, p: [f32; 3]) -> Option<(f64, f64, f64)> {
        let z = p[2] as f64;
        if z <= 0.0 || !z.is_finite() {
            return None;
        }
        Some((self.fx * p[0] as f64 / z + self.cx, self.fy * p[1] as f64 / z + self.cy, z))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn project_inverts_unproject() {
        let k = Intrinsics { fx: 585.0, fy: 585.0, cx: 320.0, cy: 240.0, width: 640, height: 480 };
        let p = k.unproject(100.0, 50.0, 2.0);
        let (u, v, z) = k.project(p).unwrap();
        assert!((u - 100.0).abs() < 1e-3 && (v - 50.0).abs() < 1e-3 && (z - 2.0).abs() < 1e-6);
        assert!(k.project([0.0, 0.0, -1.0]).is_none());
    }

    #[test]
    fn parse_rejects_bad_text() {
        assert!(Intrinsics::parse("585,585,320,240").is_ok());
        let e = Intrinsics::parse("585,abc,320,240").unwrap_err();
        assert!(e.message.contains("abc"), "{}", e.message);
        assert!(Intrinsics::parse("1,2,3").is_err());
        assert!(Intrinsics::parse("0,1,2,3").is_err());
    }
}
