//! The chosen candidate's last refinement at the refinement resolution: the stages of the pair's
//! [`RefinePlan`] (coarse to fine), checked against the free-space evidence.
//!
//! On repetitive structure the wide first stage (2 voxels) can pull a right pose back onto the
//! slide the descriptors preferred, the very slide the free-space search undid: the geometry
//! alone is about as happy there. When the stages lose more than [`DRIFT_TOLERANCE`] of the
//! starting pose's agreeing points in free-space score, the finest stage alone is run from the
//! start as well, and the result the free space prefers is kept.

use super::Transform;
use super::free_space_check::FreeSpaceCheck;
use super::params::RegistrationParams;
use super::quality::Polished;
use super::refine::{IcpParams, RefineTarget, refine};
use super::refine_plan::RefinePlan;
use nalgebra::Matrix3;

/// Fraction of the starting pose's agreeing points the refinement may lose in free-space score
/// before the finest-stage-only alternative is tried.
const DRIFT_TOLERANCE: f64 = 0.1;

/// The refinement source: points and, for GICP, their covariances.
pub type Source<'a> = (&'a [[f32; 3]], Option<&'a [Matrix3<f64>]>);

pub fn polish(
    source: Source,
    target: &RefineTarget,
    visibility: Option<&FreeSpaceCheck>,
    start: &Transform,
    voxel: f64,
    plan: &RefinePlan,
    p: &RegistrationParams,
) -> Polished {
    let factors = &plan.distance_factors;
    let mut staged = run_stages(source, target, start, plan, factors, voxel, p);
    let Some(vc) = visibility else { return staged };
    let (before, after) = (vc.check(start), vc.check(&staged.transform));
    staged.visibility = Some(after);
    if factors.len() < 2 || before.score - after.score <= DRIFT_TOLERANCE * before.agree as f64 {
        return staged;
    }
    let finest = &factors[factors.len() - 1..];
    let mut direct = run_stages(source, target, start, plan, finest, voxel, p);
    let seen = vc.check(&direct.transform);
    direct.visibility = Some(seen);
    if seen.score > after.score { direct } else { staged }
}

fn run_stages(
    (points, covariances): Source,
    target: &RefineTarget,
    start: &Transform,
    plan: &RefinePlan,
    factors: &[f64],
    voxel: f64,
    p: &RegistrationParams,
) -> Polished {
    let mut pose = *start;
    let mut last = None;
    for &f in factors {
        let ip = IcpParams {
            method: plan.residual,
            max_correspondence_distance: f * voxel,
            max_iterations: p.refine_max_iterations,
            rotation_epsilon: 1e-4,
            translation_epsilon: 1e-3 * voxel,
        };
        let stage = refine(points, covariances, target, &pose, &ip);
        pose = stage.transform;
        last = Some(stage);
    }
    let r = last.expect("validated: at least one refinement stage");
    Polished {
        transform: r.transform,
        fitness: r.fitness,
        inlier_rmse: r.inlier_rmse,
        visibility: None,
        constraint: None,
        best_view_visibility: None,
    }
}
