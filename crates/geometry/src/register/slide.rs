//! Undoing slides: the free-space translation search run on the leading candidates of a
//! registration, and what its offers do to the candidate list.

use super::Transform;
use super::freespace::FreeSpaceScene;
use super::hypotheses;
use super::params::RegistrationParams;
use super::poses::{Positions, inliers_under};
use super::refine::RefineTarget;
use super::result::{Candidate, Estimator};
use super::selection;
use super::visibility::VisibilityCheck;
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
#[allow(clippy::too_many_arguments)]
pub fn slide_back(
    ctx: &SearchContext,
    candidates: &mut Vec<Candidate>,
    finals: &mut Vec<Option<Transform>>,
    set_of: &mut Vec<usize>,
    positions: &[Positions],
    visibility: Option<&VisibilityCheck>,
    v: f64,
    p: &RegistrationParams,
) {
    for _ in 0..SEARCH_ROUNDS {
        let Some(lead) = selection::best(candidates, p, |i| finals[i].is_some()) else { return };
        // A searched candidate carries the search's report (this call's or an earlier
        // estimation round's): it has made its offer already.
        let searched = candidates[lead].stats.get("free_space_search").is_some();
        if searched || candidates[lead].estimator == Estimator::FreeSpace {
            return;
        }
        let t0 = Instant::now();
        let pose = finals[lead].expect("admissible candidates have a pose");
        let Some(out) = ctx.scene.search(&pose) else {
            if let serde_json::Value::Object(m) = &mut candidates[lead].stats {
                m.insert(
                    "free_space_search".into(),
                    "skipped: the scene needs more grid cells than the search allows".into(),
                );
            }
            return;
        };
        let taken = selection::take_offer(&out, v, p);
        let report = serde_json::json!({
            "shift": out.shift,
            "score_here": out.score_here,
            "score_best": out.score_best,
            "agree_here": out.agree_here,
            "agree_best": out.agree_best,
            "cells": out.cells,
            "taken": taken,
        });
        if let serde_json::Value::Object(m) = &mut candidates[lead].stats {
            m.insert("free_space_search".into(), report.clone());
        }
        if !taken {
            return;
        }
        let mut moved = pose;
        for k in 0..3 {
            moved[(k, 3)] = out.best[k];
        }
        let icp = hypotheses::coarse_icp(v, p);
        let (c, t) = hypotheses::polish_pose(&moved, ctx.source, ctx.target, visibility, &icp);
        let (sx, tx) = &positions[set_of[lead]];
        let inliers = inliers_under(&t, sx, tx, p.inlier_factor * v).len();
        let mut stats = report;
        stats["replaces"] = lead.into();
        candidates.push(Candidate {
            estimator: Estimator::FreeSpace,
            match_set: candidates[lead].match_set,
            inliers,
            seconds: t0.elapsed().as_secs_f64(),
            stats,
            ..c
        });
        selection::withdraw_slid(finals, &pose, ctx.pivot, v, p);
        finals.push(Some(t));
        set_of.push(set_of[lead]);
    }
}

/// How many leaders the free-space search examines at most.
const SEARCH_ROUNDS: usize = 2;
