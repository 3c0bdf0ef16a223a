//! Pairwise length-consistency graph and its core decomposition.
//!
//! A rigid motion preserves distances, so two true matches (i, j) satisfy
//! |src_i - src_j| ~ |tgt_i - tgt_j|. Each correspondence is a vertex; an edge joins two
//! correspondences whose lengths agree within the bound. True matches form a clique; random
//! wrong matches form a sparse random graph around it.

use super::kabsch::V3;
use rayon::prelude::*;

/// Undirected graph in compressed-row form; every neighbour list is sorted ascending.
pub(crate) struct Graph {
    offsets: Vec<usize>,
    adj: Vec<u32>,
}

impl Graph {
    /// Edge (i, j) when | |s_i - s_j| - |t_i - t_j| | <= `bound`. Rows run in parallel; each row
    /// only looks at j > i, so the N^2/2 distance pairs are computed once and memory is O(E).
    pub(crate) fn build(src: &[V3], tgt: &[V3], bound: f64) -> Graph {
        let n = src.len();
        let cols = Cols::new(src, tgt);
        // |sqrt(a) - sqrt(b)| <= e  <=>  a + b <= e^2  or  (a - b)^2 + e^4 <= 2 e^2 (a + b):
        // squaring a + b - e^2 <= 2 sqrt(ab) twice, with the difference expanded so nothing
        // cancels. No square roots in the N^2/2 loop, only multiply-adds that vectorise.
        let (e2, e4) = (bound * bound, bound * bound * bound * bound);
        let upper: Vec<Vec<u32>> = (0..n)
            .into_par_iter()
            // Rows shrink with i; small grains let work stealing balance the triangle.
            .with_min_len(16)
            .map_init(
                // Per-thread scratch: flags of one block, and room for a whole row so the hot
                // loop writes through a local slice and each row is allocated once, exactly.
                || (vec![0u8; BLK], vec![0u32; n]),
                |(flags, scratch), i| {
                    let k = upper_row(&cols, i, e2, e4, flags, scratch);
                    scratch[..k].to_vec()
                },
            )
            .collect();

        let mut deg = vec![0usize; n];
        for (i, row) in upper.iter().enumerate() {
            deg[i] += row.len();
            for &j in row {
                deg[j as usize] += 1;
            }
        }
        let mut offsets = Vec::with_capacity(n + 1);
        offsets.push(0);
        for d in &deg {
            offsets.push(offsets.last().unwrap() + d);
        }
        // Filling rows in increasing i keeps every list sorted: vertex v first receives its
        // lower neighbours (rows i < v, in order), then its own upper row.
        let mut fill = offsets[..n].to_vec();
        let mut adj = vec![0u32; offsets[n]];
        for (i, row) in upper.iter().enumerate() {
            for &j in row {
                adj[fill[i]] = j;
                fill[i] += 1;
                adj[fill[j as usize]] = i as u32;
                fill[j as usize] += 1;
            }
        }
        Graph { offsets, adj }
    }

    pub(crate) fn len(&self) -> usize {
        self.offsets.len() - 1
    }

    pub(crate) fn neighbors(&self, v: usize) -> &[u32] {
        &self.adj[self.offsets[v]..self.offsets[v + 1]]
    }

    pub(crate) fn degree(&self, v: usize) -> usize {
        self.offsets[v + 1] - self.offsets[v]
    }

    /// Number of undirected edges.
    pub(crate) fn edges(&self) -> usize {
        self.adj.len() / 2
    }
}

/// Columns per block of the row scan: the flags buffer stays in L1.
const BLK: usize = 256; // a multiple of 8 (the flag scan reads 8 at a time)

/// The two clouds as six coordinate columns, so the row scan streams contiguous arrays.
struct Cols {
    c: [Vec<f64>; 6],
}

impl Cols {
    fn new(src: &[V3], tgt: &[V3]) -> Cols {
        let col = |p: &[V3], k: usize| p.iter().map(|v| v[k]).collect::<Vec<f64>>();
        Cols { c: [col(src, 0), col(src, 1), col(src, 2), col(tgt, 0), col(tgt, 1), col(tgt, 2)] }
    }
}

/// Neighbours j > i of row i, written ascending to the front of `out`; returns their count.
fn upper_row(cols: &Cols, i: usize, e2: f64, e4: f64, flags: &mut [u8], out: &mut [u32]) -> usize {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU supports AVX2, checked just above. The AVX2 build computes exactly
        // the same IEEE operations (Rust never contracts to FMA), so results do not depend on it.
        return unsafe { upper_row_avx2(cols, i, e2, e4, flags, out) };
    }
    upper_row_generic(cols, i, e2, e4, flags, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn upper_row_avx2(cols: &Cols, i: usize, e2: f64, e4: f64, flags: &mut [u8], out: &mut [u32]) -> usize {
    upper_row_generic(cols, i, e2, e4, flags, out)
}

#[inline(always)]
fn upper_row_generic(cols: &Cols, i: usize, e2: f64, e4: f64, flags: &mut [u8], out: &mut [u32]) -> usize {
    let c = &cols.c;
    let n = c[0].len();
    let p: [f64; 6] = std::array::from_fn(|k| c[k][i]);
    let mut j0 = i + 1;
    let mut cnt = 0;
    while j0 < n {
        let j1 = (j0 + BLK).min(n);
        let len = j1 - j0;
        let (sx, sy, sz) = (&c[0][j0..j1], &c[1][j0..j1], &c[2][j0..j1]);
        let (tx, ty, tz) = (&c[3][j0..j1], &c[4][j0..j1], &c[5][j0..j1]);
        let fl = &mut flags[..len];
        // Branch-free flags first so this loop vectorises; indices are collected after.
        for k in 0..len {
            let (a, b, d) = (sx[k] - p[0], sy[k] - p[1], sz[k] - p[2]);
            let (e, f, g) = (tx[k] - p[3], ty[k] - p[4], tz[k] - p[5]);
            let ds2 = a * a + b * b + d * d;
            let dt2 = e * e + f * f + g * g;
            let (sum, diff) = (ds2 + dt2, ds2 - dt2);
            // Positive tests: NaN coordinates never produce an edge.
            fl[k] = (((sum <= e2) | (diff * diff + e4 <= 2.0 * e2 * sum)) as u8).wrapping_neg();
        }
        // Scan eight flags at a time (edges are sparse), zero-padding the last group.
        let padded = len.div_ceil(8) * 8;
        flags[len..padded].fill(0);
        for (w, ch) in flags[..padded].chunks_exact(8).enumerate() {
            let mut word = u64::from_le_bytes(ch.try_into().unwrap());
            while word != 0 {
                let b = word.trailing_zeros() as usize / 8;
                out[cnt] = (j0 + w * 8 + b) as u32;
                cnt += 1;
                word &= !(0xFFu64 << (b * 8));
            }
        }
        j0 = j1;
    }
    cnt
}

/// Core number of every vertex (the largest k such that the vertex belongs to a subgraph in
/// which every vertex has degree >= k), by the Batagelj-Zaversnik bucket algorithm: vertices
/// are peeled in order of current degree, kept in buckets so each step is O(1); O(V + E).
pub(crate) fn core_numbers(g: &Graph) -> Vec<u32> {
    let n = g.len();
    let mut deg: Vec<usize> = (0..n).map(|v| g.degree(v)).collect();
    let md = deg.iter().copied().max().unwrap_or(0);
    // bin[d] = start of the block of vertices with current degree d inside `vert`.
    let mut bin = vec![0usize; md + 2];
    for &d in &deg {
        bin[d] += 1;
    }
    let mut start = 0;
    for b in bin.iter_mut() {
        let c = *b;
        *b = start;
        start += c;
    }
    let mut pos = vec![0usize; n];
    let mut vert = vec![0usize; n];
    for v in 0..n {
        pos[v] = bin[deg[v]];
        vert[pos[v]] = v;
        bin[deg[v]] += 1;
    }
    for d in (1..=md).rev() {
        bin[d] = bin[d - 1];
    }
    bin[0] = 0;
    for i in 0..n {
        let v = vert[i];
        for &u in g.neighbors(v) {
            let u = u as usize;
            if deg[u] > deg[v] {
                // Move u to the front of its bucket, then shrink the bucket by one: u's degree
                // drops by one without touching any other vertex.
                let du = deg[u];
                let pu = pos[u];
                let pw = bin[du];
                let w = vert[pw];
                if u != w {
                    pos[u] = pw;
                    vert[pu] = w;
                    pos[w] = pu;
                    vert[pw] = u;
                }
                bin[du] += 1;
                deg[u] -= 1;
            }
        }
    }
    deg.into_iter().map(|d| d as u32).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn from_edges(n: usize, edges: &[(u32, u32)]) -> Graph {
        let mut rows = vec![Vec::new(); n];
        for &(a, b) in edges {
            rows[a as usize].push(b);
            rows[b as usize].push(a);
        }
        let mut offsets = vec![0];
        let mut adj = Vec::new();
        for r in rows.iter_mut() {
            r.sort();
            adj.extend_from_slice(r);
            offsets.push(adj.len());
        }
        Graph { offsets, adj }
    }

    /// Peeling by definition: repeatedly remove vertices of degree < k.
    fn naive_cores(g: &Graph) -> Vec<u32> {
        let n = g.len();
        let mut core = vec![0u32; n];
        for k in 1..=n {
            let mut alive = vec![true; n];
            loop {
                let mut changed = false;
                for v in 0..n {
                    let d = g.neighbors(v).iter().filter(|&&u| alive[u as usize]).count();
                    if alive[v] && d < k {
                        alive[v] = false;
                        changed = true;
                    }
                }
                if !changed {
                    break;
                }
            }
            for v in 0..n {
                if alive[v] {
                    core[v] = k as u32;
                }
            }
        }
        core
    }

    #[test]
    fn cores_match_naive_peeling() {
        // K4 {0..3}, a path 3-4-5-6 into a triangle 6-7-8, a pendant 10 on 0, isolated 9.
        // The path joins two 2-cores, so it is 2-core too; the pendant is only 1-core.
        let e = [
            (0, 1),
            (0, 2),
            (0, 3),
            (1, 2),
            (1, 3),
            (2, 3),
            (3, 4),
            (4, 5),
            (5, 6),
            (6, 7),
            (7, 8),
            (6, 8),
            (0, 10),
        ];
        let g = from_edges(11, &e);
        assert_eq!(core_numbers(&g), vec![3, 3, 3, 3, 2, 2, 2, 2, 2, 0, 1]);
        // Pseudo-random graphs against the definition.
        let mut x = 12345u64;
        for _ in 0..20 {
            let mut edges = Vec::new();
            for a in 0..30u32 {
                for b in a + 1..30 {
                    x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                    if (x >> 33) % 100 < 20 {
                        edges.push((a, b));
                    }
                }
            }
            let g = from_edges(30, &edges);
            assert_eq!(core_numbers(&g), naive_cores(&g));
        }
    }

    #[test]
    fn graph_build_matches_definition() {
        let pts: Vec<V3> = (0..150)
            .map(|i| V3::new((i % 7) as f64, (i % 11) as f64 * 0.3, (i * i % 13) as f64 * 0.1))
            .collect();
        let tgt: Vec<V3> =
            pts.iter().enumerate().map(|(i, p)| if i % 3 == 0 { p * 1.7 } else { *p }).collect();
        let g = Graph::build(&pts, &tgt, 0.05);
        let mut e = 0;
        for i in 0..pts.len() {
            let want: Vec<u32> = (0..pts.len())
                .filter(|&j| j != i && ((pts[i] - pts[j]).norm() - (tgt[i] - tgt[j]).norm()).abs() <= 0.05)
                .map(|j| j as u32)
                .collect();
            assert_eq!(g.neighbors(i), &want[..]);
            e += want.len();
        }
        assert_eq!(g.edges() * 2, e);
    }
}

#[cfg(test)]
mod estimate_tests {
    use super::super::synth::{errors, line_scene, scene, with_threads};
    use super::super::{EstimateStats, Failure, KcoreParams, estimate_kcore};

    fn params(seed: u64) -> KcoreParams {
        // sigma = 1 cm per axis: |noise| stays below 5 cm with probability ~0.9999.
        KcoreParams { noise_bound: 0.05, ..KcoreParams::for_voxel(0.05 / 1.5, seed) }
    }

    #[test]
    fn recovers_motion_at_90_and_95_percent_outliers() {
        for (ratio, seed) in [(0.10, 11), (0.05, 12), (0.05, 13)] {
            let sc = scene(500, ratio, 0.01, 30.0, seed);
            let est = estimate_kcore(&sc.src, &sc.tgt, &params(seed)).unwrap();
            let (dr, dt, recall) = errors(&est, &sc);
            assert!(
                dr < 1.0 && dt < 0.03 && recall > 0.9,
                "ratio {ratio}: {dr} deg, {dt} m, recall {recall}"
            );
            assert!(est.inliers.windows(2).all(|w| w[0] < w[1]));
            let EstimateStats::Kcore(k) = &est.stats else { panic!("k-core stats expected") };
            assert!(k.clique.expect("max_clique searched").clique_size >= 20);
        }
    }

    #[test]
    fn max_core_alone_works_at_moderate_outlier_ratios() {
        let sc = scene(400, 0.5, 0.01, 30.0, 21);
        let p = KcoreParams { max_clique: false, ..params(21) };
        let est = estimate_kcore(&sc.src, &sc.tgt, &p).unwrap();
        let (dr, dt, recall) = errors(&est, &sc);
        assert!(dr < 1.0 && dt < 0.03 && recall > 0.9, "{dr} deg, {dt} m, recall {recall}");
    }

    #[test]
    fn same_seed_same_bits_for_any_thread_count() {
        // A 90-member clique has 4005 pairs > max_tims, so the seeded TIM draw is exercised.
        let sc = scene(300, 0.3, 0.01, 30.0, 31);
        let p = KcoreParams { max_tims: 1000, ..params(31) };
        let a = with_threads(1, || estimate_kcore(&sc.src, &sc.tgt, &p).unwrap());
        let b = with_threads(2, || estimate_kcore(&sc.src, &sc.tgt, &p).unwrap());
        let c = estimate_kcore(&sc.src, &sc.tgt, &p).unwrap();
        let EstimateStats::Kcore(k) = &a.stats else { panic!("k-core stats expected") };
        assert_eq!(k.tims, 1000);
        assert_eq!(a.transform, b.transform);
        assert_eq!(a.transform, c.transform);
        assert_eq!(a.inliers, b.inliers);
    }

    #[test]
    fn failures() {
        let p = params(1);
        let two = [[0.0f32; 3], [1.0, 0.0, 0.0]];
        assert_eq!(
            estimate_kcore(&two, &two, &p).unwrap_err(),
            Failure::TooFewCorrespondences { found: 2, needed: 3 }
        );
        let (ls, lt) = line_scene(100);
        assert!(matches!(estimate_kcore(&ls, &lt, &p), Err(Failure::Degenerate(_))));
        let bad = KcoreParams { noise_bound: 0.0, ..p.clone() };
        assert!(matches!(estimate_kcore(&ls, &lt, &bad), Err(Failure::InvalidParameters(_))));
    }

    #[test]
    fn all_outlier_data_yields_few_inliers_or_no_consensus() {
        // Documented behaviour: no error is forced; chance agreements give a tiny inlier set.
        let sc = scene(500, 0.0, 0.01, 30.0, 41);
        match estimate_kcore(&sc.src, &sc.tgt, &params(41)) {
            Ok(e) => assert!(e.inliers.len() < 15, "{} inliers", e.inliers.len()),
            Err(f) => assert!(matches!(f, Failure::NoConsensus(_)), "{f}"),
        }
        // Far apart random data with a tiny bound: not even three consistent matches.
        let sc = scene(50, 0.0, 0.01, 30.0, 42);
        let tight = KcoreParams { noise_bound: 1e-6, ..params(42) };
        assert!(matches!(estimate_kcore(&sc.src, &sc.tgt, &tight), Err(Failure::NoConsensus(_))));
    }
}
