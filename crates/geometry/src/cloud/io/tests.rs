//! Tests across the readers: detection, the shared post-processing, round trips, real data and
//! property tests that no byte sequence makes a reader panic.

use super::*;
use crate::cloud::io::depth::tests::depth_png;
use crate::cloud::io::npy::tests::npy;
use crate::cloud::io::pcd::tests::binary_pcd;
use proptest::prelude::*;
use std::sync::LazyLock;

fn opts() -> ReadOptions {
    ReadOptions::default()
}

fn k() -> Intrinsics {
    Intrinsics { fx: 585.0, fy: 585.0, cx: 320.0, cy: 240.0, width: 0, height: 0 }
}

#[test]
fn magic_bytes_win_over_the_extension() {
    let ply = b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n";
    assert_eq!(detect_format("a.txt", ply).unwrap(), Format::Ply);
    assert_eq!(detect_format("a", b"\x93NUMPY\x01\x00").unwrap(), Format::Npy);
    assert_eq!(detect_format("a.ply", b"\x89PNG\r\n\x1a\n").unwrap(), Format::DepthPng);
    assert_eq!(detect_format("upload", b"\n# .PCD v0.7\nVERSION 0.7\n").unwrap(), Format::Pcd);
    assert_eq!(detect_format("upload", b"FIELDS x y z\n").unwrap(), Format::Pcd);
    assert_eq!(detect_format("a.CSV", b"1,2,3").unwrap(), Format::Xyz);
    assert_eq!(detect_format("a.pts", b"1 2 3").unwrap(), Format::Xyz);
    let (c, r) = parse_cloud("renamed.bin.txt", ply, &opts()).unwrap();
    assert_eq!((c.len(), r.format), (1, Format::Ply));
}

#[test]
fn unknown_format_names_file_and_accepted_formats() {
    let e = parse_cloud("scan.las", b"LASF....", &opts()).unwrap_err();
    assert_eq!(e.code, ErrorCode::UnsupportedFormat);
    assert!(e.message.contains("scan.las") && e.message.contains(".las"), "{}", e.message);
    assert!(e.message.contains("PLY (.ply)") && e.message.contains(".npy"), "{}", e.message);
    assert_eq!(e.details["file"], "scan.las");
}

#[test]
fn images_that_are_not_depth_pngs_are_named() {
    let e = parse_cloud("photo.png", b"\xFF\xD8\xFF\xE0\x00\x10JFIF", &opts()).unwrap_err();
    assert_eq!(e.code, ErrorCode::UnsupportedFormat);
    assert!(e.message.contains("JPEG image") && e.message.contains("16-bit"), "{}", e.message);
    let e = parse_cloud("x.gif", b"GIF89a...", &opts()).unwrap_err();
    assert!(e.message.contains("GIF image"), "{}", e.message);
}

#[test]
fn empty_file_is_refused() {
    let e = parse_cloud("empty.ply", b"", &opts()).unwrap_err();
    assert_eq!(e.code, ErrorCode::InvalidPointCloud);
    assert!(e.message.contains("empty.ply") && e.message.contains("empty file"), "{}", e.message);
}

#[test]
fn all_nan_cloud_reports_how_many_were_dropped() {
    let e = parse_cloud("n.xyz", b"nan 0 0\n0 inf 0\nnan nan nan\n", &opts()).unwrap_err();
    assert_eq!(e.code, ErrorCode::InvalidPointCloud);
    assert!(e.message.contains("3 read, 3 dropped"), "{}", e.message);
    assert_eq!(e.details["dropped_non_finite"], 3);
}

#[test]
fn point_limit_counts_what_a_file_declares_before_allocating() {
    let o = ReadOptions { max_points: 2, ..opts() };
    let e = parse_cloud("a.xyz", b"1 2 3\n1 2 3\n1 2 3\n", &o).unwrap_err();
    assert_eq!(e.code, ErrorCode::PayloadTooLarge);
    let f = npy("<f4", false, (3, 3), &[0.0; 9]);
    assert_eq!(parse_cloud("a.npy", &f, &o).unwrap_err().code, ErrorCode::PayloadTooLarge);
    // Rows count as a header's points do, finite or not: a row is memory before it is checked.
    let e = parse_cloud("a.xyz", b"1 2 3\nnan 0 0\n1 2 3\n", &o).unwrap_err();
    assert_eq!((e.code, &e.details["line"]), (ErrorCode::PayloadTooLarge, &serde_json::json!(3)));
    let (c, r) = parse_cloud("a.xyz", b"1 2 3\nnan 0 0\n", &o).unwrap();
    assert_eq!((c.len(), r.sanitize.dropped_non_finite), (1, 1));
}

#[test]
fn intrinsics_are_attached_to_every_format() {
    let o = ReadOptions { intrinsics: Some(k()), ..opts() };
    let (c, _) = parse_cloud("a.xyz", b"1 2 3\n", &o).unwrap();
    assert_eq!(c.camera, Some(k()));
    let (c, r) = parse_cloud("d.png", &depth_png(4, 3, |_, _| 1500), &o).unwrap();
    assert_eq!((c.len(), r.format), (12, Format::DepthPng));
    assert_eq!(c.camera, Some(k().with_size(4, 3)));
}

#[test]
fn encode_ply_round_trips() {
    let cloud = PointCloud {
        points: vec![[1.0, -2.0, 3.5], [0.0, 0.25, -1e-3]],
        normals: Some(vec![[0.0, 0.0, 1.0], [0.6, 0.8, 0.0]]),
        colors: Some(vec![[255, 0, 7], [1, 2, 3]]),
        camera: None,
        viewpoint: None,
    };
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("c.ply");
    write_ply(&path, &cloud).unwrap();
    let (back, report) = read_cloud(&path, &opts()).unwrap();
    assert_eq!(back.points, cloud.points);
    assert_eq!(back.normals, cloud.normals);
    assert_eq!(back.colors, cloud.colors);
    assert!(report.has_normals && report.has_colors);
    let bare = PointCloud::from_points(vec![[1.0, 2.0, 3.0]]);
    let (back, report) = parse_cloud("b.ply", &encode_ply(&bare), &opts()).unwrap();
    assert_eq!(back.points, bare.points);
    assert!(!report.has_normals && !report.has_colors);
}

#[test]
fn missing_file_is_not_found() {
    let e = read_cloud(Path::new("/nonexistent/x.ply"), &opts()).unwrap_err();
    assert_eq!(e.code, ErrorCode::NotFound);
}

/// Small real files committed under `tests/fixtures/io` (cut from `../shared/data`; the full
/// files are read by the top-level `tests/real_data.rs`).
fn fixture(name: &str) -> Vec<u8> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/io").join(name);
    std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

#[test]
fn reads_a_binary_lidar_ply_with_an_extra_property() {
    // The first 1000 points of small_gicp's LiDAR scan: x y z plus a float intensity.
    let (c, r) = parse_cloud("lidar.ply", &fixture("lidar_small_gicp_1000.ply"), &opts()).unwrap();
    assert_eq!(r.format, Format::Ply);
    assert_eq!(r.sanitize.points_in, 1000);
    assert!(c.len() == 1000 && !r.has_colors && !r.has_normals);
    let (lo, hi) = c.bounds();
    assert!((lo[2] + 1.5568).abs() < 1e-3 && (hi[1] - 2.7587).abs() < 1e-3, "{lo:?} {hi:?}");
}

#[test]
fn reads_a_kinect_depth_crop_with_colour() {
    // An 80x60 window of 7-Scenes frame 0 (millimetres) and the same window of its colour image.
    let depth = fixture("frame000000_crop.depth.png");
    let color = fixture("frame000000_crop.color.png");
    let k = Intrinsics { cx: 40.0, cy: 30.0, ..k() };
    let o = ReadOptions { intrinsics: Some(k), depth_scale: 1000.0, color_image: Some(color), ..opts() };
    let (c, r) = parse_cloud("crop.depth.png", &depth, &o).unwrap();
    assert_eq!(r.format, Format::DepthPng);
    assert!(r.has_colors && c.colors.as_ref().unwrap().len() == c.len());
    // 4700 non-zero pixels in the window, 1284..1986 mm.
    assert_eq!(c.len(), 4700);
    let (lo, hi) = c.bounds();
    assert!((lo[2] - 1.284).abs() < 1e-4 && (hi[2] - 1.986).abs() < 1e-4, "depth {}..{}", lo[2], hi[2]);
    assert_eq!(c.camera.unwrap().width, 80);
    let first = c.colors.as_ref().unwrap()[0];
    assert!(c.colors.as_ref().unwrap().iter().any(|&x| x != first));
    let o = ReadOptions { depth_trunc: Some(1.5), ..o };
    let (t, _) = parse_cloud("crop.depth.png", &depth, &o).unwrap();
    assert_eq!(t.len(), 3435, "pixels at or below 1.5 m");
}

/// Valid files of every format, with the length of their header, for the property tests.
static SEEDS: LazyLock<Vec<(&'static str, Vec<u8>, usize)>> = LazyLock::new(|| {
    let props = "property float x\nproperty float y\nproperty float z\n";
    let mut v = Vec::new();
    let ascii = format!(
        "ply\nformat ascii 1.0\nelement face 1\nproperty list uchar int vertex_indices\nelement vertex 3\n{props}\
         property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n3 0 1 2\n1 2 3 4 5 6\n\
         7 8 9 1 1 1\n0 0 0 255 255 255\n"
    );
    let h = ascii.find("end_header\n").unwrap_or(0) + 11;
    v.push(("a.ply", ascii.into_bytes(), h));
    let cloud = PointCloud {
        points: vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0]],
        normals: Some(vec![[0.0, 0.0, 1.0]; 3]),
        colors: Some(vec![[1, 2, 3]; 3]),
        camera: None,
        viewpoint: None,
    };
    let bin = encode_ply(&cloud);
    let h = bin.windows(11).position(|w| w == b"end_header\n").unwrap_or(0) + 11;
    v.push(("b.ply", bin.clone(), h));
    let mut faces = format!(
        "ply\nformat binary_big_endian 1.0\nelement face 2\nproperty list uchar int v\nelement vertex 2\n{props}end_header\n"
    )
    .into_bytes();
    let h = faces.len();
    faces.extend_from_slice(&[1, 0, 0, 0, 0, 2, 0, 0, 0, 1, 0, 0, 0, 0]);
    faces.extend(bin.iter().skip(bin.len() - 24).copied());
    v.push(("c.ply", faces, h));
    let pcd = binary_pcd(false);
    let data = |f: &[u8]| {
        f.windows(5)
            .position(|w| w == b"DATA ")
            .map_or(0, |p| p + f[p..].iter().position(|&b| b == b'\n').unwrap_or(0) + 1)
    };
    v.push(("a.pcd", pcd.clone(), data(&pcd)));
    let packed = binary_pcd(true);
    v.push(("b.pcd", packed.clone(), data(&packed)));
    let ascii_pcd = b"# .PCD v0.7\nFIELDS x y z rgba\nSIZE 4 4 4 4\nTYPE F F F U\nWIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA ascii\n1 2 3 4278190335\n4 5 6 0\n";
    v.push(("c.pcd", ascii_pcd.to_vec(), data(ascii_pcd)));
    let open3d = crate::cloud::io::pcd::tests::OPEN3D_COMPRESSED;
    v.push(("d.pcd", open3d.to_vec(), data(open3d)));
    v.push(("a.xyz", b"x y z nx ny nz\n1 2 3 0 0 1\n4 5 6 0 1 0\n".to_vec(), 15));
    v.push(("b.csv", b"# c\n1,2,3,255,0,0\n4,5,6,0,255,0\n".to_vec(), 4));
    let f = npy("<f4", false, (3, 6), &[1.0; 18]);
    v.push(("a.npy", f.clone(), f.len() - 72));
    let f = npy(">f8", true, (2, 3), &[1.0; 6]);
    v.push(("b.npy", f.clone(), f.len() - 48));
    let png = depth_png(5, 4, |u, v| ((u * 7 + v * 3) % 4) as u16 * 900);
    v.push(("d.png", png, 33));
    v
});

fn fuzz_opts(color: Option<Vec<u8>>) -> ReadOptions {
    ReadOptions {
        intrinsics: Some(k()),
        max_points: 10_000,
        depth_trunc: Some(3.0),
        color_image: color,
        ..opts()
    }
}

#[derive(Debug, Clone)]
enum Mutation {
    Flip(usize, u8),
    Set(usize, u8),
    Truncate(usize),
    Insert(usize, Vec<u8>),
    Remove(usize, usize),
}

fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        4 => (any::<usize>(), 0u8..8).prop_map(|(i, b)| Mutation::Flip(i, b)),
        2 => (any::<usize>(), prop_oneof![Just(b'\n'), Just(b' '), Just(b'0'), Just(0xff), any::<u8>()])
            .prop_map(|(i, b)| Mutation::Set(i, b)),
        1 => any::<usize>().prop_map(Mutation::Truncate),
        1 => (any::<usize>(), prop::collection::vec(any::<u8>(), 1..16)).prop_map(|(i, b)| Mutation::Insert(i, b)),
        1 => (any::<usize>(), 1usize..16).prop_map(|(i, n)| Mutation::Remove(i, n)),
    ]
}

fn apply(mut f: Vec<u8>, muts: &[Mutation]) -> Vec<u8> {
    for m in muts {
        let len = f.len().max(1);
        match m {
            Mutation::Flip(i, b) => {
                if let Some(x) = f.get_mut(i % len) {
                    *x ^= 1 << b;
                }
            }
            Mutation::Set(i, b) => {
                if let Some(x) = f.get_mut(i % len) {
                    *x = *b;
                }
            }
            Mutation::Truncate(i) => f.truncate(i % len),
            Mutation::Insert(i, b) => {
                let at = (i % len).min(f.len());
                f.splice(at..at, b.iter().copied());
            }
            Mutation::Remove(i, n) => {
                let at = (i % len).min(f.len());
                let end = (at + n).min(f.len());
                f.drain(at..end);
            }
        }
    }
    f
}

/// Seeds of one format family, chosen by file extension.
fn family(ext: &'static str) -> impl Strategy<Value = (&'static str, Vec<u8>, usize)> {
    let picks: Vec<_> = SEEDS.iter().filter(|s| s.0.ends_with(ext)).cloned().collect();
    prop::sample::select(picks)
}

/// Garbage may parse or not, but never panic; what parses keeps the reader's promises, and what
/// does not is a parse error naming the file.
fn must_not_panic(name: &str, bytes: &[u8], color: Option<Vec<u8>>) {
    let opts = fuzz_opts(color);
    let footprint = parse_footprint(name, bytes, &opts);
    match parse_cloud(name, bytes, &opts) {
        Ok((c, report)) => {
            let n = c.len();
            assert!(n >= 1 && n <= opts.max_points, "{name}: {n} points");
            assert!(c.points.iter().flatten().all(|v| v.is_finite()), "{name}: a non-finite point kept");
            assert!(c.normals.as_ref().is_none_or(|v| v.len() == n), "{name}: normals do not match points");
            assert!(c.colors.as_ref().is_none_or(|v| v.len() == n), "{name}: colours do not match points");
            assert_eq!(report.sanitize.points_out, n);
            assert_eq!((report.has_normals, report.has_colors), (c.normals.is_some(), c.colors.is_some()));
            // The header-only estimate a server reserves covers what was made.
            let reserved = footprint.expect("a file that parses has a readable size");
            assert!(reserved >= n as u64 * 27, "{name}: footprint {reserved} B for {n} points");
        }
        Err(e) => {
            use crate::error::ErrorCode::*;
            let parse_codes = [InvalidPointCloud, UnsupportedFormat, PayloadTooLarge, InvalidArgument];
            assert!(parse_codes.contains(&e.code), "{name}: {:?} {}", e.code, e.message);
            assert!(!e.message.is_empty());
        }
    }
}

macro_rules! fuzz_family {
    ($mutated:ident, $random_body:ident, $ext:literal) => {
        proptest! {
            #![proptest_config(ProptestConfig { cases: 2000, failure_persistence: None, ..ProptestConfig::default() })]
            #[test]
            fn $mutated(seed in family($ext), muts in prop::collection::vec(mutation(), 1..6), body_only: bool) {
                // Uniform mutations mostly hit the header of a small file; half the cases keep the
                // header intact so that the body readers see damage too.
                let f = if body_only {
                    let (head, body) = seed.1.split_at(seed.2.min(seed.1.len()));
                    [head, &apply(body.to_vec(), &muts)].concat()
                } else {
                    apply(seed.1.clone(), &muts)
                };
                must_not_panic(seed.0, &f, None);
            }
        }
        proptest! {
            #![proptest_config(ProptestConfig { cases: 1000, failure_persistence: None, ..ProptestConfig::default() })]
            #[test]
            fn $random_body(seed in family($ext), body in prop::collection::vec(any::<u8>(), 0..400)) {
                let mut f = seed.1.get(..seed.2).unwrap_or_default().to_vec();
                f.extend_from_slice(&body);
                must_not_panic(seed.0, &f, None);
            }
        }
    };
}

fuzz_family!(fuzz_ply_mutated, fuzz_ply_random_body, ".ply");
fuzz_family!(fuzz_pcd_mutated, fuzz_pcd_random_body, ".pcd");
fuzz_family!(fuzz_xyz_mutated, fuzz_xyz_random_body, ".xyz");
fuzz_family!(fuzz_csv_mutated, fuzz_csv_random_body, ".csv");
fuzz_family!(fuzz_npy_mutated, fuzz_npy_random_body, ".npy");
fuzz_family!(fuzz_png_mutated, fuzz_png_random_body, ".png");

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn fuzz_random_bytes_any_name(
        name in prop::sample::select(vec!["a.ply", "a.pcd", "a.xyz", "a.csv", "a.npy", "a.png", "upload"]),
        prefix in prop::sample::select(vec![&b""[..], b"ply\n", b"# .PCD\n", b"\x93NUMPY", b"\x89PNG\r\n\x1a\n", b"FIELDS x y z\n"]),
        body in prop::collection::vec(any::<u8>(), 0..300),
    ) {
        let mut f = prefix.to_vec();
        f.extend_from_slice(&body);
        must_not_panic(name, &f, None);
    }

    #[test]
    fn fuzz_colour_image_for_depth(muts in prop::collection::vec(mutation(), 0..4)) {
        let depth = SEEDS.iter().find(|s| s.0 == "d.png").map(|s| s.1.clone()).unwrap_or_default();
        let color = depth_png(3, 2, |u, _| u as u16);
        must_not_panic("d.png", &depth, Some(apply(color, &muts)));
    }
}
