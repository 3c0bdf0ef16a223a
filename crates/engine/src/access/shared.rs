//! The Redis store as the engine's clients see it: any replica submits and reads any job; a
//! worker replica also holds the book its worker claims from.

use super::{JobAccess, Later, Reply, queue_full, retry_after};
use crate::cloud::PointCloud;
use crate::error::Error;
use crate::job::{BatchId, JobId, JobRecord, JobStatus, JobSummary};
use crate::registrar::Plan;
use crate::request::ImageName;
use crate::shared_store::worker::SharedBook;
use crate::shared_store::{SharedStore, codec, queued_progress};
use std::collections::HashMap;
use std::sync::Arc;
use tokio::sync::watch;

pub struct SharedJobs {
    pub store: Arc<SharedStore>,
    /// The worker's book, on replicas that run jobs.
    pub book: Option<Arc<SharedBook>>,
}

impl SharedJobs {
    async fn retry_after_now(&self) -> u64 {
        let depth = self.store.depth().await.unwrap_or(0);
        let (pace, workers) = self.store.pace().await.unwrap_or((0.5, 1));
        retry_after(depth, pace, workers)
    }
}

impl JobAccess for SharedJobs {
    fn ready(&self) -> Reply<'_, ()> {
        Box::pin(self.store.probe())
    }

    fn depth(&self) -> Reply<'_, usize> {
        Box::pin(self.store.depth())
    }

    fn capacity(&self) -> usize {
        self.store.capacity()
    }

    fn retry_after(&self) -> Later<'_, u64> {
        Box::pin(self.retry_after_now())
    }

    fn submit(&self, ids: Vec<JobId>, plans: Vec<Plan>, batch: Option<BatchId>) -> Reply<'_, ()> {
        Box::pin(async move {
            // Encoding a pair of large clouds is CPU work: off the async threads.
            let jobs = tokio::task::spawn_blocking(move || {
                ids.into_iter()
                    .zip(plans)
                    .map(|(id, plan)| {
                        let key = plan.batch_key().map(|k| serde_json::to_string(&k).unwrap_or_default());
                        (id, key, JobSummary::of(&plan), codec::encode(&plan))
                    })
                    .collect::<Vec<_>>()
            })
            .await
            .map_err(|e| Error::internal(format!("encoding the jobs failed: {e}")))?;
            match self.store.submit(jobs, batch.as_deref(), &queued_progress()).await? {
                Ok(_) => Ok(()),
                Err(depth) => Err(queue_full(depth, self.store.capacity(), self.retry_after_now().await)),
            }
        })
    }

    fn job<'a>(&'a self, id: &'a str) -> Reply<'a, JobRecord> {
        Box::pin(self.store.get(id))
    }

    fn status<'a>(&'a self, id: &'a str) -> Reply<'a, JobStatus> {
        Box::pin(self.store.status(id))
    }

    fn image<'a>(&'a self, id: &'a str, name: ImageName) -> Reply<'a, Option<Arc<Vec<u8>>>> {
        Box::pin(self.store.image(id, name))
    }

    fn clouds<'a>(&'a self, id: &'a str) -> Reply<'a, (PointCloud, PointCloud)> {
        Box::pin(async move {
            let r = self.store.input(id).await?;
            Ok((r.source.cloud, r.target.cloud))
        })
    }

    fn batch<'a>(&'a self, id: &'a str) -> Reply<'a, Vec<JobId>> {
        Box::pin(self.store.batch(id))
    }

    fn subscribe<'a>(&'a self, id: &'a str) -> Reply<'a, watch::Receiver<u64>> {
        Box::pin(self.store.subscribe(id))
    }

    fn position<'a>(&'a self, id: &'a str) -> Reply<'a, Option<usize>> {
        Box::pin(self.store.position(id))
    }

    fn by_status(&self) -> Reply<'_, HashMap<JobStatus, usize>> {
        Box::pin(async move {
            Ok(HashMap::from([
                (JobStatus::Queued, self.store.depth().await?),
                (JobStatus::Running, self.store.in_flight().await?),
            ]))
        })
    }

    fn bytes(&self) -> Reply<'_, usize> {
        Box::pin(self.store.used_memory())
    }

    fn cancel<'a>(&'a self, id: &'a str, reason: &'a str) -> Reply<'a, JobStatus> {
        Box::pin(self.store.cancel(id, reason))
    }

    fn shut_down(&self, wait_running: &dyn Fn()) {
        // Queued jobs stay queued for the other workers; what still runs is handed back.
        if let Some(book) = &self.book {
            book.close(false);
            wait_running();
            book.close(true);
        }
    }
}
