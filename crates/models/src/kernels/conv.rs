//! 2-D convolution as im2col + one gemm per tile of output positions, bias fused.
//!
//! PyTorch's weight layout `(out, in, kh, kw)` already is the `(out, in*kh*kw)` matrix the gemm
//! wants, so weights are used in place. The im2col rows are `(in, ky, kx)`: each row is a shifted
//! copy of one input plane, filled in parallel with plain slice copies. Output positions are
//! tiled so the im2col buffer stays under `COL_BUDGET` bytes whatever the canvas size. The gemm
//! accumulates onto the bias the output was filled with (read_dst), so there is no second pass.

use super::{SendPtr, gemm_par, slice};
use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape};
use rayon::prelude::*;

const COL_BUDGET: usize = 32 << 20;

pub struct Conv2dOp {
    pub stride: usize,
    pub padding: usize,
}

impl CustomOp3 for Conv2dOp {
    fn name(&self) -> &'static str {
        "gpcr-conv2d"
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
        let (x, w, bias) =
            (slice(xs, xl, "conv x")?, slice(ws, wl, "conv weight")?, slice(bs, bl, "conv bias")?);
        let (b, c_in, h, wd) = xl.shape().dims4()?;
        let (c_out, c_in_w, kh, kw) = wl.shape().dims4()?;
        if c_in != c_in_w || bias.len() != c_out {
            candle_core::bail!("conv: input has {c_in} channels, weight {c_in_w}, bias {}", bias.len());
        }
        let (out, oh, ow) = self.run(x, (b, c_in, h, wd), w, (c_out, kh, kw), bias)?;
        Ok((CpuStorage::F32(out), Shape::from((b, c_out, oh, ow))))
    }
}

/// Output positions per gemm: all of them for a direct 1x1 (no im2col buffer), else as many
/// as keep a `k`-row im2col block under `COL_BUDGET`.
pub(super) fn tile_for(k: usize, npos: usize, direct: bool) -> usize {
    if direct { npos } else { (COL_BUDGET / (4 * k)).clamp(64, npos.max(64)).min(npos) }
}

thread_local! {
    /// The im2col buffer, kept per thread between calls (at most `COL_BUDGET` bytes): a fresh
    /// 32 MiB allocation per convolution costs page faults every time.
    pub(super) static COL: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Sizes of one convolution call.
#[derive(Clone, Copy)]
struct Geometry {
    b: usize,
    c_in: usize,
    h: usize,
    w: usize,
    c_out: usize,
    kh: usize,
    kw: usize,
    ow: usize,
    npos: usize,
    /// Rows of the im2col matrix: c_in * kh * kw.
    k: usize,
    /// Output positions per gemm.
    tile: usize,
    /// 1x1, stride 1, no padding: the input itself is the im2col matrix.
    direct: bool,
    /// Transposed gemm roles (see `run_oriented`).
    tall: bool,
}

impl Conv2dOp {
    /// The convolution on plain slices: `x` is `(b, c_in, h, w)`, `w` `(c_out, c_in, kh, kw)`,
    /// both contiguous; returns the `(b, c_out, oh, ow)` output and its spatial size.
    pub fn run(
        &self,
        x: &[f32],
        xs: (usize, usize, usize, usize),
        w: &[f32],
        ws: (usize, usize, usize),
        bias: &[f32],
    ) -> Result<(Vec<f32>, usize, usize)> {
        self.run_oriented(x, xs, w, ws, bias, false)
    }

    /// [`Conv2dOp::run`] with the gemm's roles chosen: `tall` computes the transposed product
    /// (positions x outputs), which suits gemm's kernels far better when there are few output
    /// channels (the 8-64 of the small feature nets) and many positions.
    pub fn run_oriented(
        &self,
        x: &[f32],
        (b, c_in, h, wd): (usize, usize, usize, usize),
        w: &[f32],
        (c_out, kh, kw): (usize, usize, usize),
        bias: &[f32],
        tall: bool,
    ) -> Result<(Vec<f32>, usize, usize)> {
        let (s, p) = (self.stride, self.padding);
        if x.len() != b * c_in * h * wd || w.len() != c_out * c_in * kh * kw {
            candle_core::bail!("conv: input or weight length does not match its shape");
        }
        if h + 2 * p < kh || wd + 2 * p < kw {
            candle_core::bail!("conv: {h}x{wd} input too small for a {kh}x{kw} kernel");
        }
        let (oh, ow) = ((h + 2 * p - kh) / s + 1, (wd + 2 * p - kw) / s + 1);
        let npos = oh * ow;
        let k = c_in * kh * kw;
        let mut out = vec![0f32; b * c_out * npos];
        out.par_chunks_mut(npos).enumerate().for_each(|(i, row)| row.fill(bias[i % c_out]));
        let direct = kh == 1 && kw == 1 && s == 1 && p == 0;
        let tile = tile_for(k, npos, direct);
        let g = Geometry { b, c_in, h, w: wd, c_out, kh, kw, ow, npos, k, tile, direct, tall };
        COL.with_borrow_mut(|col| {
            if col.len() < k * tile {
                col.resize(k * tile, 0.0);
            }
            self.images(x, w, &mut out, col, &g)
        });
        Ok((out, oh, ow))
    }

    /// Every image of the batch, tile by tile, onto `out` (already holding the bias).
    fn images(&self, x: &[f32], w: &[f32], out: &mut [f32], col: &mut [f32], g: &Geometry) {
        let (s, p) = (self.stride, self.padding);
        let Geometry { b, c_in, h, w: wd, c_out, kh, kw, ow, npos, k, tile, direct, tall } = *g;
        for bi in 0..b {
            let xb = &x[bi * c_in * h * wd..(bi + 1) * c_in * h * wd];
            let ob = SendPtr(out[bi * c_out * npos..].as_mut_ptr());
            let mut t0 = 0;
            while t0 < npos {
                let tl = tile.min(npos - t0);
                let rhs: &[f32] = if direct {
                    xb
                } else {
                    im2col(xb, &mut col[..k * tl], (c_in, h, wd), (kh, kw, s, p), (ow, t0, tl));
                    &col[..k * tl]
                };
                // SAFETY: as below, with the same memory read through transposed strides:
                // dst (tl x c_out) column-major, lhs = rhs^T below (tl x k), rhs = w^T (k x c_out).
                if tall {
                    unsafe {
                        gemm::gemm(
                            tl,
                            c_out,
                            k,
                            ob.0.add(t0),
                            npos as isize,
                            1,
                            true,
                            rhs.as_ptr(),
                            tl as isize,
                            1,
                            w.as_ptr(),
                            k as isize,
                            1,
                            1.0,
                            1.0,
                            false,
                            false,
                            false,
                            gemm_par(),
                        );
                    }
                    t0 += tl;
                    continue;
                }
                // SAFETY: dst rows are `npos` apart inside `out` (c_out rows of this image), tile
                // columns t0..t0+tl are in range; lhs is (c_out x k) row-major, rhs (k x tl).
                unsafe {
                    gemm::gemm(
                        c_out,
                        tl,
                        k,
                        ob.0.add(t0),
                        1,
                        npos as isize,
                        true,
                        w.as_ptr(),
                        1,
                        k as isize,
                        rhs.as_ptr(),
                        1,
                        tl as isize,
                        1.0,
                        1.0,
                        false,
                        false,
                        false,
                        gemm_par(),
                    );
                }
                t0 += tl;
            }
        }
    }
}

/// Fill `col` (k rows x `tl` columns) for output positions `t0..t0+tl` of one image.
pub(super) fn im2col(
    x: &[f32],
    col: &mut [f32],
    (_c_in, h, w): (usize, usize, usize),
    (kh, kw, s, p): (usize, usize, usize, usize),
    (ow, t0, tl): (usize, usize, usize),
) {
    col.par_chunks_mut(tl).enumerate().for_each(|(r, dst)| {
        let (ci, ky, kx) = (r / (kh * kw), (r / kw) % kh, r % kw);
        let plane = &x[ci * h * w..(ci + 1) * h * w];
        let mut j = 0;
        while j < tl {
            let pos = t0 + j;
            let (oy, ox0) = (pos / ow, pos % ow);
            let run = (ow - ox0).min(tl - j);
            let seg = &mut dst[j..j + run];
            let iy = (oy * s + ky) as isize - p as isize;
            if iy < 0 || iy >= h as isize {
                seg.fill(0.0);
            } else if s == 1 {
                // Stride 1: one contiguous copy of the valid part of the input row.
                let row = &plane[iy as usize * w..(iy as usize + 1) * w];
                let shift = kx as isize - p as isize;
                let lo = (-shift).clamp(ox0 as isize, (ox0 + run) as isize) as usize;
                let hi = (w as isize - shift).clamp(lo as isize, (ox0 + run) as isize) as usize;
                seg[..lo - ox0].fill(0.0);
                seg[hi - ox0..].fill(0.0);
                let (a, b) = ((lo as isize + shift) as usize, (hi as isize + shift) as usize);
                seg[lo - ox0..hi - ox0].copy_from_slice(&row[a..b]);
            } else {
                let row = &plane[iy as usize * w..(iy as usize + 1) * w];
                for (o, v) in seg.iter_mut().enumerate() {
                    let ix = ((ox0 + o) * s + kx) as isize - p as isize;
                    *v = if ix >= 0 && (ix as usize) < w { row[ix as usize] } else { 0.0 };
                }
            }
            j += run;
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Tensor};

    #[test]
    fn matches_candle_conv() {
        let dev = Device::Cpu;
        for (c_in, c_out, k, s, p, h, w) in
            [(5, 7, 3, 1, 1, 9, 6), (4, 6, 3, 2, 1, 8, 7), (3, 4, 3, 2, 0, 9, 9), (6, 5, 1, 1, 0, 4, 5)]
        {
            let x = Tensor::randn(0f32, 1.0, (2, c_in, h, w), &dev).unwrap();
            let wt = Tensor::randn(0f32, 1.0, (c_out, c_in, k, k), &dev).unwrap();
            let b = Tensor::randn(0f32, 1.0, c_out, &dev).unwrap();
            let ours = x.apply_op3_no_bwd(&wt, &b, &Conv2dOp { stride: s, padding: p }).unwrap();
            let theirs = x
                .conv2d(&wt, p, s, 1, 1)
                .unwrap()
                .broadcast_add(&b.reshape((1, c_out, 1, 1)).unwrap())
                .unwrap();
            assert_eq!(ours.dims(), theirs.dims());
            let err = (ours - theirs).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(err < 1e-4, "{c_in}->{c_out} k{k} s{s} p{p}: {err}");
        }
    }
}
