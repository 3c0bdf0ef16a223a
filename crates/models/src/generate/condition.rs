//! Depth conditions for the coupled ControlNet: each cloud rendered to a depth map (z-buffer,
//! nearest point per pixel) at the view size, turned into inverse depth, normalised to [0, 1]
//! by the min/max of the valid inverse depths (jointly over both views by default, so equal
//! depths look equal in both halves), 8-bit, grey in 3 channels; source on top of target.

use crate::camera::{DepthImage, Intrinsics, render_depth};
use crate::cloud::PointCloud;
use crate::error::{Error, ErrorCode, Result};
use image::RgbImage;
use serde::Serialize;
use std::path::Path;

/// How inverse depths are mapped to [0, 1].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum DepthNormalization {
    /// One min/max over the valid pixels of both views (the paper's choice).
    #[default]
    Joint,
    /// Each view by its own min/max.
    PerView,
}

/// Where the camera of a rendered view came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum CameraKind {
    /// The cloud's own intrinsics (a depth image, or `--intrinsics`).
    Given,
    /// No intrinsics: a virtual pinhole at the cloud's sensor origin looking along +z (most
    /// points lie in front of the origin, as in a saved depth frame).
    VirtualSensorOrigin,
    /// No intrinsics and no usable origin: a virtual pinhole looking at the centroid along
    /// the cloud's axis of least spread (a scan fragment seen from "above" its surface).
    VirtualPrincipalAxis,
}

/// The camera a view was rendered with: `p_cam = rotation * p + translation`, then `intrinsics`.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct ViewCamera {
    pub kind: CameraKind,
    pub intrinsics: Intrinsics,
    pub rotation: [[f64; 3]; 3],
    pub translation: [f64; 3],
}

impl ViewCamera {
    /// Cloud-frame point to camera frame.
    pub fn to_camera(&self, p: [f32; 3]) -> [f32; 3] {
        let r = &self.rotation;
        let q = [p[0] as f64, p[1] as f64, p[2] as f64];
        let mut o = [0f32; 3];
        for i in 0..3 {
            o[i] = (r[i][0] * q[0] + r[i][1] * q[1] + r[i][2] * q[2] + self.translation[i]) as f32;
        }
        o
    }

    /// One line for logs and CLI output.
    pub fn describe(&self) -> String {
        let k = &self.intrinsics;
        let what = match self.kind {
            CameraKind::Given => "the cloud's intrinsics",
            CameraKind::VirtualSensorOrigin => "virtual pinhole at the sensor origin looking along +z",
            CameraKind::VirtualPrincipalAxis => {
                "virtual pinhole looking at the centroid along the axis of least spread"
            }
        };
        format!(
            "{what} (fx {:.1}, fy {:.1}, cx {:.1}, cy {:.1}, {}x{})",
            k.fx, k.fy, k.cx, k.cy, k.width, k.height
        )
    }
}

const IDENTITY: [[f64; 3]; 3] = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];

/// Render `cloud` to a `width` x `height` depth map with its camera, or a virtual one.
pub fn render_view(cloud: &PointCloud, width: u32, height: u32) -> Result<(DepthImage, ViewCamera)> {
    if cloud.is_empty() {
        return Err(Error::new(ErrorCode::InvalidPointCloud, "cannot render an empty cloud to a depth map"));
    }
    let camera = match cloud.camera {
        Some(k) => {
            let (w0, h0) = k.size_for(&cloud.points);
            let k = k.with_size(w0, h0).resized(width, height);
            ViewCamera { kind: CameraKind::Given, intrinsics: k, rotation: IDENTITY, translation: [0.0; 3] }
        }
        None => virtual_camera(&cloud.points, width, height),
    };
    let pts: Vec<[f32; 3]> = if camera.kind == CameraKind::Given {
        cloud.points.clone()
    } else {
        cloud.points.iter().map(|p| camera.to_camera(*p)).collect()
    };
    Ok((render_depth(&pts, &camera.intrinsics, 1), camera))
}

/// Square-pixel intrinsics that fit every camera-frame point of `pts` into the image, centred.
fn fit_intrinsics(pts: &[[f32; 3]], width: u32, height: u32) -> Intrinsics {
    let (mut u0, mut u1, mut v0, mut v1) =
        (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for p in pts.iter().filter(|p| p[2] > 0.0) {
        let (u, v) = (p[0] as f64 / p[2] as f64, p[1] as f64 / p[2] as f64);
        u0 = u0.min(u);
        u1 = u1.max(u);
        v0 = v0.min(v);
        v1 = v1.max(v);
    }
    if !u0.is_finite() {
        (u0, u1, v0, v1) = (-1.0, 1.0, -1.0, 1.0);
    }
    let (w, h) = (width as f64, height as f64);
    let f = ((w - 1.0) / (u1 - u0).max(1e-9)).min((h - 1.0) / (v1 - v0).max(1e-9));
    Intrinsics {
        fx: f,
        fy: f,
        cx: (w - 1.0) / 2.0 - f * (u0 + u1) / 2.0,
        cy: (h - 1.0) / 2.0 - f * (v0 + v1) / 2.0,
        width,
        height,
    }
}

fn virtual_camera(points: &[[f32; 3]], width: u32, height: u32) -> ViewCamera {
    let in_front = points.iter().filter(|p| p[2] > 0.0).count();
    if in_front as f64 >= 0.95 * points.len() as f64 {
        let k = fit_intrinsics(points, width, height);
        return ViewCamera {
            kind: CameraKind::VirtualSensorOrigin,
            intrinsics: k,
            rotation: IDENTITY,
            translation: [0.0; 3],
        };
    }
    let n = points.len() as f64;
    let mut c = [0f64; 3];
    for p in points {
        for a in 0..3 {
            c[a] += p[a] as f64 / n;
        }
    }
    let mut cov = nalgebra::Matrix3::<f64>::zeros();
    for p in points {
        let d = nalgebra::Vector3::new(p[0] as f64 - c[0], p[1] as f64 - c[1], p[2] as f64 - c[2]);
        cov += d * d.transpose() / n;
    }
    let eig = nalgebra::SymmetricEigen::new(cov);
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let x = eig.eigenvectors.column(order[0]).into_owned();
    let mut z = eig.eigenvectors.column(order[2]).into_owned();
    // Look away from the frame origin (where a sensor usually was), deterministically.
    let cv = nalgebra::Vector3::new(c[0], c[1], c[2]);
    if z.dot(&cv) < 0.0 || (cv.norm() < 1e-9 && z.sum() < 0.0) {
        z = -z;
    }
    let y = z.cross(&x);
    let rot = nalgebra::Matrix3::from_rows(&[x.transpose(), y.transpose(), z.transpose()]);
    // Back off along -z until the lateral extent fits a ~60 degree field of view.
    let lateral = points
        .iter()
        .map(|p| {
            let d = rot * nalgebra::Vector3::new(p[0] as f64 - c[0], p[1] as f64 - c[1], p[2] as f64 - c[2]);
            (d.x.abs().max(d.y.abs()), -d.z)
        })
        .fold((0f64, 0f64), |acc, (l, dz)| (acc.0.max(l), acc.1.max(dz)));
    let dist = lateral.1 + lateral.0 / (30f64.to_radians().tan()) + 1e-6;
    let t = -(rot * cv) + nalgebra::Vector3::new(0.0, 0.0, dist);
    let mut cam = ViewCamera {
        kind: CameraKind::VirtualPrincipalAxis,
        intrinsics: Intrinsics { fx: 1.0, fy: 1.0, cx: 0.0, cy: 0.0, width, height },
        rotation: [
            [rot[(0, 0)], rot[(0, 1)], rot[(0, 2)]],
            [rot[(1, 0)], rot[(1, 1)], rot[(1, 2)]],
            [rot[(2, 0)], rot[(2, 1)], rot[(2, 2)]],
        ],
        translation: [t.x, t.y, t.z],
    };
    let moved: Vec<[f32; 3]> = points.iter().map(|p| cam.to_camera(*p)).collect();
    cam.intrinsics = fit_intrinsics(&moved, width, height);
    cam
}

/// Read a 16-bit depth PNG (`scale` units per metre, 0 = no depth) as a depth map of
/// `width` x `height`: used as it is at that size, resampled nearest-neighbour otherwise (no
/// blending across depth edges). The returned intrinsics are placeholders (unknown).
pub fn read_depth_png(path: &Path, scale: f64, width: u32, height: u32) -> Result<DepthImage> {
    let shown = path.display().to_string();
    let img = image::ImageReader::open(path)
        .map_err(|e| Error::io(path, &e))?
        .decode()
        .map_err(|e| Error::invalid_argument("depth", &shown, format!("cannot decode: {e}")))?;
    if !matches!(img.color(), image::ColorType::L16) {
        return Err(Error::invalid_argument(
            "depth",
            &shown,
            format!("a depth PNG must be 16-bit grey, found {:?}", img.color()),
        ));
    }
    if !(scale.is_finite() && scale > 0.0) {
        return Err(Error::invalid_argument("depth-scale", scale, "must be a positive number"));
    }
    let img = img.into_luma16();
    let (w0, h0) = img.dimensions();
    let depth = (0..height)
        .flat_map(|v| (0..width).map(move |u| (u, v)))
        .map(|(u, v)| {
            let (su, sv) = if (w0, h0) == (width, height) {
                (u, v)
            } else {
                (
                    ((u as u64 * w0 as u64) / width as u64) as u32,
                    ((v as u64 * h0 as u64) / height as u64) as u32,
                )
            };
            let d = img.get_pixel(su.min(w0 - 1), sv.min(h0 - 1))[0];
            if d == 0 { f32::INFINITY } else { (d as f64 / scale) as f32 }
        })
        .collect();
    let intrinsics = Intrinsics { fx: 1.0, fy: 1.0, cx: 0.0, cy: 0.0, width, height };
    Ok(DepthImage { width, height, depth, intrinsics })
}

/// Inverse depths of the valid pixels of `d` (None where invalid).
fn inverse(d: &DepthImage) -> Vec<Option<f32>> {
    d.depth.iter().map(|&z| (z.is_finite() && z > 0.0).then(|| 1.0 / z)).collect()
}

fn range(vals: &[Option<f32>]) -> Option<(f32, f32)> {
    vals.iter().flatten().fold(None, |acc, &v| match acc {
        None => Some((v, v)),
        Some((lo, hi)) => Some((lo.min(v), hi.max(v))),
    })
}

/// The 2H x W control image: source view on top, target below.
pub fn condition_image(
    source: &DepthImage,
    target: &DepthImage,
    norm: DepthNormalization,
) -> Result<RgbImage> {
    if (source.width, source.height) != (target.width, target.height) {
        return Err(Error::invalid_argument(
            "depth",
            format!("{}x{} vs {}x{}", source.width, source.height, target.width, target.height),
            "both views must have the same size",
        ));
    }
    let (w, h) = (source.width, source.height);
    let (si, ti) = (inverse(source), inverse(target));
    let joint = range(&[si.clone(), ti.clone()].concat());
    if joint.is_none() {
        return Err(Error::invalid_argument(
            "depth",
            "both views",
            "no pixel of either view has a valid depth",
        ));
    }
    let mut img = RgbImage::new(w, 2 * h);
    for (half, vals) in [&si, &ti].into_iter().enumerate() {
        let r = match norm {
            DepthNormalization::Joint => joint,
            DepthNormalization::PerView => range(vals),
        };
        for (i, v) in vals.iter().enumerate() {
            let q = match (v, r) {
                (Some(v), Some((lo, hi))) => {
                    let t = if hi > lo { (v - lo) / (hi - lo) } else { 1.0 };
                    (t * 255.0).round().clamp(0.0, 255.0) as u8
                }
                _ => 0,
            };
            let (u, y) = (i as u32 % w, i as u32 / w + half as u32 * h);
            img.put_pixel(u, y, image::Rgb([q, q, q]));
        }
    }
    Ok(img)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn depth(w: u32, h: u32, f: impl Fn(u32, u32) -> f32) -> DepthImage {
        let depth = (0..h).flat_map(|v| (0..w).map(move |u| (u, v))).map(|(u, v)| f(u, v)).collect();
        DepthImage {
            width: w,
            height: h,
            depth,
            intrinsics: Intrinsics { fx: 1.0, fy: 1.0, cx: 0.0, cy: 0.0, width: w, height: h },
        }
    }

    #[test]
    fn joint_normalisation_spans_both_views() {
        let s = depth(4, 2, |u, _| if u == 0 { f32::INFINITY } else { 1.0 });
        let t = depth(4, 2, |_, _| 2.0);
        let img = condition_image(&s, &t, DepthNormalization::Joint).unwrap();
        assert_eq!(img.dimensions(), (4, 4));
        assert_eq!(img.get_pixel(0, 0).0, [0, 0, 0], "invalid pixel");
        assert_eq!(img.get_pixel(1, 0).0, [255, 255, 255], "nearest depth");
        assert_eq!(img.get_pixel(1, 2).0, [0, 0, 0], "farthest depth (target)");
        let per = condition_image(&s, &t, DepthNormalization::PerView).unwrap();
        assert_eq!(per.get_pixel(1, 2).0, [255, 255, 255], "a constant view is all 1");
    }

    #[test]
    fn virtual_cameras_see_the_cloud() {
        // A tilted plane in front of the origin: sensor-origin camera.
        let pts: Vec<[f32; 3]> = (0..400)
            .map(|i| [(i % 20) as f32 * 0.1 - 1.0, (i / 20) as f32 * 0.1 - 1.0, 3.0 + (i % 20) as f32 * 0.05])
            .collect();
        let (d, cam) = render_view(&PointCloud::from_points(pts.clone()), 64, 48).unwrap();
        assert_eq!(cam.kind, CameraKind::VirtualSensorOrigin);
        assert!(d.valid_pixels() > 300, "{} pixels", d.valid_pixels());
        // The same plane around the origin: principal-axis camera.
        let centred: Vec<[f32; 3]> = pts.iter().map(|p| [p[0], p[1], p[2] - 3.5]).collect();
        let (d, cam) = render_view(&PointCloud::from_points(centred), 64, 48).unwrap();
        assert_eq!(cam.kind, CameraKind::VirtualPrincipalAxis);
        assert!(d.valid_pixels() > 300, "{} pixels", d.valid_pixels());
        assert!(cam.describe().contains("least spread"));
    }
}
