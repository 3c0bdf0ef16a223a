//! The in-memory store as the engine's clients see it: records in [`JobStore`], waiting ids in
//! a bounded [`JobQueue`] that the batcher thread drains.

use super::{JobAccess, Later, Reply, queue_full, retry_after};
use crate::cloud::PointCloud;
use crate::error::{Error, ErrorCode};
use crate::job::{BatchId, JobId, JobRecord, JobStatus, JobSummary};
use crate::queue::{JobQueue, PushError};
use crate::registrar::{BatchKey, Plan};
use crate::request::ImageName;
use crate::shared_store::queued_progress;
use crate::store::JobStore;
use std::collections::HashMap;
use std::future::ready;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, SystemTime};
use tokio::sync::watch;

pub struct MemoryJobs {
    pub store: Arc<JobStore>,
    pub queue: Arc<JobQueue<BatchKey>>,
    /// Exponential moving average of seconds per job, in microseconds (the worker keeps it).
    pub avg_job_us: Arc<AtomicU64>,
}

impl MemoryJobs {
    /// Evict expired and over-budget results every second, off the request path, for as long
    /// as the store lives.
    pub fn spawn_evictor(&self) -> std::io::Result<()> {
        let weak = Arc::downgrade(&self.store);
        std::thread::Builder::new().name("gpcr-evictor".into()).spawn(move || {
            while let Some(store) = weak.upgrade() {
                store.evict(SystemTime::now());
                drop(store);
                std::thread::sleep(Duration::from_secs(1));
            }
        })?;
        Ok(())
    }

    fn retry_after_now(&self) -> u64 {
        retry_after(self.queue.len(), self.avg_job_us.load(Ordering::Relaxed) as f64 / 1e6, 1)
    }
}

impl JobAccess for MemoryJobs {
    fn ready(&self) -> Reply<'_, ()> {
        Box::pin(ready(Ok(())))
    }

    fn depth(&self) -> Reply<'_, usize> {
        Box::pin(ready(Ok(self.queue.len())))
    }

    fn capacity(&self) -> usize {
        self.queue.capacity
    }

    fn retry_after(&self) -> Later<'_, u64> {
        Box::pin(ready(self.retry_after_now()))
    }

    fn submit(&self, ids: Vec<JobId>, plans: Vec<Plan>, batch: Option<BatchId>) -> Reply<'_, ()> {
        let now = SystemTime::now();
        let mut jobs = Vec::with_capacity(plans.len());
        let mut queued = Vec::with_capacity(plans.len());
        for (id, plan) in ids.iter().zip(plans) {
            queued.push((id.clone(), plan.batch_key()));
            let record = JobRecord {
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
            };
            jobs.push((record, Arc::new(plan)));
        }
        // In the store first, so the worker finds every job it is handed.
        self.store.insert_all(jobs, batch.clone());
        let out = self.queue.push_all(queued).map_err(|e| {
            self.store.withdraw(&ids, batch.as_deref());
            match e {
                PushError::Full { len } => queue_full(len, self.queue.capacity, self.retry_after_now()),
                PushError::Closed => Error::new(ErrorCode::ShuttingDown, "the server is shutting down"),
            }
        });
        Box::pin(ready(out))
    }

    fn job<'a>(&'a self, id: &'a str) -> Reply<'a, JobRecord> {
        Box::pin(ready(self.store.get(id)))
    }

    fn status<'a>(&'a self, id: &'a str) -> Reply<'a, JobStatus> {
        Box::pin(ready(self.store.read(id, |r| r.status)))
    }

    fn image<'a>(&'a self, id: &'a str, name: ImageName) -> Reply<'a, Option<Arc<Vec<u8>>>> {
        Box::pin(ready(self.store.image(id, name)))
    }

    fn clouds<'a>(&'a self, id: &'a str) -> Reply<'a, (PointCloud, PointCloud)> {
        let clouds = self.store.plan(id).map(|p| (p.source.cloud.clone(), p.target.cloud.clone()));
        Box::pin(ready(clouds))
    }

    fn batch<'a>(&'a self, id: &'a str) -> Reply<'a, Vec<JobId>> {
        Box::pin(ready(self.store.batch(id)))
    }

    fn subscribe<'a>(&'a self, id: &'a str) -> Reply<'a, watch::Receiver<u64>> {
        Box::pin(ready(self.store.subscribe(id)))
    }

    fn position<'a>(&'a self, id: &'a str) -> Reply<'a, Option<usize>> {
        Box::pin(ready(Ok(self.queue.position(id))))
    }

    fn by_status(&self) -> Reply<'_, HashMap<JobStatus, usize>> {
        Box::pin(ready(Ok(self.store.count_by_status())))
    }

    fn bytes(&self) -> Reply<'_, usize> {
        Box::pin(ready(Ok(self.store.bytes())))
    }

    fn cancel<'a>(&'a self, id: &'a str, reason: &'a str) -> Reply<'a, JobStatus> {
        Box::pin(ready(self.store.cancel(id, reason, || self.queue.remove(id))))
    }

    fn shut_down(&self, wait_running: &dyn Fn()) {
        self.queue.close();
        // Queued jobs, including a batch already formed but not started, are canceled now.
        self.store.cancel_where(|r| r.status == JobStatus::Queued, "server shutting down");
        wait_running();
        // Anything still running (or formed into a batch but not started) is asked to stop.
        self.store.cancel_where(|r| !r.status.is_terminal(), "server shutting down before the job finished");
    }
}
