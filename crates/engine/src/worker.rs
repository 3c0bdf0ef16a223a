//! The worker thread: runs batches of jobs through the registrar, reports progress, isolates
//! panics. A batch first generates, in lockstep, the image pairs of every job whose plan
//! generates (batches only group jobs of one batch key), then registers each job in turn.
//! Where the jobs come from and where their progress and products go is the job book's
//! business ([`JobBook`]: the in-memory store, or the shared Redis store): the running is the
//! same for both.

use super::Telemetry;
use super::job::{JobId, JobOutput, JobStage, JobStatus, Progress};
use super::registrar::{Generated, Outcome, Plan, Registrar};
use crate::error::{Error, ErrorCode, Result};
use crate::generate::Callbacks;
use crate::register::pipeline::{Observer, Stage};
use crate::request::ImageName;
use std::collections::BTreeMap;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Instant;

/// Progress steps of a registration: the pipeline's stages, rendering included.
pub const TOTAL_STEPS: usize = Stage::ALL.len();

/// What running one job means: [`Registrar::run`] in production; tests substitute their own.
pub type Runner = fn(&Registrar, &Plan, Option<Generated>, &dyn Observer) -> Result<Outcome>;

pub fn run_plan(r: &Registrar, plan: &Plan, g: Option<Generated>, obs: &dyn Observer) -> Result<Outcome> {
    r.run(plan, g, obs)
}

/// A job handed to the worker: its plan (or why none could be made) and its cancel flag.
pub struct Claimed {
    pub id: JobId,
    pub plan: Result<Arc<Plan>>,
    pub cancel: Arc<AtomicBool>,
}

/// How a job ended.
pub enum Ending {
    Succeeded(Box<JobOutput>, BTreeMap<ImageName, Arc<Vec<u8>>>),
    Failed(Error),
    /// Canceled while running, with where it was.
    Canceled(String),
}

/// Where jobs come from and where their news goes.
pub trait JobBook: Send + Sync {
    /// The next batch, blocking while there is none; `None` once the book is closed.
    fn next_batch(&self) -> Option<Vec<Claimed>>;
    /// The job starts running now; false when it must be skipped (canceled, gone, taken over).
    fn begin(&self, id: &str) -> bool;
    fn progress(&self, id: &str, progress: Progress);
    /// Record how the job ended; returns the status it has now.
    fn end(&self, id: &str, ending: Ending, seconds: f64) -> JobStatus;
    /// The job is no longer held by this worker (ended, skipped or failed to plan).
    fn release(&self, _id: &str) {}
}

pub struct WorkerContext {
    pub runner: Runner,
    pub registrar: Arc<Registrar>,
    pub book: Arc<dyn JobBook>,
    pub idle: Arc<AtomicBool>,
    pub telemetry: Arc<dyn Telemetry>,
    pub running: Arc<AtomicU64>,
}

pub fn spawn(ctx: WorkerContext) -> std::io::Result<JoinHandle<()>> {
    std::thread::Builder::new().name("gpcr-worker".into()).spawn(move || {
        while let Some(batch) = ctx.book.next_batch() {
            ctx.idle.store(false, Ordering::Release);
            ctx.telemetry.batch_formed(batch.len());
            run_batch(&ctx, batch);
            ctx.idle.store(true, Ordering::Release);
        }
    })
}

fn run_batch(ctx: &WorkerContext, batch: Vec<Claimed>) {
    let mut ready = Vec::with_capacity(batch.len());
    for c in batch {
        match c.plan {
            Ok(plan) => ready.push((c.id, plan, c.cancel)),
            Err(e) => {
                // A plan that cannot be made again (a worker without the models the api
                // replica advertised, a corrupt input) fails its job alone.
                if ctx.book.begin(&c.id) {
                    finish(ctx, &c.id, Ending::Failed(e), 0.0);
                }
                ctx.book.release(&c.id);
            }
        }
    }
    let mut generated = generate_batch(ctx, &ready);
    for (id, plan, cancel) in &ready {
        let pre = generated.iter().position(|(g, _)| g == id).map(|i| generated.swap_remove(i).1);
        run_one(ctx, id, plan, cancel, pre);
        ctx.book.release(id);
    }
}

/// Progress and cancellation of one job, as the pipeline sees them.
struct JobObserver<'a> {
    book: &'a dyn JobBook,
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
        self.book.progress(self.id, Progress::at(stage, step, TOTAL_STEPS));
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

/// Record the end and count it.
fn finish(ctx: &WorkerContext, id: &str, ending: Ending, seconds: f64) {
    let status = ctx.book.end(id, ending, seconds);
    ctx.telemetry.job_finished(status);
}

/// A failure, or a cancel surfacing as an error.
fn failed(e: Error, while_: &str) -> Ending {
    if e.code == ErrorCode::Canceled {
        Ending::Canceled(format!("canceled while {while_}"))
    } else {
        Ending::Failed(e)
    }
}

fn run_one(
    ctx: &WorkerContext,
    id: &str,
    plan: &Plan,
    cancel: &Arc<AtomicBool>,
    pre: Option<Result<Generated>>,
) {
    // Jobs that generated in this batch began already; the others begin now.
    if pre.is_none() && !ctx.book.begin(id) {
        return; // canceled while waiting in a formed batch
    }
    let t0 = Instant::now();
    if cancel.load(Ordering::Acquire) {
        return finish(ctx, id, Ending::Canceled("canceled before it ran".into()), 0.0);
    }
    let pre = match pre {
        Some(Err(e)) => return finish(ctx, id, failed(e, "generating"), t0.elapsed().as_secs_f64()),
        Some(Ok(g)) => Some(g),
        None => None,
    };
    ctx.running.fetch_add(1, Ordering::AcqRel);
    let obs = JobObserver {
        book: ctx.book.as_ref(),
        id,
        cancel: cancel.clone(),
        telemetry: ctx.telemetry.as_ref(),
        last: Mutex::new((JobStage::Queued, Instant::now())),
    };
    // A panic in one job fails that job; the worker and the server live on.
    let outcome = catch_unwind(AssertUnwindSafe(|| (ctx.runner)(&ctx.registrar, plan, pre, &obs)))
        .unwrap_or_else(|panic| {
            Err(Error::internal(format!("the registration worker panicked: {}", panic_message(&*panic))))
        });
    obs.enter(JobStage::Done, TOTAL_STEPS);
    let ending = match outcome {
        Ok(out) => Ending::Succeeded(
            Box::new(JobOutput {
                result: out.result,
                images: out.images.keys().copied().collect(),
                generation: out.generation,
            }),
            out.images,
        ),
        Err(e) => failed(e, "running"),
    };
    finish(ctx, id, ending, t0.elapsed().as_secs_f64());
    ctx.running.fetch_sub(1, Ordering::AcqRel);
}

fn panic_message(panic: &(dyn std::any::Any + Send)) -> String {
    panic
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| panic.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".into())
}

/// Begin the batch's jobs whose plans generate (the book refuses canceled ones) and generate
/// their pairs in lockstep. A job whose clouds cannot be rendered fails alone; the run stops
/// early only when every job in it was canceled.
fn generate_batch(
    ctx: &WorkerContext,
    ready: &[(JobId, Arc<Plan>, Arc<AtomicBool>)],
) -> Vec<(JobId, Result<Generated>)> {
    let jobs: Vec<&(JobId, Arc<Plan>, Arc<AtomicBool>)> = ready
        .iter()
        .filter(|(id, plan, cancel)| {
            plan.generation.run && !cancel.load(Ordering::Acquire) && ctx.book.begin(id)
        })
        .collect();
    if jobs.is_empty() {
        return Vec::new();
    }
    let steps = jobs[0].1.generation.params.steps;
    let progress = |step: usize, total: usize| Progress::at(JobStage::Generating, step, total);
    for (id, _, _) in &jobs {
        ctx.book.progress(id, progress(0, steps));
    }
    ctx.running.fetch_add(jobs.len() as u64, Ordering::AcqRel);
    let t0 = Instant::now();
    let last = Mutex::new(Instant::now());
    let stop = AtomicBool::new(false);
    let (book, telemetry) = (&*ctx.book, &*ctx.telemetry);
    let on_step = |step: usize, total: usize| {
        let mut l = last.lock().unwrap_or_else(|p| p.into_inner());
        telemetry.diffusion_step(l.elapsed().as_secs_f64());
        *l = Instant::now();
        for (id, _, _) in &jobs {
            book.progress(id, progress(step, total));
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
