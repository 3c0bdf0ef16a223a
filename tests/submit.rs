//! `gpcr submit` as a batch user runs it: the real binary against a real `gpcr serve` on a
//! free port, on synthetic pairs written as `gpcr sample` writes them (no data needed, so these
//! run in a lone clone), scored against their ground truth and against `gpcr eval`.

mod common;

use common::*;
use gpcr::eval::{pose_errors, read_matrix};
use serde_json::Value;
use std::collections::BTreeMap;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

/// Options that make each synthetic job take a few seconds (a 3 cm voxel), so that a run can be
/// interrupted, or its server killed, while jobs are in flight.
const SLOW: &str = r#"{"voxel": 0.03}"#;

fn gpcr() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_gpcr"));
    c.env_remove("GPCR_SERVER_TOKEN");
    c
}

fn submit(server: &str, out: &Path, extra: &[&str], folder: &Path) -> Command {
    let mut c = gpcr();
    c.args(["submit", "--server", server, "--out"]).arg(out).args(extra).arg(folder);
    c
}

fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

/// A suite (pairs.tsv and a folder per pair) of synthetic pairs `seeds`, ids `p<seed>`.
fn sample_suite(dir: &Path, seeds: &[u64]) -> PathBuf {
    let suite = dir.join("suite");
    let mut tsv = String::from("id\tseed\n");
    for &seed in seeds {
        let id = format!("p{seed}");
        gpcr::synth::sample_pair(seed, false).write(&suite.join(&id)).unwrap();
        tsv += &format!("{id}\t{seed}\n");
    }
    std::fs::write(suite.join("pairs.tsv"), tsv).unwrap();
    suite
}

/// The complete lines of a results file, in order.
fn lines(path: &Path) -> Vec<Value> {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    text.lines().filter_map(|l| serde_json::from_str(l).ok()).collect()
}

fn by_id(lines: &[Value]) -> BTreeMap<String, Value> {
    lines.iter().map(|l| (l["id"].as_str().unwrap().to_string(), l.clone())).collect()
}

/// Each registered line within 2 deg / 5 cm of its pair's ground truth and trusted.
fn assert_near_truth(suite: &Path, lines: &BTreeMap<String, Value>) {
    for (id, l) in lines {
        let rows: [[f64; 4]; 4] = serde_json::from_value(l["transform"].clone()).expect(id);
        let (re, te) = pose_errors(&as_matrix(&rows), &read_matrix(&suite.join(id).join("gt.txt")).unwrap());
        assert!(re < 2.0 && te < 0.05, "{id}: {re} deg, {te} m from the ground truth");
        assert_eq!(l["success"], true, "{id}: {l}");
    }
}

/// A pair's retries of one kind, summed over lines.
fn retried(lines: &BTreeMap<String, Value>, kind: &str) -> u64 {
    lines.values().map(|l| l["retried"][kind].as_u64().unwrap()).sum()
}

/// `GET path` over a plain socket (the tests' own view of the server, beside the client's).
fn http_get(base: &str, path: &str) -> String {
    let host = base.trim_start_matches("http://");
    let mut s = std::net::TcpStream::connect(host).unwrap();
    write!(s, "GET {path} HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n\r\n").unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).unwrap();
    out
}

/// How many `POST /v1/registrations` the server answered with `status`.
fn posts(server: &ServeProcess, status: u16) -> u64 {
    let metrics = http_get(&server.base, "/metrics");
    let want = [r#"method="POST""#, r#"route="/v1/registrations""#, &format!(r#"status="{status}""#)];
    metrics
        .lines()
        .filter(|l| l.starts_with("gpcr_http_requests_total{") && want.iter().all(|w| l.contains(w)))
        .map(|l| l.rsplit(' ').next().unwrap().parse::<f64>().unwrap() as u64)
        .sum()
}

/// Wait until `path` holds at least `n` complete lines.
fn wait_for_lines(path: &Path, n: usize, limit: Duration) {
    let deadline = Instant::now() + limit;
    while lines(path).len() < n {
        assert!(Instant::now() < deadline, "{} did not reach {n} lines in {limit:?}", path.display());
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// The end of a run across a server restart: it succeeded, its 4 pairs are near their truth, and
/// `lost` (the jobs the restart took) were sent again. The lines and the client's stderr.
fn every_pair_registered_again(
    client: std::process::Child,
    suite: &Path,
    out: &Path,
    lost: &str,
) -> (BTreeMap<String, Value>, String) {
    let run: Output = client.wait_with_output().unwrap();
    let stderr = text(&run.stderr);
    assert!(run.status.success(), "{stderr}");
    let all = by_id(&lines(out));
    assert_eq!(all.len(), 4, "{stderr}");
    assert_near_truth(suite, &all);
    assert!(retried(&all, "resubmits") >= 1, "{lost} were sent again: {stderr}");
    (all, stderr)
}

#[test]
fn a_suite_through_a_queue_of_two_registers_every_pair_as_eval_does() {
    let dir = tempfile::tempdir().unwrap();
    let suite = sample_suite(dir.path(), &[1, 2, 3, 4, 5, 6]);
    let server = ServeProcess::start(&[("GPCR_QUEUE__CAPACITY", "2")]);
    let out = dir.path().join("remote.jsonl");
    let run = submit(&server.base, &out, &["--concurrency", "6", "--summary"], &suite).output().unwrap();
    let stderr = text(&run.stderr);
    assert!(run.status.success(), "{stderr}");
    let remote = by_id(&lines(&out));
    assert_eq!(remote.len(), 6, "{stderr}");
    assert_near_truth(&suite, &remote);
    // Six pairs at once into one running job and two queue places: the server refused some
    // (503 + Retry-After) and each refusal was waited out and counted in its pair's line.
    let busy = retried(&remote, "busy");
    assert!(busy >= 1, "no pair met a full queue: {stderr}");
    assert_eq!(posts(&server, 503), busy, "every 503 the server sent is a counted retry");
    assert_eq!(posts(&server, 202), 6, "each pair accepted once");
    assert!(stderr.contains(&format!("retries {busy}: {busy} busy answers waited out")), "{stderr}");
    assert!(text(&run.stdout).contains("RR(15deg,30cm) 100.0"), "{}", text(&run.stdout));
    // The same folder registered here gives the same transforms: `submit` benchmarks a server
    // the way `eval` benchmarks this machine.
    let here = dir.path().join("local.jsonl");
    let eval = gpcr().args(["eval"]).arg(&suite).arg("--out").arg(&here).output().unwrap();
    assert!(eval.status.success(), "{}", text(&eval.stderr));
    for (id, local) in by_id(&lines(&here)) {
        let (a, b): ([[f64; 4]; 4], [[f64; 4]; 4]) = (
            serde_json::from_value(remote[&id]["transform"].clone()).unwrap(),
            serde_json::from_value(local["transform"].clone()).unwrap(),
        );
        let diff = (0..16).map(|k| (a[k / 4][k % 4] - b[k / 4][k % 4]).abs()).fold(0.0, f64::max);
        assert!(diff < 1e-9, "{id}: the server's transform differs from eval's by {diff}");
        assert_eq!(
            (&remote[&id]["inliers"], &remote[&id]["seed"]),
            (&local["inliers"], &local["seed"]),
            "{id}"
        );
    }
}

#[test]
fn an_interrupted_run_resumes_without_sending_any_pair_twice() {
    let dir = tempfile::tempdir().unwrap();
    let suite = sample_suite(dir.path(), &[1, 2, 3, 4]);
    let server = ServeProcess::start(&[]);
    let out = dir.path().join("r.jsonl");
    let args = ["--concurrency", "2", "--options", SLOW];
    let journal = dir.path().join("r.jsonl.jobs");
    let journaled = || std::fs::read_to_string(&journal).map_or(0, |t| t.lines().count());
    let mut first = submit(&server.base, &out, &args, &suite).stderr(Stdio::null()).spawn().unwrap();
    // Interrupted with a pair finished and both places taken by accepted, journaled jobs: not
    // in the few milliseconds between a 202 and its journal line (a pair accepted there is
    // sent again on resume: the one duplicate the journal cannot prevent).
    let deadline = Instant::now() + Duration::from_secs(180);
    loop {
        // The journal first: if it then holds two more than the lines, both places were taken
        // by accepted jobs when it was read, and no pair has finished since.
        let accepted = journaled();
        let done = lines(&out).len();
        if done >= 1 && accepted == done + 2 {
            break;
        }
        assert!(Instant::now() < deadline, "the run never had a pair done and two in flight");
        std::thread::sleep(Duration::from_millis(5));
    }
    // As a dropped SSH session or a Ctrl-C would: no chance to tidy up.
    first.kill().unwrap();
    first.wait().unwrap();
    let before = lines(&out);
    assert!(before.len() < 4, "the run ended before it could be interrupted");
    assert!(journaled() > before.len(), "in-flight jobs journaled");
    let again = submit(&server.base, &out, &args, &suite).output().unwrap();
    let stderr = text(&again.stderr);
    assert!(again.status.success(), "{stderr}");
    assert!(stderr.contains(&format!("{} pairs already registered", before.len())), "{stderr}");
    let after = lines(&out);
    assert_eq!(&after[..before.len()], &before[..], "finished lines are kept as they were");
    let all = by_id(&after);
    assert_eq!((after.len(), all.len()), (4, 4), "one line a pair");
    assert_near_truth(&suite, &all);
    // Jobs accepted before the interruption were followed again, not sent again.
    assert_eq!(posts(&server, 202), 4, "a pair was sent twice: {stderr}");
    assert!(!journal.exists(), "a finished run leaves no journal");
}

#[test]
fn a_broken_file_is_reported_with_its_code_while_the_others_register() {
    let dir = tempfile::tempdir().unwrap();
    let suite = sample_suite(dir.path(), &[1, 2, 3]);
    // A PLY comes before the depth PNG in a pair folder: this one is what the server gets.
    std::fs::write(suite.join("p2/source.ply"), b"ply\nbroken").unwrap();
    let mut tsv = std::fs::read_to_string(suite.join("pairs.tsv")).unwrap();
    tsv += "gone\t0\n";
    std::fs::write(suite.join("pairs.tsv"), tsv).unwrap();
    let server = ServeProcess::start(&[]);
    let out = dir.path().join("r.jsonl");
    let run = submit(&server.base, &out, &[], &suite).output().unwrap();
    let stderr = text(&run.stderr);
    // The exit code is the first failed pair's (invalid_point_cloud: 3).
    assert_eq!(run.status.code(), Some(3), "{stderr}");
    let all = by_id(&lines(&out));
    let broken = &all["p2"];
    assert_eq!(
        (broken["code"].as_str(), broken["status"].as_u64()),
        (Some("invalid_point_cloud"), Some(400))
    );
    assert_eq!(broken["details"]["part"], "source", "{broken}");
    assert!(broken["error"].as_str().unwrap().contains("source.ply"), "{broken}");
    assert_eq!(all["gone"]["code"], "not_found", "a pair without files fails here, before any upload");
    assert!(stderr.contains("failed p2:") && stderr.contains("(invalid_point_cloud)"), "{stderr}");
    let good: BTreeMap<String, Value> = all.into_iter().filter(|(id, _)| id == "p1" || id == "p3").collect();
    assert_near_truth(&suite, &good);
    // Run again: the failures are retried, the registered pairs are not sent again.
    let again = submit(&server.base, &out, &[], &suite).output().unwrap();
    assert_eq!(again.status.code(), Some(3), "{}", text(&again.stderr));
    assert_eq!(posts(&server, 202), 2);
    assert_eq!(posts(&server, 400), 2, "p2 sent once a run");
    assert_eq!(lines(&out).len(), 4, "the first run's failures were replaced, not added to");
}

#[test]
fn a_server_behind_a_token_takes_gpcr_server_token() {
    let dir = tempfile::tempdir().unwrap();
    let suite = sample_suite(dir.path(), &[5]);
    let pair = suite.join("p5");
    let server = ServeProcess::start(&[("GPCR_SERVER__AUTH_TOKEN", "s3cret")]);
    let out = dir.path().join("r.jsonl");
    let none = submit(&server.base, &out, &[], &pair).output().unwrap();
    let stderr = text(&none.stderr);
    assert_eq!(none.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("set GPCR_SERVER_TOKEN") && stderr.contains("code: unauthorized"), "{stderr}");
    assert!(lines(&out).is_empty(), "nothing read or sent before the token was checked");
    let wrong = submit(&server.base, &out, &[], &pair).env("GPCR_SERVER_TOKEN", "guess").output().unwrap();
    assert_eq!(wrong.status.code(), Some(2));
    assert!(text(&wrong.stderr).contains("refused the token"), "{}", text(&wrong.stderr));
    let right = submit(&server.base, &out, &[], &pair).env("GPCR_SERVER_TOKEN", "s3cret").output().unwrap();
    assert!(right.status.success(), "{}", text(&right.stderr));
    // A single pair folder's id is its folder's name.
    assert_near_truth(&suite, &by_id(&lines(&out)));
    // Explicit files: the options carry what a folder's camera.json would.
    let (s, t) = (pair.join("source.depth.png"), pair.join("target.depth.png"));
    let files = dir.path().join("files.jsonl");
    let run = gpcr()
        .args(["submit", "--server", &server.base, "--out"])
        .arg(&files)
        .arg("--pair")
        .args([&s, &t])
        .args(["--options", &synthetic_options(5)])
        .env("GPCR_SERVER_TOKEN", "s3cret")
        .output()
        .unwrap();
    assert!(run.status.success(), "{}", text(&run.stderr));
    let line = &lines(&files)[0];
    assert_eq!(line["id"].as_str(), Some(format!("{} -> {}", s.display(), t.display()).as_str()));
    let rows: [[f64; 4]; 4] = serde_json::from_value(line["transform"].clone()).unwrap();
    let (re, te) = pose_errors(&as_matrix(&rows), &read_matrix(&pair.join("gt.txt")).unwrap());
    assert!(re < 2.0 && te < 0.05, "explicit files: {re} deg, {te} m");
}

#[test]
fn a_server_that_starts_late_and_restarts_midway_loses_no_pair() {
    let dir = tempfile::tempdir().unwrap();
    let suite = sample_suite(dir.path(), &[1, 2, 3, 4]);
    let port = free_port();
    let base = format!("http://127.0.0.1:{port}");
    let out = dir.path().join("r.jsonl");
    let client = submit(&base, &out, &["--concurrency", "2", "--options", SLOW], &suite)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Nobody listens yet: the client retries the connection with backoff.
    std::thread::sleep(Duration::from_millis(1500));
    let mut server = ServeProcess::start_on(port, &[]);
    wait_for_lines(&out, 1, Duration::from_secs(180));
    // Killed with jobs in flight: a server without a shared store forgets them.
    server.child.kill().unwrap();
    server.child.wait().unwrap();
    let restarted = ServeProcess::start_on(port, &[]);
    let (_, stderr) = every_pair_registered_again(client, &suite, &out, "the killed server's jobs");
    // The run's reconnections include the wait for the late start (a pair's own may or may not
    // meet the restart: the new server can be up before it asks again).
    let sent_again = posts(&restarted, 202);
    assert!((1..4).contains(&sent_again), "only what the first server had not finished: {sent_again}");
    assert!(!stderr.contains(" 0 reconnections"), "the client waited for the server: {stderr}");
}

#[test]
fn a_server_stopped_gracefully_midway_has_its_canceled_jobs_sent_again() {
    let dir = tempfile::tempdir().unwrap();
    let suite = sample_suite(dir.path(), &[1, 2, 3, 4]);
    let mut server = ServeProcess::start(&[]);
    let port = server.port();
    let out = dir.path().join("r.jsonl");
    let client = submit(&server.base, &out, &["--concurrency", "4", "--options", SLOW], &suite)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    wait_for_lines(&out, 1, Duration::from_secs(180));
    // SIGTERM, as an orchestrator rolling the server: the running job may finish, the queued
    // ones are canceled with `shutting_down`, new uploads get 503 until the process is gone.
    server.terminate();
    assert!(server.wait_exit(Duration::from_secs(120)).is_some(), "the server did not stop");
    let _restarted = ServeProcess::start_on(port, &[]);
    let (all, _) = every_pair_registered_again(client, &suite, &out, "the jobs the shutdown canceled");
    assert!(all.values().all(|l| l.get("error").is_none()), "no pair failed for the restart");
}
