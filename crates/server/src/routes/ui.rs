//! The browser page: `GET /` and its assets under `/ui/`, embedded in the binary (no CDN, no
//! files on disk), and `/ui/sample/...`, the synthetic pair of `gpcr sample` for "try a sample
//! pair". Served without the bearer token (the page asks for it and sends it on API calls);
//! `server.ui = false` leaves these routes out. Not part of the API description.

use crate::api_error::{ApiError, ApiResult};
use crate::error::{Error, ErrorCode};
use crate::synth::{SamplePair, View, sample_pair};
use axum::Router;
use axum::extract::Path;
use axum::http::header;
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use std::sync::{Arc, OnceLock};

/// One embedded file: its name under `/ui/`, content type and bytes.
struct Asset {
    name: &'static str,
    content_type: &'static str,
    body: &'static str,
}

const INDEX: &str = include_str!("../../ui/index.html");

const ASSETS: &[Asset] = &[
    Asset {
        name: "app.css",
        content_type: "text/css; charset=utf-8",
        body: include_str!("../../ui/app.css"),
    },
    Asset {
        name: "app.js",
        content_type: "text/javascript; charset=utf-8",
        body: include_str!("../../ui/app.js"),
    },
    Asset {
        name: "viewer.js",
        content_type: "text/javascript; charset=utf-8",
        body: include_str!("../../ui/viewer.js"),
    },
    Asset { name: "icon.svg", content_type: "image/svg+xml", body: include_str!("../../ui/icon.svg") },
];

/// The seed of the page's sample pair (the CLI's default too).
const SAMPLE_SEED: u64 = 1;

/// The page's routes (merged into the router when `server.ui` is on).
pub fn routes<S: Clone + Send + Sync + 'static>() -> Router<S> {
    Router::new()
        .route("/", get(index))
        .route("/ui/", get(index))
        .route("/ui/{file}", get(asset))
        .route("/ui/sample/{file}", get(sample_file))
}

async fn index() -> Response {
    (
        [
            (header::CONTENT_TYPE, "text/html; charset=utf-8"),
            (header::CACHE_CONTROL, "no-cache"),
            // Everything the page loads comes from this server.
            (
                header::CONTENT_SECURITY_POLICY,
                "default-src 'self'; img-src 'self' blob: data:; connect-src 'self'; style-src 'self'; script-src 'self'",
            ),
        ],
        INDEX,
    )
        .into_response()
}

async fn asset(Path(file): Path<String>) -> ApiResult<Response> {
    let a = ASSETS.iter().find(|a| a.name == file).ok_or_else(|| {
        ApiError(
            Error::new(ErrorCode::NotFound, format!("the page has no asset {file:?}"))
                .with("path", format!("/ui/{file}")),
        )
    })?;
    Ok(([(header::CONTENT_TYPE, a.content_type), (header::CACHE_CONTROL, "no-cache")], a.body)
        .into_response())
}

/// The sample pair, rendered once on first use (a fraction of a second of ray casting).
fn sample() -> Arc<SamplePair> {
    static PAIR: OnceLock<Arc<SamplePair>> = OnceLock::new();
    PAIR.get_or_init(|| Arc::new(sample_pair(SAMPLE_SEED, true))).clone()
}

/// The files of the sample pair, as `/ui/sample/{file}` names them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum SampleFile {
    Depth(View),
    Color(View),
    Info,
    Truth,
}

impl SampleFile {
    const NAMES: &'static str =
        "source.depth.png, target.depth.png, source.color.png, target.color.png, sample.json, gt.txt";

    fn parse(name: &str) -> Option<SampleFile> {
        Some(match name {
            "source.depth.png" => SampleFile::Depth(View::Source),
            "target.depth.png" => SampleFile::Depth(View::Target),
            "source.color.png" => SampleFile::Color(View::Source),
            "target.color.png" => SampleFile::Color(View::Target),
            "sample.json" => SampleFile::Info,
            "gt.txt" => SampleFile::Truth,
            _ => return None,
        })
    }

    /// Content type and bytes.
    fn render(self, pair: &SamplePair) -> (&'static str, Vec<u8>) {
        match self {
            SampleFile::Depth(view) => ("image/png", pair.depth_png(view)),
            // The page's sample is rendered in colour, so the image is there.
            SampleFile::Color(view) => ("image/png", pair.color_png(view).unwrap_or_default()),
            SampleFile::Info => {
                ("application/json", serde_json::to_vec_pretty(&pair.info()).unwrap_or_default())
            }
            SampleFile::Truth => ("text/plain; charset=utf-8", pair.transform_text().into_bytes()),
        }
    }
}

async fn sample_file(Path(file): Path<String>) -> ApiResult<Response> {
    let which = SampleFile::parse(&file).ok_or_else(|| {
        ApiError(
            Error::new(
                ErrorCode::NotFound,
                format!("the sample pair has no file {file:?}: {}", SampleFile::NAMES),
            )
            .with("path", format!("/ui/sample/{file}")),
        )
    })?;
    let (content_type, bytes) = tokio::task::spawn_blocking(move || which.render(&sample()))
        .await
        .map_err(|e| ApiError(Error::internal(e.to_string())))?;
    Ok(([(header::CONTENT_TYPE, content_type), (header::CACHE_CONTROL, "max-age=3600")], bytes)
        .into_response())
}
