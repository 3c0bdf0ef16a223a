//! The shared store as a worker's job book: claims batches from the shared queue, keeps its
//! claims alive with heartbeats (which also bring cancels from other replicas), gives back what
//! it holds when it stops, and reaps the claims of workers that died.

use super::{Advert, SharedStore, arg, json, queued_progress};
use crate::error::{Error, ErrorCode, Result};
use crate::job::{JobId, JobStatus, Progress};
use crate::models::Capabilities;
use crate::registrar::Registrar;
use crate::worker::{Claimed, Ending, JobBook};
use redis::AsyncCommands;
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, SystemTime, UNIX_EPOCH};
use tokio::runtime::Handle;

use super::TOMBSTONE_TTL;
use super::scripts::Op;

pub struct SharedBook {
    store: Arc<SharedStore>,
    handle: Handle,
    /// This worker's name in claims: the replica's name and a unique suffix per process.
    worker: String,
    registrar: Arc<Registrar>,
    batch_max_pairs: usize,
    batch_window: Duration,
    /// The jobs this worker holds, each with its cancel flag (set by a cancel, a lost claim or
    /// the shutdown).
    held: Mutex<HashMap<JobId, Arc<AtomicBool>>>,
    closed: AtomicBool,
    /// A connection of its own for the blocking wait on the wake list.
    waiter: Mutex<Option<redis::aio::MultiplexedConnection>>,
}

/// How long a worker blocks on the wake list before looking again (and how soon it notices a
/// shutdown while idle).
const IDLE_WAIT_S: f64 = 0.5;

impl SharedBook {
    pub fn new(
        store: Arc<SharedStore>,
        handle: Handle,
        replica: &str,
        registrar: Arc<Registrar>,
        batch_max_pairs: usize,
        batch_window: Duration,
    ) -> Arc<SharedBook> {
        let worker = format!("{replica}/{}", &uuid::Uuid::new_v4().simple().to_string()[..8]);
        let book = Arc::new(SharedBook {
            store,
            handle: handle.clone(),
            worker,
            registrar,
            batch_max_pairs,
            batch_window,
            held: Mutex::new(HashMap::new()),
            closed: AtomicBool::new(false),
            waiter: Mutex::new(None),
        });
        handle.spawn(heartbeats(Arc::downgrade(&book)));
        book
    }

    fn held(&self) -> std::sync::MutexGuard<'_, HashMap<JobId, Arc<AtomicBool>>> {
        self.held.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Stop claiming. With `hand_back`, give back every job still held and stop their runs.
    pub fn close(&self, hand_back: bool) {
        self.closed.store(true, Ordering::Release);
        if !hand_back {
            return;
        }
        let ids: Vec<JobId> = self.held().keys().cloned().collect();
        if ids.is_empty() {
            return;
        }
        let mut args = vec![arg(&self.worker), arg(json(&queued_progress()))];
        args.extend(ids.iter().map(arg));
        match self.handle.block_on(self.store.run::<usize>(Op::HandBack, args)) {
            Ok(n) => tracing::info!(jobs = n, "handed back the jobs this worker held"),
            Err(e) => {
                tracing::warn!(error = %e, "could not hand back jobs; they return after the visibility timeout")
            }
        }
        for cancel in self.held().values() {
            cancel.store(true, Ordering::Release);
        }
    }

    /// Block until a batch is claimed, or the book closes.
    fn claim(&self) -> Option<Vec<JobId>> {
        loop {
            if self.closed.load(Ordering::Acquire) {
                return None;
            }
            let args = vec![
                arg(&self.worker),
                arg(self.batch_max_pairs.max(1)),
                arg(self.batch_window.as_millis() as u64),
                arg(self.store.cfg.visibility_timeout.as_millis() as u64),
            ];
            match self.handle.block_on(self.store.run::<Vec<String>>(Op::Claim, args)) {
                Ok(answer) => match answer.first().map(String::as_str) {
                    Some("jobs") => return Some(answer[1..].to_vec()),
                    Some("wait") => {
                        let ms = answer.get(1).and_then(|m| m.parse::<u64>().ok()).unwrap_or(10);
                        std::thread::sleep(Duration::from_millis(ms.clamp(1, 50)));
                    }
                    _ => self.idle_wait(),
                },
                Err(e) => {
                    tracing::debug!(error = %e, "claim failed; retrying");
                    std::thread::sleep(Duration::from_millis(500));
                }
            }
        }
    }

    /// Wait for a submission's wake-up (or a short timeout) on a connection of its own, since
    /// a blocking pop would stall every other command sharing a connection.
    fn idle_wait(&self) {
        let key = self.store.key(&["wake"]);
        let mut slot = self.waiter.lock().unwrap_or_else(|p| p.into_inner());
        let r: Result<()> = self.handle.block_on(async {
            if slot.is_none() {
                let client = redis::Client::open(self.store.cfg.url.as_str())
                    .map_err(|e| self.store.unavailable(e))?;
                *slot = Some(
                    client
                        .get_multiplexed_async_connection_with_config(
                            &redis::AsyncConnectionConfig::new()
                                .set_connection_timeout(Some(Duration::from_secs(2)))
                                .set_response_timeout(Some(Duration::from_secs_f64(IDLE_WAIT_S + 2.0))),
                        )
                        .await
                        .map_err(|e| self.store.unavailable(e))?,
                );
            }
            let Some(conn) = slot.as_mut() else { return Ok(()) };
            let _: Option<(String, String)> =
                conn.blpop(&key, IDLE_WAIT_S).await.map_err(|e| self.store.unavailable(e))?;
            Ok(())
        });
        if r.is_err() {
            *slot = None;
            drop(slot);
            std::thread::sleep(Duration::from_millis(500));
        }
    }

    /// The job's plan, made again from its stored request. `None` when the store cannot be
    /// read for a while: the job is not failed for that, its claim lapses and it runs later.
    fn plan_of(&self, id: &str) -> Option<Result<Arc<crate::registrar::Plan>>> {
        for attempt in 0..5u64 {
            match self.handle.block_on(self.store.input(id)) {
                Ok(request) => return Some(self.registrar.plan(request).map(Arc::new)),
                Err(e) if e.code == ErrorCode::StoreUnavailable => {
                    std::thread::sleep(Duration::from_millis(200 * (attempt + 1)));
                }
                Err(e) => return Some(Err(e)),
            }
        }
        None
    }
}

impl JobBook for SharedBook {
    fn next_batch(&self) -> Option<Vec<Claimed>> {
        let ids = self.claim()?;
        let mut out = Vec::with_capacity(ids.len());
        for id in ids {
            let Some(plan) = self.plan_of(&id) else {
                tracing::warn!(job = %id, "cannot read the job's input; it returns to the queue after the visibility timeout");
                continue;
            };
            let cancel = Arc::new(AtomicBool::new(false));
            self.held().insert(id.clone(), cancel.clone());
            out.push(Claimed { plan, id, cancel });
        }
        Some(out)
    }

    /// Claimed jobs are running already in the store; only a local cancel (from a heartbeat,
    /// a lost claim or the shutdown) stops one before it starts.
    fn begin(&self, id: &str) -> bool {
        self.held().get(id).is_some_and(|cancel| !cancel.load(Ordering::Acquire))
    }

    fn progress(&self, id: &str, progress: Progress) {
        let args = vec![arg(&self.worker), arg(id), arg(json(&progress))];
        if let Err(e) = self.handle.block_on(self.store.run::<u8>(Op::Progress, args)) {
            tracing::debug!(job = id, error = %e, "progress not recorded");
        }
    }

    fn end(&self, id: &str, ending: Ending, seconds: f64) -> JobStatus {
        let (status, error, output, images) = match ending {
            Ending::Succeeded(output, images) => (JobStatus::Succeeded, String::new(), json(&output), images),
            Ending::Failed(e) => (JobStatus::Failed, json(&e), String::new(), Default::default()),
            Ending::Canceled(why) => (
                JobStatus::Canceled,
                json(&Error::new(ErrorCode::Canceled, format!("canceled: {why}"))),
                String::new(),
                Default::default(),
            ),
        };
        let ttl = self.store.cfg.result_ttl.as_secs().max(1);
        let mut args = vec![
            arg(&self.worker),
            arg(id),
            arg(status.to_string()),
            arg(ttl),
            arg(TOMBSTONE_TTL.as_secs()),
            arg(error),
            arg(output),
            arg(seconds),
        ];
        for (name, png) in images {
            args.push(arg(name.to_string()));
            args.push(png.as_ref().clone());
        }
        // The store may be down for a moment: the result is worth a few tries.
        for attempt in 0..10 {
            match self.handle.block_on(self.store.run::<u8>(Op::Finish, args.clone())) {
                Ok(1) => return status,
                Ok(_) => {
                    tracing::info!(job = id, "result dropped: the job was taken over or canceled meanwhile");
                    return self.handle.block_on(self.store.status(id)).unwrap_or(status);
                }
                Err(e) => {
                    tracing::warn!(job = id, attempt, error = %e, "cannot record the result yet");
                    std::thread::sleep(Duration::from_millis(300 * (attempt + 1)));
                }
            }
        }
        status
    }

    fn release(&self, id: &str) {
        self.held().remove(id);
    }
}

/// Every beat: extend this worker's claims (and learn of cancels and lost claims), give the
/// claims of dead workers back to the queue, and advertise this worker's capabilities.
async fn heartbeats(book: std::sync::Weak<SharedBook>) {
    loop {
        let Some(b) = book.upgrade() else { return };
        let vis = b.store.cfg.visibility_timeout;
        let every = (vis / 3).clamp(Duration::from_millis(100), Duration::from_secs(5));
        if let Err(e) = beat(&b).await {
            tracing::debug!(error = %e, "heartbeat failed");
        }
        drop(b);
        tokio::time::sleep(every).await;
    }
}

async fn beat(b: &SharedBook) -> Result<()> {
    let store = &b.store;
    let ids: Vec<JobId> = b.held().keys().cloned().collect();
    if !ids.is_empty() {
        let mut args = vec![arg(&b.worker), arg(store.cfg.visibility_timeout.as_millis() as u64)];
        args.extend(ids.iter().map(arg));
        let answers: Vec<String> = store.run(Op::Heartbeat, args).await?;
        let held = b.held();
        for (id, answer) in ids.iter().zip(answers) {
            // "done": ended between the result and the release; nothing to do.
            if (answer == "cancel" || answer == "lost")
                && let Some(cancel) = held.get(id)
            {
                if answer == "lost" {
                    tracing::warn!(job = %id, "this worker's claim on the job lapsed; another worker has it");
                }
                cancel.store(true, Ordering::Release);
            }
        }
    }
    let lost = json(&Error::new(
        ErrorCode::WorkerLost,
        "the workers that took this job stopped answering (%d attempts, store.max_attempts)",
    ));
    let canceled = json(&Error::new(ErrorCode::Canceled, "canceled: its worker was lost"));
    let ttl = store.cfg.result_ttl.as_secs().max(1);
    let args = vec![
        arg(store.cfg.max_attempts.max(1)),
        arg(ttl),
        arg(TOMBSTONE_TTL.as_secs()),
        arg(lost),
        arg(canceled),
        arg(json(&queued_progress())),
    ];
    let reaped: usize = store.run(Op::Reap, args).await?;
    if reaped > 0 {
        tracing::info!(jobs = reaped, "reclaimed the jobs of lost workers");
    }
    advertise(b, b.registrar.capabilities()).await
}

async fn advertise(b: &SharedBook, caps: &Capabilities) -> Result<()> {
    let seen_ms = SystemTime::now().duration_since(UNIX_EPOCH).unwrap_or_default().as_millis() as u64;
    let advert = json(&Advert { seen_ms, capabilities: caps.clone() });
    let mut conn = b.store.conn();
    let _: () =
        conn.hset(b.store.key(&["workers"]), &b.worker, advert).await.map_err(|e| b.store.unavailable(e))?;
    Ok(())
}
