//! Shared state of the HTTP layer.

use super::metrics::Metrics;
use crate::config::Settings;
use crate::engine::Engine;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use tokio::sync::Semaphore;

#[derive(Clone)]
pub struct AppState {
    pub settings: Arc<Settings>,
    pub engine: Arc<Engine>,
    pub metrics: Arc<Metrics>,
    /// Uploads parsed at once (parsing is CPU work).
    pub parse_slots: Arc<Semaphore>,
    /// MiB of `limits.parse_memory_mib` free for uploads being parsed.
    pub parse_memory: Arc<Semaphore>,
    /// False while starting and once shutting down.
    pub ready: Arc<AtomicBool>,
}
