//! HTTP handlers, one file per resource.

pub mod batches;
pub mod registrations;
pub mod system;

use super::error::ApiError;
use crate::error::{Error, ErrorCode};
use axum::http::{HeaderMap, header};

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
