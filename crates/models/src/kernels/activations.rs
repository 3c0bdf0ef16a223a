//! Backward passes of the attention softmax, the GEGLU gate and nearest-neighbour upsampling on
//! the CPU (fine-tuning), and the softmax forward they pair with. candle differentiates the
//! tensor-op versions op by op (the softmax's max, subtraction, exp, sum and division; erf GELU's
//! half a dozen), each step a full-size temporary; these are one pass each.

use super::math::{erf_scalar, exp_scalar, softmax_unnormalised};
use rayon::prelude::*;

/// Rows per parallel task (fixed: the same result for any thread count).
const ROWS_PER_TASK: usize = 16;

/// Softmax of every row of `x` (rows `d` wide).
pub fn softmax_rows(x: &[f32], d: usize) -> Vec<f32> {
    let mut y = x.to_vec();
    y.par_chunks_mut(d * ROWS_PER_TASK).for_each(|rows| {
        for row in rows.chunks_mut(d) {
            let inv = 1.0 / softmax_unnormalised(row);
            row.iter_mut().for_each(|v| *v *= inv);
        }
    });
    y
}

/// The softmax's input gradient from its output `y` and the output's gradient `dy`, row by row:
/// `y * (dy - sum(dy * y))`.
pub fn softmax_rows_backward(y: &[f32], dy: &[f32], d: usize) -> Vec<f32> {
    let mut dx = vec![0f32; y.len()];
    let chunk = d * ROWS_PER_TASK;
    dx.par_chunks_mut(chunk).zip(y.par_chunks(chunk).zip(dy.par_chunks(chunk))).for_each(|(dx, (y, dy))| {
        for ((dx, y), dy) in dx.chunks_mut(d).zip(y.chunks(d)).zip(dy.chunks(d)) {
            let dot: f32 = y.iter().zip(dy).map(|(a, b)| a * b).sum();
            for ((o, &a), &b) in dx.iter_mut().zip(y).zip(dy) {
                *o = a * (b - dot);
            }
        }
    });
    dx
}

/// GEGLU's input gradient: rows of `[h | g]` (`2 * inner` wide), the output `h * gelu(g)`'s
/// gradient `dy` (`inner` wide); returns `[dy gelu(g) | dy h gelu'(g)]` rows, with
/// `gelu'(g) = Phi(g) + g phi(g)` (the erf GELU's derivative).
pub fn geglu_backward(hg: &[f32], dy: &[f32], inner: usize) -> Vec<f32> {
    const FRAC_1_SQRT_2PI: f32 = 0.398_942_3;
    let mut dhg = vec![0f32; hg.len()];
    dhg.par_chunks_mut(2 * inner * ROWS_PER_TASK)
        .zip(hg.par_chunks(2 * inner * ROWS_PER_TASK).zip(dy.par_chunks(inner * ROWS_PER_TASK)))
        .for_each(|(out, (hg, dy))| {
            for ((out, hg), dy) in out.chunks_mut(2 * inner).zip(hg.chunks(2 * inner)).zip(dy.chunks(inner)) {
                let (h, g) = hg.split_at(inner);
                let (dh, dg) = out.split_at_mut(inner);
                for i in 0..inner {
                    let x = g[i];
                    let cdf = 0.5 * (1.0 + erf_scalar(x * std::f32::consts::FRAC_1_SQRT_2));
                    let pdf = FRAC_1_SQRT_2PI * exp_scalar(-0.5 * x * x);
                    dh[i] = dy[i] * x * cdf;
                    dg[i] = dy[i] * h[i] * (cdf + x * pdf);
                }
            }
        });
    dhg
}

/// Nearest-neighbour upsampling by `f` along both spatial axes of `planes` planes of `h x w`.
pub fn upsample_nearest(x: &[f32], planes: usize, (h, w): (usize, usize), f: usize) -> Vec<f32> {
    let (oh, ow) = (h * f, w * f);
    let mut y = vec![0f32; planes * oh * ow];
    y.par_chunks_mut(oh * ow).zip(x.par_chunks(h * w)).for_each(|(dst, src)| {
        for (oy, row) in dst.chunks_mut(ow).enumerate() {
            let s = &src[(oy / f) * w..(oy / f + 1) * w];
            for (ox, v) in row.iter_mut().enumerate() {
                *v = s[ox / f];
            }
        }
    });
    y
}

/// [`upsample_nearest`]'s input gradient: each input value's gradient is the sum over the
/// `f x f` block it was copied to.
pub fn upsample_nearest_backward(dy: &[f32], planes: usize, (h, w): (usize, usize), f: usize) -> Vec<f32> {
    let (oh, ow) = (h * f, w * f);
    let mut dx = vec![0f32; planes * h * w];
    dx.par_chunks_mut(h * w).zip(dy.par_chunks(oh * ow)).for_each(|(dst, src)| {
        for (oy, row) in src.chunks(ow).enumerate() {
            let d = &mut dst[(oy / f) * w..(oy / f + 1) * w];
            for (ox, &v) in row.iter().enumerate() {
                d[ox / f] += v;
            }
        }
    });
    dx
}
