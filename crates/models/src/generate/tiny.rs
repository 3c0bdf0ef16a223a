//! `gpcr models init-tiny DIR`: a tiny random-initialised Stable Diffusion + ControlNet in
//! diffusers layout, for development and tests. Same structure as SD 1.5 (cross-attention down
//! blocks, a plain bottom block, mirrored up blocks, 8x VAE), channels multiples of 32 so
//! group norms use SD's 32 groups, and channel counts that change between blocks so skip and
//! shortcut bookkeeping is exercised. diffusers can load the folders too.

use super::config::{ClipTextConfig, ControlNetConfig, UNetConfig, VaeConfig};
use super::controlnet::ControlNet;
use super::text::ClipText;
use super::unet::UNet;
use super::vae::Vae;
use super::weights::{RandomBackend, run_err, save_store};
use crate::error::{Error, Result};
use candle_core::{DType, Device};
use serde_json::{Value, json};
use std::path::{Path, PathBuf};

pub const TINY_BLOCKS: [usize; 3] = [32, 32, 64];

/// The tiny UNet config (the ControlNet shares its down-path fields).
pub fn tiny_unet_config() -> Value {
    json!({
        "_class_name": "UNet2DConditionModel",
        "_diffusers_version": "0.43.0",
        "sample_size": 16,
        "in_channels": 4,
        "out_channels": 4,
        "block_out_channels": TINY_BLOCKS,
        "down_block_types": ["CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "DownBlock2D"],
        "up_block_types": ["UpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D"],
        "layers_per_block": 2,
        "cross_attention_dim": 32,
        "attention_head_dim": [2, 2, 4],
        "norm_num_groups": 32,
        "norm_eps": 1e-5,
        "flip_sin_to_cos": true,
        "freq_shift": 0,
        "downsample_padding": 1,
        "use_linear_projection": false
    })
}

pub fn tiny_controlnet_config() -> Value {
    let mut c = tiny_unet_config();
    let m = c.as_object_mut().expect("object");
    m.insert("_class_name".into(), json!("ControlNetModel"));
    for k in ["out_channels", "up_block_types", "sample_size"] {
        m.remove(k);
    }
    m.insert("conditioning_embedding_out_channels".into(), json!([16, 16, 32, 32]));
    m.insert("conditioning_channels".into(), json!(3));
    m.insert("controlnet_conditioning_channel_order".into(), json!("rgb"));
    c
}

pub fn tiny_vae_config() -> Value {
    json!({
        "_class_name": "AutoencoderKL",
        "_diffusers_version": "0.43.0",
        "in_channels": 3,
        "out_channels": 3,
        "block_out_channels": [32, 32, 32, 32],
        "down_block_types": ["DownEncoderBlock2D", "DownEncoderBlock2D", "DownEncoderBlock2D", "DownEncoderBlock2D"],
        "up_block_types": ["UpDecoderBlock2D", "UpDecoderBlock2D", "UpDecoderBlock2D", "UpDecoderBlock2D"],
        "layers_per_block": 1,
        "latent_channels": 4,
        "norm_num_groups": 32,
        "sample_size": 64,
        "scaling_factor": 0.18215
    })
}

pub fn tiny_clip_config(vocab_size: usize) -> Value {
    json!({
        "architectures": ["CLIPTextModel"],
        "model_type": "clip_text_model",
        "hidden_size": 32,
        "intermediate_size": 64,
        "num_hidden_layers": 2,
        "num_attention_heads": 4,
        "max_position_embeddings": 77,
        "vocab_size": vocab_size,
        "hidden_act": "quick_gelu",
        "layer_norm_eps": 1e-5,
        "projection_dim": 32,
        "bos_token_id": vocab_size - 2,
        "eos_token_id": vocab_size - 1,
        "pad_token_id": vocab_size - 1
    })
}

/// SD 1.5's text encoder (CLIP ViT-L/14's text tower) over a vocabulary of `vocab_size`.
pub fn sd15_clip_config(vocab_size: usize) -> Value {
    let mut c = tiny_clip_config(vocab_size);
    let m = c.as_object_mut().expect("object");
    for (k, v) in [
        ("hidden_size", 768),
        ("intermediate_size", 3072),
        ("num_hidden_layers", 12),
        ("num_attention_heads", 12),
        ("projection_dim", 768),
    ] {
        m.insert(k.into(), json!(v));
    }
    c
}

/// Stable Diffusion 1.5's scheduler config (a DDIM-compatible schedule).
pub fn sd15_scheduler_config() -> Value {
    json!({
        "_class_name": "DDIMScheduler",
        "_diffusers_version": "0.43.0",
        "beta_start": 0.00085,
        "beta_end": 0.012,
        "beta_schedule": "scaled_linear",
        "clip_sample": false,
        "num_train_timesteps": 1000,
        "prediction_type": "epsilon",
        "set_alpha_to_one": false,
        "steps_offset": 1,
        "trained_betas": null
    })
}

/// Stable Diffusion 1.5's `unet/config.json` (what runwayml / stable-diffusion-v1-5 ship).
pub fn sd15_unet_config() -> Value {
    json!({
        "_class_name": "UNet2DConditionModel",
        "act_fn": "silu",
        "attention_head_dim": 8,
        "block_out_channels": [320, 640, 1280, 1280],
        "center_input_sample": false,
        "cross_attention_dim": 768,
        "down_block_types": ["CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "DownBlock2D"],
        "downsample_padding": 1,
        "flip_sin_to_cos": true,
        "freq_shift": 0,
        "in_channels": 4,
        "layers_per_block": 2,
        "mid_block_scale_factor": 1,
        "norm_eps": 1e-05,
        "norm_num_groups": 32,
        "out_channels": 4,
        "sample_size": 64,
        "up_block_types": ["UpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D"]
    })
}

/// lllyasviel/sd-controlnet-depth's `config.json` (control_v11f1p_sd15_depth's is the same).
pub fn sd15_controlnet_config() -> Value {
    let mut c = sd15_unet_config();
    let m = c.as_object_mut().expect("object");
    m.insert("_class_name".into(), json!("ControlNetModel"));
    for k in ["out_channels", "up_block_types", "sample_size", "center_input_sample"] {
        m.remove(k);
    }
    m.insert("conditioning_embedding_out_channels".into(), json!([16, 32, 96, 256]));
    m.insert("controlnet_conditioning_channel_order".into(), json!("rgb"));
    c
}

/// Stable Diffusion 1.5's `vae/config.json`.
pub fn sd15_vae_config() -> Value {
    json!({
        "_class_name": "AutoencoderKL",
        "act_fn": "silu",
        "block_out_channels": [128, 256, 512, 512],
        "down_block_types": ["DownEncoderBlock2D", "DownEncoderBlock2D", "DownEncoderBlock2D", "DownEncoderBlock2D"],
        "in_channels": 3,
        "latent_channels": 4,
        "layers_per_block": 2,
        "norm_num_groups": 32,
        "out_channels": 3,
        "sample_size": 512,
        "up_block_types": ["UpDecoderBlock2D", "UpDecoderBlock2D", "UpDecoderBlock2D", "UpDecoderBlock2D"]
    })
}

/// GPT-2/CLIP's reversible byte-to-character table, in CLIP's vocabulary order.
pub fn bytes_to_unicode() -> Vec<(u8, char)> {
    let mut bs: Vec<u32> = (b'!' as u32..=b'~' as u32).chain(0xA1..=0xAC).chain(0xAE..=0xFF).collect();
    let mut cs = bs.clone();
    let mut n = 0;
    for b in 0..256u32 {
        if !bs.contains(&b) {
            bs.push(b);
            cs.push(256 + n);
            n += 1;
        }
    }
    bs.into_iter().zip(cs).map(|(b, c)| (b as u8, char::from_u32(c).unwrap_or('?'))).collect()
}

/// A character-level CLIP vocabulary (no merges): every byte, every byte + `</w>`, then the
/// two special tokens. Real CLIP ids coincide for these 512 + 2 entries' first 512.
fn tiny_vocab() -> (Value, usize) {
    let mut m = serde_json::Map::new();
    let chars: Vec<char> = bytes_to_unicode().into_iter().map(|(_, c)| c).collect();
    for c in &chars {
        m.insert(c.to_string(), json!(m.len()));
    }
    for c in &chars {
        m.insert(format!("{c}</w>"), json!(m.len()));
    }
    for t in [super::text::BOS, super::text::EOS] {
        m.insert(t.to_string(), json!(m.len()));
    }
    let n = m.len();
    (Value::Object(m), n)
}

fn write_json(path: &Path, v: &Value) -> Result<()> {
    let text = serde_json::to_string_pretty(v).map_err(|e| Error::internal(e.to_string()))?;
    std::fs::write(path, text + "\n").map_err(|e| Error::io(path, &e))
}

fn mkdir(p: &Path) -> Result<()> {
    std::fs::create_dir_all(p).map_err(|e| Error::io(p, &e))
}

fn parse<T: serde::de::DeserializeOwned>(v: &Value) -> Result<T> {
    serde_json::from_value(v.clone()).map_err(|e| Error::internal(format!("tiny config: {e}")))
}

/// The settings of the coupled-pipeline reference in tests/fixtures/generate (make.py): 4 steps,
/// guidance 7.5, ControlNet scale 1, 64x64 views, no negative prompt. The parity test and
/// `gpcr bench parity` both replay it.
pub fn fixture_pipeline_params(prompt: String, scheduler: super::SamplerKind) -> super::GenerationParams {
    super::GenerationParams {
        prompt,
        negative_prompt: String::new(),
        steps: 4,
        guidance_scale: 7.5,
        controlnet_scale: 1.0,
        scheduler,
        width: 64,
        height: 64,
    }
}

/// Where `init_tiny` put the two folders.
#[derive(Debug, Clone)]
pub struct TinyModels {
    pub sd: PathBuf,
    pub controlnet: PathBuf,
}

/// Write `dir/sd` (unet, vae, text_encoder, tokenizer, scheduler, model_index.json) and
/// `dir/controlnet`, weights random from `seed`.
pub fn init_tiny(dir: &Path, seed: u64) -> Result<TinyModels> {
    init_random(dir, seed, RandomShapes::Tiny, DType::F32)
}

/// The sizes a random model folder can have.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RandomShapes {
    /// The tiny test model (seconds on a CPU; noise out).
    #[default]
    Tiny,
    /// Stable Diffusion 1.5's and its depth ControlNet's shapes (1.4 G parameters; what the
    /// GPU benchmarks load where the real weights cannot be had). The text encoder is CLIP
    /// ViT-L/14's width and depth over the tiny vocabulary.
    Sd15,
}

gpcr_geometry::choice_names!(RandomShapes => "random model shapes");

/// `init_tiny` in other shapes, the weights stored in `dtype`.
pub fn init_random(dir: &Path, seed: u64, shapes: RandomShapes, dtype: DType) -> Result<TinyModels> {
    let sd = dir.join("sd");
    let cn = dir.join("controlnet");
    for d in ["unet", "vae", "text_encoder", "tokenizer", "scheduler"] {
        mkdir(&sd.join(d))?;
    }
    mkdir(&cn)?;
    let dev = Device::Cpu;
    let save = |store: Option<super::weights::TensorStore>, path: PathBuf| -> Result<()> {
        match store {
            Some(s) => save_store(&s, &path),
            None => Err(Error::internal("random weights were not recorded")),
        }
    };
    let (unet_cfg, cn_cfg, vae_cfg) = match shapes {
        RandomShapes::Tiny => (tiny_unet_config(), tiny_controlnet_config(), tiny_vae_config()),
        RandomShapes::Sd15 => (sd15_unet_config(), sd15_controlnet_config(), sd15_vae_config()),
    };
    // Each model is built once over a recording random backend; the file then holds exactly
    // the tensors (names and shapes) the loader asks for.
    let (vb, store) = RandomBackend::var_builder(seed, true, &dev, dtype);
    UNet::new(vb, parse::<UNetConfig>(&unet_cfg)?).map_err(run_err("tiny UNet"))?;
    write_json(&sd.join("unet/config.json"), &unet_cfg)?;
    save(store, sd.join("unet/diffusion_pytorch_model.safetensors"))?;

    let (vb, store) = RandomBackend::var_builder(seed.wrapping_add(1), true, &dev, dtype);
    ControlNet::new(vb, parse::<ControlNetConfig>(&cn_cfg)?).map_err(run_err("tiny ControlNet"))?;
    write_json(&cn.join("config.json"), &cn_cfg)?;
    save(store, cn.join("diffusion_pytorch_model.safetensors"))?;

    let (vb, store) = RandomBackend::var_builder(seed.wrapping_add(2), true, &dev, dtype);
    Vae::new(vb, parse::<VaeConfig>(&vae_cfg)?).map_err(run_err("tiny VAE"))?;
    write_json(&sd.join("vae/config.json"), &vae_cfg)?;
    save(store, sd.join("vae/diffusion_pytorch_model.safetensors"))?;

    let (vocab, n) = tiny_vocab();
    let clip_cfg = match shapes {
        RandomShapes::Tiny => tiny_clip_config(n),
        RandomShapes::Sd15 => sd15_clip_config(n),
    };
    let (vb, store) = RandomBackend::var_builder(seed.wrapping_add(3), true, &dev, dtype);
    ClipText::new(vb, parse::<ClipTextConfig>(&clip_cfg)?).map_err(run_err("tiny text encoder"))?;
    write_json(&sd.join("text_encoder/config.json"), &clip_cfg)?;
    save(store, sd.join("text_encoder/model.safetensors"))?;

    let tok = sd.join("tokenizer");
    write_json(&tok.join("vocab.json"), &vocab)?;
    std::fs::write(tok.join("merges.txt"), "#version: 0.2\n")
        .map_err(|e| Error::io(&tok.join("merges.txt"), &e))?;
    write_json(
        &tok.join("special_tokens_map.json"),
        &json!({"bos_token": super::text::BOS, "eos_token": super::text::EOS, "pad_token": super::text::EOS, "unk_token": super::text::EOS}),
    )?;
    write_json(
        &tok.join("tokenizer_config.json"),
        &json!({"tokenizer_class": "CLIPTokenizer", "model_max_length": 77}),
    )?;
    write_json(&sd.join("scheduler/scheduler_config.json"), &sd15_scheduler_config())?;
    write_json(
        &sd.join("model_index.json"),
        &json!({
            "_class_name": "StableDiffusionPipeline",
            "_diffusers_version": "0.43.0",
            "feature_extractor": [null, null],
            "safety_checker": [null, null],
            "requires_safety_checker": false,
            "scheduler": ["diffusers", "DDIMScheduler"],
            "text_encoder": ["transformers", "CLIPTextModel"],
            "tokenizer": ["transformers", "CLIPTokenizer"],
            "unet": ["diffusers", "UNet2DConditionModel"],
            "vae": ["diffusers", "AutoencoderKL"]
        }),
    )?;
    Ok(TinyModels { sd, controlnet: cn })
}
