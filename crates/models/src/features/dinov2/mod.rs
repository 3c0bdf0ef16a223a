//! DINOv2 ViT patch features, read from a weights folder: on the CPU through the project's own
//! kernels (`super::vit`: exactly transformers' computation, in about half of transformers'
//! time at 518x518 on 2 threads here), on other devices through candle-transformers'
//! `DinoVisionTransformer`.
//!
//! The folder is what `facebook/dinov2-small` ships (transformers `Dinov2Model`: `config.json` +
//! `model.safetensors`), or a torch-hub checkpoint in the key layout candle-transformers uses
//! natively (`pos_embed`, `blocks.N.attn.qkv.weight`, ...; `config.json` optional). transformers
//! keys are renamed onto candle's `DinoVisionTransformer` and the separate query/key/value
//! projections fused into its `qkv`.
//!
//! Where candle-transformers 0.11.1 computes something else than transformers, and what gpcr does
//! on that (non-CPU) path; the CPU forward has none of these differences:
//! * LayerNorm eps is hard-coded to 1e-5 (DINOv2 uses 1e-6). LayerNorm(s x) with eps e equals
//!   LayerNorm(x) with eps e / s^2, and every block adds `gamma * f(LayerNorm(x))` to its input,
//!   so scaling the embeddings (patch projection, cls token, position embeddings) and both layer
//!   scales by s = sqrt(1e-5 / eps) runs the whole network on s times the residual stream with
//!   exactly the checkpoint's eps. Only the normed outputs are used, which do not see s.
//! * Position embeddings are interpolated (nearest, not bicubic; height and width swapped) for any
//!   input other than 518x518: every image is resized to exactly 518x518, where neither library
//!   interpolates. Non-square views are squashed, and the 37x37 patch grid mapped back onto the
//!   view's own pixel grid when upsampling.
//! * Its MLP uses the tanh approximation of GELU; DINOv2 checkpoints say `gelu` (erf). This is not
//!   corrected (it is inside candle's block); on the parity fixture the two differ by a relative
//!   L2 of 5e-5 (tests/fixtures/dinov2/README.md); on a full-size ViT-S/14 with random weights
//!   scaled so the MLP inputs have a standard deviation of 1.5, 9.5e-5 (torch, swapping the
//!   activation; patch-token cosines >= 0.9999997). Configs that ask for the tanh GELU
//!   (`gelu_pytorch_tanh`, `gelu_new`) run exactly.
//! * Its `forward` is the ImageNet classifier and needs a 1000-class head: the head is built from
//!   zeros and never run; features come from `get_intermediate_layers` (last block, final norm).

mod checkpoint;
mod config;
mod upsample;

use super::cnn::{refuse_leftovers, unavailable};
use super::dense::{DenseBackend, LoadRequest, Loaded, LoadedFeatures};
use super::lift::{FeatureMap, View};
use super::vit::Vit;
use crate::error::{Error, Result};
use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use candle_transformers::models::dinov2::DinoVisionTransformer;
use image::RgbImage;
use rayon::prelude::*;
use serde::Deserialize;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use checkpoint::*;
use config::*;
pub use config::{Arch, Gelu};
pub use upsample::upsample;

/// Side of the square the model sees: candle-transformers builds exactly 518/14 = 37x37 position
/// embeddings, and at 518 neither it nor transformers interpolates them.
pub const INPUT_SIZE: u32 = 518;
/// Pixels per patch side (hard-coded in candle-transformers).
pub const PATCH_SIZE: usize = 14;
/// Patches per side of the input.
pub const GRID: usize = INPUT_SIZE as usize / PATCH_SIZE;
/// Position embeddings: one per patch plus the cls token.
const POSITIONS: usize = GRID * GRID + 1;
/// candle-transformers' LayerNorm eps.
const CANDLE_EPS: f64 = 1e-5;
/// Classes of the head candle-transformers insists on building.
const HEAD_CLASSES: usize = 1000;
/// Every DINOv2 size (S/B/L/g) uses 64-dimensional attention heads: how the head count of a
/// torch-hub checkpoint without `config.json` is recovered from its width.
const HUB_HEAD_DIM: usize = 64;
/// torch-hub DINOv2 LayerNorm eps.
const HUB_EPS: f64 = 1e-6;
/// ImageNet mean and std (transformers' BitImageProcessor settings for DINOv2).
pub const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const STD: [f32; 3] = [0.229, 0.224, 0.225];
/// Image pixels per cell of the backend's feature map.
pub const CELL_STRIDE: u32 = 4;
/// Weight file names looked for, full precision first (half precision is upcast on load).
const WEIGHT_FILES: &[&str] = &["model.safetensors", "model.fp16.safetensors"];
/// transformers tensors the feature extractor has no use for (the masked-image-modelling token).
const IGNORED_TRANSFORMERS: &[&str] = &["embeddings.mask_token"];
/// torch-hub tensors likewise (the head is replaced by zeros, see above).
const IGNORED_HUB: &[&str] = &["mask_token", "head.weight", "head.bias"];

/// Patch tokens on the model's square patch grid (row-major `(grid_h, grid_w)`, `dim` floats
/// each): the last block's output after the final LayerNorm, i.e. transformers'
/// `last_hidden_state[:, 1:]`, not L2-normalised.
#[derive(Debug, Clone)]
pub struct PatchGrid {
    pub grid_h: usize,
    pub grid_w: usize,
    pub dim: usize,
    pub data: Vec<f32>,
}

impl PatchGrid {
    pub fn at(&self, x: usize, y: usize) -> &[f32] {
        let i = (y * self.grid_w + x) * self.dim;
        &self.data[i..i + self.dim]
    }
}

/// Which forward runs the model.
enum Net {
    /// The project's own CPU kernels (`super::vit`).
    Cpu(Vit),
    /// candle-transformers' blocks, for other devices.
    Candle(DinoVisionTransformer),
}

/// A loaded DINOv2 ViT.
pub struct Dinov2 {
    model: Net,
    arch: Arch,
    device: Device,
    dtype: DType,
    path: PathBuf,
    /// Tensor elements in the checkpoint.
    parameters: usize,
}

impl std::fmt::Debug for Dinov2 {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Dinov2").field("arch", &self.arch).field("path", &self.path).finish()
    }
}

impl Dinov2 {
    /// Load a weights folder (transformers or torch-hub layout, see the module note) onto `device`.
    pub fn load(dir: &Path, device: &Device) -> Result<Self> {
        Self::load_on(dir, device, !device.is_cpu(), DType::F32)
    }

    /// `load` in a precision: a GPU runs candle-transformers' blocks in `dtype`; the CPU keeps
    /// the project's f32 forward whatever `dtype` says (it is the faster path there).
    pub fn load_in(dir: &Path, device: &Device, dtype: DType) -> Result<Self> {
        crate::device::check_precision(device, dtype)?;
        Self::load_on(dir, device, !device.is_cpu(), if device.is_cpu() { DType::F32 } else { dtype })
    }

    /// `load` with candle-transformers' blocks on any device (what non-CPU devices run; on the
    /// CPU only for comparisons: `gpcr bench features` times both forwards).
    pub fn load_candle_blocks(dir: &Path, device: &Device, dtype: DType) -> Result<Self> {
        crate::device::check_precision(device, dtype)?;
        Self::load_on(dir, device, true, dtype)
    }

    /// `load`, choosing candle-transformers' forward or the CPU one (tests compare the two).
    fn load_on(dir: &Path, device: &Device, candle: bool, dtype: DType) -> Result<Self> {
        if !dir.is_dir() {
            return Err(unavailable(
                dir,
                "not found: DINOv2 weights are absent (expected a folder with config.json and model.safetensors, as facebook/dinov2-small ships)",
            ));
        }
        let Some(file) = WEIGHT_FILES.iter().map(|n| dir.join(n)).find(|p| p.is_file()) else {
            let why = if dir.join("pytorch_model.bin").is_file() {
                "only a PyTorch pickle (pytorch_model.bin) is present; gpcr reads safetensors only"
            } else {
                "no weight file found"
            };
            return Err(unavailable(
                dir,
                format!("{why}; looked for {}: DINOv2 weights are absent", WEIGHT_FILES.join(", ")),
            ));
        };
        let tensors: HashMap<String, Tensor> = candle_core::safetensors::load(&file, &Device::Cpu)
            .and_then(|m| m.into_iter().map(|(k, v)| Ok((k, v.to_dtype(DType::F32)?))).collect())
            .map_err(|e| unavailable(&file, format!("cannot read safetensors: {e}")))?;
        let parameters = tensors.values().map(Tensor::elem_count).sum();
        let (arch, mapped) = if tensors.contains_key("pos_embed") {
            let arch = hub_arch(&tensors, &file)?;
            (arch, from_hub(tensors, &arch, &file)?)
        } else {
            let arch = HfConfig::read(&dir.join("config.json"))?.arch(&dir.join("config.json"))?;
            (arch, from_transformers(tensors, &arch, &file)?)
        };
        if !candle {
            let vit =
                Vit::new(mapped, &arch).map_err(|e| unavailable(&file, format!("preparing weights: {e}")))?;
            return Ok(Dinov2 {
                model: Net::Cpu(vit),
                arch,
                device: device.clone(),
                dtype: DType::F32,
                path: dir.to_path_buf(),
                parameters,
            });
        }
        if arch.gelu == Gelu::Erf {
            tracing::debug!(
                file = %file.display(),
                "DINOv2 checkpoint uses the erf GELU; candle-transformers computes the tanh approximation"
            );
        }
        let mapped = adapt_to_candle(mapped, &arch)
            .map_err(|e| unavailable(&file, format!("preparing weights: {e}")))?;
        let vb = VarBuilder::from_tensors(mapped, dtype, device);
        let model = DinoVisionTransformer::new(vb, arch.depth, arch.dim, arch.heads)
            .map_err(|e| unavailable(&file, format!("building the DINOv2 model: {e}")))?;
        let path = dir.to_path_buf();
        Ok(Dinov2 { model: Net::Candle(model), arch, device: device.clone(), dtype, path, parameters })
    }

    pub fn arch(&self) -> &Arch {
        &self.arch
    }

    /// Where the network runs (`cpu`, `cuda:N`) and in which precision.
    pub fn placement(&self) -> (String, &'static str) {
        (crate::device::device_name(&self.device), self.dtype.as_str())
    }

    /// Tensor elements in the checkpoint.
    pub fn parameters(&self) -> usize {
        self.parameters
    }

    /// The model input for an image: resized to 518x518 (bicubic; skipped when already that
    /// size), rescaled by 1/255 and ImageNet-normalised as transformers' image processor does.
    /// Shape `(1, 3, 518, 518)` on the model's device.
    pub fn pixel_values(&self, image: &RgbImage) -> Result<Tensor> {
        let (w, h) = image.dimensions();
        if w == 0 || h == 0 {
            return Err(Error::invalid_argument("image", format!("{w}x{h}"), "is empty"));
        }
        let side = INPUT_SIZE;
        let resized;
        let img = if (w, h) == (side, side) {
            image
        } else {
            resized = image::imageops::resize(image, side, side, image::imageops::FilterType::CatmullRom);
            &resized
        };
        let n = (side * side) as usize;
        let mut data = vec![0f32; 3 * n];
        for (i, p) in img.pixels().enumerate() {
            for c in 0..3 {
                // The same f32 operations, in the same order, as torch on the reference side.
                data[c * n + i] = (p.0[c] as f32 / 255.0 - MEAN[c]) / STD[c];
            }
        }
        Tensor::from_vec(data, (1, 3, side as usize, side as usize), &self.device)
            .and_then(|t| t.to_dtype(self.dtype))
            .map_err(|e| Error::internal(format!("dinov2 input: {e}")))
    }

    /// Patch tokens `(37 * 37, dim)` of a `(1, 3, 518, 518)` input (see [`PatchGrid`]).
    pub fn patch_tokens(&self, pixels: &Tensor) -> Result<Tensor> {
        let side = INPUT_SIZE as usize;
        if pixels.dims() != [1, 3, side, side] {
            // Any other size would make candle interpolate the position embeddings (see above).
            let why = "must be (1, 3, 518, 518): use pixel_values";
            return Err(Error::invalid_argument("pixels", format!("{:?}", pixels.dims()), why));
        }
        let run = || -> candle_core::Result<Tensor> {
            match &self.model {
                Net::Cpu(vit) => {
                    let px = pixels.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
                    Tensor::from_vec(vit.forward(&px), (GRID * GRID, self.arch.dim), &Device::Cpu)
                }
                Net::Candle(model) => {
                    let last = self.arch.depth - 1;
                    // (layers, batch, tokens, dim) with layers = batch = 1.
                    let out = model.get_intermediate_layers(pixels, &[last], false, false, true)?;
                    crate::device::ensure_on(&out, &self.device, "the DINOv2 patch tokens")
                        .map_err(|e| candle_core::Error::Msg(e.message))?;
                    out.squeeze(0)?.squeeze(0)?.to_device(&Device::Cpu)?.to_dtype(DType::F32)
                }
            }
        };
        run().map_err(|e| Error::internal(format!("dinov2 forward: {e}")))
    }

    /// Patch tokens of an image on the 37x37 grid of its 518x518 resize.
    pub fn patch_features(&self, image: &RgbImage) -> Result<PatchGrid> {
        let tokens = self.patch_tokens(&self.pixel_values(image)?)?;
        let data = tokens
            .flatten_all()
            .and_then(|t| t.to_vec1::<f32>())
            .map_err(|e| Error::internal(format!("dinov2 output: {e}")))?;
        Ok(PatchGrid { grid_h: GRID, grid_w: GRID, dim: self.arch.dim, data })
    }
}

/// The loader of the table's row: the weights folder on `device` (DINOv2 has no variant).
pub fn load_backend(at: &LoadRequest) -> Result<Arc<dyn LoadedFeatures>> {
    let m = Dinov2::load_in(at.path, at.device, at.dtype)?;
    tracing::info!(folder = %at.path.display(), "DINOv2 loaded");
    let (parameters, placed) = (m.parameters, m.placement());
    Ok(Loaded::shared(m, at.path, parameters, placed))
}

#[cfg(test)]
mod tests;
