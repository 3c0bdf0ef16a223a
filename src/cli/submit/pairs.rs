//! What `gpcr submit` uploads: pairs found in suite folders (`pairs.tsv`, as `gpcr eval` reads
//! them), single pair folders, or explicit file pairs, each with the options sent with it.

use gpcr::camera::Intrinsics;
use gpcr::error::{Error, ErrorCode, Result};
use gpcr::eval::{CLOUD_FILES, PairEntry, list_pairs, read_camera};
use serde_json::{Map, Value, json};
use std::collections::HashSet;
use std::path::{Path, PathBuf};

/// One pair to upload: its files, or why it cannot be (reported as that pair's failure).
pub struct UploadPair {
    pub id: String,
    /// The pair's ground truth (`gt.txt` of its folder), for `--summary`.
    pub gt: Option<PathBuf>,
    pub files: std::result::Result<PairFiles, Error>,
}

/// The files of a pair and the `options` part sent with it.
pub struct PairFiles {
    pub source: PathBuf,
    pub target: PathBuf,
    pub source_color: Option<PathBuf>,
    pub target_color: Option<PathBuf>,
    pub options: Value,
}

/// Every pair named on the command line, in order; ids must be unique within a run (they key
/// the results file and the resume).
pub fn collect(
    folders: &[PathBuf],
    explicit: &[PathBuf],
    options: &Map<String, Value>,
) -> Result<Vec<UploadPair>> {
    let mut pairs = Vec::new();
    for folder in folders {
        if folder.join("pairs.tsv").is_file() {
            pairs.extend(list_pairs(folder)?.into_iter().map(|entry| from_entry(entry, options)));
        } else if is_pair_folder(folder) {
            let id = folder
                .file_name()
                .map_or_else(|| folder.display().to_string(), |n| n.to_string_lossy().into());
            pairs.push(from_entry(PairEntry { id, dir: folder.clone() }, options));
        } else {
            return Err(Error::new(
                ErrorCode::NotFound,
                format!(
                    "{}: neither a suite (pairs.tsv) nor a pair folder (source.* and target.*, any of {})",
                    folder.display(),
                    CLOUD_FILES.join(", ")
                ),
            )
            .with("folder", folder.display().to_string()));
        }
    }
    for two in explicit.chunks(2) {
        let [source, target] = two else { unreachable!("clap takes --pair's values two at a time") };
        let id = format!("{} -> {}", source.display(), target.display());
        let files = PairFiles {
            source: source.clone(),
            target: target.clone(),
            source_color: None,
            target_color: None,
            options: Value::Object(options.clone()),
        };
        pairs.push(UploadPair { id, gt: None, files: Ok(files) });
    }
    let mut seen = HashSet::new();
    for p in &pairs {
        if !seen.insert(p.id.as_str()) {
            return Err(Error::new(
                ErrorCode::InvalidArgument,
                format!(
                    "pair id {:?} is named twice: ids key the results file, so submit one suite per --out",
                    p.id
                ),
            )
            .with("id", p.id.clone()));
        }
    }
    if pairs.is_empty() {
        return Err(Error::invalid_argument(
            "pairs",
            "",
            "name suite or pair folders, or --pair SOURCE TARGET",
        ));
    }
    Ok(pairs)
}

fn is_pair_folder(dir: &Path) -> bool {
    let entry = PairEntry { id: String::new(), dir: dir.to_path_buf() };
    entry.cloud_file("source").is_ok() && entry.cloud_file("target").is_ok()
}

fn from_entry(entry: PairEntry, options: &Map<String, Value>) -> UploadPair {
    let files = (|| {
        Ok(PairFiles {
            source: entry.cloud_file("source")?,
            target: entry.cloud_file("target")?,
            source_color: entry.color_file("source"),
            target_color: entry.color_file("target"),
            options: Value::Object(with_camera(options, read_camera(&entry.dir)?)),
        })
    })();
    let gt = Some(entry.dir.join("gt.txt")).filter(|p| p.is_file());
    UploadPair { id: entry.id, gt, files }
}

/// The user's options, plus the pair's camera (`camera.json`) where they set none: what
/// `gpcr eval` reads the same folder with, so a server registers it alike.
fn with_camera(options: &Map<String, Value>, camera: Option<(Intrinsics, f64)>) -> Map<String, Value> {
    let mut out = options.clone();
    if let Some((k, depth_scale)) = camera {
        let has_own =
            ["intrinsics", "source_intrinsics", "target_intrinsics"].iter().any(|f| out.contains_key(*f));
        if !has_own {
            out.insert(
                "intrinsics".into(),
                json!({"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "width": k.width, "height": k.height}),
            );
        }
        out.entry("depth_scale").or_insert(json!(depth_scale));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_pair_camera_fills_only_what_the_user_left_out() {
        let k = Intrinsics { fx: 500.0, fy: 501.0, cx: 320.0, cy: 240.0, width: 640, height: 480 };
        let mine = json!({"seed": 3, "depth_scale": 5000}).as_object().unwrap().clone();
        let o = with_camera(&mine, Some((k, 1000.0)));
        assert_eq!(o["intrinsics"]["fy"], 501.0);
        assert_eq!((o["depth_scale"].clone(), o["seed"].clone()), (json!(5000), json!(3)));
        let own = json!({"source_intrinsics": [1, 1, 1, 1]}).as_object().unwrap().clone();
        assert!(!with_camera(&own, Some((k, 1000.0))).contains_key("intrinsics"));
        assert_eq!(with_camera(&mine, None), mine);
    }
}
