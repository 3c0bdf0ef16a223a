//! The few layers the models are built from, owned here so the hot paths (group norm, 1x1
//! convolutions, linear layers) can be made fast in one place without touching model code.

use super::norm_ops;
use super::profile::{self, Op};
use candle_core::{D, DType, Module, Result, Tensor};
use candle_nn::VarBuilder;

/// Whether the CPU kernels of `crate::kernels` apply: contiguous-able f32 on the CPU, outside
/// [`with_autograd`] (those kernels have no backward).
pub fn fast(x: &Tensor) -> bool {
    x.device().is_cpu() && x.dtype() == DType::F32 && !autograd()
}

thread_local! {
    static AUTOGRAD: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Whether this thread runs the models through candle's differentiable ops (training).
pub fn autograd() -> bool {
    AUTOGRAD.with(|a| a.get())
}

/// Run `f` with every layer on candle's own ops, which record the graph `backward` needs (the
/// training path); inference keeps the fast kernels. The same maths either way (tests compare).
pub fn with_autograd<T>(f: impl FnOnce() -> T) -> T {
    /// Restores the thread's mode however `f` ends (a panic included).
    struct Restore(bool);
    impl Drop for Restore {
        fn drop(&mut self) {
            AUTOGRAD.with(|a| a.set(self.0));
        }
    }
    let _restore = Restore(AUTOGRAD.with(|a| a.replace(true)));
    f()
}

/// Softmax over the last dimension: candle's fused kernel, or under [`with_autograd`] the
/// project's op with its backward on the CPU (`activation_ops`) and the composite one
/// elsewhere (the fused kernel has no backward).
pub fn softmax_last(x: &Tensor) -> Result<Tensor> {
    if super::activation_ops::applies(x) {
        return x.contiguous()?.apply_op1(super::activation_ops::SoftmaxLast);
    }
    if autograd() { candle_nn::ops::softmax(x, D::Minus1) } else { candle_nn::ops::softmax_last_dim(x) }
}

/// A 2-D convolution with PyTorch's weight layout `(out, in, kh, kw)` and optional bias.
#[derive(Debug, Clone)]
pub struct Conv2d {
    weight: Tensor,
    bias: Option<Tensor>,
    stride: usize,
    padding: usize,
}

/// `nn.Conv2d(c_in, c_out, k, stride, padding)` under `vb` (keys `weight`, `bias`).
pub fn conv2d(
    vb: VarBuilder,
    c_in: usize,
    c_out: usize,
    k: usize,
    stride: usize,
    padding: usize,
) -> Result<Conv2d> {
    let weight = vb.get((c_out, c_in, k, k), "weight")?;
    let bias = Some(vb.get(c_out, "bias")?);
    Ok(Conv2d { weight, bias, stride, padding })
}

impl Conv2d {
    pub fn out_channels(&self) -> usize {
        self.weight.dim(0).unwrap_or(0)
    }

    pub fn dtype(&self) -> DType {
        self.weight.dtype()
    }
}

impl Module for Conv2d {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (c_out, c_in, kh, kw) = self.weight.dims4()?;
        let op = if kh == 1 && kw == 1 { Op::Conv1x1 } else { Op::Conv3x3 };
        let y = profile::time(op, || self.run(x))?;
        let (b, _, oh, ow) = y.dims4()?;
        profile::flops(op, 2 * (b * c_out * c_in * kh * kw * oh * ow) as u64);
        Ok(y)
    }
}

impl Conv2d {
    fn run(&self, x: &Tensor) -> Result<Tensor> {
        let (c_out, c_in, kh, kw) = self.weight.dims4()?;
        if let (true, Some(bias)) = (fast(x), &self.bias) {
            let op = crate::kernels::conv::Conv2dOp { stride: self.stride, padding: self.padding };
            return x.contiguous()?.apply_op3_no_bwd(&self.weight, bias, &op);
        }
        if let (true, Some(bias)) = (super::frozen::applies(x, &self.weight), &self.bias) {
            let op = super::frozen::FrozenConv2d {
                weight: self.weight.clone(),
                bias: bias.clone(),
                stride: self.stride,
                padding: self.padding,
            };
            return x.contiguous()?.apply_op1(op);
        }
        if let (true, Some(bias)) = (super::conv_backward::trained_applies(x, &self.weight), &self.bias) {
            let op = super::conv_backward::TrainedConv2d { stride: self.stride, padding: self.padding };
            return x.contiguous()?.apply_op3(&self.weight, bias, op);
        }
        let y = if kh == 1 && kw == 1 && self.stride == 1 && self.padding == 0 {
            // A 1x1 convolution is one matrix product per image: (out, in) x (in, h*w).
            let (b, _, h, w) = x.dims4()?;
            let x = x.reshape((b, c_in, h * w))?;
            let wt = self.weight.reshape((c_out, c_in))?;
            wt.broadcast_left(b)?.matmul(&x)?.reshape((b, c_out, h, w))?
        } else {
            x.conv2d(&self.weight, self.padding, self.stride, 1, 1)?
        };
        match &self.bias {
            Some(bias) => y.broadcast_add(&bias.reshape((1, c_out, 1, 1))?),
            None => Ok(y),
        }
    }
}

/// `nn.Linear` (weight `(out, in)`), applied over the last dimension of any-rank input.
#[derive(Debug, Clone)]
pub struct Linear {
    /// The weight transposed and contiguous, made once at load for a frozen weight, so every
    /// call is a plain (rows, in) x (in, out) product; `weight` is then a transposed view of it.
    /// `None` for a weight being trained: it is updated in place, and a copy made at load would
    /// go stale (and cost its size again).
    weight_t: Option<Tensor>,
    weight: Tensor,
    bias: Option<Tensor>,
    /// A low-rank adapter beside the frozen weight (`generate::lora`), when one was loaded or
    /// is being trained.
    lora: Option<LoraAdapter>,
}

/// `y += scale * up(down(x))`: peft's LoRA layer (no dropout), `down` `(r, in)`, `up` `(out, r)`.
#[derive(Debug, Clone)]
pub struct LoraAdapter {
    down: Tensor,
    up: Tensor,
    scale: f64,
}

impl LoraAdapter {
    /// In the adapter's own precision: adapters trained beside a half-precision UNet keep f32
    /// weights (mixed precision), the layer's input and output are cast around them.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims().to_vec();
        let d_in = *dims.last().unwrap_or(&0);
        let rows = x.elem_count() / d_in.max(1);
        let h = x.reshape((rows, d_in))?.to_dtype(self.down.dtype())?.matmul(&self.down.t()?)?;
        let y = (h.matmul(&self.up.t()?)? * self.scale)?.to_dtype(x.dtype())?;
        let mut out = dims;
        if let Some(last) = out.last_mut() {
            *last = self.up.dim(0)?;
        }
        y.reshape(out)
    }
}

pub fn linear(vb: VarBuilder, d_in: usize, d_out: usize, bias: bool) -> Result<Linear> {
    let loaded = vb.get((d_out, d_in), "weight")?;
    let bias = if bias { Some(vb.get(d_out, "bias")?) } else { None };
    // A frozen weight is kept once, transposed: `weight` is then a view of that copy (the
    // loaded layout would double SD 1.5's UNet linear layers, about 1 GB in f32).
    let (weight_t, weight) = if loaded.is_variable() {
        (None, loaded)
    } else {
        let t = loaded.t()?.contiguous()?;
        let view = t.t()?;
        (Some(t), view)
    };
    Ok(Linear { weight_t, weight, bias, lora: lora_adapter(&vb, d_in, d_out)? })
}

/// The adapter a LoRA-aware backend (`generate::lora`) serves under `lora.down.weight` /
/// `lora.up.weight` (diffusers' key names) and `alpha` (kohya's), asked for only after the
/// layer's own weight, so that the backend knows the layer's shape. Other backends hold no
/// such keys.
fn lora_adapter(vb: &VarBuilder, d_in: usize, d_out: usize) -> Result<Option<LoraAdapter>> {
    if !vb.contains_tensor("lora.down.weight") {
        return Ok(None);
    }
    let down = vb.get_unchecked("lora.down.weight")?;
    let rank = down.dim(0)?;
    if down.dims() != [rank, d_in] {
        candle_core::bail!("LoRA down weight {:?}, the layer takes {d_in} inputs", down.dims());
    }
    let up = vb.get((d_out, rank), "lora.up.weight")?;
    let alpha = vb.get_unchecked("alpha")?.to_dtype(DType::F64)?.to_scalar::<f64>()?;
    Ok(Some(LoraAdapter { down, up, scale: alpha / rank as f64 }))
}

impl Linear {
    /// W^T, contiguous: the load-time copy, or made now from the live weight of a trained one.
    fn transposed(&self) -> Result<Tensor> {
        match &self.weight_t {
            Some(t) => Ok(t.clone()),
            None => self.weight.t()?.contiguous(),
        }
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let d_out = self.weight.dim(0)?;
        profile::flops(Op::Linear, 2 * (x.elem_count() * d_out) as u64);
        profile::time(Op::Linear, || match &self.lora {
            Some(lora) => self.run(x)? + lora.forward(x)?,
            None => self.run(x),
        })
    }
}

impl Linear {
    fn run(&self, x: &Tensor) -> Result<Tensor> {
        if fast(x) {
            let x = x.contiguous()?;
            let op = crate::kernels::linear::LinearOp;
            let wt = self.transposed()?;
            return match &self.bias {
                Some(b) => x.apply_op3_no_bwd(&wt, b, &op),
                None => x.apply_op2_no_bwd(&wt, &op),
            };
        }
        if super::frozen::applies(x, &self.weight) {
            let op = super::frozen::FrozenLinear {
                weight: self.weight.clone(),
                weight_t: self.transposed()?,
                bias: self.bias.clone(),
            };
            return x.contiguous()?.apply_op1(op);
        }
        if super::linear_backward::applies(x, &self.weight) {
            let (x, op) = (x.contiguous()?, super::linear_backward::TrainedLinear);
            return match &self.bias {
                Some(b) => x.apply_op3(&self.weight, b, op),
                None => x.apply_op2(&self.weight, op),
            };
        }
        let dims = x.dims().to_vec();
        let d_in = *dims.last().unwrap_or(&0);
        let rows = x.elem_count() / d_in.max(1);
        // Under autograd (or for a trained weight) the live weight, so the product records its
        // gradient and sees its updates.
        let w = match (&self.weight_t, autograd()) {
            (Some(t), false) => t.clone(),
            _ => self.weight.t()?,
        };
        let y = x.reshape((rows, d_in))?.matmul(&w)?;
        let y = match &self.bias {
            Some(b) => y.broadcast_add(b)?,
            None => y,
        };
        let mut out = dims;
        if let Some(last) = out.last_mut() {
            *last = self.weight.dim(0)?;
        }
        y.reshape(out)
    }
}

/// `nn.LayerNorm` over the last dimension.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f32,
}

pub fn layer_norm(vb: VarBuilder, dim: usize, eps: f64) -> Result<LayerNorm> {
    Ok(LayerNorm { weight: vb.get(dim, "weight")?, bias: vb.get(dim, "bias")?, eps: eps as f32 })
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        profile::time(Op::LayerNorm, || {
            if autograd() && norm_ops::applies(x) && self.weight.dtype() == DType::F32 {
                // Training on the CPU: the fused op with its fused backward.
                let op = norm_ops::LayerNormOp { eps: self.eps as f64 };
                return x.contiguous()?.apply_op3(&self.weight, &self.bias, op);
            }
            if autograd() {
                // candle's fused layer norm has no backward: the same maths in plain ops.
                let dtype = x.dtype();
                let xf = x.to_dtype(DType::F32)?;
                let xc = xf.broadcast_sub(&xf.mean_keepdim(D::Minus1)?)?;
                let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
                let xn = xc.broadcast_div(&(var + self.eps as f64)?.sqrt()?)?;
                let w = self.weight.to_dtype(DType::F32)?;
                let b = self.bias.to_dtype(DType::F32)?;
                return xn.broadcast_mul(&w)?.broadcast_add(&b)?.to_dtype(dtype);
            }
            candle_nn::ops::layer_norm(&x.contiguous()?, &self.weight, &self.bias, self.eps)
        })
    }
}

/// `nn.GroupNorm`, optionally followed by SiLU (every resnet does norm -> SiLU).
#[derive(Debug, Clone)]
pub struct GroupNorm {
    weight: Tensor,
    bias: Tensor,
    groups: usize,
    eps: f64,
}

pub fn group_norm(vb: VarBuilder, groups: usize, channels: usize, eps: f64) -> Result<GroupNorm> {
    Ok(GroupNorm { weight: vb.get(channels, "weight")?, bias: vb.get(channels, "bias")?, groups, eps })
}

impl GroupNorm {
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.run(x, false)
    }

    /// `silu(group_norm(x))` in one pass.
    pub fn forward_silu(&self, x: &Tensor) -> Result<Tensor> {
        self.run(x, true)
    }

    fn run(&self, x: &Tensor, silu: bool) -> Result<Tensor> {
        profile::time(Op::GroupNorm, || self.run_inner(x, silu))
    }

    fn run_inner(&self, x: &Tensor, silu: bool) -> Result<Tensor> {
        if norm_ops::applies(x) && self.weight.dtype() == DType::F32 {
            let op = norm_ops::GroupNormOp { groups: self.groups, eps: self.eps, silu };
            let x = x.contiguous()?;
            // Under autograd the op records its fused backward; inference records nothing.
            return if autograd() {
                x.apply_op3(&self.weight, &self.bias, op)
            } else {
                x.apply_op3_no_bwd(&self.weight, &self.bias, &op)
            };
        }
        // Other devices: the same maths with tensor ops, statistics in F32.
        let dims = x.dims().to_vec();
        let (b, c) = (dims[0], dims[1]);
        let dtype = x.dtype();
        let xg = x.to_dtype(DType::F32)?.reshape((b, self.groups, ()))?;
        let mean = xg.mean_keepdim(D::Minus1)?;
        let xc = xg.broadcast_sub(&mean)?;
        let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
        let xn = xc.broadcast_div(&(var + self.eps)?.sqrt()?)?.reshape(dims.as_slice())?;
        let mut wshape = vec![1usize; dims.len()];
        wshape[1] = c;
        let w = self.weight.to_dtype(DType::F32)?.reshape(wshape.as_slice())?;
        let bb = self.bias.to_dtype(DType::F32)?.reshape(wshape.as_slice())?;
        let y = xn.broadcast_mul(&w)?.broadcast_add(&bb)?;
        let y = if silu { y.silu()? } else { y };
        y.to_dtype(dtype)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn fast_group_norm_matches_tensor_maths() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0.5f32, 2.0, (2, 64, 5, 3), &dev).unwrap();
        let w = Tensor::randn(1f32, 0.1, 64, &dev).unwrap();
        let bias = Tensor::randn(0f32, 0.1, 64, &dev).unwrap();
        let gn = GroupNorm { weight: w.clone(), bias: bias.clone(), groups: 32, eps: 1e-5 };
        let fast = gn.forward_silu(&x).unwrap();
        let reference =
            candle_nn::GroupNorm::new(w, bias, 64, 32, 1e-5).unwrap().forward(&x).unwrap().silu().unwrap();
        let err = (fast - reference).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(err < 1e-5, "max abs error {err}");
    }
}
