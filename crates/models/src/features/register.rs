//! Registration with image features: prepare the pair once, build the geometry match set and
//! the image-feature sets, let all of them compete in the engine's verdict, and report the choice.
//!
//! The fallback rule (issue 5): when the best fused estimate disagrees with the best
//! geometry-only estimate and has fewer inliers, geometry is kept. Inliers are counted for both
//! poses over one common pool, the correspondences of every set, so that a small set (keypoints)
//! and a large one (FPFH) are compared on the same evidence.

use super::backend::{available, dense_backend, weights_missing};
use super::fuse::{NoisyAndParams, concat, noisy_and_matches};
use super::keypoints::{detect, match_keypoints};
use super::lift::{Lifted, View, lift};
use super::pca::Pca;
use super::{FeatureModels, FusionInputs, FusionOptions, FusionStrategy, ImageBackend, ImageSource};
use crate::cloud::PointCloud;
use crate::error::{Error, ErrorCode, Result};
use crate::register::matching::{Features, Match, nearest_table, select_matches};
use crate::register::params::RegistrationParams;
use crate::register::pipeline::{MatchSet, Observer, PreparedPair, finish_with, geometric_matches, prepare};
use crate::register::quality::{inliers_under, pose_difference, rank_key};
use crate::register::result::{Candidate, FusionChoice, FusionSet, RegistrationResult};
use crate::register::{Transform, pipeline};
use std::sync::Mutex;
use std::time::Instant;

/// The label of the geometry-only set (as `pipeline::geometric_matches` names it).
pub const GEOMETRY: &str = "geometry";

/// Register `source` onto `target` with image features as `o` asks; geometry-only options give
/// exactly the engine's `register` plus a `fusion` report saying so.
pub fn register_fused(
    source: &PointCloud,
    target: &PointCloud,
    inputs: &FusionInputs,
    p: &RegistrationParams,
    o: &FusionOptions,
    obs: &dyn Observer,
) -> Result<RegistrationResult> {
    o.validate()?;
    // Requests that cannot be served fail before any work.
    if o.image_source == ImageSource::Generated && inputs.generated.is_none() {
        return Err(Error::new(
            ErrorCode::InvalidArgument,
            "image source \"generated\": no generated images (the generator is not configured: no Stable \
             Diffusion / ControlNet weights)",
        )
        .with("image_source", "generated"));
    }
    if let Some(b) = o.image_features.iter().find(|b| !available(**b, &inputs.models)) {
        return Err(weights_missing(*b));
    }
    let mut pair = prepare(source, target, p, obs)?;
    let geometry = geometric_matches(&mut pair, p);
    let t0 = Instant::now();
    let mut report = FusionChoice {
        strategy: if o.strategies().is_empty() {
            "none".into()
        } else {
            o.strategies().iter().map(|f| f.as_str()).collect::<Vec<_>>().join(",")
        },
        sets: vec![FusionSet {
            label: GEOMETRY.into(),
            matches: geometry.matches.len(),
            stats: serde_json::Value::Null,
        }],
        ..Default::default()
    };
    let views = resolve_views(source, target, inputs, o, &mut report)?;
    if views.is_none() {
        report.strategy = "none".into();
    }
    let mut sets = vec![geometry];
    if let Some((vs, vt)) = &views {
        for &b in &o.image_features {
            report.backends.push(b.as_str().to_string());
            let made = match b {
                ImageBackend::Keypoints => vec![keypoint_set(&pair, vs, vt, o, p.seed)],
                _ => dense_sets(&pair, vs, vt, b, o, p, &inputs.models)?,
            };
            for (set, stats) in made {
                report.sets.push(FusionSet { label: set.label.into(), matches: set.matches.len(), stats });
                sets.push(set);
            }
        }
    }
    report.seconds = t0.elapsed().as_secs_f64();

    let pool = common_pool(&pair, &sets);
    let inlier_dist = p.inlier_factor * pair.voxel.voxel as f64;
    let voxel = pair.voxel.voxel as f64;
    let decision: Mutex<(bool, String)> = Mutex::new((false, String::new()));
    let rule = |c: &[Candidate]| {
        let rule = FallbackRule {
            inlier_dist,
            voxel,
            min_visibility_ratio: p.min_visibility_ratio,
            enabled: o.fallback,
        };
        let (allowed, applied, why) = rule.apply(c, &pool);
        *decision.lock().unwrap_or_else(|e| e.into_inner()) = (applied, why);
        allowed
    };
    let mut r = if sets.len() == 1 {
        pipeline::finish(source, target, pair, sets, p, obs)?
    } else {
        finish_with(source, target, pair, sets, p, obs, &rule)?
    };
    let (applied, why) = decision.into_inner().unwrap_or_else(|e| e.into_inner());
    report.winner = r.match_set.to_string();
    report.fallback_applied = applied;
    report.why = if why.is_empty() { "geometry only: no image-feature set ran".into() } else { why };
    r.fusion = Some(report);
    Ok(r)
}

/// The views' images per the source choice; `None` (with the reason reported) when there are none.
pub fn resolve_views(
    source: &PointCloud,
    target: &PointCloud,
    inputs: &FusionInputs,
    o: &FusionOptions,
    report: &mut FusionChoice,
) -> Result<Option<(View, View)>> {
    if o.image_source == ImageSource::None || o.image_features.is_empty() {
        report.image_source = "none (asked for no image features)".into();
        return Ok(None);
    }
    let generated = || {
        inputs.generated.as_ref().map(|g| {
            let view = |v: &super::GeneratedView| {
                View::generated(v.image.clone(), v.depth.clone(), v.camera, v.pose)
            };
            (view(&g.source), view(&g.target), g)
        })
    };
    if o.image_source == ImageSource::Generated {
        let (vs, vt, g) = generated().ok_or_else(|| {
            Error::new(ErrorCode::InvalidArgument, "image source \"generated\": no generated images")
        })?;
        report.image_source = "generated".into();
        report.source_view = format!("generated: {}", g.source.camera_description);
        report.target_view = format!("generated: {}", g.target.camera_description);
        return Ok(Some((vs, vt)));
    }
    let (vs, vt) = rayon::join(
        || View::new(source, inputs.source_image.as_ref()),
        || View::new(target, inputs.target_image.as_ref()),
    );
    let describe = |v: &Option<View>, c: &PointCloud| match v {
        Some(v) => {
            serde_json::to_value(v.origin).ok().and_then(|s| s.as_str().map(String::from)).unwrap_or_default()
        }
        None if c.camera.is_none() => "none: the cloud has no camera".into(),
        None => "none: neither a colour image nor per-point colours".into(),
    };
    report.source_view = describe(&vs, source);
    report.target_view = describe(&vt, target);
    match (vs, vt) {
        (Some(vs), Some(vt)) => {
            report.image_source = "color".into();
            Ok(Some((vs, vt)))
        }
        _ if o.image_source == ImageSource::Color => Err(Error::new(
            ErrorCode::InvalidArgument,
            format!(
                "image source \"color\" needs colour and a camera for both clouds: source {}, target {}",
                report.source_view, report.target_view
            ),
        )),
        _ => match generated() {
            // Auto without uploaded colour for both views: the generated pair when there is one.
            Some((vs, vt, g)) => {
                report.image_source = "generated (auto: no colour for both views)".into();
                report.source_view = format!("generated: {}", g.source.camera_description);
                report.target_view = format!("generated: {}", g.target.camera_description);
                Ok(Some((vs, vt)))
            }
            None => {
                report.image_source = "none (auto: no colour for both views, no generated images)".into();
                Ok(None)
            }
        },
    }
}

/// Lifted 2-D keypoint matches, snapped to the descriptor-resolution points.
pub fn keypoint_set(
    pair: &PreparedPair,
    vs: &View,
    vt: &View,
    o: &FusionOptions,
    seed: u64,
) -> (MatchSet, serde_json::Value) {
    let kp = &o.keypoints;
    let (ks, kt) = rayon::join(|| detect(vs, kp, seed), || detect(vt, kp, seed));
    let raw = match_keypoints(&ks, &kt, kp);
    let v = pair.voxel.voxel;
    let mut seen = rustc_hash::FxHashSet::default();
    let mut matches = Vec::new();
    for &(i, j, d) in &raw {
        let (Some(a), Some(b)) =
            (vs.lift_pixel(ks[i].u, ks[i].v, kp.depth_edge), vt.lift_pixel(kt[j].u, kt[j].v, kp.depth_edge))
        else {
            continue;
        };
        let (Some(si), Some(ti)) =
            (pair.source.index.nearest_within(&a, v), pair.target.index.nearest_within(&b, v))
        else {
            continue;
        };
        if seen.insert((si.index, ti.index)) {
            matches.push(Match {
                source: si.index,
                target: ti.index,
                distance: d as f32 / 256.0,
                mutual: true,
            });
        }
    }
    let stats = serde_json::json!({
        "keypoints": [ks.len(), kt.len()],
        "matched": raw.len(),
        "lifted": matches.len(),
    });
    (MatchSet { label: "keypoints", matches }, stats)
}

/// A dense backend's image features on both clouds' descriptor-resolution points, reduced by
/// one PCA fitted on both: (source rows, target rows, source valid, target valid, stats).
pub type LiftedPair = (Features, Features, Vec<bool>, Vec<bool>, serde_json::Value);

pub fn lifted_image_features(
    pair: &PreparedPair,
    vs: &View,
    vt: &View,
    b: ImageBackend,
    o: &FusionOptions,
    models: &FeatureModels,
) -> Result<Option<LiftedPair>> {
    let Some(backend) = dense_backend(b, o, models) else { return Ok(None) };
    let t0 = Instant::now();
    let v = pair.voxel.voxel;
    let (ms, mt) = rayon::join(|| backend.feature_map(vs, v), || backend.feature_map(vt, v));
    let (ms, mt) = (ms?, mt?);
    let tol = v * o.visibility_tolerance_factor;
    let (ls, lt): (Lifted, Lifted) = rayon::join(
        || lift(&pair.source.down.cloud.points, vs, &ms, tol),
        || lift(&pair.target.down.cloud.points, vt, &mt, tol),
    );
    let Some(pca) = Pca::fit(&[(&ls.features, &ls.valid), (&lt.features, &lt.valid)], o.pca_dims) else {
        return Ok(None);
    };
    let stats = serde_json::json!({
        "backend": b.as_str(),
        "valid_points": [ls.valid_count(), lt.valid_count()],
        "points": [ls.valid.len(), lt.valid.len()],
        "pca_dims": pca.dims(),
        "feature_seconds": t0.elapsed().as_secs_f64(),
    });
    let (is, it) = (pca.project(&ls.features, &ls.valid), pca.project(&lt.features, &lt.valid));
    Ok(Some((is, it, ls.valid, lt.valid, stats)))
}

/// The fused match sets of a dense backend, one per strategy `o.fusion` asks for.
pub fn dense_sets(
    pair: &PreparedPair,
    vs: &View,
    vt: &View,
    b: ImageBackend,
    o: &FusionOptions,
    p: &RegistrationParams,
    models: &FeatureModels,
) -> Result<Vec<(MatchSet, serde_json::Value)>> {
    let strategies = o.strategies();
    if strategies.is_empty() {
        return Ok(vec![]);
    }
    let Some((is, it, ls, lt, stats)) = lifted_image_features(pair, vs, vt, b, o, models)? else {
        return Ok(vec![]);
    };
    let (gs, gt) = (&pair.source.features, &pair.target.features);
    let several = o.image_features.iter().filter(|b| **b != ImageBackend::Keypoints).count() > 1;
    let mut out = Vec::new();
    for f in strategies {
        let t0 = Instant::now();
        let set = match f {
            FusionStrategy::Concat => {
                let (cs, ct) = (concat(gs, &is, o.fusion_weight), concat(gt, &it, o.fusion_weight));
                let matches = select_matches(&nearest_table(&cs, &ct), &p.matching);
                MatchSet { label: dense_label(b, FusionStrategy::Concat, several), matches }
            }
            FusionStrategy::NoisyAnd => {
                // FPFH is non-negative: centred on the pair's mean, its cosine similarities
                // spread over [-1, 1] instead of bunching near 1, which the softmax needs.
                let (cs, ct) = centred(gs, gt);
                let np = NoisyAndParams {
                    prior: o.noisy_and_prior.unwrap_or(1.0 / gt.len().max(1) as f64) as f32,
                    temperature_geometry: o.softmax_temperature_geometry,
                    temperature_image: o.softmax_temperature_image,
                };
                let mut mp = p.matching;
                mp.min_correspondences = o.noisy_and_min_correspondences.unwrap_or(mp.min_correspondences);
                MatchSet {
                    label: dense_label(b, FusionStrategy::NoisyAnd, several),
                    matches: noisy_and_matches(&cs, &ct, &is, &it, &ls, &lt, &np, &mp),
                }
            }
            FusionStrategy::None => continue,
        };
        let mut stats = stats.clone();
        stats["match_seconds"] = t0.elapsed().as_secs_f64().into();
        out.push((set, stats));
    }
    Ok(out)
}

/// A dense set's label: the strategy's name, prefixed by the backend when several dense
/// backends run. Labels must be unique within a registration: results name the winning set by
/// its label, and two `noisy_and` sets from two backends would be indistinguishable.
fn dense_label(b: ImageBackend, f: FusionStrategy, several: bool) -> &'static str {
    use {FusionStrategy as F, ImageBackend as B};
    match (several, b, f) {
        (false, _, F::Concat) => "concat",
        (false, _, _) => "noisy_and",
        (true, B::Color, F::Concat) => "color+concat",
        (true, B::Color, _) => "color+noisy_and",
        (true, B::Dinov2, F::Concat) => "dinov2+concat",
        (true, B::Dinov2, _) => "dinov2+noisy_and",
        (true, B::Sd, F::Concat) => "sd+concat",
        (true, B::Sd, _) => "sd+noisy_and",
        // Keypoints are their own set (see `keypoint_set`), never a dense one.
        (true, B::Keypoints, F::Concat) => "keypoints+concat",
        (true, B::Keypoints, _) => "keypoints+noisy_and",
    }
}

pub fn centred(a: &Features, b: &Features) -> (Features, Features) {
    let n = (a.len() + b.len()).max(1) as f32;
    let mut mean = vec![0f32; a.dim];
    for f in [a, b] {
        for i in 0..f.len() {
            mean.iter_mut().zip(f.row(i)).for_each(|(m, x)| *m += x / n);
        }
    }
    let sub = |f: &Features| Features {
        dim: f.dim,
        data: f.data.chunks(f.dim.max(1)).flat_map(|r| r.iter().zip(&mean).map(|(x, m)| x - m)).collect(),
    };
    (sub(a), sub(b))
}

/// Correspondences as positions: source points, target points.
pub type Pool = (Vec<[f32; 3]>, Vec<[f32; 3]>);

/// Every set's correspondences as positions (duplicates across sets kept once).
fn common_pool(pair: &PreparedPair, sets: &[MatchSet]) -> Pool {
    let (s, t) = (&pair.source.down.cloud.points, &pair.target.down.cloud.points);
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

fn as_transform(rows: &[[f64; 4]; 4]) -> Transform {
    Transform::from_fn(|i, j| rows[i][j])
}

/// The best candidate of those `keep` admits, by the verdict's own ranking.
fn best_of(c: &[Candidate], keep: impl Fn(&Candidate) -> bool) -> Option<usize> {
    (0..c.len()).filter(|&i| c[i].ok && keep(&c[i])).max_by(|&a, &b| {
        let (ka, kb) = (rank_key(&c[a]), rank_key(&c[b]));
        ka.0.total_cmp(&kb.0).then(ka.1.total_cmp(&kb.1)).then(ka.2.cmp(&kb.2)).then(b.cmp(&a))
    })
}

/// The fallback rule (issue 5): when the best fused estimate and the best geometry-only
/// estimate disagree (over 10 degrees or 4 voxels apart, the verdict's own disagreement test)
/// and the fused one has fewer inliers (over the common pool), geometry is kept.
///
/// One refinement, measured on the 7-Scenes gap-100 suite: a geometry estimate that the
/// free-space check itself rejects (ratio below the verdict's `min_visibility_ratio`) is no
/// reference to fall back to, since the verdict would refuse it anyway; the fused estimate stands.
pub struct FallbackRule {
    pub inlier_dist: f64,
    pub voxel: f64,
    pub min_visibility_ratio: f64,
    pub enabled: bool,
}

impl FallbackRule {
    /// Which candidates may win, whether the rule overruled a fused estimate, and why.
    pub fn apply(&self, c: &[Candidate], pool: &Pool) -> (Vec<bool>, bool, String) {
        let all = vec![true; c.len()];
        let Some(top) = best_of(c, |_| true) else {
            return (all, false, "no estimator produced a pose".into());
        };
        if c[top].match_set == GEOMETRY {
            return (all, false, "the geometry-only estimate ranked first".into());
        }
        let label = c[top].match_set;
        let Some(geo) = best_of(c, |x| x.match_set == GEOMETRY) else {
            return (all, false, format!("only the {label} set produced a pose"));
        };
        let (tf, tg) = (as_transform(&c[top].transform), as_transform(&c[geo].transform));
        let (deg, dist) = pose_difference(&tf, &tg);
        if deg <= 10.0 && dist <= 4.0 * self.voxel {
            return (
                all,
                false,
                format!(
                    "the {label} estimate ranked first and agrees with geometry's ({deg:.1} deg, {dist:.2} m)"
                ),
            );
        }
        let count = |t: &Transform| inliers_under(t, &pool.0, &pool.1, self.inlier_dist).len();
        let (nf, ng) = (count(&tf), count(&tg));
        let n = pool.0.len();
        if nf >= ng {
            let why = format!(
                "the {label} estimate ranked first with at least geometry's inliers ({nf} vs {ng} of {n})"
            );
            return (all, false, why);
        }
        if let Some(v) = c[geo].visibility.filter(|v| v.ratio < self.min_visibility_ratio) {
            let why = format!(
                "the {label} estimate ranked first; it has fewer inliers than geometry's ({nf} vs {ng} of {n}), \
                 but the free-space check rejects the geometry estimate (ratio {:.2} < {:.2}): no fallback",
                v.ratio, self.min_visibility_ratio
            );
            return (all, false, why);
        }
        if !self.enabled {
            let why = format!(
                "the {label} estimate ranked first with fewer inliers than geometry's ({nf} vs {ng} of {n}); fallback disabled"
            );
            return (all, false, why);
        }
        let allowed = c.iter().map(|x| x.match_set == GEOMETRY).collect();
        let why = format!(
            "fallback: the {label} estimate ranked first but differs from geometry's by {deg:.1} deg, {dist:.2} m \
             with fewer inliers ({nf} vs {ng} of {n} pooled correspondences): geometry kept"
        );
        (allowed, true, why)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::register::result::matrix_rows;
    use crate::register::visibility::Visibility;

    #[test]
    fn dense_set_labels_are_unique_when_several_backends_run() {
        let backends = [ImageBackend::Color, ImageBackend::Dinov2, ImageBackend::Sd, ImageBackend::Keypoints];
        let strategies = [FusionStrategy::Concat, FusionStrategy::NoisyAnd];
        let mut labels: Vec<&str> =
            backends.iter().flat_map(|&b| strategies.iter().map(move |&f| dense_label(b, f, true))).collect();
        labels.push(GEOMETRY);
        labels.push("keypoints");
        let n = labels.len();
        labels.sort();
        labels.dedup();
        assert_eq!(labels.len(), n, "{labels:?}");
        assert_eq!(dense_label(ImageBackend::Dinov2, FusionStrategy::NoisyAnd, false), "noisy_and");
    }

    fn candidate(set: &'static str, shift: f64, score: f64, ratio: f64) -> Candidate {
        let mut t = Transform::identity();
        t[(0, 3)] = shift;
        Candidate {
            estimator: "kcore",
            match_set: set,
            ok: true,
            error: None,
            inliers: 10,
            fitness: 0.3,
            inlier_rmse: 0.01,
            visibility: Some(Visibility { agree: 100, violate: 10, occluded: 0, ratio, score }),
            seconds: 0.0,
            stats: serde_json::Value::Null,
            transform: matrix_rows(&t),
        }
    }

    /// A pool of 30 correspondences: 20 explained by the identity, 10 by a 1 m shift in x.
    fn pool() -> Pool {
        let src: Vec<[f32; 3]> = (0..30).map(|i| [i as f32 * 0.1, 0.0, 2.0]).collect();
        let tgt =
            src.iter().enumerate().map(|(i, p)| if i < 20 { *p } else { [p[0] + 1.0, p[1], p[2]] }).collect();
        (src, tgt)
    }

    const RULE: FallbackRule =
        FallbackRule { inlier_dist: 0.075, voxel: 0.05, min_visibility_ratio: 0.7, enabled: true };

    #[test]
    fn a_fused_estimate_with_fewer_inliers_that_disagrees_falls_back_to_geometry() {
        let c = [candidate(GEOMETRY, 0.0, 50.0, 0.9), candidate("noisy_and", 1.0, 80.0, 0.9)];
        let (allowed, applied, why) = RULE.apply(&c, &pool());
        assert_eq!(allowed, vec![true, false]);
        assert!(applied && why.starts_with("fallback"), "{why}");
        assert!(why.contains("10 vs 20"), "{why}");
        // Disabled: the fused estimate may win, and the report says the rule was off.
        let off = FallbackRule { enabled: false, ..RULE };
        let (allowed, applied, why) = off.apply(&c, &pool());
        assert_eq!((allowed, applied), (vec![true, true], false));
        assert!(why.contains("fallback disabled"), "{why}");
    }

    #[test]
    fn agreeing_or_better_supported_fused_estimates_stand() {
        // Agreement: poses 2 cm apart.
        let c = [candidate(GEOMETRY, 0.0, 50.0, 0.9), candidate("concat", 0.02, 80.0, 0.9)];
        let (allowed, applied, why) = RULE.apply(&c, &pool());
        assert_eq!((allowed, applied), (vec![true, true], false));
        assert!(why.contains("agrees"), "{why}");
        // More inliers: the fused pose explains the 20.
        let c = [candidate(GEOMETRY, 1.0, 50.0, 0.9), candidate("concat", 0.0, 80.0, 0.9)];
        let (_, applied, why) = RULE.apply(&c, &pool());
        assert!(!applied && why.contains("20 vs 10"), "{why}");
        // Geometry first: nothing to decide.
        let c = [candidate(GEOMETRY, 0.0, 90.0, 0.9), candidate("concat", 1.0, 80.0, 0.9)];
        assert!(RULE.apply(&c, &pool()).2.contains("geometry-only estimate ranked first"));
    }

    #[test]
    fn a_geometry_estimate_the_free_space_check_rejects_is_no_fallback() {
        let c = [candidate(GEOMETRY, 0.0, -50.0, 0.5), candidate("noisy_and", 1.0, 80.0, 0.9)];
        let (allowed, applied, why) = RULE.apply(&c, &pool());
        assert_eq!((allowed, applied), (vec![true, true], false));
        assert!(why.contains("free-space check rejects"), "{why}");
    }
}
