//! `gpcr bench pipeline`: batched coupled generation end to end (text encoding, `--steps` DDIM
//! steps with guidance and ControlNet, VAE decode, 8-bit images) for several batch sizes: pairs
//! per second and per-pair latency, what the server's batching queue is for. With `--python`,
//! diffusers' StableDiffusionControlNetPipeline on the same folders, device, precision and
//! batches (bench/generation/bench_pipeline.py), in the same run.

use clap::Args;
use gpcr::error::{Error, Result};
use gpcr::generate::{GenerationParams, Generator, NoProgress, PairRequest, SamplerKind, tiny};
use std::path::PathBuf;
use std::time::Instant;

#[derive(Args, Debug)]
pub struct PipelineBench {
    /// SD folder and ControlNet folder (`gpcr models init-random DIR --shapes sd15` makes
    /// SD 1.5-shaped random ones); without them, the tiny model in a temporary folder.
    #[arg(long)]
    pub sd: Option<PathBuf>,
    #[arg(long)]
    pub controlnet: Option<PathBuf>,
    /// Side of one view: the canvas is VIEW wide and 2*VIEW high.
    #[arg(long, default_value_t = 512)]
    pub view: u32,
    #[arg(long, default_value_t = 20)]
    pub steps: usize,
    /// Batch sizes (pairs denoised together), comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,2,4,8")]
    pub batch: Vec<usize>,
    /// Timed runs per batch size after one warm-up (the best is reported).
    #[arg(long, default_value_t = 1)]
    pub repeat: usize,
    #[arg(long, default_value = "auto")]
    pub device: gpcr::engine::choices::DeviceChoice,
    #[arg(long, default_value = "f32")]
    pub dtype: gpcr::generate::Precision,
    /// Python with torch + diffusers: also time diffusers' pipeline.
    #[arg(long)]
    pub python: Option<PathBuf>,
    #[arg(long)]
    pub json: bool,
}

/// A depth-like control image for pair `i`: two smooth ramps, one per view, differing per pair.
fn condition(view: u32, i: usize) -> image::RgbImage {
    image::RgbImage::from_fn(view, 2 * view, |x, y| {
        let v = ((x + y + 17 * i as u32) % 256) as u8;
        image::Rgb([v, v, v])
    })
}

fn params(b: &PipelineBench, steps: usize) -> GenerationParams {
    GenerationParams {
        prompt: "a photo of a room, consistent views".into(),
        negative_prompt: String::new(),
        steps,
        guidance_scale: 7.5,
        controlnet_scale: 1.0,
        scheduler: SamplerKind::Ddim,
        width: b.view,
        height: b.view,
    }
}

fn pairs(b: &PipelineBench, n: usize) -> Vec<PairRequest> {
    (0..n)
        .map(|i| PairRequest { condition: condition(b.view, i), seed: i as u64, init_latents: None })
        .collect()
}

pub fn run(b: PipelineBench, machine: &super::bench_machine::Machine) -> Result<i32> {
    if b.view == 0 || !b.view.is_multiple_of(8) || b.batch.contains(&0) || b.steps == 0 {
        return Err(Error::invalid_argument(
            "view/batch/steps",
            b.view,
            "view a positive multiple of 8, batch and steps >= 1",
        ));
    }
    let device = b.device.open()?;
    let dtype = b.dtype.dtype();
    gpcr::device::check_precision(&device, dtype)?;
    let tmp = std::env::temp_dir().join(format!("gpcr-bench-pipeline-{}", std::process::id()));
    let (sd, cn, model) = match (&b.sd, &b.controlnet) {
        (Some(sd), Some(cn)) => (sd.clone(), cn.clone(), "weights from --sd/--controlnet"),
        (None, None) => {
            let m = tiny::init_tiny(&tmp, 0)?;
            (m.sd, m.controlnet, "tiny")
        }
        _ => return Err(Error::invalid_argument("sd/controlnet", "one of them", "pass both or neither")),
    };
    let t0 = Instant::now();
    let g = Generator::load(&sd, &cn, &device, dtype)?;
    let load_s = t0.elapsed().as_secs_f64();
    // Warm-up: kernels compiled and loaded, allocator primed.
    g.generate(&params(&b, 2), &pairs(&b, 1), &NoProgress)?;
    let mut rows = Vec::new();
    for &n in &b.batch {
        let watch = gpcr::device::MemoryWatch::start(&device);
        let mut best = f64::INFINITY;
        for _ in 0..b.repeat.max(1) {
            let t = Instant::now();
            let out = g.generate(&params(&b, b.steps), &pairs(&b, n), &NoProgress)?;
            best = best.min(t.elapsed().as_secs_f64());
            debug_assert_eq!(out.len(), n);
        }
        let peak = watch.map(gpcr::device::MemoryWatch::peak_used);
        rows.push(serde_json::json!({
            "batch": n, "seconds": best, "pairs_per_second": n as f64 / best, "latency_seconds": best,
            "peak_device_memory_bytes_above_weights": peak,
        }));
    }
    let ours = serde_json::json!({
        "impl": "gpcr (candle 0.11.1)", "device": gpcr::device::device_name(&device), "dtype": b.dtype.to_string(),
        "model": model, "canvas": [2 * b.view, b.view], "steps": b.steps, "scheduler": "ddim", "guidance_scale": 7.5,
        "load_seconds": load_s, "rows": rows,
    });
    let torch = b.python.as_ref().map(|py| run_diffusers(py, &b, &sd, &cn, &device));
    let _ = std::fs::remove_dir_all(&tmp);
    let torch = torch.transpose()?;
    if b.json {
        println!("{}", serde_json::json!({"gpcr": ours, "diffusers": torch, "machine": machine.record()}));
        return Ok(0);
    }
    println!(
        "{} DDIM steps + VAE decode, {}x{} canvas, {model}, on {} in {}",
        b.steps,
        2 * b.view,
        b.view,
        ours["device"].as_str().unwrap_or(""),
        b.dtype
    );
    println!(
        "{:>6} {:>12} {:>12} {:>14} {:>14}",
        "batch", "gpcr pairs/s", "gpcr s", "diffusers p/s", "diffusers s"
    );
    let theirs = torch.as_ref().and_then(|t| t["rows"].as_array().cloned()).unwrap_or_default();
    for (i, r) in ours["rows"].as_array().into_iter().flatten().enumerate() {
        let t = theirs.get(i);
        let f = |v: Option<&serde_json::Value>, k: &str| v.and_then(|v| v[k].as_f64()).unwrap_or(f64::NAN);
        println!(
            "{:>6} {:>12.3} {:>12.3} {:>14.3} {:>14.3}",
            r["batch"].as_u64().unwrap_or(0),
            f(Some(r), "pairs_per_second"),
            f(Some(r), "seconds"),
            f(t, "pairs_per_second"),
            f(t, "seconds")
        );
    }
    Ok(0)
}

fn run_diffusers(
    py: &std::path::Path,
    b: &PipelineBench,
    sd: &std::path::Path,
    cn: &std::path::Path,
    device: &candle_core::Device,
) -> Result<serde_json::Value> {
    let script = super::bench_generation::repo_script("bench/generation/bench_pipeline.py");
    let mut args: Vec<std::ffi::OsString> = vec!["--sd".into(), sd.into(), "--controlnet".into(), cn.into()];
    for (k, v) in
        [("--view", b.view.to_string()), ("--steps", b.steps.to_string()), ("--repeat", b.repeat.to_string())]
    {
        args.extend([k.into(), v.into()]);
    }
    args.extend([
        "--device".into(),
        gpcr::device::device_name(device).into(),
        "--dtype".into(),
        b.dtype.to_string().into(),
    ]);
    args.push("--batch".into());
    args.extend(b.batch.iter().map(|n| n.to_string().into()));
    super::bench_generation::script_json(py, &script, &args)
}
