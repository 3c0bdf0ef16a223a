//! The running service. Jobs live in one of two stores: this process's memory (a bounded queue,
//! a batcher thread that forms batches one ahead of the worker, an evictor) or a Redis shared by
//! every replica (queue, records, products and notifications there; see [`crate::shared_store`]).
//! Either way one worker thread owns the models and runs jobs through the same
//! [`crate::worker`] loop; geometry runs on the rayon pool, never on the async runtime's threads.
//! The server submits plans, reads copies of job records, cancels and shuts down; nothing else.

use crate::access::JobAccess;
use crate::access::memory::MemoryJobs;
use crate::access::shared::SharedJobs;
use crate::cloud::PointCloud;
use crate::config::Role;
use crate::error::{Error, ErrorCode, Result};
use crate::job::{BatchId, JobId, JobRecord, JobStage, JobStatus};
use crate::models::{Capabilities, LoadedModels, ModelConfig};
use crate::queue::JobQueue;
use crate::registrar::{Plan, Registrar};
use crate::request::{ImageName, Request, RequestDefaults};
use crate::shared_store::worker::SharedBook;
use crate::shared_store::{SharedStore, SharedStoreConfig};
use crate::store::{JobStore, MemoryBook};
use crate::worker;
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, RwLock};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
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

/// Which store holds the jobs.
#[derive(Debug, Clone)]
pub enum StoreConfig {
    /// This process's memory, within a budget (the oldest finished jobs go first).
    Memory { budget_bytes: usize },
    /// A Redis shared by the replicas.
    Shared { url: String, key_prefix: String, visibility_timeout: Duration, max_attempts: u32 },
}

#[derive(Debug, Clone)]
pub struct EngineConfig {
    pub queue_capacity: usize,
    pub batch_max_pairs: usize,
    pub batch_window: Duration,
    pub result_ttl: Duration,
    pub store: StoreConfig,
    pub role: Role,
    /// This replica's name (in its workers' claims).
    pub replica: String,
    pub models: ModelConfig,
    pub defaults: RequestDefaults,
}

pub struct Engine {
    /// The store behind the engine, in memory or shared.
    jobs: Box<dyn JobAccess>,
    /// Replaced when an api replica learns what its workers can do.
    registrar: RwLock<Arc<Registrar>>,
    accepting: AtomicBool,
    threads: Mutex<Vec<JoinHandle<()>>>,
    running: Arc<AtomicU64>,
}

fn spawn_failed(what: &str, e: std::io::Error) -> Error {
    Error::internal(format!("cannot start the {what} thread: {e}"))
}

impl Engine {
    /// Load the configured models (unless this replica only answers) and start the threads;
    /// fails when configured weights cannot be loaded or the store URL is unusable. A Redis
    /// that is down at start is not a failure: the engine reports it and recovers by itself.
    pub fn start(cfg: EngineConfig, telemetry: Arc<dyn Telemetry>) -> Result<Arc<Engine>> {
        Self::start_with_runner(cfg, telemetry, worker::run_plan)
    }

    /// Start with another job runner than [`worker::run_plan`]: for tests of the failure paths
    /// (a runner that panics on some jobs), over the library or over HTTP.
    pub fn start_with_runner(
        cfg: EngineConfig,
        telemetry: Arc<dyn Telemetry>,
        runner: worker::Runner,
    ) -> Result<Arc<Engine>> {
        // An api replica loads no weights: it plans with what its workers advertise, and with
        // this until one does.
        let before_workers = if cfg.role.runs_jobs() { None } else { Some(no_worker_yet(&cfg.models)?) };
        let models = match &before_workers {
            None => LoadedModels::load(&cfg.models)?,
            Some(caps) => LoadedModels::advertised(caps.clone()),
        };
        let registrar = Arc::new(Registrar::new(models, cfg.defaults.clone()));
        let running = Arc::new(AtomicU64::new(0));
        let idle = Arc::new(AtomicBool::new(true));
        let mut threads = Vec::new();
        let mut shared_store = None;
        let (jobs, book): (Box<dyn JobAccess>, Option<Arc<dyn worker::JobBook>>) = match &cfg.store {
            StoreConfig::Memory { budget_bytes } => {
                let store = Arc::new(JobStore::new(cfg.result_ttl, *budget_bytes));
                let queue = Arc::new(JobQueue::new(cfg.queue_capacity));
                let avg_job_us = Arc::new(AtomicU64::new(500_000));
                // Rendezvous channel: the batcher holds exactly one formed batch while the worker runs.
                let (tx, rx) = std::sync::mpsc::sync_channel::<Vec<JobId>>(0);
                let (q, idle2) = (queue.clone(), idle.clone());
                let (max, window) = (cfg.batch_max_pairs, cfg.batch_window);
                threads.push(
                    std::thread::Builder::new()
                        .name("gpcr-batcher".into())
                        .spawn(move || {
                            loop {
                                let w = if idle2.load(Ordering::Acquire) { window } else { Duration::ZERO };
                                let Some(batch) = q.next_batch(max, w) else { break };
                                if tx.send(batch).is_err() {
                                    break;
                                }
                            }
                        })
                        .map_err(|e| spawn_failed("batcher", e))?,
                );
                let book = Arc::new(MemoryBook {
                    store: store.clone(),
                    batches: Mutex::new(rx),
                    avg_job_us: avg_job_us.clone(),
                });
                let jobs = MemoryJobs { store, queue, avg_job_us };
                jobs.spawn_evictor().map_err(|e| spawn_failed("evictor", e))?;
                (Box::new(jobs), Some(book as Arc<dyn worker::JobBook>))
            }
            StoreConfig::Shared { url, key_prefix, visibility_timeout, max_attempts } => {
                let handle = tokio::runtime::Handle::try_current().map_err(|_| {
                    Error::internal("the Redis job store needs the async runtime: start the engine inside it")
                })?;
                let store = {
                    let _guard = handle.enter();
                    SharedStore::connect(SharedStoreConfig {
                        url: url.clone(),
                        key_prefix: key_prefix.clone(),
                        visibility_timeout: *visibility_timeout,
                        max_attempts: *max_attempts,
                        queue_capacity: cfg.queue_capacity,
                        result_ttl: cfg.result_ttl,
                    })?
                };
                let book = cfg.role.runs_jobs().then(|| {
                    let _guard = handle.enter();
                    SharedBook::new(
                        store.clone(),
                        handle.clone(),
                        &cfg.replica,
                        registrar.clone(),
                        cfg.batch_max_pairs,
                        cfg.batch_window,
                    )
                });
                let as_book = book.clone().map(|b| b as Arc<dyn worker::JobBook>);
                shared_store = Some(store.clone());
                (Box::new(SharedJobs { store, book }), as_book)
            }
        };
        if let Some(book) = book {
            threads.push(
                worker::spawn(worker::WorkerContext {
                    runner,
                    registrar: registrar.clone(),
                    book,
                    idle,
                    telemetry,
                    running: running.clone(),
                })
                .map_err(|e| spawn_failed("worker", e))?,
            );
        }
        let engine = Arc::new(Engine {
            jobs,
            registrar: RwLock::new(registrar),
            accepting: AtomicBool::new(true),
            threads: Mutex::new(threads),
            running,
        });
        if let (Some(store), Some(caps)) = (shared_store, before_workers) {
            tokio::spawn(learn_capabilities(Arc::downgrade(&engine), store, cfg.defaults.clone(), caps));
        }
        Ok(engine)
    }

    fn registrar(&self) -> Arc<Registrar> {
        self.registrar.read().unwrap_or_else(|p| p.into_inner()).clone()
    }

    /// What this engine can serve: its own models, or (api replicas) what its workers advertise.
    /// What the loaded models allow, the device's memory read now.
    pub fn capabilities(&self) -> Capabilities {
        self.registrar().capabilities_now()
    }

    /// Check and decide a request (see [`Registrar::plan`]): refused requests never queue.
    pub fn plan(&self, request: Request) -> Result<Plan> {
        self.registrar().plan(request)
    }

    pub fn accepting(&self) -> bool {
        self.accepting.load(Ordering::Acquire)
    }

    /// Whether the store answers: `Err` says why not (readiness).
    pub async fn store_ready(&self) -> Result<()> {
        self.jobs.ready().await
    }

    /// Jobs waiting, across every replica when the queue is shared.
    pub async fn queue_depth(&self) -> Result<usize> {
        self.jobs.depth().await
    }

    pub fn queue_capacity(&self) -> usize {
        self.jobs.capacity()
    }

    /// Jobs this replica's worker is running now.
    pub fn running_jobs(&self) -> u64 {
        self.running.load(Ordering::Acquire)
    }

    /// Seconds a refused client should wait.
    pub async fn retry_after_secs(&self) -> u64 {
        self.jobs.retry_after().await
    }

    /// Queue planned jobs, all or nothing; several at once (`as_batch`) form a batch for
    /// `GET /v1/batches/{id}`. A refused submission leaves nothing behind and touches no other job.
    pub async fn submit(&self, plans: Vec<Plan>, as_batch: bool) -> Result<(Vec<JobId>, Option<BatchId>)> {
        if !self.accepting() {
            return Err(Error::new(
                ErrorCode::ShuttingDown,
                "the server is shutting down and takes no new jobs",
            ));
        }
        let batch = as_batch.then(|| uuid::Uuid::new_v4().to_string());
        let ids: Vec<JobId> = plans.iter().map(|_| uuid::Uuid::new_v4().to_string()).collect();
        self.jobs.submit(ids.clone(), plans, batch.clone()).await?;
        Ok((ids, batch))
    }

    /// A copy of a job's record (404 unknown, 410 evicted), to build views from.
    pub async fn job(&self, id: &str) -> Result<JobRecord> {
        self.jobs.job(id).await
    }

    /// A job's status alone, for loops that only wait for it to end.
    pub async fn status(&self, id: &str) -> Result<JobStatus> {
        self.jobs.status(id).await
    }

    /// One PNG image of a job, when it has it.
    pub async fn image(&self, id: &str, name: ImageName) -> Result<Option<Arc<Vec<u8>>>> {
        self.jobs.image(id, name).await
    }

    /// The source and target clouds a job was submitted with.
    pub async fn clouds(&self, id: &str) -> Result<(PointCloud, PointCloud)> {
        self.jobs.clouds(id).await
    }

    /// A batch's jobs in submission order.
    pub async fn batch(&self, id: &str) -> Result<Vec<JobId>> {
        self.jobs.batch(id).await
    }

    /// A receiver that wakes on every change of the job.
    pub async fn subscribe(&self, id: &str) -> Result<watch::Receiver<u64>> {
        self.jobs.subscribe(id).await
    }

    /// Jobs ahead of `id` while it waits.
    pub async fn queue_position(&self, id: &str) -> Result<Option<usize>> {
        self.jobs.position(id).await
    }

    /// Jobs by status (see [`JobAccess::by_status`]).
    pub async fn jobs_by_status(&self) -> Result<HashMap<JobStatus, usize>> {
        self.jobs.by_status().await
    }

    /// Bytes held by kept jobs, approximately (Redis: its used memory).
    pub async fn results_bytes(&self) -> Result<usize> {
        self.jobs.bytes().await
    }

    /// Cancel (see [`JobAccess::cancel`]); returns the status after the call.
    pub async fn cancel(&self, id: &str, reason: &str) -> Result<JobStatus> {
        self.jobs.cancel(id, reason).await
    }

    /// Stop taking jobs and give running ones `grace` to finish. In memory, queued jobs are
    /// canceled and what still runs is asked to stop; with the shared store, queued jobs stay
    /// queued for the other workers and what still runs is handed back to them.
    pub fn shutdown(&self, grace: Duration) {
        self.accepting.store(false, Ordering::Release);
        let wait_running = || {
            let deadline = Instant::now() + grace;
            while self.running.load(Ordering::Acquire) > 0 && Instant::now() < deadline {
                std::thread::sleep(Duration::from_millis(20));
            }
        };
        self.jobs.shut_down(&wait_running);
        let threads: Vec<JoinHandle<()>> =
            std::mem::take(&mut *self.threads.lock().unwrap_or_else(|p| p.into_inner()));
        for t in threads {
            if t.join().is_err() {
                tracing::error!("an engine thread panicked before shutdown");
            }
        }
    }
}

/// An api replica's capabilities before any worker advertised its own: geometry and colour,
/// and generation off with the reason.
fn no_worker_yet(models: &ModelConfig) -> Result<Capabilities> {
    // Every weight off (none is read), the hints kept for the messages.
    let none = ModelConfig { sd: None, controlnet: None, weights: Vec::new(), ..models.clone() };
    let mut caps = LoadedModels::load(&none)?.capabilities;
    let why = "no worker replica with these models has registered with the job store yet".to_string();
    caps.generation_reason = Some(why.clone());
    for b in caps.backends.iter_mut().filter(|b| !b.available) {
        b.reason = Some(why.clone());
    }
    Ok(caps)
}

/// An api replica plans with the capabilities of its most capable live worker, refreshed
/// every few seconds.
async fn learn_capabilities(
    engine: std::sync::Weak<Engine>,
    store: Arc<SharedStore>,
    defaults: RequestDefaults,
    before_workers: Capabilities,
) {
    loop {
        let Some(e) = engine.upgrade() else { return };
        if let Ok(workers) = store.live_workers().await {
            let best = workers
                .into_iter()
                .max_by_key(|c| (c.generation, c.image_features().len()))
                .or_else(|| Some(before_workers.clone()));
            if let Some(caps) = best
                && caps != *e.registrar().capabilities()
            {
                let r = Arc::new(Registrar::new(LoadedModels::advertised(caps), defaults.clone()));
                *e.registrar.write().unwrap_or_else(|p| p.into_inner()) = r;
            }
        }
        drop(e);
        tokio::time::sleep(Duration::from_secs(2)).await;
    }
}

#[cfg(test)]
#[path = "service_tests.rs"]
mod tests;
