//! Point <-> pixel: the image of one view on its camera's pixel grid, the cloud's own z-buffer,
//! and lifting per-pixel features onto 3-D points (bilinear, with a visibility test).
//!
//! A point takes an image feature only where it is what the camera saw at its pixel: it projects
//! inside the image and lies within a depth tolerance of the z-buffer there. Occluded points and
//! points outside the image keep geometry only (their image feature is marked invalid).

use crate::camera::{DepthImage, Intrinsics, render_depth};
use crate::cloud::PointCloud;
use crate::register::matching::Features;
use image::RgbImage;
use rayon::prelude::*;

pub use crate::register::result::ImageOrigin;

/// A rigid map from the cloud's frame to a camera's frame (`p_cam = rotation * p + translation`),
/// for views rendered with a virtual camera (clouds without intrinsics).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub rotation: [[f64; 3]; 3],
    pub translation: [f64; 3],
}

impl Pose {
    pub fn to_camera(&self, p: [f32; 3]) -> [f32; 3] {
        let (r, t) = (&self.rotation, &self.translation);
        let q = [p[0] as f64, p[1] as f64, p[2] as f64];
        std::array::from_fn(|i| (r[i][0] * q[0] + r[i][1] * q[1] + r[i][2] * q[2] + t[i]) as f32)
    }
    /// The inverse map: `rotation^T (p - translation)`.
    pub fn to_cloud(&self, p: [f32; 3]) -> [f32; 3] {
        let (r, t) = (&self.rotation, &self.translation);
        let q = [p[0] as f64 - t[0], p[1] as f64 - t[1], p[2] as f64 - t[2]];
        std::array::from_fn(|i| (r[0][i] * q[0] + r[1][i] * q[1] + r[2][i] * q[2]) as f32)
    }
}

/// One view: camera, z-buffer of the full cloud, colour image on the same grid.
pub struct View {
    pub camera: Intrinsics,
    pub depth: DepthImage,
    pub image: RgbImage,
    pub origin: ImageOrigin,
    /// Cloud frame to camera frame when the camera is virtual; `None`: the cloud is in the
    /// camera's frame already.
    pub pose: Option<Pose>,
}

impl View {
    /// `None` unless the cloud has a camera and either an image is given or the points carry
    /// colours.
    pub fn new(cloud: &PointCloud, uploaded: Option<&RgbImage>) -> Option<View> {
        let camera = cloud.camera?;
        let (w, h) = camera.size_for(&cloud.points);
        let camera = camera.with_size(w, h);
        let depth = render_depth(&cloud.points, &camera, 1);
        let (image, origin) = match uploaded {
            Some(img) if img.dimensions() == (w, h) => (img.clone(), ImageOrigin::UploadedImage),
            Some(img) => (
                image::imageops::resize(img, w, h, image::imageops::FilterType::Triangle),
                ImageOrigin::UploadedImage,
            ),
            None => (render_colors(cloud, &camera)?, ImageOrigin::PointColors),
        };
        Some(View { camera, depth, image, origin, pose: None })
    }

    /// A generated image on the pixel grid of the depth it was generated from (`depth` rendered
    /// with `camera`, cloud points mapped by `pose` first when the camera is virtual).
    pub fn generated(image: RgbImage, depth: DepthImage, camera: Intrinsics, pose: Option<Pose>) -> View {
        View { camera, depth, image, origin: ImageOrigin::Generated, pose }
    }

    /// The smallest finite depth of the 3x3 pixels around (u, v) (the z-buffer has holes where a
    /// sparse cloud leaves pixels empty).
    fn nearby_depth(&self, u: f64, v: f64) -> Option<f32> {
        let (cu, cv) = (u.round() as i64, v.round() as i64);
        let mut best = f32::INFINITY;
        for dv in -1..=1 {
            for du in -1..=1 {
                let (x, y) = (cu + du, cv + dv);
                if x >= 0 && y >= 0 && x < self.depth.width as i64 && y < self.depth.height as i64 {
                    best = best.min(self.depth.at(x as u32, y as u32));
                }
            }
        }
        best.is_finite().then_some(best)
    }

    /// The sub-pixel position of a cloud-frame point if the camera saw it: inside the image and
    /// not behind the surface by more than `tolerance` metres.
    pub fn visible_pixel(&self, p: [f32; 3], tolerance: f32) -> Option<(f64, f64)> {
        let p = self.pose.map_or(p, |pose| pose.to_camera(p));
        let (u, v, z) = self.camera.project(p)?;
        let (w, h) = (self.camera.width as f64, self.camera.height as f64);
        if !(u >= 0.0 && v >= 0.0 && u <= w - 1.0 && v <= h - 1.0) {
            return None;
        }
        let seen = self.nearby_depth(u, v)?;
        (z as f32 - seen <= tolerance).then_some((u, v))
    }

    /// The 3-D point (cloud frame) the camera saw at pixel (u, v): the median depth of the 3x3 pixels around
    /// it, refused on depth edges (spread above `edge` of the depth) where a pixel's colour and
    /// depth may belong to different surfaces.
    pub fn lift_pixel(&self, u: f64, v: f64, edge: f32) -> Option<[f32; 3]> {
        let (cu, cv) = (u.round() as i64, v.round() as i64);
        let mut zs = [0f32; 9];
        let mut n = 0;
        for dv in -1..=1 {
            for du in -1..=1 {
                let (x, y) = (cu + du, cv + dv);
                if x >= 0 && y >= 0 && x < self.depth.width as i64 && y < self.depth.height as i64 {
                    let z = self.depth.at(x as u32, y as u32);
                    if z.is_finite() {
                        zs[n] = z;
                        n += 1;
                    }
                }
            }
        }
        if n < 5 {
            return None;
        }
        let zs = &mut zs[..n];
        zs.sort_by(f32::total_cmp);
        let z = zs[n / 2];
        let seen = (zs[n - 1] - zs[0] <= edge * z).then(|| self.camera.unproject(u, v, z as f64))?;
        Some(self.pose.map_or(seen, |pose| pose.to_cloud(seen)))
    }
}

/// Per-point colours drawn through the camera into a z-buffered image; empty pixels take the
/// mean of filled neighbours (a few passes), the rest the mean colour.
fn render_colors(cloud: &PointCloud, camera: &Intrinsics) -> Option<RgbImage> {
    let colors = cloud.colors.as_ref()?;
    let (w, h) = (camera.width, camera.height);
    let grid =
        DepthImage { width: w, height: h, depth: vec![f32::INFINITY; (w * h) as usize], intrinsics: *camera };
    let mut zbuf = grid.depth.clone();
    let mut rgb: Vec<Option<[u8; 3]>> = vec![None; (w * h) as usize];
    for (p, c) in cloud.points.iter().zip(colors) {
        if let Some((u, v, z)) = grid.pixel_of(*p) {
            let i = (v * w + u) as usize;
            if z < zbuf[i] {
                zbuf[i] = z;
                rgb[i] = Some(*c);
            }
        }
    }
    for _ in 0..3 {
        let prev = rgb.clone();
        for y in 0..h as i64 {
            for x in 0..w as i64 {
                let i = (y * w as i64 + x) as usize;
                if prev[i].is_some() {
                    continue;
                }
                let (mut s, mut n) = ([0u32; 3], 0u32);
                for (dx, dy) in [(-1, 0), (1, 0), (0, -1), (0, 1)] {
                    let (a, b) = (x + dx, y + dy);
                    if a >= 0
                        && b >= 0
                        && a < w as i64
                        && b < h as i64
                        && let Some(c) = prev[(b * w as i64 + a) as usize]
                    {
                        (0..3).for_each(|k| s[k] += c[k] as u32);
                        n += 1;
                    }
                }
                if n > 0 {
                    rgb[i] = Some(s.map(|x| (x / n) as u8));
                }
            }
        }
    }
    let filled: Vec<[u8; 3]> = rgb.iter().flatten().copied().collect();
    let mean = if filled.is_empty() {
        [128; 3]
    } else {
        let mut s = [0u64; 3];
        filled.iter().for_each(|c| (0..3).for_each(|k| s[k] += c[k] as u64));
        s.map(|x| (x / filled.len() as u64) as u8)
    };
    let raw: Vec<u8> = rgb.iter().flat_map(|c| c.unwrap_or(mean)).collect();
    RgbImage::from_raw(w, h, raw)
}

/// Per-point colours from a view's image (the XYZ-RGB output for colour-point-cloud methods):
/// each point takes the colour at its pixel when the camera saw it, else `fallback`.
pub fn colorize(points: &[[f32; 3]], view: &View, tolerance: f32, fallback: [u8; 3]) -> Vec<[u8; 3]> {
    points
        .par_iter()
        .map(|p| match view.visible_pixel(*p, tolerance) {
            Some((u, v)) => view.image.get_pixel(u.round() as u32, v.round() as u32).0,
            None => fallback,
        })
        .collect()
}

/// A dense feature map over a view: cell (x, y) describes image pixel (x * stride, y * stride).
#[derive(Debug, Clone)]
pub struct FeatureMap {
    pub width: u32,
    pub height: u32,
    pub dim: usize,
    /// Image pixels per cell.
    pub stride: f64,
    pub data: Vec<f32>,
    pub valid: Vec<bool>,
}

impl FeatureMap {
    fn cell(&self, x: u32, y: u32) -> Option<&[f32]> {
        let i = (y * self.width + x) as usize;
        self.valid[i].then(|| &self.data[i * self.dim..(i + 1) * self.dim])
    }

    /// The four cells a bilinear sample at image pixel (u, v) reads, with their weights, on a
    /// `width` x `height` map of `stride` pixels a cell. One place, so a backend told where it
    /// will be sampled computes exactly the cells [`FeatureMap::sample`] reads.
    pub fn footprint(width: u32, height: u32, stride: f64, u: f64, v: f64) -> [(u32, u32, f32); 4] {
        let (x, y) = (u / stride, v / stride);
        let (x0, y0) = (x.floor().max(0.0), y.floor().max(0.0));
        let (fx, fy) = ((x - x0).clamp(0.0, 1.0) as f32, (y - y0).clamp(0.0, 1.0) as f32);
        let (x0, y0) = (x0 as u32, y0 as u32);
        let at = |dx: u32, dy: u32| ((x0 + dx).min(width - 1), (y0 + dy).min(height - 1));
        let [(a, b), (c, d), (e, f), (g, h)] = [at(0, 0), at(1, 0), at(0, 1), at(1, 1)];
        [(a, b, (1.0 - fx) * (1.0 - fy)), (c, d, fx * (1.0 - fy)), (e, f, (1.0 - fx) * fy), (g, h, fx * fy)]
    }

    /// Bilinear sample at image pixel (u, v), over the valid cells only (weights renormalised);
    /// `None` when valid cells carry less than half the weight.
    pub fn sample(&self, u: f64, v: f64, out: &mut [f32]) -> bool {
        out.iter_mut().for_each(|o| *o = 0.0);
        let mut total = 0.0;
        for (cx, cy, wgt) in Self::footprint(self.width, self.height, self.stride, u, v) {
            if wgt <= 0.0 {
                continue;
            }
            if let Some(c) = self.cell(cx, cy) {
                out.iter_mut().zip(c).for_each(|(o, f)| *o += wgt * f);
                total += wgt;
            }
        }
        if total < 0.5 {
            return false;
        }
        out.iter_mut().for_each(|o| *o /= total);
        true
    }
}

/// Which cells of a `width` x `height` map of `stride` pixels a cell the samples at `pixels`
/// read: backends that pay per cell describe only these.
pub fn cells_read(width: u32, height: u32, stride: f64, pixels: &[(f64, f64)]) -> Vec<bool> {
    let mut wanted = vec![false; (width * height) as usize];
    for &(u, v) in pixels {
        for (x, y, w) in FeatureMap::footprint(width, height, stride, u, v) {
            if w > 0.0 {
                wanted[(y * width + x) as usize] = true;
            }
        }
    }
    wanted
}

/// Image features on points: one row per point (zeros where invalid) and a validity flag.
#[derive(Debug, Clone)]
pub struct Lifted {
    pub features: Features,
    pub valid: Vec<bool>,
}

impl Lifted {
    pub fn valid_count(&self) -> usize {
        self.valid.iter().filter(|v| **v).count()
    }
}

/// Lift a view's feature map onto cloud-frame points.
/// Where the camera saw each point: its sub-pixel position, `None` where hidden or outside.
pub fn visible_pixels(points: &[[f32; 3]], view: &View, tolerance: f32) -> Vec<Option<(f64, f64)>> {
    points.par_iter().map(|p| view.visible_pixel(*p, tolerance)).collect()
}

/// The map sampled at each point's pixel (from [`visible_pixels`]).
pub fn lift(pixels: &[Option<(f64, f64)>], map: &FeatureMap) -> Lifted {
    let dim = map.dim;
    let per: Vec<(Vec<f32>, bool)> = pixels
        .par_iter()
        .map(|px| {
            let mut row = vec![0.0; dim];
            let ok = px.is_some_and(|(u, v)| map.sample(u, v, &mut row));
            if !ok {
                row.iter_mut().for_each(|x| *x = 0.0);
            }
            (row, ok)
        })
        .collect();
    let valid = per.iter().map(|r| r.1).collect();
    let data = per.into_iter().flat_map(|r| r.0).collect();
    Lifted { features: Features { dim, data }, valid }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn camera() -> Intrinsics {
        Intrinsics { fx: 50.0, fy: 50.0, cx: 31.5, cy: 23.5, width: 64, height: 48 }
    }

    /// A wall at z = 2 filling the view, coloured by column, with a small box at z = 1 in front.
    fn scene() -> PointCloud {
        let k = camera();
        let mut points = Vec::new();
        let mut colors = Vec::new();
        for v in 0..48 {
            for u in 0..64 {
                let z = if (20..30).contains(&u) && (20..30).contains(&v) { 1.0 } else { 2.0 };
                points.push(k.unproject(u as f64, v as f64, z));
                colors.push([(u * 4) as u8, 100, 200]);
            }
        }
        PointCloud { points, normals: None, colors: Some(colors), camera: Some(k), viewpoint: None }
    }

    #[test]
    fn view_from_point_colours_reproduces_the_colours() {
        let cloud = scene();
        let view = View::new(&cloud, None).unwrap();
        assert_eq!(view.origin, ImageOrigin::PointColors);
        assert_eq!(view.image.get_pixel(10, 5).0, [40, 100, 200]);
        assert!(View::new(&PointCloud::from_points(cloud.points.clone()), None).is_none());
    }

    #[test]
    fn visibility_rejects_occluded_points_and_lifting_refuses_depth_edges() {
        let view = View::new(&scene(), None).unwrap();
        let k = camera();
        // A wall point hidden behind the box is not visible; a wall point elsewhere is.
        assert!(view.visible_pixel(k.unproject(25.0, 25.0, 2.0), 0.05).is_none());
        let (u, v) = view.visible_pixel(k.unproject(5.0, 7.0, 2.0), 0.05).unwrap();
        assert!((u - 5.0).abs() < 1e-3 && (v - 7.0).abs() < 1e-3);
        assert!(view.visible_pixel([0.0, 0.0, -1.0], 0.05).is_none());
        let p = view.lift_pixel(5.0, 7.0, 0.05).unwrap();
        assert!((p[2] - 2.0).abs() < 1e-6);
        assert!(view.lift_pixel(20.0, 25.0, 0.05).is_none(), "box edge");
    }

    #[test]
    fn colorize_samples_visible_points_only() {
        let view = View::new(&scene(), None).unwrap();
        let k = camera();
        let c =
            colorize(&[k.unproject(10.0, 5.0, 2.0), k.unproject(25.0, 25.0, 2.0)], &view, 0.05, [1, 2, 3]);
        assert_eq!(c, vec![[40, 100, 200], [1, 2, 3]]);
    }

    #[test]
    fn bilinear_lifting_interpolates_and_marks_invalid() {
        let view = View::new(&scene(), None).unwrap();
        // A 1-D map: the value is the image column; stride 2.
        let (w, h) = (32, 24);
        let data: Vec<f32> = (0..w * h).map(|i| ((i % w) * 2) as f32).collect();
        let mut valid = vec![true; (w * h) as usize];
        valid[0] = false;
        let map = FeatureMap { width: w, height: h, dim: 1, stride: 2.0, data, valid };
        let k = camera();
        let pts = [k.unproject(7.0, 9.0, 2.0), k.unproject(25.0, 25.0, 2.0), k.unproject(0.0, 0.0, 2.0)];
        let l = lift(&visible_pixels(&pts, &view, 0.05), &map);
        // Point 0 interpolates columns 6 and 8; point 1 is hidden by the box; point 2 sits on the
        // invalid cell.
        assert_eq!(l.valid, vec![true, false, false]);
        assert!((l.features.row(0)[0] - 7.0).abs() < 1e-5);
        assert_eq!(l.features.row(1)[0], 0.0);
        assert_eq!(l.valid_count(), 1);
    }
}
