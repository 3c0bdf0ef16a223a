//! The image-feature backends, one row each: its name and where its features come from
//! (nothing, the generator, or weights of its own: what they are, what `/v1/models` calls them,
//! their licence, where to get them, how they load). The model loader, the planner, `/v1/models`, the
//! settings, the command-line flags and `gpcr models sources` all read this table, so a new
//! backend is its own file plus one row here (and its name in `ImageBackend`).
//!
//! Every backend that needs weights refuses without them, with an error that says what it
//! needs, instead of producing features: a caller never mistakes a placeholder for a result.

use super::dense::{DenseBackend, LoadRequest, LoadedFeatures};
use super::{FeatureModels, FusionOptions, ImageBackend, alike, color, dinov2, sd_features, xfeat};
use crate::error::{Error, ErrorCode, Result};
use candle_core::{DType, Device};
use std::path::PathBuf;
use std::sync::Arc;

/// One backend.
pub struct BackendSpec {
    pub backend: ImageBackend,
    pub source: Source,
}

/// Where a backend's features come from.
pub enum Source {
    /// Computed from the image alone: every server runs it. `dense` builds the dense backend;
    /// `None` for keypoints, which make a correspondence set of their own (`keypoints.rs`).
    WeightFree { dense: Option<MakeDense> },
    /// The generator's UNet: available where generation is.
    Generator { needs: &'static str },
    /// Trained weights of its own, configured by a setting and a flag named after the backend.
    Weights(WeightsSpec),
}

/// Builds a weight-free dense backend from the request's options.
pub type MakeDense = fn(&FusionOptions) -> Box<dyn DenseBackend>;

/// Loads trained weights onto a device, in a precision.
pub type LoadWeights = fn(&LoadRequest) -> Result<Arc<dyn LoadedFeatures>>;

/// A backend's own weights.
pub struct WeightsSpec {
    /// The model's name in messages ("ALIKE").
    pub title: &'static str,
    /// What `/v1/models` says it is.
    pub kind: &'static str,
    /// The licence the weights are published under (SPDX).
    pub licence: &'static str,
    /// What to point the setting or flag at.
    pub form: &'static str,
    pub path: PathForm,
    /// Where the files come from and under which terms (`gpcr models sources`).
    pub provenance: &'static str,
    /// A second setting choosing among the weights (ALIKE's size).
    pub variant: Option<VariantSpec>,
    /// Load from a path and the variant (the table's default when unset), onto a device.
    pub load: LoadWeights,
}

/// Whether the weights are a folder, a file, or either.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PathForm {
    Folder,
    File,
    FileOrFolder,
}

/// A choice among a backend's weights, set next to its path.
pub struct VariantSpec {
    /// The setting's name (`models.alike_size`, `--alike-size`).
    pub key: &'static str,
    pub what: &'static str,
    pub choices: &'static [&'static str],
    pub default: &'static str,
}

/// Where a user put a backend's weights.
#[derive(Debug, Clone, PartialEq)]
pub struct WeightsPath {
    pub path: PathBuf,
    /// The variant's choice, when the backend has one and it was set.
    pub variant: Option<String>,
}

impl WeightsPath {
    pub fn new(path: impl Into<PathBuf>) -> WeightsPath {
        WeightsPath { path: path.into(), variant: None }
    }
}

/// Every backend, in the order capabilities and `/v1/models` list them.
pub static BACKENDS: &[BackendSpec] = &[
    BackendSpec {
        backend: ImageBackend::Color,
        source: Source::WeightFree { dense: Some(color::dense_backend) },
    },
    BackendSpec { backend: ImageBackend::Keypoints, source: Source::WeightFree { dense: None } },
    BackendSpec {
        backend: ImageBackend::Sd,
        source: Source::Generator {
            needs: "Stable Diffusion 1.5 UNet weights (the generator's diffusers folder)",
        },
    },
    BackendSpec {
        backend: ImageBackend::Dinov2,
        source: Source::Weights(WeightsSpec {
            title: "DINOv2",
            kind: "image features (DINOv2 ViT, candle-transformers)",
            licence: "Apache-2.0",
            form: "a folder with config.json and model.safetensors, as facebook/dinov2-small ships",
            path: PathForm::Folder,
            provenance: "DINOv2 ViT-S/14 (Oquab et al. 2023), Apache-2.0: facebook/dinov2-small on the \
                         Hugging Face Hub (config.json + model.safetensors).",
            variant: None,
            load: dinov2::load_backend,
        }),
    },
    BackendSpec {
        backend: ImageBackend::Alike,
        source: Source::Weights(WeightsSpec {
            title: "ALIKE",
            kind: "image features (ALIKE dense descriptors, trained; Zhao et al. 2022)",
            licence: "BSD-3-Clause",
            form: "the authors' folder of alike-{t,s,n,l}.pth (or one of those files)",
            path: PathForm::FileOrFolder,
            provenance: "ALIKE-T/S/N/L (Zhao et al., IEEE TMM 2022), BSD-3-Clause. Files: alike-t.pth, \
                         alike-s.pth, alike-n.pth, alike-l.pth (PyTorch state dicts, 0.35-2.6 MB) from the \
                         authors' GitHub repository Shiaoming/ALIKE, folder models/ (commit 4e61fc7).",
            variant: Some(VariantSpec {
                key: "alike_size",
                what: "ALIKE size loaded from a folder",
                choices: &["t", "s", "n", "l"],
                default: "t",
            }),
            load: alike::load_backend,
        }),
    },
    BackendSpec {
        backend: ImageBackend::Xfeat,
        source: Source::Weights(WeightsSpec {
            title: "XFeat",
            kind: "image features (XFeat descriptors, trained; Potje et al. 2024)",
            licence: "Apache-2.0",
            form: "an ONNX export of the authors' weights (such as xfeat_2048_640x360.onnx)",
            path: PathForm::File,
            provenance: "XFeat (Potje et al., CVPR 2024), Apache-2.0. File: xfeat_2048_640x360.onnx \
                         (2.7 MB), an ONNX export of the authors' weights/xfeat.pt (GitHub: \
                         verlab/accelerated_features), from the GitHub fork noahzhy/xfeat_lightglue_onnx at \
                         commit a6fbc72, path onnx/ (removed from that fork's later commits).",
            variant: None,
            load: xfeat::load_backend,
        }),
    },
];

/// The row of a backend (every variant of `ImageBackend` has one: a test checks it).
pub fn spec(b: ImageBackend) -> &'static BackendSpec {
    BACKENDS.iter().find(|s| s.backend == b).expect("every image backend has a row in BACKENDS")
}

/// The rows whose backends load weights of their own.
pub fn with_weights() -> impl Iterator<Item = (&'static BackendSpec, &'static WeightsSpec)> {
    BACKENDS.iter().filter_map(|s| match &s.source {
        Source::Weights(w) => Some((s, w)),
        _ => None,
    })
}

impl WeightsSpec {
    /// Load `w`, the variant defaulting to the table's.
    pub fn load_from(
        &self,
        w: &WeightsPath,
        device: &Device,
        dtype: DType,
    ) -> Result<Arc<dyn LoadedFeatures>> {
        let variant = w.variant.as_deref().or(self.variant.as_ref().map(|v| v.default));
        (self.load)(&LoadRequest { path: &w.path, variant, device, dtype })
    }
}

impl BackendSpec {
    /// What the backend needs to run, for messages (`None`: nothing).
    pub fn needs(&self) -> Option<String> {
        match &self.source {
            Source::WeightFree { .. } => None,
            Source::Generator { needs } => Some(needs.to_string()),
            Source::Weights(w) => Some(format!("{} weights ({})", w.title, w.form)),
        }
    }
}

/// The error every weight-backed backend gives without weights.
pub fn weights_missing(b: ImageBackend) -> Error {
    let what = spec(b).needs().unwrap_or_else(|| "no weights".into());
    Error::new(
        ErrorCode::ModelUnavailable,
        format!("image features {:?}: weights not configured: needs {what}", b.to_string()),
    )
    .with("image_features", b.to_string())
}

/// Whether `models` can run backend `b`.
pub fn available(b: ImageBackend, models: &FeatureModels) -> bool {
    match spec(b).source {
        Source::WeightFree { .. } => true,
        Source::Generator { .. } => models.sd.is_some(),
        Source::Weights(_) => models.learned(b).is_some(),
    }
}

/// The dense backend for a choice (`None` for keypoints, which are not dense); a backend
/// without its weights is an error.
pub fn dense_backend(
    b: ImageBackend,
    o: &FusionOptions,
    models: &FeatureModels,
) -> Result<Option<Box<dyn DenseBackend>>> {
    Ok(match spec(b).source {
        Source::WeightFree { dense } => dense.map(|make| make(o)),
        Source::Generator { .. } => {
            let g = models.sd.clone().ok_or_else(|| weights_missing(b))?;
            Some(Box::new(sd_features::SdBackend { generator: g, options: o.sd.clone() }))
        }
        Source::Weights(_) => Some(Box::new(models.learned(b).cloned().ok_or_else(|| weights_missing(b))?)),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::alike::AlikeSize;

    #[test]
    fn every_backend_has_one_row() {
        // Every variant, read from the names serde expects (a new variant is checked unlisted).
        let e = "?".parse::<ImageBackend>().unwrap_err();
        let list = e.rsplit("expected ").next().unwrap().trim_start_matches("one of ");
        let names: Vec<&str> = list.split([',', ' ']).filter(|n| !n.is_empty() && *n != "or").collect();
        assert!(names.len() >= 6, "{e}");
        for name in &names {
            let b: ImageBackend = name.parse().unwrap();
            assert_eq!(BACKENDS.iter().filter(|s| s.backend == b).count(), 1, "{b}");
        }
        assert_eq!(BACKENDS.len(), names.len());
    }

    #[test]
    fn alike_sizes_are_the_variant_choices() {
        let (_, w) = with_weights().find(|(s, _)| s.backend == ImageBackend::Alike).unwrap();
        let v = w.variant.as_ref().unwrap();
        let sizes: Vec<String> = AlikeSize::ALL.iter().map(|s| s.to_string()).collect();
        assert_eq!(v.choices, sizes.iter().map(String::as_str).collect::<Vec<_>>());
        assert!(v.choices.contains(&v.default));
    }

    #[test]
    fn learned_backends_refuse_without_weights() {
        for b in [ImageBackend::Dinov2, ImageBackend::Sd, ImageBackend::Alike, ImageBackend::Xfeat] {
            let e = weights_missing(b);
            assert!(e.message.contains("weights not configured"), "{}", e.message);
            let (o, m) = (FusionOptions::default(), FeatureModels::default());
            assert!(!available(b, &m));
            let e = dense_backend(b, &o, &m).err().expect("no backend without weights");
            assert_eq!(e.code, ErrorCode::ModelUnavailable);
        }
        let (o, m) = (FusionOptions::default(), FeatureModels::default());
        assert!(dense_backend(ImageBackend::Keypoints, &o, &m).unwrap().is_none());
        assert!(dense_backend(ImageBackend::Color, &o, &m).unwrap().is_some());
    }

    #[test]
    fn a_missing_weights_path_names_the_file() {
        for (s, w) in with_weights() {
            let e = w
                .load_from(&WeightsPath::new("/no/such/weights"), &Device::Cpu, DType::F32)
                .err()
                .unwrap_or_else(|| panic!("{} loaded from nothing", s.backend));
            assert!(e.message.contains("/no/such/weights"), "{}: {}", s.backend, e.message);
        }
    }
}
