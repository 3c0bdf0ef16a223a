//! `gpcr bench parity`: does this device reproduce the references? The tiny generator's
//! 4-step pipelines (latents and decoded images) against diffusers' (tests/fixtures/generate),
//! ALIKE's and XFeat's maps against PyTorch's and onnxruntime's (tests/fixtures/learned, trained
//! weights from `--models`), and DINOv2's patch tokens against transformers'
//! (tests/fixtures/dinov2), each as a relative L2 error (||ours - ref|| / ||ref||) against the
//! precision's tolerance. The fixtures were made once on a CPU with PyTorch; this is what a
//! borrowed GPU runs first (bench/gpu/run.sh), and what a user runs on a new GPU or driver.

use candle_core::{DType, Device, IndexOp, Tensor};
use clap::Args;
use gpcr::error::{Error, Result};
use gpcr::features::alike::{Alike, AlikeSize};
use gpcr::features::dinov2::Dinov2;
use gpcr::features::xfeat::Xfeat;
use gpcr::generate::{Generator, Latents, NoProgress, PairRequest, SamplerKind, tiny};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

#[derive(Args, Debug)]
pub struct ParityBench {
    /// Where to run: auto, cpu, cuda or cuda:N.
    #[arg(long, default_value = "auto")]
    pub device: gpcr::engine::choices::DeviceChoice,
    /// Precisions to check, comma-separated (f32 within 1e-4; f16, bf16 within 2e-2).
    #[arg(long, value_delimiter = ',', default_value = "f32")]
    pub dtype: Vec<gpcr::generate::Precision>,
    /// The trained ALIKE / XFeat weights (a folder holding alike/ and xfeat/, as ../shared/models).
    #[arg(long)]
    pub models: Option<PathBuf>,
    /// The repository's tests/fixtures (found beside the build tree or the working directory).
    #[arg(long)]
    pub fixtures: Option<PathBuf>,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    pub json: bool,
}

/// One comparison.
#[derive(serde::Serialize)]
struct Check {
    model: &'static str,
    what: String,
    dtype: &'static str,
    rel_l2: f64,
    tolerance: f64,
    pass: bool,
}

fn tolerance(dtype: DType) -> f64 {
    if dtype == DType::F32 { 1e-4 } else { 2e-2 }
}

fn internal(what: &str) -> impl Fn(candle_core::Error) -> Error + '_ {
    move |e| Error::internal(format!("{what}: {e}"))
}

fn rel_l2(ours: &Tensor, want: &Tensor) -> Result<f64> {
    let f = || -> candle_core::Result<f64> {
        let (a, b) = (ours.to_dtype(DType::F64)?.to_device(&Device::Cpu)?, want.to_dtype(DType::F64)?);
        let a = a.reshape(b.shape())?;
        let num = (a - &b)?.sqr()?.sum_all()?.to_scalar::<f64>()?;
        let den = b.sqr()?.sum_all()?.to_scalar::<f64>()?;
        Ok((num / den).sqrt())
    };
    f().map_err(internal("comparing"))
}

/// A fixture folder's reference tensors and its metadata.
struct Reference {
    tensors: HashMap<String, Tensor>,
    file: PathBuf,
}

impl Reference {
    fn open(file: PathBuf) -> Result<Reference> {
        let tensors = candle_core::safetensors::load(&file, &Device::Cpu)
            .map_err(|e| Error::invalid_argument("fixtures", file.display(), format!("cannot read: {e}")))?;
        Ok(Reference { tensors, file })
    }

    fn get(&self, name: &str) -> Result<&Tensor> {
        self.tensors.get(name).ok_or_else(|| {
            Error::invalid_argument("fixtures", self.file.display(), format!("has no tensor {name}"))
        })
    }

    /// One string of the file's `__metadata__`.
    fn metadata(&self, key: &str) -> Result<String> {
        let bytes = std::fs::read(&self.file).map_err(|e| Error::io(&self.file, &e))?;
        let meta =
            safetensors::SafeTensors::read_metadata(&bytes).ok().and_then(|(_, m)| m.metadata().clone());
        meta.and_then(|m| m.get(key).cloned()).ok_or_else(|| {
            Error::invalid_argument("fixtures", self.file.display(), format!("no metadata {key}"))
        })
    }
}

struct Run<'a> {
    device: &'a Device,
    dtype: DType,
    checks: Vec<Check>,
}

impl Run<'_> {
    fn check(&mut self, model: &'static str, what: String, ours: &Tensor, want: &Tensor) -> Result<()> {
        let (rel_l2, tolerance) = (rel_l2(ours, want)?, tolerance(self.dtype));
        let pass = rel_l2 < tolerance;
        self.checks.push(Check { model, what, dtype: self.dtype.as_str(), rel_l2, tolerance, pass });
        Ok(())
    }

    fn host(&self, data: Vec<f32>, shape: &[usize]) -> Result<Tensor> {
        Tensor::from_vec(data, shape, &Device::Cpu).map_err(internal("output"))
    }

    /// The tiny generator's 4-step DDIM and DPM-Solver++ pipelines (the parity test's).
    fn generator(&mut self, dir: &Path) -> Result<()> {
        let r = Reference::open(dir.join("reference.safetensors"))?;
        let g = Generator::load(&dir.join("tiny/sd"), &dir.join("tiny/controlnet"), self.device, self.dtype)?;
        let prompts: Vec<String> = serde_json::from_str(&r.metadata("prompts")?)
            .map_err(|e| Error::internal(format!("{}: prompts: {e}", r.file.display())))?;
        let cond = r.get("cn_cond_u8")?.i(0).map_err(internal("fixture"))?;
        let (h, w, _) = cond.dims3().map_err(internal("fixture"))?;
        let bytes: Vec<u8> = cond.flatten_all().and_then(|t| t.to_vec1()).map_err(internal("fixture"))?;
        let condition = image::RgbImage::from_raw(w as u32, h as u32, bytes)
            .ok_or_else(|| Error::internal("fixture condition image"))?;
        let init: Vec<f32> =
            r.get("pipe_init")?.flatten_all().and_then(|t| t.to_vec1()).map_err(internal("fixture"))?;
        for (name, kind) in [("ddim", SamplerKind::Ddim), ("dpm", SamplerKind::DpmSolverPp)] {
            let params = tiny::fixture_pipeline_params(prompts.first().cloned().unwrap_or_default(), kind);
            let init_latents = Some(Latents { shape: [1, 4, 16, 8], data: init.clone() });
            let pair = PairRequest { condition: condition.clone(), seed: 0, init_latents };
            let out = g.generate(&params, &[pair], &NoProgress)?.remove(0);
            let lat = self.host(out.latents.data, &[1, 4, 16, 8])?;
            self.check(
                "generator",
                format!("4-step {name} latents"),
                &lat,
                r.get(&format!("pipe_{name}_latents"))?,
            )?;
            let on = lat
                .to_device(self.device)
                .and_then(|t| t.to_dtype(self.dtype))
                .map_err(internal("latents"))?;
            let img = g.decode_raw(&on)?;
            self.check(
                "generator",
                format!("4-step {name} image"),
                &img,
                r.get(&format!("pipe_{name}_image"))?,
            )?;
        }
        Ok(())
    }

    fn alike(&mut self, dir: &Path, weights: &Path) -> Result<()> {
        let r = Reference::open(dir.join("alike/reference.safetensors"))?;
        for size in AlikeSize::ALL {
            let m = Alike::load(weights, size)?.on_tensors(self.device, self.dtype)?;
            let (w, h) = match size {
                AlikeSize::T | AlikeSize::L => (64, 48),
                AlikeSize::S | AlikeSize::N => (32, 24),
            };
            for frame in [100, 150] {
                let file = dir.join(format!("alike/frame{frame}_{w}x{h}.png"));
                let img =
                    image::open(&file).map_err(|e| Error::invalid_argument("fixtures", file.display(), e))?;
                let out = m.dense(&img.to_rgb8(), 1)?;
                let key = format!("alike-{size}/frame{frame}");
                let d = self.host(out.descriptors, &[out.dim, h, w])?;
                self.check("alike", format!("{key} descriptors"), &d, r.get(&format!("{key}/descriptors"))?)?;
                let s = self.host(out.scores, &[h, w])?;
                self.check("alike", format!("{key} scores"), &s, r.get(&format!("{key}/scores"))?)?;
            }
        }
        Ok(())
    }

    fn xfeat(&mut self, dir: &Path, file: &Path) -> Result<()> {
        let r = Reference::open(dir.join("xfeat/reference.safetensors"))?;
        let m = Xfeat::load(file)?.on_tensors(self.device, self.dtype)?;
        for frame in [100, 150] {
            let file = dir.join(format!("xfeat/frame{frame}_360x640.png"));
            let img =
                image::open(&file).map_err(|e| Error::invalid_argument("fixtures", file.display(), e))?;
            let out = m.dense(&img.to_rgb8())?;
            let (rows, cols) = (out.rows, out.cols);
            let key = format!("frame{frame}");
            let d = self.host(out.descriptors, &[64, rows, cols])?;
            self.check("xfeat", format!("{key} descriptors"), &d, r.get(&format!("{key}/descriptors"))?)?;
            let rel = self.host(out.reliability, &[rows, cols])?;
            self.check("xfeat", format!("{key} reliability"), &rel, r.get(&format!("{key}/reliability"))?)?;
            if let Ok(want) = r.get(&format!("{key}/keypoint_logits")) {
                let k = self.host(out.keypoint_logits, &[65, rows, cols])?;
                self.check("xfeat", format!("{key} keypoint logits"), &k, want)?;
            }
        }
        Ok(())
    }

    /// The tiny DINOv2 through candle-transformers' blocks (what every non-CPU device runs; on
    /// the CPU too here, so that the dry run checks the same path).
    fn dinov2(&mut self, dir: &Path) -> Result<()> {
        let r = Reference::open(dir.join("reference.safetensors"))?;
        let m = Dinov2::load_candle_blocks(&dir.join("tiny"), self.device, self.dtype)?;
        let file = dir.join("image.png");
        let img = image::open(&file).map_err(|e| Error::invalid_argument("fixtures", file.display(), e))?;
        let grid = m.patch_features(&img.to_rgb8())?;
        let ours = self.host(grid.data, &[grid.grid_h * grid.grid_w, grid.dim])?;
        let want = r.get("last_hidden_state")?.i(1..).map_err(internal("fixture"))?;
        self.check("dinov2", "patch tokens (tiny ViT)".into(), &ours, &want)
    }
}

pub fn run(b: ParityBench) -> Result<i32> {
    let device = b.device.open()?;
    let fixtures =
        b.fixtures.clone().unwrap_or_else(|| super::bench_generation::repo_script("tests/fixtures"));
    if !fixtures.join("generate/reference.safetensors").is_file() {
        return Err(Error::invalid_argument(
            "fixtures",
            fixtures.display(),
            "holds no generate/reference.safetensors: run from the repository's root or pass --fixtures",
        ));
    }
    let models = b.models.clone().unwrap_or_else(|| super::bench_generation::repo_script("../shared/models"));
    let mut checks = Vec::new();
    let mut skipped = Vec::new();
    for precision in &b.dtype {
        let dtype = precision.dtype();
        gpcr::device::check_precision(&device, dtype)?;
        let mut run = Run { device: &device, dtype, checks: Vec::new() };
        run.generator(&fixtures.join("generate"))?;
        if models.join("alike").is_dir() && models.join("xfeat").is_dir() {
            run.alike(&fixtures.join("learned"), &models.join("alike"))?;
            run.xfeat(&fixtures.join("learned"), &models.join("xfeat/xfeat_2048_640x360.onnx"))?;
        } else if b.models.is_some() {
            let why = "holds no alike/ and xfeat/ (the trained weights, as ../shared/models)";
            return Err(Error::invalid_argument("models", models.display(), why));
        } else if !skipped.iter().any(|s: &String| s.starts_with("alike")) {
            skipped.push(format!("alike, xfeat: no trained weights at {} (pass --models)", models.display()));
        }
        run.dinov2(&fixtures.join("dinov2"))?;
        checks.extend(run.checks);
    }
    let failed = checks.iter().filter(|c| !c.pass).count();
    let name = gpcr::device::device_name(&device);
    let memory = gpcr::device::memory(&device);
    if b.json {
        let out = serde_json::json!({
            "device": name, "device_memory": memory, "checks": checks, "failed": failed, "skipped": skipped,
        });
        println!("{out}");
    } else {
        let on = memory.map_or(name.clone(), |m| format!("{name} ({})", m.name));
        println!("parity on {on}: relative L2 error against the references");
        for c in &checks {
            let verdict = if c.pass { "ok" } else { "FAILED" };
            println!(
                "{:<9} {:<5} {:<36} {:>9.2e} < {:.0e}  {verdict}",
                c.model, c.dtype, c.what, c.rel_l2, c.tolerance
            );
        }
        for s in &skipped {
            println!("skipped  {s}");
        }
        println!("{} checks, {failed} failed", checks.len());
    }
    Ok(if failed == 0 { 0 } else { 1 })
}
