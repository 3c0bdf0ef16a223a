//! The running service: one worker thread that owns the models and runs jobs, fed by a batcher
//! thread that forms batches from the bounded queue one ahead of it; an evictor thread drops
//! old results. Geometry runs on the rayon pool, never on the async runtime's threads. The
//! server submits plans, reads copies of job records, cancels and shuts down; nothing else.

use crate::error::{Error, ErrorCode, Result};
use crate::job::{BatchId, JobId, JobRecord, JobStage, JobStatus, Progress};
use crate::models::{Capabilities, LoadedModels, ModelConfig};
use crate::queue::{JobQueue, PushError};
use crate::registrar::{BatchKey, Plan, Registrar};
use crate::request::{Request, RequestDefaults};
use crate::store::{JobStore, mark_canceled};
use crate::worker;
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant, SystemTime};
use tokio::sync::watch;

/// What the engine reports to whoever keeps metrics (the server's Prometheus registry).
pub trait Telemetry: Send + Sync {
    fn job_finished(&self, _status: JobStatus) {}
    fn stage_seconds(&self, _stage: JobStage, _seconds: f64) {}
    fn batch_formed(&self, _pairs: usize) {}
    fn diffusion_step(&self, _seconds: f64) {}
}

/// No metrics (CLI, tests).
pub struct NoTelemetry;
impl Telemetry for NoTelemetry {}

#[derive(Debug, Clone)]
pub struct EngineConfig {
    pub queue_capacity: usize,
    pub batch_max_pairs: usize,
    pub batch_window: Duration,
    pub result_ttl: Duration,
    pub memory_budget_bytes: usize,
    pub models: ModelConfig,
    pub defaults: RequestDefaults,
}

pub struct Engine {
    store: Arc<JobStore>,
    queue: Arc<JobQueue<BatchKey>>,
    registrar: Arc<Registrar>,
    accepting: AtomicBool,
    /// Exponential moving average of seconds per job, in microseconds (for Retry-After).
    avg_job_us: Arc<AtomicU64>,
    threads: Mutex<Vec<JoinHandle<()>>>,
    running: Arc<AtomicU64>,
}

fn spawn_failed(what: &str, e: std::io::Error) -> Error {
    Error::internal(format!("cannot start the {what} thread: {e}"))
}

impl Engine {
    /// Load the configured models and start the threads; fails only when configured weights
    /// cannot be loaded.
    pub fn start(cfg: EngineConfig, telemetry: Arc<dyn Telemetry>) -> Result<Arc<Engine>> {
        Self::start_with_runner(cfg, telemetry, worker::run_plan)
    }

    pub(crate) fn start_with_runner(
        cfg: EngineConfig,
        telemetry: Arc<dyn Telemetry>,
        runner: worker::Runner,
    ) -> Result<Arc<Engine>> {
        let models = LoadedModels::load(&cfg.models)?;
        let registrar = Arc::new(Registrar::new(models, cfg.defaults.clone()));
        let store = Arc::new(JobStore::new(cfg.result_ttl, cfg.memory_budget_bytes));
        let queue = Arc::new(JobQueue::new(cfg.queue_capacity));
        let avg_job_us = Arc::new(AtomicU64::new(500_000));
        let running = Arc::new(AtomicU64::new(0));
        let idle = Arc::new(AtomicBool::new(true));
        // Rendezvous channel: the batcher holds exactly one formed batch while the worker runs.
        let (tx, rx) = std::sync::mpsc::sync_channel::<Vec<JobId>>(0);
        let batcher = {
            let (queue, idle, telemetry) = (queue.clone(), idle.clone(), telemetry.clone());
            let (max, window) = (cfg.batch_max_pairs, cfg.batch_window);
            std::thread::Builder::new()
                .name("gpcr-batcher".into())
                .spawn(move || {
                    loop {
                        let w = if idle.load(Ordering::Acquire) { window } else { Duration::ZERO };
                        let Some(batch) = queue.next_batch(max, w) else { break };
                        telemetry.batch_formed(batch.len());
                        if tx.send(batch).is_err() {
                            break;
                        }
                    }
                })
                .map_err(|e| spawn_failed("batcher", e))?
        };
        let worker = worker::spawn(worker::WorkerContext {
            runner,
            registrar: registrar.clone(),
            store: store.clone(),
            batches: rx,
            idle,
            telemetry,
            avg_job_us: avg_job_us.clone(),
            running: running.clone(),
        })
        .map_err(|e| spawn_failed("worker", e))?;
        let engine = Arc::new(Engine {
            store,
            queue,
            registrar,
            accepting: AtomicBool::new(true),
            avg_job_us,
            threads: Mutex::new(vec![batcher, worker]),
            running,
        });
        // Eviction of expired and over-budget results, off the request path.
        let weak = Arc::downgrade(&engine);
        std::thread::Builder::new()
            .name("gpcr-evictor".into())
            .spawn(move || {
                while let Some(e) = weak.upgrade() {
                    e.store.evict(SystemTime::now());
                    drop(e);
                    std::thread::sleep(Duration::from_secs(1));
                }
            })
            .map_err(|e| spawn_failed("evictor", e))?;
        Ok(engine)
    }

    pub fn capabilities(&self) -> &Capabilities {
        self.registrar.capabilities()
    }

    /// Check and decide a request (see [`Registrar::plan`]): refused requests never queue.
    pub fn plan(&self, request: Request) -> Result<Plan> {
        self.registrar.plan(request)
    }

    pub fn accepting(&self) -> bool {
        self.accepting.load(Ordering::Acquire)
    }

    pub fn queue_depth(&self) -> usize {
        self.queue.len()
    }

    pub fn queue_capacity(&self) -> usize {
        self.queue.capacity
    }

    pub fn running_jobs(&self) -> u64 {
        self.running.load(Ordering::Acquire)
    }

    /// Seconds a refused client should wait: the queue ahead at the recent pace.
    pub fn retry_after_secs(&self) -> u64 {
        let per_job = self.avg_job_us.load(Ordering::Relaxed) as f64 / 1e6;
        ((self.queue.len() as f64 + 1.0) * per_job).ceil().clamp(1.0, 3600.0) as u64
    }

    /// Queue planned jobs, all or nothing; several at once (`as_batch`) form a batch for
    /// `GET /v1/batches/{id}`. A refused submission leaves nothing behind and touches no other job.
    pub fn submit(&self, plans: Vec<Plan>, as_batch: bool) -> Result<(Vec<JobId>, Option<BatchId>)> {
        if !self.accepting() {
            return Err(Error::new(
                ErrorCode::ShuttingDown,
                "the server is shutting down and takes no new jobs",
            ));
        }
        let now = SystemTime::now();
        let batch = as_batch.then(|| uuid::Uuid::new_v4().to_string());
        let mut records = Vec::with_capacity(plans.len());
        let mut queued = Vec::with_capacity(plans.len());
        for plan in plans {
            let id = uuid::Uuid::new_v4().to_string();
            queued.push((id.clone(), plan.batch_key()));
            records.push(JobRecord {
                id,
                batch: batch.clone(),
                status: JobStatus::Queued,
                progress: Progress::at(JobStage::Queued, 0, worker::TOTAL_STEPS),
                created: now,
                started: None,
                finished: None,
                input: Some(Arc::new(plan)),
                output: None,
                error: None,
                cancel: Arc::new(AtomicBool::new(false)),
                version: 0,
            });
        }
        let ids: Vec<JobId> = queued.iter().map(|(id, _)| id.clone()).collect();
        // In the store first, so the worker finds every job it is handed.
        self.store.insert_all(records, batch.clone());
        match self.queue.push_all(queued) {
            Ok(()) => Ok((ids, batch)),
            Err(e) => {
                self.store.withdraw(&ids, batch.as_deref());
                Err(match e {
                    PushError::Full { len } => Error::new(
                        ErrorCode::QueueFull,
                        format!(
                            "the job queue is full ({len} of {} waiting); retry later",
                            self.queue.capacity
                        ),
                    )
                    .with("retry_after_s", self.retry_after_secs())
                    .with("queue_depth", len),
                    PushError::Closed => Error::new(ErrorCode::ShuttingDown, "the server is shutting down"),
                })
            }
        }
    }

    /// A copy of a job's record (404 unknown, 410 evicted), to build views from.
    pub fn job(&self, id: &str) -> Result<JobRecord> {
        self.store.get(id)
    }

    /// A job's status alone, for loops that only wait for it to end.
    pub fn status(&self, id: &str) -> Result<JobStatus> {
        self.store.read(id, |r| r.status)
    }

    /// A batch's jobs in submission order.
    pub fn batch(&self, id: &str) -> Result<Vec<JobId>> {
        self.store.batch(id)
    }

    /// A receiver that wakes on every change of the job.
    pub fn subscribe(&self, id: &str) -> Result<watch::Receiver<u64>> {
        self.store.subscribe(id)
    }

    /// Jobs ahead of `id` while it waits.
    pub fn queue_position(&self, id: &str) -> Option<usize> {
        self.queue.position(id)
    }

    pub fn jobs_by_status(&self) -> HashMap<JobStatus, usize> {
        self.store.count_by_status()
    }

    /// Bytes held by kept jobs, approximately.
    pub fn results_bytes(&self) -> usize {
        self.store.bytes()
    }

    /// Cancel: a queued job leaves the queue at once, a running one stops at its next step.
    /// Finished jobs are left as they are. Returns the status after the call.
    pub fn cancel(&self, id: &str, reason: &str) -> Result<JobStatus> {
        let (status, flag) = self.store.read(id, |r| (r.status, r.cancel.clone()))?;
        if status.is_terminal() {
            return Ok(status);
        }
        flag.store(true, Ordering::Release);
        if self.queue.remove(id) || status == JobStatus::Queued {
            self.store.update(id, |r| mark_canceled(r, reason))?;
            return Ok(JobStatus::Canceled);
        }
        Ok(status)
    }

    /// Stop taking jobs, cancel the queued ones, give running ones `grace` to finish, then
    /// ask them to stop.
    pub fn shutdown(&self, grace: Duration) {
        self.accepting.store(false, Ordering::Release);
        self.queue.close();
        // Queued jobs, including a batch already formed but not started, are canceled now.
        self.store.cancel_where(|r| r.status == JobStatus::Queued, "server shutting down");
        let deadline = Instant::now() + grace;
        while self.running.load(Ordering::Acquire) > 0 && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(20));
        }
        // Anything still running (or formed into a batch but not started) is asked to stop.
        self.store.cancel_where(|r| !r.status.is_terminal(), "server shutting down before the job finished");
        let threads: Vec<JoinHandle<()>> =
            std::mem::take(&mut *self.threads.lock().unwrap_or_else(|p| p.into_inner()));
        for t in threads {
            if t.join().is_err() {
                tracing::error!("an engine thread panicked before shutdown");
            }
        }
    }
}

#[cfg(test)]
#[path = "service_tests.rs"]
mod tests;
