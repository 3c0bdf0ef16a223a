//! Multi-head attention under autograd on the CPU: the fused forward of `kernels::attention`
//! and a backward that recomputes the probabilities block by block (`kernels::attention_grad`),
//! so training keeps no heads x N x M tensor, splits no heads and differentiates no softmax op
//! by op. Gradients only for the inputs that are tracked (a cross-attention's keys and values
//! come from the frozen text embedding).

use crate::kernels::attention::{AttentionOp, Rows};
use crate::kernels::attention_grad::{AttentionShape, Wanted, attention_backward};
use crate::kernels::with_slices;
use candle_core::{CpuStorage, CustomOp3, DType, Layout, Result, Shape, Tensor};

/// Whether [`TrainedAttention`] applies to queries `x`: under autograd, f32 on the CPU.
pub fn applies(x: &Tensor) -> bool {
    super::nn::autograd() && x.device().is_cpu() && x.dtype() == DType::F32
}

/// `softmax(scale Q K^T) V` per head, q `(B, N, heads * d)`, k and v `(B, M, heads * d)`.
pub struct TrainedAttention {
    pub heads: usize,
    pub scale: f32,
}

impl CustomOp3 for TrainedAttention {
    fn name(&self) -> &'static str {
        "gpcr-trained-attention"
    }

    fn cpu_fwd(
        &self,
        qs: &CpuStorage,
        ql: &Layout,
        ks: &CpuStorage,
        kl: &Layout,
        vs: &CpuStorage,
        vl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        AttentionOp { heads: self.heads, scale: self.scale }.cpu_fwd(qs, ql, ks, kl, vs, vl)
    }

    fn bwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (b, n, c) = q.dims3()?;
        let m = k.dim(1)?;
        let want = Wanted { q: q.track_op(), k: k.track_op(), v: v.track_op() };
        let shape = AttentionShape { b, n, m, heads: self.heads, d: c / self.heads };
        let g = with_slices(&[q, k, v, res, grad], "attention", |v| {
            let rows = Rows { q: v[0], q_stride: c, k: v[1], v: v[2], kv_stride: c };
            attention_backward(&rows, v[3], v[4], shape, self.scale, want)
        })?;
        let dev = q.device();
        let wrap = |v: Option<Vec<f32>>, like: &Tensor| {
            v.map(|v| Tensor::from_vec(v, like.shape(), dev)).transpose()
        };
        Ok((wrap(g.q, q)?, wrap(g.k, k)?, wrap(g.v, v)?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    /// Output and the three gradients equal candle's differentiation of the composite attention
    /// (heads split, matmuls, softmax), for self- and cross-attention shapes, with several
    /// query blocks (1100 queries over 1000 keys: 4 MiB of scores hold 1048 rows); untracked
    /// keys and values get no gradient.
    #[test]
    fn trained_attention_matches_the_differentiated_composite() {
        let dev = Device::Cpu;
        for (b, n, m, heads, d) in [(2, 40, 40, 4, 8), (1, 300, 77, 2, 8), (1, 1100, 1000, 2, 8)] {
            let var = |l: usize| {
                Var::from_tensor(&Tensor::randn(0f32, 1.0, (b, l, heads * d), &dev).unwrap()).unwrap()
            };
            let (q, k, v) = (var(n), var(m), var(m));
            let scale = 0.35f32;
            let op = TrainedAttention { heads, scale };
            let ours = q.as_tensor().apply_op3(k.as_tensor(), v.as_tensor(), op).unwrap();
            let split = |t: &Tensor, l: usize| {
                t.reshape((b, l, heads, d))
                    .unwrap()
                    .transpose(1, 2)
                    .unwrap()
                    .contiguous()
                    .unwrap()
                    .reshape((b * heads, l, d))
                    .unwrap()
            };
            let (qh, kh, vh) = (split(q.as_tensor(), n), split(k.as_tensor(), m), split(v.as_tensor(), m));
            let scores = (qh.matmul(&kh.t().unwrap()).unwrap() * scale as f64).unwrap();
            let o = candle_nn::ops::softmax(&scores, candle_core::D::Minus1).unwrap().matmul(&vh).unwrap();
            let theirs = o
                .reshape((b, heads, n, d))
                .unwrap()
                .transpose(1, 2)
                .unwrap()
                .contiguous()
                .unwrap()
                .reshape((b, n, heads * d))
                .unwrap();
            let diff = |a: &Tensor, c: &Tensor| {
                (a - c).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap()
            };
            assert!(diff(&ours, &theirs) < 1e-5, "forward");
            let probe = Tensor::randn(0f32, 1.0, (b, n, heads * d), &dev).unwrap();
            let loss = |y: &Tensor| (y * &probe).unwrap().sum_all().unwrap().backward().unwrap();
            let (ga, gb) = (loss(&ours), loss(&theirs));
            for (name, t) in [("q", q.as_tensor()), ("k", k.as_tensor()), ("v", v.as_tensor())] {
                let err = diff(ga.get(t).unwrap(), gb.get(t).unwrap());
                assert!(err < 1e-4, "{b}x{n}x{m}: {name} gradient off by {err}");
            }
            let (kf, vf) = (k.as_tensor().detach(), v.as_tensor().detach());
            let y = q.as_tensor().apply_op3(&kf, &vf, TrainedAttention { heads, scale }).unwrap();
            let g = loss(&y);
            assert!(g.get(q.as_tensor()).is_some() && g.get(&kf).is_none() && g.get(&vf).is_none());
        }
    }
}
