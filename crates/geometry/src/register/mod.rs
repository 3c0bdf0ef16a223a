//! Geometric registration: descriptors, matching, robust estimation, refinement, verdict.

pub mod constraint;
pub mod contenders;
pub mod contest;
pub mod final_polish;
pub mod fine;
pub mod fpfh;
pub mod free_space_check;
pub mod free_space_search;
pub mod hypotheses;
pub mod matching;
pub mod params;
pub mod pipeline;
pub mod poses;
pub mod prepared;
pub mod quality;
pub mod refine;
pub mod refine_plan;
pub mod report;
pub mod result;
pub mod robust;
pub mod selection;
pub mod sensing;
pub mod sets;
pub mod slide;
pub mod stats;

use nalgebra::Matrix4;

/// A rigid transform as a 4x4 homogeneous matrix mapping source points into the target frame.
pub type Transform = Matrix4<f64>;

/// Apply a rigid transform to one point.
#[inline]
pub fn transform_point(t: &Transform, p: [f32; 3]) -> [f32; 3] {
    let (x, y, z) = (p[0] as f64, p[1] as f64, p[2] as f64);
    [
        (t[(0, 0)] * x + t[(0, 1)] * y + t[(0, 2)] * z + t[(0, 3)]) as f32,
        (t[(1, 0)] * x + t[(1, 1)] * y + t[(1, 2)] * z + t[(1, 3)]) as f32,
        (t[(2, 0)] * x + t[(2, 1)] * y + t[(2, 2)] * z + t[(2, 3)]) as f32,
    ]
}

/// Both clouds in the target frame as one cloud, tinted so a viewer tells them apart at a
/// glance (source orange, target blue): what `--write-aligned` and `aligned.ply` return.
pub fn aligned_cloud(
    source: &crate::cloud::PointCloud,
    target: &crate::cloud::PointCloud,
    t: &Transform,
) -> crate::cloud::PointCloud {
    let mut points: Vec<[f32; 3]> = source.points.iter().map(|p| transform_point(t, *p)).collect();
    points.extend_from_slice(&target.points);
    let mut colors = vec![[255u8, 140, 0]; source.len()];
    colors.extend(std::iter::repeat_n([0u8, 110, 255], target.len()));
    crate::cloud::PointCloud {
        points,
        normals: None,
        colors: Some(colors),
        camera: target.camera,
        viewpoint: None,
    }
}
