//! Generator behaviour (batching, seeds, progress, cancellation, errors) and the
//! `gpcr generate` / `gpcr models` command lines, on tiny random models.

mod common;

use candle_core::{DType, Device};
use gpcr::error::ErrorCode;
use gpcr::generate::{
    Callbacks, GenerationParams, Generator, NoProgress, PairRequest, Progress, SamplerKind, tiny,
};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

fn fixture(p: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/generate").join(p)
}

fn generator() -> &'static Generator {
    static G: OnceLock<Generator> = OnceLock::new();
    G.get_or_init(|| {
        Generator::load(&fixture("tiny/sd"), &fixture("tiny/controlnet"), &Device::Cpu, DType::F32).unwrap()
    })
}

fn params() -> GenerationParams {
    GenerationParams { steps: 3, width: 64, height: 64, ..Default::default() }
}

fn condition(shift: u32) -> image::RgbImage {
    image::RgbImage::from_fn(64, 128, |u, v| {
        let q = ((u * 3 + v * 2 + shift) % 256) as u8;
        image::Rgb([q, q, q])
    })
}

#[test]
fn a_pair_does_not_depend_on_its_batch_mates() {
    let a = PairRequest { condition: condition(0), seed: 11, init_latents: None };
    let b = PairRequest { condition: condition(90), seed: 12, init_latents: None };
    let alone = generator().generate(&params(), std::slice::from_ref(&a), &NoProgress).unwrap();
    let batch = generator().generate(&params(), &[b, a], &NoProgress).unwrap();
    let diff = alone[0]
        .latents
        .data
        .iter()
        .zip(&batch[1].latents.data)
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max);
    assert!(diff < 1e-4, "max latent difference {diff}");
    assert_eq!(batch[1].seed, 11);
    assert_ne!(batch[0].latents.data, batch[1].latents.data);
    // Same seed, same result; another seed, another result.
    let again =
        generator().generate(&params(), &[PairRequest { seed: 11, ..alone_req() }], &NoProgress).unwrap();
    assert_eq!(again[0].latents, alone[0].latents);
    let other =
        generator().generate(&params(), &[PairRequest { seed: 99, ..alone_req() }], &NoProgress).unwrap();
    assert_ne!(other[0].latents, alone[0].latents);
}

fn alone_req() -> PairRequest {
    PairRequest { condition: condition(0), seed: 0, init_latents: None }
}

#[test]
fn progress_is_reported_and_cancel_stops_between_steps() {
    let steps = AtomicUsize::new(0);
    let cancel = AtomicBool::new(false);
    let on_step = |s: usize, total: usize| {
        assert_eq!(total, 3);
        steps.store(s, Ordering::SeqCst);
        if s == 2 {
            cancel.store(true, Ordering::SeqCst);
        }
    };
    let cb = Callbacks { on_step: &on_step, cancel: &cancel };
    let err = generator().generate(&params(), &[alone_req()], &cb).unwrap_err();
    assert_eq!(err.code, ErrorCode::Canceled);
    assert_eq!(steps.load(Ordering::SeqCst), 2, "stopped after step 2");
    assert!(err.message.contains("before step 3"), "{}", err.message);
}

#[test]
fn dpm_solver_and_no_guidance_run() {
    let p = GenerationParams { scheduler: SamplerKind::DpmSolverPp, guidance_scale: 1.0, ..params() };
    let out = generator().generate(&p, &[alone_req()], &NoProgress).unwrap();
    assert!(out[0].latents.data.iter().all(|v| v.is_finite()));
    // (Its steps match diffusers in generate_parity.rs.) Seeded: the same run is bit-equal; and
    // guidance 1.0 really is the unguided path, not the default scale.
    let again = generator().generate(&p, &[alone_req()], &NoProgress).unwrap();
    assert_eq!(again[0].latents.data, out[0].latents.data);
    let guided = GenerationParams { scheduler: SamplerKind::DpmSolverPp, ..params() };
    assert_ne!(guided.guidance_scale, 1.0);
    let g = generator().generate(&guided, &[alone_req()], &NoProgress).unwrap();
    assert_ne!(g[0].latents.data, out[0].latents.data, "guidance changes the result");
}

#[test]
fn bad_requests_are_rejected_clearly() {
    let g = generator();
    let wrong = PairRequest { condition: image::RgbImage::new(64, 64), seed: 0, init_latents: None };
    let e = g.generate(&params(), &[wrong], &NoProgress).unwrap_err();
    assert_eq!(e.code, ErrorCode::InvalidArgument);
    assert!(e.message.contains("64x128"), "{}", e.message);
    let e = g.generate(&GenerationParams { width: 60, ..params() }, &[alone_req()], &NoProgress).unwrap_err();
    assert!(e.message.contains("multiple of 8"), "{}", e.message);
}

#[test]
fn missing_weights_say_which_file_and_why() {
    let dir = tempfile::tempdir().unwrap();
    let e = Generator::load(&dir.path().join("nope"), &fixture("tiny/controlnet"), &Device::Cpu, DType::F32)
        .err()
        .unwrap();
    assert_eq!(e.code, ErrorCode::ModelUnavailable);
    assert!(e.message.contains("nope") && e.message.contains("absent"), "{}", e.message);
    // A folder without unet/config.json.
    let m = tiny::init_tiny(dir.path(), 0).unwrap();
    std::fs::remove_file(m.sd.join("unet/config.json")).unwrap();
    let e = Generator::load(&m.sd, &m.controlnet, &Device::Cpu, DType::F32).err().unwrap();
    assert!(
        e.message.contains("unet/config.json") && e.message.contains("weights are absent"),
        "{}",
        e.message
    );
    // A UNet folder given as the ControlNet.
    let e = Generator::load(&fixture("tiny/sd"), &m.sd.join("vae"), &Device::Cpu, DType::F32).err().unwrap();
    assert_eq!(e.code, ErrorCode::ModelUnavailable);
}

#[test]
fn decoder_features_of_an_image() {
    let img = image::RgbImage::from_fn(64, 64, |u, v| image::Rgb([(u * 4) as u8, (v * 4) as u8, 128]));
    let p = gpcr::generate::FeatureParams {
        prompt: "a room".into(),
        control: Some((img.clone(), 1.0)),
        ..Default::default()
    };
    let f = generator().decoder_features(&img, &p).unwrap();
    let dims: Vec<(usize, usize, usize)> = f.iter().map(|m| (m.channels, m.height, m.width)).collect();
    assert_eq!(dims, vec![(64, 4, 4), (32, 8, 8), (32, 8, 8)]);
    assert!(f.iter().all(|m| m.data.len() == m.channels * m.height * m.width));
}

struct Count(AtomicUsize);
impl Progress for Count {
    fn on_step(&self, _: usize, _: usize) {
        self.0.fetch_add(1, Ordering::SeqCst);
    }
}

#[test]
fn generator_can_live_on_a_worker_thread() {
    fn send_sync<T: Send + Sync>() {}
    send_sync::<Generator>();
    send_sync::<gpcr::generate::PairOutput>();
}

#[test]
fn empty_batch_is_empty() {
    let c = Count(AtomicUsize::new(0));
    assert!(generator().generate(&params(), &[], &c).unwrap().is_empty());
    assert_eq!(c.0.load(Ordering::SeqCst), 0);
}

fn gpcr() -> Command {
    Command::new(env!("CARGO_BIN_EXE_gpcr"))
}

/// `gpcr generate` on the models of `init-tiny` and two depth PNGs.
fn generate_depths(models: &Path, a: &Path, b: &Path) -> Command {
    let mut c = gpcr();
    c.args(["generate", "--sd"]).arg(models.join("sd")).arg("--controlnet").arg(models.join("controlnet"));
    c.arg("--source-depth").arg(a).arg("--target-depth").arg(b);
    c
}

fn write_depth(path: &Path, f: impl Fn(u32, u32) -> u16) {
    let img =
        image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_fn(64, 64, |u, v| image::Luma([f(u, v)]));
    img.save(path).unwrap();
}

#[test]
fn cli_init_tiny_then_generate_writes_every_file() {
    let dir = tempfile::tempdir().unwrap();
    let models = dir.path().join("models");
    let st = gpcr().args(["models", "init-tiny"]).arg(&models).status().unwrap();
    assert!(st.success());
    let (a, b) = (dir.path().join("a.png"), dir.path().join("b.png"));
    write_depth(&a, |u, _| if u < 5 { 0 } else { 1000 + 10 * u as u16 });
    write_depth(&b, |_, v| 1200 + 7 * v as u16);
    let out = dir.path().join("out");
    let o = generate_depths(&models, &a, &b)
        .args(["--steps", "2", "--width", "64", "--height", "64", "--seed", "5", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for f in ["source.png", "target.png", "canvas.png", "condition.png", "latents.npy", "generation.json"] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    let (shape, data) = gpcr::generate::npy::read_f32(&out.join("latents.npy")).unwrap();
    assert_eq!(shape, vec![1, 4, 16, 8]);
    let cond = image::open(out.join("condition.png")).unwrap().to_rgb8();
    assert_eq!(cond.dimensions(), (64, 128));
    assert_eq!(cond.get_pixel(0, 0).0, [0, 0, 0], "invalid depth is 0");
    // The final latents fed back as initial latents with 1 step run (shape check of --init-latents).
    let o = generate_depths(&models, &a, &b)
        .args([
            "--steps",
            "1",
            "--width",
            "64",
            "--height",
            "64",
            "--scheduler",
            "dpm-solver++",
            "--init-latents",
        ])
        .arg(out.join("latents.npy"))
        .arg("--out")
        .arg(dir.path().join("out2"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(data.len(), 4 * 16 * 8);
    // The second run read those latents: the same step from the seed's own noise differs.
    let (shape2, resumed) = gpcr::generate::npy::read_f32(&dir.path().join("out2/latents.npy")).unwrap();
    assert_eq!(shape2, shape);
    assert!(resumed.iter().all(|v| v.is_finite()));
    let o = generate_depths(&models, &a, &b)
        .args(["--steps", "1", "--width", "64", "--height", "64", "--scheduler", "dpm-solver++", "--out"])
        .arg(dir.path().join("out3"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (_, fresh) = gpcr::generate::npy::read_f32(&dir.path().join("out3/latents.npy")).unwrap();
    let moved: f32 = resumed.iter().zip(&fresh).map(|(a, b)| (a - b).abs()).sum::<f32>() / fresh.len() as f32;
    assert!(moved > 1e-3, "--init-latents changed nothing (mean difference {moved})");
}

#[test]
fn cli_without_weights_says_generation_is_unavailable() {
    let o = gpcr()
        .args(["generate", "--source-depth", "a.png", "--target-depth", "b.png", "--out", "x"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(ErrorCode::ModelUnavailable.exit_code()));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("generation is unavailable") && err.contains("model_unavailable"), "{err}");
}

#[test]
fn cli_generate_from_clouds_reports_the_virtual_camera() {
    let dir = tempfile::tempdir().unwrap();
    let models = tiny::init_tiny(&dir.path().join("m"), 1).unwrap();
    let mut ply = String::from(
        "ply\nformat ascii 1.0\nelement vertex 400\nproperty float x\nproperty float y\nproperty float z\nend_header\n",
    );
    for i in 0..400 {
        ply.push_str(&format!(
            "{} {} {}\n",
            (i % 20) as f32 * 0.1 - 1.0,
            (i / 20) as f32 * 0.1 - 1.0,
            2.0 + (i % 7) as f32 * 0.05
        ));
    }
    let p = dir.path().join("c.ply");
    std::fs::write(&p, ply).unwrap();
    let o = gpcr()
        .args(["generate", "--sd"])
        .arg(&models.sd)
        .arg("--controlnet")
        .arg(&models.controlnet)
        .arg("--source")
        .arg(&p)
        .arg("--target")
        .arg(&p)
        .args(["--steps", "1", "--width", "64", "--height", "64", "--out"])
        .arg(dir.path().join("o"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(text.contains("virtual pinhole at the sensor origin"), "{text}");
}

#[test]
fn register_with_the_generator_uses_generated_views_and_stays_right() {
    // A real 3DMatch pair (no camera, no colour): auto image source means generated images,
    // rendered through virtual cameras. Random tiny weights give meaningless images, so the
    // fused sets must not pull the estimate away from ground truth (the fallback rule).
    require_test_data!();
    let data = common::shared_data().join("3dmatch-fragment-pairs/geotransformer-demo");
    let dir = tempfile::tempdir().unwrap();
    let images = dir.path().join("images");
    let out = Command::new(env!("CARGO_BIN_EXE_gpcr"))
        .arg("register")
        .arg(data.join("src.npy"))
        .arg(data.join("ref.npy"))
        .arg("--sd")
        .arg(fixture("tiny/sd"))
        .arg("--controlnet")
        .arg(fixture("tiny/controlnet"))
        .args(["--gen-width", "64", "--gen-height", "48", "--steps", "2", "--voxel", "0.05", "--seed", "5"])
        .args(["--image-features", "sd,color", "--format", "json", "--write-images"])
        .arg(&images)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stderr).contains("denoising step 2/2"));
    let doc: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let g = &doc["generation"];
    assert_eq!(g["ran"], true, "{g}");
    assert_eq!(g["seed"], 5);
    let f = &doc["result"]["fusion"];
    assert_eq!(f["image_source"], "generated", "{f}");
    assert!(f["why"].as_str().unwrap().contains("virtual"), "{f}");
    let labels: Vec<String> = f["sets"].as_array().unwrap().iter().map(|s| s["label"].to_string()).collect();
    assert!(labels.len() >= 3, "geometry plus fused sets from the generated views: {labels:?}");
    let rows: [[f64; 4]; 4] = serde_json::from_value(doc["result"]["transform"].clone()).unwrap();
    let t = gpcr::register::Transform::from_fn(|i, j| rows[i][j]);
    let (re, te) = gpcr::eval::pose_errors(&t, &common::npy_matrix(&data.join("gt.npy")));
    assert!(re < 5.0 && te < 0.15, "rotation error {re:.2} deg, translation error {te:.3} m");
    for (name, (w, h)) in
        [("condition", (64, 96)), ("canvas", (64, 96)), ("source", (64, 48)), ("target", (64, 48))]
    {
        let img = image::open(images.join(format!("{name}.png"))).unwrap();
        assert_eq!((img.width(), img.height()), (w, h), "{name}.png");
    }
}

#[test]
fn register_refuses_generated_images_without_weights() {
    require_test_data!();
    let data = common::shared_data().join("3dmatch-fragment-pairs/geotransformer-demo");
    let out = Command::new(env!("CARGO_BIN_EXE_gpcr"))
        .arg("register")
        .arg(data.join("src.npy"))
        .arg(data.join("ref.npy"))
        .args(["--image-source", "generated"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("model_unavailable") && err.contains("--sd"), "{err}");
}
