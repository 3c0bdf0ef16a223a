//! `gpcr bench generation`: time one classifier-free-guided denoising step (ControlNet + UNet,
//! batch 2) on a coupled canvas, report seconds, peak RSS and where the time goes, and run the
//! PyTorch side (bench/generation/bench_torch.py) in the same run for comparison.

use super::bench_machine::Machine;
use candle_core::{DType, Device, Tensor};
use clap::{Args, Subcommand};
use gpcr::error::{Error, Result};
use gpcr::generate::config::{ControlNetConfig, UNetConfig};
use gpcr::generate::controlnet::{ControlNet, build_controlnet};
use gpcr::generate::noise::SplitMix;
use gpcr::generate::unet::{UNet, build_unet};
use gpcr::generate::weights::{RandomBackend, run_err};
use gpcr::generate::{profile, tiny};
use std::path::PathBuf;
use std::time::Instant;

#[derive(Args, Debug)]
pub struct BenchArgs {
    #[command(subcommand)]
    pub what: BenchWhat,
}

#[derive(Subcommand, Debug)]
pub enum BenchWhat {
    /// One CFG step of SD 1.5 UNet + ControlNet on a coupled canvas (view on top of view).
    Generation(GenerationBench),
    /// Seconds per image of the learned image features (ALIKE, XFeat) vs PyTorch / onnxruntime.
    Features(super::bench_features::FeaturesBench),
    /// Whether this device reproduces the references (generator, ALIKE, XFeat, DINOv2).
    Parity(super::bench_parity::ParityBench),
    /// Batched coupled generation end to end: pairs per second by batch size, vs diffusers.
    Pipeline(super::bench_pipeline::PipelineBench),
    /// One fine-tuning step of the ControlNet (forward, backward, AdamW) vs PyTorch.
    Finetune(super::bench_finetune::FinetuneBench),
}

#[derive(Args, Debug)]
pub struct GenerationBench {
    /// Side of one view in pixels: the canvas is VIEW x 2*VIEW (256, 512; 64 with --tiny).
    #[arg(long, default_value_t = 512)]
    pub view: usize,
    /// Random weights of SD 1.5's shapes (the default unless --sd and --controlnet are given).
    #[arg(long)]
    pub random_weights: bool,
    /// The tiny test model instead of SD 1.5's shapes (runs in seconds).
    #[arg(long)]
    pub tiny: bool,
    /// Real weights: an SD folder (its unet/) and a ControlNet folder.
    #[arg(long)]
    pub sd: Option<PathBuf>,
    #[arg(long)]
    pub controlnet: Option<PathBuf>,
    /// Python with torch + diffusers: also run bench/generation/bench_torch.py and compare.
    #[arg(long)]
    pub python: Option<PathBuf>,
    /// Time the UNet alone (no ControlNet).
    #[arg(long)]
    pub unet_only: bool,
    /// Timed repetitions (the best is reported).
    #[arg(long, default_value_t = 1)]
    pub repeat: usize,
    /// Also time the VAE decode of the canvas latents (batch 1).
    #[arg(long)]
    pub vae: bool,
    /// Time only the VAE decode (no UNet / ControlNet step; gpcr side only).
    #[arg(long)]
    pub vae_only: bool,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Where to run: auto, cpu, cuda or cuda:N (timings wait for the device to finish).
    #[arg(long, default_value = "auto")]
    pub device: gpcr::engine::choices::DeviceChoice,
    /// Precision of the weights and activations: f32, f16 or bf16 (a GPU's).
    #[arg(long, default_value = "f32")]
    pub dtype: gpcr::generate::Precision,
}

/// The bench's device and precision, and a seeded input put there.
struct Placement {
    device: Device,
    dtype: DType,
}

impl Placement {
    fn of(b: &GenerationBench) -> Result<Placement> {
        let (device, dtype) = (b.device.open()?, b.dtype.dtype());
        gpcr::device::check_precision(&device, dtype)?;
        Ok(Placement { device, dtype })
    }

    fn put(&self, t: Tensor) -> Result<Tensor> {
        t.to_device(&self.device).and_then(|t| t.to_dtype(self.dtype)).map_err(run_err("bench input"))
    }

    /// Wait for the device's queued work, so that a time taken after it is the work's own.
    fn sync(&self) -> Result<()> {
        self.device.synchronize().map_err(run_err("device synchronize"))
    }
}

/// (VmRSS, VmHWM) of this process in bytes (Linux; 0 elsewhere).
pub fn rss() -> (u64, u64) {
    let text = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let field = |name: &str| {
        text.lines()
            .find(|l| l.starts_with(name))
            .and_then(|l| l.split_whitespace().nth(1))
            .and_then(|v| v.parse::<u64>().ok())
            .unwrap_or(0)
            * 1024
    };
    (field("VmRSS:"), field("VmHWM:"))
}

/// User + system CPU seconds of this process so far (Linux /proc; 0 elsewhere): less sensitive
/// than wall time to other work on a shared machine.
fn cpu_seconds() -> f64 {
    let text = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    // Fields after the parenthesised command name; utime and stime are the 12th and 13th.
    let rest = text.rsplit_once(')').map(|(_, r)| r).unwrap_or("");
    let f: Vec<f64> = rest.split_whitespace().map(|x| x.parse().unwrap_or(0.0)).collect();
    (f.get(11).unwrap_or(&0.0) + f.get(12).unwrap_or(&0.0)) / 100.0
}

fn randn(shape: &[usize], seed: u64, scale: f32) -> Result<Tensor> {
    let n = shape.iter().product();
    let v: Vec<f32> = SplitMix::new(seed).normals(n).into_iter().map(|x| x * scale).collect();
    Tensor::from_vec(v, shape, &Device::Cpu).map_err(run_err("bench input"))
}

fn parse<T: serde::de::DeserializeOwned>(v: serde_json::Value) -> Result<T> {
    serde_json::from_value(v).map_err(|e| Error::internal(e.to_string()))
}

pub fn run(a: BenchArgs) -> Result<i32> {
    let machine = Machine::start();
    // A timing report in text ends with what it ran on (a JSON one holds it as `machine`).
    let text_timing = match &a.what {
        BenchWhat::Generation(b) => !b.json,
        BenchWhat::Features(b) => !b.json,
        BenchWhat::Pipeline(b) => !b.json,
        BenchWhat::Finetune(b) => !b.json,
        BenchWhat::Parity(_) => false,
    };
    let code = match a.what {
        BenchWhat::Generation(b) => generation(b, &machine),
        BenchWhat::Features(b) => super::bench_features::run(b, &machine),
        BenchWhat::Parity(b) => super::bench_parity::run(b),
        BenchWhat::Pipeline(b) => super::bench_pipeline::run(b, &machine),
        BenchWhat::Finetune(b) => super::bench_finetune::run(b, &machine),
    }?;
    if text_timing {
        println!("{}", super::bench_machine::describe(&machine.record()));
    }
    Ok(code)
}

fn generation(b: GenerationBench, machine: &Machine) -> Result<i32> {
    if b.view == 0 || !b.view.is_multiple_of(8) {
        return Err(Error::invalid_argument("view", b.view, "must be a positive multiple of 8"));
    }
    let at = Placement::of(&b)?;
    let (dev, dtype) = (at.device.clone(), at.dtype);
    // On a GPU: what the weights and the step take above the freshly opened device.
    let watch = gpcr::device::MemoryWatch::start(&dev);
    let t_load = Instant::now();
    let real = !b.random_weights && b.sd.is_some() && b.controlnet.is_some();
    if b.vae_only {
        profile::enable(true);
        let z = randn(&[1, 4, 2 * b.view / 8, b.view / 8], 3, 1.0)?;
        let v = time_vae(&b, real, &z)?;
        let (_, peak) = rss();
        println!(
            "VAE decode of a {}x{} canvas: {v:.2} s, peak RSS {:.2} GiB",
            2 * b.view,
            b.view,
            peak as f64 / (1u64 << 30) as f64
        );
        return Ok(0);
    }
    let (unet, cn): (UNet, Option<ControlNet>) = if real {
        let sd = b.sd.as_ref().map(|p| p.join("unet")).unwrap_or_default();
        let unet = build_unet(&sd, &dev, dtype)?;
        let cn = if b.unet_only {
            None
        } else {
            Some(build_controlnet(b.controlnet.as_ref().unwrap_or(&sd), &dev, dtype)?)
        };
        (unet, cn)
    } else {
        let (ucfg, ccfg) = if b.tiny {
            (tiny::tiny_unet_config(), tiny::tiny_controlnet_config())
        } else {
            (tiny::sd15_unet_config(), tiny::sd15_controlnet_config())
        };
        // Plain tensors from a seeded generator (never `Var`s: nothing autograd-related stays alive).
        let (vb, _) = RandomBackend::var_builder(1, false, &dev, dtype);
        let unet = UNet::new(vb, parse::<UNetConfig>(ucfg)?).map_err(run_err("random UNet"))?;
        let cn = if b.unet_only {
            None
        } else {
            let (vb, _) = RandomBackend::var_builder(2, false, &dev, dtype);
            Some(
                ControlNet::new(vb, parse::<ControlNetConfig>(ccfg)?)
                    .map_err(run_err("random ControlNet"))?,
            )
        };
        (unet, cn)
    };
    let load_s = t_load.elapsed().as_secs_f64();
    let (rss_weights, _) = rss();
    let cross = unet.config.base.cross_attention_dim;
    let (h, w) = (2 * b.view / 8, b.view / 8);
    // CFG: the unconditional and the conditional row of one pair.
    let x = at.put(randn(&[2, 4, h, w], 3, 1.0)?)?;
    let ctx = at.put(randn(&[2, 77, cross], 4, 1.0)?)?;
    let cond = at.put(randn(&[2, 3, 2 * b.view, b.view], 5, 0.5)?.abs().map_err(run_err("cond"))?)?;
    at.sync()?;
    profile::enable(true);

    let mut best = (f64::INFINITY, 0.0, 0.0);
    let mut best_cpu = f64::INFINITY;
    for _ in 0..b.repeat.max(1) {
        profile::reset();
        let c0 = cpu_seconds();
        let t0 = Instant::now();
        let res = match &cn {
            Some(cn) => Some(cn.forward(&x, 501.0, &ctx, &cond, 1.0).map_err(run_err("ControlNet"))?),
            None => None,
        };
        at.sync()?;
        let t1 = Instant::now();
        let eps = unet.forward(&x, 501.0, &ctx, res.as_ref()).map_err(run_err("UNet"))?;
        let _ = eps.sum_all().map_err(run_err("sum"))?;
        at.sync()?;
        let (cn_s, unet_s) = ((t1 - t0).as_secs_f64(), t1.elapsed().as_secs_f64());
        best_cpu = best_cpu.min(cpu_seconds() - c0);
        if cn_s + unet_s < best.0 {
            best = (cn_s + unet_s, cn_s, unet_s);
        }
    }
    let profile = profile::report();
    let vae_s = if b.vae { Some(time_vae(&b, real, &x)?) } else { None };
    let (_, peak) = rss();
    let peak_device = watch.map(gpcr::device::MemoryWatch::peak_used);
    let ours = serde_json::json!({
        "impl": "gpcr (candle 0.11.1)",
        "device": gpcr::device::device_name(&dev),
        "dtype": b.dtype.to_string(),
        "view": b.view,
        "canvas": [2 * b.view, b.view],
        "model": if b.tiny { "tiny" } else if real { "weights" } else { "sd15-random" },
        "threads": rayon::current_num_threads(),
        "seconds": best.0,
        "cpu_seconds": best_cpu,
        "controlnet_seconds": best.1,
        "unet_seconds": best.2,
        "load_seconds": load_s,
        "vae_decode_seconds": vae_s,
        "rss_weights_bytes": rss_weights,
        "peak_rss_bytes": peak,
        "peak_device_memory_bytes": peak_device,
        "profile": profile,
    });
    let torch = match &b.python {
        Some(py) => Some(run_torch(py, &b)?),
        None => None,
    };
    if b.json {
        println!("{}", serde_json::json!({"gpcr": ours, "torch": torch, "machine": machine.record()}));
        return Ok(0);
    }
    let gb = |x: u64| x as f64 / (1u64 << 30) as f64;
    println!(
        "one CFG step (batch 2{}) on a {}x{} canvas, {} weights, {} threads, on {} in {}",
        if cn.is_some() { ", ControlNet + UNet" } else { ", UNet only" },
        2 * b.view,
        b.view,
        ours["model"].as_str().unwrap_or(""),
        rayon::current_num_threads(),
        ours["device"].as_str().unwrap_or(""),
        b.dtype
    );
    println!(
        "gpcr:    {:>8.2} s wall, {:>7.2} s CPU   (ControlNet {:.2} s, UNet {:.2} s)   peak RSS {:.2} GiB (weights {:.2} GiB)",
        best.0,
        best_cpu,
        best.1,
        best.2,
        gb(peak),
        gb(rss_weights)
    );
    if let Some(t) = &torch {
        let ts = t["seconds"].as_f64().unwrap_or(f64::NAN);
        let tp = t["peak_rss_bytes"].as_u64().unwrap_or(0);
        let tc = t["cpu_seconds"].as_f64().unwrap_or(f64::NAN);
        println!(
            "PyTorch: {:>8.2} s wall, {:>7.2} s CPU   (ControlNet {:.2} s, UNet {:.2} s)   peak RSS {:.2} GiB   [{}]",
            ts,
            tc,
            t["controlnet_seconds"].as_f64().unwrap_or(f64::NAN),
            t["unet_seconds"].as_f64().unwrap_or(f64::NAN),
            gb(tp),
            t["impl"].as_str().unwrap_or("")
        );
        println!(
            "ratio gpcr / PyTorch: wall time {:.2}, CPU time {:.2}, peak memory {:.2}",
            best.0 / ts,
            best_cpu / tc,
            peak as f64 / tp.max(1) as f64
        );
        if let (Some(ours), Some(theirs)) = (peak_device, t["peak_device_memory_bytes"].as_u64()) {
            println!(
                "device memory at peak: gpcr {:.2} GiB (driver's count), PyTorch {:.2} GiB (reserved), ratio {:.2}",
                gb(ours),
                gb(theirs),
                ours as f64 / theirs.max(1) as f64
            );
        }
    }
    if let Some(v) = vae_s {
        let tv = torch.as_ref().and_then(|t| t["vae_decode_seconds"].as_f64());
        let shown = tv.map(|t| format!(", PyTorch {t:.2} s, ratio {:.2}", v / t)).unwrap_or_default();
        println!("VAE decode of the canvas (batch 1): gpcr {v:.2} s{shown}");
    }
    println!("where gpcr's time goes (ControlNet + UNet step):");
    let total: f64 = profile.iter().map(|p| p.seconds).sum();
    for p in &profile {
        let rate = if p.gflop > 0.0 {
            format!("{:>6.1} GFLOP, {:>5.0} GFLOP/s", p.gflop, p.gflop / p.seconds.max(1e-9))
        } else {
            String::new()
        };
        println!(
            "  {:<32} {:>8.2} s {:>5.1}%  {:>6} calls  {rate}",
            p.op,
            p.seconds,
            100.0 * p.seconds / best.0.max(1e-9),
            p.calls
        );
    }
    println!(
        "  {:<32} {:>8.2} s {:>5.1}%",
        "other (glue)",
        best.0 - total,
        100.0 * (best.0 - total) / best.0.max(1e-9)
    );
    Ok(0)
}

/// One VAE decode of latents shaped like one row of `x`.
fn time_vae(b: &GenerationBench, real: bool, x: &Tensor) -> Result<f64> {
    use gpcr::generate::config::VaeConfig;
    use gpcr::generate::vae::{Vae, build_vae};
    let at = Placement::of(b)?;
    let vae = if real {
        build_vae(&b.sd.as_ref().map(|p| p.join("vae")).unwrap_or_default(), &at.device, at.dtype)?
    } else {
        let cfg = if b.tiny { tiny::tiny_vae_config() } else { tiny::sd15_vae_config() };
        let (vb, _) = RandomBackend::var_builder(6, false, &at.device, at.dtype);
        Vae::new(vb, parse::<VaeConfig>(cfg)?).map_err(run_err("random VAE"))?
    };
    let z = at.put(x.narrow(0, 0, 1).map_err(run_err("latents"))?)?;
    at.sync()?;
    profile::reset();
    let t = Instant::now();
    let img = vae.decode(&z).map_err(run_err("VAE decode"))?;
    let _ = img.sum_all().map_err(run_err("sum"))?;
    at.sync()?;
    let s = t.elapsed().as_secs_f64();
    if !b.json {
        println!("VAE decode profile:");
        for p in profile::report().iter().filter(|p| p.seconds > 0.0) {
            println!("  {:<32} {:>8.2} s  {:>6} calls  {:>7.1} GFLOP", p.op, p.seconds, p.calls, p.gflop);
        }
    }
    Ok(s)
}

/// A script of the repository: in the source tree this binary was built from, else in the
/// working directory's (a binary built on one machine and run from a copy of the tree on
/// another, such as a borrowed GPU's).
pub fn repo_script(relative: &str) -> PathBuf {
    let built = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(relative);
    if built.is_file() { built } else { PathBuf::from(relative) }
}

/// Run `py SCRIPT ARGS...` (a reference side of a bench) and read the JSON object its last
/// line of output prints; a failure carries the script's stderr.
pub fn script_json(
    py: &std::path::Path,
    script: &std::path::Path,
    args: &[std::ffi::OsString],
) -> Result<serde_json::Value> {
    script_json_with_env(py, script, args, &[])
}

/// [`script_json`] with extra environment variables for the script.
pub fn script_json_with_env(
    py: &std::path::Path,
    script: &std::path::Path,
    args: &[std::ffi::OsString],
    env: &[(&str, &str)],
) -> Result<serde_json::Value> {
    let out = std::process::Command::new(py)
        .arg(script)
        .args(args)
        .envs(env.iter().copied())
        .output()
        .map_err(|e| Error::io(py, &e))?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        return Err(Error::internal(format!("{} failed: {err}", script.display())));
    }
    let text = String::from_utf8_lossy(&out.stdout);
    serde_json::from_str(text.lines().last().unwrap_or(""))
        .map_err(|e| Error::internal(format!("{} printed no JSON ({e}): {text}", script.display())))
}

fn run_torch(py: &std::path::Path, b: &GenerationBench) -> Result<serde_json::Value> {
    let script = repo_script("bench/generation/bench_torch.py");
    // The same device and precision on both sides (torch names the GPU `cuda:N` too).
    let device = gpcr::device::device_name(&b.device.open()?);
    let mut args: Vec<std::ffi::OsString> = Vec::new();
    let (threads, repeat) = (rayon::current_num_threads().to_string(), b.repeat.to_string());
    for (k, v) in [("--view", b.view.to_string()), ("--threads", threads), ("--device", device)] {
        args.extend([k.into(), v.into()]);
    }
    args.extend(["--dtype".into(), b.dtype.to_string().into()]);
    for (flag, on) in [("--tiny", b.tiny), ("--unet-only", b.unet_only), ("--vae", b.vae)] {
        if on {
            args.push(flag.into());
        }
    }
    args.extend(["--repeat".into(), repeat.into()]);
    script_json(py, &script, &args)
}
