//! Weight-free 2-D keypoints: ORB-style oriented FAST corners on an image pyramid with steered
//! BRIEF descriptors, matched between the two views and lifted to 3-D through each view's depth.
//!
//! The detector and descriptor are `imageproc`'s (image-rs, maintained, and built on the same
//! `image`, `nalgebra` and `rand` versions as the rest of gpcr): `corners::oriented_fast` and
//! `binary_descriptors::brief::brief` with caller-given test pairs. Steering is done the way ORB
//! does it: the test pattern is rotated by the keypoint's orientation, quantised to 12 degrees,
//! and each orientation bin is described with its rotated copy of one fixed pattern, so bits
//! compare across bins. The `akaze` crate (rotation and scale invariant) was the alternative; its
//! last release depends on `image` 0.23, `ndarray` 0.13 and `nshare`, unmaintained since 2021.

use super::lift::View;
use imageproc::binary_descriptors::BinaryDescriptor;
use imageproc::binary_descriptors::brief::{TestPair, brief};
use imageproc::corners::oriented_fast;
use imageproc::point::Point;
use rand::{RngExt, SeedableRng};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct KeypointParams {
    /// Corners kept over all pyramid levels (shared out by level area, as ORB does).
    pub max_keypoints: usize,
    pub levels: usize,
    /// Linear scale between pyramid levels.
    pub scale_factor: f32,
    /// Rotate the BRIEF pattern by each corner's orientation (ORB); false = upright BRIEF.
    pub steered: bool,
    /// Matches need a Hamming distance at most this (of 256 bits) ...
    pub max_hamming: u32,
    /// ... and below `ratio` times the second-best distance, and must be mutual.
    pub ratio: f32,
    /// Keypoints whose 3x3 depth spread exceeds this fraction of the depth are not lifted.
    pub depth_edge: f32,
}

impl Default for KeypointParams {
    fn default() -> Self {
        KeypointParams {
            max_keypoints: 2000,
            levels: 4,
            scale_factor: 1.25,
            steered: true,
            max_hamming: 80,
            ratio: 0.9,
            depth_edge: 0.03,
        }
    }
}

impl KeypointParams {
    /// The ranges ORB is defined in (1e12 levels or corners once aborted or hung the run). At
    /// most 20 000 corners, ten times the default: matching is quadratic in them (100 000 took
    /// 41 s on a 7-Scenes pair).
    pub fn validate(&self) -> crate::Result<()> {
        use crate::Error;
        Error::check_range("keypoints.max_keypoints", self.max_keypoints, 1, 20_000)?;
        Error::check_range("keypoints.levels", self.levels, 1, 16)?;
        Error::check_range("keypoints.scale_factor", self.scale_factor, 1.01, 4.0)?;
        Error::check_range("keypoints.max_hamming", self.max_hamming, 0, BITS as u32)?;
        Error::check_range("keypoints.ratio", self.ratio, 0.0, 1.0)?;
        Error::check_range("keypoints.depth_edge", self.depth_edge, 0.0, 1e3)
    }
}

/// One keypoint: position on the full-size image, pyramid level, 256-bit descriptor.
#[derive(Debug, Clone, Copy)]
pub struct Keypoint {
    pub u: f64,
    pub v: f64,
    pub level: usize,
    pub bits: [u128; 2],
}

const BITS: usize = 256;
const BINS: usize = 30;
/// imageproc's BRIEF patch is 31 x 31 with its centre at pattern coordinate 14 (it samples
/// `top_left + p + 1`); offsets stay within 13 so that every rotation fits the patch.
const CENTRE: f32 = 14.0;
const MAX_OFFSET: f32 = 13.0;
/// Corners closer than this to the border are dropped (BRIEF's and the orientation window's margin).
const BORDER: u32 = 18;

/// One fixed random pattern (Gaussian, sigma 6.6 px as in BRIEF), seeded: both views and every
/// run use the same bits.
fn base_pattern() -> Vec<[(f32, f32); 2]> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0x0b_1e_f0);
    let mut gauss = move || {
        // Box-Muller: two uniforms -> one standard normal.
        let (a, b): (f32, f32) = (rng.random::<f32>().max(1e-7), rng.random::<f32>());
        (-2.0 * a.ln()).sqrt() * (std::f32::consts::TAU * b).cos() * 6.6
    };
    let mut out = Vec::with_capacity(BITS);
    while out.len() < BITS {
        let p = [(gauss(), gauss()), (gauss(), gauss())];
        if p.iter().all(|&(x, y)| x.hypot(y) <= MAX_OFFSET) {
            out.push(p);
        }
    }
    out
}

/// The pattern rotated by `angle`, in imageproc's orientation convention: turning an image by
/// +90 degrees on screen (clockwise, y down) adds +90 degrees to a corner's orientation, and
/// must turn the pattern the same way, offset (x, y) -> (-y, x) in pixel coordinates.
fn rotated(base: &[[(f32, f32); 2]], angle: f32) -> Vec<TestPair> {
    let (s, c) = angle.sin_cos();
    let place = |(x, y): (f32, f32)| {
        let (xr, yr) = (x * c - y * s, x * s + y * c);
        Point::new((CENTRE + xr).round() as u32, (CENTRE + yr).round() as u32)
    };
    base.iter().map(|[a, b]| TestPair { p0: place(*a), p1: place(*b) }).collect()
}

/// Detect and describe keypoints of a view's image.
pub fn detect(view: &View, p: &KeypointParams, seed: u64) -> Vec<Keypoint> {
    let gray = image::imageops::grayscale(&view.image);
    let base = base_pattern();
    let patterns: Vec<Vec<TestPair>> = if p.steered {
        (0..BINS).map(|b| rotated(&base, b as f32 * std::f32::consts::TAU / BINS as f32)).collect()
    } else {
        vec![rotated(&base, 0.0)]
    };
    // ORB shares the corner budget out by level area: level l gets a share s^(-2l).
    let sf = p.scale_factor.max(1.01);
    let shares: Vec<f32> = (0..p.levels.max(1)).map(|l| sf.powi(-2 * l as i32)).collect();
    let total: f32 = shares.iter().sum();
    let mut out = Vec::new();
    for (level, share) in shares.iter().enumerate() {
        let scale = sf.powi(level as i32);
        let (w, h) = ((gray.width() as f32 / scale) as u32, (gray.height() as f32 / scale) as u32);
        if w < 4 * BORDER || h < 4 * BORDER {
            break;
        }
        let img = if level == 0 {
            gray.clone()
        } else {
            image::imageops::resize(&gray, w, h, image::imageops::FilterType::Triangle)
        };
        let want = ((p.max_keypoints as f32 * share / total) as usize).max(1);
        let corners = oriented_fast(&img, None, want, BORDER, Some(seed ^ level as u64));
        let mut by_bin: Vec<Vec<Point<u32>>> = vec![Vec::new(); patterns.len()];
        for c in &corners {
            let bin = if p.steered {
                let a = c.orientation.rem_euclid(std::f32::consts::TAU);
                (a / std::f32::consts::TAU * BINS as f32).round() as usize % BINS
            } else {
                0
            };
            by_bin[bin].push(Point::new(c.corner.x, c.corner.y));
        }
        for (bin, pts) in by_bin.iter().enumerate() {
            if pts.is_empty() {
                continue;
            }
            // Corners keep BORDER (> 16 px) from every edge, so BRIEF cannot refuse them.
            let Ok((descs, _)) = brief(&img, pts, BITS, Some(&patterns[bin])) else { continue };
            for d in descs {
                let q = d.position();
                out.push(Keypoint {
                    u: ((q.x as f32 + 0.5) * scale - 0.5) as f64,
                    v: ((q.y as f32 + 0.5) * scale - 0.5) as f64,
                    level,
                    bits: [d.bits[0], d.bits[1]],
                });
            }
        }
    }
    out
}

fn hamming(a: &[u128; 2], b: &[u128; 2]) -> u32 {
    (a[0] ^ b[0]).count_ones() + (a[1] ^ b[1]).count_ones()
}

/// Mutual nearest neighbours in Hamming distance that pass the ratio and distance tests:
/// (source index, target index, distance), best first.
pub fn match_keypoints(a: &[Keypoint], b: &[Keypoint], p: &KeypointParams) -> Vec<(usize, usize, u32)> {
    use rayon::prelude::*;
    if a.is_empty() || b.is_empty() {
        return vec![];
    }
    let best = |q: &[u128; 2], set: &[Keypoint]| {
        let (mut i1, mut d1, mut d2) = (0, u32::MAX, u32::MAX);
        for (i, k) in set.iter().enumerate() {
            let d = hamming(q, &k.bits);
            if d < d1 {
                (d2, d1, i1) = (d1, d, i);
            } else if d < d2 {
                d2 = d;
            }
        }
        (i1, d1, d2)
    };
    let fwd: Vec<(usize, u32, u32)> = a.par_iter().map(|k| best(&k.bits, b)).collect();
    let back: Vec<usize> = b.par_iter().map(|k| best(&k.bits, a).0).collect();
    let mut out: Vec<(usize, usize, u32)> = fwd
        .iter()
        .enumerate()
        .filter(|&(i, &(j, d1, d2))| {
            back[j] == i && d1 <= p.max_hamming && (d2 == u32::MAX || (d1 as f32) < p.ratio * d2 as f32)
        })
        .map(|(i, &(j, d1, _))| (i, j, d1))
        .collect();
    out.sort_by_key(|&(i, _, d)| (d, i));
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::Intrinsics;
    use crate::cloud::PointCloud;
    use image::RgbImage;

    /// A textured wall (random blocks), seen by a 160 x 120 camera at 2 m.
    fn view_of(img: RgbImage) -> View {
        let (w, h) = img.dimensions();
        let k =
            Intrinsics { fx: 150.0, fy: 150.0, cx: w as f64 / 2.0, cy: h as f64 / 2.0, width: w, height: h };
        let points = (0..h).flat_map(|v| (0..w).map(move |u| k.unproject(u as f64, v as f64, 2.0))).collect();
        View::new(
            &PointCloud { points, normals: None, colors: None, camera: Some(k), viewpoint: None },
            Some(&img),
        )
        .unwrap()
    }

    fn texture(w: u32, h: u32) -> RgbImage {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let blocks: Vec<u8> = (0..400).map(|_| rng.random::<u8>()).collect();
        RgbImage::from_fn(w, h, |x, y| {
            let g = blocks[((y / 8) * 20 + x / 8) as usize % 400];
            image::Rgb([g, g / 2 + 60, 255 - g])
        })
    }

    #[test]
    fn matches_survive_a_quarter_turn_when_steered() {
        let img = texture(160, 160);
        let turned = image::imageops::rotate90(&img);
        let p = KeypointParams { max_keypoints: 300, levels: 1, ..Default::default() };
        let (ka, kb) = (detect(&view_of(img), &p, 1), detect(&view_of(turned), &p, 1));
        assert!(ka.len() > 50 && kb.len() > 50, "{} {}", ka.len(), kb.len());
        let m = match_keypoints(&ka, &kb, &p);
        // rotate90 maps pixel (x, y) to (h - 1 - y, x).
        let good = m
            .iter()
            .filter(|&&(i, j, _)| {
                let (x, y) = (ka[i].u, ka[i].v);
                (kb[j].u - (159.0 - y)).abs() <= 2.0 && (kb[j].v - x).abs() <= 2.0
            })
            .count();
        assert!(good >= 20 && good * 10 >= m.len() * 8, "{good} of {} matches right", m.len());
    }

    #[test]
    fn same_image_matches_itself_deterministically() {
        let v = view_of(texture(160, 120));
        let p = KeypointParams { max_keypoints: 200, ..Default::default() };
        let (a, b) = (detect(&v, &p, 3), detect(&v, &p, 3));
        assert_eq!(a.len(), b.len());
        let m = match_keypoints(&a, &b, &p);
        assert!(m.len() * 10 >= a.len() * 9, "{} of {}", m.len(), a.len());
        assert!(m.iter().all(|&(i, j, d)| i == j && d == 0));
    }
}
