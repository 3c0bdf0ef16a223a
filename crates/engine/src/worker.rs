//! The worker thread: runs batches of jobs through the registrar, reports progress, isolates
//! panics. A batch first generates, in lockstep, the image pairs of every job whose plan
//! generates (the batcher only groups jobs of one batch key), then registers each job in turn.

use super::Telemetry;
use super::job::{JobId, JobOutput, JobRecord, JobStage, JobStatus, Progress};
use super::registrar::{Generated, Outcome, Plan, Registrar};
use super::store::{JobStore, mark_canceled};
use crate::error::{Error, ErrorCode, Result};
use crate::generate::Callbacks;
use crate::register::pipeline::{Observer, Stage};
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::Receiver;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Instant, SystemTime};

/// Progress steps of a registration: the pipeline's stages, rendering included.
pub const TOTAL_STEPS: usize = Stage::ALL.len();

/// What running one job means: [`Registrar::run`] in production; tests substitute their own.
pub type Runner = fn(&Registrar, &Plan, Option<Generated>, &dyn Observer) -> Result<Outcome>;

pub fn run_plan(r: &Registrar, plan: &Plan, g: Option<Generated>, obs: &dyn Observer) -> Result<Outcome> {
    r.run(plan, g, obs)
}

pub struct WorkerContext {
    pub runner: Runner,
    pub registrar: Arc<Registrar>,
    pub store: Arc<JobStore>,
    pub batches: Receiver<Vec<JobId>>,
    pub idle: Arc<AtomicBool>,
    pub telemetry: Arc<dyn Telemetry>,
    pub avg_job_us: Arc<AtomicU64>,
    pub running: Arc<AtomicU64>,
}

pub fn spawn(ctx: WorkerContext) -> std::io::Result<JoinHandle<()>> {
    std::thread::Builder::new().name("gpcr-worker".into()).spawn(move || {
        while let Ok(batch) = ctx.batches.recv() {
            ctx.idle.store(false, Ordering::Release);
            let mut generated = generate_batch(&ctx, &batch);
            for id in batch {
                let pre = generated.iter().position(|(g, _)| *g == id).map(|i| generated.swap_remove(i).1);
                run_one(&ctx, &id, pre);
            }
            ctx.idle.store(true, Ordering::Release);
        }
    })
}

/// Progress and cancellation of one job, as the pipeline sees them.
struct JobObserver<'a> {
    store: &'a JobStore,
    id: &'a str,
    cancel: Arc<AtomicBool>,
    telemetry: &'a dyn Telemetry,
    last: Mutex<(JobStage, Instant)>,
}

impl JobObserver<'_> {
    fn enter(&self, stage: JobStage, step: usize) {
        let mut last = self.last.lock().unwrap_or_else(|p| p.into_inner());
        self.telemetry.stage_seconds(last.0, last.1.elapsed().as_secs_f64());
        *last = (stage, Instant::now());
        self.store.set_progress(self.id, Progress::at(stage, step, TOTAL_STEPS));
    }
}

impl Observer for JobObserver<'_> {
    fn stage(&self, stage: Stage) {
        let step = Stage::ALL.iter().position(|s| *s == stage).unwrap_or(0);
        self.enter(stage.into(), step);
    }
    fn canceled(&self) -> bool {
        self.cancel.load(Ordering::Acquire)
    }
}

/// Record a failure (or a cancel surfacing as an error) and count it.
fn fail(ctx: &WorkerContext, id: &str, e: Error, while_: &str) {
    let status = ctx
        .store
        .update(id, |r| {
            if e.code == ErrorCode::Canceled {
                mark_canceled(r, &format!("canceled while {while_}"));
            } else {
                r.finished = Some(SystemTime::now());
                r.status = JobStatus::Failed;
                r.error = Some(e);
                r.progress.stage = JobStage::Failed;
            }
            r.status
        })
        .unwrap_or(JobStatus::Failed);
    ctx.telemetry.job_finished(status);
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
            fail(ctx, id, Error::new(ErrorCode::Canceled, "canceled"), "generating");
        }
        return;
    }
    let Some(plan) = input else { return };
    let pre = match pre {
        Some(Err(e)) => return fail(ctx, id, e, "generating"),
        Some(Ok(g)) => Some(g),
        None => None,
    };
    // A job evicted meanwhile has nobody left to tell: the update's "not found" is ignored.
    ctx.store
        .update(id, |r| {
            r.status = JobStatus::Running;
            r.started.get_or_insert_with(SystemTime::now);
        })
        .ok();
    ctx.running.fetch_add(1, Ordering::AcqRel);
    let t0 = Instant::now();
    let obs = JobObserver {
        store: &ctx.store,
        id,
        cancel: cancel.clone(),
        telemetry: ctx.telemetry.as_ref(),
        last: Mutex::new((JobStage::Queued, Instant::now())),
    };
    // A panic in one job fails that job; the worker and the server live on.
    let outcome = catch_unwind(AssertUnwindSafe(|| (ctx.runner)(&ctx.registrar, &plan, pre, &obs)))
        .unwrap_or_else(|panic| {
            Err(Error::internal(format!("the registration worker panicked: {}", panic_message(&*panic))))
        });
    obs.enter(JobStage::Done, TOTAL_STEPS);
    // Moving average over about ten jobs, for Retry-After.
    let prev = ctx.avg_job_us.load(Ordering::Relaxed) as f64;
    ctx.avg_job_us.store((0.9 * prev + 0.1 * t0.elapsed().as_micros() as f64) as u64, Ordering::Relaxed);
    match outcome {
        Ok(out) => {
            let output = JobOutput { result: out.result, images: out.images, generation: out.generation };
            ctx.store
                .update(id, |r| {
                    r.finished = Some(SystemTime::now());
                    r.status = JobStatus::Succeeded;
                    r.output = Some(Arc::new(output));
                    r.progress.stage = JobStage::Succeeded;
                })
                .ok();
            ctx.telemetry.job_finished(JobStatus::Succeeded);
        }
        Err(e) => fail(ctx, id, e, "running"),
    }
    ctx.running.fetch_sub(1, Ordering::AcqRel);
}

fn panic_message(panic: &(dyn std::any::Any + Send)) -> String {
    panic
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| panic.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".into())
}

/// Take the batch's jobs whose plans still generate (atomically against cancels and shutdown),
/// mark them running and generate their pairs in lockstep. A job whose clouds cannot be
/// rendered fails alone; the run stops early only when every job in it was canceled.
fn generate_batch(ctx: &WorkerContext, ids: &[JobId]) -> Vec<(JobId, Result<Generated>)> {
    let take = |r: &mut JobRecord| {
        let wants = r.status == JobStatus::Queued
            && !r.cancel.load(Ordering::Acquire)
            && r.input.as_ref().is_some_and(|i| i.generation.run);
        wants.then(|| {
            r.status = JobStatus::Running;
            r.started = Some(SystemTime::now());
            (r.input.clone(), r.cancel.clone())
        })
    };
    let jobs: Vec<(JobId, Arc<Plan>, Arc<AtomicBool>)> = ids
        .iter()
        .filter_map(|id| match ctx.store.update(id, take) {
            Ok(Some((Some(plan), cancel))) => Some((id.clone(), plan, cancel)),
            _ => None,
        })
        .collect();
    if jobs.is_empty() {
        return Vec::new();
    }
    let steps = jobs[0].1.generation.params.steps;
    let progress = |step: usize, total: usize| Progress::at(JobStage::Generating, step, total);
    for (id, _, _) in &jobs {
        ctx.store.set_progress(id, progress(0, steps));
    }
    ctx.running.fetch_add(jobs.len() as u64, Ordering::AcqRel);
    let t0 = Instant::now();
    let last = Mutex::new(Instant::now());
    let stop = AtomicBool::new(false);
    let (store, telemetry) = (&*ctx.store, &*ctx.telemetry);
    let on_step = |step: usize, total: usize| {
        let mut l = last.lock().unwrap_or_else(|p| p.into_inner());
        telemetry.diffusion_step(l.elapsed().as_secs_f64());
        *l = Instant::now();
        for (id, _, _) in &jobs {
            store.set_progress(id, progress(step, total));
        }
        if jobs.iter().all(|(_, _, c)| c.load(Ordering::Acquire)) {
            stop.store(true, Ordering::Release);
        }
    };
    let plans: Vec<&Plan> = jobs.iter().map(|(_, p, _)| p.as_ref()).collect();
    let callbacks = Callbacks { on_step: &on_step, cancel: &stop };
    let results = catch_unwind(AssertUnwindSafe(|| ctx.registrar.generate(&plans, &callbacks)))
        .unwrap_or_else(|panic| {
            let e = Error::internal(format!("the generator panicked: {}", panic_message(&*panic)));
            plans.iter().map(|_| Err(e.clone())).collect()
        });
    ctx.telemetry.stage_seconds(JobStage::Generating, t0.elapsed().as_secs_f64());
    ctx.running.fetch_sub(jobs.len() as u64, Ordering::AcqRel);
    jobs.iter().map(|(id, _, _)| id.clone()).zip(results).collect()
}
