//! Stable Diffusion decoder features for the fusion stage: the outputs of the UNet's up
//! blocks for a given image, noise level and prompt (DIFT-style), optionally with the
//! ControlNet's residuals for a depth condition.

use super::coupled::{Generator, image_to_tensor};
use super::noise::pair_noise;
use super::scheduler::{add_noise, alphas_cumprod};
use super::weights::run_err;
use crate::error::{Error, Result};
use candle_core::Tensor;
use image::RgbImage;

/// What to extract.
#[derive(Debug, Clone)]
pub struct FeatureParams {
    pub prompt: String,
    /// Noise level as a training timestep (0 = clean; DIFT uses ~261 for SD).
    pub timestep: usize,
    /// Seed of the noise added to the image latents.
    pub seed: u64,
    /// Stop after this up block (0 = coarsest); `None` runs them all.
    pub last_block: Option<usize>,
    /// A control image of the same size and its scale, to add ControlNet residuals.
    pub control: Option<(RgbImage, f64)>,
}

impl Default for FeatureParams {
    fn default() -> Self {
        FeatureParams { prompt: String::new(), timestep: 261, seed: 0, last_block: None, control: None }
    }
}

/// One up block's activations for one image, channel-major `(channels, height, width)`: what
/// the `sd` backend turns into a [`crate::features::lift::FeatureMap`] over the view.
#[derive(Debug, Clone)]
pub struct DecoderActivations {
    pub channels: usize,
    pub height: usize,
    pub width: usize,
    pub data: Vec<f32>,
}

impl Generator {
    /// The up-block activations of `image` (sides multiples of the latent cell), coarsest
    /// first, one map per up block up to `last_block`.
    pub fn decoder_features(&self, image: &RgbImage, p: &FeatureParams) -> Result<Vec<DecoderActivations>> {
        let cell = self.latent_cell();
        let (w, h) = image.dimensions();
        if w == 0 || h == 0 || !w.is_multiple_of(cell) || !h.is_multiple_of(cell) {
            return Err(Error::invalid_argument(
                "image",
                format!("{w}x{h}"),
                format!("sides must be positive multiples of {cell}"),
            ));
        }
        let train = self.schedule.num_train_timesteps;
        if p.timestep >= train {
            return Err(Error::invalid_argument("timestep", p.timestep, format!("must be below {train}")));
        }
        let pixels = image_to_tensor(image, &self.device, self.dtype)?;
        let run = || -> candle_core::Result<Vec<Tensor>> {
            let x0 = self.vae.encode(&((pixels * 2.0)? - 1.0)?)?;
            let noise = Tensor::from_vec(pair_noise(p.seed, x0.elem_count()), x0.shape(), &self.device)?
                .to_dtype(self.dtype)?;
            let x = add_noise(&alphas_cumprod(&self.schedule), &x0, &noise, p.timestep)?;
            Ok(vec![x])
        };
        let x = run().map_err(run_err("feature latents"))?.remove(0);
        let ctx = self.encode_prompt(&p.prompt)?;
        let t = p.timestep as f64;
        let residuals = match &p.control {
            Some((c, scale)) => {
                if c.dimensions() != (w, h) {
                    return Err(Error::invalid_argument(
                        "control",
                        format!("{}x{}", c.width(), c.height()),
                        "must match the image size",
                    ));
                }
                let cond = image_to_tensor(c, &self.device, self.dtype)?;
                Some(self.controlnet.forward(&x, t, &ctx, &cond, *scale).map_err(run_err("ControlNet"))?)
            }
            None => None,
        };
        let feats = self
            .unet
            .decoder_features(&x, t, &ctx, residuals.as_ref(), p.last_block)
            .map_err(run_err("UNet features"))?;
        feats
            .into_iter()
            .map(|f| {
                let (_, c, fh, fw) = f.dims4()?;
                let data = f.to_dtype(candle_core::DType::F32)?.flatten_all()?.to_vec1()?;
                Ok(DecoderActivations { channels: c, height: fh, width: fw, data })
            })
            .collect::<candle_core::Result<Vec<_>>>()
            .map_err(run_err("features"))
    }
}
