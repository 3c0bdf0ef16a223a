//! Free-space verification of a pose hypothesis for clouds seen from one viewpoint each
//! (depth frames, range scans).
//!
//! A camera that saw a surface at depth z along a ray also saw that the ray is empty in front
//! of it. Under a correct pose, source points that land inside the target's view lie on the
//! target's surface (agree) or behind it (occluded, no evidence); points in front of it
//! (free-space violations) contradict the pose. The check runs both ways. It separates right
//! from wrong poses much better than overlap counts, which a wrong pose sliding two planes over
//! each other can score highly.

use super::{Transform, transform_point};
use crate::camera::{DepthImage, Intrinsics, render_depth};
use serde::Serialize;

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

/// Both clouds' z-buffers, prepared once per registration, scoring any number of poses.
pub struct VisibilityCheck {
    source_points: Vec<[f32; 3]>,
    target_points: Vec<[f32; 3]>,
    source_depth: DepthImage,
    target_depth: DepthImage,
    /// Depth tolerance (m) within which a point agrees with the surface.
    tolerance: f32,
}

/// z-buffers at 1/4 of the camera resolution: coarse enough that a voxel-downsampled cloud
/// covers its pixels, fine enough to see objects.
const DOWNSCALE: u32 = 4;

impl VisibilityCheck {
    /// `None` unless both clouds carry a camera.
    pub fn new(
        source: &[[f32; 3]],
        source_camera: Option<&Intrinsics>,
        target: &[[f32; 3]],
        target_camera: Option<&Intrinsics>,
        tolerance: f32,
    ) -> Option<Self> {
        let (sc, tc) = (source_camera?, target_camera?);
        let (source_depth, target_depth) =
            rayon::join(|| render_depth(source, sc, DOWNSCALE), || render_depth(target, tc, DOWNSCALE));
        Some(VisibilityCheck {
            source_points: source.to_vec(),
            target_points: target.to_vec(),
            source_depth,
            target_depth,
            tolerance,
        })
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

fn one_way(points: &[[f32; 3]], t: &Transform, depth: &DepthImage, tol: f32) -> (usize, usize, usize) {
    let (mut agree, mut violate, mut occluded) = (0, 0, 0);
    for p in points {
        let Some((u, v, z)) = depth.pixel_of(transform_point(t, *p)) else { continue };
        let seen = depth.at(u, v);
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
        let check = VisibilityCheck::new(&pts, Some(&k), &pts, Some(&k), 0.05).unwrap();
        let right = check.check(&Transform::identity());
        assert!(right.ratio > 0.99 && right.agree > 1000, "{right:?}");
        // Moving the source 0.6 m toward the camera puts the back wall in front of the target's.
        let mut wrong = Transform::identity();
        wrong[(2, 3)] = -0.6;
        let w = check.check(&wrong);
        assert!(w.ratio < 0.3 && w.score < right.score, "{w:?}");
        assert!(VisibilityCheck::new(&pts, None, &pts, Some(&k), 0.05).is_none());
    }
}
