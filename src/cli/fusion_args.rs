//! Flags of image-feature fusion, shared by `register` and `eval`; unset ones take the fusion
//! defaults (colour statistics fused with FPFH by noisy-AND), the same as the server's.

use super::args::named_values;
use clap::Args;
use gpcr::engine::RequestOptions;
use gpcr::error::Result;
use gpcr::features::{FusionStrategy, ImageBackend, ImageSource};

#[derive(Args, Debug, Clone)]
pub struct FusionFlags {
    /// Image source: auto (uploaded colour when both views have it, else generated images when
    /// the generator is loaded, else none), color, generated, none.
    #[arg(long)]
    pub image_source: Option<ImageSource>,
    /// Image features, comma-separated: color, keypoints, dinov2, sd, alike, xfeat (the last four
    /// need weights).
    /// Default: color.
    #[arg(long, value_delimiter = ',')]
    pub image_features: Option<Vec<ImageBackend>>,
    /// How a dense image feature joins FPFH: noisy_and (or noisy-and), concat, none, or a
    /// comma-separated list (each strategy its own match set). Default: noisy_and.
    #[arg(long, value_delimiter = ',')]
    pub fusion: Option<Vec<FusionStrategy>>,
    /// Weight of the FPFH block in concat (the image block gets 1 - W; default 0.5).
    #[arg(long)]
    pub fusion_weight: Option<f32>,
    /// Let a fused estimate win even when it disagrees with geometry on fewer inliers.
    #[arg(long)]
    pub no_fallback: bool,
    /// Override any fusion option by name, e.g. `--fusion-set keypoints.ratio=0.8`
    /// (repeatable; names as in the fusion options, dotted for nested ones).
    #[arg(long = "fusion-set", value_name = "NAME=VALUE")]
    pub fusion_overrides: Vec<String>,
}

impl FusionFlags {
    /// Put the flags into the request's choices.
    pub fn apply(&self, o: &mut RequestOptions) -> Result<()> {
        o.image_source = self.image_source;
        o.image_features = self.image_features.clone();
        o.fusion = self.fusion.clone();
        o.fusion_weight = self.fusion_weight;
        o.fallback = self.no_fallback.then_some(false);
        o.fusion_options = named_values("fusion-set", &self.fusion_overrides)?;
        Ok(())
    }
}
