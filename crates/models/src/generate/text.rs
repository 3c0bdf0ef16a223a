//! The text side: the CLIP BPE tokenizer (built with the `tokenizers` crate from a diffusers
//! `tokenizer/vocab.json + merges.txt`, configured like transformers' `CLIPTokenizer`) and the
//! CLIP text transformer (transformers `CLIPTextModel`, last hidden state).

use super::config::ClipTextConfig;
use super::nn::{self, LayerNorm, Linear};
use super::weights::{WeightFile, missing, model_err, weight_file};
use crate::error::{Error, ErrorCode, Result};
use candle_core::{DType, Device, Module, Tensor};
use candle_nn::VarBuilder;
use std::path::Path;
use tokenizers::models::bpe::BPE;
use tokenizers::normalizers::{Lowercase, NFC, Replace, Sequence as NormSeq};
use tokenizers::pre_tokenizers::byte_level::ByteLevel;
use tokenizers::pre_tokenizers::sequence::Sequence as PreSeq;
use tokenizers::pre_tokenizers::split::{Split, SplitPattern};
use tokenizers::{SplitDelimiterBehavior, Tokenizer};

pub const BOS: &str = "<|startoftext|>";
pub const EOS: &str = "<|endoftext|>";

/// CLIP's pre-tokenisation pattern (transformers' `CLIPTokenizer`, special tokens first).
const CLIP_PATTERN: &str =
    r"<\|startoftext\|>|<\|endoftext\|>|'s|'t|'re|'ve|'m|'ll|'d|[\p{L}]+|[\p{N}]|[^\s\p{L}\p{N}]+";

/// A CLIP tokenizer: prompts to exactly `max_len` ids (`<|startoftext|>`, tokens truncated to
/// fit, `<|endoftext|>`, then the pad token), as diffusers calls it (`padding="max_length"`,
/// `truncation=True`).
pub struct ClipTokenizer {
    inner: Tokenizer,
    bos: u32,
    eos: u32,
    pad: u32,
    pub max_len: usize,
}

fn tok_err(path: &Path, e: impl std::fmt::Display) -> Error {
    let shown = path.display().to_string();
    Error::new(ErrorCode::ModelUnavailable, format!("{shown}: cannot build the CLIP tokenizer: {e}"))
        .with("file", shown)
}

/// The pad token named by `special_tokens_map.json` / `tokenizer_config.json` (a string or an
/// `{"content": ...}` object); CLIP's default is `<|endoftext|>` (SD 2.x uses `!`).
fn pad_token(dir: &Path) -> String {
    for name in ["special_tokens_map.json", "tokenizer_config.json"] {
        let Ok(text) = std::fs::read_to_string(dir.join(name)) else { continue };
        let Ok(v) = serde_json::from_str::<serde_json::Value>(&text) else { continue };
        match &v["pad_token"] {
            serde_json::Value::String(s) => return s.clone(),
            serde_json::Value::Object(o) => {
                if let Some(s) = o.get("content").and_then(|c| c.as_str()) {
                    return s.to_string();
                }
            }
            _ => {}
        }
    }
    EOS.to_string()
}

impl ClipTokenizer {
    /// Build from `dir/vocab.json` and `dir/merges.txt`, `max_len` ids per prompt (77 for SD).
    pub fn from_dir(dir: &Path, max_len: usize) -> Result<Self> {
        let (vocab, merges) = (dir.join("vocab.json"), dir.join("merges.txt"));
        for p in [&vocab, &merges] {
            if !p.is_file() {
                return Err(missing(p, "CLIP tokenizer"));
            }
        }
        let (vs, ms) = (vocab.to_string_lossy().to_string(), merges.to_string_lossy().to_string());
        let bpe = BPE::from_file(&vs, &ms)
            .unk_token(EOS.to_string())
            .end_of_word_suffix("</w>".to_string())
            .continuing_subword_prefix(String::new())
            .fuse_unk(false)
            .build()
            .map_err(|e| tok_err(&vocab, e))?;
        let mut inner = Tokenizer::new(bpe);
        let replace =
            Replace::new(tokenizers::normalizers::replace::ReplacePattern::Regex(r"\s+".into()), " ")
                .map_err(|e| tok_err(&vocab, e))?;
        inner.with_normalizer(Some(NormSeq::new(vec![NFC.into(), replace.into(), Lowercase.into()])));
        let split =
            Split::new(SplitPattern::Regex(CLIP_PATTERN.into()), SplitDelimiterBehavior::Removed, true)
                .map_err(|e| tok_err(&vocab, e))?;
        inner.with_pre_tokenizer(Some(PreSeq::new(vec![
            split.into(),
            ByteLevel::new(false, true, true).into(),
        ])));
        let id = |t: &str| {
            inner.token_to_id(t).ok_or_else(|| tok_err(&vocab, format!("the vocabulary has no {t:?} token")))
        };
        let (bos, eos, pad) = (id(BOS)?, id(EOS)?, id(&pad_token(dir))?);
        Ok(ClipTokenizer { inner, bos, eos, pad, max_len })
    }

    /// Token ids of `text`, wrapped, truncated and padded to `max_len`.
    pub fn encode(&self, text: &str) -> Result<Vec<u32>> {
        let enc = self
            .inner
            .encode(text, false)
            .map_err(|e| Error::invalid_argument("prompt", text, format!("cannot tokenize: {e}")))?;
        let body = enc.get_ids();
        let keep = body.len().min(self.max_len.saturating_sub(2));
        let mut ids = Vec::with_capacity(self.max_len);
        ids.push(self.bos);
        ids.extend_from_slice(&body[..keep]);
        ids.push(self.eos);
        ids.resize(self.max_len, self.pad);
        Ok(ids)
    }

    /// How many tokens of `text` did not fit (reported to the user; diffusers warns likewise).
    pub fn truncated(&self, text: &str) -> usize {
        let n = self.inner.encode(text, false).map(|e| e.get_ids().len()).unwrap_or(0);
        n.saturating_sub(self.max_len.saturating_sub(2))
    }
}

#[derive(Debug, Clone)]
struct ClipLayer {
    ln1: LayerNorm,
    q: Linear,
    k: Linear,
    v: Linear,
    out: Linear,
    ln2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
}

/// transformers `CLIPTextModel` (keys under `text_model.`), causal self-attention.
#[derive(Debug, Clone)]
pub struct ClipText {
    token_embedding: Tensor,
    position_embedding: Tensor,
    layers: Vec<ClipLayer>,
    final_ln: LayerNorm,
    config: ClipTextConfig,
}

/// Load `text_encoder/` (`config.json` + `model.safetensors`).
pub fn build_clip(dir: &Path, device: &Device, dtype: DType) -> Result<ClipText> {
    let config = ClipTextConfig::read(&dir.join("config.json"))?;
    let file = WeightFile::open(&weight_file(dir, "CLIP text encoder")?, device, dtype)?;
    let clip = ClipText::new(file.vb.clone(), config)
        .map_err(model_err(format!("{}: loading the text encoder", file.path.display())))?;
    file.check_all_used()?;
    Ok(clip)
}

impl ClipText {
    pub fn new(vb: VarBuilder, config: ClipTextConfig) -> candle_core::Result<Self> {
        let c = &config;
        let (d, eps) = (c.hidden_size, c.layer_norm_eps);
        // SD 1.x checkpoints prefix every key with `text_model.`; transformers >= 5 writes none.
        let vb =
            if vb.contains_tensor("embeddings.token_embedding.weight") { vb } else { vb.pp("text_model") };
        let emb = vb.pp("embeddings");
        // Older transformers saved `position_ids` (always 0..n) as a buffer: accept and ignore
        // it (reading it marks it as used for the strict key check).
        if emb.contains_tensor("position_ids") {
            emb.get_unchecked_dtype("position_ids", DType::I64).ok();
        }
        let layers = (0..c.num_hidden_layers)
            .map(|i| {
                let l = vb.pp(format!("encoder.layers.{i}"));
                let a = l.pp("self_attn");
                Ok(ClipLayer {
                    ln1: nn::layer_norm(l.pp("layer_norm1"), d, eps)?,
                    q: nn::linear(a.pp("q_proj"), d, d, true)?,
                    k: nn::linear(a.pp("k_proj"), d, d, true)?,
                    v: nn::linear(a.pp("v_proj"), d, d, true)?,
                    out: nn::linear(a.pp("out_proj"), d, d, true)?,
                    ln2: nn::layer_norm(l.pp("layer_norm2"), d, eps)?,
                    fc1: nn::linear(l.pp("mlp.fc1"), d, c.intermediate_size, true)?,
                    fc2: nn::linear(l.pp("mlp.fc2"), c.intermediate_size, d, true)?,
                })
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(ClipText {
            token_embedding: emb.get((c.vocab_size, d), "token_embedding.weight")?,
            position_embedding: emb.get((c.max_position_embeddings, d), "position_embedding.weight")?,
            layers,
            final_ln: nn::layer_norm(vb.pp("final_layer_norm"), d, eps)?,
            config,
        })
    }

    /// Width of the hidden state (the UNet's cross-attention dimension).
    pub fn hidden(&self) -> usize {
        self.config.hidden_size
    }

    pub fn max_positions(&self) -> usize {
        self.config.max_position_embeddings
    }

    /// Last hidden state `(B, L, d)` of token ids `(B, L)`.
    pub fn forward(&self, ids: &Tensor) -> candle_core::Result<Tensor> {
        let (b, l) = ids.dims2()?;
        let c = &self.config;
        let d = c.hidden_size;
        let heads = c.num_attention_heads;
        let hd = d / heads;
        let tok = self.token_embedding.index_select(&ids.flatten_all()?, 0)?.reshape((b, l, d))?;
        let mut x = tok.broadcast_add(&self.position_embedding.narrow(0, 0, l)?)?;
        let mask: Vec<f32> =
            (0..l * l).map(|i| if i % l > i / l { f32::NEG_INFINITY } else { 0.0 }).collect();
        let mask = Tensor::from_vec(mask, (l, l), ids.device())?.to_dtype(x.dtype())?;
        let split = |t: Tensor| t.reshape((b, l, heads, hd))?.transpose(1, 2)?.contiguous();
        for layer in &self.layers {
            let h = layer.ln1.forward(&x)?;
            let q = split((layer.q.forward(&h)? * (1.0 / (hd as f64).sqrt()))?)?;
            let k = split(layer.k.forward(&h)?)?;
            let v = split(layer.v.forward(&h)?)?;
            let s = q.matmul(&k.t()?)?.broadcast_add(&mask)?;
            let o = candle_nn::ops::softmax_last_dim(&s)?.matmul(&v)?;
            let o = o.transpose(1, 2)?.contiguous()?.reshape((b, l, d))?;
            x = (x + layer.out.forward(&o)?)?;
            let h = layer.fc1.forward(&layer.ln2.forward(&x)?)?;
            let h = match c.hidden_act.as_str() {
                "gelu" => h.gelu_erf()?,
                _ => (&h * candle_nn::ops::sigmoid(&(&h * 1.702)?)?)?,
            };
            x = (x + layer.fc2.forward(&h)?)?;
        }
        self.final_ln.forward(&x)
    }
}
