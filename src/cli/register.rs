//! `gpcr register SOURCE TARGET`: one pair, printed as JSON or a readable summary.

use super::args::{CloudFlags, RegistrationFlags};
use super::fusion_args::FusionFlags;
use super::generation_args::{GenerationFlags, register_request};
use clap::{Args, ValueEnum};
use gpcr::cloud::PointCloud;
use gpcr::cloud::io::{LoadReport, read_cloud, write_ply};
use gpcr::engine::{CloudInput, Plan, Request, RequestOptions};
use gpcr::error::Result;
use gpcr::features::lift::{View, colorize};
use gpcr::features::{GeneratedView, GeneratedViews};
use gpcr::register::aligned_cloud;
use gpcr::register::result::{RegistrationResult, from_matrix_rows};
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
    let mut options = RequestOptions::default();
    a.reg.apply(&mut options)?;
    a.fusion.apply(&mut options)?;
    a.generation.apply(&mut options);
    let registrar = a.generation.registrar()?;
    // Bad choices are refused before the clouds are read.
    registrar.check(&options)?;
    let (source, src_report) = read_cloud(&a.source, &a.clouds.read_options(true, a.reg.max_points)?)?;
    let (target, tgt_report) = read_cloud(&a.target, &a.clouds.read_options(false, a.reg.max_points)?)?;
    // --source-color/--target-color images are the views' uploaded colour for image features too.
    let image = |p: &Option<PathBuf>| p.as_deref().map(gpcr::eval::read_rgb).transpose();
    let request = Request {
        source: CloudInput {
            name: a.source.display().to_string(),
            cloud: source,
            load: src_report,
            upload: None,
        },
        target: CloudInput {
            name: a.target.display().to_string(),
            cloud: target,
            load: tgt_report,
            upload: None,
        },
        source_image: image(&a.clouds.source_color)?,
        target_image: image(&a.clouds.target_color)?,
        options,
    };
    let (plan, outcome) = register_request(&registrar, request, a.generation.write_images.as_deref())?;
    let result = &outcome.result;
    if let Some(path) = &a.write_aligned {
        let t = from_matrix_rows(&result.transform);
        let (source, target) = (&plan.source.cloud, &plan.target.cloud);
        let mut merged = aligned_cloud(source, target, &t);
        if a.aligned_colors == AlignedColors::Image {
            merged.colors = Some(image_colors(&plan, outcome.generated.as_ref(), result.voxel.voxel));
        }
        write_ply(path, &merged)?;
    }
    match a.format {
        OutputFormat::Json => {
            let doc = serde_json::json!({
                "source": {"file": a.source.display().to_string(), "load": plan.source.load},
                "target": {"file": a.target.display().to_string(), "load": plan.target.load},
                "result": result,
                "generation": outcome.generation,
            });
            println!("{}", serde_json::to_string_pretty(&doc).unwrap_or_default());
        }
        OutputFormat::Text => print_summary(&a, &plan.source.load, &plan.target.load, result),
    }
    Ok(if result.success { 0 } else { EXIT_UNTRUSTED })
}

/// Each cloud's colours from its view's image (uploaded, its own per-point colours, or the
/// generated one: the XYZ-RGB output), grey where a cloud has no image.
fn image_colors(plan: &Plan, generated: Option<&GeneratedViews>, voxel: f32) -> Vec<[u8; 3]> {
    let one = |c: &PointCloud, img: Option<&image::RgbImage>, generated: Option<&GeneratedView>| {
        let view = View::new(c, img).or_else(|| {
            generated.map(|g| View::generated(g.image.clone(), g.depth.clone(), g.camera, g.pose))
        });
        match view {
            Some(v) => colorize(&c.points, &v, voxel, [128; 3]),
            None => c.colors.clone().unwrap_or_else(|| vec![[128; 3]; c.len()]),
        }
    };
    let mut out = one(&plan.source.cloud, plan.source_image.as_ref(), generated.map(|g| &g.source));
    out.extend(one(&plan.target.cloud, plan.target_image.as_ref(), generated.map(|g| &g.target)));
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
        let names = |v: &[String]| if v.is_empty() { "none".to_string() } else { v.join(",") };
        let backends: Vec<String> = f.backends.iter().map(|b| b.to_string()).collect();
        let strategies: Vec<String> = f.strategy.iter().map(|s| s.to_string()).collect();
        let origin = |o: Option<_>| {
            o.map_or("none".to_string(), |o: gpcr::register::result::ImageOrigin| o.to_string())
        };
        println!(
            "images  {} (source {}, target {}), features {}, fusion {}",
            f.image_source,
            origin(f.source_view),
            origin(f.target_view),
            names(&backends),
            names(&strategies)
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
