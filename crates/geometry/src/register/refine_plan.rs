//! How the chosen pose's final refinement runs: decided once per pair, here.
//!
//! `refine = auto` picks by how the clouds were sensed ([`super::sensing`]: a camera given, a
//! sensor position the points show, or a spherical sweep). Single sensor frames carry per-point noise of about the refinement resolution: GICP's
//! plane covariances absorb it, in stages from 2 voxels to 0.5 (7-Scenes gap 50: Trans@5 81.6
//! against 78.9 for point-to-plane). Clouds no single viewpoint explains are fused reconstructions
//! (TSDF fragments, merged scans) whose surfaces are averaged smooth: there a single
//! point-to-plane stage at 0.4 voxels lands closest, because a wider distance lets the
//! non-overlapping rims and the fusion's small distortions pull the pose (3DMatch: Trans@5 72.1
//! against 68.9 for the GICP stages; 3DLoMatch Trans@10 47.6 against 42.9; GICP started at the
//! ground truth itself ends at 72.1 and 52.4). `bench/RESULTS-registration.md` has the figures.

use super::constraint::TranslationConstraint;
use super::params::RegistrationParams;
use super::refine::{RefineMethod, Residual};
use super::sensing::{CloudSensing, Sensing};
use serde::Serialize;

/// Why the refinement runs as it does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum RefineReason {
    /// The request named the method (`refine`), with `refine_distance_factors`.
    Requested,
    /// `auto` on two single views: both clouds have a sensor (a camera given, a position their
    /// points show, or `sensor = spherical`).
    SensorFrames,
    /// `auto` when a cloud has none (no single viewpoint explains it): fused surfaces,
    /// `refine_fused_distance_factors`.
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
    /// How each cloud was sensed: the evidence the plan and the free-space checks rest on.
    pub source_sensor: CloudSensing,
    pub target_sensor: CloudSensing,
    /// What the final refinement did to the chosen pose (`null` when no pose was chosen).
    pub effect: Option<RefineEffect>,
}

/// How far the final refinement moved the pose it started from, and the correspondences that
/// support it (within the verdict's inlier distance) before and after: the verdict distrusts a
/// pose the refinement dragged away from its own evidence.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, serde::Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
pub struct RefineEffect {
    pub moved_degrees: f64,
    pub moved_meters: f64,
    pub support_before: usize,
    pub support_after: usize,
    /// How firmly the overlapping surfaces pin the final pose's translation.
    #[serde(default)]
    pub translation_constraint: Option<TranslationConstraint>,
}

/// The plan for a pair, from the request and how its clouds were sensed.
pub fn plan(p: &RegistrationParams, sensing: &Sensing) -> RefinePlan {
    let sensed = sensing.viewers().is_some();
    let with = |residual, distance_factors: &Vec<f64>, reason| RefinePlan {
        residual,
        distance_factors: distance_factors.clone(),
        reason,
        source_sensor: sensing.source.clone(),
        target_sensor: sensing.target.clone(),
        effect: None,
    };
    let requested = |residual| with(residual, &p.refine_distance_factors, RefineReason::Requested);
    match p.refine {
        RefineMethod::PointToPlane => requested(Some(Residual::PointToPlane)),
        RefineMethod::Gicp => requested(Some(Residual::Gicp)),
        RefineMethod::None => requested(None),
        RefineMethod::Auto if sensed => {
            with(Some(Residual::Gicp), &p.refine_distance_factors, RefineReason::SensorFrames)
        }
        RefineMethod::Auto => {
            with(Some(Residual::PointToPlane), &p.refine_fused_distance_factors, RefineReason::FusedSurfaces)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn auto_follows_the_sensor_model_and_a_named_method_wins() {
        let mut p = RegistrationParams::default();
        assert_eq!(p.refine, RefineMethod::Auto);
        let (cameras, fused) = (Sensing::cameras_for_tests(), Sensing::unknown_for_tests());
        let sensed = plan(&p, &cameras);
        assert_eq!((sensed.residual, sensed.reason), (Some(Residual::Gicp), RefineReason::SensorFrames));
        assert_eq!(sensed.distance_factors, p.refine_distance_factors);
        let fused = plan(&p, &fused);
        assert_eq!(
            (fused.residual, fused.reason),
            (Some(Residual::PointToPlane), RefineReason::FusedSurfaces)
        );
        assert_eq!(fused.distance_factors, p.refine_fused_distance_factors);
        p.refine = RefineMethod::Gicp;
        assert_eq!(plan(&p, &Sensing::unknown_for_tests()).residual, Some(Residual::Gicp));
        p.refine = RefineMethod::None;
        assert_eq!(plan(&p, &cameras).residual, None);
    }
}
