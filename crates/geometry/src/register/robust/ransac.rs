//! RANSAC over correspondences, after Open3D's `registration_ransac_based_on_correspondence`:
//! sample 3, reject by edge-length ratio, fit, reject by distance, score by fitness then RMSE,
//! stop by the confidence rule.
//!
//! Determinism: trials are grouped in blocks of [`BLOCK`]; block b draws from ChaCha8 keyed by
//! the seed on stream b, so its trials do not depend on who runs it. Blocks run in waves of
//! [`WAVE`] blocks; a wave is reduced in block order and the stopping rule is checked between
//! waves. The outcome is therefore the same for any rayon thread count. The price is that up to
//! one wave of trials past Open3D's stopping point still runs.

use super::kabsch::{V3, fit, residual_sq};
use super::{Failure, RansacParams};
use nalgebra::Matrix3;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

pub(crate) const BLOCK: usize = 256;
pub(crate) const WAVE: usize = 8;

/// A scored hypothesis. Ordered by inlier count (fitness), then lower RMSE; earlier trials
/// win exact ties because candidates are compared in trial order with a strict test.
#[derive(Clone)]
pub(crate) struct Hypothesis {
    pub r: Matrix3<f64>,
    pub t: V3,
    pub count: usize,
    pub rmse: f64,
}

impl Hypothesis {
    fn beats(&self, other: &Option<Hypothesis>) -> bool {
        match other {
            None => true,
            Some(o) => self.count > o.count || (self.count == o.count && self.rmse < o.rmse),
        }
    }
}

/// The best few hypotheses that differ in pose, best first. Keeping runners-up matters at low
/// overlap: the pose with the most inlier matches is often a wrong one that a later
/// verification (free-space check, refinement) can tell apart from the right one.
#[derive(Clone, Default)]
pub(crate) struct Top {
    pub list: Vec<Hypothesis>,
    pub capacity: usize,
    /// Poses closer than this (rotation rad, translation m) count as the same hypothesis.
    pub same_rot: f64,
    pub same_trans: f64,
}

impl Top {
    pub fn new(capacity: usize, same_trans: f64) -> Self {
        Top { list: Vec::new(), capacity: capacity.max(1), same_rot: 5f64.to_radians(), same_trans }
    }

    pub fn best(&self) -> Option<&Hypothesis> {
        self.list.first()
    }

    /// The count a new hypothesis must exceed to enter (0 while there is room).
    pub fn bar(&self) -> usize {
        if self.list.len() < self.capacity { 0 } else { self.list.last().map_or(0, |h| h.count) }
    }

    fn same_pose(&self, a: &Hypothesis, b: &Hypothesis) -> bool {
        let d = a.r.transpose() * b.r;
        let angle = ((d.trace() - 1.0) / 2.0).clamp(-1.0, 1.0).acos();
        angle < self.same_rot && (a.t - b.t).norm() < self.same_trans
    }

    pub fn offer(&mut self, h: Hypothesis) {
        if let Some(k) = self.list.iter().position(|o| self.same_pose(o, &h)) {
            if !h.beats(&Some(self.list[k].clone())) {
                return;
            }
            self.list.remove(k);
        } else if self.list.len() >= self.capacity && !h.beats(&self.list.last().cloned()) {
            return;
        }
        let at = self.list.iter().position(|o| h.beats(&Some(o.clone()))).unwrap_or(self.list.len());
        self.list.insert(at, h);
        self.list.truncate(self.capacity);
    }
}

#[derive(Default)]
pub(crate) struct Counters {
    /// Samples passing the edge-length check.
    pub edge_ok: usize,
    /// Of those, samples whose three points were collinear (no unique fit).
    pub degenerate: usize,
    /// Samples passing the distance check and scored on all correspondences.
    pub scored: usize,
}

pub(crate) struct Outcome {
    pub top: Top,
    pub trials: usize,
    pub waves: usize,
    pub counters: Counters,
}

/// Open3D's CorrespondenceCheckerBasedOnEdgeLength: the three edges must have similar lengths
/// in both clouds. Rejects most wrong samples before any fitting.
fn edges_similar(s: &[V3; 3], g: &[V3; 3], ratio: f64) -> bool {
    [(0, 1), (0, 2), (1, 2)].iter().all(|&(a, b)| {
        let (ls, lt) = ((s[a] - s[b]).norm(), (g[a] - g[b]).norm());
        ls.min(lt) >= ratio * ls.max(lt)
    })
}

/// Score (R, t) on all correspondences. `bar` is the count that must still be reachable to
/// matter: once even all remaining correspondences could not reach it, give up (None).
pub(crate) fn score(
    r: &Matrix3<f64>,
    t: &V3,
    src: &[V3],
    tgt: &[V3],
    thr2: f64,
    bar: usize,
) -> Option<(usize, f64)> {
    let n = src.len();
    let (mut count, mut sum) = (0usize, 0.0);
    for (i, (s, g)) in src.iter().zip(tgt).enumerate() {
        let d2 = residual_sq(r, t, s, g);
        if d2 <= thr2 {
            count += 1;
            sum += d2;
        }
        // Checked every 64 to keep the loop tight; a hypothesis that cannot reach `bar` can
        // neither beat nor tie the current best.
        if i % 64 == 63 && count + (n - i - 1) < bar {
            return None;
        }
    }
    let rmse = if count > 0 { (sum / count as f64).sqrt() } else { 0.0 };
    Some((count, rmse))
}

/// Run trials [lo, hi) of block `b`. `outer` is the best hypothesis from earlier waves.
fn run_block(
    b: usize,
    lo: usize,
    hi: usize,
    src: &[V3],
    tgt: &[V3],
    p: &RansacParams,
    outer: &Top,
) -> (Top, Counters) {
    let mut rng = ChaCha8Rng::seed_from_u64(p.seed);
    rng.set_stream(b as u64);
    let n = src.len();
    let thr = p.max_correspondence_distance;
    let thr2 = thr * thr;
    let mut best = Top { list: Vec::new(), ..outer.clone() };
    let mut cnt = Counters::default();
    for _ in lo..hi {
        let i0 = rng.random_range(0..n);
        let i1 = loop {
            let k = rng.random_range(0..n);
            if k != i0 {
                break k;
            }
        };
        let i2 = loop {
            let k = rng.random_range(0..n);
            if k != i0 && k != i1 {
                break k;
            }
        };
        let idx = [i0 as u32, i1 as u32, i2 as u32];
        let s = [src[i0], src[i1], src[i2]];
        let g = [tgt[i0], tgt[i1], tgt[i2]];
        if !edges_similar(&s, &g, p.edge_length_ratio) {
            continue;
        }
        cnt.edge_ok += 1;
        let Some((r, t)) = fit(src, tgt, None, Some(&idx)) else {
            cnt.degenerate += 1;
            continue;
        };
        // Open3D's CorrespondenceCheckerBasedOnDistance on the sample itself.
        if !(0..3).all(|k| residual_sq(&r, &t, &s[k], &g[k]) <= thr2) {
            continue;
        }
        cnt.scored += 1;
        // Only the final top list matters: a hypothesis that cannot enter it need not be scored fully.
        let bar = best.bar().max(outer.bar());
        if let Some((count, rmse)) = score(&r, &t, src, tgt, thr2, bar) {
            best.offer(Hypothesis { r, t, count, rmse });
        }
    }
    (best, cnt)
}

/// Trials Open3D needs for `confidence` once the best fitness is `fitness`.
pub(crate) fn trials_needed(confidence: f64, fitness: f64) -> f64 {
    let k = (1.0 - confidence).ln() / (1.0 - fitness.powi(3)).ln();
    if k.is_nan() { f64::INFINITY } else { k }
}

pub(crate) fn search(src: &[V3], tgt: &[V3], p: &RansacParams, keep: usize) -> Outcome {
    let n = src.len();
    let total = p.max_iterations;
    let blocks = total.div_ceil(BLOCK);
    let mut best = Top::new(keep, 3.0 * p.max_correspondence_distance);
    let mut counters = Counters::default();
    let (mut b0, mut waves, mut trials) = (0, 0, 0);
    while b0 < blocks {
        let b1 = (b0 + WAVE).min(blocks);
        let outer = best.clone();
        let results: Vec<(Top, Counters)> = (b0..b1)
            .into_par_iter()
            .map(|b| run_block(b, b * BLOCK, ((b + 1) * BLOCK).min(total), src, tgt, p, &outer))
            .collect();
        for (top, c) in results {
            for h in top.list {
                best.offer(h);
            }
            counters.edge_ok += c.edge_ok;
            counters.degenerate += c.degenerate;
            counters.scored += c.scored;
        }
        waves += 1;
        trials = (b1 * BLOCK).min(total);
        b0 = b1;
        if let Some(h) = best.best()
            && trials as f64 >= trials_needed(p.confidence, h.count as f64 / n as f64)
        {
            break;
        }
    }
    Outcome { top: best, trials, waves, counters }
}

/// Error for a search that produced no usable hypothesis.
pub(crate) fn no_hypothesis(o: &Outcome) -> Failure {
    if o.counters.edge_ok > 0 && o.counters.degenerate == o.counters.edge_ok {
        Failure::Degenerate(format!(
            "all {} sampled triples with consistent edge lengths were collinear; the matched points \
             lie on a line, so the rotation about it cannot be determined",
            o.counters.edge_ok
        ))
    } else {
        Failure::NoConsensus(format!(
            "no sample of 3 correspondences passed the edge-length and distance checks in {} trials \
             ({} passed the edge check)",
            o.trials, o.counters.edge_ok
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::super::synth::{errors, line_scene, scene, with_threads};
    use super::super::{Estimate, EstimateStats, Failure, RansacParams, estimate_ransac};

    fn params(seed: u64) -> RansacParams {
        RansacParams { max_correspondence_distance: 0.05, ..RansacParams::for_voxel(0.05 / 1.5, seed) }
    }

    #[test]
    fn recovers_motion_at_90_and_95_percent_outliers() {
        for (ratio, seed) in [(0.10, 11), (0.05, 12)] {
            let sc = scene(500, ratio, 0.01, 30.0, seed);
            let est = estimate_ransac(&sc.src, &sc.tgt, &params(seed)).unwrap();
            let (dr, dt, recall) = errors(&est, &sc);
            assert!(
                dr < 1.0 && dt < 0.03 && recall > 0.9,
                "ratio {ratio}: {dr} deg, {dt} m, recall {recall}"
            );
            assert!(est.iterations < 100_000, "stopped by the confidence rule");
        }
    }

    #[test]
    fn deterministic_across_thread_counts() {
        let sc = scene(400, 0.1, 0.01, 30.0, 51);
        let p = params(51);
        let a = with_threads(1, || estimate_ransac(&sc.src, &sc.tgt, &p).unwrap());
        let b = with_threads(2, || estimate_ransac(&sc.src, &sc.tgt, &p).unwrap());
        let c = with_threads(2, || estimate_ransac(&sc.src, &sc.tgt, &p).unwrap());
        assert_eq!(a.transform, b.transform);
        assert_eq!(b.transform, c.transform);
        assert_eq!((a.iterations, &a.inliers), (b.iterations, &b.inliers));
        let d = estimate_ransac(&sc.src, &sc.tgt, &params(52)).unwrap();
        // The refit on the same inlier set may coincide; the sampled hypotheses do not.
        let rmse = |e: &Estimate| match &e.stats {
            EstimateStats::Ransac(r) => r.best_trial_rmse,
            other => panic!("RANSAC stats expected, got {other:?}"),
        };
        assert_ne!(rmse(&a), rmse(&d), "another seed, other samples");
    }

    #[test]
    fn failures() {
        let p = params(1);
        let two = [[0.0f32; 3], [1.0, 0.0, 0.0]];
        assert_eq!(
            estimate_ransac(&two, &two, &p).unwrap_err(),
            Failure::TooFewCorrespondences { found: 2, needed: 3 }
        );
        let (ls, lt) = line_scene(100);
        assert!(matches!(estimate_ransac(&ls, &lt, &p), Err(Failure::Degenerate(_))));
        let bad = RansacParams { confidence: 1.5, ..p };
        assert!(matches!(estimate_ransac(&ls, &lt, &bad), Err(Failure::InvalidParameters(_))));
    }

    #[test]
    fn all_outlier_data_yields_few_inliers_or_no_consensus() {
        let sc = scene(500, 0.0, 0.01, 30.0, 61);
        let p = RansacParams { max_iterations: 20_000, ..params(61) };
        match estimate_ransac(&sc.src, &sc.tgt, &p) {
            Ok(e) => assert!(e.inliers.len() < 15, "{} inliers", e.inliers.len()),
            Err(f) => assert!(matches!(f, Failure::NoConsensus(_)), "{f}"),
        }
    }
}
