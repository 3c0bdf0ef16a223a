//! The fine-tuning use case (`gpcr finetune`): RGB-D pairs to training examples, then AdamW on
//! the ControlNet with the UNet, VAE and text encoder frozen (`generate::train`), a learning-rate
//! warm-up and schedule, gradient accumulation and clipping, a validation loss every N steps,
//! checkpoints in the diffusers ControlNet layout, a resumable state and a loss-curve PNG.
//!
//! Output folder: `step-NNNNNN/` per checkpoint (`config.json` + the weights: a ControlNet
//! folder `gpcr serve` / `generate` load as is, plus `optimizer.safetensors` and `state.json`),
//! `latest` naming the newest complete one (written last, by rename: a checkpoint interrupted
//! midway is never the one resumed), `loss.png`, `log.jsonl` (one line per step).

mod curve;
mod examples;

pub use examples::{example, pair_folders};

use crate::device::DeviceChoice;
use crate::error::{Error, ErrorCode, Result};
use crate::files::replace_file_bytes;
use crate::generate::lora::LoraSpec;
use crate::generate::noise::SplitMix;
use crate::generate::train::{self, AdamWParams, Trainer};
use crate::generate::{GenerationParams, Generator, Precision, SamplerKind};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

/// How the learning rate moves after the warm-up.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LrSchedule {
    #[default]
    Constant,
    /// Half a cosine from the rate to 0 at the last step.
    Cosine,
}

gpcr_geometry::choice_names!(LrSchedule => "learning-rate schedule");

#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct FinetuneConfig {
    pub sd: PathBuf,
    pub controlnet: PathBuf,
    pub pairs: Vec<PathBuf>,
    pub out: PathBuf,
    pub steps: u64,
    pub optimizer: AdamWParams,
    pub warmup: u64,
    pub schedule: LrSchedule,
    /// Examples whose gradients are averaged per optimizer step.
    pub accumulate: usize,
    /// Global gradient-norm bound (none: no clipping).
    pub clip: Option<f64>,
    /// Every `val_every` steps (and at the end) the validation loss; 0 = at the end only.
    pub val_every: u64,
    pub checkpoint_every: u64,
    /// Every `val_stride`-th pair is held out for validation (none when there is one pair).
    pub val_stride: usize,
    pub seed: u64,
    pub device: DeviceChoice,
    /// One view's size on the canvas, as generation uses it.
    pub width: u32,
    pub height: u32,
    pub prompt: String,
    /// Also train LoRA adapters of this rank and alpha on the UNet's attention (saved beside
    /// each checkpoint's ControlNet as diffusers' `pytorch_lora_weights.safetensors`).
    #[serde(default)]
    pub lora: Option<LoraSpec>,
    /// Min-SNR weighting of the loss (`generate::train::min_snr_weight`; diffusers' 5.0 is
    /// the usual value); none: plain MSE.
    #[serde(default)]
    pub snr_gamma: Option<f64>,
    /// The precision the models compute in: f32, or f16/bf16 with f32 master weights (mixed
    /// precision, f16 with dynamic loss scaling); bf16 is refused on the CPU.
    #[serde(default)]
    pub dtype: Precision,
}

/// One optimizer step as reported.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct StepLog {
    pub step: u64,
    pub loss: f64,
    pub lr: f64,
    pub grad_norm: f64,
    pub seconds: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub val_loss: Option<f64>,
    /// f16's loss scale for this step (mixed precision).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub loss_scale: Option<f64>,
    /// The update was skipped: the scaled f16 gradient overflowed (the scale was halved).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub skipped: bool,
}

/// What the loop tells its caller as it goes (the CLI's progress bar).
pub trait FinetuneProgress: Send + Sync {
    fn started(&self, _first: u64, _steps: u64, _train: usize, _val: usize) {}
    fn step(&self, _log: &StepLog) {}
    fn checkpoint(&self, _dir: &Path) {}
}

pub struct NoFinetuneProgress;
impl FinetuneProgress for NoFinetuneProgress {}

#[derive(Debug, Clone, serde::Serialize)]
pub struct FinetuneReport {
    pub first_step: u64,
    pub last_step: u64,
    pub stopped_early: bool,
    pub checkpoint: PathBuf,
    pub train_pairs: usize,
    pub val_pairs: usize,
    pub parameters: usize,
    /// Of `parameters`, the UNet adapters' (when training LoRA).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lora_parameters: Option<usize>,
    pub first_val_loss: Option<f64>,
    pub last_val_loss: Option<f64>,
    pub seconds: f64,
}

/// The resumable state beside each checkpoint.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
struct State {
    step: u64,
    config: FinetuneConfig,
    log: Vec<StepLog>,
    /// f16's loss scaler after `step` (resumed as it was).
    #[serde(default)]
    loss_scale: Option<train::LossScale>,
}

const LATEST: &str = "latest";

impl FinetuneConfig {
    fn lr_at(&self, step: u64) -> f64 {
        let lr = self.optimizer.lr;
        if step < self.warmup {
            return lr * (step + 1) as f64 / self.warmup as f64;
        }
        match self.schedule {
            LrSchedule::Constant => lr,
            LrSchedule::Cosine => {
                let span = self.steps.saturating_sub(self.warmup).max(1) as f64;
                let done = (step - self.warmup) as f64 / span;
                0.5 * lr * (1.0 + (std::f64::consts::PI * done.min(1.0)).cos())
            }
        }
    }

    fn params(&self) -> GenerationParams {
        GenerationParams {
            prompt: self.prompt.clone(),
            negative_prompt: String::new(),
            steps: 1,
            guidance_scale: 1.0,
            controlnet_scale: 1.0,
            scheduler: SamplerKind::Ddim,
            width: self.width,
            height: self.height,
        }
    }

    fn check(&self) -> Result<()> {
        let bad = |field: &str, value: String, why: &str| Err(Error::invalid_argument(field, value, why));
        if self.steps == 0 {
            return bad("steps", "0".into(), "must be at least 1");
        }
        if self.accumulate == 0 {
            return bad("accumulate", "0".into(), "must be at least 1");
        }
        if !(self.optimizer.lr > 0.0 && self.optimizer.lr.is_finite()) {
            return bad("lr", self.optimizer.lr.to_string(), "must be a positive number");
        }
        if let Some(l) = self.lora
            && (l.rank == 0 || !(l.alpha > 0.0 && l.alpha.is_finite()))
        {
            return bad(
                "lora",
                format!("rank {} alpha {}", l.rank, l.alpha),
                "rank and alpha must be positive",
            );
        }
        if let Some(gamma) = self.snr_gamma
            && !(gamma > 0.0 && gamma.is_finite())
        {
            return bad("snr_gamma", gamma.to_string(), "must be a positive number");
        }
        if self.width == 0
            || self.height == 0
            || !self.width.is_multiple_of(8)
            || !self.height.is_multiple_of(8)
        {
            return bad(
                "width/height",
                format!("{}x{}", self.width, self.height),
                "must be positive multiples of 8",
            );
        }
        Ok(())
    }
}

/// A seeded order of the training examples for one epoch.
fn epoch_order(n: usize, seed: u64, epoch: u64) -> Vec<usize> {
    let mut v: Vec<usize> = (0..n).collect();
    let mut rng = SplitMix::new(seed ^ 0x005e_ed0f_e0c4 ^ epoch.wrapping_mul(0x9e37_79b9_7f4a_7c15));
    for i in (1..n).rev() {
        let j = (rng.next_u64() % (i as u64 + 1)) as usize;
        v.swap(i, j);
    }
    v
}

/// Train. `stop` set (Ctrl-C) ends the run after the current step, with a checkpoint.
pub fn finetune(
    cfg: &FinetuneConfig,
    progress: &dyn FinetuneProgress,
    stop: &AtomicBool,
) -> Result<FinetuneReport> {
    cfg.check()?;
    let t0 = Instant::now();
    let device = cfg.device.open()?;
    std::fs::create_dir_all(&cfg.out).map_err(|e| Error::io(&cfg.out, &e))?;
    let resume = read_latest(&cfg.out)?;
    // The frozen models compute in `dtype`; the trained weights are f32 whatever it is.
    let mut g = Generator::load(&cfg.sd, &cfg.controlnet, &device, cfg.dtype.dtype())?;
    let (mut trainer, first, mut log) = match &resume {
        Some((dir, state)) => {
            (Trainer::resume(&g, dir, cfg.optimizer, state.step)?, state.step, state.log.clone())
        }
        None => (Trainer::new(&g, &cfg.controlnet, cfg.optimizer)?, 0, Vec::new()),
    };
    if let Some((dir, state)) = &resume
        && state.config.lora != cfg.lora
    {
        return Err(Error::invalid_argument(
            "lora",
            format!("{:?}", cfg.lora),
            format!(
                "the run in {} trains LoRA {:?}: resume it with the same",
                dir.display(),
                state.config.lora
            ),
        ));
    }
    if let Some(spec) = cfg.lora {
        trainer.add_lora(&mut g, spec, cfg.seed, resume.as_ref().map(|(d, _)| d.as_path()))?;
    }
    trainer.snr_gamma = cfg.snr_gamma;
    if let Some((_, state)) = &resume
        && state.loss_scale.is_some()
    {
        trainer.loss_scale = state.loss_scale;
    }
    if cfg.dtype == Precision::F32 {
        // The generator runs the trained net itself (in half precision each forward casts it).
        g.use_controlnet(trainer.controlnet.net.clone());
    }
    let pairs = pair_folders(&cfg.pairs)?;
    let params = cfg.params();
    let mut train_ex = Vec::new();
    let mut val_ex = Vec::new();
    for (i, p) in pairs.iter().enumerate() {
        let ex = example(&g, p, &params)?;
        if pairs.len() > 1 && cfg.val_stride > 0 && i % cfg.val_stride == cfg.val_stride - 1 {
            val_ex.push(ex);
        } else {
            train_ex.push(ex);
        }
    }
    progress.started(first, cfg.steps, train_ex.len(), val_ex.len());
    let mut first_val = log.iter().find_map(|l| l.val_loss);
    if first == 0 && !val_ex.is_empty() {
        first_val = Some(trainer.validation_loss(&g, &val_ex, cfg.seed)?);
    }
    let mut last_dir = resume.as_ref().map(|(d, _)| d.clone());
    let mut step = first;
    let mut stopped = false;
    let n = train_ex.len() as u64;
    // The current epoch's order, drawn once per epoch.
    let mut order: (u64, Vec<usize>) = (u64::MAX, Vec::new());
    while step < cfg.steps {
        let ts = Instant::now();
        let mut batch: Vec<&train::Example> = Vec::with_capacity(cfg.accumulate);
        for micro in 0..cfg.accumulate as u64 {
            let pos = step * cfg.accumulate as u64 + micro;
            if order.0 != pos / n {
                order = (pos / n, epoch_order(train_ex.len(), cfg.seed, pos / n));
            }
            batch.push(&train_ex[order.1[(pos % n) as usize]]);
        }
        let lr = cfg.lr_at(step);
        let loss_scale = trainer.loss_scale.map(|l| l.scale);
        let stats = trainer.step(&g, &batch, cfg.seed, step, cfg.clip, lr)?;
        step += 1;
        stopped = stop.load(Ordering::Relaxed) && step < cfg.steps;
        let validate = !val_ex.is_empty()
            && (step == cfg.steps || stopped || (cfg.val_every > 0 && step % cfg.val_every == 0));
        let val_loss = if validate { Some(trainer.validation_loss(&g, &val_ex, cfg.seed)?) } else { None };
        let entry = StepLog {
            step,
            loss: stats.loss,
            lr,
            grad_norm: stats.grad_norm,
            seconds: ts.elapsed().as_secs_f64(),
            val_loss,
            loss_scale,
            skipped: stats.skipped,
        };
        append_log(&cfg.out, &entry)?;
        progress.step(&entry);
        log.push(entry);
        if step == cfg.steps || stopped || (cfg.checkpoint_every > 0 && step % cfg.checkpoint_every == 0) {
            let dir = save_checkpoint(cfg, &trainer, step, &log)?;
            progress.checkpoint(&dir);
            last_dir = Some(dir);
        }
        if stopped {
            break;
        }
    }
    curve::write(&cfg.out.join("loss.png"), &log)?;
    let checkpoint = last_dir.ok_or_else(|| Error::internal("no checkpoint was written"))?;
    Ok(FinetuneReport {
        first_step: first,
        last_step: step,
        stopped_early: stopped,
        checkpoint,
        train_pairs: train_ex.len(),
        val_pairs: val_ex.len(),
        parameters: trainer.parameters(),
        lora_parameters: trainer.lora.as_ref().map(|l| l.parameters()),
        first_val_loss: first_val,
        last_val_loss: log.iter().rev().find_map(|l| l.val_loss),
        seconds: t0.elapsed().as_secs_f64(),
    })
}

fn append_log(out: &Path, entry: &StepLog) -> Result<()> {
    use std::io::Write;
    let path = out.join("log.jsonl");
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&path)
        .map_err(|e| Error::io(&path, &e))?;
    let line = serde_json::to_string(entry).map_err(|e| Error::internal(e.to_string()))?;
    writeln!(f, "{line}").map_err(|e| Error::io(&path, &e))
}

/// `out/step-NNNNNN/` (the ControlNet folder, the optimizer, the state), then `out/latest`;
/// older checkpoints beyond the previous one are removed.
fn save_checkpoint(cfg: &FinetuneConfig, trainer: &Trainer, step: u64, log: &[StepLog]) -> Result<PathBuf> {
    let name = format!("step-{step:06}");
    let dir = cfg.out.join(&name);
    trainer.save(&dir)?;
    let state = State { step, config: cfg.clone(), log: log.to_vec(), loss_scale: trainer.loss_scale };
    let json = serde_json::to_vec_pretty(&state).map_err(|e| Error::internal(e.to_string()))?;
    replace_file_bytes(&dir.join("state.json"), &json)?;
    replace_file_bytes(&cfg.out.join(LATEST), name.as_bytes())?;
    // Keep this checkpoint and the one before it.
    let mut old: Vec<PathBuf> = std::fs::read_dir(&cfg.out)
        .map_err(|e| Error::io(&cfg.out, &e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_dir() && p.file_name().is_some_and(|n| n.to_string_lossy().starts_with("step-")))
        .collect();
    old.sort();
    for p in old.iter().rev().skip(2) {
        let _ = std::fs::remove_dir_all(p);
    }
    Ok(dir)
}

/// The checkpoint `out/latest` names and its state, when there is one.
fn read_latest(out: &Path) -> Result<Option<(PathBuf, State)>> {
    let latest = out.join(LATEST);
    let Ok(name) = std::fs::read_to_string(&latest) else { return Ok(None) };
    let dir = out.join(name.trim());
    let file = dir.join("state.json");
    let text = std::fs::read_to_string(&file).map_err(|e| Error::io(&file, &e))?;
    let state: State = serde_json::from_str(&text).map_err(|e| {
        Error::new(ErrorCode::InvalidArgument, format!("{}: {e}", file.display()))
            .with("file", file.display().to_string())
    })?;
    Ok(Some((dir, state)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn learning_rate_warms_up_then_follows_its_schedule() {
        let mut c: FinetuneConfig = serde_json::from_value(serde_json::json!({
            "sd": "", "controlnet": "", "pairs": [], "out": "", "steps": 10,
            "optimizer": {"lr": 1.0, "beta1": 0.9, "beta2": 0.999, "eps": 1e-8, "weight_decay": 0.0},
            "warmup": 2, "schedule": "constant", "accumulate": 1, "clip": null, "val_every": 0,
            "checkpoint_every": 0, "val_stride": 4, "seed": 0, "device": "cpu", "width": 64, "height": 64,
            "prompt": "", "lora": {"rank": 4, "alpha": 4.0}, "snr_gamma": 5.0
        }))
        .unwrap();
        assert_eq!((c.lr_at(0), c.lr_at(1), c.lr_at(2), c.lr_at(9)), (0.5, 1.0, 1.0, 1.0));
        c.schedule = LrSchedule::Cosine;
        assert!((c.lr_at(2) - 1.0).abs() < 1e-12 && c.lr_at(9) < 0.05 && c.lr_at(6) < c.lr_at(4));
        let o = epoch_order(8, 3, 0);
        let mut s = o.clone();
        s.sort();
        assert_eq!(s, (0..8).collect::<Vec<_>>());
        assert_eq!(o, epoch_order(8, 3, 0));
        assert_ne!(o, epoch_order(8, 3, 1));
    }
}
