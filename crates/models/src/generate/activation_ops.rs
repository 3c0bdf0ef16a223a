//! The attention softmax, the GEGLU gate and nearest upsampling as candle ops with a one-pass
//! backward (`kernels::activations`), for training on the CPU; inference keeps its kernels.

use crate::kernels::activations as act;
use crate::kernels::{slice, with_slices};
use candle_core::{CpuStorage, CustomOp1, DType, Layout, Result, Shape, Tensor};

/// Whether the training ops apply to `x`: under autograd, f32 on the CPU.
pub fn applies(x: &Tensor) -> bool {
    super::nn::autograd() && x.device().is_cpu() && x.dtype() == DType::F32
}

/// `f` on the f32 data of `ts`; the result shaped `shape`.
fn on_slices(ts: &[&Tensor], shape: &Shape, f: impl FnOnce(&[&[f32]]) -> Vec<f32>) -> Result<Tensor> {
    let out = with_slices(ts, "activation", |v| Ok(f(v)))?;
    Tensor::from_vec(out, shape, ts[0].device())
}

fn last_dim(l: &Layout) -> Result<usize> {
    l.shape().dims().last().copied().ok_or_else(|| candle_core::Error::Msg("softmax: scalar input".into()))
}

/// Softmax over the last dimension.
pub struct SoftmaxLast;

impl CustomOp1 for SoftmaxLast {
    fn name(&self) -> &'static str {
        "gpcr-softmax-last"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let d = last_dim(l)?;
        Ok((CpuStorage::F32(act::softmax_rows(slice(s, l, "softmax")?, d)), l.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let d = *res.dims().last().unwrap_or(&1);
        on_slices(&[res, grad], res.shape(), |v| act::softmax_rows_backward(v[0], v[1], d)).map(Some)
    }
}

/// `[h | g] -> h * gelu_erf(g)` over the last dimension.
pub struct Geglu;

impl CustomOp1 for Geglu {
    fn name(&self) -> &'static str {
        "gpcr-geglu-train"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        crate::kernels::math::GegluOp.cpu_fwd(s, l)
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let inner = *grad.dims().last().unwrap_or(&0);
        on_slices(&[arg, grad], arg.shape(), |v| act::geglu_backward(v[0], v[1], inner)).map(Some)
    }
}

/// Nearest-neighbour upsampling of `(b, c, h, w)` by an integer `factor` on both axes.
pub struct UpsampleNearest {
    pub factor: usize,
}

impl CustomOp1 for UpsampleNearest {
    fn name(&self) -> &'static str {
        "gpcr-upsample-nearest"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (b, c, h, w) = l.shape().dims4()?;
        let y = act::upsample_nearest(slice(s, l, "upsample")?, b * c, (h, w), self.factor);
        Ok((CpuStorage::F32(y), Shape::from((b, c, h * self.factor, w * self.factor))))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let (b, c, h, w) = arg.dims4()?;
        let f = self.factor;
        on_slices(&[grad], arg.shape(), |v| act::upsample_nearest_backward(v[0], b * c, (h, w), f)).map(Some)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{D, Device, Var};

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap()
    }

    /// Output and input gradient of each op against candle's own ops differentiated by candle.
    #[test]
    fn training_activations_match_candles_differentiation() {
        let dev = Device::Cpu;
        let check = |x: &Var, ours: Tensor, theirs: Tensor, what: &str| {
            assert!(max_diff(&ours, &theirs) < 1e-5, "{what}: forward");
            let probe = Tensor::randn(0f32, 1.0, ours.dims(), &dev).unwrap();
            let loss = |y: &Tensor| (y * &probe).unwrap().sum_all().unwrap().backward().unwrap();
            let (a, b) = (loss(&ours), loss(&theirs));
            let err = max_diff(a.get(x.as_tensor()).unwrap(), b.get(x.as_tensor()).unwrap());
            assert!(err < 1e-4, "{what}: input gradient off by {err}");
        };
        let x = Var::from_tensor(&Tensor::randn(0f32, 2.0, (3, 5, 40), &dev).unwrap()).unwrap();
        let ours = x.as_tensor().apply_op1(SoftmaxLast).unwrap();
        check(&x, ours, candle_nn::ops::softmax(x.as_tensor(), D::Minus1).unwrap(), "softmax");
        let hg = Var::from_tensor(&Tensor::randn(0f32, 1.5, (2, 7, 2 * 24), &dev).unwrap()).unwrap();
        let ours = hg.as_tensor().apply_op1(Geglu).unwrap();
        let h = hg.as_tensor().narrow(2, 0, 24).unwrap();
        let g = hg.as_tensor().narrow(2, 24, 24).unwrap().gelu_erf().unwrap();
        check(&hg, ours, (h * g).unwrap(), "geglu");
        let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (2, 3, 4, 5), &dev).unwrap()).unwrap();
        let ours = x.as_tensor().apply_op1(UpsampleNearest { factor: 2 }).unwrap();
        check(&x, ours, x.as_tensor().upsample_nearest2d(8, 10).unwrap(), "upsample");
    }
}
