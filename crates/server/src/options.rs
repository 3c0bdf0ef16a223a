//! The optional `options` JSON part of an upload: how to read the clouds (what the files cannot
//! say themselves) and the request's choices, which are the engine's own [`Choices`] type and go
//! to its plan unchanged. One flat object; unknown fields are refused (422) so typos do not
//! silently fall back to defaults; a bad value names its field.

use crate::camera::Intrinsics;
use crate::engine::{ImageName, RequestOptions as Choices};
use crate::error::{Error, ErrorCode, Result};
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};
use utoipa::ToSchema;

/// How to read the uploaded clouds.
#[derive(Debug, Clone, Default, Serialize, Deserialize, ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct ReadOptions {
    /// Intrinsics for both clouds: [fx, fy, cx, cy] or {"fx", "fy", "cx", "cy"}.
    pub intrinsics: Option<IntrinsicsSpec>,
    pub source_intrinsics: Option<IntrinsicsSpec>,
    pub target_intrinsics: Option<IntrinsicsSpec>,
    /// Depth PNG units per metre (default 1000).
    pub depth_scale: Option<f64>,
}

impl ReadOptions {
    const FIELDS: [&str; 4] = ["intrinsics", "source_intrinsics", "target_intrinsics", "depth_scale"];
}

/// Choices the server keeps to its own settings: the size of a generated view decides its
/// memory and time, so `generation.width`/`height` set it for every job.
const SERVER_SETTINGS: [(&str, &str); 2] = [("width", "generation.width"), ("height", "generation.height")];

/// The `options` part: [`ReadOptions`] and the request's choices side by side in one object.
#[derive(Debug, Clone, Default, Serialize, ToSchema)]
#[schema(examples(json!({"intrinsics": [585, 585, 320, 240], "depth_scale": 1000, "seed": 3})))]
pub struct UploadOptions {
    #[serde(flatten)]
    pub read: ReadOptions,
    #[serde(flatten)]
    pub choices: Choices,
}

/// Intrinsics given per cloud in a request's options.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, ToSchema, PartialEq)]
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

impl UploadOptions {
    /// Parse the `options` part; bad JSON, unknown fields and bad values are 422 naming the
    /// field (and, for JSON that does not parse, where it is).
    pub fn parse(bytes: &[u8]) -> Result<Self> {
        if bytes.iter().all(|b| b.is_ascii_whitespace()) {
            return Ok(UploadOptions::default());
        }
        let doc: Map<String, Value> = serde_json::from_slice(bytes).map_err(|e| {
            Error::new(ErrorCode::ValidationFailed, e.to_string())
                .with("part", "options")
                .with("line", e.line())
                .with("column", e.column())
        })?;
        if let Some((field, setting)) = SERVER_SETTINGS.iter().find(|(f, _)| doc.contains_key(*f)) {
            return Err(invalid(field, format!("set by the server's {setting} setting, not per request")));
        }
        let (read, rest): (Map<String, Value>, Map<String, Value>) =
            doc.into_iter().partition(|(k, _)| ReadOptions::FIELDS.contains(&k.as_str()));
        Ok(UploadOptions { read: typed(read)?, choices: typed(rest)? })
    }

    /// The request's choices for the engine's plan (unset ones take the server's defaults),
    /// the preview always among the images.
    pub fn choices(&self) -> Choices {
        let mut images = vec![ImageName::Preview];
        for name in &self.choices.images {
            if !images.contains(name) {
                images.push(*name);
            }
        }
        Choices { images, ..self.choices.clone() }
    }

    pub fn depth_scale(&self) -> Result<f64> {
        let d = self.read.depth_scale.unwrap_or(1000.0);
        if !(d.is_finite() && d > 0.0) {
            return Err(invalid("depth_scale", format!("{d}: must be positive")));
        }
        Ok(d)
    }

    /// The intrinsics of one side: its own, else the shared ones, checked.
    pub fn intrinsics(&self, source: bool) -> Result<Option<Intrinsics>> {
        let r = &self.read;
        for k in [r.intrinsics, r.source_intrinsics, r.target_intrinsics].into_iter().flatten() {
            k.to_intrinsics()
                .validate("options.intrinsics")
                .map_err(|e| Error { code: ErrorCode::ValidationFailed, ..e })?;
        }
        let own = if source { r.source_intrinsics } else { r.target_intrinsics };
        Ok(own.or(r.intrinsics).map(|k| k.to_intrinsics()))
    }
}

/// One half of the options object as its type; an error names the field it is about.
fn typed<T: serde::de::DeserializeOwned>(fields: Map<String, Value>) -> Result<T> {
    serde_path_to_error::deserialize(Value::Object(fields)).map_err(|e| {
        let path = e.path().to_string();
        let mut message = e.into_inner().to_string();
        if message.starts_with("unknown field") {
            // Each half knows only its own fields: name the other half's too.
            message = format!("{message}, or one of {}", ReadOptions::FIELDS.join(", "));
        }
        let field = if path == "." { String::new() } else { format!("options.{path}: ") };
        let mut err =
            Error::new(ErrorCode::ValidationFailed, format!("{field}{message}")).with("part", "options");
        if path != "." {
            err = err.with("field", path);
        }
        err
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::choices::{FusionStrategy, Method, RefineMethod};

    #[test]
    fn options_parse_typed_and_refuse_typos_naming_the_field() {
        let o = UploadOptions::parse(
            br#"{"voxel": 0.05, "method": "kcore", "seed": 4, "params": {"fpfh_radius_factor": 6.0}}"#,
        )
        .unwrap();
        let c = &o.choices;
        assert_eq!((c.voxel, c.method, c.seed), (Some(0.05), Some(Method::Kcore), Some(4)));
        let e = UploadOptions::parse(br#"{"voxle": 0.05}"#).unwrap_err();
        assert_eq!(e.code, ErrorCode::ValidationFailed);
        assert!(e.message.contains("voxle") && e.message.contains("depth_scale"), "{}", e.message);
        let e = UploadOptions::parse(br#"{"method": "magic"}"#).unwrap_err();
        assert!(e.message.contains("options.method") && e.message.contains("magic"), "{}", e.message);
        assert_eq!(e.details["field"], "method");
        let e = UploadOptions::parse(br#"{"depth_scale": "deep"}"#).unwrap_err();
        assert_eq!(e.details["field"], "depth_scale", "{}", e.message);
        assert!(UploadOptions::parse(br#"{"images": ["selfie"]}"#).is_err());
        assert!(UploadOptions::parse(b"  ").unwrap().choices.voxel.is_none());
        // JSON that does not parse says where.
        let e = UploadOptions::parse(b"{\n  \"voxel\": 0.05,\n}").unwrap_err();
        assert_eq!(
            (e.details["line"].as_u64(), e.code),
            (Some(3), ErrorCode::ValidationFailed),
            "{}",
            e.message
        );
        let f = UploadOptions::parse(
            br#"{"image_features": ["color", "keypoints"], "fusion": "noisy-and", "fusion_weight": 0.7, "refine": "point_to_plane"}"#,
        )
        .unwrap();
        assert_eq!(f.choices.fusion, Some(vec![FusionStrategy::NoisyAnd]));
        assert_eq!(f.choices.refine, Some(RefineMethod::PointToPlane));
        let f = UploadOptions::parse(br#"{"fusion": ["concat", "noisy_and"]}"#).unwrap();
        assert_eq!(f.choices.fusion.unwrap().len(), 2);
        let e = UploadOptions::parse(br#"{"fusion": "blend"}"#).unwrap_err();
        assert_eq!(e.code, ErrorCode::ValidationFailed);
        let k = UploadOptions::parse(br#"{"intrinsics": [585, 585, 320, 240]}"#).unwrap();
        assert_eq!(k.intrinsics(true).unwrap().unwrap().fx, 585.0);
    }

    #[test]
    fn the_engines_choices_arrive_whole_with_the_preview_first() {
        let o = UploadOptions::parse(
            br#"{"correspondences": 20, "fallback": false, "guidance": 3.0, "images": ["canvas", "preview"]}"#,
        )
        .unwrap()
        .choices();
        assert_eq!((o.correspondences, o.fallback, o.guidance_scale), (Some(20), Some(false), Some(3.0)));
        assert_eq!(o.images, vec![ImageName::Preview, ImageName::Canvas]);
        let o = UploadOptions::parse(br#"{"guidance_scale": 2.0}"#).unwrap().choices();
        assert_eq!(o.guidance_scale, Some(2.0));
        // The size of a generated view is the server's to set.
        let e = UploadOptions::parse(br#"{"width": 2048}"#).unwrap_err();
        assert_eq!(e.details["field"], "width");
        assert!(e.message.contains("generation.width"), "{}", e.message);
    }
}
