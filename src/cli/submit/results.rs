//! The results file of `gpcr submit` and its journal of submitted jobs, so that a run that was
//! interrupted resumes where it stopped: pairs with a registration are skipped, pairs whose
//! job was already accepted are followed again instead of sent again, failed pairs are retried.

use super::super::result_line;
use gpcr::error::{Error, Result};
use serde_json::{Value, json};
use std::collections::{HashMap, HashSet};
use std::fs::{File, OpenOptions};
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};

/// What an earlier run left.
#[derive(Default)]
pub struct Resume {
    /// Pairs registered already: not sent again.
    pub done: HashSet<String>,
    /// Jobs accepted by this server for pairs without a line yet: followed, not sent again.
    pub accepted: HashMap<String, String>,
    /// Lines dropped from the results file: failed pairs (retried now) and a torn last line.
    pub dropped: usize,
}

/// The results file (one JSON line per pair, appended as pairs finish) and the journal
/// beside it (`<out>.jobs`: the job each pair was accepted as).
pub struct ResultsFile {
    path: PathBuf,
    out: File,
    journal_path: PathBuf,
    journal: File,
}

impl ResultsFile {
    /// Open `path` for this run against `server`: `fresh` starts over, otherwise the earlier
    /// run's registrations are kept and its failures dropped (rewritten atomically).
    pub fn open(path: &Path, server: &str, fresh: bool) -> Result<(ResultsFile, Resume)> {
        let journal_path = journal_path(path);
        let mut resume = Resume::default();
        if fresh {
            for p in [path, journal_path.as_path()] {
                if p.exists() {
                    std::fs::remove_file(p).map_err(|e| Error::io(p, &e))?;
                }
            }
        } else {
            let (kept, dropped) = kept_lines(path)?;
            if dropped > 0 {
                rewrite(path, &kept)?;
            }
            resume.dropped = dropped;
            resume.done = kept.iter().filter_map(|l| l["id"].as_str().map(String::from)).collect();
            resume.accepted = accepted_jobs(&journal_path, server)?;
            resume.accepted.retain(|id, _| !resume.done.contains(id));
        }
        let append =
            |p: &Path| OpenOptions::new().create(true).append(true).open(p).map_err(|e| Error::io(p, &e));
        let files = ResultsFile {
            out: append(path)?,
            journal: append(&journal_path)?,
            path: path.into(),
            journal_path,
        };
        Ok((files, resume))
    }

    /// Append one pair's line, flushed: an interruption loses no finished pair.
    pub fn write(&mut self, line: &Value) -> Result<()> {
        // One write of the whole line: a reader (or an interruption) never sees half of it.
        let text = format!("{line}\n");
        self.out
            .write_all(text.as_bytes())
            .and_then(|_| self.out.flush())
            .map_err(|e| Error::io(&self.path, &e))
    }

    /// Note that `server` accepted pair `id` as `job`.
    pub fn accepted(&mut self, id: &str, job: &str, server: &str) -> Result<()> {
        let entry = format!("{}\n", json!({"id": id, "job": job, "server": server}));
        self.journal
            .write_all(entry.as_bytes())
            .and_then(|_| self.journal.flush())
            .map_err(|e| Error::io(&self.journal_path, &e))
    }

    /// The run ended with every pair written: the journal has nothing left to resume.
    pub fn complete(self) -> Result<()> {
        drop(self.journal);
        std::fs::remove_file(&self.journal_path).map_err(|e| Error::io(&self.journal_path, &e))
    }
}

fn journal_path(out: &Path) -> PathBuf {
    let mut name = out.file_name().unwrap_or_default().to_os_string();
    name.push(".jobs");
    out.with_file_name(name)
}

/// The registered lines of an existing results file, and how many others it held.
fn kept_lines(path: &Path) -> Result<(Vec<Value>, usize)> {
    let Ok(file) = File::open(path) else { return Ok((Vec::new(), 0)) };
    let (mut kept, mut dropped) = (Vec::new(), 0);
    for line in BufReader::new(file).lines() {
        let line = line.map_err(|e| Error::io(path, &e))?;
        if line.trim().is_empty() {
            continue;
        }
        match serde_json::from_str::<Value>(&line) {
            Ok(v) if result_line::is_registered(&v) && v["id"].is_string() => kept.push(v),
            _ => dropped += 1,
        }
    }
    Ok((kept, dropped))
}

/// Replace `path` by `lines` through a temporary file and a rename: never half a file.
fn rewrite(path: &Path, lines: &[Value]) -> Result<()> {
    let mut text = String::new();
    for l in lines {
        text.push_str(&l.to_string());
        text.push('\n');
    }
    gpcr::files::replace_file_bytes(path, text.as_bytes())
}

/// Pair id -> job id of the journal's entries for `server` (the last entry of a pair wins).
fn accepted_jobs(path: &Path, server: &str) -> Result<HashMap<String, String>> {
    let Ok(file) = File::open(path) else { return Ok(HashMap::new()) };
    let mut out = HashMap::new();
    for line in BufReader::new(file).lines() {
        let line = line.map_err(|e| Error::io(path, &e))?;
        let Ok(v) = serde_json::from_str::<Value>(&line) else { continue };
        if let (Some(id), Some(job), Some(s)) = (v["id"].as_str(), v["job"].as_str(), v["server"].as_str())
            && s == server
        {
            out.insert(id.to_string(), job.to_string());
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_resumed_file_keeps_registrations_and_drops_failures_and_torn_lines() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("r.jsonl");
        let ok = json!({"id": "a", "transform": [[1.0]]});
        let text = format!("{ok}\n{}\n{{\"id\": \"c\", \"tra", json!({"id": "b", "error": "boom"}));
        std::fs::write(&out, text).unwrap();
        let jobs = dir.path().join("r.jsonl.jobs");
        let journal = [
            json!({"id": "a", "job": "j1", "server": "http://s"}),
            json!({"id": "c", "job": "j2", "server": "http://s"}),
            json!({"id": "d", "job": "j3", "server": "http://other"}),
        ];
        std::fs::write(&jobs, journal.iter().map(|v| format!("{v}\n")).collect::<String>()).unwrap();
        let (mut f, resume) = ResultsFile::open(&out, "http://s", false).unwrap();
        assert_eq!(resume.done, HashSet::from(["a".to_string()]));
        assert_eq!(resume.dropped, 2);
        assert_eq!(resume.accepted, HashMap::from([("c".to_string(), "j2".to_string())]));
        f.write(&json!({"id": "b", "transform": [[1.0]]})).unwrap();
        f.complete().unwrap();
        let lines: Vec<Value> = std::fs::read_to_string(&out)
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        assert_eq!(lines.iter().map(|l| l["id"].as_str().unwrap()).collect::<Vec<_>>(), ["a", "b"]);
        assert!(!jobs.exists(), "a complete run leaves no journal");
        let (_, resume) = ResultsFile::open(&out, "http://s", true).unwrap();
        assert!(resume.done.is_empty() && std::fs::read(&out).unwrap().is_empty(), "--fresh starts over");
    }
}
