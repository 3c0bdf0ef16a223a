//! The two checkpoint layouts a DINOv2 folder may hold (transformers' `Dinov2Model` keys, or
//! torch hub's, which candle-transformers reads natively), taken tensor by tensor with their
//! shapes, and adapted to candle's `DinoVisionTransformer` (fused qkv, the LayerNorm-eps
//! workaround of the module docs).

use super::config::{Arch, Gelu};
use super::*;

/// A checkpoint's tensors by name.
pub(super) type Tensors = HashMap<String, Tensor>;

/// The tensors of a weight file, taken one by one with their expected shapes so that a missing
/// or misshapen tensor is reported by its name in the file.
pub(super) struct Take<'a> {
    tensors: Tensors,
    file: &'a Path,
    what: &'static str,
}

impl Take<'_> {
    fn take(&mut self, name: &str, shape: &[usize]) -> Result<Tensor> {
        let Some(t) = self.tensors.remove(name) else {
            return Err(unavailable(
                self.file,
                format!("no tensor {name} (expected shape {shape:?}): not a {} checkpoint", self.what),
            )
            .with("tensor", name));
        };
        if t.dims() != shape {
            let got = t.dims().to_vec();
            return Err(unavailable(
                self.file,
                format!(
                    "tensor {name} has shape {got:?}, expected {shape:?} for the configured architecture"
                ),
            )
            .with("tensor", name));
        }
        Ok(t)
    }

    /// Fail on tensors nothing asked for: another architecture (register tokens, SwiGLU...) must
    /// not run as a half-loaded DINOv2.
    fn finish(self, ignored: &[&str]) -> Result<()> {
        let left: Vec<String> = self.tensors.into_keys().filter(|k| !ignored.contains(&k.as_str())).collect();
        refuse_leftovers(self.file, left, |n, some| {
            format!(
                "{n} tensors are not part of a plain {} (e.g. {some}): unsupported variant or wrong folder",
                self.what
            )
        })
    }
}

/// Candle-layout names and shapes of one block.
pub(super) fn block_shapes(i: usize, d: usize) -> Vec<(String, Vec<usize>)> {
    let p = format!("blocks.{i}.");
    [
        ("norm1.weight", vec![d]),
        ("norm1.bias", vec![d]),
        ("attn.qkv.weight", vec![3 * d, d]),
        ("attn.qkv.bias", vec![3 * d]),
        ("attn.proj.weight", vec![d, d]),
        ("attn.proj.bias", vec![d]),
        ("ls1.gamma", vec![d]),
        ("norm2.weight", vec![d]),
        ("norm2.bias", vec![d]),
        ("mlp.fc1.weight", vec![4 * d, d]),
        ("mlp.fc1.bias", vec![4 * d]),
        ("mlp.fc2.weight", vec![d, 4 * d]),
        ("mlp.fc2.bias", vec![d]),
        ("ls2.gamma", vec![d]),
    ]
    .into_iter()
    .map(|(n, s)| (format!("{p}{n}"), s))
    .collect()
}

/// Every tensor candle-transformers' `DinoVisionTransformer` asks for except the head.
pub(super) fn candle_shapes(a: &Arch) -> Vec<(String, Vec<usize>)> {
    let d = a.dim;
    let mut v = vec![
        ("cls_token".to_string(), vec![1, 1, d]),
        ("pos_embed".to_string(), vec![1, POSITIONS, d]),
        ("patch_embed.proj.weight".to_string(), vec![d, 3, PATCH_SIZE, PATCH_SIZE]),
        ("patch_embed.proj.bias".to_string(), vec![d]),
        ("norm.weight".to_string(), vec![d]),
        ("norm.bias".to_string(), vec![d]),
    ];
    (0..a.depth).for_each(|i| v.extend(block_shapes(i, d)));
    v
}

/// Where a candle-layout tensor comes from in a transformers checkpoint.
pub(super) enum Source {
    One(String),
    /// Query, key and value, stacked on the output axis (candle splits its qkv output as
    /// [q; k; v], each head a contiguous slice, like transformers' own split).
    Qkv([String; 3]),
}

pub(super) fn transformers_source(candle: &str) -> Option<Source> {
    let fixed = match candle {
        "cls_token" => Some("embeddings.cls_token"),
        "pos_embed" => Some("embeddings.position_embeddings"),
        "patch_embed.proj.weight" => Some("embeddings.patch_embeddings.projection.weight"),
        "patch_embed.proj.bias" => Some("embeddings.patch_embeddings.projection.bias"),
        "norm.weight" => Some("layernorm.weight"),
        "norm.bias" => Some("layernorm.bias"),
        _ => None,
    };
    if let Some(f) = fixed {
        return Some(Source::One(f.to_string()));
    }
    let (i, part) = candle.strip_prefix("blocks.")?.split_once('.')?;
    let layer = format!("encoder.layer.{i}.");
    if let Some(kind) = part.strip_prefix("attn.qkv.") {
        let qkv = ["query", "key", "value"].map(|q| format!("{layer}attention.attention.{q}.{kind}"));
        return Some(Source::Qkv(qkv));
    }
    let part = match part {
        "attn.proj.weight" => "attention.output.dense.weight",
        "attn.proj.bias" => "attention.output.dense.bias",
        "ls1.gamma" => "layer_scale1.lambda1",
        "ls2.gamma" => "layer_scale2.lambda1",
        "norm1.weight" | "norm1.bias" | "norm2.weight" | "norm2.bias" => part,
        "mlp.fc1.weight" | "mlp.fc1.bias" | "mlp.fc2.weight" | "mlp.fc2.bias" => part,
        _ => return None,
    };
    Some(Source::One(format!("{layer}{part}")))
}

/// transformers `Dinov2Model` tensors renamed onto candle's layout, query/key/value fused.
pub(super) fn from_transformers(tensors: Tensors, a: &Arch, file: &Path) -> Result<Tensors> {
    let mut t = Take { tensors, file, what: "transformers Dinov2Model" };
    let mut out = HashMap::new();
    for (name, shape) in candle_shapes(a) {
        let tensor = match transformers_source(&name) {
            Some(Source::One(src)) => t.take(&src, &shape)?,
            Some(Source::Qkv(srcs)) => {
                // Each of the three has a third of the fused output rows.
                let one: Vec<usize> = std::iter::once(a.dim).chain(shape.iter().skip(1).copied()).collect();
                let parts = srcs.iter().map(|s| t.take(s, &one)).collect::<Result<Vec<_>>>()?;
                Tensor::cat(&parts, 0).map_err(|e| unavailable(file, format!("fusing {name}: {e}")))?
            }
            None => return Err(Error::internal(format!("dinov2: no transformers name for {name}"))),
        };
        out.insert(name, tensor);
    }
    t.finish(IGNORED_TRANSFORMERS)?;
    Ok(out)
}

/// A torch-hub checkpoint already has candle's names: only checked.
pub(super) fn from_hub(tensors: Tensors, a: &Arch, file: &Path) -> Result<Tensors> {
    let mut t = Take { tensors, file, what: "torch-hub DINOv2" };
    let mut out = HashMap::new();
    for (name, shape) in candle_shapes(a) {
        let tensor = t.take(&name, &shape)?;
        out.insert(name, tensor);
    }
    t.finish(IGNORED_HUB)?;
    Ok(out)
}

/// A hub checkpoint's architecture from its shapes (it ships no config): width from the cls
/// token, depth from the blocks present, heads from DINOv2's 64-wide heads.
pub(super) fn hub_arch(tensors: &Tensors, file: &Path) -> Result<Arch> {
    let dims = tensors.get("cls_token").map(|t| t.dims().to_vec());
    let dim = match dims.as_deref() {
        Some([1, 1, d]) if *d > 0 && d % HUB_HEAD_DIM == 0 => *d,
        other => {
            return Err(unavailable(
                file,
                format!("cls_token has shape {other:?}, expected [1, 1, a multiple of {HUB_HEAD_DIM}]"),
            ));
        }
    };
    let depth = (0..).take_while(|i| tensors.contains_key(&format!("blocks.{i}.norm1.weight"))).count();
    if depth == 0 {
        return Err(unavailable(file, "no blocks.0.norm1.weight: not a torch-hub DINOv2 checkpoint"));
    }
    Ok(Arch { dim, depth, heads: dim / HUB_HEAD_DIM, eps: HUB_EPS, gelu: Gelu::Erf })
}

/// Run candle's eps-1e-5 LayerNorms as the checkpoint's eps (see the module note): scale the
/// residual stream by s = sqrt(1e-5 / eps) at its sources (embeddings) and at every update
/// (layer scales). Adds the never-run zero head candle's constructor asks for.
pub(super) fn adapt_to_candle(mut t: Tensors, a: &Arch) -> candle_core::Result<Tensors> {
    let s = (CANDLE_EPS / a.eps).sqrt();
    let mut scaled = vec!["cls_token".to_string(), "pos_embed".into()];
    scaled.extend(["patch_embed.proj.weight".into(), "patch_embed.proj.bias".into()]);
    for i in 0..a.depth {
        scaled.extend([format!("blocks.{i}.ls1.gamma"), format!("blocks.{i}.ls2.gamma")]);
    }
    for name in scaled {
        if let Some(x) = t.remove(&name) {
            t.insert(name, x.affine(s, 0.0)?);
        }
    }
    t.insert("head.weight".into(), Tensor::zeros((HEAD_CLASSES, 2 * a.dim), DType::F32, &Device::Cpu)?);
    t.insert("head.bias".into(), Tensor::zeros(HEAD_CLASSES, DType::F32, &Device::Cpu)?);
    Ok(t)
}
