//! Health, readiness, models, metrics and the OpenAPI document.

use crate::api_error::ErrorBody;
use crate::state::AppState;
use crate::views::CapabilitiesView;
use axum::Json;
use axum::extract::State;
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use std::sync::atomic::Ordering;
use utoipa::ToSchema;

#[derive(Serialize, ToSchema)]
#[schema(examples(json!({"status": "ok", "version": "0.1.0"})))]
pub struct Health {
    pub status: String,
    pub version: String,
}

#[derive(Serialize, ToSchema)]
#[schema(examples(json!({"ready": true, "queue_depth": 0, "queue_capacity": 64, "running_jobs": 1, "capabilities": {"generation": false, "generation_reason": "no diffusion weights configured: set models.sd and models.controlnet (GPCR_MODELS__SD, GPCR_MODELS__CONTROLNET) to diffusers-layout folders of Stable Diffusion 1.5 and a depth ControlNet", "backends": [{"name": "color", "available": true}, {"name": "keypoints", "available": true}, {"name": "sd", "available": false, "reason": "no diffusion weights configured: set models.sd and models.controlnet (GPCR_MODELS__SD, GPCR_MODELS__CONTROLNET) to diffusers-layout folders of Stable Diffusion 1.5 and a depth ControlNet"}, {"name": "dinov2", "available": false, "reason": "no DINOv2 weights configured: set models.dinov2 (GPCR_MODELS__DINOV2) to a folder with config.json and model.safetensors, as facebook/dinov2-small ships; `gpcr models sources` says where to get them"}, {"name": "alike", "available": false, "reason": "no ALIKE weights configured: set models.alike (GPCR_MODELS__ALIKE) to the authors' folder of alike-{t,s,n,l}.pth (or one of those files) and models.alike_size to one of t, s, n, l; `gpcr models sources` says where to get them"}, {"name": "xfeat", "available": false, "reason": "no XFeat weights configured: set models.xfeat (GPCR_MODELS__XFEAT) to an ONNX export of the authors' weights (such as xfeat_2048_640x360.onnx); `gpcr models sources` says where to get them"}], "image_features": ["color", "keypoints"], "models": [{"name": "fpfh-kcore-ransac-gicp", "kind": "geometric registration", "loaded": true, "device": "cpu", "dtype": "f64"}], "device": "cpu", "dtype": "f32", "device_memory": {"name": "AMD EPYC", "total_bytes": 25769803776_i64, "free_bytes": 21474836480_i64}, "defaults": {"method": "auto", "refine": "auto", "voxel": 0.0, "seed": 0, "correspondences": 1000}}})))]
pub struct Readiness {
    pub ready: bool,
    /// Why not, when not ready.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    pub queue_depth: usize,
    pub queue_capacity: usize,
    pub running_jobs: u64,
    pub capabilities: CapabilitiesView,
}

/// Liveness: answers while the process runs (no authentication).
#[utoipa::path(get, path = "/healthz", tag = "system", operation_id = "getHealth", responses((status = 200, description = "The process is up", body = Health)))]
pub async fn healthz() -> Json<Health> {
    Json(Health { status: "ok".into(), version: env!("CARGO_PKG_VERSION").into() })
}

/// Readiness: 200 when jobs are accepted; says what the loaded models allow (generation on or
/// off, and why).
#[utoipa::path(
    get, path = "/readyz", tag = "system", operation_id = "getReadiness",
    responses((status = 200, description = "Ready to take jobs", body = Readiness), (status = 503, description = "Starting or shutting down", body = Readiness))
)]
pub async fn readyz(State(state): State<AppState>) -> Response {
    let started = state.ready.load(Ordering::Acquire) && state.engine.accepting();
    let store = state.engine.store_ready().await;
    let ready = started && store.is_ok();
    let reason = match (&store, started) {
        (Err(e), _) => Some(e.message.clone()),
        (Ok(()), false) => Some("shutting down or not started".to_string()),
        (Ok(()), true) => None,
    };
    let body = Readiness {
        ready,
        reason,
        queue_depth: state.engine.queue_depth().await.unwrap_or(0),
        queue_capacity: state.engine.queue_capacity(),
        running_jobs: state.engine.running_jobs(),
        capabilities: CapabilitiesView::of(&state.engine.capabilities(), &state.settings.registration),
    };
    let status = if ready { StatusCode::OK } else { StatusCode::SERVICE_UNAVAILABLE };
    (status, Json(body)).into_response()
}

/// The models this server holds and what they allow.
#[utoipa::path(get, path = "/v1/models", tag = "system", operation_id = "listModels", responses(
        (status = 200, description = "The loaded models and what the server can do", body = CapabilitiesView),
        (status = 401, description = "Missing or wrong bearer token (when server.auth_token is set)", body = ErrorBody)))]
pub async fn models(State(state): State<AppState>) -> Json<CapabilitiesView> {
    Json(CapabilitiesView::of(&state.engine.capabilities(), &state.settings.registration))
}

/// Prometheus metrics (text exposition format).
#[utoipa::path(get, path = "/metrics", tag = "system", operation_id = "getMetrics", responses(
        (status = 401, description = "Missing or wrong bearer token (when server.auth_token is set)", body = ErrorBody),
        (status = 200, description = "Prometheus text exposition", content_type = "text/plain", body = String)))]
pub async fn metrics(State(state): State<AppState>) -> Response {
    let m = &state.metrics;
    // Shared gauges (queue depth, store memory) are left as they were when the store does
    // not answer; this replica's own counters are always current.
    if let Ok(depth) = state.engine.queue_depth().await {
        m.queue_depth.set(depth as i64);
    }
    m.jobs_running.set(state.engine.running_jobs() as i64);
    if let Ok(bytes) = state.engine.results_bytes().await {
        m.results_memory.set(bytes as i64);
    }
    for model in &state.engine.capabilities().models {
        m.models_loaded.with_label_values(&[model.name.as_str()]).set(i64::from(model.loaded));
    }
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4; charset=utf-8")], m.render()).into_response()
}

/// This document.
#[utoipa::path(get, path = "/openapi.json", tag = "system", operation_id = "getOpenApi", responses(
        (status = 401, description = "Missing or wrong bearer token (when server.auth_token is set)", body = ErrorBody),
        (status = 200, description = "This OpenAPI 3.1 document", content_type = "application/json", body = Object)))]
pub async fn openapi(State(state): State<AppState>) -> Response {
    let secured = !state.settings.server.auth_token.is_empty();
    ([(header::CONTENT_TYPE, "application/json")], crate::openapi::served_document(secured)).into_response()
}
