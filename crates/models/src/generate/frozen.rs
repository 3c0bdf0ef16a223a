//! Layers with frozen weights under autograd (fine-tuning's UNet): the input's gradient only.
//! candle 0.11's backward computes and keeps a gradient for every input of a recorded op, frozen
//! weights included (it has no `requires_grad = false`): for SD 1.5's UNet that is 3.4 GB of
//! f32 gradients nobody reads and half the backward's work. These custom ops run the forward on
//! the project's CPU kernels and give `backward` the input's gradient alone.

use super::conv_backward::input_gradient;
use crate::kernels::conv::Conv2dOp;
use crate::kernels::cpu_storage;
use crate::kernels::linear::LinearOp;
use candle_core::{CpuStorage, CustomOp1, CustomOp3, Layout, Result, Shape, Tensor};

/// Whether a layer of weight `w` takes the frozen path for input `x`: under autograd, on the
/// CPU in f32, with a weight that is not being trained.
pub fn applies(x: &Tensor, w: &Tensor) -> bool {
    super::nn::autograd() && x.device().is_cpu() && x.dtype() == candle_core::DType::F32 && !w.track_op()
}

/// `conv2d(x, weight) + bias` with the gradient for `x` only.
pub struct FrozenConv2d {
    pub weight: Tensor,
    pub bias: Tensor,
    pub stride: usize,
    pub padding: usize,
}

impl CustomOp1 for FrozenConv2d {
    fn name(&self) -> &'static str {
        "gpcr-frozen-conv2d"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (ws, wl) = self.weight.storage_and_layout();
        let (bs, bl) = self.bias.storage_and_layout();
        let op = Conv2dOp { stride: self.stride, padding: self.padding };
        op.cpu_fwd(s, l, cpu_storage(&ws, "conv weight")?, wl, cpu_storage(&bs, "conv bias")?, bl)
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        input_gradient(&self.weight, arg.dims(), grad, self.stride, self.padding).map(Some)
    }
}

/// `x W^T + b` over the last dimension (`weight_t` = W^T, contiguous) with the gradient for
/// `x` only.
pub struct FrozenLinear {
    pub weight: Tensor,
    pub weight_t: Tensor,
    pub bias: Option<Tensor>,
}

impl CustomOp1 for FrozenLinear {
    fn name(&self) -> &'static str {
        "gpcr-frozen-linear"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (ws, wl) = self.weight_t.storage_and_layout();
        let w = cpu_storage(&ws, "linear weight")?;
        match &self.bias {
            Some(b) => {
                let (bs, bl) = b.storage_and_layout();
                CustomOp3::cpu_fwd(&LinearOp, s, l, w, wl, cpu_storage(&bs, "linear bias")?, bl)
            }
            None => candle_core::CustomOp2::cpu_fwd(&LinearOp, s, l, w, wl),
        }
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let out = *grad.dims().last().unwrap_or(&0);
        let rows = grad.elem_count() / out.max(1);
        let g = grad.reshape((rows, out))?.matmul(&self.weight)?;
        Ok(Some(g.reshape(arg.shape())?))
    }
}
