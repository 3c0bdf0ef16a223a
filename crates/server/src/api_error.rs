//! Every non-2xx answer: one JSON body `{"error": {"code", "message", "details"}}` with the
//! status from the error table, plus `Retry-After` where the table's code calls for it.

use crate::error::{Error, ErrorCode};
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use utoipa::ToSchema;

/// The error body, as the OpenAPI document describes it.
#[derive(Serialize, ToSchema)]
#[schema(examples(json!({"error": {"code": "invalid_argument", "message": "part source: source.png: a depth image needs camera intrinsics: pass --intrinsics fx,fy,cx,cy", "details": {"file": "source.png", "field": "intrinsics", "part": "source"}}})))]
pub struct ErrorBody {
    pub error: ErrorDetail,
}

#[derive(Serialize, ToSchema)]
pub struct ErrorDetail {
    /// Stable snake_case code (see the README's error table).
    #[schema(schema_with = error_code_schema)]
    pub code: String,
    pub message: String,
    #[schema(value_type = Object)]
    pub details: serde_json::Map<String, serde_json::Value>,
}

/// The error table's codes as a string enum, so generated clients can match on them.
fn error_code_schema() -> utoipa::openapi::Object {
    use utoipa::openapi::{ObjectBuilder, Type};
    ObjectBuilder::new()
        .schema_type(Type::String)
        .enum_values(Some(ErrorCode::ALL.iter().map(|c| c.as_str())))
        .description(Some("Stable snake_case code (see the README's error table)"))
        .examples([serde_json::json!("invalid_point_cloud")])
        .build()
}

/// An [`Error`] on its way out of a handler.
pub struct ApiError(pub Error);

impl From<Error> for ApiError {
    fn from(e: Error) -> Self {
        ApiError(e)
    }
}

impl ApiError {
    pub fn new(code: ErrorCode, message: impl Into<String>) -> Self {
        ApiError(Error::new(code, message))
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let e = self.0;
        let status = StatusCode::from_u16(e.code.http_status()).unwrap_or(StatusCode::INTERNAL_SERVER_ERROR);
        let retry = e.details.get("retry_after_s").and_then(|v| v.as_u64());
        let mut resp = (status, axum::Json(e.to_json())).into_response();
        if let Some(secs) = retry.or(match e.code {
            ErrorCode::QueueFull | ErrorCode::ShuttingDown => Some(5),
            ErrorCode::StoreUnavailable => Some(2),
            _ => None,
        }) && let Ok(v) = HeaderValue::from_str(&secs.to_string())
        {
            resp.headers_mut().insert(header::RETRY_AFTER, v);
        }
        if e.code == ErrorCode::Unauthorized {
            resp.headers_mut().insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
        }
        resp
    }
}

pub type ApiResult<T> = Result<T, ApiError>;
