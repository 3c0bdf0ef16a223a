//! The backward of `kernels::attention` (fine-tuning): the scores and probabilities are
//! recomputed block by block, never kept, so the memory of training's attention is bounded like
//! its forward (candle's graph would keep heads x N x M probabilities per layer: 2 GiB for one
//! first-level self-attention on a 1024x512 canvas). Per (image, head), over blocks of query
//! rows: `P = softmax(scale Q K^T)`, `dV += P^T dO`, `dS = P * (dO V^T - rowsum(dO * O))`,
//! `dQ = scale dS K`, `dK += scale dS^T Q`.

use super::attention::Rows;
use super::math::softmax_unnormalised;
use rayon::prelude::*;

/// Scores per block, in floats (4 MiB), as the forward.
const SCORE_FLOATS: usize = 1 << 20;

/// Gradients of q, k and v, each in its input's `(B, rows, heads * d)` layout; `None` where not
/// asked for.
pub struct AttentionGrads {
    pub q: Option<Vec<f32>>,
    pub k: Option<Vec<f32>>,
    pub v: Option<Vec<f32>>,
}

/// Which gradients to compute.
#[derive(Clone, Copy)]
pub struct Wanted {
    pub q: bool,
    pub k: bool,
    pub v: bool,
}

/// Sizes: `b` images, `n` queries, `m` keys, `heads` of width `d`; rows `heads * d` wide.
#[derive(Clone, Copy)]
pub struct AttentionShape {
    pub b: usize,
    pub n: usize,
    pub m: usize,
    pub heads: usize,
    pub d: usize,
}

/// `dst (m x n) = beta * lhs . rhs [+ dst]`, operands by pointer and (column, row) strides, on
/// this thread.
///
/// # Safety
/// Every operand must hold the elements its strides address.
#[allow(clippy::too_many_arguments)]
unsafe fn gemm1(
    (m, n, k): (usize, usize, usize),
    dst: *mut f32,
    drs: usize,
    accumulate: bool,
    lhs: *const f32,
    (lcs, lrs): (usize, usize),
    rhs: *const f32,
    (rcs, rrs): (usize, usize),
    beta: f32,
) {
    // SAFETY: as the caller guarantees.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            drs as isize,
            accumulate,
            lhs,
            lcs as isize,
            lrs as isize,
            rhs,
            rcs as isize,
            rrs as isize,
            1.0,
            beta,
            false,
            false,
            false,
            gemm::Parallelism::None,
        )
    }
}

/// One (image, head)'s gradients: `dq (n x d)`, `dk`, `dv (m x d)`, each row-major and dense.
type HeadGrads = (Vec<f32>, Vec<f32>, Vec<f32>);

/// The gradients of `O = softmax(scale Q K^T) V` from `O`'s gradient `dout`, with `out` the
/// forward's output (both `(B, n, heads * d)`).
pub fn attention_backward(
    r: &Rows,
    out: &[f32],
    dout: &[f32],
    s: AttentionShape,
    scale: f32,
    want: Wanted,
) -> candle_core::Result<AttentionGrads> {
    let AttentionShape { b, n, m, heads, d } = s;
    let c = heads * d;
    let (qs, kvs) = (r.q_stride, r.kv_stride);
    if r.q.len() < b * n * qs || r.k.len() < b * m * kvs || r.v.len() < b * m * kvs {
        candle_core::bail!("attention backward: q, k or v shorter than their shapes");
    }
    if out.len() != b * n * c || dout.len() != b * n * c {
        candle_core::bail!("attention backward: output or gradient of the wrong length");
    }
    let rows = (SCORE_FLOATS / m.max(1)).clamp(1, n.max(1));
    let heads_grads: Vec<HeadGrads> = (0..b * heads)
        .into_par_iter()
        .map(|bh| {
            let (bi, h) = (bh / heads, bh % heads);
            let (mut dq, mut dk, mut dv) = (vec![0f32; n * d], vec![0f32; m * d], vec![0f32; m * d]);
            let mut p = vec![0f32; rows * m];
            let mut dp = vec![0f32; rows * m];
            let q0 = &r.q[bi * n * qs + h * d..];
            let k0 = &r.k[bi * m * kvs + h * d..];
            let v0 = &r.v[bi * m * kvs + h * d..];
            let o0 = &out[bi * n * c + h * d..];
            let g0 = &dout[bi * n * c + h * d..];
            let mut r0 = 0;
            while r0 < n {
                let nr = rows.min(n - r0);
                let (p, dp) = (&mut p[..nr * m], &mut dp[..nr * m]);
                // SAFETY (all gemms below): q/dO/O rows r0..r0+nr of this head are `qs`/`c`
                // apart from the offsets above, k/v rows 0..m `kvs` apart (lengths checked);
                // p, dp are nr x m, dq nr x d (from row r0), dk, dv m x d, all dense.
                unsafe {
                    // P (nr x m) = scale * Q K^T
                    gemm1(
                        (nr, m, d),
                        p.as_mut_ptr(),
                        m,
                        false,
                        q0[r0 * qs..].as_ptr(),
                        (1, qs),
                        k0.as_ptr(),
                        (kvs, 1),
                        scale,
                    );
                }
                for row in p.chunks_exact_mut(m) {
                    let inv = 1.0 / softmax_unnormalised(row);
                    row.iter_mut().for_each(|x| *x *= inv);
                }
                unsafe {
                    if want.v {
                        // dV (m x d) += P^T dO
                        gemm1(
                            (m, d, nr),
                            dv.as_mut_ptr(),
                            d,
                            true,
                            p.as_ptr(),
                            (m, 1),
                            g0[r0 * c..].as_ptr(),
                            (1, c),
                            1.0,
                        );
                    }
                    // dP (nr x m) = dO V^T
                    gemm1(
                        (nr, m, d),
                        dp.as_mut_ptr(),
                        m,
                        false,
                        g0[r0 * c..].as_ptr(),
                        (1, c),
                        v0.as_ptr(),
                        (kvs, 1),
                        1.0,
                    );
                }
                // dS = P * (dP - rowsum(dO * O)), in dp.
                for i in 0..nr {
                    let (o, g) = (&o0[(r0 + i) * c..(r0 + i) * c + d], &g0[(r0 + i) * c..(r0 + i) * c + d]);
                    let dot: f32 = o.iter().zip(g).map(|(a, b)| a * b).sum();
                    for (x, &pv) in dp[i * m..(i + 1) * m].iter_mut().zip(&p[i * m..(i + 1) * m]) {
                        *x = pv * (*x - dot);
                    }
                }
                unsafe {
                    if want.q {
                        // dQ rows (nr x d) = scale * dS K
                        gemm1(
                            (nr, d, m),
                            dq[r0 * d..].as_mut_ptr(),
                            d,
                            false,
                            dp.as_ptr(),
                            (1, m),
                            k0.as_ptr(),
                            (1, kvs),
                            scale,
                        );
                    }
                    if want.k {
                        // dK (m x d) += scale * dS^T Q
                        gemm1(
                            (m, d, nr),
                            dk.as_mut_ptr(),
                            d,
                            true,
                            dp.as_ptr(),
                            (m, 1),
                            q0[r0 * qs..].as_ptr(),
                            (1, qs),
                            scale,
                        );
                    }
                }
                r0 += nr;
            }
            (dq, dk, dv)
        })
        .collect();
    // Scatter each head's dense rows back into the (B, rows, heads * d) layouts.
    let scatter = |rows: usize, pick: &dyn Fn(&HeadGrads) -> &Vec<f32>| {
        let mut dst = vec![0f32; b * rows * c];
        for (bh, g) in heads_grads.iter().enumerate() {
            let (bi, h) = (bh / heads, bh % heads);
            for (i, src) in pick(g).chunks_exact(d).enumerate() {
                let at = (bi * rows + i) * c + h * d;
                dst[at..at + d].copy_from_slice(src);
            }
        }
        dst
    };
    Ok(AttentionGrads {
        q: want.q.then(|| scatter(n, &|g| &g.0)),
        k: want.k.then(|| scatter(m, &|g| &g.1)),
        v: want.v.then(|| scatter(m, &|g| &g.2)),
    })
}
