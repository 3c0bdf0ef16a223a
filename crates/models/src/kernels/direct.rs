//! Direct 3x3 convolution (stride 1 or 2, padding 1) for the small channel counts of the image
//! feature nets (1-128 channels, ALIKE and XFeat).
//!
//! Why not im2col + gemm (`conv.rs`): with 8-64 channels the gemm's inner dimension is only
//! 72-576 and its packing and the im2col copy (9x the input) cost as much as the arithmetic;
//! measured at about 30 GFLOP/s on 2 threads here. This kernel reads the input in place from a
//! zero-padded copy and keeps a register tile of `O` output channels x `TW` pixels of one output
//! row: each of the 9 taps of each input channel is one load of `TW` consecutive input pixels
//! and `O` broadcast weights feeding `O x TW` fused multiply-adds. Stride 2 reads column-phase
//! planes (even and odd columns apart) so that every load stays contiguous. The loops are
//! written with fixed sizes so LLVM vectorises them; they are compiled again with AVX2 + FMA and
//! chosen at run time, like `math.rs`.
//!
//! Summation order per output: bias, then input channels in order, taps row by row (PyTorch's
//! direct and im2col kernels sum in other orders: rounding-level differences).

use super::SendPtr;
use rayon::prelude::*;

/// Output channels per register tile.
const O: usize = 4;
/// Output pixels per register tile (three AVX2 vectors): 12 accumulators + the loads fit the
/// 16 vector registers.
const TW: usize = 24;

/// A 3x3 convolution with its weights packed per tile of `O` output channels.
#[derive(Debug, Clone)]
pub struct Direct3x3 {
    c_out: usize,
    c_in: usize,
    stride: usize,
    /// `[block][c_in][tap][O]`, output channels past `c_out` zero.
    packed: Vec<f32>,
    bias: Vec<f32>,
}

impl Direct3x3 {
    /// `weight` is PyTorch's `(c_out, c_in, 3, 3)`.
    pub fn new(weight: &[f32], bias: &[f32], c_out: usize, c_in: usize, stride: usize) -> Direct3x3 {
        assert!(weight.len() == c_out * c_in * 9 && bias.len() == c_out && (1..=2).contains(&stride));
        let blocks = c_out.div_ceil(O);
        let mut packed = vec![0f32; blocks * c_in * 9 * O];
        for o in 0..c_out {
            for ci in 0..c_in {
                for t in 0..9 {
                    packed[((o / O * c_in + ci) * 9 + t) * O + o % O] = weight[(o * c_in + ci) * 9 + t];
                }
            }
        }
        Direct3x3 { c_out, c_in, stride, packed, bias: bias.to_vec() }
    }

    /// Output size of an `h x w` input.
    pub fn output_size(&self, h: usize, w: usize) -> (usize, usize) {
        ((h - 1) / self.stride + 1, (w - 1) / self.stride + 1)
    }

    /// The convolution of a `(c_in, h, w)` input, `(c_out, oh, ow)` out, ReLU'd when asked.
    pub fn run(&self, x: &[f32], h: usize, w: usize, relu: bool) -> (Vec<f32>, usize, usize) {
        assert_eq!(x.len(), self.c_in * h * w, "direct conv: input length");
        let s = self.stride;
        let (oh, ow) = self.output_size(h, w);
        let tiles = ow.div_ceil(TW);
        // Phase-plane row length: a tile reads TW + 2 / s columns from its start.
        let pw = tiles * TW + 2;
        let rows = h + 2;
        let xp = pad_phases(x, self.c_in, h, w, s, pw);
        // Not zeroed first: the row tasks write every output element exactly once (zeroing
        // megabytes per layer showed up as a tenth of ALIKE's time).
        let len = self.c_out * oh * ow;
        let mut out: Vec<f32> = Vec::with_capacity(len);
        let optr = SendPtr(out.as_mut_ptr());
        let g = Rowing { c_in: self.c_in, c_out: self.c_out, s, pw, rows, tiles, oh, ow };
        (0..oh).into_par_iter().for_each(|oy| {
            // SAFETY: task `oy` writes row `oy` of every output plane only, inside the capacity.
            unsafe { self.row(&xp, &g, oy, optr, relu) };
        });
        // SAFETY: every (channel, row, column) of the c_out x oh x ow output was written above.
        unsafe { out.set_len(len) };
        (out, oh, ow)
    }

    /// One output row, every output channel.
    ///
    /// # Safety
    /// `out` must point at a `(c_out, oh, ow)` buffer whose row `oy` no one else writes.
    unsafe fn row(&self, xp: &[f32], g: &Rowing, oy: usize, out: SendPtr, relu: bool) {
        #[cfg(target_arch = "x86_64")]
        if fma_level() {
            // SAFETY: the CPU supports AVX2 + FMA (checked at run time).
            return unsafe { row_fma(self, xp, g, oy, out, relu) };
        }
        unsafe { row_body::<false>(self, xp, g, oy, out, relu) }
    }
}

/// Sizes shared by every row task.
struct Rowing {
    c_in: usize,
    c_out: usize,
    s: usize,
    pw: usize,
    rows: usize,
    tiles: usize,
    oh: usize,
    ow: usize,
}

/// The input zero-padded by one pixel all round, as `s` column-phase planes per padded row:
/// `xp[((c * rows + r) * s + p) * pw + j]` = padded pixel (r, s * j + p), zero past the input.
fn pad_phases(x: &[f32], c_in: usize, h: usize, w: usize, s: usize, pw: usize) -> Vec<f32> {
    let rows = h + 2;
    let len = c_in * rows * s * pw;
    let mut xp: Vec<f32> = Vec::with_capacity(len);
    // Each padded row written whole (zeros and copies), so the buffer is never zeroed first.
    xp.spare_capacity_mut()[..len].par_chunks_mut(s * pw).enumerate().for_each(|(cr, dst)| {
        let (c, r) = (cr / rows, cr % rows);
        let zero = std::mem::MaybeUninit::new(0f32);
        if r == 0 || r > h {
            dst.fill(zero);
            return;
        }
        let src = &x[(c * h + r - 1) * w..(c * h + r) * w];
        if s == 1 {
            dst[0] = zero;
            for (d, v) in dst[1..=w].iter_mut().zip(src) {
                d.write(*v);
            }
            dst[w + 1..].fill(zero);
        } else {
            // Padded column q = input column q - 1: even q to phase 0 at q / 2, odd q to phase 1.
            let (even, odd) = dst.split_at_mut(pw);
            even.fill(zero);
            odd.fill(zero);
            for (d, v) in even[1..].iter_mut().zip(src.iter().skip(1).step_by(2)) {
                d.write(*v);
            }
            for (d, v) in odd.iter_mut().zip(src.iter().step_by(2)) {
                d.write(*v);
            }
        }
    });
    // SAFETY: every chunk of the first `len` elements was written above.
    unsafe { xp.set_len(len) };
    xp
}

#[cfg(target_arch = "x86_64")]
fn fma_level() -> bool {
    use std::sync::OnceLock;
    static F: OnceLock<bool> = OnceLock::new();
    *F.get_or_init(|| is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma"))
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn row_fma(k: &Direct3x3, xp: &[f32], g: &Rowing, oy: usize, out: SendPtr, relu: bool) {
    unsafe { row_body::<true>(k, xp, g, oy, out, relu) }
}

/// The row kernel for either stride; `FUSED` uses `mul_add` (a real FMA where compiled with it).
#[inline(always)]
unsafe fn row_body<const FUSED: bool>(
    k: &Direct3x3,
    xp: &[f32],
    g: &Rowing,
    oy: usize,
    out: SendPtr,
    relu: bool,
) {
    unsafe {
        if g.s == 1 {
            row_strided::<FUSED, 1>(k, xp, g, oy, out, relu)
        } else {
            row_strided::<FUSED, 2>(k, xp, g, oy, out, relu)
        }
    }
}

/// `a += w * x` over one tile row.
#[inline(always)]
fn fma_row<const FUSED: bool>(a: &mut [f32; TW], w: f32, x: &[f32]) {
    let x: &[f32; TW] = x[..TW].try_into().unwrap();
    for j in 0..TW {
        a[j] = if FUSED { w.mul_add(x[j], a[j]) } else { w * x[j] + a[j] };
    }
}

/// Stride `S`: tap `kx` of a tile reads phase `kx % S` from offset `kx / S`, so a tile needs
/// `TW + 2 / S` columns of each phase plane (`SEG` below covers both strides).
#[inline(always)]
unsafe fn row_strided<const FUSED: bool, const S: usize>(
    k: &Direct3x3,
    xp: &[f32],
    g: &Rowing,
    oy: usize,
    out: SendPtr,
    relu: bool,
) {
    const SEG: usize = TW + 2;
    let Rowing { c_in, c_out, pw, rows, tiles, oh, ow, .. } = *g;
    for ob in 0..c_out.div_ceil(O) {
        let wb = &k.packed[ob * c_in * 9 * O..(ob + 1) * c_in * 9 * O];
        let mut bias = [0f32; O];
        for (o, b) in bias.iter_mut().enumerate() {
            *b = k.bias.get(ob * O + o).copied().unwrap_or(0.0);
        }
        for t in 0..tiles {
            let mut acc = [[0f32; TW]; O];
            for (a, b) in acc.iter_mut().zip(bias) {
                *a = [b; TW];
            }
            for (ci, wc) in wb.chunks_exact(9 * O).enumerate() {
                let wc: &[f32; 9 * O] = wc.try_into().unwrap();
                for ky in 0..3 {
                    let base = ((ci * rows + oy * S + ky) * S) * pw + t * TW;
                    // One bounds check per phase; the taps below index inside it.
                    let even: &[f32; SEG] = xp[base..base + SEG].try_into().unwrap();
                    let odd: &[f32; SEG] =
                        if S == 2 { xp[base + pw..base + pw + SEG].try_into().unwrap() } else { even };
                    for kx in 0..3 {
                        let seg = if kx % S == 0 { even } else { odd };
                        let x = &seg[kx / S..kx / S + TW];
                        for (o, a) in acc.iter_mut().enumerate() {
                            fma_row::<FUSED>(a, wc[(ky * 3 + kx) * O + o], x);
                        }
                    }
                }
            }
            let x0 = t * TW;
            let n = TW.min(ow - x0);
            for (o, a) in acc.iter().enumerate() {
                let oc = ob * O + o;
                if oc >= c_out {
                    break;
                }
                // SAFETY: (oc, oy, x0..x0 + n) is inside the output and row oy is this task's.
                let dst =
                    unsafe { std::slice::from_raw_parts_mut(out.get().add((oc * oh + oy) * ow + x0), n) };
                for (d, v) in dst.iter_mut().zip(a) {
                    *d = if relu { v.max(0.0) } else { *v };
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::conv::Conv2dOp;

    fn filled(n: usize, seed: usize) -> Vec<f32> {
        (0..n).map(|i| ((i * 7919 + seed * 104_729) % 2001) as f32 / 1000.0 - 1.0).collect()
    }

    #[test]
    fn matches_im2col_conv_at_both_strides() {
        // Widths around the tile (24) and odd sizes, channel counts off the 4-block.
        for (c_in, c_out, s, h, w) in [
            (1, 4, 1, 5, 7),
            (3, 8, 1, 9, 30),
            (5, 6, 2, 11, 49),
            (8, 24, 2, 8, 24),
            (2, 3, 1, 1, 1),
            (4, 5, 2, 2, 3),
        ] {
            let x = filled(c_in * h * w, 1);
            let wt = filled(c_out * c_in * 9, 2);
            let b = filled(c_out, 3);
            let (want, wh, ww) =
                Conv2dOp { stride: s, padding: 1 }.run(&x, (1, c_in, h, w), &wt, (c_out, 3, 3), &b).unwrap();
            let k = Direct3x3::new(&wt, &b, c_out, c_in, s);
            let (got, oh, ow) = k.run(&x, h, w, false);
            assert_eq!((oh, ow), (wh, ww), "{c_in}->{c_out} s{s} {h}x{w}");
            for (i, (a, b)) in got.iter().zip(&want).enumerate() {
                assert!((a - b).abs() < 1e-4, "{c_in}->{c_out} s{s} {h}x{w} at {i}: {a} vs {b}");
            }
            let (relu, _, _) = k.run(&x, h, w, true);
            assert!(relu.iter().zip(&got).all(|(r, g)| *r == g.max(0.0)));
        }
    }
}
