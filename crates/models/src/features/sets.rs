//! The match sets image features add to a registration: lifted 2-D keypoint matches, and
//! dense image features fused with FPFH (one set per strategy). What to run is decided by the
//! caller (the engine's plan); these functions only build sets.

use super::backends::dense_backend;
use super::fuse::{NoisyAndParams, concat, noisy_and_matches};
use super::keypoints::{detect, match_keypoints};
use super::lift::{Lifted, View, lift, visible_pixels};
use super::pca::Pca;
use super::{FeatureModels, FusionOptions, FusionStrategy, ImageBackend};
use crate::error::Result;
use crate::register::matching::{Features, Match, nearest_table, select_matches};
use crate::register::params::RegistrationParams;
use crate::register::pipeline::{MatchSet, PreparedPair};
use crate::register::sets::MatchSetLabel;
use crate::register::stats::{DenseSetStats, KeypointSetStats, SetStats};
use std::time::Instant;

/// Lifted 2-D keypoint matches, snapped to the descriptor-resolution points.
pub fn keypoint_set(
    pair: &PreparedPair,
    vs: &View,
    vt: &View,
    o: &FusionOptions,
    seed: u64,
) -> (MatchSet, SetStats) {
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
    let stats = SetStats::Keypoints(KeypointSetStats {
        keypoints: [ks.len(), kt.len()],
        matched: raw.len(),
        lifted: matches.len(),
    });
    (MatchSet { label: MatchSetLabel::Keypoints, matches }, stats)
}

/// A dense backend's image features on both clouds' descriptor-resolution points, reduced by
/// one PCA fitted on both.
pub struct LiftedPair {
    pub source: Features,
    pub target: Features,
    /// Which points have an image feature (seen by their view, inside its image).
    pub source_valid: Vec<bool>,
    pub target_valid: Vec<bool>,
    /// The set's figures, `match_seconds` still 0.
    pub stats: DenseSetStats,
}

pub fn lifted_image_features(
    pair: &PreparedPair,
    vs: &View,
    vt: &View,
    b: ImageBackend,
    o: &FusionOptions,
    models: &FeatureModels,
) -> Result<Option<LiftedPair>> {
    let Some(backend) = dense_backend(b, o, models)? else { return Ok(None) };
    let t0 = Instant::now();
    let v = pair.voxel.voxel;
    let tol = v * o.visibility_tolerance_factor;
    let (ps, pt) = rayon::join(
        || visible_pixels(&pair.source.down.cloud.points, vs, tol),
        || visible_pixels(&pair.target.down.cloud.points, vt, tol),
    );
    let seen = |px: &[Option<(f64, f64)>]| px.iter().flatten().copied().collect::<Vec<_>>();
    let (ms, mt) =
        rayon::join(|| backend.feature_map(vs, v, &seen(&ps)), || backend.feature_map(vt, v, &seen(&pt)));
    let (ms, mt) = (ms?, mt?);
    let (ls, lt): (Lifted, Lifted) = rayon::join(|| lift(&ps, &ms), || lift(&pt, &mt));
    let Some(pca) = Pca::fit(&[(&ls.features, &ls.valid), (&lt.features, &lt.valid)], o.pca_dims) else {
        return Ok(None);
    };
    let stats = DenseSetStats {
        backend: b,
        valid_points: [ls.valid_count(), lt.valid_count()],
        points: [ls.valid.len(), lt.valid.len()],
        pca_dims: pca.dims(),
        feature_seconds: t0.elapsed().as_secs_f64(),
        match_seconds: 0.0,
    };
    let (source, target) = (pca.project(&ls.features, &ls.valid), pca.project(&lt.features, &lt.valid));
    Ok(Some(LiftedPair { source, target, source_valid: ls.valid, target_valid: lt.valid, stats }))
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
) -> Result<Vec<(MatchSet, SetStats)>> {
    let strategies = o.strategies();
    if strategies.is_empty() {
        return Ok(vec![]);
    }
    let Some(lifted) = lifted_image_features(pair, vs, vt, b, o, models)? else {
        return Ok(vec![]);
    };
    let LiftedPair { source: is, target: it, source_valid: ls, target_valid: lt, stats } = lifted;
    let (gs, gt) = (&pair.source.features, &pair.target.features);
    let several = o.image_features.iter().filter(|b| **b != ImageBackend::Keypoints).count() > 1;
    let mut out = Vec::new();
    for f in strategies {
        let t0 = Instant::now();
        let set = match f {
            FusionStrategy::Concat => {
                let (cs, ct) = (concat(gs, &is, o.fusion_weight), concat(gt, &it, o.fusion_weight));
                let matches = select_matches(&nearest_table(&cs, &ct), &p.matching);
                MatchSet {
                    label: MatchSetLabel::Fused { strategy: f, backend: several.then_some(b) },
                    matches,
                }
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
                    label: MatchSetLabel::Fused { strategy: f, backend: several.then_some(b) },
                    matches: noisy_and_matches(&cs, &ct, &is, &it, &ls, &lt, &np, &mp),
                }
            }
            FusionStrategy::None => continue,
        };
        let stats = DenseSetStats { match_seconds: t0.elapsed().as_secs_f64(), ..stats };
        out.push((set, SetStats::Dense(stats)));
    }
    Ok(out)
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
