//! How the chosen pose's final refinement runs: decided once per pair, here.
//!
//! `refine = auto` picks by how the clouds were sensed. Single sensor frames (both clouds with a
//! camera, or spherical sweeps) carry per-point noise of about the refinement resolution: GICP's
//! plane covariances absorb it, in stages from 2 voxels to 0.5 (7-Scenes gap 50: Trans@5 81.6
//! against 78.9 for point-to-plane). Clouds without a sensor model are fused reconstructions
//! (TSDF fragments, merged scans) whose surfaces are averaged smooth: there a single
//! point-to-plane stage at 0.4 voxels lands closest, because a wider distance lets the
//! non-overlapping rims and the fusion's small distortions pull the pose (3DMatch: Trans@5 72.1
//! against 68.9 for the GICP stages; 3DLoMatch Trans@10 47.6 against 42.9; GICP started at the
//! ground truth itself ends at 72.1 and 52.4). `bench/RESULTS-registration.md` has the figures.

use super::params::RegistrationParams;
use super::refine::{RefineMethod, Residual};
use serde::Serialize;

/// Why the refinement runs as it does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum RefineReason {
    /// The request named the method (`refine`), with `refine_distance_factors`.
    Requested,
    /// `auto` on clouds with a sensor model (cameras, or `sensor = spherical`).
    SensorFrames,
    /// `auto` on clouds without one: fused surfaces, `refine_fused_distance_factors`.
    FusedSurfaces,
}

/// The final refinement as run: reported with the result.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
pub struct RefinePlan {
    /// `null`: no refinement (`refine = none`).
    pub residual: Option<Residual>,
    /// Correspondence distances of the stages, coarse to fine, as factors of the voxel size.
    pub distance_factors: Vec<f64>,
    pub reason: RefineReason,
}

/// The plan for a pair; `sensed`: both clouds come with a sensor model the free-space checks
/// can use (see [`super::visibility::viewers`]).
pub fn plan(p: &RegistrationParams, sensed: bool) -> RefinePlan {
    let requested = |residual| RefinePlan {
        residual,
        distance_factors: p.refine_distance_factors.clone(),
        reason: RefineReason::Requested,
    };
    match p.refine {
        RefineMethod::PointToPlane => requested(Some(Residual::PointToPlane)),
        RefineMethod::Gicp => requested(Some(Residual::Gicp)),
        RefineMethod::None => requested(None),
        RefineMethod::Auto if sensed => RefinePlan {
            residual: Some(Residual::Gicp),
            distance_factors: p.refine_distance_factors.clone(),
            reason: RefineReason::SensorFrames,
        },
        RefineMethod::Auto => RefinePlan {
            residual: Some(Residual::PointToPlane),
            distance_factors: p.refine_fused_distance_factors.clone(),
            reason: RefineReason::FusedSurfaces,
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn auto_follows_the_sensor_model_and_a_named_method_wins() {
        let mut p = RegistrationParams::default();
        assert_eq!(p.refine, RefineMethod::Auto);
        let sensed = plan(&p, true);
        assert_eq!((sensed.residual, sensed.reason), (Some(Residual::Gicp), RefineReason::SensorFrames));
        assert_eq!(sensed.distance_factors, p.refine_distance_factors);
        let fused = plan(&p, false);
        assert_eq!(
            (fused.residual, fused.reason),
            (Some(Residual::PointToPlane), RefineReason::FusedSurfaces)
        );
        assert_eq!(fused.distance_factors, p.refine_fused_distance_factors);
        p.refine = RefineMethod::Gicp;
        assert_eq!(plan(&p, false).residual, Some(Residual::Gicp));
        p.refine = RefineMethod::None;
        assert_eq!(plan(&p, true).residual, None);
    }
}
