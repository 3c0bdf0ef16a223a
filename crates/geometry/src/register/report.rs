//! The contest's outcome as the result clients get: the verdict's pose and reason, the
//! supporting correspondences in the clouds as given, every candidate's report, the counts and
//! the clock.

use super::contest::Outcome;
use super::matching::Match;
use super::params::RegistrationParams;
use super::prepared::{MatchSet, PreparedPair};
use super::refine_plan::RefinePlan;
use super::result::{CloudSummary, RegistrationResult, SupportingPair, matrix_rows};
use super::sets::MatchSetLabel;
use super::{Transform, transform_point};
use crate::cloud::PointCloud;

/// What the result says of the registration of `source` onto `target`.
pub struct Report<'a> {
    pub source: &'a PointCloud,
    pub target: &'a PointCloud,
    pub pair: &'a PreparedPair,
    pub sets: &'a [MatchSet],
    /// The refinement as planned; the outcome adds what it did to the chosen pose.
    pub refinement: RefinePlan,
    /// Points of the source and target at the refinement resolution.
    pub refine_points: (usize, usize),
}

impl Report<'_> {
    pub fn result(self, outcome: Outcome, p: &RegistrationParams) -> RegistrationResult {
        let Outcome { contenders, verdict, rounds, .. } = outcome;
        let (src, tgt) = (&self.pair.source, &self.pair.target);
        // By index, not label: the correspondences the verdict's inlier indices point into.
        let chosen = verdict.candidate.map_or(0, |c| contenders[c].set);
        let matches: &[Match] = self.sets.get(chosen).map_or(&[], |s| &s.matches);
        let t = verdict.transform;
        let correspondences = self.support(matches, &verdict.inlier_indices, &t, p);
        let mut refinement = self.refinement;
        refinement.effect = verdict.effect;
        let mut timings = self.pair.timings.clone();
        timings.total = self.pair.started.elapsed().as_secs_f64();
        let inliers = verdict.inlier_indices.len();
        RegistrationResult {
            success: verdict.success,
            reason: verdict.reason,
            transform: matrix_rows(&t),
            estimator: verdict.estimator,
            match_set: self.sets.get(chosen).map_or(MatchSetLabel::Geometry, |s| s.label),
            inliers,
            inlier_ratio: if matches.is_empty() { 0.0 } else { inliers as f64 / matches.len() as f64 },
            putative_correspondences: matches.len(),
            fitness: verdict.fitness,
            inlier_rmse: verdict.inlier_rmse,
            visibility: verdict.visibility,
            best_view_visibility: verdict.best_view_visibility,
            correspondences,
            candidates: contenders.iter().map(|c| c.report()).collect(),
            voxel: self.pair.voxel,
            refinement,
            seed: p.seed,
            estimation_rounds: rounds,
            threads: rayon::current_num_threads(),
            source: CloudSummary {
                points: self.source.len(),
                downsampled: src.down.cloud.len(),
                refine_points: self.refine_points.0,
            },
            target: CloudSummary {
                points: self.target.len(),
                downsampled: tgt.down.cloud.len(),
                refine_points: self.refine_points.1,
            },
            timings,
            params: p.clone(),
            fusion: None,
        }
    }

    /// The inliers as pairs of the clouds' own points (each descriptor point's representative),
    /// closest under `t` first, at most `max_reported_correspondences`.
    fn support(
        &self,
        matches: &[Match],
        inliers: &[usize],
        t: &Transform,
        p: &RegistrationParams,
    ) -> Vec<SupportingPair> {
        let (src, tgt) = (&self.pair.source, &self.pair.target);
        let mut support: Vec<SupportingPair> = inliers
            .iter()
            .map(|&k| {
                let m = matches[k];
                let si = src.down.representative[m.source as usize];
                let ti = tgt.down.representative[m.target as usize];
                let (a, b) = (self.source.points[si as usize], self.target.points[ti as usize]);
                let q = transform_point(t, a);
                let residual = ((q[0] - b[0]).powi(2) + (q[1] - b[1]).powi(2) + (q[2] - b[2]).powi(2)).sqrt();
                SupportingPair { source_index: si, target_index: ti, source: a, target: b, residual }
            })
            .collect();
        support.sort_by(|a, b| a.residual.total_cmp(&b.residual).then(a.source_index.cmp(&b.source_index)));
        support.truncate(p.max_reported_correspondences);
        support
    }
}
