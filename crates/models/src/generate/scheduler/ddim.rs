//! diffusers `DDIMScheduler.step` with eta = 0 (deterministic).

use super::{Sampler, alphas_cumprod, spaced_timesteps};
use crate::generate::config::SchedulerConfig;
use candle_core::Tensor;

pub struct Ddim {
    ac: Vec<f64>,
    final_ac: f64,
    timesteps: Vec<usize>,
    stride: usize,
    v_prediction: bool,
    clip: Option<f64>,
    index: usize,
}

impl Ddim {
    pub fn new(c: &SchedulerConfig, steps: usize) -> Self {
        let ac = alphas_cumprod(c);
        let final_ac = if c.set_alpha_to_one { 1.0 } else { ac[0] };
        let spacing = c.timestep_spacing.as_deref().unwrap_or("leading");
        Ddim {
            timesteps: spaced_timesteps(spacing, c.num_train_timesteps, steps, c.steps_offset, false),
            // diffusers steps back by train/steps whatever the spacing.
            stride: c.num_train_timesteps / steps,
            ac,
            final_ac,
            v_prediction: c.prediction_type == "v_prediction",
            clip: c.clip_sample.then_some(c.clip_sample_range),
            index: 0,
        }
    }
}

impl Sampler for Ddim {
    fn timesteps(&self) -> &[usize] {
        &self.timesteps
    }

    fn step(&mut self, out: &Tensor, x: &Tensor) -> candle_core::Result<Tensor> {
        let i = self.index;
        self.index += 1;
        self.step_at(i, out, x)
    }
}

impl Ddim {
    /// The update at step `index` of the schedule (no state: DDIM is one-step).
    pub fn step_at(&self, index: usize, out: &Tensor, x: &Tensor) -> candle_core::Result<Tensor> {
        let t = self.timesteps[index.min(self.timesteps.len() - 1)];
        let a = self.ac[t];
        let a_prev = if t >= self.stride { self.ac[t - self.stride] } else { self.final_ac };
        let (sa, sb) = (a.sqrt(), (1.0 - a).sqrt());
        let (x0, eps) = if self.v_prediction {
            ((x * sa)? - (out * sb)?, (out * sa)? + (x * sb)?)
        } else {
            (((x - (out * sb)?)? / sa), Ok(out.clone()))
        };
        let (mut x0, eps) = (x0?, eps?);
        if let Some(r) = self.clip {
            x0 = x0.clamp(-r, r)?;
        }
        (x0 * a_prev.sqrt())? + (eps * (1.0 - a_prev).sqrt())?
    }
}
