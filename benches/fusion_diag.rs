//! Diagnostics of the fusion on a benchmark suite with ground truth (colour views): how many
//! correspondences of each match set are right, and how often the true match ranks first in
//! each descriptor space. Run by hand:
//! `GPCR_DIAG_PAIRS=/tmp/pairs/7s-gap200 cargo bench --bench fusion_diag`
//! (`GPCR_DIAG_OPTIONS` takes a JSON object of fusion options, `GPCR_DIAG_W` the concat weight).

use gpcr::eval::{list_pairs, read_matrix};
use gpcr::features::lift::View;
use gpcr::features::sets::{dense_sets, keypoint_set};
use gpcr::features::{FusionOptions, ImageBackend};
use gpcr::register::params::RegistrationParams;
use gpcr::register::pipeline::{Quiet, geometric_matches, prepare};
use gpcr::register::stats::SetStats;
use gpcr::register::transform_point;

fn main() {
    let Ok(dir) = std::env::var("GPCR_DIAG_PAIRS") else {
        eprintln!("set GPCR_DIAG_PAIRS to a folder made by ../shared/bench/rgbd_pairs.py");
        return;
    };
    match_set_precision(&dir);
    descriptor_ranks(&dir);
}

/// Both views in colour, through each cloud's camera.
fn colour_views(
    pair: &gpcr::eval::PairEntry,
    s: &gpcr::cloud::PointCloud,
    t: &gpcr::cloud::PointCloud,
) -> (View, View) {
    let img = |r: &str| pair.color_image(r).unwrap();
    let (is, it) = (img("source"), img("target"));
    (View::new(s, is.as_ref()).expect("a colour view"), View::new(t, it.as_ref()).expect("a colour view"))
}

fn match_set_precision(dir: &str) {
    let o: FusionOptions = std::env::var("GPCR_DIAG_OPTIONS")
        .map(|s| serde_json::from_str(&s).expect("options JSON"))
        .unwrap_or_default();
    let p = RegistrationParams::default();
    let mut totals = std::collections::BTreeMap::<String, (usize, usize)>::new();
    for pair in list_pairs(std::path::Path::new(dir)).unwrap() {
        let [(s, _), (t, _)] = pair.clouds(usize::MAX).unwrap();
        let gt = read_matrix(&pair.dir.join("gt.txt")).unwrap();
        let mut pp = prepare(&s, &t, &p, &Quiet).unwrap();
        let geo = geometric_matches(&mut pp, &p);
        let (vs, vt) = colour_views(&pair, &s, &t);
        let mut sets = vec![(geo, SetStats::Geometry)];
        for &b in &o.image_features {
            if b == ImageBackend::Keypoints {
                sets.push(keypoint_set(&pp, &vs, &vt, &o, 0));
            } else {
                sets.extend(dense_sets(&pp, &vs, &vt, b, &o, &p, &Default::default()).unwrap());
            }
        }
        let v = pp.voxel.voxel;
        let mut line = format!("{} ", pair.id);
        for (set, stats) in &sets {
            let right = set
                .matches
                .iter()
                .filter(|m| {
                    let a = transform_point(&gt, pp.source.down.cloud.points[m.source as usize]);
                    let b = pp.target.down.cloud.points[m.target as usize];
                    let d2: f32 = (0..3).map(|k| (a[k] - b[k]).powi(2)).sum();
                    d2 <= (1.5 * v).powi(2)
                })
                .count();
            let e = totals.entry(set.label.to_string()).or_default();
            e.0 += right;
            e.1 += set.matches.len();
            line += &format!(
                " {}: {right}/{} {}",
                set.label,
                set.matches.len(),
                match stats {
                    SetStats::Geometry => String::new(),
                    other => serde_json::to_string(other).unwrap_or_default(),
                }
            );
        }
        println!("{line}");
    }
    println!("totals {totals:?}");
}

/// For source points in the ground-truth overlap: how often the true target point is the
/// nearest (or among the 10 nearest) in each descriptor space.
fn descriptor_ranks(dir: &str) {
    use gpcr::features::fuse::concat;
    use gpcr::features::sets::lifted_image_features;
    use gpcr::register::matching::Features;
    let o: FusionOptions = std::env::var("GPCR_DIAG_OPTIONS")
        .map(|s| serde_json::from_str(&s).expect("options JSON"))
        .unwrap_or_default();
    let w: f32 = std::env::var("GPCR_DIAG_W").ok().and_then(|s| s.parse().ok()).unwrap_or(0.5);
    let p = RegistrationParams::default();
    let ranks = |fs: &Features, ft: &Features, pairs: &[(usize, usize)]| -> (usize, usize) {
        let (mut h1, mut h10) = (0, 0);
        for &(i, j) in pairs {
            let d = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f32>();
            let dj = d(fs.row(i), ft.row(j));
            let better = (0..ft.len()).filter(|&k| d(fs.row(i), ft.row(k)) < dj).count();
            h1 += (better == 0) as usize;
            h10 += (better < 10) as usize;
        }
        (h1, h10)
    };
    for pair in list_pairs(std::path::Path::new(dir)).unwrap() {
        let [(s, _), (t, _)] = pair.clouds(usize::MAX).unwrap();
        let gt = read_matrix(&pair.dir.join("gt.txt")).unwrap();
        let pp = prepare(&s, &t, &p, &Quiet).unwrap();
        let (vs, vt) = colour_views(&pair, &s, &t);
        let v = pp.voxel.voxel;
        let truth: Vec<(usize, usize)> = pp
            .source
            .down
            .cloud
            .points
            .iter()
            .enumerate()
            .filter_map(|(i, q)| {
                let n = pp.target.index.nearest_within(&transform_point(&gt, *q), v)?;
                Some((i, n.index as usize))
            })
            .collect();
        let lifted = lifted_image_features(&pp, &vs, &vt, ImageBackend::Color, &o, &Default::default())
            .unwrap()
            .unwrap();
        let (is, it) = (lifted.source, lifted.target);
        let geo = ranks(&pp.source.features, &pp.target.features, &truth);
        let image = ranks(&is, &it, &truth);
        let cat = ranks(&concat(&pp.source.features, &is, w), &concat(&pp.target.features, &it, w), &truth);
        println!(
            "{} overlap {:4}  hit@1/hit@10  fpfh {:?}  image {:?}  concat {:?}",
            pair.id,
            truth.len(),
            geo,
            image,
            cat
        );
    }
}
