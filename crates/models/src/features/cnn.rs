//! The pieces the two small convolutional feature nets (ALIKE, XFeat) are built from: a
//! channel-major map, convolutions with batch norm folded in (the project's im2col + gemm
//! kernel), pooling, bilinear resampling tables in PyTorch's two conventions, and a strict
//! weight table whose errors name the tensor and the file.
//!
//! Why not candle's own ops: on 640x480 inputs with 8-64 channels candle 0.11's CPU conv2d re-lays
//! weights and input on one thread per call, and its upsampling has no align-corners variant;
//! these run in parallel on the project's conv kernels (`kernels::direct` for 3x3,
//! `kernels::conv`'s im2col + gemm for the rest).

use crate::error::{Error, ErrorCode, Result};
use crate::kernels::conv::Conv2dOp;
use crate::kernels::direct::Direct3x3;
use rayon::prelude::*;
use std::collections::HashMap;
use std::path::Path;

/// A `(c, h, w)` f32 map, row-major per channel (PyTorch's NCHW with N = 1).
#[derive(Debug, Clone, PartialEq)]
pub struct Planes {
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub data: Vec<f32>,
}

impl Planes {
    pub fn zeros(c: usize, h: usize, w: usize) -> Planes {
        Planes { c, h, w, data: vec![0.0; c * h * w] }
    }

    pub fn plane(&self, c: usize) -> &[f32] {
        &self.data[c * self.h * self.w..(c + 1) * self.h * self.w]
    }
}

/// A convolution with bias (a checkpoint's own bias, a folded batch norm's, or zeros).
#[derive(Debug, Clone)]
pub struct Conv {
    pub c_out: usize,
    pub c_in: usize,
    pub k: usize,
    pub stride: usize,
    pub pad: usize,
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
    /// The 3x3 kernel's packed weights, made on first use (`fold_batch_norm` clears it; the
    /// weights are not to be changed otherwise once the convolution has run).
    direct: std::sync::OnceLock<Direct3x3>,
}

impl Conv {
    /// `weight` is `(c_out, c_in, k, k)`; `bias` defaults to zeros. Padding keeps the size
    /// (k / 2), as every convolution of both nets does.
    pub fn new(weight: Vec<f32>, shape: [usize; 4], bias: Option<Vec<f32>>, stride: usize) -> Conv {
        let [c_out, c_in, k, _] = shape;
        let bias = bias.unwrap_or_else(|| vec![0.0; c_out]);
        Conv { c_out, c_in, k, stride, pad: k / 2, weight, bias, direct: Default::default() }
    }

    /// Fold an inference-mode batch norm that follows this convolution into it:
    /// `gamma (conv(x) - mean) / sqrt(var + eps) + beta`.
    pub fn fold_batch_norm(
        mut self,
        gamma: &[f32],
        beta: &[f32],
        mean: &[f32],
        var: &[f32],
        eps: f32,
    ) -> Conv {
        let per_out = self.c_in * self.k * self.k;
        self.direct = Default::default();
        for o in 0..self.c_out {
            let s = gamma[o] / (var[o] + eps).sqrt();
            self.weight[o * per_out..(o + 1) * per_out].iter_mut().for_each(|w| *w *= s);
            self.bias[o] = (self.bias[o] - mean[o]) * s + beta[o];
        }
        self
    }

    pub fn parameters(&self) -> usize {
        self.weight.len() + self.bias.len()
    }

    pub fn forward(&self, x: &Planes, relu: bool) -> Result<Planes> {
        if x.c != self.c_in {
            return Err(Error::internal(format!("conv: input has {} channels, expected {}", x.c, self.c_in)));
        }
        if self.k == 3 && self.pad == 1 && (1..=2).contains(&self.stride) {
            // 3x3 (every one in both nets): the direct kernel, ReLU fused.
            let k = self
                .direct
                .get_or_init(|| Direct3x3::new(&self.weight, &self.bias, self.c_out, self.c_in, self.stride));
            let (data, h, w) = k.run(&x.data, x.h, x.w, relu);
            return Ok(Planes { c: self.c_out, h, w, data });
        }
        let op = Conv2dOp { stride: self.stride, padding: self.pad };
        // Few output channels, many positions: the transposed gemm (see `run_oriented`).
        let (mut data, h, w) = op
            .run_oriented(
                &x.data,
                (1, x.c, x.h, x.w),
                &self.weight,
                (self.c_out, self.k, self.k),
                &self.bias,
                true,
            )
            .map_err(|e| Error::internal(format!("conv: {e}")))?;
        if relu {
            relu_in_place(&mut data);
        }
        Ok(Planes { c: self.c_out, h, w, data })
    }
}

pub fn relu_in_place(x: &mut [f32]) {
    x.par_chunks_mut(1 << 14).for_each(|c| c.iter_mut().for_each(|v| *v = v.max(0.0)));
}

pub fn add_in_place(a: &mut Planes, b: &Planes) {
    a.data.par_chunks_mut(1 << 14).zip(b.data.par_chunks(1 << 14)).for_each(|(a, b)| {
        a.iter_mut().zip(b).for_each(|(a, b)| *a += b);
    });
}

/// `k x k` pooling with stride `k` (no padding; trailing rows and columns that do not fill a
/// window are dropped, as PyTorch does); `max` or mean.
pub fn pool(x: &Planes, k: usize, max: bool) -> Planes {
    let (h, w) = (x.h / k, x.w / k);
    let mut out = Planes::zeros(x.c, h, w);
    if h * w == 0 {
        return out;
    }
    let inv = 1.0 / (k * k) as f32;
    out.data.par_chunks_mut(w).enumerate().for_each(|(row, dst)| {
        let (c, y) = (row / h, row % h);
        let plane = x.plane(c);
        for (ox, d) in dst.iter_mut().enumerate() {
            let mut acc = if max { f32::NEG_INFINITY } else { 0.0 };
            for dy in 0..k {
                let r = &plane[(y * k + dy) * x.w + ox * k..][..k];
                for v in r {
                    acc = if max { acc.max(*v) } else { acc + v };
                }
            }
            *d = if max { acc } else { acc * inv };
        }
    });
    out
}

/// Bilinear sampling along one axis: for each output position, the two source indices and the
/// weight of the second.
#[derive(Debug, Clone)]
pub struct Axis {
    pub i0: Vec<usize>,
    pub i1: Vec<usize>,
    pub f: Vec<f32>,
}

impl Axis {
    fn from_sources(src_len: usize, sources: impl Iterator<Item = f32>) -> Axis {
        let (mut i0, mut i1, mut f) = (Vec::new(), Vec::new(), Vec::new());
        let last = src_len.saturating_sub(1);
        for s in sources {
            let s = s.clamp(0.0, last as f32);
            let a = (s as usize).min(last);
            i0.push(a);
            i1.push((a + 1).min(last));
            f.push(s - a as f32);
        }
        Axis { i0, i1, f }
    }

    /// `align_corners=True` (ALIKE's upsampling): source = dst * (src - 1) / (dst - 1), for the
    /// output positions `at` of an axis of `dst_len` (f32 as PyTorch computes it).
    pub fn align_corners(src_len: usize, dst_len: usize, at: &[usize]) -> Axis {
        let scale = if dst_len > 1 { (src_len as f32 - 1.0) / (dst_len as f32 - 1.0) } else { 0.0 };
        Axis::from_sources(src_len, at.iter().map(|&d| scale * d as f32))
    }

    /// Half-pixel centres (`align_corners=False`, ONNX `half_pixel`; XFeat's resizes):
    /// source = (dst + 0.5) * src / dst - 0.5, clamped to the axis.
    pub fn half_pixel(src_len: usize, dst_len: usize) -> Axis {
        let scale = src_len as f32 / dst_len as f32;
        Axis::from_sources(src_len, (0..dst_len).map(|d| (d as f32 + 0.5) * scale - 0.5))
    }

    pub fn len(&self) -> usize {
        self.f.len()
    }

    pub fn is_empty(&self) -> bool {
        self.f.is_empty()
    }
}

/// Bilinear resampling of every channel of `x` onto the `ys x xs` grid, written channel-major
/// into `out` (`x.c` rows of `ys.len() * xs.len()`).
pub fn resample_into(x: &Planes, ys: &Axis, xs: &Axis, out: &mut [f32]) {
    let (ny, nx) = (ys.len(), xs.len());
    if ny * nx == 0 {
        return;
    }
    out[..x.c * ny * nx].par_chunks_mut(nx).enumerate().for_each(|(row, dst)| {
        let (c, oy) = (row / ny, row % ny);
        let plane = x.plane(c);
        let (r0, r1, fy) = (&plane[ys.i0[oy] * x.w..][..x.w], &plane[ys.i1[oy] * x.w..][..x.w], ys.f[oy]);
        for (j, d) in dst.iter_mut().enumerate() {
            let (a, b, fx) = (xs.i0[j], xs.i1[j], xs.f[j]);
            // PyTorch's order: weights (1 - f) and f on each axis, rows outermost.
            let top = (1.0 - fx) * r0[a] + fx * r0[b];
            let bottom = (1.0 - fx) * r1[a] + fx * r1[b];
            *d = (1.0 - fy) * top + fy * bottom;
        }
    });
}

pub fn resample(x: &Planes, ys: &Axis, xs: &Axis) -> Planes {
    let mut out = Planes::zeros(x.c, ys.len(), xs.len());
    resample_into(x, ys, xs, &mut out.data);
    out
}

/// Scale every column (cell) of a channel-major `(c, n)` block to unit L2 norm, as
/// `F.normalize(p=2, dim=1)` (norms below 1e-12 divide by 1e-12).
pub fn normalise_columns(data: &mut [f32], c: usize, n: usize) {
    let mut norms = vec![0f32; n];
    for ch in 0..c {
        norms.iter_mut().zip(&data[ch * n..(ch + 1) * n]).for_each(|(s, v)| *s += v * v);
    }
    norms.iter_mut().for_each(|s| *s = 1.0 / s.sqrt().max(1e-12));
    data[..c * n].par_chunks_mut(n).for_each(|row| row.iter_mut().zip(&norms).for_each(|(v, s)| *v *= s));
}

pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// The tensors of a weight file by name, taken one by one with their expected shapes so that a
/// missing, misshapen or unexpected tensor is an error naming it and the file.
pub struct Weights<'a> {
    pub tensors: HashMap<String, (Vec<usize>, Vec<f32>)>,
    pub file: &'a Path,
    /// What the file should be, for messages ("ALIKE-T state dict").
    pub what: String,
}

pub fn unavailable(path: &Path, message: impl std::fmt::Display) -> Error {
    let shown = path.display().to_string();
    Error::new(ErrorCode::ModelUnavailable, format!("{shown}: {message}")).with("file", shown)
}

/// Strict loading's last check, for every model read from a weights file: tensors nothing
/// asked for mean another architecture, which must not run half-loaded. `message` gets their
/// count and a few of their names (sorted, so the error is stable).
pub fn refuse_leftovers(
    file: &Path,
    mut left: Vec<String>,
    message: impl Fn(usize, &str) -> String,
) -> Result<()> {
    if left.is_empty() {
        return Ok(());
    }
    left.sort();
    let some = left.iter().take(5).cloned().collect::<Vec<_>>().join(", ");
    Err(unavailable(file, message(left.len(), &some)).with("tensor", left[0].clone()))
}

impl Weights<'_> {
    pub fn take(&mut self, name: &str, shape: &[usize]) -> Result<Vec<f32>> {
        let Some((dims, data)) = self.tensors.remove(name) else {
            return Err(unavailable(
                self.file,
                format!("no tensor {name} (expected shape {shape:?}): not an {}", self.what),
            )
            .with("tensor", name));
        };
        if dims != shape {
            return Err(unavailable(
                self.file,
                format!("tensor {name} has shape {dims:?}, expected {shape:?} for an {}", self.what),
            )
            .with("tensor", name));
        }
        Ok(data)
    }

    /// Fail on tensors nothing asked for (another architecture must not half-load); `ignored`
    /// says which are expected and unused.
    pub fn finish(self, ignored: impl Fn(&str) -> bool) -> Result<()> {
        let left: Vec<String> = self.tensors.into_keys().filter(|k| !ignored(k)).collect();
        refuse_leftovers(self.file, left, |n, some| {
            format!("{n} tensors are not part of an {} (e.g. {some}): another variant or file", self.what)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn align_corners_and_half_pixel_tables_match_pytorch() {
        // 2 -> 5 with align_corners: sources 0, 0.25, 0.5, 0.75, 1.
        let a = Axis::align_corners(2, 5, &[0, 1, 2, 3, 4]);
        assert_eq!(a.i0, vec![0, 0, 0, 0, 1]);
        assert_eq!(a.f, vec![0.0, 0.25, 0.5, 0.75, 0.0]);
        // 2 -> 4 half-pixel: sources -0.25 (clamped), 0.25, 0.75, 1.25 (clamped).
        let h = Axis::half_pixel(2, 4);
        assert_eq!((h.i0.clone(), h.i1.clone()), (vec![0, 0, 0, 1], vec![1, 1, 1, 1]));
        assert_eq!(h.f, vec![0.0, 0.25, 0.75, 0.0]);
        let x = Planes { c: 1, h: 1, w: 2, data: vec![1.0, 3.0] };
        let r = resample(&x, &Axis::half_pixel(1, 1), &h);
        assert_eq!(r.data, vec![1.0, 1.5, 2.5, 3.0]);
    }

    #[test]
    fn pooling_and_normalisation() {
        let x = Planes { c: 1, h: 2, w: 4, data: vec![1., 2., 3., 4., 5., 6., 7., 9.] };
        assert_eq!(pool(&x, 2, true).data, vec![6., 9.]);
        assert_eq!(pool(&x, 2, false).data, vec![3.5, 5.75]);
        let mut d = vec![3.0, 0.0, 4.0, 0.0];
        normalise_columns(&mut d, 2, 2);
        assert_eq!(d, vec![0.6, 0.0, 0.8, 0.0]);
    }

    #[test]
    fn folded_batch_norm_is_the_conv_then_the_norm() {
        let conv = Conv::new(vec![2.0, -1.0], [2, 1, 1, 1], Some(vec![0.5, 0.0]), 1);
        let x = Planes { c: 1, h: 1, w: 2, data: vec![1.0, 3.0] };
        let raw = conv.forward(&x, false).unwrap();
        let (g, b, m, v) = ([1.5, 0.5], [0.1, -0.2], [0.3, 1.0], [4.0, 0.25]);
        let folded = conv.clone().fold_batch_norm(&g, &b, &m, &v, 0.0).forward(&x, false).unwrap();
        for c in 0..2 {
            for i in 0..2 {
                let want = g[c] * (raw.data[c * 2 + i] - m[c]) / v[c].sqrt() + b[c];
                assert!((folded.data[c * 2 + i] - want).abs() < 1e-6);
            }
        }
    }
}
