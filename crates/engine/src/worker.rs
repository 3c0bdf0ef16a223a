//! The worker thread: runs batches of jobs, reports progress, isolates panics.
//!
//! A batch first generates, in lockstep, the image pairs of every job that asked for
//! generation (one ControlNet + UNet call per denoising step for all of them: the batcher only
//! groups jobs whose generation settings agree), then registers each job in turn.

use super::generation::{PairConditions, conditions};
use super::job::{GenerationReport, JobId, JobInput, JobOutput, JobStatus, Progress};
use super::preview::{encode_png, render_preview};
use super::store::JobStore;
use super::{Capabilities, Telemetry};
use crate::error::{Error, ErrorCode, Result};
use crate::features::register::register_fused;
use crate::features::{FeatureModels, GeneratedViews};
use crate::generate::Callbacks;
use crate::register::Transform;
use crate::register::pipeline::{Observer, Stage};
use std::collections::BTreeMap;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::Receiver;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Instant, SystemTime};

/// Progress steps of a geometric registration: the pipeline's stages, then rendering.
pub const TOTAL_STEPS: usize = Stage::ALL.len();

/// What running one job means: [`run_job`] in production; tests substitute their own.
pub type Runner = fn(&JobInput, Option<Generated>, &dyn Observer, &Models) -> Result<JobOutput>;

/// What the worker owns: the capabilities report and the loaded models.
pub struct Models {
    pub capabilities: Capabilities,
    pub features: FeatureModels,
}

/// One job's share of a batch's generation.
pub struct Generated {
    pub views: GeneratedViews,
    /// PNG images: condition, source, target, canvas.
    pub images: Vec<(String, Vec<u8>)>,
    pub seed: u64,
    pub batch_size: usize,
    pub seconds: f64,
}

pub struct WorkerContext {
    pub runner: Runner,
    pub store: Arc<JobStore>,
    pub batches: Receiver<Vec<JobId>>,
    pub idle: Arc<AtomicBool>,
    pub telemetry: Arc<dyn Telemetry>,
    pub avg_job_us: Arc<AtomicU64>,
    pub running: Arc<AtomicU64>,
    pub models: Models,
}

pub fn spawn(ctx: WorkerContext) -> JoinHandle<()> {
    std::thread::Builder::new()
        .name("gpcr-worker".into())
        .spawn(move || {
            while let Ok(batch) = ctx.batches.recv() {
                ctx.idle.store(false, Ordering::Release);
                let mut generated = generate_batch(&ctx, &batch);
                for id in batch {
                    let pre =
                        generated.iter().position(|(g, _)| *g == id).map(|i| generated.swap_remove(i).1);
                    run_one(&ctx, &id, pre);
                }
                ctx.idle.store(true, Ordering::Release);
            }
        })
        .expect("spawn worker thread")
}

/// Progress and cancellation of one job, as the pipeline sees them.
struct JobObserver<'a> {
    store: &'a JobStore,
    id: &'a str,
    cancel: Arc<AtomicBool>,
    telemetry: &'a dyn Telemetry,
    last: Mutex<(String, Instant)>,
}

impl JobObserver<'_> {
    fn enter(&self, name: &str, step: usize) {
        let mut last = self.last.lock().unwrap_or_else(|p| p.into_inner());
        self.telemetry.stage_seconds(&last.0, last.1.elapsed().as_secs_f64());
        *last = (name.to_string(), Instant::now());
        self.store.set_progress(
            self.id,
            Progress {
                stage: name.to_string(),
                step,
                total: TOTAL_STEPS,
                percent: 100.0 * step as f64 / TOTAL_STEPS as f64,
                queue_position: None,
            },
        );
    }
}

impl Observer for JobObserver<'_> {
    fn stage(&self, stage: Stage) {
        let step = Stage::ALL.iter().position(|s| *s == stage).unwrap_or(0);
        let name =
            serde_json::to_value(stage).ok().and_then(|v| v.as_str().map(String::from)).unwrap_or_default();
        self.enter(&name, step);
    }
    fn canceled(&self) -> bool {
        self.cancel.load(Ordering::Acquire)
    }
}

fn run_one(ctx: &WorkerContext, id: &str, pre: Option<Result<Generated>>) {
    let Ok((input, cancel, status)) = ctx.store.read(id, |r| (r.input.clone(), r.cancel.clone(), r.status))
    else {
        return; // evicted meanwhile
    };
    // Jobs that generated in this batch are running already; the others must still be queued.
    let expected = if pre.is_some() { JobStatus::Running } else { JobStatus::Queued };
    if status != expected {
        return; // canceled while waiting in a formed batch
    }
    if cancel.load(Ordering::Acquire) {
        if pre.is_some() {
            let _ = ctx.store.update(id, |r| super::mark_canceled(r, "canceled while generating"));
            ctx.telemetry.job_finished(JobStatus::Canceled);
        }
        return;
    }
    let Some(input) = input else { return };
    let pre = match pre {
        Some(Err(e)) => {
            let status = ctx
                .store
                .update(id, |r| {
                    if e.code == ErrorCode::Canceled {
                        super::mark_canceled(r, "canceled while generating");
                    } else {
                        r.finished = Some(SystemTime::now());
                        r.status = JobStatus::Failed;
                        r.error = Some(e);
                        r.progress.stage = "failed".into();
                    }
                    r.status
                })
                .unwrap_or(JobStatus::Failed);
            ctx.telemetry.job_finished(status);
            return;
        }
        Some(Ok(g)) => Some(g),
        None => None,
    };
    let _ = ctx.store.update(id, |r| {
        r.status = JobStatus::Running;
        r.started.get_or_insert_with(SystemTime::now);
    });
    ctx.running.fetch_add(1, Ordering::AcqRel);
    let t0 = Instant::now();
    let obs = JobObserver {
        store: &ctx.store,
        id,
        cancel: cancel.clone(),
        telemetry: ctx.telemetry.as_ref(),
        last: Mutex::new(("queued".into(), Instant::now())),
    };
    // A panic in one job fails that job; the worker and the server live on.
    let outcome = catch_unwind(AssertUnwindSafe(|| (ctx.runner)(&input, pre, &obs, &ctx.models)))
        .unwrap_or_else(|panic| {
            Err(Error::internal(format!("the registration worker panicked: {}", panic_message(&*panic))))
        });
    obs.enter("done", TOTAL_STEPS);
    let elapsed = t0.elapsed();
    // Moving average over about ten jobs, for Retry-After.
    let prev = ctx.avg_job_us.load(Ordering::Relaxed) as f64;
    ctx.avg_job_us.store((0.9 * prev + 0.1 * elapsed.as_micros() as f64) as u64, Ordering::Relaxed);
    let status = ctx
        .store
        .update(id, |r| {
            r.finished = Some(SystemTime::now());
            match outcome {
                Ok(out) => {
                    r.status = JobStatus::Succeeded;
                    r.output = Some(Arc::new(out));
                }
                Err(e) if e.code == ErrorCode::Canceled => {
                    super::mark_canceled(r, "canceled while running");
                }
                Err(e) => {
                    r.status = JobStatus::Failed;
                    r.error = Some(e);
                }
            }
            r.progress.stage = r.status.as_str().into();
            r.status
        })
        .unwrap_or(JobStatus::Failed);
    ctx.running.fetch_sub(1, Ordering::AcqRel);
    ctx.telemetry.job_finished(status);
}

fn panic_message(panic: &(dyn std::any::Any + Send)) -> String {
    panic
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| panic.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".into())
}

/// Generate the image pairs of the batch's generation jobs in lockstep. Every job taking part
/// is marked running with a per-step progress; a job whose clouds cannot be rendered fails
/// alone; the run stops early only when every job in it was canceled.
fn generate_batch(ctx: &WorkerContext, ids: &[JobId]) -> Vec<(JobId, Result<Generated>)> {
    let Some(generator) = ctx.models.features.sd.clone() else { return Vec::new() };
    // Take the jobs that still want generation, atomically against cancels and shutdown.
    let mut jobs = Vec::new();
    for id in ids {
        let Ok(Some((input, cancel))) = ctx.store.update(id, |r| {
            let wants = r.status == JobStatus::Queued
                && !r.cancel.load(Ordering::Acquire)
                && r.input.as_ref().is_some_and(|i| i.generation.enabled);
            wants.then(|| {
                r.status = JobStatus::Running;
                r.started = Some(SystemTime::now());
                (r.input.clone(), r.cancel.clone())
            })
        }) else {
            continue;
        };
        let Some(input) = input else { continue };
        jobs.push((id.clone(), input, cancel));
    }
    if jobs.is_empty() {
        return Vec::new();
    }
    let mut out: Vec<(JobId, Result<Generated>)> = Vec::new();
    // The batcher groups jobs by these settings: the first one's are everyone's.
    let params = jobs[0].1.generation.params.clone();
    let progress = |step: usize, total: usize| Progress {
        stage: "generating".into(),
        step,
        total,
        percent: 100.0 * step as f64 / total.max(1) as f64,
        queue_position: None,
    };
    for (id, _, _) in &jobs {
        ctx.store.set_progress(id, progress(0, params.steps));
    }
    ctx.running.fetch_add(jobs.len() as u64, Ordering::AcqRel);
    // Depth renders and control images, per job (a job that cannot be rendered fails alone).
    let mut ready: Vec<(JobId, PairConditions, u64, Arc<AtomicBool>)> = Vec::new();
    for (id, input, cancel) in jobs {
        match conditions(&input.source.cloud, &input.target.cloud, &params) {
            Ok(c) => ready.push((id, c, input.params.seed, cancel)),
            Err(e) => out.push((id, Err(e))),
        }
    }
    let t0 = Instant::now();
    let last = Mutex::new(Instant::now());
    let stop = AtomicBool::new(false);
    // Only the Sync parts of the context go into the step callback.
    let (store, telemetry) = (&*ctx.store, &*ctx.telemetry);
    let on_step = |step: usize, total: usize| {
        let mut l = last.lock().unwrap_or_else(|p| p.into_inner());
        telemetry.diffusion_step(l.elapsed().as_secs_f64());
        *l = Instant::now();
        for (id, _, _, _) in &ready {
            store.set_progress(id, progress(step, total));
        }
        if ready.iter().all(|(_, _, _, c)| c.load(Ordering::Acquire)) {
            stop.store(true, Ordering::Release);
        }
    };
    let requests: Vec<_> = ready.iter().map(|(_, c, seed, _)| c.request(*seed)).collect();
    let callbacks = Callbacks { on_step: &on_step, cancel: &stop };
    let result = if requests.is_empty() {
        Ok(Vec::new())
    } else {
        catch_unwind(AssertUnwindSafe(|| generator.generate(&params, &requests, &callbacks))).unwrap_or_else(
            |panic| Err(Error::internal(format!("the generator panicked: {}", panic_message(&*panic)))),
        )
    };
    ctx.telemetry.stage_seconds("generating", t0.elapsed().as_secs_f64());
    let seconds = t0.elapsed().as_secs_f64();
    let batch_size = ready.len();
    match result {
        Ok(pairs) => {
            for ((id, c, seed, _), pair) in ready.into_iter().zip(pairs) {
                let images = vec![
                    ("condition".to_string(), encode_png(&pair.condition)),
                    ("source".to_string(), encode_png(&pair.source)),
                    ("target".to_string(), encode_png(&pair.target)),
                    ("canvas".to_string(), encode_png(&pair.canvas)),
                ];
                out.push((id, Ok(Generated { views: c.views(&pair), images, seed, batch_size, seconds })));
            }
        }
        Err(e) => out.extend(ready.into_iter().map(|(id, _, _, _)| (id, Err(e.clone())))),
    }
    ctx.running.fetch_sub(out.len() as u64, Ordering::AcqRel);
    out
}

pub fn run_job(
    input: &JobInput,
    generated: Option<Generated>,
    obs: &dyn Observer,
    models: &Models,
) -> Result<JobOutput> {
    let caps = &models.capabilities;
    let mut generation = GenerationReport {
        requested: input.generation.enabled,
        ran: generated.is_some(),
        reason: if generated.is_none() && (input.generation.enabled || !caps.generation) {
            caps.generation_reason.clone()
        } else {
            None
        },
        seed: None,
        batch_size: None,
        seconds: None,
    };
    let mut inputs = input.colour.clone();
    inputs.models = models.features.clone();
    let mut images = BTreeMap::new();
    if let Some(g) = generated {
        generation.seed = Some(g.seed);
        generation.batch_size = Some(g.batch_size);
        generation.seconds = Some(g.seconds);
        for (name, png) in g.images {
            images.insert(name, Arc::new(png));
        }
        inputs.generated = Some(g.views);
    }
    // Uploaded colour when both views carry it, else the generated pair, else geometry only;
    // the result's `fusion` report says which and why.
    let result =
        register_fused(&input.source.cloud, &input.target.cloud, &inputs, &input.params, &input.fusion, obs)?;
    obs.stage(Stage::Rendering);
    let t = Transform::from_fn(|i, j| result.transform[i][j]);
    images.insert(
        "preview".to_string(),
        Arc::new(render_preview(&input.source.cloud, &input.target.cloud, &t)),
    );
    Ok(JobOutput { result, images, generation })
}
