//! Synthetic correspondence sets for the tests: a known rigid motion, Gaussian noise on the
//! inliers and uniformly random outliers spread over the same volume.

use super::kabsch::V3;
use nalgebra::{Matrix3, Rotation3, Unit};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub(crate) struct Scene {
    pub src: Vec<[f32; 3]>,
    pub tgt: Vec<[f32; 3]>,
    pub r: Matrix3<f64>,
    pub t: V3,
    /// Sorted indices of the true inlier correspondences.
    pub inliers: Vec<u32>,
}

/// A rotation by exactly `deg` degrees about a random axis.
pub(crate) fn random_rotation(rng: &mut ChaCha8Rng, deg: f64) -> Matrix3<f64> {
    let axis = loop {
        let a =
            V3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
        if a.norm() > 0.1 && a.norm() <= 1.0 {
            break a;
        }
    };
    Rotation3::from_axis_angle(&Unit::new_normalize(axis), deg.to_radians()).into_inner()
}

/// Geodesic angle between two rotations, in degrees.
pub(crate) fn rotation_angle_deg(a: &Matrix3<f64>, b: &Matrix3<f64>) -> f64 {
    let c = ((a.transpose() * b).trace() - 1.0) / 2.0;
    c.clamp(-1.0, 1.0).acos().to_degrees()
}

fn gauss(rng: &mut ChaCha8Rng) -> f64 {
    // Box-Muller: keeps the tests free of an extra distributions crate.
    let u1: f64 = rng.random_range(f64::EPSILON..1.0);
    let u2: f64 = rng.random_range(0.0..1.0);
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

fn f32x3(v: V3) -> [f32; 3] {
    [v.x as f32, v.y as f32, v.z as f32]
}

/// `n` correspondences in a 2 m cube, a `deg`-degree rotation plus a ~1 m translation,
/// noise `sigma` (per axis, target side) and a fraction `inlier_ratio` of true matches.
pub(crate) fn scene(n: usize, inlier_ratio: f64, sigma: f64, deg: f64, seed: u64) -> Scene {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let r = random_rotation(&mut rng, deg);
    let t = V3::new(0.8, -0.5, 0.3);
    let n_in = ((n as f64) * inlier_ratio).round() as usize;
    let mut is_in = vec![false; n];
    let mut placed = 0;
    while placed < n_in {
        let k = rng.random_range(0..n);
        if !is_in[k] {
            is_in[k] = true;
            placed += 1;
        }
    }
    let cube = |rng: &mut ChaCha8Rng| {
        V3::new(rng.random_range(0.0..2.0), rng.random_range(0.0..2.0), rng.random_range(0.0..2.0))
    };
    let (mut src, mut tgt, mut inliers) = (Vec::new(), Vec::new(), Vec::new());
    for (i, &inl) in is_in.iter().enumerate() {
        let p = cube(&mut rng);
        let q = if inl {
            inliers.push(i as u32);
            r * p + t + V3::new(gauss(&mut rng), gauss(&mut rng), gauss(&mut rng)) * sigma
        } else {
            // A wrong match: some other point of the (moved) target cube.
            r * cube(&mut rng) + t
        };
        src.push(f32x3(p));
        tgt.push(f32x3(q));
    }
    Scene { src, tgt, r, t, inliers }
}

/// (rotation error in degrees, translation error, fraction of true inliers reported).
pub(crate) fn errors(est: &super::Estimate, sc: &Scene) -> (f64, f64, f64) {
    let r = est.transform.fixed_view::<3, 3>(0, 0).into_owned();
    let t: V3 = est.transform.fixed_view::<3, 1>(0, 3).into_owned();
    let found = sc.inliers.iter().filter(|i| est.inliers.binary_search(i).is_ok()).count();
    (rotation_angle_deg(&r, &sc.r), (t - sc.t).norm(), found as f64 / sc.inliers.len().max(1) as f64)
}

/// Exactly collinear correspondences under a known motion.
pub(crate) fn line_scene(n: usize) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let r = random_rotation(&mut rng, 30.0);
    let dir = V3::new(0.3, 0.5, -0.2).normalize();
    let src: Vec<V3> = (0..n).map(|_| dir * rng.random_range(-1.0..1.0)).collect();
    let tgt: Vec<V3> = src.iter().map(|p| r * p + V3::new(0.1, 0.2, 0.3)).collect();
    (src.into_iter().map(f32x3).collect(), tgt.into_iter().map(f32x3).collect())
}

/// Run `f` on a rayon pool of `k` threads.
pub(crate) fn with_threads<T: Send>(k: usize, f: impl FnOnce() -> T + Send) -> T {
    rayon::ThreadPoolBuilder::new().num_threads(k).build().unwrap().install(f)
}
