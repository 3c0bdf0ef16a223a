//! Parity of gpcr's DINOv2 (its CPU forward, `features::vit`) with transformers 5.27 `Dinov2Model`
//! (PyTorch 2.16, f32, CPU) on the tiny random model of tests/fixtures/dinov2 (made once by
//! make.py; torch is never needed here).
//!
//! Tolerance: relative L2 error (||ours - ref|| / ||ref||) of the patch tokens below 1e-5. Both
//! sides compute in f32 from the same fp16-representable weights, so what is left is f32 rounding
//! (summation order in matmul/conv/softmax, and the eps rescaling gpcr applies): measured ~1e-6
//! or less. 1e-5 still leaves room for other CPUs' kernels, and is tight enough to catch the
//! known differences this parity guards against: candle's own LayerNorm eps (1e-5 instead of
//! the checkpoint's 1e-6) moves the output by 1.7e-1 on this fixture, the erf GELU that real
//! checkpoints name by 5.3e-5 (reference.safetensors metadata).

mod common;

use candle_core::{Device, IndexOp, Tensor};
use common::rel_l2;
use gpcr::camera::{DepthImage, Intrinsics};
use gpcr::features::dense::DenseBackend;
use gpcr::features::dinov2::{self, Dinov2, Gelu};
use gpcr::features::lift::{ImageOrigin, View};
use image::RgbImage;
use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::{Arc, OnceLock};

const TOL: f64 = 1e-5;

fn fixture(p: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/dinov2").join(p)
}

fn reference(name: &str) -> Tensor {
    static R: OnceLock<HashMap<String, Tensor>> = OnceLock::new();
    let r = R.get_or_init(|| {
        candle_core::safetensors::load(fixture("reference.safetensors"), &Device::Cpu).unwrap()
    });
    r.get(name).unwrap_or_else(|| panic!("reference has no {name}")).clone()
}

fn model() -> Arc<Dinov2> {
    static M: OnceLock<Arc<Dinov2>> = OnceLock::new();
    M.get_or_init(|| Arc::new(Dinov2::load(&fixture("tiny"), &Device::Cpu).unwrap())).clone()
}

fn image() -> RgbImage {
    image::open(fixture("image.png")).unwrap().to_rgb8()
}

#[test]
fn pixel_values_match_the_reference_normalisation() {
    let px = model().pixel_values(&image()).unwrap();
    assert_eq!(px.dims(), &[1, 3, 518, 518]);
    // The reference keeps every 37th row and column (the full tensor is 3 MB).
    let idx = Tensor::arange_step(0u32, 518, 37, &Device::Cpu).unwrap();
    let sample = px.i(0).unwrap().index_select(&idx, 1).unwrap().index_select(&idx, 2).unwrap();
    let want = reference("pixel_values_sample");
    let diff = (sample - &want).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
    eprintln!("pixel values: max abs difference {diff:.2e}");
    assert!(diff < 1e-6, "pixel values differ by {diff}");
}

#[test]
fn patch_tokens_match_transformers_last_hidden_state() {
    let m = model();
    assert_eq!(m.arch().eps, 1e-6);
    assert_eq!(m.arch().gelu, Gelu::Tanh);
    let grid = m.patch_features(&image()).unwrap();
    assert_eq!((grid.grid_h, grid.grid_w, grid.dim), (37, 37, 32));
    let ours = Tensor::from_vec(grid.data, (37 * 37, 32), &Device::Cpu).unwrap();
    let want = reference("last_hidden_state").i(1..).unwrap();
    let e = rel_l2(&ours, &want);
    eprintln!("patch tokens: relative L2 error {e:.2e}");
    assert!(e < TOL, "patch tokens: relative L2 error {e:.3e} >= {TOL}");
}

/// A number `make.py` recorded in the reference's metadata.
fn reference_metadata(key: &str) -> f64 {
    let bytes = std::fs::read(fixture("reference.safetensors")).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let m = meta.metadata().as_ref().expect("reference.safetensors has metadata");
    m.get(key).unwrap_or_else(|| panic!("no {key} in the metadata")).parse().unwrap()
}

#[test]
fn an_erf_gelu_checkpoint_runs_the_erf_gelu() {
    // What facebook/dinov2-* say (hidden_act "gelu"): the CPU forward computes the exact erf
    // GELU, checked against transformers' own erf model on the same weights. The two GELUs
    // differ by 5.3e-5 here (`gelu_erf_vs_tanh_rel_l2`), five times the tolerance: a tanh GELU
    // in the erf model's place fails.
    let dir = tempfile::tempdir().unwrap();
    std::fs::copy(fixture("tiny/model.safetensors"), dir.path().join("model.safetensors")).unwrap();
    let mut config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixture("tiny/config.json")).unwrap()).unwrap();
    config["hidden_act"] = "gelu".into();
    std::fs::write(dir.path().join("config.json"), config.to_string()).unwrap();
    let erf = Dinov2::load(dir.path(), &Device::Cpu).unwrap();
    assert_eq!(erf.arch().gelu, Gelu::Erf);
    let grid = erf.patch_features(&image()).unwrap();
    let ours = Tensor::from_vec(grid.data, (37 * 37, 32), &Device::Cpu).unwrap();
    let e = rel_l2(&ours, &reference("last_hidden_state_erf").i(1..).unwrap());
    eprintln!("erf GELU vs transformers' erf model: {e:.3e}");
    assert!(e < TOL, "erf model vs transformers {e:.3e}");
    // The fixture itself: its two references differ by what its metadata says.
    let apart = rel_l2(&reference("last_hidden_state"), &reference("last_hidden_state_erf"));
    let want = reference_metadata("gelu_erf_vs_tanh_rel_l2");
    assert!((apart - want).abs() < 0.01 * want && want > 5.0 * TOL, "{apart:.3e} vs {want:.3e}");
}

/// A view of `image` with a pinhole camera on its grid and an empty z-buffer (the backend only
/// reads the image and the grid).
fn view(image: RgbImage) -> View {
    let (w, h) = image.dimensions();
    let camera =
        Intrinsics { fx: 100.0, fy: 100.0, cx: w as f64 / 2.0, cy: h as f64 / 2.0, width: w, height: h };
    let depth =
        DepthImage { width: w, height: h, depth: vec![f32::INFINITY; (w * h) as usize], intrinsics: camera };
    View { camera, depth, image, origin: ImageOrigin::UploadedImage, pose: None }
}

#[test]
fn backend_maps_the_square_patch_grid_onto_a_non_square_view() {
    // 259 x 777 (1:3): the model sees it squashed to 518 x 518.
    let img = image::imageops::resize(&image(), 259, 777, image::imageops::FilterType::Triangle);
    let backend = model();
    let map = backend.feature_map(&view(img.clone()), 0.01, &[]).unwrap();
    let s = dinov2::CELL_STRIDE;
    assert_eq!((map.width, map.height, map.dim), (259u32.div_ceil(s), 777u32.div_ceil(s), 32));
    assert_eq!(map.stride, s as f64);
    assert!(map.valid.iter().all(|v| *v));
    assert!(map.data.iter().all(|v| v.is_finite()));
    // Cells sitting exactly on patch centres carry that patch's (L2-normalised) token: pixel u of
    // the 259-wide axis is input pixel 2u + 0.5, patch p's centre 14p + 6.5, so u = 7p + 3; on the
    // 777-high axis input pixel (v + 0.5) * 2/3 - 0.5, so v = 21p + 10. With 4-pixel cells:
    // patch column 3 / 7 <-> cell column 6 / 13, patch row 2 / 6 <-> cell row 13 / 34.
    let grid = model().patch_features(&img).unwrap();
    for ((px, cx), (py, cy)) in [((3, 6), (2, 13)), ((7, 13), (6, 34)), ((3, 6), (6, 34))] {
        let token = grid.at(px, py);
        let norm = token.iter().map(|v| v * v).sum::<f32>().sqrt();
        let cell = &map.data[(cy * map.width + cx) as usize * 32..][..32];
        for (a, b) in cell.iter().zip(token) {
            assert!((a - b / norm).abs() < 1e-5, "patch ({px}, {py}) vs cell ({cx}, {cy})");
        }
    }
}
