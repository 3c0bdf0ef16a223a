//! The engine: one worker thread that owns the models and runs jobs, fed by a batcher thread
//! that forms batches from the bounded queue one ahead of it. Geometry runs on the rayon pool,
//! never on the async runtime's threads. The server only submits, reads and cancels.

pub mod config;
pub mod generation;
pub mod job;
pub mod preview;
pub mod queue;
pub mod store;
mod worker;

// The layers below under their usual names.
use gpcr_geometry::{camera, cloud, error, register};
use gpcr_models::{features, generate};

use crate::error::{Error, ErrorCode, Result};
use crate::features::FeatureModels;
use job::{JobId, JobInput, JobRecord, JobStatus, Progress};
use queue::{JobQueue, PushError};
use serde::Serialize;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant, SystemTime};
use store::JobStore;
use utoipa::ToSchema;

/// What the engine reports to whoever keeps metrics (the server's Prometheus registry).
pub trait Telemetry: Send + Sync {
    fn job_finished(&self, _status: JobStatus) {}
    fn stage_seconds(&self, _stage: &str, _seconds: f64) {}
    fn batch_formed(&self, _pairs: usize) {}
    fn diffusion_step(&self, _seconds: f64) {}
}

/// No metrics (CLI, tests).
pub struct NoTelemetry;
impl Telemetry for NoTelemetry {}

#[derive(Debug, Clone)]
pub struct EngineConfig {
    pub queue_capacity: usize,
    pub batch_max_pairs: usize,
    pub batch_window: Duration,
    pub result_ttl: Duration,
    pub memory_budget_bytes: usize,
    pub models: ModelConfig,
}

#[derive(Debug, Clone, Default)]
pub struct ModelConfig {
    /// Diffusers-layout Stable Diffusion folder; empty = generation off.
    pub sd: String,
    pub controlnet: String,
    /// Compute precision of the diffusion models ("f32", "f16", "bf16"; empty = f32).
    pub dtype: String,
    /// DINOv2 weights folder (transformers or torch-hub layout); empty = no `dinov2` features.
    pub dinov2: String,
}

/// One model as `/v1/models` shows it.
#[derive(Debug, Clone, Serialize, ToSchema, PartialEq)]
pub struct ModelInfo {
    pub name: String,
    pub kind: String,
    pub loaded: bool,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub path: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
}

/// What the loaded models allow.
#[derive(Debug, Clone, Serialize, ToSchema, PartialEq)]
pub struct Capabilities {
    pub geometric_registration: bool,
    pub colour_registration: bool,
    pub generation: bool,
    /// Why generation is off, when it is.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub generation_reason: Option<String>,
    /// Image-feature backends this server can run ("color", "keypoints", and "sd" / "dinov2"
    /// when their weights are loaded).
    pub image_features: Vec<String>,
    pub models: Vec<ModelInfo>,
}

impl Capabilities {
    /// The image-feature backends `models` allow.
    pub fn feature_names(models: &FeatureModels) -> Vec<String> {
        use crate::features::ImageBackend as B;
        [B::Color, B::Keypoints, B::Sd, B::Dinov2]
            .into_iter()
            .filter(|b| crate::features::backend::available(*b, models))
            .map(|b| b.as_str().to_string())
            .collect()
    }

    /// Load the configured models. No weights configured is a normal state: the server then
    /// registers geometrically and says so everywhere. Weights configured but unloadable stop
    /// the start (the caller asked for them), with the loader's message naming the file.
    fn load(cfg: &ModelConfig) -> Result<(Self, FeatureModels)> {
        let builtin = ModelInfo {
            name: "fpfh-kcore-ransac-gicp".into(),
            kind: "geometric registration".into(),
            loaded: true,
            path: None,
            reason: None,
        };
        let kind = "coupled image generation (SD 1.5 + depth ControlNet)".to_string();
        let mut models = FeatureModels::default();
        let (reason, diffusion) = if cfg.sd.is_empty() || cfg.controlnet.is_empty() {
            let why = "no diffusion weights configured: set models.sd and models.controlnet \
                       (GPCR_MODELS__SD, GPCR_MODELS__CONTROLNET) to diffusers-layout folders of Stable \
                       Diffusion 1.5 and a depth ControlNet"
                .to_string();
            let info = ModelInfo {
                name: "match-controlnet".into(),
                kind,
                loaded: false,
                path: None,
                reason: Some(why.clone()),
            };
            (Some(why), info)
        } else {
            let dtype = if cfg.dtype.is_empty() { "f32" } else { cfg.dtype.as_str() };
            let dtype = crate::generate::parse_dtype(dtype)
                .map_err(|e| Error::new(ErrorCode::InvalidArgument, format!("models.dtype: {e}")))?;
            let device = crate::generate::default_device();
            let t0 = Instant::now();
            let g =
                crate::generate::Generator::load(cfg.sd.as_ref(), cfg.controlnet.as_ref(), &device, dtype)?;
            tracing::info!(sd = %cfg.sd, controlnet = %cfg.controlnet, seconds = t0.elapsed().as_secs_f64(), "diffusion models loaded");
            models.sd = Some(Arc::new(g));
            let info = ModelInfo {
                name: "match-controlnet".into(),
                kind,
                loaded: true,
                path: Some(format!("{} + {}", cfg.sd, cfg.controlnet)),
                reason: None,
            };
            (None, info)
        };
        let dinov2 = if cfg.dinov2.is_empty() {
            ModelInfo {
                name: "dinov2".into(),
                kind: "image features (DINOv2 ViT, candle-transformers)".into(),
                loaded: false,
                path: None,
                reason: Some("no DINOv2 weights configured: set models.dinov2 (GPCR_MODELS__DINOV2)".into()),
            }
        } else {
            let m = crate::features::dinov2::Dinov2::load(
                cfg.dinov2.as_ref(),
                &crate::generate::default_device(),
            )?;
            models.dinov2 = Some(Arc::new(m));
            ModelInfo {
                name: "dinov2".into(),
                kind: "image features (DINOv2 ViT, candle-transformers)".into(),
                loaded: true,
                path: Some(cfg.dinov2.clone()),
                reason: None,
            }
        };
        let caps = Capabilities {
            geometric_registration: true,
            colour_registration: true,
            generation: models.sd.is_some(),
            generation_reason: reason,
            image_features: Capabilities::feature_names(&models),
            models: vec![builtin, diffusion, dinov2],
        };
        Ok((caps, models))
    }
}

pub struct Engine {
    pub store: Arc<JobStore>,
    queue: Arc<JobQueue>,
    capabilities: Capabilities,
    accepting: AtomicBool,
    /// Exponential moving average of seconds per job, in microseconds (for Retry-After).
    avg_job_us: Arc<AtomicU64>,
    threads: Mutex<Vec<JoinHandle<()>>>,
    running: Arc<AtomicU64>,
}

impl Engine {
    /// Load the configured models and start the threads; fails only when configured weights
    /// cannot be loaded.
    pub fn start(cfg: EngineConfig, telemetry: Arc<dyn Telemetry>) -> Result<Arc<Engine>> {
        Self::start_with_runner(cfg, telemetry, worker::run_job)
    }

    fn start_with_runner(
        cfg: EngineConfig,
        telemetry: Arc<dyn Telemetry>,
        runner: worker::Runner,
    ) -> Result<Arc<Engine>> {
        let (capabilities, models) = Capabilities::load(&cfg.models)?;
        let store = Arc::new(JobStore::new(cfg.result_ttl, cfg.memory_budget_bytes));
        let queue = Arc::new(JobQueue::new(cfg.queue_capacity));
        let avg_job_us = Arc::new(AtomicU64::new(500_000));
        let running = Arc::new(AtomicU64::new(0));
        let idle = Arc::new(AtomicBool::new(true));
        // Rendezvous channel: the batcher holds exactly one formed batch while the worker runs.
        let (tx, rx) = std::sync::mpsc::sync_channel::<Vec<JobId>>(0);
        let batcher = {
            let (queue, idle, telemetry) = (queue.clone(), idle.clone(), telemetry.clone());
            let (max, window) = (cfg.batch_max_pairs, cfg.batch_window);
            std::thread::Builder::new()
                .name("gpcr-batcher".into())
                .spawn(move || {
                    loop {
                        let w = if idle.load(Ordering::Acquire) { window } else { Duration::ZERO };
                        let Some(batch) = queue.next_batch(max, w) else { break };
                        telemetry.batch_formed(batch.len());
                        if tx.send(batch).is_err() {
                            break;
                        }
                    }
                })
                .expect("spawn batcher thread")
        };
        let worker = worker::spawn(worker::WorkerContext {
            runner,
            store: store.clone(),
            batches: rx,
            idle,
            telemetry,
            avg_job_us: avg_job_us.clone(),
            running: running.clone(),
            models: worker::Models { capabilities: capabilities.clone(), features: models },
        });
        let engine = Arc::new(Engine {
            store,
            queue,
            capabilities,
            accepting: AtomicBool::new(true),
            avg_job_us,
            threads: Mutex::new(vec![batcher, worker]),
            running,
        });
        // Eviction of expired and over-budget results, off the request path.
        let weak = Arc::downgrade(&engine);
        std::thread::Builder::new()
            .name("gpcr-evictor".into())
            .spawn(move || {
                while let Some(e) = weak.upgrade() {
                    e.store.evict(SystemTime::now());
                    drop(e);
                    std::thread::sleep(Duration::from_secs(1));
                }
            })
            .expect("spawn evictor thread");
        Ok(engine)
    }

    pub fn capabilities(&self) -> &Capabilities {
        &self.capabilities
    }

    pub fn accepting(&self) -> bool {
        self.accepting.load(Ordering::Acquire)
    }

    pub fn queue_depth(&self) -> usize {
        self.queue.len()
    }

    pub fn queue_capacity(&self) -> usize {
        self.queue.capacity
    }

    pub fn running_jobs(&self) -> u64 {
        self.running.load(Ordering::Acquire)
    }

    /// Seconds a refused client should wait: the queue ahead at the recent pace.
    pub fn retry_after_secs(&self) -> u64 {
        let per_job = self.avg_job_us.load(Ordering::Relaxed) as f64 / 1e6;
        ((self.queue.len() as f64 + 1.0) * per_job).ceil().clamp(1.0, 3600.0) as u64
    }

    /// Queue jobs, all or nothing. `batch` groups them for `GET /v1/batches/{id}`.
    pub fn submit(&self, inputs: Vec<JobInput>, batch: Option<String>) -> Result<Vec<JobId>> {
        if !self.accepting() {
            return Err(Error::new(
                ErrorCode::ShuttingDown,
                "the server is shutting down and takes no new jobs",
            ));
        }
        let now = SystemTime::now();
        let mut queued = Vec::with_capacity(inputs.len());
        let mut ids = Vec::with_capacity(inputs.len());
        for input in inputs {
            let id = uuid::Uuid::new_v4().to_string();
            let key = input.generation.batch_key();
            self.store.insert(JobRecord {
                id: id.clone(),
                batch: batch.clone(),
                status: JobStatus::Queued,
                progress: Progress {
                    stage: "queued".into(),
                    step: 0,
                    total: worker::TOTAL_STEPS,
                    percent: 0.0,
                    queue_position: None,
                },
                created: now,
                started: None,
                finished: None,
                input: Some(Arc::new(input)),
                output: None,
                error: None,
                cancel: Arc::new(AtomicBool::new(false)),
                version: 0,
            });
            queued.push((id.clone(), key));
            ids.push(id);
        }
        match self.queue.push_all(queued) {
            Ok(()) => Ok(ids),
            Err(e) => {
                for id in &ids {
                    let _ = self.store.update(id, |r| {
                        r.status = JobStatus::Canceled;
                        r.input = None;
                        r.finished = Some(SystemTime::now());
                    });
                }
                self.store.evict(SystemTime::now() + Duration::from_secs(1 << 40));
                Err(match e {
                    PushError::Full { len } => Error::new(
                        ErrorCode::QueueFull,
                        format!(
                            "the job queue is full ({len} of {} waiting); retry later",
                            self.queue.capacity
                        ),
                    )
                    .with("retry_after_s", self.retry_after_secs())
                    .with("queue_depth", len),
                    PushError::Closed => Error::new(ErrorCode::ShuttingDown, "the server is shutting down"),
                })
            }
        }
    }

    /// Jobs ahead of `id` while it waits.
    pub fn queue_position(&self, id: &str) -> Option<usize> {
        self.queue.position(id)
    }

    /// Cancel: a queued job leaves the queue at once, a running one stops at its next step.
    /// Finished jobs are left as they are. Returns the status after the call.
    pub fn cancel(&self, id: &str, reason: &str) -> Result<JobStatus> {
        let (status, flag) = self.store.read(id, |r| (r.status, r.cancel.clone()))?;
        if status.is_terminal() {
            return Ok(status);
        }
        flag.store(true, Ordering::Release);
        if self.queue.remove(id) || status == JobStatus::Queued {
            self.store.update(id, |r| mark_canceled(r, reason))?;
            return Ok(JobStatus::Canceled);
        }
        Ok(status)
    }

    /// Stop taking jobs, cancel the queued ones, give running ones `grace` to finish, then
    /// ask them to stop.
    pub fn shutdown(&self, grace: Duration) {
        self.accepting.store(false, Ordering::Release);
        self.queue.close();
        // Queued jobs, including a batch already formed but not started, are canceled now.
        self.store.cancel_where(|r| r.status == JobStatus::Queued, "server shutting down");
        let deadline = Instant::now() + grace;
        while self.running.load(Ordering::Acquire) > 0 && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(20));
        }
        // Anything still running (or formed into a batch but not started) is asked to stop.
        self.store.cancel_where(|r| !r.status.is_terminal(), "server shutting down before the job finished");
        let threads: Vec<JoinHandle<()>> =
            std::mem::take(&mut *self.threads.lock().unwrap_or_else(|p| p.into_inner()));
        for t in threads {
            let _ = t.join();
        }
    }
}

pub(crate) fn mark_canceled(r: &mut JobRecord, reason: &str) {
    if r.status.is_terminal() {
        return;
    }
    r.cancel.store(true, Ordering::Release);
    r.status = JobStatus::Canceled;
    r.finished = Some(SystemTime::now());
    r.error = Some(Error::new(ErrorCode::Canceled, format!("canceled: {reason}")));
    r.progress.stage = "canceled".into();
    r.progress.queue_position = None;
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cloud::PointCloud;
    use crate::cloud::io::{Format, LoadReport};
    use crate::job::{CloudInput, GenerationRequest};
    use crate::register::params::RegistrationParams;

    fn input(n: usize) -> JobInput {
        // A small corner of three planes: enough to register quickly.
        let mut pts = Vec::new();
        for i in 0..n {
            for j in 0..n {
                let (a, b) = (i as f32 * 0.05, j as f32 * 0.05);
                pts.extend([[a, b, 0.0], [a, 0.0, b], [0.0, a, b]]);
            }
        }
        let load = LoadReport {
            format: Format::Xyz,
            has_normals: false,
            has_colors: false,
            sanitize: Default::default(),
        };
        let cloud = |pts: Vec<[f32; 3]>| CloudInput {
            name: "x".into(),
            cloud: PointCloud::from_points(pts),
            load: load.clone(),
        };
        JobInput {
            source: cloud(pts.clone()),
            target: cloud(pts),
            params: RegistrationParams { voxel: Some(0.1), ..Default::default() },
            fusion: Default::default(),
            colour: Default::default(),
            generation: GenerationRequest {
                enabled: false,
                params: crate::generate::GenerationParams {
                    steps: 1,
                    guidance_scale: 1.0,
                    width: 8,
                    height: 8,
                    ..Default::default()
                },
            },
            images: vec!["preview".into()],
        }
    }

    fn engine(capacity: usize) -> Arc<Engine> {
        engine_with(capacity, worker::run_job)
    }

    fn engine_with(capacity: usize, runner: worker::Runner) -> Arc<Engine> {
        Engine::start_with_runner(
            EngineConfig {
                queue_capacity: capacity,
                batch_max_pairs: 4,
                batch_window: Duration::ZERO,
                result_ttl: Duration::from_secs(60),
                memory_budget_bytes: 1 << 30,
                models: ModelConfig::default(),
            },
            Arc::new(NoTelemetry),
            runner,
        )
        .unwrap()
    }

    fn wait_terminal(e: &Engine, id: &str) -> JobStatus {
        for _ in 0..2000 {
            let s = e.store.read(id, |r| r.status).unwrap();
            if s.is_terminal() {
                return s;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        panic!("job {id} never finished");
    }

    #[test]
    fn jobs_run_and_report_generation_off() {
        let e = engine(8);
        let id = e.submit(vec![input(30)], None).unwrap().remove(0);
        assert_eq!(wait_terminal(&e, &id), JobStatus::Succeeded);
        let out = e.store.read(&id, |r| r.output.clone()).unwrap().unwrap();
        assert!(out.images.contains_key("preview"));
        assert!(!out.generation.ran && out.generation.reason.as_deref().unwrap_or("").contains("models.sd"));
        assert!(!e.capabilities().generation);
    }

    #[test]
    fn all_or_nothing_and_shutdown_cancels_queued_with_a_reason() {
        let e = engine(3);
        let refused = e.submit((0..4).map(|_| input(30)).collect(), None).unwrap_err();
        assert_eq!(refused.code, ErrorCode::QueueFull);
        assert!(refused.details.contains_key("retry_after_s"));
        assert_eq!(e.queue_depth(), 0, "a refused batch leaves nothing behind");
        let ids = e.submit((0..3).map(|_| input(60)).collect(), Some("b".into())).unwrap();
        e.shutdown(Duration::from_secs(30));
        let statuses: Vec<JobStatus> = ids.iter().map(|id| e.store.read(id, |r| r.status).unwrap()).collect();
        assert!(statuses.iter().all(|s| s.is_terminal()), "{statuses:?}");
        let canceled: Vec<String> = ids
            .iter()
            .filter_map(|id| e.store.read(id, |r| r.error.as_ref().map(|x| x.message.clone())).unwrap())
            .collect();
        assert!(canceled.iter().all(|m| m.contains("shutting down")), "{canceled:?}");
        assert!(statuses.contains(&JobStatus::Canceled), "queued jobs were canceled: {statuses:?}");
        assert_eq!(e.submit(vec![input(10)], None).unwrap_err().code, ErrorCode::ShuttingDown);
    }

    /// Panics on clouds with exactly 5x5x3 points, runs normally otherwise.
    fn panicky(
        i: &JobInput,
        generated: Option<worker::Generated>,
        obs: &dyn crate::register::pipeline::Observer,
        models: &worker::Models,
    ) -> Result<job::JobOutput> {
        if i.source.cloud.len() == 75 {
            panic!("injected failure");
        }
        worker::run_job(i, generated, obs, models)
    }

    #[test]
    fn a_panicking_job_fails_alone() {
        let e = engine_with(8, panicky);
        let mut empty = input(5);
        empty.source.cloud.points.clear();
        let ids = e.submit(vec![input(5), empty, input(30)], None).unwrap();
        assert_eq!(wait_terminal(&e, &ids[0]), JobStatus::Failed);
        let msg = e.store.read(&ids[0], |r| r.error.as_ref().unwrap().message.clone()).unwrap();
        assert!(msg.contains("panicked") && msg.contains("injected failure"), "{msg}");
        assert_eq!(wait_terminal(&e, &ids[1]), JobStatus::Failed, "an empty cloud is an error, not a panic");
        assert_eq!(wait_terminal(&e, &ids[2]), JobStatus::Succeeded, "the worker lives on");
    }

    fn generating_engine() -> Arc<Engine> {
        let tiny = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/fixtures/generate/tiny");
        Engine::start(
            EngineConfig {
                queue_capacity: 8,
                batch_max_pairs: 4,
                batch_window: Duration::from_millis(200),
                result_ttl: Duration::from_secs(60),
                memory_budget_bytes: 1 << 30,
                models: ModelConfig {
                    sd: format!("{tiny}/sd"),
                    controlnet: format!("{tiny}/controlnet"),
                    ..Default::default()
                },
            },
            Arc::new(NoTelemetry),
        )
        .unwrap()
    }

    fn generation_job(steps: usize) -> JobInput {
        let mut i = input(12);
        i.generation.enabled = true;
        i.generation.params.steps = steps;
        (i.generation.params.width, i.generation.params.height) = (32, 32);
        i
    }

    #[test]
    fn canceling_one_generating_job_leaves_its_batch_mate_running() {
        let e = generating_engine();
        assert!(e.capabilities().generation);
        let ids = e.submit(vec![generation_job(150), generation_job(150)], None).unwrap();
        // Wait until both are generating, then cancel the first.
        let stage = |id: &str| e.store.read(id, |r| (r.progress.stage.clone(), r.progress.step)).unwrap();
        let mut seen = false;
        for _ in 0..2000 {
            let (a, b) = (stage(&ids[0]), stage(&ids[1]));
            if a.0 == "generating" && b.0 == "generating" && a.1 > 0 {
                seen = true;
                break;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        assert!(seen, "both jobs report denoising steps: {:?} {:?}", stage(&ids[0]), stage(&ids[1]));
        assert_eq!(e.cancel(&ids[0], "test").unwrap(), JobStatus::Running);
        assert_eq!(wait_terminal(&e, &ids[0]), JobStatus::Canceled);
        assert_eq!(wait_terminal(&e, &ids[1]), JobStatus::Succeeded, "the batch-mate was not canceled");
        let out = e.store.read(&ids[1], |r| r.output.clone()).unwrap().unwrap();
        assert!(out.generation.ran && out.generation.batch_size == Some(2));
        for name in ["condition", "source", "target", "canvas", "preview"] {
            assert!(out.images.contains_key(name), "{name}");
        }
    }

    #[test]
    fn canceling_every_job_of_a_batch_stops_the_denoising() {
        let e = generating_engine();
        let id = e.submit(vec![generation_job(999)], None).unwrap().remove(0);
        for _ in 0..2000 {
            if e.store.read(&id, |r| r.progress.step).unwrap() > 0 {
                break;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        let t0 = Instant::now();
        e.cancel(&id, "test").unwrap();
        assert_eq!(wait_terminal(&e, &id), JobStatus::Canceled);
        assert!(t0.elapsed() < Duration::from_secs(5), "stopped within a step or so: {:?}", t0.elapsed());
        let msg = e.store.read(&id, |r| r.error.as_ref().unwrap().message.clone()).unwrap();
        assert!(msg.contains("canceled"), "{msg}");
    }
}
