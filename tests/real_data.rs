//! The readers on the full-size real files of `../shared/data` (the parsers' unit tests use
//! small crops of the same files, committed under `tests/fixtures/io`).

mod common;

use common::{frame_path, kinect, shared_data};
use gpcr::cloud::io::{Format, ReadOptions, parse_cloud, read_cloud};

#[test]
fn reads_the_small_gicp_lidar_scan() {
    require_test_data!();
    let (c, r) = read_cloud(&shared_data().join("lidar-small_gicp/source.ply"), &ReadOptions::default())
        .expect("the LiDAR scan reads");
    assert_eq!(r.format, Format::Ply);
    assert_eq!(r.sanitize.points_in, 69792);
    assert!(c.len() > 69000 && !r.has_colors && !r.has_normals);
    let (lo, hi) = c.bounds();
    assert!((0..3).all(|a| hi[a] - lo[a] > 1.0 && hi[a] - lo[a] < 200.0), "{lo:?} {hi:?}");
}

#[test]
fn reads_a_7scenes_depth_frame_with_colour() {
    require_test_data!();
    let depth = std::fs::read(frame_path(0, "depth.png")).unwrap();
    let color = std::fs::read(frame_path(0, "color.jpg")).unwrap();
    let o = ReadOptions {
        intrinsics: Some(kinect()),
        depth_scale: 1000.0,
        color_image: Some(color),
        ..Default::default()
    };
    let (c, r) = parse_cloud("frame-000000.depth.png", &depth, &o).unwrap();
    assert_eq!(r.format, Format::DepthPng);
    assert!(r.has_colors && c.colors.as_ref().unwrap().len() == c.len());
    // 273943 non-zero pixels, the count ../shared/bench/rgbd_pairs.py writes for this frame.
    assert_eq!(c.len(), 273_943);
    let (lo, hi) = c.bounds();
    assert!(lo[2] >= 0.5 && hi[2] <= 5.0, "depth {}..{}", lo[2], hi[2]);
    assert_eq!(c.camera.unwrap().width, 640);
    let first = c.colors.as_ref().unwrap()[0];
    assert!(c.colors.as_ref().unwrap().iter().any(|&x| x != first));
    let o = ReadOptions { depth_trunc: Some(1.5), ..o };
    let (t, _) = parse_cloud("frame-000000.depth.png", &depth, &o).unwrap();
    assert!(t.len() < c.len() && t.bounds().1[2] <= 1.5);
}
