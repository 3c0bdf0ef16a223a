//! What a DINOv2 folder's `config.json` says (transformers' `Dinov2Config`), checked, as the
//! architecture the forward builds.

use super::*;

/// Which GELU the checkpoint was trained with (candle always computes the tanh one).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Gelu {
    Tanh,
    Erf,
}

/// The architecture read from `config.json` (or a hub checkpoint's shapes), already checked
/// against what candle-transformers can run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Arch {
    pub dim: usize,
    pub depth: usize,
    pub heads: usize,
    pub eps: f64,
    pub gelu: Gelu,
}

/// A size transformers accepts as one number or as (height, width).
#[derive(Debug, Clone, Deserialize)]
#[serde(untagged)]
pub(super) enum Size {
    One(usize),
    Two(Vec<usize>),
}

impl Size {
    fn square(&self) -> Option<usize> {
        match self {
            Size::One(s) => Some(*s),
            Size::Two(v) if v.len() == 2 && v[0] == v[1] => Some(v[0]),
            Size::Two(_) => None,
        }
    }

    fn shown(&self) -> String {
        match self {
            Size::One(s) => s.to_string(),
            Size::Two(v) => format!("{v:?}"),
        }
    }
}

pub(super) fn d_768() -> usize {
    768
}
pub(super) fn d_12() -> usize {
    12
}
pub(super) fn d_mlp() -> f64 {
    4.0
}
pub(super) fn d_act() -> String {
    "gelu".into()
}
pub(super) fn d_eps() -> f64 {
    1e-6
}
pub(super) fn d_image() -> Size {
    Size::One(224)
}
pub(super) fn d_patch() -> Size {
    Size::One(14)
}
pub(super) fn d_3() -> usize {
    3
}
pub(super) fn d_true() -> bool {
    true
}

/// transformers' `Dinov2Config`: each default is the Python class's, so an omitted field means
/// the same here as there.
#[derive(Debug, Clone, Deserialize)]
pub(super) struct HfConfig {
    #[serde(default)]
    model_type: Option<String>,
    #[serde(default = "d_768")]
    hidden_size: usize,
    #[serde(default = "d_12")]
    num_hidden_layers: usize,
    #[serde(default = "d_12")]
    num_attention_heads: usize,
    #[serde(default = "d_mlp")]
    mlp_ratio: f64,
    #[serde(default = "d_act")]
    hidden_act: String,
    #[serde(default = "d_eps")]
    layer_norm_eps: f64,
    #[serde(default = "d_image")]
    image_size: Size,
    #[serde(default = "d_patch")]
    patch_size: Size,
    #[serde(default = "d_3")]
    num_channels: usize,
    #[serde(default = "d_true")]
    qkv_bias: bool,
    #[serde(default)]
    use_swiglu_ffn: bool,
}

pub(super) fn bad_field(path: &Path, field: &str, value: impl std::fmt::Display, why: &str) -> Error {
    unavailable(path, format!("{field} = {value}: {why}")).with("field", field)
}

impl HfConfig {
    pub(super) fn read(path: &Path) -> Result<HfConfig> {
        let text = std::fs::read_to_string(path).map_err(|e| {
            if e.kind() == std::io::ErrorKind::NotFound {
                unavailable(
                    path,
                    "not found: a transformers Dinov2Model folder needs config.json next to model.safetensors",
                )
            } else {
                Error::io(path, &e)
            }
        })?;
        serde_json::from_str(&text)
            .map_err(|e| unavailable(path, format!("not a valid transformers Dinov2Config: {e}")))
    }

    /// Refuse whatever candle-transformers' `DinoVisionTransformer` would run differently.
    pub(super) fn arch(&self, path: &Path) -> Result<Arch> {
        if let Some(t) = &self.model_type
            && t != "dinov2"
        {
            return Err(bad_field(
                path,
                "model_type",
                t,
                "expected \"dinov2\" (candle-transformers' DINOv2 has no register tokens)",
            ));
        }
        if self.patch_size.square() != Some(PATCH_SIZE) {
            let why = "candle-transformers' DINOv2 has 14x14 patches only";
            return Err(bad_field(path, "patch_size", self.patch_size.shown(), why));
        }
        if self.image_size.square() != Some(INPUT_SIZE as usize) {
            let why = "candle-transformers' DINOv2 has position embeddings for 518x518 only (as facebook/dinov2-* ship)";
            return Err(bad_field(path, "image_size", self.image_size.shown(), why));
        }
        if self.num_channels != 3 {
            return Err(bad_field(path, "num_channels", self.num_channels, "expected 3 (RGB)"));
        }
        if self.mlp_ratio != 4.0 {
            let why = "candle-transformers' DINOv2 MLP is 4x wide";
            return Err(bad_field(path, "mlp_ratio", self.mlp_ratio, why));
        }
        if self.use_swiglu_ffn {
            let why = "SwiGLU MLPs (ViT-g) are not in candle-transformers' DINOv2";
            return Err(bad_field(path, "use_swiglu_ffn", true, why));
        }
        if !self.qkv_bias {
            let why = "candle-transformers' DINOv2 attention has biases";
            return Err(bad_field(path, "qkv_bias", false, why));
        }
        let (dim, heads, depth) = (self.hidden_size, self.num_attention_heads, self.num_hidden_layers);
        if dim == 0 || heads == 0 || dim % heads != 0 {
            let why = format!("hidden_size {dim} must be a positive multiple of num_attention_heads");
            return Err(bad_field(path, "num_attention_heads", heads, &why));
        }
        if depth == 0 {
            return Err(bad_field(path, "num_hidden_layers", depth, "must be at least 1"));
        }
        let eps = self.layer_norm_eps;
        if !(eps.is_finite() && eps > 0.0) {
            return Err(bad_field(path, "layer_norm_eps", eps, "must be positive"));
        }
        let gelu = match self.hidden_act.as_str() {
            "gelu" => Gelu::Erf,
            "gelu_pytorch_tanh" | "gelu_new" => Gelu::Tanh,
            other => {
                let why =
                    "expected gelu, gelu_pytorch_tanh or gelu_new (candle-transformers' DINOv2 uses GELU)";
                return Err(bad_field(path, "hidden_act", format!("{other:?}"), why));
            }
        };
        Ok(Arch { dim, depth, heads, eps, gelu })
    }
}
