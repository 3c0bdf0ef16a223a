//! Match-ControlNet: Stable Diffusion 1.5 + a depth ControlNet generating a cross-view
//! consistent image pair on one coupled canvas (source on top of target), in candle.
//!
//! Entry points: [`Generator::load`] once, then [`Generator::generate`] per batch of pairs
//! ([`GenerationParams`] for the shared settings, [`PairRequest`] per pair); depth conditions
//! from [`condition`]; decoder features for fusion from [`Generator::decoder_features`].
//! Model code never sees the server or the CLI: plain structs in, images and latents out.

pub mod attention;
pub mod blocks;
pub mod condition;
pub mod config;
pub mod controlnet;
pub mod coupled;
pub mod cpu;
pub mod features;
#[cfg(feature = "fetch")]
pub mod fetch;
pub mod nn;
pub mod noise;
pub mod npy;
pub mod params;
pub mod profile;
pub mod resnet;
pub mod scheduler;
pub mod text;
pub mod tiny;
pub mod unet;
pub mod vae;
pub mod weights;

pub use condition::{
    CameraKind, DepthNormalization, ViewCamera, condition_image, read_depth_png, render_view,
};
pub use coupled::{Generator, ModelInfo, split_canvas};
pub use features::{FeatureMap, FeatureParams};
pub use params::{
    Callbacks, DEFAULT_PROMPT, GenerationParams, Latents, NoProgress, PairOutput, PairRequest, Progress,
};
pub use scheduler::SamplerKind;

use crate::error::{Error, ErrorCode};

/// The error every entry point gives when no weights are configured: generation is
/// unavailable, and this says why and how to enable it.
pub fn not_configured() -> Error {
    Error::new(
        ErrorCode::ModelUnavailable,
        "generation is unavailable: no Stable Diffusion / ControlNet weights are configured \
         (pass --sd SD_DIR --controlnet CN_DIR with diffusers-layout folders, e.g. from `gpcr models fetch`, \
         or use `gpcr models init-tiny DIR` for a tiny random model that only exercises the code)",
    )
}

/// `f32`, `f16` or `bf16` (command-line and config spelling).
pub fn parse_dtype(s: &str) -> Result<candle_core::DType, String> {
    match s {
        "f32" | "float32" => Ok(candle_core::DType::F32),
        "f16" | "float16" | "fp16" => Ok(candle_core::DType::F16),
        "bf16" | "bfloat16" => Ok(candle_core::DType::BF16),
        _ => Err(format!("unknown dtype {s:?}: expected f32, f16 or bf16")),
    }
}

/// The device models run on: the first CUDA GPU when built with the `cuda` feature and one is
/// present, else the CPU.
pub fn default_device() -> candle_core::Device {
    #[cfg(feature = "cuda")]
    if let Ok(d) = candle_core::Device::new_cuda(0) {
        return d;
    }
    candle_core::Device::Cpu
}
