//! `y = x W^T + b` over the rows of any-rank input with one gemm accumulating onto the bias
//! (candle's path allocates a zeroed product, then adds the bias on one thread).

use super::{SendPtr, gemm_par, slice};
use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape};
use rayon::prelude::*;

/// The weight is given transposed and contiguous, `(in, out)`.
pub struct LinearOp;

fn run(x: &[f32], xl: &Layout, wt: &[f32], wl: &Layout, bias: Option<&[f32]>) -> Result<(CpuStorage, Shape)> {
    let (d_in, d_out) = wl.shape().dims2()?;
    let mut dims = xl.shape().dims().to_vec();
    if dims.last() != Some(&d_in) {
        candle_core::bail!("linear: input {:?} does not end in {d_in}", xl.shape());
    }
    let rows = x.len() / d_in.max(1);
    let mut out = vec![0f32; rows * d_out];
    if let Some(b) = bias {
        out.par_chunks_mut(d_out).for_each(|r| r.copy_from_slice(b));
    }
    matmul_acc(rows, d_in, d_out, x, wt, &mut out, bias.is_some());
    if let Some(last) = dims.last_mut() {
        *last = d_out;
    }
    Ok((CpuStorage::F32(out), Shape::from(dims)))
}

/// `out (rows x d_out) = [out +] x (rows x d_in) wt (d_in x d_out)`, all row-major, on gemm's
/// threads; `accumulate` keeps what `out` holds (a bias, a residual stream).
pub(crate) fn matmul_acc(
    rows: usize,
    d_in: usize,
    d_out: usize,
    x: &[f32],
    wt: &[f32],
    out: &mut [f32],
    accumulate: bool,
) {
    assert!(
        x.len() >= rows * d_in && wt.len() >= d_in * d_out && out.len() >= rows * d_out,
        "matmul: operands shorter than {rows}x{d_in} by {d_in}x{d_out}"
    );
    let o = SendPtr(out.as_mut_ptr());
    // SAFETY: out is rows x d_out row-major, x rows x d_in, wt d_in x d_out (checked above).
    unsafe {
        gemm::gemm(
            rows,
            d_out,
            d_in,
            o.get(),
            1,
            d_out as isize,
            accumulate,
            x.as_ptr(),
            1,
            d_in as isize,
            wt.as_ptr(),
            1,
            d_out as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm_par(),
        );
    }
}

impl CustomOp2 for LinearOp {
    fn name(&self) -> &'static str {
        "gpcr-linear"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        run(slice(xs, xl, "linear x")?, xl, slice(ws, wl, "linear weight")?, wl, None)
    }
}

impl CustomOp3 for LinearOp {
    fn name(&self) -> &'static str {
        "gpcr-linear-bias"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        run(
            slice(xs, xl, "linear x")?,
            xl,
            slice(ws, wl, "linear weight")?,
            wl,
            Some(slice(bs, bl, "linear bias")?),
        )
    }
}
