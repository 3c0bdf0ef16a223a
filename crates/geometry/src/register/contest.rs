//! The contest among candidate poses, in rounds. Each round scores the new proposals
//! ([`Arena::score`]), lets the fallback rule withdraw fused estimates ([`Arena::screen`]),
//! undoes slides with the free-space search ([`Arena::slide`]) and judges every contender so far
//! ([`Arena::judge`]); a round that fails the verdict asks RANSAC again with another seed
//! ([`Arena::propose_again`]) while free space can back what it finds.

use super::Transform;
use super::constraint;
use super::contenders::Contender;
use super::final_polish;
use super::fine::Fine;
use super::free_space_check::FreeSpaceCheck;
use super::free_space_search::FreeSpaceScene;
use super::hypotheses::{self, Proposal};
use super::params::RegistrationParams;
use super::poses::Positions;
use super::prepared::{MatchSet, PreparedPair};
use super::quality::{self, Polished, Verdict};
use super::refine::RefineTarget;
use super::refine_plan::RefinePlan;
use super::selection::{self, Fallback};
use super::sets::MatchSetLabel;
use super::slide;
use std::time::Instant;

/// The first round's proposals: every estimator the method asks for, on every match set, each
/// tagged with its set's index.
pub fn propose(sets: &[Positions], v: f64, p: &RegistrationParams) -> Vec<(usize, Proposal)> {
    let mut all = Vec::new();
    for (k, (sx, tx)) in sets.iter().enumerate() {
        all.extend(hypotheses::propose(sx, tx, v, p).into_iter().map(|prop| (k, prop)));
    }
    all
}

/// How the contest ended.
pub struct Outcome {
    /// Every pose that competed, in the order they joined.
    pub contenders: Vec<Contender>,
    pub verdict: Verdict,
    /// The fallback rule's decision (only with several match sets).
    pub fallback: Option<Fallback>,
    pub rounds: usize,
    /// Seconds the later rounds spent estimating (inside the refinement's clock).
    pub again_seconds: f64,
}

/// What every round scores against, built once per registration.
pub struct Arena<'a> {
    p: &'a RegistrationParams,
    v: f64,
    /// Where pose differences are measured: at the source's sensor (or, without one, the place
    /// its surfaces are best seen from), a physical point, so the thresholds mean the same in
    /// any frame, and for camera frames exactly what they meant at the camera origin.
    pivot: [f32; 3],
    plan: &'a RefinePlan,
    source: &'a [[f32; 3]],
    coarse_target: RefineTarget<'a>,
    fine: &'a (Fine, Fine),
    visibility: Option<FreeSpaceCheck>,
    best_view_check: Option<FreeSpaceCheck>,
    scene: Option<FreeSpaceScene>,
    labels: Vec<MatchSetLabel>,
    sets: &'a [Positions],
    /// Every set's correspondences once, for the fallback rule (several sets only).
    pool: Option<Positions>,
    fallback_to_geometry: bool,
}

impl<'a> Arena<'a> {
    /// `sets` and `positions` align: the match sets and their correspondences as positions.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        pair: &'a PreparedPair,
        fine: &'a (Fine, Fine),
        plan: &'a RefinePlan,
        sets: &[MatchSet],
        positions: &'a [Positions],
        p: &'a RegistrationParams,
        fallback_to_geometry: bool,
    ) -> Self {
        let v = pair.voxel.voxel as f64;
        let (fine_src, fine_tgt) = fine;
        let viewers = pair.sensing.viewers().filter(|_| p.visibility);
        let tolerance = (p.visibility_tolerance_factor * v) as f32;
        let visibility = viewers
            .map(|(sv, tv)| FreeSpaceCheck::new(&fine_src.points, sv, &fine_tgt.points, tv, tolerance));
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
        let best_view_check = pair
            .sensing
            .best_views()
            .filter(|_| p.visibility)
            .map(|(sv, tv)| FreeSpaceCheck::new(&fine_src.points, sv, &fine_tgt.points, tv, tolerance));
        let (src, tgt) = (&pair.source, &pair.target);
        let pool =
            (sets.len() > 1).then(|| common_pool(&src.down.cloud.points, &tgt.down.cloud.points, sets));
        Arena {
            p,
            v,
            pivot: pair.sensing.anchor(0),
            plan,
            source: &src.down.cloud.points,
            coarse_target: RefineTarget {
                points: &tgt.down.cloud.points,
                normals: Some(&tgt.normals),
                covariances: None,
                index: &tgt.index,
            },
            fine,
            visibility,
            best_view_check,
            scene,
            labels: sets.iter().map(|s| s.label).collect(),
            sets: positions,
            pool,
            fallback_to_geometry,
        }
    }

    /// Rounds until the verdict passes, the rounds run out, or nothing new is proposed.
    pub fn run(&self, first: Vec<(usize, Proposal)>) -> Outcome {
        let p = self.p;
        let mut contenders = Vec::new();
        let mut fallback = None;
        let mut verdict: Option<Verdict> = None;
        let mut proposals = first;
        let mut rounds = 0;
        let mut again_seconds = 0.0;
        loop {
            contenders.extend(self.score(proposals));
            if let Some(f) = self.screen(&mut contenders) {
                fallback = Some(f);
            }
            // A round whose candidates leave the judged leader first changes nothing: the
            // leader was searched already and the verdict would be the same.
            let lead = selection::best(&contenders, p, |i| contenders[i].admissible().is_some());
            if verdict.as_ref().is_none_or(|judged| judged.candidate != lead) {
                self.slide(&mut contenders);
                verdict = Some(self.judge(&contenders));
            }
            rounds += 1;
            // Later rounds only where free space can back what they find: without two
            // sensors a pose from a lucky draw has only the inlier count that failed already
            // (3DLoMatch: no pair gained, 37 % more time).
            let done = verdict.as_ref().is_some_and(|v| v.success)
                || rounds >= p.estimation_rounds
                || self.scene.is_none();
            if done {
                break;
            }
            let t0 = Instant::now();
            proposals = self.propose_again(&contenders, rounds);
            again_seconds += t0.elapsed().as_secs_f64();
            if proposals.is_empty() {
                break;
            }
        }
        let verdict = verdict.expect("every round judges");
        Outcome { contenders, verdict, fallback, rounds, again_seconds }
    }

    /// Every proposal polished at the descriptor resolution and scored: a cheap point-to-plane
    /// pass is enough to tell a right pose from a wrong one; only the chosen one is polished at
    /// the refinement resolution ([`Arena::polish_chosen`]).
    fn score(&self, proposals: Vec<(usize, Proposal)>) -> Vec<Contender> {
        hypotheses::score_all(
            proposals,
            &self.labels,
            self.source,
            &self.coarse_target,
            self.visibility.as_ref(),
            self.v,
            self.p,
        )
    }

    /// The fallback rule over every contender so far (several match sets only): those it does
    /// not allow stop competing.
    fn screen(&self, contenders: &mut [Contender]) -> Option<Fallback> {
        let pool = self.pool.as_ref()?;
        let f = selection::fallback(contenders, pool, self.pivot, self.v, self.p, self.fallback_to_geometry);
        for (c, &allowed) in contenders.iter_mut().zip(&f.allowed) {
            if !allowed {
                c.competing = false;
            }
        }
        Some(f)
    }

    /// The free-space search on the leaders, where both clouds have a sensor.
    fn slide(&self, contenders: &mut Vec<Contender>) {
        let Some(scene) = &self.scene else { return };
        let ctx = slide::SearchContext {
            scene,
            source: self.source,
            target: &self.coarse_target,
            pivot: self.pivot,
        };
        slide::slide_back(&ctx, contenders, self.sets, self.visibility.as_ref(), self.v, self.p);
    }

    fn judge(&self, contenders: &[Contender]) -> Verdict {
        quality::judge(contenders, |t| self.polish_chosen(t), self.sets, self.pivot, self.v, self.p)
    }

    /// The chosen pose's final refinement at the refinement resolution, with the checks the
    /// verdict reads.
    fn polish_chosen(&self, t: &Transform) -> Polished {
        let (fine_src, fine_tgt) = self.fine;
        let source = (fine_src.points.as_slice(), fine_src.covariances.as_deref());
        let target = fine_tgt.as_target();
        let mut out =
            final_polish::polish(source, &target, self.visibility.as_ref(), t, self.v, self.plan, self.p);
        // At the descriptor resolution, whatever the refinement's residual: every plan has
        // normals there, and contacts within a voxel sample the overlap evenly.
        out.constraint =
            constraint::translation_constraint(self.source, &self.coarse_target, &out.transform, self.v);
        out.best_view_visibility = self.best_view_check.as_ref().map(|c| c.check(&out.transform));
        out
    }

    /// Estimation round `round`'s proposals on every set, without the poses already known.
    fn propose_again(&self, contenders: &[Contender], round: usize) -> Vec<(usize, Proposal)> {
        let known: Vec<Transform> = contenders.iter().filter_map(|c| c.pose).collect();
        self.sets
            .iter()
            .enumerate()
            .flat_map(|(k, (sx, tx))| {
                hypotheses::propose_again(sx, tx, self.v, self.p, round, &known)
                    .into_iter()
                    .map(move |prop| (k, prop))
            })
            .collect()
    }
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
