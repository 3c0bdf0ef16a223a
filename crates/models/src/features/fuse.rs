//! Fusing a lifted image feature with FPFH.
//!
//! - `concat` (Generative Point Cloud Registration, ICML 2025): one descriptor per point,
//!   [w * FPFH / |FPFH| ; (1 - w) * PCA_k(image) / |PCA_k(image)|], matched like FPFH alone.
//!   Points without an image feature keep a zero image block.
//! - `noisy-and` (C-GenReg): each modality gives match probabilities by a dual softmax over its
//!   cosine similarities; they are combined as independent evidence under a prior pi,
//!   p = p_img p_geo (1 - pi) / (p_img p_geo (1 - pi) + (1 - p_img)(1 - p_geo) pi),
//!   and correspondences are the mutual best (then the most probable) entries of the fused matrix.
//!   An image probability of exactly pi carries no evidence, so points without an image feature
//!   fall back to geometry alone.

use super::softmax::softmax_parts;
use crate::register::matching::{Features, Match, MatchParams};
use rayon::prelude::*;

pub(crate) fn unit(row: &[f32]) -> impl Iterator<Item = f32> + '_ {
    let n = row.iter().map(|x| x * x).sum::<f32>().sqrt();
    let inv = if n > 0.0 { 1.0 / n } else { 0.0 };
    row.iter().map(move |x| x * inv)
}

/// The concatenated descriptor of every point.
pub fn concat(geometry: &Features, image: &Features, w: f32) -> Features {
    assert_eq!(geometry.len(), image.len(), "one image row per point");
    let dim = geometry.dim + image.dim;
    let mut data = Vec::with_capacity(geometry.len() * dim);
    for i in 0..geometry.len() {
        data.extend(unit(geometry.row(i)).map(|x| w * x));
        data.extend(unit(image.row(i)).map(|x| (1.0 - w) * x));
    }
    Features { dim, data }
}

/// Rows of the fused matrix a parallel task scans.
const FUSED_BLOCK_ROWS: usize = 128;

/// Noisy-AND of two probabilities under prior `pi`.
#[inline]
pub fn noisy_and(p_img: f32, p_geo: f32, pi: f32) -> f32 {
    let yes = p_img * p_geo * (1.0 - pi);
    let no = (1.0 - p_img) * (1.0 - p_geo) * pi;
    if yes + no > 0.0 { yes / (yes + no) } else { 0.0 }
}

/// Parameters of the noisy-AND matcher.
pub struct NoisyAndParams {
    pub prior: f32,
    pub temperature_geometry: f32,
    pub temperature_image: f32,
}

/// Correspondences from the fused probability matrix: mutual best entries, topped up with the
/// most probable one-way best entries, like [`crate::register::matching::select_matches`]. The
/// match distance is -ln p, so lower is better as for descriptor matches.
#[allow(clippy::too_many_arguments)]
pub fn noisy_and_matches(
    geo_s: &Features,
    geo_t: &Features,
    img_s: &Features,
    img_t: &Features,
    valid_s: &[bool],
    valid_t: &[bool],
    np: &NoisyAndParams,
    mp: &MatchParams,
) -> Vec<Match> {
    let (ns, nt) = (geo_s.len(), geo_t.len());
    if ns == 0 || nt == 0 {
        return vec![];
    }
    let all_s = vec![true; ns];
    let all_t = vec![true; nt];
    let (g, im) = rayon::join(
        || softmax_parts(geo_s, geo_t, &all_s, &all_t, np.temperature_geometry),
        || softmax_parts(img_s, img_t, valid_s, valid_t, np.temperature_image),
    );
    let pi = np.prior;
    // One pass over the fused matrix: each row's best, and per block of rows each column's best.
    // A row's probabilities go to a buffer first, in a loop without branches that vectorises.
    type Best = (Vec<(usize, f32)>, Vec<f32>, Vec<u32>);
    let per_block: Vec<Best> = (0..ns.div_ceil(FUSED_BLOCK_ROWS))
        .into_par_iter()
        .map(|k| {
            let (lo, hi) = (k * FUSED_BLOCK_ROWS, ((k + 1) * FUSED_BLOCK_ROWS).min(ns));
            let mut rows = Vec::with_capacity(hi - lo);
            let (mut col_p, mut col_i) = (vec![-1f32; nt], vec![u32::MAX; nt]);
            let mut p = vec![0f32; nt];
            for (i, &ok_s) in valid_s.iter().enumerate().take(hi).skip(lo) {
                let (ge, ie) = (&g.e[i * nt..(i + 1) * nt], &im.e[i * nt..(i + 1) * nt]);
                let (gr, ir) = (g.row[i], im.row[i]);
                for j in 0..nt {
                    let p_geo = ge[j] * ge[j] * gr * g.col[j];
                    // No image feature on either side: exactly the prior, i.e. no evidence.
                    let p_img = if ok_s & valid_t[j] { ie[j] * ie[j] * ir * im.col[j] } else { pi };
                    p[j] = noisy_and(p_img, p_geo, pi);
                }
                let mut best = (0usize, -1f32);
                for (j, &x) in p.iter().enumerate() {
                    if x > best.1 {
                        best = (j, x);
                    }
                }
                rows.push(best);
                for ((cp, ci), &x) in col_p.iter_mut().zip(col_i.iter_mut()).zip(&p) {
                    let better = x > *cp;
                    *cp = if better { x } else { *cp };
                    *ci = if better { i as u32 } else { *ci };
                }
            }
            (rows, col_p, col_i)
        })
        .collect();
    let mut row_best = Vec::with_capacity(ns);
    let mut col_best = vec![(usize::MAX, -1f32); nt];
    for (rows, col_p, col_i) in per_block {
        row_best.extend(rows);
        for ((slot, p), i) in col_best.iter_mut().zip(col_p).zip(col_i) {
            if p > slot.1 {
                *slot = (i as usize, p);
            }
        }
    }
    let col_best: Vec<usize> = col_best.into_iter().map(|c| c.0).collect();
    let mut mutual = Vec::new();
    let mut one_way = Vec::new();
    for (i, &(j, p)) in row_best.iter().enumerate() {
        if p <= 0.0 {
            continue;
        }
        let m = Match { source: i as u32, target: j as u32, distance: -p.max(1e-30).ln(), mutual: false };
        if col_best[j] == i {
            mutual.push(Match { mutual: true, ..m });
        } else {
            one_way.push(m);
        }
    }
    let order = |a: &Match, b: &Match| a.distance.total_cmp(&b.distance).then(a.source.cmp(&b.source));
    if mutual.len() < mp.min_correspondences {
        one_way.sort_by(order);
        let need = mp.min_correspondences - mutual.len();
        mutual.extend(one_way.into_iter().take(need));
    }
    mutual.sort_by(order);
    mutual.truncate(mp.max_correspondences);
    mutual
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noisy_and_is_bayes_with_an_uninformative_point_at_the_prior() {
        let pi = 0.01;
        assert!((noisy_and(pi, 0.3, pi) - 0.3).abs() < 1e-6, "p_img = pi carries no evidence");
        assert!(noisy_and(0.9, 0.9, pi) > 0.999);
        assert!(noisy_and(0.001, 0.9, pi) < 0.9, "a confident image veto lowers the match");
        assert_eq!(noisy_and(0.0, 0.5, pi), 0.0);
    }

    #[test]
    fn concat_weights_unit_blocks() {
        let g = Features { dim: 2, data: vec![3.0, 4.0, 0.0, 0.0] };
        let i = Features { dim: 1, data: vec![-2.0, 0.0] };
        let c = concat(&g, &i, 0.25);
        assert_eq!(c.dim, 3);
        assert_eq!(c.row(0), &[0.25 * 0.6, 0.25 * 0.8, -0.75]);
        assert_eq!(c.row(1), &[0.0, 0.0, 0.0]);
    }

    /// Geometry alone is ambiguous between two targets; the image breaks the tie.
    #[test]
    fn the_image_breaks_a_geometric_tie() {
        let geo_s = Features { dim: 2, data: vec![1.0, 0.0, 0.0, 1.0] };
        let geo_t = Features { dim: 2, data: vec![1.0, 0.0, 1.0, 0.01, 0.0, 1.0] };
        let img_s = Features { dim: 2, data: vec![0.0, 1.0, 1.0, 1.0] };
        let img_t = Features { dim: 2, data: vec![1.0, 0.0, 0.0, 1.0, 1.0, 1.0] };
        let np = NoisyAndParams { prior: 1.0 / 3.0, temperature_geometry: 0.05, temperature_image: 0.05 };
        let mp = MatchParams { ratio: 0.9, min_correspondences: 0, max_correspondences: 10 };
        let (vs, vt) = ([true, true], [true, true, true]);
        let m = noisy_and_matches(&geo_s, &geo_t, &img_s, &img_t, &vs, &vt, &np, &mp);
        assert!(m.iter().any(|m| m.source == 0 && m.target == 1 && m.mutual), "{m:?}");
        assert!(m.iter().any(|m| m.source == 1 && m.target == 2 && m.mutual), "{m:?}");
        // Without image evidence (all invalid) geometry decides alone: source 0 -> target 0.
        let m = noisy_and_matches(&geo_s, &geo_t, &img_s, &img_t, &[false; 2], &[false; 3], &np, &mp);
        assert!(m.iter().any(|m| m.source == 0 && m.target == 0), "{m:?}");
    }
}
