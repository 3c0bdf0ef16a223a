//! diffusers `ResnetBlock2D`, `Downsample2D` and `Upsample2D` (UNet, ControlNet and VAE).

use super::nn::{self, Conv2d, GroupNorm, Linear};
use super::profile::{self, Op};
use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

#[derive(Debug, Clone)]
pub struct ResnetBlock2D {
    norm1: GroupNorm,
    conv1: Conv2d,
    time_emb_proj: Option<Linear>,
    norm2: GroupNorm,
    conv2: Conv2d,
    conv_shortcut: Option<Conv2d>,
    output_scale_factor: f64,
}

/// What a resnet needs: channels, the time-embedding width (`None` in the VAE), group-norm
/// groups and eps, and the factor the sum is divided by.
#[derive(Debug, Clone, Copy)]
pub struct ResnetSpec {
    pub c_in: usize,
    pub c_out: usize,
    pub temb: Option<usize>,
    pub groups: usize,
    pub eps: f64,
    pub output_scale_factor: f64,
}

impl ResnetBlock2D {
    pub fn new(vb: VarBuilder, s: ResnetSpec) -> Result<Self> {
        let conv_shortcut = if s.c_in != s.c_out {
            Some(nn::conv2d(vb.pp("conv_shortcut"), s.c_in, s.c_out, 1, 1, 0)?)
        } else {
            None
        };
        let time_emb_proj = match s.temb {
            Some(t) => Some(nn::linear(vb.pp("time_emb_proj"), t, s.c_out, true)?),
            None => None,
        };
        Ok(ResnetBlock2D {
            norm1: nn::group_norm(vb.pp("norm1"), s.groups, s.c_in, s.eps)?,
            conv1: nn::conv2d(vb.pp("conv1"), s.c_in, s.c_out, 3, 1, 1)?,
            time_emb_proj,
            norm2: nn::group_norm(vb.pp("norm2"), s.groups, s.c_out, s.eps)?,
            conv2: nn::conv2d(vb.pp("conv2"), s.c_out, s.c_out, 3, 1, 1)?,
            conv_shortcut,
            output_scale_factor: s.output_scale_factor,
        })
    }

    /// `temb` is the already SiLU-activated time embedding `(B, temb)` (computed once per UNet
    /// call instead of once per resnet).
    pub fn forward(&self, x: &Tensor, temb_silu: Option<&Tensor>) -> Result<Tensor> {
        let h = self.conv1.forward(&self.norm1.forward_silu(x)?)?;
        let h = match (&self.time_emb_proj, temb_silu) {
            (Some(p), Some(t)) => {
                let t = p.forward(t)?.unsqueeze(2)?.unsqueeze(3)?;
                profile::time(Op::Elementwise, || h.broadcast_add(&t))?
            }
            _ => h,
        };
        let h = self.conv2.forward(&self.norm2.forward_silu(&h)?)?;
        let skip = match &self.conv_shortcut {
            Some(c) => c.forward(x)?,
            None => x.clone(),
        };
        profile::time(Op::Elementwise, || {
            let y = (skip + h)?;
            if self.output_scale_factor == 1.0 { Ok(y) } else { y / self.output_scale_factor }
        })
    }
}

/// A stride-2 3x3 convolution (`downsamplers.0.conv`). The VAE encoder uses padding 0 after
/// padding one zero row/column at the bottom/right (diffusers `Downsample2D(padding=0)`).
#[derive(Debug, Clone)]
pub struct Downsample2D {
    conv: Conv2d,
    asymmetric: bool,
}

impl Downsample2D {
    pub fn new(vb: VarBuilder, channels: usize, padding: usize) -> Result<Self> {
        Ok(Downsample2D {
            conv: nn::conv2d(vb.pp("conv"), channels, channels, 3, 2, padding)?,
            asymmetric: padding == 0,
        })
    }
}

impl Module for Downsample2D {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if self.asymmetric {
            let x = x.pad_with_zeros(3, 0, 1)?.pad_with_zeros(2, 0, 1)?;
            self.conv.forward(&x)
        } else {
            self.conv.forward(x)
        }
    }
}

/// Nearest-neighbour 2x upsampling (or to an explicit size) then a 3x3 convolution.
#[derive(Debug, Clone)]
pub struct Upsample2D {
    conv: Conv2d,
}

impl Upsample2D {
    pub fn new(vb: VarBuilder, channels: usize) -> Result<Self> {
        Ok(Upsample2D { conv: nn::conv2d(vb.pp("conv"), channels, channels, 3, 1, 1)? })
    }

    pub fn forward(&self, x: &Tensor, size: Option<(usize, usize)>) -> Result<Tensor> {
        let (_, _, h, w) = x.dims4()?;
        let (th, tw) = size.unwrap_or((2 * h, 2 * w));
        let up = profile::time(Op::Elementwise, || {
            // Training on the CPU: an integer factor takes the op with a one-pass backward
            // (candle differentiates its upsampling with a convolution of ones).
            let f = th / h.max(1);
            if super::activation_ops::applies(x) && th == f * h && tw == f * w {
                return x.contiguous()?.apply_op1(super::activation_ops::UpsampleNearest { factor: f });
            }
            x.upsample_nearest2d(th, tw)
        })?;
        self.conv.forward(&up)
    }
}
