//! Group norm (+SiLU) and layer norm as candle ops on the CPU kernels of `kernels::norm`: the
//! inference forward (`apply_op3_no_bwd`) and, under autograd, the same forward with its fused
//! backward. A frozen norm (the UNet's, while the ControlNet trains) gives its input's gradient
//! only: candle would otherwise keep a gradient for weights nobody trains.

use super::weight_grads;
use crate::kernels::norm::{self, Affine, GroupShape, NormGrads};
use crate::kernels::{slice, with_slices};
use candle_core::{CpuStorage, CustomOp3, DType, Layout, Result, Shape, Tensor};

/// Whether the CPU norm ops apply to `x`: f32 on the CPU (inference or training).
pub fn applies(x: &Tensor) -> bool {
    x.device().is_cpu() && x.dtype() == DType::F32
}

/// `group_norm(x)` over `groups` groups of channels (then SiLU when `silu`), `x` `(b, c, ...)`.
pub struct GroupNormOp {
    pub groups: usize,
    pub eps: f64,
    pub silu: bool,
}

/// `layer_norm(x)` over the last dimension.
pub struct LayerNormOp {
    pub eps: f64,
}

/// The f32 slices of the three operands (each contiguous, as `apply_op3` was given them).
fn operands<'a>(
    xs: &'a CpuStorage,
    xl: &Layout,
    ws: &'a CpuStorage,
    wl: &Layout,
    bs: &'a CpuStorage,
    bl: &Layout,
) -> Result<(&'a [f32], &'a [f32], &'a [f32])> {
    Ok((slice(xs, xl, "norm input")?, slice(ws, wl, "norm weight")?, slice(bs, bl, "norm bias")?))
}

fn group_shape(dims: &[usize], groups: usize) -> Result<GroupShape> {
    if dims.len() < 2 {
        candle_core::bail!("group-norm: input of shape {dims:?}");
    }
    Ok(GroupShape { b: dims[0], c: dims[1], spatial: dims[2..].iter().product(), groups })
}

/// Run `f` on the f32 data of `x`, `weight`, `bias` and the output's gradient, and turn its
/// gradients into tensors: the weight's and bias's deposited (`weight_grads`) when they are
/// being trained.
fn backward(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    grad: &Tensor,
    f: impl FnOnce(&[f32], &[f32], Affine) -> Result<NormGrads>,
    eps: f64,
    silu: bool,
) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
    let g = with_slices(&[x, grad, weight, bias], "norm", |v| {
        f(v[0], v[1], Affine { weight: v[2], bias: v[3], eps, silu })
    })?;
    let dev = x.device();
    let gx = Tensor::from_vec(g.x, x.shape(), dev)?;
    let gw = weight_grads::deposit(weight, Tensor::from_vec(g.weight, weight.shape(), dev)?)?;
    let gb = weight_grads::deposit(bias, Tensor::from_vec(g.bias, bias.shape(), dev)?)?;
    Ok((Some(gx), gw, gb))
}

impl CustomOp3 for GroupNormOp {
    fn name(&self) -> &'static str {
        "gpcr-group-norm"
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
        let (x, weight, bias) = operands(xs, xl, ws, wl, bs, bl)?;
        let s = group_shape(xl.shape().dims(), self.groups)?;
        let y = norm::group_norm(x, s, &Affine { weight, bias, eps: self.eps, silu: self.silu })?;
        Ok((CpuStorage::F32(y), xl.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        weight: &Tensor,
        bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let s = group_shape(x.dims(), self.groups)?;
        let f = |xv: &[f32], gv: &[f32], a: Affine| norm::group_norm_backward(xv, gv, s, &a);
        backward(x, weight, bias, grad, f, self.eps, self.silu)
    }
}

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "gpcr-layer-norm"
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
        let (x, weight, bias) = operands(xs, xl, ws, wl, bs, bl)?;
        let d = *xl.shape().dims().last().unwrap_or(&0);
        let y = norm::layer_norm(x, d, &Affine { weight, bias, eps: self.eps, silu: false })?;
        Ok((CpuStorage::F32(y), xl.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        weight: &Tensor,
        bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let d = *x.dims().last().unwrap_or(&0);
        let f = |xv: &[f32], gv: &[f32], a: Affine| norm::layer_norm_backward(xv, gv, d, &a);
        backward(x, weight, bias, grad, f, self.eps, false)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{D, Device, Var};

    /// The tensor-op group norm (+SiLU) and layer norm that candle differentiates itself.
    fn reference_group_norm(x: &Tensor, w: &Tensor, b: &Tensor, groups: usize, silu: bool) -> Tensor {
        let dims = x.dims().to_vec();
        let xg = x.reshape((dims[0], groups, ())).unwrap();
        let xc = xg.broadcast_sub(&xg.mean_keepdim(D::Minus1).unwrap()).unwrap();
        let var = xc.sqr().unwrap().mean_keepdim(D::Minus1).unwrap();
        let xn = xc
            .broadcast_div(&(var + 1e-5).unwrap().sqrt().unwrap())
            .unwrap()
            .reshape(dims.as_slice())
            .unwrap();
        let shape = [1, dims[1], 1, 1];
        let y = xn
            .broadcast_mul(&w.reshape(&shape[..]).unwrap())
            .unwrap()
            .broadcast_add(&b.reshape(&shape[..]).unwrap())
            .unwrap();
        if silu { y.silu().unwrap() } else { y }
    }

    fn reference_layer_norm(x: &Tensor, w: &Tensor, b: &Tensor) -> Tensor {
        let xc = x.broadcast_sub(&x.mean_keepdim(D::Minus1).unwrap()).unwrap();
        let var = xc.sqr().unwrap().mean_keepdim(D::Minus1).unwrap();
        let xn = xc.broadcast_div(&(var + 1e-5).unwrap().sqrt().unwrap()).unwrap();
        xn.broadcast_mul(w).unwrap().broadcast_add(b).unwrap()
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap()
    }

    /// Forward and all three gradients equal candle's own differentiation of the tensor-op
    /// norms, with and without SiLU; a frozen weight gets no gradient.
    #[test]
    fn fused_norms_match_candles_differentiation() {
        let dev = Device::Cpu;
        let probe_loss = |y: &Tensor, probe: &Tensor| (y * probe).unwrap().sum_all().unwrap();
        for silu in [false, true] {
            let x = Var::from_tensor(&Tensor::randn(0.3f32, 1.5, (2, 12, 5, 3), &dev).unwrap()).unwrap();
            let w = Var::from_tensor(&Tensor::randn(1f32, 0.2, 12, &dev).unwrap()).unwrap();
            let b = Var::from_tensor(&Tensor::randn(0f32, 0.2, 12, &dev).unwrap()).unwrap();
            let probe = Tensor::randn(0f32, 1.0, (2, 12, 5, 3), &dev).unwrap();
            let op = GroupNormOp { groups: 4, eps: 1e-5, silu };
            let ours = x.as_tensor().apply_op3(w.as_tensor(), b.as_tensor(), op).unwrap();
            let theirs = reference_group_norm(x.as_tensor(), w.as_tensor(), b.as_tensor(), 4, silu);
            assert!(max_diff(&ours, &theirs) < 1e-5, "group norm forward (silu {silu})");
            let ga = probe_loss(&ours, &probe).backward().unwrap();
            let gb = probe_loss(&theirs, &probe).backward().unwrap();
            for (name, v) in [("input", x.as_tensor()), ("weight", w.as_tensor()), ("bias", b.as_tensor())] {
                let err = max_diff(ga.get(v).unwrap(), gb.get(v).unwrap());
                assert!(err < 1e-4, "group norm (silu {silu}): {name} gradient off by {err}");
            }
        }
        let x = Var::from_tensor(&Tensor::randn(0.3f32, 1.5, (3, 70, 24), &dev).unwrap()).unwrap();
        let w = Var::from_tensor(&Tensor::randn(1f32, 0.2, 24, &dev).unwrap()).unwrap();
        let b = Var::from_tensor(&Tensor::randn(0f32, 0.2, 24, &dev).unwrap()).unwrap();
        let probe = Tensor::randn(0f32, 1.0, (3, 70, 24), &dev).unwrap();
        let ours = x.as_tensor().apply_op3(w.as_tensor(), b.as_tensor(), LayerNormOp { eps: 1e-5 }).unwrap();
        let theirs = reference_layer_norm(x.as_tensor(), w.as_tensor(), b.as_tensor());
        assert!(max_diff(&ours, &theirs) < 1e-5, "layer norm forward");
        let ga = probe_loss(&ours, &probe).backward().unwrap();
        let gb = probe_loss(&theirs, &probe).backward().unwrap();
        for (name, v) in [("input", x.as_tensor()), ("weight", w.as_tensor()), ("bias", b.as_tensor())] {
            let err = max_diff(ga.get(v).unwrap(), gb.get(v).unwrap());
            assert!(err < 1e-4, "layer norm: {name} gradient off by {err}");
        }
        // Frozen affine parameters: the input's gradient only.
        let (wf, bf) = (w.as_tensor().detach(), b.as_tensor().detach());
        let y = x.as_tensor().apply_op3(&wf, &bf, LayerNormOp { eps: 1e-5 }).unwrap();
        let g = probe_loss(&y, &probe).backward().unwrap();
        assert!(g.get(x.as_tensor()).is_some() && g.get(&wf).is_none() && g.get(&bf).is_none());
    }
}
