//! The verdict: pick the best candidate and decide, with a reason, whether to trust it.
//! A failed registration still returns the best transform found, but never as a success.

use super::Transform;
use super::constraint::TranslationConstraint;
use super::contenders::Contender;
use super::free_space_check::Visibility;
use super::params::RegistrationParams;
use super::poses::{Positions, inliers_under};
use super::refine_plan::RefineEffect;
use super::result::Estimator;
use super::selection::{agrees_strongly, best, disagree, inlier_floor, rank_key, reaches_floor};
use crate::cloud::normals::covariance;
use nalgebra::SymmetricEigen;

pub struct Verdict {
    /// Index of the chosen candidate (None when no estimator produced one).
    pub candidate: Option<usize>,
    pub success: bool,
    pub reason: Option<String>,
    pub transform: Transform,
    pub estimator: Estimator,
    /// Indices into the putative correspondences that the final transform explains.
    pub inlier_indices: Vec<usize>,
    pub fitness: f64,
    pub inlier_rmse: f64,
    pub visibility: Option<Visibility>,
    pub best_view_visibility: Option<Visibility>,
    pub effect: Option<RefineEffect>,
}

/// Choose the best admissible candidate, refine it with `polish`, and decide whether to trust
/// it. `sets` holds each match set's correspondences (a candidate's inliers are counted on its
/// own set's).
pub fn judge(
    candidates: &[Contender],
    polish: impl FnOnce(&Transform) -> Polished,
    sets: &[Positions],
    pivot: [f32; 3],
    voxel: f64,
    p: &RegistrationParams,
) -> Verdict {
    let inlier_dist = p.inlier_factor * voxel;
    let Some(best) = best(candidates, p, |i| candidates[i].admissible().is_some()) else {
        let why: Vec<String> = candidates
            .iter()
            .map(|c| format!("{}: {}", c.estimator, c.error.as_deref().unwrap_or("failed")))
            .collect();
        return Verdict {
            candidate: None,
            success: false,
            reason: Some(format!("no estimate: {}", why.join("; "))),
            transform: Transform::identity(),
            estimator: Estimator::None,
            inlier_indices: vec![],
            fitness: 0.0,
            inlier_rmse: 0.0,
            visibility: None,
            best_view_visibility: None,
            effect: None,
        };
    };
    let c = &candidates[best];
    let (sx, tx) = (&sets[c.set].0, &sets[c.set].1);
    let start = *c.admissible().expect("filtered above");
    let fin = polish(&start);
    let (moved, moved_deg, moved_dist) = disagree(&start, &fin.transform, pivot, voxel, p);
    let t = fin.transform;
    let inliers = inliers_under(&t, sx, tx, inlier_dist);
    let before = inliers_under(&start, sx, tx, inlier_dist).len();
    let effect = RefineEffect {
        moved_degrees: moved_deg,
        moved_meters: moved_dist,
        support_before: before,
        support_after: inliers.len(),
        translation_constraint: fin.constraint,
    };
    let fail = |reason: String| Some(reason);
    // Strong free-space agreement is independent evidence: it lets a pose through with fewer
    // supporting matches (low-overlap pairs rarely keep a dozen correct FPFH matches).
    let vis_strong = agrees_strongly(fin.visibility.as_ref(), p);
    let needed = inlier_floor(fin.visibility.as_ref(), p);
    let reason = if inliers.len() < needed {
        fail(format!(
            "too few inliers: {} correspondences support the transform, {} needed",
            inliers.len(),
            needed
        ))
    } else if fin.fitness < p.min_fitness {
        fail(format!(
            "too little overlap after refinement: fitness {:.3} < {:.3}",
            fin.fitness, p.min_fitness
        ))
    } else if let Some(why) = degenerate(&inliers, sx, voxel) {
        fail(why)
    } else if let Some(c) = fin.constraint.filter(|c| loose(c, inliers.len(), p)) {
        // The dense surfaces cannot place the pose along this direction, and a few dozen
        // correspondences are too few to: seen as poses 31-52 cm off along a floor-wall line.
        let [x, y, z] = c.direction;
        fail(format!(
            "translation unconstrained: the overlapping surfaces pin the pose along ({x:.2}, {y:.2}, {z:.2}) \
             with {:.3} of their normals' weight (< {:.3}) and only {} correspondences support it ({} would suffice)",
            c.weakest,
            p.min_translation_constraint,
            inliers.len(),
            p.constraint_waiver_inliers
        ))
    } else if moved {
        // A right pose sits in a basin the refinement stays in; one that the last stages carry
        // this far was not converged evidence (seen with slid poses on repetitive structure).
        fail(format!(
            "the final refinement moved the chosen pose by {moved_deg:.1} deg and {moved_dist:.3} m: no stable basin"
        ))
    } else if support_fell(before, inliers.len(), p) && !vis_strong {
        // The refinement pulled the pose off the correspondences that chose it, toward what the
        // dense surfaces prefer: without a free-space check to back the new pose, neither is
        // evidence for it (camera frames refined as fused surfaces slid 30 cm this way).
        fail(format!(
            "the final refinement lost support: {} correspondences backed the estimate, {} back the refined pose",
            before,
            inliers.len()
        ))
    } else if let Some(vis) = fin.visibility.filter(|v| v.ratio < p.min_visibility_ratio) {
        fail(format!(
            "the pose puts {} points in space the other camera saw as empty ({} agree): ratio {:.2} < {:.2}",
            vis.violate, vis.agree, vis.ratio, p.min_visibility_ratio
        ))
    } else if let Some(vis) = fin.visibility.filter(|v| hidden_overlap(v, p)) {
        // Two views of one scene in their true pose see each other's points mostly on the
        // surfaces they saw (7-Scenes right poses: at most 0.45 hidden per agreeing point); a
        // pose that tucks the source behind the target's walls claims an overlap nobody saw,
        // and its few violations say nothing (a 178-degree pose passed with ratio 0.997 so).
        fail(format!(
            "the free-space check sees little of the claimed overlap: {} points lie hidden behind the other \
             camera's surfaces, {} on them ({:.2} hidden per agreeing point > {:.2})",
            vis.occluded,
            vis.agree,
            vis.hidden_per_agreeing(),
            p.max_hidden_per_agreeing
        ))
    } else if let Some(vis) = fin.best_view_visibility.filter(|v| contradicts_best_views(v, p)) {
        // A fragment fused along a short camera path saw the space in front of its surfaces
        // empty about as a camera there would: right poses keep 0.74 and more of their checked
        // points there and hide at most 0.84 per agreeing one; the 90-degree poses that passed
        // 0.45-0.62 and 0.9-1.6.
        fail(format!(
            "seen from the fused clouds' best viewpoints the pose contradicts free space: {} points in space \
             seen empty, {} agree, {} hidden (ratio {:.2}, at least {:.2}; {:.2} hidden per agreeing point, at most {:.2})",
            vis.violate,
            vis.agree,
            vis.occluded,
            vis.ratio,
            p.min_visibility_ratio,
            vis.hidden_per_agreeing(),
            p.max_hidden_per_agreeing
        ))
    } else {
        disagreement(candidates, best, pivot, voxel, p)
    };
    Verdict {
        candidate: Some(best),
        success: reason.is_none(),
        reason,
        transform: t,
        estimator: c.estimator,
        inlier_indices: inliers,
        fitness: fin.fitness,
        inlier_rmse: fin.inlier_rmse,
        visibility: fin.visibility,
        best_view_visibility: fin.best_view_visibility,
        effect: Some(effect),
    }
}

/// Whether the support fell by more than the noise of re-scoring a pose the refinement only
/// tightened: `refine_support_keep` of the estimate's inliers must remain.
fn support_fell(before: usize, after: usize, p: &RegistrationParams) -> bool {
    (after as f64) < p.refine_support_keep * before as f64
}

/// More of the pose's overlap hidden from the other camera than seen by it.
fn hidden_overlap(v: &Visibility, p: &RegistrationParams) -> bool {
    v.occluded as f64 > p.max_hidden_per_agreeing * v.agree as f64
}

/// The bounds of a sensor's check: from best viewpoints right poses still keep 0.74 of their
/// checked points in agreement (3DMatch and 3DLoMatch, every form), the poses turned onto other
/// walls 0.45-0.67.
fn contradicts_best_views(v: &Visibility, p: &RegistrationParams) -> bool {
    v.ratio < p.min_visibility_ratio || hidden_overlap(v, p)
}

/// A translation the overlap leaves loose, with too little correspondence support to pin it.
fn loose(c: &TranslationConstraint, inliers: usize, p: &RegistrationParams) -> bool {
    c.weakest < p.min_translation_constraint && inliers < p.constraint_waiver_inliers
}

/// The chosen candidate after the final refinement.
pub struct Polished {
    pub transform: Transform,
    pub fitness: f64,
    pub inlier_rmse: f64,
    pub visibility: Option<Visibility>,
    /// How firmly the overlap pins the final pose's translation (`None` where not measured).
    pub constraint: Option<TranslationConstraint>,
    /// The free-space check from fused clouds' best viewpoints, where there are no sensors.
    pub best_view_visibility: Option<Visibility>,
}

/// Inliers that all lie near one line leave a rotation about it unconstrained.
fn degenerate(inliers: &[usize], sx: &[[f32; 3]], voxel: f64) -> Option<String> {
    let (cov, n) = covariance(inliers.iter().map(|&i| sx[i]));
    if n < 3 {
        return Some("degenerate geometry: fewer than 3 inliers".into());
    }
    let mut ev: Vec<f64> = SymmetricEigen::new(cov).eigenvalues.iter().copied().collect();
    ev.sort_by(|a, b| b.total_cmp(a));
    let spread = ev[1].max(0.0).sqrt();
    (spread < voxel).then(|| {
        format!("degenerate geometry: the inliers lie along a line (spread {spread:.3} across it, voxel {voxel:.3})")
    })
}

/// When another candidate with a clearly different pose explains the data about as well as the
/// chosen one, nothing says which one is right.
fn disagreement(
    candidates: &[Contender],
    best: usize,
    pivot: [f32; 3],
    voxel: f64,
    p: &RegistrationParams,
) -> Option<String> {
    let tb = *candidates[best].admissible()?;
    let kb = rank_key(&candidates[best]).0;
    let floor_b = reaches_floor(&candidates[best], p);
    for (i, c) in candidates.iter().enumerate() {
        let Some(ti) = c.admissible() else { continue };
        if i == best {
            continue;
        }
        // A rival the floor keeps out of the ranking is no rival here either.
        if floor_b && !reaches_floor(&candidates[i], p) {
            continue;
        }
        let (differ, deg, dist) = disagree(&tb, ti, pivot, voxel, p);
        let ki = rank_key(&candidates[i]).0;
        if differ && kb > 0.0 && ki > 0.9 * kb {
            return Some(format!(
                "candidates disagree: {} and {} differ by {deg:.1} deg and {dist:.3} yet score {kb:.3} and {ki:.3}",
                candidates[best].estimator, candidates[i].estimator
            ));
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::register::sets::MatchSetLabel;

    const VOXEL: f64 = 0.05;

    /// 50 correspondences over a 2 m block: 30 exact, 20 whose targets sit 6 cm short in x.
    fn correspondences() -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
        let src: Vec<[f32; 3]> = (0..50)
            .map(|i| [(i % 5) as f32 * 0.5, ((i / 5) % 5) as f32 * 0.5, (i / 25) as f32 * 1.0 + 1.0])
            .collect();
        let tgt = src
            .iter()
            .enumerate()
            .map(|(i, p)| if i % 5 < 3 { *p } else { [p[0] - 0.06, p[1], p[2]] })
            .collect();
        (src, tgt)
    }

    fn estimate() -> Contender {
        Contender {
            estimator: Estimator::Kcore,
            set: 0,
            label: MatchSetLabel::Geometry,
            pose: Some(Transform::identity()),
            competing: true,
            error: None,
            inliers: 50,
            fitness: 0.5,
            inlier_rmse: 0.02,
            visibility: None,
            seconds: 0.0,
            stats: Default::default(),
        }
    }

    fn verdict_after(shift_x: f64) -> Verdict {
        let (src, tgt) = correspondences();
        judge_seen(&src, &tgt, shift_x, None, None, None)
    }

    fn judge_seen(
        src: &[[f32; 3]],
        tgt: &[[f32; 3]],
        shift_x: f64,
        constraint: Option<TranslationConstraint>,
        visibility: Option<Visibility>,
        best_view_visibility: Option<Visibility>,
    ) -> Verdict {
        let p = RegistrationParams::default();
        let polish = |start: &Transform| {
            let mut t = *start;
            t[(0, 3)] += shift_x;
            Polished {
                transform: t,
                fitness: 0.6,
                inlier_rmse: 0.01,
                visibility,
                constraint,
                best_view_visibility,
            }
        };
        let set: Positions = (src.to_vec(), tgt.to_vec());
        judge(&[estimate()], polish, &[set], [1.0, 1.0, 1.5], VOXEL, &p)
    }

    /// A free-space check's counts, with its ratio and score as the check computes them.
    fn seen(agree: usize, violate: usize, occluded: usize) -> Visibility {
        Visibility {
            agree,
            violate,
            occluded,
            ratio: agree as f64 / (agree + violate) as f64,
            score: agree as f64 - 2.0 * violate as f64,
        }
    }

    #[test]
    fn a_loose_translation_needs_many_correspondences() {
        // The overlap pins y with 1 % of its normals' weight: a floor and a wall along y.
        let loose = TranslationConstraint { weakest: 0.01, direction: [0.0, 1.0, 0.0], contacts: 4000 };
        let (src, tgt) = correspondences();
        // 20 of the matches (all exact or 6 cm short: every one an inlier): too few to pin it.
        let few = judge_seen(&src[..20], &tgt[..20], 0.0, Some(loose), None, None);
        assert!(!few.success, "a pose its overlap cannot place was trusted on 20 matches");
        assert!(
            few.reason.as_deref().is_some_and(|r| r.contains("translation unconstrained")),
            "{:?}",
            few.reason
        );
        assert_eq!(few.effect.and_then(|e| e.translation_constraint), Some(loose));
        // All 50 pin it.
        let many = judge_seen(&src, &tgt, 0.0, Some(loose), None, None);
        assert!(many.success, "{:?}", many.reason);
        // A firm overlap needs no more than the usual floor.
        let firm = TranslationConstraint { weakest: 0.1, ..loose };
        assert!(judge_seen(&src[..20], &tgt[..20], 0.0, Some(firm), None, None).success);
    }

    #[test]
    fn a_refinement_that_drags_the_pose_off_its_support_is_refused() {
        // 3 cm: far under the movement thresholds, but it puts the 20 short matches 9 cm off,
        // beyond the inlier distance (7.5 cm): 30 of the 50 remain, under refine_support_keep.
        let v = verdict_after(0.03);
        assert!(!v.success, "a pose its refinement pulled off its own evidence was trusted");
        assert!(v.reason.as_deref().is_some_and(|r| r.contains("lost support")), "{:?}", v.reason);
        let e = v.effect.expect("a chosen pose reports what its refinement did");
        assert_eq!((e.support_before, e.support_after), (50, 30));
        assert!((e.moved_meters - 0.03).abs() < 1e-6 && e.moved_degrees.abs() < 1e-9, "{e:?}");
        // A refinement that only tightens the pose keeps its support and its trust.
        let kept = verdict_after(0.01);
        assert!(kept.success, "{:?}", kept.reason);
    }

    #[test]
    fn an_overlap_the_other_camera_sees_little_of_is_refused() {
        // 7-Scenes gap-100 pair 017 as every 4th point: a pose 178 degrees off with 3 violations, 1093
        // agreeing points and 3164 hidden ones.
        let (src, tgt) = correspondences();
        let tucked = judge_seen(&src, &tgt, 0.0, None, Some(seen(1093, 3, 3164)), None);
        assert!(!tucked.success, "a pose hiding its overlap from the other camera was trusted");
        assert!(tucked.reason.as_deref().is_some_and(|r| r.contains("sees little")), "{:?}", tucked.reason);
        // Right poses hide up to 0.45 points per agreeing one.
        assert!(judge_seen(&src, &tgt, 0.0, None, Some(seen(1093, 3, 490)), None).success);
    }

    #[test]
    fn a_slide_with_too_few_matches_neither_leads_nor_rivals_a_supported_pose() {
        // 7-Scenes gap-100 pair 030: the right pose (20 matches, free-space ratio 0.81, score
        // 164) and a slide of large planes over each other 1 m away (8 matches, ratio 0.80,
        // score 1240) that the seed cliques proposed.
        let (src, tgt) = correspondences();
        let p = RegistrationParams::default();
        let right = Contender { inliers: 20, visibility: Some(seen(318, 77, 100)), ..estimate() };
        let mut moved = Transform::identity();
        moved[(0, 3)] = 1.0;
        let slide = Contender {
            estimator: Estimator::SeedCliques,
            inliers: 8,
            visibility: Some(seen(2480, 620, 300)),
            pose: Some(moved),
            ..estimate()
        };
        let run = |slide_inliers: usize| {
            let polish = |start: &Transform| Polished {
                transform: *start,
                fitness: 0.6,
                inlier_rmse: 0.01,
                visibility: Some(seen(318, 77, 100)),
                constraint: None,
                best_view_visibility: None,
            };
            let c = [right.clone(), Contender { inliers: slide_inliers, ..slide.clone() }];
            let set: Positions = (src.clone(), tgt.clone());
            judge(&c, polish, &[set], [1.0, 1.0, 1.5], VOXEL, &p)
        };
        let v = run(8);
        assert_eq!(v.candidate, Some(0));
        assert!(v.success, "{:?}", v.reason);
        // With the floor's 12 matches the slide is a real rival: it leads on its score.
        assert_eq!(run(12).candidate, Some(1));
    }

    #[test]
    fn fused_clouds_best_viewpoints_can_refuse_but_not_vouch() {
        let (src, tgt) = correspondences();
        // 3DLoMatch pair 003 at 94 degrees: 1245 points in space seen empty, 1005 agree.
        let turned = judge_seen(&src, &tgt, 0.0, None, None, Some(seen(1005, 1245, 1563)));
        assert!(!turned.success, "a pose the fused clouds' free space contradicts was trusted");
        assert!(
            turned.reason.as_deref().is_some_and(|r| r.contains("best viewpoints")),
            "{:?}",
            turned.reason
        );
        // A right pose there: 0.85 agree, 0.40 hidden per agreeing point.
        assert!(judge_seen(&src, &tgt, 0.0, None, None, Some(seen(1995, 357, 793))).success);
        // Strong agreement from best viewpoints is no evidence: 8 matches stay too few.
        let thin = judge_seen(&src[..8], &tgt[..8], 0.0, None, None, Some(seen(2000, 10, 100)));
        assert!(!thin.success && thin.reason.as_deref().is_some_and(|r| r.contains("too few inliers")));
    }
}
