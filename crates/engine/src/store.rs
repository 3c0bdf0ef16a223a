//! The job store: records by id, batches, change notifications, and eviction by age and memory.
//! Shared by the server (reads, creates, cancels) and the worker thread (progress, results).
//! Readers take a copy of a record (cheap: the plan and the products are shared) and build
//! their views outside the lock.

use super::job::{BatchId, JobId, JobRecord, JobStage, JobStatus, Progress, missing, no_batch};
use crate::error::{Error, ErrorCode, Result};
use crate::registrar::Plan;
use crate::request::ImageName;
use crate::worker::{Claimed, Ending, JobBook};
use std::collections::{BTreeMap, HashMap, VecDeque};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::Receiver;
use std::sync::{Arc, Mutex};
use std::time::{Duration, SystemTime};
use tokio::sync::watch;

struct Entry {
    record: JobRecord,
    /// The plan the worker runs (and `aligned.ply` reads the clouds of).
    plan: Arc<Plan>,
    /// The images' PNG bytes, once the job succeeded.
    images: BTreeMap<ImageName, Arc<Vec<u8>>>,
    /// Set to stop the job: polled by the running job, checked before it starts.
    cancel: Arc<AtomicBool>,
    /// Incremented on every change, so waiters can tell news from old state.
    version: u64,
    changed: watch::Sender<u64>,
}

impl Entry {
    fn touched(&mut self) {
        self.version += 1;
        let _ = self.changed.send(self.version);
    }

    /// Cancel a job that has not finished: status, time, the error (`code` says by whom: the
    /// client, `canceled`, or the server's shutdown), and the flag a running job polls.
    fn cancel(&mut self, code: ErrorCode, reason: &str) {
        let r = &mut self.record;
        if r.status.is_terminal() {
            return;
        }
        self.cancel.store(true, Ordering::Release);
        r.status = JobStatus::Canceled;
        r.finished = Some(SystemTime::now());
        r.error = Some(Error::new(code, format!("canceled: {reason}")));
        r.progress.stage = JobStage::Canceled;
    }

    fn bytes(&self) -> usize {
        self.plan.approx_bytes()
            + self.record.output.as_ref().map_or(0, |o| o.approx_bytes())
            + self.images.values().map(|i| i.len()).sum::<usize>()
            + 512
    }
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

    /// Add jobs with their plans, and their batch when they form one, at once.
    pub fn insert_all(&self, jobs: Vec<(JobRecord, Arc<Plan>)>, batch: Option<BatchId>) {
        let mut st = self.lock();
        let ids: Vec<JobId> = jobs.iter().map(|(r, _)| r.id.clone()).collect();
        for (record, plan) in jobs {
            let (changed, _) = watch::channel(0);
            let cancel = Arc::new(AtomicBool::new(false));
            let entry = Entry { record, plan, images: BTreeMap::new(), cancel, version: 0, changed };
            st.jobs.insert(entry.record.id.clone(), entry);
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
        self.lock().batches.get(id).cloned().ok_or_else(|| no_batch(id))
    }

    /// A copy of the record (cheap), to build views from outside the lock.
    pub fn get(&self, id: &str) -> Result<JobRecord> {
        self.read(id, |r| r.clone())
    }

    /// 404 for ids never seen, 410 for evicted ones.
    fn missing(st: &State, id: &str) -> Error {
        missing(id, st.evicted_set.contains(id))
    }

    fn read_entry<T>(&self, id: &str, f: impl FnOnce(&Entry) -> T) -> Result<T> {
        let st = self.lock();
        match st.jobs.get(id) {
            Some(e) => Ok(f(e)),
            None => Err(Self::missing(&st, id)),
        }
    }

    /// Change an entry through `f` and notify watchers.
    fn update_entry<T>(&self, id: &str, f: impl FnOnce(&mut Entry) -> T) -> Result<T> {
        let mut st = self.lock();
        let Some(e) = st.jobs.get_mut(id) else { return Err(Self::missing(&st, id)) };
        let out = f(e);
        e.touched();
        Ok(out)
    }

    /// Read a record through `f`.
    pub fn read<T>(&self, id: &str, f: impl FnOnce(&JobRecord) -> T) -> Result<T> {
        self.read_entry(id, |e| f(&e.record))
    }

    /// Change a record through `f` and notify watchers.
    pub fn update<T>(&self, id: &str, f: impl FnOnce(&mut JobRecord) -> T) -> Result<T> {
        self.update_entry(id, |e| f(&mut e.record))
    }

    /// The plan a job was submitted with.
    pub fn plan(&self, id: &str) -> Result<Arc<Plan>> {
        self.read_entry(id, |e| e.plan.clone())
    }

    /// One image's PNG bytes, when the job has it.
    pub fn image(&self, id: &str, name: ImageName) -> Result<Option<Arc<Vec<u8>>>> {
        self.read_entry(id, |e| e.images.get(&name).cloned())
    }

    /// Cancel a job: a queued one ends at once (`still_queued`), a running one is asked to stop
    /// and ends at its next step. Returns the status after the call.
    pub fn cancel(&self, id: &str, reason: &str, still_queued: impl FnOnce() -> bool) -> Result<JobStatus> {
        self.update_entry(id, |e| {
            if e.record.status.is_terminal() {
                return e.record.status;
            }
            e.cancel.store(true, Ordering::Release);
            if still_queued() || e.record.status == JobStatus::Queued {
                e.cancel(ErrorCode::Canceled, reason);
            }
            e.record.status
        })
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
                e.cancel(ErrorCode::ShuttingDown, reason);
                e.touched();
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
        self.lock().jobs.values().map(Entry::bytes).sum()
    }

    /// Drop finished jobs past their TTL, then the oldest finished ones while over budget.
    /// Jobs still queued or running are never evicted. Returns how many went.
    pub fn evict(&self, now: SystemTime) -> usize {
        let mut st = self.lock();
        let mut finished: Vec<(SystemTime, JobId, usize)> = st
            .jobs
            .values()
            .filter(|e| e.record.status.is_terminal())
            .map(|e| (e.record.finished.unwrap_or(e.record.created), e.record.id.clone(), e.bytes()))
            .collect();
        finished.sort();
        let mut total: usize = st.jobs.values().map(Entry::bytes).sum();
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
                        self.store.read_entry(&id, |e| (e.plan.clone(), e.cancel.clone())).ok()?;
                    Some(Claimed { id, plan: Ok(plan), cancel })
                })
                .collect(),
        )
    }

    fn begin(&self, id: &str) -> bool {
        self.store
            .update_entry(id, |e| {
                let go = e.record.status == JobStatus::Queued && !e.cancel.load(Ordering::Acquire);
                let r = &mut e.record;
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
            .update_entry(id, |e| {
                match ending {
                    Ending::Canceled(why) => e.cancel(ErrorCode::Canceled, &why),
                    _ if e.record.status.is_terminal() => {}
                    Ending::Failed(error) => {
                        let r = &mut e.record;
                        r.finished = Some(SystemTime::now());
                        r.status = JobStatus::Failed;
                        r.error = Some(error);
                        r.progress.stage = JobStage::Failed;
                    }
                    Ending::Succeeded(output, images) => {
                        let r = &mut e.record;
                        r.finished = Some(SystemTime::now());
                        r.status = JobStatus::Succeeded;
                        r.output = Some(Arc::new(*output));
                        r.progress.stage = JobStage::Succeeded;
                        e.images = images;
                    }
                }
                e.record.status
            })
            .unwrap_or(JobStatus::Failed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cloud::PointCloud;
    use crate::cloud::io::{Format, LoadReport};
    use crate::config::Settings;
    use crate::job::JobSummary;
    use crate::models::{LoadedModels, ModelConfig};
    use crate::registrar::Registrar;
    use crate::request::{CloudInput, Request, RequestDefaults};

    /// A real plan of two ten-point clouds (what the store holds beside each record).
    fn plan() -> Arc<Plan> {
        let models = LoadedModels::load(&ModelConfig::default()).unwrap();
        let registrar = Registrar::new(models, RequestDefaults::from_settings(&Settings::defaults()));
        let cloud = |name: &str| CloudInput {
            name: name.into(),
            cloud: PointCloud::from_points((0..10).map(|i| [i as f32 * 0.1, 0.0, 1.0]).collect()),
            load: LoadReport {
                format: Format::Xyz,
                has_normals: false,
                has_colors: false,
                sanitize: Default::default(),
            },
            upload: None,
        };
        let request = Request {
            source: cloud("s"),
            target: cloud("t"),
            source_image: None,
            target_image: None,
            options: Default::default(),
        };
        Arc::new(registrar.plan(request).unwrap())
    }

    fn job(id: &str, status: JobStatus, finished: Option<SystemTime>) -> (JobRecord, Arc<Plan>) {
        let record = JobRecord {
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
        };
        (record, plan())
    }

    #[test]
    fn unknown_is_404_and_evicted_is_410() {
        let s = JobStore::new(Duration::from_secs(10), 1 << 30);
        let t0 = SystemTime::UNIX_EPOCH + Duration::from_secs(1000);
        s.insert_all(vec![job("a", JobStatus::Succeeded, Some(t0))], None);
        s.insert_all(vec![job("b", JobStatus::Running, None)], None);
        assert_eq!(s.evict(t0 + Duration::from_secs(5)), 0);
        assert_eq!(s.evict(t0 + Duration::from_secs(11)), 1, "only the finished job expires");
        assert_eq!(s.read("a", |_| ()).unwrap_err().code, ErrorCode::Expired);
        assert_eq!(s.read("zzz", |_| ()).unwrap_err().code, ErrorCode::NotFound);
        assert!(s.read("b", |_| ()).is_ok());
    }

    #[test]
    fn over_budget_drops_oldest_finished_first() {
        let one = {
            let probe = JobStore::new(Duration::from_secs(1), usize::MAX);
            probe.insert_all(vec![job("x", JobStatus::Queued, None)], None);
            probe.bytes()
        };
        // Room for two and a half jobs: three are one too many.
        let s = JobStore::new(Duration::from_secs(1 << 30), 5 * one / 2);
        let t = |k: u64| Some(SystemTime::UNIX_EPOCH + Duration::from_secs(k));
        s.insert_all(vec![job("old", JobStatus::Succeeded, t(1))], None);
        s.insert_all(vec![job("new", JobStatus::Failed, t(2))], None);
        s.insert_all(vec![job("live", JobStatus::Queued, None)], None);
        s.evict(SystemTime::UNIX_EPOCH + Duration::from_secs(3));
        assert_eq!(s.read("old", |_| ()).unwrap_err().code, ErrorCode::Expired);
        assert!(s.read("new", |_| ()).is_ok() && s.read("live", |_| ()).is_ok());
    }

    #[test]
    fn updates_notify_subscribers() {
        let s = JobStore::new(Duration::from_secs(10), 1 << 30);
        s.insert_all(vec![job("a", JobStatus::Queued, None)], None);
        let mut rx = s.subscribe("a").unwrap();
        s.update("a", |r| r.status = JobStatus::Running).unwrap();
        assert!(rx.has_changed().unwrap());
        assert_eq!(*rx.borrow_and_update(), 1);
    }

    #[test]
    fn canceling_ends_a_queued_job_and_flags_a_running_one() {
        let s = JobStore::new(Duration::from_secs(10), 1 << 30);
        s.insert_all(vec![job("q", JobStatus::Queued, None), job("r", JobStatus::Running, None)], None);
        assert_eq!(s.cancel("q", "asked", || true).unwrap(), JobStatus::Canceled);
        assert_eq!(s.read("q", |r| r.error.clone()).unwrap().unwrap().code, ErrorCode::Canceled);
        // Running: it stays running until its next step sees the flag.
        assert_eq!(s.cancel("r", "asked", || false).unwrap(), JobStatus::Running);
        assert!(s.read_entry("r", |e| e.cancel.load(Ordering::Acquire)).unwrap());
        // Finished jobs are left as they are.
        assert_eq!(s.cancel("q", "again", || false).unwrap(), JobStatus::Canceled);
    }

    #[test]
    fn a_withdrawn_submission_leaves_no_trace_and_touches_nothing_else() {
        let s = JobStore::new(Duration::from_secs(10), 1 << 30);
        let t0 = SystemTime::UNIX_EPOCH + Duration::from_secs(1000);
        s.insert_all(vec![job("done", JobStatus::Succeeded, Some(t0))], None);
        s.insert_all(
            vec![job("x", JobStatus::Queued, None), job("y", JobStatus::Queued, None)],
            Some("b".into()),
        );
        assert_eq!(s.batch("b").unwrap(), vec!["x", "y"]);
        s.withdraw(&["x".into(), "y".into()], Some("b"));
        assert_eq!(s.read("x", |_| ()).unwrap_err().code, ErrorCode::NotFound);
        assert_eq!(s.batch("b").unwrap_err().code, ErrorCode::NotFound);
        assert!(s.read("done", |_| ()).is_ok(), "finished jobs of other clients stay");
    }
}
