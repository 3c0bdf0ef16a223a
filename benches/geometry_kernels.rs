//! Timings of the geometry's inner pieces on fixed synthetic inputs (what the removed
//! timing-only tests printed): binary PLY parsing, voxel downsampling, the neighbour searches of
//! the refinement and the two robust estimators. `cargo bench --bench geometry_kernels`. Whole
//! registrations against the peers, side by side, are `bench/registration.sh`; the diffusion
//! kernels are `gpcr bench generation`.

use gpcr::cloud::PointCloud;
use gpcr::cloud::index::SpatialIndex;
use gpcr::cloud::io::{ReadOptions, encode_ply, parse_cloud};
use gpcr::cloud::voxel::downsample;
use gpcr::register::robust::{KcoreParams, RansacParams, estimate_kcore, estimate_ransac};
use rand::{RngExt, SeedableRng};
use std::hint::black_box;
use std::time::Instant;

/// The fastest of `n` runs in milliseconds: on a shared machine slower runs measure the neighbours.
fn best_ms(n: usize, mut f: impl FnMut()) -> f64 {
    (0..n)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64() * 1e3
        })
        .fold(f64::INFINITY, f64::min)
}

/// A 640x480-like frame: 270k points on a tilted, wavy surface 1-3 m away, with colours.
fn frame() -> PointCloud {
    let n = 270_000;
    let points = (0..n)
        .map(|i| {
            let (u, v) = ((i % 640) as f32 / 640.0, (i / 640) as f32 / 480.0);
            [u * 2.0 - 1.0, v * 1.5 - 0.75, 1.0 + u + 0.1 * (v * 20.0).sin()]
        })
        .collect();
    let colors = Some((0..n).map(|i| [i as u8, (i >> 8) as u8, 7]).collect());
    PointCloud { points, colors, ..Default::default() }
}

/// `n` correspondences, a fraction `inliers` of them under a known motion (1 cm noise), the
/// rest uniformly random over the same 4 m cube.
fn correspondences(n: usize, inliers: f64, seed: u64) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let (c, s) = (30f32.to_radians().cos(), 30f32.to_radians().sin());
    let mut src = Vec::with_capacity(n);
    let mut tgt = Vec::with_capacity(n);
    for i in 0..n {
        let p = [rng.random_range(-2.0..2.0f32), rng.random_range(-2.0..2.0), rng.random_range(-2.0..2.0)];
        let q = if (i as f64) < inliers * n as f64 {
            let e: [f32; 3] = std::array::from_fn(|_| 0.01 * (rng.random::<f32>() - 0.5));
            [c * p[0] - s * p[1] + 0.3 + e[0], s * p[0] + c * p[1] - 0.1 + e[1], p[2] + 0.2 + e[2]]
        } else {
            [rng.random_range(-2.0..2.0), rng.random_range(-2.0..2.0), rng.random_range(-2.0..2.0)]
        };
        src.push(p);
        tgt.push(q);
    }
    (src, tgt)
}

fn main() {
    let cloud = frame();
    let bytes = encode_ply(&cloud);
    let ms = best_ms(10, || {
        black_box(parse_cloud("frame.ply", &bytes, &ReadOptions::default()).unwrap());
    });
    println!("parse binary PLY, {} points ({} bytes): {ms:.2} ms", cloud.len(), bytes.len());
    for voxel in [0.025f32, 0.05] {
        let ms = best_ms(10, || {
            black_box(downsample(&cloud, voxel));
        });
        println!("downsample {} points at {voxel} m: {ms:.2} ms", cloud.len());
    }
    neighbour_searches(&cloud);
    for (n, inliers) in [(500, 0.05), (3000, 0.05), (3000, 0.01), (5000, 0.5)] {
        let (s, t) = correspondences(n, inliers, 7);
        let p = KcoreParams { noise_bound: 0.05, ..KcoreParams::for_voxel(0.03, 7) };
        let ms = best_ms(5, || {
            black_box(estimate_kcore(&s, &t, &p).ok());
        });
        println!("k-core + GNC-TLS, {n} correspondences, {:.0}% inliers: {ms:.1} ms", inliers * 100.0);
    }
    for (n, inliers) in [(1000, 0.1), (5000, 0.1)] {
        let (s, t) = correspondences(n, inliers, 8);
        let p = RansacParams { max_correspondence_distance: 0.05, ..RansacParams::for_voxel(0.03, 8) };
        let ms = best_ms(5, || {
            black_box(estimate_ransac(&s, &t, &p).ok());
        });
        println!("RANSAC, {n} correspondences, {:.0}% inliers: {ms:.1} ms", inliers * 100.0);
    }
}

/// The refinement's searches on the frame at its refinement resolution (2.5 cm): the nearest
/// target point within the ICP stages' distances, for a source offset by 1.3 cm, and the 20
/// neighbours of the GICP covariances, plainly and by the ball of three spacings.
fn neighbour_searches(cloud: &PointCloud) {
    let spacing = 0.025f32;
    let target = downsample(cloud, spacing).cloud.points;
    let index = SpatialIndex::new(&target);
    let source: Vec<[f32; 3]> =
        target.iter().step_by(2).map(|p| [p[0] + 0.013, p[1], p[2] - 0.004]).collect();
    for voxels in [0.5f32, 1.0, 2.0] {
        let r = voxels * 2.0 * spacing;
        let ms = best_ms(5, || {
            black_box(source.iter().filter_map(|q| index.nearest_within(q, r)).count());
        });
        println!(
            "nearest within {voxels} voxels, {} queries in {} points: {ms:.2} ms",
            source.len(),
            target.len()
        );
    }
    let plain = best_ms(5, || {
        black_box(target.iter().map(|q| index.knn(q, 20).len()).sum::<usize>());
    });
    let ball = best_ms(5, || {
        black_box(target.iter().map(|q| index.knn_near(q, 20, 3.0 * spacing).len()).sum::<usize>());
    });
    println!(
        "20 nearest of each of {} points: {plain:.2} ms plainly, {ball:.2} ms by a ball first",
        target.len()
    );
}
