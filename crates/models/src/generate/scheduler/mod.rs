//! Samplers: DDIM (eta 0) and DPM-Solver++ (2nd-order multistep), both matching diffusers'
//! `DDIMScheduler` / `DPMSolverMultistepScheduler` step for step on the same
//! `scheduler_config.json` (betas, offsets, prediction type).

mod ddim;
mod dpm;

pub use ddim::Ddim;
pub use dpm::DpmSolverPp;

use super::config::SchedulerConfig;
use crate::error::{Error, Result};
use candle_core::Tensor;
use serde::{Deserialize, Serialize};

/// Which sampler to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
pub enum SamplerKind {
    /// DDIM, deterministic (eta = 0): the paper's sampler.
    #[default]
    #[serde(rename = "ddim")]
    Ddim,
    /// DPM-Solver++ (2M): similar quality in fewer steps (10-20).
    #[serde(
        rename = "dpm-solver++",
        alias = "dpm",
        alias = "dpm++",
        alias = "dpmpp",
        alias = "dpm-solver-pp"
    )]
    DpmSolverPp,
}

gpcr_geometry::choice_names!(SamplerKind => "scheduler");

/// One sampling run: the timesteps to visit and the update after each model call.
pub trait Sampler: Send {
    /// Timesteps in visiting order (descending), one UNet call each.
    fn timesteps(&self) -> &[usize];
    /// The next sample from the model output at the current timestep; advances one step.
    fn step(&mut self, model_output: &Tensor, sample: &Tensor) -> candle_core::Result<Tensor>;
}

/// Build a sampler for `steps` steps.
pub fn sampler(kind: SamplerKind, config: &SchedulerConfig, steps: usize) -> Result<Box<dyn Sampler>> {
    if steps == 0 || steps > config.num_train_timesteps {
        return Err(Error::invalid_argument(
            "steps",
            steps,
            format!("must be between 1 and {} (the model's training timesteps)", config.num_train_timesteps),
        ));
    }
    let s: Box<dyn Sampler> = match kind {
        SamplerKind::Ddim => Box::new(Ddim::new(config, steps)),
        SamplerKind::DpmSolverPp => Box::new(DpmSolverPp::new(config, steps)),
    };
    // "leading" spacing adds `steps_offset` to multiples of train/steps: with (nearly) as many
    // steps as training timesteps the first one falls off the schedule (diffusers fails there
    // with an IndexError). Refuse that with the limit instead.
    if let Some(&t) = s.timesteps().iter().find(|&&t| t >= config.num_train_timesteps) {
        return Err(Error::invalid_argument(
            "steps",
            steps,
            format!(
                "timestep {t} falls outside the model's {} training timesteps with this scheduler's \
                 steps_offset {}: use fewer steps",
                config.num_train_timesteps, config.steps_offset
            ),
        ));
    }
    Ok(s)
}

/// `alphas_cumprod` of the training schedule, computed in f32 as diffusers does in PyTorch
/// (the f32 rounding of the cumulative product is part of what the model was trained with).
pub fn alphas_cumprod(c: &SchedulerConfig) -> Vec<f64> {
    let n = c.num_train_timesteps;
    let linspace = |a: f64, b: f64| -> Vec<f32> {
        (0..n).map(|i| (a + (b - a) * i as f64 / (n - 1) as f64) as f32).collect()
    };
    let betas: Vec<f32> = if let Some(t) = &c.trained_betas {
        t.iter().map(|&b| b as f32).collect()
    } else {
        match c.beta_schedule.as_str() {
            "scaled_linear" => {
                linspace(c.beta_start.sqrt(), c.beta_end.sqrt()).into_iter().map(|b| b * b).collect()
            }
            "squaredcos_cap_v2" => {
                let bar = |t: f64| ((t + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2).cos().powi(2);
                (0..n)
                    .map(|i| {
                        (1.0 - bar((i + 1) as f64 / n as f64) / bar(i as f64 / n as f64)).min(0.999) as f32
                    })
                    .collect()
            }
            _ => linspace(c.beta_start, c.beta_end),
        }
    };
    let mut acc = 1f32;
    betas
        .iter()
        .map(|b| {
            acc *= 1.0 - b;
            acc as f64
        })
        .collect()
}

/// Timestep spacings of diffusers (Table 2 of "Common Diffusion Noise Schedules and Sample
/// Steps are Flawed"), descending.
pub(crate) fn spaced_timesteps(
    spacing: &str,
    train: usize,
    steps: usize,
    offset: usize,
    dpm: bool,
) -> Vec<usize> {
    match spacing {
        "linspace" => {
            // numpy linspace + round (half to even); DPM drops the final 0 of steps+1 points.
            let pts = if dpm { steps + 1 } else { steps };
            let v: Vec<usize> = (0..pts)
                .map(|i| ((train - 1) as f64 * i as f64 / (pts - 1).max(1) as f64).round_ties_even() as usize)
                .collect();
            let mut v: Vec<usize> = v.into_iter().rev().collect();
            if dpm {
                v.pop();
            }
            v
        }
        "trailing" => {
            let ratio = train as f64 / steps as f64;
            (0..steps)
                .map(|i| ((train as f64 - i as f64 * ratio).round_ties_even() as usize).saturating_sub(1))
                .collect()
        }
        _ => {
            // "leading": multiples of the step ratio plus the offset.
            let (ratio, pts) = if dpm { (train / (steps + 1), steps + 1) } else { (train / steps, steps) };
            let mut v: Vec<usize> = (0..pts).map(|i| i * ratio + offset).rev().collect();
            if dpm {
                v.pop();
            }
            v
        }
    }
}

/// Noise `x0` to timestep `t`: `sqrt(a_t) x0 + sqrt(1 - a_t) noise` (diffusers `add_noise`).
pub fn add_noise(
    alphas_cumprod: &[f64],
    x0: &Tensor,
    noise: &Tensor,
    t: usize,
) -> candle_core::Result<Tensor> {
    let a = alphas_cumprod[t.min(alphas_cumprod.len() - 1)];
    (x0 * a.sqrt())? + (noise * (1.0 - a).sqrt())?
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn step_counts_whose_schedule_leaves_the_training_range_are_refused() {
        let c = SchedulerConfig::sd15();
        for kind in [SamplerKind::Ddim, SamplerKind::DpmSolverPp] {
            assert!(sampler(kind, &c, 999).is_ok());
            assert!(sampler(kind, &c, 0).is_err());
        }
        // Leading spacing with offset 1: 1000 steps would start at timestep 1000.
        let e = sampler(SamplerKind::Ddim, &c, 1000).err().expect("refused");
        assert!(e.message.contains("steps_offset 1"), "{}", e.message);
    }

    #[test]
    fn timesteps_match_diffusers() {
        // Values printed by diffusers 0.43 for SD 1.5's config.
        assert_eq!(spaced_timesteps("leading", 1000, 4, 1, false), vec![751, 501, 251, 1]);
        assert_eq!(spaced_timesteps("linspace", 1000, 4, 1, true), vec![999, 749, 500, 250]);
        assert_eq!(spaced_timesteps("linspace", 1000, 4, 0, false), vec![999, 666, 333, 0]);
        assert_eq!(spaced_timesteps("trailing", 1000, 4, 0, false), vec![999, 749, 499, 249]);
        let ac = alphas_cumprod(&SchedulerConfig::sd15());
        assert!((ac[0] - 0.99915).abs() < 1e-6 && (ac[999] - 0.0046).abs() < 1e-4, "{} {}", ac[0], ac[999]);
    }
}
