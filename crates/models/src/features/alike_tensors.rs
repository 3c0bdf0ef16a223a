//! ALIKE's forward as candle tensors (what runs on a GPU): the CPU path's network and order of
//! operations (`alike.rs`), with the head evaluated on the grid's pixels only (it is per pixel).

use super::{Alike, DenseMaps};
use crate::error::Result;
use crate::features::cnn::{self, Conv, Planes};
use crate::features::cnn_tensors::{self as ct, DeviceConv, Placement, run};
use candle_core::Tensor;

#[derive(Debug)]
pub(super) struct AlikeTensors {
    pub(super) on: Placement,
    block1: (DeviceConv, DeviceConv),
    /// Each basic block's conv1, conv2 and 1x1 skip.
    blocks: [[DeviceConv; 3]; 3],
    aggregate: [DeviceConv; 4],
    head1: Option<DeviceConv>,
    head2: DeviceConv,
    dim: usize,
}

impl AlikeTensors {
    pub(super) fn new(a: &Alike, on: Placement) -> Result<AlikeTensors> {
        let c = |conv: &Conv| DeviceConv::new(conv, &on);
        let basic =
            |b: &super::Basic| -> Result<[DeviceConv; 3]> { Ok([c(&b.conv1)?, c(&b.conv2)?, c(&b.skip)?]) };
        let [b2, b3, b4] = &a.blocks;
        let [g1, g2, g3, g4] = &a.aggregate;
        Ok(AlikeTensors {
            block1: (c(&a.block1.0)?, c(&a.block1.1)?),
            blocks: [basic(b2)?, basic(b3)?, basic(b4)?],
            aggregate: [c(g1)?, c(g2)?, c(g3)?, c(g4)?],
            head1: a.head1.as_ref().map(c).transpose()?,
            head2: c(&a.head2)?,
            dim: a.config.dim,
            on,
        })
    }

    fn basic(&self, i: usize, x: &Tensor) -> Result<Tensor> {
        let [c1, c2, skip] = &self.blocks[i];
        let y = c2.forward(&c1.forward(x, true)?, false)?;
        y.add(&skip.forward(x, false)?).and_then(|y| y.relu()).map_err(run("basic block"))
    }

    /// The padded RGB input `x` (3 channels) to descriptors and scores on the `ys x xs` pixels.
    pub(super) fn dense(&self, x: Planes, ys: &[usize], xs: &[usize]) -> Result<DenseMaps> {
        let (hp, wp) = (x.h, x.w);
        let x = self.on.input(x.data, 3, hp, wp)?;
        let x1 = self.block1.1.forward(&self.block1.0.forward(&x, true)?, true)?;
        let x2 = self.basic(0, &ct::pool(&x1, 2, true)?)?;
        let x3 = self.basic(1, &ct::pool(&x2, 4, true)?)?;
        let x4 = self.basic(2, &ct::pool(&x3, 4, true)?)?;
        let (rows, cols) = (self.on.indices(ys)?, self.on.indices(xs)?);
        let grid = |t: &Tensor| t.index_select(&rows, 2)?.index_select(&cols, 3);
        let mut parts = vec![self.aggregate[0].forward(&grid(&x1).map_err(run("grid"))?, true)?];
        for (conv, level) in self.aggregate[1..].iter().zip([&x2, &x3, &x4]) {
            // Upsampled to the padded input (align corners), then read on the grid.
            let up = conv
                .forward(level, true)?
                .upsample_bilinear2d(hp, wp, true)
                .and_then(|u| grid(&u))
                .map_err(run("upsample"))?;
            parts.push(up);
        }
        let cat = Tensor::cat(&parts, 1).map_err(run("concat"))?;
        let feats = match &self.head1 {
            Some(h1) => h1.forward(&cat, true)?,
            None => cat,
        };
        let out = self.head2.forward(&feats, false)?;
        let dim = self.dim;
        let desc = ct::normalise_channels(&out.narrow(1, 0, dim).map_err(run("head"))?)?;
        let score = out.narrow(1, dim, 1).map_err(run("head"))?;
        let scores = ct::to_host(&score, &self.on, "ALIKE scores")?.into_iter().map(cnn::sigmoid).collect();
        Ok(DenseMaps {
            dim,
            rows: ys.len(),
            cols: xs.len(),
            descriptors: ct::to_host(&desc, &self.on, "ALIKE descriptors")?,
            scores,
        })
    }
}
