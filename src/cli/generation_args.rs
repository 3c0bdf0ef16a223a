//! Model and generation flags of `gpcr register` and `gpcr eval`: with `--sd` and `--controlnet`
//! the clouds are rendered to depth, a Match-ControlNet image pair is generated when the fusion
//! will use it, and `--dinov2`, `--alike`, `--xfeat` (`weight_flags.rs`) load those image features.
//! Unset generation settings take `config/default.toml`'s `[generation]` defaults, the same as
//! the server's.

use super::weight_flags::{WeightFlags, weights_flag_hint};
use clap::Args;
use gpcr::config::Settings;
use gpcr::engine::choices::DeviceChoice;
use gpcr::engine::{LoadedModels, ModelConfig, Registrar, RequestDefaults, RequestOptions};
use gpcr::error::{Error, Result};
use gpcr::generate::{Precision, SamplerKind};
use std::path::{Path, PathBuf};

#[derive(Args, Debug)]
pub struct GenerationFlags {
    /// Stable Diffusion 1.5 folder (diffusers layout); with --controlnet, images are generated
    /// for the fusion when the clouds carry no colour (or --image-source generated).
    #[arg(long, requires = "controlnet")]
    pub sd: Option<PathBuf>,
    /// Depth ControlNet folder (config.json + diffusion_pytorch_model[.fp16].safetensors).
    #[arg(long, requires = "sd")]
    pub controlnet: Option<PathBuf>,
    /// Generate (true) or not (false) regardless of the automatic choice.
    #[arg(long)]
    pub generation: Option<bool>,
    /// Size of one generated view (the canvas is twice as tall; default 512 x 512).
    #[arg(long)]
    pub gen_width: Option<u32>,
    #[arg(long)]
    pub gen_height: Option<u32>,
    #[command(flatten)]
    pub diffusion: DiffusionFlags,
    /// `--dinov2`, `--alike`, `--alike-size`, `--xfeat`: the trained image features' weights.
    #[command(flatten)]
    pub weights: WeightFlags,
    /// Write condition.png, source.png, target.png and canvas.png here (`eval`: one sub-folder
    /// per pair).
    #[arg(long)]
    pub write_images: Option<PathBuf>,
}

/// The denoising settings `gpcr generate`, `gpcr register` and `gpcr eval` share.
#[derive(Args, Debug)]
pub struct DiffusionFlags {
    /// The coupled prompt (both views are one stacked image).
    #[arg(long)]
    pub prompt: Option<String>,
    /// Negative prompt (the unconditional half of classifier-free guidance).
    #[arg(long)]
    pub negative_prompt: Option<String>,
    /// Denoising steps (default 20).
    #[arg(long)]
    pub steps: Option<usize>,
    /// Classifier-free guidance scale (1 or less: no guidance; default 7.5).
    #[arg(long, visible_alias = "guidance")]
    pub guidance_scale: Option<f64>,
    /// ControlNet conditioning scale (multiplies every residual; default 1).
    #[arg(long)]
    pub controlnet_scale: Option<f64>,
    /// Sampler: ddim (default) or dpm-solver++.
    #[arg(long)]
    pub scheduler: Option<SamplerKind>,
    /// Compute precision: f32 (default; the fastest on CPUs), f16 or bf16 (for the cuda build).
    #[arg(long, default_value = "f32")]
    pub dtype: Precision,
    /// Where the models run: auto (a GPU when this build has CUDA and the machine one, else the
    /// CPU), cpu, cuda or cuda:N.
    #[arg(long, default_value = "auto")]
    pub device: DeviceChoice,
    /// LoRA adapters of the UNet: a folder holding pytorch_lora_weights.safetensors (a
    /// `gpcr finetune --lora-rank` checkpoint, or diffusers' LoRA output) or the file itself.
    #[arg(long)]
    pub lora: Option<PathBuf>,
}

impl DiffusionFlags {
    pub fn apply(&self, o: &mut RequestOptions) {
        o.prompt = self.prompt.clone();
        o.negative_prompt = self.negative_prompt.clone();
        o.steps = self.steps;
        o.guidance_scale = self.guidance_scale;
        o.controlnet_scale = self.controlnet_scale;
        o.scheduler = self.scheduler;
    }
}

/// The request defaults of the command line: the embedded `config/default.toml`.
pub fn defaults() -> RequestDefaults {
    RequestDefaults::from_settings(&Settings::defaults())
}

impl GenerationFlags {
    /// The models the flags name, loaded once (for every pair of an eval), in a registrar.
    pub fn registrar(&self) -> Result<Registrar> {
        let cfg = ModelConfig {
            sd: self.sd.clone(),
            controlnet: self.controlnet.clone(),
            unet_lora: self.diffusion.lora.clone(),
            precision: self.diffusion.dtype,
            device: self.diffusion.device,
            generation_hint: "pass --sd SD_DIR --controlnet CN_DIR with diffusers-layout folders (e.g. from \
                              `gpcr models fetch`), or `gpcr models init-tiny DIR` for a tiny random model"
                .into(),
            weights: self.weights.weights.clone(),
            weights_hint: weights_flag_hint,
        };
        Ok(Registrar::new(LoadedModels::load(&cfg)?, defaults()))
    }

    pub fn apply(&self, o: &mut RequestOptions) {
        o.generation = self.generation;
        o.width = self.gen_width;
        o.height = self.gen_height;
        self.diffusion.apply(o);
    }
}

/// Write a run's generated PNGs (condition, source, target, canvas) into `dir`.
pub fn write_images(
    dir: &Path,
    images: &std::collections::BTreeMap<gpcr::engine::ImageName, std::sync::Arc<Vec<u8>>>,
) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, &e))?;
    for (name, png) in images {
        let path = dir.join(format!("{name}.png"));
        std::fs::write(&path, png.as_slice()).map_err(|e| Error::io(&path, &e))?;
    }
    Ok(())
}

/// Denoising progress on stderr (generation takes minutes on a CPU).
struct StepsOnStderr;
impl gpcr::generate::Progress for StepsOnStderr {
    fn on_step(&self, step: usize, total: usize) {
        eprintln!("gpcr: denoising step {step}/{total}");
    }
}

/// One request through the use case, as the server's worker does it: plan, generate when the
/// plan says so, run; the generated images are written to `images` when given.
pub fn register_request(
    registrar: &Registrar,
    request: gpcr::engine::Request,
    images: Option<&Path>,
) -> Result<(gpcr::engine::Plan, gpcr::engine::Outcome)> {
    let plan = registrar.plan(request)?;
    let generated = if plan.generation.run {
        Some(registrar.generate(&[&plan], &StepsOnStderr).remove(0)?)
    } else {
        None
    };
    let outcome = registrar.run(&plan, generated, &gpcr::register::pipeline::Quiet)?;
    if let (Some(dir), true) = (images, outcome.generation.ran) {
        write_images(dir, &outcome.images)?;
    }
    Ok((plan, outcome))
}
