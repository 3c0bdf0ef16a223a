//! Dense image-feature backends: one feature map per view, lifted onto the points by `lift.rs`.
//!
//! `color` is weight-free and always available. `dinov2` (ViT-S/14 patch features through
//! candle-transformers) and `sd` (the generator's UNet decoder features) need model weights
//! that this build does not have configured: they refuse with a clear error instead of
//! producing features, so a caller never mistakes a placeholder for a result.

use super::ImageBackend;
use super::color::{self, ColorParams};
use super::lift::{FeatureMap, View};
use crate::error::{Error, ErrorCode, Result};

/// A backend that turns a view into a dense feature map.
pub trait DenseBackend: Sync {
    fn name(&self) -> &'static str;
    /// `voxel` is the registration's voxel size (metres), for backends with metric windows.
    fn feature_map(&self, view: &View, voxel: f32) -> Result<FeatureMap>;
}

pub struct ColorBackend(pub ColorParams);

impl DenseBackend for ColorBackend {
    fn name(&self) -> &'static str {
        "color"
    }
    fn feature_map(&self, view: &View, voxel: f32) -> Result<FeatureMap> {
        Ok(color::feature_map(view, voxel, &self.0))
    }
}

/// A learned backend whose weights are not configured.
pub struct Unconfigured(pub ImageBackend);

impl DenseBackend for Unconfigured {
    fn name(&self) -> &'static str {
        self.0.as_str()
    }
    fn feature_map(&self, _view: &View, _voxel: f32) -> Result<FeatureMap> {
        Err(weights_missing(self.0))
    }
}

/// The error every weight-backed backend gives without weights.
pub fn weights_missing(b: ImageBackend) -> Error {
    let what = match b {
        ImageBackend::Dinov2 => "DINOv2 ViT-S/14 weights (a folder with model.safetensors and config.json)",
        ImageBackend::Sd => "Stable Diffusion 1.5 UNet weights (the generator's diffusers folder)",
        _ => "no weights",
    };
    Error::new(
        ErrorCode::InvalidArgument,
        format!("image features {:?}: weights not configured: needs {what}", b.as_str()),
    )
    .with("image_features", b.as_str())
}

/// The dense backend for a choice; keypoints are not dense (see `keypoints.rs`).
pub fn dense_backend(b: ImageBackend, color: &ColorParams) -> Option<Box<dyn DenseBackend>> {
    match b {
        ImageBackend::Color => Some(Box::new(ColorBackend(color.clone()))),
        ImageBackend::Dinov2 | ImageBackend::Sd => Some(Box::new(Unconfigured(b))),
        ImageBackend::Keypoints => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn learned_backends_refuse_without_weights() {
        for b in [ImageBackend::Dinov2, ImageBackend::Sd] {
            let e = weights_missing(b);
            assert!(e.message.contains("weights not configured"), "{}", e.message);
            assert_eq!(dense_backend(b, &ColorParams::default()).unwrap().name(), b.as_str());
        }
        assert!(dense_backend(ImageBackend::Keypoints, &ColorParams::default()).is_none());
    }
}
