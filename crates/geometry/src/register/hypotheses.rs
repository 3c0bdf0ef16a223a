//! Pose hypotheses: what the robust estimators propose, each polished by a short
//! point-to-plane pass and scored, so the verdict can choose among them.

use super::Transform;
use super::contenders::Contender;
use super::free_space_check::{FreeSpaceCheck, Visibility};
use super::params::{Method, RegistrationParams};
use super::poses::pose_difference;
use super::refine::{IcpParams, RefineMethod, RefineTarget, Residual, refine};
use super::result::Estimator;
use super::robust::{self, Estimate, Failure, KcoreParams, RansacParams};
use super::sets::MatchSetLabel;
use super::stats::CandidateStats;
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
    let seeds = || seed_clique_proposals(sx, tx, inlier_dist, p);
    let all = match p.method {
        Method::Kcore => kcore(),
        Method::Ransac => ransac_proposals(sx, tx, voxel, p, p.seed),
        Method::SeedCliques => seeds(),
        Method::Auto => {
            let (mut a, b) = rayon::join(kcore, seeds);
            a.extend(b);
            a
        }
    };
    // The correspondences' source centroid: where the poses are compared.
    dedupe(all, &[], centroid(sx), inlier_dist)
}

/// The seed of estimation round `round` (0: the request's own seed).
pub fn round_seed(seed: u64, round: usize) -> u64 {
    seed.wrapping_add((round as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15))
}

/// Estimation round `round` after the first: RANSAC alone with the round's seed, without the
/// poses `known` already holds. Empty when the method has no random choice to make again
/// (k-core, seed cliques: the same correspondences give the same poses).
pub fn propose_again(
    sx: &[[f32; 3]],
    tx: &[[f32; 3]],
    voxel: f64,
    p: &RegistrationParams,
    round: usize,
    known: &[Transform],
) -> Vec<Proposal> {
    if matches!(p.method, Method::Kcore | Method::SeedCliques) {
        return Vec::new();
    }
    let all = ransac_proposals(sx, tx, voxel, p, round_seed(p.seed, round));
    dedupe(all, known, centroid(sx), p.inlier_factor * voxel)
}

fn ransac_proposals(
    sx: &[[f32; 3]],
    tx: &[[f32; 3]],
    voxel: f64,
    p: &RegistrationParams,
    seed: u64,
) -> Vec<Proposal> {
    let t0 = Instant::now();
    let rp = RansacParams {
        max_correspondence_distance: p.inlier_factor * voxel,
        max_iterations: p.ransac_max_iterations,
        confidence: p.ransac_confidence,
        ..RansacParams::for_voxel(voxel, seed)
    };
    let out = robust::estimate_ransac_top(sx, tx, &rp, p.ransac_hypotheses);
    as_proposals(Estimator::Ransac, out, t0)
}

/// An estimator's poses (or its failure) as proposals, with the seconds since `t0`.
fn as_proposals(estimator: Estimator, out: Result<Vec<Estimate>, Failure>, t0: Instant) -> Vec<Proposal> {
    let seconds = t0.elapsed().as_secs_f64();
    match out {
        Ok(list) => list.into_iter().map(|e| Proposal { estimator, outcome: Ok(e), seconds }).collect(),
        Err(f) => vec![Proposal { estimator, outcome: Err(f), seconds }],
    }
}

fn seed_clique_proposals(
    sx: &[[f32; 3]],
    tx: &[[f32; 3]],
    inlier_dist: f64,
    p: &RegistrationParams,
) -> Vec<Proposal> {
    let t0 = Instant::now();
    let sp = robust::SeedCliqueParams { noise_bound: inlier_dist, max_seeds: p.seed_clique_max_seeds };
    as_proposals(
        Estimator::SeedCliques,
        robust::estimate_seed_cliques(sx, tx, &sp, p.seed_clique_hypotheses),
        t0,
    )
}

/// Drop proposals whose pose repeats an earlier one or one of `known` (5 degrees, 3 inlier
/// distances): the estimators often agree, and refining the same pose twice only costs time.
fn dedupe(all: Vec<Proposal>, known: &[Transform], pivot: [f32; 3], inlier_dist: f64) -> Vec<Proposal> {
    let same = |a: &Transform, b: &Transform| {
        let (deg, dist) = pose_difference(a, b, pivot);
        deg < 5.0 && dist < 3.0 * inlier_dist
    };
    let mut kept: Vec<Proposal> = Vec::with_capacity(all.len());
    for prop in all {
        let repeat = match &prop.outcome {
            Ok(e) => {
                known.iter().any(|k| same(k, &e.transform))
                    || kept
                        .iter()
                        .any(|k| k.outcome.as_ref().is_ok_and(|ke| same(&ke.transform, &e.transform)))
            }
            Err(_) => false,
        };
        if !repeat {
            kept.push(prop);
        }
    }
    kept
}

/// Polish every proposal at the descriptor resolution and score it (fitness, and the
/// free-space check when both clouds have a camera): one contender each, in proposal order,
/// failed proposals kept with their error. `proposals` are tagged with their match set's index
/// into `labels`.
pub fn score_all(
    proposals: Vec<(usize, Proposal)>,
    labels: &[MatchSetLabel],
    source_points: &[[f32; 3]],
    target: &RefineTarget,
    visibility: Option<&FreeSpaceCheck>,
    voxel: f64,
    p: &RegistrationParams,
) -> Vec<Contender> {
    let icp = coarse_icp(voxel, p);
    proposals
        .into_par_iter()
        .map(|(set, prop)| match prop.outcome {
            Ok(e) => {
                let scored = score_pose(&e.transform, source_points, target, visibility, &icp);
                let stats = CandidateStats { estimate: Some(e.stats), ..Default::default() };
                scored.contender(prop.estimator, set, labels[set], e.inliers.len(), prop.seconds, stats)
            }
            Err(f) => Contender::failed(prop.estimator, set, labels[set], f.to_string(), prop.seconds),
        })
        .collect()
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

/// One pose after the per-candidate polish, with its scores.
pub struct Scored {
    pub pose: Transform,
    pub fitness: f64,
    pub inlier_rmse: f64,
    pub visibility: Option<Visibility>,
}

impl Scored {
    /// The competing record of this pose, with what proposed it.
    pub fn contender(
        self,
        estimator: Estimator,
        set: usize,
        label: MatchSetLabel,
        inliers: usize,
        seconds: f64,
        stats: CandidateStats,
    ) -> Contender {
        Contender {
            estimator,
            set,
            label,
            pose: Some(self.pose),
            competing: true,
            error: None,
            inliers,
            fitness: self.fitness,
            inlier_rmse: self.inlier_rmse,
            visibility: self.visibility,
            seconds,
            stats,
        }
    }
}

/// Polish one pose and score it.
pub fn score_pose(
    pose: &Transform,
    source_points: &[[f32; 3]],
    target: &RefineTarget,
    visibility: Option<&FreeSpaceCheck>,
    icp: &IcpParams,
) -> Scored {
    let r = refine(source_points, None, target, pose, icp);
    let visibility = visibility.map(|v| v.check(&r.transform));
    Scored { pose: r.transform, fitness: r.fitness, inlier_rmse: r.inlier_rmse, visibility }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::register::robust::synth::random_rotation;
    use nalgebra::Vector3;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// 300 correspondences over a 4 m room-sized box, 60 of them right under one pose.
    fn matches() -> (Vec<[f32; 3]>, Vec<[f32; 3]>, Transform) {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let r = random_rotation(&mut rng, 40.0);
        let t = Vector3::new(0.4, -0.2, 0.3);
        let mut pose = Transform::identity();
        pose.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
        pose.fixed_view_mut::<3, 1>(0, 3).copy_from(&t);
        let mut point =
            || [rng.random_range(-2.0..2.0), rng.random_range(-2.0..2.0), rng.random_range(-2.0..2.0)];
        let (mut sx, mut tx) = (Vec::new(), Vec::new());
        for k in 0..300 {
            let s: [f32; 3] = point();
            let q = r * Vector3::new(s[0] as f64, s[1] as f64, s[2] as f64) + t;
            sx.push(s);
            tx.push(if k % 5 == 0 { [q.x as f32, q.y as f32, q.z as f32] } else { point() });
        }
        (sx, tx, pose)
    }

    #[test]
    fn later_rounds_draw_their_own_seed_and_skip_poses_already_known() {
        assert_eq!(round_seed(7, 0), 7);
        assert_ne!(round_seed(7, 1), round_seed(7, 2));
        let (sx, tx, pose) = matches();
        let p = RegistrationParams::default();
        let first = propose(&sx, &tx, 0.05, &p);
        // The first round of `auto` draws nothing at random: the same poses for every seed.
        assert!(first.iter().all(|x| x.estimator != Estimator::Ransac));
        let other = propose(&sx, &tx, 0.05, &RegistrationParams { seed: 99, ..p.clone() });
        let poses = |props: &[Proposal]| -> Vec<Transform> {
            props.iter().filter_map(|x| Some(x.outcome.as_ref().ok()?.transform)).collect()
        };
        assert_eq!(poses(&first), poses(&other));
        let found = |props: &[Proposal]| {
            props.iter().filter_map(|x| x.outcome.as_ref().ok()).any(|e| {
                let (deg, dist) = pose_difference(&e.transform, &pose, [0.0; 3]);
                deg < 1.0 && dist < 0.02
            })
        };
        assert!(found(&first), "the first round finds the planted pose");
        // Unknown poses: the round runs RANSAC with its own seed and finds the pose again.
        let again = propose_again(&sx, &tx, 0.05, &p, 1, &[]);
        assert!(found(&again) && again.iter().all(|x| x.estimator == Estimator::Ransac));
        let seeds: Vec<u64> = again.iter().filter_map(|x| x.outcome.as_ref().ok()?.stats.seed()).collect();
        assert!(!seeds.is_empty() && seeds.iter().all(|&s| s == round_seed(p.seed, 1)), "{seeds:?}");
        // Known: the round does not offer it a second time.
        assert!(!found(&propose_again(&sx, &tx, 0.05, &p, 1, &[pose])));
        // k-core and seed cliques draw nothing at random: no second round for them.
        for method in [Method::Kcore, Method::SeedCliques] {
            let q = RegistrationParams { method, ..p.clone() };
            assert!(propose_again(&sx, &tx, 0.05, &q, 1, &[]).is_empty(), "{method:?}");
        }
    }
}
