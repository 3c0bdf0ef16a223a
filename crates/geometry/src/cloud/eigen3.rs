//! Closed-form eigen-analysis of symmetric 3x3 matrices (covariances), several times faster
//! than an iterative solver, which matters when every point of a cloud needs one.
//!
//! Eigenvalues by the trigonometric solution of the characteristic cubic; the eigenvector of the
//! smallest one as the best-conditioned cross product of two rows of (A - lambda I). Repeated
//! smallest eigenvalues (no unique direction) fall back to nalgebra's iterative solver.

use nalgebra::{Matrix3, SymmetricEigen, Vector3};

/// Eigenvalues in ascending order and the unit eigenvector of the smallest.
pub fn smallest_eigenpair(a: &Matrix3<f64>) -> ([f64; 3], Vector3<f64>) {
    let scale = a.iter().fold(0.0f64, |m, x| m.max(x.abs()));
    if scale == 0.0 || !scale.is_finite() {
        return ([0.0; 3], Vector3::z());
    }
    let m = a / scale;
    let p1 = m[(0, 1)].powi(2) + m[(0, 2)].powi(2) + m[(1, 2)].powi(2);
    let q = m.trace() / 3.0;
    let p2 = (m[(0, 0)] - q).powi(2) + (m[(1, 1)] - q).powi(2) + (m[(2, 2)] - q).powi(2) + 2.0 * p1;
    let p = (p2 / 6.0).sqrt();
    if p < 1e-12 {
        // A multiple of the identity: every direction is an eigenvector.
        return ([q * scale; 3], Vector3::z());
    }
    let b = (m - Matrix3::identity() * q) / p;
    let r = (b.determinant() / 2.0).clamp(-1.0, 1.0);
    let phi = r.acos() / 3.0;
    let l_max = q + 2.0 * p * phi.cos();
    let l_min = q + 2.0 * p * (phi + 2.0 * std::f64::consts::FRAC_PI_3).cos();
    let l_mid = 3.0 * q - l_max - l_min;
    let values = [l_min * scale, l_mid * scale, l_max * scale];

    let s = m - Matrix3::identity() * l_min;
    let (r0, r1, r2) = (s.row(0).transpose(), s.row(1).transpose(), s.row(2).transpose());
    let candidates = [r0.cross(&r1), r0.cross(&r2), r1.cross(&r2)];
    let best = candidates
        .iter()
        .max_by(|x, y| x.norm_squared().total_cmp(&y.norm_squared()))
        .expect("three candidates");
    // The smallest eigenvalue repeats when the gap to the middle one vanishes: fall back.
    // (acos near +-1 loses half the digits, so "repeated" means closer than 1e-6 of the scale.)
    if best.norm_squared() < 1e-20 || (l_mid - l_min) < 1e-6 {
        let eig = SymmetricEigen::new(*a);
        let k = (0..3).min_by(|&i, &j| eig.eigenvalues[i].total_cmp(&eig.eigenvalues[j])).unwrap_or(0);
        return (values, eig.eigenvectors.column(k).into_owned());
    }
    (values, best.normalize())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn agrees_with_the_iterative_solver() {
        let mut seed = 12345u64;
        let mut rnd = || {
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((seed >> 33) as f64 / (1u64 << 31) as f64) - 0.5
        };
        for _ in 0..500 {
            let g = Matrix3::from_fn(|_, _| rnd());
            // Covariance-like: flattened along a random direction, as on a surface.
            let a =
                g * Matrix3::from_diagonal(&Vector3::new(1.0, 0.7, 0.01 + rnd().abs() * 0.1)) * g.transpose();
            let (vals, v) = smallest_eigenpair(&a);
            let eig = SymmetricEigen::new(a);
            let mut want: Vec<f64> = eig.eigenvalues.iter().copied().collect();
            want.sort_by(f64::total_cmp);
            for k in 0..3 {
                assert!((vals[k] - want[k]).abs() < 1e-9 * want[2].abs().max(1.0), "{vals:?} vs {want:?}");
            }
            assert!((a * v - v * vals[0]).norm() < 1e-7 * want[2].abs().max(1e-3), "not an eigenvector");
            assert!((v.norm() - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn special_matrices() {
        let (vals, v) = smallest_eigenpair(&Matrix3::from_diagonal(&Vector3::new(3.0, 1.0, 2.0)));
        assert_eq!(vals.map(|x| (x * 1e9).round() / 1e9), [1.0, 2.0, 3.0]);
        assert!((v.y.abs() - 1.0).abs() < 1e-12);
        let (vals, _) = smallest_eigenpair(&Matrix3::identity());
        assert_eq!(vals, [1.0; 3]);
        let (vals, v) = smallest_eigenpair(&Matrix3::zeros());
        assert_eq!((vals, v.norm()), ([0.0; 3], 1.0));
    }
}
