//! The loaded models and what they make possible: loaded once (by the server at start, by
//! `gpcr register` / `gpcr eval` once per run), then shared by every registration.

use crate::device::{DeviceChoice, DeviceMemory, device_name};
use crate::error::{Error, ErrorCode, Result};
use crate::features::alike::{Alike, AlikeSize};
use crate::features::dinov2::Dinov2;
use crate::features::xfeat::Xfeat;
use crate::features::{FeatureModels, ImageBackend, backend::available};
use crate::generate::{Generator, Precision};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

/// Where the weights are. Each caller also says, in its own words, how a user configures a
/// model that is missing (settings and environment for the server, flags for the CLI): the
/// engine reports it and does not know about either.
#[derive(Debug, Clone, Default)]
pub struct ModelConfig {
    /// Diffusers-layout Stable Diffusion 1.5 folder and a depth ControlNet folder; both or none.
    pub sd: Option<PathBuf>,
    pub controlnet: Option<PathBuf>,
    /// LoRA adapters of the UNet (`generate::lora`), when set.
    pub unet_lora: Option<PathBuf>,
    pub precision: Precision,
    /// Where the models run: `models.device` / `--device`.
    pub device: DeviceChoice,
    /// DINOv2 weights folder (transformers or torch-hub layout).
    pub dinov2: Option<PathBuf>,
    /// How to turn generation on, e.g. "set models.sd and models.controlnet".
    pub generation_hint: String,
    /// How to turn the `dinov2` features on.
    pub dinov2_hint: String,
    /// ALIKE weights: the authors' `models/` folder (`alike-{t,s,n,l}.pth`) or one file, and
    /// the size to load from a folder.
    pub alike: Option<PathBuf>,
    pub alike_size: AlikeSize,
    /// XFeat weights: an ONNX export of the authors' network.
    pub xfeat: Option<PathBuf>,
    /// How to turn the `alike` / `xfeat` features on.
    pub alike_hint: String,
    pub xfeat_hint: String,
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
    /// Why the `dinov2` backend is off, when it is.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dinov2_reason: Option<String>,
    /// Why the `alike` / `xfeat` backends are off, when they are.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub alike_reason: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub xfeat_reason: Option<String>,
    /// Image-feature backends these models can run ("color", "keypoints", and "sd" / "dinov2" /
    /// "alike" / "xfeat" when their weights are loaded).
    #[cfg_attr(feature = "schema", schema(value_type = Vec<String>))]
    pub image_features: Vec<ImageBackend>,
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
const DINOV2_KIND: &str = "image features (DINOv2 ViT, candle-transformers)";
const ALIKE_KIND: &str = "image features (ALIKE dense descriptors, trained; Zhao et al. 2022)";
const XFEAT_KIND: &str = "image features (XFeat descriptors, trained; Potje et al. 2024)";
/// The licences the authors publish their weights under (copied beside the files).
const ALIKE_LICENCE: &str = "BSD-3-Clause";
const XFEAT_LICENCE: &str = "Apache-2.0";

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
        let dinov2_reason = match &cfg.dinov2 {
            Some(dir) => {
                let m = Dinov2::load_in(dir, &device, dtype)?;
                let (on, precision) = m.placement();
                features.dinov2 = Some(Arc::new(m));
                models.push(ModelInfo {
                    name: "dinov2".into(),
                    kind: DINOV2_KIND.into(),
                    loaded: true,
                    path: Some(dir.display().to_string()),
                    reason: None,
                    licence: None,
                    parameters: None,
                    device: Some(on),
                    dtype: Some(precision.into()),
                });
                None
            }
            None => {
                let why = format!("no DINOv2 weights configured: {}", cfg.dinov2_hint);
                models.push(not_loaded("dinov2", DINOV2_KIND, &why));
                Some(why)
            }
        };
        let alike_reason = match &cfg.alike {
            Some(path) => {
                let m = Alike::load(path, cfg.alike_size)?.place(&device, dtype)?;
                tracing::info!(file = %m.path().display(), size = %cfg.alike_size, "ALIKE loaded");
                models.push(ModelInfo {
                    name: "alike".into(),
                    kind: ALIKE_KIND.into(),
                    loaded: true,
                    path: Some(m.path().display().to_string()),
                    reason: None,
                    licence: Some(ALIKE_LICENCE.into()),
                    parameters: Some(m.parameters()),
                    device: Some(m.placement().0),
                    dtype: Some(m.placement().1.into()),
                });
                features.alike = Some(Arc::new(m));
                None
            }
            None => {
                let why = format!("no ALIKE weights configured: {}", cfg.alike_hint);
                models.push(ModelInfo {
                    licence: Some(ALIKE_LICENCE.into()),
                    ..not_loaded("alike", ALIKE_KIND, &why)
                });
                Some(why)
            }
        };
        let xfeat_reason = match &cfg.xfeat {
            Some(file) => {
                let m = Xfeat::load(file)?.place(&device, dtype)?;
                tracing::info!(file = %file.display(), "XFeat loaded");
                models.push(ModelInfo {
                    name: "xfeat".into(),
                    kind: XFEAT_KIND.into(),
                    loaded: true,
                    path: Some(file.display().to_string()),
                    reason: None,
                    licence: Some(XFEAT_LICENCE.into()),
                    parameters: Some(m.parameters()),
                    device: Some(m.placement().0),
                    dtype: Some(m.placement().1.into()),
                });
                features.xfeat = Some(Arc::new(m));
                None
            }
            None => {
                let why = format!("no XFeat weights configured: {}", cfg.xfeat_hint);
                models.push(ModelInfo {
                    licence: Some(XFEAT_LICENCE.into()),
                    ..not_loaded("xfeat", XFEAT_KIND, &why)
                });
                Some(why)
            }
        };
        let image_features = [
            ImageBackend::Color,
            ImageBackend::Keypoints,
            ImageBackend::Sd,
            ImageBackend::Dinov2,
            ImageBackend::Alike,
            ImageBackend::Xfeat,
        ]
        .into_iter()
        .filter(|b| available(*b, &features))
        .collect();
        let capabilities = Capabilities {
            generation: features.sd.is_some(),
            generation_reason,
            dinov2_reason,
            alike_reason,
            xfeat_reason,
            image_features,
            models,
            device: device_name(&device),
            dtype: cfg.precision,
            device_memory: crate::device::memory(&device),
        };
        let load_seconds = t0.elapsed().as_secs_f64();
        Ok(LoadedModels { features, capabilities, load_seconds, device: Some(device) })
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
