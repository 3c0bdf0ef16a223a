//! Pose hypotheses: what the robust estimators propose, each polished by a short
//! point-to-plane pass and scored, so the verdict can choose among them.

use super::Transform;
use super::params::{Method, RegistrationParams};
use super::quality::pose_difference;
use super::refine::{IcpParams, RefineMethod, RefineTarget, Residual, refine};
use super::result::{Candidate, Estimator, matrix_rows};
use super::robust::{self, Estimate, Failure, KcoreParams, RansacParams};
use super::sets::MatchSetLabel;
use super::visibility::VisibilityCheck;
use crate::cloud::centroid;
use rayon::prelude::*;
use std::time::Instant;

/// One estimator output before refinement.
pub struct Proposal {
    pub estimator: Estimator,
    pub outcome: Result<Estimate, Failure>,
    pub seconds: f64,
}

/// Run the estimators the method asks for on correspondences `sx[i] <-> tx[i]`.
pub fn propose(sx: &[[f32; 3]], tx: &[[f32; 3]], voxel: f64, p: &RegistrationParams) -> Vec<Proposal> {
    let inlier_dist = p.inlier_factor * voxel;
    let kcore = || {
        let t0 = Instant::now();
        let kp = KcoreParams { noise_bound: inlier_dist, ..KcoreParams::for_voxel(voxel, p.seed) };
        vec![Proposal {
            estimator: Estimator::Kcore,
            outcome: robust::estimate_kcore(sx, tx, &kp),
            seconds: t0.elapsed().as_secs_f64(),
        }]
    };
    let ransac = || {
        let t0 = Instant::now();
        let rp = RansacParams {
            max_correspondence_distance: inlier_dist,
            max_iterations: p.ransac_max_iterations,
            confidence: p.ransac_confidence,
            ..RansacParams::for_voxel(voxel, p.seed)
        };
        let out = robust::estimate_ransac_top(sx, tx, &rp, p.ransac_hypotheses);
        let seconds = t0.elapsed().as_secs_f64();
        match out {
            Ok(list) => list
                .into_iter()
                .map(|e| Proposal { estimator: Estimator::Ransac, outcome: Ok(e), seconds })
                .collect(),
            Err(f) => vec![Proposal { estimator: Estimator::Ransac, outcome: Err(f), seconds }],
        }
    };
    let all = match p.method {
        Method::Kcore => kcore(),
        Method::Ransac => ransac(),
        Method::Auto => {
            let (mut a, b) = rayon::join(kcore, ransac);
            a.extend(b);
            a
        }
    };
    // The correspondences' source centroid: where the poses are compared.
    dedupe(all, centroid(sx), inlier_dist)
}

/// Drop proposals whose pose repeats an earlier one (5 degrees, 3 inlier distances): the
/// estimators often agree, and refining the same pose twice only costs time.
fn dedupe(all: Vec<Proposal>, pivot: [f32; 3], inlier_dist: f64) -> Vec<Proposal> {
    let mut kept: Vec<Proposal> = Vec::with_capacity(all.len());
    for prop in all {
        let repeat = match &prop.outcome {
            Ok(e) => kept.iter().any(|k| {
                k.outcome.as_ref().is_ok_and(|ke| {
                    let (deg, dist) = pose_difference(&ke.transform, &e.transform, pivot);
                    deg < 5.0 && dist < 3.0 * inlier_dist
                })
            }),
            Err(_) => false,
        };
        if !repeat {
            kept.push(prop);
        }
    }
    kept
}

/// Polish every proposal at the descriptor resolution and score it (fitness, and the
/// free-space check when both clouds have a camera). Returns candidates in proposal order and
/// the polished transforms (`None` for failed proposals).
pub fn polish(
    proposals: Vec<Proposal>,
    source_points: &[[f32; 3]],
    target: &RefineTarget,
    visibility: Option<&VisibilityCheck>,
    voxel: f64,
    p: &RegistrationParams,
) -> (Vec<Candidate>, Vec<Option<Transform>>) {
    let icp = coarse_icp(voxel, p);
    proposals
        .into_par_iter()
        .map(|prop| match prop.outcome {
            Ok(e) => {
                let (c, t) = polish_pose(&e.transform, source_points, target, visibility, &icp);
                let c = Candidate {
                    estimator: prop.estimator,
                    inliers: e.inliers.len(),
                    seconds: prop.seconds,
                    stats: e.stats,
                    ..c
                };
                (c, Some(t))
            }
            Err(f) => {
                let c = Candidate {
                    estimator: prop.estimator,
                    match_set: MatchSetLabel::Geometry,
                    ok: false,
                    error: Some(f.to_string()),
                    inliers: 0,
                    fitness: 0.0,
                    inlier_rmse: 0.0,
                    visibility: None,
                    seconds: prop.seconds,
                    stats: serde_json::Value::Null,
                    transform: matrix_rows(&Transform::identity()),
                };
                (c, None)
            }
        })
        .unzip()
}

/// The per-candidate refinement: a short point-to-plane pass at the descriptor resolution.
pub fn coarse_icp(voxel: f64, p: &RegistrationParams) -> IcpParams {
    IcpParams {
        method: (p.refine != RefineMethod::None).then_some(Residual::PointToPlane),
        max_correspondence_distance: p.refine_coarse_distance_factor * voxel,
        max_iterations: p.refine_max_iterations,
        rotation_epsilon: 1e-3,
        translation_epsilon: 1e-2 * voxel,
    }
}

/// Polish one pose and score it: a geometry candidate whose estimator fields (estimator,
/// inliers, seconds, stats) the caller fills in.
pub fn polish_pose(
    pose: &Transform,
    source_points: &[[f32; 3]],
    target: &RefineTarget,
    visibility: Option<&VisibilityCheck>,
    icp: &IcpParams,
) -> (Candidate, Transform) {
    let r = refine(source_points, None, target, pose, icp);
    let vis = visibility.map(|v| v.check(&r.transform));
    let c = Candidate {
        estimator: Estimator::None,
        match_set: MatchSetLabel::Geometry,
        ok: true,
        error: None,
        inliers: 0,
        fitness: r.fitness,
        inlier_rmse: r.inlier_rmse,
        visibility: vis,
        seconds: 0.0,
        stats: serde_json::Value::Null,
        transform: matrix_rows(&r.transform),
    };
    (c, r.transform)
}
