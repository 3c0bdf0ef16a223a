//! Match-ControlNet: Stable Diffusion 1.5 + a depth ControlNet generating a cross-view
//! consistent image pair on one coupled canvas (source on top of target), in candle.
//!
//! Entry points: [`Generator::load`] once, then [`Generator::generate`] per batch of pairs
//! ([`GenerationParams`] for the shared settings, [`PairRequest`] per pair); depth conditions
//! from [`condition`]; decoder features for fusion from [`Generator::decoder_features`].
//! Model code never sees the server or the CLI: plain structs in, images and latents out.
//!
//! ```no_run
//! use gpcr_models::generate::{self, GenerationParams, Generator, NoProgress, PairRequest};
//! # fn main() -> gpcr_geometry::Result<()> {
//! # let (source_cloud, target_cloud) = (gpcr_geometry::cloud::PointCloud::default(), gpcr_geometry::cloud::PointCloud::default());
//! let device = gpcr_models::device::DeviceChoice::Auto.open()?;
//! let g = Generator::load("sd15".as_ref(), "controlnet-depth".as_ref(), &device, candle_core::DType::F32)?;
//! let params = GenerationParams { steps: 20, ..Default::default() }; // 512 x 512 views
//! let (src, src_cam) = generate::render_view(&source_cloud, params.width, params.height)?;
//! let (tgt, _) = generate::render_view(&target_cloud, params.width, params.height)?;
//! let condition = generate::condition_image(&src, &tgt, generate::DepthNormalization::Joint)?;
//! let pair = PairRequest { condition, seed: 7, init_latents: None };
//! let out = g.generate(&params, &[pair], &NoProgress)?.remove(0);
//! out.source.save("source.png").ok(); // also out.target, out.canvas, out.condition, out.latents
//! # let _ = src_cam; Ok(()) }
//! ```
//!
//! Numerics follow diffusers exactly (see `tests/generate_parity.rs`); on the CPU the hot paths
//! run in the kernels of [`cpu`] (f32), elsewhere in candle's ops (`cuda` feature).

pub mod activation_ops;
pub mod adamw_cpu;
pub mod attention;
pub mod attention_backward;
pub mod blocks;
pub mod condition;
pub mod config;
pub mod controlnet;
pub mod conv_backward;
pub mod coupled;

pub mod features;
#[cfg(feature = "fetch")]
pub mod fetch;
pub mod frozen;
pub mod linear_backward;
pub mod lora;
pub mod nn;
pub mod noise;
pub mod norm_ops;
/// Latents in and out as `.npy` files: the geometry layer's one NPY reader and writer.
pub use crate::cloud::io::npy;
pub mod params;
pub mod profile;
pub mod resnet;
pub mod scheduler;
pub mod text;
pub mod tiny;
pub mod train;
pub mod unet;
pub mod vae;
pub mod weight_grads;
pub mod weights;

pub use condition::{
    CameraKind, DepthNormalization, ViewCamera, condition_image, read_depth_png, render_view,
};
pub use coupled::{Generator, GeneratorInfo, split_canvas};
pub use features::{DecoderActivations, FeatureParams};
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

/// Compute precision of the diffusion models: f32 (the fastest on CPUs), f16 or bf16 (GPU).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    #[default]
    #[serde(alias = "float32")]
    F32,
    #[serde(alias = "float16", alias = "fp16")]
    F16,
    #[serde(alias = "bfloat16")]
    Bf16,
}

gpcr_geometry::choice_names!(Precision => "precision");

impl Precision {
    pub fn dtype(self) -> candle_core::DType {
        match self {
            Precision::F32 => candle_core::DType::F32,
            Precision::F16 => candle_core::DType::F16,
            Precision::Bf16 => candle_core::DType::BF16,
        }
    }
}
