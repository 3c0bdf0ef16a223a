//! The running service. Jobs live in one of two stores: this process's memory (a bounded queue,
//! a batcher thread that forms batches one ahead of the worker, an evictor) or a Redis shared by
//! every replica (queue, records, products and notifications there; see [`crate::shared_store`]).
//! Either way one worker thread owns the models and runs jobs through the same
//! [`crate::worker`] loop; geometry runs on the rayon pool, never on the async runtime's threads.
//! The server submits plans, reads copies of job records, cancels and shuts down; nothing else.

use crate::cloud::PointCloud;
use crate::config::Role;
use crate::error::{Error, ErrorCode, Result};
use crate::job::{BatchId, JobId, JobRecord, JobStage, JobStatus, JobSummary};
use crate::models::{Capabilities, LoadedModels, ModelConfig};
use crate::queue::{JobQueue, PushError};
use crate::registrar::{BatchKey, Plan, Registrar};
use crate::request::{ImageName, Request, RequestDefaults};
use crate::shared_store::worker::SharedBook;
use crate::shared_store::{SharedStore, SharedStoreConfig, codec, queued_progress};
use crate::store::{JobStore, MemoryBook, mark_canceled};
use crate::worker;
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, RwLock};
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

/// The store behind the engine.
enum Jobs {
    Memory { store: Arc<JobStore>, queue: Arc<JobQueue<BatchKey>>, avg_job_us: Arc<AtomicU64> },
    Shared { store: Arc<SharedStore>, book: Option<Arc<SharedBook>> },
}

pub struct Engine {
    jobs: Jobs,
    /// Replaced when an api replica learns what its workers can do.
    registrar: RwLock<Arc<Registrar>>,
    accepting: AtomicBool,
    threads: Mutex<Vec<JoinHandle<()>>>,
    running: Arc<AtomicU64>,
}

fn spawn_failed(what: &str, e: std::io::Error) -> Error {
    Error::internal(format!("cannot start the {what} thread: {e}"))
}

/// The queue's refusal, with when to come back.
fn queue_full(depth: usize, capacity: usize, retry_after: u64) -> Error {
    Error::new(
        ErrorCode::QueueFull,
        format!("the job queue is full ({depth} of {capacity} waiting); retry later"),
    )
    .with("retry_after_s", retry_after)
    .with("queue_depth", depth)
}

/// Seconds a refused client should wait: the queue ahead at the recent pace of the workers.
fn retry_after(depth: usize, seconds_per_job: f64, workers: usize) -> u64 {
    ((depth as f64 + 1.0) * seconds_per_job / workers.max(1) as f64).ceil().clamp(1.0, 3600.0) as u64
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
        let (jobs, book): (Jobs, Option<Arc<dyn worker::JobBook>>) = match &cfg.store {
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
                (Jobs::Memory { store, queue, avg_job_us }, Some(book as Arc<dyn worker::JobBook>))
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
                (Jobs::Shared { store, book }, as_book)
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
        match &engine.jobs {
            Jobs::Memory { .. } => {
                // Eviction of expired and over-budget results, off the request path.
                let weak = Arc::downgrade(&engine);
                std::thread::Builder::new()
                    .name("gpcr-evictor".into())
                    .spawn(move || {
                        while let Some(e) = weak.upgrade() {
                            if let Jobs::Memory { store, .. } = &e.jobs {
                                store.evict(SystemTime::now());
                            }
                            drop(e);
                            std::thread::sleep(Duration::from_secs(1));
                        }
                    })
                    .map_err(|e| spawn_failed("evictor", e))?;
            }
            Jobs::Shared { .. } => {
                if let Some(caps) = before_workers {
                    tokio::spawn(learn_capabilities(Arc::downgrade(&engine), cfg.defaults.clone(), caps));
                }
            }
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
        match &self.jobs {
            Jobs::Memory { .. } => Ok(()),
            Jobs::Shared { store, .. } => store.probe().await,
        }
    }

    /// Jobs waiting, across every replica when the queue is shared.
    pub async fn queue_depth(&self) -> Result<usize> {
        match &self.jobs {
            Jobs::Memory { queue, .. } => Ok(queue.len()),
            Jobs::Shared { store, .. } => store.depth().await,
        }
    }

    pub fn queue_capacity(&self) -> usize {
        match &self.jobs {
            Jobs::Memory { queue, .. } => queue.capacity,
            Jobs::Shared { store, .. } => store.capacity(),
        }
    }

    /// Jobs this replica's worker is running now.
    pub fn running_jobs(&self) -> u64 {
        self.running.load(Ordering::Acquire)
    }

    /// Seconds a refused client should wait.
    pub async fn retry_after_secs(&self) -> u64 {
        match &self.jobs {
            Jobs::Memory { queue, avg_job_us, .. } => {
                retry_after(queue.len(), avg_job_us.load(Ordering::Relaxed) as f64 / 1e6, 1)
            }
            Jobs::Shared { store, .. } => {
                let depth = store.depth().await.unwrap_or(0);
                let (pace, workers) = store.pace().await.unwrap_or((0.5, 1));
                retry_after(depth, pace, workers)
            }
        }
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
        match &self.jobs {
            Jobs::Memory { store, queue, .. } => {
                let now = SystemTime::now();
                let mut records = Vec::with_capacity(plans.len());
                let mut queued = Vec::with_capacity(plans.len());
                for (id, plan) in ids.iter().zip(plans) {
                    queued.push((id.clone(), plan.batch_key()));
                    records.push(JobRecord {
                        id: id.clone(),
                        batch: batch.clone(),
                        status: JobStatus::Queued,
                        progress: queued_progress(),
                        created: now,
                        started: None,
                        finished: None,
                        summary: JobSummary::of(&plan),
                        output: None,
                        error: None,
                        attempts: 0,
                        version: 0,
                        input: Some(Arc::new(plan)),
                        image_data: Default::default(),
                        cancel: Arc::new(AtomicBool::new(false)),
                    });
                }
                // In the store first, so the worker finds every job it is handed.
                store.insert_all(records, batch.clone());
                match queue.push_all(queued) {
                    Ok(()) => Ok((ids, batch)),
                    Err(e) => {
                        store.withdraw(&ids, batch.as_deref());
                        Err(match e {
                            PushError::Full { len } => {
                                queue_full(len, queue.capacity, self.retry_after_secs().await)
                            }
                            PushError::Closed => {
                                Error::new(ErrorCode::ShuttingDown, "the server is shutting down")
                            }
                        })
                    }
                }
            }
            Jobs::Shared { store, .. } => {
                // Encoding a pair of large clouds is CPU work: off the async threads.
                let jobs = tokio::task::spawn_blocking({
                    let ids = ids.clone();
                    move || {
                        ids.into_iter()
                            .zip(plans)
                            .map(|(id, plan)| {
                                let key =
                                    plan.batch_key().map(|k| serde_json::to_string(&k).unwrap_or_default());
                                (id, key, JobSummary::of(&plan), codec::encode(&plan))
                            })
                            .collect::<Vec<_>>()
                    }
                })
                .await
                .map_err(|e| Error::internal(format!("encoding the jobs failed: {e}")))?;
                match store.submit(jobs, batch.as_deref(), &queued_progress()).await? {
                    Ok(_) => Ok((ids, batch)),
                    Err(depth) => Err(queue_full(depth, store.capacity(), self.retry_after_secs().await)),
                }
            }
        }
    }

    /// A copy of a job's record (404 unknown, 410 evicted), to build views from.
    pub async fn job(&self, id: &str) -> Result<JobRecord> {
        match &self.jobs {
            Jobs::Memory { store, .. } => store.get(id),
            Jobs::Shared { store, .. } => store.get(id).await,
        }
    }

    /// A job's status alone, for loops that only wait for it to end.
    pub async fn status(&self, id: &str) -> Result<JobStatus> {
        match &self.jobs {
            Jobs::Memory { store, .. } => store.read(id, |r| r.status),
            Jobs::Shared { store, .. } => store.status(id).await,
        }
    }

    /// One PNG image of a job, when it has it.
    pub async fn image(&self, id: &str, name: ImageName) -> Result<Option<Arc<Vec<u8>>>> {
        match &self.jobs {
            Jobs::Memory { store, .. } => store.read(id, |r| r.image_data.get(&name).cloned()),
            Jobs::Shared { store, .. } => store.image(id, name).await,
        }
    }

    /// The source and target clouds a job was submitted with.
    pub async fn clouds(&self, id: &str) -> Result<(PointCloud, PointCloud)> {
        match &self.jobs {
            Jobs::Memory { store, .. } => {
                let plan = store.read(id, |r| r.input.clone())?;
                let plan = plan.ok_or_else(|| Error::internal(format!("job {id} has no input")))?;
                Ok((plan.source.cloud.clone(), plan.target.cloud.clone()))
            }
            Jobs::Shared { store, .. } => {
                let r = store.input(id).await?;
                Ok((r.source.cloud, r.target.cloud))
            }
        }
    }

    /// A batch's jobs in submission order.
    pub async fn batch(&self, id: &str) -> Result<Vec<JobId>> {
        match &self.jobs {
            Jobs::Memory { store, .. } => store.batch(id),
            Jobs::Shared { store, .. } => store.batch(id).await,
        }
    }

    /// A receiver that wakes on every change of the job.
    pub async fn subscribe(&self, id: &str) -> Result<watch::Receiver<u64>> {
        match &self.jobs {
            Jobs::Memory { store, .. } => store.subscribe(id),
            Jobs::Shared { store, .. } => store.subscribe(id).await,
        }
    }

    /// Jobs ahead of `id` while it waits.
    pub async fn queue_position(&self, id: &str) -> Result<Option<usize>> {
        match &self.jobs {
            Jobs::Memory { queue, .. } => Ok(queue.position(id)),
            Jobs::Shared { store, .. } => store.position(id).await,
        }
    }

    /// Jobs by status: every kept job in memory; the shared store counts the waiting and the
    /// claimed ones (finished jobs are not enumerated there).
    pub async fn jobs_by_status(&self) -> Result<HashMap<JobStatus, usize>> {
        match &self.jobs {
            Jobs::Memory { store, .. } => Ok(store.count_by_status()),
            Jobs::Shared { store, .. } => Ok(HashMap::from([
                (JobStatus::Queued, store.depth().await?),
                (JobStatus::Running, store.in_flight().await?),
            ])),
        }
    }

    /// Bytes held by kept jobs, approximately (Redis: its used memory).
    pub async fn results_bytes(&self) -> Result<usize> {
        match &self.jobs {
            Jobs::Memory { store, .. } => Ok(store.bytes()),
            Jobs::Shared { store, .. } => store.used_memory().await,
        }
    }

    /// Cancel: a queued job leaves the queue at once, a running one stops at its next step
    /// (the shared store: at its worker's next heartbeat). Finished jobs are left as they are.
    /// Returns the status after the call.
    pub async fn cancel(&self, id: &str, reason: &str) -> Result<JobStatus> {
        let (store, queue) = match &self.jobs {
            Jobs::Memory { store, queue, .. } => (store, queue),
            Jobs::Shared { store, .. } => return store.cancel(id, reason).await,
        };
        let (status, flag) = store.read(id, |r| (r.status, r.cancel.clone()))?;
        if status.is_terminal() {
            return Ok(status);
        }
        flag.store(true, Ordering::Release);
        if queue.remove(id) || status == JobStatus::Queued {
            store.update(id, |r| mark_canceled(r, ErrorCode::Canceled, reason))?;
            return Ok(JobStatus::Canceled);
        }
        Ok(status)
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
        match &self.jobs {
            Jobs::Memory { store, queue, .. } => {
                queue.close();
                // Queued jobs, including a batch already formed but not started, are canceled now.
                store.cancel_where(|r| r.status == JobStatus::Queued, "server shutting down");
                wait_running();
                // Anything still running (or formed into a batch but not started) is asked to stop.
                store.cancel_where(
                    |r| !r.status.is_terminal(),
                    "server shutting down before the job finished",
                );
            }
            Jobs::Shared { book: Some(book), .. } => {
                book.close(false);
                wait_running();
                book.close(true);
            }
            Jobs::Shared { book: None, .. } => {}
        }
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
    let none =
        ModelConfig { sd: None, controlnet: None, dinov2: None, alike: None, xfeat: None, ..models.clone() };
    let mut caps = LoadedModels::load(&none)?.capabilities;
    let why = "no worker replica with these models has registered with the job store yet".to_string();
    for reason in
        [&mut caps.generation_reason, &mut caps.dinov2_reason, &mut caps.alike_reason, &mut caps.xfeat_reason]
    {
        *reason = Some(why.clone());
    }
    Ok(caps)
}

/// An api replica plans with the capabilities of its most capable live worker, refreshed
/// every few seconds.
async fn learn_capabilities(
    engine: std::sync::Weak<Engine>,
    defaults: RequestDefaults,
    before_workers: Capabilities,
) {
    loop {
        let Some(e) = engine.upgrade() else { return };
        if let Jobs::Shared { store, .. } = &e.jobs
            && let Ok(workers) = store.live_workers().await
        {
            let best = workers
                .into_iter()
                .max_by_key(|c| (c.generation, c.image_features.len()))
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
