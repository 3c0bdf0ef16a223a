//! Surface normals by PCA over a neighbourhood, oriented toward a viewpoint.

use super::eigen3::smallest_eigenpair;
use super::index::SpatialIndex;
use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;

/// Normal of the plane fitted to `pts` (smallest-eigenvalue eigenvector of the covariance),
/// with the curvature-like ratio lambda_min / sum(lambda). `None` with fewer than 3 points or
/// a degenerate (collinear) neighbourhood.
pub fn plane_normal(pts: impl Iterator<Item = [f32; 3]> + Clone) -> Option<([f32; 3], f32)> {
    let (cov, n) = covariance(pts);
    if n < 3 {
        return None;
    }
    let (ev, v) = smallest_eigenpair(&cov);
    // Two vanishing eigenvalues: the neighbourhood is a line, no plane is defined. (The closed
    // form is accurate to about 1e-8 of the largest eigenvalue near repeated roots.)
    if ev[1] <= 1e-6 * ev[2].abs() {
        return None;
    }
    let sum = (ev[0].max(0.0) + ev[1] + ev[2]).max(1e-300);
    Some(([v[0] as f32, v[1] as f32, v[2] as f32], (ev[0].max(0.0) / sum) as f32))
}

/// Mean-centred covariance (divided by n) of a point set, and the point count.
pub fn covariance(pts: impl Iterator<Item = [f32; 3]> + Clone) -> (Matrix3<f64>, usize) {
    let mut mean = Vector3::zeros();
    let mut n = 0usize;
    for p in pts.clone() {
        mean += Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
        n += 1;
    }
    if n == 0 {
        return (Matrix3::zeros(), 0);
    }
    mean /= n as f64;
    let mut cov = Matrix3::zeros();
    for p in pts {
        let d = Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64) - mean;
        cov += d * d.transpose();
    }
    (cov / n as f64, n)
}

/// Estimate a unit normal per point from its `max_nn` nearest neighbours within `radius`
/// (Open3D's hybrid search), flipped to face `viewpoint`. Points whose neighbourhood defines no
/// plane get (0, 0, 1) like Open3D, then the same orientation rule.
pub fn estimate_normals(
    points: &[[f32; 3]],
    index: &SpatialIndex,
    radius: f32,
    max_nn: usize,
    viewpoint: [f32; 3],
) -> Vec<[f32; 3]> {
    points
        .par_iter()
        .map(|p| {
            let nb = index.hybrid(p, radius, max_nn);
            let n = plane_normal(nb.iter().map(|n| points[n.index as usize]))
                .map(|r| r.0)
                .unwrap_or([0.0, 0.0, 1.0]);
            orient_toward(n, *p, viewpoint)
        })
        .collect()
}

/// Flip `n` so it points from `p` toward `viewpoint` (sensors see the front of surfaces).
#[inline]
pub fn orient_toward(n: [f32; 3], p: [f32; 3], viewpoint: [f32; 3]) -> [f32; 3] {
    let d = [viewpoint[0] - p[0], viewpoint[1] - p[1], viewpoint[2] - p[2]];
    if n[0] * d[0] + n[1] * d[1] + n[2] * d[2] < 0.0 { [-n[0], -n[1], -n[2]] } else { n }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plane_normals_face_the_viewpoint() {
        // A tilted plane z = 2 + 0.5 x, seen from the origin.
        let pts: Vec<[f32; 3]> = (0..400)
            .map(|i| {
                let (x, y) = ((i % 20) as f32 * 0.02, (i / 20) as f32 * 0.02);
                [x, y, 2.0 + 0.5 * x]
            })
            .collect();
        let idx = SpatialIndex::new(&pts);
        let ns = estimate_normals(&pts, &idx, 0.1, 30, [0.0, 0.0, 0.0]);
        let expect = Vector3::new(0.5f32, 0.0, -1.0).normalize();
        for n in &ns {
            let dot = n[0] * expect[0] + n[1] * expect[1] + n[2] * expect[2];
            assert!(dot > 0.999, "{n:?}");
        }
    }

    #[test]
    fn degenerate_neighbourhoods_get_a_default() {
        assert!(plane_normal([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]].into_iter()).is_none());
        assert!(plane_normal([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]].into_iter()).is_none());
        let pts = vec![[0.0, 0.0, 1.0], [5.0, 5.0, 5.0]];
        let idx = SpatialIndex::new(&pts);
        let ns = estimate_normals(&pts, &idx, 0.1, 30, [0.0, 0.0, 0.0]);
        assert_eq!(ns[0], [0.0, 0.0, -1.0]);
    }
}
