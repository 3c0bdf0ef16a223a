//! The optional `options` JSON part of an upload: registration and generation settings.
//! Unknown fields are refused (422) so typos do not silently fall back to defaults.

use crate::config::Settings;
use crate::engine::job::{GenerationRequest, IntrinsicsSpec};
use crate::error::{Error, ErrorCode, Result};
use crate::features::FusionOptions;
use crate::generate::{GenerationParams, SamplerKind};
use crate::register::params::{Method, RegistrationParams};
use crate::register::refine::RefineMethod;
use serde::Deserialize;
use utoipa::ToSchema;

/// Images a client may ask for; the preview is always rendered.
pub const IMAGE_NAMES: [&str; 5] = ["preview", "condition", "source", "target", "canvas"];

#[derive(Debug, Clone, Default, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct RequestOptions {
    /// Voxel size in the clouds' units (0 or absent: automatic).
    pub voxel: Option<f32>,
    /// "auto", "kcore" or "ransac".
    pub method: Option<String>,
    /// "gicp", "point_to_plane" or "none".
    pub refine: Option<String>,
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
    pub scheduler: Option<String>,
    /// Images to return besides the preview: condition, source, target, canvas.
    pub images: Option<Vec<String>>,
    /// Any registration parameter by name, as in a result's `params` (advanced).
    #[schema(value_type = Object)]
    pub params: Option<serde_json::Map<String, serde_json::Value>>,
    /// Image source for feature fusion: "auto" (uploaded colour when both views have it),
    /// "color", "generated" or "none".
    pub image_source: Option<String>,
    /// Image feature backends: "color", "keypoints" ("dinov2", "sd" need weights).
    pub image_features: Option<Vec<String>>,
    /// Fusion strategies: "noisy-and", "concat", "none" (one name or a list).
    #[schema(value_type = Object)]
    pub fusion: Option<serde_json::Value>,
    /// Weight of the FPFH block in concat fusion (0..1).
    pub fusion_weight: Option<f32>,
    /// Any fusion option by name, as in `features::FusionOptions` (advanced).
    #[schema(value_type = Object)]
    pub fusion_options: Option<serde_json::Map<String, serde_json::Value>>,
}

fn invalid(field: &str, msg: impl Into<String>) -> Error {
    Error::new(ErrorCode::ValidationFailed, format!("options.{field}: {}", msg.into())).with("field", field)
}

impl RequestOptions {
    /// Parse the `options` part; bad JSON or unknown fields are 422 naming the problem.
    pub fn parse(bytes: &[u8]) -> Result<Self> {
        if bytes.iter().all(|b| b.is_ascii_whitespace()) {
            return Ok(RequestOptions::default());
        }
        serde_json::from_slice(bytes).map_err(|e| {
            Error::new(ErrorCode::ValidationFailed, format!("options part is not valid options JSON: {e}"))
                .with("part", "options")
                .with("line", e.line())
                .with("column", e.column())
        })
    }

    /// Registration parameters: server defaults, then these options.
    pub fn registration(&self, s: &Settings) -> Result<RegistrationParams> {
        let d = &s.registration;
        let method_text = self.method.as_deref().unwrap_or(&d.method);
        let method: Method = method_text.parse().map_err(|e: String| invalid("method", e))?;
        let refine_text = self.refine.as_deref().unwrap_or(&d.refine);
        let refine = match refine_text {
            "gicp" => RefineMethod::Gicp,
            "point_to_plane" => RefineMethod::PointToPlane,
            "none" => RefineMethod::None,
            other => return Err(invalid("refine", format!("{other:?}: use gicp, point_to_plane or none"))),
        };
        let voxel = match self.voxel.unwrap_or(d.voxel) {
            0.0 => None,
            v if v.is_finite() && v > 0.0 => Some(v),
            v => return Err(invalid("voxel", format!("{v}: use 0 (automatic) or a positive size"))),
        };
        let base = RegistrationParams {
            voxel,
            method,
            refine,
            seed: self.seed.unwrap_or(d.seed),
            max_reported_correspondences: 1000,
            ..Default::default()
        };
        let p = match &self.params {
            None => base,
            Some(extra) => {
                let mut doc = serde_json::to_value(&base).map_err(|e| Error::internal(e.to_string()))?;
                let map = doc.as_object_mut().ok_or_else(|| Error::internal("params are not an object"))?;
                for (k, v) in extra {
                    if !map.contains_key(k) {
                        return Err(invalid(&format!("params.{k}"), "unknown registration parameter"));
                    }
                    map.insert(k.clone(), v.clone());
                }
                serde_json::from_value(doc).map_err(|e| invalid("params", e.to_string()))?
            }
        };
        crate::register::pipeline::validate(&p)
            .map_err(|e| Error { code: ErrorCode::ValidationFailed, ..e })?;
        Ok(p)
    }

    pub fn generation(&self, s: &Settings) -> Result<GenerationRequest> {
        let g = &s.generation;
        let scheduler = self.scheduler.clone().unwrap_or_else(|| g.scheduler.clone());
        let p = GenerationParams {
            prompt: self.prompt.clone().unwrap_or_else(|| g.prompt.clone()),
            negative_prompt: self.negative_prompt.clone().unwrap_or_else(|| g.negative_prompt.clone()),
            steps: self.steps.unwrap_or(g.steps),
            guidance_scale: self.guidance.unwrap_or(g.guidance),
            controlnet_scale: self.controlnet_scale.unwrap_or(g.controlnet_scale),
            scheduler: SamplerKind::parse(&scheduler)
                .map_err(|_| invalid("scheduler", format!("{scheduler:?}: use ddim or dpm-solver++")))?,
            width: g.width,
            height: g.height,
        };
        if !(1..=1000).contains(&p.steps) {
            return Err(invalid("steps", format!("{}: use 1 to 1000", p.steps)));
        }
        if !(p.guidance_scale.is_finite() && p.guidance_scale >= 0.0) {
            return Err(invalid("guidance", format!("{}: use a number >= 0", p.guidance_scale)));
        }
        if !(p.controlnet_scale.is_finite() && p.controlnet_scale >= 0.0) {
            return Err(invalid("controlnet_scale", format!("{}: use a number >= 0", p.controlnet_scale)));
        }
        Ok(GenerationRequest { enabled: self.generation.unwrap_or(false), params: p })
    }

    /// Fusion options: the defaults (colour + noisy-AND when both views carry colour), then these.
    pub fn fusion(&self) -> Result<FusionOptions> {
        let mut doc =
            serde_json::to_value(FusionOptions::default()).map_err(|e| Error::internal(e.to_string()))?;
        let map = doc.as_object_mut().ok_or_else(|| Error::internal("fusion options are not an object"))?;
        if let Some(extra) = &self.fusion_options {
            for (k, v) in extra {
                if !map.contains_key(k) {
                    return Err(invalid(&format!("fusion_options.{k}"), "unknown fusion option"));
                }
                map.insert(k.clone(), v.clone());
            }
        }
        if let Some(v) = &self.image_source {
            map.insert("image_source".into(), v.clone().into());
        }
        if let Some(v) = &self.image_features {
            map.insert("image_features".into(), v.clone().into());
        }
        if let Some(v) = &self.fusion {
            // "noisy-and" as written on the command line, or the serde name "noisy_and".
            let norm = |x: &serde_json::Value| match x.as_str() {
                Some(s) => serde_json::Value::String(s.replace('-', "_")),
                None => x.clone(),
            };
            let list = match v {
                serde_json::Value::Array(a) => a.iter().map(norm).collect(),
                other => vec![norm(other)],
            };
            map.insert("fusion".into(), serde_json::Value::Array(list));
        }
        if let Some(w) = self.fusion_weight {
            map.insert("fusion_weight".into(), w.into());
        }
        let o: FusionOptions = serde_json::from_value(doc).map_err(|e| invalid("fusion", e.to_string()))?;
        o.validate().map_err(|e| Error { code: ErrorCode::ValidationFailed, ..e })?;
        Ok(o)
    }

    pub fn images(&self) -> Result<Vec<String>> {
        let mut out = vec!["preview".to_string()];
        for name in self.images.iter().flatten() {
            if !IMAGE_NAMES.contains(&name.as_str()) {
                return Err(invalid("images", format!("{name:?}: choose from {}", IMAGE_NAMES.join(", "))));
            }
            if !out.contains(name) {
                out.push(name.clone());
            }
        }
        Ok(out)
    }

    pub fn depth_scale(&self) -> Result<f64> {
        let d = self.depth_scale.unwrap_or(1000.0);
        if !(d.is_finite() && d > 0.0) {
            return Err(invalid("depth_scale", format!("{d}: must be positive")));
        }
        Ok(d)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn options_merge_with_defaults_and_refuse_typos() {
        let s = Settings::defaults();
        let o = RequestOptions::parse(
            br#"{"voxel": 0.05, "method": "kcore", "seed": 4, "params": {"fpfh_radius_factor": 6.0}}"#,
        )
        .unwrap();
        let p = o.registration(&s).unwrap();
        assert_eq!((p.voxel, p.method, p.seed, p.fpfh_radius_factor), (Some(0.05), Method::Kcore, 4, 6.0));
        let e = RequestOptions::parse(br#"{"voxle": 0.05}"#).unwrap_err();
        assert_eq!(e.code, ErrorCode::ValidationFailed);
        assert!(e.message.contains("voxle"), "{}", e.message);
        let e = RequestOptions::parse(br#"{"method": "magic"}"#).unwrap().registration(&s).unwrap_err();
        assert!(e.message.contains("options.method"), "{}", e.message);
        let e = RequestOptions::parse(br#"{"params": {"nope": 1}}"#).unwrap().registration(&s).unwrap_err();
        assert!(e.message.contains("params.nope"), "{}", e.message);
        assert!(RequestOptions::parse(br#"{"images": ["selfie"]}"#).unwrap().images().is_err());
        assert!(RequestOptions::parse(b"  ").unwrap().voxel.is_none());
        let f = RequestOptions::parse(
            br#"{"image_features": ["color", "keypoints"], "fusion": "noisy-and", "fusion_weight": 0.7}"#,
        )
        .unwrap()
        .fusion()
        .unwrap();
        assert_eq!((f.image_features.len(), f.fusion.len(), f.fusion_weight), (2, 1, 0.7));
        let e = RequestOptions::parse(br#"{"fusion": "blend"}"#).unwrap().fusion().unwrap_err();
        assert_eq!(e.code, ErrorCode::ValidationFailed);
        let k = RequestOptions::parse(br#"{"intrinsics": [585, 585, 320, 240]}"#).unwrap();
        assert_eq!(k.intrinsics.unwrap().to_intrinsics().fx, 585.0);
    }
}
