//! Flags shared by the subcommands that register clouds.

use clap::Args;
use gpcr::camera::Intrinsics;
use gpcr::cloud::io::ReadOptions;
use gpcr::engine::RequestOptions;
use gpcr::error::{Error, Result};
use gpcr::register::params::{Method, Sensor};
use gpcr::register::refine::RefineMethod;

/// Registration choices; unset ones take `config/default.toml`'s `[registration]` defaults,
/// the same as the server's.
#[derive(Args, Debug, Clone)]
pub struct RegistrationFlags {
    /// Voxel size in the clouds' units (default: chosen from extent and density, and reported).
    #[arg(long)]
    pub voxel: Option<f32>,
    /// Robust estimator: kcore, ransac, seed_cliques, or auto (k-core and seed cliques, RANSAC in
    /// later rounds; the verdict chooses among every candidate).
    #[arg(long)]
    pub method: Option<Method>,
    /// Seed for every random choice (reported in the result).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Refinement: auto (GICP on sensor frames, point-to-plane on fused clouds), gicp, point_to_plane (or point-to-plane) or none.
    #[arg(long)]
    pub refine: Option<RefineMethod>,
    /// How many supporting correspondences to report.
    #[arg(long)]
    pub correspondences: Option<usize>,
    /// How the clouds were sensed: camera (free-space checks from the clouds' intrinsics) or
    /// spherical (range sweeps such as LiDAR around `viewpoint`, the origin by default).
    #[arg(long)]
    pub sensor: Option<Sensor>,
    /// Refuse clouds with more points than this.
    #[arg(long, default_value_t = 5_000_000)]
    pub max_points: usize,
    /// Override any registration parameter by name, e.g. `--set fpfh_radius_factor=6`
    /// (repeatable; names as in the result's `params`, dotted for nested ones).
    #[arg(long = "set", value_name = "NAME=VALUE")]
    pub overrides: Vec<String>,
}

impl RegistrationFlags {
    /// Put the flags into the request's choices.
    pub fn apply(&self, o: &mut RequestOptions) -> Result<()> {
        o.voxel = self.voxel;
        o.method = self.method;
        o.seed = self.seed;
        o.refine = self.refine;
        o.correspondences = self.correspondences;
        o.params = named_values("set", &self.overrides)?;
        if let Some(sensor) = self.sensor {
            o.params.insert("sensor".into(), serde_json::Value::String(sensor.to_string()));
        }
        Ok(())
    }
}

/// `NAME=VALUE` pairs; a value is read as JSON when it is JSON (numbers, booleans, lists), else
/// as a string.
pub fn named_values(flag: &str, pairs: &[String]) -> Result<serde_json::Map<String, serde_json::Value>> {
    let mut out = serde_json::Map::new();
    for text in pairs {
        let Some((name, value)) = text.split_once('=') else {
            return Err(Error::invalid_argument(flag, text, "expected NAME=VALUE"));
        };
        let value =
            serde_json::from_str(value).unwrap_or_else(|_| serde_json::Value::String(value.to_string()));
        out.insert(name.to_string(), value);
    }
    Ok(out)
}

/// How to read the input clouds (intrinsics and depth units for depth PNGs).
#[derive(Args, Debug, Clone)]
pub struct CloudFlags {
    /// Pinhole intrinsics fx,fy,cx,cy for both clouds (required for depth PNGs).
    #[arg(long)]
    pub intrinsics: Option<String>,
    /// Intrinsics of the source only (overrides --intrinsics).
    #[arg(long)]
    pub source_intrinsics: Option<String>,
    /// Intrinsics of the target only (overrides --intrinsics).
    #[arg(long)]
    pub target_intrinsics: Option<String>,
    /// Depth PNG units per metre.
    #[arg(long, default_value_t = 1000.0)]
    pub depth_scale: f64,
    /// Drop depth beyond this many metres.
    #[arg(long)]
    pub depth_trunc: Option<f64>,
    /// Colour image for a source depth PNG.
    #[arg(long)]
    pub source_color: Option<std::path::PathBuf>,
    /// Colour image for a target depth PNG.
    #[arg(long)]
    pub target_color: Option<std::path::PathBuf>,
}

impl CloudFlags {
    /// Read options for the source (`is_source`) or target cloud.
    pub fn read_options(&self, is_source: bool, max_points: usize) -> Result<ReadOptions> {
        let (own, color) = if is_source {
            (&self.source_intrinsics, &self.source_color)
        } else {
            (&self.target_intrinsics, &self.target_color)
        };
        let intrinsics =
            own.as_ref().or(self.intrinsics.as_ref()).map(|s| Intrinsics::parse(s)).transpose()?;
        if !(self.depth_scale.is_finite() && self.depth_scale > 0.0) {
            return Err(Error::invalid_argument(
                "depth-scale",
                self.depth_scale,
                "must be a positive number",
            ));
        }
        let color_image = match color {
            Some(p) => Some(std::fs::read(p).map_err(|e| Error::io(p, &e))?),
            None => None,
        };
        Ok(ReadOptions {
            intrinsics,
            depth_scale: self.depth_scale,
            depth_trunc: self.depth_trunc,
            color_image,
            max_points,
        })
    }
}
