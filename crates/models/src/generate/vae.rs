//! diffusers `AutoencoderKL`: the decoder turns latents into pixels, the encoder (used for
//! decoder features of a given image) turns pixels into latents.

use super::attention::chunked_attention;
use super::config::VaeConfig;
use super::nn::{self, Conv2d, GroupNorm, Linear};
use super::resnet::{Downsample2D, ResnetBlock2D, ResnetSpec, Upsample2D};
use super::weights::{WeightFile, model_err, weight_file};
use crate::error::Result;
use candle_core::{DType, Device, Module, Tensor};
use candle_nn::VarBuilder;
use std::path::Path;

/// The VAE's single-head spatial self-attention (diffusers `Attention` with group norm,
/// biases on q/k/v, residual). Old checkpoints name the layers query/key/value/proj_attn and
/// some store them as 1x1 convolutions; both load.
#[derive(Debug, Clone)]
struct VaeAttention {
    group_norm: GroupNorm,
    q: Linear,
    k: Linear,
    v: Linear,
    out: Linear,
    channels: usize,
}

fn linear_any(vb: VarBuilder, c: usize) -> candle_core::Result<Linear> {
    if vb.contains_tensor("weight") && vb.get((c, c), "weight").is_err() {
        // A 1x1 convolution kernel (c, c, 1, 1): the same numbers as a linear layer.
        let w = vb.get((c, c, 1, 1), "weight")?.reshape((c, c))?;
        let b = vb.get(c, "bias")?;
        let vb2 = VarBuilder::from_tensors(
            [("weight".to_string(), w), ("bias".to_string(), b)].into_iter().collect(),
            vb.dtype(),
            vb.device(),
        );
        return nn::linear(vb2, c, c, true);
    }
    nn::linear(vb, c, c, true)
}

impl VaeAttention {
    fn new(vb: VarBuilder, c: usize, groups: usize) -> candle_core::Result<Self> {
        let old = vb.contains_tensor("query.weight");
        let names =
            if old { ["query", "key", "value", "proj_attn"] } else { ["to_q", "to_k", "to_v", "to_out.0"] };
        Ok(VaeAttention {
            group_norm: nn::group_norm(vb.pp("group_norm"), groups, c, 1e-6)?,
            q: linear_any(vb.pp(names[0]), c)?,
            k: linear_any(vb.pp(names[1]), c)?,
            v: linear_any(vb.pp(names[2]), c)?,
            out: linear_any(vb.pp(names[3]), c)?,
            channels: c,
        })
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let (b, c, h, w) = x.dims4()?;
        let t = self.group_norm.forward(x)?.reshape((b, c, h * w))?.transpose(1, 2)?.contiguous()?;
        let (q, k, v) = (self.q.forward(&t)?, self.k.forward(&t)?, self.v.forward(&t)?);
        let scale = 1.0 / (self.channels as f64).sqrt();
        let o = if nn::fast(&q) {
            let op = crate::kernels::attention::AttentionOp { heads: 1, scale: scale as f32 };
            q.apply_op3_no_bwd(&k, &v, &op)?
        } else {
            chunked_attention(&q, &k, &v, scale)?
        };
        let o = self.out.forward(&o)?.transpose(1, 2)?.reshape((b, c, h, w))?;
        o + x
    }
}

/// `UNetMidBlock2D` without time embedding: resnet, attention, resnet.
#[derive(Debug, Clone)]
struct VaeMid {
    resnet0: ResnetBlock2D,
    attention: Option<VaeAttention>,
    resnet1: ResnetBlock2D,
}

impl VaeMid {
    fn new(vb: VarBuilder, c: usize, groups: usize, attention: bool) -> candle_core::Result<Self> {
        let s = spec(c, c, groups);
        Ok(VaeMid {
            resnet0: ResnetBlock2D::new(vb.pp("resnets.0"), s)?,
            attention: if attention {
                Some(VaeAttention::new(vb.pp("attentions.0"), c, groups)?)
            } else {
                None
            },
            resnet1: ResnetBlock2D::new(vb.pp("resnets.1"), s)?,
        })
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let mut x = self.resnet0.forward(x, None)?;
        if let Some(a) = &self.attention {
            x = a.forward(&x)?;
        }
        self.resnet1.forward(&x, None)
    }
}

fn spec(c_in: usize, c_out: usize, groups: usize) -> ResnetSpec {
    ResnetSpec { c_in, c_out, temb: None, groups, eps: 1e-6, output_scale_factor: 1.0 }
}

#[derive(Debug, Clone)]
struct Decoder {
    conv_in: Conv2d,
    mid: VaeMid,
    up: Vec<(Vec<ResnetBlock2D>, Option<Upsample2D>)>,
    norm_out: GroupNorm,
    conv_out: Conv2d,
}

#[derive(Debug, Clone)]
struct Encoder {
    conv_in: Conv2d,
    down: Vec<(Vec<ResnetBlock2D>, Option<Downsample2D>)>,
    mid: VaeMid,
    norm_out: GroupNorm,
    conv_out: Conv2d,
}

#[derive(Debug, Clone)]
pub struct Vae {
    encoder: Encoder,
    decoder: Decoder,
    quant_conv: Option<Conv2d>,
    post_quant_conv: Option<Conv2d>,
    pub config: VaeConfig,
}

/// Load `vae/` of a diffusers Stable Diffusion folder.
pub fn build_vae(dir: &Path, device: &Device, dtype: DType) -> Result<Vae> {
    let config = VaeConfig::read(&dir.join("config.json"))?;
    let file = WeightFile::open(&weight_file(dir, "VAE")?, device, dtype)?;
    let vae = Vae::new(file.vb.clone(), config)
        .map_err(model_err(format!("{}: loading the VAE", file.path.display())))?;
    file.check_all_used()?;
    Ok(vae)
}

impl Vae {
    pub fn new(vb: VarBuilder, config: VaeConfig) -> candle_core::Result<Self> {
        let ch = &config.block_out_channels;
        let (g, l, n) = (config.norm_num_groups, config.latent_channels, ch.len());
        let last = ch[n - 1];
        let vbe = vb.pp("encoder");
        let mut down = Vec::new();
        let mut c_in = ch[0];
        for (i, &c_out) in ch.iter().enumerate() {
            let vbb = vbe.pp(format!("down_blocks.{i}"));
            let resnets = (0..config.layers_per_block)
                .map(|j| {
                    ResnetBlock2D::new(
                        vbb.pp(format!("resnets.{j}")),
                        spec(if j == 0 { c_in } else { c_out }, c_out, g),
                    )
                })
                .collect::<candle_core::Result<Vec<_>>>()?;
            let ds =
                if i + 1 < n { Some(Downsample2D::new(vbb.pp("downsamplers.0"), c_out, 0)?) } else { None };
            down.push((resnets, ds));
            c_in = c_out;
        }
        let encoder = Encoder {
            conv_in: nn::conv2d(vbe.pp("conv_in"), config.in_channels, ch[0], 3, 1, 1)?,
            down,
            mid: VaeMid::new(vbe.pp("mid_block"), last, g, config.mid_block_add_attention)?,
            norm_out: nn::group_norm(vbe.pp("conv_norm_out"), g, last, 1e-6)?,
            conv_out: nn::conv2d(vbe.pp("conv_out"), last, 2 * l, 3, 1, 1)?,
        };
        let vbd = vb.pp("decoder");
        let rev: Vec<usize> = ch.iter().rev().copied().collect();
        let mut up = Vec::new();
        let mut prev = rev[0];
        for (i, &c_out) in rev.iter().enumerate() {
            let vbb = vbd.pp(format!("up_blocks.{i}"));
            let resnets = (0..config.layers_per_block + 1)
                .map(|j| {
                    ResnetBlock2D::new(
                        vbb.pp(format!("resnets.{j}")),
                        spec(if j == 0 { prev } else { c_out }, c_out, g),
                    )
                })
                .collect::<candle_core::Result<Vec<_>>>()?;
            let us = if i + 1 < n { Some(Upsample2D::new(vbb.pp("upsamplers.0"), c_out)?) } else { None };
            up.push((resnets, us));
            prev = c_out;
        }
        let decoder = Decoder {
            conv_in: nn::conv2d(vbd.pp("conv_in"), l, last, 3, 1, 1)?,
            mid: VaeMid::new(vbd.pp("mid_block"), last, g, config.mid_block_add_attention)?,
            up,
            norm_out: nn::group_norm(vbd.pp("conv_norm_out"), g, ch[0], 1e-6)?,
            conv_out: nn::conv2d(vbd.pp("conv_out"), ch[0], config.out_channels, 3, 1, 1)?,
        };
        let quant_conv = if config.use_quant_conv {
            Some(nn::conv2d(vb.pp("quant_conv"), 2 * l, 2 * l, 1, 1, 0)?)
        } else {
            None
        };
        let post_quant_conv = if config.use_post_quant_conv {
            Some(nn::conv2d(vb.pp("post_quant_conv"), l, l, 1, 1, 0)?)
        } else {
            None
        };
        Ok(Vae { encoder, decoder, quant_conv, post_quant_conv, config })
    }

    /// Diffusion latents (already multiplied by `scaling_factor`, as the UNet sees them) to
    /// pixels in [-1, 1] (unclamped), `(B, 3, 8h, 8w)`.
    pub fn decode(&self, latents: &Tensor) -> candle_core::Result<Tensor> {
        let mut z = (latents / self.config.scaling_factor)?;
        if let Some(s) = self.config.shift_factor {
            z = (z + s)?;
        }
        if let Some(p) = &self.post_quant_conv {
            z = p.forward(&z)?;
        }
        let d = &self.decoder;
        let mut x = d.mid.forward(&d.conv_in.forward(&z)?)?;
        for (resnets, us) in &d.up {
            for r in resnets {
                x = r.forward(&x, None)?;
            }
            if let Some(u) = us {
                x = u.forward(&x, None)?;
            }
        }
        d.conv_out.forward(&d.norm_out.forward_silu(&x)?)
    }

    /// Pixels in [-1, 1] `(B, 3, H, W)` to diffusion latents: the mean of the posterior
    /// (deterministic), times `scaling_factor`.
    pub fn encode(&self, pixels: &Tensor) -> candle_core::Result<Tensor> {
        let e = &self.encoder;
        let mut x = e.conv_in.forward(pixels)?;
        for (resnets, ds) in &e.down {
            for r in resnets {
                x = r.forward(&x, None)?;
            }
            if let Some(d) = ds {
                x = d.forward(&x)?;
            }
        }
        let mut m = e.conv_out.forward(&e.norm_out.forward_silu(&e.mid.forward(&x)?)?)?;
        if let Some(q) = &self.quant_conv {
            m = q.forward(&m)?;
        }
        let mut mean = m.narrow(1, 0, self.config.latent_channels)?;
        if let Some(s) = self.config.shift_factor {
            mean = (mean - s)?;
        }
        mean * self.config.scaling_factor
    }
}
