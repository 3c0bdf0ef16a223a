//! Reading and writing point-cloud files: PLY, PCD, XYZ/CSV text, NPY and 16-bit depth PNG.
//! (Being written: see the module's owner.)

use crate::camera::Intrinsics;
use crate::cloud::PointCloud;
use crate::error::{Error, ErrorCode, Result};
use serde::Serialize;
use std::path::Path;

/// The file formats gpcr reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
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
#[derive(Debug, Clone, Serialize)]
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
pub fn parse_cloud(name: &str, _bytes: &[u8], _opts: &ReadOptions) -> Result<(PointCloud, LoadReport)> {
    Err(Error::new(ErrorCode::UnsupportedFormat, format!("{name}: readers are not built yet")))
}
