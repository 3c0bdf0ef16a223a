//! `gpcr models ...`: make a tiny random model, check a model folder, fetch real weights, and
//! say where every weight file comes from (`gpcr models sources`).

use clap::{Args, Subcommand};
use gpcr::error::Result;
use gpcr::generate::{Generator, tiny};
use std::path::PathBuf;

#[derive(Args, Debug)]
pub struct ModelsArgs {
    #[command(subcommand)]
    pub command: ModelsCommand,
}

#[derive(Subcommand, Debug)]
pub enum ModelsCommand {
    /// Write a tiny random-initialised SD + ControlNet in diffusers layout (DIR/sd, DIR/controlnet)
    /// for development and tests: it runs the whole pipeline in seconds and generates noise.
    InitTiny {
        dir: PathBuf,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Write random-initialised models of other shapes: `--shapes sd15` has SD 1.5's and a depth
    /// ControlNet's (1.4 G parameters, 2.9 GB in f16), for timing and memory on a GPU where the
    /// real weights cannot be had. Their images are noise.
    InitRandom {
        dir: PathBuf,
        #[arg(long, default_value = "sd15")]
        shapes: tiny::RandomShapes,
        /// Precision of the stored weights: f32, f16 or bf16.
        #[arg(long, default_value = "f16")]
        dtype: gpcr::generate::Precision,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Load an SD folder and a ControlNet folder and print what they hold.
    Check {
        #[arg(long)]
        sd: PathBuf,
        #[arg(long)]
        controlnet: PathBuf,
        /// Where to load them: auto, cpu, cuda or cuda:N.
        #[arg(long, default_value = "auto")]
        device: gpcr::engine::choices::DeviceChoice,
    },
    /// Download SD 1.5 and a depth ControlNet from the Hugging Face Hub (needs the `fetch`
    /// feature and a network).
    Fetch(FetchArgs),
    /// Where each model's weights come from (nothing is downloaded at run time for the image
    /// features: fetch the files yourself and pass the flags or settings printed here).
    Sources,
}

/// The generator's weights, beside the image features' (`weight_flags::sources`).
const GENERATOR_SOURCES: &str = "\
sd      Stable Diffusion 1.5 + a depth ControlNet (diffusers layout): `gpcr models fetch`.
        Load: --sd DIR --controlnet DIR  |  models.sd, models.controlnet
";

#[derive(Args, Debug)]
pub struct FetchArgs {
    /// Where to put `sd/` and `controlnet/`.
    #[arg(long, default_value = "models")]
    pub dir: PathBuf,
    #[arg(long, default_value = "stable-diffusion-v1-5/stable-diffusion-v1-5")]
    pub sd_repo: String,
    #[arg(long, default_value = "lllyasviel/control_v11f1p_sd15_depth")]
    pub controlnet_repo: String,
    /// Download the fp16 weight files (half the size; converted to f32 on load).
    #[arg(long)]
    pub fp16: bool,
}

pub fn run(a: ModelsArgs) -> Result<i32> {
    match a.command {
        ModelsCommand::InitTiny { dir, seed } => {
            let m = tiny::init_tiny(&dir, seed)?;
            println!(
                "wrote tiny random models: --sd {} --controlnet {}",
                m.sd.display(),
                m.controlnet.display()
            );
            Ok(0)
        }
        ModelsCommand::InitRandom { dir, shapes, dtype, seed } => {
            let m = tiny::init_random(&dir, seed, shapes, dtype.dtype())?;
            println!(
                "wrote random {shapes} models ({dtype}): --sd {} --controlnet {}",
                m.sd.display(),
                m.controlnet.display()
            );
            Ok(0)
        }
        ModelsCommand::Check { sd, controlnet, device } => {
            let g = Generator::load(&sd, &controlnet, &device.open()?, candle_core::DType::F32)?;
            println!("{}", serde_json::to_string_pretty(&g.info).unwrap_or_default());
            Ok(0)
        }
        ModelsCommand::Fetch(f) => fetch(f),
        ModelsCommand::Sources => {
            print!("{}{GENERATOR_SOURCES}", super::weight_flags::sources());
            Ok(0)
        }
    }
}

#[cfg(not(feature = "fetch"))]
fn fetch(_: FetchArgs) -> Result<i32> {
    Err(gpcr::error::Error::new(
        gpcr::error::ErrorCode::ModelUnavailable,
        "this gpcr was built without the `fetch` feature: rebuild with `cargo build --release --features fetch`, \
         or download the diffusers folders yourself and pass --sd/--controlnet",
    ))
}

#[cfg(feature = "fetch")]
fn fetch(f: FetchArgs) -> Result<i32> {
    let m = gpcr::generate::fetch::fetch(&f.dir, &f.sd_repo, &f.controlnet_repo, f.fp16)?;
    println!("downloaded: --sd {} --controlnet {}", m.sd.display(), m.controlnet.display());
    Ok(0)
}
