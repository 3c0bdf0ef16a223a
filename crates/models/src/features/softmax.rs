//! The dual-softmax ingredients of one modality for the noisy-AND matcher (`fuse.rs`).
//!
//! E_ij = exp((S_ij - 1) / t) for S the cosine similarity of every source and target point
//! (row-major, `na` x `nb`; cosine <= 1, so nothing overflows), and the row and column sums over
//! valid entries, kept as reciprocals. P_ij = (E_ij / row_i) (E_ij / col_j) is formed on the fly
//! by the caller. A pair of 3,000-point clouds has 9 M entries a modality, and the loop of libm
//! exponentials was nine tenths of the softmax's time: the exponential here is a polynomial the
//! compiler vectorises (the whole noisy-AND matching 0.144 -> 0.089 s a pair, 7-Scenes gap 50).

use super::fuse::unit;
use crate::register::matching::Features;
use nalgebra::DMatrix;
use rayon::prelude::*;

/// Rows of S computed together: one matrix product a block.
const BLOCK_ROWS: usize = 128;
/// Independent partial sums a row: the sums vectorise and still add in a fixed order.
const LANES: usize = 8;

pub struct Softmax {
    pub e: Vec<f32>,
    pub row: Vec<f32>,
    pub col: Vec<f32>,
}

fn normalised(f: &Features) -> Features {
    Features { dim: f.dim, data: (0..f.len()).flat_map(|i| unit(f.row(i)).collect::<Vec<_>>()).collect() }
}

/// e^x for x <= 0, to a few units in the last place of f32 (relative error below 2e-7);
/// below -87 (where f32 turns subnormal) it returns e^-87, which no softmax here can tell
/// from zero. Branch-free so that loops over it vectorise: x = n ln 2 + f with n the nearest
/// integer to x / ln 2 (found by the 1.5 * 2^23 rounding trick, whose low mantissa bits are n),
/// f = x - n ln 2 with ln 2 split in two parts so that the subtraction loses nothing, 2^n built
/// from its exponent bits and e^f from its Taylor series, |f| <= ln 2 / 2.
#[inline(always)]
pub fn exp_nonpositive(x: f32) -> f32 {
    const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23
    // ln 2 = LN2_HI + LN2_LO, LN2_HI with few mantissa bits so n * LN2_HI is exact.
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    let x = x.max(-87.0);
    let m = x * std::f32::consts::LOG2_E + ROUND;
    let n = m - ROUND;
    let k = m.to_bits() as i32 - ROUND.to_bits() as i32;
    let f = (x - n * LN2_HI) - n * LN2_LO;
    // Taylor coefficients 1/k! up to k = 7 (the remainder is below 2e-8 on |f| <= 0.35).
    let p = 1.0
        + f * (1.0
            + f * (0.5
                + f * (1.0 / 6.0
                    + f * (1.0 / 24.0 + f * (1.0 / 120.0 + f * (1.0 / 720.0 + f * (1.0 / 5040.0)))))));
    p * f32::from_bits(((k + 127) << 23) as u32)
}

/// Sums of `x` and of `x * mask` over a row, in LANES fixed partial sums (deterministic).
fn masked_sum(x: &[f32], mask: &[f32]) -> f32 {
    let mut acc = [0f32; LANES];
    let (xc, mc) = (x.chunks_exact(LANES), mask.chunks_exact(LANES));
    let (xr, mr) = (xc.remainder(), mc.remainder());
    for (a, m) in xc.zip(mc) {
        for l in 0..LANES {
            acc[l] += a[l] * m[l];
        }
    }
    let tail: f32 = xr.iter().zip(mr).map(|(a, m)| a * m).sum();
    acc.iter().sum::<f32>() + tail
}

/// The softmax parts of `a` against `b` at temperature `t`; `va` / `vb` mark the rows and
/// columns whose entries count in the sums.
pub fn softmax_parts(a: &Features, b: &Features, va: &[bool], vb: &[bool], t: f32) -> Softmax {
    let (na, nb) = (a.len(), b.len());
    let (a, b) = (normalised(a), normalised(b));
    let mb = DMatrix::from_column_slice(b.dim, nb, &b.data).transpose(); // nb x dim
    let mask_b: Vec<f32> = vb.iter().map(|&v| if v { 1.0 } else { 0.0 }).collect();
    let inv_t = 1.0 / t;
    let mut e = vec![0f32; na * nb];
    let blocks: Vec<(Vec<f32>, Vec<f32>)> = e
        .par_chunks_mut(BLOCK_ROWS * nb.max(1))
        .enumerate()
        .map(|(k, out)| {
            let (lo, hi) = (k * BLOCK_ROWS, ((k + 1) * BLOCK_ROWS).min(na));
            let ma = DMatrix::from_column_slice(a.dim, hi - lo, &a.data[lo * a.dim..hi * a.dim]);
            let dots = &mb * ma; // nb x rows: column r holds row lo + r of S, contiguous over j
            let mut row = vec![0f32; hi - lo];
            let mut col = vec![0f32; nb];
            for (r, (dst, src)) in out.chunks_exact_mut(nb).zip(dots.as_slice().chunks_exact(nb)).enumerate()
            {
                for (d, &s) in dst.iter_mut().zip(src) {
                    *d = exp_nonpositive((s - 1.0) * inv_t);
                }
                row[r] = masked_sum(dst, &mask_b);
                if va[lo + r] {
                    col.iter_mut().zip(dst.iter()).for_each(|(c, x)| *c += x);
                }
            }
            (row, col)
        })
        .collect();
    let mut out = Softmax { e, row: Vec::with_capacity(na), col: vec![0f32; nb] };
    // Blocks merge in order: the sums are deterministic for a given block size.
    for (row, col) in blocks {
        out.row.extend(row);
        out.col.iter_mut().zip(col).for_each(|(c, x)| *c += x);
    }
    // Stored as reciprocals: the fused pass multiplies instead of dividing.
    out.row.iter_mut().chain(out.col.iter_mut()).for_each(|x| *x = 1.0 / x.max(1e-30));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_polynomial_exponential_matches_libm_over_the_softmax_range() {
        let mut worst = 0f32;
        for i in 0..=200_000 {
            let x = -80.0 * i as f32 / 200_000.0;
            let (fast, exact) = (exp_nonpositive(x), x.exp());
            worst = worst.max((fast - exact).abs() / exact);
        }
        assert!(worst < 2e-7, "worst relative error {worst}");
        assert_eq!(exp_nonpositive(0.0), 1.0);
        assert!(exp_nonpositive(-1e9) > 0.0 && exp_nonpositive(-1e9) < 1e-37);
    }

    #[test]
    fn parts_are_the_exponentials_and_their_masked_sums() {
        let a = Features { dim: 2, data: vec![1.0, 0.0, 0.0, 2.0] };
        let b = Features { dim: 2, data: vec![3.0, 0.0, 1.0, 1.0, 0.0, -1.0] };
        let t = 0.2;
        let s = softmax_parts(&a, &b, &[true, false], &[true, true, false], t);
        let cos = [[1.0, 0.5f32.sqrt(), 0.0], [0.0, 0.5f32.sqrt(), -1.0]];
        for (i, cos_i) in cos.iter().enumerate() {
            for (j, &c) in cos_i.iter().enumerate() {
                let want = ((c - 1.0) / t).exp();
                assert!((s.e[i * 3 + j] - want).abs() <= 1e-6 * want.max(1e-30), "E[{i}][{j}]");
            }
            let row: f32 = (0..2).map(|j| s.e[i * 3 + j]).sum();
            assert!((1.0 / s.row[i] - row).abs() < 1e-5, "row {i}");
        }
        // Only source row 0 is valid: each column sum is row 0's entry.
        for j in 0..3 {
            assert!((1.0 / s.col[j] - s.e[j].max(1e-30)).abs() < 1e-6, "col {j}");
        }
    }
}
