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

/// A trained linear layer's products on the untransposed weight `w` `(d_out, d_in)` row-major
/// (it is updated in place every step, so no transposed copy is kept): `x (rows x d_in)`.
pub struct TrainedShape {
    pub rows: usize,
    pub d_in: usize,
    pub d_out: usize,
}

/// One gemm `dst (m x n) = lhs (m x k) . rhs (k x n)`, each operand given by its pointer and
/// (column, row) strides, on gemm's threads.
///
/// # Safety
/// Every operand must hold the elements its strides address.
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_strided(
    (m, n, k): (usize, usize, usize),
    dst: *mut f32,
    (dcs, drs): (isize, isize),
    accumulate: bool,
    lhs: *const f32,
    (lcs, lrs): (isize, isize),
    rhs: *const f32,
    (rcs, rrs): (isize, isize),
) {
    // SAFETY: as the caller guarantees.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            dcs,
            drs,
            accumulate,
            lhs,
            lcs,
            lrs,
            rhs,
            rcs,
            rrs,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm_par(),
        )
    }
}

impl TrainedShape {
    /// That `a` holds `a_len` values (the first operand) and `w` the weight's.
    fn check(&self, a: usize, a_len: usize, w: usize, what: &str) -> Result<()> {
        if a != a_len || w != self.d_out * self.d_in {
            candle_core::bail!("{what}: operands do not match {}x{} by {}", self.rows, self.d_in, self.d_out);
        }
        Ok(())
    }

    /// `x W^T (+ b)`, `(rows, d_out)`.
    pub fn forward(&self, x: &[f32], w: &[f32], bias: Option<&[f32]>) -> Result<Vec<f32>> {
        self.check(x.len(), self.rows * self.d_in, w.len(), "linear")?;
        let TrainedShape { rows, d_in, d_out } = *self;
        let mut out = vec![0f32; rows * d_out];
        if let Some(b) = bias {
            out.par_chunks_mut(d_out).for_each(|r| r.copy_from_slice(b));
        }
        // SAFETY: out rows x d_out row-major; x rows x d_in row-major; W^T (d_in x d_out) read
        // from W (d_out x d_in) row-major: element (i, o) at o * d_in + i. Lengths checked.
        unsafe {
            gemm_strided(
                (rows, d_out, d_in),
                out.as_mut_ptr(),
                (1, d_out as isize),
                bias.is_some(),
                x.as_ptr(),
                (1, d_in as isize),
                w.as_ptr(),
                (d_in as isize, 1),
            );
        }
        Ok(out)
    }

    /// The input's gradient `g W` `(rows, d_in)` from the output's gradient `g (rows, d_out)`.
    pub fn input_gradient(&self, g: &[f32], w: &[f32]) -> Result<Vec<f32>> {
        let TrainedShape { rows, d_in, d_out } = *self;
        self.check(g.len(), rows * d_out, w.len(), "linear input gradient")?;
        let mut gx = vec![0f32; rows * d_in];
        // SAFETY: gx rows x d_in, g rows x d_out, W d_out x d_in, all row-major (checked).
        unsafe {
            gemm_strided(
                (rows, d_in, d_out),
                gx.as_mut_ptr(),
                (1, d_in as isize),
                false,
                g.as_ptr(),
                (1, d_out as isize),
                w.as_ptr(),
                (1, d_in as isize),
            );
        }
        Ok(gx)
    }

    /// The weight's gradient `g^T x` `(d_out, d_in)` and the bias's (column sums of `g`, added
    /// row by row in order).
    pub fn weight_gradients(&self, x: &[f32], g: &[f32]) -> Result<(Vec<f32>, Vec<f32>)> {
        let TrainedShape { rows, d_in, d_out } = *self;
        self.check(x.len(), rows * d_in, d_out * d_in, "linear weight gradient")?;
        self.check(g.len(), rows * d_out, d_out * d_in, "linear weight gradient")?;
        let mut gw = vec![0f32; d_out * d_in];
        // SAFETY: gw d_out x d_in row-major; g^T (d_out x rows) read from g (rows x d_out):
        // element (o, r) at r * d_out + o; x rows x d_in row-major (checked).
        unsafe {
            gemm_strided(
                (d_out, d_in, rows),
                gw.as_mut_ptr(),
                (1, d_in as isize),
                false,
                g.as_ptr(),
                (d_out as isize, 1),
                x.as_ptr(),
                (1, d_in as isize),
            );
        }
        let mut gb = vec![0f32; d_out];
        for row in g.chunks(d_out) {
            gb.iter_mut().zip(row).for_each(|(s, v)| *s += v);
        }
        Ok((gw, gb))
    }
}
