//! LoRA adapters on the UNet's attention (`to_q`, `to_k`, `to_v`, `to_out.0`, the layers
//! diffusers' LoRA training scripts adapt): `y = W x + (alpha / r) * up(down(x))` beside the
//! frozen weight, read from and written to diffusers' file (`pytorch_lora_weights.safetensors`,
//! keys `unet.<layer>.lora.down.weight` / `lora.up.weight`, the rank and alpha in the header's
//! `lora_adapter_metadata`), so an adapter trained here loads in diffusers
//! (`pipe.load_lora_weights(dir)`) and one trained there loads here.
//!
//! The adapters stay separate from the weight they adapt (not merged into it): one code path for
//! training and serving, and at rank 4 they cost about 2 % of the layer's product.
//!
//! They reach the layers through [`LoraBackend`], a weight backend over the UNet's file that
//! serves each adapted layer's `lora.*` keys to `nn::linear`.

use super::config::UNetConfig;
use super::noise::SplitMix;
use super::unet::UNet;
use super::weights::{WeightFile, model_err, weight_file};
use crate::error::{Error, ErrorCode, Result};
use candle_core::{DType, Device, Shape, Tensor, Var};
use candle_nn::VarBuilder;
use candle_nn::var_builder::SimpleBackend;
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

/// diffusers' LoRA weight file name.
pub const LORA_WEIGHTS: &str = "pytorch_lora_weights.safetensors";
/// The attention layers adapted (diffusers' SD LoRA scripts' `target_modules`).
pub const TARGETS: [&str; 4] = ["to_q", "to_k", "to_v", "to_out.0"];
/// The safetensors header key diffusers reads the adapter's settings from.
const METADATA_KEY: &str = "lora_adapter_metadata";

/// The rank and alpha of new adapters (scale = alpha / rank).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LoraSpec {
    pub rank: usize,
    pub alpha: f64,
}

/// One layer's adapter: `down` `(r, in)`, `up` `(out, r)`.
#[derive(Debug, Clone)]
struct Adapter {
    down: Tensor,
    up: Tensor,
    alpha: f64,
}

/// Whether `layer` (a UNet module path) is one LoRA adapts.
fn targeted(layer: &str) -> bool {
    layer.contains(".attn") && TARGETS.iter().any(|t| layer.ends_with(&format!(".{t}")))
}

/// A LoRA file's adapters by layer, read strictly: every key must be an adapter of the UNet.
pub struct LoraWeights {
    pub path: PathBuf,
    adapters: BTreeMap<String, Adapter>,
}

fn bad_file(path: &Path, why: impl std::fmt::Display) -> Error {
    let shown = path.display().to_string();
    Error::new(ErrorCode::ModelUnavailable, format!("{shown}: {why}")).with("file", shown)
}

/// Which part of an adapter a file key holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Part {
    Down,
    Up,
    Alpha,
}

/// `(layer, part)` of a key, diffusers' names (`lora.down`) or peft's (`lora_A`); the `unet.`
/// prefix optional.
fn parse_key(key: &str) -> Option<(&str, Part)> {
    let name = key.strip_prefix("unet.").unwrap_or(key);
    [
        (".lora.down.weight", Part::Down),
        (".lora_A.weight", Part::Down),
        (".lora.up.weight", Part::Up),
        (".lora_B.weight", Part::Up),
        (".alpha", Part::Alpha),
    ]
    .into_iter()
    .find_map(|(suffix, part)| name.strip_suffix(suffix).map(|layer| (layer, part)))
}

/// The alpha the header's `lora_adapter_metadata` gives, refusing LoRA variants gpcr does not
/// implement (a silently different model would be worse than an error).
fn header_alpha(file: &Path, header: &safetensors::tensor::Metadata) -> Result<Option<f64>> {
    let settings: serde_json::Map<String, serde_json::Value> = header
        .metadata()
        .as_ref()
        .and_then(|m| m.get(METADATA_KEY))
        .and_then(|s| serde_json::from_str(s).ok())
        .unwrap_or_default();
    for key in ["unet.use_dora", "unet.use_rslora"] {
        if settings.get(key).and_then(|v| v.as_bool()) == Some(true) {
            return Err(bad_file(file, format!("{key} is set: only plain LoRA is supported")));
        }
    }
    for key in ["unet.rank_pattern", "unet.alpha_pattern"] {
        if settings.get(key).and_then(|v| v.as_object()).is_some_and(|o| !o.is_empty()) {
            return Err(bad_file(file, format!("{key}: per-layer ranks are not supported")));
        }
    }
    Ok(settings.get("unet.lora_alpha").and_then(|v| v.as_f64()))
}

/// An adapter as its keys are read.
#[derive(Default)]
struct Pieces {
    down: Option<Tensor>,
    up: Option<Tensor>,
    alpha: Option<f64>,
}

impl Pieces {
    fn adapter(self, file: &Path, layer: &str, header_alpha: Option<f64>) -> Result<Adapter> {
        let (Some(down), Some(up)) = (self.down, self.up) else {
            return Err(bad_file(file, format!("{layer}: an adapter needs both its down and up weights")));
        };
        let rank = down.dim(0).unwrap_or(0);
        if down.rank() != 2 || up.rank() != 2 || up.dims()[1] != rank || rank == 0 {
            let why = format!("{layer}: down {:?} and up {:?} are not a rank-r pair", down.dims(), up.dims());
            return Err(bad_file(file, why));
        }
        Ok(Adapter { down, up, alpha: self.alpha.or(header_alpha).unwrap_or(rank as f64) })
    }
}

impl LoraWeights {
    /// Read `path`: a folder holding [`LORA_WEIGHTS`] or the file itself. Keys as diffusers
    /// writes them (`unet.X.lora.down.weight`) or as peft does (`unet.X.lora_A.weight`); alpha
    /// from an `unet.X.alpha` tensor or the header (`unet.lora_alpha`), else the rank (what
    /// diffusers assumes).
    pub fn read(path: &Path) -> Result<LoraWeights> {
        let file = if path.is_dir() { path.join(LORA_WEIGHTS) } else { path.to_path_buf() };
        if !file.is_file() {
            return Err(bad_file(&file, "not found: no LoRA weights there"));
        }
        let bytes = std::fs::read(&file).map_err(|e| Error::io(&file, &e))?;
        let (_, header) = safetensors::SafeTensors::read_metadata(&bytes)
            .map_err(|e| bad_file(&file, format!("not a safetensors file: {e}")))?;
        let alpha = header_alpha(&file, &header)?;
        let tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)
            .map_err(|e| bad_file(&file, format!("cannot read its tensors: {e}")))?;
        let mut pieces: BTreeMap<String, Pieces> = BTreeMap::new();
        for (key, t) in tensors {
            if key.starts_with("text_encoder") {
                return Err(bad_file(
                    &file,
                    format!("{key}: adapters of the text encoder are not supported"),
                ));
            }
            let (layer, part) =
                parse_key(&key).ok_or_else(|| bad_file(&file, format!("{key}: not a LoRA adapter key")))?;
            let p = pieces.entry(layer.to_string()).or_default();
            match part {
                Part::Down => p.down = Some(t),
                Part::Up => p.up = Some(t),
                Part::Alpha => {
                    p.alpha = t
                        .to_dtype(DType::F64)
                        .and_then(|a| a.flatten_all()?.to_vec1())
                        .ok()
                        .and_then(|a: Vec<f64>| a.first().copied())
                }
            }
        }
        let adapters = pieces
            .into_iter()
            .map(|(layer, p)| Ok((layer.clone(), p.adapter(&file, &layer, alpha)?)))
            .collect::<Result<BTreeMap<_, _>>>()?;
        if adapters.is_empty() {
            return Err(bad_file(&file, "holds no adapters"));
        }
        Ok(LoraWeights { path: file, adapters })
    }

    pub fn layers(&self) -> usize {
        self.adapters.len()
    }
}

/// Write adapters as diffusers does: `unet.`-prefixed `lora.down` / `lora.up` keys, the rank,
/// alpha and target layers in the header. `tensors` are keyed by [`key`].
pub fn save(tensors: &BTreeMap<String, Tensor>, spec: LoraSpec, path: &Path) -> Result<()> {
    let settings = serde_json::json!({
        "unet.peft_type": "LORA",
        "unet.r": spec.rank,
        "unet.lora_alpha": spec.alpha,
        "unet.target_modules": TARGETS,
        "unet.lora_dropout": 0.0,
        "unet.bias": "none",
        "unet.init_lora_weights": true,
    });
    // One header entry: the header is written from a HashMap, whose order (and so the file's
    // bytes) would vary from run to run with two.
    let header = HashMap::from([(METADATA_KEY.to_string(), settings.to_string())]);
    gpcr_geometry::files::replace_file(path, |tmp| {
        let owned: Vec<(String, Tensor)> = tensors
            .iter()
            .map(|(k, t)| Ok((k.clone(), t.to_dtype(DType::F32)?.contiguous()?)))
            .collect::<candle_core::Result<_>>()
            .map_err(|e| bad_file(path, format!("cannot prepare the adapters: {e}")))?;
        safetensors::serialize_to_file(owned.iter().map(|(k, t)| (k.as_str(), t)), Some(header), tmp)
            .map_err(|e| bad_file(tmp, format!("cannot write the adapters: {e}")))
    })
}

/// The file key of a layer's adapter part (`down` or `up`).
pub fn key(layer: &str, part: &str) -> String {
    format!("unet.{layer}.lora.{part}.weight")
}

/// Where adapters come from when the UNet is built.
pub enum Adapters<'a> {
    /// Read from a file, plain tensors (serving).
    File(&'a LoraWeights),
    /// Trained: every targeted layer gets one as `Var`s, from `start` where it has one (a
    /// resumed run), else new (`down` seeded as peft's Kaiming-uniform, `up` zero, so the
    /// adapted UNet starts as the frozen one).
    Train { spec: LoraSpec, seed: u64, start: Option<&'a LoraWeights> },
}

/// The UNet's weight file plus adapters served to `nn::linear` under `<layer>.lora.*`.
struct LoraBackend {
    base: VarBuilder<'static>,
    adapters: Mutex<BTreeMap<String, Adapter>>,
    train: Option<(LoraSpec, u64)>,
    vars: Arc<Mutex<BTreeMap<String, Var>>>,
    used: Arc<Mutex<BTreeSet<String>>>,
}

impl LoraBackend {
    fn adapter(&self, layer: &str) -> Option<Adapter> {
        self.adapters.lock().ok().and_then(|m| m.get(layer).cloned())
    }

    /// A new adapter for `layer` (weight shape `(out, in)`), as `Var`s.
    fn create(
        &self,
        layer: &str,
        spec: LoraSpec,
        seed: u64,
        out: usize,
        inp: usize,
    ) -> candle_core::Result<()> {
        let mut rng = SplitMix::new(seed ^ super::weights::name_hash(layer));
        // peft: kaiming_uniform_(a = sqrt(5)) on (r, in) -> bound 1 / sqrt(in).
        let bound = 1.0 / (inp as f32).sqrt();
        let down: Vec<f32> = (0..spec.rank * inp).map(|_| bound * rng.uniform_pm1()).collect();
        let down = Tensor::from_vec(down, (spec.rank, inp), &Device::Cpu)?;
        let up = Tensor::zeros((out, spec.rank), DType::F32, &Device::Cpu)?;
        let adapter = Adapter { down, up, alpha: spec.alpha };
        self.adapters.lock().map(|mut m| m.insert(layer.to_string(), adapter)).ok();
        Ok(())
    }

    /// `t` on the model's device and dtype; when training, an f32 `Var` (master weights, also
    /// under a half-precision UNet: the layer casts around it) recorded under `name`.
    fn serve(&self, name: String, t: Tensor, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        if self.train.is_none() {
            return t.to_dtype(dtype)?.to_device(dev);
        }
        let v = Var::from_tensor(&t.to_dtype(DType::F32)?.to_device(dev)?)?;
        let out = v.as_tensor().clone();
        self.vars.lock().map(|mut m| m.insert(name, v)).ok();
        Ok(out)
    }
}

impl SimpleBackend for LoraBackend {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _h: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        if let Some(layer) = name.strip_suffix(".lora.up.weight") {
            let a =
                self.adapter(layer).ok_or_else(|| candle_core::Error::Msg(format!("no adapter {layer}")))?;
            if a.up.shape() != &s {
                candle_core::bail!(
                    "LoRA {layer}: up weight {:?}, the layer needs {:?}",
                    a.up.dims(),
                    s.dims()
                );
            }
            return self.serve(key(layer, "up"), a.up, dtype, dev);
        }
        if let (Some(layer), Some((spec, seed))) = (name.strip_suffix(".weight"), self.train)
            && targeted(layer)
            && self.adapter(layer).is_none()
            && let [out, inp] = s.dims()
        {
            self.create(layer, spec, seed, *out, *inp)?;
        }
        self.base.get(s, name)?.to_dtype(dtype)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        if let Some(layer) = name.strip_suffix(".lora.down.weight")
            && let Some(a) = self.adapter(layer)
        {
            self.used.lock().map(|mut u| u.insert(layer.to_string())).ok();
            return self.serve(key(layer, "down"), a.down, dtype, dev);
        }
        if let Some(layer) = name.strip_suffix(".alpha")
            && let Some(a) = self.adapter(layer)
        {
            return Tensor::new(a.alpha, dev);
        }
        self.base.get_unchecked_dtype(name, dtype)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        match name.strip_suffix(".lora.down.weight") {
            Some(layer) => self.adapter(layer).is_some(),
            None => self.base.contains_tensor(name),
        }
    }
}

/// A UNet with adapters: its trained variables by file key (empty when serving).
pub struct AdaptedUNet {
    pub unet: UNet,
    pub vars: BTreeMap<String, Var>,
}

/// Build the UNet of `dir` with `adapters`; every adapter of a file must find its layer.
pub fn build_unet(dir: &Path, device: &Device, dtype: DType, adapters: Adapters) -> Result<AdaptedUNet> {
    let config = UNetConfig::read(&dir.join("config.json"))?;
    let file = WeightFile::open(&weight_file(dir, "UNet")?, device, dtype)?;
    let (start, train, lora_path) = match adapters {
        Adapters::File(w) => (Some(w), None, w.path.clone()),
        Adapters::Train { spec, seed, start } => {
            (start, Some((spec, seed)), start.map(|w| w.path.clone()).unwrap_or_default())
        }
    };
    let vars = Arc::new(Mutex::new(BTreeMap::new()));
    let used = Arc::new(Mutex::new(BTreeSet::new()));
    let backend = LoraBackend {
        base: file.vb.clone(),
        adapters: Mutex::new(start.map(|w| w.adapters.clone()).unwrap_or_default()),
        train,
        vars: vars.clone(),
        used: used.clone(),
    };
    let vb = VarBuilder::from_backend(Box::new(backend), dtype, device.clone());
    let unet = UNet::new(vb, config)
        .map_err(model_err(format!("{}: loading the UNet with LoRA adapters", file.path.display())))?;
    file.check_all_used()?;
    if let Some(w) = start {
        let used = used.lock().map(|u| u.clone()).unwrap_or_default();
        let stray: Vec<&String> = w.adapters.keys().filter(|l| !used.contains(*l)).collect();
        if !stray.is_empty() {
            let some: Vec<&str> = stray.iter().take(3).map(|s| s.as_str()).collect();
            return Err(bad_file(
                &lora_path,
                format!(
                    "{} adapters name layers this UNet does not have (e.g. {}): a LoRA for another model",
                    stray.len(),
                    some.join(", ")
                ),
            ));
        }
    }
    let vars = vars.lock().map(|m| m.clone()).map_err(|_| Error::internal("variables poisoned"))?;
    Ok(AdaptedUNet { unet, vars })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_attention_projections_are_adapted() {
        assert!(targeted("down_blocks.0.attentions.0.transformer_blocks.0.attn1.to_q"));
        assert!(targeted("mid_block.attentions.0.transformer_blocks.0.attn2.to_out.0"));
        assert!(!targeted("down_blocks.0.attentions.0.transformer_blocks.0.ff.net.2"));
        assert!(!targeted("down_blocks.0.attentions.0.proj_in"));
        assert!(!targeted("time_embedding.linear_1"));
    }
}
