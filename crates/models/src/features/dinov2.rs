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

use super::backend::DenseBackend;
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

/// Which GELU the checkpoint was trained with (candle always computes the tanh one).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Gelu {
    Tanh,
    Erf,
}

/// The architecture read from `config.json` (or a hub checkpoint's shapes), already checked
/// against what candle-transformers can run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Arch {
    pub dim: usize,
    pub depth: usize,
    pub heads: usize,
    pub eps: f64,
    pub gelu: Gelu,
}

/// A size transformers accepts as one number or as (height, width).
#[derive(Debug, Clone, Deserialize)]
#[serde(untagged)]
enum Size {
    One(usize),
    Two(Vec<usize>),
}

impl Size {
    fn square(&self) -> Option<usize> {
        match self {
            Size::One(s) => Some(*s),
            Size::Two(v) if v.len() == 2 && v[0] == v[1] => Some(v[0]),
            Size::Two(_) => None,
        }
    }

    fn shown(&self) -> String {
        match self {
            Size::One(s) => s.to_string(),
            Size::Two(v) => format!("{v:?}"),
        }
    }
}

fn d_768() -> usize {
    768
}
fn d_12() -> usize {
    12
}
fn d_mlp() -> f64 {
    4.0
}
fn d_act() -> String {
    "gelu".into()
}
fn d_eps() -> f64 {
    1e-6
}
fn d_image() -> Size {
    Size::One(224)
}
fn d_patch() -> Size {
    Size::One(14)
}
fn d_3() -> usize {
    3
}
fn d_true() -> bool {
    true
}

/// transformers' `Dinov2Config`: each default is the Python class's, so an omitted field means
/// the same here as there.
#[derive(Debug, Clone, Deserialize)]
struct HfConfig {
    #[serde(default)]
    model_type: Option<String>,
    #[serde(default = "d_768")]
    hidden_size: usize,
    #[serde(default = "d_12")]
    num_hidden_layers: usize,
    #[serde(default = "d_12")]
    num_attention_heads: usize,
    #[serde(default = "d_mlp")]
    mlp_ratio: f64,
    #[serde(default = "d_act")]
    hidden_act: String,
    #[serde(default = "d_eps")]
    layer_norm_eps: f64,
    #[serde(default = "d_image")]
    image_size: Size,
    #[serde(default = "d_patch")]
    patch_size: Size,
    #[serde(default = "d_3")]
    num_channels: usize,
    #[serde(default = "d_true")]
    qkv_bias: bool,
    #[serde(default)]
    use_swiglu_ffn: bool,
}

use super::cnn::{refuse_leftovers, unavailable};

fn bad_field(path: &Path, field: &str, value: impl std::fmt::Display, why: &str) -> Error {
    unavailable(path, format!("{field} = {value}: {why}")).with("field", field)
}

impl HfConfig {
    fn read(path: &Path) -> Result<HfConfig> {
        let text = std::fs::read_to_string(path).map_err(|e| {
            if e.kind() == std::io::ErrorKind::NotFound {
                unavailable(
                    path,
                    "not found: a transformers Dinov2Model folder needs config.json next to model.safetensors",
                )
            } else {
                Error::io(path, &e)
            }
        })?;
        serde_json::from_str(&text)
            .map_err(|e| unavailable(path, format!("not a valid transformers Dinov2Config: {e}")))
    }

    /// Refuse whatever candle-transformers' `DinoVisionTransformer` would run differently.
    fn arch(&self, path: &Path) -> Result<Arch> {
        if let Some(t) = &self.model_type
            && t != "dinov2"
        {
            return Err(bad_field(
                path,
                "model_type",
                t,
                "expected \"dinov2\" (candle-transformers' DINOv2 has no register tokens)",
            ));
        }
        if self.patch_size.square() != Some(PATCH_SIZE) {
            let why = "candle-transformers' DINOv2 has 14x14 patches only";
            return Err(bad_field(path, "patch_size", self.patch_size.shown(), why));
        }
        if self.image_size.square() != Some(INPUT_SIZE as usize) {
            let why = "candle-transformers' DINOv2 has position embeddings for 518x518 only (as facebook/dinov2-* ship)";
            return Err(bad_field(path, "image_size", self.image_size.shown(), why));
        }
        if self.num_channels != 3 {
            return Err(bad_field(path, "num_channels", self.num_channels, "expected 3 (RGB)"));
        }
        if self.mlp_ratio != 4.0 {
            let why = "candle-transformers' DINOv2 MLP is 4x wide";
            return Err(bad_field(path, "mlp_ratio", self.mlp_ratio, why));
        }
        if self.use_swiglu_ffn {
            let why = "SwiGLU MLPs (ViT-g) are not in candle-transformers' DINOv2";
            return Err(bad_field(path, "use_swiglu_ffn", true, why));
        }
        if !self.qkv_bias {
            let why = "candle-transformers' DINOv2 attention has biases";
            return Err(bad_field(path, "qkv_bias", false, why));
        }
        let (dim, heads, depth) = (self.hidden_size, self.num_attention_heads, self.num_hidden_layers);
        if dim == 0 || heads == 0 || dim % heads != 0 {
            let why = format!("hidden_size {dim} must be a positive multiple of num_attention_heads");
            return Err(bad_field(path, "num_attention_heads", heads, &why));
        }
        if depth == 0 {
            return Err(bad_field(path, "num_hidden_layers", depth, "must be at least 1"));
        }
        let eps = self.layer_norm_eps;
        if !(eps.is_finite() && eps > 0.0) {
            return Err(bad_field(path, "layer_norm_eps", eps, "must be positive"));
        }
        let gelu = match self.hidden_act.as_str() {
            "gelu" => Gelu::Erf,
            "gelu_pytorch_tanh" | "gelu_new" => Gelu::Tanh,
            other => {
                let why =
                    "expected gelu, gelu_pytorch_tanh or gelu_new (candle-transformers' DINOv2 uses GELU)";
                return Err(bad_field(path, "hidden_act", format!("{other:?}"), why));
            }
        };
        Ok(Arch { dim, depth, heads, eps, gelu })
    }
}

/// The tensors of a weight file, taken one by one with their expected shapes so that a missing
/// or misshapen tensor is reported by its name in the file.
struct Take<'a> {
    tensors: HashMap<String, Tensor>,
    file: &'a Path,
    what: &'static str,
}

impl Take<'_> {
    fn take(&mut self, name: &str, shape: &[usize]) -> Result<Tensor> {
        let Some(t) = self.tensors.remove(name) else {
            return Err(unavailable(
                self.file,
                format!("no tensor {name} (expected shape {shape:?}): not a {} checkpoint", self.what),
            )
            .with("tensor", name));
        };
        if t.dims() != shape {
            let got = t.dims().to_vec();
            return Err(unavailable(
                self.file,
                format!(
                    "tensor {name} has shape {got:?}, expected {shape:?} for the configured architecture"
                ),
            )
            .with("tensor", name));
        }
        Ok(t)
    }

    /// Fail on tensors nothing asked for: another architecture (register tokens, SwiGLU...) must
    /// not run as a half-loaded DINOv2.
    fn finish(self, ignored: &[&str]) -> Result<()> {
        let left: Vec<String> = self.tensors.into_keys().filter(|k| !ignored.contains(&k.as_str())).collect();
        refuse_leftovers(self.file, left, |n, some| {
            format!(
                "{n} tensors are not part of a plain {} (e.g. {some}): unsupported variant or wrong folder",
                self.what
            )
        })
    }
}

/// Candle-layout names and shapes of one block.
fn block_shapes(i: usize, d: usize) -> Vec<(String, Vec<usize>)> {
    let p = format!("blocks.{i}.");
    [
        ("norm1.weight", vec![d]),
        ("norm1.bias", vec![d]),
        ("attn.qkv.weight", vec![3 * d, d]),
        ("attn.qkv.bias", vec![3 * d]),
        ("attn.proj.weight", vec![d, d]),
        ("attn.proj.bias", vec![d]),
        ("ls1.gamma", vec![d]),
        ("norm2.weight", vec![d]),
        ("norm2.bias", vec![d]),
        ("mlp.fc1.weight", vec![4 * d, d]),
        ("mlp.fc1.bias", vec![4 * d]),
        ("mlp.fc2.weight", vec![d, 4 * d]),
        ("mlp.fc2.bias", vec![d]),
        ("ls2.gamma", vec![d]),
    ]
    .into_iter()
    .map(|(n, s)| (format!("{p}{n}"), s))
    .collect()
}

/// Every tensor candle-transformers' `DinoVisionTransformer` asks for except the head.
fn candle_shapes(a: &Arch) -> Vec<(String, Vec<usize>)> {
    let d = a.dim;
    let mut v = vec![
        ("cls_token".to_string(), vec![1, 1, d]),
        ("pos_embed".to_string(), vec![1, POSITIONS, d]),
        ("patch_embed.proj.weight".to_string(), vec![d, 3, PATCH_SIZE, PATCH_SIZE]),
        ("patch_embed.proj.bias".to_string(), vec![d]),
        ("norm.weight".to_string(), vec![d]),
        ("norm.bias".to_string(), vec![d]),
    ];
    (0..a.depth).for_each(|i| v.extend(block_shapes(i, d)));
    v
}

/// Where a candle-layout tensor comes from in a transformers checkpoint.
enum Source {
    One(String),
    /// Query, key and value, stacked on the output axis (candle splits its qkv output as
    /// [q; k; v], each head a contiguous slice, like transformers' own split).
    Qkv([String; 3]),
}

fn transformers_source(candle: &str) -> Option<Source> {
    let fixed = match candle {
        "cls_token" => Some("embeddings.cls_token"),
        "pos_embed" => Some("embeddings.position_embeddings"),
        "patch_embed.proj.weight" => Some("embeddings.patch_embeddings.projection.weight"),
        "patch_embed.proj.bias" => Some("embeddings.patch_embeddings.projection.bias"),
        "norm.weight" => Some("layernorm.weight"),
        "norm.bias" => Some("layernorm.bias"),
        _ => None,
    };
    if let Some(f) = fixed {
        return Some(Source::One(f.to_string()));
    }
    let (i, part) = candle.strip_prefix("blocks.")?.split_once('.')?;
    let layer = format!("encoder.layer.{i}.");
    if let Some(kind) = part.strip_prefix("attn.qkv.") {
        let qkv = ["query", "key", "value"].map(|q| format!("{layer}attention.attention.{q}.{kind}"));
        return Some(Source::Qkv(qkv));
    }
    let part = match part {
        "attn.proj.weight" => "attention.output.dense.weight",
        "attn.proj.bias" => "attention.output.dense.bias",
        "ls1.gamma" => "layer_scale1.lambda1",
        "ls2.gamma" => "layer_scale2.lambda1",
        "norm1.weight" | "norm1.bias" | "norm2.weight" | "norm2.bias" => part,
        "mlp.fc1.weight" | "mlp.fc1.bias" | "mlp.fc2.weight" | "mlp.fc2.bias" => part,
        _ => return None,
    };
    Some(Source::One(format!("{layer}{part}")))
}

/// transformers `Dinov2Model` tensors renamed onto candle's layout, query/key/value fused.
fn from_transformers(
    tensors: HashMap<String, Tensor>,
    a: &Arch,
    file: &Path,
) -> Result<HashMap<String, Tensor>> {
    let mut t = Take { tensors, file, what: "transformers Dinov2Model" };
    let mut out = HashMap::new();
    for (name, shape) in candle_shapes(a) {
        let tensor = match transformers_source(&name) {
            Some(Source::One(src)) => t.take(&src, &shape)?,
            Some(Source::Qkv(srcs)) => {
                // Each of the three has a third of the fused output rows.
                let one: Vec<usize> = std::iter::once(a.dim).chain(shape.iter().skip(1).copied()).collect();
                let parts = srcs.iter().map(|s| t.take(s, &one)).collect::<Result<Vec<_>>>()?;
                Tensor::cat(&parts, 0).map_err(|e| unavailable(file, format!("fusing {name}: {e}")))?
            }
            None => return Err(Error::internal(format!("dinov2: no transformers name for {name}"))),
        };
        out.insert(name, tensor);
    }
    t.finish(IGNORED_TRANSFORMERS)?;
    Ok(out)
}

/// A torch-hub checkpoint already has candle's names: only checked.
fn from_hub(tensors: HashMap<String, Tensor>, a: &Arch, file: &Path) -> Result<HashMap<String, Tensor>> {
    let mut t = Take { tensors, file, what: "torch-hub DINOv2" };
    let mut out = HashMap::new();
    for (name, shape) in candle_shapes(a) {
        let tensor = t.take(&name, &shape)?;
        out.insert(name, tensor);
    }
    t.finish(IGNORED_HUB)?;
    Ok(out)
}

/// A hub checkpoint's architecture from its shapes (it ships no config): width from the cls
/// token, depth from the blocks present, heads from DINOv2's 64-wide heads.
fn hub_arch(tensors: &HashMap<String, Tensor>, file: &Path) -> Result<Arch> {
    let dims = tensors.get("cls_token").map(|t| t.dims().to_vec());
    let dim = match dims.as_deref() {
        Some([1, 1, d]) if *d > 0 && d % HUB_HEAD_DIM == 0 => *d,
        other => {
            return Err(unavailable(
                file,
                format!("cls_token has shape {other:?}, expected [1, 1, a multiple of {HUB_HEAD_DIM}]"),
            ));
        }
    };
    let depth = (0..).take_while(|i| tensors.contains_key(&format!("blocks.{i}.norm1.weight"))).count();
    if depth == 0 {
        return Err(unavailable(file, "no blocks.0.norm1.weight: not a torch-hub DINOv2 checkpoint"));
    }
    Ok(Arch { dim, depth, heads: dim / HUB_HEAD_DIM, eps: HUB_EPS, gelu: Gelu::Erf })
}

/// Run candle's eps-1e-5 LayerNorms as the checkpoint's eps (see the module note): scale the
/// residual stream by s = sqrt(1e-5 / eps) at its sources (embeddings) and at every update
/// (layer scales). Adds the never-run zero head candle's constructor asks for.
fn adapt_to_candle(mut t: HashMap<String, Tensor>, a: &Arch) -> candle_core::Result<HashMap<String, Tensor>> {
    let s = (CANDLE_EPS / a.eps).sqrt();
    let mut scaled = vec!["cls_token".to_string(), "pos_embed".into()];
    scaled.extend(["patch_embed.proj.weight".into(), "patch_embed.proj.bias".into()]);
    for i in 0..a.depth {
        scaled.extend([format!("blocks.{i}.ls1.gamma"), format!("blocks.{i}.ls2.gamma")]);
    }
    for name in scaled {
        if let Some(x) = t.remove(&name) {
            t.insert(name, x.affine(s, 0.0)?);
        }
    }
    t.insert("head.weight".into(), Tensor::zeros((HEAD_CLASSES, 2 * a.dim), DType::F32, &Device::Cpu)?);
    t.insert("head.bias".into(), Tensor::zeros(HEAD_CLASSES, DType::F32, &Device::Cpu)?);
    Ok(t)
}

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
        Ok(Dinov2 { model: Net::Candle(model), arch, device: device.clone(), dtype, path: dir.to_path_buf() })
    }

    pub fn arch(&self) -> &Arch {
        &self.arch
    }

    /// Where the network runs (`cpu`, `cuda:N`) and in which precision.
    pub fn placement(&self) -> (String, &'static str) {
        (crate::device::device_name(&self.device), self.dtype.as_str())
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

/// Patch-grid coordinate of pixel `u` of an axis of `len` pixels when that axis was resized to
/// `patches * PATCH_SIZE` input pixels: pixel centres map onto input pixel centres, patch `p` is
/// centred on input pixel `14 p + 6.5`. Clamped to the grid (edge patches extend to the border).
fn grid_coord(u: f64, len: u32, patches: usize) -> f64 {
    let side = (patches * PATCH_SIZE) as f64;
    let input = (u + 0.5) * side / len as f64 - 0.5;
    ((input - (PATCH_SIZE as f64 - 1.0) / 2.0) / PATCH_SIZE as f64).clamp(0.0, (patches - 1) as f64)
}

/// A feature map on a `width x height` pixel grid (cells of `stride` pixels, cell (x, y) at pixel
/// (x * stride, y * stride)), bilinear in the patch grid, each cell L2-normalised (cosine is
/// what the fusion compares; the norm of a LayerNorm output carries no information).
pub fn upsample(grid: &PatchGrid, width: u32, height: u32, stride: u32) -> FeatureMap {
    let stride = stride.max(1);
    let (mw, mh) = (width.div_ceil(stride), height.div_ceil(stride));
    let dim = grid.dim;
    let axis = |n: u32, len: u32, patches: usize| -> Vec<(usize, usize, f32)> {
        (0..n)
            .map(|i| {
                let g = grid_coord((i * stride) as f64, len, patches);
                let g0 = g.floor() as usize;
                (g0, (g0 + 1).min(patches - 1), (g - g0 as f64) as f32)
            })
            .collect()
    };
    let xs = axis(mw, width, grid.grid_w);
    let ys = axis(mh, height, grid.grid_h);
    let mut data = vec![0f32; (mw * mh) as usize * dim];
    if dim > 0 {
        data.par_chunks_mut(dim).enumerate().for_each(|(c, out)| {
            let (x0, x1, fx) = xs[c % mw as usize];
            let (y0, y1, fy) = ys[c / mw as usize];
            for (x, y, w) in [
                (x0, y0, (1.0 - fx) * (1.0 - fy)),
                (x1, y0, fx * (1.0 - fy)),
                (x0, y1, (1.0 - fx) * fy),
                (x1, y1, fx * fy),
            ] {
                out.iter_mut().zip(grid.at(x, y)).for_each(|(o, f)| *o += w * f);
            }
            let norm = out.iter().map(|v| v * v).sum::<f32>().sqrt();
            if norm > 0.0 {
                out.iter_mut().for_each(|v| *v /= norm);
            }
        });
    }
    FeatureMap {
        width: mw,
        height: mh,
        dim,
        stride: stride as f64,
        data,
        valid: vec![true; (mw * mh) as usize],
    }
}

/// DINOv2 as a dense backend: patch features of the view's image, upsampled onto the camera's
/// pixel grid (the view keeps its image on that grid) at [`CELL_STRIDE`].
pub struct Dinov2Backend(pub Arc<Dinov2>);

impl DenseBackend for Dinov2Backend {
    fn feature_map(&self, view: &View, _voxel: f32, _at: &[(f64, f64)]) -> Result<FeatureMap> {
        let (w, h) = (view.camera.width, view.camera.height);
        if w == 0 || h == 0 {
            return Err(Error::invalid_argument("camera", format!("{w}x{h}"), "has no pixels"));
        }
        let grid = self.0.patch_features(&view.image)?;
        Ok(upsample(&grid, w, h, CELL_STRIDE))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::ErrorCode;

    const D: usize = 4;

    fn arch(depth: usize) -> Arch {
        Arch { dim: D, depth, heads: 2, eps: 1e-6, gelu: Gelu::Tanh }
    }

    /// Deterministic distinct values, so a swapped or transposed tensor shows.
    fn filled(shape: &[usize], seed: usize) -> Tensor {
        let n: usize = shape.iter().product();
        let v: Vec<f32> =
            (0..n).map(|i| (((i * 7919 + seed * 104729) % 1000) as f32 / 1000.0 - 0.5) * 0.2).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    /// A transformers-layout `Dinov2Model` state dict of width `D`.
    fn transformers_weights(depth: usize) -> HashMap<String, Tensor> {
        transformers_weights_of(D, depth)
    }

    fn transformers_weights_of(d: usize, depth: usize) -> HashMap<String, Tensor> {
        let mut m: Vec<(String, Vec<usize>)> = vec![
            ("embeddings.cls_token".into(), vec![1, 1, d]),
            ("embeddings.mask_token".into(), vec![1, d]),
            ("embeddings.position_embeddings".into(), vec![1, POSITIONS, d]),
            ("embeddings.patch_embeddings.projection.weight".into(), vec![d, 3, 14, 14]),
            ("embeddings.patch_embeddings.projection.bias".into(), vec![d]),
            ("layernorm.weight".into(), vec![d]),
            ("layernorm.bias".into(), vec![d]),
        ];
        for i in 0..depth {
            let p = format!("encoder.layer.{i}.");
            for (n, s) in [
                ("norm1.weight", vec![d]),
                ("norm1.bias", vec![d]),
                ("attention.attention.query.weight", vec![d, d]),
                ("attention.attention.query.bias", vec![d]),
                ("attention.attention.key.weight", vec![d, d]),
                ("attention.attention.key.bias", vec![d]),
                ("attention.attention.value.weight", vec![d, d]),
                ("attention.attention.value.bias", vec![d]),
                ("attention.output.dense.weight", vec![d, d]),
                ("attention.output.dense.bias", vec![d]),
                ("layer_scale1.lambda1", vec![d]),
                ("norm2.weight", vec![d]),
                ("norm2.bias", vec![d]),
                ("mlp.fc1.weight", vec![4 * d, d]),
                ("mlp.fc1.bias", vec![4 * d]),
                ("mlp.fc2.weight", vec![d, 4 * d]),
                ("mlp.fc2.bias", vec![d]),
                ("layer_scale2.lambda1", vec![d]),
            ] {
                m.push((format!("{p}{n}"), s));
            }
        }
        m.into_iter().enumerate().map(|(i, (n, s))| (n, filled(&s, i))).collect()
    }

    fn config(depth: usize) -> serde_json::Value {
        serde_json::json!({
            "model_type": "dinov2", "hidden_size": D, "num_hidden_layers": depth,
            "num_attention_heads": 2, "mlp_ratio": 4, "hidden_act": "gelu_pytorch_tanh",
            "layer_norm_eps": 1e-6, "image_size": 518, "patch_size": 14, "use_swiglu_ffn": false
        })
    }

    fn folder(weights: &HashMap<String, Tensor>, config: Option<&serde_json::Value>) -> tempfile::TempDir {
        let dir = tempfile::tempdir().unwrap();
        candle_core::safetensors::save(weights, dir.path().join("model.safetensors")).unwrap();
        if let Some(c) = config {
            std::fs::write(dir.path().join("config.json"), c.to_string()).unwrap();
        }
        dir
    }

    fn values(t: &Tensor) -> Vec<f32> {
        t.flatten_all().unwrap().to_vec1().unwrap()
    }

    #[test]
    fn transformers_keys_map_onto_candle_layout_with_fused_qkv() {
        let w = transformers_weights(2);
        let a = arch(2);
        let m = from_transformers(w.clone(), &a, Path::new("model.safetensors")).unwrap();
        let mut want: Vec<String> = candle_shapes(&a).into_iter().map(|(n, _)| n).collect();
        let mut got: Vec<String> = m.keys().cloned().collect();
        want.sort();
        got.sort();
        assert_eq!(got, want);
        let q = &w["encoder.layer.1.attention.attention.query.weight"];
        let k = &w["encoder.layer.1.attention.attention.key.weight"];
        let v = &w["encoder.layer.1.attention.attention.value.weight"];
        let fused = Tensor::cat(&[q, k, v], 0).unwrap();
        assert_eq!(values(&m["blocks.1.attn.qkv.weight"]), values(&fused));
        let qb = values(&w["encoder.layer.0.attention.attention.query.bias"]);
        assert_eq!(values(&m["blocks.0.attn.qkv.bias"])[..D], qb[..]);
        assert_eq!(values(&m["blocks.0.ls2.gamma"]), values(&w["encoder.layer.0.layer_scale2.lambda1"]));
        assert_eq!(values(&m["pos_embed"]), values(&w["embeddings.position_embeddings"]));
        assert_eq!(values(&m["norm.bias"]), values(&w["layernorm.bias"]));
    }

    #[test]
    fn eps_is_moved_into_the_residual_stream_scale() {
        let w = transformers_weights(1);
        let a = arch(1);
        let m = from_transformers(w.clone(), &a, Path::new("m")).unwrap();
        let t = adapt_to_candle(m, &a).unwrap();
        let s = 10f32.sqrt(); // sqrt(1e-5 / 1e-6)
        let lam = values(&w["encoder.layer.0.layer_scale1.lambda1"]);
        for (g, l) in values(&t["blocks.0.ls1.gamma"]).iter().zip(&lam) {
            assert!((g - l * s).abs() < 1e-6, "{g} vs {l} * {s}");
        }
        let cls = values(&w["embeddings.cls_token"]);
        assert!((values(&t["cls_token"])[0] - cls[0] * s).abs() < 1e-6);
        // LayerNorm parameters are untouched.
        assert_eq!(values(&t["blocks.0.norm1.weight"]), values(&w["encoder.layer.0.norm1.weight"]));
        assert_eq!(t["head.weight"].dims(), &[HEAD_CLASSES, 2 * D]);
    }

    #[test]
    fn hub_layout_loads_and_runs_like_the_transformers_layout() {
        // 64 wide (hub checkpoints carry no config: heads come from DINOv2's 64-wide heads).
        let d = 64;
        let w = transformers_weights_of(d, 1);
        let mut c = config(1);
        c["hidden_size"] = serde_json::json!(d);
        c["num_attention_heads"] = serde_json::json!(1);
        c["hidden_act"] = serde_json::json!("gelu");
        let hf = folder(&w, Some(&c));
        let a = Arch { dim: d, depth: 1, heads: 1, eps: 1e-6, gelu: Gelu::Erf };
        // The same weights under torch-hub names, with the tensors a hub file has and gpcr skips.
        let mut hub = from_transformers(w, &a, Path::new("m")).unwrap();
        hub.insert("mask_token".into(), filled(&[1, d], 1));
        hub.insert("head.weight".into(), filled(&[10, 2 * d], 2));
        let hub_dir = folder(&hub, None);
        let (m_hf, m_hub) = (
            Dinov2::load(hf.path(), &Device::Cpu).unwrap(),
            Dinov2::load(hub_dir.path(), &Device::Cpu).unwrap(),
        );
        assert_eq!(m_hf.arch(), m_hub.arch());
        assert_eq!(*m_hub.arch(), a);
        // A non-square image: resized to the model's square, 37x37 tokens back.
        let img = RgbImage::from_fn(60, 40, |x, y| image::Rgb([(x * 4) as u8, (y * 6) as u8, 99]));
        let (g1, g2) = (m_hf.patch_features(&img).unwrap(), m_hub.patch_features(&img).unwrap());
        assert_eq!((g1.grid_h, g1.grid_w, g1.dim), (GRID, GRID, d));
        assert!(g1.data.iter().all(|v| v.is_finite()));
        assert_eq!(g1.data, g2.data);
        // Inputs candle would run with interpolated position embeddings are refused.
        let small = Tensor::zeros((1, 3, 224, 224), DType::F32, &Device::Cpu).unwrap();
        assert_eq!(m_hf.patch_tokens(&small).unwrap_err().code, ErrorCode::InvalidArgument);
        let empty = RgbImage::new(0, 5);
        assert_eq!(m_hf.patch_features(&empty).unwrap_err().code, ErrorCode::InvalidArgument);

        hub.insert("register_tokens".into(), filled(&[1, 4, d], 4));
        let e = Dinov2::load(folder(&hub, None).path(), &Device::Cpu).unwrap_err();
        assert!(e.message.contains("register_tokens"), "{}", e.message);
        // A hub file whose width is not a multiple of 64 cannot tell its head count.
        let narrow = from_transformers(transformers_weights(1), &arch(1), Path::new("m")).unwrap();
        let e = Dinov2::load(folder(&narrow, None).path(), &Device::Cpu).unwrap_err();
        assert_eq!(e.code, ErrorCode::ModelUnavailable);
        assert!(e.message.contains("cls_token"), "{}", e.message);
    }

    #[test]
    fn cpu_forward_matches_candle_transformers_blocks() {
        // The two forwards on one tanh-GELU checkpoint (the GELU both compute), 64 wide, 2
        // heads, 2 blocks, weights at scales where every part of a block matters.
        let d = 64;
        let mut w = transformers_weights_of(d, 2);
        for (name, t) in w.iter_mut() {
            if name.contains("lambda1") {
                *t = (t.abs().unwrap() + 0.1).unwrap();
            }
        }
        let mut c = config(2);
        c["hidden_size"] = serde_json::json!(d);
        let dir = folder(&w, Some(&c));
        let (cpu, cdl) = (
            Dinov2::load_on(dir.path(), &Device::Cpu, false, DType::F32).unwrap(),
            Dinov2::load_on(dir.path(), &Device::Cpu, true, DType::F32).unwrap(),
        );
        assert!(matches!(cpu.model, Net::Cpu(_)) && matches!(cdl.model, Net::Candle(_)));
        let img = RgbImage::from_fn(518, 518, |x, y| {
            image::Rgb([(x % 251) as u8, (y * 3 % 256) as u8, ((x ^ y) % 256) as u8])
        });
        let (a, b) = (cpu.patch_features(&img).unwrap().data, cdl.patch_features(&img).unwrap().data);
        let num: f64 = a.iter().zip(&b).map(|(x, y)| ((x - y) as f64).powi(2)).sum();
        let den: f64 = b.iter().map(|y| (*y as f64).powi(2)).sum();
        let e = (num / den).sqrt();
        assert!(e < 1e-5, "relative L2 {e:.3e}");
    }

    #[test]
    fn missing_folder_weights_and_tensors_are_model_unavailable() {
        let e = Dinov2::load(Path::new("/nonexistent/dinov2-small"), &Device::Cpu).unwrap_err();
        assert_eq!(e.code, ErrorCode::ModelUnavailable);
        assert!(
            e.message.contains("/nonexistent/dinov2-small") && e.message.contains("absent"),
            "{}",
            e.message
        );

        let empty = tempfile::tempdir().unwrap();
        let e = Dinov2::load(empty.path(), &Device::Cpu).unwrap_err();
        assert_eq!(e.code, ErrorCode::ModelUnavailable);
        assert!(e.message.contains("model.safetensors"), "{}", e.message);

        let mut w = transformers_weights(1);
        w.remove("encoder.layer.0.attention.attention.key.weight");
        let dir = folder(&w, Some(&config(1)));
        let e = Dinov2::load(dir.path(), &Device::Cpu).unwrap_err();
        assert_eq!(e.code, ErrorCode::ModelUnavailable);
        assert!(e.message.contains("encoder.layer.0.attention.attention.key.weight"), "{}", e.message);
        assert!(e.message.contains("model.safetensors"), "{}", e.message);

        let mut w = transformers_weights(1);
        w.insert("encoder.layer.0.mlp.fc1.weight".into(), filled(&[3 * D, D], 0));
        let e = Dinov2::load(folder(&w, Some(&config(1))).path(), &Device::Cpu).unwrap_err();
        assert!(e.message.contains("[12, 4]") && e.message.contains("[16, 4]"), "{}", e.message);

        let mut w = transformers_weights(1);
        w.insert("embeddings.register_tokens".into(), filled(&[1, 4, D], 0));
        let e = Dinov2::load(folder(&w, Some(&config(1))).path(), &Device::Cpu).unwrap_err();
        assert!(e.message.contains("embeddings.register_tokens"), "{}", e.message);

        // Weights for one block, config for two.
        let e = Dinov2::load(folder(&transformers_weights(1), Some(&config(2))).path(), &Device::Cpu)
            .unwrap_err();
        assert!(e.message.contains("encoder.layer.1."), "{}", e.message);

        let e = Dinov2::load(folder(&transformers_weights(1), None).path(), &Device::Cpu).unwrap_err();
        assert_eq!(e.code, ErrorCode::ModelUnavailable);
        assert!(e.message.contains("config.json"), "{}", e.message);
    }

    #[test]
    fn configs_candle_cannot_run_are_refused_by_field() {
        let w = transformers_weights(1);
        for (field, value) in [
            ("patch_size", serde_json::json!(16)),
            ("image_size", serde_json::json!(224)),
            ("image_size", serde_json::json!([518, 448])),
            ("use_swiglu_ffn", serde_json::json!(true)),
            ("mlp_ratio", serde_json::json!(2)),
            ("hidden_act", serde_json::json!("relu")),
            ("layer_norm_eps", serde_json::json!(0.0)),
            ("num_attention_heads", serde_json::json!(3)),
            ("qkv_bias", serde_json::json!(false)),
            ("model_type", serde_json::json!("dinov2_with_registers")),
        ] {
            let mut c = config(1);
            c[field] = value.clone();
            let e = Dinov2::load(folder(&w, Some(&c)).path(), &Device::Cpu).unwrap_err();
            assert_eq!(e.code, ErrorCode::ModelUnavailable, "{field}");
            assert_eq!(e.details["field"], field, "{field} = {value}: {}", e.message);
            assert!(e.message.contains("config.json"), "{}", e.message);
        }
        let mut c = config(1);
        c["hidden_size"] = serde_json::json!("wide");
        let e = Dinov2::load(folder(&w, Some(&c)).path(), &Device::Cpu).unwrap_err();
        assert!(e.message.contains("not a valid transformers Dinov2Config"), "{}", e.message);
        // transformers' defaults: omitted fields mean image_size 224, which candle cannot run.
        let e = Dinov2::load(folder(&w, Some(&serde_json::json!({"hidden_size": D}))).path(), &Device::Cpu)
            .unwrap_err();
        assert_eq!(e.details["field"], "image_size");
        // Accepted activations, with the GELU flavour recorded.
        let mut c = config(1);
        c["hidden_act"] = serde_json::json!("gelu");
        let m = Dinov2::load(folder(&w, Some(&c)).path(), &Device::Cpu).unwrap();
        assert_eq!(m.arch().gelu, Gelu::Erf);
    }

    #[test]
    fn upsampling_maps_the_square_grid_back_onto_the_view() {
        // A grid whose one feature is its x coordinate plus 1 (dim 2 with a constant second
        // component keeps the normalisation from erasing it): bilinear reproduces linear data.
        let g = 37;
        let data: Vec<f32> = (0..g * g).flat_map(|i| [(i % g) as f32 + 1.0, 1.0]).collect();
        let grid = PatchGrid { grid_h: g, grid_w: g, dim: 2, data };
        let (w, h) = (640, 480);
        let map = upsample(&grid, w, h, 4);
        assert_eq!((map.width, map.height, map.dim), (160, 120, 2));
        assert!(map.valid.iter().all(|v| *v));
        for cx in [0u32, 1, 40, 80, 159] {
            let u = (cx * 4) as f64;
            let want = grid_coord(u, w, g) as f32 + 1.0;
            let c = &map.data[(7 * map.width + cx) as usize * 2..][..2];
            let got = c[0] / c[1];
            assert!((got - want).abs() < 1e-4, "cell {cx}: {got} vs {want}");
            assert!(((c[0] * c[0] + c[1] * c[1]).sqrt() - 1.0).abs() < 1e-5);
        }
        // Image centre -> grid centre; the borders clamp to the edge patches.
        assert!((grid_coord(319.5, 640, g) - 18.0).abs() < 1e-9);
        assert_eq!(grid_coord(0.0, 640, g), 0.0);
        assert_eq!(grid_coord(639.0, 640, g), 36.0);
        // At the model's own size, the pixel at a patch centre lands on that patch.
        assert!((grid_coord(14.0 * 5.0 + 6.5, 518, g) - 5.0).abs() < 1e-9);
    }
}
