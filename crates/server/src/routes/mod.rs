//! HTTP handlers, one file per resource.

pub mod batches;
pub mod registrations;
pub mod system;
pub mod ui;

use super::state::AppState;
use super::upload::{Part, collect_parts};
use crate::api_error::ApiError;
use crate::error::{Error, ErrorCode};
use axum::extract::{FromRequest, Multipart, Request};
use axum::http::{HeaderMap, header};
use std::collections::BTreeMap;

/// The common start of every upload: multipart required, server accepting, parts read.
pub async fn read_upload(state: &AppState, req: Request) -> Result<BTreeMap<String, Part>, ApiError> {
    require_multipart(req.headers())?;
    if !state.engine.accepting() {
        return Err(ApiError::new(
            ErrorCode::ShuttingDown,
            "the server is shutting down and takes no new jobs",
        ));
    }
    let mp = Multipart::from_request(req, state).await.map_err(|e| {
        ApiError(Error::new(
            ErrorCode::InvalidArgument,
            format!("malformed multipart body: {}", e.body_text()),
        ))
    })?;
    Ok(collect_parts(mp, state.settings.server.body_limit_mib).await?)
}

/// Uploads must be multipart/form-data; anything else is 415 with what to send instead.
pub fn require_multipart(headers: &HeaderMap) -> Result<(), ApiError> {
    let ct = headers.get(header::CONTENT_TYPE).and_then(|v| v.to_str().ok()).unwrap_or("");
    if ct.to_ascii_lowercase().starts_with("multipart/form-data") {
        Ok(())
    } else {
        Err(ApiError(
            Error::new(
                ErrorCode::UnsupportedFormat,
                format!(
                    "content type {:?} is not accepted: send multipart/form-data with parts \"source\", \"target\" and optionally \"options\"",
                    if ct.is_empty() { "(none)" } else { ct }
                ),
            )
            .with("content_type", ct),
        ))
    }
}
