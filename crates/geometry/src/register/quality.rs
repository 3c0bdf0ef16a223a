//! The verdict: pick the best candidate and decide, with a reason, whether to trust it.
//! A failed registration still returns the best transform found, but never as a success.

use super::params::RegistrationParams;
use super::refine_plan::RefineEffect;
use super::result::{Candidate, Estimator};
use super::selection::{best, disagree, rank_key};
use super::visibility::Visibility;
use super::{Transform, transform_point};
use crate::cloud::normals::covariance;
use nalgebra::{Rotation3, SymmetricEigen};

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
    pub effect: Option<RefineEffect>,
}

/// Rotation angle (degrees) between two transforms and how far apart they put `pivot`, a
/// physical point of the source's scene (where its sensor stood: [`super::sensing::Sensing::anchor`]),
/// not its coordinate origin: the same two poses then differ by the same distance in whatever
/// frame the clouds come (with an origin 5 m away, 1 degree alone would read as 8.7 cm).
pub fn pose_difference(a: &Transform, b: &Transform, pivot: [f32; 3]) -> (f64, f64) {
    let d = a.try_inverse().unwrap_or_else(Transform::identity) * b;
    let r = Rotation3::from_matrix(&d.fixed_view::<3, 3>(0, 0).into_owned());
    let (qa, qb) = (transform_point(a, pivot), transform_point(b, pivot));
    let t = ((qa[0] - qb[0]).powi(2) + (qa[1] - qb[1]).powi(2) + (qa[2] - qb[2]).powi(2)).sqrt();
    (r.angle().to_degrees(), t as f64)
}

pub fn inliers_under(t: &Transform, sx: &[[f32; 3]], tx: &[[f32; 3]], dist: f64) -> Vec<usize> {
    let d2 = (dist * dist) as f32;
    (0..sx.len())
        .filter(|&i| {
            let q = transform_point(t, sx[i]);
            let b = tx[i];
            (q[0] - b[0]).powi(2) + (q[1] - b[1]).powi(2) + (q[2] - b[2]).powi(2) <= d2
        })
        .collect()
}

/// One match set's correspondences as positions: source points, target points.
pub type SetPositions<'a> = (&'a [[f32; 3]], &'a [[f32; 3]]);

/// Choose the best candidate, refine it with `polish`, and decide whether to trust it.
#[allow(clippy::too_many_arguments)]
pub fn judge(
    candidates: &[Candidate],
    finals: &[Option<Transform>],
    polish: impl FnOnce(&Transform) -> Polished,
    positions: &[SetPositions],
    inlier_dist: f64,
    pivot: [f32; 3],
    voxel: f64,
    p: &RegistrationParams,
) -> Verdict {
    let Some(best) = best(candidates, |i| finals[i].is_some()) else {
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
            effect: None,
        };
    };
    let c = &candidates[best];
    let (sx, tx) = positions[best];
    let start = finals[best].expect("filtered above");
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
    };
    let fail = |reason: String| Some(reason);
    // Strong free-space agreement is independent evidence: it lets a pose through with fewer
    // supporting matches (low-overlap pairs rarely keep a dozen correct FPFH matches).
    let vis_strong = fin.visibility.is_some_and(|v| v.ratio >= p.strong_visibility_ratio);
    let needed = if vis_strong { p.min_inliers_with_visibility } else { p.min_inliers };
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
    } else {
        disagreement(candidates, finals, best, pivot, voxel, p)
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
        effect: Some(effect),
    }
}

/// Whether the support fell by more than the noise of re-scoring a pose the refinement only
/// tightened: `refine_support_keep` of the estimate's inliers must remain.
fn support_fell(before: usize, after: usize, p: &RegistrationParams) -> bool {
    (after as f64) < p.refine_support_keep * before as f64
}

/// The chosen candidate after the final refinement.
pub struct Polished {
    pub transform: Transform,
    pub fitness: f64,
    pub inlier_rmse: f64,
    pub visibility: Option<Visibility>,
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
    candidates: &[Candidate],
    finals: &[Option<Transform>],
    best: usize,
    pivot: [f32; 3],
    voxel: f64,
    p: &RegistrationParams,
) -> Option<String> {
    let tb = finals[best]?;
    let kb = rank_key(&candidates[best]).0;
    for (i, f) in finals.iter().enumerate() {
        let Some(ti) = f else { continue };
        if i == best {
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

    fn estimate() -> Candidate {
        Candidate {
            estimator: Estimator::Kcore,
            match_set: MatchSetLabel::Geometry,
            ok: true,
            error: None,
            inliers: 50,
            fitness: 0.5,
            inlier_rmse: 0.02,
            visibility: None,
            seconds: 0.0,
            stats: serde_json::json!({}),
            transform: [
                [1.0, 0.0, 0.0, 0.0],
                [0.0, 1.0, 0.0, 0.0],
                [0.0, 0.0, 1.0, 0.0],
                [0.0, 0.0, 0.0, 1.0],
            ],
        }
    }

    fn verdict_after(shift_x: f64) -> Verdict {
        let (src, tgt) = correspondences();
        let p = RegistrationParams::default();
        let polish = |start: &Transform| {
            let mut t = *start;
            t[(0, 3)] += shift_x;
            Polished { transform: t, fitness: 0.6, inlier_rmse: 0.01, visibility: None }
        };
        let positions: [SetPositions; 1] = [(&src, &tgt)];
        let inlier_dist = p.inlier_factor * VOXEL;
        judge(
            &[estimate()],
            &[Some(Transform::identity())],
            polish,
            &positions,
            inlier_dist,
            [1.0, 1.0, 1.5],
            VOXEL,
            &p,
        )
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
}
