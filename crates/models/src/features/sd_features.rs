//! The `sd` backend: Stable Diffusion decoder features (DIFT-style) of a view's image, from the
//! generator's UNet: one up block's output for the image noised to a moderate timestep.

use super::SdFeatureOptions;
use super::dense::DenseBackend;
use super::lift::{FeatureMap, View};
use crate::error::{Error, Result};
use crate::generate::{FeatureParams, Generator};
use std::sync::Arc;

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

#[cfg(test)]
mod tests {
    use super::*;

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
