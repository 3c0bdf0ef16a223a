//! `gpcr eval PAIRS_DIR --out results.jsonl`: every pair of a benchmark folder, one JSON line
//! each in the format `shared/bench/score.py` reads.

use super::args::RegistrationFlags;
use super::fusion_args::FusionFlags;
use super::generation_args::{GenerationFlags, register_request};
use super::result_line;
use clap::Args;
use gpcr::cloud::PointCloud;
use gpcr::cloud::io::LoadReport;
use gpcr::engine::{CloudInput, Registrar, Request, RequestOptions};
use gpcr::error::{Error, Result};
use gpcr::eval::{PairEntry, list_pairs, pose_errors, read_matrix, score};
use gpcr::register::Transform;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use std::io::Write;
use std::path::PathBuf;

#[derive(Args, Debug)]
pub struct EvalArgs {
    /// Folder with pairs.tsv and one sub-folder per pair.
    pub pairs: PathBuf,
    /// Where to write one JSON line per pair.
    #[arg(long)]
    pub out: PathBuf,
    /// Print the protocol's scores when the pairs carry gt.txt.
    #[arg(long)]
    pub summary: bool,
    /// Only the first N pairs.
    #[arg(long)]
    pub limit: Option<usize>,
    #[command(flatten)]
    pub reg: RegistrationFlags,
    #[command(flatten)]
    pub fusion: FusionFlags,
    #[command(flatten)]
    pub generation: GenerationFlags,
}

struct Outcome {
    line: serde_json::Value,
    transform: Option<Transform>,
    seconds: Option<f64>,
}

fn run_pair(pair: &PairEntry, a: &EvalArgs, registrar: &Registrar) -> Result<Outcome> {
    let [source, target] = pair.clouds(a.reg.max_points)?;
    let mut options = RequestOptions::default();
    a.reg.apply(&mut options)?;
    a.fusion.apply(&mut options)?;
    a.generation.apply(&mut options);
    let input = |role: &str, (cloud, load): (PointCloud, LoadReport)| -> Result<CloudInput> {
        Ok(CloudInput { name: pair.cloud_file(role)?.display().to_string(), cloud, load, upload: None })
    };
    let request = Request {
        source: input("source", source)?,
        target: input("target", target)?,
        // The pair's colour images are its views' uploaded colour.
        source_image: pair.color_image("source")?,
        target_image: pair.color_image("target")?,
        options,
    };
    let images = a.generation.write_images.as_ref().map(|d| d.join(&pair.id));
    let (_, outcome) = register_request(registrar, request, images.as_deref())?;
    let r = &outcome.result;
    let generation = serde_json::to_value(&outcome.generation).unwrap_or_default();
    let line = result_line::registered(&pair.id, r, generation);
    Ok(Outcome {
        line,
        transform: Some(gpcr::register::result::from_matrix_rows(&r.transform)),
        seconds: Some(r.timings.total),
    })
}

pub fn run(a: EvalArgs) -> Result<i32> {
    let mut pairs = list_pairs(&a.pairs)?;
    if let Some(n) = a.limit {
        pairs.truncate(n);
    }
    let registrar = a.generation.registrar()?;
    // Bad choices are refused once, before any pair is read.
    let mut options = RequestOptions::default();
    a.reg.apply(&mut options)?;
    a.fusion.apply(&mut options)?;
    a.generation.apply(&mut options);
    registrar.check(&options)?;
    let mut out = std::fs::File::create(&a.out).map_err(|e| Error::io(&a.out, &e))?;
    let bar = ProgressBar::with_draw_target(Some(pairs.len() as u64), ProgressDrawTarget::stderr());
    bar.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} pairs  {elapsed} elapsed, ~{eta} left  {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let mut errors = Vec::new();
    let mut seconds = Vec::new();
    for pair in &pairs {
        bar.set_message(pair.id.clone());
        let outcome = run_pair(pair, &a, &registrar).unwrap_or_else(|e| Outcome {
            line: result_line::failed(&pair.id, e.code.as_str(), &e.to_string()),
            transform: None,
            seconds: None,
        });
        writeln!(out, "{}", outcome.line).map_err(|e| Error::io(&a.out, &e))?;
        out.flush().map_err(|e| Error::io(&a.out, &e))?;
        let gt = pair.dir.join("gt.txt");
        if gt.exists() {
            let gt = read_matrix(&gt)?;
            errors.push(outcome.transform.map(|t| pose_errors(&t, &gt)));
        }
        seconds.extend(outcome.seconds);
        bar.inc(1);
    }
    bar.finish_and_clear();
    if a.summary {
        print_scores(&errors, &seconds, pairs.len());
    }
    Ok(0)
}

/// The protocol's scores of `errors` (one per pair with a `gt.txt`, `None` for a failed pair)
/// and the registration `seconds`, as `score.py` prints them.
pub fn print_scores(errors: &[Option<(f64, f64)>], seconds: &[f64], pairs: usize) {
    if errors.is_empty() {
        println!("no summary: none of the {pairs} pairs has a gt.txt");
        return;
    }
    if errors.len() < pairs {
        println!("scoring {} of {pairs} pairs: the others have no gt.txt", errors.len());
    }
    let s = score(errors, seconds);
    println!("pairs {}  failed {}", s.pairs, s.failed);
    println!(
        "Rot@5/10/45    {:5.1} {:5.1} {:5.1}   median {:.2} deg",
        s.rot5, s.rot10, s.rot45, s.rot_median_deg
    );
    println!(
        "Trans@5/10/25  {:5.1} {:5.1} {:5.1}   median {:.2} cm",
        s.trans5, s.trans10, s.trans25, s.trans_median_cm
    );
    println!("RR(15deg,30cm) {:5.1}   seconds/pair median {:.3}", s.rr, s.seconds_median);
}
