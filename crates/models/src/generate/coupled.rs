//! Match-ControlNet's coupled sampling: both views' latents stacked on one canvas
//! `(B, 4, 2H/8, W/8)`, one coupled prompt, the stacked depth condition, classifier-free
//! guidance, an unmodified ControlNet + UNet, then one VAE decode split into the two views.
//! The loop follows diffusers' `StableDiffusionControlNetPipeline` step for step.

use super::config::SchedulerConfig;
use super::controlnet::{ControlNet, build_controlnet};
use super::noise::pair_noise;
use super::params::{GenerationParams, Latents, PairOutput, PairRequest, Progress};
use super::scheduler::{Sampler, sampler};
use super::text::{ClipText, ClipTokenizer, build_clip};
use super::unet::{UNet, build_unet};
use super::vae::{Vae, build_vae};
use super::weights::{missing, run_err};
use crate::error::{Error, ErrorCode, Result};
use candle_core::{DType, Device, Tensor};
use image::RgbImage;
use serde::Serialize;
use std::path::{Path, PathBuf};

/// What was loaded, for logs and the engine's model list (`/v1/models` shows the engine's
/// `ModelInfo`, made from this and the other models).
#[derive(Debug, Clone, Serialize)]
pub struct GeneratorInfo {
    pub sd_dir: PathBuf,
    pub controlnet_dir: PathBuf,
    /// The LoRA file adapting the UNet, when one was loaded.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub unet_lora: Option<PathBuf>,
    pub device: String,
    pub dtype: String,
    pub unet_channels: Vec<usize>,
    pub controlnet_channels: Vec<usize>,
    pub text_hidden: usize,
    pub latent_cell: usize,
}

/// Stable Diffusion + a ControlNet, loaded once, generating batches of pairs.
pub struct Generator {
    pub(super) tokenizer: ClipTokenizer,
    pub(super) text: ClipText,
    pub(super) unet: UNet,
    pub(super) controlnet: ControlNet,
    pub(super) vae: Vae,
    pub(super) schedule: SchedulerConfig,
    pub(super) device: Device,
    pub(super) dtype: DType,
    pub info: GeneratorInfo,
}

fn mismatch(what: String) -> Error {
    Error::new(
        ErrorCode::ModelUnavailable,
        format!("the Stable Diffusion and ControlNet folders do not fit together: {what}"),
    )
}

impl Generator {
    /// Load `sd_dir` (diffusers layout: `unet/`, `vae/`, `text_encoder/`, `tokenizer/`,
    /// `scheduler/`) and a ControlNet folder.
    pub fn load(sd_dir: &Path, controlnet_dir: &Path, device: &Device, dtype: DType) -> Result<Self> {
        Self::load_with_lora(sd_dir, controlnet_dir, None, device, dtype)
    }

    /// [`Generator::load`] with the UNet's attention adapted by a LoRA file or folder
    /// (`super::lora`: diffusers' `pytorch_lora_weights.safetensors`, as `gpcr finetune
    /// --lora-rank` writes it).
    pub fn load_with_lora(
        sd_dir: &Path,
        controlnet_dir: &Path,
        lora: Option<&Path>,
        device: &Device,
        dtype: DType,
    ) -> Result<Self> {
        crate::device::check_precision(device, dtype)?;
        for d in [sd_dir, controlnet_dir] {
            if !d.is_dir() {
                return Err(missing(d, if d == sd_dir { "Stable Diffusion" } else { "ControlNet" }));
            }
        }
        let schedule = SchedulerConfig::read(&sd_dir.join("scheduler").join("scheduler_config.json"))?;
        let text = build_clip(&sd_dir.join("text_encoder"), device, dtype)?;
        let tokenizer = ClipTokenizer::from_dir(&sd_dir.join("tokenizer"), text.max_positions())?;
        let (unet, unet_lora) = match lora {
            None => (build_unet(&sd_dir.join("unet"), device, dtype)?, None),
            Some(path) => {
                let weights = super::lora::LoraWeights::read(path)?;
                let adapters = super::lora::Adapters::File(&weights);
                let unet = super::lora::build_unet(&sd_dir.join("unet"), device, dtype, adapters)?.unet;
                (unet, Some(weights.path))
            }
        };
        let vae = build_vae(&sd_dir.join("vae"), device, dtype)?;
        let controlnet = build_controlnet(controlnet_dir, device, dtype)?;
        let (u, c) = (&unet.config.base, &controlnet.config.base);
        if u.block_out_channels != c.block_out_channels || u.layers_per_block != c.layers_per_block {
            return Err(mismatch(format!(
                "UNet blocks {:?} x {} vs ControlNet {:?} x {}",
                u.block_out_channels, u.layers_per_block, c.block_out_channels, c.layers_per_block
            )));
        }
        for (name, dim) in [("UNet", u.cross_attention_dim), ("ControlNet", c.cross_attention_dim)] {
            if dim != text.hidden() {
                return Err(mismatch(format!(
                    "{name} cross_attention_dim {dim} vs text encoder width {}",
                    text.hidden()
                )));
            }
        }
        if vae.config.latent_channels != u.in_channels || c.in_channels != u.in_channels {
            return Err(mismatch(format!(
                "latent channels: VAE {}, UNet {}, ControlNet {}",
                vae.config.latent_channels, u.in_channels, c.in_channels
            )));
        }
        let info = GeneratorInfo {
            sd_dir: sd_dir.to_path_buf(),
            controlnet_dir: controlnet_dir.to_path_buf(),
            unet_lora,
            device: format!("{device:?}"),
            dtype: format!("{dtype:?}").to_lowercase(),
            unet_channels: u.block_out_channels.clone(),
            controlnet_channels: c.block_out_channels.clone(),
            text_hidden: text.hidden(),
            latent_cell: vae.config.downscale(),
        };
        Ok(Generator {
            tokenizer,
            text,
            unet,
            controlnet,
            vae,
            schedule,
            device: device.clone(),
            dtype,
            info,
        })
    }

    /// Pixels per latent cell (8 for SD).
    pub fn latent_cell(&self) -> u32 {
        self.vae.config.downscale() as u32
    }

    /// Token ids of a prompt (padded to the text encoder's length).
    pub fn token_ids(&self, text: &str) -> Result<Vec<u32>> {
        self.tokenizer.encode(text)
    }

    /// CLIP last hidden state `(1, 77, d)` of a prompt.
    pub fn encode_prompt(&self, text: &str) -> Result<Tensor> {
        let ids = self.tokenizer.encode(text)?;
        let n = ids.len();
        let ids = Tensor::from_vec(ids, (1, n), &self.device).map_err(run_err("token ids"))?;
        self.text.forward(&ids).map_err(run_err("text encoder"))
    }

    /// Text context for a batch of `b` rows: `[negative x b, positive x b]` under guidance.
    pub(super) fn context(&self, params: &GenerationParams, b: usize) -> Result<Tensor> {
        let pos = self.encode_prompt(&params.prompt)?;
        let rows = |t: &Tensor| Tensor::cat(&vec![t; b], 0);
        let ctx = if params.guided() {
            let neg = self.encode_prompt(&params.negative_prompt)?;
            rows(&neg).and_then(|n| rows(&pos).and_then(|p| Tensor::cat(&[n, p], 0)))
        } else {
            rows(&pos)
        };
        ctx.map_err(run_err("text context"))
    }

    fn latent_shape(&self, params: &GenerationParams) -> [usize; 4] {
        let cell = self.latent_cell() as usize;
        [
            1,
            self.unet.config.base.in_channels,
            2 * params.height as usize / cell,
            params.width as usize / cell,
        ]
    }

    /// Generate every pair of `pairs` in lockstep: all rows in one ControlNet + UNet call per
    /// step. `progress` hears about every step and may cancel between steps.
    pub fn generate(
        &self,
        params: &GenerationParams,
        pairs: &[PairRequest],
        progress: &dyn Progress,
    ) -> Result<Vec<PairOutput>> {
        params.validate(self.latent_cell())?;
        if pairs.is_empty() {
            return Ok(Vec::new());
        }
        let shape = self.latent_shape(params);
        let (w, h2) = (params.width, 2 * params.height);
        let mut latents = Vec::with_capacity(pairs.len());
        let mut conds = Vec::with_capacity(pairs.len());
        for (i, p) in pairs.iter().enumerate() {
            if p.condition.dimensions() != (w, h2) {
                return Err(Error::invalid_argument(
                    "condition",
                    format!("{}x{}", p.condition.width(), p.condition.height()),
                    format!("pair {i}: the control image must be {w}x{h2} (width x 2*height)"),
                ));
            }
            latents.push(self.initial_latents(p, shape, i)?);
            conds.push(image_to_tensor(&p.condition, &self.device, self.dtype)?);
        }
        let b = pairs.len();
        let mut x = Tensor::cat(&latents, 0).map_err(run_err("latents"))?;
        let cond = Tensor::cat(&conds, 0).map_err(run_err("conditions"))?;
        let ctx = self.context(params, b)?;
        // The conditioning embedding depends on neither timestep nor latents: once per run.
        let emb =
            self.controlnet.embed_condition(&cond).map_err(run_err("ControlNet conditioning embedding"))?;
        let emb =
            if params.guided() { Tensor::cat(&[&emb, &emb], 0).map_err(run_err("conditions"))? } else { emb };
        let mut s: Box<dyn Sampler> = sampler(params.scheduler, &self.schedule, params.steps)?;
        let timesteps = s.timesteps().to_vec();
        for (i, &t) in timesteps.iter().enumerate() {
            if progress.cancelled() {
                return Err(Error::new(
                    ErrorCode::Canceled,
                    format!("generation canceled before step {} of {}", i + 1, timesteps.len()),
                ));
            }
            let eps = self
                .predict_noise(&x, t as f64, &ctx, &emb, params)
                .map_err(run_err(format!("denoising step {}", i + 1)))?;
            crate::device::ensure_on(&eps, &self.device, "the noise prediction")?;
            x = s.step(&eps, &x).map_err(run_err("sampler step"))?;
            progress.on_step(i + 1, timesteps.len());
        }
        let mut out = Vec::with_capacity(b);
        for (i, p) in pairs.iter().enumerate() {
            let xi = x.narrow(0, i, 1).map_err(run_err("latents"))?;
            let data: Vec<f32> = xi
                .to_dtype(DType::F32)
                .and_then(|t| t.flatten_all())
                .and_then(|t| t.to_vec1())
                .map_err(run_err("latents"))?;
            let canvas = self.decode(&xi)?;
            let (source, target) = split_canvas(&canvas);
            out.push(PairOutput {
                source,
                target,
                canvas,
                condition: p.condition.clone(),
                latents: Latents { shape, data },
                seed: p.seed,
            });
        }
        Ok(out)
    }

    fn initial_latents(&self, p: &PairRequest, shape: [usize; 4], i: usize) -> Result<Tensor> {
        let n: usize = shape.iter().product();
        let data = match &p.init_latents {
            Some(l) => {
                if l.shape != shape || l.data.len() != n {
                    return Err(Error::invalid_argument(
                        "init-latents",
                        format!("{:?}", l.shape),
                        format!("pair {i}: expected shape {shape:?} for this size"),
                    ));
                }
                l.data.clone()
            }
            None => pair_noise(p.seed, n),
        };
        // Every sampler here starts at sigma 1 (init_noise_sigma = 1): no scaling.
        Tensor::from_vec(data, shape.to_vec(), &self.device)
            .and_then(|t| t.to_dtype(self.dtype))
            .map_err(run_err("latents"))
    }

    /// Noise prediction with ControlNet residuals and classifier-free guidance; `emb` is the
    /// ControlNet's conditioning embedding, laid out like the model input.
    fn predict_noise(
        &self,
        x: &Tensor,
        t: f64,
        ctx: &Tensor,
        emb: &Tensor,
        p: &GenerationParams,
    ) -> candle_core::Result<Tensor> {
        let input = if p.guided() { Tensor::cat(&[x, x], 0)? } else { x.clone() };
        let res = self.controlnet.forward_embedded(&input, t, ctx, emb, p.controlnet_scale)?;
        let eps = self.unet.forward(&input, t, ctx, Some(&res))?;
        if !p.guided() {
            return Ok(eps);
        }
        let b = x.dim(0)?;
        let (uncond, text) = (eps.narrow(0, 0, b)?, eps.narrow(0, b, b)?);
        &uncond + ((text - &uncond)? * p.guidance_scale)?
    }

    /// Latents `(1, 4, h, w)` to an RGB image (diffusers' `postprocess`: (x + 1) / 2, clamp,
    /// round to 8 bits).
    pub fn decode(&self, latents: &Tensor) -> Result<RgbImage> {
        let img = self.vae.decode(latents).map_err(run_err("VAE decode"))?;
        crate::device::ensure_on(&img, &self.device, "the decoded image")?;
        tensor_to_image(&img)
    }

    /// The decoded image as floats in [-1, 1] `(1, 3, H, W)` (parity tests compare these).
    pub fn decode_raw(&self, latents: &Tensor) -> Result<Tensor> {
        self.vae.decode(latents).map_err(run_err("VAE decode"))
    }

    pub fn device(&self) -> &Device {
        &self.device
    }
    pub fn dtype(&self) -> DType {
        self.dtype
    }
    pub fn unet(&self) -> &UNet {
        &self.unet
    }
    pub fn controlnet(&self) -> &ControlNet {
        &self.controlnet
    }
    /// Run with `net` from now on: a trained ControlNet (whose layers share the trainer's
    /// variables, so what is trained is what generates), and the loaded one is dropped, so a
    /// training run holds one ControlNet, not two (1.45 GB in f32 for SD 1.5's).
    pub fn use_controlnet(&mut self, net: ControlNet) {
        self.controlnet = net;
    }
    /// Run with `unet` from now on: the same UNet with LoRA adapters being trained (sharing
    /// the trainer's variables), the loaded one dropped.
    pub fn use_unet(&mut self, unet: UNet) {
        self.unet = unet;
    }
    pub fn vae(&self) -> &Vae {
        &self.vae
    }
    pub fn schedule(&self) -> &SchedulerConfig {
        &self.schedule
    }
}

/// An RGB8 image to `(1, 3, H, W)` in [0, 1] (the ControlNet's input range).
pub fn image_to_tensor(img: &RgbImage, device: &Device, dtype: DType) -> Result<Tensor> {
    let (w, h) = img.dimensions();
    let (w, h) = (w as usize, h as usize);
    let mut chw = vec![0f32; 3 * w * h];
    for (i, p) in img.pixels().enumerate() {
        for c in 0..3 {
            chw[c * w * h + i] = p[c] as f32 / 255.0;
        }
    }
    Tensor::from_vec(chw, (1, 3, h, w), device)
        .and_then(|t| t.to_dtype(dtype))
        .map_err(run_err("image tensor"))
}

/// `(1, 3, H, W)` in [-1, 1] to RGB8.
pub fn tensor_to_image(t: &Tensor) -> Result<RgbImage> {
    let (_, c, h, w) = t.dims4().map_err(run_err("image"))?;
    let v: Vec<f32> = t
        .to_dtype(DType::F32)
        .and_then(|t| t.flatten_all())
        .and_then(|t| t.to_vec1())
        .map_err(run_err("image"))?;
    let mut img = RgbImage::new(w as u32, h as u32);
    for (i, p) in img.pixels_mut().enumerate() {
        for ch in 0..3 {
            let x = v[ch.min(c - 1) * w * h + i];
            p[ch] = ((x / 2.0 + 0.5).clamp(0.0, 1.0) * 255.0).round() as u8;
        }
    }
    Ok(img)
}

/// Top half (source view) and bottom half (target view) of a canvas.
pub fn split_canvas(canvas: &RgbImage) -> (RgbImage, RgbImage) {
    let (w, h2) = canvas.dimensions();
    let h = h2 / 2;
    let top = image::imageops::crop_imm(canvas, 0, 0, w, h).to_image();
    let bottom = image::imageops::crop_imm(canvas, 0, h, w, h).to_image();
    (top, bottom)
}
