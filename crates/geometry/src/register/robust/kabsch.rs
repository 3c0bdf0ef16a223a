//! Weighted least-squares rigid fit (Umeyama without scale) and the small geometric helpers the
//! estimators share: f64 conversion, residuals, inlier sets and degeneracy tests.

use crate::register::Transform;
use nalgebra::{Matrix3, Vector3};

pub(crate) type V3 = Vector3<f64>;

/// Relative threshold on the scatter matrix's second invariant (see [`is_collinear`]).
/// It corresponds to a spread across the best-fit line of about 1e-5 of the spread along it:
/// far below anything a real scan produces, far above f32 rounding of exactly collinear input.
const COLLINEAR_EPS: f64 = 1e-10;

/// Convert the f32 input once; every estimator works in f64 from here on.
pub(crate) fn to_f64(p: &[[f32; 3]]) -> Vec<V3> {
    p.iter().map(|q| V3::new(q[0] as f64, q[1] as f64, q[2] as f64)).collect()
}

/// Pack a rotation and translation into the homogeneous 4x4 the rest of gpcr uses.
pub(crate) fn to_transform(r: &Matrix3<f64>, t: &V3) -> Transform {
    let mut m = Transform::identity();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(r);
    m.fixed_view_mut::<3, 1>(0, 3).copy_from(t);
    m
}

/// Rotation R minimising sum w |t - R s|^2 given H = sum w s t^T (centred for point sets,
/// raw for translation-invariant measurements). The last singular vector is flipped when the
/// plain solution would be a reflection (coplanar or noisy data), as in Umeyama's paper.
/// None when H holds NaN/inf: nalgebra's SVD would otherwise iterate on garbage.
pub(crate) fn rotation_from_covariance(h: &Matrix3<f64>) -> Option<Matrix3<f64>> {
    if !h.iter().all(|x| x.is_finite()) {
        return None;
    }
    let svd = h.try_svd(true, true, 1e-15, 200)?;
    let (u, v_t) = (svd.u?, svd.v_t?);
    let v = v_t.transpose();
    let mut d = Matrix3::identity();
    // Singular values come sorted descending, so column 2 belongs to the smallest one.
    if (v * u.transpose()).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    Some(v * d * u.transpose())
}

/// True when the (weighted, centred) scatter matrix is rank <= 1: all points on one line or
/// on one spot. Uses the invariants instead of an eigen-decomposition: with eigenvalues
/// l1 >= l2 >= l3 >= 0, c2 = l1 l2 + l1 l3 + l2 l3 lies in [l1 l2, 3 l1 l2] and tr in [l1, 3 l1],
/// so c2 / tr^2 is within a factor 9 of l2 / l1.
pub(crate) fn is_collinear(scatter: &Matrix3<f64>) -> bool {
    let tr = scatter.trace();
    if tr.is_nan() || tr <= 0.0 {
        return true;
    }
    let s = scatter;
    let c2 = s[(0, 0)] * s[(1, 1)] - s[(0, 1)] * s[(1, 0)] + s[(0, 0)] * s[(2, 2)] - s[(0, 2)] * s[(2, 0)]
        + s[(1, 1)] * s[(2, 2)]
        - s[(1, 2)] * s[(2, 1)];
    // NaN compares false, so non-finite scatter counts as collinear too.
    c2.is_nan() || c2 <= COLLINEAR_EPS * tr * tr
}

/// Standard deviation of a point set across its best-fit line (square root of the second
/// largest eigenvalue of the covariance). The estimators call a consensus set degenerate when
/// this is below the noise level: rotation about that line is then not observable.
pub(crate) fn spread_across_line(pts: &[V3], idx: &[u32]) -> f64 {
    if idx.is_empty() {
        return 0.0;
    }
    let n = idx.len() as f64;
    let mean = idx.iter().fold(V3::zeros(), |a, &i| a + pts[i as usize]) / n;
    let cov = idx.iter().fold(Matrix3::zeros(), |a, &i| {
        let d = pts[i as usize] - mean;
        a + d * d.transpose()
    }) / n;
    let mut ev: Vec<f64> = cov.symmetric_eigenvalues().iter().copied().collect();
    ev.sort_by(|a, b| b.total_cmp(a));
    ev[1].max(0.0).sqrt()
}

/// Weighted fit on f64 points, optionally restricted to `idx`. Returns (R, t) with
/// tgt ~ R src + t, or None when fewer than 3 points carry weight or either side is collinear.
pub(crate) fn fit(
    src: &[V3],
    tgt: &[V3],
    weights: Option<&[f64]>,
    idx: Option<&[u32]>,
) -> Option<(Matrix3<f64>, V3)> {
    let n = idx.map_or(src.len(), |i| i.len());
    let at = |k: usize| idx.map_or(k, |i| i[k] as usize);
    // Negative or NaN weights are treated as zero rather than trusted.
    let w = |i: usize| weights.map_or(1.0, |w| if w[i] > 0.0 { w[i] } else { 0.0 });

    let (mut sw, mut cs, mut ct, mut used) = (0.0, V3::zeros(), V3::zeros(), 0usize);
    for k in 0..n {
        let i = at(k);
        let wi = w(i);
        if wi > 0.0 {
            sw += wi;
            cs += src[i] * wi;
            ct += tgt[i] * wi;
            used += 1;
        }
    }
    if used < 3 || sw.is_nan() || sw <= 0.0 {
        return None;
    }
    cs /= sw;
    ct /= sw;
    let (mut h, mut ss, mut st) = (Matrix3::zeros(), Matrix3::zeros(), Matrix3::zeros());
    for k in 0..n {
        let i = at(k);
        let wi = w(i);
        if wi > 0.0 {
            let (a, b) = (src[i] - cs, tgt[i] - ct);
            h += (a * wi) * b.transpose();
            ss += (a * wi) * a.transpose();
            st += (b * wi) * b.transpose();
        }
    }
    // A collinear side leaves the rotation about that line free: refuse rather than guess.
    if is_collinear(&ss) || is_collinear(&st) {
        return None;
    }
    let r = rotation_from_covariance(&h)?;
    Some((r, ct - r * cs))
}

/// Squared residual |R s + t - g|^2.
#[inline]
pub(crate) fn residual_sq(r: &Matrix3<f64>, t: &V3, s: &V3, g: &V3) -> f64 {
    (r * s + t - g).norm_squared()
}

/// Inliers (sorted indices with residual <= thr) over all correspondences, and their RMSE.
pub(crate) fn inliers_of(r: &Matrix3<f64>, t: &V3, src: &[V3], tgt: &[V3], thr: f64) -> (Vec<u32>, f64) {
    let thr2 = thr * thr;
    let mut idx = Vec::new();
    let mut sum = 0.0;
    for (i, (s, g)) in src.iter().zip(tgt).enumerate() {
        let d2 = residual_sq(r, t, s, g);
        // Written as a positive test so NaN residuals (non-finite input) never count.
        if d2 <= thr2 {
            idx.push(i as u32);
            sum += d2;
        }
    }
    let rmse = if idx.is_empty() { 0.0 } else { (sum / idx.len() as f64).sqrt() };
    (idx, rmse)
}

#[cfg(test)]
mod tests {
    use super::super::kabsch;
    use super::super::synth::{random_rotation, rotation_angle_deg};
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn cloud(rng: &mut ChaCha8Rng, n: usize) -> Vec<[f32; 3]> {
        (0..n)
            .map(|_| [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)])
            .collect()
    }

    fn apply(r: &Matrix3<f64>, t: &V3, p: &[[f32; 3]]) -> Vec<[f32; 3]> {
        // Compute the target in f64 and keep it f64-exact by making the source f32-exact first:
        // the test then measures the solver, not f32 rounding of the target.
        p.iter()
            .map(|q| {
                let v = r * V3::new(q[0] as f64, q[1] as f64, q[2] as f64) + t;
                [v.x as f32, v.y as f32, v.z as f32]
            })
            .collect()
    }

    #[test]
    fn recovers_exact_transform_in_f64() {
        // f32 storage of the target limits any solver to ~1e-7, so check the f64 core on
        // f64-exact data for the 1e-9 bound and the f32 public API at f32 precision.
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for _ in 0..20 {
            let r = random_rotation(&mut rng, 180.0);
            let t = V3::new(rng.random_range(-5.0..5.0), rng.random_range(-5.0..5.0), 2.0);
            let s = to_f64(&cloud(&mut rng, 50));
            let g: Vec<V3> = s.iter().map(|p| r * p + t).collect();
            let (r2, t2) = fit(&s, &g, None, None).unwrap();
            assert!((r2 - r).abs().max() < 1e-9 && (t2 - t).abs().max() < 1e-9);
            // Weighted: random positive weights do not change an exact solution; zero weights
            // make the corresponding (corrupted) points irrelevant.
            let mut g2 = g.clone();
            let mut w: Vec<f64> = (0..s.len()).map(|_| rng.random_range(0.1..3.0)).collect();
            for k in 0..10 {
                g2[k] += V3::new(3.0, -1.0, 0.5);
                w[k] = 0.0;
            }
            let (r3, t3) = fit(&s, &g2, Some(&w), None).unwrap();
            assert!((r3 - r).abs().max() < 1e-9 && (t3 - t).abs().max() < 1e-9);
        }
    }

    #[test]
    fn public_kabsch_on_f32_data() {
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let r = random_rotation(&mut rng, 120.0);
        let t = V3::new(0.3, -2.0, 1.0);
        let s = cloud(&mut rng, 100);
        let g = apply(&r, &t, &s);
        let m = kabsch(&s, &g, None).unwrap();
        assert!(rotation_angle_deg(&m.fixed_view::<3, 3>(0, 0).into_owned(), &r) < 1e-4);
        assert!((m.fixed_view::<3, 1>(0, 3) - t).norm() < 1e-6);
        let w = vec![1.0; s.len()];
        assert_eq!(kabsch(&s, &g, Some(&w)), Some(m));
    }

    #[test]
    fn planar_input_gives_a_rotation_not_a_reflection() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let r = random_rotation(&mut rng, 90.0);
        let s: Vec<V3> =
            (0..30).map(|_| V3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), 0.0)).collect();
        let g: Vec<V3> = s.iter().map(|p| r * p).collect();
        let (r2, _) = fit(&s, &g, None, None).unwrap();
        assert!((r2.determinant() - 1.0).abs() < 1e-12 && (r2 - r).abs().max() < 1e-9);
    }

    #[test]
    fn degenerate_inputs_give_none() {
        let line: Vec<[f32; 3]> =
            (0..20).map(|i| [i as f32 * 0.1, i as f32 * 0.2 + 1.0, -(i as f32) * 0.05]).collect();
        assert_eq!(kabsch(&line, &line, None), None);
        let two = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]];
        assert_eq!(kabsch(&two, &two, None), None);
        let tri = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];
        assert!(kabsch(&tri, &tri, None).is_some());
        // Only two points carry weight.
        assert_eq!(kabsch(&tri, &tri, Some(&[1.0, 1.0, 0.0])), None);
        let nan = [[f32::NAN, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];
        assert_eq!(kabsch(&nan, &tri, None), None);
    }
}
