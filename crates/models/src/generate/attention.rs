//! Attention with bounded memory, GEGLU with the exact erf GELU, and the transformer blocks of
//! the SD UNet (diffusers `Transformer2DModel` / `BasicTransformerBlock`).
//!
//! Why chunked: full attention materialises heads x N x N scores. On a coupled 1024x512 canvas
//! the first UNet level has N = 128 * 64 = 8192 tokens, so one call holds 8 x 8192^2 f32 = 2 GiB
//! per batch row. Processing the queries in chunks sized to a fixed score budget gives the same
//! result (softmax is per query row) with memory independent of the canvas.

use super::nn::{self, GroupNorm, LayerNorm, Linear};
use super::profile::{self, Op};
use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

/// Upper bound on the score matrix of one chunk, in bytes.
pub const SCORE_BUDGET_BYTES: usize = 64 << 20;
/// The same bound on a GPU: larger, since each chunk is a kernel launch and a GPU's memory is
/// tens of GiB (a batch of 8 guided pairs at the first level is 128 heads x 8192 x 8192 scores,
/// 16 GiB in f16 unchunked; 1 GiB gives 64-query-row chunks there).
pub const GPU_SCORE_BUDGET_BYTES: usize = 1 << 30;

/// Softmax attention over `(BH, N, d)` queries and `(BH, M, d)` keys/values, queries in chunks.
pub fn chunked_attention(q: &Tensor, k: &Tensor, v: &Tensor, scale: f64) -> Result<Tensor> {
    let budget = if q.device().is_cpu() { SCORE_BUDGET_BYTES } else { GPU_SCORE_BUDGET_BYTES };
    chunked_attention_within(q, k, v, scale, budget)
}

/// [`chunked_attention`] with an explicit score budget (bytes per chunk).
pub fn chunked_attention_within(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    scale: f64,
    budget: usize,
) -> Result<Tensor> {
    profile::time(Op::Attention, || attention_inner(q, k, v, scale, budget))
}

fn attention_inner(q: &Tensor, k: &Tensor, v: &Tensor, scale: f64, budget: usize) -> Result<Tensor> {
    let (bh, n, _) = q.dims3()?;
    let m = k.dim(1)?;
    let per_row = bh * m * q.dtype().size_in_bytes();
    let rows = (budget / per_row.max(1)).clamp(1, n);
    let kt = k.t()?;
    let q = (q * scale)?;
    if rows == n {
        let s = nn::softmax_last(&q.matmul(&kt)?)?;
        return s.matmul(v);
    }
    let mut outs = Vec::with_capacity(n.div_ceil(rows));
    let mut start = 0;
    while start < n {
        let len = rows.min(n - start);
        let qc = q.narrow(1, start, len)?;
        let s = nn::softmax_last(&qc.matmul(&kt)?)?;
        outs.push(s.matmul(v)?);
        start += len;
    }
    Tensor::cat(&outs, 1)
}

/// `(B, N, heads * d)` -> `(B * heads, N, d)`.
fn split_heads(x: &Tensor, heads: usize) -> Result<Tensor> {
    let (b, n, c) = x.dims3()?;
    profile::time(Op::Layout, || {
        x.reshape((b, n, heads, c / heads))?.transpose(1, 2)?.contiguous()?.reshape((b * heads, n, c / heads))
    })
}

/// `(B * heads, N, d)` -> `(B, N, heads * d)`.
fn merge_heads(x: &Tensor, heads: usize) -> Result<Tensor> {
    let (bh, n, d) = x.dims3()?;
    profile::time(Op::Layout, || {
        x.reshape((bh / heads, heads, n, d))?.transpose(1, 2)?.contiguous()?.reshape((
            bh / heads,
            n,
            heads * d,
        ))
    })
}

/// diffusers `Attention` as used in the UNet: q/k/v without bias, output projection with bias.
#[derive(Debug, Clone)]
pub struct Attention {
    to_q: Linear,
    to_k: Linear,
    to_v: Linear,
    to_out: Linear,
    heads: usize,
    scale: f64,
}

impl Attention {
    pub fn new(
        vb: VarBuilder,
        query_dim: usize,
        context_dim: usize,
        heads: usize,
        head_dim: usize,
    ) -> Result<Self> {
        let inner = heads * head_dim;
        Ok(Attention {
            to_q: nn::linear(vb.pp("to_q"), query_dim, inner, false)?,
            to_k: nn::linear(vb.pp("to_k"), context_dim, inner, false)?,
            to_v: nn::linear(vb.pp("to_v"), context_dim, inner, false)?,
            to_out: nn::linear(vb.pp("to_out.0"), inner, query_dim, true)?,
            heads,
            scale: 1.0 / (head_dim as f64).sqrt(),
        })
    }

    /// Self-attention when `context` is `None`, cross-attention otherwise.
    pub fn forward(&self, x: &Tensor, context: Option<&Tensor>) -> Result<Tensor> {
        let ctx = context.unwrap_or(x);
        if nn::fast(x) {
            let (q, k, v) = (self.to_q.forward(x)?, self.to_k.forward(ctx)?, self.to_v.forward(ctx)?);
            let op = crate::kernels::attention::AttentionOp { heads: self.heads, scale: self.scale as f32 };
            let o = profile::time(Op::Attention, || q.apply_op3_no_bwd(&k, &v, &op))?;
            return self.to_out.forward(&o);
        }
        if super::attention_backward::applies(x) {
            // Training on the CPU: the fused attention with its block-recomputing backward.
            let (q, k, v) = (self.to_q.forward(x)?, self.to_k.forward(ctx)?, self.to_v.forward(ctx)?);
            let op =
                super::attention_backward::TrainedAttention { heads: self.heads, scale: self.scale as f32 };
            let o = profile::time(Op::Attention, || {
                q.contiguous()?.apply_op3(&k.contiguous()?, &v.contiguous()?, op)
            })?;
            return self.to_out.forward(&o);
        }
        let q = split_heads(&self.to_q.forward(x)?, self.heads)?;
        let k = split_heads(&self.to_k.forward(ctx)?, self.heads)?;
        let v = split_heads(&self.to_v.forward(ctx)?, self.heads)?;
        let o = chunked_attention(&q, &k, &v, self.scale)?;
        self.to_out.forward(&merge_heads(&o, self.heads)?)
    }
}

/// `FeedForward` with GEGLU: `proj(x) = [h, g]`, `out = net.2(h * gelu(g))`, gelu with erf
/// as in PyTorch (the tanh approximation drifts by ~1e-3 over a UNet).
#[derive(Debug, Clone)]
pub struct GegluFeedForward {
    proj: Linear,
    out: Linear,
    inner: usize,
}

impl GegluFeedForward {
    pub fn new(vb: VarBuilder, dim: usize, mult: usize) -> Result<Self> {
        let inner = dim * mult;
        Ok(GegluFeedForward {
            proj: nn::linear(vb.pp("net.0.proj"), dim, inner * 2, true)?,
            out: nn::linear(vb.pp("net.2"), inner, dim, true)?,
            inner,
        })
    }
}

impl Module for GegluFeedForward {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let hg = self.proj.forward(x)?;
        let gated = profile::time(Op::Geglu, || {
            if nn::fast(&hg) {
                return hg.contiguous()?.apply_op1_no_bwd(&crate::kernels::math::GegluOp);
            }
            if super::activation_ops::applies(&hg) {
                return hg.contiguous()?.apply_op1(super::activation_ops::Geglu);
            }
            let last = hg.rank() - 1;
            let h = hg.narrow(last, 0, self.inner)?;
            let g = hg.narrow(last, self.inner, self.inner)?.gelu_erf()?;
            h * g
        })?;
        self.out.forward(&gated)
    }
}

/// diffusers `BasicTransformerBlock`: self-attention, cross-attention, GEGLU feed-forward, each
/// pre-normed with LayerNorm and added back.
#[derive(Debug, Clone)]
pub struct BasicTransformerBlock {
    norm1: LayerNorm,
    attn1: Attention,
    norm2: LayerNorm,
    attn2: Attention,
    norm3: LayerNorm,
    ff: GegluFeedForward,
}

impl BasicTransformerBlock {
    pub fn new(
        vb: VarBuilder,
        dim: usize,
        heads: usize,
        head_dim: usize,
        context_dim: usize,
    ) -> Result<Self> {
        Ok(BasicTransformerBlock {
            norm1: nn::layer_norm(vb.pp("norm1"), dim, 1e-5)?,
            attn1: Attention::new(vb.pp("attn1"), dim, dim, heads, head_dim)?,
            norm2: nn::layer_norm(vb.pp("norm2"), dim, 1e-5)?,
            attn2: Attention::new(vb.pp("attn2"), dim, context_dim, heads, head_dim)?,
            norm3: nn::layer_norm(vb.pp("norm3"), dim, 1e-5)?,
            ff: GegluFeedForward::new(vb.pp("ff"), dim, 4)?,
        })
    }

    pub fn forward(&self, x: &Tensor, context: &Tensor) -> Result<Tensor> {
        let add = |a: Tensor, b: &Tensor| profile::time(Op::Elementwise, || a + b);
        let x = add(self.attn1.forward(&self.norm1.forward(x)?, None)?, x)?;
        let x = add(self.attn2.forward(&self.norm2.forward(&x)?, Some(context))?, &x)?;
        add(self.ff.forward(&self.norm3.forward(&x)?)?, &x)
    }
}

/// Input/output projection of a `Transformer2DModel`: 1x1 convolutions (SD 1.x) or linear
/// layers (`use_linear_projection`, SD 2.x).
#[derive(Debug, Clone)]
enum Proj {
    Conv(nn::Conv2d),
    Linear(Linear),
}

/// diffusers `Transformer2DModel` on a feature map: group norm, project to tokens, transformer
/// blocks, project back, residual.
#[derive(Debug, Clone)]
pub struct Transformer2D {
    norm: GroupNorm,
    proj_in: Proj,
    blocks: Vec<BasicTransformerBlock>,
    proj_out: Proj,
}

/// What a `Transformer2DModel` needs to be built.
#[derive(Debug, Clone, Copy)]
pub struct TransformerSpec {
    pub channels: usize,
    pub heads: usize,
    pub layers: usize,
    pub context_dim: usize,
    pub groups: usize,
    pub linear_projection: bool,
}

impl Transformer2D {
    pub fn new(vb: VarBuilder, s: TransformerSpec) -> Result<Self> {
        let c = s.channels;
        let proj = |name: &str| -> Result<Proj> {
            Ok(if s.linear_projection {
                Proj::Linear(nn::linear(vb.pp(name), c, c, true)?)
            } else {
                Proj::Conv(nn::conv2d(vb.pp(name), c, c, 1, 1, 0)?)
            })
        };
        let blocks = (0..s.layers)
            .map(|i| {
                BasicTransformerBlock::new(
                    vb.pp(format!("transformer_blocks.{i}")),
                    c,
                    s.heads,
                    c / s.heads,
                    s.context_dim,
                )
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Transformer2D {
            norm: nn::group_norm(vb.pp("norm"), s.groups, c, 1e-6)?,
            proj_in: proj("proj_in")?,
            blocks,
            proj_out: proj("proj_out")?,
        })
    }

    pub fn forward(&self, x: &Tensor, context: &Tensor) -> Result<Tensor> {
        let (b, c, h, w) = x.dims4()?;
        let to_tokens = |t: Tensor| {
            profile::time(Op::Layout, || t.permute((0, 2, 3, 1))?.contiguous()?.reshape((b, h * w, c)))
        };
        let to_map = |t: Tensor| {
            profile::time(Op::Layout, || t.reshape((b, h, w, c))?.permute((0, 3, 1, 2))?.contiguous())
        };
        let normed = self.norm.forward(x)?;
        let mut t = match &self.proj_in {
            Proj::Conv(p) => to_tokens(p.forward(&normed)?)?,
            Proj::Linear(p) => p.forward(&to_tokens(normed)?)?,
        };
        for block in &self.blocks {
            t = block.forward(&t, context)?;
        }
        let y = match &self.proj_out {
            Proj::Conv(p) => p.forward(&to_map(t)?)?,
            Proj::Linear(p) => to_map(p.forward(&t)?)?,
        };
        profile::time(Op::Elementwise, || y + x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{D, Device};

    #[test]
    fn chunked_equals_full_attention() {
        let dev = Device::Cpu;
        let q = Tensor::randn(0f32, 1.0, (4, 300, 16), &dev).unwrap();
        let k = Tensor::randn(0f32, 1.0, (4, 200, 16), &dev).unwrap();
        let v = Tensor::randn(0f32, 1.0, (4, 200, 16), &dev).unwrap();
        let scale = 0.25;
        let full = candle_nn::ops::softmax(&(q.matmul(&k.t().unwrap()).unwrap() * scale).unwrap(), D::Minus1)
            .unwrap()
            .matmul(&v)
            .unwrap();
        // 4 x 200 x 4 bytes a query row: a 100 kB budget gives chunks of 31 rows.
        let chunked = chunked_attention_within(&q, &k, &v, scale, 100_000).unwrap();
        let err = (full - chunked).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(err < 1e-5, "max abs error {err}");
    }
}
