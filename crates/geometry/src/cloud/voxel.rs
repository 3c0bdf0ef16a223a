//! Voxel-grid downsampling and the automatic choice of a voxel size.

use super::PointCloud;
use super::index::SpatialIndex;
use rayon::prelude::*;
use rustc_hash::FxHashMap;

/// A downsampled cloud that remembers where its points came from.
#[derive(Debug, Clone)]
pub struct Downsampled {
    /// One point per occupied voxel: the centroid (normals averaged and renormalised,
    /// colours averaged), like Open3D's `voxel_down_sample`.
    pub cloud: PointCloud,
    /// For each downsampled point, the input point nearest to its centroid, so results can
    /// name correspondences by indices into the clouds the user gave.
    pub representative: Vec<u32>,
    /// How many input points each downsampled point stands for.
    pub counts: Vec<u32>,
}

/// Bits per axis in the packed voxel key: 21 bits x 3 = 63, enough for 2M voxels an axis.
const KEY_BITS: u32 = 21;
const KEY_MAX: i64 = (1 << KEY_BITS) - 1;

/// Packed voxel coordinates for every point, or None when the grid would exceed 2^21 cells
/// on some axis (then the caller must use a larger voxel). Every point must be at or above
/// `origin`, so truncation is the floor (and needs no libm call).
fn voxel_keys(points: &[[f32; 3]], origin: [f32; 3], voxel: f32) -> Option<Vec<u64>> {
    let inv = 1.0 / voxel as f64;
    let keys: Vec<Option<u64>> = points
        .par_iter()
        .map(|p| {
            let mut key = 0u64;
            for a in 0..3 {
                let c = (p[a] - origin[a]) as f64 * inv;
                if !(0.0..=KEY_MAX as f64).contains(&c) {
                    return None;
                }
                key = (key << KEY_BITS) | c as u64;
            }
            Some(key)
        })
        .collect();
    keys.into_iter().collect()
}

/// The smallest voxel size that keeps every axis within the packed-key range.
pub fn min_voxel_for(cloud: &PointCloud) -> f32 {
    let (lo, hi) = cloud.bounds();
    let extent = (0..3).map(|a| hi[a] - lo[a]).fold(0.0f32, f32::max);
    (extent / (KEY_MAX as f32 - 2.0)).max(f32::MIN_POSITIVE)
}

/// Voxel-grid downsampling. `voxel` must be positive and finite; it is raised to
/// [`min_voxel_for`] when the cloud is too large for the grid.
pub fn downsample(cloud: &PointCloud, voxel: f32) -> Downsampled {
    downsample_weighted(cloud, None, voxel)
}

/// Downsample an already downsampled cloud further, weighting each point by the input points
/// it stands for, so the result equals (up to the grid's origin) downsampling the original.
/// Representatives and counts refer to the original cloud.
pub fn downsample_again(d: &Downsampled, voxel: f32) -> Downsampled {
    let mut out = downsample_weighted(&d.cloud, Some(&d.counts), voxel);
    for r in &mut out.representative {
        *r = d.representative[*r as usize];
    }
    out
}

fn downsample_weighted(cloud: &PointCloud, weights: Option<&[u32]>, voxel: f32) -> Downsampled {
    let voxel = voxel.max(min_voxel_for(cloud));
    if cloud.is_empty() {
        return Downsampled {
            cloud: PointCloud { camera: cloud.camera, ..Default::default() },
            representative: vec![],
            counts: vec![],
        };
    }
    let (lo, _) = cloud.bounds();
    // Half a voxel of margin, as Open3D does, so points on the minimum face are not on a boundary.
    let origin = [lo[0] - voxel * 0.5, lo[1] - voxel * 0.5, lo[2] - voxel * 0.5];
    let keys = voxel_keys(&cloud.points, origin, voxel).expect("voxel raised to fit the key range");

    // One pass with a hash map from voxel key to output slot, slots numbered in order of first
    // occurrence (deterministic), accumulating weighted sums as it goes: no sort of the input.
    let mut slot_of: FxHashMap<u64, u32> = FxHashMap::default();
    let mut slots: Vec<u32> = Vec::with_capacity(keys.len());
    let mut acc: Vec<Sums> = Vec::new();
    let w = |i: usize| weights.map_or(1.0, |w| w[i] as f64);
    for (i, &k) in keys.iter().enumerate() {
        let next = acc.len() as u32;
        let s = *slot_of.entry(k).or_insert(next);
        if s == next {
            acc.push(Sums::default());
        }
        slots.push(s);
        let a = &mut acc[s as usize];
        let wi = w(i);
        a.weight += wi;
        add_weighted(&mut a.point, cloud.points[i].map(f64::from), wi);
        if let Some(ns) = &cloud.normals {
            add_weighted(&mut a.normal, ns[i].map(f64::from), wi);
        }
        if let Some(cs) = &cloud.colors {
            add_weighted(&mut a.color, cs[i].map(f64::from), wi);
        }
    }
    let centroids: Vec<[f32; 3]> = acc
        .iter()
        .map(|a| {
            [(a.point[0] / a.weight) as f32, (a.point[1] / a.weight) as f32, (a.point[2] / a.weight) as f32]
        })
        .collect();
    // Second pass: the input point nearest each centroid (first one on ties).
    let mut rep = vec![(f32::INFINITY, 0u32); acc.len()];
    for (i, &s) in slots.iter().enumerate() {
        let d = dist2(cloud.points[i], centroids[s as usize]);
        let r = &mut rep[s as usize];
        if d < r.0 {
            *r = (d, i as u32);
        }
    }

    let mut out = PointCloud { camera: cloud.camera, ..Default::default() };
    if let Some(ns) = &cloud.normals {
        out.normals = Some(
            acc.iter()
                .zip(&rep)
                .map(|(a, r)| {
                    let len = (a.normal[0].powi(2) + a.normal[1].powi(2) + a.normal[2].powi(2)).sqrt();
                    if len > 1e-12 {
                        [(a.normal[0] / len) as f32, (a.normal[1] / len) as f32, (a.normal[2] / len) as f32]
                    } else {
                        ns[r.1 as usize]
                    }
                })
                .collect(),
        );
    }
    if cloud.colors.is_some() {
        out.colors = Some(
            acc.iter()
                .map(|a| {
                    let c = |d: usize| (a.color[d] / a.weight).round().clamp(0.0, 255.0) as u8;
                    [c(0), c(1), c(2)]
                })
                .collect(),
        );
    }
    out.points = centroids;
    Downsampled {
        cloud: out,
        representative: rep.iter().map(|r| r.1).collect(),
        counts: acc.iter().map(|a| a.weight.round() as u32).collect(),
    }
}

#[inline]
fn add_weighted(sum: &mut [f64; 3], v: [f64; 3], w: f64) {
    for (s, x) in sum.iter_mut().zip(v) {
        *s += w * x;
    }
}

#[derive(Default, Clone, Copy)]
struct Sums {
    weight: f64,
    point: [f64; 3],
    normal: [f64; 3],
    color: [f64; 3],
}

#[inline]
fn dist2(a: [f32; 3], b: [f32; 3]) -> f32 {
    (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)
}

/// How a default voxel size was chosen, reported with results.
#[derive(Debug, Clone, Copy, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
pub struct VoxelChoice {
    pub voxel: f32,
    /// "given" or "auto".
    pub source: VoxelSource,
    /// The downsampled point count the automatic rule aimed at.
    pub target_points: usize,
}

/// Where a voxel size came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum VoxelSource {
    Given,
    Auto,
}

crate::choice_names!(VoxelSource => "voxel source");

/// Choose a voxel size from the cloud's extent and density: the "nice" size (1, 2, 2.5 or 5 x
/// 10^k) whose occupied-voxel count is closest, in ratio, to `target_points`.
///
/// Why a point budget rather than a fraction of the extent: descriptor quality depends on how
/// many points describe the surface, and run time on how many points there are; both are fixed
/// by the count, whatever the units or the sensor. For a 640x480 Kinect frame this picks 5 cm,
/// the size Open3D's tutorials and the peers use on indoor RGB-D data. A count met by curves
/// rather than surfaces (too few neighbours within the normal radius) takes the next coarser
/// size, as long as enough voxels stay occupied.
pub fn auto_voxel(cloud: &PointCloud, target_points: usize) -> VoxelChoice {
    let (lo, hi) = cloud.bounds();
    let extent = (0..3).map(|a| (hi[a] - lo[a]) as f64).fold(0.0, f64::max).max(1e-6);
    // Counting on a regular subsample is enough: at the sizes considered each voxel holds many
    // input points, so thinning the input barely changes which voxels are occupied.
    let keep = (target_points * 12).max(20_000);
    let sample = if cloud.len() > keep {
        let step = cloud.len().div_ceil(keep);
        PointCloud::from_points(cloud.points.iter().step_by(step).copied().collect())
    } else {
        PointCloud::from_points(cloud.points.clone())
    };
    let candidates = nice_sizes(extent / 4096.0, extent / 2.0);
    let target = target_points.max(1) as f64;
    // Counts fall as the voxel grows: binary search for the first size at or under the target,
    // then take whichever neighbour is closer in log ratio.
    let (mut a, mut b) = (0usize, candidates.len() - 1);
    while a < b {
        let m = (a + b) / 2;
        if occupied_voxels(&sample, candidates[m] as f32) as f64 > target { a = m + 1 } else { b = m }
    }
    let mut best = a;
    if a > 0 {
        let under = occupied_voxels(&sample, candidates[a] as f32).max(1) as f64;
        let over = occupied_voxels(&sample, candidates[a - 1] as f32).max(1) as f64;
        if (over / target).ln().abs() < (target / under).ln().abs() {
            best = a - 1;
        }
    }
    // The count can be met by curves rather than surfaces: a LiDAR sweep's file order
    // interleaves its lasers, so every 4th point keeps some rings only, and at the count's
    // voxel (0.1 m, against the whole sweep's 0.5 m) the rings left normals and FPFH too few
    // neighbours to register. Coarser until the points are surface-like, within a floor.
    let floor = target / COARSEST_FRACTION;
    while best + 1 < candidates.len()
        && !surface_like(&sample, candidates[best] as f32)
        && occupied_voxels(&sample, candidates[best + 1] as f32) as f64 >= floor
    {
        best += 1;
    }
    VoxelChoice { voxel: candidates[best] as f32, source: VoxelSource::Auto, target_points }
}

/// Neighbours a downsampled point needs, at the median, within twice the voxel (the default
/// normal radius) for the cloud to count as surfaces: a plane sampled on a grid of spacing v
/// has about 12 there, a curve about 4. Measured at each one's automatic voxel: 7-Scenes frames
/// 14-17 (every 4th point too), the whole LiDAR sweep 10 at 0.5 m, its every-4th-point rings 4
/// at 0.1 m, 7 at 0.2, 8-9 at 0.25 and 11 at 0.5.
const SURFACE_NEIGHBOURS: usize = 10;

/// The surface rule never coarsens below `target_points` / this many occupied voxels.
const COARSEST_FRACTION: f64 = 8.0;

/// Whether `sample` downsampled at `voxel` has [`SURFACE_NEIGHBOURS`] neighbours within 2
/// voxels at the median point.
fn surface_like(sample: &PointCloud, voxel: f32) -> bool {
    let d = downsample(sample, voxel);
    let points = &d.cloud.points;
    if points.len() <= SURFACE_NEIGHBOURS {
        return true;
    }
    let index = SpatialIndex::new(points);
    let mut counts: Vec<usize> = points
        .par_iter()
        .map(|q| index.hybrid(q, 2.0 * voxel, SURFACE_NEIGHBOURS + 1).len().saturating_sub(1))
        .collect();
    let mid = counts.len() / 2;
    *counts.select_nth_unstable(mid).1 >= SURFACE_NEIGHBOURS
}

/// The values 1, 2, 2.5, 5 x 10^k between `lo` and `hi`, ascending (at least one).
fn nice_sizes(lo: f64, hi: f64) -> Vec<f64> {
    let mut out = Vec::new();
    let mut p = 10f64.powf(lo.log10().floor());
    while p <= hi * 10.0 {
        for m in [1.0, 2.0, 2.5, 5.0] {
            let v = m * p;
            if v >= lo && v <= hi {
                out.push(v);
            }
        }
        p *= 10.0;
    }
    if out.is_empty() {
        out.push(hi);
    }
    out
}

fn occupied_voxels(cloud: &PointCloud, voxel: f32) -> usize {
    let voxel = voxel.max(min_voxel_for(cloud));
    let (lo, _) = cloud.bounds();
    let Some(mut keys) = voxel_keys(&cloud.points, lo, voxel) else { return cloud.len() };
    keys.par_sort_unstable();
    keys.dedup();
    keys.len()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn centroids_and_representatives() {
        let mut c = PointCloud::from_points(vec![[0.01, 0.01, 0.01], [0.03, 0.03, 0.03], [1.0, 1.0, 1.0]]);
        c.colors = Some(vec![[10, 20, 30], [30, 40, 50], [200, 200, 200]]);
        let d = downsample(&c, 0.1);
        assert_eq!(d.cloud.len(), 2);
        let first = d.cloud.points[0];
        assert!((first[0] - 0.02).abs() < 1e-6, "{first:?}");
        assert_eq!(d.cloud.colors.as_ref().unwrap()[0], [20, 30, 40]);
        assert_eq!(d.representative.len(), 2);
        assert!(d.representative.contains(&2));
    }

    #[test]
    fn downsampling_twice_weights_by_counts() {
        // Three points in one coarse cell, two of them sharing a fine cell.
        let c = PointCloud::from_points(vec![[0.001, 0.0, 0.0], [0.002, 0.0, 0.0], [0.07, 0.0, 0.0]]);
        let fine = downsample(&c, 0.01);
        assert_eq!(fine.counts, vec![2, 1]);
        let coarse = downsample_again(&fine, 0.2);
        assert_eq!(coarse.counts, vec![3]);
        let want = (0.001 + 0.002 + 0.07) / 3.0;
        assert!((coarse.cloud.points[0][0] - want).abs() < 1e-6);
        assert!(coarse.representative[0] < 3);
    }

    #[test]
    fn grid_of_points_keeps_one_per_cell() {
        // 10x10x10 lattice at 1 cm, voxel 2 cm -> 5x5x5 cells.
        let pts: Vec<[f32; 3]> = (0..1000)
            .map(|i| [(i % 10) as f32 * 0.01, ((i / 10) % 10) as f32 * 0.01, (i / 100) as f32 * 0.01])
            .collect();
        let d = downsample(&PointCloud::from_points(pts), 0.02);
        assert_eq!(d.cloud.len(), 125);
    }

    #[test]
    fn single_point_and_huge_extent_do_not_panic() {
        let d = downsample(&PointCloud::from_points(vec![[1.0, 2.0, 3.0]]), 0.05);
        assert_eq!(d.cloud.len(), 1);
        let d = downsample(&PointCloud::from_points(vec![[0.0; 3], [1e30, 0.0, 0.0]]), 1e-6);
        assert_eq!(d.cloud.len(), 2);
    }

    #[test]
    fn nice_sizes_cover_the_range() {
        let v = nice_sizes(0.003, 0.3);
        assert_eq!(v.first().copied(), Some(0.005));
        assert!(v.iter().any(|x| (x - 0.025).abs() < 1e-12) && v.iter().any(|x| (x - 0.05).abs() < 1e-12));
        assert!(v.windows(2).all(|w| w[0] < w[1]));
    }

    #[test]
    fn auto_voxel_scales_with_units() {
        let pts: Vec<[f32; 3]> =
            (0..40_000).map(|i| [(i % 200) as f32 * 0.01, (i / 200) as f32 * 0.01, 0.0]).collect();
        let metres = auto_voxel(&PointCloud::from_points(pts.clone()), 2000);
        let mm: Vec<[f32; 3]> = pts.iter().map(|p| [p[0] * 1000.0, p[1] * 1000.0, 0.0]).collect();
        let millimetres = auto_voxel(&PointCloud::from_points(mm), 2000);
        assert!((millimetres.voxel / metres.voxel - 1000.0).abs() < 1.0, "{metres:?} {millimetres:?}");
        // 2 m x 2 m plane, 2000 cells -> about 4.5 cm, rounded to 5 cm.
        assert!((metres.voxel - 0.05).abs() < 1e-6, "{metres:?}");
    }

    #[test]
    fn rings_take_a_coarser_voxel_than_their_count_asks_for() {
        // 16 circles 0.25 m apart on the ground around a sensor, points 1 cm apart along each (a
        // LiDAR's rings without the lasers between them): 214 m of curve, so 2000 occupied
        // voxels ask for 10 cm, where a point has only its own ring's neighbours within 2 voxels.
        let mut pts = Vec::new();
        for ring in 1..=16 {
            let r = ring as f32 * 0.25;
            let n = (std::f32::consts::TAU * r / 0.01) as usize;
            pts.extend((0..n).map(|k| {
                let a = k as f32 / n as f32 * std::f32::consts::TAU;
                [r * a.cos(), r * a.sin(), 0.0]
            }));
        }
        let rings = PointCloud::from_points(pts);
        assert!(!surface_like(&rings, 0.1));
        let v = auto_voxel(&rings, 2000);
        assert!(v.voxel >= 0.2 && surface_like(&rings, v.voxel), "{v:?}");
        // A surface keeps the count's choice.
        let plane: Vec<[f32; 3]> =
            (0..40_000).map(|i| [(i % 200) as f32 * 0.01, (i / 200) as f32 * 0.01, 0.0]).collect();
        assert!(surface_like(&PointCloud::from_points(plane), 0.05));
    }
}
