//! PLY writer: binary little endian, the layout Open3D, CloudCompare and our reader all take.

use crate::cloud::PointCloud;
use crate::error::{Error, Result};
use std::path::Path;

/// Encode a cloud as binary little-endian PLY: float x y z, float nx ny nz when the cloud has
/// normals, uchar red green blue when it has colours. An attribute whose length disagrees with
/// the points is left out rather than written misaligned.
pub fn encode_ply(cloud: &PointCloud) -> Vec<u8> {
    let n = cloud.points.len();
    let normals = cloud.normals.as_deref().filter(|v| v.len() == n);
    let colors = cloud.colors.as_deref().filter(|v| v.len() == n);
    let mut header = format!(
        "ply\nformat binary_little_endian 1.0\ncomment written by gpcr\nelement vertex {n}\n\
         property float x\nproperty float y\nproperty float z\n"
    );
    if normals.is_some() {
        header.push_str("property float nx\nproperty float ny\nproperty float nz\n");
    }
    if colors.is_some() {
        header.push_str("property uchar red\nproperty uchar green\nproperty uchar blue\n");
    }
    header.push_str("end_header\n");
    let stride = 12 + normals.map_or(0, |_| 12) + colors.map_or(0, |_| 3);
    let mut out = Vec::with_capacity(header.len() + n * stride);
    out.extend_from_slice(header.as_bytes());
    for (i, p) in cloud.points.iter().enumerate() {
        for c in p {
            out.extend_from_slice(&c.to_le_bytes());
        }
        if let Some(nv) = normals.and_then(|v| v.get(i)) {
            for c in nv {
                out.extend_from_slice(&c.to_le_bytes());
            }
        }
        if let Some(rgb) = colors.and_then(|v| v.get(i)) {
            out.extend_from_slice(rgb);
        }
    }
    out
}

/// Write a cloud to `path` as binary little-endian PLY (see [`encode_ply`]).
pub fn write_ply(path: &Path, cloud: &PointCloud) -> Result<()> {
    std::fs::write(path, encode_ply(cloud)).map_err(|e| Error::io(path, &e))
}
