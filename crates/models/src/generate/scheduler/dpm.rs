//! diffusers `DPMSolverMultistepScheduler` with its defaults: `dpmsolver++`, order 2, midpoint,
//! `lower_order_final`, final sigma 0 (the last step returns the data prediction).

use super::{Sampler, alphas_cumprod, spaced_timesteps};
use crate::generate::config::SchedulerConfig;
use candle_core::Tensor;

pub struct DpmSolverPp {
    timesteps: Vec<usize>,
    /// sigma = sqrt((1 - a) / a) per visited timestep, then 0.
    sigmas: Vec<f64>,
    v_prediction: bool,
    prev_x0: Option<Tensor>,
    index: usize,
}

impl DpmSolverPp {
    pub fn new(c: &SchedulerConfig, steps: usize) -> Self {
        let ac = alphas_cumprod(c);
        let spacing = c.timestep_spacing.as_deref().unwrap_or("linspace");
        let timesteps = spaced_timesteps(spacing, c.num_train_timesteps, steps, c.steps_offset, true);
        let mut sigmas: Vec<f64> = timesteps.iter().map(|&t| ((1.0 - ac[t]) / ac[t]).sqrt()).collect();
        sigmas.push(0.0);
        DpmSolverPp {
            timesteps,
            sigmas,
            v_prediction: c.prediction_type == "v_prediction",
            prev_x0: None,
            index: 0,
        }
    }
}

/// (alpha_t, sigma_t, lambda_t) of a sigma; lambda is +inf at sigma 0.
fn coeffs(sigma: f64) -> (f64, f64, f64) {
    let alpha = 1.0 / (sigma * sigma + 1.0).sqrt();
    let s = sigma * alpha;
    (alpha, s, alpha.ln() - s.ln())
}

impl Sampler for DpmSolverPp {
    fn timesteps(&self) -> &[usize] {
        &self.timesteps
    }

    fn step(&mut self, out: &Tensor, x: &Tensor) -> candle_core::Result<Tensor> {
        let n = self.timesteps.len();
        let i = self.index.min(n - 1);
        self.index += 1;
        let (alpha_s0, sigma_s0, lambda_s0) = coeffs(self.sigmas[i]);
        let (alpha_t, sigma_t, lambda_t) = coeffs(self.sigmas[i + 1]);
        // Data prediction from the model output.
        let x0 = if self.v_prediction {
            ((x * alpha_s0)? - (out * sigma_s0)?)?
        } else {
            ((x - (out * sigma_s0)?)? / alpha_s0)?
        };
        let h = lambda_t - lambda_s0;
        let e = (-h).exp() - 1.0; // -1 at the final (sigma 0) step
        // diffusers' `lower_order_final` (and final sigma 0): the last step is first order.
        let first_order = i == n - 1 || self.prev_x0.is_none();
        let ratio = if sigma_s0 > 0.0 { sigma_t / sigma_s0 } else { 0.0 };
        let next = match (&self.prev_x0, first_order) {
            (Some(m1), false) => {
                let (_, _, lambda_s1) = coeffs(self.sigmas[i - 1]);
                let r0 = (lambda_s0 - lambda_s1) / h;
                // D1 = (m0 - m1) / r0; x_t = ratio x - alpha_t e (D0 + D1 / 2)
                let d1 = ((&x0 - m1)? / r0)?;
                ((x * ratio)? - ((&x0 + (d1 * 0.5)?)? * (alpha_t * e))?)?
            }
            _ => ((x * ratio)? - (&x0 * (alpha_t * e))?)?,
        };
        self.prev_x0 = Some(x0);
        Ok(next)
    }
}
