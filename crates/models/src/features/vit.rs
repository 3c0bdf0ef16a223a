//! DINOv2's ViT forward on the CPU with the project's own kernels (`kernels`: gemm-backed
//! matmuls, the fused attention, vectorised GELU), for [`super::dinov2`].
//!
//! Why not candle-transformers' blocks: at 518x518 (1370 tokens) they spend much of a view in
//! generic one-thread element-wise ops and fresh allocations: 1.2-1.6x transformers' time in the
//! same run, this forward about 0.5x (`gpcr bench features --dinov2`, RESULTS-learned.md). This forward keeps a handful of buffers per call, runs
//! every matmul on gemm's threads straight into its destination (biases pre-filled, residual
//! updates accumulated into the stream), reads q/k/v from the fused projection in place, and
//! computes exactly what transformers' `Dinov2Model` does: the checkpoint's LayerNorm eps (no
//! rescaling trick) and the GELU its config names (erf or tanh).
//!
//! Layer scales are folded into the output projections at load (`ls * (W x + b)` =
//! `(ls W) x + ls b`): one rounding per weight, far below the parity tolerance.

use super::dinov2::{Arch, GRID, Gelu, PATCH_SIZE};
use crate::kernels::attention::{Rows, attend};
use crate::kernels::linear::matmul_acc;
use crate::kernels::math::gelu;
use candle_core::Tensor;
use rayon::prelude::*;
use std::collections::HashMap;

/// Patch tokens plus the cls token.
const TOKENS: usize = GRID * GRID + 1;
/// Inputs per patch: 3 channels of 14x14 pixels.
const PATCH_IN: usize = 3 * PATCH_SIZE * PATCH_SIZE;
/// Input side in pixels.
const SIDE: usize = GRID * PATCH_SIZE;

/// One LayerNorm's affine parameters.
struct Norm {
    w: Vec<f32>,
    b: Vec<f32>,
}

/// A linear layer, weight transposed to `(in, out)` for row-major gemm.
struct Linear {
    wt: Vec<f32>,
    b: Vec<f32>,
    d_in: usize,
    d_out: usize,
}

impl Linear {
    /// `out (rows x d_out) = x W^T + b`.
    fn forward(&self, x: &[f32], rows: usize, out: &mut [f32]) {
        out[..rows * self.d_out].par_chunks_mut(self.d_out).for_each(|r| r.copy_from_slice(&self.b));
        matmul_acc(rows, self.d_in, self.d_out, x, &self.wt, out, true);
    }

    /// `stream += x W^T + b` (the residual update).
    fn add_into(&self, x: &[f32], rows: usize, stream: &mut [f32]) {
        stream[..rows * self.d_out]
            .par_chunks_mut(self.d_out)
            .for_each(|r| r.iter_mut().zip(&self.b).for_each(|(s, b)| *s += b));
        matmul_acc(rows, self.d_in, self.d_out, x, &self.wt, stream, true);
    }
}

struct Block {
    norm1: Norm,
    qkv: Linear,
    /// Attention output projection, layer scale 1 folded in.
    proj: Linear,
    norm2: Norm,
    fc1: Linear,
    /// Second MLP layer, layer scale 2 folded in.
    fc2: Linear,
}

/// A DINOv2 ViT ready to run on the CPU.
pub(crate) struct Vit {
    dim: usize,
    heads: usize,
    eps: f32,
    erf: bool,
    patch: Linear,
    cls: Vec<f32>,
    pos: Vec<f32>,
    blocks: Vec<Block>,
    norm: Norm,
}

/// Tensor names are candle-transformers' layout (`super::dinov2::candle_shapes`), shapes already
/// checked by the loader.
struct Weights(HashMap<String, Tensor>);

impl Weights {
    fn vec(&self, name: &str) -> candle_core::Result<Vec<f32>> {
        let t = self.0.get(name).ok_or_else(|| candle_core::Error::Msg(format!("no tensor {name}")))?;
        t.flatten_all()?.to_vec1::<f32>()
    }

    fn norm(&self, p: &str) -> candle_core::Result<Norm> {
        Ok(Norm { w: self.vec(&format!("{p}.weight"))?, b: self.vec(&format!("{p}.bias"))? })
    }

    /// `p.weight (out, in [, ...])` as `(in, out)`, rows scaled by `scale` (a layer scale).
    fn linear(&self, p: &str, scale: Option<&[f32]>) -> candle_core::Result<Linear> {
        let name = format!("{p}.weight");
        let w = self.0.get(&name).ok_or_else(|| candle_core::Error::Msg(format!("no tensor {name}")))?;
        let d_out = w.dims()[0];
        let w = w.reshape((d_out, ()))?;
        let d_in = w.dims()[1];
        let mut wt = w.t()?.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let mut b = self.vec(&format!("{p}.bias"))?;
        if let Some(s) = scale {
            wt.chunks_mut(d_out).for_each(|row| row.iter_mut().zip(s).for_each(|(w, s)| *w *= s));
            b.iter_mut().zip(s).for_each(|(b, s)| *b *= s);
        }
        Ok(Linear { wt, b, d_in, d_out })
    }
}

impl Vit {
    /// From candle-layout tensors (unscaled: the checkpoint's own values).
    pub(crate) fn new(tensors: HashMap<String, Tensor>, a: &Arch) -> candle_core::Result<Vit> {
        let w = Weights(tensors);
        let blocks = (0..a.depth)
            .map(|i| {
                let p = format!("blocks.{i}");
                let (ls1, ls2) = (w.vec(&format!("{p}.ls1.gamma"))?, w.vec(&format!("{p}.ls2.gamma"))?);
                Ok(Block {
                    norm1: w.norm(&format!("{p}.norm1"))?,
                    qkv: w.linear(&format!("{p}.attn.qkv"), None)?,
                    proj: w.linear(&format!("{p}.attn.proj"), Some(&ls1))?,
                    norm2: w.norm(&format!("{p}.norm2"))?,
                    fc1: w.linear(&format!("{p}.mlp.fc1"), None)?,
                    fc2: w.linear(&format!("{p}.mlp.fc2"), Some(&ls2))?,
                })
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Vit {
            dim: a.dim,
            heads: a.heads,
            eps: a.eps as f32,
            erf: a.gelu == Gelu::Erf,
            patch: w.linear("patch_embed.proj", None)?,
            cls: w.vec("cls_token")?,
            pos: w.vec("pos_embed")?,
            blocks,
            norm: w.norm("norm")?,
        })
    }

    /// Patch tokens `(37 * 37) x dim` (row-major) of a `3 x 518 x 518` normalised input: the last
    /// block's output after the final LayerNorm.
    pub(crate) fn forward(&self, pixels: &[f32]) -> Vec<f32> {
        assert_eq!(pixels.len(), 3 * SIDE * SIDE, "vit: input must be 3x{SIDE}x{SIDE}");
        let (d, n) = (self.dim, TOKENS);
        let mut x = self.embed(pixels);
        let mut h = vec![0f32; n * d];
        let mut qkv = vec![0f32; n * 3 * d];
        let mut mlp = vec![0f32; n * 4 * d];
        let head_dim = d / self.heads;
        let scale = 1.0 / (head_dim as f32).sqrt();
        for b in &self.blocks {
            layer_norm(&x, &mut h, &b.norm1, self.eps);
            b.qkv.forward(&h, n, &mut qkv);
            let rows = Rows { q: &qkv, q_stride: 3 * d, k: &qkv[d..], v: &qkv[2 * d..], kv_stride: 3 * d };
            // The attention output goes to `h` (its normed input is no longer needed).
            attend(&rows, 1, n, n, self.heads, head_dim, scale, &mut h, d);
            b.proj.add_into(&h, n, &mut x);
            layer_norm(&x, &mut h, &b.norm2, self.eps);
            b.fc1.forward(&h, n, &mut mlp);
            gelu(&mut mlp, self.erf);
            b.fc2.add_into(&mlp, n, &mut x);
        }
        let mut out = vec![0f32; (n - 1) * d];
        layer_norm(&x[d..], &mut out, &self.norm, self.eps);
        out
    }

    /// `[cls; conv14x14(pixels)] + pos` as `TOKENS x dim`: the stride-14 convolution is one gemm
    /// over the patches laid out as rows (channel, row, column: the weight's own order).
    fn embed(&self, pixels: &[f32]) -> Vec<f32> {
        let d = self.dim;
        let mut cols = vec![0f32; GRID * GRID * PATCH_IN];
        cols.par_chunks_mut(PATCH_IN).enumerate().for_each(|(p, row)| {
            let (py, px) = (p / GRID, p % GRID);
            for c in 0..3 {
                for ky in 0..PATCH_SIZE {
                    let src = (c * SIDE + py * PATCH_SIZE + ky) * SIDE + px * PATCH_SIZE;
                    let dst = (c * PATCH_SIZE + ky) * PATCH_SIZE;
                    row[dst..dst + PATCH_SIZE].copy_from_slice(&pixels[src..src + PATCH_SIZE]);
                }
            }
        });
        let mut x = vec![0f32; TOKENS * d];
        self.patch.forward(&cols, GRID * GRID, &mut x[d..]);
        x[..d].copy_from_slice(&self.cls);
        x.par_chunks_mut(d).zip(self.pos.par_chunks(d)).for_each(|(t, p)| {
            t.iter_mut().zip(p).for_each(|(t, p)| *t += p);
        });
        x
    }
}

/// Row-wise LayerNorm of `x` into `out` (rows of the norm's width): two passes in f32 per row,
/// as PyTorch's CPU kernel computes it to within rounding.
fn layer_norm(x: &[f32], out: &mut [f32], norm: &Norm, eps: f32) {
    let d = norm.w.len();
    out[..x.len()].par_chunks_mut(d * 16).zip(x.par_chunks(d * 16)).for_each(|(o, x)| {
        for (o, x) in o.chunks_exact_mut(d).zip(x.chunks_exact(d)) {
            let mean = x.iter().sum::<f32>() / d as f32;
            let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / d as f32;
            let inv = 1.0 / (var + eps).sqrt();
            for ((o, &v), (w, b)) in o.iter_mut().zip(x).zip(norm.w.iter().zip(&norm.b)) {
                *o = (v - mean) * inv * w + b;
            }
        }
    });
}
