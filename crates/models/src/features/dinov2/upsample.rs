//! Patch features back onto the view's pixel grid, and DINOv2 as a dense backend.

use super::*;

/// Patch-grid coordinate of pixel `u` of an axis of `len` pixels when that axis was resized to
/// `patches * PATCH_SIZE` input pixels: pixel centres map onto input pixel centres, patch `p` is
/// centred on input pixel `14 p + 6.5`. Clamped to the grid (edge patches extend to the border).
pub(super) fn grid_coord(u: f64, len: u32, patches: usize) -> f64 {
    let side = (patches * PATCH_SIZE) as f64;
    let input = (u + 0.5) * side / len as f64 - 0.5;
    ((input - (PATCH_SIZE as f64 - 1.0) / 2.0) / PATCH_SIZE as f64).clamp(0.0, (patches - 1) as f64)
}

/// A feature map on a `width x height` pixel grid (cells of `stride` pixels, cell (x, y) at pixel
/// (x * stride, y * stride)), bilinear in the patch grid, each cell L2-normalised (cosine is
/// what the fusion compares; the norm of a LayerNorm output carries no information).
pub fn upsample(grid: &PatchGrid, width: u32, height: u32, stride: u32) -> FeatureMap {
    let stride = stride.max(1);
    let (mw, mh) = (width.div_ceil(stride), height.div_ceil(stride));
    let dim = grid.dim;
    let axis = |n: u32, len: u32, patches: usize| -> Vec<(usize, usize, f32)> {
        (0..n)
            .map(|i| {
                let g = grid_coord((i * stride) as f64, len, patches);
                let g0 = g.floor() as usize;
                (g0, (g0 + 1).min(patches - 1), (g - g0 as f64) as f32)
            })
            .collect()
    };
    let xs = axis(mw, width, grid.grid_w);
    let ys = axis(mh, height, grid.grid_h);
    let mut data = vec![0f32; (mw * mh) as usize * dim];
    if dim > 0 {
        data.par_chunks_mut(dim).enumerate().for_each(|(c, out)| {
            let (x0, x1, fx) = xs[c % mw as usize];
            let (y0, y1, fy) = ys[c / mw as usize];
            for (x, y, w) in [
                (x0, y0, (1.0 - fx) * (1.0 - fy)),
                (x1, y0, fx * (1.0 - fy)),
                (x0, y1, (1.0 - fx) * fy),
                (x1, y1, fx * fy),
            ] {
                out.iter_mut().zip(grid.at(x, y)).for_each(|(o, f)| *o += w * f);
            }
            let norm = out.iter().map(|v| v * v).sum::<f32>().sqrt();
            if norm > 0.0 {
                out.iter_mut().for_each(|v| *v /= norm);
            }
        });
    }
    FeatureMap {
        width: mw,
        height: mh,
        dim,
        stride: stride as f64,
        data,
        valid: vec![true; (mw * mh) as usize],
    }
}

/// DINOv2 as a dense backend: patch features of the view's image, upsampled onto the camera's
/// pixel grid (the view keeps its image on that grid) at [`CELL_STRIDE`].
impl DenseBackend for Dinov2 {
    fn feature_map(&self, view: &View, _voxel: f32, _at: &[(f64, f64)]) -> Result<FeatureMap> {
        let (w, h) = (view.camera.width, view.camera.height);
        if w == 0 || h == 0 {
            return Err(Error::invalid_argument("camera", format!("{w}x{h}"), "has no pixels"));
        }
        let grid = self.patch_features(&view.image)?;
        Ok(upsample(&grid, w, h, CELL_STRIDE))
    }
}
