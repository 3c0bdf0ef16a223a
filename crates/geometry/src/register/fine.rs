//! The refinement resolution: the clouds the chosen pose is polished on and the free-space
//! checks look at, with what the refinement's residual needs (normals, plane covariances).

use super::params::RegistrationParams;
use super::refine::{RefineTarget, Residual, plane_covariances};
use crate::cloud::index::SpatialIndex;
use crate::cloud::normals::estimate_normals;
use crate::cloud::voxel::Downsampled;
use nalgebra::Matrix3;

/// One cloud at the refinement resolution.
pub struct Fine {
    pub points: Vec<[f32; 3]>,
    pub index: SpatialIndex,
    pub normals: Option<Vec<[f32; 3]>>,
    pub covariances: Option<Vec<Matrix3<f64>>>,
}

impl Fine {
    /// This cloud as what a refinement aligns onto.
    pub fn as_target(&self) -> RefineTarget<'_> {
        RefineTarget {
            points: &self.points,
            normals: self.normals.as_deref(),
            covariances: self.covariances.as_deref(),
            index: &self.index,
        }
    }
}

/// The refinement resolution's voxel for descriptor voxel `v`: never coarser than `v`.
pub fn refinement_voxel(v: f32, p: &RegistrationParams) -> f32 {
    (v * p.refine_voxel_factor).min(v)
}

/// Refinement-resolution clouds with what the refinement method needs.
pub fn prepare_fine(
    fs: Downsampled,
    ft: Downsampled,
    v: f64,
    p: &RegistrationParams,
    residual: Option<Residual>,
    target_anchor: [f32; 3],
) -> (Fine, Fine) {
    let build = |d: Downsampled, is_target: bool| {
        let mut points = d.cloud.points;
        let mut spacing = refinement_voxel(v as f32, p);
        // The source side only feeds residuals: a regular subsample bounds the cost without
        // losing the target's density, which is what sets the precision.
        if !is_target && points.len() > p.refine_max_points {
            let step = points.len().div_ceil(p.refine_max_points.max(1));
            points = points.into_iter().step_by(step).collect();
            // Every step-th point of a surface: step times fewer per area.
            spacing *= (step as f32).sqrt();
        }
        let index = SpatialIndex::new(&points);
        // Normals from the refinement resolution's own neighbourhood (the descriptor rule's
        // radius in fine voxels): a third of the neighbours of the descriptor radius, the same
        // precision (3DMatch Trans@5 72.1 either way).
        let normals = (is_target && residual == Some(Residual::PointToPlane)).then(|| {
            estimate_normals(
                &points,
                &index,
                (v * (p.normal_radius_factor * p.refine_voxel_factor) as f64) as f32,
                p.normal_max_nn,
                target_anchor,
            )
        });
        let covariances =
            (residual == Some(Residual::Gicp)).then(|| plane_covariances(&points, &index, 20, spacing));
        Fine { points, index, normals, covariances }
    };
    rayon::join(|| build(fs, false), || build(ft, true))
}
