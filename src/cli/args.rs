//! Flags shared by the subcommands that register clouds.

use clap::Args;
use gpcr::camera::Intrinsics;
use gpcr::cloud::io::ReadOptions;
use gpcr::error::{Error, Result};
use gpcr::register::params::{Method, RegistrationParams};
use gpcr::register::refine::RefineMethod;

#[derive(Args, Debug, Clone)]
pub struct RegistrationFlags {
    /// Voxel size in the clouds' units (default: chosen from extent and density, and reported).
    #[arg(long)]
    pub voxel: Option<f32>,
    /// Robust estimator: kcore, ransac, or auto (both; keep the better after refinement).
    #[arg(long, default_value = "auto")]
    pub method: Method,
    /// Seed for every random choice (reported in the result).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Refinement: point-to-plane, gicp or none.
    #[arg(long, default_value = "gicp", value_parser = parse_refine)]
    pub refine: RefineMethod,
    /// How many supporting correspondences to report.
    #[arg(long, default_value_t = 200)]
    pub correspondences: usize,
    /// Refuse clouds with more points than this.
    #[arg(long, default_value_t = 5_000_000)]
    pub max_points: usize,
    /// Override any registration parameter by name, e.g. `--set fpfh_radius_factor=6`
    /// (repeatable; names as in the result's `params`).
    #[arg(long = "set", value_name = "NAME=VALUE")]
    pub overrides: Vec<String>,
}

fn parse_refine(s: &str) -> std::result::Result<RefineMethod, String> {
    match s {
        "point-to-plane" | "point_to_plane" | "icp" => Ok(RefineMethod::PointToPlane),
        "gicp" => Ok(RefineMethod::Gicp),
        "none" => Ok(RefineMethod::None),
        _ => Err(format!("unknown refinement {s:?}: expected point-to-plane, gicp or none")),
    }
}

impl RegistrationFlags {
    pub fn params(&self) -> Result<RegistrationParams> {
        let p = RegistrationParams {
            voxel: self.voxel,
            method: self.method,
            seed: self.seed,
            refine: self.refine,
            max_reported_correspondences: self.correspondences,
            ..Default::default()
        };
        let p = apply_overrides(p, &self.overrides)?;
        gpcr::register::pipeline::validate(&p)?;
        Ok(p)
    }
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

/// Apply `NAME=VALUE` overrides through the parameters' serde form, so every field is reachable
/// and a wrong name or type is reported with the accepted names.
fn apply_overrides(p: RegistrationParams, overrides: &[String]) -> Result<RegistrationParams> {
    if overrides.is_empty() {
        return Ok(p);
    }
    let mut doc = serde_json::to_value(&p).map_err(|e| Error::internal(e.to_string()))?;
    for o in overrides {
        let Some((name, value)) = o.split_once('=') else {
            return Err(Error::invalid_argument("set", o, "expected NAME=VALUE"));
        };
        let map = doc.as_object_mut().ok_or_else(|| Error::internal("parameters are not an object"))?;
        if !map.contains_key(name) {
            let names: Vec<&str> = map.keys().map(String::as_str).collect();
            return Err(Error::invalid_argument(
                "set",
                o,
                format!("unknown parameter; known: {}", names.join(", ")),
            ));
        }
        let parsed =
            serde_json::from_str(value).unwrap_or_else(|_| serde_json::Value::String(value.to_string()));
        map.insert(name.to_string(), parsed);
    }
    serde_json::from_value(doc).map_err(|e| Error::invalid_argument("set", overrides.join(" "), e))
}
