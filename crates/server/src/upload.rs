//! Reading multipart uploads into job inputs: parts collected, clouds parsed off the async
//! runtime (a bounded number at a time), options validated. Errors name the part.

use super::options::RequestOptions;
use super::state::AppState;
use crate::cloud::io::{ReadOptions, parse_cloud};
use crate::engine::{CloudInput, Plan, Request, Upload};
use crate::error::{Error, ErrorCode, Result};
use axum::extract::Multipart;
use std::collections::BTreeMap;
use std::sync::Arc;

/// One multipart part: its bytes and the file name the client gave, if any.
pub struct Part {
    pub file_name: Option<String>,
    pub bytes: Vec<u8>,
}

/// Read every part into memory (the body limit layer bounds the total).
pub async fn collect_parts(mut mp: Multipart) -> Result<BTreeMap<String, Part>> {
    let mut parts = BTreeMap::new();
    loop {
        let field = match mp.next_field().await {
            Ok(Some(f)) => f,
            Ok(None) => break,
            Err(e) => return Err(multipart_error(e)),
        };
        let name = field.name().unwrap_or("").to_string();
        let file_name = field.file_name().map(str::to_string);
        let bytes = field.bytes().await.map_err(multipart_error)?;
        if name.is_empty() {
            return Err(
                Error::new(ErrorCode::InvalidArgument, "a multipart part has no name").with("part", "")
            );
        }
        if parts.insert(name.clone(), Part { file_name, bytes: bytes.to_vec() }).is_some() {
            return Err(Error::new(ErrorCode::ValidationFailed, format!("part {name:?} appears twice"))
                .with("part", name));
        }
    }
    Ok(parts)
}

fn multipart_error(e: axum::extract::multipart::MultipartError) -> Error {
    let status = e.status();
    if status == axum::http::StatusCode::PAYLOAD_TOO_LARGE {
        return Error::new(ErrorCode::PayloadTooLarge, format!("request body too large: {}", e.body_text()));
    }
    // The body-timeout layer ends a slow upload by failing the body stream; multipart then
    // reports a read failure. Say what happened: the upload took too long.
    if timed_out(&e) {
        return Error::new(
            ErrorCode::RequestTimeout,
            "the upload did not arrive within server.upload_timeout_s; send it faster or raise the setting",
        );
    }
    Error::new(ErrorCode::InvalidArgument, format!("malformed multipart body: {}", e.body_text()))
}

/// Whether the body-timeout layer's error is somewhere in the chain.
fn timed_out(e: &(dyn std::error::Error + 'static)) -> bool {
    let mut cur = Some(e);
    while let Some(err) = cur {
        if err.is::<tower_http::timeout::TimeoutError>() {
            return true;
        }
        cur = err.source();
    }
    false
}

/// Parse one cloud part on a blocking thread, holding one of the parse permits.
async fn parse_part(state: &AppState, part_name: &str, part: Part, opts: ReadOptions) -> Result<CloudInput> {
    let _permit = state.parse_slots.acquire().await.map_err(|_| Error::internal("parse slots closed"))?;
    let shown = part.file_name.clone().unwrap_or_else(|| part_name.to_string());
    let pname = part_name.to_string();
    let parsed = tokio::task::spawn_blocking(move || {
        parse_cloud(&shown, &part.bytes, &opts)
            .map(|c| (c, Upload { file_name: shown, bytes: part.bytes, read: opts }))
    })
    .await
    .map_err(|e| Error::internal(format!("parsing task failed: {e}")))?;
    match parsed {
        Ok(((cloud, load), upload)) => Ok(CloudInput {
            name: format!("{pname} ({})", upload.file_name),
            cloud,
            load,
            upload: Some(Arc::new(upload)),
        }),
        Err(mut e) => {
            e.message = format!("part {pname}: {}", e.message);
            Err(e.with("part", pname))
        }
    }
}

/// Plan one job from the parts named `source{suffix}`, `target{suffix}` (and their optional
/// `*_color{suffix}` colour images) with `options`: the clouds parsed, the images decoded, and
/// the engine's plan (every check and decision) made before anything is queued.
pub async fn job_from_parts(
    state: &AppState,
    parts: &mut BTreeMap<String, Part>,
    suffix: &str,
    options: &RequestOptions,
) -> Result<Plan> {
    let depth_scale = options.depth_scale()?;
    let (source_k, target_k) = (options.intrinsics(true)?, options.intrinsics(false)?);
    let mut take = |name: String| {
        parts.remove(&name).ok_or_else(|| {
            Error::new(
                ErrorCode::ValidationFailed,
                format!("missing part {name:?}: send the clouds as multipart parts {name:?}"),
            )
            .with("part", name)
        })
    };
    let source = take(format!("source{suffix}"))?;
    let target = take(format!("target{suffix}"))?;
    let source_color = parts.remove(&format!("source_color{suffix}")).map(|p| p.bytes);
    let target_color = parts.remove(&format!("target_color{suffix}")).map(|p| p.bytes);
    let decode = |name: String, bytes: &Option<Vec<u8>>| -> Result<Option<image::RgbImage>> {
        bytes
            .as_ref()
            .map(|b| {
                image::load_from_memory(b).map(|i| i.to_rgb8()).map_err(|e| {
                    Error::new(
                        ErrorCode::UnsupportedFormat,
                        format!("part {name}: not a PNG/JPEG colour image: {e}"),
                    )
                    .with("part", name.clone())
                })
            })
            .transpose()
    };
    let source_image = decode(format!("source_color{suffix}"), &source_color)?;
    let target_image = decode(format!("target_color{suffix}"), &target_color)?;
    let read = |intrinsics, color: Option<Vec<u8>>| ReadOptions {
        intrinsics,
        depth_scale,
        depth_trunc: None,
        color_image: color,
        max_points: state.settings.limits.max_points,
    };
    let (sname, tname) = (format!("source{suffix}"), format!("target{suffix}"));
    let (src, tgt) = tokio::join!(
        parse_part(state, &sname, source, read(source_k, source_color)),
        parse_part(state, &tname, target, read(target_k, target_color)),
    );
    let request =
        Request { source: src?, target: tgt?, source_image, target_image, options: options.choices() };
    state.engine.plan(request)
}

/// The shared `options` part, if any.
pub fn options_part(parts: &mut BTreeMap<String, Part>, name: &str) -> Result<Option<RequestOptions>> {
    parts.remove(name).map(|p| RequestOptions::parse(&p.bytes)).transpose()
}
