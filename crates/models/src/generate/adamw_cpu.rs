//! AdamW's per-variable arithmetic in place on the CPU: one pass over each tensor instead of the
//! fifteen weight-sized temporaries the composite tensor ops allocate (and the kernel zeroes) for
//! every variable every step. Measured on SD 1.5 shapes at a 128x64 canvas: page clearing and
//! faults were a quarter of a training step's CPU time, matrix products 5 %. Each pass runs on
//! all threads in fixed-size chunks (the same result for any thread count): SD 1.5's ControlNet
//! has 361 M parameters, a single-threaded pass over them takes a tenth of a second.

use candle_core::{CpuStorage, InplaceOp1, InplaceOp2, InplaceOp3, Layout, Result, Storage, Tensor};
use rayon::prelude::*;

/// Values per parallel task: large enough to amortise the task, small enough to balance.
const CHUNK: usize = 1 << 16;

/// Whether the in-place path applies: f32 tensors on the CPU, contiguous.
pub fn applies(ts: &[&Tensor]) -> bool {
    ts.iter().all(|t| t.device().is_cpu() && t.dtype() == candle_core::DType::F32 && t.is_contiguous())
}

fn slice<'a>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [f32]> {
    match (s, l.contiguous_offsets()) {
        (CpuStorage::F32(v), Some((a, b))) => Ok(&v[a..b]),
        _ => candle_core::bail!("in-place AdamW wants contiguous f32 tensors"),
    }
}

fn slice_mut<'a>(s: &'a mut CpuStorage, l: &Layout) -> Result<&'a mut [f32]> {
    match (s, l.contiguous_offsets()) {
        (CpuStorage::F32(v), Some((a, b))) => Ok(&mut v[a..b]),
        _ => candle_core::bail!("in-place AdamW wants contiguous f32 tensors"),
    }
}

/// A moment `m <- beta m + (1 - beta) g` (or `g^2` for the second), in the composite ops'
/// order of operations, of the gradient scaled by `grad_scale` first (gradient clipping's
/// factor, applied here rather than in a pass of its own over the gradients).
pub struct Moment {
    pub beta: f64,
    pub square: bool,
    pub grad_scale: f32,
}

impl InplaceOp2 for Moment {
    fn name(&self) -> &'static str {
        "gpcr-adamw-moment"
    }

    fn cpu_fwd(&self, s1: &mut CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<()> {
        let g = slice(s2, l2)?;
        let m = slice_mut(s1, l1)?;
        if m.len() != g.len() {
            candle_core::bail!("moment of {} values, gradient of {}", m.len(), g.len());
        }
        let (keep, take, k) = (self.beta as f32, (1.0 - self.beta) as f32, self.grad_scale);
        m.par_chunks_mut(CHUNK).zip(g.par_chunks(CHUNK)).for_each(|(m, g)| {
            for (m, &g) in m.iter_mut().zip(g) {
                let g = g * k;
                let g = if self.square { g * g } else { g };
                *m = *m * keep + g * take;
            }
        });
        Ok(())
    }
}

/// The parameter step `p <- p (1 - lr wd) - lr (m / c1) / (sqrt(v / c2) + eps)`.
pub struct Step {
    pub lr: f64,
    pub weight_decay: f64,
    /// Bias corrections `1 - beta^t`.
    pub c1: f64,
    pub c2: f64,
    pub eps: f64,
}

impl InplaceOp3 for Step {
    fn name(&self) -> &'static str {
        "gpcr-adamw-step"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<()> {
        let (m, v) = (slice(s2, l2)?, slice(s3, l3)?);
        let p = slice_mut(s1, l1)?;
        if p.len() != m.len() || p.len() != v.len() {
            candle_core::bail!("parameter of {} values, moments of {} and {}", p.len(), m.len(), v.len());
        }
        let decay = (1.0 - self.lr * self.weight_decay) as f32;
        let (r1, r2) = ((1.0 / self.c1) as f32, (1.0 / self.c2) as f32);
        let (lr, eps) = (self.lr as f32, self.eps as f32);
        p.par_chunks_mut(CHUNK).zip(m.par_chunks(CHUNK)).zip(v.par_chunks(CHUNK)).for_each(|((p, m), v)| {
            for ((p, &m), &v) in p.iter_mut().zip(m).zip(v) {
                let step = (m * r1) / ((v * r2).sqrt() + eps);
                *p = *p * decay - step * lr;
            }
        });
        Ok(())
    }
}

/// `g <- k g`: gradient clipping.
pub struct Scale(pub f64);

impl InplaceOp1 for Scale {
    fn name(&self) -> &'static str {
        "gpcr-scale"
    }

    fn cpu_fwd(&self, s: &mut CpuStorage, l: &Layout) -> Result<()> {
        let k = self.0 as f32;
        slice_mut(s, l)?.par_chunks_mut(CHUNK).for_each(|c| c.iter_mut().for_each(|x| *x *= k));
        Ok(())
    }
}

/// The sum of squares of a contiguous f32 CPU tensor, accumulated in f64: per chunk in eight
/// lanes (so it vectorises), the chunks' sums added in order (the same for any thread count).
pub fn sum_of_squares(t: &Tensor) -> Result<f64> {
    let (s, l) = t.storage_and_layout();
    let Storage::Cpu(c) = &*s else { candle_core::bail!("sum of squares wants an f32 CPU tensor") };
    let partial: Vec<f64> = slice(c, l)?.par_chunks(CHUNK).map(chunk_sum_of_squares).collect();
    Ok(partial.iter().sum())
}

fn chunk_sum_of_squares(x: &[f32]) -> f64 {
    let mut lanes = [0f64; 8];
    let blocks = x.chunks_exact(8);
    let tail: f64 = blocks.remainder().iter().map(|&v| (v as f64) * (v as f64)).sum();
    for b in blocks {
        for (acc, &v) in lanes.iter_mut().zip(b) {
            *acc += (v as f64) * (v as f64);
        }
    }
    lanes.iter().sum::<f64>() + tail
}
