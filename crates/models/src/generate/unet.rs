//! diffusers `UNet2DConditionModel` (SD 1.x/2.x layout), with ControlNet residuals and access
//! to the decoder (up-block) activations.

use super::blocks::{DownPath, UpBlock};
use super::config::UNetConfig;
use super::nn::{self, Conv2d, GroupNorm};
use super::weights::{WeightFile, model_err, weight_file};
use crate::error::Result;
use candle_core::{DType, Device, Module, Tensor};
use candle_nn::VarBuilder;
use std::path::Path;

/// The ControlNet's output: one residual per UNet skip connection, plus one for the mid block.
#[derive(Debug, Clone)]
pub struct ControlResiduals {
    pub down: Vec<Tensor>,
    pub mid: Tensor,
}

#[derive(Debug, Clone)]
pub struct UNet {
    down: DownPath,
    up_blocks: Vec<UpBlock>,
    conv_norm_out: GroupNorm,
    conv_out: Conv2d,
    pub config: UNetConfig,
}

/// Load `unet/` of a diffusers Stable Diffusion folder (`config.json` + safetensors).
pub fn build_unet(dir: &Path, device: &Device, dtype: DType) -> Result<UNet> {
    let config = UNetConfig::read(&dir.join("config.json"))?;
    let file = WeightFile::open(&weight_file(dir, "UNet")?, device, dtype)?;
    let unet = UNet::new(file.vb.clone(), config)
        .map_err(model_err(format!("{}: loading the UNet", file.path.display())))?;
    file.check_all_used()?;
    Ok(unet)
}

impl UNet {
    /// The precision the UNet computes in.
    pub fn dtype(&self) -> candle_core::DType {
        self.conv_out.dtype()
    }

    pub fn new(vb: VarBuilder, config: UNetConfig) -> candle_core::Result<Self> {
        let c = &config.base;
        let down = DownPath::new(vb.clone(), c)?;
        let up_blocks = (0..c.n_blocks())
            .map(|i| UpBlock::new(vb.pp(format!("up_blocks.{i}")), c, i))
            .collect::<candle_core::Result<Vec<_>>>()?;
        let ch0 = c.block_out_channels[0];
        Ok(UNet {
            down,
            up_blocks,
            conv_norm_out: nn::group_norm(vb.pp("conv_norm_out"), c.norm_num_groups, ch0, c.norm_eps)?,
            conv_out: nn::conv2d(vb.pp("conv_out"), ch0, config.out_channels, 3, 1, 1)?,
            config,
        })
    }

    /// Predict the noise of `x` `(B, 4, h, w)` at `timestep` (shared by all rows) given text
    /// embeddings `context` `(B, 77, d)` and optional ControlNet residuals.
    pub fn forward(
        &self,
        x: &Tensor,
        timestep: f64,
        context: &Tensor,
        residuals: Option<&ControlResiduals>,
    ) -> candle_core::Result<Tensor> {
        self.run(x, timestep, context, residuals, None, usize::MAX)
    }

    /// Like [`UNet::forward`], but also returns the output of every up block (diffusers
    /// `up_blocks[i]`, upsampler included), coarsest first, and stops after up block
    /// `last_block` when it is given (the later blocks and the output head are skipped).
    pub fn decoder_features(
        &self,
        x: &Tensor,
        timestep: f64,
        context: &Tensor,
        residuals: Option<&ControlResiduals>,
        last_block: Option<usize>,
    ) -> candle_core::Result<Vec<Tensor>> {
        let mut feats = Vec::new();
        self.run(x, timestep, context, residuals, Some(&mut feats), last_block.unwrap_or(usize::MAX))?;
        Ok(feats)
    }

    fn run(
        &self,
        x: &Tensor,
        timestep: f64,
        context: &Tensor,
        residuals: Option<&ControlResiduals>,
        mut features: Option<&mut Vec<Tensor>>,
        last_block: usize,
    ) -> candle_core::Result<Tensor> {
        let (_, _, h, w) = x.dims4()?;
        let n = self.up_blocks.len();
        let factor = 1usize << (n - 1);
        let odd_size = !h.is_multiple_of(factor) || !w.is_multiple_of(factor);
        let x = if self.config.center_input_sample { ((x * 2.0)? - 1.0)? } else { x.clone() };
        let temb = self.down.time_embedding.forward_silu(timestep, x.device(), x.dtype())?;
        let h0 = self.down.conv_in.forward(&x)?;
        let (mut x, mut skips) = self.down.encode(&h0, &temb, context)?;
        if let Some(r) = residuals {
            if r.down.len() != skips.len() {
                candle_core::bail!(
                    "ControlNet gave {} residuals, the UNet has {} skip connections",
                    r.down.len(),
                    skips.len()
                );
            }
            skips = skips.iter().zip(&r.down).map(|(s, d)| s + d).collect::<candle_core::Result<_>>()?;
        }
        if let Some(r) = residuals {
            x = (x + &r.mid)?;
        }
        for (i, b) in self.up_blocks.iter().enumerate() {
            let keep = skips.len() - b.resnets.len();
            let size =
                if i + 1 < n && odd_size { Some(skips[keep - 1].dims4().map(|d| (d.2, d.3))?) } else { None };
            let mut mine = skips.split_off(keep);
            x = b.forward(&x, &mut mine, &temb, context, size)?;
            if let Some(f) = features.as_deref_mut() {
                f.push(x.clone());
                if i >= last_block {
                    return Ok(x);
                }
            }
        }
        self.conv_out.forward(&self.conv_norm_out.forward_silu(&x)?)
    }
}
