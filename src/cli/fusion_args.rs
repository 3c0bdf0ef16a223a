//! Flags of image-feature fusion, shared by `register` and `eval`.

use clap::Args;
use gpcr::error::{Error, Result};
use gpcr::features::{FusionOptions, FusionStrategy, ImageBackend, ImageSource};

#[derive(Args, Debug, Clone)]
pub struct FusionFlags {
    /// Image source: auto (uploaded colour when both views have it, else none: no generator is
    /// configured), color, generated, none.
    #[arg(long, default_value = "auto")]
    pub image_source: ImageSource,
    /// Image features, comma-separated: color, keypoints, dinov2, sd (the last two need weights).
    #[arg(long, value_delimiter = ',', default_value = "color")]
    pub image_features: Vec<ImageBackend>,
    /// How a dense image feature joins FPFH: concat, noisy-and, none, or a comma-separated list
    /// (each strategy its own match set). Keypoints need none: they are their own set.
    #[arg(long, value_delimiter = ',', default_value = "noisy-and")]
    pub fusion: Vec<FusionStrategy>,
    /// Weight of the FPFH block in concat (the image block gets 1 - W).
    #[arg(long, default_value_t = 0.5)]
    pub fusion_weight: f32,
    /// Let a fused estimate win even when it disagrees with geometry on fewer inliers.
    #[arg(long)]
    pub no_fallback: bool,
    /// Override any fusion option by name, e.g. `--fusion-set keypoints.ratio=0.8`
    /// (repeatable; names as in the result's `fusion` options).
    #[arg(long = "fusion-set", value_name = "NAME=VALUE")]
    pub fusion_overrides: Vec<String>,
}

impl FusionFlags {
    pub fn options(&self) -> Result<FusionOptions> {
        let o = FusionOptions {
            image_source: self.image_source,
            image_features: self.image_features.clone(),
            fusion: self.fusion.clone(),
            fusion_weight: self.fusion_weight,
            fallback: !self.no_fallback,
            ..Default::default()
        };
        let o = apply_overrides(o, &self.fusion_overrides)?;
        o.validate()?;
        Ok(o)
    }
}

/// `NAME=VALUE` with dotted names for nested options, through the options' serde form.
fn apply_overrides(o: FusionOptions, overrides: &[String]) -> Result<FusionOptions> {
    if overrides.is_empty() {
        return Ok(o);
    }
    let mut doc = serde_json::to_value(&o).map_err(|e| Error::internal(e.to_string()))?;
    for text in overrides {
        let Some((name, value)) = text.split_once('=') else {
            return Err(Error::invalid_argument("fusion-set", text, "expected NAME=VALUE"));
        };
        let mut slot = &mut doc;
        for part in name.split('.') {
            slot = match slot.get_mut(part) {
                Some(s) => s,
                None => return Err(Error::invalid_argument("fusion-set", text, "unknown option name")),
            };
        }
        *slot = serde_json::from_str(value).unwrap_or_else(|_| serde_json::Value::String(value.to_string()));
    }
    serde_json::from_value(doc).map_err(|e| Error::invalid_argument("fusion-set", overrides.join(" "), e))
}
