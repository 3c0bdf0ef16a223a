//! `gpcr register SOURCE TARGET`: one pair, printed as JSON or a readable summary.

use super::args::{CloudFlags, RegistrationFlags};
use super::fusion_args::FusionFlags;
use super::generation_args::{GenerationFlags, colour_views};
use clap::{Args, ValueEnum};
use gpcr::cloud::PointCloud;
use gpcr::cloud::io::{LoadReport, read_cloud, write_ply};
use gpcr::error::Result;
use gpcr::features::lift::{View, colorize};
use gpcr::features::register::register_fused;
use gpcr::features::{FusionInputs, GeneratedView, ImageSource};
use gpcr::register::pipeline::Quiet;
use gpcr::register::result::RegistrationResult;
use gpcr::register::{Transform, aligned_cloud};
use std::path::PathBuf;

/// Exit code when the registration ran but its verdict is "not trusted" (success: false).
pub const EXIT_UNTRUSTED: i32 = 8;

#[derive(Clone, Copy, Debug, ValueEnum, PartialEq)]
pub enum AlignedColors {
    Tint,
    Image,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum OutputFormat {
    Text,
    Json,
}

#[derive(Args, Debug)]
pub struct RegisterArgs {
    /// Source cloud (PLY, PCD, XYZ/CSV, NPY, or 16-bit depth PNG with --intrinsics).
    pub source: PathBuf,
    /// Target cloud, same formats.
    pub target: PathBuf,
    #[arg(long, value_enum, default_value = "text")]
    pub format: OutputFormat,
    /// Write both clouds, the source moved into the target frame, as one coloured PLY
    /// (source orange, target blue).
    #[arg(long)]
    pub write_aligned: Option<PathBuf>,
    /// Colours of --write-aligned: tint (source orange, target blue) or image (each point's
    /// colour from its view's image: the XYZ-RGB output for colour-point-cloud methods).
    #[arg(long, value_enum, default_value = "tint")]
    pub aligned_colors: AlignedColors,
    #[command(flatten)]
    pub reg: RegistrationFlags,
    #[command(flatten)]
    pub clouds: CloudFlags,
    #[command(flatten)]
    pub fusion: FusionFlags,
    #[command(flatten)]
    pub generation: GenerationFlags,
}

pub fn run(a: RegisterArgs) -> Result<i32> {
    let params = a.reg.params()?;
    let (source, src_report) = read_cloud(&a.source, &a.clouds.read_options(true, a.reg.max_points)?)?;
    let (target, tgt_report) = read_cloud(&a.target, &a.clouds.read_options(false, a.reg.max_points)?)?;
    let fusion = a.fusion.options()?;
    // --source-color/--target-color images are the views' uploaded colour for image features too.
    let image = |p: &Option<PathBuf>| p.as_deref().map(gpcr::eval::read_rgb).transpose();
    let inputs = if matches!(fusion.image_source, ImageSource::Auto | ImageSource::Color) {
        FusionInputs {
            source_image: image(&a.clouds.source_color)?,
            target_image: image(&a.clouds.target_color)?,
            ..Default::default()
        }
    } else {
        FusionInputs::default()
    };
    let colour =
        colour_views([(&source, inputs.source_image.is_some()), (&target, inputs.target_image.is_some())]);
    let loaded = a.generation.load()?;
    let generated = a.generation.run(
        &loaded,
        [&source, &target],
        &fusion,
        colour,
        params.seed,
        a.generation.write_images.as_deref(),
    )?;
    let mut inputs = inputs;
    inputs.generated = generated.views;
    inputs.models = generated.models;
    let result = register_fused(&source, &target, &inputs, &params, &fusion, &Quiet)?;
    if let Some(path) = &a.write_aligned {
        let t = Transform::from_fn(|i, j| result.transform[i][j]);
        let mut merged = aligned_cloud(&source, &target, &t);
        if a.aligned_colors == AlignedColors::Image {
            merged.colors = Some(image_colors(&source, &target, &inputs, result.voxel.voxel));
        }
        write_ply(path, &merged)?;
    }
    match a.format {
        OutputFormat::Json => {
            let doc = serde_json::json!({
                "source": {"file": a.source.display().to_string(), "load": src_report},
                "target": {"file": a.target.display().to_string(), "load": tgt_report},
                "result": result,
                "generation": generated.report,
            });
            println!("{}", serde_json::to_string_pretty(&doc).unwrap_or_default());
        }
        OutputFormat::Text => print_summary(&a, &src_report, &tgt_report, &result),
    }
    Ok(if result.success { 0 } else { EXIT_UNTRUSTED })
}

/// Each cloud's colours from its view's image (uploaded, its own per-point colours, or the
/// generated one: the XYZ-RGB output), grey where a cloud has no image.
fn image_colors(source: &PointCloud, target: &PointCloud, inputs: &FusionInputs, voxel: f32) -> Vec<[u8; 3]> {
    let one = |c: &PointCloud, img: Option<&image::RgbImage>, generated: Option<&GeneratedView>| {
        let view = View::new(c, img).or_else(|| {
            generated.map(|g| View::generated(g.image.clone(), g.depth.clone(), g.camera, g.pose))
        });
        match view {
            Some(v) => colorize(&c.points, &v, voxel, [128; 3]),
            None => c.colors.clone().unwrap_or_else(|| vec![[128; 3]; c.len()]),
        }
    };
    let g = inputs.generated.as_ref();
    let mut out = one(source, inputs.source_image.as_ref(), g.map(|g| &g.source));
    out.extend(one(target, inputs.target_image.as_ref(), g.map(|g| &g.target)));
    out
}

fn print_summary(a: &RegisterArgs, s: &LoadReport, t: &LoadReport, r: &RegistrationResult) {
    let verdict = if r.success {
        "SUCCESS".to_string()
    } else {
        format!("NOT TRUSTED: {}", r.reason.as_deref().unwrap_or(""))
    };
    println!("{verdict}");
    println!(
        "source  {} ({:?}, {} points, {} dropped as NaN/Inf)",
        a.source.display(),
        s.format,
        s.sanitize.points_out,
        s.sanitize.dropped_non_finite
    );
    println!(
        "target  {} ({:?}, {} points, {} dropped as NaN/Inf)",
        a.target.display(),
        t.format,
        t.sanitize.points_out,
        t.sanitize.dropped_non_finite
    );
    println!("voxel   {} ({}), seed {}, estimator {}", r.voxel.voxel, r.voxel.source, r.seed, r.estimator);
    if let Some(f) = &r.fusion {
        println!(
            "images  {} (source {}, target {}), features {:?}, fusion {}",
            f.image_source, f.source_view, f.target_view, f.backends, f.strategy
        );
        println!("winner  {} set: {}", f.winner, f.why);
    }
    println!("transform (source -> target):");
    for row in &r.transform {
        println!("  [{:>10.6} {:>10.6} {:>10.6} {:>10.6}]", row[0], row[1], row[2], row[3]);
    }
    println!(
        "inliers {} of {} putative ({:.1}%), fitness {:.3}, inlier RMSE {:.4}",
        r.inliers,
        r.putative_correspondences,
        100.0 * r.inlier_ratio,
        r.fitness,
        r.inlier_rmse
    );
    let tm = &r.timings;
    println!(
        "seconds: total {:.3} (downsample {:.3}, normals {:.3}, features {:.3}, matching {:.3}, estimation {:.3}, refinement {:.3})",
        tm.total, tm.downsample, tm.normals, tm.features, tm.matching, tm.estimation, tm.refinement
    );
}
