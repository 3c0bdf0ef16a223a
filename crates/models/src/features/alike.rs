//! ALIKE (Zhao et al., "ALIKE: Accurate and Lightweight Keypoint Detection and Descriptor
//! Extraction", IEEE TMM 2022): a dense descriptor map at full resolution and a score map,
//! from the authors' PyTorch state dicts (`alike-{t,s,n,l}.pth`).
//!
//! The network: block 1 = two 3x3 conv + BN + ReLU at full resolution; blocks 2-4 = ResNet basic
//! blocks (whose skip is a 1x1 conv with bias) after 2x2, 4x4, 4x4 max pooling (1/2, 1/8, 1/32);
//! each block's output through a bias-free 1x1 conv to dim/4 + ReLU, bilinearly upsampled
//! (align corners) to full resolution and concatenated; ALIKE-L adds a 1x1 conv + ReLU; a last
//! 1x1 conv gives dim descriptor channels (L2-normalised per pixel) and a score (sigmoid). The
//! input is RGB / 255, zero-padded at the bottom and right to multiples of 32.
//!
//! The head is per pixel, so it runs only on the pixels asked for: every pixel for the parity
//! test, a grid of `stride` for the backend (the encoder always runs at full resolution).
//! Batch norms are folded into their convolutions at load (rounding-level differences).

use super::cnn::{self, Axis, Conv, Planes, Weights, unavailable};
use super::cnn_tensors::Placement;
use super::dense::{DenseBackend, LoadRequest, Loaded, LoadedFeatures};
use super::lift::{FeatureMap, View};
use crate::error::{Error, Result};
use crate::kernels::SendPtr;
use image::RgbImage;
use rayon::prelude::*;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

#[path = "alike_tensors.rs"]
mod tensors;

/// The four published sizes (tiny, small, normal, large).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AlikeSize {
    #[default]
    T,
    S,
    N,
    L,
}

gpcr_geometry::choice_names!(AlikeSize => "ALIKE size");

/// Widths of one size (the authors' configs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AlikeConfig {
    pub c1: usize,
    pub c2: usize,
    pub c3: usize,
    pub c4: usize,
    pub dim: usize,
    pub single_head: bool,
}

impl AlikeSize {
    pub const ALL: [AlikeSize; 4] = [AlikeSize::T, AlikeSize::S, AlikeSize::N, AlikeSize::L];

    pub fn config(self) -> AlikeConfig {
        let c = |c1, c2, c3, c4, dim, single_head| AlikeConfig { c1, c2, c3, c4, dim, single_head };
        match self {
            AlikeSize::T => c(8, 16, 32, 64, 64, true),
            AlikeSize::S => c(8, 16, 48, 96, 96, true),
            AlikeSize::N => c(16, 32, 64, 128, 128, true),
            AlikeSize::L => c(32, 64, 128, 128, 128, false),
        }
    }

    /// The authors' file name for this size.
    pub fn file_name(self) -> String {
        format!("alike-{self}.pth")
    }
}

/// BatchNorm2d's default eps (the checkpoints were trained with it).
const BN_EPS: f32 = 1e-5;
/// The encoder pools by 2 * 4 * 4: inputs are padded to multiples of this.
const MULTIPLE: usize = 32;

/// A ResNet basic block with a 1x1 skip.
#[derive(Debug, Clone)]
struct Basic {
    conv1: Conv,
    conv2: Conv,
    skip: Conv,
}

impl Basic {
    fn forward(&self, x: &Planes) -> Result<Planes> {
        let y = self.conv1.forward(x, true)?;
        let mut y = self.conv2.forward(&y, false)?;
        cnn::add_in_place(&mut y, &self.skip.forward(x, false)?);
        cnn::relu_in_place(&mut y.data);
        Ok(y)
    }
}

/// Dense outputs on a grid of pixels: channel-major descriptors `(dim, rows, cols)`, unit per
/// cell, and scores `(rows, cols)` in (0, 1).
#[derive(Debug, Clone)]
pub struct DenseMaps {
    pub dim: usize,
    pub rows: usize,
    pub cols: usize,
    pub descriptors: Vec<f32>,
    pub scores: Vec<f32>,
}

impl DenseMaps {
    /// As cell rows for lifting: cell (x, y) is pixel (x * stride, y * stride).
    pub fn feature_map(&self, stride: usize) -> FeatureMap {
        let n = self.rows * self.cols;
        let mut data = vec![0f32; n * self.dim];
        for c in 0..self.dim {
            for (i, v) in self.descriptors[c * n..(c + 1) * n].iter().enumerate() {
                data[i * self.dim + c] = *v;
            }
        }
        FeatureMap {
            width: self.cols as u32,
            height: self.rows as u32,
            dim: self.dim,
            stride: stride as f64,
            data,
            valid: vec![true; n],
        }
    }
}

/// A loaded ALIKE network.
#[derive(Debug, Clone)]
pub struct Alike {
    pub size: AlikeSize,
    config: AlikeConfig,
    block1: (Conv, Conv),
    blocks: [Basic; 3],
    /// The four 1x1 aggregation convs (no bias).
    aggregate: [Conv; 4],
    head1: Option<Conv>,
    head2: Conv,
    parameters: usize,
    path: PathBuf,
    /// The network as tensors on a device, when it runs there instead of on the CPU kernels.
    on_device: Option<Arc<tensors::AlikeTensors>>,
}

/// A state dict: name -> (shape, f32 values).
pub type Tensors = HashMap<String, (Vec<usize>, Vec<f32>)>;

/// The tensors of a state dict as f32 (the `num_batches_tracked` counters are int64).
pub fn read_pth(path: &Path) -> Result<Tensors> {
    let all = candle_core::pickle::read_all(path)
        .map_err(|e| unavailable(path, format!("cannot read a PyTorch state dict: {e}")))?;
    let mut out = HashMap::new();
    for (name, t) in all {
        let dims = t.dims().to_vec();
        let data = t
            .to_dtype(candle_core::DType::F32)
            .and_then(|t| t.flatten_all()?.to_vec1::<f32>())
            .map_err(|e| unavailable(path, format!("tensor {name}: {e}")))?;
        out.insert(name, (dims, data));
    }
    Ok(out)
}

impl Alike {
    /// Load `alike-{size}.pth` from a folder (the authors' `models/` folder), or a file.
    pub fn load(path: &Path, size: AlikeSize) -> Result<Alike> {
        let file = if path.is_dir() { path.join(size.file_name()) } else { path.to_path_buf() };
        if !file.is_file() {
            return Err(unavailable(
                &file,
                format!("not found: ALIKE weights are absent (expected the authors' {})", size.file_name()),
            ));
        }
        Self::from_tensors(read_pth(&file)?, size, &file)
    }

    /// Build from a state dict's tensors (name -> shape, f32 values), checked strictly: every
    /// tensor of the size's layout present with its shape, nothing else but BN counters.
    pub fn from_tensors(tensors: Tensors, size: AlikeSize, file: &Path) -> Result<Alike> {
        let parameters = tensors.values().map(|(_, d)| d.len()).sum();
        let what = format!("ALIKE-{} state dict", size.to_string().to_uppercase());
        let mut w = Weights { tensors, file, what };
        let a = Self::build(&mut w, size)?;
        w.finish(|k| k.ends_with(".num_batches_tracked"))?;
        Ok(Alike { parameters, path: file.to_path_buf(), ..a })
    }

    fn build(w: &mut Weights, size: AlikeSize) -> Result<Alike> {
        let cfg = size.config();
        let conv_bn = |w: &mut Weights, p: &str, c_in: usize, c_out: usize| -> Result<Conv> {
            let shape = [c_out, c_in, 3, 3];
            let conv = Conv::new(w.take(&format!("{p}.weight"), &shape)?, shape, None, 1);
            let bn = p.replace("conv", "bn");
            let mut t = |n: &str| w.take(&format!("{bn}.{n}"), &[c_out]);
            let (g, b, m, v) = (t("weight")?, t("bias")?, t("running_mean")?, t("running_var")?);
            Ok(conv.fold_batch_norm(&g, &b, &m, &v, BN_EPS))
        };
        let one = |w: &mut Weights, p: &str, c_in: usize, c_out: usize, bias: bool| -> Result<Conv> {
            let shape = [c_out, c_in, 1, 1];
            let weight = w.take(&format!("{p}.weight"), &shape)?;
            let b = if bias { Some(w.take(&format!("{p}.bias"), &[c_out])?) } else { None };
            Ok(Conv::new(weight, shape, b, 1))
        };
        let basic = |w: &mut Weights, i: usize, c_in: usize, c_out: usize| -> Result<Basic> {
            Ok(Basic {
                conv1: conv_bn(w, &format!("block{i}.conv1"), c_in, c_out)?,
                conv2: conv_bn(w, &format!("block{i}.conv2"), c_out, c_out)?,
                skip: one(w, &format!("block{i}.downsample"), c_in, c_out, true)?,
            })
        };
        let AlikeConfig { c1, c2, c3, c4, dim, single_head } = cfg;
        let block1 = (conv_bn(w, "block1.conv1", 3, c1)?, conv_bn(w, "block1.conv2", c1, c1)?);
        let blocks = [basic(w, 2, c1, c2)?, basic(w, 3, c2, c3)?, basic(w, 4, c3, c4)?];
        let q = dim / 4;
        let aggregate = [
            one(w, "conv1", c1, q, false)?,
            one(w, "conv2", c2, q, false)?,
            one(w, "conv3", c3, q, false)?,
            one(w, "conv4", c4, q, false)?,
        ];
        let head1 = if single_head { None } else { Some(one(w, "convhead1", dim, dim, false)?) };
        let head2 = one(w, "convhead2", dim, dim + 1, false)?;
        Ok(Alike {
            size,
            config: cfg,
            block1,
            blocks,
            aggregate,
            head1,
            head2,
            parameters: 0,
            path: PathBuf::new(),
            on_device: None,
        })
    }

    pub fn config(&self) -> AlikeConfig {
        self.config
    }

    /// Tensor elements in the weight file (what the authors' README counts).
    pub fn parameters(&self) -> usize {
        self.parameters
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Run on `device` in `dtype`: a GPU gets the network as candle tensors; the CPU keeps the
    /// project's kernels (f32 only: they are the faster path there).
    pub fn place(self, device: &candle_core::Device, dtype: candle_core::DType) -> Result<Alike> {
        if device.is_cpu() {
            return Ok(Alike { on_device: None, ..self });
        }
        self.on_tensors(device, dtype)
    }

    /// The network as candle tensors on any device, the CPU included (what tests and the bench
    /// compare with the CPU kernels).
    pub fn on_tensors(self, device: &candle_core::Device, dtype: candle_core::DType) -> Result<Alike> {
        let t = tensors::AlikeTensors::new(&self, Placement::new(device, dtype)?)?;
        Ok(Alike { on_device: Some(Arc::new(t)), ..self })
    }

    /// Where the network runs (`cpu`, `cuda:N`) and in which precision.
    pub fn placement(&self) -> (String, &'static str) {
        match &self.on_device {
            Some(t) => (crate::device::device_name(&t.on.device), t.on.dtype.as_str()),
            None => ("cpu".into(), "f32"),
        }
    }

    /// Descriptors and scores at pixels `(x * stride, y * stride)` of `image`.
    pub fn dense(&self, image: &RgbImage, stride: usize) -> Result<DenseMaps> {
        let (w, h) = (image.width() as usize, image.height() as usize);
        if w == 0 || h == 0 {
            return Err(Error::invalid_argument("image", format!("{w}x{h}"), "is empty"));
        }
        let stride = stride.max(1);
        let (hp, wp) = (h.div_ceil(MULTIPLE) * MULTIPLE, w.div_ceil(MULTIPLE) * MULTIPLE);
        let mut x = Planes::zeros(3, hp, wp);
        for (px, py, p) in image.enumerate_pixels() {
            for c in 0..3 {
                x.data[(c * hp + py as usize) * wp + px as usize] = p.0[c] as f32 / 255.0;
            }
        }
        let ys: Vec<usize> = (0..h).step_by(stride).collect();
        let xs: Vec<usize> = (0..w).step_by(stride).collect();
        if let Some(t) = &self.on_device {
            return t.dense(x, &ys, &xs);
        }
        let x1 = self.block1.1.forward(&self.block1.0.forward(&x, true)?, true)?;
        let x2 = self.blocks[0].forward(&cnn::pool(&x1, 2, true))?;
        let x3 = self.blocks[1].forward(&cnn::pool(&x2, 4, true))?;
        let x4 = self.blocks[2].forward(&cnn::pool(&x3, 4, true))?;
        // The coarse levels' aggregation convs run at their own resolution; block 1's runs per
        // pixel inside the head.
        let coarse = [
            self.aggregate[1].forward(&x2, true)?,
            self.aggregate[2].forward(&x3, true)?,
            self.aggregate[3].forward(&x4, true)?,
        ];
        Ok(self.head(&x1, &coarse, (hp, wp), &ys, &xs))
    }

    /// Aggregation, head(s), normalisation and sigmoid on the `ys x xs` pixels, one grid row at
    /// a time so that the concatenated features and the head's output stay in cache (at full
    /// resolution they would be 2 x 80 MB for ALIKE-T).
    fn head(
        &self,
        x1: &Planes,
        coarse: &[Planes; 3],
        (hp, wp): (usize, usize),
        ys: &[usize],
        xs: &[usize],
    ) -> DenseMaps {
        let (dim, q, nx, n) = (self.config.dim, self.config.dim / 4, xs.len(), ys.len() * xs.len());
        let axes: Vec<(Axis, Axis)> = coarse
            .iter()
            .map(|f| (Axis::align_corners(f.h, hp, ys), Axis::align_corners(f.w, wp, xs)))
            .collect();
        let mut descriptors = vec![0f32; dim * n];
        let mut scores = vec![0f32; n];
        let (dp, sp) = (SendPtr(descriptors.as_mut_ptr()), SendPtr(scores.as_mut_ptr()));
        let c1 = x1.c;
        // Bilinear upsampling, horizontal pass first (PyTorch's order of operations): every coarse
        // row interpolated once onto the output columns, so the per-row work below is one
        // vectorised vertical blend instead of four gathers per pixel and channel.
        let wide: Vec<Vec<f32>> = coarse
            .iter()
            .zip(&axes)
            .map(|(f, (_, ax))| {
                let mut rows = vec![0f32; f.c * f.h * nx];
                rows.par_chunks_mut(nx).zip(f.data.par_chunks(f.w)).for_each(|(d, src)| {
                    for (j, d) in d.iter_mut().enumerate() {
                        let (a, b, fx) = (ax.i0[j], ax.i1[j], ax.f[j]);
                        *d = (1.0 - fx) * src[a] + fx * src[b];
                    }
                });
                rows
            })
            .collect();
        ys.par_iter().enumerate().for_each_init(
            || {
                let v = |n: usize| vec![0f32; n];
                (v(c1 * nx), v(dim * nx), v(dim * nx), v((dim + 1) * nx), v(nx))
            },
            |(g, cat, mid, out, norms), (iy, &y)| {
                for c in 0..c1 {
                    let src = &x1.plane(c)[y * wp..(y + 1) * wp];
                    g[c * nx..(c + 1) * nx].iter_mut().zip(xs).for_each(|(d, &x)| *d = src[x]);
                }
                matmul(&self.aggregate[0].weight, q, c1, g, nx, &mut cat[..q * nx], true);
                for (k, (f, (ay, _))) in coarse.iter().zip(&axes).enumerate() {
                    let dst = &mut cat[(k + 1) * q * nx..(k + 2) * q * nx];
                    let (i0, i1, fy) = (ay.i0[iy], ay.i1[iy], ay.f[iy]);
                    let rows = &wide[k];
                    for (c, d) in dst.chunks_exact_mut(nx).enumerate().take(f.c) {
                        let plane = &rows[c * f.h * nx..(c + 1) * f.h * nx];
                        let (r0, r1) = (&plane[i0 * nx..(i0 + 1) * nx], &plane[i1 * nx..(i1 + 1) * nx]);
                        for ((d, a), b) in d.iter_mut().zip(r0).zip(r1) {
                            *d = (1.0 - fy) * a + fy * b;
                        }
                    }
                }
                let feats: &[f32] = match &self.head1 {
                    Some(h1) => {
                        matmul(&h1.weight, dim, dim, cat, nx, mid, true);
                        mid
                    }
                    None => cat,
                };
                matmul(&self.head2.weight, dim + 1, dim, feats, nx, out, false);
                // L2 normalisation fused into the copy out (this closure already runs in
                // parallel: no nested parallel pass, no second sweep over the rows).
                norms.iter_mut().for_each(|s| *s = 0.0);
                for row in out[..dim * nx].chunks_exact(nx) {
                    norms.iter_mut().zip(row).for_each(|(s, v)| *s += v * v);
                }
                norms.iter_mut().for_each(|s| *s = 1.0 / s.sqrt().max(1e-12));
                // SAFETY: row iy owns columns iy*nx..(iy+1)*nx of every channel of both outputs.
                unsafe {
                    for c in 0..dim {
                        let dst = std::slice::from_raw_parts_mut(dp.get().add(c * n + iy * nx), nx);
                        for ((d, v), s) in dst.iter_mut().zip(&out[c * nx..(c + 1) * nx]).zip(norms.iter()) {
                            *d = v * s;
                        }
                    }
                    for (j, v) in out[dim * nx..].iter().enumerate() {
                        *sp.get().add(iy * nx + j) = cnn::sigmoid(*v);
                    }
                }
            },
        );
        DenseMaps { dim, rows: ys.len(), cols: nx, descriptors, scores }
    }
}

/// `out (m x n) = w (m x k) x (k x n)`, channel-major, optionally ReLU'd: one single-threaded
/// gemm (the callers run one per grid row in parallel), oriented as gemm is fast for few
/// output channels and many pixels.
fn matmul(w: &[f32], m: usize, k: usize, x: &[f32], n: usize, out: &mut [f32], relu: bool) {
    debug_assert!(w.len() == m * k && x.len() >= k * n && out.len() >= m * n);
    // SAFETY: dst (n x m) column-major is `out` (m rows of n), lhs (n x k) is x read as
    // column-major, rhs (k x m) is w^T; the lengths are checked above.
    unsafe {
        gemm::gemm(
            n,
            m,
            k,
            out.as_mut_ptr(),
            n as isize,
            1,
            false,
            x.as_ptr(),
            n as isize,
            1,
            w.as_ptr(),
            k as isize,
            1,
            0.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
    if relu {
        out[..m * n].iter_mut().for_each(|v| *v = v.max(0.0));
    }
}

/// Image pixels per cell of the backend's map: the network is full resolution, its head is
/// evaluated on this grid (lifting samples one cell per point).
pub const CELL_STRIDE: usize = 2;

/// ALIKE as a dense backend: descriptors of the view's image on a [`CELL_STRIDE`] grid.
impl DenseBackend for Alike {
    fn feature_map(&self, view: &View, _voxel: f32, _at: &[(f64, f64)]) -> Result<FeatureMap> {
        Ok(self.dense(&view.image, CELL_STRIDE)?.feature_map(CELL_STRIDE))
    }
}

/// The loader of the table's row: one size from the folder (or the file), placed on `device`.
pub fn load_backend(at: &LoadRequest) -> Result<Arc<dyn LoadedFeatures>> {
    let size: AlikeSize = match at.variant {
        Some(s) => s.parse().map_err(|why| Error::invalid_argument("alike_size", s, why))?,
        None => AlikeSize::T,
    };
    let m = Alike::load(at.path, size)?.place(at.device, at.dtype)?;
    tracing::info!(file = %m.path().display(), %size, "ALIKE loaded");
    let (file, parameters, placed) = (m.path().to_path_buf(), m.parameters(), m.placement());
    Ok(Loaded::shared(m, &file, parameters, placed))
}
