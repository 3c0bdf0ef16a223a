//! The router and its tower layers: request ids, tracing, metrics, auth, CORS, body limits,
//! upload timeouts, panic catching, and JSON errors for unknown routes and methods.

use super::metrics;
use super::routes::{batches, registrations, system, ui};
use super::state::AppState;
use crate::api_error::ApiError;
use crate::error::{Error, ErrorCode};
use axum::Router;
use axum::extract::{DefaultBodyLimit, Request, State};
use axum::http::{HeaderName, HeaderValue, Method, header};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use std::time::Duration;
use tower_http::catch_panic::CatchPanicLayer;
use tower_http::cors::{AllowOrigin, CorsLayer};
use tower_http::request_id::{MakeRequestUuid, PropagateRequestIdLayer, SetRequestIdLayer};
use tower_http::timeout::RequestBodyTimeoutLayer;
use tower_http::trace::TraceLayer;

pub fn router(state: AppState) -> Router {
    let s = state.settings.clone();
    let request_id = HeaderName::from_static("x-request-id");
    let api = Router::new()
        .route("/v1/registrations", axum::routing::post(registrations::submit))
        .route("/v1/registrations/{id}", get(registrations::get).delete(registrations::cancel))
        .route("/v1/registrations/{id}/events", get(registrations::events))
        .route("/v1/registrations/{id}/images/{file}", get(registrations::image))
        .route("/v1/registrations/{id}/aligned.ply", get(registrations::aligned_ply))
        .route("/v1/batches", axum::routing::post(batches::submit))
        .route("/v1/batches/{id}", get(batches::get))
        .route("/v1/models", get(system::models))
        .route("/readyz", get(system::readyz))
        .route("/metrics", get(system::metrics))
        .route("/openapi.json", get(system::openapi))
        .route_layer(middleware::from_fn_with_state(state.clone(), require_token));
    let page = if s.server.ui { ui::routes() } else { Router::new() };
    Router::new()
        .route("/healthz", get(system::healthz))
        .merge(page)
        .merge(api)
        .fallback(unknown_route)
        .method_not_allowed_fallback(wrong_method)
        .layer(middleware::from_fn_with_state(state.metrics.clone(), metrics::track))
        .layer(DefaultBodyLimit::max((s.server.body_limit_mib * 1024 * 1024) as usize))
        .layer(RequestBodyTimeoutLayer::new(Duration::from_secs(s.server.upload_timeout_s)))
        .layer(cors(&s.server.cors_origins))
        .layer(CatchPanicLayer::custom(|_: Box<dyn std::any::Any + Send>| {
            ApiError(Error::internal("the request handler panicked; the server lives on")).into_response()
        }))
        .layer(middleware::from_fn(json_errors_for_layers))
        .layer(PropagateRequestIdLayer::new(request_id.clone()))
        .layer(TraceLayer::new_for_http().make_span_with(|req: &Request| {
            let id = req.headers().get("x-request-id").and_then(|v| v.to_str().ok()).unwrap_or("");
            tracing::info_span!("request", method = %req.method(), uri = %req.uri(), request_id = %id)
        }))
        .layer(SetRequestIdLayer::new(request_id, MakeRequestUuid))
        .with_state(state)
}

fn cors(origins: &[String]) -> CorsLayer {
    if origins.is_empty() {
        return CorsLayer::new();
    }
    let allow = if origins.iter().any(|o| o == "*") {
        AllowOrigin::any()
    } else {
        AllowOrigin::list(origins.iter().filter_map(|o| HeaderValue::from_str(o).ok()))
    };
    CorsLayer::new()
        .allow_origin(allow)
        .allow_methods([Method::GET, Method::POST, Method::DELETE])
        .allow_headers([header::AUTHORIZATION, header::CONTENT_TYPE])
        .expose_headers([header::LOCATION, header::RETRY_AFTER, HeaderName::from_static("x-request-id")])
}

/// Bearer-token check on every route it wraps (not /healthz); constant-time comparison.
async fn require_token(State(state): State<AppState>, req: Request, next: Next) -> Response {
    let want = state.settings.server.auth_token.as_bytes();
    if want.is_empty() {
        return next.run(req).await;
    }
    let given = req
        .headers()
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "))
        .unwrap_or("")
        .as_bytes();
    if constant_time_eq(given, want) {
        next.run(req).await
    } else {
        ApiError(Error::new(
            ErrorCode::Unauthorized,
            "a valid `Authorization: Bearer <token>` header is required",
        ))
        .into_response()
    }
}

/// Equal-time comparison: the time depends on the lengths only, not on where bytes differ.
pub fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    let mut diff = (a.len() ^ b.len()) as u8 | u8::from(a.len() != b.len());
    for i in 0..a.len().max(b.len()) {
        diff |= a.get(i).copied().unwrap_or(0) ^ b.get(i).copied().unwrap_or(0);
    }
    diff == 0
}

async fn unknown_route(req: Request) -> ApiError {
    ApiError(
        Error::new(ErrorCode::NotFound, format!("no route {} {}", req.method(), req.uri().path()))
            .with("path", req.uri().path().to_string()),
    )
}

async fn wrong_method(req: Request) -> ApiError {
    ApiError(
        Error::new(
            ErrorCode::MethodNotAllowed,
            format!("{} is not allowed on {}", req.method(), req.uri().path()),
        )
        .with("method", req.method().as_str().to_string()),
    )
}

/// Layers (body limit, timeouts) answer with plain-text errors; give them the JSON body too.
async fn json_errors_for_layers(req: Request, next: Next) -> Response {
    let resp = next.run(req).await;
    let status = resp.status();
    let is_json = resp
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with("application/json"));
    if status.is_success() || status.is_redirection() || is_json || status.is_informational() {
        return resp;
    }
    let code = match status.as_u16() {
        413 => ErrorCode::PayloadTooLarge,
        408 => ErrorCode::RequestTimeout,
        404 => ErrorCode::NotFound,
        405 => ErrorCode::MethodNotAllowed,
        415 => ErrorCode::UnsupportedFormat,
        401 => ErrorCode::Unauthorized,
        400 => ErrorCode::InvalidArgument,
        422 => ErrorCode::ValidationFailed,
        _ => ErrorCode::Internal,
    };
    let body = axum::body::to_bytes(resp.into_body(), 64 * 1024).await.unwrap_or_default();
    let text = String::from_utf8_lossy(&body).trim().to_string();
    let message =
        if text.is_empty() { status.canonical_reason().unwrap_or("error").to_string() } else { text };
    let mut out = ApiError(Error::new(code, message)).into_response();
    *out.status_mut() = status;
    out
}

#[cfg(test)]
mod tests {
    #[test]
    fn constant_time_eq_is_equality() {
        use super::constant_time_eq as eq;
        assert!(eq(b"secret", b"secret"));
        assert!(!eq(b"secret", b"secreT") && !eq(b"secret", b"secret2") && !eq(b"", b"x"));
        assert!(eq(b"", b""));
    }
}
