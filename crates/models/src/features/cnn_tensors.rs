//! The pieces of the two small convolutional feature nets (ALIKE, XFeat) as candle tensors on a
//! device: what runs them on a GPU. The CPU keeps `cnn.rs`'s kernels (faster there, see its
//! note); these are the same operations in the same order, from the same folded weights, so the
//! two paths agree to f32 rounding (tests/learned_parity.rs runs both against PyTorch).

use super::cnn::Conv;
use crate::error::{Error, Result};
use candle_core::{DType, Device, Tensor};

/// Where a network's tensors live and in which precision.
#[derive(Debug, Clone)]
pub struct Placement {
    pub device: Device,
    pub dtype: DType,
}

impl Placement {
    pub fn new(device: &Device, dtype: DType) -> Result<Placement> {
        crate::device::check_precision(device, dtype)?;
        Ok(Placement { device: device.clone(), dtype })
    }

    /// A `(1, c, h, w)` input from channel-major f32 data.
    pub fn input(&self, data: Vec<f32>, c: usize, h: usize, w: usize) -> Result<Tensor> {
        Tensor::from_vec(data, (1, c, h, w), &Device::Cpu)
            .and_then(|t| t.to_device(&self.device)?.to_dtype(self.dtype))
            .map_err(run("input"))
    }

    /// Row / column indices as a device tensor (for `index_select`).
    pub fn indices(&self, at: &[usize]) -> Result<Tensor> {
        let v: Vec<u32> = at.iter().map(|&i| i as u32).collect();
        Tensor::from_vec(v, at.len(), &self.device).map_err(run("indices"))
    }
}

/// An error from a candle op inside a feature net's forward.
pub fn run(what: &'static str) -> impl Fn(candle_core::Error) -> Error {
    move |e| Error::internal(format!("feature net on the device ({what}): {e}"))
}

/// A [`Conv`] (bias and any folded batch norm included) as device tensors.
#[derive(Debug, Clone)]
pub struct DeviceConv {
    weight: Tensor,
    /// `(1, c_out, 1, 1)`, broadcast over the map.
    bias: Tensor,
    stride: usize,
    pad: usize,
}

impl DeviceConv {
    pub fn new(c: &Conv, on: &Placement) -> Result<DeviceConv> {
        let put = |v: &[f32], shape: &[usize]| {
            Tensor::from_vec(v.to_vec(), shape, &Device::Cpu)
                .and_then(|t| t.to_device(&on.device)?.to_dtype(on.dtype))
                .map_err(run("weights"))
        };
        Ok(DeviceConv {
            weight: put(&c.weight, &[c.c_out, c.c_in, c.k, c.k])?,
            bias: put(&c.bias, &[1, c.c_out, 1, 1])?,
            stride: c.stride,
            pad: c.pad,
        })
    }

    pub fn forward(&self, x: &Tensor, relu: bool) -> Result<Tensor> {
        let y = x
            .conv2d(&self.weight, self.pad, self.stride, 1, 1)
            .and_then(|y| y.broadcast_add(&self.bias))
            .map_err(run("conv"))?;
        if relu { y.relu().map_err(run("relu")) } else { Ok(y) }
    }
}

/// `k x k` pooling with stride `k`, max or mean (as `cnn::pool`).
pub fn pool(x: &Tensor, k: usize, max: bool) -> Result<Tensor> {
    if max { x.max_pool2d(k) } else { x.avg_pool2d(k) }.map_err(run("pool"))
}

/// Unit L2 norm over the channels of `(1, c, h, w)`, as `F.normalize(p=2, dim=1)`, in f32.
pub fn normalise_channels(x: &Tensor) -> Result<Tensor> {
    let f = || -> candle_core::Result<Tensor> {
        let x = x.to_dtype(DType::F32)?;
        let norm = x.sqr()?.sum_keepdim(1)?.sqrt()?.clamp(1e-12f32, f32::INFINITY)?;
        x.broadcast_div(&norm)
    };
    f().map_err(run("normalise"))
}

/// A net's output, checked to be on its device, as f32 values on the host, row-major.
pub fn to_host(x: &Tensor, on: &Placement, what: &str) -> Result<Vec<f32>> {
    crate::device::ensure_on(x, &on.device, what)?;
    x.to_dtype(DType::F32)
        .and_then(|t| t.to_device(&Device::Cpu)?.flatten_all()?.to_vec1::<f32>())
        .map_err(run("download"))
}
