//! The worker thread: runs batches of jobs, reports progress, isolates panics.

use super::job::{GenerationReport, JobId, JobInput, JobOutput, JobStatus, Progress};
use super::preview::render_preview;
use super::store::JobStore;
use super::{Capabilities, Telemetry};
use crate::error::{Error, ErrorCode, Result};
use crate::features::register::register_fused;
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
pub type Runner = fn(&JobInput, &dyn Observer, &Capabilities) -> Result<JobOutput>;

pub struct WorkerContext {
    pub runner: Runner,
    pub store: Arc<JobStore>,
    pub batches: Receiver<Vec<JobId>>,
    pub idle: Arc<AtomicBool>,
    pub telemetry: Arc<dyn Telemetry>,
    pub avg_job_us: Arc<AtomicU64>,
    pub running: Arc<AtomicU64>,
    pub capabilities: Capabilities,
}

pub fn spawn(ctx: WorkerContext) -> JoinHandle<()> {
    std::thread::Builder::new()
        .name("gpcr-worker".into())
        .spawn(move || {
            while let Ok(batch) = ctx.batches.recv() {
                ctx.idle.store(false, Ordering::Release);
                for id in batch {
                    run_one(&ctx, &id);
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

fn run_one(ctx: &WorkerContext, id: &str) {
    let Ok((input, cancel, status)) = ctx.store.read(id, |r| (r.input.clone(), r.cancel.clone(), r.status))
    else {
        return; // evicted meanwhile
    };
    if status != JobStatus::Queued || cancel.load(Ordering::Acquire) {
        return; // canceled while waiting in a formed batch
    }
    let Some(input) = input else { return };
    let _ = ctx.store.update(id, |r| {
        r.status = JobStatus::Running;
        r.started = Some(SystemTime::now());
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
    let outcome = catch_unwind(AssertUnwindSafe(|| (ctx.runner)(&input, &obs, &ctx.capabilities)))
        .unwrap_or_else(|panic| {
            let msg = panic
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".into());
            Err(Error::internal(format!("the registration worker panicked: {msg}")))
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

pub fn run_job(input: &JobInput, obs: &dyn Observer, caps: &Capabilities) -> Result<JobOutput> {
    let generation = GenerationReport {
        requested: input.generation.enabled,
        ran: false,
        reason: if input.generation.enabled || !caps.generation {
            caps.generation_reason.clone()
        } else {
            None
        },
    };
    // Colour-aided when the uploads carry colour (per-point or images), else geometric; the
    // result's `fusion` report says which and why.
    let result = register_fused(
        &input.source.cloud,
        &input.target.cloud,
        &input.colour,
        &input.params,
        &input.fusion,
        obs,
    )?;
    obs.stage(Stage::Rendering);
    let t = Transform::from_fn(|i, j| result.transform[i][j]);
    let mut images = BTreeMap::new();
    images.insert(
        "preview".to_string(),
        Arc::new(render_preview(&input.source.cloud, &input.target.cloud, &t)),
    );
    Ok(JobOutput { result, images, generation })
}
