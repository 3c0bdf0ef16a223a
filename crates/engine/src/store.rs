//! The job store: records by id, batches, change notifications, and eviction by age and memory.
//! Shared by the server (reads, creates, cancels) and the worker thread (progress, results).
//! Readers take a copy of a record (cheap: the plan and the products are shared) and build
//! their views outside the lock.

use super::job::{BatchId, JobId, JobRecord, JobStage, JobStatus, Progress};
use crate::error::{Error, ErrorCode, Result};
use crate::worker::{Claimed, Ending, JobBook};
use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::Receiver;
use std::sync::{Arc, Mutex};
use std::time::{Duration, SystemTime};
use tokio::sync::watch;

struct Entry {
    record: JobRecord,
    changed: watch::Sender<u64>,
}

struct State {
    jobs: HashMap<JobId, Entry>,
    /// Each batch's jobs in submission order: the one place batch membership is kept.
    batches: HashMap<BatchId, Vec<JobId>>,
    batch_order: VecDeque<BatchId>,
    /// Ids evicted, oldest first, so their lookups answer 410 instead of 404.
    evicted: VecDeque<JobId>,
    evicted_set: std::collections::HashSet<JobId>,
}

pub struct JobStore {
    state: Mutex<State>,
    ttl: Duration,
    budget_bytes: usize,
}

/// How many evicted ids are remembered as "expired" before they become unknown.
const TOMBSTONES: usize = 100_000;
/// How many batches are remembered (oldest forgotten first).
const MAX_BATCHES: usize = 10_000;

impl JobStore {
    pub fn new(ttl: Duration, budget_bytes: usize) -> Self {
        JobStore {
            state: Mutex::new(State {
                jobs: HashMap::new(),
                batches: HashMap::new(),
                batch_order: VecDeque::new(),
                evicted: VecDeque::new(),
                evicted_set: Default::default(),
            }),
            ttl,
            budget_bytes,
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        // A panic while holding the lock must not take the store down with it.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Add jobs, and their batch when they form one, at once.
    pub fn insert_all(&self, records: Vec<JobRecord>, batch: Option<BatchId>) {
        let mut st = self.lock();
        let ids: Vec<JobId> = records.iter().map(|r| r.id.clone()).collect();
        for record in records {
            let (tx, _) = watch::channel(record.version);
            st.jobs.insert(record.id.clone(), Entry { record, changed: tx });
        }
        if let Some(b) = batch {
            st.batch_order.push_back(b.clone());
            st.batches.insert(b, ids);
            while st.batch_order.len() > MAX_BATCHES {
                if let Some(old) = st.batch_order.pop_front() {
                    st.batches.remove(&old);
                }
            }
        }
    }

    /// Take back jobs that were never queued (their submission was refused): they leave no
    /// trace, and nothing else is touched.
    pub fn withdraw(&self, ids: &[JobId], batch: Option<&str>) {
        let mut st = self.lock();
        for id in ids {
            st.jobs.remove(id);
        }
        if let Some(b) = batch {
            st.batches.remove(b);
            st.batch_order.retain(|x| x != b);
        }
    }

    /// A batch's jobs in submission order; 404 for unknown batches.
    pub fn batch(&self, id: &str) -> Result<Vec<JobId>> {
        self.lock()
            .batches
            .get(id)
            .cloned()
            .ok_or_else(|| Error::new(ErrorCode::NotFound, format!("no batch with id {id}")).with("id", id))
    }

    /// A copy of the record (cheap), to build views from outside the lock.
    pub fn get(&self, id: &str) -> Result<JobRecord> {
        self.read(id, |r| r.clone())
    }

    /// 404 for ids never seen, 410 for evicted ones.
    fn missing(st: &State, id: &str) -> Error {
        if st.evicted_set.contains(id) {
            Error::new(ErrorCode::Expired, format!("job {id} finished and its result was evicted"))
                .with("id", id)
        } else {
            Error::new(ErrorCode::NotFound, format!("no job with id {id}")).with("id", id)
        }
    }

    /// Read a record through `f`.
    pub fn read<T>(&self, id: &str, f: impl FnOnce(&JobRecord) -> T) -> Result<T> {
        let st = self.lock();
        match st.jobs.get(id) {
            Some(e) => Ok(f(&e.record)),
            None => Err(Self::missing(&st, id)),
        }
    }

    /// Change a record through `f` and notify watchers.
    pub fn update<T>(&self, id: &str, f: impl FnOnce(&mut JobRecord) -> T) -> Result<T> {
        let mut st = self.lock();
        let Some(e) = st.jobs.get_mut(id) else { return Err(Self::missing(&st, id)) };
        let out = f(&mut e.record);
        e.record.version += 1;
        let _ = e.changed.send(e.record.version);
        Ok(out)
    }

    pub fn set_progress(&self, id: &str, progress: Progress) {
        let _ = self.update(id, |r| r.progress = progress);
    }

    /// A receiver that wakes on every change of the job.
    pub fn subscribe(&self, id: &str) -> Result<watch::Receiver<u64>> {
        let st = self.lock();
        match st.jobs.get(id) {
            Some(e) => Ok(e.changed.subscribe()),
            None => Err(Self::missing(&st, id)),
        }
    }

    /// Cancel every job matching `pred` (shutdown): their error is `shutting_down`, which
    /// tells clients the job itself was fine and can be sent again (to this server once it is
    /// back, or to another).
    pub fn cancel_where(&self, pred: impl Fn(&JobRecord) -> bool, reason: &str) {
        let mut st = self.lock();
        for e in st.jobs.values_mut() {
            if pred(&e.record) {
                mark_canceled(&mut e.record, ErrorCode::ShuttingDown, reason);
                e.record.version += 1;
                let _ = e.changed.send(e.record.version);
            }
        }
    }

    pub fn count_by_status(&self) -> HashMap<JobStatus, usize> {
        let mut m = HashMap::new();
        for e in self.lock().jobs.values() {
            *m.entry(e.record.status).or_insert(0) += 1;
        }
        m
    }

    /// Bytes held by kept jobs (clouds, results, images), approximately.
    pub fn bytes(&self) -> usize {
        self.lock().jobs.values().map(|e| record_bytes(&e.record)).sum()
    }

    /// Drop finished jobs past their TTL, then the oldest finished ones while over budget.
    /// Jobs still queued or running are never evicted. Returns how many went.
    pub fn evict(&self, now: SystemTime) -> usize {
        let mut st = self.lock();
        let mut finished: Vec<(SystemTime, JobId, usize)> = st
            .jobs
            .values()
            .filter(|e| e.record.status.is_terminal())
            .map(|e| {
                (e.record.finished.unwrap_or(e.record.created), e.record.id.clone(), record_bytes(&e.record))
            })
            .collect();
        finished.sort();
        let mut total: usize = st.jobs.values().map(|e| record_bytes(&e.record)).sum();
        let mut gone = Vec::new();
        for (when, id, bytes) in finished {
            let expired = now.duration_since(when).unwrap_or_default() >= self.ttl;
            if expired || total > self.budget_bytes {
                total = total.saturating_sub(bytes);
                gone.push(id);
            }
        }
        for id in &gone {
            st.jobs.remove(id);
            if st.evicted_set.insert(id.clone()) {
                st.evicted.push_back(id.clone());
            }
        }
        while st.evicted.len() > TOMBSTONES {
            if let Some(old) = st.evicted.pop_front() {
                st.evicted_set.remove(&old);
            }
        }
        gone.len()
    }
}

/// Cancel a job that has not finished: status, time, the error (`code` says by whom: the
/// client, `canceled`, or the server's shutdown), and the flag a running job polls.
pub fn mark_canceled(r: &mut JobRecord, code: ErrorCode, reason: &str) {
    if r.status.is_terminal() {
        return;
    }
    r.cancel.store(true, std::sync::atomic::Ordering::Release);
    r.status = JobStatus::Canceled;
    r.finished = Some(SystemTime::now());
    r.error = Some(Error::new(code, format!("canceled: {reason}")));
    r.progress.stage = JobStage::Canceled;
}

fn record_bytes(r: &JobRecord) -> usize {
    r.input.as_ref().map_or(0, |i| i.approx_bytes())
        + r.output.as_ref().map_or(0, |o| o.approx_bytes())
        + r.image_data.values().map(|i| i.len()).sum::<usize>()
        + 512
}

/// The in-memory store as the worker's job book: batches come from the batcher thread.
pub struct MemoryBook {
    pub store: Arc<JobStore>,
    pub batches: Mutex<Receiver<Vec<JobId>>>,
    /// Exponential moving average of seconds per job, in microseconds (for Retry-After).
    pub avg_job_us: Arc<AtomicU64>,
}

impl JobBook for MemoryBook {
    fn next_batch(&self) -> Option<Vec<Claimed>> {
        let ids = self.batches.lock().unwrap_or_else(|p| p.into_inner()).recv().ok()?;
        Some(
            ids.into_iter()
                .filter_map(|id| {
                    let (plan, cancel) =
                        self.store.read(&id, |r| (r.input.clone(), r.cancel.clone())).ok()?;
                    let plan = plan.ok_or_else(|| Error::internal(format!("job {id} has no plan")));
                    Some(Claimed { id, plan, cancel })
                })
                .collect(),
        )
    }

    fn begin(&self, id: &str) -> bool {
        self.store
            .update(id, |r| {
                let go = r.status == JobStatus::Queued && !r.cancel.load(Ordering::Acquire);
                if go {
                    r.status = JobStatus::Running;
                    r.started = Some(SystemTime::now());
                    r.attempts = 1;
                }
                go
            })
            .unwrap_or(false)
    }

    fn progress(&self, id: &str, progress: Progress) {
        self.store.set_progress(id, progress);
    }

    fn end(&self, id: &str, ending: Ending, seconds: f64) -> JobStatus {
        // Moving average over about ten jobs, for Retry-After.
        let prev = self.avg_job_us.load(Ordering::Relaxed) as f64;
        self.avg_job_us.store((0.9 * prev + 0.1 * seconds * 1e6) as u64, Ordering::Relaxed);
        // A job evicted meanwhile has nobody left to tell: "not found" is ignored.
        self.store
            .update(id, |r| {
                match ending {
                    Ending::Canceled(why) => mark_canceled(r, ErrorCode::Canceled, &why),
                    _ if r.status.is_terminal() => {}
                    Ending::Failed(e) => {
                        r.finished = Some(SystemTime::now());
                        r.status = JobStatus::Failed;
                        r.error = Some(e);
                        r.progress.stage = JobStage::Failed;
                    }
                    Ending::Succeeded(output, images) => {
                        r.finished = Some(SystemTime::now());
                        r.status = JobStatus::Succeeded;
                        r.output = Some(Arc::new(*output));
                        r.image_data = images;
                        r.progress.stage = JobStage::Succeeded;
                    }
                }
                r.status
            })
            .unwrap_or(JobStatus::Failed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::job::JobSummary;
    use std::sync::atomic::AtomicBool;

    fn record(id: &str, status: JobStatus, finished: Option<SystemTime>) -> JobRecord {
        JobRecord {
            id: id.into(),
            batch: None,
            status,
            progress: Progress::at(JobStage::Queued, 0, 1),
            created: SystemTime::UNIX_EPOCH,
            started: None,
            finished,
            summary: JobSummary::empty(),
            output: None,
            error: None,
            attempts: 0,
            version: 0,
            input: None,
            image_data: Default::default(),
            cancel: Arc::new(AtomicBool::new(false)),
        }
    }

    #[test]
    fn unknown_is_404_and_evicted_is_410() {
        let s = JobStore::new(Duration::from_secs(10), 1 << 30);
        let t0 = SystemTime::UNIX_EPOCH + Duration::from_secs(1000);
        s.insert_all(vec![record("a", JobStatus::Succeeded, Some(t0))], None);
        s.insert_all(vec![record("b", JobStatus::Running, None)], None);
        assert_eq!(s.evict(t0 + Duration::from_secs(5)), 0);
        assert_eq!(s.evict(t0 + Duration::from_secs(11)), 1, "only the finished job expires");
        assert_eq!(s.read("a", |_| ()).unwrap_err().code, ErrorCode::Expired);
        assert_eq!(s.read("zzz", |_| ()).unwrap_err().code, ErrorCode::NotFound);
        assert!(s.read("b", |_| ()).is_ok());
    }

    #[test]
    fn over_budget_drops_oldest_finished_first() {
        let s = JobStore::new(Duration::from_secs(1 << 30), 1200);
        let t = |k: u64| Some(SystemTime::UNIX_EPOCH + Duration::from_secs(k));
        s.insert_all(vec![record("old", JobStatus::Succeeded, t(1))], None);
        s.insert_all(vec![record("new", JobStatus::Failed, t(2))], None);
        s.insert_all(vec![record("live", JobStatus::Queued, None)], None);
        s.evict(SystemTime::UNIX_EPOCH + Duration::from_secs(3));
        assert_eq!(s.read("old", |_| ()).unwrap_err().code, ErrorCode::Expired);
        assert!(s.read("new", |_| ()).is_ok() && s.read("live", |_| ()).is_ok());
    }

    #[test]
    fn updates_notify_subscribers() {
        let s = JobStore::new(Duration::from_secs(10), 1 << 20);
        s.insert_all(vec![record("a", JobStatus::Queued, None)], None);
        let mut rx = s.subscribe("a").unwrap();
        s.update("a", |r| r.status = JobStatus::Running).unwrap();
        assert!(rx.has_changed().unwrap());
        assert_eq!(*rx.borrow_and_update(), 1);
    }

    #[test]
    fn a_withdrawn_submission_leaves_no_trace_and_touches_nothing_else() {
        let s = JobStore::new(Duration::from_secs(10), 1 << 30);
        let t0 = SystemTime::UNIX_EPOCH + Duration::from_secs(1000);
        s.insert_all(vec![record("done", JobStatus::Succeeded, Some(t0))], None);
        s.insert_all(
            vec![record("x", JobStatus::Queued, None), record("y", JobStatus::Queued, None)],
            Some("b".into()),
        );
        assert_eq!(s.batch("b").unwrap(), vec!["x", "y"]);
        s.withdraw(&["x".into(), "y".into()], Some("b"));
        assert_eq!(s.read("x", |_| ()).unwrap_err().code, ErrorCode::NotFound);
        assert_eq!(s.batch("b").unwrap_err().code, ErrorCode::NotFound);
        assert!(s.read("done", |_| ()).is_ok(), "finished jobs of other clients stay");
    }
}
