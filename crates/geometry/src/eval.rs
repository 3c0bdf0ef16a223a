//! Evaluation on folders of registration pairs as written by `shared/bench/rgbd_pairs.py`:
//! `pairs.tsv`, `<id>/source.ply`, `<id>/target.ply` (or any format gpcr reads: `.pcd`, `.xyz`,
//! `.npy`, `.depth.png`), `<id>/camera.json`, `<id>/gt.txt`.
//! Metrics follow `shared/bench/score.py` exactly, so numbers printed here and there agree.

use crate::camera::Intrinsics;
use crate::cloud::PointCloud;
use crate::cloud::io::{LoadReport, ReadOptions, read_cloud};
use crate::error::{Error, ErrorCode, Result};
use crate::register::Transform;
use serde::Serialize;
use std::path::{Path, PathBuf};

/// The names a pair's cloud may have, by preference: a suite written by `rgbd_pairs.py` has both
/// `source.ply` and `source.depth.png` (the same frame), and the PLY comes first.
pub const CLOUD_FILES: [&str; 6] = ["ply", "pcd", "xyz", "npy", "depth.png", "png"];

/// One pair of a suite.
#[derive(Debug, Clone)]
pub struct PairEntry {
    pub id: String,
    pub dir: PathBuf,
}

impl PairEntry {
    /// Both clouds, read with the pair's camera (intrinsics and depth scale) when it has one,
    /// each from the first of [`CLOUD_FILES`] present (`source.ply`, `source.pcd`, ...), so a
    /// suite in any format gpcr reads evaluates alike.
    pub fn clouds(&self, max_points: usize) -> Result<[(PointCloud, LoadReport); 2]> {
        let camera = read_camera(&self.dir)?;
        let opts = ReadOptions {
            intrinsics: camera.map(|c| c.0),
            depth_scale: camera.map_or(1000.0, |c| c.1),
            max_points,
            ..Default::default()
        };
        let source = read_cloud(&self.cloud_file("source")?, &opts)?;
        let target = read_cloud(&self.cloud_file("target")?, &opts)?;
        Ok([source, target])
    }

    /// The file holding the `role` (source or target) cloud.
    pub fn cloud_file(&self, role: &str) -> Result<PathBuf> {
        CLOUD_FILES.iter().map(|ext| self.dir.join(format!("{role}.{ext}"))).find(|p| p.exists()).ok_or_else(
            || {
                let tried: Vec<String> = CLOUD_FILES.iter().map(|ext| format!("{role}.{ext}")).collect();
                Error::new(
                    ErrorCode::NotFound,
                    format!("{}: no {role} cloud (looked for {})", self.dir.display(), tried.join(", ")),
                )
                .with("folder", self.dir.display().to_string())
                .with("role", role)
            },
        )
    }

    /// The colour image next to a cloud (`source.color.jpg` or `.png`, `role` = source or
    /// target), if there is one.
    pub fn color_image(&self, role: &str) -> Result<Option<image::RgbImage>> {
        self.color_file(role).map(|p| read_rgb(&p)).transpose()
    }

    /// The file of [`PairEntry::color_image`], if there is one.
    pub fn color_file(&self, role: &str) -> Option<PathBuf> {
        ["jpg", "png"].iter().map(|ext| self.dir.join(format!("{role}.color.{ext}"))).find(|p| p.exists())
    }
}

/// A colour image file decoded to RGB.
pub fn read_rgb(path: &Path) -> Result<image::RgbImage> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, &e))?;
    image::load_from_memory(&bytes)
        .map(|i| i.to_rgb8())
        .map_err(|e| Error::invalid_argument("image", path.display(), format!("cannot decode: {e}")))
}

/// The ids listed in `pairs.tsv` (first column, header skipped), in file order.
pub fn list_pairs(root: &Path) -> Result<Vec<PairEntry>> {
    let tsv = root.join("pairs.tsv");
    let text = std::fs::read_to_string(&tsv).map_err(|e| Error::io(&tsv, &e))?;
    let mut out = Vec::new();
    for line in text.lines().skip(1) {
        let id = line.split('\t').next().unwrap_or("").trim();
        if !id.is_empty() {
            out.push(PairEntry { id: id.to_string(), dir: root.join(id) });
        }
    }
    if out.is_empty() {
        return Err(Error::new(ErrorCode::InvalidArgument, format!("{}: lists no pairs", tsv.display()))
            .with("file", tsv.display().to_string()));
    }
    Ok(out)
}

/// `camera.json` of a pair, if present: intrinsics and depth scale.
pub fn read_camera(dir: &Path) -> Result<Option<(Intrinsics, f64)>> {
    let path = dir.join("camera.json");
    let Ok(text) = std::fs::read_to_string(&path) else { return Ok(None) };
    let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| {
        Error::new(ErrorCode::InvalidArgument, format!("{}: {e}", path.display()))
            .with("file", path.display().to_string())
    })?;
    let num = |k: &str| v.get(k).and_then(|x| x.as_f64());
    let (Some(fx), Some(fy), Some(cx), Some(cy)) = (num("fx"), num("fy"), num("cx"), num("cy")) else {
        return Err(Error::new(
            ErrorCode::InvalidArgument,
            format!("{}: needs fx, fy, cx, cy", path.display()),
        )
        .with("file", path.display().to_string()));
    };
    let k = Intrinsics {
        fx,
        fy,
        cx,
        cy,
        width: num("width").unwrap_or(0.0) as u32,
        height: num("height").unwrap_or(0.0) as u32,
    };
    k.validate(&path.display().to_string())?;
    Ok(Some((k, num("depth_scale").unwrap_or(1000.0))))
}

/// A 4x4 matrix written as whitespace-separated text (`gt.txt`, `T_target_source.txt`).
pub fn read_matrix(path: &Path) -> Result<Transform> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, &e))?;
    let vals: Vec<f64> = text.split_whitespace().filter_map(|t| t.parse().ok()).collect();
    if vals.len() != 16 || vals.iter().any(|v| !v.is_finite()) {
        return Err(Error::new(
            ErrorCode::InvalidArgument,
            format!("{}: expected 16 finite numbers (a 4x4 matrix), found {}", path.display(), vals.len()),
        )
        .with("file", path.display().to_string()));
    }
    Ok(Transform::from_row_slice(&vals))
}

/// Rotation error in degrees (score.py's formula: arccos((tr(Ra^T Rb) - 1) / 2)) and
/// translation error in metres.
pub fn pose_errors(est: &Transform, gt: &Transform) -> (f64, f64) {
    let ra = est.fixed_view::<3, 3>(0, 0);
    let rb = gt.fixed_view::<3, 3>(0, 0);
    let c = (((ra.transpose() * rb).trace() - 1.0) / 2.0).clamp(-1.0, 1.0);
    let dt = ((est[(0, 3)] - gt[(0, 3)]).powi(2)
        + (est[(1, 3)] - gt[(1, 3)]).powi(2)
        + (est[(2, 3)] - gt[(2, 3)]).powi(2))
    .sqrt();
    (c.acos().to_degrees(), dt)
}

/// The protocol's scores over a suite (percentages of pairs).
#[derive(Debug, Clone, Serialize)]
pub struct Scores {
    pub pairs: usize,
    pub failed: usize,
    pub rot5: f64,
    pub rot10: f64,
    pub rot45: f64,
    pub trans5: f64,
    pub trans10: f64,
    pub trans25: f64,
    pub rr: f64,
    pub rot_median_deg: f64,
    pub trans_median_cm: f64,
    pub seconds_median: f64,
}

/// Scores from per-pair (rotation deg, translation m) errors; `None` = failed pair (180 deg, 10 m).
pub fn score(errors: &[Option<(f64, f64)>], seconds: &[f64]) -> Scores {
    let n = errors.len();
    let e: Vec<(f64, f64)> =
        errors.iter().map(|x| x.map_or((180.0, 1000.0), |(r, t)| (r, t * 100.0))).collect();
    let pct = |f: &dyn Fn(&(f64, f64)) -> bool| {
        if n == 0 { 0.0 } else { 100.0 * e.iter().filter(|x| f(x)).count() as f64 / n as f64 }
    };
    let median = |mut v: Vec<f64>| {
        if v.is_empty() {
            return 0.0;
        }
        v.sort_by(f64::total_cmp);
        let m = v.len() / 2;
        if v.len() % 2 == 1 { v[m] } else { 0.5 * (v[m - 1] + v[m]) }
    };
    Scores {
        pairs: n,
        failed: errors.iter().filter(|x| x.is_none()).count(),
        rot5: pct(&|x| x.0 <= 5.0),
        rot10: pct(&|x| x.0 <= 10.0),
        rot45: pct(&|x| x.0 <= 45.0),
        trans5: pct(&|x| x.1 <= 5.0),
        trans10: pct(&|x| x.1 <= 10.0),
        trans25: pct(&|x| x.1 <= 25.0),
        rr: pct(&|x| x.0 <= 15.0 && x.1 <= 30.0),
        rot_median_deg: median(e.iter().map(|x| x.0).collect()),
        trans_median_cm: median(e.iter().map(|x| x.1).collect()),
        seconds_median: median(seconds.to_vec()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pose_errors_of_known_offsets() {
        let gt = Transform::identity();
        let mut est = Transform::identity();
        let r = nalgebra::Rotation3::from_axis_angle(&nalgebra::Vector3::z_axis(), 10f64.to_radians());
        est.fixed_view_mut::<3, 3>(0, 0).copy_from(r.matrix());
        est[(0, 3)] = 0.03;
        let (re, te) = pose_errors(&est, &gt);
        assert!((re - 10.0).abs() < 1e-9 && (te - 0.03).abs() < 1e-12);
    }

    #[test]
    fn scores_count_failures_as_misses() {
        let s = score(&[Some((1.0, 0.01)), Some((20.0, 0.01)), None], &[0.1, 0.3, 0.2]);
        assert_eq!(s.failed, 1);
        assert!((s.rr - 100.0 / 3.0).abs() < 1e-9);
        assert!((s.rot5 - 100.0 / 3.0).abs() < 1e-9);
        assert_eq!(s.seconds_median, 0.2);
    }
}
