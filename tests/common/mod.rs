//! Helpers shared by the integration tests: the real data in `../shared/data`.
#![allow(dead_code, unused_imports)]

mod process;
mod server;
pub use process::ServeProcess;
pub use server::TestServer;

use gpcr::camera::Intrinsics;
use gpcr::cloud::PointCloud;
use gpcr::cloud::io::{ReadOptions, read_cloud};
use gpcr::register::Transform;
use nalgebra::Matrix3;
use std::path::PathBuf;

/// The real data the tests read: `GPCR_TEST_DATA`, default `../shared/data` beside the clone.
pub fn shared_data() -> PathBuf {
    match std::env::var_os("GPCR_TEST_DATA") {
        Some(dir) => PathBuf::from(dir),
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data"),
    }
}

/// Whether the real data is there. When it is not, the test says so loudly on the terminal
/// (straight to stderr: the test harness captures `eprintln!` of passing tests) and returns
/// early; with `GPCR_REQUIRE_TEST_DATA=1` (what `.ci/run` sets) a missing folder fails instead,
/// so CI can never skip these tests silently.
pub fn have_test_data() -> bool {
    // libtest names each test's thread after the test.
    let test = std::thread::current().name().unwrap_or("a test").to_string();
    let dir = shared_data();
    if dir.join("7scenes-redkitchen").is_dir() {
        return true;
    }
    let required = std::env::var("GPCR_REQUIRE_TEST_DATA").is_ok_and(|v| v == "1");
    assert!(
        !required,
        "{test}: the test data is missing at {} and GPCR_REQUIRE_TEST_DATA=1 forbids skipping \
         (set GPCR_TEST_DATA to the folder holding 7scenes-redkitchen/)",
        dir.display()
    );
    loud_skip(&format!(
        "{test}: no test data at {} (set GPCR_TEST_DATA to ../shared/data's copy to run it)",
        dir.display()
    ));
    false
}

/// Say `SKIPPED why` on the terminal itself: the harness keeps `eprintln!` of passing tests.
pub fn loud_skip(why: &str) {
    use std::io::Write;
    let _ = writeln!(std::io::stderr(), "SKIPPED {why}");
}

/// Return from the test, loudly, when the real data is not there (see [`have_test_data`]).
#[macro_export]
macro_rules! require_test_data {
    () => {
        if !common::have_test_data() {
            return;
        }
    };
}

/// The trained weights the tests read: `GPCR_TEST_MODELS`, default `../shared/models` beside
/// the clone (`alike/alike-*.pth`, `xfeat/xfeat_2048_640x360.onnx`).
pub fn shared_models() -> PathBuf {
    match std::env::var_os("GPCR_TEST_MODELS") {
        Some(dir) => PathBuf::from(dir),
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/models"),
    }
}

/// Whether the trained weights are there; missing, the test says so loudly and returns (see
/// [`have_test_data`]), or fails with `GPCR_REQUIRE_TEST_DATA=1`.
pub fn have_test_models() -> bool {
    use std::io::Write;
    let test = std::thread::current().name().unwrap_or("a test").to_string();
    let dir = shared_models();
    if dir.join("alike").is_dir() && dir.join("xfeat").is_dir() {
        return true;
    }
    let required = std::env::var("GPCR_REQUIRE_TEST_DATA").is_ok_and(|v| v == "1");
    assert!(
        !required,
        "{test}: the trained weights are missing at {} and GPCR_REQUIRE_TEST_DATA=1 forbids skipping \
         (set GPCR_TEST_MODELS to the folder holding alike/ and xfeat/)",
        dir.display()
    );
    let _ = writeln!(
        std::io::stderr(),
        "SKIPPED {test}: no trained weights at {} (set GPCR_TEST_MODELS to ../shared/models's copy to run it)",
        dir.display()
    );
    false
}

/// Return from the test, loudly, when the trained weights are not there (see [`have_test_models`]).
#[macro_export]
macro_rules! require_test_models {
    () => {
        if !common::have_test_models() {
            return;
        }
    };
}

/// The first CUDA GPU, for the tests that check the GPU path. Without one (a binary built
/// without `--features cuda`, or a machine without a GPU) the test says `SKIPPED ...: no CUDA
/// device` and returns; with `GPCR_REQUIRE_CUDA=1` (bench/gpu/run.sh on a GPU machine) that fails.
pub fn cuda_device() -> Option<candle_core::Device> {
    let test = std::thread::current().name().unwrap_or("a test").to_string();
    let why = if !gpcr::device::HAS_CUDA {
        "this build has no CUDA (build it with --features cuda, tools/cuda/build.sh)".to_string()
    } else {
        match candle_core::Device::new_cuda(0) {
            Ok(d) => return Some(d),
            Err(e) => format!("no usable GPU 0 ({e})"),
        }
    };
    let required = std::env::var("GPCR_REQUIRE_CUDA").is_ok_and(|v| v == "1");
    assert!(!required, "{test}: GPCR_REQUIRE_CUDA=1 but {why}");
    loud_skip(&format!("{test}: no CUDA device: {why}"));
    None
}

pub fn kinect() -> Intrinsics {
    Intrinsics { fx: 585.0, fy: 585.0, cx: 320.0, cy: 240.0, width: 640, height: 480 }
}

pub fn frame_path(i: usize, suffix: &str) -> PathBuf {
    shared_data().join(format!("7scenes-redkitchen/frames/frame-{i:06}.{suffix}"))
}

/// A real 7-Scenes frame as a cloud in its camera's frame (depth PNG in millimetres).
pub fn frame_cloud(i: usize) -> PointCloud {
    let opts = ReadOptions { intrinsics: Some(kinect()), depth_scale: 1000.0, ..Default::default() };
    read_cloud(&frame_path(i, "depth.png"), &opts).expect("real depth frame reads").0
}

/// Camera-to-world pose of a frame, rotation projected onto SO(3) (the dataset's are slightly
/// non-orthonormal).
pub fn frame_pose(i: usize) -> Transform {
    let text = std::fs::read_to_string(frame_path(i, "pose.txt")).unwrap();
    let v: Vec<f64> = text.split_whitespace().map(|t| t.parse().unwrap()).collect();
    let mut p = Transform::from_row_slice(&v);
    let r: Matrix3<f64> = p.fixed_view::<3, 3>(0, 0).into_owned();
    let svd = r.svd(true, true);
    let (u, vt) = (svd.u.unwrap(), svd.v_t.unwrap());
    let mut d = Matrix3::identity();
    d[(2, 2)] = (u * vt).determinant().signum();
    p.fixed_view_mut::<3, 3>(0, 0).copy_from(&(u * d * vt));
    p
}

/// Ground truth T_target_source between two frames: p_tgt = inv(P_tgt) P_src p_src.
pub fn frame_gt(src: usize, tgt: usize) -> Transform {
    frame_pose(tgt).try_inverse().unwrap() * frame_pose(src)
}

pub fn as_matrix(rows: &[[f64; 4]; 4]) -> Transform {
    Transform::from_fn(|i, j| rows[i][j])
}

/// Relative L2 error ||ours - want|| / ||want|| (f64 accumulation), for parity checks.
pub fn rel_l2(ours: &candle_core::Tensor, want: &candle_core::Tensor) -> f64 {
    use candle_core::DType;
    assert_eq!(ours.dims(), want.dims(), "shapes differ");
    let a = ours.to_dtype(DType::F64).unwrap();
    let b = want.to_dtype(DType::F64).unwrap();
    let num = (a - &b).unwrap().sqr().unwrap().sum_all().unwrap().to_scalar::<f64>().unwrap().sqrt();
    let den = b.sqr().unwrap().sum_all().unwrap().to_scalar::<f64>().unwrap().sqrt();
    num / den.max(1e-30)
}

/// A 4x4 float64 NPY (C order), as GeoTransformer stores its ground truth.
pub fn npy_matrix(path: &std::path::Path) -> Transform {
    let bytes = std::fs::read(path).unwrap();
    let header_len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
    let v: Vec<f64> =
        bytes[10 + header_len..].chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap())).collect();
    assert_eq!(v.len(), 16, "{}: not a 4x4 matrix", path.display());
    Transform::from_row_slice(&v)
}

/// Whether a program the tests start (redis-server, chromium) is installed. Like
/// [`have_test_data`]: a loud SKIPPED line when it is not, a failure under
/// `GPCR_REQUIRE_TEST_DATA=1` (`.ci/run` installs them first).
pub fn have_program(program: &str) -> bool {
    use std::io::Write;
    let test = std::thread::current().name().unwrap_or("a test").to_string();
    let found = std::process::Command::new(program)
        .arg("--version")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .status()
        .is_ok();
    if found {
        return true;
    }
    let required = std::env::var("GPCR_REQUIRE_TEST_DATA").is_ok_and(|v| v == "1");
    assert!(
        !required,
        "{test}: {program} is not installed and GPCR_REQUIRE_TEST_DATA=1 forbids skipping (.ci/run installs it)"
    );
    let _ = writeln!(
        std::io::stderr(),
        "SKIPPED {test}: {program} is not installed (apt-get install it to run this test)"
    );
    false
}

/// A free loopback port (bound, then released for the process that will listen on it).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// A real 7-Scenes depth frame's PNG bytes.
pub fn depth_png(i: usize) -> Vec<u8> {
    std::fs::read(frame_path(i, "depth.png")).unwrap()
}

/// An upload of two real depth frames with an `options` part.
pub fn pair_form(src: usize, tgt: usize, options: &str) -> reqwest::multipart::Form {
    use reqwest::multipart::{Form, Part};
    Form::new()
        .part("source", Part::bytes(depth_png(src)).file_name(format!("frame-{src}.depth.png")))
        .part("target", Part::bytes(depth_png(tgt)).file_name(format!("frame-{tgt}.depth.png")))
        .text("options", options.to_string())
}

/// `gpcr sample`'s synthetic pair `seed` (a procedural room seen twice): one view's depth PNG.
/// Needs no data, so tests built on it run in a lone clone.
pub fn synthetic_png(seed: u64, view: gpcr::synth::View) -> Vec<u8> {
    gpcr::synth::sample_pair(seed, false).depth_png(view)
}

/// The options a client sends with synthetic pair `seed`: its intrinsics and depth scale.
pub fn synthetic_options(seed: u64) -> String {
    let info = gpcr::synth::sample_pair(seed, false).info();
    serde_json::json!({"intrinsics": info["intrinsics"], "depth_scale": info["depth_scale"]}).to_string()
}

/// An upload of synthetic pair `seed` with an `options` part.
pub fn synthetic_form(seed: u64, options: &str) -> reqwest::multipart::Form {
    use gpcr::synth::View;
    use reqwest::multipart::{Form, Part};
    Form::new()
        .part(
            "source",
            Part::bytes(synthetic_png(seed, View::Source)).file_name(format!("sample-{seed}.source.png")),
        )
        .part(
            "target",
            Part::bytes(synthetic_png(seed, View::Target)).file_name(format!("sample-{seed}.target.png")),
        )
        .text("options", options.to_string())
}

/// Synthetic pair `seed` at a fine voxel (3 cm): a job of a few seconds on a 2-core machine,
/// for tests that need one still running.
pub fn slow_synthetic_form(seed: u64) -> reqwest::multipart::Form {
    let mut o: serde_json::Value = serde_json::from_str(&synthetic_options(seed)).unwrap();
    o["voxel"] = 0.03.into();
    synthetic_form(seed, &o.to_string())
}

/// Synthetic pairs `seeds` as one batch upload (`source_K` / `target_K`, one shared options
/// part: the sample pairs share their camera); the source of pair `broken` is a broken file.
pub fn synthetic_batch(seeds: &[u64], broken: Option<usize>) -> reqwest::multipart::Form {
    use gpcr::synth::View;
    use reqwest::multipart::{Form, Part};
    let mut form = Form::new().text("options", synthetic_options(seeds[0]));
    for (k, &seed) in seeds.iter().enumerate() {
        let source =
            if broken == Some(k) { b"ply\nbroken".to_vec() } else { synthetic_png(seed, View::Source) };
        form = form.part(format!("source_{k}"), Part::bytes(source).file_name(format!("s{k}.png"))).part(
            format!("target_{k}"),
            Part::bytes(synthetic_png(seed, View::Target)).file_name(format!("t{k}.png")),
        );
    }
    form
}
