//! The bounded job queue and how batches are formed from it.
//!
//! Jobs whose generation settings agree share a batch key and are denoised in lockstep; jobs
//! without generation run one at a time. Batches are formed on their own thread, one ahead of
//! the worker, and only an idle worker waits a short window for batch-mates.

use super::job::JobId;
use std::collections::VecDeque;
use std::sync::{Condvar, Mutex};
use std::time::{Duration, Instant};

struct Queued<K> {
    id: JobId,
    key: Option<K>,
}

struct State<K> {
    items: VecDeque<Queued<K>>,
    closed: bool,
}

/// The queue, generic over the batch key (the engine's is `registrar::BatchKey`).
pub struct JobQueue<K> {
    state: Mutex<State<K>>,
    wake: Condvar,
    pub capacity: usize,
}

/// Why a push was refused.
#[derive(Debug, PartialEq, Eq)]
pub enum PushError {
    Full { len: usize },
    Closed,
}

impl<K: PartialEq + Clone> JobQueue<K> {
    pub fn new(capacity: usize) -> Self {
        JobQueue {
            state: Mutex::new(State { items: VecDeque::new(), closed: false }),
            wake: Condvar::new(),
            capacity,
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State<K>> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    #[cfg(test)]
    pub fn push(&self, id: JobId, key: Option<K>) -> Result<(), PushError> {
        self.push_all(vec![(id, key)])
    }

    /// All or nothing: either every job is queued or none is.
    pub fn push_all(&self, jobs: Vec<(JobId, Option<K>)>) -> Result<(), PushError> {
        let mut st = self.lock();
        if st.closed {
            return Err(PushError::Closed);
        }
        if st.items.len() + jobs.len() > self.capacity {
            return Err(PushError::Full { len: st.items.len() });
        }
        st.items.extend(jobs.into_iter().map(|(id, key)| Queued { id, key }));
        self.wake.notify_all();
        Ok(())
    }

    /// Take a queued job out (cancellation). False when it was no longer queued.
    pub fn remove(&self, id: &str) -> bool {
        let mut st = self.lock();
        let before = st.items.len();
        st.items.retain(|q| q.id != id);
        before != st.items.len()
    }

    /// Jobs ahead of `id`, if it is queued.
    pub fn position(&self, id: &str) -> Option<usize> {
        self.lock().items.iter().position(|q| q.id == id)
    }

    pub fn len(&self) -> usize {
        self.lock().items.len()
    }

    /// Refuse new jobs and hand back the ones still waiting.
    pub fn close(&self) -> Vec<JobId> {
        let mut st = self.lock();
        st.closed = true;
        self.wake.notify_all();
        st.items.drain(..).map(|q| q.id).collect()
    }

    /// Block until jobs are available and return the next batch: the oldest job, plus (when it
    /// has a batch key) up to `max - 1` later jobs with the same key. When `window` is non-zero
    /// and the batch is not full, wait up to `window` for more batch-mates. `None` once closed.
    pub fn next_batch(&self, max: usize, window: Duration) -> Option<Vec<JobId>> {
        let mut st = self.lock();
        while st.items.is_empty() {
            if st.closed {
                return None;
            }
            st = self.wake.wait(st).unwrap_or_else(|p| p.into_inner());
        }
        let key = st.items.front().and_then(|q| q.key.clone());
        if let Some(k) = &key
            && !window.is_zero()
        {
            let deadline = Instant::now() + window;
            loop {
                let mates = st.items.iter().filter(|q| q.key.as_ref() == Some(k)).count();
                let now = Instant::now();
                if mates >= max || now >= deadline || st.closed {
                    break;
                }
                st = self.wake.wait_timeout(st, deadline - now).unwrap_or_else(|p| p.into_inner()).0;
                if st.items.front().and_then(|q| q.key.as_ref()) != Some(k) {
                    break; // the leading job was canceled meanwhile: form the batch from what is there
                }
            }
        }
        let first = st.items.pop_front()?;
        let mut batch = vec![first.id];
        if let Some(k) = key {
            let mut i = 0;
            while i < st.items.len() && batch.len() < max.max(1) {
                if st.items[i].key.as_ref() == Some(&k) {
                    if let Some(q) = st.items.remove(i) {
                        batch.push(q.id);
                    }
                } else {
                    i += 1;
                }
            }
        }
        Some(batch)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bounded_and_all_or_nothing() {
        let q = JobQueue::<String>::new(2);
        q.push("a".into(), None).unwrap();
        assert_eq!(q.push_all(vec![("b".into(), None), ("c".into(), None)]), Err(PushError::Full { len: 1 }));
        assert_eq!(q.len(), 1, "nothing of the refused batch was queued");
        q.push("b".into(), None).unwrap();
        assert_eq!(q.position("b"), Some(1));
        assert!(q.remove("a") && !q.remove("a"));
        assert_eq!(q.position("b"), Some(0));
    }

    #[test]
    fn batches_group_equal_keys_in_order() {
        let q = JobQueue::<String>::new(10);
        let k = Some("20|512x512|ddim".to_string());
        q.push("g1".into(), k.clone()).unwrap();
        q.push("plain".into(), None).unwrap();
        q.push("g2".into(), k.clone()).unwrap();
        q.push("other".into(), Some("4|64x64|ddim".into())).unwrap();
        q.push("g3".into(), k).unwrap();
        assert_eq!(q.next_batch(2, Duration::ZERO).unwrap(), vec!["g1", "g2"]);
        assert_eq!(q.next_batch(2, Duration::ZERO).unwrap(), vec!["plain"]);
        assert_eq!(q.next_batch(2, Duration::ZERO).unwrap(), vec!["other"]);
        assert_eq!(q.next_batch(2, Duration::ZERO).unwrap(), vec!["g3"]);
        assert!(q.close().is_empty());
        assert_eq!(q.next_batch(2, Duration::ZERO), None);
    }

    #[test]
    fn idle_window_waits_for_batch_mates() {
        let q = std::sync::Arc::new(JobQueue::<String>::new(10));
        let k = Some("k".to_string());
        q.push("a".into(), k.clone()).unwrap();
        let q2 = q.clone();
        let pusher = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(20));
            q2.push("b".into(), Some("k".into())).unwrap();
        });
        let batch = q.next_batch(2, Duration::from_secs(5)).unwrap();
        pusher.join().unwrap();
        assert_eq!(batch, vec!["a", "b"]);
    }
}
