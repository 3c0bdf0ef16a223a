//! Shared state of the HTTP layer.

use super::metrics::Metrics;
use crate::config::Settings;
use crate::engine::Engine;
use crate::engine::job::JobId;
use std::collections::{HashMap, VecDeque};
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex};
use tokio::sync::Semaphore;

#[derive(Clone)]
pub struct AppState {
    pub settings: Arc<Settings>,
    pub engine: Arc<Engine>,
    pub metrics: Arc<Metrics>,
    /// Uploads parsed at once (parsing is CPU work).
    pub parse_slots: Arc<Semaphore>,
    /// False while starting and once shutting down.
    pub ready: Arc<AtomicBool>,
    pub batches: Arc<Mutex<Batches>>,
}

/// Batch id -> its jobs, bounded (oldest forgotten first).
#[derive(Default)]
pub struct Batches {
    map: HashMap<String, Vec<JobId>>,
    order: VecDeque<String>,
}

const MAX_BATCHES: usize = 10_000;

impl Batches {
    pub fn insert(&mut self, id: String, jobs: Vec<JobId>) {
        self.order.push_back(id.clone());
        self.map.insert(id, jobs);
        while self.order.len() > MAX_BATCHES {
            if let Some(old) = self.order.pop_front() {
                self.map.remove(&old);
            }
        }
    }

    pub fn get(&self, id: &str) -> Option<Vec<JobId>> {
        self.map.get(id).cloned()
    }
}
