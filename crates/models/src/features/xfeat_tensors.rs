//! XFeat's forward as candle tensors (what runs on a GPU): the CPU path's layers and order of
//! operations (`xfeat.rs`), from the same checked convolutions.

use super::{CELL, XfeatMaps};
use crate::error::Result;
use crate::features::cnn::{self, Conv, Planes};
use crate::features::cnn_tensors::{self as ct, DeviceConv, Placement, run};
use candle_core::Tensor;

#[derive(Debug)]
pub(super) struct XfeatTensors {
    pub(super) on: Placement,
    convs: Vec<DeviceConv>,
}

impl XfeatTensors {
    pub(super) fn new(convs: &[Conv], on: Placement) -> Result<XfeatTensors> {
        let convs = convs.iter().map(|c| DeviceConv::new(c, &on)).collect::<Result<_>>()?;
        Ok(XfeatTensors { on, convs })
    }

    /// Convolutions `from..to` in sequence, each followed by a ReLU.
    fn chain(&self, x: &Tensor, layers: std::ops::Range<usize>) -> Result<Tensor> {
        layers.into_iter().try_fold(x.clone(), |y, i| self.convs[i].forward(&y, true))
    }

    /// The normalised grayscale input `(1, H, W)` to the 1/8 maps.
    pub(super) fn dense(&self, x: Planes) -> Result<XfeatMaps> {
        let (h, w) = (x.h, x.w);
        let x = self.on.input(x.data, 1, h, w)?;
        let c = &self.convs;
        let stem = self.chain(&x, 0..4)?;
        let skip = c[4].forward(&ct::pool(&x, 4, false)?, false)?;
        let y = self.chain(&stem.add(&skip).map_err(run("skip"))?, 5..7)?;
        let x3 = self.chain(&y, 7..10)?;
        let x4 = self.chain(&x3, 10..13)?;
        let x5 = self.chain(&x4, 13..17)?;
        let (_, _, rows, cols) = x3.dims4().map_err(run("shape"))?;
        let mut f = x3;
        for coarse in [&x4, &x5] {
            let up = coarse.upsample_bilinear2d(rows, cols, false).map_err(run("upsample"))?;
            f = f.add(&up).map_err(run("fusion"))?;
        }
        let feats = c[19].forward(&self.chain(&f, 17..19)?, false)?;
        let heat = c[22].forward(&self.chain(&feats, 20..22)?, false)?;
        let reliability =
            ct::to_host(&heat, &self.on, "XFeat reliability")?.into_iter().map(cnn::sigmoid).collect();
        let keypoints = c[26].forward(&self.chain(&unshuffle(&x, CELL)?, 23..26)?, false)?;
        Ok(XfeatMaps {
            rows,
            cols,
            descriptors: ct::to_host(&ct::normalise_channels(&feats)?, &self.on, "XFeat descriptors")?,
            reliability,
            keypoint_logits: ct::to_host(&keypoints, &self.on, "XFeat keypoint logits")?,
        })
    }
}

/// `(1, 1, H, W)` -> `(1, s * s, H / s, W / s)`: channel `ky * s + kx` holds pixel (kx, ky) of
/// each cell (as `xfeat::unshuffle`).
fn unshuffle(x: &Tensor, s: usize) -> Result<Tensor> {
    let f = || -> candle_core::Result<Tensor> {
        let (_, _, h, w) = x.dims4()?;
        let (ny, nx) = (h / s, w / s);
        x.reshape((ny, s, nx, s))?.permute((1, 3, 0, 2))?.contiguous()?.reshape((1, s * s, ny, nx))
    };
    f().map_err(run("unshuffle"))
}
