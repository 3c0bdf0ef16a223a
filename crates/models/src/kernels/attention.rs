//! Fused multi-head attention on the CPU, reading q/k/v in their projection layout
//! `(B, N, heads * d)` (no head split/merge copies) and writing the output in the same layout.
//!
//! Work is cut into (batch, head, block of query rows) tasks run in parallel; each task keeps
//! its `rows x M` scores in a thread-local buffer of a few MiB (so memory is bounded
//! whatever the canvas: this is the chunked attention the coupled canvas needs), computes
//! `S = scale * Q K^T` with gemm, `exp(S - max)` in place, `O = P V` with gemm straight into
//! the output, then divides each output row by its softmax sum.

use super::math::softmax_unnormalised;
use super::{SendPtr, slice};
use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape};
use rayon::prelude::*;

/// Scores kept per task, in floats (4 MiB). Smaller blocks fit L2 better but make gemm's
/// panels too thin: at 8192 keys, 32-row blocks ran 1.5x slower than 128-row ones here.
const SCORE_FLOATS: usize = 1 << 20;

pub struct AttentionOp {
    pub heads: usize,
    pub scale: f32,
}

impl CustomOp3 for AttentionOp {
    fn name(&self) -> &'static str {
        "gpcr-attention"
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
        let (q, k, v) =
            (slice(qs, ql, "attention q")?, slice(ks, kl, "attention k")?, slice(vs, vl, "attention v")?);
        let (b, n, c) = ql.shape().dims3()?;
        let (bk, m, ck) = kl.shape().dims3()?;
        if bk != b || ck != c || vl.shape().dims3()? != (b, m, c) || c % self.heads != 0 {
            candle_core::bail!(
                "attention: q {:?}, k {:?}, v {:?}, {} heads",
                ql.shape(),
                kl.shape(),
                vl.shape(),
                self.heads
            );
        }
        let (heads, d) = (self.heads, c / self.heads);
        crate::generate::profile::flops(crate::generate::profile::Op::Attention, 4 * (b * n * m * c) as u64);
        let mut out = vec![0f32; b * n * c];
        let rows = Rows { q, q_stride: c, k, v, kv_stride: c };
        attend(&rows, b, n, m, heads, d, self.scale, &mut out, c);
        Ok((CpuStorage::F32(out), Shape::from((b, n, c))))
    }
}

/// Query rows `q_stride` floats apart, key and value rows `kv_stride` apart, each row holding the
/// heads side by side from its first float: `(B, N, heads * d)` tensors have strides
/// `heads * d`; a fused `[q | k | v]` projection output has `3 * heads * d` with `k` and `v`
/// starting `heads * d` and `2 * heads * d` floats in.
pub struct Rows<'a> {
    pub q: &'a [f32],
    pub q_stride: usize,
    pub k: &'a [f32],
    pub v: &'a [f32],
    pub kv_stride: usize,
}

/// Multi-head attention of `b` images, `n` queries over `m` keys each, written to `out` (rows
/// `os` floats apart, heads side by side like the inputs).
#[allow(clippy::too_many_arguments)]
pub(crate) fn attend(
    r: &Rows,
    b: usize,
    n: usize,
    m: usize,
    heads: usize,
    d: usize,
    scale: f32,
    out: &mut [f32],
    os: usize,
) {
    let (qs, kvs) = (r.q_stride, r.kv_stride);
    let last = |rows: usize, stride: usize| (rows.max(1) - 1) * stride + heads * d;
    assert!(
        r.q.len() >= last(b * n, qs)
            && r.k.len() >= last(b * m, kvs)
            && r.v.len() >= last(b * m, kvs)
            && out.len() >= last(b * n, os)
            && heads * d <= qs.min(kvs).min(os),
        "attention: rows shorter than their strides say"
    );
    if b * n * m == 0 {
        return;
    }
    let rows = (SCORE_FLOATS / m.max(1)).clamp(1, n.max(1));
    let blocks = n.div_ceil(rows);
    let optr = SendPtr(out.as_mut_ptr());
    (0..b * heads * blocks).into_par_iter().for_each_init(
        || vec![0f32; rows * m],
        |scores, task| {
            let (bh, blk) = (task / blocks, task % blocks);
            let (bi, h) = (bh / heads, bh % heads);
            let r0 = blk * rows;
            let nr = rows.min(n - r0);
            let s = &mut scores[..nr * m];
            let qp = r.q[(bi * n + r0) * qs + h * d..].as_ptr();
            let kp = r.k[bi * m * kvs + h * d..].as_ptr();
            let vp = r.v[bi * m * kvs + h * d..].as_ptr();
            // SAFETY: q rows r0..r0+nr of image bi, head h, are `qs` apart; k/v rows 0..m
            // `kvs` apart (bounds checked above); the output block (rows r0..r0+nr, columns h*d..h*d+d of image bi)
            // belongs to this task only.
            let op = unsafe { optr.get().add((bi * n + r0) * os + h * d) };
            unsafe {
                // S (nr x m) = scale * Q (nr x d) K^T (d x m)
                gemm::gemm(
                    nr,
                    m,
                    d,
                    s.as_mut_ptr(),
                    1,
                    m as isize,
                    false,
                    qp,
                    1,
                    qs as isize,
                    kp,
                    kvs as isize,
                    1,
                    0.0,
                    scale,
                    false,
                    false,
                    false,
                    gemm::Parallelism::None,
                );
            }
            let inv: Vec<f32> = s.chunks_exact_mut(m).map(|row| 1.0 / softmax_unnormalised(row)).collect();
            unsafe {
                // O (nr x d) = P (nr x m) V (m x d), written into the (B, N, C) output.
                gemm::gemm(
                    nr,
                    d,
                    m,
                    op,
                    1,
                    os as isize,
                    false,
                    s.as_ptr(),
                    1,
                    m as isize,
                    vp,
                    1,
                    kvs as isize,
                    0.0,
                    1.0,
                    false,
                    false,
                    false,
                    gemm::Parallelism::None,
                );
                for (i, f) in inv.iter().enumerate() {
                    let row = std::slice::from_raw_parts_mut(op.add(i * os), d);
                    for x in row {
                        *x *= f;
                    }
                }
            }
        },
    );
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{D, Device, Tensor};

    #[test]
    fn matches_plain_attention() {
        let dev = Device::Cpu;
        let (b, n, m, heads, d) = (2, 300, 77, 4, 8);
        let q = Tensor::randn(0f32, 1.0, (b, n, heads * d), &dev).unwrap();
        let k = Tensor::randn(0f32, 1.0, (b, m, heads * d), &dev).unwrap();
        let v = Tensor::randn(0f32, 1.0, (b, m, heads * d), &dev).unwrap();
        let ours = q.apply_op3_no_bwd(&k, &v, &AttentionOp { heads, scale: 0.3 }).unwrap();
        let split = |t: &Tensor, l: usize| {
            t.reshape((b, l, heads, d)).unwrap().transpose(1, 2).unwrap().contiguous().unwrap()
        };
        let (qh, kh, vh) = (split(&q, n), split(&k, m), split(&v, m));
        let s = (qh.matmul(&kh.t().unwrap()).unwrap() * 0.3).unwrap();
        let o = candle_nn::ops::softmax(&s, D::Minus1).unwrap().matmul(&vh).unwrap();
        let want = o.transpose(1, 2).unwrap().contiguous().unwrap().reshape((b, n, heads * d)).unwrap();
        let err = (ours - want).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(err < 1e-5, "max abs error {err}");
    }
}
