//! Fine-tuning Match-ControlNet on the tiny random SD + ControlNet of tests/fixtures/generate:
//! the training forward is the inference forward, gradients make the loss fall, a checkpoint is
//! a ControlNet folder the generator loads, and a resumed run equals an uninterrupted one.

mod common;

use candle_core::{DType, Device, IndexOp, Tensor};
use common::rel_l2;
use gpcr::generate::Generator;
use gpcr::generate::controlnet::build_controlnet;
use gpcr::generate::lora::{self, LoraSpec};
use gpcr::generate::scheduler::alphas_cumprod;
use gpcr::generate::train::{self, AdamW, AdamWParams, Example, TrainableControlNet, Trainer};
use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::OnceLock;

fn fixture(p: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/generate").join(p)
}

fn r(name: &str) -> Tensor {
    static R: OnceLock<HashMap<String, Tensor>> = OnceLock::new();
    let m = R.get_or_init(|| {
        candle_core::safetensors::load(fixture("reference.safetensors"), &Device::Cpu).unwrap()
    });
    m.get(name).unwrap_or_else(|| panic!("reference has no {name}")).clone()
}

fn generator() -> &'static Generator {
    static G: OnceLock<Generator> = OnceLock::new();
    G.get_or_init(|| {
        Generator::load(&fixture("tiny/sd"), &fixture("tiny/controlnet"), &Device::Cpu, DType::F32).unwrap()
    })
}

fn trainable() -> TrainableControlNet {
    TrainableControlNet::load(&fixture("tiny/controlnet"), &Device::Cpu).unwrap()
}

/// The fixture's coupled canvas (its VAE test image) as the target, its control image, a prompt.
fn example() -> Example {
    let g = generator();
    let condition = (r("cn_cond_u8").i(0).unwrap().permute((2, 0, 1)).unwrap().to_dtype(DType::F32).unwrap()
        / 255.0)
        .unwrap()
        .unsqueeze(0)
        .unwrap();
    Example {
        latents: g.vae().encode(&r("vae_image")).unwrap(),
        condition,
        context: g.encode_prompt("two views of one room").unwrap(),
    }
}

#[test]
fn the_training_forward_is_the_inference_forward() {
    let (g, t) = (generator(), trainable());
    assert_eq!(t.parameters(), t.vars().values().map(|v| v.elem_count()).sum::<usize>());
    let (x, ctx) = (r("cn_x"), r("cn_context").narrow(0, 0, 2).unwrap());
    let cond =
        (r("cn_cond_u8").permute((0, 3, 1, 2)).unwrap().to_dtype(DType::F32).unwrap() / 255.0).unwrap();
    let fast = g.controlnet().forward(&x, 501.0, &ctx, &cond, 1.0).unwrap();
    let trained = gpcr::generate::nn::with_autograd(|| t.net.forward(&x, 501.0, &ctx, &cond, 1.0)).unwrap();
    for (i, (a, b)) in fast.down.iter().zip(&trained.down).enumerate() {
        let e = rel_l2(b, a);
        assert!(e < 1e-5, "residual {i}: {e:.2e}");
    }
    let e = rel_l2(&trained.mid, &fast.mid);
    assert!(e < 1e-5, "mid residual: {e:.2e}");
    let unet_fast = g.unet().forward(&x, 501.0, &ctx, Some(&fast)).unwrap();
    let unet_grad =
        gpcr::generate::nn::with_autograd(|| g.unet().forward(&x, 501.0, &ctx, Some(&trained))).unwrap();
    let e = rel_l2(&unet_grad, &unet_fast);
    eprintln!("UNet output, autograd path vs fast kernels: relative L2 {e:.2e}");
    assert!(e < 1e-5, "UNet output: {e:.2e}");
}

/// `steps` optimizer steps of `t` on `examples` from step `from` (seed 7, gradients clipped to 1).
fn run(t: &mut Trainer, examples: &[Example], from: u64, steps: u64) {
    let refs: Vec<&Example> = examples.iter().collect();
    for step in from..from + steps {
        t.step(generator(), &refs, 7, step, Some(1.0), t.optimizer.params.lr).unwrap();
    }
}

#[test]
fn training_lowers_the_loss_of_a_fixed_example() {
    let t = trainable();
    let ex = example();
    let mut opt = AdamW::new(AdamWParams { lr: 2e-3, weight_decay: 0.0, ..Default::default() });
    // One example, one draw repeated: the same step 0 each time, so only the weights change.
    let ac = alphas_cumprod(generator().schedule());
    let (ts, noise) = train::draw(7, 0, 0, &ex.latents, ac.len()).unwrap();
    let mut losses = Vec::new();
    for _ in 0..25 {
        let loss = train::loss(generator().unet(), &t, &ac, &ex, &noise, ts).unwrap();
        losses.push(loss.to_scalar::<f32>().unwrap() as f64);
        let grads = train::gradients(&loss, &t).unwrap();
        let missing: Vec<&String> = t.vars().keys().filter(|k| !grads.contains_key(*k)).collect();
        assert!(missing.is_empty(), "every ControlNet weight gets a gradient; not: {missing:?}");
        // Detached: a gradient that still recorded its graph kept every step's activations
        // alive through AdamW's moments (SD 1.5 ran out of 24 GB in its second step).
        let tracked: Vec<&String> = grads.iter().filter(|(_, g)| g.track_op()).map(|(k, _)| k).collect();
        assert!(tracked.is_empty(), "gradients holding the step's graph: {tracked:?}");
        opt.update(t.vars(), &grads, opt.params.lr).unwrap();
    }
    eprintln!("loss at t = {ts}: {:.4} -> {:.4} ({:?})", losses[0], losses[24], &losses[..5]);
    assert!(losses[24] < 0.8 * losses[0], "{losses:?}");
}

#[test]
fn a_checkpoint_is_a_controlnet_folder_the_generator_loads_and_resume_equals_one_run() {
    let ex = vec![example()];
    let params = AdamWParams { lr: 1e-3, ..Default::default() };
    // Uninterrupted: 4 steps.
    let mut whole = Trainer::new(generator(), &fixture("tiny/controlnet"), params).unwrap();
    run(&mut whole, &ex, 0, 4);
    // Interrupted after 2: a checkpoint (weights and optimizer state to a folder), then a fresh
    // process's view: the folder resumed, 2 more steps.
    let mut half = Trainer::new(generator(), &fixture("tiny/controlnet"), params).unwrap();
    run(&mut half, &ex, 0, 2);
    let dir = tempfile::tempdir().unwrap();
    half.save(dir.path()).unwrap();
    let mut resumed = Trainer::resume(generator(), dir.path(), params, 2).unwrap();
    run(&mut resumed, &ex, 2, 2);
    let (whole, resumed) = (whole.controlnet, resumed.controlnet);
    for (k, v) in whole.vars() {
        let a: Vec<f32> = v.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        let b: Vec<f32> = resumed.vars()[k].as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        assert!(a == b, "{k}: a resumed run differs from an uninterrupted one");
    }
    // The checkpoint is what `gpcr serve` / `gpcr generate` load: the inference loader reads it
    // strictly, and the generator runs with it.
    build_controlnet(dir.path(), &Device::Cpu, DType::F32).unwrap();
    let g = Generator::load(&fixture("tiny/sd"), dir.path(), &Device::Cpu, DType::F32).unwrap();
    assert!(
        g.controlnet().config.base.block_out_channels
            == generator().controlnet().config.base.block_out_channels
    );
    // The trained net handed to a generator runs with its live weights (no copy made at load
    // goes stale): the same residuals as the checkpoint it saved, on the inference path.
    let mut live =
        Generator::load(&fixture("tiny/sd"), &fixture("tiny/controlnet"), &Device::Cpu, DType::F32).unwrap();
    live.use_controlnet(half.controlnet.net.clone());
    let (x, ctx) = (r("cn_x"), r("cn_context").narrow(0, 0, 2).unwrap());
    let cond =
        (r("cn_cond_u8").permute((0, 3, 1, 2)).unwrap().to_dtype(DType::F32).unwrap() / 255.0).unwrap();
    let saved = g.controlnet().forward(&x, 501.0, &ctx, &cond, 1.0).unwrap();
    let trained = live.controlnet().forward(&x, 501.0, &ctx, &cond, 1.0).unwrap();
    for (i, (a, b)) in saved.down.iter().zip(&trained.down).enumerate() {
        let e = rel_l2(b, a);
        assert!(e < 1e-6, "residual {i}: the live trained net differs from its checkpoint by {e:.2e}");
    }
    // Training changed the weights.
    let before = trainable();
    let moved = before.vars().iter().filter(|(k, v)| {
        let d = (v.as_tensor() - resumed.vars()[*k].as_tensor()).unwrap().abs().unwrap().max_all().unwrap();
        d.to_scalar::<f32>().unwrap() > 0.0
    });
    assert!(moved.count() > before.vars().len() / 2);
}

/// One training step against PyTorch/diffusers (tools/parity/finetune_reference.py: the same
/// inputs, `F.mse_loss`, `torch.optim.AdamW` lr 1e-3, weight decay 1e-2): the loss, the global
/// gradient norm, eight named gradients and, after the step, those tensors' change.
#[test]
fn one_training_step_matches_pytorch() {
    let want = StepReference::load("tests/fixtures/finetune/reference.safetensors");
    let t = trainable();
    let ex =
        Example { latents: r("vae_encoded"), condition: example().condition, context: want.get("context") };
    let ac = alphas_cumprod(generator().schedule());
    let step = want.get("timestep").to_vec1::<i64>().unwrap()[0] as usize;
    let loss = train::loss(generator().unet(), &t, &ac, &ex, &want.get("noise"), step).unwrap();
    let mut grads = train::gradients(&loss, &t).unwrap();
    assert_eq!(grads.len(), t.vars().len(), "every ControlNet tensor has a gradient, as in PyTorch (258)");
    let before = want.check_gradients(&loss, &mut grads, t.vars());
    let mut opt = AdamW::new(AdamWParams { lr: 1e-3, weight_decay: 1e-2, ..Default::default() });
    opt.update(t.vars(), &grads, 1e-3).unwrap();
    want.check_steps(t.vars(), &before, 1e-4);
}

/// A parity reference of one training step (`tools/parity/*_reference.py`): the inputs, the
/// loss, the global gradient norm, eight named gradients (`grad/NAME`) and those tensors after
/// one `torch.optim.AdamW` step (`after/NAME`).
struct StepReference(HashMap<String, Tensor>);

impl StepReference {
    fn load(path: &str) -> StepReference {
        let file = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(path);
        StepReference(candle_core::safetensors::load(file, &Device::Cpu).unwrap())
    }

    fn get(&self, k: &str) -> Tensor {
        self.0.get(k).unwrap_or_else(|| panic!("no {k}")).clone()
    }

    /// The loss, the norm of `grads` and the kept gradients within 1e-4 relative; returns the
    /// kept tensors' values before the step.
    fn check_gradients(
        &self,
        loss: &Tensor,
        grads: &mut std::collections::BTreeMap<String, Tensor>,
        vars: &std::collections::BTreeMap<String, candle_core::Var>,
    ) -> HashMap<String, Tensor> {
        let e = rel_l2(&loss.reshape(1).unwrap(), &self.get("loss"));
        eprintln!("loss {:.6}: relative error {e:.2e}", loss.to_scalar::<f32>().unwrap());
        assert!(e < 1e-4, "loss: {e:.2e}");
        let norm = train::clip_gradients(grads, f64::INFINITY).unwrap();
        let want_norm = self.get("grad_norm").to_vec1::<f32>().unwrap()[0] as f64;
        eprintln!("gradient norm {norm:.6} vs {want_norm:.6}");
        assert!((norm - want_norm).abs() / want_norm < 1e-4, "gradient norm {norm} vs {want_norm}");
        let kept: Vec<String> =
            self.0.keys().filter_map(|k| k.strip_prefix("grad/").map(str::to_string)).collect();
        assert_eq!(kept.len(), 8);
        for k in &kept {
            let e = rel_l2(&grads[k], &self.get(&format!("grad/{k}")));
            eprintln!("gradient of {k}: relative L2 {e:.2e}");
            assert!(e < 1e-4, "gradient of {k}: {e:.2e}");
        }
        kept.iter().map(|k| (k.clone(), vars[k].as_tensor().copy().unwrap())).collect()
    }

    /// Each kept tensor's change in the step within `bound` relative L2.
    fn check_steps(
        &self,
        vars: &std::collections::BTreeMap<String, candle_core::Var>,
        before: &HashMap<String, Tensor>,
        bound: f64,
    ) {
        for (k, b) in before {
            let ours = (vars[k].as_tensor() - b).unwrap();
            let theirs = (self.get(&format!("after/{k}")) - b).unwrap();
            let e = rel_l2(&ours, &theirs);
            eprintln!("AdamW step of {k}: relative L2 {e:.2e}");
            assert!(e < bound, "AdamW step of {k}: {e:.2e}");
        }
    }
}

/// Eight real 7-Scenes pairs (frames i and i + 50) as `rgbd_pairs.py` lays them out: depth PNGs,
/// colour JPEGs, camera.json.
fn real_pairs(dir: &std::path::Path) -> Vec<PathBuf> {
    (0..8)
        .map(|k| {
            let (s, t) = (100 * k, 100 * k + 50);
            let p = dir.join(format!("{k:03}"));
            std::fs::create_dir_all(&p).unwrap();
            for (role, i) in [("source", s), ("target", t)] {
                std::fs::copy(common::frame_path(i, "depth.png"), p.join(format!("{role}.depth.png"))).unwrap();
                std::fs::copy(common::frame_path(i, "color.jpg"), p.join(format!("{role}.color.jpg"))).unwrap();
            }
            std::fs::write(
                p.join("camera.json"),
                r#"{"fx": 585.0, "fy": 585.0, "cx": 320.0, "cy": 240.0, "width": 640, "height": 480, "depth_scale": 1000.0}"#,
            )
            .unwrap();
            p
        })
        .collect()
}

fn finetune_cmd(
    pairs: &[PathBuf],
    out: &std::path::Path,
    steps: u64,
    extra: &[&str],
) -> std::process::Command {
    let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_gpcr"));
    c.arg("finetune")
        .args(pairs)
        .arg("--sd")
        .arg(fixture("tiny/sd"))
        .arg("--controlnet")
        .arg(fixture("tiny/controlnet"));
    c.arg("--out").arg(out).args([
        "--steps",
        &steps.to_string(),
        "--lr",
        "1e-3",
        "--width",
        "64",
        "--height",
        "64",
    ]);
    c.args(["--device", "cpu", "--threads", "2"]).args(extra);
    c
}

fn report(out: &std::process::Output) -> serde_json::Value {
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn finetune_on_real_pairs_lowers_the_validation_loss_and_its_checkpoint_serves() {
    require_test_data!();
    let tmp = tempfile::tempdir().unwrap();
    let pairs = real_pairs(&tmp.path().join("pairs"));
    let out = tmp.path().join("run");
    let r = report(&finetune_cmd(&pairs, &out, 200, &["--val-every", "50"]).output().unwrap());
    let (first, last) = (r["first_val_loss"].as_f64().unwrap(), r["last_val_loss"].as_f64().unwrap());
    eprintln!("validation loss {first:.4} -> {last:.4} over 200 steps ({:.1} s)", r["seconds"]);
    assert_eq!((r["train_pairs"].as_u64(), r["val_pairs"].as_u64()), (Some(6), Some(2)));
    assert!(last < first * 2.0 / 3.0, "validation loss {first} -> {last}: not down by a third");
    let log = std::fs::read_to_string(out.join("log.jsonl")).unwrap();
    assert_eq!(log.lines().count(), 200);
    let png = image::open(out.join("loss.png")).unwrap();
    assert_eq!((png.width(), png.height()), (640, 360));
    // The checkpoint is a ControlNet folder: `gpcr models check` and the generator load it.
    let ckpt = PathBuf::from(r["checkpoint"].as_str().unwrap());
    assert_eq!(ckpt, out.join("step-000200"));
    let check = std::process::Command::new(env!("CARGO_BIN_EXE_gpcr"))
        .args(["models", "check", "--device", "cpu", "--sd"])
        .arg(fixture("tiny/sd"))
        .arg("--controlnet")
        .arg(&ckpt)
        .output()
        .unwrap();
    assert!(check.status.success(), "{}", String::from_utf8_lossy(&check.stderr));
    let g = Generator::load(&fixture("tiny/sd"), &ckpt, &Device::Cpu, DType::F32).unwrap();
    let params =
        gpcr::generate::tiny::fixture_pipeline_params("two views".into(), gpcr::generate::SamplerKind::Ddim);
    let cond = image::RgbImage::from_pixel(64, 128, image::Rgb([90, 90, 90]));
    let pair = gpcr::generate::PairRequest { condition: cond, seed: 1, init_latents: None };
    let img = g.generate(&params, &[pair], &gpcr::generate::NoProgress).unwrap().remove(0);
    assert_eq!(img.canvas.dimensions(), (64, 128));
}

/// Adapters of rank 2 on the UNet and min-SNR weighting, beside the ControlNet.
const LORA: &[&str] = &["--lora-rank", "2", "--snr-gamma", "5"];

#[test]
fn an_interrupted_finetune_resumes_to_the_same_weights_and_refuses_what_it_cannot_do() {
    require_test_data!();
    let tmp = tempfile::tempdir().unwrap();
    let pairs = real_pairs(&tmp.path().join("pairs"))[..3].to_vec();
    let whole = tmp.path().join("whole");
    report(&finetune_cmd(&pairs, &whole, 12, LORA).output().unwrap());
    // Ctrl-C midway: the step finishes, a checkpoint is written, the exit is clean.
    let cut = tmp.path().join("cut");
    let child = finetune_cmd(&pairs, &cut, 12, LORA).stdout(std::process::Stdio::piped()).spawn().unwrap();
    let log = cut.join("log.jsonl");
    let t0 = std::time::Instant::now();
    while std::fs::read_to_string(&log).map_or(0, |t| t.lines().count()) < 3 {
        assert!(t0.elapsed().as_secs() < 120, "no progress");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    std::process::Command::new("kill").args(["-INT", &child.id().to_string()]).status().unwrap();
    let r = report(&child.wait_with_output().unwrap());
    let at = r["last_step"].as_u64().unwrap();
    assert!(r["stopped_early"] == true && (3..12).contains(&at), "{r}");
    assert_eq!(std::fs::read_to_string(cut.join("latest")).unwrap(), format!("step-{at:06}"));
    // Without --resume the folder is refused; with it the run continues to step 12.
    let again = finetune_cmd(&pairs, &cut, 12, &[]).output().unwrap();
    assert!(!again.status.success());
    assert!(
        String::from_utf8_lossy(&again.stderr).contains("--resume"),
        "{}",
        String::from_utf8_lossy(&again.stderr)
    );
    // Resumed with other adapters: refused, naming the run's.
    let other = finetune_cmd(&pairs, &cut, 12, &["--resume", "--lora-rank", "3"]).output().unwrap();
    let err = String::from_utf8_lossy(&other.stderr);
    assert!(!other.status.success() && err.contains("rank: 2"), "{err}");
    let r = report(&finetune_cmd(&pairs, &cut, 12, &[LORA, &["--resume"]].concat()).output().unwrap());
    assert_eq!((r["first_step"].as_u64(), r["last_step"].as_u64()), (Some(at), Some(12)));
    let a = std::fs::read(whole.join("step-000012").join(train::WEIGHTS)).unwrap();
    let b = std::fs::read(cut.join("step-000012").join(train::WEIGHTS)).unwrap();
    assert!(a == b, "the resumed run's weights differ from the uninterrupted run's");
    let a = std::fs::read(whole.join("step-000012").join(lora::LORA_WEIGHTS)).unwrap();
    let b = std::fs::read(cut.join("step-000012").join(lora::LORA_WEIGHTS)).unwrap();
    assert!(a == b, "the resumed run's adapters differ from the uninterrupted run's");
    // A pair without colour is named in the error.
    std::fs::remove_file(pairs[1].join("target.color.jpg")).unwrap();
    let bad = finetune_cmd(&pairs, &tmp.path().join("bad"), 2, &[]).output().unwrap();
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(!bad.status.success() && err.contains("target.color") && err.contains("001"), "{err}");
}

fn lora_fixture(p: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/finetune/lora").join(p)
}

/// A generator of its own: training LoRA rebuilds the generator's UNet.
fn own_generator() -> Generator {
    Generator::load(&fixture("tiny/sd"), &fixture("tiny/controlnet"), &Device::Cpu, DType::F32).unwrap()
}

/// The step of `one_training_step_matches_pytorch` with peft's LoRA adapters on the UNet's
/// attention trained too (tools/parity/lora_reference.py): diffusers' LoRA file read as it is,
/// the loss, the global gradient norm over the ControlNet and the adapters, eight adapter
/// gradients and their AdamW step, and the min-SNR weight of the timestep.
#[test]
fn a_training_step_with_lora_adapters_matches_peft() {
    let want = StepReference::load("tests/fixtures/finetune/lora/reference.safetensors");
    let mut g = own_generator();
    let params = AdamWParams { lr: 1e-3, weight_decay: 1e-2, ..Default::default() };
    let mut t = Trainer::new(&g, &fixture("tiny/controlnet"), params).unwrap();
    let spec = LoraSpec { rank: 4, alpha: 8.0 };
    t.add_lora(&mut g, spec, 0, Some(&lora_fixture(""))).unwrap();
    let lora_vars = t.lora.as_ref().unwrap().vars().clone();
    assert_eq!(lora_vars.len(), 176, "peft adapts 88 attention projections of the tiny UNet");
    let ex =
        Example { latents: r("vae_encoded"), condition: example().condition, context: want.get("context") };
    let ac = alphas_cumprod(g.schedule());
    let step = want.get("timestep").to_vec1::<i64>().unwrap()[0] as usize;
    let loss = train::loss(g.unet(), &t.controlnet, &ac, &ex, &want.get("noise"), step).unwrap();
    let mut grads = train::gradients_of(&loss, &t.vars()).unwrap();
    assert!(lora_vars.keys().all(|k| grads.contains_key(k)), "every adapter gets a gradient");
    let before = want.check_gradients(&loss, &mut grads, &lora_vars);
    t.optimizer.update(&t.vars(), &grads, 1e-3).unwrap();
    // AdamW's first step is lr * g / (|g| + eps) element by element: an element whose gradient
    // is near eps (the fixture has one of 2.5e-8 in attn2.to_v's down weight) turns a 5e-9
    // gradient difference into a visible one, so the bound is looser than the gradients'
    // (measured 3.5e-4 there, the others at most 4.5e-5).
    want.check_steps(&lora_vars, &before, 1e-3);
    let snr = train::min_snr_weight(ac[step], 5.0);
    let want_snr = want.get("min_snr_weight").to_vec1::<f32>().unwrap()[0] as f64;
    assert!((snr - want_snr).abs() < 1e-6, "min-SNR weight {snr} vs diffusers' {want_snr}");
}

fn unet_out(g: &Generator) -> Tensor {
    let (x, ctx) = (r("cn_x"), r("cn_context").narrow(0, 0, 2).unwrap());
    g.unet().forward(&x, 501.0, &ctx, None).unwrap()
}

#[test]
fn new_lora_adapters_start_as_the_frozen_unet_train_resume_and_serve() {
    let plain = unet_out(generator());
    let spec = LoraSpec { rank: 2, alpha: 4.0 };
    let params = AdamWParams { lr: 1e-2, ..Default::default() };
    let ex = [example()];
    let trainer = |g: &mut Generator, start: Option<&std::path::Path>, step: u64| {
        let mut t = match start {
            Some(dir) => Trainer::resume(g, dir, params, step).unwrap(),
            None => Trainer::new(g, &fixture("tiny/controlnet"), params).unwrap(),
        };
        t.add_lora(g, spec, 3, start).unwrap();
        g.use_controlnet(t.controlnet.net.clone());
        t.snr_gamma = Some(5.0);
        t
    };
    let steps = |t: &mut Trainer, g: &Generator, from: u64, n: u64| {
        let refs: Vec<&Example> = ex.iter().collect();
        for s in from..from + n {
            t.step(g, &refs, 7, s, Some(1.0), 1e-2).unwrap();
        }
    };
    // Fresh adapters change nothing: up weights are zero.
    let (mut g1, mut g2) = (own_generator(), own_generator());
    let mut whole = trainer(&mut g1, None, 0);
    assert_eq!(rel_l2(&unet_out(&g1), &plain), 0.0, "a new adapter must not move the UNet");
    steps(&mut whole, &g1, 0, 4);
    let moved = rel_l2(&unet_out(&g1), &plain);
    assert!(moved > 1e-4, "four steps at lr 1e-2 left the adapted UNet where it was ({moved:.2e})");
    // Interrupted after 2, saved, resumed in a fresh generator: the same adapters as one run.
    let mut half = trainer(&mut g2, None, 0);
    steps(&mut half, &g2, 0, 2);
    let dir = tempfile::tempdir().unwrap();
    half.save(dir.path()).unwrap();
    let mut g3 = own_generator();
    let mut resumed = trainer(&mut g3, Some(dir.path()), 2);
    steps(&mut resumed, &g3, 2, 2);
    for (k, v) in whole.lora.as_ref().unwrap().vars() {
        let a: Vec<f32> = v.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        let b: Vec<f32> =
            resumed.lora.as_ref().unwrap().vars()[k].as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        assert!(a == b, "{k}: a resumed run differs from an uninterrupted one");
    }
    // The checkpoint serves: its LoRA file loads beside its ControlNet, and the served UNet is
    // the trained one.
    let out = tempfile::tempdir().unwrap();
    whole.save(out.path()).unwrap();
    let served = Generator::load_with_lora(
        &fixture("tiny/sd"),
        out.path(),
        Some(out.path()),
        &Device::Cpu,
        DType::F32,
    )
    .unwrap();
    assert_eq!(served.info.unet_lora.as_deref(), Some(out.path().join(lora::LORA_WEIGHTS).as_path()));
    let e = rel_l2(&unet_out(&served), &unet_out(&g1));
    assert!(e < 1e-6, "the served adapters differ from the trained ones by {e:.2e}");
}

#[test]
fn a_lora_file_that_does_not_fit_the_unet_is_refused_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join(lora::LORA_WEIGHTS);
    let down = Tensor::zeros((4, 32), DType::F32, &Device::Cpu).unwrap();
    let up = Tensor::zeros((32, 4), DType::F32, &Device::Cpu).unwrap();
    let stray = "down_blocks.7.attentions.0.transformer_blocks.0.attn1.to_q";
    let tensors = [(lora::key(stray, "down"), down), (lora::key(stray, "up"), up)].into_iter().collect();
    lora::save(&tensors, LoraSpec { rank: 4, alpha: 4.0 }, &file).unwrap();
    let load = || {
        Generator::load_with_lora(
            &fixture("tiny/sd"),
            &fixture("tiny/controlnet"),
            Some(dir.path()),
            &Device::Cpu,
            DType::F32,
        )
    };
    let e = load().err().unwrap().to_string();
    assert!(
        e.contains(&file.display().to_string()) && e.contains("does not have") && e.contains(stray),
        "{e}"
    );
    std::fs::write(&file, b"not safetensors").unwrap();
    let e = load().err().unwrap().to_string();
    assert!(e.contains(&file.display().to_string()) && e.contains("safetensors"), "{e}");
    std::fs::remove_file(&file).unwrap();
    let e = load().err().unwrap().to_string();
    assert!(e.contains("not found"), "{e}");
}

/// Mixed precision: the frozen models in f16, the ControlNet cast to f16 for each forward from
/// its f32 variables, the loss in f32, dynamic loss scaling. On the CPU here (the tiny model);
/// the same code runs on a GPU, where f16/bf16 pay.
#[test]
fn mixed_precision_keeps_f32_master_weights_and_follows_the_f32_step() {
    let load16 = || {
        Generator::load(&fixture("tiny/sd"), &fixture("tiny/controlnet"), &Device::Cpu, DType::F16).unwrap()
    };
    let mut g16 = load16();
    let params = AdamWParams { lr: 1e-3, ..Default::default() };
    let mut t16 = Trainer::new(&g16, &fixture("tiny/controlnet"), params).unwrap();
    t16.add_lora(&mut g16, LoraSpec { rank: 2, alpha: 2.0 }, 0, None).unwrap();
    assert_eq!(t16.loss_scale.map(|l| l.scale), Some(train::LossScale::INITIAL));
    let t32 = Trainer::new(generator(), &fixture("tiny/controlnet"), params).unwrap();
    assert!(t32.loss_scale.is_none(), "f32 needs no loss scaling");
    let ex = example();
    let ac = alphas_cumprod(generator().schedule());
    let (ts, noise) = train::draw(7, 0, 0, &ex.latents, ac.len()).unwrap();
    let l32 = train::loss(generator().unet(), &t32.controlnet, &ac, &ex, &noise, ts).unwrap();
    let l16 = train::loss(g16.unet(), &t16.controlnet, &ac, &ex, &noise, ts).unwrap();
    assert_eq!(l16.dtype(), DType::F32, "the loss is taken in f32");
    let e = rel_l2(&l16.reshape(1).unwrap(), &l32.reshape(1).unwrap());
    eprintln!(
        "f16 loss {:.5} vs f32 {:.5}: {e:.2e}",
        l16.to_scalar::<f32>().unwrap(),
        l32.to_scalar::<f32>().unwrap()
    );
    assert!(e < 1e-3, "f16 loss differs from f32's by {e:.2e}");
    let g32 = train::gradients(&l32, &t32.controlnet).unwrap();
    let g16s = train::gradients(&l16, &t16.controlnet).unwrap();
    assert!(g16s.values().all(|g| g.dtype() == DType::F32), "gradients arrive at the f32 master weights");
    let (n32, n16) = (train::total_norm(&g32).unwrap(), train::total_norm(&g16s).unwrap());
    eprintln!("gradient norm f16 {n16:.5} vs f32 {n32:.5}");
    assert!((n16 - n32).abs() / n32 < 5e-3, "gradient norm {n16} vs {n32}");
    let big = "controlnet_down_blocks.0.weight";
    let e = rel_l2(&g16s[big], &g32[big]);
    eprintln!("gradient of {big}: f16 vs f32 {e:.2e}");
    assert!(e < 1e-2, "{big}: {e:.2e}");
    // A step: the master weights stay f32, the adapters too.
    let refs = [&ex];
    let s = t16.step(&g16, &refs, 7, 0, Some(1.0), 1e-3).unwrap();
    assert!(!s.skipped, "a scale of 2^16 does not overflow this gradient");
    assert!(t16.vars().values().all(|v| v.dtype() == DType::F32), "master weights in f32");
    // An overflowing scale: the update is skipped, the weights stay, the scale halves.
    t16.loss_scale = Some(train::LossScale { scale: 1e38, good_steps: 5 });
    let before = t16.controlnet.vars()[big].as_tensor().copy().unwrap();
    let s = t16.step(&g16, &refs, 7, 1, Some(1.0), 1e-3).unwrap();
    assert!(s.skipped, "f16 cannot hold a loss scaled by 1e38");
    assert_eq!(rel_l2(t16.controlnet.vars()[big].as_tensor(), &before), 0.0);
    assert_eq!(t16.loss_scale, Some(train::LossScale { scale: 5e37, good_steps: 0 }));
}
