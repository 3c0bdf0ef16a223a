//! Image-feature fusion on real 7-Scenes frames (colour and depth from ../shared/data) and the
//! command line's fusion options.

mod common;

use common::*;
use gpcr::cloud::PointCloud;
use gpcr::cloud::io::{ReadOptions, read_cloud};
use gpcr::engine::{CloudInput, LoadedModels, ModelConfig, Registrar, Request, RequestOptions};
use gpcr::eval::pose_errors;
use gpcr::features::backends::WeightsPath;
use gpcr::features::{FusionStrategy, ImageBackend, ImageSource};
use gpcr::register::params::RegistrationParams;
use gpcr::register::pipeline::{Quiet, register};
use gpcr::register::result::{ImageOrigin, ImageSourceUsed, RegistrationResult};
use gpcr::register::sets::MatchSetLabel;
use std::process::Command;

fn color(i: usize) -> image::RgbImage {
    image::open(frame_path(i, "color.jpg")).unwrap().to_rgb8()
}

type Images = (Option<image::RgbImage>, Option<image::RgbImage>);

fn images(s: usize, t: usize) -> Images {
    (Some(color(s)), Some(color(t)))
}

fn options(b: &[ImageBackend], f: FusionStrategy) -> RequestOptions {
    RequestOptions {
        image_source: Some(ImageSource::Color),
        image_features: Some(b.to_vec()),
        fusion: Some(vec![f]),
        ..Default::default()
    }
}

/// A registrar with no models, or with the tiny random DINOv2 of the parity fixture.
fn registrar(dinov2: bool) -> Registrar {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/dinov2/tiny");
    let cfg = match dinov2 {
        true => ModelConfig::default().with_weights(ImageBackend::Dinov2, WeightsPath::new(dir)),
        false => ModelConfig::default(),
    };
    let defaults = gpcr::engine::RequestDefaults::from_settings(&gpcr::config::Settings::defaults());
    Registrar::new(LoadedModels::load(&cfg).unwrap(), defaults)
}

/// The use case end to end: plan, then run (no generator here).
fn register_fused(
    r: &Registrar,
    s: &PointCloud,
    t: &PointCloud,
    (source_image, target_image): Images,
    options: RequestOptions,
) -> gpcr::Result<RegistrationResult> {
    let input = |c: &PointCloud| CloudInput {
        name: "frame".into(),
        cloud: c.clone(),
        load: load_report(c),
        upload: None,
    };
    let plan = r.plan(Request { source: input(s), target: input(t), source_image, target_image, options })?;
    Ok(r.run(&plan, None, &Quiet)?.result)
}

fn load_report(c: &PointCloud) -> gpcr::cloud::io::LoadReport {
    gpcr::cloud::io::LoadReport {
        format: gpcr::cloud::io::Format::DepthPng,
        has_normals: false,
        has_colors: c.colors.is_some(),
        sanitize: Default::default(),
    }
}

#[test]
fn every_combination_registers_an_overlapping_pair_and_reports_its_choice() {
    require_test_data!();
    let (s, t) = (frame_cloud(100), frame_cloud(150));
    let gt = frame_gt(100, 150);
    let reg = registrar(false);
    let combos = [
        (vec![ImageBackend::Color], FusionStrategy::Concat, "concat"),
        (vec![ImageBackend::Color], FusionStrategy::NoisyAnd, "noisy_and"),
        (vec![ImageBackend::Keypoints], FusionStrategy::None, "keypoints"),
    ];
    for (b, f, label) in combos {
        let r = register_fused(&reg, &s, &t, images(100, 150), options(&b, f)).unwrap();
        let (re, te) = pose_errors(&as_matrix(&r.transform), &gt);
        assert!(r.success && re < 3.0 && te < 0.08, "{label}: {re:.2} deg {te:.3} m");
        let f = r.fusion.as_ref().expect("fusion report");
        assert_eq!(f.image_source, ImageSourceUsed::Color);
        assert_eq!(
            (f.source_view, f.target_view),
            (Some(ImageOrigin::UploadedImage), Some(ImageOrigin::UploadedImage))
        );
        assert_eq!(f.sets[0].label, MatchSetLabel::Geometry);
        assert!(
            f.sets.iter().any(|x| x.label.to_string() == label && x.matches > 0),
            "{label}: {:?}",
            f.sets
        );
        assert_eq!(f.winner, r.match_set);
        assert!(!f.why.is_empty());
        let doc = serde_json::to_value(&r).unwrap();
        assert_eq!(doc["fusion"]["winner"], r.match_set.to_string());
    }
}

#[test]
fn per_point_colours_are_an_image_source_too() {
    require_test_data!();
    // Depth PNG + colour image read together: the colours live on the points, no image is kept.
    let cloud = |i: usize| {
        let o = ReadOptions {
            intrinsics: Some(kinect()),
            color_image: Some(std::fs::read(frame_path(i, "color.jpg")).unwrap()),
            ..Default::default()
        };
        read_cloud(&frame_path(i, "depth.png"), &o).unwrap().0
    };
    let (s, t) = (cloud(300), cloud(340));
    let o = RequestOptions { image_source: Some(ImageSource::Auto), ..Default::default() };
    let r = register_fused(&registrar(false), &s, &t, (None, None), o).unwrap();
    let f = r.fusion.as_ref().unwrap();
    assert_eq!(
        (f.source_view, f.target_view),
        (Some(ImageOrigin::PointColors), Some(ImageOrigin::PointColors))
    );
    assert_eq!(f.backends, vec![ImageBackend::Color]);
    let (re, te) = pose_errors(&as_matrix(&r.transform), &frame_gt(300, 340));
    assert!(re < 3.0 && te < 0.1, "{re:.2} deg {te:.3} m");
}

#[test]
fn without_colour_auto_is_exactly_geometry() {
    require_test_data!();
    let (s, t) = (frame_cloud(100), frame_cloud(150));
    let p = RegistrationParams { max_reported_correspondences: 1000, ..Default::default() };
    let reg = registrar(false);
    let fused = register_fused(&reg, &s, &t, (None, None), RequestOptions::default()).unwrap();
    let plain = register(&s, &t, &p, &Quiet).unwrap();
    assert_eq!(fused.transform, plain.transform, "same seed, same sets, same result");
    let f = fused.fusion.unwrap();
    assert_eq!(f.image_source, ImageSourceUsed::None);
    assert!(f.why.contains("no colour for both views"), "{}", f.why);
    assert_eq!(
        (f.winner, serde_json::to_value(&f).unwrap()["strategy"].clone()),
        (MatchSetLabel::Geometry, serde_json::json!([]))
    );
    // Asking for colour explicitly is refused at planning, saying what is missing.
    let o = RequestOptions { image_source: Some(ImageSource::Color), ..Default::default() };
    let e = register_fused(&reg, &s, &t, (None, None), o).unwrap_err();
    assert!(e.message.contains("neither a colour image nor per-point colours"), "{}", e.message);
}

#[test]
fn learned_backends_and_generated_images_refuse_without_weights() {
    require_test_data!();
    let (s, t) = (frame_cloud(100), frame_cloud(150));
    let reg = registrar(false);
    for b in [ImageBackend::Dinov2, ImageBackend::Sd] {
        let o = options(&[b], FusionStrategy::Concat);
        let e = register_fused(&reg, &s, &t, images(100, 150), o).unwrap_err();
        assert_eq!(e.code, gpcr::ErrorCode::ModelUnavailable);
        assert!(e.message.contains("weights configured"), "{}", e.message);
    }
    let o = RequestOptions { image_source: Some(ImageSource::Generated), ..Default::default() };
    let e = register_fused(&reg, &s, &t, images(100, 150), o).unwrap_err();
    assert!(e.message.contains("no diffusion weights configured"), "{}", e.message);
}

fn gpcr() -> Command {
    Command::new(env!("CARGO_BIN_EXE_gpcr"))
}

/// `gpcr register --format json` on Kinect frames 100 and 150 with their colour images.
fn register_colour_pair() -> Command {
    let mut c = gpcr();
    c.args(["register", "--format", "json", "--intrinsics", "585,585,320,240"]);
    c.arg(frame_path(100, "depth.png")).arg(frame_path(150, "depth.png"));
    c.arg("--source-color").arg(frame_path(100, "color.jpg"));
    c.arg("--target-color").arg(frame_path(150, "color.jpg"));
    c
}

#[test]
fn cli_register_takes_fusion_flags_and_reports_them() {
    require_test_data!();
    let dir = tempfile::tempdir().unwrap();
    let aligned = dir.path().join("aligned.ply");
    let out = register_colour_pair()
        .args(["--image-source", "color", "--image-features", "color", "--fusion", "concat"])
        .args(["--fusion-weight", "0.6", "--fusion-set", "color.shells=3"])
        .arg("--write-aligned")
        .arg(&aligned)
        .args(["--aligned-colors", "image"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let doc: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let f = &doc["result"]["fusion"];
    assert_eq!(f["strategy"], serde_json::json!(["concat"]));
    assert_eq!(f["backends"][0], "color");
    assert!(f["sets"].as_array().unwrap().iter().any(|s| s["label"] == "concat"));
    // XYZ-RGB output: the points carry their images' colours, not the two tints.
    let (merged, _) = read_cloud(&aligned, &ReadOptions::default()).unwrap();
    let colors = merged.colors.unwrap();
    let distinct: std::collections::HashSet<[u8; 3]> = colors.iter().copied().collect();
    assert!(distinct.len() > 1000, "{} distinct colours", distinct.len());

    let bad = gpcr()
        .args(["register", "--intrinsics", "585,585,320,240", "--image-features", "dinov2"])
        .arg(frame_path(100, "depth.png"))
        .arg(frame_path(150, "depth.png"))
        .arg("--source-color")
        .arg(frame_path(100, "color.jpg"))
        .output()
        .unwrap();
    assert_eq!(bad.status.code(), Some(5), "model_unavailable");
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.contains("dinov2") && err.contains("weights"), "{err}");
    let bad = gpcr().args(["register", "a.ply", "b.ply", "--fusion", "sum"]).output().unwrap();
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.contains("\"sum\"") && err.contains("concat") && err.contains("noisy_and"), "{err}");
}

#[test]
fn cli_eval_uses_the_pair_colour_images() {
    require_test_data!();
    // A two-pair suite in the shared benchmark layout, written from the real frames.
    let dir = tempfile::tempdir().unwrap();
    let k = kinect();
    std::fs::write(
        dir.path().join("pairs.tsv"),
        "id\tsource_frame\ttarget_frame\n000\t100\t150\n001\t300\t340\n",
    )
    .unwrap();
    for (id, s, t) in [("000", 100, 150), ("001", 300, 340)] {
        let d = dir.path().join(id);
        std::fs::create_dir(&d).unwrap();
        for (role, i) in [("source", s), ("target", t)] {
            let cloud = frame_cloud(i);
            std::fs::write(d.join(format!("{role}.ply")), gpcr::cloud::io::encode_ply(&cloud)).unwrap();
            std::fs::copy(frame_path(i, "color.jpg"), d.join(format!("{role}.color.jpg"))).unwrap();
        }
        let cam = serde_json::json!({"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "width": 640, "height": 480, "depth_scale": 1000.0});
        std::fs::write(d.join("camera.json"), cam.to_string()).unwrap();
        let gt = frame_gt(s, t);
        let text: String = (0..4)
            .map(|r| format!("{} {} {} {}\n", gt[(r, 0)], gt[(r, 1)], gt[(r, 2)], gt[(r, 3)]))
            .collect();
        std::fs::write(d.join("gt.txt"), text).unwrap();
    }
    let results = dir.path().join("results.jsonl");
    let out =
        gpcr().arg("eval").arg(dir.path()).arg("--out").arg(&results).arg("--summary").output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stdout).contains("RR(15deg,30cm) 100.0"));
    for line in std::fs::read_to_string(&results).unwrap().lines() {
        let r: serde_json::Value = serde_json::from_str(line).unwrap();
        assert_eq!(r["fusion"]["source_view"], "uploaded_image", "{line}");
        assert_eq!(r["fusion"]["strategy"], serde_json::json!(["noisy_and"]), "{line}");
        assert!(r["match_set"].is_string());
    }
}

#[test]
fn cli_register_runs_dinov2_features_from_a_weights_folder() {
    require_test_data!();
    // The tiny random DINOv2 of the parity fixture: the real loader and backend through the
    // whole fusion; random features must not pull the estimate away from ground truth.
    let weights = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/dinov2/tiny");
    let out = register_colour_pair()
        .args(["--seed", "2", "--image-features", "dinov2", "--fusion", "noisy-and", "--dinov2", weights])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let doc: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let f = &doc["result"]["fusion"];
    assert_eq!(f["backends"][0], "dinov2", "{f}");
    let set = f["sets"].as_array().unwrap().iter().find(|s| s["stats"]["backend"] == "dinov2").unwrap();
    assert!(set["stats"]["valid_points"][0].as_u64().unwrap() > 100, "{set}");
    let rows: [[f64; 4]; 4] = serde_json::from_value(doc["result"]["transform"].clone()).unwrap();
    let (re, te) = pose_errors(&as_matrix(&rows), &frame_gt(100, 150));
    assert!(re < 3.0 && te < 0.08, "{re} deg {te} m");
}

#[test]
fn two_dense_backends_keep_apart_and_the_winner_reports_its_own_correspondences() {
    require_test_data!();
    // Colour and (tiny random) DINOv2 each fused both ways: four dense sets besides geometry.
    // Each needs its own label, and the reported correspondences must be the winning set's own
    // (they once came from the first set sharing its label, and indexed past its end).
    let o = RequestOptions {
        image_source: Some(ImageSource::Color),
        image_features: Some(vec![ImageBackend::Color, ImageBackend::Dinov2]),
        fusion: Some(vec![FusionStrategy::NoisyAnd, FusionStrategy::Concat]),
        fallback: Some(false),
        ..Default::default()
    };
    let p = RegistrationParams::default();
    let r =
        register_fused(&registrar(true), &frame_cloud(100), &frame_cloud(150), images(100, 150), o).unwrap();
    let f = r.fusion.as_ref().unwrap();
    let labels: Vec<String> = f.sets.iter().map(|s| s.label.to_string()).collect();
    assert_eq!(labels, ["geometry", "color+noisy_and", "color+concat", "dinov2+noisy_and", "dinov2+concat"]);
    assert!(
        labels.contains(&r.match_set.to_string()) && f.winner == r.match_set,
        "{} {labels:?}",
        r.match_set
    );
    // Inliers are decided on voxel centroids and reported as each voxel's original point, which
    // lies within a voxel diagonal of it on either side.
    let (v, inlier_dist) = (r.voxel.voxel, (p.inlier_factor * r.voxel.voxel as f64) as f32);
    assert!(r.correspondences.len() >= 6, "{}", r.correspondences.len());
    for c in &r.correspondences {
        assert!(c.residual <= inlier_dist + 2.0 * v, "{c:?} beyond {inlier_dist} + 2 voxels");
    }
    let (re, te) = pose_errors(&as_matrix(&r.transform), &frame_gt(100, 150));
    assert!(r.success && re < 3.0 && te < 0.08, "{re} deg {te} m");
}
