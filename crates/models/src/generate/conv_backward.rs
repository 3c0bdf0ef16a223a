//! Convolution backward on the project's CPU kernels (fine-tuning). candle 0.11 differentiates
//! `conv2d` with a `conv_transpose2d` for the input's gradient, a direct loop on the CPU several
//! times slower than a convolution, and a convolution of the transposed input for the weight's.
//! Here both are gemms on the im2col tiles of `kernels::conv` (`kernels::conv_grad`): the weight
//! gradient against the input's im2col, the input gradient as `W^T . grad` added back by col2im.
//! Used by the frozen UNet's layers (input gradient only, `frozen.rs`) and by the trained
//! ControlNet's 3x3 convolutions ([`TrainedConv2d`]).

use super::weight_grads;
use crate::kernels::conv::Conv2dOp;
use crate::kernels::with_slices;
use candle_core::{CpuStorage, CustomOp3, DType, Layout, Result, Shape, Tensor};

/// The gradient for the input of `conv2d(x, weight)` (`x` shaped `x_dims`) from the output's
/// gradient `grad`, on the CPU kernel (`kernels::conv_grad`).
pub fn input_gradient(
    weight: &Tensor,
    x_dims: &[usize],
    grad: &Tensor,
    stride: usize,
    padding: usize,
) -> Result<Tensor> {
    let (c_out, _, kh, kw) = weight.dims4()?;
    let [b, c_in, h, w] = x_dims else { candle_core::bail!("conv input gradient: input is {x_dims:?}") };
    let gx = with_slices(&[weight, grad], "conv", |v| {
        Conv2dOp { stride, padding }.input_gradient(v[1], v[0], (*b, *c_in, *h, *w), (c_out, kh, kw))
    })?;
    Tensor::from_vec(gx, x_dims, grad.device())
}

/// Whether a convolution of weight `w` takes [`TrainedConv2d`] for input `x`: under autograd, on
/// the CPU in f32, with a weight being trained.
pub fn trained_applies(x: &Tensor, w: &Tensor) -> bool {
    super::nn::autograd() && x.device().is_cpu() && x.dtype() == DType::F32 && w.track_op()
}

/// `conv2d(x, weight) + bias` with all three gradients on the CPU kernels.
pub struct TrainedConv2d {
    pub stride: usize,
    pub padding: usize,
}

impl CustomOp3 for TrainedConv2d {
    fn name(&self) -> &'static str {
        "gpcr-trained-conv2d"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        Conv2dOp { stride: self.stride, padding: self.padding }.cpu_fwd(xs, xl, ws, wl, bs, bl)
    }

    fn bwd(
        &self,
        x: &Tensor,
        weight: &Tensor,
        bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        // The first convolutions read the inputs (latents, the control image): no gradient.
        let gx = if x.track_op() {
            Some(input_gradient(weight, x.dims(), &grad, self.stride, self.padding)?)
        } else {
            None
        };
        let (c_out, _, kh, kw) = weight.dims4()?;
        let (plane, x_dims) = (grad.dim(2)? * grad.dim(3)?, x.dims4()?);
        let (gw, gb) = with_slices(&[x, &grad], "conv", |v| {
            let op = Conv2dOp { stride: self.stride, padding: self.padding };
            Ok((op.weight_gradient(v[0], x_dims, v[1], (c_out, kh, kw))?, channel_sums(v[1], c_out, plane)))
        })?;
        let dev = weight.device();
        let gw = weight_grads::deposit(weight, Tensor::from_vec(gw, weight.shape(), dev)?)?;
        let gb = weight_grads::deposit(bias, Tensor::from_vec(gb, bias.shape(), dev)?)?;
        Ok((gx, gw, gb))
    }
}

/// The bias gradient: per channel, the sum of `grad` over images and positions, `grad` holding
/// images of `c` planes of `plane` values (candle's `sum((0, 2, 3))` reduces over those
/// strided axes one value at a time).
fn channel_sums(grad: &[f32], c: usize, plane: usize) -> Vec<f32> {
    let mut sums = vec![0f32; c];
    for img in grad.chunks(c * plane) {
        for (s, p) in sums.iter_mut().zip(img.chunks(plane)) {
            *s += p.iter().sum::<f32>();
        }
    }
    sums
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    /// All three gradients of the trained convolution, and the frozen one's input gradient,
    /// equal candle's own `conv2d` backward, for the stride-1 kernels that take the
    /// flipped-weight path and a stride-2 one that does not (square there: candle's own
    /// backward takes one output padding for both axes).
    #[test]
    fn trained_and_frozen_convolutions_give_candles_gradients() {
        let dev = Device::Cpu;
        for (k, stride, padding, h, w) in [(3, 1, 1, 9, 7), (1, 1, 0, 5, 6), (3, 2, 1, 9, 9)] {
            let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (2, 4, h, w), &dev).unwrap()).unwrap();
            let wt = Var::from_tensor(&Tensor::randn(0f32, 0.3, (6, 4, k, k), &dev).unwrap()).unwrap();
            let b = Var::from_tensor(&Tensor::randn(0f32, 0.1, 6, &dev).unwrap()).unwrap();
            let (oh, ow) = ((h + 2 * padding - k) / stride + 1, (w + 2 * padding - k) / stride + 1);
            let probe = Tensor::randn(0f32, 1.0, (2, 6, oh, ow), &dev).unwrap();
            let op = TrainedConv2d { stride, padding };
            let ours = x.as_tensor().apply_op3(wt.as_tensor(), b.as_tensor(), op).unwrap();
            let theirs = x
                .as_tensor()
                .conv2d(wt.as_tensor(), padding, stride, 1, 1)
                .unwrap()
                .broadcast_add(&b.as_tensor().reshape((1, 6, 1, 1)).unwrap())
                .unwrap();
            let frozen = super::super::frozen::FrozenConv2d {
                weight: wt.as_tensor().detach(),
                bias: b.as_tensor().detach(),
                stride,
                padding,
            };
            let frozen = x.as_tensor().apply_op1(frozen).unwrap();
            let ga = (ours * &probe).unwrap().sum_all().unwrap().backward().unwrap();
            let gb = (theirs * &probe).unwrap().sum_all().unwrap().backward().unwrap();
            let gf = (frozen * &probe).unwrap().sum_all().unwrap().backward().unwrap();
            let err = (gf.get(x.as_tensor()).unwrap() - gb.get(x.as_tensor()).unwrap())
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(err < 1e-4, "k {k} stride {stride}: the frozen input gradient off by {err}");
            for (name, v) in [("input", x.as_tensor()), ("weight", wt.as_tensor()), ("bias", b.as_tensor())] {
                let (a, c) = (ga.get(v).unwrap(), gb.get(v).unwrap());
                let err = (a - c).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
                assert!(err < 1e-4, "k {k} stride {stride}: {name} gradient off by {err}");
            }
        }
    }
}
