//! `/v1/batches`: many pairs in one upload, admitted all or nothing.

use super::read_upload;
use crate::api_error::{ApiError, ApiResult, ErrorBody};
use crate::error::{Error, ErrorCode};
use crate::state::AppState;
use crate::upload::{job_from_parts, options_part};
use crate::views::{BatchLinks, BatchView};
use axum::Json;
use axum::extract::{Path, Request, State};
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use std::collections::BTreeMap;

async fn batch_view(state: &AppState, id: &str, jobs: Vec<String>) -> Result<BatchView, Error> {
    let mut counts = BTreeMap::new();
    let mut expired = 0;
    for j in &jobs {
        match state.engine.status(j).await {
            Ok(s) => *counts.entry(s.to_string()).or_insert(0) += 1,
            // A store that cannot be reached is not an expired job.
            Err(e) if e.code == ErrorCode::StoreUnavailable => return Err(e),
            Err(_) => expired += 1,
        }
    }
    if expired == jobs.len() && !jobs.is_empty() {
        return Err(Error::new(ErrorCode::Expired, format!("batch {id}: every job's result was evicted"))
            .with("id", id));
    }
    if expired > 0 {
        counts.insert("expired".into(), expired);
    }
    let done =
        counts.iter().all(|(k, _)| matches!(k.as_str(), "succeeded" | "failed" | "canceled" | "expired"));
    Ok(BatchView {
        id: id.to_string(),
        links: BatchLinks {
            self_: format!("/v1/batches/{id}"),
            jobs: jobs.iter().map(|j| format!("/v1/registrations/{j}")).collect(),
        },
        jobs,
        counts,
        done,
    })
}

/// Submit many pairs: parts `source_0`, `target_0`, `source_1`, ... (optional `options` for all,
/// `options_K` per pair, `source_color_K`/`target_color_K`). All are queued or none is.
#[utoipa::path(
    post, path = "/v1/batches", tag = "batches", operation_id = "submitBatch",
    request_body(content = crate::forms::BatchUpload, content_type = "multipart/form-data", description = "Parts source_K and target_K for K = 0, 1, ...; optional options (shared) and options_K."),
    responses(
        (status = 401, description = "Missing or wrong bearer token (when server.auth_token is set)", body = ErrorBody),
        (status = 202, description = "All pairs queued", body = BatchView, headers(("Location" = String, description = "The batch's URL"))),
        (status = 400, description = "A pair's cloud or the multipart body is unreadable (the pair is named; nothing is queued)", body = ErrorBody),
        (status = 413, description = "Body, a cloud or the number of pairs too large", body = ErrorBody),
        (status = 415, description = "Not multipart, or an unknown cloud format", body = ErrorBody),
        (status = 422, description = "No pairs, a missing part or invalid options", body = ErrorBody),
        (status = 503, description = "Queue full or shutting down", body = ErrorBody, headers(("Retry-After" = u64, description = "Seconds to wait"))),
    )
)]
pub async fn submit(State(state): State<AppState>, req: Request) -> ApiResult<Response> {
    let mut parts = read_upload(&state, req).await?;
    let shared = options_part(&mut parts, "options")?;
    let mut inputs = Vec::new();
    let max = state.settings.limits.max_batch_pairs;
    for k in 0.. {
        if !parts.contains_key(&format!("source_{k}")) && !parts.contains_key(&format!("target_{k}")) {
            break;
        }
        if k >= max {
            return Err(ApiError(
                Error::new(
                    ErrorCode::PayloadTooLarge,
                    format!("more than {max} pairs in one batch (limits.max_batch_pairs)"),
                )
                .with("limit", max),
            ));
        }
        let own = options_part(&mut parts, &format!("options_{k}"))?;
        let opts = match (own, &shared) {
            (Some(o), _) => o,
            (None, Some(s)) => s.clone(),
            (None, None) => Default::default(),
        };
        let input = job_from_parts(&state, &mut parts, &format!("_{k}"), &opts).await.map_err(|e| {
            let mut e = e;
            e.message = format!("pair {k}: {}", e.message);
            ApiError(e.with("pair", k))
        })?;
        inputs.push(input);
    }
    if inputs.is_empty() {
        return Err(ApiError(
            Error::new(
                ErrorCode::ValidationFailed,
                "no pairs: send parts source_0, target_0, source_1, target_1, ...",
            )
            .with("part", "source_0"),
        ));
    }
    if let Some(extra) = parts.keys().next() {
        return Err(ApiError(
            Error::new(ErrorCode::ValidationFailed, format!("unexpected part {extra:?}"))
                .with("part", extra.clone()),
        ));
    }
    let (jobs, batch_id) = state.engine.submit(inputs, true).await?;
    let batch_id = batch_id.ok_or_else(|| Error::internal("a batch submission got no batch id"))?;
    let view = batch_view(&state, &batch_id, jobs).await?;
    let mut resp = (StatusCode::ACCEPTED, Json(view)).into_response();
    if let Ok(v) = HeaderValue::from_str(&format!("/v1/batches/{batch_id}")) {
        resp.headers_mut().insert(header::LOCATION, v);
    }
    Ok(resp)
}

/// How the batch's jobs stand.
#[utoipa::path(
    get, path = "/v1/batches/{id}", tag = "batches", operation_id = "getBatch",
    params(("id" = String, Path, description = "Batch id")),
    responses(
        (status = 401, description = "Missing or wrong bearer token (when server.auth_token is set)", body = ErrorBody),
        (status = 200, description = "How the batch's jobs stand", body = BatchView),
        (status = 404, description = "Unknown id", body = ErrorBody),
        (status = 410, description = "Results evicted", body = ErrorBody))
)]
pub async fn get(State(state): State<AppState>, Path(id): Path<String>) -> ApiResult<Json<BatchView>> {
    let jobs = state.engine.batch(&id).await?;
    Ok(Json(batch_view(&state, &id, jobs).await?))
}
