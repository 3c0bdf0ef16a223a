//! Parity with diffusers 0.43 / transformers 5 (PyTorch 2.15, f32, CPU) on the tiny random
//! SD-shaped model of tests/fixtures/generate (made once by make.py; torch is never needed here).
//!
//! Tolerance: relative L2 error (||ours - ref|| / ||ref||) below 2e-5 for everything, about ten
//! times the largest measured (2.2e-6; f32 rounding: different summation orders in matmul, conv
//! and softmax; f32 exp/sin in the timestep embedding), so a real regression fails. Token ids
//! must match exactly.

mod common;

use candle_core::{DType, Device, IndexOp, Tensor};
use common::rel_l2;
use gpcr::generate::scheduler::{self, Ddim, SamplerKind};
use gpcr::generate::unet::ControlResiduals;
use gpcr::generate::{Generator, Latents, NoProgress, PairRequest};
use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::OnceLock;

const TOL: f64 = 2e-5;

fn fixture(p: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/generate").join(p)
}

fn reference() -> &'static HashMap<String, Tensor> {
    static R: OnceLock<HashMap<String, Tensor>> = OnceLock::new();
    R.get_or_init(|| candle_core::safetensors::load(fixture("reference.safetensors"), &Device::Cpu).unwrap())
}

fn r(name: &str) -> Tensor {
    reference().get(name).unwrap_or_else(|| panic!("reference has no {name}")).clone()
}

fn generator() -> &'static Generator {
    static G: OnceLock<Generator> = OnceLock::new();
    G.get_or_init(|| {
        Generator::load(&fixture("tiny/sd"), &fixture("tiny/controlnet"), &Device::Cpu, DType::F32).unwrap()
    })
}

fn close(what: &str, ours: &Tensor, want: &Tensor) {
    let e = rel_l2(ours, want);
    eprintln!("{what}: relative L2 error {e:.2e}");
    assert!(e < TOL, "{what}: relative L2 error {e:.3e} >= {TOL}");
}

fn prompts() -> Vec<String> {
    let f = std::fs::read(fixture("reference.safetensors")).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&f).unwrap();
    let text = meta.metadata().as_ref().unwrap()["prompts"].clone();
    serde_json::from_str(&text).unwrap()
}

#[test]
fn token_ids_match_transformers_clip_tokenizer() {
    let want: Vec<Vec<i64>> = r("token_ids").to_vec2().unwrap();
    for (p, w) in prompts().iter().zip(want) {
        let ids: Vec<i64> = generator().token_ids(p).unwrap().into_iter().map(i64::from).collect();
        assert_eq!(ids, w, "prompt {p:?}");
    }
}

/// Opt-in: the full 49408-token CLIP vocabulary (not committed: see make.py --real-clip).
#[test]
#[ignore = "needs GPCR_REAL_CLIP_DIR, a real CLIP tokenizer folder with ids.json (make.py --real-clip)"]
fn real_clip_vocabulary_matches() {
    let dir = std::env::var("GPCR_REAL_CLIP_DIR")
        .expect("GPCR_REAL_CLIP_DIR: the folder make.py --real-clip wrote");
    let dir = PathBuf::from(dir);
    let tok = gpcr::generate::text::ClipTokenizer::from_dir(&dir, 77).unwrap();
    let want: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("ids.json")).unwrap()).unwrap();
    for (p, ids) in want["prompts"].as_array().unwrap().iter().zip(want["ids"].as_array().unwrap()) {
        let ids: Vec<u32> = ids.as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as u32).collect();
        assert_eq!(tok.encode(p.as_str().unwrap()).unwrap(), ids, "prompt {p}");
    }
}

#[test]
fn text_embeddings_match() {
    let want = r("text_embeddings");
    for (i, p) in prompts().iter().enumerate() {
        close(
            &format!("text embedding {i}"),
            &generator().encode_prompt(p).unwrap(),
            &want.i(i..i + 1).unwrap(),
        );
    }
}

fn cn_inputs() -> (Tensor, Tensor, Tensor) {
    let x = r("cn_x");
    let cond =
        (r("cn_cond_u8").to_dtype(DType::F32).unwrap().permute((0, 3, 1, 2)).unwrap() / 255.0).unwrap();
    (Tensor::cat(&[&x, &x], 0).unwrap(), r("cn_context"), Tensor::cat(&[&cond, &cond], 0).unwrap())
}

fn residuals() -> ControlResiduals {
    let (x, ctx, cond) = cn_inputs();
    generator().controlnet().forward(&x, 501.0, &ctx, &cond, 0.8).unwrap()
}

#[test]
fn controlnet_residuals_match() {
    let res = residuals();
    assert_eq!(res.down.len(), 9);
    for (i, d) in res.down.iter().enumerate() {
        close(&format!("ControlNet down residual {i}"), d, &r(&format!("cn_down_{i}")));
    }
    close("ControlNet mid residual", &res.mid, &r("cn_mid"));
}

#[test]
fn unet_with_residuals_matches() {
    let (x, ctx, _) = cn_inputs();
    let out = generator().unet().forward(&x, 501.0, &ctx, Some(&residuals())).unwrap();
    close("UNet output with ControlNet residuals", &out, &r("unet_out"));
}

#[test]
fn unet_on_odd_latent_size_matches() {
    let pos = r("text_embeddings").i(0..1).unwrap();
    let out = generator().unet().forward(&r("odd_x"), 250.0, &pos, None).unwrap();
    close("UNet output on a 10x6 latent", &out, &r("odd_out"));
}

#[test]
fn decoder_features_match() {
    let pos = r("text_embeddings").i(0..1).unwrap();
    let x = r("cn_x").i(0..1).unwrap();
    let feats = generator().unet().decoder_features(&x, 261.0, &pos, None, None).unwrap();
    assert_eq!(feats.len(), 3);
    for (i, f) in feats.iter().enumerate() {
        close(&format!("up block {i} output"), f, &r(&format!("features_{i}")));
    }
    // Stopping early returns the first blocks only.
    let two = generator().unet().decoder_features(&x, 261.0, &pos, None, Some(1)).unwrap();
    assert_eq!(two.len(), 2);
    close("up block 1 output (early stop)", &two[1], &r("features_1"));
}

#[test]
fn one_ddim_step_matches() {
    let g = generator();
    let ddim = Ddim::new(g.schedule(), 4);
    let want_t: Vec<i64> = r("ddim_timesteps").to_vec1().unwrap();
    let got_t: Vec<i64> = scheduler::Sampler::timesteps(&ddim).iter().map(|&t| t as i64).collect();
    assert_eq!(got_t, want_t);
    let eps = r("unet_out").i(0..2).unwrap();
    close("one DDIM step", &ddim.step_at(1, &eps, &r("cn_x")).unwrap(), &r("ddim_step"));
}

fn fake_eps(x: &Tensor, t: f64) -> Tensor {
    let a = (x * (0.5 * (t / 1000.0).cos())).unwrap();
    let b = ((x * 3.0).unwrap().sin().unwrap() * 0.1).unwrap();
    ((a + b).unwrap() + 0.05).unwrap()
}

#[test]
fn sampler_trajectories_match() {
    for (name, kind, steps) in [
        ("ddim", SamplerKind::Ddim, 10),
        ("dpm", SamplerKind::DpmSolverPp, 10),
        ("dpm4", SamplerKind::DpmSolverPp, 4),
    ] {
        let mut s = scheduler::sampler(kind, generator().schedule(), steps).unwrap();
        let want_t: Vec<i64> = r(&format!("traj_{name}_timesteps")).to_vec1().unwrap();
        let got_t: Vec<i64> = s.timesteps().iter().map(|&t| t as i64).collect();
        assert_eq!(got_t, want_t, "{name} timesteps");
        let want = r(&format!("traj_{name}"));
        let mut x = r("cn_x");
        for (i, &t) in got_t.iter().enumerate() {
            x = s.step(&fake_eps(&x, t as f64), &x).unwrap();
            close(&format!("{name} step {i} (t = {t})"), &x, &want.i(i).unwrap());
        }
    }
}

#[test]
fn vae_decode_and_encode_match() {
    let g = generator();
    close("VAE decode", &g.decode_raw(&r("vae_z")).unwrap(), &r("vae_decoded"));
    close(
        "VAE encode (posterior mean x scaling)",
        &g.vae().encode(&r("vae_image")).unwrap(),
        &r("vae_encoded"),
    );
}

fn pipeline(kind: SamplerKind) -> gpcr::generate::PairOutput {
    let u8s = r("cn_cond_u8").i(0).unwrap();
    let (h, w, _) = u8s.dims3().unwrap();
    let bytes: Vec<u8> = u8s.flatten_all().unwrap().to_vec1().unwrap();
    let condition = image::RgbImage::from_raw(w as u32, h as u32, bytes).unwrap();
    let init = r("pipe_init");
    let init_latents = Latents { shape: [1, 4, 16, 8], data: init.flatten_all().unwrap().to_vec1().unwrap() };
    let params = gpcr::generate::tiny::fixture_pipeline_params(prompts()[0].clone(), kind);
    let pair = PairRequest { condition, seed: 0, init_latents: Some(init_latents) };
    generator().generate(&params, &[pair], &NoProgress).unwrap().remove(0)
}

#[test]
fn coupled_pipeline_matches_diffusers() {
    for (name, kind) in [("ddim", SamplerKind::Ddim), ("dpm", SamplerKind::DpmSolverPp)] {
        let out = pipeline(kind);
        let lat = Tensor::from_vec(out.latents.data.clone(), (1, 4, 16, 8), &Device::Cpu).unwrap();
        close(&format!("4-step {name} pipeline latents"), &lat, &r(&format!("pipe_{name}_latents")));
        let img = generator().decode_raw(&lat).unwrap();
        close(&format!("4-step {name} pipeline image"), &img, &r(&format!("pipe_{name}_image")));
        assert_eq!(out.canvas.dimensions(), (64, 128));
        assert_eq!(out.source.dimensions(), (64, 64));
        assert_eq!(out.target.dimensions(), (64, 64));
        // The 8-bit canvas is the clamped, rounded float image.
        let want = r(&format!("pipe_{name}_image")).i((0, 0, 70, 10)).unwrap().to_scalar::<f32>().unwrap();
        let px = out.canvas.get_pixel(10, 70)[0] as f32;
        assert!((px - ((want / 2.0 + 0.5).clamp(0.0, 1.0) * 255.0)).abs() <= 1.0, "pixel {px} vs {want}");
        assert_eq!(out.target.get_pixel(10, 6), out.canvas.get_pixel(10, 70), "target is the bottom half");
    }
}

#[test]
fn rust_tiny_writer_uses_diffusers_keys() {
    // `gpcr models init-tiny` writes the same tensor names as diffusers / transformers do.
    let dir = tempfile::tempdir().unwrap();
    let m = gpcr::generate::tiny::init_tiny(dir.path(), 3).unwrap();
    let names = |p: PathBuf| {
        let bytes = std::fs::read(&p).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let mut v: Vec<String> = st.names().into_iter().map(String::from).collect();
        v.sort();
        v
    };
    for (ours, theirs) in [
        (
            m.sd.join("unet/diffusion_pytorch_model.safetensors"),
            fixture("tiny/sd/unet/diffusion_pytorch_model.fp16.safetensors"),
        ),
        (
            m.sd.join("vae/diffusion_pytorch_model.safetensors"),
            fixture("tiny/sd/vae/diffusion_pytorch_model.fp16.safetensors"),
        ),
        (m.sd.join("text_encoder/model.safetensors"), fixture("tiny/sd/text_encoder/model.fp16.safetensors")),
        (
            m.controlnet.join("diffusion_pytorch_model.safetensors"),
            fixture("tiny/controlnet/diffusion_pytorch_model.fp16.safetensors"),
        ),
    ] {
        assert_eq!(names(ours.clone()), names(theirs), "{}", ours.display());
    }
    // And the Rust-written folders load back strictly.
    Generator::load(&m.sd, &m.controlnet, &Device::Cpu, DType::F32).unwrap();
}

/// The SD 1.5-sized models ask for exactly the tensors (names and shapes) diffusers /
/// transformers hold for SD 1.5 and a depth ControlNet (keys from a meta-device dump, no weights:
/// `make.py --sd15-keys`), so real checkpoints load strictly. Peak memory ~1.2 GB (the linear
/// layers' transposed copies touch their zero pages).
#[test]
fn sd15_shaped_models_use_diffusers_keys() {
    use candle_nn::var_builder::SimpleBackend;
    use std::sync::{Arc, Mutex};
    let path = fixture("sd15_keys.json");
    type Seen = Arc<Mutex<std::collections::BTreeMap<String, Vec<usize>>>>;
    struct Shapes(Seen);
    impl SimpleBackend for Shapes {
        fn get(
            &self,
            s: candle_core::Shape,
            name: &str,
            _: candle_nn::Init,
            dt: DType,
            dev: &Device,
        ) -> candle_core::Result<Tensor> {
            self.0.lock().unwrap().insert(name.to_string(), s.dims().to_vec());
            // Zeroed pages are never touched: no memory is really used.
            Tensor::zeros(s, dt, dev)
        }
        fn get_unchecked(&self, name: &str, _: DType, _: &Device) -> candle_core::Result<Tensor> {
            candle_core::bail!("no shape for {name}")
        }
        fn contains_tensor(&self, _: &str) -> bool {
            false
        }
    }
    let want: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let build = |what: &str| -> std::collections::BTreeMap<String, Vec<usize>> {
        let seen: Seen = Default::default();
        let vb = candle_nn::VarBuilder::from_backend(Box::new(Shapes(seen.clone())), DType::F32, Device::Cpu);
        use gpcr::generate::tiny;
        match what {
            "unet" => drop(
                gpcr::generate::unet::UNet::new(
                    vb,
                    serde_json::from_value(tiny::sd15_unet_config()).unwrap(),
                )
                .unwrap(),
            ),
            "controlnet" => drop(
                gpcr::generate::controlnet::ControlNet::new(
                    vb,
                    serde_json::from_value(tiny::sd15_controlnet_config()).unwrap(),
                )
                .unwrap(),
            ),
            "vae" => drop(
                gpcr::generate::vae::Vae::new(vb, serde_json::from_value(tiny::sd15_vae_config()).unwrap())
                    .unwrap(),
            ),
            _ => {
                let cfg = serde_json::json!({"hidden_size": 768, "intermediate_size": 3072, "num_hidden_layers": 12,
                    "num_attention_heads": 12, "max_position_embeddings": 77, "vocab_size": 49408, "hidden_act": "quick_gelu"});
                drop(gpcr::generate::text::ClipText::new(vb, serde_json::from_value(cfg).unwrap()).unwrap())
            }
        }
        seen.lock().unwrap().clone()
    };
    for what in ["unet", "controlnet", "vae", "clip"] {
        let ours = build(what);
        let theirs: std::collections::BTreeMap<String, Vec<usize>> =
            serde_json::from_value(want[what].clone()).unwrap();
        let missing: Vec<&String> = theirs.keys().filter(|k| !ours.contains_key(*k)).collect();
        let extra: Vec<&String> = ours.keys().filter(|k| !theirs.contains_key(*k)).collect();
        assert!(
            missing.is_empty() && extra.is_empty(),
            "{what}: not loaded {missing:?}, not in diffusers {extra:?}"
        );
        for (k, s) in &theirs {
            assert_eq!(&ours[k], s, "{what}: shape of {k}");
        }
        eprintln!("{what}: {} tensors, names and shapes as in diffusers", ours.len());
    }
}
