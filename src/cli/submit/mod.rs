//! `gpcr submit --server URL PAIRS...`: register a folder of pairs on a running server, the way
//! `gpcr eval` registers it here. Pairs are uploaded `--concurrency` at a time, each followed
//! through its job's events; busy answers are waited out as the server asks and dropped
//! connections retried with backoff; one line per pair goes to `--out` in the format
//! `shared/bench/score.py` reads, and a run that was interrupted resumes where it stopped.

mod client;
mod pairs;
mod progress;
mod results;

use super::eval::print_scores;
use super::result_line;
use clap::Args;
use client::{Failure, Retries, RetryLog, Server, Tally, Unfollowed, Upload};
use futures_util::StreamExt;
use gpcr::error::{Error, ErrorCode, Result};
use gpcr::eval::{pose_errors, read_matrix};
use gpcr::register::result::{RegistrationResult, from_matrix_rows};
use pairs::{PairFiles, UploadPair};
use progress::RunProgress;
use results::ResultsFile;
use serde_json::{Map, Value, json};
use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Mutex;
use std::time::Instant;

/// The environment variable holding the server's bearer token (`server.auth_token`).
const TOKEN_VAR: &str = "GPCR_SERVER_TOKEN";

#[derive(Args, Debug)]
pub struct SubmitArgs {
    /// Suite folders (pairs.tsv and a folder per pair, as `gpcr eval` reads them) or pair
    /// folders (source.* and target.* in any format gpcr reads; camera.json and
    /// source/target.color.jpg|png are sent with them).
    pub pairs: Vec<PathBuf>,
    /// The server's base URL. Plain HTTP: reach an HTTPS-only server through a TLS proxy.
    #[arg(long, default_value = "http://127.0.0.1:8080")]
    pub server: String,
    /// An explicit pair of cloud files (repeatable); give intrinsics, if needed, in --options.
    #[arg(long, num_args = 2, value_names = ["SOURCE", "TARGET"])]
    pub pair: Vec<PathBuf>,
    /// Where to write one JSON line per pair (appended to when resuming).
    #[arg(long, default_value = "results.jsonl")]
    pub out: PathBuf,
    /// Pairs in flight at once (uploading, queued or running on the server).
    #[arg(long, default_value_t = 4)]
    pub concurrency: usize,
    /// Options for every pair, as the server's `options` part (JSON text, or @FILE); a pair's
    /// camera.json fills in intrinsics and depth_scale where these leave them out.
    #[arg(long)]
    pub options: Option<String>,
    /// Failed connections retried in a row (with backoff) before a pair is given up.
    #[arg(long, default_value_t = 10)]
    pub retries: u32,
    /// Start over: replace what --out holds instead of resuming from it.
    #[arg(long)]
    pub fresh: bool,
    /// Print the protocol's scores when the pairs carry gt.txt.
    #[arg(long)]
    pub summary: bool,
    /// Only the first N pairs.
    #[arg(long)]
    pub limit: Option<usize>,
}

pub fn run(a: SubmitArgs) -> Result<i32> {
    if a.server.starts_with("https://") {
        return Err(Error::invalid_argument(
            "server",
            &a.server,
            "this build speaks plain HTTP: reach an HTTPS server through a local TLS proxy, or its HTTP port",
        ));
    }
    if !a.server.starts_with("http://") {
        return Err(Error::invalid_argument(
            "server",
            &a.server,
            "expected a URL such as http://127.0.0.1:8080",
        ));
    }
    if a.concurrency == 0 {
        return Err(Error::invalid_argument("concurrency", 0, "at least 1 pair in flight"));
    }
    let options = options_of(a.options.as_deref())?;
    let mut pairs = pairs::collect(&a.pairs, &a.pair, &options)?;
    if let Some(n) = a.limit {
        pairs.truncate(n);
    }
    let token = std::env::var(TOKEN_VAR).ok().filter(|t| !t.is_empty());
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| Error::internal(format!("cannot start the async runtime: {e}")))?;
    runtime.block_on(submit_all(&a, &pairs, token))
}

/// `--options`: a JSON object, given inline or as @FILE.
fn options_of(text: Option<&str>) -> Result<Map<String, Value>> {
    let Some(text) = text else { return Ok(Map::new()) };
    let (json, source) = match text.strip_prefix('@') {
        Some(path) => (
            std::fs::read_to_string(path).map_err(|e| Error::io(std::path::Path::new(path), &e))?,
            path.to_string(),
        ),
        None => (text.to_string(), "--options".to_string()),
    };
    match serde_json::from_str::<Value>(&json) {
        Ok(Value::Object(m)) => Ok(m),
        Ok(other) => {
            Err(Error::invalid_argument("options", &source, format!("expected a JSON object, got {other}")))
        }
        Err(e) => Err(Error::invalid_argument("options", &source, format!("not JSON: {e}"))),
    }
}

/// A pair's end: its line, and what the summary and the exit code need.
struct PairDone {
    slot: usize,
    line: Value,
    failure: Option<Failure>,
    seconds: Option<f64>,
    trusted: bool,
}

async fn submit_all(a: &SubmitArgs, pairs: &[UploadPair], token: Option<String>) -> Result<i32> {
    let started = Instant::now();
    let has_token = token.is_some();
    let tally = Tally::default();
    let server = Server::new(&a.server, token, a.retries).map_err(|f| run_error(&f, has_token))?;
    server.models(&mut RetryLog::new(&tally)).await.map_err(|f| run_error(&f, has_token))?;
    let (results, resume) = ResultsFile::open(&a.out, &server.base, a.fresh)?;
    let todo: Vec<&UploadPair> = pairs.iter().filter(|p| !resume.done.contains(&p.id)).collect();
    let skipped = pairs.len() - todo.len();
    if skipped > 0 || resume.dropped > 0 || !resume.accepted.is_empty() {
        eprintln!(
            "resuming {}: {skipped} pairs already registered, {} failed lines dropped to retry, {} jobs followed again",
            a.out.display(),
            resume.dropped,
            resume.accepted.len()
        );
    }
    let results = Mutex::new(results);
    let progress = RunProgress::new(todo.len(), &tally);
    let mut ended: Vec<PairDone> = Vec::new();
    let mut runs = futures_util::stream::iter(todo.iter().enumerate())
        .map(|(slot, pair)| {
            let job = resume.accepted.get(&pair.id).cloned();
            register_pair(&server, pair, job, slot, &progress, &tally, &results)
        })
        .buffer_unordered(a.concurrency);
    while let Some(done) = runs.next().await {
        progress.finished(done.slot, done.failure.is_none());
        lock(&results).write(&done.line)?;
        if let Some(f) = done.failure.as_ref().filter(|f| f.stops_the_run()) {
            progress.clear();
            return Err(run_error(f, has_token));
        }
        ended.push(done);
    }
    drop(runs);
    progress.clear();
    results.into_inner().unwrap_or_else(|e| e.into_inner()).complete()?;
    report(a, &server, &ended, skipped, tally.totals(), started.elapsed().as_secs_f64());
    if a.summary {
        print_scores(
            &score_file(a, pairs)?,
            &ended.iter().filter_map(|d| d.seconds).collect::<Vec<_>>(),
            pairs.len(),
        );
    }
    let first_failure = ended.iter().filter(|d| d.failure.is_some()).min_by_key(|d| d.slot);
    Ok(first_failure
        .and_then(|d| d.failure.as_ref())
        .map_or(0, |f| ErrorCode::parse(&f.code).map_or(1, ErrorCode::exit_code)))
}

fn lock(results: &Mutex<ResultsFile>) -> std::sync::MutexGuard<'_, ResultsFile> {
    results.lock().unwrap_or_else(|e| e.into_inner())
}

/// Register one pair: send it (or follow the job an earlier run sent), follow its job to the
/// end, send it again if the server lost it; its line either way.
async fn register_pair(
    server: &Server,
    pair: &UploadPair,
    job: Option<String>,
    slot: usize,
    progress: &RunProgress<'_>,
    tally: &Tally,
    results: &Mutex<ResultsFile>,
) -> PairDone {
    let started = Instant::now();
    let mut log = RetryLog::new(tally);
    let outcome = match &pair.files {
        Ok(files) => follow_to_end(server, &pair.id, files, job, slot, progress, results, &mut log).await,
        Err(e) => Err(Failure::from_error(e)),
    };
    let retries = log.pair;
    let wall = started.elapsed().as_secs_f64();
    let registered = outcome.and_then(|(job, view)| {
        serde_json::from_value::<RegistrationResult>(view["result"].clone())
            .map(|r| (job, r, view["generation"].clone()))
            .map_err(|e| {
                Failure::from_error(&Error::internal(format!(
                    "job {}'s result is not a registration: {e}",
                    view["id"]
                )))
            })
    });
    match registered {
        Ok((job, r, generation)) => {
            let mut line = result_line::registered(&pair.id, &r, generation);
            extend(
                &mut line,
                json!({"job": job, "wall_seconds": wall, "retries": retries.total(), "retried": retries}),
            );
            PairDone { slot, line, failure: None, seconds: Some(r.timings.total), trusted: r.success }
        }
        Err(f) => {
            let mut line = result_line::failed(&pair.id, &f.code, &f.message);
            extend(
                &mut line,
                json!({"status": f.status, "details": f.details, "wall_seconds": wall, "retries": retries.total(), "retried": retries}),
            );
            PairDone { slot, line, failure: Some(f), seconds: None, trusted: false }
        }
    }
}

fn extend(line: &mut Value, more: Value) {
    if let (Some(l), Value::Object(m)) = (line.as_object_mut(), more) {
        l.extend(m);
    }
}

/// The job of a pair followed to its end: its id and final view (succeeded), or why not.
#[allow(clippy::too_many_arguments)]
async fn follow_to_end(
    server: &Server,
    id: &str,
    files: &PairFiles,
    job: Option<String>,
    slot: usize,
    progress: &RunProgress<'_>,
    results: &Mutex<ResultsFile>,
    log: &mut RetryLog<'_>,
) -> std::result::Result<(String, Value), Failure> {
    let mut upload = None;
    let mut job = match job {
        Some(job) => job,
        None => send(server, id, files, &mut upload, results, log).await?,
    };
    loop {
        match server.follow(&job, &mut |p| progress.set(slot, p), log).await {
            Ok(view) if view["status"] == "succeeded" => return Ok((job, view)),
            Ok(view) => return Err(Failure::from_job(&view)),
            Err(Unfollowed::Failed(f)) => return Err(f),
            Err(Unfollowed::Lost) if log.pair.resubmits >= server.patience() => {
                return Err(Failure::from_error(&Error::new(
                    ErrorCode::NotFound,
                    format!(
                        "the server lost this pair's job {} times (last {job}); giving up",
                        log.pair.resubmits + 1
                    ),
                )));
            }
            Err(Unfollowed::Lost) => {
                log.resubmit();
                job = send(server, id, files, &mut upload, results, log).await?;
            }
        }
    }
}

/// Upload the pair (its files read at the first need) and journal the job it was accepted as.
async fn send(
    server: &Server,
    id: &str,
    files: &PairFiles,
    upload: &mut Option<Upload>,
    results: &Mutex<ResultsFile>,
    log: &mut RetryLog<'_>,
) -> std::result::Result<String, Failure> {
    if upload.is_none() {
        *upload = Some(Upload::read(files).await?);
    }
    let Some(body) = upload.as_ref() else { unreachable!("read just above") };
    let job = server.submit(body, log).await?;
    lock(results).accepted(id, &job, &server.base).map_err(|e| Failure::from_error(&e))?;
    Ok(job)
}

/// A failure that ends the run, as the CLI's error.
fn run_error(f: &Failure, has_token: bool) -> Error {
    let code = ErrorCode::parse(&f.code).unwrap_or(ErrorCode::Internal);
    let message = match (code, has_token) {
        (ErrorCode::Unauthorized, false) => {
            format!("{}: the server wants a bearer token: set {TOKEN_VAR}", f.message)
        }
        (ErrorCode::Unauthorized, true) => {
            format!("{}: the server refused the token in {TOKEN_VAR}", f.message)
        }
        _ => f.message.clone(),
    };
    let mut e = Error::new(code, message);
    if let Value::Object(d) = &f.details {
        e.details.extend(d.clone());
    }
    e
}

/// The run in a few lines (stderr): what ended how, the retries, the times.
fn report(a: &SubmitArgs, server: &Server, ended: &[PairDone], skipped: usize, retries: Retries, wall: f64) {
    let failed: Vec<&PairDone> = ended.iter().filter(|d| d.failure.is_some()).collect();
    let registered = ended.len() - failed.len();
    let trusted = ended.iter().filter(|d| d.trusted).count();
    let mut seconds: Vec<f64> = ended.iter().filter_map(|d| d.seconds).collect();
    seconds.sort_by(f64::total_cmp);
    let median = seconds.get(seconds.len() / 2).copied().unwrap_or(0.0);
    eprintln!(
        "{} pairs sent to {}: {registered} registered ({trusted} trusted by the verdict), {} failed, {skipped} already in {}",
        ended.len(),
        server.base,
        failed.len(),
        a.out.display()
    );
    eprintln!(
        "retries {}: {} busy answers waited out, {} reconnections, {} jobs sent again",
        retries.total(),
        retries.busy,
        retries.reconnects,
        retries.resubmits
    );
    eprintln!(
        "registration seconds/pair median {median:.3} (on the server); wall {wall:.1} s, {:.2} s/pair",
        wall / ended.len().max(1) as f64
    );
    let mut codes: HashMap<&str, usize> = HashMap::new();
    for d in &failed {
        if let Some(f) = &d.failure {
            *codes.entry(f.code.as_str()).or_default() += 1;
        }
    }
    for d in failed.iter().take(5) {
        if let (Some(f), Some(id)) = (&d.failure, d.line["id"].as_str()) {
            eprintln!("  failed {id}: {} ({})", f.message, f.code);
        }
    }
    if failed.len() > 5 {
        eprintln!("  ... {} more failures in {}: {codes:?}", failed.len() - 5, a.out.display());
    }
}

/// Pose errors of every pair with a ground truth, from the results file (earlier runs' lines
/// included).
fn score_file(a: &SubmitArgs, pairs: &[UploadPair]) -> Result<Vec<Option<(f64, f64)>>> {
    let text = std::fs::read_to_string(&a.out).map_err(|e| Error::io(&a.out, &e))?;
    let mut transforms = HashMap::new();
    for line in text.lines() {
        if let Ok(v) = serde_json::from_str::<Value>(line)
            && let (Some(id), Ok(t)) =
                (v["id"].as_str(), serde_json::from_value::<[[f64; 4]; 4]>(v["transform"].clone()))
        {
            transforms.insert(id.to_string(), from_matrix_rows(&t));
        }
    }
    let mut errors = Vec::new();
    for p in pairs {
        if let Some(gt) = &p.gt {
            let gt = read_matrix(gt)?;
            errors.push(transforms.get(&p.id).map(|t| pose_errors(t, &gt)));
        }
    }
    Ok(errors)
}
