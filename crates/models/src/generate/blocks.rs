//! The UNet's building blocks (diffusers `CrossAttnDownBlock2D` / `DownBlock2D`,
//! `UNetMidBlock2DCrossAttn`, `CrossAttnUpBlock2D` / `UpBlock2D`, the timestep embedding) and
//! the down path (conv_in .. mid block) that the UNet and the ControlNet share key for key.

use super::attention::{Transformer2D, TransformerSpec};
use super::config::DownPathConfig;
use super::nn::{self, Conv2d, Linear};
use super::profile::{self, Op};
use super::resnet::{Downsample2D, ResnetBlock2D, ResnetSpec, Upsample2D};
use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::VarBuilder;

/// Sinusoidal timestep features (diffusers `get_timestep_embedding`), computed in f32 the way
/// PyTorch does, then the `TimestepEmbedding` MLP (linear, SiLU, linear).
#[derive(Debug, Clone)]
pub struct TimeEmbedding {
    channels: usize,
    flip_sin_to_cos: bool,
    freq_shift: f64,
    linear_1: Linear,
    linear_2: Linear,
}

impl TimeEmbedding {
    pub fn new(
        vb: VarBuilder,
        channels: usize,
        dim: usize,
        flip_sin_to_cos: bool,
        freq_shift: f64,
    ) -> Result<Self> {
        Ok(TimeEmbedding {
            channels,
            flip_sin_to_cos,
            freq_shift,
            linear_1: nn::linear(vb.pp("linear_1"), channels, dim, true)?,
            linear_2: nn::linear(vb.pp("linear_2"), dim, dim, true)?,
        })
    }

    /// The embedding `(1, dim)` of one timestep (all batch rows share it), already passed
    /// through the SiLU every resnet applies before its `time_emb_proj`.
    pub fn forward_silu(&self, timestep: f64, device: &Device, dtype: DType) -> Result<Tensor> {
        let half = self.channels / 2;
        let t = timestep as f32;
        let ln = (10000f64).ln() as f32;
        let mut sin = Vec::with_capacity(half);
        let mut cos = Vec::with_capacity(half);
        for i in 0..half {
            let freq = ((-ln * i as f32) / (half as f32 - self.freq_shift as f32)).exp();
            let a = t * freq;
            sin.push(a.sin());
            cos.push(a.cos());
        }
        let mut v = if self.flip_sin_to_cos { [cos, sin].concat() } else { [sin, cos].concat() };
        v.resize(self.channels, 0.0); // odd widths are zero-padded, as in diffusers
        let x = Tensor::from_vec(v, (1, self.channels), device)?.to_dtype(dtype)?;
        let h = self.linear_1.forward(&x)?.silu()?;
        self.linear_2.forward(&h)?.silu()
    }
}

/// One down block: resnets (each followed by a transformer when cross-attention is on), then
/// an optional stride-2 downsampler. Every resnet/transformer output and the downsampler output
/// are skip connections (and ControlNet residual slots), in this order.
#[derive(Debug, Clone)]
pub struct DownBlock {
    resnets: Vec<ResnetBlock2D>,
    attentions: Vec<Transformer2D>,
    downsampler: Option<Downsample2D>,
}

impl DownBlock {
    pub fn forward(
        &self,
        x: &Tensor,
        temb: &Tensor,
        ctx: &Tensor,
        skips: &mut Vec<Tensor>,
    ) -> Result<Tensor> {
        let mut x = x.clone();
        for (i, r) in self.resnets.iter().enumerate() {
            x = r.forward(&x, Some(temb))?;
            if let Some(a) = self.attentions.get(i) {
                x = a.forward(&x, ctx)?;
            }
            skips.push(x.clone());
        }
        if let Some(d) = &self.downsampler {
            x = d.forward(&x)?;
            skips.push(x.clone());
        }
        Ok(x)
    }
}

/// `UNetMidBlock2DCrossAttn` with one transformer: resnet, transformer, resnet.
#[derive(Debug, Clone)]
pub struct MidBlock {
    resnet0: ResnetBlock2D,
    attention: Transformer2D,
    resnet1: ResnetBlock2D,
}

impl MidBlock {
    pub fn forward(&self, x: &Tensor, temb: &Tensor, ctx: &Tensor) -> Result<Tensor> {
        let x = self.resnet0.forward(x, Some(temb))?;
        let x = self.attention.forward(&x, ctx)?;
        self.resnet1.forward(&x, Some(temb))
    }
}

fn transformer_spec(c: &DownPathConfig, channels: usize, heads: usize, layers: usize) -> TransformerSpec {
    TransformerSpec {
        channels,
        heads,
        layers,
        context_dim: c.cross_attention_dim,
        groups: c.norm_num_groups,
        linear_projection: c.use_linear_projection,
    }
}

fn resnet_spec(c: &DownPathConfig, c_in: usize, c_out: usize, temb: usize) -> ResnetSpec {
    ResnetSpec {
        c_in,
        c_out,
        temb: Some(temb),
        groups: c.norm_num_groups,
        eps: c.norm_eps,
        output_scale_factor: 1.0,
    }
}

/// conv_in, time embedding, down blocks and mid block: the part of the UNet that the
/// ControlNet copies (same keys, same config fields).
#[derive(Debug, Clone)]
pub struct DownPath {
    pub conv_in: Conv2d,
    pub time_embedding: TimeEmbedding,
    pub down_blocks: Vec<DownBlock>,
    pub mid_block: MidBlock,
}

/// Output channels of every skip connection of the down path, in order (conv_in first).
pub fn skip_channels(c: &DownPathConfig) -> Vec<usize> {
    let mut v = vec![c.block_out_channels[0]];
    let n = c.n_blocks();
    for (i, &ch) in c.block_out_channels.iter().enumerate() {
        v.extend(std::iter::repeat_n(ch, c.layers_per_block));
        if i + 1 < n {
            v.push(ch);
        }
    }
    v
}

impl DownPath {
    /// Run the down blocks and the mid block from `h0` (the conv_in output, plus the
    /// conditioning embedding in the ControlNet): returns the mid-block output and the skip
    /// connections (`h0` first).
    pub fn encode(&self, h0: &Tensor, temb: &Tensor, ctx: &Tensor) -> Result<(Tensor, Vec<Tensor>)> {
        let mut skips = vec![h0.clone()];
        let mut x = h0.clone();
        for b in &self.down_blocks {
            x = b.forward(&x, temb, ctx, &mut skips)?;
        }
        Ok((self.mid_block.forward(&x, temb, ctx)?, skips))
    }

    pub fn new(vb: VarBuilder, c: &DownPathConfig) -> Result<Self> {
        let ch0 = c.block_out_channels[0];
        let temb = 4 * ch0;
        let conv_in = nn::conv2d(vb.pp("conv_in"), c.in_channels, ch0, 3, 1, 1)?;
        let time_embedding =
            TimeEmbedding::new(vb.pp("time_embedding"), ch0, temb, c.flip_sin_to_cos, c.freq_shift)?;
        let n = c.n_blocks();
        let mut down_blocks = Vec::with_capacity(n);
        let mut c_in = ch0;
        for (i, &c_out) in c.block_out_channels.iter().enumerate() {
            let vbb = vb.pp(format!("down_blocks.{i}"));
            let mut resnets = Vec::new();
            let mut attentions = Vec::new();
            for j in 0..c.layers_per_block {
                let rin = if j == 0 { c_in } else { c_out };
                resnets.push(ResnetBlock2D::new(
                    vbb.pp(format!("resnets.{j}")),
                    resnet_spec(c, rin, c_out, temb),
                )?);
                if c.has_cross_attn(i) {
                    let spec = transformer_spec(c, c_out, c.heads(i), c.transformer_layers_per_block.get(i));
                    attentions.push(Transformer2D::new(vbb.pp(format!("attentions.{j}")), spec)?);
                }
            }
            let downsampler = if i + 1 < n {
                Some(Downsample2D::new(vbb.pp("downsamplers.0"), c_out, c.downsample_padding)?)
            } else {
                None
            };
            down_blocks.push(DownBlock { resnets, attentions, downsampler });
            c_in = c_out;
        }
        let last = *c.block_out_channels.last().unwrap_or(&ch0);
        let vbm = vb.pp("mid_block");
        let mut mid_spec = resnet_spec(c, last, last, temb);
        mid_spec.output_scale_factor = c.mid_block_scale_factor;
        let mid_block = MidBlock {
            resnet0: ResnetBlock2D::new(vbm.pp("resnets.0"), mid_spec)?,
            attention: Transformer2D::new(
                vbm.pp("attentions.0"),
                transformer_spec(c, last, c.heads(n - 1), c.transformer_layers_per_block.get(n - 1)),
            )?,
            resnet1: ResnetBlock2D::new(vbm.pp("resnets.1"), mid_spec)?,
        };
        Ok(DownPath { conv_in, time_embedding, down_blocks, mid_block })
    }
}

/// One up block: resnets over `[x, skip]` (skips taken last first), each followed by a
/// transformer when cross-attention is on, then an optional upsampler.
#[derive(Debug, Clone)]
pub struct UpBlock {
    pub resnets: Vec<ResnetBlock2D>,
    attentions: Vec<Transformer2D>,
    upsampler: Option<Upsample2D>,
}

impl UpBlock {
    /// Up block `i` of the UNet (blocks counted from the bottom), diffusers' channel bookkeeping.
    pub fn new(vb: VarBuilder, c: &DownPathConfig, i: usize) -> Result<Self> {
        let n = c.n_blocks();
        let rev: Vec<usize> = c.block_out_channels.iter().rev().copied().collect();
        let (prev_out, c_out, c_in) =
            (if i == 0 { rev[0] } else { rev[i - 1] }, rev[i], rev[(i + 1).min(n - 1)]);
        let temb = 4 * c.block_out_channels[0];
        let down_index = n - 1 - i;
        let layers = c.layers_per_block + 1;
        let mut resnets = Vec::with_capacity(layers);
        let mut attentions = Vec::new();
        for j in 0..layers {
            let skip = if j == layers - 1 { c_in } else { c_out };
            let rin = if j == 0 { prev_out } else { c_out };
            resnets.push(ResnetBlock2D::new(
                vb.pp(format!("resnets.{j}")),
                resnet_spec(c, rin + skip, c_out, temb),
            )?);
            if c.has_cross_attn(down_index) {
                let spec = transformer_spec(
                    c,
                    c_out,
                    c.heads(down_index),
                    c.transformer_layers_per_block.get(down_index),
                );
                attentions.push(Transformer2D::new(vb.pp(format!("attentions.{j}")), spec)?);
            }
        }
        let upsampler = if i + 1 < n { Some(Upsample2D::new(vb.pp("upsamplers.0"), c_out)?) } else { None };
        Ok(UpBlock { resnets, attentions, upsampler })
    }

    pub fn forward(
        &self,
        x: &Tensor,
        skips: &mut Vec<Tensor>,
        temb: &Tensor,
        ctx: &Tensor,
        upsample_size: Option<(usize, usize)>,
    ) -> Result<Tensor> {
        let mut x = x.clone();
        for (j, r) in self.resnets.iter().enumerate() {
            let Some(skip) = skips.pop() else { candle_core::bail!("up block: ran out of skip connections") };
            let joined = profile::time(Op::Elementwise, || Tensor::cat(&[&x, &skip], 1))?;
            x = r.forward(&joined, Some(temb))?;
            if let Some(a) = self.attentions.get(j) {
                x = a.forward(&x, ctx)?;
            }
        }
        match &self.upsampler {
            Some(u) => u.forward(&x, upsample_size),
            None => Ok(x),
        }
    }
}
