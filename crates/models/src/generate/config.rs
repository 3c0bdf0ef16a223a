//! The `config.json` files of diffusers / transformers model folders.
//!
//! Every field has the default of the corresponding Python class, so a config that omits a field
//! means the same here as in diffusers. Features gpcr does not implement are rejected by
//! `validate` with the file and field named, instead of being silently ignored.

use crate::error::{Error, ErrorCode, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// A config value diffusers accepts either once for all blocks or once per block.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(untagged)]
pub enum PerBlock<T> {
    One(T),
    Many(Vec<T>),
}

impl<T: Copy> PerBlock<T> {
    pub fn get(&self, i: usize) -> T {
        match self {
            PerBlock::One(v) => *v,
            PerBlock::Many(v) => v[i.min(v.len().saturating_sub(1))],
        }
    }

    fn len_ok(&self, n: usize) -> bool {
        match self {
            PerBlock::One(_) => true,
            PerBlock::Many(v) => v.len() == n,
        }
    }
}

fn invalid(path: &Path, field: &str, why: impl std::fmt::Display) -> Error {
    let shown = path.display().to_string();
    Error::new(ErrorCode::ModelUnavailable, format!("{shown}: {field}: {why}"))
        .with("file", shown)
        .with("field", field)
}

macro_rules! defaults {
    ($($name:ident: $t:ty = $v:expr;)+) => { $(fn $name() -> $t { $v })+ };
}

defaults! {
    d4: usize = 4;
    d3: usize = 3;
    d1: usize = 1;
    d2: usize = 2;
    d32: usize = 32;
    dtrue: bool = true;
    d_eps5: f64 = 1e-5;
    d_one: f64 = 1.0;
    d_blocks: Vec<usize> = vec![320, 640, 1280, 1280];
    d_down: Vec<String> = ["CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "DownBlock2D"]
        .map(String::from).to_vec();
    d_up: Vec<String> = ["UpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D"]
        .map(String::from).to_vec();
    d_cross: usize = 1280;
    d_heads: PerBlock<usize> = PerBlock::One(8);
    d_layers1: PerBlock<usize> = PerBlock::One(1);
    d_false_pb: PerBlock<bool> = PerBlock::One(false);
    d_silu: String = "silu".into();
    d_default: String = "default".into();
    d_positional: String = "positional".into();
    d_mid: Option<String> = Some("UNetMidBlock2DCrossAttn".into());
    d_cond_ch: Vec<usize> = vec![16, 32, 96, 256];
    d_rgb: String = "rgb".into();
}

/// The parts of the UNet config shared with the ControlNet (its down half is a UNet copy).
#[derive(Debug, Clone, Deserialize, Serialize)]
pub struct DownPathConfig {
    #[serde(default = "d4")]
    pub in_channels: usize,
    #[serde(default = "dtrue")]
    pub flip_sin_to_cos: bool,
    #[serde(default)]
    pub freq_shift: f64,
    #[serde(default = "d_down")]
    pub down_block_types: Vec<String>,
    #[serde(default = "d_blocks")]
    pub block_out_channels: Vec<usize>,
    #[serde(default = "d2")]
    pub layers_per_block: usize,
    #[serde(default = "d1")]
    pub downsample_padding: usize,
    #[serde(default = "d_one")]
    pub mid_block_scale_factor: f64,
    #[serde(default = "d_silu")]
    pub act_fn: String,
    #[serde(default = "d32")]
    pub norm_num_groups: usize,
    #[serde(default = "d_eps5")]
    pub norm_eps: f64,
    #[serde(default = "d_cross")]
    pub cross_attention_dim: usize,
    #[serde(default = "d_layers1")]
    pub transformer_layers_per_block: PerBlock<usize>,
    /// In diffusers' SD configs this is (mis)named: without `num_attention_heads` it is the
    /// number of heads, not the head size (diffusers keeps the bug for compatibility).
    #[serde(default = "d_heads")]
    pub attention_head_dim: PerBlock<usize>,
    #[serde(default)]
    pub num_attention_heads: Option<PerBlock<usize>>,
    #[serde(default)]
    pub use_linear_projection: bool,
    #[serde(default)]
    pub upcast_attention: bool,
    #[serde(default = "d_false_pb")]
    pub only_cross_attention: PerBlock<bool>,
    #[serde(default = "d_mid")]
    pub mid_block_type: Option<String>,
    #[serde(default = "d_default")]
    pub resnet_time_scale_shift: String,
    #[serde(default = "d_positional")]
    pub time_embedding_type: String,
    #[serde(default)]
    pub class_embed_type: Option<String>,
    #[serde(default)]
    pub num_class_embeds: Option<usize>,
    #[serde(default)]
    pub addition_embed_type: Option<String>,
    #[serde(default)]
    pub encoder_hid_dim: Option<usize>,
    #[serde(default)]
    pub time_cond_proj_dim: Option<usize>,
    #[serde(default)]
    pub dual_cross_attention: bool,
    #[serde(default)]
    pub resnet_skip_time_act: bool,
    #[serde(default = "d_one")]
    pub resnet_out_scale_factor: f64,
    #[serde(default)]
    pub timestep_post_act: Option<String>,
    #[serde(default)]
    pub time_embedding_dim: Option<usize>,
    #[serde(default)]
    pub time_embedding_act_fn: Option<String>,
    #[serde(default)]
    pub class_embeddings_concat: bool,
    #[serde(default = "d_default")]
    pub attention_type: String,
    #[serde(default)]
    pub cross_attention_norm: Option<String>,
    #[serde(default)]
    pub reverse_transformer_layers_per_block: Option<serde_json::Value>,
    /// diffusers' class name, checked so a UNet folder given as a ControlNet fails clearly.
    #[serde(default, rename = "_class_name")]
    pub class_name: Option<String>,
}

impl DownPathConfig {
    pub fn n_blocks(&self) -> usize {
        self.block_out_channels.len()
    }

    /// Attention heads of down block `i` (diffusers: `num_attention_heads or attention_head_dim`).
    pub fn heads(&self, i: usize) -> usize {
        self.num_attention_heads.as_ref().unwrap_or(&self.attention_head_dim).get(i)
    }

    pub fn has_cross_attn(&self, i: usize) -> bool {
        self.down_block_types[i] == "CrossAttnDownBlock2D"
    }

    fn validate(&self, path: &Path, class: &str) -> Result<()> {
        if let Some(c) = self.class_name.as_deref().filter(|c| *c != class) {
            return Err(invalid(path, "_class_name", format!("this folder holds a {c}, expected a {class}")));
        }
        let n = self.n_blocks();
        if n == 0 || self.down_block_types.len() != n {
            return Err(invalid(
                path,
                "down_block_types",
                "must name one block per block_out_channels entry",
            ));
        }
        for t in &self.down_block_types {
            if t != "CrossAttnDownBlock2D" && t != "DownBlock2D" {
                return Err(invalid(
                    path,
                    "down_block_types",
                    format!("{t} is not supported (CrossAttnDownBlock2D, DownBlock2D)"),
                ));
            }
        }
        for (field, ok) in [
            ("attention_head_dim", self.attention_head_dim.len_ok(n)),
            ("transformer_layers_per_block", self.transformer_layers_per_block.len_ok(n)),
            ("num_attention_heads", self.num_attention_heads.as_ref().is_none_or(|h| h.len_ok(n))),
        ] {
            if !ok {
                return Err(invalid(path, field, format!("needs one value or {n}")));
            }
        }
        for (i, &c) in self.block_out_channels.iter().enumerate() {
            if c == 0 || !c.is_multiple_of(self.norm_num_groups) {
                return Err(invalid(
                    path,
                    "block_out_channels",
                    format!("{c} is not a multiple of norm_num_groups {}", self.norm_num_groups),
                ));
            }
            if self.has_cross_attn(i) && (self.heads(i) == 0 || !c.is_multiple_of(self.heads(i))) {
                return Err(invalid(
                    path,
                    "attention_head_dim",
                    format!("{} heads do not divide {c} channels", self.heads(i)),
                ));
            }
        }
        let unsupported = [
            ("act_fn", self.act_fn != "silu"),
            ("resnet_time_scale_shift", self.resnet_time_scale_shift != "default"),
            ("time_embedding_type", self.time_embedding_type != "positional"),
            ("class_embed_type", self.class_embed_type.is_some() || self.num_class_embeds.is_some()),
            ("addition_embed_type", self.addition_embed_type.is_some()),
            ("encoder_hid_dim", self.encoder_hid_dim.is_some()),
            ("time_cond_proj_dim", self.time_cond_proj_dim.is_some()),
            ("only_cross_attention", (0..n).any(|i| self.only_cross_attention.get(i))),
            (
                "mid_block_type",
                self.mid_block_type.as_deref().is_some_and(|m| m != "UNetMidBlock2DCrossAttn"),
            ),
        ];
        for (field, bad) in unsupported {
            if bad {
                return Err(invalid(
                    path,
                    field,
                    "this setting is not supported by gpcr's Stable Diffusion 1.x implementation",
                ));
            }
        }
        Ok(())
    }
}

/// `unet/config.json` (diffusers `UNet2DConditionModel`).
#[derive(Debug, Clone, Deserialize, Serialize)]
pub struct UNetConfig {
    #[serde(flatten)]
    pub base: DownPathConfig,
    #[serde(default = "d4")]
    pub out_channels: usize,
    #[serde(default = "d_up")]
    pub up_block_types: Vec<String>,
    #[serde(default)]
    pub center_input_sample: bool,
    #[serde(default = "d3")]
    pub conv_in_kernel: usize,
    #[serde(default = "d3")]
    pub conv_out_kernel: usize,
}

impl UNetConfig {
    pub fn read(path: &Path) -> Result<Self> {
        let c: Self = super::weights::read_config(path, "UNet")?;
        c.base.validate(path, "UNet2DConditionModel")?;
        let n = c.base.n_blocks();
        if c.up_block_types.len() != n {
            return Err(invalid(path, "up_block_types", format!("needs {n} entries")));
        }
        for (i, t) in c.up_block_types.iter().enumerate() {
            let cross = c.base.has_cross_attn(n - 1 - i);
            let want = if cross { "CrossAttnUpBlock2D" } else { "UpBlock2D" };
            if t != want {
                return Err(invalid(
                    path,
                    "up_block_types",
                    format!("block {i} is {t}; gpcr needs the mirror of down_block_types ({want})"),
                ));
            }
        }
        if c.conv_in_kernel != 3 || c.conv_out_kernel != 3 {
            return Err(invalid(path, "conv_in_kernel", "only 3x3 input/output convolutions are supported"));
        }
        Ok(c)
    }
}

/// A ControlNet folder's `config.json` (diffusers `ControlNetModel`).
#[derive(Debug, Clone, Deserialize, Serialize)]
pub struct ControlNetConfig {
    #[serde(flatten)]
    pub base: DownPathConfig,
    #[serde(default = "d3")]
    pub conditioning_channels: usize,
    #[serde(default = "d_cond_ch")]
    pub conditioning_embedding_out_channels: Vec<usize>,
    #[serde(default = "d_rgb")]
    pub controlnet_conditioning_channel_order: String,
    #[serde(default)]
    pub global_pool_conditions: bool,
}

impl ControlNetConfig {
    pub fn read(path: &Path) -> Result<Self> {
        let c: Self = super::weights::read_config(path, "ControlNet")?;
        c.base.validate(path, "ControlNetModel")?;
        if c.conditioning_embedding_out_channels.is_empty() {
            return Err(invalid(path, "conditioning_embedding_out_channels", "must not be empty"));
        }
        if !matches!(c.controlnet_conditioning_channel_order.as_str(), "rgb" | "bgr") {
            return Err(invalid(path, "controlnet_conditioning_channel_order", "must be rgb or bgr"));
        }
        Ok(c)
    }
}

/// `vae/config.json` (diffusers `AutoencoderKL`).
#[derive(Debug, Clone, Deserialize, Serialize)]
pub struct VaeConfig {
    #[serde(default = "d3")]
    pub in_channels: usize,
    #[serde(default = "d3")]
    pub out_channels: usize,
    #[serde(default = "d_vae_blocks")]
    pub block_out_channels: Vec<usize>,
    #[serde(default)]
    pub down_block_types: Vec<String>,
    #[serde(default)]
    pub up_block_types: Vec<String>,
    #[serde(default = "d1")]
    pub layers_per_block: usize,
    #[serde(default = "d4")]
    pub latent_channels: usize,
    #[serde(default = "d32")]
    pub norm_num_groups: usize,
    #[serde(default = "d_scaling")]
    pub scaling_factor: f64,
    #[serde(default)]
    pub shift_factor: Option<f64>,
    #[serde(default = "dtrue")]
    pub use_quant_conv: bool,
    #[serde(default = "dtrue")]
    pub use_post_quant_conv: bool,
    #[serde(default = "dtrue")]
    pub mid_block_add_attention: bool,
    #[serde(default = "d_silu")]
    pub act_fn: String,
}

fn d_vae_blocks() -> Vec<usize> {
    vec![64]
}
fn d_scaling() -> f64 {
    0.18215
}

impl VaeConfig {
    pub fn read(path: &Path) -> Result<Self> {
        let c: Self = super::weights::read_config(path, "VAE")?;
        let n = c.block_out_channels.len();
        if n == 0 {
            return Err(invalid(path, "block_out_channels", "must not be empty"));
        }
        for (field, types, want) in [
            ("down_block_types", &c.down_block_types, "DownEncoderBlock2D"),
            ("up_block_types", &c.up_block_types, "UpDecoderBlock2D"),
        ] {
            if !types.is_empty() && (types.len() != n || types.iter().any(|t| t != want)) {
                return Err(invalid(path, field, format!("gpcr supports {n} x {want}")));
            }
        }
        if c.block_out_channels.iter().any(|ch| !ch.is_multiple_of(c.norm_num_groups)) {
            return Err(invalid(path, "block_out_channels", "must be multiples of norm_num_groups"));
        }
        if c.act_fn != "silu" {
            return Err(invalid(path, "act_fn", "only silu is supported"));
        }
        Ok(c)
    }

    /// Pixels per latent cell: 2^(blocks - 1) (8 for SD).
    pub fn downscale(&self) -> usize {
        1 << (self.block_out_channels.len() - 1)
    }
}

/// `text_encoder/config.json` (transformers `CLIPTextConfig`).
#[derive(Debug, Clone, Deserialize, Serialize)]
pub struct ClipTextConfig {
    #[serde(default = "d_vocab")]
    pub vocab_size: usize,
    #[serde(default = "d_hidden")]
    pub hidden_size: usize,
    #[serde(default = "d_inter")]
    pub intermediate_size: usize,
    #[serde(default = "d_layers")]
    pub num_hidden_layers: usize,
    #[serde(default = "d_clip_heads")]
    pub num_attention_heads: usize,
    #[serde(default = "d_pos")]
    pub max_position_embeddings: usize,
    #[serde(default = "d_quick")]
    pub hidden_act: String,
    #[serde(default = "d_eps5")]
    pub layer_norm_eps: f64,
}

fn d_vocab() -> usize {
    49408
}
fn d_hidden() -> usize {
    512
}
fn d_inter() -> usize {
    2048
}
fn d_layers() -> usize {
    12
}
fn d_clip_heads() -> usize {
    8
}
fn d_pos() -> usize {
    77
}
fn d_quick() -> String {
    "quick_gelu".into()
}

impl ClipTextConfig {
    pub fn read(path: &Path) -> Result<Self> {
        let c: Self = super::weights::read_config(path, "CLIP text encoder")?;
        if c.num_attention_heads == 0 || !c.hidden_size.is_multiple_of(c.num_attention_heads) {
            return Err(invalid(path, "num_attention_heads", "must divide hidden_size"));
        }
        if !matches!(c.hidden_act.as_str(), "quick_gelu" | "gelu") {
            return Err(invalid(path, "hidden_act", "only quick_gelu and gelu are supported"));
        }
        Ok(c)
    }
}

/// `scheduler/scheduler_config.json`: the noise schedule of the trained model. The sampler
/// (DDIM, DPM-Solver++) is chosen per request; this file only fixes the betas and offsets,
/// as diffusers' `Scheduler.from_config` does.
#[derive(Debug, Clone, Deserialize, Serialize)]
pub struct SchedulerConfig {
    #[serde(default = "d_train_steps")]
    pub num_train_timesteps: usize,
    #[serde(default = "d_beta_start")]
    pub beta_start: f64,
    #[serde(default = "d_beta_end")]
    pub beta_end: f64,
    #[serde(default = "d_linear")]
    pub beta_schedule: String,
    #[serde(default)]
    pub trained_betas: Option<Vec<f64>>,
    #[serde(default = "d_eps_pred")]
    pub prediction_type: String,
    #[serde(default)]
    pub steps_offset: usize,
    #[serde(default = "dtrue")]
    pub set_alpha_to_one: bool,
    #[serde(default = "dtrue")]
    pub clip_sample: bool,
    #[serde(default = "d_one")]
    pub clip_sample_range: f64,
    /// Absent: each sampler's own default (DDIM "leading", DPM-Solver++ "linspace").
    #[serde(default)]
    pub timestep_spacing: Option<String>,
    #[serde(default)]
    pub rescale_betas_zero_snr: bool,
    #[serde(default)]
    pub thresholding: bool,
}

fn d_train_steps() -> usize {
    1000
}
fn d_beta_start() -> f64 {
    0.0001
}
fn d_beta_end() -> f64 {
    0.02
}
fn d_linear() -> String {
    "linear".into()
}
fn d_eps_pred() -> String {
    "epsilon".into()
}

impl SchedulerConfig {
    pub fn read(path: &Path) -> Result<Self> {
        let c: Self = super::weights::read_config(path, "scheduler")?;
        let checks = [
            (
                "beta_schedule",
                !matches!(c.beta_schedule.as_str(), "linear" | "scaled_linear" | "squaredcos_cap_v2"),
            ),
            ("prediction_type", !matches!(c.prediction_type.as_str(), "epsilon" | "v_prediction")),
            (
                "timestep_spacing",
                c.timestep_spacing
                    .as_deref()
                    .is_some_and(|s| !matches!(s, "linspace" | "leading" | "trailing")),
            ),
            ("rescale_betas_zero_snr", c.rescale_betas_zero_snr),
            ("thresholding", c.thresholding),
            ("num_train_timesteps", c.num_train_timesteps < 2),
        ];
        for (field, bad) in checks {
            if bad {
                return Err(invalid(path, field, "unsupported value"));
            }
        }
        Ok(c)
    }

    /// Stable Diffusion 1.5's schedule (what its `scheduler_config.json` says).
    pub fn sd15() -> Self {
        SchedulerConfig {
            num_train_timesteps: 1000,
            beta_start: 0.00085,
            beta_end: 0.012,
            beta_schedule: "scaled_linear".into(),
            trained_betas: None,
            prediction_type: "epsilon".into(),
            steps_offset: 1,
            set_alpha_to_one: false,
            clip_sample: false,
            clip_sample_range: 1.0,
            timestep_spacing: None,
            rescale_betas_zero_snr: false,
            thresholding: false,
        }
    }
}
