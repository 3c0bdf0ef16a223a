//! `gpcr bench features`: seconds per image of the learned image-feature networks (ALIKE's
//! full-resolution maps, XFeat's 1/8 maps, DINOv2's 518x518 patch tokens) on a fixed thread
//! count, against the references of tools/parity/ (PyTorch for ALIKE, onnxruntime on the ONNX
//! file for XFeat, transformers' `Dinov2Model` for DINOv2) run in the same process tree with the
//! same thread count when `--python` is given.

use clap::Args;
use gpcr::error::{Error, Result};
use gpcr::features::alike::{Alike, AlikeSize};
use gpcr::features::xfeat::Xfeat;
use image::RgbImage;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Args, Debug)]
pub struct FeaturesBench {
    /// ALIKE weights folder (alike-{t,s,n,l}.pth).
    #[arg(long)]
    pub alike: Option<PathBuf>,
    /// ALIKE sizes to time, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "t,s,n,l")]
    pub alike_sizes: Vec<AlikeSize>,
    /// XFeat ONNX file.
    #[arg(long)]
    pub xfeat: Option<PathBuf>,
    /// DINOv2 weights folder (transformers layout; `tools/parity/dinov2_reference.py save DIR`
    /// makes a random ViT-S/14 with transformers' patch tokens of a fixed input, checked here).
    #[arg(long)]
    pub dinov2: Option<PathBuf>,
    /// Python with torch + onnxruntime (tools/parity/README.md): also time the references.
    #[arg(long)]
    pub python: Option<PathBuf>,
    /// Threads for both sides.
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// Timed repetitions after two warm-up runs (the best is reported).
    #[arg(long, default_value_t = 5)]
    pub repeat: usize,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Where to run: auto, cpu, cuda or cuda:N (the references run on the same device).
    #[arg(long, default_value = "cpu")]
    pub device: gpcr::engine::choices::DeviceChoice,
    /// Precision on a GPU: f32, f16 or bf16 (the CPU runs the project's f32 kernels).
    #[arg(long, default_value = "f32")]
    pub dtype: gpcr::generate::Precision,
}

/// A deterministic textured image (the networks' cost does not depend on the content).
fn test_image(w: u32, h: u32) -> RgbImage {
    let mut s = 0x9e37_79b9_u32;
    RgbImage::from_fn(w, h, |_, _| {
        s ^= s << 13;
        s ^= s >> 17;
        s ^= s << 5;
        image::Rgb([s as u8, (s >> 8) as u8, (s >> 16) as u8])
    })
}

/// Best wall time of `f` over `repeat` runs after two warm-ups.
fn time<T>(repeat: usize, mut f: impl FnMut() -> Result<T>) -> Result<f64> {
    for _ in 0..2 {
        f()?;
    }
    let mut best = f64::INFINITY;
    for _ in 0..repeat.max(1) {
        let t0 = Instant::now();
        f()?;
        best = best.min(t0.elapsed().as_secs_f64());
    }
    Ok(best)
}

/// One reference timing (a JSON line from tools/parity/*_reference.py bench).
fn reference(py: &Path, script: &str, args: &[String]) -> Result<serde_json::Value> {
    let path = super::bench_generation::repo_script(&format!("tools/parity/{script}"));
    let args: Vec<std::ffi::OsString> =
        std::iter::once("bench".into()).chain(args.iter().map(Into::into)).collect();
    super::bench_generation::script_json(py, &path, &args)
}

pub fn run(b: FeaturesBench, machine: &super::bench_machine::Machine) -> Result<i32> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(b.threads.max(1))
        .build()
        .map_err(|e| Error::internal(format!("thread pool: {e}")))?;
    let mut rows: Vec<serde_json::Value> = Vec::new();
    let rep = b.repeat;
    let (device, dtype) = (b.device.open()?, b.dtype.dtype());
    gpcr::device::check_precision(&device, dtype)?;
    let on = gpcr::device::device_name(&device);
    let common = |extra: &[&str]| -> Vec<String> {
        let mut v = vec!["--threads".to_string(), b.threads.to_string(), "--repeat".into(), rep.to_string()];
        v.extend(["--device".to_string(), on.clone(), "--dtype".into(), b.dtype.to_string()]);
        v.extend(extra.iter().map(|s| s.to_string()));
        v
    };
    if let Some(dir) = &b.alike {
        for &size in &b.alike_sizes {
            let m = Alike::load(dir, size)?.place(&device, dtype)?;
            let img = test_image(640, 480);
            let ours = pool.install(|| time(rep, || m.dense(&img, 1)))?;
            let backend = pool.install(|| time(rep, || m.dense(&img, gpcr::features::alike::CELL_STRIDE)))?;
            let weights = dir.display().to_string();
            let r = match &b.python {
                Some(py) => Some(reference(
                    py,
                    "alike_reference.py",
                    &common(&["--size", &size.to_string(), "--weights", &weights]),
                )?),
                None => None,
            };
            rows.push(serde_json::json!({
                "model": format!("alike-{size}"), "input": "640x480", "what": "full-resolution descriptor + score maps",
                "gpcr_seconds": ours, "gpcr_backend_seconds": backend, "reference": r,
            }));
        }
    }
    if let Some(file) = &b.xfeat {
        let m = Xfeat::load(file)?.place(&device, dtype)?;
        let img = test_image(640, 480);
        let ours = pool.install(|| time(rep, || m.dense(&img)))?;
        rows.push(serde_json::json!({
            "model": "xfeat", "input": "640x480", "what": "1/8 descriptors, reliability, keypoint logits",
            "gpcr_seconds": ours, "reference": null,
        }));
        // The ONNX file's own input (640 rows x 360 columns), where onnxruntime can run it.
        let img = test_image(360, 640);
        let ours = pool.install(|| time(rep, || m.dense(&img)))?;
        let file_arg = file.display().to_string();
        let r = match &b.python {
            Some(py) => Some(reference(py, "xfeat_reference.py", &common(&["--model", &file_arg]))?),
            None => None,
        };
        rows.push(serde_json::json!({
            "model": "xfeat", "input": "360x640", "what": "the same maps; onnxruntime runs the whole graph (plus NMS and top-k)",
            "gpcr_seconds": ours, "reference": r,
        }));
    }
    if let Some(dir) = &b.dinov2 {
        let args = common(&["--weights", &dir.display().to_string()]);
        rows.extend(dinov2_rows(dir, &b, (&device, dtype), &pool, &args)?);
    }
    if rows.is_empty() {
        return Err(Error::invalid_argument(
            "alike/xfeat/dinov2",
            "none",
            "pass --alike DIR, --xfeat FILE and/or --dinov2 DIR",
        ));
    }
    let precision = if device.is_cpu() { "f32".to_string() } else { b.dtype.to_string() };
    if b.json {
        let out = serde_json::json!({
            "threads": b.threads, "device": on, "dtype": precision, "rows": rows, "machine": machine.record(),
        });
        println!("{out}");
        return Ok(0);
    }
    println!("seconds per image, best of {rep} after 2 warm-ups, {} threads, {on}, {precision}", b.threads);
    println!(
        "{:<9} {:>8} {:>10} {:>12} {:>7}  reference",
        "model", "input", "gpcr s", "reference s", "ratio"
    );
    for r in &rows {
        let ours = r["gpcr_seconds"].as_f64().unwrap_or(f64::NAN);
        let (refs, what) = match r["reference"].as_object() {
            Some(o) => {
                (o["seconds"].as_f64().unwrap_or(f64::NAN), o["impl"].as_str().unwrap_or("").to_string())
            }
            None if b.python.is_none() => (f64::NAN, "skipped: pass --python PY (torch, onnxruntime)".into()),
            None => (f64::NAN, "none at this input".into()),
        };
        println!(
            "{:<9} {:>8} {:>10.4} {:>12.4} {:>6.2}x  {what}",
            r["model"].as_str().unwrap_or(""),
            r["input"].as_str().unwrap_or(""),
            ours,
            refs,
            ours / refs,
        );
        if let Some(s) = r["candle_blocks_seconds"].as_f64() {
            println!("{:<9} {:>8} {:>10.4}  (candle-transformers' blocks, the non-CPU path)", "", "", s);
        }
        if let Some(e) = r["rel_l2_vs_transformers"].as_f64() {
            println!("{:<9} {:>8}  patch tokens vs transformers: relative L2 {e:.2e}", "", "");
        }
        if let Some(s) = r["gpcr_backend_seconds"].as_f64() {
            println!(
                "{:<9} {:>8} {:>10.4}  (the backend: head on a {}-pixel grid)",
                "",
                "",
                s,
                gpcr::features::alike::CELL_STRIDE
            );
        }
    }
    Ok(0)
}

/// DINOv2 rows: the CPU forward (and candle-transformers' blocks) on the folder's stored input
/// when `dinov2_reference.py save` wrote one (its transformers output checked), else on the
/// bench image; transformers' time on the same weights.
fn dinov2_rows(
    dir: &Path,
    b: &FeaturesBench,
    (device, dtype): (&candle_core::Device, candle_core::DType),
    pool: &rayon::ThreadPool,
    args: &[String],
) -> Result<Vec<serde_json::Value>> {
    use candle_core::Device;
    use gpcr::features::dinov2::Dinov2;
    let m = Dinov2::load_in(dir, device, dtype)?;
    let stored = dir.join("patch_tokens.safetensors");
    let internal = |e: candle_core::Error| Error::internal(format!("{}: {e}", stored.display()));
    let (pixels, want) = if stored.is_file() {
        let t = candle_core::safetensors::load(&stored, &Device::Cpu).map_err(internal)?;
        let px = t
            .get("pixel_values")
            .map(|p| p.unsqueeze(0)?.to_device(device)?.to_dtype(dtype))
            .transpose()
            .map_err(internal)?;
        (px, t.get("patch_tokens").cloned())
    } else {
        (None, None)
    };
    let pixels = match pixels {
        Some(p) => p,
        None => m.pixel_values(&test_image(640, 480))?,
    };
    let rel_l2 = match &want {
        Some(w) => {
            let ours = m.patch_tokens(&pixels)?.to_device(&Device::Cpu).map_err(internal)?;
            let e = |e: candle_core::Error| Error::internal(format!("comparing: {e}"));
            let num = (ours - w).and_then(|d| d.sqr()).and_then(|d| d.sum_all()).map_err(e)?;
            let den = w.sqr().and_then(|d| d.sum_all()).map_err(e)?;
            let (num, den): (f32, f32) = (num.to_scalar().map_err(e)?, den.to_scalar().map_err(e)?);
            Some((num as f64 / den as f64).sqrt())
        }
        None => None,
    };
    let ours = pool.install(|| time(b.repeat, || m.patch_tokens(&pixels)))?;
    drop(m);
    // On the CPU, candle-transformers' blocks too (what a GPU runs); on a GPU that is `ours`.
    let candle = if device.is_cpu() {
        let c = Dinov2::load_candle_blocks(dir, &Device::Cpu, candle_core::DType::F32)?;
        Some(pool.install(|| time(b.repeat.min(3), || c.patch_tokens(&pixels)))?)
    } else {
        None
    };
    let r = match &b.python {
        Some(py) => Some(reference(py, "dinov2_reference.py", args)?),
        None => None,
    };
    Ok(vec![serde_json::json!({
        "model": "dinov2", "input": "518x518", "what": "patch tokens (last_hidden_state[1:])",
        "gpcr_seconds": ours, "candle_blocks_seconds": candle, "rel_l2_vs_transformers": rel_l2, "reference": r,
    })])
}
