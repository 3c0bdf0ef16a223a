//! Rotation by GNC-TLS on translation-invariant measurements, translation by per-axis TLS
//! voting (Yang, Shi, Carlone: "TEASER: Fast and Certifiable Point Cloud Registration").

use super::kabsch::{V3, rotation_from_covariance};
use nalgebra::Matrix3;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

/// Fixed reduction chunk: partial sums are always formed over the same index ranges and added
/// in the same order, so the result is bitwise identical for any rayon thread count.
const CHUNK: usize = 4096;

/// Pairs (a, b) of consensus members whose difference vectors feed the rotation solver.
/// All pairs when they fit in `max_tims`; otherwise a seeded cycle through a permutation
/// (every member appears in two measurements) topped up with seeded random pairs.
pub(crate) fn select_tims(members: &[u32], max_tims: usize, seed: u64) -> Vec<(u32, u32)> {
    let m = members.len();
    let all = m * (m - 1) / 2;
    if all <= max_tims {
        let mut out = Vec::with_capacity(all);
        for (k, &a) in members.iter().enumerate() {
            for &b in &members[k + 1..] {
                out.push((a, b));
            }
        }
        return out;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    // Stream 1: RANSAC uses other streams of the same key; keep the TIM draw independent.
    rng.set_stream(1 << 62);
    let mut perm = members.to_vec();
    for i in (1..m).rev() {
        perm.swap(i, rng.random_range(0..=i));
    }
    let mut out: Vec<(u32, u32)> = (0..m.min(max_tims)).map(|k| (perm[k], perm[(k + 1) % m])).collect();
    while out.len() < max_tims {
        let (i, j) = (rng.random_range(0..m), rng.random_range(0..m));
        if i != j {
            out.push((members[i], members[j]));
        }
    }
    out
}

pub(crate) struct GncRotation {
    pub rotation: Matrix3<f64>,
    pub iterations: usize,
    /// Measurements with final weight > 0.5.
    pub inlier_tims: usize,
    pub final_mu: f64,
    pub final_cost: f64,
}

/// One parallel pass over the measurements: with rotation `r` compute residuals, accumulate
/// the cost under the old weights, update the weights by the TLS rule for `mu` (if given) and
/// accumulate the weighted cross-covariance for the next solve. Returns (H, cost, sum w, max r^2).
fn pass(
    vs: &[V3],
    vt: &[V3],
    w: &mut [f64],
    r: &Matrix3<f64>,
    mu: Option<f64>,
    c2: f64,
) -> (Matrix3<f64>, f64, f64, f64) {
    let parts: Vec<(Matrix3<f64>, f64, f64, f64)> = w
        .par_chunks_mut(CHUNK)
        .zip(vs.par_chunks(CHUNK).zip(vt.par_chunks(CHUNK)))
        .map(|(w, (vs, vt))| {
            let (mut h, mut cost, mut sw, mut mx) = (Matrix3::zeros(), 0.0, 0.0, 0.0f64);
            for ((wk, s), t) in w.iter_mut().zip(vs).zip(vt) {
                let r2 = (t - r * s).norm_squared();
                cost += *wk * r2;
                mx = mx.max(r2);
                if let Some(mu) = mu {
                    *wk = tls_weight(r2, mu, c2);
                }
                h += (s * *wk) * t.transpose();
                sw += *wk;
            }
            (h, cost, sw, mx)
        })
        .collect();
    parts
        .into_iter()
        .fold((Matrix3::zeros(), 0.0, 0.0, 0.0), |a, b| (a.0 + b.0, a.1 + b.1, a.2 + b.2, a.3.max(b.3)))
}

/// Closed-form GNC weight for the truncated-least-squares surrogate at control parameter mu:
/// 1 inside the shrinking inner band, 0 outside the outer band, a smooth ramp between.
#[inline]
fn tls_weight(r2: f64, mu: f64, c2: f64) -> f64 {
    if r2 >= (mu + 1.0) / mu * c2 {
        0.0
    } else if r2 <= mu / (mu + 1.0) * c2 {
        1.0
    } else {
        ((c2 * mu * (mu + 1.0) / r2).sqrt() - mu).clamp(0.0, 1.0)
    }
}

/// GNC-TLS rotation: alternate a weighted SVD rotation with closed-form weights while mu
/// grows by `factor`, moving from a convex surrogate toward the TLS cost with bound `cbar`.
pub(crate) fn gnc_tls_rotation(
    vs: &[V3],
    vt: &[V3],
    cbar: f64,
    factor: f64,
    max_iterations: usize,
    cost_threshold: f64,
) -> Option<GncRotation> {
    let c2 = cbar * cbar;
    let mut w = vec![1.0; vs.len()];
    let (mut h, ..) = pass(vs, vt, &mut w, &Matrix3::identity(), None, c2);
    let mut r = rotation_from_covariance(&h)?;
    let (mut mu, mut prev_cost, mut cost, mut iterations) = (1.0, f64::INFINITY, f64::INFINITY, 0);
    for it in 0..max_iterations {
        iterations = it + 1;
        if it > 0 {
            match rotation_from_covariance(&h) {
                Some(x) => r = x,
                None => break,
            }
        }
        if it == 0 {
            let (_, c0, _, mx) = pass(vs, vt, &mut w, &r, None, c2);
            cost = c0;
            mu = 1.0 / (2.0 * mx / c2 - 1.0);
            // Largest residual already below c/sqrt(2): everything is an inlier, the plain
            // least-squares rotation is the answer (TEASER stops here too).
            if mu.is_nan() || mu <= 0.0 || mu.is_infinite() {
                break;
            }
        }
        let (hn, c, sw, _) = pass(vs, vt, &mut w, &r, Some(mu), c2);
        cost = c;
        mu *= factor;
        if sw.is_nan() || sw <= 0.0 {
            // Every measurement rejected: keep the last rotation rather than solve on nothing.
            break;
        }
        h = hn;
        if (cost - prev_cost).abs() < cost_threshold {
            // Solve once more with the converged weights (TEASER returns the previous solve;
            // the difference is one 3x3 SVD).
            if let Some(x) = rotation_from_covariance(&h) {
                r = x;
            }
            break;
        }
        prev_cost = cost;
    }
    let inlier_tims = w.iter().filter(|&&x| x > 0.5).count();
    Some(GncRotation { rotation: r, iterations, inlier_tims, final_mu: mu, final_cost: cost })
}

/// Translation, one axis at a time, from the candidates t_i = tgt_i - R src_i of the consensus
/// set: each candidate claims the interval [t_i - c, t_i + c]; a sweep over the sorted interval
/// ends visits every distinct set of overlapping intervals and keeps the one with the lowest
/// truncated-least-squares cost sum_active (x - t_i)^2 / c^2 + #inactive, where x is the mean of
/// the active ones. This is TEASER's adaptive voting; with equal bounds it amounts to the
/// point covered by the most intervals, ties broken by the tighter cluster.
pub(crate) fn vote_translation(src: &[V3], tgt: &[V3], members: &[u32], r: &Matrix3<f64>, c: f64) -> V3 {
    let mut t = V3::zeros();
    for axis in 0..3 {
        let vals: Vec<f64> = members
            .iter()
            .map(|&i| (tgt[i as usize] - r * src[i as usize])[axis])
            .filter(|x| x.is_finite())
            .collect();
        t[axis] = tls_vote(&vals, c);
    }
    t
}

/// Scalar TLS estimate (see [`vote_translation`]); 0 for an empty input.
pub(crate) fn tls_vote(vals: &[f64], c: f64) -> f64 {
    if vals.is_empty() {
        return 0.0;
    }
    // Work relative to the median so the running sums stay small and cancellation-free.
    let mut sorted = vals.to_vec();
    sorted.sort_by(f64::total_cmp);
    let mid = sorted[sorted.len() / 2];
    let mut ends: Vec<(f64, bool, f64)> = Vec::with_capacity(2 * vals.len());
    for &x in &sorted {
        let d = x - mid;
        ends.push((d - c, true, d));
        ends.push((d + c, false, d));
    }
    // Openings before closings at equal positions: touching intervals do overlap.
    ends.sort_by(|a, b| a.0.total_cmp(&b.0).then(b.1.cmp(&a.1)));
    let n = vals.len() as f64;
    let c2 = c * c;
    let (mut k, mut s, mut s2) = (0.0f64, 0.0, 0.0);
    let (mut best_cost, mut best) = (f64::INFINITY, 0.0);
    for &(_, open, d) in &ends {
        if open {
            k += 1.0;
            s += d;
            s2 += d * d;
        } else {
            k -= 1.0;
            s -= d;
            s2 -= d * d;
        }
        if k >= 0.5 {
            let cost = (s2 - s * s / k).max(0.0) / c2 + (n - k);
            if cost < best_cost {
                best_cost = cost;
                best = s / k;
            }
        }
    }
    mid + best
}

#[cfg(test)]
mod tests {
    use super::super::synth::{random_rotation, rotation_angle_deg};
    use super::*;

    #[test]
    fn tls_vote_ignores_outliers() {
        let mut v: Vec<f64> = (0..30).map(|i| 1.0 + 0.001 * (i % 5) as f64).collect();
        v.extend((0..50).map(|i| -10.0 + i as f64 * 0.7));
        let x = tls_vote(&v, 0.05);
        assert!((x - 1.002).abs() < 1e-9, "{x}");
        assert_eq!(tls_vote(&[3.0], 0.1), 3.0);
    }

    #[test]
    fn gnc_rejects_outlier_measurements() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let r = random_rotation(&mut rng, 40.0);
        let mut vs = Vec::new();
        let mut vt = Vec::new();
        for k in 0..400 {
            let s = V3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            );
            vs.push(s);
            // 60% outliers: a rotation's worth of garbage.
            vt.push(if k % 5 < 2 { r * s } else { random_rotation(&mut rng, 120.0) * s * 1.3 });
        }
        let g = gnc_tls_rotation(&vs, &vt, 0.02, 1.4, 100, 1e-6).unwrap();
        assert!(rotation_angle_deg(&g.rotation, &r) < 1e-6, "{}", rotation_angle_deg(&g.rotation, &r));
        assert!(g.inlier_tims >= 160 && g.inlier_tims < 200);
    }

    #[test]
    fn tim_selection_is_seeded_and_bounded() {
        let m: Vec<u32> = (0..300).collect();
        let a = select_tims(&m, 1000, 5);
        assert_eq!(a.len(), 1000);
        assert_eq!(a, select_tims(&m, 1000, 5));
        assert_ne!(a, select_tims(&m, 1000, 6));
        assert!(a.iter().all(|&(x, y)| x != y));
        assert_eq!(select_tims(&m[..10], 1000, 5).len(), 45);
    }
}
