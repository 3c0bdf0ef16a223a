//! Group norm (+SiLU) and layer norm on the CPU, forward and backward, on plain slices.
//!
//! Why the backward is here: candle differentiates a norm written in tensor ops op by op, about
//! ten full-size temporaries forward and twenty more backward, each kept or zeroed and added
//! into its gradient. Fine-tuning runs about sixty group norms and thirty layer norms a step;
//! these fused passes read the input and the output's gradient two or three times instead.
//! Statistics and gradient sums are accumulated in f64, in a fixed order (the same result for
//! any thread count).

use super::math::{affine, mean_var};
use rayon::prelude::*;

/// The shape of a group norm's input: `b` images of `c` channels of `spatial` values each,
/// contiguous, normalised over `groups` groups of channels.
#[derive(Debug, Clone, Copy)]
pub struct GroupShape {
    pub b: usize,
    pub c: usize,
    pub spatial: usize,
    pub groups: usize,
}

/// A norm's affine parameters and epsilon, and whether SiLU follows (group norm only).
#[derive(Debug, Clone, Copy)]
pub struct Affine<'a> {
    pub weight: &'a [f32],
    pub bias: &'a [f32],
    pub eps: f64,
    pub silu: bool,
}

/// The gradients of a norm: input, weight, bias.
pub struct NormGrads {
    pub x: Vec<f32>,
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
}

impl GroupShape {
    fn check(&self, x: usize, a: &Affine) -> candle_core::Result<()> {
        let GroupShape { b, c, spatial, groups } = *self;
        if groups == 0 || !c.is_multiple_of(groups) || a.weight.len() != c || a.bias.len() != c {
            candle_core::bail!("group-norm: {c} channels, {groups} groups, {} weights", a.weight.len());
        }
        if x != b * c * spatial {
            candle_core::bail!("group-norm: {x} values for {b}x{c}x{spatial}");
        }
        Ok(())
    }

    /// Values per (image, group) region, each contiguous.
    fn region(&self) -> usize {
        self.c / self.groups * self.spatial
    }
}

/// `(mean, 1 / sqrt(var + eps))` of one region.
fn stats(x: &[f32], eps: f64) -> (f64, f64) {
    let (mean, var) = mean_var(x);
    (mean, 1.0 / (var + eps).sqrt())
}

/// The per-channel affine of the normalised value, `scale * x + shift`, as the forward applies it.
fn channel_affine(a: &Affine, cc: usize, mean: f64, inv: f64) -> (f32, f32) {
    let w = a.weight[cc] as f64;
    ((inv * w) as f32, (a.bias[cc] as f64 - mean * inv * w) as f32)
}

/// Group norm (then SiLU when `a.silu`): one parallel task per (image, group) region; two-pass
/// f64 statistics (`math::mean_var`), then one vectorised affine pass.
pub fn group_norm(x: &[f32], s: GroupShape, a: &Affine) -> candle_core::Result<Vec<f32>> {
    s.check(x.len(), a)?;
    let (cpg, spatial, region) = (s.c / s.groups, s.spatial, s.region());
    let mut out = vec![0f32; x.len()];
    out.par_chunks_mut(region).zip(x.par_chunks(region)).enumerate().for_each(|(i, (dst, x))| {
        let g = i % s.groups;
        let (mean, inv) = stats(x, a.eps);
        for ch in 0..cpg {
            let (scale, shift) = channel_affine(a, g * cpg + ch, mean, inv);
            let span = ch * spatial..(ch + 1) * spatial;
            affine(&x[span.clone()], &mut dst[span], scale, shift, a.silu);
        }
    });
    Ok(out)
}

/// The gradients of [`group_norm`] from the output's gradient `dy`. Per region, with
/// `xhat = (x - mean) * inv` and `dz` the gradient before SiLU: `dx = inv * (dz w - mean(dz w)
/// - xhat mean(dz w xhat))`, and per channel `dw = sum(dz xhat)`, `db = sum(dz)` over images.
pub fn group_norm_backward(
    x: &[f32],
    dy: &[f32],
    s: GroupShape,
    a: &Affine,
) -> candle_core::Result<NormGrads> {
    s.check(x.len(), a)?;
    if dy.len() != x.len() {
        candle_core::bail!("group-norm backward: {} gradients for {} values", dy.len(), x.len());
    }
    let (cpg, spatial, region) = (s.c / s.groups, s.spatial, s.region());
    let mut dx = vec![0f32; x.len()];
    // Per region: its channels' (sum dz xhat, sum dz), to be added over images in order.
    let partial: Vec<Vec<(f64, f64)>> = dx
        .par_chunks_mut(region)
        .zip(x.par_chunks(region).zip(dy.par_chunks(region)))
        .enumerate()
        .map(|(i, (dx, (x, dy)))| {
            let g = i % s.groups;
            let (mean, inv) = stats(x, a.eps);
            let mut sums = Vec::with_capacity(cpg);
            let (mut sum_a, mut sum_b) = (0f64, 0f64);
            for ch in 0..cpg {
                let cc = g * cpg + ch;
                let (scale, shift) = channel_affine(a, cc, mean, inv);
                let w = a.weight[cc];
                let span = ch * spatial..(ch + 1) * spatial;
                let (mut dxh, mut dz_sum) = (0f64, 0f64);
                for ((d, &xv), &g) in dx[span.clone()].iter_mut().zip(&x[span.clone()]).zip(&dy[span]) {
                    let dz = if a.silu { g * silu_grad(xv * scale + shift) } else { g };
                    let xhat = (xv as f64 - mean) * inv;
                    dxh += dz as f64 * xhat;
                    dz_sum += dz as f64;
                    // Kept for the second pass: the gradient of the normalised value.
                    *d = dz * w;
                }
                sum_a += dz_sum * w as f64;
                sum_b += dxh * w as f64;
                sums.push((dxh, dz_sum));
            }
            let n = region as f64;
            let (ma, mb) = (sum_a / n, sum_b / n);
            for (d, &xv) in dx.iter_mut().zip(x) {
                let xhat = (xv as f64 - mean) * inv;
                *d = (inv * (*d as f64 - ma - xhat * mb)) as f32;
            }
            sums
        })
        .collect();
    let (mut dw, mut db) = (vec![0f64; s.c], vec![0f64; s.c]);
    for (i, sums) in partial.iter().enumerate() {
        let g = i % s.groups;
        for (ch, (w, b)) in sums.iter().enumerate() {
            dw[g * cpg + ch] += w;
            db[g * cpg + ch] += b;
        }
    }
    Ok(NormGrads { x: dx, weight: to_f32(&dw), bias: to_f32(&db) })
}

/// The derivative of `z * sigmoid(z)`.
fn silu_grad(z: f32) -> f32 {
    let s = 1.0 / (1.0 + (-z).exp());
    s * (1.0 + z * (1.0 - s))
}

fn to_f32(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&x| x as f32).collect()
}

/// Rows per parallel task of the layer norms (fixed, so sums add up in the same order whatever
/// the thread count).
const ROWS_PER_TASK: usize = 64;

/// Layer norm over the last dimension `d` of `x` (rows contiguous); `a.silu` is ignored.
pub fn layer_norm(x: &[f32], d: usize, a: &Affine) -> candle_core::Result<Vec<f32>> {
    check_rows(x.len(), d, a)?;
    let mut out = vec![0f32; x.len()];
    out.par_chunks_mut(d * ROWS_PER_TASK).zip(x.par_chunks(d * ROWS_PER_TASK)).for_each(|(dst, x)| {
        for (dst, x) in dst.chunks_mut(d).zip(x.chunks(d)) {
            let (mean, inv) = stats(x, a.eps);
            for ((o, &v), (&w, &b)) in dst.iter_mut().zip(x).zip(a.weight.iter().zip(a.bias)) {
                *o = ((v as f64 - mean) * inv) as f32 * w + b;
            }
        }
    });
    Ok(out)
}

fn check_rows(x: usize, d: usize, a: &Affine) -> candle_core::Result<()> {
    if d == 0 || !x.is_multiple_of(d) || a.weight.len() != d || a.bias.len() != d {
        candle_core::bail!("layer-norm: {x} values in rows of {d}, {} weights", a.weight.len());
    }
    Ok(())
}

/// The gradients of [`layer_norm`]: per row `dx = inv * (dy w - mean(dy w) - xhat mean(dy w
/// xhat))`; per column `dw = sum(dy xhat)`, `db = sum(dy)` over rows.
pub fn layer_norm_backward(x: &[f32], dy: &[f32], d: usize, a: &Affine) -> candle_core::Result<NormGrads> {
    check_rows(x.len(), d, a)?;
    if dy.len() != x.len() {
        candle_core::bail!("layer-norm backward: {} gradients for {} values", dy.len(), x.len());
    }
    let chunk = d * ROWS_PER_TASK;
    let mut dx = vec![0f32; x.len()];
    let partial: Vec<(Vec<f64>, Vec<f64>)> = dx
        .par_chunks_mut(chunk)
        .zip(x.par_chunks(chunk).zip(dy.par_chunks(chunk)))
        .map(|(dx, (x, dy))| {
            let (mut dw, mut db) = (vec![0f64; d], vec![0f64; d]);
            for ((dx, x), dy) in dx.chunks_mut(d).zip(x.chunks(d)).zip(dy.chunks(d)) {
                let (mean, inv) = stats(x, a.eps);
                let (mut sa, mut sb) = (0f64, 0f64);
                for j in 0..d {
                    let xhat = (x[j] as f64 - mean) * inv;
                    let g = dy[j] as f64;
                    dw[j] += g * xhat;
                    db[j] += g;
                    let gw = g * a.weight[j] as f64;
                    sa += gw;
                    sb += gw * xhat;
                }
                let (ma, mb) = (sa / d as f64, sb / d as f64);
                for j in 0..d {
                    let xhat = (x[j] as f64 - mean) * inv;
                    dx[j] = (inv * (dy[j] as f64 * a.weight[j] as f64 - ma - xhat * mb)) as f32;
                }
            }
            (dw, db)
        })
        .collect();
    let (mut dw, mut db) = (vec![0f64; d], vec![0f64; d]);
    for (pw, pb) in &partial {
        dw.iter_mut().zip(pw).for_each(|(a, b)| *a += b);
        db.iter_mut().zip(pb).for_each(|(a, b)| *a += b);
    }
    Ok(NormGrads { x: dx, weight: to_f32(&dw), bias: to_f32(&db) })
}
