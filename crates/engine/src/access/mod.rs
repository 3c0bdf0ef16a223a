//! What clients of the engine do with jobs (submit, read, cancel), behind one seam: the
//! in-memory store ([`memory`]) and the Redis store shared by replicas ([`shared`]) each
//! implement [`JobAccess`], and the engine holds one of them. The worker's side, claiming and
//! finishing jobs, is the other seam ([`crate::worker::JobBook`]).

pub mod memory;
pub mod shared;

use crate::cloud::PointCloud;
use crate::error::{Error, ErrorCode, Result};
use crate::job::{BatchId, JobId, JobRecord, JobStatus};
use crate::registrar::Plan;
use crate::request::ImageName;
use std::collections::HashMap;
use std::future::Future;
use std::pin::Pin;
use tokio::sync::watch;

/// A value that may wait on the store (Redis), boxed so the engine can hold either store.
pub type Later<'a, T> = Pin<Box<dyn Future<Output = T> + Send + 'a>>;
/// A store's answer, or why it has none.
pub type Reply<'a, T> = Later<'a, Result<T>>;

/// Jobs as the engine's clients see them. Unknown ids answer 404 and evicted ones 410
/// ([`crate::job::missing`]), in both stores.
pub trait JobAccess: Send + Sync {
    /// Whether the store answers: `Err` says why not (readiness).
    fn ready(&self) -> Reply<'_, ()>;
    /// Jobs waiting, across every replica when the queue is shared.
    fn depth(&self) -> Reply<'_, usize>;
    fn capacity(&self) -> usize;
    /// Seconds a refused client should wait: the queue ahead at the recent pace of the workers.
    fn retry_after(&self) -> Later<'_, u64>;
    /// Queue planned jobs under the ids given, all or nothing (a full queue: 503 with when to
    /// come back).
    fn submit(&self, ids: Vec<JobId>, plans: Vec<Plan>, batch: Option<BatchId>) -> Reply<'_, ()>;
    /// A copy of a job's record, to build views from.
    fn job<'a>(&'a self, id: &'a str) -> Reply<'a, JobRecord>;
    /// A job's status alone, for loops that only wait for it to end.
    fn status<'a>(&'a self, id: &'a str) -> Reply<'a, JobStatus>;
    /// One PNG image of a job, when it has it.
    fn image<'a>(&'a self, id: &'a str, name: ImageName) -> Reply<'a, Option<std::sync::Arc<Vec<u8>>>>;
    /// The source and target clouds a job was submitted with.
    fn clouds<'a>(&'a self, id: &'a str) -> Reply<'a, (PointCloud, PointCloud)>;
    /// A batch's jobs in submission order.
    fn batch<'a>(&'a self, id: &'a str) -> Reply<'a, Vec<JobId>>;
    /// A receiver that wakes on every change of the job.
    fn subscribe<'a>(&'a self, id: &'a str) -> Reply<'a, watch::Receiver<u64>>;
    /// Jobs ahead of `id` while it waits.
    fn position<'a>(&'a self, id: &'a str) -> Reply<'a, Option<usize>>;
    /// Jobs by status: every kept job in memory; the shared store counts the waiting and the
    /// claimed ones (finished jobs are not enumerated there).
    fn by_status(&self) -> Reply<'_, HashMap<JobStatus, usize>>;
    /// Bytes held by kept jobs, approximately (Redis: its used memory).
    fn bytes(&self) -> Reply<'_, usize>;
    /// Cancel: a queued job ends at once, a running one at its next step (the shared store: at
    /// its worker's next heartbeat); finished jobs are left as they are. The status after.
    fn cancel<'a>(&'a self, id: &'a str, reason: &'a str) -> Reply<'a, JobStatus>;
    /// Stop taking jobs. `wait_running` returns once this replica's running jobs finished or
    /// the grace period ran out.
    fn shut_down(&self, wait_running: &dyn Fn());
}

/// The queue's refusal, with when to come back.
pub(crate) fn queue_full(depth: usize, capacity: usize, retry_after: u64) -> Error {
    Error::new(
        ErrorCode::QueueFull,
        format!("the job queue is full ({depth} of {capacity} waiting); retry later"),
    )
    .with("retry_after_s", retry_after)
    .with("queue_depth", depth)
}

/// Seconds a refused client should wait: the queue ahead at the recent pace of the workers.
pub(crate) fn retry_after(depth: usize, seconds_per_job: f64, workers: usize) -> u64 {
    ((depth as f64 + 1.0) * seconds_per_job / workers.max(1) as f64).ceil().clamp(1.0, 3600.0) as u64
}
