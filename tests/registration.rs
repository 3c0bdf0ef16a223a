//! Registration of real data against ground truth, through the library API.

mod common;

use common::*;
use gpcr::cloud::PointCloud;
use gpcr::cloud::io::{ReadOptions, read_cloud};
use gpcr::cloud::voxel::downsample;
use gpcr::eval::pose_errors;
use gpcr::register::free_space_check::{FreeSpaceCheck, Viewer};
use gpcr::register::params::{Method, RegistrationParams, Sensor};
use gpcr::register::pipeline::{Quiet, register};
use gpcr::register::refine::Residual;
use gpcr::register::refine_plan::RefineReason;

#[test]
fn kinect_frames_fifty_apart_match_ground_truth() {
    require_test_data!();
    // Frames 100 -> 150 of 7-Scenes redkitchen: 9.3 degrees, 0.40 m, overlap about 0.58.
    let (source, target) = (frame_cloud(100), frame_cloud(150));
    let r = register(&source, &target, &RegistrationParams::default(), &Quiet).unwrap();
    let (re, te) = pose_errors(&as_matrix(&r.transform), &frame_gt(100, 150));
    assert!(r.success, "verdict: {:?}", r.reason);
    assert!(re < 3.0 && te < 0.08, "rotation error {re:.2} deg, translation error {te:.3} m");
    assert_eq!(r.voxel.source, gpcr::cloud::voxel::VoxelSource::Auto);
    assert!((r.voxel.voxel - 0.05).abs() < 1e-6, "auto voxel {}", r.voxel.voxel);
    assert!(r.visibility.is_some(), "depth frames carry a camera: the free-space check ran");
    assert_eq!(r.refinement.reason, RefineReason::SensorFrames, "{:?}", r.refinement);
    assert_eq!(r.refinement.residual, Some(Residual::Gicp));
    assert!(r.inliers >= 6 && !r.correspondences.is_empty());
    // Supporting correspondences index the clouds as given and agree with the pose.
    for c in &r.correspondences {
        assert_eq!(source.points[c.source_index as usize], c.source);
        assert_eq!(target.points[c.target_index as usize], c.target);
        assert!(c.residual < 0.1, "{c:?}");
    }
    assert!(r.timings.total > 0.0 && r.timings.total >= r.timings.refinement);
}

#[test]
fn both_estimators_alone_register_an_easy_pair() {
    require_test_data!();
    let (source, target) = (frame_cloud(0), frame_cloud(30));
    let gt = frame_gt(0, 30);
    for method in [Method::Kcore, Method::Ransac] {
        let p = RegistrationParams { method, ..Default::default() };
        let r = register(&source, &target, &p, &Quiet).unwrap();
        let (re, te) = pose_errors(&as_matrix(&r.transform), &gt);
        assert!(re < 3.0 && te < 0.06, "{method:?}: {re:.2} deg, {te:.3} m");
        assert!(
            r.candidates
                .iter()
                .all(|c| c.estimator.to_string() == if method == Method::Kcore { "kcore" } else { "ransac" })
        );
    }
}

#[test]
fn same_seed_same_result_and_seed_reported() {
    require_test_data!();
    let (source, target) = (frame_cloud(200), frame_cloud(250));
    let p = RegistrationParams { seed: 7, ..Default::default() };
    let a = register(&source, &target, &p, &Quiet).unwrap();
    let b = register(&source, &target, &p, &Quiet).unwrap();
    assert_eq!(a.transform, b.transform);
    assert_eq!(a.seed, 7);
}

#[test]
fn a_hard_pair_is_found_by_the_first_round_whatever_the_seed() {
    require_test_data!();
    // Frames 735 -> 935: 30.7 degrees and 0.76 m apart, a dozen right FPFH matches among ~500.
    // RANSAC's 100 000 draws held no right pose for seed 0; the seed cliques try every
    // well-connected match as a seed and find it, the same for every seed.
    let (source, target) = (frame_cloud(735), frame_cloud(935));
    let gt = frame_gt(735, 935);
    let runs: Vec<_> = [0, 5]
        .into_iter()
        .map(|seed| {
            let p = RegistrationParams { seed, estimation_rounds: 1, ..Default::default() };
            register(&source, &target, &p, &Quiet).unwrap()
        })
        .collect();
    let (re, te) = pose_errors(&as_matrix(&runs[0].transform), &gt);
    assert!(runs[0].success, "{re:.1} deg, {te:.2} m: {:?}", runs[0].reason);
    assert!(re < 5.0 && te < 0.15, "{re:.1} deg, {te:.2} m");
    assert_eq!(runs[0].transform, runs[1].transform, "the first round depends on the seed");
    assert_eq!(runs[1].seed, 5);
}

#[test]
fn a_pair_ransac_misses_is_found_by_a_later_seeded_round() {
    require_test_data!();
    // The same pair with RANSAC alone: the first run's trials hold no right pose and the
    // verdict refuses its best; the rounds after it (their own seeds) find one that the
    // free-space check backs.
    let (source, target) = (frame_cloud(735), frame_cloud(935));
    let gt = frame_gt(735, 935);
    let ransac = RegistrationParams { method: Method::Ransac, ..Default::default() };
    let one = RegistrationParams { estimation_rounds: 1, ..ransac.clone() };
    let first = register(&source, &target, &one, &Quiet).unwrap();
    let (re, te) = pose_errors(&as_matrix(&first.transform), &gt);
    assert!(!first.success && first.estimation_rounds == 1, "{re:.1} deg, {te:.2} m: {:?}", first.reason);
    let r = register(&source, &target, &ransac, &Quiet).unwrap();
    let (re, te) = pose_errors(&as_matrix(&r.transform), &gt);
    assert!(r.success, "{re:.1} deg, {te:.2} m after {} rounds: {:?}", r.estimation_rounds, r.reason);
    assert!(re < 5.0 && te < 0.15, "{re:.1} deg, {te:.2} m");
    assert!(r.estimation_rounds > 1, "{}", r.estimation_rounds);
    // Each candidate reports the seed it was drawn with; the later rounds' differ from the first.
    let seeds: std::collections::BTreeSet<u64> =
        r.candidates.iter().filter_map(|c| c.stats.estimate.as_ref()?.seed()).collect();
    assert!(seeds.len() >= 2 && seeds.contains(&0), "{seeds:?}");
}

#[test]
fn non_overlapping_frames_are_not_reported_as_success() {
    require_test_data!();
    // Frames 0 and 400 look at different parts of the kitchen (4% overlap under ground truth).
    let (source, target) = (frame_cloud(0), frame_cloud(400));
    let r = register(&source, &target, &RegistrationParams::default(), &Quiet).unwrap();
    assert!(!r.success, "a pose was trusted between views that do not overlap");
    assert!(r.reason.is_some());
}

#[test]
fn fused_3dmatch_fragments_from_npy() {
    require_test_data!();
    // GeoTransformer's demo pair (3DMatch redkitchen cloud_bin_6 -> cloud_bin_0), float64 NPY,
    // no camera: ranking falls back to fitness.
    let dir = shared_data().join("3dmatch-fragment-pairs/geotransformer-demo");
    let opts = ReadOptions::default();
    let (source, _) = read_cloud(&dir.join("src.npy"), &opts).unwrap();
    let (target, _) = read_cloud(&dir.join("ref.npy"), &opts).unwrap();
    let gt = npy_matrix(&dir.join("gt.npy"));
    let p = RegistrationParams { voxel: Some(0.05), ..Default::default() };
    let r = register(&source, &target, &p, &Quiet).unwrap();
    let (re, te) = pose_errors(&as_matrix(&r.transform), &gt);
    assert!(re < 5.0 && te < 0.15, "rotation error {re:.2} deg, translation error {te:.3} m");
    assert!(r.visibility.is_none());
}

/// small_gicp's LiDAR pair and its transform (a registration result, not sensor ground truth).
fn lidar_pair() -> (PointCloud, PointCloud, gpcr::register::Transform) {
    let dir = shared_data().join("lidar-small_gicp");
    let (source, _) = read_cloud(&dir.join("source.ply"), &ReadOptions::default()).unwrap();
    let (target, _) = read_cloud(&dir.join("target.ply"), &ReadOptions::default()).unwrap();
    let reference = gpcr::eval::read_matrix(&dir.join("T_target_source.txt")).unwrap();
    (source, target, reference)
}

#[test]
fn lidar_sweeps_get_a_spherical_free_space_check() {
    require_test_data!();
    let (source, target, reference) = lidar_pair();
    // The check itself, on the sweeps at 10 cm: the reference pose agrees with what the other
    // sweep saw; the same pose 1.5 m sideways puts surfaces where the other sweep saw through.
    let (s, t) = (downsample(&source, 0.1).cloud.points, downsample(&target, 0.1).cloud.points);
    let origin = Viewer::Spherical { origin: [0.0; 3] };
    let check = FreeSpaceCheck::new(&s, origin, &t, origin, 0.1);
    let right = check.check(&reference);
    let mut slid = reference;
    slid[(1, 3)] += 1.5;
    let wrong = check.check(&slid);
    assert!(right.ratio > 0.8 && right.agree > 1000, "reference pose: {right:?}");
    assert!(
        wrong.ratio < right.ratio - 0.2 && wrong.score < right.score,
        "slid pose: {wrong:?} vs {right:?}"
    );
    // And in a registration: the free-space check (and search) run without any camera.
    let p = RegistrationParams { sensor: Sensor::Spherical, ..Default::default() };
    let r = register(&source, &target, &p, &Quiet).unwrap();
    let (re, te) = pose_errors(&as_matrix(&r.transform), &reference);
    let vis = r.visibility.expect("spherical sweeps get the free-space check");
    assert!(r.success, "verdict: {:?}", r.reason);
    assert!(vis.ratio > 0.8, "{vis:?}");
    assert!(re < 1.5 && te < 0.1, "rotation {re:.2} deg, translation {te:.3} m from the reference");
}

#[test]
fn lidar_scan_pair_agrees_with_reference() {
    require_test_data!();
    let (source, target, reference) = lidar_pair();
    let r = register(&source, &target, &RegistrationParams::default(), &Quiet).unwrap();
    // Without `sensor = spherical` nothing says where the sensor was: no free-space evidence.
    assert!(r.visibility.is_none());
    let (re, te) = pose_errors(&as_matrix(&r.transform), &reference);
    assert!(
        re < 1.5 && te < 0.1,
        "rotation {re:.2} deg, translation {te:.3} m from the reference; voxel {}",
        r.voxel.voxel
    );
}

#[test]
fn a_lidar_pair_far_from_its_frames_origin_registers_like_the_pair_at_it() {
    require_test_data!();
    // Georeferenced scans sit 1e5-1e6 m from their frame's origin. Refinement rotating about
    // that origin diverged at 1e5 m (31 m off, "too few inliers"); about the cloud it converges.
    let (source, target, reference) = lidar_pair();
    for offset in [1e5f64, 1e6] {
        let moved = |c: &PointCloud| {
            let shift =
                |p: &[f32; 3]| [p[0] as f64 + offset, p[1] as f64 + offset, p[2] as f64].map(|x| x as f32);
            PointCloud::from_points(c.points.iter().map(shift).collect())
        };
        let r = register(&moved(&source), &moved(&target), &RegistrationParams::default(), &Quiet).unwrap();
        assert!(r.success, "offset {offset}: {:?}", r.reason);
        // The same motion in the original frame: T' = S T S^-1 with S the shift.
        let mut s = gpcr::register::Transform::identity();
        s[(0, 3)] = offset;
        s[(1, 3)] = offset;
        let back = s.try_inverse().unwrap() * as_matrix(&r.transform) * s;
        let (re, te) = pose_errors(&back, &reference);
        assert!(re < 2.0 && te < 0.3, "offset {offset}: rotation {re:.2} deg, translation {te:.3} m");
    }
}

#[test]
fn a_lidar_sweep_thinned_in_file_order_registers_like_the_whole_sweep() {
    require_test_data!();
    // Every 4th point in file order: the sweep interleaves its lasers, so this keeps some rings
    // only (extent 58 m -> 22 m). Counting occupied voxels alone chose 0.1 m, where rings have too
    // few neighbours for normals and FPFH; the voxel must come from the surfaces, as for the
    // whole sweep.
    let (source, target, reference) = lidar_pair();
    let thin = |c: &PointCloud| PointCloud::from_points(c.points.iter().step_by(4).copied().collect());
    let whole = register(&source, &target, &RegistrationParams::default(), &Quiet).unwrap();
    let r = register(&thin(&source), &thin(&target), &RegistrationParams::default(), &Quiet).unwrap();
    assert_eq!(r.voxel.voxel, whole.voxel.voxel, "thinned {:?}, whole {:?}", r.voxel, whole.voxel);
    let (re, te) = pose_errors(&as_matrix(&r.transform), &reference);
    assert!(r.success, "{re:.2} deg, {te:.3} m: {:?}", r.reason);
    assert!(re < 1.5 && te < 0.15, "rotation {re:.2} deg, translation {te:.3} m from the reference");
}

/// A committed pair under tests/fixtures: source.ply, target.ply and gt.txt.
fn fixture_pair(name: &str) -> (PointCloud, PointCloud, gpcr::register::Transform) {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(name);
    let (source, _) = read_cloud(&dir.join("source.ply"), &ReadOptions::default()).unwrap();
    let (target, _) = read_cloud(&dir.join("target.ply"), &ReadOptions::default()).unwrap();
    (source, target, gpcr::eval::read_matrix(&dir.join("gt.txt")).unwrap())
}

#[test]
fn a_3dlomatch_pose_turned_onto_other_walls_is_refused_by_free_space() {
    // Fused fragments 16 -> 0 (3DLoMatch, low overlap): the descriptors agree best on a pose 94
    // degrees off, which passed as a success at the inlier floor before the verdict looked at
    // free space from each fused cloud's best viewpoint (tests/fixtures/fragments-lomatch).
    let (source, target, gt) = fixture_pair("fragments-lomatch");
    let r = register(&source, &target, &RegistrationParams::default(), &Quiet).unwrap();
    let (re, te) = pose_errors(&as_matrix(&r.transform), &gt);
    let right = re <= 15.0 && te <= 0.3;
    assert_eq!(
        r.success, right,
        "success {} for a pose {re:.1} deg, {te:.2} m off: {:?}",
        r.success, r.reason
    );
    assert!(r.visibility.is_none(), "fragments carry no camera");
    let seen =
        r.best_view_visibility.expect("fused clouds with a best viewpoint get the contradiction check");
    if !right {
        assert!(
            r.reason.as_deref().is_some_and(|why| why.contains("best viewpoints")),
            "refused, but not by free space: {:?} ({seen:?})",
            r.reason
        );
    }
}

#[test]
fn a_3dmatch_benchmark_fragment_pair_registers_without_a_camera() {
    // Fused fragments 19 -> 0 of the 3DMatch benchmark's redkitchen scene (overlap 0.39, 36
    // degrees apart), a committed 2.5 cm crop of ../shared/bench/fragment_pairs.py's output.
    let (source, target, gt) = fixture_pair("fragments");
    let r = register(&source, &target, &RegistrationParams::default(), &Quiet).unwrap();
    let (re, te) = pose_errors(&as_matrix(&r.transform), &gt);
    assert!(r.success, "verdict: {:?}", r.reason);
    assert!(re < 5.0 && te < 0.15, "rotation error {re:.2} deg, translation error {te:.3} m");
    assert!(r.visibility.is_none(), "fragments carry no camera");
    // Fused surfaces: one tight point-to-plane stage (bench/RESULTS-registration.md).
    assert_eq!(r.refinement.reason, RefineReason::FusedSurfaces, "{:?}", r.refinement);
    assert_eq!(
        (r.refinement.residual, r.refinement.distance_factors.as_slice()),
        (Some(Residual::PointToPlane), &[0.4][..])
    );
}
