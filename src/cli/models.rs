//! `gpcr models ...`: make a tiny random model, check a model folder, fetch real weights.

use clap::{Args, Subcommand};
use gpcr::error::Result;
use gpcr::generate::{Generator, default_device, tiny};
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
    /// Load an SD folder and a ControlNet folder and print what they hold.
    Check {
        #[arg(long)]
        sd: PathBuf,
        #[arg(long)]
        controlnet: PathBuf,
    },
    /// Download SD 1.5 and a depth ControlNet from the Hugging Face Hub (needs the `fetch`
    /// feature and a network).
    Fetch(FetchArgs),
}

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
        ModelsCommand::Check { sd, controlnet } => {
            let g = Generator::load(&sd, &controlnet, &default_device(), candle_core::DType::F32)?;
            println!("{}", serde_json::to_string_pretty(&g.info).unwrap_or_default());
            Ok(0)
        }
        ModelsCommand::Fetch(f) => fetch(f),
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
