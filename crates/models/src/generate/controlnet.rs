//! diffusers `ControlNetModel`: a trainable copy of the UNet's down path, fed the latents plus
//! an embedding of the control image, whose skip connections pass through zero-initialised 1x1
//! convolutions and are added to the frozen UNet's skips. candle has none; this follows
//! diffusers key for key so lllyasviel/sd-controlnet-depth and control_v11f1p_sd15_depth load
//! as they are.

use super::blocks::{DownPath, skip_channels};
use super::config::ControlNetConfig;
use super::nn::{self, Conv2d};
use super::unet::ControlResiduals;
use super::weights::{WeightFile, model_err, weight_file};
use crate::error::Result;
use candle_core::{DType, Device, Module, Tensor};
use candle_nn::VarBuilder;
use std::path::Path;

/// `ControlNetConditioningEmbedding`: 3x3 convolutions with SiLU, three of them stride 2, from
/// the control image (pixel resolution) down to the latent resolution.
#[derive(Debug, Clone)]
struct CondEmbedding {
    conv_in: Conv2d,
    blocks: Vec<Conv2d>,
    conv_out: Conv2d,
}

impl CondEmbedding {
    fn new(vb: VarBuilder, c_in: usize, channels: &[usize], c_out: usize) -> candle_core::Result<Self> {
        let conv_in = nn::conv2d(vb.pp("conv_in"), c_in, channels[0], 3, 1, 1)?;
        let mut blocks = Vec::new();
        for i in 0..channels.len() - 1 {
            let (a, b) = (channels[i], channels[i + 1]);
            blocks.push(nn::conv2d(vb.pp(format!("blocks.{}", 2 * i)), a, a, 3, 1, 1)?);
            blocks.push(nn::conv2d(vb.pp(format!("blocks.{}", 2 * i + 1)), a, b, 3, 2, 1)?);
        }
        let conv_out = nn::conv2d(vb.pp("conv_out"), *channels.last().unwrap_or(&c_in), c_out, 3, 1, 1)?;
        Ok(CondEmbedding { conv_in, blocks, conv_out })
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let mut h = self.conv_in.forward(x)?.silu()?;
        for b in &self.blocks {
            h = b.forward(&h)?.silu()?;
        }
        self.conv_out.forward(&h)
    }
}

#[derive(Debug, Clone)]
pub struct ControlNet {
    down: DownPath,
    cond_embedding: CondEmbedding,
    zero_convs: Vec<Conv2d>,
    mid_conv: Conv2d,
    pub config: ControlNetConfig,
}

/// Load a ControlNet folder (`config.json` + `diffusion_pytorch_model[.fp16].safetensors`).
pub fn build_controlnet(dir: &Path, device: &Device, dtype: DType) -> Result<ControlNet> {
    let config = ControlNetConfig::read(&dir.join("config.json"))?;
    let file = WeightFile::open(&weight_file(dir, "ControlNet")?, device, dtype)?;
    let cn = ControlNet::new(file.vb.clone(), config)
        .map_err(model_err(format!("{}: loading the ControlNet", file.path.display())))?;
    file.check_all_used()?;
    Ok(cn)
}

impl ControlNet {
    pub fn new(vb: VarBuilder, config: ControlNetConfig) -> candle_core::Result<Self> {
        let c = &config.base;
        let down = DownPath::new(vb.clone(), c)?;
        let cond_embedding = CondEmbedding::new(
            vb.pp("controlnet_cond_embedding"),
            config.conditioning_channels,
            &config.conditioning_embedding_out_channels,
            c.block_out_channels[0],
        )?;
        let zero_convs = skip_channels(c)
            .into_iter()
            .enumerate()
            .map(|(i, ch)| nn::conv2d(vb.pp(format!("controlnet_down_blocks.{i}")), ch, ch, 1, 1, 0))
            .collect::<candle_core::Result<Vec<_>>>()?;
        let last = *c.block_out_channels.last().unwrap_or(&0);
        let mid_conv = nn::conv2d(vb.pp("controlnet_mid_block"), last, last, 1, 1, 0)?;
        Ok(ControlNet { down, cond_embedding, zero_convs, mid_conv, config })
    }

    /// Residuals for the UNet given latents `x` `(B, 4, h, w)`, the control image `cond`
    /// `(B, 3, 8h, 8w)` in [0, 1] (RGB order; flipped here for BGR-trained models), text
    /// embeddings and the conditioning scale.
    pub fn forward(
        &self,
        x: &Tensor,
        timestep: f64,
        context: &Tensor,
        cond: &Tensor,
        scale: f64,
    ) -> candle_core::Result<ControlResiduals> {
        let emb = self.embed_condition(cond)?;
        self.forward_embedded(x, timestep, context, &emb, scale)
    }

    /// The conditioning embedding of control images `(B, 3, 8h, 8w)` -> `(B, C0, h, w)`. It does
    /// not depend on the timestep or the latents: the sampler computes it once per generation
    /// (it runs at pixel resolution, a few percent of a step) and reuses it every step.
    pub fn embed_condition(&self, cond: &Tensor) -> candle_core::Result<Tensor> {
        let cond = if self.config.controlnet_conditioning_channel_order == "bgr" {
            let ch: Vec<Tensor> =
                (0..cond.dim(1)?).rev().map(|i| cond.narrow(1, i, 1)).collect::<candle_core::Result<_>>()?;
            Tensor::cat(&ch, 1)?
        } else {
            cond.clone()
        };
        self.cond_embedding.forward(&cond)
    }

    /// [`ControlNet::forward`] from an embedding made by [`ControlNet::embed_condition`]
    /// (batch 1 broadcasts over the latents' batch).
    pub fn forward_embedded(
        &self,
        x: &Tensor,
        timestep: f64,
        context: &Tensor,
        emb: &Tensor,
        scale: f64,
    ) -> candle_core::Result<ControlResiduals> {
        let temb = self.down.time_embedding.forward_silu(timestep, x.device(), x.dtype())?;
        let h0 = self.down.conv_in.forward(x)?.broadcast_add(emb)?;
        let (mid, skips) = self.down.encode(&h0, &temb, context)?;
        let pool = |t: Tensor| -> candle_core::Result<Tensor> {
            if self.config.global_pool_conditions { t.mean_keepdim(3)?.mean_keepdim(2) } else { Ok(t) }
        };
        let down = skips
            .iter()
            .zip(&self.zero_convs)
            .map(|(s, z)| pool((z.forward(s)? * scale)?))
            .collect::<candle_core::Result<Vec<_>>>()?;
        let mid = pool((self.mid_conv.forward(&mid)? * scale)?)?;
        Ok(ControlResiduals { down, mid })
    }
}
