//! What one generation request asks for, and what it gets back.

use super::scheduler::SamplerKind;
use crate::error::{Error, Result};
use image::RgbImage;
use serde::{Deserialize, Serialize};
use std::sync::atomic::{AtomicBool, Ordering};

/// The coupled prompt, in the spirit of the paper's: both views are one stacked image.
pub const DEFAULT_PROMPT: &str = "Generate two vertically stacked images captured from different viewpoints in the same scene, \
consistent in objects, layout, lighting and style, photorealistic, high quality";

/// Settings shared by every pair of a batch (rows of one UNet call share timestep and text).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GenerationParams {
    pub prompt: String,
    pub negative_prompt: String,
    pub steps: usize,
    /// Classifier-free guidance scale; 1 or less turns guidance off (one UNet row per pair).
    pub guidance_scale: f64,
    /// ControlNet conditioning scale (multiplies every residual).
    pub controlnet_scale: f64,
    pub scheduler: SamplerKind,
    /// Size of ONE view in pixels; the canvas is `width` x `2 * height`.
    pub width: u32,
    pub height: u32,
}

impl Default for GenerationParams {
    fn default() -> Self {
        GenerationParams {
            prompt: DEFAULT_PROMPT.to_string(),
            negative_prompt: String::new(),
            steps: 20,
            guidance_scale: 7.5,
            controlnet_scale: 1.0,
            scheduler: SamplerKind::Ddim,
            width: 512,
            height: 512,
        }
    }
}

/// The longest prompt taken, in bytes.
pub const MAX_PROMPT_BYTES: usize = 4096;

impl GenerationParams {
    /// Check ranges; `cell` is the VAE's pixels per latent cell (8 for SD).
    pub fn validate(&self, cell: u32) -> Result<()> {
        for (field, v) in [("width", self.width), ("height", self.height)] {
            if v == 0 || !v.is_multiple_of(cell) || v > 2048 {
                return Err(Error::invalid_argument(
                    field,
                    v,
                    format!("must be a positive multiple of {cell}, at most 2048"),
                ));
            }
        }
        if self.steps == 0 || self.steps > 1000 {
            return Err(Error::invalid_argument("steps", self.steps, "must be between 1 and 1000"));
        }
        for (field, v) in
            [("guidance_scale", self.guidance_scale), ("controlnet_scale", self.controlnet_scale)]
        {
            if !v.is_finite() || !(0.0..=100.0).contains(&v) {
                return Err(Error::invalid_argument(field, v, "must be a finite number in [0, 100]"));
            }
        }
        // CLIP reads 77 tokens, a few hundred characters: a longer text is a paste gone wrong,
        // and it would be tokenised whole and kept with every job before being cut.
        for (field, text) in [("prompt", &self.prompt), ("negative_prompt", &self.negative_prompt)] {
            if text.len() > MAX_PROMPT_BYTES {
                return Err(Error::invalid_argument(
                    field,
                    format!("{} bytes", text.len()),
                    format!("must be at most {MAX_PROMPT_BYTES} bytes (CLIP reads the first 77 tokens)"),
                ));
            }
        }
        Ok(())
    }

    pub fn guided(&self) -> bool {
        self.guidance_scale > 1.0
    }
}

/// Final latents of one pair, `(1, 4, 2H/8, W/8)`, before decoding.
#[derive(Debug, Clone, PartialEq)]
pub struct Latents {
    pub shape: [usize; 4],
    pub data: Vec<f32>,
}

/// One pair to generate.
#[derive(Debug, Clone)]
pub struct PairRequest {
    /// The control image, `W` x `2H` (source view on top), e.g. from [`super::condition_image`].
    pub condition: RgbImage,
    /// Seed of this pair's own noise generator.
    pub seed: u64,
    /// Optional starting latents `(1, 4, 2H/8, W/8)` instead of seeded noise.
    pub init_latents: Option<Latents>,
}

/// What one pair gets back.
#[derive(Debug, Clone)]
pub struct PairOutput {
    pub source: RgbImage,
    pub target: RgbImage,
    pub canvas: RgbImage,
    pub condition: RgbImage,
    pub latents: Latents,
    pub seed: u64,
}

/// Progress and cancellation, called from the thread that runs the generation.
pub trait Progress: Sync {
    /// After denoising step `step` (1-based) of `total`.
    fn on_step(&self, _step: usize, _total: usize) {}
    /// Checked before every step; `true` stops the run with a `canceled` error.
    fn cancelled(&self) -> bool {
        false
    }
}

/// No progress reports, never cancelled.
pub struct NoProgress;
impl Progress for NoProgress {}

/// A step callback plus a cancel flag (what a server worker thread usually has).
pub struct Callbacks<'a> {
    pub on_step: &'a (dyn Fn(usize, usize) + Sync),
    pub cancel: &'a AtomicBool,
}

impl Progress for Callbacks<'_> {
    fn on_step(&self, step: usize, total: usize) {
        (self.on_step)(step, total)
    }
    fn cancelled(&self) -> bool {
        self.cancel.load(Ordering::Relaxed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn settings_outside_the_generators_ranges_are_refused_by_name() {
        GenerationParams::default().validate(8).expect("the defaults are valid");
        let long = "a dining room, ".repeat(300);
        let cases = [
            ("width", GenerationParams { width: 516, ..Default::default() }),
            ("steps", GenerationParams { steps: 0, ..Default::default() }),
            ("guidance_scale", GenerationParams { guidance_scale: f64::NAN, ..Default::default() }),
            ("prompt", GenerationParams { prompt: long.clone(), ..Default::default() }),
            ("negative_prompt", GenerationParams { negative_prompt: long, ..Default::default() }),
        ];
        for (field, p) in cases {
            let e = p.validate(8).expect_err(field);
            assert_eq!(e.details["field"], field, "{}", e.message);
        }
    }
}
