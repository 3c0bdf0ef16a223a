//! Fine-tuning Match-ControlNet (the paper's few-shot consistency training, its Eq. 5): the
//! ControlNet trains, everything else is frozen; one example is a coupled canvas of two real
//! colour views (the target), the joint condition canvas of the same two views (the control)
//! and the coupled prompt; the loss is the noise-prediction MSE on the ONE latent of the canvas
//! at a timestep drawn uniformly from the training schedule.
//!
//! The ControlNet is rebuilt over `Var`s (f32 master weights) so candle's autograd sees it; the
//! frozen UNet keeps plain tensors (no gradient is computed for it). The forward runs under
//! [`nn::with_autograd`]: the project's CPU kernels have no backward. The optimizer is AdamW as
//! `torch.optim.AdamW` computes it, written here because candle_nn's keeps its moments private
//! and a resumed run needs them.

use super::adamw_cpu;
use super::config::ControlNetConfig;
use super::controlnet::ControlNet;
use super::lora::{self, LoraSpec};
use super::nn;
use super::noise::SplitMix;
use super::scheduler::add_noise;
use super::unet::UNet;
use super::weight_grads;
use super::weights::{WeightFile, model_err, run_err, save_tensors, weight_file};
use crate::error::{Error, ErrorCode, Result};
use candle_core::{DType, Device, Shape, Tensor, Var};
use candle_nn::VarBuilder;
use candle_nn::var_builder::SimpleBackend;
use gpcr_geometry::files::{replace_file, replace_file_bytes};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Instant;

/// The weight file a checkpoint's ControlNet is written to (diffusers' name).
pub const WEIGHTS: &str = "diffusion_pytorch_model.safetensors";

/// A backend that hands out every tensor of a weight file as a fresh `Var` and remembers it.
struct VarRecorder {
    file: VarBuilder<'static>,
    vars: Arc<Mutex<BTreeMap<String, Var>>>,
}

impl SimpleBackend for VarRecorder {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _h: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let t = self.file.get(s, name)?.to_dtype(dtype)?.to_device(dev)?;
        let v = Var::from_tensor(&t)?;
        let out = v.as_tensor().clone();
        self.vars.lock().map(|mut m| m.insert(name.to_string(), v)).ok();
        Ok(out)
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> candle_core::Result<Tensor> {
        candle_core::bail!("a trainable ControlNet asks for {name} without a shape")
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.file.contains_tensor(name)
    }
}

/// A ControlNet whose weights are `Var`s (f32), by their diffusers names.
pub struct TrainableControlNet {
    pub net: ControlNet,
    vars: BTreeMap<String, Var>,
    config_file: PathBuf,
    config: ControlNetConfig,
}

/// A backend serving each variable cast to a compute precision, the cast recorded: the
/// gradient reaches the f32 variable through it (mixed precision).
struct CastVars {
    vars: BTreeMap<String, Var>,
}

impl SimpleBackend for CastVars {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _h: candle_nn::Init,
        dtype: DType,
        _dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let v = self.vars.get(name).ok_or_else(|| candle_core::Error::Msg(format!("no variable {name}")))?;
        if v.shape() != &s {
            candle_core::bail!("{name}: variable {:?}, the layer needs {:?}", v.dims(), s.dims());
        }
        v.as_tensor().to_dtype(dtype)
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> candle_core::Result<Tensor> {
        candle_core::bail!("a cast ControlNet asks for {name} without a shape")
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.vars.contains_key(name)
    }
}

impl TrainableControlNet {
    /// Load a ControlNet folder for training on `device` (weights as f32 `Var`s).
    pub fn load(dir: &Path, device: &Device) -> Result<TrainableControlNet> {
        let config_file = dir.join("config.json");
        let config = ControlNetConfig::read(&config_file)?;
        let file = WeightFile::open(&weight_file(dir, "ControlNet")?, device, DType::F32)?;
        let vars = Arc::new(Mutex::new(BTreeMap::new()));
        let backend = VarRecorder { file: file.vb.clone(), vars: vars.clone() };
        let vb = VarBuilder::from_backend(Box::new(backend), DType::F32, device.clone());
        let net = ControlNet::new(vb, config)
            .map_err(model_err(format!("{}: loading the ControlNet to train", file.path.display())))?;
        file.check_all_used()?;
        let vars = vars.lock().map(|m| m.clone()).map_err(|_| Error::internal("variables poisoned"))?;
        let config = net.config.clone();
        Ok(TrainableControlNet { net, vars, config_file, config })
    }

    /// The ControlNet computing in `dtype` from the variables' current values: made for each
    /// forward (a cast copy made once would not see the updates). `None` for f32.
    pub fn cast(&self, dtype: DType) -> Result<Option<ControlNet>> {
        if dtype == DType::F32 {
            return Ok(None);
        }
        let device = self.vars.values().next().map_or(Device::Cpu, |v| v.device().clone());
        // The variables are shared handles: cloning the map copies no weights.
        let vb = VarBuilder::from_backend(Box::new(CastVars { vars: self.vars.clone() }), dtype, device);
        ControlNet::new(vb, self.config.clone())
            .map(Some)
            .map_err(run_err("the ControlNet in half precision"))
    }

    pub fn vars(&self) -> &BTreeMap<String, Var> {
        &self.vars
    }

    pub fn parameters(&self) -> usize {
        self.vars.values().map(|v| v.elem_count()).sum()
    }

    /// Write `dir/config.json` and `dir/diffusion_pytorch_model.safetensors` (the layout
    /// `gpcr serve` and `gpcr generate` load), each through a temporary file renamed into place,
    /// so that an interrupted save leaves the previous checkpoint whole.
    pub fn save(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, &e))?;
        let config = std::fs::read(&self.config_file).map_err(|e| Error::io(&self.config_file, &e))?;
        replace_file_bytes(&dir.join("config.json"), &config)?;
        let tensors: std::collections::HashMap<String, Tensor> =
            self.vars.iter().map(|(k, v)| (k.clone(), v.as_tensor().clone())).collect();
        replace_file(&dir.join(WEIGHTS), |tmp| save_tensors(&tensors, tmp))
    }
}

/// One training example, computed once: the coupled canvas's latents, its control image and the
/// prompt's text embedding.
#[derive(Debug, Clone)]
pub struct Example {
    /// `(1, 4, h, w)`: the VAE's posterior mean of the target canvas, times its scaling factor.
    pub latents: Tensor,
    /// `(1, 3, 8h, 8w)` in [0, 1].
    pub condition: Tensor,
    /// `(1, 77, d)`.
    pub context: Tensor,
}

impl super::Generator {
    /// A training example: `canvas` (the two real colour views, source on top) to latents with
    /// the frozen VAE, `condition` (the same size, as [`super::condition_image`] makes it) to the
    /// control tensor, `prompt` through the frozen text encoder.
    pub fn training_example(
        &self,
        canvas: &image::RgbImage,
        condition: &image::RgbImage,
        prompt: &str,
    ) -> Result<Example> {
        if canvas.dimensions() != condition.dimensions() {
            let (w, h) = condition.dimensions();
            return Err(Error::invalid_argument(
                "canvas",
                format!("{}x{}", canvas.width(), canvas.height()),
                format!("must be the control image's size, {w}x{h}"),
            ));
        }
        let pixels = super::coupled::image_to_tensor(canvas, self.device(), DType::F32)?;
        let pixels = ((pixels * 2.0).and_then(|p| p - 1.0)).map_err(run_err("canvas"))?;
        let latents = self
            .vae()
            .encode(&pixels.to_dtype(self.dtype()).map_err(run_err("canvas"))?)
            .map_err(run_err("VAE encode"))?;
        Ok(Example {
            latents: latents.to_dtype(DType::F32).map_err(run_err("latents"))?,
            condition: super::coupled::image_to_tensor(condition, self.device(), DType::F32)?,
            context: self.encode_prompt(prompt)?.to_dtype(DType::F32).map_err(run_err("text"))?,
        })
    }
}

/// The noise-prediction loss of `example` noised to timestep `t` with `noise`: `mse(eps_hat,
/// noise)` through the trainable ControlNet and the frozen UNet, recorded for `backward`.
pub fn loss(
    unet: &UNet,
    controlnet: &TrainableControlNet,
    alphas_cumprod: &[f64],
    example: &Example,
    noise: &Tensor,
    t: usize,
) -> Result<Tensor> {
    // Mixed precision: a half-precision UNet gets the ControlNet computing in its precision too,
    // cast from the f32 variables; the loss is taken in f32.
    let dtype = unet.dtype();
    let cast = controlnet.cast(dtype)?;
    let net = cast.as_ref().unwrap_or(&controlnet.net);
    nn::with_autograd(|| -> candle_core::Result<Tensor> {
        let noisy = add_noise(alphas_cumprod, &example.latents, noise, t)?.to_dtype(dtype)?;
        let (context, condition) = (example.context.to_dtype(dtype)?, example.condition.to_dtype(dtype)?);
        let res = net.forward(&noisy, t as f64, &context, &condition, 1.0)?;
        let eps = unet.forward(&noisy, t as f64, &context, Some(&res))?;
        candle_nn::loss::mse(&eps.to_dtype(DType::F32)?, &noise.to_dtype(DType::F32)?)
    })
    .map_err(run_err("training loss"))
}

/// AdamW's settings (PyTorch's defaults but the learning rate).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AdamWParams {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
}

impl Default for AdamWParams {
    fn default() -> Self {
        AdamWParams { lr: 1e-5, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 1e-2 }
    }
}

/// AdamW as `torch.optim.AdamW` (decoupled weight decay applied first, bias-corrected moments),
/// its moments by variable name so that they can be saved and resumed.
pub struct AdamW {
    pub params: AdamWParams,
    /// Steps taken.
    pub step: u64,
    moments: BTreeMap<String, (Tensor, Tensor)>,
}

impl AdamW {
    pub fn new(params: AdamWParams) -> AdamW {
        AdamW { params, step: 0, moments: BTreeMap::new() }
    }

    /// One update of every variable with a gradient in `grads` (by name), at learning rate `lr`.
    pub fn update(
        &mut self,
        vars: &BTreeMap<String, Var>,
        grads: &BTreeMap<String, Tensor>,
        lr: f64,
    ) -> Result<()> {
        self.update_scaled(vars, grads, lr, 1.0)
    }

    /// [`Optimizer::update`] with every gradient multiplied by `grad_scale` first (clipping's
    /// factor: on the CPU folded into the moments' pass, elsewhere one tensor op).
    pub fn update_scaled(
        &mut self,
        vars: &BTreeMap<String, Var>,
        grads: &BTreeMap<String, Tensor>,
        lr: f64,
        grad_scale: f64,
    ) -> Result<()> {
        self.step += 1;
        let p = self.params;
        let (c1, c2) = (1.0 - p.beta1.powi(self.step as i32), 1.0 - p.beta2.powi(self.step as i32));
        let run = |var: &Var,
                   g: &Tensor,
                   prev: Option<&(Tensor, Tensor)>|
         -> candle_core::Result<(Tensor, Tensor)> {
            let scaled;
            let g = if grad_scale == 1.0 {
                g
            } else {
                scaled = (g * grad_scale)?;
                &scaled
            };
            let (m, v) = match prev {
                Some((m, v)) => (
                    ((m * p.beta1)? + (g * (1.0 - p.beta1))?)?,
                    ((v * p.beta2)? + (g.sqr()? * (1.0 - p.beta2))?)?,
                ),
                None => ((g * (1.0 - p.beta1))?, (g.sqr()? * (1.0 - p.beta2))?),
            };
            let decayed = (var.as_tensor() * (1.0 - lr * p.weight_decay))?;
            let step = ((&m / c1)? / ((&v / c2)?.sqrt()? + p.eps)?)?;
            var.set(&(decayed - (step * lr)?)?)?;
            Ok((m, v))
        };
        // On the CPU in place, one pass a variable (`adamw_cpu`); elsewhere tensor ops.
        let in_place = |var: &Var,
                        g: &Tensor,
                        prev: Option<(Tensor, Tensor)>|
         -> candle_core::Result<(Tensor, Tensor)> {
            let (m, v) = match prev {
                Some(mv) => mv,
                None => (g.zeros_like()?, g.zeros_like()?),
            };
            let k = grad_scale as f32;
            m.inplace_op2(g, &adamw_cpu::Moment { beta: p.beta1, square: false, grad_scale: k })?;
            v.inplace_op2(g, &adamw_cpu::Moment { beta: p.beta2, square: true, grad_scale: k })?;
            let step = adamw_cpu::Step { lr, weight_decay: p.weight_decay, c1, c2, eps: p.eps };
            var.as_tensor().inplace_op3(&m, &v, &step)?;
            Ok((m, v))
        };
        for (name, var) in vars {
            let Some(g) = grads.get(name) else { continue };
            let prev = self.moments.remove(name);
            let fits = adamw_cpu::applies(&[var.as_tensor(), g])
                && prev.as_ref().is_none_or(|(m, v)| adamw_cpu::applies(&[m, v]));
            let mv = if fits { in_place(var, g, prev) } else { run(var, g, prev.as_ref()) };
            let mv = mv.map_err(run_err(format!("AdamW on {name}")))?;
            self.moments.insert(name.clone(), mv);
        }
        Ok(())
    }

    /// Zero moments for every variable that has none yet, before the first forward. The
    /// moments (two copies of the trained weights: 2.9 GB for SD 1.5's ControlNet) would
    /// otherwise be allocated after the first backward, into the heap the freed activations
    /// left, so that the second step's activations no longer fit there and the heap grows
    /// once more (SD 1.5 shapes at a 1024x512 canvas: 0.65 M page faults in that step, 26.7 s
    /// against 22.5 s for the step after it). Starting from zeros is the update's first step
    /// exactly (`beta * 0 + (1 - beta) * g`).
    pub fn reserve(&mut self, vars: &BTreeMap<String, Var>) -> Result<()> {
        for (name, var) in vars {
            if self.moments.contains_key(name) {
                continue;
            }
            let zeros = || var.as_tensor().zeros_like().map_err(run_err(format!("AdamW moments of {name}")));
            let mv = (zeros()?, zeros()?);
            self.moments.insert(name.clone(), mv);
        }
        Ok(())
    }

    /// The moments as tensors named `m.NAME` / `v.NAME`, and the step (resume).
    pub fn state(&self) -> (std::collections::HashMap<String, Tensor>, u64) {
        let mut t = std::collections::HashMap::new();
        for (k, (m, v)) in &self.moments {
            t.insert(format!("m.{k}"), m.clone());
            t.insert(format!("v.{k}"), v.clone());
        }
        (t, self.step)
    }

    /// Restore what [`AdamW::state`] gave.
    pub fn restore(
        &mut self,
        mut tensors: std::collections::HashMap<String, Tensor>,
        step: u64,
    ) -> Result<()> {
        self.step = step;
        self.moments.clear();
        let names: Vec<String> =
            tensors.keys().filter_map(|k| k.strip_prefix("m.").map(str::to_string)).collect();
        for k in names {
            let (Some(m), Some(v)) = (tensors.remove(&format!("m.{k}")), tensors.remove(&format!("v.{k}")))
            else {
                return Err(Error::internal(format!(
                    "optimizer state: {k} has a first moment but no second"
                )));
            };
            self.moments.insert(k, (m, v));
        }
        Ok(())
    }
}

/// Gradients of `loss` for the ControlNet's variables, by name, detached: candle computes a
/// variable's gradient from the forward activations, so the gradient as `backward` returns it
/// still records that graph. Kept (or folded into AdamW's moments, step after step), it held
/// every step's activations alive: 3 GB more each step of SD 1.5 at a 128x64 canvas, until
/// the second step ran out of 24 GB.
pub fn gradients(loss: &Tensor, controlnet: &TrainableControlNet) -> Result<BTreeMap<String, Tensor>> {
    gradients_of(loss, &controlnet.vars)
}

/// [`gradients`] for any set of variables by name.
pub fn gradients_of(loss: &Tensor, vars: &BTreeMap<String, Var>) -> Result<BTreeMap<String, Tensor>> {
    // The project's trained layers hand their weight gradients to `weight_grads` rather than
    // to candle's store; a variable may have both (a weight also used through candle's ops).
    let (store, mut sunk) = weight_grads::collect(|| loss.backward());
    let store = store.map_err(run_err("backward"))?;
    let mut grads = BTreeMap::new();
    for (k, v) in vars {
        let g = match (store.get(v.as_tensor()), sunk.remove(&v.as_tensor().id())) {
            (Some(a), Some(b)) => Some((a.detach() + b).map_err(run_err("gradient"))?),
            (Some(a), None) => Some(a.detach()),
            (None, b) => b,
        };
        if let Some(g) = g {
            grads.insert(k.clone(), g);
        }
    }
    Ok(grads)
}

/// The min-SNR loss weight of timestep `t` (Hang et al. 2023, as diffusers' `--snr_gamma` for
/// epsilon prediction): `min(SNR, gamma) / SNR`, SNR = alpha_bar / (1 - alpha_bar). It damps
/// the low-noise timesteps whose easy targets otherwise dominate the gradient.
pub fn min_snr_weight(alpha_bar: f64, gamma: f64) -> f64 {
    let snr = alpha_bar / (1.0 - alpha_bar).max(f64::MIN_POSITIVE);
    snr.min(gamma) / snr
}

/// LoRA adapters being trained on the UNet's attention, by file key (`lora::key`).
pub struct TrainableLora {
    pub spec: LoraSpec,
    vars: BTreeMap<String, Var>,
}

impl TrainableLora {
    pub fn vars(&self) -> &BTreeMap<String, Var> {
        &self.vars
    }

    pub fn parameters(&self) -> usize {
        self.vars.values().map(|v| v.elem_count()).sum()
    }

    /// Write diffusers' LoRA file into `dir` (atomically).
    pub fn save(&self, dir: &Path) -> Result<()> {
        let tensors = self.vars.iter().map(|(k, v)| (k.clone(), v.as_tensor().clone())).collect();
        lora::save(&tensors, self.spec, &dir.join(lora::LORA_WEIGHTS))
    }
}

/// Scale `grads` so that their global L2 norm is at most `max_norm` (as
/// `torch.nn.utils.clip_grad_norm_`); returns the norm before clipping.
pub fn clip_gradients(grads: &mut BTreeMap<String, Tensor>, max_norm: f64) -> Result<f64> {
    let norm = total_norm(grads)?;
    let k = clip_factor(norm, max_norm);
    if k != 1.0 {
        scale_gradients(grads, k)?;
    }
    Ok(norm)
}

/// What clipping multiplies the gradients by: `max_norm / (norm + 1e-6)` above `max_norm`
/// (`torch.nn.utils.clip_grad_norm_`'s coefficient), else 1.
pub fn clip_factor(norm: f64, max_norm: f64) -> f64 {
    if norm > max_norm && norm > 0.0 { max_norm / (norm + 1e-6) } else { 1.0 }
}

/// The global L2 norm of `grads` (accumulated in f64).
pub fn total_norm(grads: &BTreeMap<String, Tensor>) -> Result<f64> {
    let mut total = 0f64;
    for g in grads.values() {
        let s = if adamw_cpu::applies(&[g]) {
            adamw_cpu::sum_of_squares(g)
        } else {
            g.sqr()
                .and_then(|s| s.sum_all())
                .and_then(|s| s.to_dtype(DType::F64))
                .and_then(|s| s.to_scalar::<f64>())
        };
        total += s.map_err(run_err("gradient norm"))?;
    }
    Ok(total.sqrt())
}

/// Multiply every gradient by `k` (in place on the CPU).
fn scale_gradients(grads: &mut BTreeMap<String, Tensor>, k: f64) -> Result<()> {
    for g in grads.values_mut() {
        if adamw_cpu::applies(&[g]) {
            g.inplace_op1(&adamw_cpu::Scale(k)).map_err(run_err("scaling gradients"))?;
        } else {
            *g = (&*g * k).map_err(run_err("scaling gradients"))?;
        }
    }
    Ok(())
}

/// Seeded draws of one step: a timestep in `[0, train_steps)` and standard normal noise shaped
/// like `latents`, from `(seed, step, example)` alone, so that a resumed run draws the same.
pub fn draw(
    seed: u64,
    step: u64,
    example: usize,
    latents: &Tensor,
    train_steps: usize,
) -> Result<(usize, Tensor)> {
    let key = seed
        ^ step.wrapping_mul(0x9e37_79b9_7f4a_7c15)
        ^ (example as u64).wrapping_mul(0xc2b2_ae3d_27d4_eb4f);
    let mut rng = SplitMix::new(key);
    let t = ((rng.uniform() * train_steps as f64) as usize).min(train_steps - 1);
    let n = latents.elem_count();
    let noise = Tensor::from_vec(rng.normals(n), latents.shape(), &Device::Cpu)
        .and_then(|x| x.to_device(latents.device())?.to_dtype(latents.dtype()))
        .map_err(run_err("noise"))?;
    Ok((t, noise))
}

/// What one optimizer step did.
#[derive(Debug, Clone, Copy)]
pub struct StepStats {
    /// Mean loss over the step's examples.
    pub loss: f64,
    /// Global gradient norm before clipping (after unscaling).
    pub grad_norm: f64,
    /// The update was skipped: the scaled f16 gradient overflowed ([`LossScale`]).
    pub skipped: bool,
    /// Wall seconds of the step's phases (for `gpcr bench finetune`).
    pub seconds: StepSeconds,
}

/// Where a training step's time went, in wall seconds.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StepSeconds {
    /// The ControlNet and UNet forward and the loss, all examples.
    pub forward: f64,
    /// Backward, all examples (and the gradients' accumulation).
    pub backward: f64,
    /// Unscaling, the norm, clipping and AdamW.
    pub optimizer: f64,
}

/// Dynamic loss scaling for f16 compute, `torch.cuda.amp.GradScaler`'s rule: the loss is
/// multiplied by `scale` before backward so that small gradients survive f16's range, the f32
/// gradients are divided by it after; a step whose gradient overflowed is skipped and the scale
/// halved; after [`LossScale::GROWTH_INTERVAL`] good steps in a row it doubles. bf16 has f32's
/// range and needs none.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LossScale {
    pub scale: f64,
    /// Good steps since the scale last changed.
    pub good_steps: u64,
}

impl LossScale {
    pub const INITIAL: f64 = 65536.0;
    pub const GROWTH_INTERVAL: u64 = 2000;

    /// The scaler a compute precision needs: f16 only.
    pub fn for_dtype(dtype: DType) -> Option<LossScale> {
        (dtype == DType::F16).then_some(LossScale { scale: Self::INITIAL, good_steps: 0 })
    }

    fn after_step(&mut self, overflowed: bool) {
        if overflowed {
            self.scale *= 0.5;
            self.good_steps = 0;
        } else {
            self.good_steps += 1;
            if self.good_steps == Self::GROWTH_INTERVAL {
                self.scale *= 2.0;
                self.good_steps = 0;
            }
        }
    }
}

/// The ControlNet being trained, its optimizer and the schedule's `alphas_cumprod`: everything a
/// training loop needs besides its data and its policy (which the engine's use case holds).
pub struct Trainer {
    pub controlnet: TrainableControlNet,
    /// Adapters on the UNet trained beside the ControlNet ([`Trainer::add_lora`]).
    pub lora: Option<TrainableLora>,
    pub optimizer: AdamW,
    /// Min-SNR weighting of the loss's gradient ([`min_snr_weight`]); none: plain MSE.
    pub snr_gamma: Option<f64>,
    /// Loss scaling when the models compute in f16 (set from the generator's precision).
    pub loss_scale: Option<LossScale>,
    alphas_cumprod: Vec<f64>,
}

/// The optimizer's file inside a checkpoint folder.
pub const OPTIMIZER: &str = "optimizer.safetensors";

impl Trainer {
    /// Start from a ControlNet folder.
    pub fn new(g: &super::Generator, controlnet: &Path, params: AdamWParams) -> Result<Trainer> {
        Ok(Trainer {
            controlnet: TrainableControlNet::load(controlnet, g.device())?,
            lora: None,
            optimizer: AdamW::new(params),
            snr_gamma: None,
            loss_scale: LossScale::for_dtype(g.dtype()),
            alphas_cumprod: super::scheduler::alphas_cumprod(g.schedule()),
        })
    }

    /// Train LoRA adapters on the UNet's attention too: `g`'s UNet is rebuilt with them (its
    /// layers share the adapters' variables). New adapters start at zero effect; `start` (a
    /// checkpoint folder or LoRA file) continues trained ones.
    pub fn add_lora(
        &mut self,
        g: &mut super::Generator,
        spec: LoraSpec,
        seed: u64,
        start: Option<&Path>,
    ) -> Result<()> {
        let start = start.map(lora::LoraWeights::read).transpose()?;
        let adapters = lora::Adapters::Train { spec, seed, start: start.as_ref() };
        let unet_dir = g.info.sd_dir.join("unet");
        let adapted = lora::build_unet(&unet_dir, g.device(), g.dtype(), adapters)?;
        g.use_unet(adapted.unet);
        self.lora = Some(TrainableLora { spec, vars: adapted.vars });
        Ok(())
    }

    /// Every variable trained, by name (the ControlNet's and the adapters').
    pub fn vars(&self) -> BTreeMap<String, Var> {
        let mut all = self.controlnet.vars.clone();
        if let Some(l) = &self.lora {
            all.extend(l.vars.iter().map(|(k, v)| (k.clone(), v.clone())));
        }
        all
    }

    pub fn parameters(&self) -> usize {
        self.controlnet.parameters() + self.lora.as_ref().map_or(0, TrainableLora::parameters)
    }

    /// Resume from a checkpoint folder written by [`Trainer::save`], `step` steps in.
    pub fn resume(
        g: &super::Generator,
        checkpoint: &Path,
        params: AdamWParams,
        step: u64,
    ) -> Result<Trainer> {
        let mut t = Trainer::new(g, checkpoint, params)?;
        let file = checkpoint.join(OPTIMIZER);
        let tensors = candle_core::safetensors::load(&file, g.device()).map_err(|e| {
            let shown = file.display().to_string();
            Error::new(ErrorCode::ModelUnavailable, format!("{shown}: cannot read the optimizer state: {e}"))
                .with("file", shown)
        })?;
        t.optimizer.restore(tensors, step)?;
        Ok(t)
    }

    /// One optimizer step over `examples` (their gradients averaged), each `(example, index in
    /// the step)` drawing its noise and timestep from `(seed, step, index)`; gradients clipped to
    /// `clip`, learning rate `lr`.
    pub fn step(
        &mut self,
        g: &super::Generator,
        examples: &[&Example],
        seed: u64,
        step: u64,
        clip: Option<f64>,
        lr: f64,
    ) -> Result<StepStats> {
        let n = examples.len().max(1) as f64;
        let vars = self.vars();
        self.optimizer.reserve(&vars)?;
        let mut total: BTreeMap<String, Tensor> = BTreeMap::new();
        let mut loss_sum = 0.0;
        let mut seconds = StepSeconds::default();
        for (i, ex) in examples.iter().enumerate() {
            let (t, noise) = draw(seed, step, i, &ex.latents, self.alphas_cumprod.len())?;
            let clock = Instant::now();
            let l = loss(g.unet(), &self.controlnet, &self.alphas_cumprod, ex, &noise, t)?;
            seconds.forward += clock.elapsed().as_secs_f64();
            // The reported loss stays the plain MSE (comparable with the validation loss and
            // across settings); the weight scales what it teaches.
            loss_sum += scalar(&l)?;
            let w = self.snr_gamma.map_or(1.0, |gamma| min_snr_weight(self.alphas_cumprod[t], gamma));
            let s = self.loss_scale.map_or(1.0, |l| l.scale);
            let clock = Instant::now();
            let grads = gradients_of(&(l * (w * s / n)).map_err(run_err("loss"))?, &vars)?;
            for (k, v) in grads {
                let sum = match total.remove(&k) {
                    Some(a) => (a + v).map_err(run_err("gradient accumulation"))?,
                    None => v,
                };
                total.insert(k, sum);
            }
            seconds.backward += clock.elapsed().as_secs_f64();
        }
        let clock = Instant::now();
        let loss = loss_sum / n;
        if let Some(scaler) = self.loss_scale.as_mut() {
            scale_gradients(&mut total, 1.0 / scaler.scale)?;
            let overflowed = !total_norm(&total)?.is_finite();
            scaler.after_step(overflowed);
            if overflowed {
                seconds.optimizer = clock.elapsed().as_secs_f64();
                return Ok(StepStats { loss, grad_norm: f64::INFINITY, skipped: true, seconds });
            }
        }
        let grad_norm = total_norm(&total)?;
        let factor = clip_factor(grad_norm, clip.unwrap_or(f64::INFINITY));
        self.optimizer.update_scaled(&vars, &total, lr, factor)?;
        seconds.optimizer = clock.elapsed().as_secs_f64();
        Ok(StepStats { loss, grad_norm, skipped: false, seconds })
    }

    /// Mean loss over `examples` with draws that do not depend on the step (comparable from
    /// one validation to the next).
    pub fn validation_loss(&self, g: &super::Generator, examples: &[Example], seed: u64) -> Result<f64> {
        let mut sum = 0.0;
        for (i, ex) in examples.iter().enumerate() {
            let (t, noise) = draw(seed ^ 0x7a1, u64::MAX, i, &ex.latents, self.alphas_cumprod.len())?;
            sum += scalar(&loss(g.unet(), &self.controlnet, &self.alphas_cumprod, ex, &noise, t)?)?;
        }
        Ok(sum / examples.len().max(1) as f64)
    }

    /// The ControlNet folder, the adapters' LoRA file (when training them) and the optimizer's
    /// state, each file written atomically.
    pub fn save(&self, dir: &Path) -> Result<()> {
        self.controlnet.save(dir)?;
        if let Some(l) = &self.lora {
            l.save(dir)?;
        }
        let (tensors, _) = self.optimizer.state();
        replace_file(&dir.join(OPTIMIZER), |tmp| save_tensors(&tensors, tmp))
    }
}

fn scalar(t: &Tensor) -> Result<f64> {
    t.to_dtype(DType::F64).and_then(|t| t.to_scalar::<f64>()).map_err(run_err("loss value"))
}
