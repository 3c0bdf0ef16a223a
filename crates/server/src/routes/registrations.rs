//! `/v1/registrations`: submit one pair, poll, wait, stream progress, cancel, fetch images.

use super::read_upload;
use crate::api_error::{ApiError, ApiResult, ErrorBody};
use crate::engine::ImageName;
use crate::engine::job::JobStatus;
use crate::error::{Error, ErrorCode};
use crate::register::aligned_cloud;
use crate::register::result::from_matrix_rows;
use crate::state::AppState;
use crate::upload::{job_from_parts, options_part};
use crate::views::{JobView, job_view};
use axum::Json;
use axum::extract::{Path, Query, Request, State};
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use futures_util::Stream;
use serde::Deserialize;
use std::convert::Infallible;
use std::time::Duration;
use utoipa::IntoParams;

#[derive(Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
pub struct SubmitQuery {
    /// Wait up to this many seconds for the job to finish (bounded by server.max_wait_s).
    pub wait: Option<f64>,
    /// Correspondences listed in the returned view.
    pub correspondences: Option<usize>,
}

#[derive(Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
pub struct ViewQuery {
    /// Correspondences listed (default: all the result kept, `registration.correspondences`
    /// unless the request's `correspondences` option asked for more).
    pub correspondences: Option<usize>,
}

pub async fn view_of(state: &AppState, id: &str, correspondences: Option<usize>) -> Result<JobView, Error> {
    let n = correspondences.unwrap_or(usize::MAX);
    let caps = state.engine.capabilities();
    let record = state.engine.job(id).await?;
    let pos = if record.status == JobStatus::Queued { state.engine.queue_position(id).await? } else { None };
    Ok(job_view(&record, pos, n, caps.generation, caps.generation_reason.as_deref()))
}

fn with_location(status: StatusCode, view: JobView) -> Response {
    let loc = view.links.self_.clone();
    let mut resp = (status, Json(view)).into_response();
    if let Ok(v) = HeaderValue::from_str(&loc) {
        resp.headers_mut().insert(header::LOCATION, v);
    }
    resp
}

/// Wait until the job ends or `secs` pass; true when it ended.
pub async fn wait_for(state: &AppState, id: &str, secs: f64) -> Result<bool, Error> {
    let mut rx = state.engine.subscribe(id).await?;
    let deadline = tokio::time::Instant::now() + Duration::from_secs_f64(secs.max(0.0));
    loop {
        if state.engine.status(id).await?.is_terminal() {
            return Ok(true);
        }
        match tokio::time::timeout_at(deadline, rx.changed()).await {
            Ok(Ok(())) => continue,
            Ok(Err(_)) => return Ok(state.engine.status(id).await.map(|s| s.is_terminal()).unwrap_or(true)),
            Err(_) => return Ok(false),
        }
    }
}

fn wait_seconds(state: &AppState, wait: Option<f64>) -> Result<Option<f64>, Error> {
    match wait {
        None => Ok(None),
        Some(w) if w.is_finite() && w >= 0.0 => Ok(Some(w.min(state.settings.server.max_wait_s as f64))),
        Some(w) => {
            Err(Error::new(ErrorCode::ValidationFailed, format!("wait = {w}: use a number of seconds >= 0"))
                .with("field", "wait"))
        }
    }
}

/// Submit one pair.
#[utoipa::path(
    post, path = "/v1/registrations", tag = "registrations", operation_id = "submitRegistration",
    params(SubmitQuery),
    request_body(content = crate::forms::RegistrationUpload, content_type = "multipart/form-data", description = "Parts `source` and `target` (PLY, PCD, XYZ/CSV, NPY or 16-bit depth PNG), optional `source_color`/`target_color` images and an `options` JSON part (UploadOptions)."),
    responses(
        (status = 202, description = "Queued (or still running after ?wait)", body = JobView, headers(("Location" = String, description = "The job's URL"))),
        (status = 200, description = "Finished within ?wait", body = JobView),
        (status = 400, description = "Unreadable cloud or multipart", body = ErrorBody),
        (status = 401, description = "Missing or wrong bearer token", body = ErrorBody),
        (status = 413, description = "Body or cloud too large", body = ErrorBody),
        (status = 415, description = "Not multipart, or an unknown cloud format", body = ErrorBody),
        (status = 422, description = "Missing part or invalid options", body = ErrorBody),
        (status = 503, description = "Queue full or shutting down", body = ErrorBody, headers(("Retry-After" = u64, description = "Seconds to wait"))),
    )
)]
pub async fn submit(
    State(state): State<AppState>,
    Query(q): Query<SubmitQuery>,
    req: Request,
) -> ApiResult<Response> {
    let wait = wait_seconds(&state, q.wait)?;
    let mut parts = read_upload(&state, req).await?;
    let options = options_part(&mut parts, "options")?.unwrap_or_default();
    let plan = job_from_parts(&state, &mut parts, "", &options).await?;
    if let Some(extra) = parts.keys().next() {
        return Err(ApiError(
            Error::new(
                ErrorCode::ValidationFailed,
                format!(
                    "unexpected part {extra:?}: parts are source, target, source_color, target_color, options"
                ),
            )
            .with("part", extra.clone()),
        ));
    }
    let id = state.engine.submit(vec![plan], false).await?.0.remove(0);
    let finished = match wait {
        Some(secs) => wait_for(&state, &id, secs).await?,
        None => false,
    };
    let view = view_of(&state, &id, q.correspondences).await?;
    Ok(with_location(if finished { StatusCode::OK } else { StatusCode::ACCEPTED }, view))
}

/// A job's status, progress and (once done) result.
#[utoipa::path(
    get, path = "/v1/registrations/{id}", tag = "registrations", operation_id = "getRegistration",
    params(("id" = String, Path, description = "Job id"), ViewQuery),
    responses(
        (status = 400, description = "Invalid query parameters", body = ErrorBody),
        (status = 401, description = "Missing or wrong bearer token (when server.auth_token is set)", body = ErrorBody),
        (status = 200, description = "The job: status, progress, and the result once it succeeded", body = JobView),
        (status = 404, description = "Unknown id", body = ErrorBody),
        (status = 410, description = "Result evicted", body = ErrorBody),
    )
)]
pub async fn get(
    State(state): State<AppState>,
    Path(id): Path<String>,
    Query(q): Query<ViewQuery>,
) -> ApiResult<Json<JobView>> {
    Ok(Json(view_of(&state, &id, q.correspondences).await?))
}

/// Cancel: a queued job is removed, a running one stops at its next step.
#[utoipa::path(
    delete, path = "/v1/registrations/{id}", tag = "registrations", operation_id = "cancelRegistration",
    params(("id" = String, Path, description = "Job id")),
    responses(
        (status = 401, description = "Missing or wrong bearer token (when server.auth_token is set)", body = ErrorBody),
        (status = 200, description = "The job after the request (finished jobs are unchanged)", body = JobView),
        (status = 404, description = "Unknown id", body = ErrorBody),
        (status = 410, description = "Result evicted", body = ErrorBody),
    )
)]
pub async fn cancel(State(state): State<AppState>, Path(id): Path<String>) -> ApiResult<Json<JobView>> {
    state.engine.cancel(&id, "canceled by the client").await?;
    Ok(Json(view_of(&state, &id, None).await?))
}

/// Server-Sent Events: a `progress` event on every change, then `done` with the final view.
#[utoipa::path(
    get, path = "/v1/registrations/{id}/events", tag = "registrations", operation_id = "streamRegistrationEvents",
    params(("id" = String, Path, description = "Job id")),
    responses(
        (status = 401, description = "Missing or wrong bearer token (when server.auth_token is set)", body = ErrorBody),
        (status = 200, description = "text/event-stream of `progress` events (JobView without correspondences) ending with one `done` event", content_type = "text/event-stream", body = String),
        (status = 404, description = "Unknown id", body = ErrorBody),
        (status = 410, description = "Result evicted", body = ErrorBody),
    )
)]
pub async fn events(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<Sse<impl Stream<Item = Result<Event, Infallible>>>> {
    let rx = state.engine.subscribe(&id).await?;
    let stream = futures_util::stream::unfold(
        (state, id, rx, false, String::new()),
        |(state, id, mut rx, ended, last)| async move {
            if ended {
                return None;
            }
            loop {
                if !last.is_empty() && rx.changed().await.is_err() {
                    // The job was evicted: nothing more will happen.
                    return None;
                }
                rx.borrow_and_update();
                let view = view_of(&state, &id, Some(0)).await.ok()?;
                let done = view.status.is_terminal();
                let data = serde_json::to_string(&view).unwrap_or_default();
                // A wake-up without news (the shared store's periodic tick) sends nothing.
                if data == last {
                    continue;
                }
                let event = Event::default().event(if done { "done" } else { "progress" }).data(data.clone());
                return Some((Ok(event), (state, id, rx, done, data)));
            }
        },
    );
    Ok(Sse::new(stream).keep_alive(KeepAlive::new().interval(Duration::from_secs(15))))
}

/// A PNG image of a finished job: `preview` always; `condition`, `source`, `target`, `canvas`
/// when generation ran.
#[utoipa::path(
    get, path = "/v1/registrations/{id}/images/{file}", tag = "registrations", operation_id = "getRegistrationImage",
    params(("id" = String, Path, description = "Job id"), ("file" = String, Path, description = "`preview.png`, `condition.png`, `source.png`, `target.png` or `canvas.png`")),
    responses(
        (status = 401, description = "Missing or wrong bearer token (when server.auth_token is set)", body = ErrorBody),
        (status = 200, description = "PNG image", content_type = "image/png", body = Vec<u8>),
        (status = 404, description = "Unknown job or image", body = ErrorBody),
        (status = 409, description = "The job has not succeeded", body = ErrorBody),
        (status = 410, description = "Result evicted", body = ErrorBody),
    )
)]
pub async fn image(
    State(state): State<AppState>,
    Path((id, file)): Path<(String, String)>,
) -> ApiResult<Response> {
    let name = file.strip_suffix(".png").unwrap_or(&file).to_string();
    let record = state.engine.job(&id).await?;
    let Some(output) = record.output else {
        return Err(not_finished(&id, record.status));
    };
    let png = match name.parse::<ImageName>() {
        Ok(n) if output.images.contains(&n) => state.engine.image(&id, n).await?,
        _ => None,
    };
    match png {
        Some(png) => Ok(([(header::CONTENT_TYPE, "image/png")], png.as_ref().clone()).into_response()),
        None => {
            let have: Vec<String> = output.images.iter().map(|k| k.to_string()).collect();
            let why = if ["condition", "source", "target", "canvas"].contains(&name.as_str())
                && !output.generation.ran
            {
                format!("; generation did not run: {}", output.generation.reason.clone().unwrap_or_default())
            } else {
                String::new()
            };
            Err(ApiError(
                Error::new(
                    ErrorCode::NotFound,
                    format!("job {id} has no image {name:?} (it has {have:?}){why}"),
                )
                .with("image", name),
            ))
        }
    }
}

fn not_finished(id: &str, status: JobStatus) -> ApiError {
    ApiError(
        Error::new(
            ErrorCode::NotReady,
            format!("job {id} is {status}: images and clouds exist once it succeeded"),
        )
        .with("status", status.to_string()),
    )
}

/// Both clouds in the target frame as one binary PLY (source orange, target blue).
#[utoipa::path(
    get, path = "/v1/registrations/{id}/aligned.ply", tag = "registrations", operation_id = "getRegistrationAlignedPly",
    params(("id" = String, Path, description = "Job id")),
    responses(
        (status = 401, description = "Missing or wrong bearer token (when server.auth_token is set)", body = ErrorBody),
        (status = 200, description = "Binary little-endian PLY", content_type = "application/octet-stream", body = Vec<u8>),
        (status = 404, description = "Unknown id", body = ErrorBody),
        (status = 409, description = "The job has not succeeded", body = ErrorBody),
        (status = 410, description = "Result evicted", body = ErrorBody),
    )
)]
pub async fn aligned_ply(State(state): State<AppState>, Path(id): Path<String>) -> ApiResult<Response> {
    let record = state.engine.job(&id).await?;
    let Some(output) = record.output else {
        return Err(not_finished(&id, record.status));
    };
    let (source, target) = state.engine.clouds(&id).await?;
    let bytes = tokio::task::spawn_blocking(move || {
        let t = from_matrix_rows(&output.result.transform);
        crate::cloud::io::encode_ply(&aligned_cloud(&source, &target, &t))
    })
    .await
    .map_err(|e| ApiError(Error::internal(e.to_string())))?;
    Ok((
        [
            (header::CONTENT_TYPE, "application/octet-stream"),
            (header::CONTENT_DISPOSITION, "attachment; filename=\"aligned.ply\""),
        ],
        bytes,
    )
        .into_response())
}
