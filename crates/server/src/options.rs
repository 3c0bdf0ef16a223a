//! The optional `options` JSON part of an upload: how to read the clouds, and the request's
//! choices, which go to the engine's plan unchanged. Unknown fields are refused (422) so typos
//! do not silently fall back to defaults; a bad value names its field.

use crate::camera::Intrinsics;
use crate::engine::choices::{FusionStrategy, ImageBackend, ImageSource, Method, RefineMethod, SamplerKind};
use crate::engine::{ImageName, RequestOptions as Choices};
use crate::error::{Error, ErrorCode, Result};
use serde::{Deserialize, Deserializer};
use utoipa::ToSchema;

#[derive(Debug, Clone, Default, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
#[schema(examples(json!({"intrinsics": [585, 585, 320, 240], "depth_scale": 1000, "seed": 3})))]
pub struct RequestOptions {
    /// Voxel size in the clouds' units (0 or absent: automatic).
    pub voxel: Option<f32>,
    /// "auto", "kcore", "ransac" or "seed_cliques".
    #[schema(value_type = Option<String>)]
    pub method: Option<Method>,
    /// "auto" (GICP on sensor frames, point-to-plane on fused clouds), "gicp", "point_to_plane"
    /// or "none"; absent: the server's default (`capabilities.defaults` in `/readyz`).
    #[schema(value_type = Option<String>)]
    pub refine: Option<RefineMethod>,
    pub seed: Option<u64>,
    /// Intrinsics for both clouds: [fx, fy, cx, cy] or {"fx", "fy", "cx", "cy"}.
    pub intrinsics: Option<IntrinsicsSpec>,
    pub source_intrinsics: Option<IntrinsicsSpec>,
    pub target_intrinsics: Option<IntrinsicsSpec>,
    /// Depth PNG units per metre (default 1000).
    pub depth_scale: Option<f64>,
    /// Run Match-ControlNet generation (needs configured weights).
    pub generation: Option<bool>,
    pub prompt: Option<String>,
    pub negative_prompt: Option<String>,
    pub steps: Option<usize>,
    pub guidance: Option<f64>,
    pub controlnet_scale: Option<f64>,
    /// "ddim" or "dpm-solver++".
    #[schema(value_type = Option<String>)]
    pub scheduler: Option<SamplerKind>,
    /// Images to return besides the preview: condition, source, target, canvas.
    #[schema(value_type = Option<Vec<String>>)]
    pub images: Option<Vec<ImageName>>,
    /// Any registration parameter by name, as in a result's `params` (advanced).
    #[schema(value_type = Object)]
    pub params: Option<serde_json::Map<String, serde_json::Value>>,
    /// Image source for feature fusion: "auto" (uploaded colour when both views have it),
    /// "color", "generated" or "none".
    #[schema(value_type = Option<String>)]
    pub image_source: Option<ImageSource>,
    /// Image feature backends: "color", "keypoints" ("dinov2", "sd", "alike", "xfeat" need
    /// weights).
    #[schema(value_type = Option<Vec<String>>)]
    pub image_features: Option<Vec<ImageBackend>>,
    /// Fusion strategies: "noisy_and" (or "noisy-and"), "concat", "none" (one name or a list).
    #[schema(value_type = Object)]
    #[serde(default, deserialize_with = "one_or_many")]
    pub fusion: Option<Vec<FusionStrategy>>,
    /// Weight of the FPFH block in concat fusion (0..1).
    pub fusion_weight: Option<f32>,
    /// Any fusion option by name, as in the engine's fusion options (advanced).
    #[schema(value_type = Object)]
    pub fusion_options: Option<serde_json::Map<String, serde_json::Value>>,
}

/// A strategy or a list of them.
fn one_or_many<'de, D: Deserializer<'de>>(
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

/// Intrinsics given per cloud in a request's options.
#[derive(Debug, Clone, Copy, Deserialize, ToSchema, PartialEq)]
#[serde(untagged)]
pub enum IntrinsicsSpec {
    /// [fx, fy, cx, cy]
    List([f64; 4]),
    Object(Intrinsics),
}

impl IntrinsicsSpec {
    pub fn to_intrinsics(self) -> Intrinsics {
        match self {
            IntrinsicsSpec::List([fx, fy, cx, cy]) => Intrinsics { fx, fy, cx, cy, width: 0, height: 0 },
            IntrinsicsSpec::Object(k) => k,
        }
    }
}

fn invalid(field: &str, msg: impl Into<String>) -> Error {
    Error::new(ErrorCode::ValidationFailed, format!("options.{field}: {}", msg.into())).with("field", field)
}

impl RequestOptions {
    /// Parse the `options` part; bad JSON, unknown fields and bad values are 422 naming the
    /// field and where it is.
    pub fn parse(bytes: &[u8]) -> Result<Self> {
        if bytes.iter().all(|b| b.is_ascii_whitespace()) {
            return Ok(RequestOptions::default());
        }
        let mut de = serde_json::Deserializer::from_slice(bytes);
        serde_path_to_error::deserialize(&mut de).map_err(|e| {
            let path = e.path().to_string();
            let inner = e.into_inner();
            let field = if path == "." { String::new() } else { format!("options.{path}: ") };
            let mut err = Error::new(ErrorCode::ValidationFailed, format!("{field}{inner}"))
                .with("part", "options")
                .with("line", inner.line())
                .with("column", inner.column());
            if path != "." {
                err = err.with("field", path);
            }
            err
        })
    }

    /// The request's choices for the engine's plan (unset ones take the server's defaults).
    pub fn choices(&self) -> Choices {
        let mut images = vec![ImageName::Preview];
        for name in self.images.iter().flatten() {
            if !images.contains(name) {
                images.push(*name);
            }
        }
        Choices {
            voxel: self.voxel,
            method: self.method,
            refine: self.refine,
            seed: self.seed,
            correspondences: None,
            params: self.params.clone().unwrap_or_default(),
            generation: self.generation,
            prompt: self.prompt.clone(),
            negative_prompt: self.negative_prompt.clone(),
            steps: self.steps,
            guidance: self.guidance,
            controlnet_scale: self.controlnet_scale,
            scheduler: self.scheduler,
            width: None,
            height: None,
            image_source: self.image_source,
            image_features: self.image_features.clone(),
            fusion: self.fusion.clone(),
            fusion_weight: self.fusion_weight,
            fallback: None,
            fusion_options: self.fusion_options.clone().unwrap_or_default(),
            images,
        }
    }

    pub fn depth_scale(&self) -> Result<f64> {
        let d = self.depth_scale.unwrap_or(1000.0);
        if !(d.is_finite() && d > 0.0) {
            return Err(invalid("depth_scale", format!("{d}: must be positive")));
        }
        Ok(d)
    }

    /// The intrinsics of one side: its own, else the shared ones, checked.
    pub fn intrinsics(&self, source: bool) -> Result<Option<Intrinsics>> {
        for k in [self.intrinsics, self.source_intrinsics, self.target_intrinsics].into_iter().flatten() {
            k.to_intrinsics()
                .validate("options.intrinsics")
                .map_err(|e| Error { code: ErrorCode::ValidationFailed, ..e })?;
        }
        let own = if source { self.source_intrinsics } else { self.target_intrinsics };
        Ok(own.or(self.intrinsics).map(|k| k.to_intrinsics()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn options_parse_typed_and_refuse_typos_naming_the_field() {
        let o = RequestOptions::parse(
            br#"{"voxel": 0.05, "method": "kcore", "seed": 4, "params": {"fpfh_radius_factor": 6.0}}"#,
        )
        .unwrap();
        assert_eq!((o.voxel, o.method, o.seed), (Some(0.05), Some(Method::Kcore), Some(4)));
        let e = RequestOptions::parse(br#"{"voxle": 0.05}"#).unwrap_err();
        assert_eq!(e.code, ErrorCode::ValidationFailed);
        assert!(e.message.contains("voxle"), "{}", e.message);
        let e = RequestOptions::parse(br#"{"method": "magic"}"#).unwrap_err();
        assert!(e.message.contains("options.method") && e.message.contains("magic"), "{}", e.message);
        assert_eq!(e.details["field"], "method");
        assert!(RequestOptions::parse(br#"{"images": ["selfie"]}"#).is_err());
        assert!(RequestOptions::parse(b"  ").unwrap().voxel.is_none());
        let f = RequestOptions::parse(
            br#"{"image_features": ["color", "keypoints"], "fusion": "noisy-and", "fusion_weight": 0.7, "refine": "point_to_plane"}"#,
        )
        .unwrap();
        assert_eq!(f.fusion, Some(vec![FusionStrategy::NoisyAnd]));
        assert_eq!(f.refine, Some(RefineMethod::PointToPlane));
        let f = RequestOptions::parse(br#"{"fusion": ["concat", "noisy_and"]}"#).unwrap();
        assert_eq!(f.fusion.unwrap().len(), 2);
        let e = RequestOptions::parse(br#"{"fusion": "blend"}"#).unwrap_err();
        assert_eq!(e.code, ErrorCode::ValidationFailed);
        let k = RequestOptions::parse(br#"{"intrinsics": [585, 585, 320, 240]}"#).unwrap();
        assert_eq!(k.intrinsics(true).unwrap().unwrap().fx, 585.0);
    }
}
