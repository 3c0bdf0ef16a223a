//! The two gradients of `kernels::conv`'s convolution (fine-tuning), on the same im2col tiles and
//! gemm. The weight's: `grad . im2col(x)^T`. The input's: `W^T . grad` into an im2col-shaped
//! block, then col2im (every block entry added back to the input position it was copied from),
//! which reads the weight in place: no flipped copy of it (for SD 1.5's up blocks that copy was
//! a strided pass over gigabytes every step) and any stride or padding.

use super::conv::{COL, Conv2dOp, im2col, tile_for};
use super::{SendPtr, gemm_par};
use candle_core::Result;
use rayon::prelude::*;

impl Conv2dOp {
    /// The weight gradient of this convolution, `(c_out, c_in * kh * kw)` row-major: for each
    /// image and tile of output positions, `grad[:, tile] . im2col(x)[:, tile]^T` accumulated by
    /// one gemm (the same im2col and tiling as the forward). `x` is `(b, c_in, h, w)`, `grad`
    /// `(b, c_out, oh, ow)`, both contiguous.
    pub fn weight_gradient(
        &self,
        x: &[f32],
        (b, c_in, h, wd): (usize, usize, usize, usize),
        grad: &[f32],
        (c_out, kh, kw): (usize, usize, usize),
    ) -> Result<Vec<f32>> {
        let (s, p) = (self.stride, self.padding);
        let (oh, ow) = self.output_size((h, wd), (kh, kw))?;
        let (npos, k) = (oh * ow, c_in * kh * kw);
        if x.len() != b * c_in * h * wd || grad.len() != b * c_out * npos {
            candle_core::bail!("conv weight gradient: input or gradient length does not match its shape");
        }
        let direct = kh == 1 && kw == 1 && s == 1 && p == 0;
        let tile = tile_for(k, npos, direct);
        let mut gw = vec![0f32; c_out * k];
        COL.with_borrow_mut(|col| {
            if !direct && col.len() < k * tile {
                col.resize(k * tile, 0.0);
            }
            for bi in 0..b {
                let xb = &x[bi * c_in * h * wd..(bi + 1) * c_in * h * wd];
                let gb = &grad[bi * c_out * npos..(bi + 1) * c_out * npos];
                let mut t0 = 0;
                while t0 < npos {
                    let tl = tile.min(npos - t0);
                    // The im2col block: k rows, `cols` apart (a direct 1x1 reads the image).
                    let (rhs, cols): (&[f32], usize) = if direct {
                        (xb, npos)
                    } else {
                        im2col(xb, &mut col[..k * tl], (c_in, h, wd), (kh, kw, s, p), (ow, t0, tl));
                        (&col[..k * tl], tl)
                    };
                    let first = if direct { t0 } else { 0 };
                    // SAFETY: dst is gw (c_out x k, row-major); lhs the tile of grad (c_out x tl,
                    // rows npos apart, from column t0); rhs the block transposed (tl x k: element
                    // (t, r) at r * cols + first + t), all in range.
                    unsafe {
                        gemm::gemm(
                            c_out,
                            k,
                            tl,
                            gw.as_mut_ptr(),
                            1,
                            k as isize,
                            true,
                            gb.as_ptr().add(t0),
                            1,
                            npos as isize,
                            rhs.as_ptr().add(first),
                            cols as isize,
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
                }
            }
        });
        Ok(gw)
    }

    /// The input gradient of this convolution, `(b, c_in, h, w)`: for each image and tile of
    /// output positions, the block `W^T . grad[:, tile]` (`k` rows, one per `(in, ky, kx)` as in
    /// im2col) added back onto the input positions its entries were copied from. `w` is
    /// `(c_out, c_in, kh, kw)`, `grad` `(b, c_out, oh, ow)`, both contiguous.
    pub fn input_gradient(
        &self,
        grad: &[f32],
        w: &[f32],
        (b, c_in, h, wd): (usize, usize, usize, usize),
        (c_out, kh, kw): (usize, usize, usize),
    ) -> Result<Vec<f32>> {
        let (s, p) = (self.stride, self.padding);
        let (oh, ow) = self.output_size((h, wd), (kh, kw))?;
        let (npos, k) = (oh * ow, c_in * kh * kw);
        if w.len() != c_out * k || grad.len() != b * c_out * npos {
            candle_core::bail!("conv input gradient: weight or gradient length does not match its shape");
        }
        let direct = kh == 1 && kw == 1 && s == 1 && p == 0;
        let tile = tile_for(k, npos, direct);
        let mut gx = vec![0f32; b * c_in * h * wd];
        COL.with_borrow_mut(|col| {
            if !direct && col.len() < k * tile {
                col.resize(k * tile, 0.0);
            }
            for bi in 0..b {
                let gb = &grad[bi * c_out * npos..(bi + 1) * c_out * npos];
                let xb = &mut gx[bi * c_in * h * wd..(bi + 1) * c_in * h * wd];
                let mut t0 = 0;
                while t0 < npos {
                    let tl = tile.min(npos - t0);
                    // A direct 1x1 writes the image's gradient itself (one tile: all positions).
                    let (dst, cols) = if direct {
                        (SendPtr(xb.as_mut_ptr()), npos)
                    } else {
                        (SendPtr(col.as_mut_ptr()), tl)
                    };
                    // SAFETY: dst (k x tl, row-major, rows `cols` apart) lies inside `col` (at least
                    // k * tile long) or is the image's gradient (k = c_in rows of npos); lhs is W^T
                    // (k x c_out: element (r, o) at o * k + r); rhs the tile of grad (c_out x tl,
                    // rows npos apart, from column t0).
                    unsafe {
                        gemm::gemm(
                            k,
                            tl,
                            c_out,
                            dst.get(),
                            1,
                            cols as isize,
                            false,
                            w.as_ptr(),
                            k as isize,
                            1,
                            gb.as_ptr().add(t0),
                            1,
                            npos as isize,
                            0.0,
                            1.0,
                            false,
                            false,
                            false,
                            gemm_par(),
                        );
                    }
                    if !direct {
                        col2im_add(&col[..k * tl], xb, (h, wd), (kh, kw, s, p), (ow, t0, tl));
                    }
                    t0 += tl;
                }
            }
        });
        Ok(gx)
    }

    /// `(oh, ow)` for an `(h, w)` input and a `(kh, kw)` kernel, or an error when it does not fit.
    fn output_size(&self, (h, wd): (usize, usize), (kh, kw): (usize, usize)) -> Result<(usize, usize)> {
        let (s, p) = (self.stride, self.padding);
        if h + 2 * p < kh || wd + 2 * p < kw {
            candle_core::bail!("conv: {h}x{wd} input too small for a {kh}x{kw} kernel");
        }
        Ok(((h + 2 * p - kh) / s + 1, (wd + 2 * p - kw) / s + 1))
    }
}

/// The adjoint of `conv::im2col`: add every entry of `col` (k rows x `tl` columns, output
/// positions `t0..t0+tl`) onto the input position im2col copied it from; padding entries are
/// dropped. One parallel task per input channel: its `kh * kw` rows touch its plane only.
fn col2im_add(
    col: &[f32],
    x: &mut [f32],
    (h, w): (usize, usize),
    (kh, kw, s, p): (usize, usize, usize, usize),
    (ow, t0, tl): (usize, usize, usize),
) {
    let kk = kh * kw;
    x.par_chunks_mut(h * w).zip(col.par_chunks(kk * tl)).for_each(|(plane, rows)| {
        for (r, src) in rows.chunks(tl).enumerate() {
            let (ky, kx) = (r / kw, r % kw);
            let mut j = 0;
            while j < tl {
                let pos = t0 + j;
                let (oy, ox0) = (pos / ow, pos % ow);
                let run = (ow - ox0).min(tl - j);
                let seg = &src[j..j + run];
                let iy = (oy * s + ky) as isize - p as isize;
                if iy >= 0 && iy < h as isize {
                    let row = &mut plane[iy as usize * w..(iy as usize + 1) * w];
                    if s == 1 {
                        // Stride 1: the valid part of the run is one contiguous slice of the row.
                        let shift = kx as isize - p as isize;
                        let lo = (-shift).clamp(ox0 as isize, (ox0 + run) as isize) as usize;
                        let hi = (w as isize - shift).clamp(lo as isize, (ox0 + run) as isize) as usize;
                        let (a, b) = ((lo as isize + shift) as usize, (hi as isize + shift) as usize);
                        for (d, v) in row[a..b].iter_mut().zip(&seg[lo - ox0..hi - ox0]) {
                            *d += v;
                        }
                    } else {
                        for (o, v) in seg.iter().enumerate() {
                            let ix = ((ox0 + o) * s + kx) as isize - p as isize;
                            if ix >= 0 && (ix as usize) < w {
                                row[ix as usize] += v;
                            }
                        }
                    }
                }
                j += run;
            }
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Tensor, Var};

    /// Both gradients equal candle's own `conv2d` backward, at strides 1 and 2, with and without
    /// padding, for 3x3 and 1x1 kernels, with tiles smaller than the image (a tall input with
    /// many channels makes `tile_for` split it) and a batch of two. Square at stride 2: candle's
    /// own backward takes one output padding for both axes.
    #[test]
    fn gradients_match_candles_conv2d_backward() {
        let dev = Device::Cpu;
        for (c_in, c_out, k, s, p, h, w) in [
            (5, 7, 3, 1, 1, 9, 6),
            (4, 6, 3, 2, 1, 8, 8),
            (3, 4, 3, 2, 0, 9, 9),
            (6, 5, 1, 1, 0, 4, 5),
            (4, 3, 1, 2, 0, 7, 7),
            (3000, 2, 3, 1, 1, 31, 17),
        ] {
            let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (2, c_in, h, w), &dev).unwrap()).unwrap();
            let wt = Var::from_tensor(&Tensor::randn(0f32, 0.3, (c_out, c_in, k, k), &dev).unwrap()).unwrap();
            let y = x.as_tensor().conv2d(wt.as_tensor(), p, s, 1, 1).unwrap();
            let probe = Tensor::randn(0f32, 1.0, y.dims(), &dev).unwrap();
            let grads = (y * &probe).unwrap().sum_all().unwrap().backward().unwrap();
            let op = Conv2dOp { stride: s, padding: p };
            let (xv, wv, gv) = (
                x.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                wt.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                probe.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            );
            let gx = op.input_gradient(&gv, &wv, (2, c_in, h, w), (c_out, k, k)).unwrap();
            let gw = op.weight_gradient(&xv, (2, c_in, h, w), &gv, (c_out, k, k)).unwrap();
            for (name, ours, v) in [("input", gx, x.as_tensor()), ("weight", gw, wt.as_tensor())] {
                let theirs = grads.get(v).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
                assert_eq!(ours.len(), theirs.len());
                let err = ours.iter().zip(&theirs).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
                assert!(err < 1e-3, "{c_in}->{c_out} k{k} s{s} p{p}: {name} gradient off by {err}");
            }
        }
    }
}
