//! Parity of gpcr's ALIKE and XFeat (candle-side loading, the project's conv kernels) with the
//! references in tools/parity/: ALIKE against a PyTorch module written from the paper loading
//! the same `.pth`, XFeat against onnxruntime running the ONNX file itself; fixtures in
//! tests/fixtures/learned (README there), trained weights from ../shared/models.
//!
//! Tolerance: relative L2 (||ours - ref|| / ||ref||) below 2e-5 on every map. Both sides are f32
//! from the same weights; what is left is summation order and gpcr folding batch norm into the
//! convolutions (measured 5e-7 to 4.5e-6, printed by each test).

mod common;

use candle_core::{DType, Device, Tensor};
use common::{rel_l2, shared_models};
use gpcr::ErrorCode;
use gpcr::features::alike::{Alike, AlikeSize};
use gpcr::features::xfeat::Xfeat;
use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::OnceLock;

const TOL: f64 = 2e-5;
/// Half precision (f16 runs on the CPU too, slowly; a GPU also runs bf16).
const HALF_TOL: f64 = 2e-2;
/// On a GPU: f32 (TF32 is off in candle by default) and the half precisions.
const GPU_PRECISIONS: [(DType, f64); 3] =
    [(DType::F32, 1e-4), (DType::F16, HALF_TOL), (DType::BF16, HALF_TOL)];

fn fixture(p: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/learned").join(p)
}

fn reference(model: &str, name: &str) -> Tensor {
    static R: OnceLock<HashMap<String, HashMap<String, Tensor>>> = OnceLock::new();
    let r = R.get_or_init(|| {
        ["alike", "xfeat"]
            .into_iter()
            .map(|m| {
                let path = fixture(&format!("{m}/reference.safetensors"));
                (m.to_string(), candle_core::safetensors::load(path, &Device::Cpu).unwrap())
            })
            .collect()
    });
    r[model].get(name).unwrap_or_else(|| panic!("{model} reference has no {name}")).clone()
}

fn image(p: &str) -> image::RgbImage {
    image::open(fixture(p)).unwrap().to_rgb8()
}

fn tensor(data: Vec<f32>, shape: &[usize]) -> Tensor {
    Tensor::from_vec(data, shape, &Device::Cpu).unwrap()
}

/// Every ALIKE size, placed by `place`, against PyTorch's maps within `tol`.
fn check_alike(what: &str, tol: f64, place: impl Fn(Alike) -> Alike) {
    for size in AlikeSize::ALL {
        let m = place(Alike::load(&shared_models().join("alike"), size).unwrap());
        let (w, h) = match size {
            AlikeSize::T | AlikeSize::L => (64, 48),
            AlikeSize::S | AlikeSize::N => (32, 24),
        };
        for frame in [100, 150] {
            let out = m.dense(&image(&format!("alike/frame{frame}_{w}x{h}.png")), 1).unwrap();
            let dim = m.config().dim;
            assert_eq!((out.dim, out.rows, out.cols), (dim, h, w));
            let key = format!("alike-{size}/frame{frame}");
            let ed = rel_l2(
                &tensor(out.descriptors, &[dim, h, w]),
                &reference("alike", &format!("{key}/descriptors")),
            );
            let es = rel_l2(&tensor(out.scores, &[h, w]), &reference("alike", &format!("{key}/scores")));
            eprintln!("{what} {key}: descriptors rel L2 {ed:.2e}, scores {es:.2e}");
            assert!(
                ed < tol && es < tol,
                "{what} {key}: descriptors {ed:.3e}, scores {es:.3e} (tolerance {tol})"
            );
        }
    }
}

#[test]
fn alike_descriptor_and_score_maps_match_pytorch() {
    require_test_models!();
    check_alike("cpu kernels", TOL, |m| {
        assert_eq!(m.placement(), ("cpu".to_string(), "f32"));
        m
    });
}

#[test]
fn alike_as_candle_tensors_matches_pytorch_too() {
    require_test_models!();
    // What a GPU runs, here on the CPU: same network, candle's ops, f32 and f16.
    check_alike("tensors on cpu", TOL, |m| m.on_tensors(&Device::Cpu, DType::F32).unwrap());
    check_alike("f16 tensors on cpu", HALF_TOL, |m| m.on_tensors(&Device::Cpu, DType::F16).unwrap());
}

#[test]
fn alike_on_a_cuda_gpu_matches_pytorch_in_every_precision() {
    let Some(gpu) = common::cuda_device() else {
        return;
    };
    require_test_models!();
    for (dtype, tol) in GPU_PRECISIONS {
        check_alike(&format!("{dtype:?} on cuda"), tol, |m| {
            let m = m.place(&gpu, dtype).unwrap();
            assert_eq!(m.placement(), ("cuda:0".to_string(), dtype.as_str()));
            m
        });
    }
}

/// XFeat placed by `place` against onnxruntime's maps within `tol`.
fn check_xfeat(what: &str, tol: f64, place: impl Fn(Xfeat) -> Xfeat) {
    let m = place(Xfeat::load(&shared_models().join("xfeat/xfeat_2048_640x360.onnx")).unwrap());
    // The 27 convolutions' weights and biases: the file's 659,294 floats less 12 constants of
    // the keypoint extraction and the input norm.
    assert_eq!(m.parameters(), 659_282);
    for frame in [100, 150] {
        let out = m.dense(&image(&format!("xfeat/frame{frame}_360x640.png"))).unwrap();
        assert_eq!((out.rows, out.cols), (80, 44));
        let key = format!("frame{frame}");
        assert_eq!(out.descriptors.len(), 64 * 80 * 44, "64 channels on the 80 x 44 grid");
        let ed = rel_l2(
            &tensor(out.descriptors, &[64, 80, 44]),
            &reference("xfeat", &format!("{key}/descriptors")),
        );
        let er =
            rel_l2(&tensor(out.reliability, &[80, 44]), &reference("xfeat", &format!("{key}/reliability")));
        eprintln!("{what} xfeat {key}: descriptors rel L2 {ed:.2e}, reliability {er:.2e}");
        assert!(ed < tol && er < tol, "{what} {key}: descriptors {ed:.3e}, reliability {er:.3e}");
        if frame == 100 {
            let ek = rel_l2(
                &tensor(out.keypoint_logits, &[65, 80, 44]),
                &reference("xfeat", "frame100/keypoint_logits"),
            );
            eprintln!("{what} xfeat {key}: keypoint logits rel L2 {ek:.2e}");
            assert!(ek < tol, "{what}: keypoint logits {ek:.3e}");
        }
    }
}

#[test]
fn xfeat_dense_maps_match_onnxruntime() {
    require_test_models!();
    check_xfeat("cpu kernels", TOL, |m| {
        assert_eq!(m.placement(), ("cpu".to_string(), "f32"));
        m
    });
}

#[test]
fn xfeat_as_candle_tensors_matches_onnxruntime_too() {
    require_test_models!();
    check_xfeat("tensors on cpu", TOL, |m| m.on_tensors(&Device::Cpu, DType::F32).unwrap());
    check_xfeat("f16 tensors on cpu", HALF_TOL, |m| m.on_tensors(&Device::Cpu, DType::F16).unwrap());
}

#[test]
fn xfeat_on_a_cuda_gpu_matches_onnxruntime_in_every_precision() {
    let Some(gpu) = common::cuda_device() else {
        return;
    };
    require_test_models!();
    for (dtype, tol) in GPU_PRECISIONS {
        check_xfeat(&format!("{dtype:?} on cuda"), tol, |m| m.place(&gpu, dtype).unwrap());
    }
}

#[test]
fn alike_loading_is_strict_and_names_the_tensor() {
    require_test_models!();
    let dir = shared_models().join("alike");
    let file = dir.join("alike-t.pth");
    let real = gpcr::features::alike::read_pth(&file).unwrap();
    let m = Alike::from_tensors(real.clone(), AlikeSize::T, &file).unwrap();
    assert_eq!(m.parameters(), 83_216, "the authors' count (PROVENANCE.md)");
    // A renamed tensor: missing under its name, and the stray name is refused too.
    let mut t = real.clone();
    let v = t.remove("block3.conv2.weight").unwrap();
    t.insert("block3.conv2.weights".into(), v);
    let e = Alike::from_tensors(t, AlikeSize::T, &file).unwrap_err();
    assert_eq!(e.code, ErrorCode::ModelUnavailable);
    assert_eq!(e.details["tensor"], "block3.conv2.weight", "{}", e.message);
    assert!(e.message.contains("alike-t.pth") && e.message.contains("[32, 32, 3, 3]"), "{}", e.message);
    // A reshaped tensor.
    let mut t = real.clone();
    t.get_mut("convhead2.weight").unwrap().0 = vec![64, 65, 1, 1];
    let e = Alike::from_tensors(t, AlikeSize::T, &file).unwrap_err();
    assert_eq!(e.details["tensor"], "convhead2.weight", "{}", e.message);
    assert!(e.message.contains("[64, 65, 1, 1]") && e.message.contains("[65, 64, 1, 1]"), "{}", e.message);
    // An extra tensor (another variant's head).
    let mut t = real;
    t.insert("convhead1.weight".into(), (vec![64, 64, 1, 1], vec![0.0; 64 * 64]));
    let e = Alike::from_tensors(t, AlikeSize::T, &file).unwrap_err();
    assert_eq!(e.details["tensor"], "convhead1.weight", "{}", e.message);
    // Another size's file: the first tensor whose shape differs is named.
    let tmp = tempfile::tempdir().unwrap();
    std::fs::copy(dir.join("alike-n.pth"), tmp.path().join("alike-t.pth")).unwrap();
    let e = Alike::load(tmp.path(), AlikeSize::T).unwrap_err();
    assert_eq!(e.details["tensor"], "block1.conv1.weight", "{}", e.message);
    let e = Alike::load(tmp.path(), AlikeSize::S).unwrap_err();
    assert!(e.message.contains("alike-s.pth") && e.message.contains("not found"), "{}", e.message);
}

/// The ONNX file decoded, changed by `edit`, written to a temporary file and loaded.
fn load_edited(edit: impl FnOnce(&mut gpcr::features::onnx::ModelProto)) -> gpcr::Error {
    use prost::Message;
    let path = shared_models().join("xfeat/xfeat_2048_640x360.onnx");
    let mut m = gpcr::features::onnx::ModelProto::decode(std::fs::read(path).unwrap().as_slice()).unwrap();
    edit(&mut m);
    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path().join("edited.onnx");
    std::fs::write(&p, m.encode_to_vec()).unwrap();
    let e = Xfeat::load(&p).unwrap_err();
    assert_eq!(e.code, ErrorCode::ModelUnavailable);
    assert!(e.message.contains("edited.onnx"), "{}", e.message);
    e
}

#[test]
fn xfeat_loading_checks_every_shape_and_the_graph_structure() {
    require_test_models!();
    // A weight with another shape.
    let e = load_edited(|m| {
        let g = m.graph.as_mut().unwrap();
        let t = g.initializer.iter_mut().find(|t| t.name == "net.heatmap_head.2.weight").unwrap();
        t.dims = vec![64, 1, 1, 1];
    });
    assert_eq!(e.details["tensor"], "net.heatmap_head.2.weight", "{}", e.message);
    assert!(e.message.contains("[64, 1, 1, 1]") && e.message.contains("[1, 64, 1, 1]"), "{}", e.message);
    // A convolution whose weight is not in the file.
    let e = load_edited(|m| {
        let g = m.graph.as_mut().unwrap();
        g.initializer.retain(|t| t.name != "onnx::Conv_622");
    });
    assert_eq!(e.details["tensor"], "onnx::Conv_622", "{}", e.message);
    // A stride changed.
    let e = load_edited(|m| {
        let g = m.graph.as_mut().unwrap();
        let n = g.node.iter_mut().find(|n| n.name == "/net/block3/block3.0/layer/layer.0/Conv").unwrap();
        n.attribute.iter_mut().find(|a| a.name == "strides").unwrap().ints = vec![1, 1];
    });
    assert_eq!(e.details["node"], "/net/block3/block3.0/layer/layer.0/Conv", "{}", e.message);
    assert!(e.message.contains("strides"), "{}", e.message);
    // Rewired: the fusion block reading x3 alone (its Add skipped).
    let e = load_edited(|m| {
        let g = m.graph.as_mut().unwrap();
        let n = g
            .node
            .iter_mut()
            .find(|n| n.name == "/net/block_fusion/block_fusion.0/layer/layer.0/Conv")
            .unwrap();
        n.input[0] = "/net/block3/block3.2/layer/layer.2/Relu_output_0".into();
    });
    assert!(e.message.contains("block_fusion.0") && e.message.contains("reads relu(conv9)"), "{}", e.message);
    // Not a protobuf, and no file.
    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path().join("x.onnx");
    std::fs::write(&p, b"not a protobuf at all \xff\xff").unwrap();
    assert_eq!(Xfeat::load(&p).unwrap_err().code, ErrorCode::ModelUnavailable);
    let e = Xfeat::load(&tmp.path().join("absent.onnx")).unwrap_err();
    assert!(e.message.contains("absent.onnx") && e.message.contains("not found"), "{}", e.message);
}
