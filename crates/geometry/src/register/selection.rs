//! The selection policy: which candidate pose wins, in one place. Candidates are ranked by the
//! free-space score when both clouds have a camera, else by fitness weighted by support;
//! two poses disagree when they differ by more than the parameters' degrees or voxels. When
//! image-feature sets compete with geometry, one more rule applies: a fused estimate that ranks
//! first but disagrees with the best geometry-only estimate and has fewer inliers (counted over
//! the correspondences of every set, so a small keypoint set and a large FPFH set are judged on
//! the same evidence) gives way to geometry.

use super::Transform;
use super::contenders::Contender;
use super::free_space_check::Visibility;
use super::free_space_search::SearchOutcome;
use super::params::RegistrationParams;
use super::poses::{Positions, inliers_under, pose_difference};
use super::result::Estimator;
use super::sets::MatchSetLabel;

/// Supporting matches a pose needs to be called a success: fewer when the free-space check
/// agrees strongly (independent evidence; low-overlap pairs rarely keep a dozen right matches).
/// The verdict's floor, kept with the ranking, which puts candidates below it last.
pub fn inlier_floor(visibility: Option<&Visibility>, p: &RegistrationParams) -> usize {
    if agrees_strongly(visibility, p) { p.min_inliers_with_visibility } else { p.min_inliers }
}

/// Whether the free-space check agrees strongly enough to count as independent evidence.
pub fn agrees_strongly(visibility: Option<&Visibility>, p: &RegistrationParams) -> bool {
    visibility.is_some_and(|v| v.ratio >= p.strong_visibility_ratio)
}

/// How candidates are ranked: by the free-space score when the check ran, else by overlap
/// weighted by support, fitness x sqrt(estimator inliers) (then fitness, then inliers).
///
/// Without free space, fitness alone prefers a wrong pose that slides large planes over each
/// other (floor onto floor, a wall onto a wall at 90 degrees) to a right pose with a little less
/// overlap but several times the descriptor support; the square root keeps a handful of extra
/// inliers from outvoting a clearly larger overlap. On the 3DLoMatch redkitchen pairs this
/// picks the right candidate in 32 of 42 pairs against fitness's 28, and keeps all 122 of
/// 3DMatch (bench/RESULTS-registration.md).
pub fn rank_key(c: &Contender) -> (f64, f64, usize) {
    match &c.visibility {
        Some(v) => (v.score, c.fitness, c.inliers),
        None => (c.fitness * (c.inliers as f64).sqrt(), c.fitness, c.inliers),
    }
}

/// Whether a candidate's own support reaches the inlier floor the verdict would apply to it
/// ([`inlier_floor`]). Only where free space ranks: there a slide of large planes over each
/// other can score far above the right pose with a handful of matches (gap-100 030: 8 matches,
/// free-space score 1240, against the right pose's 20 and 165), and would only be refused.
/// A free-space search candidate carries no estimator support of its own and stays eligible.
pub fn reaches_floor(c: &Contender, p: &RegistrationParams) -> bool {
    match &c.visibility {
        Some(v) if c.estimator != Estimator::FreeSpace => c.inliers >= inlier_floor(Some(v), p),
        _ => true,
    }
}

/// The best of the candidates `admissible` admits: those that reach the inlier floor first,
/// then by [`rank_key`]; ties go to the earlier candidate.
pub fn best(c: &[Contender], p: &RegistrationParams, admissible: impl Fn(usize) -> bool) -> Option<usize> {
    (0..c.len()).filter(|&i| admissible(i)).max_by(|&a, &b| {
        let (ka, kb) = (rank_key(&c[a]), rank_key(&c[b]));
        let (fa, fb) = (reaches_floor(&c[a], p), reaches_floor(&c[b], p));
        fa.cmp(&fb)
            .then(ka.0.total_cmp(&kb.0))
            .then(ka.1.total_cmp(&kb.1))
            .then(ka.2.cmp(&kb.2))
            .then(b.cmp(&a))
    })
}

/// Whether two poses disagree, with their difference (degrees, distance).
pub fn disagree(
    a: &Transform,
    b: &Transform,
    pivot: [f32; 3],
    voxel: f64,
    p: &RegistrationParams,
) -> (bool, f64, f64) {
    let (deg, dist) = pose_difference(a, b, pivot);
    (deg > p.disagreement_degrees || dist > p.disagreement_voxels * voxel, deg, dist)
}

/// Whether the free-space search's translation replaces the leading candidate's: it moves by
/// more than a voxel, gains more than `free_space_min_gain` x the candidate's agreeing voxels in
/// the grid score, and keeps at least `free_space_keep_agreement` of that agreement (a slide
/// back onto the right element overlaps about as much; a jump into emptier space does not).
pub fn take_offer(o: &SearchOutcome, voxel: f64, p: &RegistrationParams) -> bool {
    let here = o.agree_here as f64;
    o.shift > 1.5 * voxel
        && o.score_best - o.score_here > p.free_space_min_gain * here
        && o.agree_best as f64 >= p.free_space_keep_agreement * here
}

/// After the search took its offer, the searched pose and every candidate that agrees with it
/// (the same slide, found by another estimator or match set) stop competing.
pub fn withdraw_slid(
    contenders: &mut [Contender],
    slid: &Transform,
    pivot: [f32; 3],
    voxel: f64,
    p: &RegistrationParams,
) {
    for c in contenders.iter_mut() {
        if c.admissible().is_some_and(|other| !disagree(slid, other, pivot, voxel, p).0) {
            c.competing = false;
        }
    }
}

/// What the fallback rule decided: which candidates may win, whether it overruled a fused
/// estimate, and why.
pub struct Fallback {
    pub allowed: Vec<bool>,
    pub applied: bool,
    pub why: String,
}

/// The fallback rule. `enabled: false` lets a fused estimate win regardless (the report says
/// the rule would have applied).
///
/// A geometry estimate that the free-space check itself rejects (ratio below the verdict's
/// `min_visibility_ratio`) is no reference to fall back to, since the verdict would refuse it
/// anyway: the fused estimate stands (measured on the 7-Scenes gap-100 suite).
pub fn fallback(
    c: &[Contender],
    pool: &Positions,
    pivot: [f32; 3],
    voxel: f64,
    p: &RegistrationParams,
    enabled: bool,
) -> Fallback {
    let stand = |why: String| Fallback { allowed: vec![true; c.len()], applied: false, why };
    let Some(top) = best(c, p, |i| c[i].ok()) else {
        return stand("no estimator produced a pose".into());
    };
    let label = c[top].label;
    if label == MatchSetLabel::Geometry {
        return stand("the geometry-only estimate ranked first".into());
    }
    let Some(geo) = best(c, p, |i| c[i].ok() && c[i].label == MatchSetLabel::Geometry) else {
        return stand(format!("only the {label} set produced a pose"));
    };
    let pose = |i: usize| c[i].pose.expect("best admits only candidates with a pose");
    let (tf, tg) = (pose(top), pose(geo));
    let (differ, deg, dist) = disagree(&tf, &tg, pivot, voxel, p);
    if !differ {
        return stand(format!(
            "the {label} estimate ranked first and agrees with geometry's ({deg:.1} deg, {dist:.2} m)"
        ));
    }
    let inlier_dist = p.inlier_factor * voxel;
    let count = |t: &Transform| inliers_under(t, &pool.0, &pool.1, inlier_dist).len();
    let (nf, ng, n) = (count(&tf), count(&tg), pool.0.len());
    if nf >= ng {
        return stand(format!(
            "the {label} estimate ranked first with at least geometry's inliers ({nf} vs {ng} of {n})"
        ));
    }
    if let Some(v) = c[geo].visibility.filter(|v| v.ratio < p.min_visibility_ratio) {
        return stand(format!(
            "the {label} estimate ranked first; it has fewer inliers than geometry's ({nf} vs {ng} of {n}), \
             but the free-space check rejects the geometry estimate (ratio {:.2} < {:.2}): no fallback",
            v.ratio, p.min_visibility_ratio
        ));
    }
    if !enabled {
        return stand(format!(
            "the {label} estimate ranked first with fewer inliers than geometry's ({nf} vs {ng} of {n}); fallback disabled"
        ));
    }
    Fallback {
        allowed: c.iter().map(|x| x.label == MatchSetLabel::Geometry).collect(),
        applied: true,
        why: format!(
            "fallback: the {label} estimate ranked first but differs from geometry's by {deg:.1} deg, {dist:.2} m \
             with fewer inliers ({nf} vs {ng} of {n} pooled correspondences): geometry kept"
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::register::result::Estimator;
    use crate::register::sets::FusionStrategy;

    const NOISY_AND: MatchSetLabel =
        MatchSetLabel::Fused { strategy: FusionStrategy::NoisyAnd, backend: None };
    const CONCAT: MatchSetLabel = MatchSetLabel::Fused { strategy: FusionStrategy::Concat, backend: None };

    fn candidate(set: MatchSetLabel, shift: f64, score: f64, ratio: f64) -> Contender {
        let mut t = Transform::identity();
        t[(0, 3)] = shift;
        Contender {
            estimator: Estimator::Kcore,
            set: 0,
            label: set,
            pose: Some(t),
            competing: true,
            error: None,
            inliers: 10,
            fitness: 0.3,
            inlier_rmse: 0.01,
            visibility: Some(Visibility { agree: 100, violate: 10, occluded: 0, ratio, score }),
            seconds: 0.0,
            stats: Default::default(),
        }
    }

    /// A pool of 30 correspondences: 20 explained by the identity, 10 by a 1 m shift in x.
    fn pool() -> Positions {
        let src: Vec<[f32; 3]> = (0..30).map(|i| [i as f32 * 0.1, 0.0, 2.0]).collect();
        let tgt =
            src.iter().enumerate().map(|(i, p)| if i < 20 { *p } else { [p[0] + 1.0, p[1], p[2]] }).collect();
        (src, tgt)
    }

    /// Voxel 5 cm: inlier distance 7.5 cm, disagreement beyond 10 degrees or 20 cm.
    const VOXEL: f64 = 0.05;

    fn rule(c: &[Contender], enabled: bool) -> (Vec<bool>, bool, String) {
        let f = fallback(c, &pool(), [0.0; 3], VOXEL, &RegistrationParams::default(), enabled);
        (f.allowed, f.applied, f.why)
    }

    #[test]
    fn a_fused_estimate_with_fewer_inliers_that_disagrees_falls_back_to_geometry() {
        let c = [candidate(MatchSetLabel::Geometry, 0.0, 50.0, 0.9), candidate(NOISY_AND, 1.0, 80.0, 0.9)];
        let (allowed, applied, why) = rule(&c, true);
        assert_eq!(allowed, vec![true, false]);
        assert!(applied && why.starts_with("fallback"), "{why}");
        assert!(why.contains("10 vs 20"), "{why}");
        // Disabled: the fused estimate may win, and the report says the rule was off.
        let (allowed, applied, why) = rule(&c, false);
        assert_eq!((allowed, applied), (vec![true, true], false));
        assert!(why.contains("fallback disabled"), "{why}");
    }

    #[test]
    fn agreeing_or_better_supported_fused_estimates_stand() {
        // Agreement: poses 2 cm apart.
        let c = [candidate(MatchSetLabel::Geometry, 0.0, 50.0, 0.9), candidate(CONCAT, 0.02, 80.0, 0.9)];
        let (allowed, applied, why) = rule(&c, true);
        assert_eq!((allowed, applied), (vec![true, true], false));
        assert!(why.contains("agrees"), "{why}");
        // More inliers: the fused pose explains the 20.
        let c = [candidate(MatchSetLabel::Geometry, 1.0, 50.0, 0.9), candidate(CONCAT, 0.0, 80.0, 0.9)];
        let (_, applied, why) = rule(&c, true);
        assert!(!applied && why.contains("20 vs 10"), "{why}");
        // Geometry first: nothing to decide.
        let c = [candidate(MatchSetLabel::Geometry, 0.0, 90.0, 0.9), candidate(CONCAT, 1.0, 80.0, 0.9)];
        assert!(rule(&c, true).2.contains("geometry-only estimate ranked first"));
    }

    #[test]
    fn a_geometry_estimate_the_free_space_check_rejects_is_no_fallback() {
        let c = [candidate(MatchSetLabel::Geometry, 0.0, -50.0, 0.5), candidate(NOISY_AND, 1.0, 80.0, 0.9)];
        let (allowed, applied, why) = rule(&c, true);
        assert_eq!((allowed, applied), (vec![true, true], false));
        assert!(why.contains("free-space check rejects"), "{why}");
    }

    #[test]
    fn candidates_under_the_verdicts_inlier_floor_rank_after_those_that_reach_it() {
        let p = RegistrationParams::default();
        let geo = MatchSetLabel::Geometry;
        // 10 matches: under the floor of 12 unless free space agrees strongly (ratio 0.85: 6).
        let slide = candidate(geo, 1.0, 1240.0, 0.80);
        let supported = Contender { inliers: 20, ..candidate(geo, 0.0, 165.0, 0.80) };
        assert_eq!(best(&[slide.clone(), supported.clone()], &p, |_| true), Some(1));
        assert!(!reaches_floor(&slide, &p) && reaches_floor(&supported, &p));
        // Strong agreement lowers the floor to 6: the higher score leads again.
        let strong = candidate(geo, 1.0, 1240.0, 0.90);
        assert_eq!(best(&[strong, supported.clone()], &p, |_| true), Some(0));
        // The free-space search's candidate has no estimator support of its own: not held back.
        let searched = Contender { estimator: Estimator::FreeSpace, inliers: 0, ..slide.clone() };
        assert_eq!(best(&[searched, supported.clone()], &p, |_| true), Some(0));
        // Without a free-space check nothing changes: fitness x sqrt(inliers) decides.
        let blind = |c: Contender, fitness: f64| Contender { visibility: None, fitness, ..c };
        let (a, b) = (blind(slide, 0.9), blind(supported, 0.3));
        assert!(reaches_floor(&a, &p));
        assert_eq!(best(&[a, b], &p, |_| true), Some(0));
    }

    #[test]
    fn the_disagreement_thresholds_come_from_the_parameters() {
        let mut t = Transform::identity();
        t[(0, 3)] = 0.15;
        let p = RegistrationParams::default();
        assert!(!disagree(&Transform::identity(), &t, [0.0; 3], VOXEL, &p).0, "15 cm < 4 voxels");
        let tight = RegistrationParams { disagreement_voxels: 2.0, ..p };
        assert!(disagree(&Transform::identity(), &t, [0.0; 3], VOXEL, &tight).0, "15 cm > 2 voxels");
    }
}
