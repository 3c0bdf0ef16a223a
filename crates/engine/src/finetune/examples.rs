//! Training examples from RGB-D pairs: the control image exactly as a registration makes it
//! (both clouds rendered at the generation size, joint inverse-depth normalisation, source on
//! top), the target the two real colour views resized onto the same grids and stacked the same
//! way, and the coupled prompt.

use crate::error::{Error, ErrorCode, Result};
use crate::eval::PairEntry;
use crate::generate::train::Example;
use crate::generate::{GenerationParams, Generator};
use image::RgbImage;

/// Pair folders from what the user named: a suite (`pairs.tsv`, as `rgbd_pairs.py` writes) or
/// one pair folder (`source.*`, `target.*`, colour, `camera.json`).
pub fn pair_folders(paths: &[std::path::PathBuf]) -> Result<Vec<PairEntry>> {
    let mut out = Vec::new();
    for p in paths {
        if p.join("pairs.tsv").is_file() {
            out.extend(crate::eval::list_pairs(p)?);
        } else if p.is_dir() {
            let id = p.file_name().map_or("pair".into(), |n| n.to_string_lossy().into_owned());
            out.push(PairEntry { id, dir: p.clone() });
        } else {
            return Err(Error::new(
                ErrorCode::NotFound,
                format!("{}: not a pair folder or a suite (pairs.tsv)", p.display()),
            )
            .with("path", p.display().to_string()));
        }
    }
    if out.is_empty() {
        return Err(Error::invalid_argument("pairs", "none", "name at least one pair folder or suite"));
    }
    Ok(out)
}

/// One pair as a training example for `g` at `params`' view size and prompt.
pub fn example(g: &Generator, pair: &PairEntry, params: &GenerationParams) -> Result<Example> {
    let [(source, _), (target, _)] = pair.clouds(usize::MAX)?;
    let conditions = crate::generation::conditions(&source, &target, params)?;
    let colour = |role: &str, cloud: &crate::cloud::PointCloud| -> Result<RgbImage> {
        let Some(file) = pair.color_file(role) else {
            return Err(Error::new(
                ErrorCode::InvalidArgument,
                format!(
                    "{}: no {role}.color.jpg or {role}.color.png: fine-tuning needs both colour views",
                    pair.dir.display()
                ),
            )
            .with("folder", pair.dir.display().to_string())
            .with("role", role));
        };
        let img = crate::eval::read_rgb(&file)?;
        // The colour must be the depth frame's view: the render's camera is the frame's own,
        // resized, so the image is resized the same way.
        if let Some(k) = cloud.camera.filter(|k| k.width > 0 && (k.width, k.height) != img.dimensions()) {
            return Err(Error::invalid_argument(
                "color",
                file.display(),
                format!("is {}x{}, the depth frame {}x{}", img.width(), img.height(), k.width, k.height),
            )
            .with("file", file.display().to_string()));
        }
        Ok(image::imageops::resize(&img, params.width, params.height, image::imageops::FilterType::Triangle))
    };
    let (top, bottom) = (colour("source", &source)?, colour("target", &target)?);
    let mut canvas = RgbImage::new(params.width, 2 * params.height);
    image::imageops::replace(&mut canvas, &top, 0, 0);
    image::imageops::replace(&mut canvas, &bottom, 0, params.height as i64);
    g.training_example(&canvas, &conditions.condition, &params.prompt)
}
