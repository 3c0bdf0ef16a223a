//! Generation flags of `gpcr register`: with `--sd` and `--controlnet` the clouds are rendered
//! to depth, a Match-ControlNet image pair is generated, and the fusion may use it.

use clap::Args;
use gpcr::cloud::PointCloud;
use gpcr::engine::Capabilities;
use gpcr::engine::generation::{conditions, decide};
use gpcr::error::{Error, Result};
use gpcr::features::dinov2::Dinov2;
use gpcr::features::{FeatureModels, FusionOptions, GeneratedViews};
use gpcr::generate::{self, DEFAULT_PROMPT, GenerationParams, Generator, Progress, SamplerKind};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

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
    /// Size of one generated view (the canvas is twice as tall).
    #[arg(long, default_value_t = 512)]
    pub gen_width: u32,
    #[arg(long, default_value_t = 512)]
    pub gen_height: u32,
    #[command(flatten)]
    pub diffusion: DiffusionFlags,
    /// DINOv2 weights folder (config.json + model.safetensors, as facebook/dinov2-small ships)
    /// for --image-features dinov2.
    #[arg(long)]
    pub dinov2: Option<PathBuf>,
    /// Write condition.png, source.png, target.png and canvas.png here (`eval`: one sub-folder
    /// per pair).
    #[arg(long)]
    pub write_images: Option<PathBuf>,
}

/// The denoising settings `gpcr generate` and `gpcr register` share.
#[derive(Args, Debug)]
pub struct DiffusionFlags {
    /// The coupled prompt (both views are one stacked image).
    #[arg(long, default_value = DEFAULT_PROMPT)]
    pub prompt: String,
    /// Negative prompt (the unconditional half of classifier-free guidance).
    #[arg(long, default_value = "")]
    pub negative_prompt: String,
    /// Denoising steps.
    #[arg(long, default_value_t = 20)]
    pub steps: usize,
    /// Classifier-free guidance scale (1 or less: no guidance).
    #[arg(long, default_value_t = 7.5)]
    pub guidance: f64,
    /// ControlNet conditioning scale (multiplies every residual).
    #[arg(long, default_value_t = 1.0)]
    pub controlnet_scale: f64,
    /// Sampler: ddim or dpm-solver++.
    #[arg(long, default_value = "ddim", value_parser = |s: &str| SamplerKind::parse(s).map_err(|e| e.message))]
    pub scheduler: SamplerKind,
    /// Compute precision: f32 (default; the fastest on CPUs), f16 or bf16 (for the cuda build).
    #[arg(long, default_value = "f32", value_parser = generate::parse_dtype)]
    pub dtype: candle_core::DType,
}

impl DiffusionFlags {
    /// The generator's settings for views of `width` x `height`.
    pub fn params(&self, width: u32, height: u32) -> GenerationParams {
        GenerationParams {
            prompt: self.prompt.clone(),
            negative_prompt: self.negative_prompt.clone(),
            steps: self.steps,
            guidance_scale: self.guidance,
            controlnet_scale: self.controlnet_scale,
            scheduler: self.scheduler,
            width,
            height,
        }
    }
}

struct StepsOnStderr;
impl Progress for StepsOnStderr {
    fn on_step(&self, step: usize, total: usize) {
        eprintln!("gpcr: denoising step {step}/{total}");
    }
}

/// What generation did for one registration.
pub struct GenerationOutcome {
    pub views: Option<GeneratedViews>,
    pub models: FeatureModels,
    pub report: serde_json::Value,
}

/// The models the flags name, loaded once (for every pair of an eval).
pub struct LoadedModels {
    pub models: FeatureModels,
    caps: Capabilities,
    load_s: f64,
}

impl GenerationFlags {
    /// Load the generator and DINOv2 when their folders are given.
    pub fn load(&self) -> Result<LoadedModels> {
        self.diffusion.params(self.gen_width, self.gen_height).validate(8)?;
        let t0 = Instant::now();
        let device = generate::default_device();
        let generator = match (&self.sd, &self.controlnet) {
            (Some(sd), Some(cn)) => Some(Arc::new(Generator::load(sd, cn, &device, self.diffusion.dtype)?)),
            _ => None,
        };
        let dinov2 = match &self.dinov2 {
            Some(dir) => Some(Arc::new(Dinov2::load(dir, &device)?)),
            None => None,
        };
        let models = FeatureModels { sd: generator, dinov2 };
        let caps = Capabilities {
            geometric_registration: true,
            colour_registration: true,
            generation: models.sd.is_some(),
            generation_reason: models.sd.is_none().then(|| generate::not_configured().message),
            image_features: Capabilities::feature_names(&models),
            models: vec![],
        };
        Ok(LoadedModels { models, caps, load_s: t0.elapsed().as_secs_f64() })
    }

    /// Decide like the server does and generate the pair when the fusion will use it.
    pub fn run(
        &self,
        loaded: &LoadedModels,
        [source, target]: [&PointCloud; 2],
        fusion: &FusionOptions,
        colour_views: bool,
        seed: u64,
        images: Option<&Path>,
    ) -> Result<GenerationOutcome> {
        let params = self.diffusion.params(self.gen_width, self.gen_height);
        let models = loaded.models.clone();
        let wanted = decide(self.generation, fusion, &loaded.caps, colour_views)?;
        let (Some(g), true) = (&models.sd, wanted) else {
            let why = loaded.caps.generation_reason.clone();
            let report = serde_json::json!({"ran": false, "reason": why.unwrap_or_else(|| "not needed: both views carry colour".into())});
            return Ok(GenerationOutcome { views: None, models, report });
        };
        let c = conditions(source, target, &params)?;
        let t1 = Instant::now();
        let out = g.generate(&params, &[c.request(seed)], &StepsOnStderr)?.remove(0);
        let gen_s = t1.elapsed().as_secs_f64();
        if let Some(dir) = images {
            std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, &e))?;
            for (name, img) in [
                ("condition", &out.condition),
                ("source", &out.source),
                ("target", &out.target),
                ("canvas", &out.canvas),
            ] {
                save_png(img, &dir.join(format!("{name}.png")))?;
            }
        }
        let views = c.views(&out);
        let report = serde_json::json!({
            "ran": true,
            "seed": seed,
            "params": params,
            "source_camera": views.source.camera_description,
            "target_camera": views.target.camera_description,
            "images": images.map(|d| d.display().to_string()),
            "seconds": {"load": loaded.load_s, "generate": gen_s},
        });
        Ok(GenerationOutcome { views: Some(views), models, report })
    }
}

/// Whether both clouds can be seen with colour through a camera (uploaded images or per-point
/// colours): the `auto` image source then uses colour, not generated images.
pub fn colour_views(clouds: [(&PointCloud, bool); 2]) -> bool {
    clouds.iter().all(|(c, image)| c.camera.is_some() && (*image || c.colors.is_some()))
}

fn save_png(img: &image::RgbImage, path: &Path) -> Result<()> {
    img.save(path).map_err(|e| Error::io(path, &std::io::Error::other(e.to_string())))
}
