//! The loaded models and what they make possible: loaded once (by the server at start, by
//! `gpcr register` / `gpcr eval` once per run), then shared by every registration.

use crate::device::{DeviceChoice, DeviceMemory, device_name};
use crate::error::{Error, ErrorCode, Result};
use crate::features::backends::{BACKENDS, Source, WeightsPath, WeightsSpec, available};
use crate::features::dense::LoadedFeatures;
use crate::features::{FeatureModels, ImageBackend};
use crate::generate::{Generator, Precision};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

/// Where the weights are. Each caller also says, in its own words, how a user configures a
/// model that is missing (settings and environment for the server, flags for the CLI): the
/// engine reports it and does not know about either.
#[derive(Debug, Clone)]
pub struct ModelConfig {
    /// Diffusers-layout Stable Diffusion 1.5 folder and a depth ControlNet folder; both or none.
    pub sd: Option<PathBuf>,
    pub controlnet: Option<PathBuf>,
    /// LoRA adapters of the UNet (`generate::lora`), when set.
    pub unet_lora: Option<PathBuf>,
    pub precision: Precision,
    /// Where the models run: `models.device` / `--device`.
    pub device: DeviceChoice,
    /// How to turn generation on, e.g. "set models.sd and models.controlnet".
    pub generation_hint: String,
    /// The trained image-feature backends' weights (the table's rows with weights), by backend.
    pub weights: Vec<(ImageBackend, WeightsPath)>,
    /// How to configure a backend's weights, e.g. "pass --xfeat FILE, an ONNX export ...".
    pub weights_hint: fn(ImageBackend, &WeightsSpec) -> String,
}

impl Default for ModelConfig {
    fn default() -> Self {
        ModelConfig {
            sd: None,
            controlnet: None,
            unet_lora: None,
            precision: Precision::default(),
            device: DeviceChoice::default(),
            generation_hint: String::new(),
            weights: Vec::new(),
            weights_hint: |_, w| format!("give the path of {}", w.form),
        }
    }
}

impl ModelConfig {
    /// `self` with backend `b`'s weights at `w`.
    pub fn with_weights(mut self, b: ImageBackend, w: WeightsPath) -> ModelConfig {
        self.weights.retain(|(x, _)| *x != b);
        self.weights.push((b, w));
        self
    }

    fn weights_of(&self, b: ImageBackend) -> Option<&WeightsPath> {
        self.weights.iter().find(|(x, _)| *x == b).map(|(_, w)| w)
    }
}

/// One model as `/v1/models` shows it.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
pub struct ModelInfo {
    pub name: String,
    pub kind: String,
    pub loaded: bool,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub path: Option<String>,
    /// Why it is not loaded, when it is not.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    /// Licence of the weights (SPDX identifier), when known.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub licence: Option<String>,
    /// Parameters of the loaded network (tensor elements in its weights).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub parameters: Option<usize>,
    /// Where a loaded model runs (`cpu`, `cuda:N`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub device: Option<String>,
    /// The precision it runs in (`f32`, `f16`, `bf16`; `f64` for the geometry): the CPU runs
    /// the image-feature nets in f32 whatever `models.dtype` says.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dtype: Option<String>,
}

/// What the loaded models allow (worker replicas advertise it to api replicas through the
/// shared store, hence serde).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
pub struct Capabilities {
    pub generation: bool,
    /// Why generation is off, when it is.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub generation_reason: Option<String>,
    /// Every image-feature backend: whether these models run it, and why not when they do not.
    pub backends: Vec<BackendStatus>,
    pub models: Vec<ModelInfo>,
    /// The device of `models.device` resolved (`cpu`, `cuda:N`) and the diffusion models'
    /// precision (`models.dtype`).
    #[serde(default)]
    pub device: String,
    #[serde(default)]
    #[cfg_attr(feature = "schema", schema(value_type = String))]
    pub dtype: Precision,
    /// That device's name and memory: when the models had loaded, and (`Engine::capabilities`)
    /// now, in the process that holds them.
    #[serde(default)]
    pub device_memory: Option<DeviceMemory>,
}

/// One image-feature backend in the capabilities.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
pub struct BackendStatus {
    pub name: ImageBackend,
    pub available: bool,
    /// Why it is off, when it is.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
}

impl Capabilities {
    /// The backends these models run, in the table's order.
    pub fn image_features(&self) -> Vec<ImageBackend> {
        self.backends.iter().filter(|b| b.available).map(|b| b.name).collect()
    }

    pub fn runs(&self, b: ImageBackend) -> bool {
        self.backends.iter().any(|s| s.name == b && s.available)
    }

    /// Why backend `b` is off, when it is.
    pub fn why_not(&self, b: ImageBackend) -> Option<&str> {
        self.backends.iter().find(|s| s.name == b).and_then(|s| s.reason.as_deref())
    }
}

/// The models, loaded, with what they allow.
#[derive(Clone)]
pub struct LoadedModels {
    /// The models themselves stay inside the engine: the layers above see what they allow.
    pub(crate) features: FeatureModels,
    pub capabilities: Capabilities,
    /// Seconds the loading took.
    pub load_seconds: f64,
    /// The device the models are on (none for capabilities another process advertised).
    device: Option<crate::device::Device>,
}

const GENERATOR_KIND: &str = "coupled image generation (SD 1.5 + depth ControlNet)";

impl LoadedModels {
    /// Load the configured models. No weights configured is a normal state: registration then
    /// runs without them and says so everywhere. Weights configured but unloadable are an error
    /// (the caller asked for them), with the loader's message naming the file.
    pub fn load(cfg: &ModelConfig) -> Result<LoadedModels> {
        let t0 = Instant::now();
        let device = cfg.device.open()?;
        let dtype = cfg.precision.dtype();
        crate::device::check_precision(&device, dtype)?;
        let on_device = Some(device_name(&device));
        // Geometry runs on the CPU whatever the device.
        let on_cpu = Some("cpu".to_string());
        let mut features = FeatureModels::default();
        let mut models = vec![ModelInfo {
            name: "fpfh-kcore-ransac-gicp".into(),
            kind: "geometric registration".into(),
            loaded: true,
            path: None,
            reason: None,
            licence: None,
            parameters: None,
            device: on_cpu.clone(),
            dtype: Some("f64".into()),
        }];
        let generation_reason = match (&cfg.sd, &cfg.controlnet) {
            (Some(sd), Some(cn)) => {
                let g = Generator::load_with_lora(sd, cn, cfg.unet_lora.as_deref(), &device, dtype)?;
                let on = Some(dtype.as_str().to_string());
                let lora = g.info.unet_lora.as_ref().map(|p| format!(" + LoRA {}", p.display()));
                tracing::info!(sd = %sd.display(), controlnet = %cn.display(), lora = lora.as_deref().unwrap_or(""), "diffusion models loaded");
                features.sd = Some(Arc::new(g));
                models.push(ModelInfo {
                    name: "match-controlnet".into(),
                    kind: GENERATOR_KIND.into(),
                    loaded: true,
                    path: Some(format!("{} + {}{}", sd.display(), cn.display(), lora.unwrap_or_default())),
                    reason: None,
                    licence: None,
                    parameters: None,
                    device: on_device.clone(),
                    dtype: on,
                });
                None
            }
            (None, None) => {
                let why = format!("no diffusion weights configured: {}", cfg.generation_hint);
                models.push(not_loaded("match-controlnet", GENERATOR_KIND, &why));
                Some(why)
            }
            _ => {
                return Err(Error::new(
                    ErrorCode::InvalidArgument,
                    "generation needs both a Stable Diffusion folder and a ControlNet folder (or neither)",
                ));
            }
        };
        let mut backends = Vec::new();
        for spec in BACKENDS {
            let b = spec.backend;
            let reason = match &spec.source {
                Source::WeightFree { .. } => None,
                Source::Generator { .. } => generation_reason.clone(),
                Source::Weights(w) => match cfg.weights_of(b) {
                    Some(at) => {
                        let m = w.load_from(at, &device, dtype)?;
                        models.push(loaded(b, w, &*m));
                        features.learned.push((b, m));
                        None
                    }
                    None => {
                        let why = format!("no {} weights configured: {}", w.title, (cfg.weights_hint)(b, w));
                        models.push(ModelInfo {
                            licence: Some(w.licence.into()),
                            ..not_loaded(&b.to_string(), w.kind, &why)
                        });
                        Some(why)
                    }
                },
            };
            let available = available(b, &features);
            backends.push(BackendStatus {
                name: b,
                available,
                reason: (!available).then_some(reason).flatten(),
            });
        }
        let capabilities = Capabilities {
            generation: features.sd.is_some(),
            generation_reason,
            backends,
            models,
            device: device_name(&device),
            dtype: cfg.precision,
            device_memory: crate::device::memory(&device),
        };
        let load_seconds = t0.elapsed().as_secs_f64();
        Ok(LoadedModels { features, capabilities, load_seconds, device: Some(device) })
    }
}

/// A trained backend as `/v1/models` shows it once loaded.
fn loaded(b: ImageBackend, w: &WeightsSpec, m: &dyn LoadedFeatures) -> ModelInfo {
    let at = m.loaded();
    ModelInfo {
        name: b.to_string(),
        kind: w.kind.into(),
        loaded: true,
        path: Some(at.path.display().to_string()),
        reason: None,
        licence: Some(w.licence.into()),
        parameters: Some(at.parameters),
        device: Some(at.device.clone()),
        dtype: Some(at.dtype.into()),
    }
}

fn not_loaded(name: &str, kind: &str, why: &str) -> ModelInfo {
    ModelInfo {
        name: name.into(),
        kind: kind.into(),
        loaded: false,
        path: None,
        reason: Some(why.to_string()),
        licence: None,
        parameters: None,
        device: None,
        dtype: None,
    }
}

impl LoadedModels {
    /// No models, planning with what others advertise: an api replica plans with the
    /// capabilities its workers reported, and runs nothing itself.
    pub(crate) fn advertised(capabilities: Capabilities) -> LoadedModels {
        LoadedModels { features: FeatureModels::default(), capabilities, load_seconds: 0.0, device: None }
    }

    /// The capabilities with the device's memory read now where this process holds the models
    /// (the load-time reading where another process advertised them).
    pub fn capabilities_now(&self) -> Capabilities {
        let mut c = self.capabilities.clone();
        if let Some(m) = self.device.as_ref().and_then(crate::device::memory) {
            c.device_memory = Some(m);
        }
        c
    }
}
