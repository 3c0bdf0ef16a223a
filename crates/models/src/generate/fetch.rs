//! `gpcr models fetch` (cargo feature `fetch`): download SD 1.5 and a depth ControlNet from the
//! Hugging Face Hub into diffusers-layout folders. Files land in the hub cache
//! (`~/.cache/huggingface`, or `HF_HOME`) and are linked into `DIR/sd` and `DIR/controlnet`.

use super::tiny::TinyModels;
use crate::error::{Error, ErrorCode, Result};
use hf_hub::api::sync::ApiBuilder;
use std::path::Path;

/// The files gpcr reads from an SD folder (weights: fp16 or full precision).
fn sd_files(fp16: bool) -> Vec<String> {
    let w = |dir: &str, stem: &str| format!("{dir}/{stem}{}.safetensors", if fp16 { ".fp16" } else { "" });
    let mut v: Vec<String> = [
        "model_index.json",
        "scheduler/scheduler_config.json",
        "text_encoder/config.json",
        "tokenizer/vocab.json",
        "tokenizer/merges.txt",
        "tokenizer/special_tokens_map.json",
        "tokenizer/tokenizer_config.json",
        "unet/config.json",
        "vae/config.json",
    ]
    .map(String::from)
    .to_vec();
    v.extend([
        w("text_encoder", "model"),
        w("unet", "diffusion_pytorch_model"),
        w("vae", "diffusion_pytorch_model"),
    ]);
    v
}

fn link(src: &Path, dst: &Path) -> Result<()> {
    if let Some(parent) = dst.parent() {
        std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, &e))?;
    }
    let _ = std::fs::remove_file(dst);
    #[cfg(unix)]
    if std::os::unix::fs::symlink(src, dst).is_ok() {
        return Ok(());
    }
    std::fs::copy(src, dst).map(|_| ()).map_err(|e| Error::io(dst, &e))
}

/// Download `sd_repo` and `controlnet_repo` into `dir/sd` and `dir/controlnet`.
pub fn fetch(dir: &Path, sd_repo: &str, controlnet_repo: &str, fp16: bool) -> Result<TinyModels> {
    let api = ApiBuilder::new().with_progress(true).build().map_err(|e| {
        Error::new(ErrorCode::ModelUnavailable, format!("cannot set up the Hugging Face Hub client: {e}"))
    })?;
    let get = |repo: &str, file: &str, out: &Path| -> Result<()> {
        let path = api.model(repo.to_string()).get(file).map_err(|e| {
            Error::new(
                ErrorCode::ModelUnavailable,
                format!(
                    "cannot download {file} from huggingface.co/{repo}: {e} (no network here? download the folders \
                     elsewhere and pass --sd/--controlnet)"
                ),
            )
            .with("repo", repo)
            .with("file", file)
        })?;
        link(&path, &out.join(file))
    };
    let sd = dir.join("sd");
    let cn = dir.join("controlnet");
    for f in sd_files(fp16) {
        get(sd_repo, &f, &sd)?;
    }
    get(controlnet_repo, "config.json", &cn)?;
    let weights =
        if fp16 { "diffusion_pytorch_model.fp16.safetensors" } else { "diffusion_pytorch_model.safetensors" };
    get(controlnet_repo, weights, &cn)?;
    Ok(TinyModels { sd, controlnet: cn })
}
