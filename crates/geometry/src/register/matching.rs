//! Nearest-neighbour matching in descriptor space.
//!
//! Exhaustive search, written as matrix products (|a|^2 + |b|^2 - 2 a.b) over blocks of source
//! rows: a k-d tree is no faster than brute force in 33+ dimensions, and a block GEMM runs at
//! the machine's FLOP rate while staying exact and deterministic.

use nalgebra::DMatrix;
use rayon::prelude::*;
use serde::Serialize;

/// Row-major descriptors, `dim` floats a point.
#[derive(Debug, Clone, Default)]
pub struct Features {
    pub dim: usize,
    pub data: Vec<f32>,
}

impl Features {
    pub fn from_rows<const D: usize>(rows: &[[f32; D]]) -> Self {
        Features { dim: D, data: rows.iter().flat_map(|r| r.iter().copied()).collect() }
    }

    pub fn len(&self) -> usize {
        self.data.len().checked_div(self.dim).unwrap_or(0)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn row(&self, i: usize) -> &[f32] {
        &self.data[i * self.dim..(i + 1) * self.dim]
    }
}

/// For each source descriptor: its nearest and second-nearest target (squared distances),
/// and for each target its nearest source.
#[derive(Debug, Clone)]
pub struct NearestTable {
    pub src_best: Vec<(u32, f32)>,
    pub src_second: Vec<f32>,
    pub tgt_best: Vec<(u32, f32)>,
}

const BLOCK_ROWS: usize = 256;

/// One block of source rows: (best, second-best distance) per row, best source per target column.
type BlockResult = (Vec<(u32, f32)>, Vec<f32>, Vec<(u32, f32)>);

fn as_matrix(f: &Features, lo: usize, hi: usize) -> DMatrix<f32> {
    // DMatrix is column-major: build the (dim x rows) matrix whose columns are descriptors.
    DMatrix::from_column_slice(f.dim, hi - lo, &f.data[lo * f.dim..hi * f.dim])
}

fn sq_norms(f: &Features) -> Vec<f32> {
    (0..f.len()).map(|i| f.row(i).iter().map(|x| x * x).sum()).collect()
}

/// Exhaustive nearest-neighbour table in both directions.
pub fn nearest_table(src: &Features, tgt: &Features) -> NearestTable {
    assert_eq!(src.dim, tgt.dim, "descriptor dimensions differ");
    let (ns, nt) = (src.len(), tgt.len());
    let t_mat = as_matrix(tgt, 0, nt).transpose(); // nt x dim
    let (s_norm, t_norm) = (sq_norms(src), sq_norms(tgt));
    let blocks: Vec<usize> = (0..ns.div_ceil(BLOCK_ROWS)).collect();
    let per_block: Vec<BlockResult> = blocks
        .par_iter()
        .map(|&b| {
            let (lo, hi) = (b * BLOCK_ROWS, ((b + 1) * BLOCK_ROWS).min(ns));
            let dots = &t_mat * as_matrix(src, lo, hi); // nt x rows: column r = dots of source lo+r
            let mut best = Vec::with_capacity(hi - lo);
            let mut second = Vec::with_capacity(hi - lo);
            let mut col_best = vec![(u32::MAX, f32::INFINITY); nt];
            for r in 0..hi - lo {
                let col = dots.column(r);
                let sn = s_norm[lo + r];
                let (mut b1, mut d1, mut d2) = (u32::MAX, f32::INFINITY, f32::INFINITY);
                for (j, &dot) in col.iter().enumerate() {
                    let d = (sn + t_norm[j] - 2.0 * dot).max(0.0);
                    if d < d1 {
                        d2 = d1;
                        d1 = d;
                        b1 = j as u32;
                    } else if d < d2 {
                        d2 = d;
                    }
                    if d < col_best[j].1 {
                        col_best[j] = ((lo + r) as u32, d);
                    }
                }
                best.push((b1, d1));
                second.push(d2);
            }
            (best, second, col_best)
        })
        .collect();
    let mut table = NearestTable {
        src_best: Vec::with_capacity(ns),
        src_second: Vec::with_capacity(ns),
        tgt_best: vec![(u32::MAX, f32::INFINITY); nt],
    };
    // Blocks are merged in order, and ties keep the earlier source: deterministic.
    for (best, second, col_best) in per_block {
        table.src_best.extend(best);
        table.src_second.extend(second);
        for (slot, cand) in table.tgt_best.iter_mut().zip(col_best) {
            if cand.1 < slot.1 {
                *slot = cand;
            }
        }
    }
    table
}

/// How putative correspondences are chosen from the nearest-neighbour table.
#[derive(Debug, Clone, Copy, Serialize, serde::Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
#[serde(default)]
pub struct MatchParams {
    /// Lowe's ratio test on distances (not squared): keep one-way matches with
    /// d1 / d2 below this. Mutual matches are always kept.
    pub ratio: f32,
    /// Add one-way matches that pass the ratio test when fewer than this many mutual matches exist.
    pub min_correspondences: usize,
    /// Upper bound on the number of correspondences handed to the estimators.
    pub max_correspondences: usize,
}

impl Default for MatchParams {
    fn default() -> Self {
        MatchParams { ratio: 0.9, min_correspondences: 200, max_correspondences: 6000 }
    }
}

/// One putative correspondence between downsampled points.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Match {
    pub source: u32,
    pub target: u32,
    /// Descriptor distance.
    pub distance: f32,
    pub mutual: bool,
}

/// Mutual nearest neighbours, topped up with ratio-test one-way matches, best first.
pub fn select_matches(table: &NearestTable, p: &MatchParams) -> Vec<Match> {
    let mut out: Vec<Match> = Vec::new();
    let mut one_way: Vec<(f32, Match)> = Vec::new();
    for (i, &(j, d1)) in table.src_best.iter().enumerate() {
        if j == u32::MAX {
            continue;
        }
        let m = Match { source: i as u32, target: j, distance: d1.sqrt(), mutual: false };
        if table.tgt_best[j as usize].0 == i as u32 {
            out.push(Match { mutual: true, ..m });
        } else {
            let ratio = (d1 / table.src_second[i].max(1e-30)).sqrt();
            if ratio < p.ratio {
                one_way.push((ratio, m));
            }
        }
    }
    if out.len() < p.min_correspondences {
        one_way.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.source.cmp(&b.1.source)));
        let need = p.min_correspondences - out.len();
        out.extend(one_way.into_iter().take(need).map(|(_, m)| m));
    }
    out.sort_by(|a, b| a.distance.total_cmp(&b.distance).then(a.source.cmp(&b.source)));
    out.truncate(p.max_correspondences);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn features(rows: &[[f32; 2]]) -> Features {
        Features::from_rows(rows)
    }

    #[test]
    fn table_matches_brute_force() {
        let s: Vec<[f32; 2]> = (0..600).map(|i| [(i as f32 * 0.37).sin(), (i as f32 * 0.11).cos()]).collect();
        let t: Vec<[f32; 2]> = (0..500).map(|i| [(i as f32 * 0.23).cos(), (i as f32 * 0.71).sin()]).collect();
        let tab = nearest_table(&features(&s), &features(&t));
        for (i, a) in s.iter().enumerate().step_by(37) {
            let d: Vec<f32> = t.iter().map(|b| (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).collect();
            let j = (0..d.len()).min_by(|&x, &y| d[x].total_cmp(&d[y])).unwrap();
            assert_eq!(tab.src_best[i].0 as usize, j);
            assert!((tab.src_best[i].1 - d[j]).abs() < 1e-5);
        }
    }

    #[test]
    fn mutual_matches_found_and_ratio_filters() {
        let s = [[0.0, 0.0], [1.0, 0.0], [5.0, 5.0]];
        let t = [[0.01, 0.0], [1.02, 0.0], [1.03, 0.0]];
        let tab = nearest_table(&features(&s), &features(&t));
        let m = select_matches(
            &tab,
            &MatchParams { ratio: 0.5, min_correspondences: 10, max_correspondences: 10 },
        );
        assert!(m.iter().any(|m| m.source == 0 && m.target == 0 && m.mutual));
        assert!(m.iter().any(|m| m.source == 1 && m.target == 1 && m.mutual));
        // Point 2 is far from everything and ambiguous between targets 1 and 2: rejected.
        assert!(!m.iter().any(|m| m.source == 2));
    }
}
