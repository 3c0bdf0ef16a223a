//! Reading and writing point-cloud files: PLY, PCD, XYZ/CSV text, NPY and 16-bit depth PNG.
//!
//! The format comes from the content first (a renamed or extension-less upload still reads), then
//! from the file extension. Every reader takes untrusted bytes: none may panic, and none reserves
//! memory for more records than the byte length can hold.

mod common;
mod depth;
mod footprint;
pub mod npy;
mod pcd;
mod ply;
mod write;
mod xyz;

pub use depth::{COLOR_PIXELS_PER_POINT, decode_color_image};
pub use footprint::{PARSE_BYTES_PER_POINT, color_footprint, parse_footprint};
pub use write::{encode_ply, write_ply};

use crate::camera::Intrinsics;
use crate::cloud::PointCloud;
use crate::error::{Error, ErrorCode, Result};
use common::ExpectedFound;
use serde::Serialize;
use std::path::Path;

/// The file formats gpcr reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum Format {
    Ply,
    Pcd,
    Xyz,
    Npy,
    DepthPng,
}

/// Everything a reader may need besides the bytes.
#[derive(Debug, Clone)]
pub struct ReadOptions {
    /// Pinhole intrinsics: required for depth PNGs, attached to the cloud for the others.
    pub intrinsics: Option<Intrinsics>,
    /// Depth units per metre in depth PNGs (1000 = millimetres).
    pub depth_scale: f64,
    /// Depth values beyond this many metres are dropped (None = keep all).
    pub depth_trunc: Option<f64>,
    /// Optional colour image (encoded PNG/JPEG bytes) for a depth PNG, resized to the depth size.
    pub color_image: Option<Vec<u8>>,
    /// Reject clouds with more points than this (after dropping NaN/Inf).
    pub max_points: usize,
}

impl Default for ReadOptions {
    fn default() -> Self {
        ReadOptions {
            intrinsics: None,
            depth_scale: 1000.0,
            depth_trunc: None,
            color_image: None,
            max_points: 5_000_000,
        }
    }
}

/// What reading a file found, reported with results.
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
pub struct LoadReport {
    pub format: Format,
    pub has_normals: bool,
    pub has_colors: bool,
    pub sanitize: crate::cloud::SanitizeReport,
}

/// Read a cloud from a file (format from magic bytes, then extension).
pub fn read_cloud(path: &Path, opts: &ReadOptions) -> Result<(PointCloud, LoadReport)> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, &e))?;
    parse_cloud(&path.display().to_string(), &bytes, opts)
}

/// Parse a cloud from bytes; `name` (file name or upload part) is used for format detection
/// by extension and in error messages.
pub fn parse_cloud(name: &str, bytes: &[u8], opts: &ReadOptions) -> Result<(PointCloud, LoadReport)> {
    if bytes.is_empty() {
        return Err(
            Error::invalid_cloud(name, "empty file (0 bytes)").expected_found("a point cloud", "0 bytes")
        );
    }
    let format = detect_format(name, bytes)?;
    let max = opts.max_points;
    let mut cloud = match format {
        Format::Ply => ply::parse(name, bytes, max)?,
        Format::Pcd => pcd::parse(name, bytes, max)?,
        Format::Xyz => xyz::parse(name, bytes, max)?,
        Format::Npy => npy::parse(name, bytes, max)?,
        Format::DepthPng => depth::parse(
            name,
            bytes,
            opts.intrinsics,
            opts.depth_scale,
            opts.depth_trunc,
            opts.color_image.as_deref(),
            max,
        )?,
    };
    if format != Format::DepthPng {
        cloud.camera = opts.intrinsics;
    }
    let sanitize = cloud.sanitize(name, max)?;
    let report = LoadReport {
        format,
        has_normals: cloud.normals.is_some(),
        has_colors: cloud.colors.is_some(),
        sanitize,
    };
    Ok((cloud, report))
}

const ACCEPTED: &str =
    "PLY (.ply), PCD (.pcd), text (.xyz .txt .csv .pts), NumPy (.npy), 16-bit depth PNG (.png)";

/// Image types people hand over by mistake, recognised so the error can say what they are.
const IMAGE_MAGIC: &[(&[u8], &str)] = &[
    (b"\xFF\xD8\xFF", "JPEG"),
    (b"GIF87a", "GIF"),
    (b"GIF89a", "GIF"),
    (b"II*\0", "TIFF"),
    (b"MM\0*", "TIFF"),
];

/// The format of `bytes`: magic bytes first, then the extension of `name`.
pub fn detect_format(name: &str, bytes: &[u8]) -> Result<Format> {
    if bytes.starts_with(b"ply\n") || bytes.starts_with(b"ply\r\n") {
        return Ok(Format::Ply);
    }
    if bytes.starts_with(b"\x93NUMPY") {
        return Ok(Format::Npy);
    }
    if bytes.starts_with(b"\x89PNG\r\n\x1a\n") {
        return Ok(Format::DepthPng);
    }
    if is_pcd_header(bytes) {
        return Ok(Format::Pcd);
    }
    let ext = Path::new(name).extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
    let image = IMAGE_MAGIC.iter().find(|(m, _)| bytes.starts_with(m)).map(|(_, k)| *k);
    let image = image.or(match ext.as_str() {
        "jpg" | "jpeg" => Some("JPEG"),
        "gif" => Some("GIF"),
        "tif" | "tiff" => Some("TIFF"),
        "bmp" => Some("BMP"),
        "webp" => Some("WebP"),
        _ if bytes.starts_with(b"RIFF") && bytes.get(8..12) == Some(&b"WEBP"[..]) => Some("WebP"),
        _ => None,
    });
    if let Some(kind) = image {
        return Err(Error::new(
            ErrorCode::UnsupportedFormat,
            format!(
                "{name}: this is a {kind} image; the only images read as clouds are 16-bit greyscale depth PNGs \
                 (a colour image goes with a depth PNG as its colour image)"
            ),
        )
        .with("file", name)
        .expected_found("16-bit grey PNG", kind));
    }
    Ok(match ext.as_str() {
        "ply" => Format::Ply,
        "pcd" => Format::Pcd,
        "xyz" | "txt" | "csv" | "pts" => Format::Xyz,
        "npy" => Format::Npy,
        "png" => Format::DepthPng,
        _ => {
            let shown = if ext.is_empty() { "no extension".to_string() } else { format!("extension .{ext}") };
            return Err(Error::new(
                ErrorCode::UnsupportedFormat,
                format!(
                    "{name}: unknown point-cloud format ({shown}, no known magic bytes); accepted: {ACCEPTED}"
                ),
            )
            .with("file", name)
            .expected_found(ACCEPTED, shown));
        }
    })
}

/// A PCD header: the first line that is not blank starts with `# .PCD`, `VERSION` or `FIELDS`.
fn is_pcd_header(bytes: &[u8]) -> bool {
    let start = bytes.iter().position(|b| !b.is_ascii_whitespace()).unwrap_or(bytes.len());
    let rest = bytes.get(start..).unwrap_or_default();
    [&b"# .PCD"[..], b"VERSION", b"FIELDS"].iter().any(|m| rest.starts_with(m))
}

#[cfg(test)]
mod tests;
