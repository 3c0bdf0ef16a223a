//! Fast Point Feature Histograms (Rusu et al. 2009) in Open3D's formulation, so descriptors and
//! the radii that go with them behave exactly like the reference pipeline's:
//! - pair features (alpha-like angle, phi, theta, distance) with the "smaller angle is the
//!   source" swap, bins of 11 per angle, clamped;
//! - SPFH over the neighbours (the point itself skipped), each adding 100 / (k - 1);
//! - FPFH = neighbours' SPFH weighted by 1 / squared distance, each 11-bin block rescaled to sum
//!   to 100, plus the point's own SPFH.

use crate::cloud::index::{Neighbour, SpatialIndex};
use nalgebra::Vector3;
use rayon::prelude::*;

pub const FPFH_DIM: usize = 33;
pub type Fpfh = [f32; FPFH_DIM];

/// (theta-like atan2 angle, v.n2, signed cos of the angle to the line, distance).
fn pair_features(p1: Vector3<f64>, n1: Vector3<f64>, p2: Vector3<f64>, n2: Vector3<f64>) -> [f64; 4] {
    let mut d = p2 - p1;
    let dist = d.norm();
    if dist == 0.0 {
        return [0.0; 4];
    }
    let (mut a, mut b) = (n1, n2);
    let c1 = n1.dot(&d) / dist;
    let c2 = n2.dot(&d) / dist;
    // Take as "source" the point whose normal makes the smaller angle with the connecting line.
    // Open3D compares acos(|c1|) > acos(|c2|); acos falls monotonically on [0, 1], so this is
    // |c1| < |c2| (and, like acos's NaN, never true when rounding pushed a cosine past 1).
    let (a1, a2) = (c1.abs(), c2.abs());
    let f2 = if a1 < a2 && a2 <= 1.0 {
        std::mem::swap(&mut a, &mut b);
        d = -d;
        -c2
    } else {
        c1
    };
    let v = d.cross(&a);
    let vn = v.norm();
    if vn == 0.0 {
        return [0.0; 4];
    }
    let v = v / vn;
    let w = a.cross(&v);
    [w.dot(&b).atan2(a.dot(&b)), v.dot(&b), f2, dist]
}

#[inline]
fn bin(x: f64) -> usize {
    (x.floor() as i64).clamp(0, 10) as usize
}

fn v3(p: [f32; 3]) -> Vector3<f64> {
    Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64)
}

/// Simplified point feature histogram of point `i` over its neighbours (itself excluded).
fn spfh(points: &[[f32; 3]], normals: &[[f32; 3]], i: usize, nb: &[Neighbour]) -> [f64; FPFH_DIM] {
    let mut h = [0.0f64; FPFH_DIM];
    if nb.is_empty() {
        return h;
    }
    let incr = 100.0 / nb.len() as f64;
    let (p, n) = (v3(points[i]), v3(normals[i]));
    for k in nb {
        let j = k.index as usize;
        let f = pair_features(p, n, v3(points[j]), v3(normals[j]));
        h[bin(11.0 * (f[0] + std::f64::consts::PI) / (2.0 * std::f64::consts::PI))] += incr;
        h[11 + bin(11.0 * (f[1] + 1.0) * 0.5)] += incr;
        h[22 + bin(11.0 * (f[2] + 1.0) * 0.5)] += incr;
    }
    h
}

/// FPFH of every point, neighbourhoods by hybrid search (`max_nn` nearest within `radius`).
/// Points without neighbours get an all-zero descriptor.
pub fn compute_fpfh(
    points: &[[f32; 3]],
    normals: &[[f32; 3]],
    index: &SpatialIndex,
    radius: f32,
    max_nn: usize,
) -> Vec<Fpfh> {
    assert_eq!(points.len(), normals.len(), "one normal per point");
    // One search per point serves both passes (the SPFH of i and the FPFH sum around i).
    // The neighbour lists exclude the point itself, in an order that does not matter for sums.
    let neighbours: Vec<Vec<Neighbour>> = points
        .par_iter()
        .enumerate()
        .map(|(i, p)| index.hybrid_others(p, i as u32, radius, max_nn))
        .collect();
    let spfhs: Vec<[f64; FPFH_DIM]> =
        (0..points.len()).into_par_iter().map(|i| spfh(points, normals, i, &neighbours[i])).collect();
    (0..points.len())
        .into_par_iter()
        .map(|i| {
            let nb = &neighbours[i];
            let mut f = [0.0f64; FPFH_DIM];
            if !nb.is_empty() {
                let mut sum = [0.0f64; 3];
                for k in nb {
                    let d2 = k.dist2 as f64;
                    if d2 == 0.0 {
                        continue;
                    }
                    let s = &spfhs[k.index as usize];
                    for j in 0..FPFH_DIM {
                        let val = s[j] / d2;
                        sum[j / 11] += val;
                        f[j] += val;
                    }
                }
                for s in &mut sum {
                    if *s != 0.0 {
                        *s = 100.0 / *s;
                    }
                }
                for j in 0..FPFH_DIM {
                    f[j] = f[j] * sum[j / 11] + spfhs[i][j];
                }
            }
            let mut out = [0.0f32; FPFH_DIM];
            for j in 0..FPFH_DIM {
                out[j] = f[j] as f32;
            }
            out
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pair_features_of_perpendicular_normals() {
        let f = pair_features(
            Vector3::new(0.0, 0.0, 0.0),
            Vector3::new(0.0, 0.0, 1.0),
            Vector3::new(1.0, 0.0, 0.0),
            Vector3::new(0.6, 0.0, 0.8),
        );
        assert!((f[3] - 1.0).abs() < 1e-12);
        // n2 makes the smaller angle with the line (53 vs 90 degrees): the pair is swapped.
        assert!((f[2] + 0.6).abs() < 1e-12, "{f:?}");
        assert!(f[1].abs() < 1e-12, "{f:?}");
    }

    #[test]
    fn flat_plane_histograms_are_normalised() {
        let pts: Vec<[f32; 3]> = (0..900)
            .map(|i| [(i % 30) as f32 * 0.01 + (i / 30) as f32 * 1e-4, (i / 30) as f32 * 0.01, 1.0])
            .collect();
        let normals = vec![[0.0, 0.0, -1.0]; pts.len()];
        let idx = SpatialIndex::new(&pts);
        let f = compute_fpfh(&pts, &normals, &idx, 0.05, 100);
        // Each block of an interior point sums to 100 (FPFH part) + 100 (own SPFH).
        let centre = &f[15 * 30 + 15];
        for b in 0..3 {
            let s: f32 = centre[b * 11..(b + 1) * 11].iter().sum();
            assert!((s - 200.0).abs() < 1e-2, "block {b} sums to {s}");
        }
        // On a plane all normals are parallel: phi and theta land in the middle bins.
        assert!(centre[11 + 5] > 150.0 && centre[22 + 5] > 150.0, "{centre:?}");
    }
}

/// Parity with Open3D 0.20 on a real Kinect crop (fixture made by `bench/make_fpfh_fixture.py`):
/// same points and normals in, descriptors must agree to 1e-4 (f32 output of f64 sums).
#[cfg(test)]
mod open3d_parity {
    use super::*;

    type Fixture = (Vec<[f32; 3]>, Vec<[f32; 3]>, Vec<Vec<f64>>, serde_json::Value);

    fn fixture() -> Fixture {
        let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/fixtures/fpfh/");
        let ply = std::fs::read_to_string(format!("{dir}cloud.ply")).unwrap();
        let body = ply.split("end_header").nth(1).unwrap();
        let (mut pts, mut nrm) = (Vec::new(), Vec::new());
        for line in body.lines().filter(|l| !l.trim().is_empty()) {
            let v: Vec<f32> = line.split_whitespace().map(|t| t.parse().unwrap()).collect();
            pts.push([v[0], v[1], v[2]]);
            nrm.push([v[3], v[4], v[5]]);
        }
        let csv = std::fs::read_to_string(format!("{dir}fpfh.csv")).unwrap();
        let rows: Vec<Vec<f64>> = csv
            .lines()
            .filter(|l| !l.trim().is_empty() && !l.starts_with('#'))
            .map(|l| l.split(',').map(|t| t.trim().parse().unwrap()).collect())
            .collect();
        let params: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(format!("{dir}params.json")).unwrap()).unwrap();
        (pts, nrm, rows, params)
    }

    #[test]
    fn matches_open3d_fpfh() {
        let (pts, nrm, want, params) = fixture();
        assert_eq!(pts.len(), params["points"].as_u64().unwrap() as usize);
        assert_eq!(want.len(), pts.len());
        let idx = SpatialIndex::new(&pts);
        let radius = params["fpfh_radius"].as_f64().unwrap() as f32;
        let max_nn = params["fpfh_max_nn"].as_u64().unwrap() as usize;
        let got = compute_fpfh(&pts, &nrm, &idx, radius, max_nn);
        let mut worst = 0.0f64;
        for (g, w) in got.iter().zip(&want) {
            assert_eq!(w.len(), FPFH_DIM);
            for j in 0..FPFH_DIM {
                worst = worst.max((g[j] as f64 - w[j]).abs());
            }
        }
        assert!(worst < 1e-4, "max abs difference to Open3D: {worst}");
    }
}
