//! The trained ALIKE and XFeat backends inside a registration: real 7-Scenes frames and colour,
//! the weights from ../shared/models; without weights they are refused at planning.

mod common;

use common::*;
use gpcr::cloud::PointCloud;
use gpcr::engine::{CloudInput, LoadedModels, ModelConfig, Registrar, Request, RequestOptions};
use gpcr::eval::pose_errors;
use gpcr::features::backends::WeightsPath;
use gpcr::features::{FusionStrategy, ImageBackend, ImageSource};
use gpcr::register::pipeline::Quiet;
use std::process::Command;

fn color(i: usize) -> image::RgbImage {
    image::open(frame_path(i, "color.jpg")).unwrap().to_rgb8()
}

fn registrar(models: bool) -> Registrar {
    registrar_on(models, ModelConfig::default())
}

/// The registrar with the trained weights (when `models`) loaded as `base` says (device, dtype).
fn registrar_on(models: bool, base: ModelConfig) -> Registrar {
    let m = shared_models();
    let cfg = match models {
        true => base
            .with_weights(ImageBackend::Alike, WeightsPath::new(m.join("alike")))
            .with_weights(ImageBackend::Xfeat, WeightsPath::new(m.join("xfeat/xfeat_2048_640x360.onnx"))),
        false => base,
    };
    let defaults = gpcr::engine::RequestDefaults::from_settings(&gpcr::config::Settings::defaults());
    Registrar::new(LoadedModels::load(&cfg).unwrap(), defaults)
}

fn options(b: ImageBackend, f: FusionStrategy) -> RequestOptions {
    RequestOptions {
        image_source: Some(ImageSource::Color),
        image_features: Some(vec![b]),
        fusion: Some(vec![f]),
        ..Default::default()
    }
}

fn register(
    r: &Registrar,
    s: usize,
    t: usize,
    o: RequestOptions,
) -> gpcr::Result<gpcr::register::result::RegistrationResult> {
    let input = |c: PointCloud| CloudInput {
        name: "frame".into(),
        upload: None,
        load: gpcr::cloud::io::LoadReport {
            format: gpcr::cloud::io::Format::DepthPng,
            has_normals: false,
            has_colors: false,
            sanitize: Default::default(),
        },
        cloud: c,
    };
    let plan = r.plan(Request {
        source: input(frame_cloud(s)),
        target: input(frame_cloud(t)),
        source_image: Some(color(s)),
        target_image: Some(color(t)),
        options: o,
    })?;
    Ok(r.run(&plan, None, &Quiet)?.result)
}

#[test]
fn alike_and_xfeat_register_a_real_pair_within_5_deg_15_cm() {
    require_test_data!();
    require_test_models!();
    let reg = registrar(true);
    let caps = reg.capabilities();
    for (name, licence) in [("alike", "BSD-3-Clause"), ("xfeat", "Apache-2.0")] {
        let m = caps.models.iter().find(|m| m.name == name).unwrap();
        assert!(m.loaded && m.licence.as_deref() == Some(licence) && m.parameters.unwrap() > 80_000, "{m:?}");
    }
    let gt = frame_gt(100, 150);
    for b in [ImageBackend::Alike, ImageBackend::Xfeat] {
        for f in [FusionStrategy::NoisyAnd, FusionStrategy::Concat] {
            let r = register(&reg, 100, 150, options(b, f)).unwrap();
            let (re, te) = pose_errors(&common::as_matrix(&r.transform), &gt);
            eprintln!("{b} + {f}: {re:.2} deg, {te:.3} m, winner {}", r.match_set);
            assert!(r.success && re < 5.0 && te < 0.15, "{b} + {f}: {re:.2} deg {te:.3} m");
            let fusion = r.fusion.as_ref().unwrap();
            assert_eq!(fusion.backends, vec![b]);
            assert!(
                fusion.sets.iter().any(|s| s.label.to_string() == f.to_string() && s.matches > 0),
                "{:?}",
                fusion.sets
            );
        }
    }
}

/// On a GPU (cuda build), in f32 and f16: the models say where they run, and the same pair
/// registers within 5 deg / 15 cm with each backend.
#[test]
fn alike_and_xfeat_on_a_cuda_gpu_register_a_real_pair_in_f32_and_f16() {
    if common::cuda_device().is_none() {
        return;
    }
    require_test_data!();
    require_test_models!();
    use gpcr::engine::choices::{DeviceChoice, Precision};
    let gt = frame_gt(100, 150);
    for (precision, name) in [(Precision::F32, "f32"), (Precision::F16, "f16")] {
        let reg = registrar_on(
            true,
            ModelConfig { device: DeviceChoice::Cuda(0), precision, ..Default::default() },
        );
        let caps = reg.capabilities();
        for m in caps.models.iter().filter(|m| m.name == "alike" || m.name == "xfeat") {
            assert_eq!((m.device.as_deref(), m.dtype.as_deref()), (Some("cuda:0"), Some(name)), "{m:?}");
        }
        let memory = caps.device_memory.as_ref().expect("the GPU's memory");
        assert!(memory.total_bytes > 1 << 30 && memory.name.contains("NVIDIA"), "{memory:?}");
        for b in [ImageBackend::Alike, ImageBackend::Xfeat] {
            let r = register(&reg, 100, 150, options(b, FusionStrategy::NoisyAnd)).unwrap();
            let (re, te) = pose_errors(&common::as_matrix(&r.transform), &gt);
            eprintln!("{b} on cuda in {name}: {re:.2} deg, {te:.3} m");
            assert!(r.success && re < 5.0 && te < 0.15, "{b} {name}: {re:.2} deg {te:.3} m");
        }
    }
}

#[test]
fn with_alike_loaded_the_default_for_colour_pairs_is_alike_concat() {
    require_test_data!();
    require_test_models!();
    let r = register(&registrar(true), 100, 150, RequestOptions::default()).unwrap();
    let f = r.fusion.as_ref().unwrap();
    assert_eq!(f.backends, vec![ImageBackend::Alike]);
    assert!(f.sets.iter().any(|s| s.label.to_string() == "concat"), "{:?}", f.sets);
    // Without ALIKE the default stays colour + noisy-AND.
    let r = register(&registrar(false), 100, 150, RequestOptions::default()).unwrap();
    assert_eq!(r.fusion.as_ref().unwrap().backends, vec![ImageBackend::Color]);
}

#[test]
fn without_weights_alike_and_xfeat_are_model_unavailable_up_front() {
    require_test_data!();
    let reg = registrar(false);
    for b in [ImageBackend::Alike, ImageBackend::Xfeat] {
        let e = register(&reg, 100, 150, options(b, FusionStrategy::NoisyAnd)).unwrap_err();
        assert_eq!(e.code, gpcr::ErrorCode::ModelUnavailable);
        assert!(
            e.message.contains(&format!("\"{b}\"")) && e.message.contains("weights configured"),
            "{}",
            e.message
        );
        assert_eq!(e.details["image_features"], b.to_string());
    }
}

#[test]
fn cli_register_loads_alike_and_xfeat_from_flags() {
    require_test_data!();
    require_test_models!();
    let m = shared_models();
    let out = Command::new(env!("CARGO_BIN_EXE_gpcr"))
        .args(["register", "--format", "json", "--intrinsics", "585,585,320,240"])
        .arg(frame_path(100, "depth.png"))
        .arg(frame_path(150, "depth.png"))
        .arg("--source-color")
        .arg(frame_path(100, "color.jpg"))
        .arg("--target-color")
        .arg(frame_path(150, "color.jpg"))
        .args(["--image-features", "alike,xfeat", "--fusion", "noisy_and", "--alike-size", "t"])
        .arg("--alike")
        .arg(m.join("alike"))
        .arg("--xfeat")
        .arg(m.join("xfeat/xfeat_2048_640x360.onnx"))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let doc: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let f = &doc["result"]["fusion"];
    assert_eq!(f["backends"], serde_json::json!(["alike", "xfeat"]));
    let labels: Vec<&str> =
        f["sets"].as_array().unwrap().iter().filter_map(|s| s["label"].as_str()).collect();
    assert!(labels.contains(&"alike+noisy_and") && labels.contains(&"xfeat+noisy_and"), "{labels:?}");
    // Asking without the flag is refused, saying which flag to pass.
    let out = Command::new(env!("CARGO_BIN_EXE_gpcr"))
        .args(["register", "--intrinsics", "585,585,320,240"])
        .arg(frame_path(100, "depth.png"))
        .arg(frame_path(150, "depth.png"))
        .arg("--source-color")
        .arg(frame_path(100, "color.jpg"))
        .arg("--target-color")
        .arg(frame_path(150, "color.jpg"))
        .args(["--image-features", "xfeat"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("--xfeat FILE"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}
