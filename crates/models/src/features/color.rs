//! The weight-free `color` backend: a dense map of local colour statistics over a 3-D
//! neighbourhood seen through the image, normalised against exposure and white balance.
//!
//! For a cell, the neighbourhood is every pixel in a disk whose back-projected point lies
//! within `radius` (metres) of the cell's own point: the disk's size in pixels follows the depth,
//! so both views describe the same physical patch, and pixels across a depth edge (another
//! surface) are left out. The patch is cut into equal-area shells by 3-D distance (rotation
//! invariant, like a spin image), and each shell gets
//!   - a soft histogram of intensity z-scores (intensity minus the patch mean over its standard
//!     deviation: invariant to gain and offset, i.e. to exposure), square-rooted (Hellinger);
//!   - the mean log-chromaticity ln(R/G), ln(B/G) relative to the view's mean (grey world:
//!     invariant to a per-view colour gain, i.e. white balance).
//!
//! Then the patch contrast and brightness relative to the view's (log ratios) and its mean
//! chromaticity.

use super::FusionOptions;
use super::dense::DenseBackend;
use super::lift::{FeatureMap, View, cells_read};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ColorParams {
    /// Neighbourhood radius as a factor of the voxel size.
    pub radius_factor: f32,
    /// Image pixels between map cells.
    pub stride: u32,
    pub shells: usize,
    pub intensity_bins: usize,
    /// Samples across the disk's radius (the sampling step adapts to the disk's size).
    pub samples_per_radius: f32,
    /// Weight of the chromaticity entries against the histogram entries.
    pub chroma_scale: f32,
}

impl Default for ColorParams {
    fn default() -> Self {
        ColorParams {
            radius_factor: 3.0,
            stride: 4,
            shells: 4,
            intensity_bins: 8,
            samples_per_radius: 8.0,
            chroma_scale: 2.0,
        }
    }
}

impl ColorParams {
    /// The ranges in which the descriptor is defined and its size stays small (at most 548
    /// entries a cell): no shells or no bins left nothing to index; 1e12 of either, an
    /// allocation no machine makes.
    pub fn validate(&self) -> crate::Result<()> {
        use crate::Error;
        Error::check_positive("color.radius_factor", self.radius_factor, 1e3)?;
        Error::check_range("color.shells", self.shells, 1, 16)?;
        Error::check_range("color.intensity_bins", self.intensity_bins, 1, 32)?;
        Error::check_range("color.samples_per_radius", self.samples_per_radius, 1.0, 64.0)?;
        Error::check_range("color.chroma_scale", self.chroma_scale, 0.0, 1e3)
    }

    pub fn dim(&self) -> usize {
        self.shells * (self.intensity_bins + 2) + 4
    }
}

/// Per-pixel intensity and grey-world log-chromaticity of a view.
struct Pixels {
    intensity: Vec<f32>,
    chroma: Vec<[f32; 2]>,
    mean_intensity: f32,
    std_intensity: f32,
}

fn pixels(view: &View) -> Pixels {
    let px: Vec<(f32, [f32; 2])> = view
        .image
        .pixels()
        .map(|p| {
            let [r, g, b] = p.0.map(|c| c as f32);
            let i = 0.299 * r + 0.587 * g + 0.114 * b;
            (i, [((r + 1.0) / (g + 1.0)).ln(), ((b + 1.0) / (g + 1.0)).ln()])
        })
        .collect();
    // View statistics over the pixels the camera measured (holes carry no colour of their own).
    let seen: Vec<usize> = (0..px.len()).filter(|&i| view.depth.depth[i].is_finite()).collect();
    let n = seen.len().max(1) as f32;
    let mean_i = seen.iter().map(|&i| px[i].0).sum::<f32>() / n;
    let var_i = seen.iter().map(|&i| (px[i].0 - mean_i).powi(2)).sum::<f32>() / n;
    let mean_c = [0, 1].map(|k| seen.iter().map(|&i| px[i].1[k]).sum::<f32>() / n);
    Pixels {
        intensity: px.iter().map(|p| p.0).collect(),
        chroma: px.iter().map(|p| [p.1[0] - mean_c[0], p.1[1] - mean_c[1]]).collect(),
        mean_intensity: mean_i,
        std_intensity: var_i.sqrt(),
    }
}

/// Intensity noise floor (8-bit units) in the z-score: flat patches do not turn sensor noise
/// into strong histogram peaks.
const NOISE: f32 = 4.0;
/// Fewer neighbourhood samples than this: no descriptor.
const MIN_SAMPLES: usize = 16;

/// The backend: colour statistics of the cells the lifting reads.
pub struct ColorBackend(pub ColorParams);

impl DenseBackend for ColorBackend {
    fn feature_map(&self, view: &View, voxel: f32, at: &[(f64, f64)]) -> crate::error::Result<FeatureMap> {
        Ok(feature_map(view, voxel, &self.0, Some(at)))
    }
}

/// The table's constructor (`backends.rs`): the request's colour parameters.
pub fn dense_backend(o: &FusionOptions) -> Box<dyn DenseBackend> {
    Box::new(ColorBackend(o.color.clone()))
}

/// The dense colour descriptor map of a view; `voxel` sets the neighbourhood radius. With `at`
/// (the pixels the map will be sampled at) only the cells those samples read are described, the
/// others left invalid: a registration samples a few thousand points, a fraction of the cells,
/// and every cell costs a few hundred depth-checked pixels.
pub fn feature_map(view: &View, voxel: f32, p: &ColorParams, at: Option<&[(f64, f64)]>) -> FeatureMap {
    let px = pixels(view);
    let (w, h) = (view.camera.width, view.camera.height);
    let stride = p.stride.max(1);
    let (mw, mh) = (w.div_ceil(stride), h.div_ceil(stride));
    let dim = p.dim();
    let radius = voxel * p.radius_factor;
    let wanted = at.map(|at| cells_read(mw, mh, stride as f64, at));
    let cells: Vec<Option<Vec<f32>>> = (0..mw * mh)
        .into_par_iter()
        .map(|c| {
            let skip = wanted.as_ref().is_some_and(|w| !w[c as usize]);
            if skip { None } else { describe(view, &px, (c % mw) * stride, (c / mw) * stride, radius, p) }
        })
        .collect();
    let valid: Vec<bool> = cells.iter().map(Option::is_some).collect();
    let data = cells.into_iter().flat_map(|c| c.unwrap_or_else(|| vec![0.0; dim])).collect();
    FeatureMap { width: mw, height: mh, dim, stride: stride as f64, data, valid }
}

fn describe(view: &View, px: &Pixels, u: u32, v: u32, radius: f32, p: &ColorParams) -> Option<Vec<f32>> {
    let k = &view.camera;
    let (w, h) = (k.width as i64, k.height as i64);
    let z = view.depth.at(u, v);
    if !z.is_finite() {
        return None;
    }
    let centre = k.unproject(u as f64, v as f64, z as f64);
    let rp = (radius as f64 * k.fx / z as f64).max(1.0);
    let step = (rp / p.samples_per_radius as f64).max(1.0);
    let n = (rp / step).floor() as i64;
    // (shell, intensity, chroma) of every sample inside the 3-D ball.
    let mut samples: Vec<(usize, f32, [f32; 2])> = Vec::with_capacity(((2 * n + 1) * (2 * n + 1)) as usize);
    let r2 = radius * radius;
    for j in -n..=n {
        for i in -n..=n {
            let (x, y) =
                ((u as f64 + i as f64 * step).round() as i64, (v as f64 + j as f64 * step).round() as i64);
            if x < 0 || y < 0 || x >= w || y >= h {
                continue;
            }
            let idx = (y * w + x) as usize;
            let zq = view.depth.depth[idx];
            if !zq.is_finite() {
                continue;
            }
            let q = k.unproject(x as f64, y as f64, zq as f64);
            let d2 = (q[0] - centre[0]).powi(2) + (q[1] - centre[1]).powi(2) + (q[2] - centre[2]).powi(2);
            if d2 > r2 {
                continue;
            }
            // Equal-area shells: the shell index follows the squared distance.
            let shell = ((d2 / r2) * p.shells as f32) as usize;
            samples.push((shell.min(p.shells - 1), px.intensity[idx], px.chroma[idx]));
        }
    }
    if samples.len() < MIN_SAMPLES {
        return None;
    }
    let ns = samples.len() as f32;
    let mean = samples.iter().map(|s| s.1).sum::<f32>() / ns;
    let sd = (samples.iter().map(|s| (s.1 - mean).powi(2)).sum::<f32>() / ns).sqrt();
    let bins = p.intensity_bins;
    let per_shell = bins + 2;
    let mut out = vec![0f32; p.dim()];
    let mut counts = vec![0f32; p.shells];
    let mut chroma = [0f32; 2];
    for &(shell, i, c) in &samples {
        // Soft binning of the z-score over [-2, 2].
        let zs = ((i - mean) / (sd + NOISE)).clamp(-2.0, 2.0);
        let x = (zs + 2.0) / 4.0 * (bins - 1) as f32;
        let b0 = x.floor() as usize;
        let f = x - b0 as f32;
        let base = shell * per_shell;
        out[base + b0] += 1.0 - f;
        if b0 + 1 < bins {
            out[base + b0 + 1] += f;
        }
        out[base + bins] += c[0];
        out[base + bins + 1] += c[1];
        counts[shell] += 1.0;
        chroma[0] += c[0];
        chroma[1] += c[1];
    }
    for (s, &n) in counts.iter().enumerate() {
        let base = s * per_shell;
        if n == 0.0 {
            continue;
        }
        out[base..base + bins].iter_mut().for_each(|x| *x = (*x / n).sqrt());
        out[base + bins] *= p.chroma_scale / n;
        out[base + bins + 1] *= p.chroma_scale / n;
    }
    let tail = p.shells * per_shell;
    out[tail] = ((sd + NOISE) / (px.std_intensity + NOISE)).ln() * 0.5;
    out[tail + 1] = ((mean + 8.0) / (px.mean_intensity + 8.0)).ln() * 0.5;
    out[tail + 2] = chroma[0] / ns * p.chroma_scale;
    out[tail + 3] = chroma[1] / ns * p.chroma_scale;
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::Intrinsics;
    use crate::cloud::PointCloud;
    use image::RgbImage;

    /// A flat wall at depth `z` with a pattern fixed on the wall (metres), seen by one camera,
    /// with an exposure gain and a colour cast applied to the image.
    fn wall_view(z: f64, gain: f32, cast: [f32; 3]) -> View {
        let k = Intrinsics { fx: 120.0, fy: 120.0, cx: 79.5, cy: 59.5, width: 160, height: 120 };
        let points: Vec<[f32; 3]> =
            (0..120).flat_map(|v| (0..160).map(move |u| k.unproject(u as f64, v as f64, z))).collect();
        let img = RgbImage::from_fn(160, 120, |u, v| {
            let p = k.unproject(u as f64, v as f64, z);
            let stripe = ((p[0] * 12.0).floor() as i32 + (p[1] * 7.0).floor() as i32).rem_euclid(3);
            let base = [[200.0, 60.0, 40.0], [40.0, 160.0, 60.0], [90.0, 90.0, 200.0]][stripe as usize];
            image::Rgb([0, 1, 2].map(|c| (base[c] * gain * cast[c]).clamp(0.0, 255.0) as u8))
        });
        View::new(
            &PointCloud { points, normals: None, colors: None, camera: Some(k), viewpoint: None },
            Some(&img),
        )
        .unwrap()
    }

    fn at(map: &FeatureMap, view: &View, p: [f32; 3]) -> Vec<f32> {
        let (u, v) = view.visible_pixel(p, 0.05).unwrap();
        let mut row = vec![0.0; map.dim];
        assert!(map.sample(u, v, &mut row));
        row
    }

    fn dist(a: &[f32], b: &[f32]) -> f32 {
        a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f32>().sqrt()
    }

    #[test]
    fn same_patch_matches_across_exposure_colour_cast_and_distance() {
        let p = ColorParams::default();
        let near = wall_view(1.5, 1.0, [1.0, 1.0, 1.0]);
        let far = wall_view(2.0, 0.7, [1.1, 1.0, 0.85]);
        let (mn, mf) = (feature_map(&near, 0.05, &p, None), feature_map(&far, 0.05, &p, None));
        assert_eq!(mn.dim, p.dim());
        let here = [0.05f32, -0.04];
        let there = [-0.21f32, 0.13];
        let a = at(&mn, &near, [here[0], here[1], 1.5]);
        let b = at(&mf, &far, [here[0], here[1], 2.0]);
        let c = at(&mf, &far, [there[0], there[1], 2.0]);
        assert!(dist(&a, &b) < 0.6 * dist(&a, &c), "same {} other {}", dist(&a, &b), dist(&a, &c));
    }

    #[test]
    fn a_map_told_where_it_is_sampled_gives_the_same_samples_and_skips_the_rest() {
        let p = ColorParams::default();
        let view = wall_view(1.5, 1.0, [1.0, 1.0, 1.0]);
        let at = [(40.3, 30.7), (41.0, 30.0), (100.5, 77.25)];
        let (full, some) = (feature_map(&view, 0.05, &p, None), feature_map(&view, 0.05, &p, Some(&at)));
        for &(u, v) in &at {
            let (mut a, mut b) = (vec![0.0; p.dim()], vec![0.0; p.dim()]);
            assert!(full.sample(u, v, &mut a) && some.sample(u, v, &mut b));
            assert_eq!(a, b, "sample at ({u}, {v})");
        }
        let described = some.valid.iter().filter(|v| **v).count();
        assert!((1..=12).contains(&described), "{described} of {} cells described", some.valid.len());
        assert!(full.valid.iter().filter(|v| **v).count() > 1000);
    }
}
