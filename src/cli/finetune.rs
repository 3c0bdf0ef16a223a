//! `gpcr finetune`: few-shot consistency fine-tuning of the ControlNet on RGB-D pairs (the
//! engine's `finetune` use case), with a progress bar, Ctrl-C finishing the step and writing a
//! checkpoint, and `--resume`.

use clap::Args;
use gpcr::engine::choices::DeviceChoice;
use gpcr::engine::finetune::{FinetuneConfig, FinetuneProgress, LrSchedule, StepLog, finetune};
use gpcr::error::{Error, ErrorCode, Result};
use gpcr::generate::Precision;
use gpcr::generate::lora::LoraSpec;
use gpcr::generate::train::AdamWParams;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

#[derive(Args, Debug)]
pub struct FinetuneArgs {
    /// Pair folders or suites (`pairs.tsv`, as ../shared/bench/rgbd_pairs.py writes): depth
    /// PNGs or clouds with `camera.json`, and both colour views.
    #[arg(required = true)]
    pub pairs: Vec<PathBuf>,
    /// Stable Diffusion folder (frozen: UNet, VAE, text encoder).
    #[arg(long)]
    pub sd: PathBuf,
    /// The ControlNet folder to start from (trained).
    #[arg(long)]
    pub controlnet: PathBuf,
    /// Output folder: step-NNNNNN/ checkpoints (ControlNet folders), latest, loss.png, log.jsonl.
    #[arg(long)]
    pub out: PathBuf,
    /// Continue the run in --out from its latest checkpoint.
    #[arg(long)]
    pub resume: bool,
    #[arg(long, default_value_t = 200)]
    pub steps: u64,
    #[arg(long, default_value_t = 1e-5)]
    pub lr: f64,
    #[arg(long, default_value_t = 0.9)]
    pub beta1: f64,
    #[arg(long, default_value_t = 0.999)]
    pub beta2: f64,
    #[arg(long, default_value_t = 1e-2)]
    pub weight_decay: f64,
    /// Linear warm-up steps.
    #[arg(long, default_value_t = 0)]
    pub warmup: u64,
    /// After the warm-up: constant or cosine (to 0 at the last step).
    #[arg(long, default_value = "constant")]
    pub schedule: LrSchedule,
    /// Examples per optimizer step (gradients averaged).
    #[arg(long, default_value_t = 1)]
    pub accumulate: usize,
    /// Clip the global gradient norm to this (0: no clipping).
    #[arg(long, default_value_t = 1.0)]
    pub clip: f64,
    /// Validation loss every N steps (and at the end).
    #[arg(long, default_value_t = 50)]
    pub val_every: u64,
    /// Every N-th pair is held out for validation.
    #[arg(long, default_value_t = 4)]
    pub val_stride: usize,
    #[arg(long, default_value_t = 100)]
    pub checkpoint_every: u64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long, default_value = "auto")]
    pub device: DeviceChoice,
    /// One view's size on the canvas (the generation size: [generation] width/height).
    #[arg(long)]
    pub width: Option<u32>,
    #[arg(long)]
    pub height: Option<u32>,
    /// The coupled prompt (default: [generation] prompt, what inference uses).
    #[arg(long)]
    pub prompt: Option<String>,
    /// Also train LoRA adapters of this rank on the UNet's attention (written to each
    /// checkpoint as diffusers' pytorch_lora_weights.safetensors; serve with --lora).
    #[arg(long)]
    pub lora_rank: Option<usize>,
    /// The adapters' alpha (their scale is alpha / rank); default: the rank.
    #[arg(long, requires = "lora_rank")]
    pub lora_alpha: Option<f64>,
    /// Min-SNR loss weighting with this gamma (5 is the usual value); default: plain MSE.
    #[arg(long)]
    pub snr_gamma: Option<f64>,
    /// Compute precision of the models: f32, or f16/bf16 with f32 master weights (mixed
    /// precision, for a GPU; f16 with dynamic loss scaling; bf16 is refused on the CPU).
    #[arg(long, default_value = "f32")]
    pub dtype: Precision,
}

struct Bar(ProgressBar);

impl FinetuneProgress for Bar {
    fn started(&self, first: u64, steps: u64, train: usize, val: usize) {
        self.0.set_length(steps);
        self.0.set_position(first);
        self.0.println(format!("training on {train} pairs, validating on {val}, steps {first}..{steps}"));
    }
    fn step(&self, l: &StepLog) {
        let val = l.val_loss.map(|v| format!("  val {v:.4}")).unwrap_or_default();
        self.0.set_message(format!("loss {:.4}  lr {:.2e}  |g| {:.3}{val}", l.loss, l.lr, l.grad_norm));
        if let Some(v) = l.val_loss {
            self.0.println(format!("step {}: validation loss {v:.4}", l.step));
        }
        self.0.set_position(l.step);
    }
    fn checkpoint(&self, dir: &Path) {
        self.0.println(format!("checkpoint: {}", dir.display()));
    }
}

/// A flag set by the first Ctrl-C (the run finishes its step and writes a checkpoint); a second
/// one ends the process at once.
fn stop_flag() -> Arc<AtomicBool> {
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    std::thread::spawn(move || {
        let Ok(rt) = tokio::runtime::Builder::new_current_thread().enable_all().build() else { return };
        rt.block_on(async {
            if tokio::signal::ctrl_c().await.is_ok() {
                eprintln!("\ngpcr finetune: stopping after this step (Ctrl-C again to quit now)");
                flag.store(true, Ordering::Relaxed);
            }
            if tokio::signal::ctrl_c().await.is_ok() {
                std::process::exit(130);
            }
        });
    });
    stop
}

pub fn run(a: FinetuneArgs) -> Result<i32> {
    super::heap::keep_freed_memory();
    let has_run = a.out.join("latest").is_file();
    if has_run && !a.resume {
        return Err(Error::new(
            ErrorCode::InvalidArgument,
            format!(
                "{}: holds a run already: pass --resume to continue it, or another --out",
                a.out.display()
            ),
        )
        .with("field", "out"));
    }
    if a.resume && !has_run {
        return Err(Error::new(
            ErrorCode::NotFound,
            format!("{}: no run to resume (no `latest` checkpoint)", a.out.display()),
        )
        .with("field", "resume"));
    }
    let g = gpcr::config::Settings::defaults().generation;
    let cfg = FinetuneConfig {
        sd: a.sd,
        controlnet: a.controlnet,
        pairs: a.pairs,
        out: a.out,
        steps: a.steps,
        optimizer: AdamWParams {
            lr: a.lr,
            beta1: a.beta1,
            beta2: a.beta2,
            eps: 1e-8,
            weight_decay: a.weight_decay,
        },
        warmup: a.warmup,
        schedule: a.schedule,
        accumulate: a.accumulate,
        clip: (a.clip > 0.0).then_some(a.clip),
        val_every: a.val_every,
        checkpoint_every: a.checkpoint_every,
        val_stride: a.val_stride,
        seed: a.seed,
        device: a.device,
        width: a.width.unwrap_or(g.width),
        height: a.height.unwrap_or(g.height),
        prompt: a.prompt.unwrap_or(g.prompt),
        lora: a.lora_rank.map(|rank| LoraSpec { rank, alpha: a.lora_alpha.unwrap_or(rank as f64) }),
        snr_gamma: a.snr_gamma,
        dtype: a.dtype,
    };
    let bar = ProgressBar::with_draw_target(Some(cfg.steps), ProgressDrawTarget::stderr());
    bar.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} steps  {per_sec}  {elapsed}, ~{eta} left  {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let stop = stop_flag();
    let report = finetune(&cfg, &Bar(bar.clone()), &stop)?;
    bar.finish_and_clear();
    println!("{}", serde_json::to_string_pretty(&report).unwrap_or_default());
    let lora = if cfg.lora.is_some() {
        format!(" GPCR_MODELS__UNET_LORA={}", report.checkpoint.display())
    } else {
        String::new()
    };
    eprintln!(
        "serve it: GPCR_MODELS__CONTROLNET={}{lora} gpcr serve   (loss curve: {})",
        report.checkpoint.display(),
        cfg.out.join("loss.png").display()
    );
    Ok(0)
}
