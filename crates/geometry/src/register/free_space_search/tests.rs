//! A room whose back wall carries a row of identical boxes, seen by two cameras 0.4 m apart: a
//! pose slid by one box spacing matches the row as well as the truth, and only free space
//! (the side walls of one view landing in space the other saw through) tells them apart.

use super::*;

/// Axis-aligned boxes (min, max) making up the room, camera frame: x right, y down, z forward.
fn room() -> Vec<([f64; 3], [f64; 3])> {
    let mut b = vec![
        ([-2.0, -1.5, 3.0], [2.0, 1.5, 3.05]),  // back wall
        ([-2.05, -1.5, 0.0], [-2.0, 1.5, 3.0]), // left wall
        ([2.0, -1.5, 0.0], [2.05, 1.5, 3.0]),   // right wall
        ([-2.0, 1.0, 0.0], [2.0, 1.05, 3.0]),   // floor
    ];
    for k in -2..=2 {
        let x = k as f64 * 0.6;
        b.push(([x - 0.15, -0.3, 2.6], [x + 0.15, 0.3, 3.0]));
    }
    b
}

/// Distance along a ray to the nearest box (slab test).
fn hit(o: [f64; 3], d: [f64; 3], boxes: &[([f64; 3], [f64; 3])]) -> Option<f64> {
    let mut best: Option<f64> = None;
    for (lo, hi) in boxes {
        let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
        for k in 0..3 {
            if d[k].abs() < 1e-12 {
                if o[k] < lo[k] || o[k] > hi[k] {
                    t1 = -1.0;
                }
                continue;
            }
            let (a, b) = ((lo[k] - o[k]) / d[k], (hi[k] - o[k]) / d[k]);
            t0 = t0.max(a.min(b));
            t1 = t1.min(a.max(b));
        }
        if t0 <= t1 && t1 > 0.0 && best.is_none_or(|b| t0 < b) {
            best = Some(t0);
        }
    }
    best
}

/// What a camera at `at` (axes aligned with the room) sees, in its own frame.
fn view(at: [f64; 3]) -> Vec<[f32; 3]> {
    let (w, h, f) = (80, 60, 60.0);
    let boxes = room();
    let mut pts = Vec::new();
    for v in 0..h {
        for u in 0..w {
            let d = [(u as f64 - 39.5) / f, (v as f64 - 29.5) / f, 1.0];
            if let Some(s) = hit(at, d, &boxes) {
                pts.push([(d[0] * s) as f32, (d[1] * s) as f32, (d[2] * s) as f32]);
            }
        }
    }
    pts
}

fn pose(t: [f64; 3]) -> Transform {
    let mut m = Transform::identity();
    for k in 0..3 {
        m[(k, 3)] = t[k];
    }
    m
}

#[test]
fn a_pose_slid_along_a_row_of_identical_boxes_finds_its_way_back() {
    let (cs, ct) = ([0.35, 0.0, 0.2], [0.0, 0.0, 0.0]);
    let truth = [cs[0] - ct[0], cs[1] - ct[1], cs[2] - ct[2]];
    let scene = FreeSpaceScene::new(&view(cs), &view(ct), ([0.0; 3], [0.0; 3]), 0.05, 0.1, 20.0, 0.5);
    let slid = [truth[0] + 0.6, truth[1], truth[2]];
    let out = scene.search(&pose(slid)).expect("a small room fits the grid");
    let err = ((out.best[0] - truth[0]).powi(2)
        + (out.best[1] - truth[1]).powi(2)
        + (out.best[2] - truth[2]).powi(2))
    .sqrt();
    assert!(err < 0.08, "best translation {:?} is {err:.3} m from the truth {truth:?}: {out:?}", out.best);
    assert!(out.score_best > out.score_here + 50.0, "{out:?}");
    assert!(out.agree_best >= out.agree_here / 2, "{out:?}");
    assert!((out.shift - 0.6).abs() < 0.08, "{out:?}");
    // From the truth itself the search stays put.
    let stay = scene.search(&pose(truth)).unwrap();
    assert!(stay.shift < 0.08, "{stay:?}");
}

#[test]
fn stray_far_returns_do_not_grow_the_grid() {
    let mut far = view([0.35, 0.0, 0.2]);
    far.push([400.0, -300.0, 900.0]);
    let scene = FreeSpaceScene::new(&far, &view([0.0; 3]), ([0.0; 3], [0.0; 3]), 0.05, 0.1, 20.0, 0.5);
    let out = scene.search(&pose([0.35, 0.0, 0.2])).expect("the bulk of the room fits");
    assert!(out.cells < 2_000_000, "{} cells", out.cells);
}

#[test]
fn a_scene_far_larger_than_its_voxel_is_skipped_before_its_rays_are_sampled() {
    // 500 copies of one point: the voxel chooser's 2.5e-10 makes 7e9 samples a ray.
    let same = vec![[1.0f32; 3]; 500];
    let scene = FreeSpaceScene::new(&same, &same, ([0.0; 3], [0.0; 3]), 2.5e-10, 5e-10, 16.0, 0.5);
    let skip = scene.search(&pose([0.0; 3])).expect_err("no grid holds those rays");
    let SearchSkip::TooManySamples { samples } = skip else { panic!("{skip:?}") };
    assert!(samples > 1_000_000_000_000, "{samples}");
    assert!(skip.to_string().contains("far larger than the voxel"), "{skip}");
    // A frame 1e9 m from its sensor at 5 cm: 3e10 samples a ray (and f32 steps that stall).
    let far: Vec<[f32; 3]> = view([0.0; 3]).iter().map(|p| [p[0], p[1], p[2] + 1e9]).collect();
    let scene = FreeSpaceScene::new(&far, &view([0.0; 3]), ([0.0; 3], [0.0; 3]), 0.05, 0.1, 16.0, 0.5);
    assert!(matches!(scene.search(&pose([0.0; 3])), Err(SearchSkip::TooManySamples { .. })));
}

#[test]
fn a_grid_over_the_cell_limit_is_refused_before_its_lengths_are_sought() {
    // A 60 m x 60 m floor 2 m below the sensor, every 3 m: few samples, 1200 x 1200 cells across.
    let floor: Vec<[f32; 3]> = (0..=20)
        .flat_map(|i| (0..=20).map(move |j| [-30.0 + 3.0 * i as f32, 2.0, -30.0 + 3.0 * j as f32]))
        .collect();
    let scene = FreeSpaceScene::new(&floor, &floor, ([0.0; 3], [0.0; 3]), 0.05, 0.1, 16.0, 0.5);
    let skip = scene.search(&pose([0.0; 3])).expect_err("1200 x 73 x 1200 cells");
    let SearchSkip::TooManyCells { cells } = skip else { panic!("{skip:?}") };
    assert!(cells > MAX_CELLS, "{cells}");
    assert!(skip.to_string().contains("grid cells"), "{skip}");
}
