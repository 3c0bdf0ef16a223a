//! `gpcr generate`: one coupled image pair from two depth maps or two clouds.

use super::args::CloudFlags;
use super::generation_args::DiffusionFlags;
use clap::Args;
use gpcr::camera::DepthImage;
use gpcr::cloud::io::read_cloud;
use gpcr::error::{Error, Result};
use gpcr::generate::{self, DepthNormalization, Generator, Latents, PairRequest, Progress, ViewCamera, npy};
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Args, Debug)]
pub struct GenerateArgs {
    /// Stable Diffusion 1.5 folder in diffusers layout (unet/, vae/, text_encoder/, tokenizer/, scheduler/).
    #[arg(long)]
    pub sd: Option<PathBuf>,
    /// Depth ControlNet folder (config.json + diffusion_pytorch_model[.fp16].safetensors).
    #[arg(long)]
    pub controlnet: Option<PathBuf>,
    /// Source depth map (16-bit PNG, --depth-scale units per metre); used unresized at --width x --height.
    #[arg(long, conflicts_with = "source")]
    pub source_depth: Option<PathBuf>,
    /// Target depth map (16-bit PNG).
    #[arg(long, conflicts_with = "target")]
    pub target_depth: Option<PathBuf>,
    /// Source cloud (PLY, PCD, XYZ, NPY, or depth PNG with --intrinsics), rendered at --width x --height.
    #[arg(long)]
    pub source: Option<PathBuf>,
    /// Target cloud.
    #[arg(long)]
    pub target: Option<PathBuf>,
    /// Seed of the initial noise (gpcr's own generator: not the noise diffusers draws for a seed).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Start from these latents (.npy, float32/64, (1,4,2H/8,W/8)) instead of seeded noise.
    #[arg(long)]
    pub init_latents: Option<PathBuf>,
    /// Width of one view in pixels.
    #[arg(long)]
    pub width: Option<u32>,
    /// Height of one view in pixels (the canvas is twice as tall; default 512 x 512).
    #[arg(long)]
    pub height: Option<u32>,
    /// Normalise each view's inverse depth by its own min/max instead of jointly.
    #[arg(long)]
    pub per_view_normalization: bool,
    /// Output folder: source.png, target.png, canvas.png, condition.png, latents.npy, generation.json.
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub diffusion: DiffusionFlags,
    #[command(flatten)]
    pub clouds: CloudFlags,
}

struct Quiet;
impl Progress for Quiet {
    fn on_step(&self, step: usize, total: usize) {
        eprintln!("gpcr: step {step}/{total}");
    }
}

fn view(a: &GenerateArgs, (w, h): (u32, u32), is_source: bool) -> Result<(DepthImage, Option<ViewCamera>)> {
    let (depth, cloud, name) = if is_source {
        (&a.source_depth, &a.source, "source")
    } else {
        (&a.target_depth, &a.target, "target")
    };
    match (depth, cloud) {
        (Some(p), _) => Ok((generate::read_depth_png(p, a.clouds.depth_scale, w, h)?, None)),
        (None, Some(p)) => {
            let (c, _) = read_cloud(p, &a.clouds.read_options(is_source, 5_000_000)?)?;
            let (d, cam) = generate::render_view(&c, w, h)?;
            Ok((d, Some(cam)))
        }
        (None, None) => Err(Error::invalid_argument(
            name,
            "",
            format!("give --{name}-depth DEPTH.png or --{name} CLOUD (with --intrinsics for depth images)"),
        )),
    }
}

fn save_png(img: &image::RgbImage, path: &Path) -> Result<()> {
    img.save(path).map_err(|e| Error::io(path, &std::io::Error::other(e.to_string())))
}

pub fn run(a: GenerateArgs) -> Result<i32> {
    let (Some(sd), Some(cn)) = (&a.sd, &a.controlnet) else {
        return Err(generate::not_configured());
    };
    // The request defaults of `config/default.toml`'s [generation], as everywhere.
    let mut o = gpcr::engine::RequestOptions { width: a.width, height: a.height, ..Default::default() };
    a.diffusion.apply(&mut o);
    let params = o.generation_params(&super::generation_args::defaults())?;
    let (src, src_cam) = view(&a, (params.width, params.height), true)?;
    let (tgt, tgt_cam) = view(&a, (params.width, params.height), false)?;
    let norm = if a.per_view_normalization { DepthNormalization::PerView } else { DepthNormalization::Joint };
    let condition = generate::condition_image(&src, &tgt, norm)?;
    let init_latents = match &a.init_latents {
        Some(p) => {
            let (shape, data) = npy::read_f32(p)?;
            let shape: [usize; 4] = match shape.as_slice() {
                [b, c, h, w] => [*b, *c, *h, *w],
                [c, h, w] => [1, *c, *h, *w],
                _ => {
                    return Err(Error::invalid_argument(
                        "init-latents",
                        p.display(),
                        format!("shape {shape:?} is not (1,4,h,w)"),
                    ));
                }
            };
            Some(Latents { shape, data })
        }
        None => None,
    };
    let t0 = Instant::now();
    let g = Generator::load_with_lora(
        sd,
        cn,
        a.diffusion.lora.as_deref(),
        &a.diffusion.device.open()?,
        a.diffusion.dtype.dtype(),
    )?;
    let load_s = t0.elapsed().as_secs_f64();
    let t1 = Instant::now();
    let pair = PairRequest { condition, seed: a.seed, init_latents };
    let out = g.generate(&params, &[pair], &Quiet)?.remove(0);
    let gen_s = t1.elapsed().as_secs_f64();
    std::fs::create_dir_all(&a.out).map_err(|e| Error::io(&a.out, &e))?;
    save_png(&out.source, &a.out.join("source.png"))?;
    save_png(&out.target, &a.out.join("target.png"))?;
    save_png(&out.canvas, &a.out.join("canvas.png"))?;
    save_png(&out.condition, &a.out.join("condition.png"))?;
    npy::write_f32(&a.out.join("latents.npy"), &out.latents.shape, &out.latents.data)?;
    let describe =
        |c: &Option<ViewCamera>| c.map(|c| c.describe()).unwrap_or_else(|| "depth map given".into());
    let summary = serde_json::json!({
        "out": a.out.display().to_string(),
        "files": ["source.png", "target.png", "canvas.png", "condition.png", "latents.npy"],
        "params": params,
        "seed": a.seed,
        "normalization": norm,
        "source_camera": src_cam,
        "target_camera": tgt_cam,
        "models": g.info,
        "seconds": {"load": load_s, "generate": gen_s},
    });
    let text = serde_json::to_string_pretty(&summary).unwrap_or_default();
    std::fs::write(a.out.join("generation.json"), &text)
        .map_err(|e| Error::io(&a.out.join("generation.json"), &e))?;
    println!("source camera: {}", describe(&src_cam));
    println!("target camera: {}", describe(&tgt_cam));
    println!(
        "wrote {} (source.png, target.png, canvas.png, condition.png, latents.npy) in {gen_s:.1} s",
        a.out.display()
    );
    Ok(0)
}
