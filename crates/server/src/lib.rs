//! gpcr-server, the HTTP layer (axum): it reads uploads, asks the engine to plan and queue
//! them, and shows jobs, batches and models as its own response types, described by the
//! OpenAPI document. It depends on the engine and the geometry layer's plain types only: the
//! model layer is not among its dependencies, so nothing here can touch a tensor.

pub mod api_error;
pub mod app;
pub mod forms;
pub mod metrics;
pub mod openapi;
pub mod options;
pub mod routes;
pub mod state;
pub mod upload;
pub mod views;

// The layers below under their usual names.
use gpcr_engine::{self as engine, config};
use gpcr_geometry::{camera, cloud, error, register, synth};

use crate::config::{Settings, StoreBackend};
use crate::engine::{Engine, EngineConfig, ModelConfig, RequestDefaults, StoreConfig};
use crate::error::{Error, Result};
use state::AppState;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;
use upload::parse_budget_permits;

/// Build the engine and the application state from settings (also used by tests).
pub fn build_state(settings: Settings) -> Result<AppState> {
    build_state_with_runner(settings, engine::run_plan)
}

/// [`build_state`] with another job runner (tests of the failure paths: a panicking job).
#[doc(hidden)]
pub fn build_state_with_runner(settings: Settings, runner: engine::Runner) -> Result<AppState> {
    let replica = settings.replica_name();
    let metrics = Arc::new(metrics::Metrics::new(&replica));
    let store = match settings.store.backend {
        StoreBackend::Memory => {
            StoreConfig::Memory { budget_bytes: (settings.results.memory_budget_mib * 1024 * 1024) as usize }
        }
        StoreBackend::Redis => StoreConfig::Shared {
            url: settings.store.url.clone(),
            key_prefix: settings.store.key_prefix.clone(),
            visibility_timeout: Duration::from_secs(settings.store.visibility_timeout_s),
            max_attempts: settings.store.max_attempts,
        },
    };
    let engine = Engine::start_with_runner(
        EngineConfig {
            queue_capacity: settings.queue.capacity,
            batch_max_pairs: settings.queue.batch_max_pairs,
            batch_window: Duration::from_millis(settings.queue.batch_window_ms),
            result_ttl: Duration::from_secs(settings.results.ttl_s),
            store,
            role: settings.server.role,
            replica,
            models: model_config(&settings),
            defaults: RequestDefaults::from_settings(&settings),
        },
        metrics.clone(),
        runner,
    )?;
    Ok(AppState {
        parse_slots: Arc::new(tokio::sync::Semaphore::new(settings.server.max_concurrent_parses)),
        parse_memory: Arc::new(tokio::sync::Semaphore::new(parse_budget_permits(&settings))),
        settings: Arc::new(settings),
        engine,
        metrics,
        ready: Arc::new(AtomicBool::new(false)),
    })
}

/// The model folders of the settings (empty = not configured), and how a server operator
/// turns a missing model on.
fn model_config(s: &Settings) -> ModelConfig {
    let dir = |d: &str| (!d.is_empty()).then(|| std::path::PathBuf::from(d));
    ModelConfig {
        sd: dir(&s.models.sd),
        controlnet: dir(&s.models.controlnet),
        unet_lora: dir(&s.models.unet_lora),
        precision: s.models.dtype,
        device: s.models.device,
        generation_hint: "set models.sd and models.controlnet (GPCR_MODELS__SD, GPCR_MODELS__CONTROLNET) to \
                          diffusers-layout folders of Stable Diffusion 1.5 and a depth ControlNet"
            .into(),
        weights: s.models.backend_weights(),
        weights_hint: crate::engine::config::weights_setting_hint,
    }
}

/// Run until SIGTERM or Ctrl-C: readiness goes false, new jobs get 503, running jobs get the
/// grace period, queued ones are canceled with a reason.
pub async fn serve(settings: Settings) -> Result<()> {
    let addr = settings.bind_addr()?;
    let grace = Duration::from_secs(settings.server.shutdown_grace_s);
    let state = build_state(settings)?;
    let listener = tokio::net::TcpListener::bind(addr).await.map_err(|e| {
        Error::new(crate::error::ErrorCode::Io, format!("cannot listen on {addr}: {e}"))
            .with("bind", addr.to_string())
    })?;
    let caps = state.engine.capabilities();
    let (role, backend) = (state.settings.server.role, state.settings.store.backend);
    tracing::info!(%addr, %role, store = %backend, generation = caps.generation, reason = caps.generation_reason.as_deref().unwrap_or(""), "gpcr serving");
    serve_with(listener, state, wait_for_signal(), grace).await
}

/// Serve on `listener` until `stop` completes, then shut down gracefully (tests use this with
/// their own stop signal and an ephemeral port).
pub async fn serve_with(
    listener: tokio::net::TcpListener,
    state: AppState,
    stop: impl std::future::Future<Output = ()> + Send + 'static,
    grace: Duration,
) -> Result<()> {
    state.ready.store(true, Ordering::Release);
    let app = app::router(state.clone());
    let shutdown_state = state.clone();
    axum::serve(listener, app)
        .with_graceful_shutdown(async move {
            stop.await;
            tracing::info!("shutdown requested: no new jobs; running ones get {grace:?}");
            shutdown_state.ready.store(false, Ordering::Release);
            let engine = shutdown_state.engine.clone();
            let _ = tokio::task::spawn_blocking(move || engine.shutdown(grace)).await;
        })
        .await
        .map_err(|e| Error::new(crate::error::ErrorCode::Io, format!("server error: {e}")))
}

async fn wait_for_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! { _ = ctrl_c => {}, _ = term => {} }
}
