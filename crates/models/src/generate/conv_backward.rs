//! Convolution backward on the project's CPU kernels (fine-tuning). candle 0.11 differentiates
//! `conv2d` with a `conv_transpose2d` for the input's gradient, a direct loop on the CPU several
//! times slower than a convolution, and a convolution of the transposed input for the weight's.
//! Here the input gradient of a stride-1 convolution is itself a convolution (of the gradient with
//! the weight flipped in space, channel axes swapped, padded by `k - 1 - padding`) on the im2col +
//! gemm kernel of `kernels::conv`, and the weight gradient is one gemm per tile of that kernel's
//! im2col. Used by the frozen UNet's layers (input gradient only, `frozen.rs`) and by the trained
//! ControlNet's 3x3 convolutions ([`TrainedConv2d`]).

use crate::kernels::conv::Conv2dOp;
use crate::kernels::{cpu_storage, slice};
use candle_core::{CpuStorage, CustomOp3, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// The gradient for the input of `conv2d(x, weight)` (`x` shaped `x_dims`) from the output's
/// gradient `grad`.
pub fn input_gradient(
    weight: &Tensor,
    x_dims: &[usize],
    grad: &Tensor,
    stride: usize,
    padding: usize,
) -> Result<Tensor> {
    let k = weight.dim(2)?;
    if stride == 1 && weight.dim(3)? == k && padding < k && weight.dtype() == DType::F32 {
        return input_gradient_stride1(weight, grad, padding);
    }
    let out_size = (grad.dim(2)? - 1) * stride + (k - 1) + 1 - 2 * padding;
    let out_padding = x_dims[2] - out_size;
    let g = grad.conv_transpose2d(weight, padding, out_padding, stride, 1)?;
    // One output padding serves both axes; where the width's differs, the columns no window
    // read get zero gradient (or the transposed convolution's extra column is dropped).
    let (w, gw) = (x_dims[3], g.dim(3)?);
    if gw < w {
        g.pad_with_zeros(3, 0, w - gw)
    } else if gw > w {
        g.narrow(3, 0, w)
    } else {
        Ok(g)
    }
}

/// The flipped-weight convolution of [`input_gradient`]. The flipped copy is made per call (one
/// pass over the weight) rather than kept: SD 1.5's UNet would hold 2 GB more.
fn input_gradient_stride1(weight: &Tensor, grad: &Tensor, padding: usize) -> Result<Tensor> {
    let (c_out, c_in, k, _) = weight.dims4()?;
    let w = weight.contiguous()?;
    let flipped = {
        let (ws, wl) = w.storage_and_layout();
        let src = slice(cpu_storage(&ws, "conv weight")?, wl, "conv weight")?;
        let kk = k * k;
        let mut dst = vec![0f32; src.len()];
        // dst[i][o][y][x] = src[o][i][k-1-y][k-1-x]
        dst.par_chunks_mut(c_out * kk).enumerate().for_each(|(i, row)| {
            for o in 0..c_out {
                let s = &src[(o * c_in + i) * kk..(o * c_in + i + 1) * kk];
                for (j, d) in row[o * kk..(o + 1) * kk].iter_mut().enumerate() {
                    *d = s[kk - 1 - j];
                }
            }
        });
        Tensor::from_vec(dst, (c_in, c_out, k, k), weight.device())?
    };
    let zero = Tensor::zeros(c_in, DType::F32, weight.device())?;
    let op = Conv2dOp { stride: 1, padding: k - 1 - padding };
    grad.contiguous()?.apply_op3_no_bwd(&flipped, &zero, &op)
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
        _bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let gx = input_gradient(weight, x.dims(), &grad, self.stride, self.padding)?;
        let (c_out, _, kh, kw) = weight.dims4()?;
        let x = x.contiguous()?;
        let gw = {
            let (xs, xl) = x.storage_and_layout();
            let (gs, gl) = grad.storage_and_layout();
            let xv = slice(cpu_storage(&xs, "conv input")?, xl, "conv input")?;
            let gv = slice(cpu_storage(&gs, "conv gradient")?, gl, "conv gradient")?;
            let op = Conv2dOp { stride: self.stride, padding: self.padding };
            op.weight_gradient(xv, x.dims4()?, gv, (c_out, kh, kw))?
        };
        let gw = Tensor::from_vec(gw, weight.shape(), weight.device())?;
        let gb = grad.sum((0, 2, 3))?;
        Ok((Some(gx), Some(gw), Some(gb)))
    }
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
