//! The geometric registration pipeline: downsample -> normals -> FPFH -> matching ->
//! robust estimation -> refinement -> verdict. Each stage is parallel inside; the two clouds
//! are processed side by side with `rayon::join`.

use super::constraint;
use super::final_polish;
use super::fpfh::compute_fpfh;
use super::freespace::FreeSpaceScene;
use super::hypotheses;
use super::matching::{Features, Match, nearest_table, select_matches};
use super::params::RegistrationParams;
use super::poses::Positions;
use super::quality::{self, Verdict};
use super::refine::{RefineTarget, Residual, plane_covariances};
use super::refine_plan;
use super::result::{
    Candidate, CloudSummary, RegistrationResult, SupportingPair, Timings, from_matrix_rows, matrix_rows,
};
use super::selection::{self, Fallback};
use super::sensing::{self, Sensing};
use super::sets::MatchSetLabel;
use super::slide;
use super::visibility::VisibilityCheck;
use super::{Transform, transform_point};
use crate::cloud::PointCloud;
use crate::cloud::index::SpatialIndex;
use crate::cloud::normals::estimate_normals;
use crate::cloud::voxel::{Downsampled, VoxelChoice, auto_voxel, downsample, downsample_again};
use crate::error::{Error, ErrorCode, Result};
use nalgebra::Matrix3;
use std::time::Instant;

/// Where a registration is, for progress reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    Downsampling,
    Normals,
    Features,
    Matching,
    Estimating,
    Refining,
    /// After the registration: pictures and outputs (reported by callers such as the server).
    Rendering,
}

impl Stage {
    pub const ALL: [Stage; 7] = [
        Stage::Downsampling,
        Stage::Normals,
        Stage::Features,
        Stage::Matching,
        Stage::Estimating,
        Stage::Refining,
        Stage::Rendering,
    ];
}

/// Progress and cancellation, supplied by the caller (CLI progress bar, server job).
pub trait Observer: Sync {
    fn stage(&self, _stage: Stage) {}
    fn canceled(&self) -> bool {
        false
    }
}

/// An observer that ignores everything.
pub struct Quiet;
impl Observer for Quiet {}

/// One cloud at the descriptor resolution.
pub struct Prepared {
    pub down: Downsampled,
    pub normals: Vec<[f32; 3]>,
    pub features: Features,
    pub index: SpatialIndex,
}

/// One cloud at the refinement resolution.
struct Fine {
    points: Vec<[f32; 3]>,
    index: SpatialIndex,
    normals: Option<Vec<[f32; 3]>>,
    covariances: Option<Vec<Matrix3<f64>>>,
}

fn check_canceled(obs: &dyn Observer) -> Result<()> {
    if obs.canceled() { Err(Error::new(ErrorCode::Canceled, "registration canceled")) } else { Ok(()) }
}

fn timed<T>(slot: &mut f64, f: impl FnOnce() -> T) -> T {
    let t0 = Instant::now();
    let out = f();
    *slot += t0.elapsed().as_secs_f64();
    out
}

/// Validate parameters that would make the pipeline meaningless.
pub fn validate(p: &RegistrationParams) -> Result<()> {
    if let Some(v) = p.voxel
        && !(v.is_finite() && v > 0.0)
    {
        return Err(Error::invalid_argument("voxel", v, "must be a positive number"));
    }
    if p.max_descriptor_points == 0 {
        return Err(Error::invalid_argument("max_descriptor_points", 0, "must be at least 1"));
    }
    for (name, n) in [
        ("estimation_rounds", p.estimation_rounds),
        ("seed_clique_hypotheses", p.seed_clique_hypotheses),
        ("seed_clique_max_seeds", p.seed_clique_max_seeds),
    ] {
        if n == 0 {
            return Err(Error::invalid_argument(name, 0, "must be at least 1"));
        }
    }
    let factors = [
        ("normal_radius_factor", p.normal_radius_factor as f64),
        ("fpfh_radius_factor", p.fpfh_radius_factor as f64),
        ("inlier_factor", p.inlier_factor),
        ("refine_voxel_factor", p.refine_voxel_factor as f64),
        ("refine_coarse_distance_factor", p.refine_coarse_distance_factor),
    ];
    for (name, f) in factors {
        if !(f.is_finite() && f > 0.0) {
            return Err(Error::invalid_argument(name, f, "must be a positive number"));
        }
    }
    for (field, factors) in [
        ("refine_distance_factors", &p.refine_distance_factors),
        ("refine_fused_distance_factors", &p.refine_fused_distance_factors),
    ] {
        if factors.is_empty() || factors.iter().any(|f| !(f.is_finite() && *f > 0.0)) {
            return Err(Error::invalid_argument(
                field,
                format!("{factors:?}"),
                "give at least one factor, all positive",
            ));
        }
    }
    if !(0.0..1.0).contains(&p.ransac_confidence) {
        return Err(Error::invalid_argument("ransac_confidence", p.ransac_confidence, "must be in [0, 1)"));
    }
    // A mean of unit n n^T has eigenvalues summing to 1: its smallest is at most 1/3 (0 turns
    // the check off).
    if !(0.0..=1.0 / 3.0).contains(&p.min_translation_constraint) {
        return Err(Error::invalid_argument(
            "min_translation_constraint",
            p.min_translation_constraint,
            "must be in [0, 1/3]",
        ));
    }
    if p.normal_max_nn < 3 || p.fpfh_max_nn < 2 {
        return Err(Error::invalid_argument("normal_max_nn/fpfh_max_nn", p.normal_max_nn, "too small"));
    }
    Ok(())
}

/// The voxel size a registration of these two clouds uses.
pub fn choose_voxel(source: &PointCloud, target: &PointCloud, p: &RegistrationParams) -> VoxelChoice {
    match p.voxel {
        Some(v) => {
            VoxelChoice { voxel: v, source: crate::cloud::voxel::VoxelSource::Given, target_points: 0 }
        }
        None => {
            // The denser cloud decides, so both get at least the target resolution.
            let (a, b) = rayon::join(
                || auto_voxel(source, p.auto_voxel_points),
                || auto_voxel(target, p.auto_voxel_points),
            );
            if a.voxel <= b.voxel { a } else { b }
        }
    }
}

/// Both clouds ready for matching: descriptor-resolution clouds with normals, FPFH and a
/// spatial index, plus the refinement-resolution clouds. Image-feature fusion (`features/`)
/// starts from here, adds its own match sets and calls [`finish`].
pub struct PreparedPair {
    pub voxel: VoxelChoice,
    pub source: Prepared,
    pub target: Prepared,
    fine: (Downsampled, Downsampled),
    /// Where each cloud's sensor stood, decided once ([`sensing`]).
    pub sensing: Sensing,
    pub timings: Timings,
    started: Instant,
}

/// A labelled set of putative correspondences between the descriptor-resolution clouds.
/// Every set gets its own robust estimates; all candidates compete in one verdict, and the
/// result says which set won.
pub struct MatchSet {
    pub label: MatchSetLabel,
    pub matches: Vec<Match>,
}

impl MatchSet {
    fn positions(&self, pair: &PreparedPair) -> Positions {
        let s = &pair.source.down.cloud.points;
        let t = &pair.target.down.cloud.points;
        (
            self.matches.iter().map(|m| s[m.source as usize]).collect(),
            self.matches.iter().map(|m| t[m.target as usize]).collect(),
        )
    }
}

/// Register `source` onto `target`: the transform maps source points into the target frame.
pub fn register(
    source: &PointCloud,
    target: &PointCloud,
    p: &RegistrationParams,
    obs: &dyn Observer,
) -> Result<RegistrationResult> {
    let mut pair = prepare(source, target, p, obs)?;
    let set = geometric_matches(&mut pair, p);
    check_canceled(obs)?;
    Ok(finish(source, target, pair, vec![set], p, obs, true)?.0)
}

/// A voxel that leaves a cloud more descriptor points than `max_descriptor_points` is refused,
/// with the voxel that would fit (a surface's points scale as 1 / voxel^2).
fn too_many_descriptor_points(role: &str, n: usize, voxel: f32, p: &RegistrationParams) -> Result<()> {
    let max = p.max_descriptor_points;
    if n <= max {
        return Ok(());
    }
    let fits = voxel as f64 * (n as f64 / max as f64).sqrt();
    Err(Error::new(
        ErrorCode::ValidationFailed,
        format!(
            "voxel {voxel} keeps {n} {role} points for the descriptors, more than max_descriptor_points = {max}: \
             use a voxel of at least {fits:.3} (or 0, automatic)"
        ),
    )
    .with("field", "voxel")
    .with("value", voxel)
    .with("points", n)
    .with("limit", max)
    .with("suggested_voxel", fits))
}

/// Downsample, estimate normals and compute FPFH for both clouds.
pub fn prepare(
    source: &PointCloud,
    target: &PointCloud,
    p: &RegistrationParams,
    obs: &dyn Observer,
) -> Result<PreparedPair> {
    validate(p)?;
    if source.is_empty() || target.is_empty() {
        return Err(Error::new(ErrorCode::InvalidPointCloud, "both clouds need at least one point"));
    }
    let started = Instant::now();
    let mut tm = Timings::default();
    let voxel = timed(&mut tm.downsample, || choose_voxel(source, target, p));
    let v = voxel.voxel;

    obs.stage(Stage::Downsampling);
    let fine_voxel = refinement_voxel(v, p);
    // The descriptor resolution is derived from the refinement resolution (weighted by counts):
    // one pass over the full clouds instead of two.
    let ((ds, fs), (dt, ft)) = timed(&mut tm.downsample, || {
        let both = |c: &PointCloud| {
            let fine = downsample(c, fine_voxel);
            (downsample_again(&fine, v), fine)
        };
        rayon::join(|| both(source), || both(target))
    });
    check_canceled(obs)?;
    for (role, d) in [("source", &ds), ("target", &dt)] {
        too_many_descriptor_points(role, d.cloud.points.len(), v, p)?;
    }

    obs.stage(Stage::Normals);
    let sensing = timed(&mut tm.normals, || {
        sensing::sense((source, target), (&fs.cloud.points, &ft.cloud.points), fine_voxel as f64, p)
    });
    let (sp, tp) = timed(&mut tm.normals, || {
        let idx = |d: &Downsampled| SpatialIndex::new(&d.cloud.points);
        let (si, ti) = rayon::join(|| idx(&ds), || idx(&dt));
        let r = v * p.normal_radius_factor;
        let (sn, tn) = rayon::join(
            || estimate_normals(&ds.cloud.points, &si, r, p.normal_max_nn, sensing.anchor(0)),
            || estimate_normals(&dt.cloud.points, &ti, r, p.normal_max_nn, sensing.anchor(1)),
        );
        ((si, sn), (ti, tn))
    });
    check_canceled(obs)?;

    obs.stage(Stage::Features);
    let (src, tgt) = timed(&mut tm.features, || {
        let r = v * p.fpfh_radius_factor;
        let feat = |d: Downsampled, (index, normals): (SpatialIndex, Vec<[f32; 3]>)| {
            let f = compute_fpfh(&d.cloud.points, &normals, &index, r, p.fpfh_max_nn);
            Prepared { down: d, normals, features: Features::from_rows(&f), index }
        };
        rayon::join(|| feat(ds, sp), || feat(dt, tp))
    });
    check_canceled(obs)?;
    Ok(PreparedPair { voxel, source: src, target: tgt, fine: (fs, ft), sensing, timings: tm, started })
}

/// FPFH nearest-neighbour matches (mutual, topped up by the ratio test): the "geometry" set.
pub fn geometric_matches(pair: &mut PreparedPair, p: &RegistrationParams) -> MatchSet {
    let (src, tgt) = (&pair.source, &pair.target);
    let matches = timed(&mut pair.timings.matching, || {
        let table = nearest_table(&src.features, &tgt.features);
        select_matches(&table, &p.matching)
    });
    MatchSet { label: MatchSetLabel::Geometry, matches }
}

/// Robust estimation on every match set, selection, refinement, verdict. With several sets,
/// the selection's fallback rule ([`selection::fallback`]; `fallback_to_geometry: false` turns
/// it off) decides which candidates may win, once all of them are polished; its decision comes
/// back with the result.
pub fn finish(
    source: &PointCloud,
    target: &PointCloud,
    mut pair: PreparedPair,
    sets: Vec<MatchSet>,
    p: &RegistrationParams,
    obs: &dyn Observer,
    fallback_to_geometry: bool,
) -> Result<(RegistrationResult, Option<Fallback>)> {
    let v = pair.voxel.voxel as f64;
    let inlier_dist = p.inlier_factor * v;
    let positions: Vec<Positions> = sets.iter().map(|s| s.positions(&pair)).collect();

    obs.stage(Stage::Estimating);
    let proposals = timed(&mut pair.timings.estimation, || {
        let mut all = Vec::new();
        for (k, (sx, tx)) in positions.iter().enumerate() {
            all.extend(hypotheses::propose(sx, tx, v, p).into_iter().map(|prop| (k, prop)));
        }
        all
    });
    check_canceled(obs)?;

    obs.stage(Stage::Refining);
    let (fs, ft) = std::mem::replace(&mut pair.fine, (empty_downsampled(), empty_downsampled()));
    let (src, tgt) = (&pair.source, &pair.target);
    let (candidates, verdict, fine_counts, set_of, fallback, refinement, rounds) =
        timed(&mut pair.timings.refinement, || {
            // Every candidate gets a cheap point-to-plane pass at the descriptor resolution, which
            // is enough to tell a right pose from a wrong one; only the chosen one is polished at the
            // refinement resolution.
            let sensed = pair.sensing.viewers();
            // Pose differences are measured at the source's sensor (or, without one, the place
            // its surfaces are best seen from): a physical point, so the thresholds mean the same
            // in any frame, and for camera frames exactly what they meant at the camera origin.
            let pivot = pair.sensing.anchor(0);
            let plan = refine_plan::plan(p, &pair.sensing);
            let anchor = pair.sensing.anchor(1);
            let (fine_src, fine_tgt) = prepare_fine(fs, ft, v, p, plan.residual, anchor);
            let viewers = sensed.filter(|_| p.visibility);
            let tolerance = (p.visibility_tolerance_factor * v) as f32;
            let visibility = viewers
                .map(|(sv, tv)| VisibilityCheck::new(&fine_src.points, sv, &fine_tgt.points, tv, tolerance));
            let coarse_target = RefineTarget {
                points: &tgt.down.cloud.points,
                normals: Some(&tgt.normals),
                covariances: None,
                index: &tgt.index,
            };
            let scene = viewers.filter(|_| p.free_space_search).map(|(sv, tv)| {
                FreeSpaceScene::new(
                    &fine_src.points,
                    &fine_tgt.points,
                    (sv.origin(), tv.origin()),
                    v,
                    2.0 * v,
                    p.free_space_window_voxels,
                    p.free_space_keep_agreement,
                )
            });
            // Fused clouds have no sensor to vouch for a pose, but their best viewpoints can still
            // contradict one: for the verdict only, nothing ranks or searches by them.
            let best_view_check =
                pair.sensing.best_views().filter(|_| p.visibility).map(|(sv, tv)| {
                    VisibilityCheck::new(&fine_src.points, sv, &fine_tgt.points, tv, tolerance)
                });
            let polish = |t: &Transform| {
                let view = RefineTarget {
                    points: &fine_tgt.points,
                    normals: fine_tgt.normals.as_deref(),
                    covariances: fine_tgt.covariances.as_deref(),
                    index: &fine_tgt.index,
                };
                let source = (fine_src.points.as_slice(), fine_src.covariances.as_deref());
                let mut out = final_polish::polish(source, &view, visibility.as_ref(), t, v, &plan, p);
                // At the descriptor resolution, whatever the refinement's residual: every plan
                // has normals there, and contacts within a voxel sample the overlap evenly.
                out.constraint = constraint::translation_constraint(
                    &src.down.cloud.points,
                    &coarse_target,
                    &out.transform,
                    v,
                );
                out.best_view_visibility = best_view_check.as_ref().map(|c| c.check(&out.transform));
                out
            };
            let mut candidates: Vec<Candidate> = Vec::new();
            let mut finals: Vec<Option<Transform>> = Vec::new();
            let mut set_of: Vec<usize> = Vec::new();
            let mut fallback = None;
            let mut proposals = proposals;
            let mut round = 0;
            let mut again_seconds = 0.0;
            let mut verdict: Option<Verdict> = None;
            loop {
                // One round: polish the new proposals, let the fallback rule and the free-space
                // search act on every candidate so far, and judge them all.
                let (new_sets, props): (Vec<usize>, Vec<_>) = proposals.into_iter().unzip();
                let (mut new, new_finals) = hypotheses::polish(
                    props,
                    &src.down.cloud.points,
                    &coarse_target,
                    visibility.as_ref(),
                    v,
                    p,
                );
                for (c, &k) in new.iter_mut().zip(&new_sets) {
                    c.match_set = sets[k].label;
                }
                candidates.extend(new);
                finals.extend(new_finals);
                set_of.extend(new_sets);
                if sets.len() > 1 {
                    let pool = common_pool(&src.down.cloud.points, &tgt.down.cloud.points, &sets);
                    let f = selection::fallback(&candidates, &pool, pivot, v, p, fallback_to_geometry);
                    for (t, ok) in finals.iter_mut().zip(&f.allowed) {
                        if !ok {
                            *t = None;
                        }
                    }
                    fallback = Some(f);
                }
                // A round whose candidates leave the judged leader first changes nothing: the
                // leader was searched already and the verdict would be the same.
                let lead = selection::best(&candidates, p, |i| finals[i].is_some());
                let judged = verdict.as_ref().and_then(|v: &Verdict| v.candidate);
                if verdict.is_none() || lead != judged {
                    if let Some(scene) = &scene {
                        let ctx = slide::SearchContext {
                            scene,
                            source: &src.down.cloud.points,
                            target: &coarse_target,
                            pivot,
                        };
                        slide::slide_back(
                            &ctx,
                            &mut candidates,
                            &mut finals,
                            &mut set_of,
                            &positions,
                            visibility.as_ref(),
                            v,
                            p,
                        );
                    }
                    let sets_xyz: Vec<&Positions> = set_of.iter().map(|&k| &positions[k]).collect();
                    verdict = Some(quality::judge(
                        &candidates,
                        &finals,
                        polish,
                        &sets_xyz,
                        inlier_dist,
                        pivot,
                        v,
                        p,
                    ));
                }
                round += 1;
                // Later rounds only where free space can back what they find: without two
                // sensors a pose from a lucky draw has only the inlier count that failed already
                // (3DLoMatch: no pair gained, 37 % more time).
                let done = verdict.as_ref().is_some_and(|v| v.success)
                    || round >= p.estimation_rounds
                    || scene.is_none();
                if done {
                    break;
                }
                let t0 = Instant::now();
                let known: Vec<Transform> =
                    candidates.iter().filter(|c| c.ok).map(|c| from_matrix_rows(&c.transform)).collect();
                proposals = positions
                    .iter()
                    .enumerate()
                    .flat_map(|(k, (sx, tx))| {
                        hypotheses::propose_again(sx, tx, v, p, round, &known)
                            .into_iter()
                            .map(move |prop| (k, prop))
                    })
                    .collect();
                again_seconds += t0.elapsed().as_secs_f64();
                if proposals.is_empty() {
                    break;
                }
            }
            let counts = (fine_src.points.len(), fine_tgt.points.len());
            let verdict = verdict.expect("every round judges");
            (candidates, verdict, counts, set_of, fallback, plan, (round, again_seconds))
        });
    let verdict: Verdict = verdict;
    let (rounds, again_seconds) = rounds;
    // The later rounds' RANSAC ran inside the refinement's clock: it is estimation.
    pair.timings.estimation += again_seconds;
    pair.timings.refinement -= again_seconds;
    let mut refinement = refinement;
    refinement.effect = verdict.effect;
    // By index, not label: the correspondences the verdict's inlier indices point into.
    let chosen_set = verdict.candidate.map_or(0, |c| set_of[c]);
    let matches: &[Match] = sets.get(chosen_set).map_or(&[], |s| &s.matches);
    let t = verdict.transform;
    let mut support: Vec<SupportingPair> = verdict
        .inlier_indices
        .iter()
        .map(|&k| {
            let m = matches[k];
            let si = src.down.representative[m.source as usize];
            let ti = tgt.down.representative[m.target as usize];
            let (a, b) = (source.points[si as usize], target.points[ti as usize]);
            let q = transform_point(&t, a);
            let residual = ((q[0] - b[0]).powi(2) + (q[1] - b[1]).powi(2) + (q[2] - b[2]).powi(2)).sqrt();
            SupportingPair { source_index: si, target_index: ti, source: a, target: b, residual }
        })
        .collect();
    support.sort_by(|a, b| a.residual.total_cmp(&b.residual).then(a.source_index.cmp(&b.source_index)));
    support.truncate(p.max_reported_correspondences);
    let (src_fine, tgt_fine) = fine_counts;
    let mut timings = pair.timings.clone();
    timings.total = pair.started.elapsed().as_secs_f64();

    Ok((
        RegistrationResult {
            success: verdict.success,
            reason: verdict.reason,
            transform: matrix_rows(&t),
            estimator: verdict.estimator,
            match_set: sets.get(chosen_set).map_or(MatchSetLabel::Geometry, |s| s.label),
            inliers: verdict.inlier_indices.len(),
            inlier_ratio: if matches.is_empty() {
                0.0
            } else {
                verdict.inlier_indices.len() as f64 / matches.len() as f64
            },
            putative_correspondences: matches.len(),
            fitness: verdict.fitness,
            inlier_rmse: verdict.inlier_rmse,
            visibility: verdict.visibility,
            best_view_visibility: verdict.best_view_visibility,
            correspondences: support,
            candidates,
            voxel: pair.voxel,
            refinement,
            seed: p.seed,
            estimation_rounds: rounds,
            threads: rayon::current_num_threads(),
            source: CloudSummary {
                points: source.len(),
                downsampled: src.down.cloud.len(),
                refine_points: src_fine,
            },
            target: CloudSummary {
                points: target.len(),
                downsampled: tgt.down.cloud.len(),
                refine_points: tgt_fine,
            },
            timings,
            params: p.clone(),
            fusion: None,
        },
        fallback,
    ))
}

/// Every set's correspondences as positions (pairs repeated across sets kept once): the common
/// evidence the fallback rule counts inliers on.
fn common_pool(s: &[[f32; 3]], t: &[[f32; 3]], sets: &[MatchSet]) -> Positions {
    let mut seen = rustc_hash::FxHashSet::default();
    let mut out = (Vec::new(), Vec::new());
    for m in sets.iter().flat_map(|set| &set.matches) {
        if seen.insert((m.source, m.target)) {
            out.0.push(s[m.source as usize]);
            out.1.push(t[m.target as usize]);
        }
    }
    out
}

fn empty_downsampled() -> Downsampled {
    Downsampled { cloud: PointCloud::default(), representative: vec![], counts: vec![] }
}

/// The refinement resolution's voxel for descriptor voxel `v`: never coarser than `v`.
fn refinement_voxel(v: f32, p: &RegistrationParams) -> f32 {
    (v * p.refine_voxel_factor).min(v)
}

/// Refinement-resolution clouds with what the refinement method needs.
fn prepare_fine(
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
