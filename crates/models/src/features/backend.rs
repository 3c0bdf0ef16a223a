//! Dense image-feature backends: one feature map per view, lifted onto the points by `lift.rs`.
//!
//! `color` is weight-free and always available. `dinov2` (ViT-S/14 patch features through
//! candle-transformers), `sd` (the generator's UNet decoder features), `alike` and `xfeat`
//! (trained local descriptors, `alike.rs` / `xfeat.rs`) need model weights:
//! without them they refuse with a clear error instead of producing features, so a caller
//! never mistakes a placeholder for a result.

use super::color::{self, ColorParams};
use super::lift::{FeatureMap, View};
use super::{FeatureModels, FusionOptions, ImageBackend, SdFeatureOptions};
use crate::error::{Error, ErrorCode, Result};
use crate::generate::{FeatureParams, Generator};
use std::sync::Arc;

/// A backend that turns a view into a dense feature map.
pub trait DenseBackend: Sync {
    /// `voxel` is the registration's voxel size (metres), for backends with metric windows.
    /// `at` holds the pixels the map will be sampled at: a backend that pays per cell may
    /// describe only the cells those samples read and leave the rest invalid.
    fn feature_map(&self, view: &View, voxel: f32, at: &[(f64, f64)]) -> Result<FeatureMap>;
}

pub struct ColorBackend(pub ColorParams);

impl DenseBackend for ColorBackend {
    fn feature_map(&self, view: &View, voxel: f32, at: &[(f64, f64)]) -> Result<FeatureMap> {
        Ok(color::feature_map(view, voxel, &self.0, Some(at)))
    }
}

/// Stable Diffusion decoder features (DIFT-style) of the view's image from the generator's UNet.
pub struct SdBackend {
    pub generator: Arc<Generator>,
    pub options: SdFeatureOptions,
}

/// The sides the UNet accepts: multiples of its coarsest up block (32 pixels for SD), nearest
/// to the image's, so a 640x480 frame runs at 640x480 and odd sizes are resized slightly.
fn unet_size(w: u32, h: u32, multiple: u32) -> (u32, u32) {
    let near = |x: u32| ((x + multiple / 2) / multiple).max(1) * multiple;
    (near(w), near(h))
}

impl DenseBackend for SdBackend {
    fn feature_map(&self, view: &View, _voxel: f32, _at: &[(f64, f64)]) -> Result<FeatureMap> {
        let (w, h) = view.image.dimensions();
        let (uw, uh) = unet_size(w, h, self.generator.latent_cell() * 4);
        let resized;
        let image = if (uw, uh) == (w, h) {
            &view.image
        } else {
            resized = image::imageops::resize(&view.image, uw, uh, image::imageops::FilterType::Triangle);
            &resized
        };
        let o = &self.options;
        let p = FeatureParams {
            prompt: o.prompt.clone(),
            timestep: o.timestep,
            seed: o.seed,
            last_block: Some(o.block),
            control: None,
        };
        let mut maps = self.generator.decoder_features(image, &p)?;
        if o.block >= maps.len() {
            return Err(Error::invalid_argument(
                "sd.block",
                o.block,
                format!("the UNet has {} up blocks (0 = coarsest)", maps.len()),
            ));
        }
        let m = maps.swap_remove(o.block);
        Ok(cells_from_channels(&m, w as f64 / m.width as f64))
    }
}

/// A channel-major `(C, H, W)` map as L2-normalised per-cell rows (up-block channels differ in
/// scale by orders of magnitude; the cosine of the rows is what matching compares).
fn cells_from_channels(m: &crate::generate::DecoderActivations, stride: f64) -> FeatureMap {
    let (c, hw) = (m.channels, m.height * m.width);
    let mut data = vec![0f32; hw * c];
    let mut valid = vec![false; hw];
    for cell in 0..hw {
        let row = &mut data[cell * c..(cell + 1) * c];
        for (k, x) in row.iter_mut().enumerate() {
            *x = m.data[k * hw + cell];
        }
        let norm = row.iter().map(|x| x * x).sum::<f32>().sqrt();
        if norm.is_finite() && norm > 0.0 {
            row.iter_mut().for_each(|x| *x /= norm);
            valid[cell] = true;
        }
    }
    FeatureMap { width: m.width as u32, height: m.height as u32, dim: c, stride, data, valid }
}

/// The error every weight-backed backend gives without weights.
pub fn weights_missing(b: ImageBackend) -> Error {
    let what = match b {
        ImageBackend::Dinov2 => "DINOv2 ViT-S/14 weights (a folder with model.safetensors and config.json)",
        ImageBackend::Sd => "Stable Diffusion 1.5 UNet weights (the generator's diffusers folder)",
        ImageBackend::Alike => "ALIKE weights (the authors' alike-{t,s,n,l}.pth folder)",
        ImageBackend::Xfeat => "XFeat weights (an ONNX export such as xfeat_2048_640x360.onnx)",
        _ => "no weights",
    };
    Error::new(
        ErrorCode::ModelUnavailable,
        format!("image features {:?}: weights not configured: needs {what}", b.to_string()),
    )
    .with("image_features", b.to_string())
}

/// Whether `models` can run backend `b`.
pub fn available(b: ImageBackend, models: &FeatureModels) -> bool {
    match b {
        ImageBackend::Color | ImageBackend::Keypoints => true,
        ImageBackend::Sd => models.sd.is_some(),
        ImageBackend::Dinov2 => models.dinov2.is_some(),
        ImageBackend::Alike => models.alike.is_some(),
        ImageBackend::Xfeat => models.xfeat.is_some(),
    }
}

/// The dense backend for a choice (`None` for keypoints, which are not dense: see
/// `keypoints.rs`); a learned backend without its weights is an error.
pub fn dense_backend(
    b: ImageBackend,
    o: &FusionOptions,
    models: &FeatureModels,
) -> Result<Option<Box<dyn DenseBackend>>> {
    Ok(match b {
        ImageBackend::Color => Some(Box::new(ColorBackend(o.color.clone()))),
        ImageBackend::Sd => {
            let g = models.sd.clone().ok_or_else(|| weights_missing(b))?;
            Some(Box::new(SdBackend { generator: g, options: o.sd.clone() }))
        }
        ImageBackend::Dinov2 => {
            let m = models.dinov2.clone().ok_or_else(|| weights_missing(b))?;
            Some(Box::new(super::dinov2::Dinov2Backend(m)))
        }
        ImageBackend::Alike => {
            let m = models.alike.clone().ok_or_else(|| weights_missing(b))?;
            Some(Box::new(super::alike::AlikeBackend(m)))
        }
        ImageBackend::Xfeat => {
            let m = models.xfeat.clone().ok_or_else(|| weights_missing(b))?;
            Some(Box::new(super::xfeat::XfeatBackend(m)))
        }
        ImageBackend::Keypoints => None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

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
    }

    #[test]
    fn unet_sizes_are_multiples_near_the_image() {
        assert_eq!(unet_size(640, 480, 32), (640, 480));
        assert_eq!(unet_size(100, 70, 32), (96, 64));
        assert_eq!(unet_size(5, 5, 32), (32, 32));
    }

    #[test]
    fn channel_major_maps_become_unit_rows() {
        let m = crate::generate::DecoderActivations {
            channels: 2,
            height: 1,
            width: 2,
            data: vec![3.0, 0.0, 4.0, 0.0],
        };
        let f = cells_from_channels(&m, 8.0);
        assert_eq!((f.width, f.height, f.dim), (2, 1, 2));
        assert_eq!(&f.data[..2], &[0.6, 0.8]);
        assert_eq!(f.valid, vec![true, false], "an all-zero cell has no direction");
    }
}
