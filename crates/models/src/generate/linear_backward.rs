//! The trained ControlNet's linear layers under autograd on the CPU: the forward on the live
//! weight (no transposed copy: it changes every step) and all three gradients on gemm, the
//! weight's and bias's through `weight_grads` (candle would zero-fill and add each of them).

use super::weight_grads;
use crate::kernels::linear::TrainedShape;
use crate::kernels::{slice, with_slices};
use candle_core::{CpuStorage, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Tensor};

/// Whether a linear layer of weight `w` takes [`TrainedLinear`] for input `x`: under autograd,
/// on the CPU in f32, with a weight being trained.
pub fn applies(x: &Tensor, w: &Tensor) -> bool {
    super::nn::autograd() && x.device().is_cpu() && x.dtype() == DType::F32 && w.track_op()
}

/// `x W^T (+ b)` over the last dimension of `x`; `W` is `(d_out, d_in)`.
pub struct TrainedLinear;

fn shape(x: &Shape, w: &Shape) -> Result<(TrainedShape, Vec<usize>)> {
    let (d_out, d_in) = w.dims2()?;
    let mut dims = x.dims().to_vec();
    if dims.last() != Some(&d_in) {
        candle_core::bail!("linear: input {x:?} does not end in {d_in}");
    }
    let rows = x.elem_count() / d_in.max(1);
    if let Some(last) = dims.last_mut() {
        *last = d_out;
    }
    Ok((TrainedShape { rows, d_in, d_out }, dims))
}

fn forward(
    xs: &CpuStorage,
    xl: &Layout,
    ws: &CpuStorage,
    wl: &Layout,
    b: Option<&[f32]>,
) -> Result<(CpuStorage, Shape)> {
    let (s, dims) = shape(xl.shape(), wl.shape())?;
    let y = s.forward(slice(xs, xl, "linear x")?, slice(ws, wl, "linear weight")?, b)?;
    Ok((CpuStorage::F32(y), Shape::from(dims)))
}

/// The gradients for `x`, `W` and `b`: the input's returned when it is tracked, the weight's
/// and bias's deposited.
fn backward(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    grad: &Tensor,
) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
    let (s, _) = shape(x.shape(), w.shape())?;
    let dev = x.device();
    let (gx, (gw, gb)) = with_slices(&[x, w, grad], "linear", |v| {
        let gx = if x.track_op() { Some(s.input_gradient(v[2], v[1])?) } else { None };
        Ok((gx, s.weight_gradients(v[0], v[2])?))
    })?;
    let gx = gx.map(|g| Tensor::from_vec(g, x.shape(), dev)).transpose()?;
    let gw = weight_grads::deposit(w, Tensor::from_vec(gw, w.shape(), dev)?)?;
    let gb = match b {
        Some(b) => weight_grads::deposit(b, Tensor::from_vec(gb, b.shape(), dev)?)?,
        None => None,
    };
    Ok((gx, gw, gb))
}

impl CustomOp2 for TrainedLinear {
    fn name(&self) -> &'static str {
        "gpcr-trained-linear"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        forward(xs, xl, ws, wl, None)
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (gx, gw, _) = backward(x, w, None, grad)?;
        Ok((gx, gw))
    }
}

impl CustomOp3 for TrainedLinear {
    fn name(&self) -> &'static str {
        "gpcr-trained-linear-bias"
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
        forward(xs, xl, ws, wl, Some(slice(bs, bl, "linear bias")?))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        backward(x, w, Some(b), grad)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    /// The op's output and gradients equal candle's matmul + bias differentiated by candle, with
    /// and without a bias, on a rank-3 input; inside a `weight_grads::collect` the weight's and
    /// bias's gradients come back from the sink instead of candle's store.
    #[test]
    fn trained_linear_matches_candles_matmul() {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (2, 5, 7), &dev).unwrap()).unwrap();
        let w = Var::from_tensor(&Tensor::randn(0f32, 0.3, (6, 7), &dev).unwrap()).unwrap();
        let b = Var::from_tensor(&Tensor::randn(0f32, 0.1, 6, &dev).unwrap()).unwrap();
        let probe = Tensor::randn(0f32, 1.0, (2, 5, 6), &dev).unwrap();
        let theirs = x
            .as_tensor()
            .reshape((10, 7))
            .unwrap()
            .matmul(&w.as_tensor().t().unwrap())
            .unwrap()
            .broadcast_add(b.as_tensor())
            .unwrap()
            .reshape((2, 5, 6))
            .unwrap();
        let ours = x.as_tensor().apply_op3(w.as_tensor(), b.as_tensor(), TrainedLinear).unwrap();
        let diff = |a: &Tensor, c: &Tensor| {
            (a - c).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap()
        };
        assert!(diff(&ours, &theirs) < 1e-5);
        let loss = |y: &Tensor| (y * &probe).unwrap().sum_all().unwrap();
        let want = loss(&theirs).backward().unwrap();
        let got = loss(&ours).backward().unwrap();
        for (name, v) in [("input", x.as_tensor()), ("weight", w.as_tensor()), ("bias", b.as_tensor())] {
            let err = diff(got.get(v).unwrap(), want.get(v).unwrap());
            assert!(err < 1e-4, "{name} gradient off by {err}");
        }
        let (store, sink) = weight_grads::collect(|| loss(&ours).backward().unwrap());
        assert!(store.get(w.as_tensor()).is_none() && store.get(b.as_tensor()).is_none());
        assert!(diff(&sink[&w.as_tensor().id()], want.get(w.as_tensor()).unwrap()) < 1e-4);
        assert!(diff(&sink[&b.as_tensor().id()], want.get(b.as_tensor()).unwrap()) < 1e-4);
        assert!(diff(store.get(x.as_tensor()).unwrap(), want.get(x.as_tensor()).unwrap()) < 1e-4);
        let no_bias = x.as_tensor().apply_op2(w.as_tensor(), TrainedLinear).unwrap();
        let g = loss(&no_bias).backward().unwrap();
        let mm = x.as_tensor().reshape((10, 7)).unwrap().matmul(&w.as_tensor().t().unwrap()).unwrap();
        let want = loss(&mm.reshape((2, 5, 6)).unwrap()).backward().unwrap();
        assert!(diff(g.get(w.as_tensor()).unwrap(), want.get(w.as_tensor()).unwrap()) < 1e-4);
    }
}
