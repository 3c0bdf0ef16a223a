//! Seed cliques: one pose hypothesis grown from every well-connected correspondence.
//!
//! Why: RANSAC's three-point draws are a lottery on hard pairs (a dozen right matches among
//! ~500 pass its edge check in about 400 of 100 000 trials), so whether the right pose is among
//! its candidates depends on the seed and on the order of the correspondences. Here every
//! correspondence with enough consistent neighbours is tried as a seed, in an order fixed by
//! the data alone, so the hypotheses do not depend on any random choice.
//!
//! The seed's neighbours in the length-consistency graph are ranked by second-order
//! consistency (how many neighbours they share with the seed: SC^2-PCR's measure, which keeps
//! right matches, sharing the other right ones, ahead of chance agreements), and taken greedily
//! while they stay consistent with every member so far: a local clique. Its least-squares pose
//! is scored by inlier count over all correspondences, and the best distinct poses are kept.

use super::clique::{Bits, ones};
use super::kabsch::{V3, fit};
use super::kcore::Graph;
use super::ransac::{Hypothesis, Top, score};
use rayon::prelude::*;

/// Vertices kept for the bitset rows (8 MiB at most); the most connected ones when there are more.
const MAX_VERTICES: usize = 8_192;
/// A local clique stops growing here: more members no longer change its pose by much, and
/// each one costs a row intersection.
const MAX_MEMBERS: usize = 64;

pub(crate) struct Outcome {
    pub top: Top,
    /// Seeds tried, and how many of them grew a clique of at least three.
    pub seeds: usize,
    pub grown: usize,
    /// Cliques of three or more whose points lie on a line (no rotation about it).
    pub collinear: usize,
    /// Vertices of the bitset graph (degree >= 2, capped at [`MAX_VERTICES`]).
    pub vertices: usize,
}

enum Grown {
    Small,
    Collinear,
    Pose(Hypothesis),
}

/// Neighbours shared by local vertices v and u.
fn shared(rows: &Bits, v: usize, u: usize) -> u32 {
    rows.row(v).iter().zip(rows.row(u)).map(|(a, b)| (a & b).count_ones()).sum()
}

/// Hypotheses from at most `max_seeds` seeds (best-connected first), the best `keep` distinct
/// poses (rotation 5 degrees or translation 3 `thr` apart) by inlier count at `thr`.
pub(crate) fn search(
    src: &[V3],
    tgt: &[V3],
    graph: &Graph,
    thr: f64,
    keep: usize,
    max_seeds: usize,
) -> Outcome {
    // Local indices: degree >= 2 (a clique of three needs it), most connected first when capped.
    let mut verts: Vec<u32> = (0..graph.len() as u32).filter(|&v| graph.degree(v as usize) >= 2).collect();
    if verts.len() > MAX_VERTICES {
        verts.sort_by_key(|&v| (std::cmp::Reverse(graph.degree(v as usize)), v));
        verts.truncate(MAX_VERTICES);
        verts.sort_unstable();
    }
    let m = verts.len();
    let rows = Bits::induced(graph, &verts);

    // Each vertex's neighbours with their shared counts, and its total: the seed order.
    let ranked: Vec<(u64, Vec<(u32, u32)>)> = (0..m)
        .into_par_iter()
        .map(|v| {
            let mut nb: Vec<(u32, u32)> =
                ones(rows.row(v)).map(|u| (u as u32, shared(&rows, v, u))).collect();
            let total = nb.iter().map(|&(_, s)| s as u64).sum();
            nb.sort_unstable_by_key(|&(u, s)| (std::cmp::Reverse(s), u));
            (total, nb)
        })
        .collect();
    let mut order: Vec<usize> = (0..m).filter(|&v| ranked[v].0 > 0).collect();
    order.sort_unstable_by_key(|&v| (std::cmp::Reverse(ranked[v].0), v));
    order.truncate(max_seeds);

    let thr2 = thr * thr;
    let grown: Vec<Grown> = order
        .par_iter()
        .map(|&seed| {
            let members = local_clique(&rows, seed, &ranked[seed].1);
            if members.len() < 3 {
                return Grown::Small;
            }
            let idx: Vec<u32> = members.iter().map(|&l| verts[l]).collect();
            let Some((r, t)) = fit(src, tgt, None, Some(&idx)) else {
                return Grown::Collinear;
            };
            // RANSAC's scoring, with no bar to give up at: every seed's pose is counted in full.
            let (count, rmse) = score(&r, &t, src, tgt, thr2, 0).expect("a bar of 0 is always reachable");
            Grown::Pose(Hypothesis { r, t, count, rmse })
        })
        .collect();
    // Offered in seed order, so the list does not depend on the thread count.
    let mut top = Top::new(keep, 3.0 * thr);
    let (mut n_grown, mut collinear) = (0, 0);
    for g in grown {
        match g {
            Grown::Pose(h) => {
                n_grown += 1;
                top.offer(h);
            }
            Grown::Collinear => collinear += 1,
            Grown::Small => {}
        }
    }
    Outcome { top, seeds: order.len(), grown: n_grown, collinear, vertices: m }
}

/// Grow a clique from `seed`: its neighbours in decreasing shared count, each taken while it is
/// consistent with every member so far. Local indices.
fn local_clique(rows: &Bits, seed: usize, ranked: &[(u32, u32)]) -> Vec<usize> {
    let mut members = vec![seed];
    let mut open: Vec<u64> = rows.row(seed).to_vec();
    for &(u, _) in ranked {
        let u = u as usize;
        if open[u / 64] >> (u % 64) & 1 == 0 {
            continue;
        }
        members.push(u);
        if members.len() >= MAX_MEMBERS {
            break;
        }
        for (o, r) in open.iter_mut().zip(rows.row(u)) {
            *o &= r;
        }
        if open.iter().all(|&w| w == 0) {
            break;
        }
    }
    members
}

#[cfg(test)]
mod tests {
    use super::super::synth::{errors, line_scene, scene, with_threads};
    use super::super::{Failure, SeedCliqueParams, estimate_seed_cliques};

    fn params() -> SeedCliqueParams {
        // sigma = 1 cm per axis: |noise| stays below 5 cm with probability ~0.9999.
        SeedCliqueParams { noise_bound: 0.05, max_seeds: 1000 }
    }

    #[test]
    fn recovers_motion_at_90_and_98_percent_outliers() {
        // 98 %: 11 right matches among 550, the hard pairs' proportion.
        for (n, ratio, seed) in [(500, 0.10, 11), (550, 0.02, 12), (550, 0.02, 13)] {
            let sc = scene(n, ratio, 0.01, 30.0, seed);
            let top = estimate_seed_cliques(&sc.src, &sc.tgt, &params(), 6).unwrap();
            let (dr, dt, recall) = errors(&top[0], &sc);
            assert!(
                dr < 1.0 && dt < 0.03 && recall > 0.9,
                "ratio {ratio}: {dr} deg, {dt} m, recall {recall}"
            );
            assert!(top[0].inliers.windows(2).all(|w| w[0] < w[1]));
            assert!(top.len() <= 6);
        }
    }

    #[test]
    fn the_same_poses_for_any_thread_count_and_any_order_of_the_correspondences() {
        let sc = scene(400, 0.05, 0.01, 30.0, 21);
        let a = with_threads(1, || estimate_seed_cliques(&sc.src, &sc.tgt, &params(), 4).unwrap());
        let b = with_threads(2, || estimate_seed_cliques(&sc.src, &sc.tgt, &params(), 4).unwrap());
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(&b) {
            assert_eq!(x.transform, y.transform);
            assert_eq!(x.inliers, y.inliers);
        }
        // Reversed: the winning pose is the same up to rounding, with the same inliers.
        let (rs, rt): (Vec<_>, Vec<_>) =
            sc.src.iter().rev().zip(sc.tgt.iter().rev()).map(|(s, t)| (*s, *t)).unzip();
        let c = estimate_seed_cliques(&rs, &rt, &params(), 4).unwrap();
        let n = sc.src.len() as u32;
        let mut back: Vec<u32> = c[0].inliers.iter().map(|&i| n - 1 - i).collect();
        back.sort_unstable();
        assert_eq!(back, a[0].inliers);
        assert!((c[0].transform - a[0].transform).abs().max() < 1e-9);
    }

    #[test]
    fn failures() {
        let two = [[0.0f32; 3], [1.0, 0.0, 0.0]];
        assert_eq!(
            estimate_seed_cliques(&two, &two, &params(), 1).unwrap_err(),
            Failure::TooFewCorrespondences { found: 2, needed: 3 }
        );
        let (ls, lt) = line_scene(100);
        assert!(matches!(estimate_seed_cliques(&ls, &lt, &params(), 1), Err(Failure::Degenerate(_))));
        let bad = SeedCliqueParams { max_seeds: 0, ..params() };
        assert!(matches!(estimate_seed_cliques(&ls, &lt, &bad, 1), Err(Failure::InvalidParameters(_))));
        // Far apart random data with a tiny bound: not even three consistent matches.
        let sc = scene(50, 0.0, 0.01, 30.0, 42);
        let tight = SeedCliqueParams { noise_bound: 1e-6, ..params() };
        assert!(matches!(estimate_seed_cliques(&sc.src, &sc.tgt, &tight, 1), Err(Failure::NoConsensus(_))));
    }
}
