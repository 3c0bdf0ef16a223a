//! The preview image: both clouds after alignment, source in orange and target in blue, seen
//! from the target's camera (or along its main axes) and from above, so a person sees at a
//! glance whether the registration worked.

use crate::camera::Intrinsics;
use crate::cloud::PointCloud;
use crate::cloud::normals::covariance;
use crate::register::{Transform, transform_point};
use image::{Rgb, RgbImage};
use nalgebra::{SymmetricEigen, Vector3};

const SOURCE: [u8; 3] = [255, 140, 0];
const TARGET: [u8; 3] = [0, 110, 255];
const BACKGROUND: [u8; 3] = [250, 250, 250];
const PANEL_W: u32 = 480;
const PANEL_H: u32 = 360;
/// Points drawn per cloud at most (a regular subsample): enough to see the shapes.
const MAX_POINTS: usize = 60_000;

/// Render the preview as PNG bytes.
pub fn render_preview(source: &PointCloud, target: &PointCloud, t: &Transform) -> Vec<u8> {
    let src: Vec<[f32; 3]> = subsample(&source.points).map(|p| transform_point(t, p)).collect();
    let tgt: Vec<[f32; 3]> = subsample(&target.points).collect();
    let mut img = RgbImage::from_pixel(PANEL_W * 2 + 8, PANEL_H, Rgb([200, 200, 200]));
    let front = match target.camera {
        Some(k) => View::Camera(k),
        None => {
            let a = axes_of(&tgt);
            View::Ortho([a[0], a[2], a[1]])
        }
    };
    let above = match target.camera {
        // Camera frames: y points down, so looking along +y from above shows the floor plan.
        Some(_) => View::Ortho([Vector3::x(), Vector3::z(), Vector3::y()]),
        // Without a camera: onto the two main axes, looking along the third (for a scan of a
        // room or street, that third axis is the vertical).
        None => View::Ortho(axes_of(&tgt)),
    };
    let left = draw(&src, &tgt, &front);
    let right = draw(&src, &tgt, &above);
    image::imageops::replace(&mut img, &left, 0, 0);
    image::imageops::replace(&mut img, &right, (PANEL_W + 8) as i64, 0);
    encode_png(&img)
}

/// PNG bytes of an image (in memory: encoding an RGB8 buffer fails only without memory).
pub fn encode_png(img: &RgbImage) -> Vec<u8> {
    let mut png = Vec::new();
    let _ = img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png);
    png
}

fn subsample(points: &[[f32; 3]]) -> impl Iterator<Item = [f32; 3]> + '_ {
    points.iter().step_by(points.len().div_ceil(MAX_POINTS).max(1)).copied()
}

enum View {
    /// Perspective through the camera, rescaled to the panel.
    Camera(Intrinsics),
    /// Orthographic onto axes (u, v), looking along the third.
    Ortho([Vector3<f64>; 3]),
}

/// Principal axes of a point set, largest spread first.
fn axes_of(points: &[[f32; 3]]) -> [Vector3<f64>; 3] {
    let (cov, n) = covariance(points.iter().copied());
    if n < 3 {
        return [Vector3::x(), Vector3::y(), Vector3::z()];
    }
    let eig = SymmetricEigen::new(cov);
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    order.map(|i| eig.eigenvectors.column(i).into_owned())
}

/// Panel-space (x, y, depth) of a point, before fitting to the panel.
fn project(view: &View, p: [f32; 3]) -> Option<(f64, f64, f64)> {
    match view {
        View::Camera(k) => k.project(p),
        View::Ortho(axes) => {
            let v = Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            Some((axes[0].dot(&v), axes[1].dot(&v), axes[2].dot(&v)))
        }
    }
}

fn draw(src: &[[f32; 3]], tgt: &[[f32; 3]], view: &View) -> RgbImage {
    let mut pts: Vec<(f64, f64, f64, [u8; 3])> = Vec::with_capacity(src.len() + tgt.len());
    for (cloud, colour) in [(tgt, TARGET), (src, SOURCE)] {
        pts.extend(cloud.iter().filter_map(|&p| project(view, p)).map(|(x, y, z)| (x, y, z, colour)));
    }
    let mut img = RgbImage::from_pixel(PANEL_W, PANEL_H, Rgb(BACKGROUND));
    if pts.is_empty() {
        return img;
    }
    // Fit the target's extent (robustly: 1st to 99th percentile) to the panel with a margin.
    let mut xs: Vec<f64> = pts.iter().map(|p| p.0).collect();
    let mut ys: Vec<f64> = pts.iter().map(|p| p.1).collect();
    xs.sort_by(f64::total_cmp);
    ys.sort_by(f64::total_cmp);
    let pct = |v: &[f64], q: f64| v[((v.len() - 1) as f64 * q) as usize];
    let (x0, x1, y0, y1) = (pct(&xs, 0.01), pct(&xs, 0.99), pct(&ys, 0.01), pct(&ys, 0.99));
    let scale =
        ((PANEL_W as f64 * 0.9) / (x1 - x0).max(1e-9)).min((PANEL_H as f64 * 0.9) / (y1 - y0).max(1e-9));
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    // Far points first, near ones over them (painter's algorithm), and far points darker so
    // surfaces read as shapes rather than flat colour.
    let flip = matches!(view, View::Ortho(..));
    pts.sort_by(|a, b| if flip { a.2.total_cmp(&b.2) } else { b.2.total_cmp(&a.2) });
    // Drawn last = nearest to the viewer, in both orderings.
    let (z_near, z_far) = (pts.last().map_or(0.0, |p| p.2), pts.first().map_or(1.0, |p| p.2));
    let span = (z_far - z_near).abs().max(1e-9);
    for (x, y, z, base) in pts {
        let shade = 1.0 - 0.45 * ((z - z_near).abs() / span).clamp(0.0, 1.0);
        let colour = base.map(|c| (c as f64 * shade) as u8);
        let px = ((x - cx) * scale + PANEL_W as f64 / 2.0).round();
        let py = ((y - cy) * scale + PANEL_H as f64 / 2.0).round();
        for (dx, dy) in [(0.0, 0.0), (1.0, 0.0), (0.0, 1.0), (1.0, 1.0)] {
            let (u, v) = (px + dx, py + dy);
            if u >= 0.0 && v >= 0.0 && u < PANEL_W as f64 && v < PANEL_H as f64 {
                img.put_pixel(u as u32, v as u32, Rgb(colour));
            }
        }
    }
    img
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn preview_is_a_png_with_both_colours() {
        let plane: Vec<[f32; 3]> =
            (0..2500).map(|i| [(i % 50) as f32 * 0.02 - 0.5, (i / 50) as f32 * 0.02 - 0.5, 2.0]).collect();
        let mut source = PointCloud::from_points(plane.clone());
        source.camera =
            Some(Intrinsics { fx: 500.0, fy: 500.0, cx: 320.0, cy: 240.0, width: 640, height: 480 });
        let mut target = source.clone();
        target.points.iter_mut().for_each(|p| p[0] += 0.3);
        let png = render_preview(&source, &target, &Transform::identity());
        let img = image::load_from_memory(&png).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (PANEL_W * 2 + 8, PANEL_H));
        let has = |c: [u8; 3]| img.pixels().any(|p| p.0 == c);
        assert!(has(SOURCE) && has(TARGET));
        // Without a camera it still draws (principal-axis views).
        let png = render_preview(
            &PointCloud::from_points(plane),
            &PointCloud::from_points(target.points.clone()),
            &Transform::identity(),
        );
        let img = image::load_from_memory(&png).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (PANEL_W * 2 + 8, PANEL_H));
        let has = |c: [u8; 3]| img.pixels().any(|p| p.0 == c);
        assert!(has(SOURCE) && has(TARGET), "both clouds drawn in the principal-axis views");
    }
}
