//! Reading multipart uploads into job inputs: parts collected, clouds parsed off the async
//! runtime (a bounded number at a time), options validated. Errors name the part.

use super::options::UploadOptions;
use super::state::AppState;
use crate::cloud::io::{
    COLOR_PIXELS_PER_POINT, ReadOptions, color_footprint, decode_color_image, parse_cloud, parse_footprint,
};
use crate::engine::{CloudInput, Plan, Request, Upload};
use crate::error::{Error, ErrorCode, Result};
use axum::extract::Multipart;
use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::OwnedSemaphorePermit;

/// How long an upload waits for parse memory held by others before it is turned away (503).
const PARSE_MEMORY_WAIT: Duration = Duration::from_secs(30);

const MIB: u64 = 1 << 20;

/// The permits of `limits.parse_memory_mib`, one a MiB.
pub fn parse_budget_permits(s: &crate::config::Settings) -> usize {
    s.limits.parse_memory_mib.min(u64::from(u32::MAX)) as usize
}

/// Reserve `bytes` of the parse memory (whole MiB, at least one) for one job's uploads: refused
/// (413) beyond the whole budget, 503 + Retry-After when others hold it longer than
/// [`PARSE_MEMORY_WAIT`].
async fn reserve_parse_memory(state: &AppState, bytes: u64, wait: Duration) -> Result<OwnedSemaphorePermit> {
    let budget = state.settings.limits.parse_memory_mib;
    let need = bytes.div_ceil(MIB).max(1);
    if need > budget {
        return Err(Error::new(
            ErrorCode::PayloadTooLarge,
            format!(
                "the uploads would need about {need} MiB to parse, more than limits.parse_memory_mib = {budget}"
            ),
        )
        .with("needed_mib", need)
        .with("limit_mib", budget));
    }
    let permits = state.parse_memory.clone().acquire_many_owned(need as u32);
    match tokio::time::timeout(wait, permits).await {
        Ok(Ok(p)) => Ok(p),
        Ok(Err(_)) => Err(Error::internal("parse memory closed")),
        Err(_) => Err(Error::new(
            ErrorCode::QueueFull,
            format!(
                "uploads being parsed hold the parse memory (limits.parse_memory_mib = {budget}); {need} MiB did not come free within {} s",
                wait.as_secs_f64()
            ),
        )
        .with("needed_mib", need)
        .with("limit_mib", budget)
        .with("retry_after_s", 2)),
    }
}

/// What parsing one part will take, from its header; a refusal names the part.
fn footprint_of(part_name: &str, part: &Part, opts: &ReadOptions) -> Result<u64> {
    let shown = part.file_name.as_deref().unwrap_or(part_name);
    parse_footprint(shown, &part.bytes, opts).map_err(|e| in_part(e, part_name))
}

fn in_part(mut e: Error, part_name: &str) -> Error {
    e.message = format!("part {part_name}: {}", e.message);
    e.with("part", part_name)
}

/// One multipart part: its bytes and the file name the client gave, if any.
pub struct Part {
    pub file_name: Option<String>,
    pub bytes: Vec<u8>,
}

/// Read every part into memory (the body limit layer bounds the total at `body_limit_mib`).
pub async fn collect_parts(mut mp: Multipart, body_limit_mib: u64) -> Result<BTreeMap<String, Part>> {
    let multipart_error = |e| multipart_error(e, body_limit_mib);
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

fn multipart_error(e: axum::extract::multipart::MultipartError, body_limit_mib: u64) -> Error {
    let status = e.status();
    if status == axum::http::StatusCode::PAYLOAD_TOO_LARGE {
        return Error::new(
            ErrorCode::PayloadTooLarge,
            format!("request body over server.body_limit_mib = {body_limit_mib} MiB: {}", e.body_text()),
        )
        .with("limit_mib", body_limit_mib);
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
        Err(e) => Err(in_part(e, &pname)),
    }
}

/// Plan one job from the parts named `source{suffix}`, `target{suffix}` (and their optional
/// `*_color{suffix}` colour images) with `options`: the clouds parsed, the images decoded, and
/// the engine's plan (every check and decision) made before anything is queued.
pub async fn job_from_parts(
    state: &AppState,
    parts: &mut BTreeMap<String, Part>,
    suffix: &str,
    options: &UploadOptions,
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
    let read = |intrinsics, color: Option<Vec<u8>>| ReadOptions {
        intrinsics,
        depth_scale,
        depth_trunc: None,
        color_image: color,
        max_points: state.settings.limits.max_points,
    };
    let (source_read, target_read) =
        (read(source_k, source_color.clone()), read(target_k, target_color.clone()));
    let (sname, tname) = (format!("source{suffix}"), format!("target{suffix}"));
    // Every upload's size from its header first: the reservation covers the whole job, so two
    // jobs never hold half of what each needs.
    let max_points = state.settings.limits.max_points;
    let image_cost = |name: &str, bytes: &Option<Vec<u8>>| {
        bytes
            .as_ref()
            .map_or(Ok(0), |b| color_footprint(name, b, max_points).map_err(|e| e.with("part", name)))
    };
    let need = footprint_of(&sname, &source, &source_read)?
        + footprint_of(&tname, &target, &target_read)?
        + image_cost(&format!("source_color{suffix}"), &source_color)?
        + image_cost(&format!("target_color{suffix}"), &target_color)?;
    let _memory = reserve_parse_memory(state, need, PARSE_MEMORY_WAIT).await?;
    let pixels = max_points as u64 * COLOR_PIXELS_PER_POINT;
    let decode = |name: String, bytes: &Option<Vec<u8>>| -> Result<Option<image::RgbImage>> {
        bytes
            .as_ref()
            .map(|b| decode_color_image(&name, b, pixels).map_err(|e| e.with("part", name.clone())))
            .transpose()
    };
    let source_image = decode(format!("source_color{suffix}"), &source_color)?;
    let target_image = decode(format!("target_color{suffix}"), &target_color)?;
    let (src, tgt) = tokio::join!(
        parse_part(state, &sname, source, source_read),
        parse_part(state, &tname, target, target_read),
    );
    let request =
        Request { source: src?, target: tgt?, source_image, target_image, options: options.choices() };
    state.engine.plan(request)
}

/// The shared `options` part, if any.
pub fn options_part(parts: &mut BTreeMap<String, Part>, name: &str) -> Result<Option<UploadOptions>> {
    parts.remove(name).map(|p| UploadOptions::parse(&p.bytes)).transpose()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{FlagOverrides, Settings};

    fn state(budget_mib: &str) -> AppState {
        let env = vec![("GPCR_LIMITS__PARSE_MEMORY_MIB".to_string(), budget_mib.to_string())];
        crate::build_state(Settings::load(None, env, &FlagOverrides::default()).unwrap()).unwrap()
    }

    #[tokio::test]
    async fn parse_memory_is_reserved_waited_for_and_refused() {
        let s = state("8");
        let wait = Duration::from_millis(50);
        // 3 MiB and 5 MiB fit together; the next MiB waits, then gets 503 + Retry-After.
        let a = reserve_parse_memory(&s, 3 * MIB, wait).await.unwrap();
        let b = reserve_parse_memory(&s, 5 * MIB - 1, wait).await.unwrap();
        let e = reserve_parse_memory(&s, 1, wait).await.unwrap_err();
        assert_eq!((e.code, &e.details["retry_after_s"]), (ErrorCode::QueueFull, &2.into()));
        assert!(e.message.contains("limits.parse_memory_mib = 8"), "{}", e.message);
        // Released when a job's parse ends: a waiter gets in.
        let waiter = tokio::spawn({
            let s = s.clone();
            async move { reserve_parse_memory(&s, 4 * MIB, Duration::from_secs(5)).await.map(|_| ()) }
        });
        drop((a, b));
        waiter.await.unwrap().unwrap();
        // More than the whole budget can never fit: 413 at once, with the figures.
        let e = reserve_parse_memory(&s, 9 * MIB, wait).await.unwrap_err();
        assert_eq!(
            (e.code, &e.details["needed_mib"], &e.details["limit_mib"]),
            (ErrorCode::PayloadTooLarge, &9.into(), &8.into())
        );
    }
}
