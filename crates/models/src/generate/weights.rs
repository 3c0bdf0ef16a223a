//! Diffusers-layout model folders: finding the weight file, reading `config.json`, and a strict
//! loader that reports tensors the model did not use (a wrong key layout fails loudly instead of
//! silently running a half-initialised model).

use crate::error::{Error, ErrorCode, Result};
use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::VarBuilder;
use candle_nn::var_builder::SimpleBackend;
use serde::de::DeserializeOwned;
use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

/// Weight file names diffusers and transformers write, in the order we prefer them: full
/// precision first (F16 is slower than F32 on CPU and is converted on load anyway).
pub const WEIGHT_FILES: &[&str] = &[
    "diffusion_pytorch_model.safetensors",
    "model.safetensors",
    "diffusion_pytorch_model.fp16.safetensors",
    "model.fp16.safetensors",
];

/// Map a candle failure to the project's error, naming what was being done.
pub fn model_err(context: impl std::fmt::Display) -> impl FnOnce(candle_core::Error) -> Error {
    move |e| Error::new(ErrorCode::ModelUnavailable, format!("{context}: {e}"))
}

/// Map a candle failure during inference (a bug or an out-of-memory, not a missing file).
pub fn run_err(context: impl std::fmt::Display) -> impl FnOnce(candle_core::Error) -> Error {
    move |e| Error::internal(format!("{context}: {e}"))
}

/// The error for an absent model folder or file: says which path and that weights are absent.
pub fn missing(path: &Path, what: &str) -> Error {
    let shown = path.display().to_string();
    Error::new(
        ErrorCode::ModelUnavailable,
        format!(
            "{shown} not found: {what} weights are absent, so generation is unavailable \
             (point --sd/--controlnet at diffusers-layout folders, or run `gpcr models init-tiny DIR` for a tiny random model)"
        ),
    )
    .with("file", shown)
}

/// Read and parse a JSON config file, naming the file in every error.
pub fn read_config<T: DeserializeOwned>(path: &Path, what: &str) -> Result<T> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Err(missing(path, what)),
        Err(e) => return Err(Error::io(path, &e)),
    };
    serde_json::from_str(&text).map_err(|e| {
        let shown = path.display().to_string();
        Error::new(ErrorCode::ModelUnavailable, format!("{shown}: not a valid {what} config: {e}"))
            .with("file", shown)
    })
}

/// The weight file of a model folder (`unet/`, `vae/`, a ControlNet folder...).
pub fn weight_file(dir: &Path, what: &str) -> Result<PathBuf> {
    if !dir.is_dir() {
        return Err(missing(dir, what));
    }
    for name in WEIGHT_FILES {
        let p = dir.join(name);
        if p.is_file() {
            return Ok(p);
        }
    }
    let shown = dir.display().to_string();
    let pickle = dir.join("diffusion_pytorch_model.bin");
    let why = if pickle.is_file() {
        "only a PyTorch pickle (.bin) is present; gpcr reads safetensors only (convert it with diffusers' save_pretrained(safe_serialization=True))"
    } else {
        "no weight file found"
    };
    Err(Error::new(
        ErrorCode::ModelUnavailable,
        format!("{shown}: {why}; looked for {}: {what} weights are absent", WEIGHT_FILES.join(", ")),
    )
    .with("file", shown))
}

/// A safetensors backend that remembers which tensors the model asked for, so the caller can
/// check afterwards that every tensor in the file was used (diffusers' strict loading).
struct Recording {
    inner: candle_core::safetensors::MmapedSafetensors,
    used: Arc<Mutex<HashSet<String>>>,
}

impl SimpleBackend for Recording {
    fn get(
        &self,
        s: Shape,
        name: &str,
        h: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        self.used.lock().map(|mut u| u.insert(name.to_string())).ok();
        SimpleBackend::get(&self.inner, s, name, h, dtype, dev)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.used.lock().map(|mut u| u.insert(name.to_string())).ok();
        SimpleBackend::get_unchecked(&self.inner, name, dtype, dev)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.inner.get(name).is_ok()
    }
}

/// An open weight file: a `VarBuilder` over it plus what is needed for the strict check.
pub struct WeightFile {
    pub path: PathBuf,
    names: Vec<String>,
    used: Arc<Mutex<HashSet<String>>>,
    pub vb: VarBuilder<'static>,
}

impl WeightFile {
    /// Memory-map `path`: tensors are read (and converted to `dtype`) as the model asks for them.
    pub fn open(path: &Path, device: &Device, dtype: DType) -> Result<Self> {
        // SAFETY: the file is mapped read-only; gpcr never writes model files while it runs, and
        // candle copies every tensor out of the map when it builds it.
        let inner = unsafe { candle_core::safetensors::MmapedSafetensors::new(path) }
            .map_err(model_err(format!("{}: cannot read safetensors", path.display())))?;
        let names = inner.tensors().into_iter().map(|(n, _)| n).collect();
        let used = Arc::new(Mutex::new(HashSet::new()));
        let backend: Box<dyn SimpleBackend> = Box::new(Recording { inner, used: used.clone() });
        let vb = VarBuilder::from_backend(backend, dtype, device.clone());
        Ok(WeightFile { path: path.to_path_buf(), names, used, vb })
    }

    /// Tensors in the file that the model never asked for (sorted). Empty when the layout matches.
    pub fn unused(&self) -> Vec<String> {
        let used = self.used.lock().map(|u| u.clone()).unwrap_or_default();
        let mut v: Vec<String> = self.names.iter().filter(|n| !used.contains(*n)).cloned().collect();
        v.sort();
        v
    }

    /// Fail when the file holds tensors the model does not know: a different architecture or
    /// key layout than the config describes.
    pub fn check_all_used(&self) -> Result<()> {
        let unused = self.unused();
        if unused.is_empty() {
            return Ok(());
        }
        let shown = self.path.display().to_string();
        let some: Vec<&str> = unused.iter().take(5).map(String::as_str).collect();
        Err(Error::new(
            ErrorCode::ModelUnavailable,
            format!(
                "{shown}: {} tensors do not belong to the model its config.json describes (e.g. {}): wrong folder or unsupported variant",
                unused.len(),
                some.join(", ")
            ),
        )
        .with("file", shown))
    }
}

/// Tensors created by a model built over [`RandomBackend`], to be saved as a weight file.
pub type TensorStore = Arc<Mutex<BTreeMap<String, Tensor>>>;

/// A backend that makes up weights: deterministic per name (seed + name hash), plain tensors
/// (not `Var`s, so nothing keeps autograd state alive during timing), shaped like PyTorch's
/// default init: uniform(+-1/sqrt(fan_in)) for matrices and kernels; norms get weight ~1 and
/// bias ~0 with a perturbation so tests notice a swapped or ignored affine. Every tensor it
/// makes is also recorded, so `gpcr models init-tiny` can save exactly what the model loads.
pub struct RandomBackend {
    seed: u64,
    pub store: Option<TensorStore>,
}

impl RandomBackend {
    pub fn new(seed: u64, record: bool) -> (Self, Option<TensorStore>) {
        let store = record.then(|| Arc::new(Mutex::new(BTreeMap::new())));
        (RandomBackend { seed, store: store.clone() }, store)
    }

    pub fn var_builder(
        seed: u64,
        record: bool,
        device: &Device,
        dtype: DType,
    ) -> (VarBuilder<'static>, Option<TensorStore>) {
        let (b, store) = Self::new(seed, record);
        (VarBuilder::from_backend(Box::new(b), dtype, device.clone()), store)
    }
}

pub(crate) fn name_hash(name: &str) -> u64 {
    // FNV-1a: stable across runs and platforms (std's hasher is randomly keyed).
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for b in name.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x100_0000_01b3);
    }
    h
}

impl SimpleBackend for RandomBackend {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _h: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let n = s.elem_count();
        let mut rng = super::noise::SplitMix::new(self.seed ^ name_hash(name));
        let dims = s.dims();
        let is_norm = name.contains("norm") && dims.len() == 1;
        let data: Vec<f32> = if is_norm && name.ends_with("weight") {
            (0..n).map(|_| 1.0 + 0.1 * rng.uniform_pm1()).collect()
        } else if dims.len() == 1 {
            // Biases (and norm shifts): small, non-zero so an ignored bias shows.
            (0..n).map(|_| 0.05 * rng.uniform_pm1()).collect()
        } else {
            let fan_in: usize = dims[1..].iter().product::<usize>().max(1);
            let bound = 1.0 / (fan_in as f32).sqrt();
            (0..n).map(|_| bound * rng.uniform_pm1()).collect()
        };
        let t = Tensor::from_vec(data, s, &Device::Cpu)?.to_dtype(dtype)?;
        if let Some(store) = &self.store {
            store.lock().map(|mut m| m.insert(name.to_string(), t.clone())).ok();
        }
        t.to_device(dev)
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> candle_core::Result<Tensor> {
        candle_core::bail!("random weights cannot invent the shape of {name}")
    }

    fn contains_tensor(&self, _name: &str) -> bool {
        // Random weights follow the current (diffusers >= 0.14) key names everywhere.
        false
    }
}

/// Save recorded tensors as a safetensors file (F32, sorted names).
pub fn save_store(store: &TensorStore, path: &Path) -> Result<()> {
    let map = store.lock().map_err(|_| Error::internal("tensor store poisoned"))?.clone();
    save_tensors(&map.into_iter().collect(), path)
}

/// Write named tensors as a safetensors file; a failure names the file.
pub fn save_tensors(tensors: &std::collections::HashMap<String, Tensor>, path: &Path) -> Result<()> {
    candle_core::safetensors::save(tensors, path).map_err(|e| {
        let shown = path.display().to_string();
        Error::new(ErrorCode::Io, format!("{shown}: cannot write weights: {e}")).with("file", shown)
    })
}
