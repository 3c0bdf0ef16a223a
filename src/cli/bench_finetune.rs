//! `gpcr bench finetune`: seconds per training step (forward through the trainable ControlNet
//! and the frozen UNet, backward, clipping, AdamW) at batch 1 on a coupled canvas, with SD
//! 1.5-shaped random weights (or given folders, or the tiny model), against the same step in
//! PyTorch/diffusers on the same folders (bench/generation/bench_finetune.py) in the same run.

use clap::Args;
use gpcr::error::{Error, Result};
use gpcr::generate::train::{AdamWParams, StepSeconds, Trainer};
use gpcr::generate::{Generator, tiny};
use std::path::PathBuf;
use std::time::Instant;

#[derive(Args, Debug)]
pub struct FinetuneBench {
    /// One view's side: the canvas is VIEW wide and 2*VIEW high (512: the paper's 1024x512).
    #[arg(long, default_value_t = 512)]
    pub view: u32,
    /// SD and ControlNet folders; without them SD 1.5-shaped random ones are written to a
    /// temporary folder (2.9 GB), or the tiny model with --tiny.
    #[arg(long)]
    pub sd: Option<PathBuf>,
    #[arg(long)]
    pub controlnet: Option<PathBuf>,
    #[arg(long)]
    pub tiny: bool,
    /// Timed steps after one warm-up (the best is reported).
    #[arg(long, default_value_t = 2)]
    pub repeat: usize,
    #[arg(long, default_value = "cpu")]
    pub device: gpcr::engine::choices::DeviceChoice,
    /// Compute precision: f32, or f16/bf16 with f32 master weights (mixed precision; PyTorch
    /// runs under autocast, with a GradScaler for f16).
    #[arg(long, default_value = "f32")]
    pub dtype: gpcr::generate::Precision,
    /// Python with torch + diffusers: also time PyTorch's step.
    #[arg(long)]
    pub python: Option<PathBuf>,
    #[arg(long)]
    pub json: bool,
}

pub fn run(b: FinetuneBench, machine: &super::bench_machine::Machine) -> Result<i32> {
    if b.view == 0 || !b.view.is_multiple_of(8) {
        return Err(Error::invalid_argument("view", b.view, "must be a positive multiple of 8"));
    }
    // The heap policy of `gpcr finetune`, on both sides (see `run_torch`).
    super::heap::keep_freed_memory();
    let device = b.device.open()?;
    let tmp = std::env::temp_dir().join(format!("gpcr-bench-finetune-{}", std::process::id()));
    let (sd, cn, model) = match (&b.sd, &b.controlnet) {
        (Some(sd), Some(cn)) => (sd.clone(), cn.clone(), "weights from --sd/--controlnet"),
        (None, None) => {
            let shapes = if b.tiny { tiny::RandomShapes::Tiny } else { tiny::RandomShapes::Sd15 };
            let m = tiny::init_random(&tmp, 0, shapes, candle_core::DType::F32)?;
            (m.sd, m.controlnet, if b.tiny { "tiny" } else { "sd15-random" })
        }
        _ => return Err(Error::invalid_argument("sd/controlnet", "one of them", "pass both or neither")),
    };
    let result = (|| -> Result<serde_json::Value> {
        let mut g = Generator::load(&sd, &cn, &device, b.dtype.dtype())?;
        let mut trainer = Trainer::new(&g, &cn, AdamWParams::default())?;
        if b.dtype == gpcr::generate::Precision::F32 {
            g.use_controlnet(trainer.controlnet.net.clone());
        }
        let (w, h) = (b.view, 2 * b.view);
        let canvas =
            image::RgbImage::from_fn(w, h, |x, y| image::Rgb([(x % 256) as u8, (y % 256) as u8, 128]));
        let cond = image::RgbImage::from_fn(w, h, |x, y| {
            let v = ((x + y) % 256) as u8;
            image::Rgb([v, v, v])
        });
        let ex = g.training_example(&canvas, &cond, "two views of one room")?;
        trainer.step(&g, &[&ex], 0, 0, Some(1.0), 1e-5)?;
        let mut steps = Vec::new();
        let mut best: Option<(f64, StepSeconds)> = None;
        for i in 0..b.repeat.max(1) {
            let t0 = Instant::now();
            let stats = trainer.step(&g, &[&ex], 0, 1 + i as u64, Some(1.0), 1e-5)?;
            let s = t0.elapsed().as_secs_f64();
            steps.push(s);
            if best.is_none_or(|(b, _)| s < b) {
                best = Some((s, stats.seconds));
            }
        }
        let (best, phases) = best.unwrap_or_default();
        Ok(serde_json::json!({
            "impl": "gpcr (candle 0.11.1)", "device": gpcr::device::device_name(&device), "model": model,
            "dtype": b.dtype.dtype().as_str(),
            "canvas": [h, w], "trainable_parameters": trainer.controlnet.parameters(),
            "threads": rayon::current_num_threads(), "seconds": best, "step_seconds": steps,
            "best_step_phases": {"forward": phases.forward, "backward": phases.backward, "optimizer": phases.optimizer}, "peak_rss_bytes": super::bench_generation::rss().1,
        }))
    })();
    // gpcr's models and buffers are dropped; hand their memory back before PyTorch's side runs.
    super::heap::release_freed_memory();
    let torch = match (&result, &b.python) {
        (Ok(_), Some(py)) => Some(run_torch(py, &b, &sd, &cn, &device)),
        _ => None,
    };
    let _ = std::fs::remove_dir_all(&tmp);
    let ours = result?;
    let torch = torch.transpose()?;
    if b.json {
        println!("{}", serde_json::json!({"gpcr": ours, "torch": torch, "machine": machine.record()}));
        return Ok(0);
    }
    let gb = |v: &serde_json::Value| v["peak_rss_bytes"].as_f64().unwrap_or(0.0) / (1u64 << 30) as f64;
    // Every timed step, not only the best: on a VM the spread between steps is the noise.
    let steps = |v: &serde_json::Value| {
        let all: Vec<String> = v["step_seconds"]
            .as_array()
            .map(|a| a.iter().filter_map(|s| s.as_f64()).map(|s| format!("{s:.2}")).collect())
            .unwrap_or_default();
        all.join(", ")
    };
    let phase = |k: &str| ours["best_step_phases"][k].as_f64().unwrap_or(f64::NAN);
    println!(
        "one training step (batch 1, {}x{} canvas, {model}, {}, {} threads): gpcr {:.2} s (steps {}; best: forward {:.2}, backward {:.2}, optimizer {:.2}), peak RSS {:.2} GiB",
        2 * b.view,
        b.view,
        b.dtype.dtype().as_str(),
        ours["threads"],
        ours["seconds"].as_f64().unwrap_or(f64::NAN),
        steps(&ours),
        phase("forward"),
        phase("backward"),
        phase("optimizer"),
        gb(&ours)
    );
    if let Some(t) = &torch {
        let (ts, os) =
            (t["seconds"].as_f64().unwrap_or(f64::NAN), ours["seconds"].as_f64().unwrap_or(f64::NAN));
        println!(
            "PyTorch {:.2} s (steps {}), peak RSS {:.2} GiB  [{}]; ratio gpcr / PyTorch {:.2} (time), {:.2} (memory)",
            ts,
            steps(t),
            gb(t),
            t["impl"].as_str().unwrap_or(""),
            os / ts,
            gb(&ours) / gb(t).max(1e-9)
        );
    }
    Ok(0)
}

fn run_torch(
    py: &std::path::Path,
    b: &FinetuneBench,
    sd: &std::path::Path,
    cn: &std::path::Path,
    device: &candle_core::Device,
) -> Result<serde_json::Value> {
    let script = super::bench_generation::repo_script("bench/generation/bench_finetune.py");
    let mut args: Vec<std::ffi::OsString> = vec!["--sd".into(), sd.into(), "--controlnet".into(), cn.into()];
    for (k, v) in [
        ("--view", b.view.to_string()),
        ("--repeat", b.repeat.to_string()),
        ("--threads", rayon::current_num_threads().to_string()),
        ("--device", gpcr::device::device_name(device)),
        ("--dtype", b.dtype.dtype().as_str().to_string()),
    ] {
        args.extend([k.into(), v.into()]);
    }
    super::bench_generation::script_json_with_env(
        py,
        &script,
        &args,
        &[("GLIBC_TUNABLES", super::heap::PEER_TUNABLES)],
    )
}
