//! Undoing slides: the free-space translation search run on the leading candidates of a
//! registration, and what its offers do to the candidate list.

use super::contenders::Contender;
use super::free_space_check::FreeSpaceCheck;
use super::free_space_search::FreeSpaceScene;
use super::hypotheses;
use super::params::RegistrationParams;
use super::poses::{Positions, inliers_under};
use super::refine::RefineTarget;
use super::result::Estimator;
use super::selection;
use super::stats::{CandidateStats, FreeSpaceOffer, FreeSpaceSearch};
use std::time::Instant;

/// What the free-space search works with.
pub struct SearchContext<'a> {
    pub scene: &'a FreeSpaceScene,
    pub source: &'a [[f32; 3]],
    pub target: &'a RefineTarget<'a>,
    /// Where pose differences are measured ([`super::poses::pose_difference`]).
    pub pivot: [f32; 3],
}

/// The free-space translation search on the leading candidate: when the selection takes its
/// offer, a `free_space` candidate with the leader's rotation and the found translation
/// (polished like the others) joins, and the leader no longer competes, nor does any candidate
/// that agrees with the leader's pose (the same slide, found by another estimator or set). Then
/// the new leader is searched too, up to [`SEARCH_ROUNDS`] leaders. The search's figures go
/// into each searched candidate's `stats.free_space_search`.
pub fn slide_back(
    ctx: &SearchContext,
    contenders: &mut Vec<Contender>,
    sets: &[Positions],
    visibility: Option<&FreeSpaceCheck>,
    v: f64,
    p: &RegistrationParams,
) {
    for _ in 0..SEARCH_ROUNDS {
        let Some(lead) = selection::best(contenders, p, |i| contenders[i].admissible().is_some()) else {
            return;
        };
        let leader = &mut contenders[lead];
        // A searched candidate carries the search's report (this call's or an earlier
        // estimation round's): it has made its offer already.
        if leader.stats.free_space_search.is_some() || leader.estimator == Estimator::FreeSpace {
            return;
        }
        let t0 = Instant::now();
        let pose = *leader.admissible().expect("the leader is admissible");
        let out = match ctx.scene.search(&pose) {
            Ok(out) => out,
            Err(skip) => {
                leader.stats.free_space_search = Some(FreeSpaceSearch::Skipped(skip.to_string()));
                return;
            }
        };
        let taken = selection::take_offer(&out, v, p);
        let offer = FreeSpaceOffer {
            shift: out.shift,
            score_here: out.score_here,
            score_best: out.score_best,
            agree_here: out.agree_here,
            agree_best: out.agree_best,
            cells: out.cells,
            taken,
        };
        leader.stats.free_space_search = Some(FreeSpaceSearch::Searched(offer));
        if !taken {
            return;
        }
        let (set, label) = (leader.set, leader.label);
        let mut moved = pose;
        for k in 0..3 {
            moved[(k, 3)] = out.best[k];
        }
        let icp = hypotheses::coarse_icp(v, p);
        let scored = hypotheses::score_pose(&moved, ctx.source, ctx.target, visibility, &icp);
        let (sx, tx) = &sets[set];
        let inliers = inliers_under(&scored.pose, sx, tx, p.inlier_factor * v).len();
        let stats = CandidateStats {
            estimate: None,
            free_space_search: Some(FreeSpaceSearch::Searched(offer)),
            replaces: Some(lead),
        };
        let found =
            scored.contender(Estimator::FreeSpace, set, label, inliers, t0.elapsed().as_secs_f64(), stats);
        selection::withdraw_slid(contenders, &pose, ctx.pivot, v, p);
        contenders.push(found);
    }
}

/// How many leaders the free-space search examines at most.
const SEARCH_ROUNDS: usize = 2;
