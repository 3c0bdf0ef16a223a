//! Pinhole cameras: intrinsics, projection and back-projection.
//!
//! Convention (OpenCV / Kinect): x right, y down, z forward, pixel centres at integer coordinates,
//! `u = fx * x / z + cx`, `v = fy * y / z + cy`.

use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};

/// Pinhole intrinsics in pixels. `width`/`height` are the image size when known (0 = unknown).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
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

/// A z-buffer: per pixel, the depth (m, along the optical axis) of the nearest point, or
/// `f32::INFINITY` where no point projects.
#[derive(Debug, Clone)]
pub struct DepthImage {
    pub width: u32,
    pub height: u32,
    pub depth: Vec<f32>,
    /// The intrinsics of this image's pixel grid (scaled when rendered at a reduced size).
    pub intrinsics: Intrinsics,
}

impl DepthImage {
    #[inline]
    pub fn at(&self, u: u32, v: u32) -> f32 {
        self.depth[(v * self.width + u) as usize]
    }

    /// The pixel a camera-frame point falls in, with its depth; `None` outside the image or behind.
    #[inline]
    pub fn pixel_of(&self, p: [f32; 3]) -> Option<(u32, u32, f32)> {
        let (u, v, z) = self.intrinsics.project(p)?;
        // Pixel centres sit at integer coordinates: pixel k covers [k - 0.5, k + 0.5).
        let (u, v) = ((u + 0.5).floor(), (v + 0.5).floor());
        if u < 0.0 || v < 0.0 || u >= self.width as f64 || v >= self.height as f64 {
            return None;
        }
        Some((u as u32, v as u32, z as f32))
    }

    pub fn valid_pixels(&self) -> usize {
        self.depth.iter().filter(|d| d.is_finite()).count()
    }
}

impl Intrinsics {
    /// The same camera on an image `factor` times smaller (factor >= 1): pixel centres map as
    /// u' = (u + 0.5) / factor - 0.5.
    pub fn downscaled(&self, factor: u32) -> Intrinsics {
        let f = factor.max(1) as f64;
        Intrinsics {
            fx: self.fx / f,
            fy: self.fy / f,
            cx: (self.cx + 0.5) / f - 0.5,
            cy: (self.cy + 0.5) / f - 0.5,
            width: self.width.div_ceil(factor.max(1)),
            height: self.height.div_ceil(factor.max(1)),
        }
    }

    /// The same camera on a `width` x `height` pixel grid covering the same field of view
    /// (the stored size must be known): pixel centres map as u' = (u + 0.5) * sx - 0.5.
    /// Aspect changes stretch the axes independently (fx and fy scale separately).
    pub fn resized(&self, width: u32, height: u32) -> Intrinsics {
        let sx = width as f64 / self.width.max(1) as f64;
        let sy = height as f64 / self.height.max(1) as f64;
        Intrinsics {
            fx: self.fx * sx,
            fy: self.fy * sy,
            cx: (self.cx + 0.5) * sx - 0.5,
            cy: (self.cy + 0.5) * sy - 0.5,
            width,
            height,
        }
    }

    /// The image size: the stored one, or, when unknown (0), the smallest that holds every
    /// point of `points` (capped at 8192 pixels a side).
    pub fn size_for(&self, points: &[[f32; 3]]) -> (u32, u32) {
        if self.width > 0 && self.height > 0 {
            return (self.width, self.height);
        }
        let (mut w, mut h) = (1.0f64, 1.0f64);
        for p in points {
            if let Some((u, v, _)) = self.project(*p) {
                w = w.max(u + 1.5);
                h = h.max(v + 1.5);
            }
        }
        (w.min(8192.0) as u32, h.min(8192.0) as u32)
    }
}

/// A virtual pinhole camera standing at `origin` of a cloud's frame and looking along `axis`:
/// what the free-space checks use for a sensor read from the points (no intrinsics known). Its
/// square pixels span `pixel` radians and its image holds every point within the view.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PosedCamera {
    pub origin: [f64; 3],
    /// Rows: the camera's x, y and z (viewing) axes in the cloud's frame.
    pub rotation: [[f64; 3]; 3],
    pub intrinsics: Intrinsics,
}

impl PosedCamera {
    /// The camera at `origin` looking along `axis` (unit), with `pixel`-radian pixels covering
    /// `points` (those in front of it; at most 4096 pixels a side).
    pub fn fit(points: &[[f32; 3]], origin: [f64; 3], axis: [f64; 3], pixel: f64) -> PosedCamera {
        let z = nalgebra::Vector3::from(axis).normalize();
        let helper = if z.x.abs() < 0.9 { nalgebra::Vector3::x() } else { nalgebra::Vector3::y() };
        let x = z.cross(&helper).normalize();
        let y = z.cross(&x);
        let rotation = [[x.x, x.y, x.z], [y.x, y.y, y.z], [z.x, z.y, z.z]];
        let mut cam = PosedCamera {
            origin,
            rotation,
            intrinsics: Intrinsics { fx: 1.0, fy: 1.0, cx: 0.0, cy: 0.0, width: 1, height: 1 },
        };
        let (mut u0, mut u1, mut v0, mut v1) =
            (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
        for p in points {
            let q = cam.to_camera(*p);
            if q[2] > 0.0 {
                let (u, v) = (q[0] as f64 / q[2] as f64, q[1] as f64 / q[2] as f64);
                (u0, u1, v0, v1) = (u0.min(u), u1.max(u), v0.min(v), v1.max(v));
            }
        }
        if !u0.is_finite() {
            (u0, u1, v0, v1) = (-1.0, 1.0, -1.0, 1.0);
        }
        let f = (1.0 / pixel.max(1e-6)).min(4095.0 / (u1 - u0).max(1e-9)).min(4095.0 / (v1 - v0).max(1e-9));
        cam.intrinsics = Intrinsics {
            fx: f,
            fy: f,
            cx: -f * u0 + 0.5,
            cy: -f * v0 + 0.5,
            width: (f * (u1 - u0)).ceil() as u32 + 2,
            height: (f * (v1 - v0)).ceil() as u32 + 2,
        };
        cam
    }

    /// A point of the cloud's frame in the camera's frame.
    #[inline]
    pub fn to_camera(&self, p: [f32; 3]) -> [f32; 3] {
        let d = [p[0] as f64 - self.origin[0], p[1] as f64 - self.origin[1], p[2] as f64 - self.origin[2]];
        self.rotation.map(|r| (r[0] * d[0] + r[1] * d[1] + r[2] * d[2]) as f32)
    }
}

/// Render camera-frame points into a z-buffer, keeping the nearest point per pixel, on an image
/// `downscale` times smaller than the camera's (1 = full size).
pub fn render_depth(points: &[[f32; 3]], camera: &Intrinsics, downscale: u32) -> DepthImage {
    let (w, h) = camera.size_for(points);
    let k = camera.with_size(w, h).downscaled(downscale);
    let mut img = DepthImage {
        width: k.width,
        height: k.height,
        depth: vec![f32::INFINITY; (k.width * k.height) as usize],
        intrinsics: k,
    };
    for p in points {
        if let Some((u, v, z)) = img.pixel_of(*p) {
            let slot = &mut img.depth[(v * img.width + u) as usize];
            if z < *slot {
                *slot = z;
            }
        }
    }
    img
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
    fn z_buffer_keeps_the_nearest_point() {
        let k = Intrinsics { fx: 100.0, fy: 100.0, cx: 50.0, cy: 40.0, width: 100, height: 80 };
        let pts = [k.unproject(10.0, 20.0, 2.0), k.unproject(10.0, 20.0, 1.5), k.unproject(70.0, 60.0, 3.0)];
        let img = render_depth(&pts, &k, 1);
        assert_eq!((img.width, img.height), (100, 80));
        assert!((img.at(10, 20) - 1.5).abs() < 1e-6);
        assert!((img.at(70, 60) - 3.0).abs() < 1e-6);
        assert_eq!(img.valid_pixels(), 2);
        let small = render_depth(&pts, &k, 4);
        assert_eq!((small.width, small.height), (25, 20));
        assert!((small.at(2, 5) - 1.5).abs() < 1e-6, "pixel 10,20 lands in 2,5 at 1/4 size");
        // Unknown size: derived from the points.
        let img = render_depth(&pts, &k.with_size(0, 0), 1);
        assert!(img.width >= 71 && img.height >= 61);
    }

    #[test]
    fn resized_keeps_the_field_of_view() {
        let k = Intrinsics { fx: 585.0, fy: 585.0, cx: 319.5, cy: 239.5, width: 640, height: 480 };
        let r = k.resized(320, 240);
        assert_eq!(r, k.downscaled(2));
        // A point on the right edge of the full image stays on the right edge.
        let p = k.unproject(639.0, 0.0, 2.0);
        let (u, v, _) = k.resized(64, 96).project(p).unwrap();
        assert!((u - 63.45).abs() < 1e-4 && (v + 0.4).abs() < 1e-4, "{u} {v}");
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
