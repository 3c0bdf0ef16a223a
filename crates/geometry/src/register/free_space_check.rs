//! The free-space check: verification of a pose hypothesis for clouds seen from one viewpoint
//! each (depth frames, range scans). Results and parameters call its counts `visibility`
//! (`visibility`, `min_visibility_ratio`, ...); the translation search that uses the same free
//! space is `free_space_search`.
//!
//! A camera that saw a surface at depth z along a ray also saw that the ray is empty in front
//! of it. Under a correct pose, source points that land inside the target's view lie on the
//! target's surface (agree) or behind it (occluded, no evidence); points in front of it
//! (free-space violations) contradict the pose. The check runs both ways. It separates right
//! from wrong poses much better than overlap counts, which a wrong pose sliding two planes over
//! each other can score highly.
//!
//! Pinhole cameras keep a z-buffer; range sweeps around a known origin (`sensor = spherical`:
//! LiDAR) keep a spherical range image, and "in front" means a shorter range along the same
//! bearing.

use super::{Transform, transform_point};
use crate::camera::{DepthImage, Intrinsics, PosedCamera, render_depth};
use serde::Serialize;

/// What the free-space checks know of one view's sensor.
#[derive(Debug, Clone, Copy)]
pub enum Viewer {
    /// A camera with known intrinsics at the cloud's origin, looking along +z.
    Pinhole(Intrinsics),
    /// A virtual camera where the points say their sensor stood (see `sensing`).
    Posed(PosedCamera),
    /// A sweep around `origin` (in the cloud's frame).
    Spherical { origin: [f32; 3] },
}

impl Viewer {
    /// Where the sensor was, in its cloud's frame.
    pub fn origin(&self) -> [f32; 3] {
        match self {
            Viewer::Pinhole(_) => [0.0; 3],
            Viewer::Posed(c) => c.origin.map(|x| x as f32),
            Viewer::Spherical { origin } => *origin,
        }
    }
}

/// Counts of one check (both directions added).
#[derive(Debug, Clone, Copy, Default, Serialize, serde::Deserialize, PartialEq)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
pub struct Visibility {
    pub agree: usize,
    pub violate: usize,
    pub occluded: usize,
    /// agree / (agree + violate); 0 without evidence.
    pub ratio: f64,
    /// agree - 2 violate: the ranking score (violations are stronger evidence than agreement).
    pub score: f64,
}

impl Visibility {
    /// Points hidden behind the other cloud's surfaces per point agreeing with them.
    pub fn hidden_per_agreeing(&self) -> f64 {
        self.occluded as f64 / self.agree.max(1) as f64
    }
}

/// Both clouds' range images, prepared once per registration, scoring any number of poses.
pub struct FreeSpaceCheck {
    source_points: Vec<[f32; 3]>,
    target_points: Vec<[f32; 3]>,
    source_depth: RangeImage,
    target_depth: RangeImage,
    /// Depth tolerance (m) within which a point agrees with the surface.
    tolerance: f32,
}

/// z-buffers at 1/4 of a given camera's resolution: coarse enough that a voxel-downsampled cloud
/// covers its pixels, fine enough to see objects.
const DOWNSCALE: u32 = 4;

impl FreeSpaceCheck {
    pub fn new(source: &[[f32; 3]], sv: Viewer, target: &[[f32; 3]], tv: Viewer, tolerance: f32) -> Self {
        let (source_depth, target_depth) =
            rayon::join(|| RangeImage::new(source, sv, tolerance), || RangeImage::new(target, tv, tolerance));
        FreeSpaceCheck {
            source_points: source.to_vec(),
            target_points: target.to_vec(),
            source_depth,
            target_depth,
            tolerance,
        }
    }

    /// Check `t` (source -> target) in both directions.
    pub fn check(&self, t: &Transform) -> Visibility {
        let inv = t.try_inverse().unwrap_or_else(Transform::identity);
        let a = one_way(&self.source_points, t, &self.target_depth, self.tolerance);
        let b = one_way(&self.target_points, &inv, &self.source_depth, self.tolerance);
        let agree = a.0 + b.0;
        let violate = a.1 + b.1;
        let ratio = if agree + violate > 0 { agree as f64 / (agree + violate) as f64 } else { 0.0 };
        Visibility { agree, violate, occluded: a.2 + b.2, ratio, score: agree as f64 - 2.0 * violate as f64 }
    }
}

/// One view's nearest surface along each bearing.
enum RangeImage {
    Pinhole(DepthImage),
    Posed(PosedCamera, DepthImage),
    Spherical(SphericalImage),
}

impl RangeImage {
    fn new(points: &[[f32; 3]], viewer: Viewer, tolerance: f32) -> Self {
        match viewer {
            Viewer::Pinhole(k) => RangeImage::Pinhole(render_depth(points, &k, DOWNSCALE)),
            // The virtual camera's pixels already have the check's resolution.
            Viewer::Posed(c) => {
                let seen: Vec<[f32; 3]> = points.iter().map(|p| c.to_camera(*p)).collect();
                RangeImage::Posed(c, render_depth(&seen, &c.intrinsics, 1))
            }
            Viewer::Spherical { origin } => {
                RangeImage::Spherical(SphericalImage::new(points, origin, tolerance))
            }
        }
    }

    /// A point's depth along its bearing and the depth the view saw there.
    #[inline]
    fn lookup(&self, p: [f32; 3]) -> Option<(f32, f32)> {
        match self {
            RangeImage::Pinhole(d) => d.pixel_of(p).map(|(u, v, z)| (z, d.at(u, v))),
            RangeImage::Posed(c, d) => d.pixel_of(c.to_camera(p)).map(|(u, v, z)| (z, d.at(u, v))),
            RangeImage::Spherical(s) => s.bin_of(p).map(|(i, r)| (r, s.range[i])),
        }
    }
}

/// A range image over azimuth and elevation around the sensor, keeping the nearest range per
/// bin. A bin spans about one tolerance at the median range (within 0.1-2 degrees), the
/// spherical counterpart of the z-buffer's quarter resolution.
struct SphericalImage {
    origin: [f32; 3],
    step: f32,
    elevation_min: f32,
    cols: usize,
    rows: usize,
    range: Vec<f32>,
}

impl SphericalImage {
    fn new(points: &[[f32; 3]], origin: [f32; 3], tolerance: f32) -> Self {
        // One pass for the ranges (their median sets the bin size) and the elevation span.
        let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
        let mut ranges: Vec<f32> = Vec::with_capacity(points.len());
        for p in points {
            if let Some((_, el, r)) = polar(*p, origin) {
                ranges.push(r);
                lo = lo.min(el);
                hi = hi.max(el);
            }
        }
        let median = if ranges.is_empty() {
            (lo, hi) = (0.0, 0.0);
            1.0
        } else {
            let mid = ranges.len() / 2;
            *ranges.select_nth_unstable_by(mid, f32::total_cmp).1
        };
        let step = (tolerance / median.max(1e-3)).clamp(0.1f32.to_radians(), 2f32.to_radians());
        let cols = (std::f32::consts::TAU / step).ceil() as usize;
        let rows = ((hi - lo) / step).floor() as usize + 1;
        let mut img = SphericalImage {
            origin,
            step,
            elevation_min: lo,
            cols,
            rows,
            range: vec![f32::INFINITY; cols * rows],
        };
        for p in points {
            if let Some((i, r)) = img.bin_of(*p) {
                img.range[i] = img.range[i].min(r);
            }
        }
        img
    }

    #[inline]
    fn bin_of(&self, p: [f32; 3]) -> Option<(usize, f32)> {
        let (az, el, r) = polar(p, self.origin)?;
        let row = ((el - self.elevation_min) / self.step).floor();
        if !(row >= 0.0 && (row as usize) < self.rows) {
            return None;
        }
        let col = (((az + std::f32::consts::PI) / self.step).floor() as usize).min(self.cols - 1);
        Some((row as usize * self.cols + col, r))
    }
}

/// Azimuth, elevation (radians) and range of a point seen from `origin`; `None` at the origin
/// itself or for non-finite points.
#[inline]
fn polar(p: [f32; 3], origin: [f32; 3]) -> Option<(f32, f32, f32)> {
    let d = [p[0] - origin[0], p[1] - origin[1], p[2] - origin[2]];
    let flat = (d[0] * d[0] + d[1] * d[1]).sqrt();
    let r = (flat * flat + d[2] * d[2]).sqrt();
    (r > 0.0 && r.is_finite()).then(|| (d[1].atan2(d[0]), d[2].atan2(flat), r))
}

fn one_way(points: &[[f32; 3]], t: &Transform, depth: &RangeImage, tol: f32) -> (usize, usize, usize) {
    let (mut agree, mut violate, mut occluded) = (0, 0, 0);
    for p in points {
        let Some((z, seen)) = depth.lookup(transform_point(t, *p)) else { continue };
        if !seen.is_finite() {
            continue;
        }
        let d = z - seen;
        if d.abs() <= tol {
            agree += 1;
        } else if d < 0.0 {
            violate += 1;
        } else {
            occluded += 1;
        }
    }
    (agree, violate, occluded)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A box seen from the origin: back wall at z = 3 and a block in front at z = 2.
    fn scene() -> Vec<[f32; 3]> {
        let mut pts = Vec::new();
        for i in 0..60 {
            for j in 0..60 {
                let (x, y) = (-1.5 + i as f32 * 0.05, -1.5 + j as f32 * 0.05);
                pts.push(if (-0.5..0.5).contains(&x) && (-0.5..0.5).contains(&y) {
                    [x, y, 2.0]
                } else {
                    [x, y, 3.0]
                });
            }
        }
        pts
    }

    #[test]
    fn right_pose_agrees_and_wrong_pose_violates() {
        let k = Intrinsics { fx: 200.0, fy: 200.0, cx: 160.0, cy: 120.0, width: 320, height: 240 };
        let pts = scene();
        let check = FreeSpaceCheck::new(&pts, Viewer::Pinhole(k), &pts, Viewer::Pinhole(k), 0.05);
        let right = check.check(&Transform::identity());
        assert!(right.ratio > 0.99 && right.agree > 1000, "{right:?}");
        // Moving the source 0.6 m toward the camera puts the back wall in front of the target's.
        let mut wrong = Transform::identity();
        wrong[(2, 3)] = -0.6;
        let w = check.check(&wrong);
        assert!(w.ratio < 0.3 && w.score < right.score, "{w:?}");
    }
}
