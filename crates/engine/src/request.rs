//! What a caller asks of one registration: the two clouds with their optional colour images,
//! and the request's choices. The CLI builds these from its flags, the server from an upload's
//! `options` part; unset choices take the defaults of `config/default.toml`'s
//! `[registration]` and `[generation]` sections and the fusion defaults, for both alike.

use crate::cloud::PointCloud;
use crate::cloud::io::LoadReport;
use crate::config::Settings;
use crate::error::{Error, ErrorCode, Result};
use crate::features::{FusionOptions, FusionStrategy, ImageBackend, ImageSource};
use crate::generate::{GenerationParams, SamplerKind};
use crate::register::params::{Method, RegistrationParams};
use crate::register::refine::RefineMethod;
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};
use std::sync::Arc;

/// One cloud as read or uploaded.
#[derive(Debug, Clone)]
pub struct CloudInput {
    /// File or upload part name, used in messages.
    pub name: String,
    pub cloud: PointCloud,
    pub load: LoadReport,
    /// The bytes it was parsed from, when uploaded: the shared store keeps these instead of
    /// the parsed arrays (a depth PNG is several times smaller than its points) and a worker
    /// parses them again, exactly as the upload was.
    pub upload: Option<Arc<Upload>>,
}

/// An uploaded cloud file and how it was read.
#[derive(Debug, Clone)]
pub struct Upload {
    pub file_name: String,
    pub bytes: Vec<u8>,
    pub read: crate::cloud::io::ReadOptions,
}

/// The pair to register.
#[derive(Debug, Clone)]
pub struct Request {
    pub source: CloudInput,
    pub target: CloudInput,
    /// Colour images given with the clouds (decoded), for the colour image source.
    pub source_image: Option<image::RgbImage>,
    pub target_image: Option<image::RgbImage>,
    pub options: RequestOptions,
}

/// Images a registration can make besides its result.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ImageName {
    /// Both clouds after alignment, in two colours.
    Preview,
    /// The coupled depth condition (source on top of target).
    Condition,
    /// The generated views and their canvas.
    Source,
    Target,
    Canvas,
}

gpcr_geometry::choice_names!(ImageName => "image");

impl ImageName {
    pub const ALL: [ImageName; 5] =
        [ImageName::Preview, ImageName::Condition, ImageName::Source, ImageName::Target, ImageName::Canvas];
}

/// A request's choices; `None` or empty takes the default. One type for every caller: the CLI
/// fills it from flags, the server reads it from an upload's `options` part (unknown fields
/// refused, so a typo never falls back to a default silently) and documents it from here.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct RequestOptions {
    /// Voxel size in the clouds' units (0 or absent: automatic).
    pub voxel: Option<f32>,
    /// "auto", "kcore", "ransac" or "seed_cliques".
    #[cfg_attr(feature = "schema", schema(value_type = Option<String>))]
    pub method: Option<Method>,
    /// "auto" (GICP on sensor frames, point-to-plane on fused clouds), "gicp", "point_to_plane"
    /// or "none"; absent: the server's default (`capabilities.defaults` in `/readyz`).
    #[cfg_attr(feature = "schema", schema(value_type = Option<String>))]
    pub refine: Option<RefineMethod>,
    pub seed: Option<u64>,
    /// Supporting correspondences kept in the result (default `registration.correspondences`).
    pub correspondences: Option<usize>,
    /// Any registration parameter by name (dotted for nested ones), as in a result's `params`
    /// (advanced).
    #[cfg_attr(feature = "schema", schema(value_type = Object))]
    pub params: Map<String, Value>,
    /// Run Match-ControlNet generation (true/false); absent: decided from the image source and
    /// the models loaded.
    pub generation: Option<bool>,
    pub prompt: Option<String>,
    pub negative_prompt: Option<String>,
    pub steps: Option<usize>,
    /// Classifier-free guidance scale (1 or less: no guidance); `guidance` is read as well.
    #[serde(alias = "guidance")]
    pub guidance_scale: Option<f64>,
    pub controlnet_scale: Option<f64>,
    /// "ddim" or "dpm-solver++".
    #[cfg_attr(feature = "schema", schema(value_type = Option<String>))]
    pub scheduler: Option<SamplerKind>,
    /// Size of one generated view in pixels (a caller may keep it to its settings: the server
    /// refuses it per request).
    pub width: Option<u32>,
    pub height: Option<u32>,
    /// Image source for feature fusion: "auto" (uploaded colour when both views have it),
    /// "color", "generated" or "none".
    #[cfg_attr(feature = "schema", schema(value_type = Option<String>))]
    pub image_source: Option<ImageSource>,
    /// Image feature backends by name, as `/v1/models` lists them under `backends`: "color" and
    /// "keypoints" everywhere, the others where their weights are loaded.
    #[cfg_attr(feature = "schema", schema(value_type = Option<Vec<String>>))]
    pub image_features: Option<Vec<ImageBackend>>,
    /// Fusion strategies: "noisy_and" (or "noisy-and"), "concat", "none" (one name or a list).
    #[cfg_attr(feature = "schema", schema(value_type = Object))]
    #[serde(deserialize_with = "one_or_many")]
    pub fusion: Option<Vec<FusionStrategy>>,
    /// Weight of the FPFH block in concat fusion (0..1).
    pub fusion_weight: Option<f32>,
    /// Keep geometry when a fused estimate disagrees with it on fewer inliers (default true).
    pub fallback: Option<bool>,
    /// Any fusion option by name (dotted for nested ones), as in the fusion options (advanced).
    #[cfg_attr(feature = "schema", schema(value_type = Object))]
    pub fusion_options: Map<String, Value>,
    /// Images to make besides the result: condition, source, target, canvas (the server always
    /// makes the preview).
    #[cfg_attr(feature = "schema", schema(value_type = Vec<String>))]
    pub images: Vec<ImageName>,
}

/// A strategy or a list of them.
fn one_or_many<'de, D: serde::Deserializer<'de>>(
    d: D,
) -> std::result::Result<Option<Vec<FusionStrategy>>, D::Error> {
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum OneOrMany {
        One(FusionStrategy),
        Many(Vec<FusionStrategy>),
    }
    Ok(Option::<OneOrMany>::deserialize(d)?.map(|v| match v {
        OneOrMany::One(f) => vec![f],
        OneOrMany::Many(v) => v,
    }))
}

/// The request defaults: `config/default.toml`'s `[registration]` and `[generation]` sections
/// (the server's settings, or the embedded defaults for the CLI).
#[derive(Debug, Clone)]
pub struct RequestDefaults {
    pub voxel: f32,
    pub method: Method,
    pub refine: RefineMethod,
    pub seed: u64,
    pub correspondences: usize,
    pub generation: GenerationParams,
}

impl RequestDefaults {
    pub fn from_settings(s: &Settings) -> RequestDefaults {
        let (r, g) = (&s.registration, &s.generation);
        RequestDefaults {
            voxel: r.voxel,
            method: r.method,
            refine: r.refine,
            seed: r.seed,
            correspondences: r.correspondences,
            generation: g.clone(),
        }
    }
}

/// A request's field with an unusable value: 422 on the server, exit 2 on the command line.
pub fn invalid(field: &str, value: impl std::fmt::Display, why: impl std::fmt::Display) -> Error {
    Error::new(ErrorCode::ValidationFailed, format!("{field} = {value}: {why}"))
        .with("field", field)
        .with("value", value.to_string())
}

impl RequestOptions {
    /// The registration parameters: defaults, then these options, then the named overrides.
    pub fn registration(&self, d: &RequestDefaults) -> Result<RegistrationParams> {
        let voxel = match self.voxel.unwrap_or(d.voxel) {
            0.0 => None,
            v if v.is_finite() && v > 0.0 => Some(v),
            v => return Err(invalid("voxel", v, "use 0 (automatic) or a positive size")),
        };
        let base = RegistrationParams {
            voxel,
            method: self.method.unwrap_or(d.method),
            refine: self.refine.unwrap_or(d.refine),
            seed: self.seed.unwrap_or(d.seed),
            max_reported_correspondences: self.correspondences.unwrap_or(d.correspondences),
            ..Default::default()
        };
        let p: RegistrationParams = with_overrides(&base, &self.params, "params", "registration parameter")?;
        crate::register::pipeline::validate(&p)
            .map_err(|e| Error { code: ErrorCode::ValidationFailed, ..e })?;
        Ok(p)
    }

    /// The generator's settings: defaults, then these options, checked against its ranges.
    pub fn generation_params(&self, d: &RequestDefaults) -> Result<GenerationParams> {
        let g = &d.generation;
        let p = GenerationParams {
            prompt: self.prompt.clone().unwrap_or_else(|| g.prompt.clone()),
            negative_prompt: self.negative_prompt.clone().unwrap_or_else(|| g.negative_prompt.clone()),
            steps: self.steps.unwrap_or(g.steps),
            guidance_scale: self.guidance_scale.unwrap_or(g.guidance_scale),
            controlnet_scale: self.controlnet_scale.unwrap_or(g.controlnet_scale),
            scheduler: self.scheduler.unwrap_or(g.scheduler),
            width: self.width.unwrap_or(g.width),
            height: self.height.unwrap_or(g.height),
        };
        // The generator's own ranges, checked here so a request is refused at submission.
        p.validate(8).map_err(|e| Error { code: ErrorCode::ValidationFailed, ..e })?;
        Ok(p)
    }

    /// The fusion options: defaults (colour + noisy-AND), the named overrides, then these.
    pub fn fusion(&self) -> Result<FusionOptions> {
        let mut o: FusionOptions = with_overrides(
            &FusionOptions::default(),
            &self.fusion_options,
            "fusion_options",
            "fusion option",
        )?;
        if let Some(v) = self.image_source {
            o.image_source = v;
        }
        if let Some(v) = &self.image_features {
            o.image_features = v.clone();
        }
        if let Some(v) = &self.fusion {
            o.fusion = v.clone();
        }
        if let Some(v) = self.fusion_weight {
            o.fusion_weight = v;
        }
        if let Some(v) = self.fallback {
            o.fallback = v;
        }
        o.validate().map_err(|e| Error { code: ErrorCode::ValidationFailed, ..e })?;
        Ok(o)
    }
}

/// `base` with named fields replaced (a dotted name reaches into nested options), through the
/// serde form, so every field is reachable by the name a result reports it under.
fn with_overrides<T: Serialize + serde::de::DeserializeOwned>(
    base: &T,
    overrides: &Map<String, Value>,
    field: &str,
    what: &str,
) -> Result<T> {
    let to_err = |e: serde_json::Error| Error::internal(e.to_string());
    let mut doc = serde_json::to_value(base).map_err(to_err)?;
    for (name, value) in overrides {
        let mut slot = &mut doc;
        for part in name.split('.') {
            slot = match slot.get_mut(part) {
                Some(s) => s,
                None => return Err(invalid(&format!("{field}.{name}"), value, format!("unknown {what}"))),
            };
        }
        *slot = value.clone();
    }
    serde_json::from_value(doc).map_err(|e| invalid(field, Value::Object(overrides.clone()), e))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn defaults() -> RequestDefaults {
        RequestDefaults::from_settings(&Settings::defaults())
    }

    #[test]
    fn options_merge_with_the_settings_defaults() {
        let mut params = Map::new();
        params.insert("fpfh_radius_factor".into(), 6.0.into());
        params.insert("matching.ratio".into(), 0.8.into());
        let o = RequestOptions {
            voxel: Some(0.05),
            method: Some(Method::Kcore),
            seed: Some(4),
            params,
            ..Default::default()
        };
        let p = o.registration(&defaults()).unwrap();
        assert_eq!((p.voxel, p.method, p.seed, p.fpfh_radius_factor), (Some(0.05), Method::Kcore, 4, 6.0));
        assert_eq!(p.max_reported_correspondences, Settings::defaults().registration.correspondences);
        let g = RequestOptions::default().generation_params(&defaults()).unwrap();
        assert_eq!(g.negative_prompt, Settings::defaults().generation.negative_prompt, "one default for all");
    }

    #[test]
    fn bad_values_name_the_field() {
        let mut params = Map::new();
        params.insert("nope".into(), 1.into());
        let e = RequestOptions { params, ..Default::default() }.registration(&defaults()).unwrap_err();
        assert_eq!(e.code, ErrorCode::ValidationFailed);
        assert!(e.message.contains("params.nope"), "{}", e.message);
        let e =
            RequestOptions { voxel: Some(-1.0), ..Default::default() }.registration(&defaults()).unwrap_err();
        assert!(e.message.contains("voxel"), "{}", e.message);
        // The generator's own range, refused at submission instead of when the job runs.
        let e = RequestOptions { guidance_scale: Some(150.0), ..Default::default() }
            .generation_params(&defaults())
            .unwrap_err();
        assert_eq!(e.code, ErrorCode::ValidationFailed);
        assert!(e.message.contains("guidance"), "{}", e.message);
        let e = RequestOptions { fusion_weight: Some(1.5), ..Default::default() }.fusion().unwrap_err();
        assert_eq!(e.code, ErrorCode::ValidationFailed);
    }
}
