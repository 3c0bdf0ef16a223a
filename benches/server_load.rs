//! Load test of the HTTP server: release `gpcr serve` processes, N real registrations
//! (7-Scenes depth-PNG pairs) at concurrency C, each waiting for its result. Reports throughput,
//! latency percentiles, the servers' peak memory, 503s, other 5xx and lost jobs, per scenario:
//!
//! - `memory`: one replica, the in-memory store (the embedded default);
//! - `redis`: one replica (`--role all`) on the Redis store;
//! - `replicas`: one `api` and two `worker` replicas on one Redis, the load sent to the api;
//! - `replicas-kill`: the same, with one worker killed by SIGKILL when half the jobs are done.
//!
//! Run: `cargo bench --bench server_load` (GPCR_LOAD_JOBS=200 GPCR_LOAD_CONCURRENCY=16,
//! GPCR_LOAD_SCENARIOS=memory,redis,replicas-kill). The Redis scenarios use GPCR_LOAD_STORE_URL,
//! or start a redis-server of their own. Memory and Redis run in the same process one after the
//! other, and the ratios between them are printed: compare only within one run.

use reqwest::multipart::{Form, Part};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

fn env_usize(name: &str, default: usize) -> usize {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

fn frames() -> Vec<(Vec<u8>, Vec<u8>)> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data/7scenes-redkitchen/frames");
    let read = |i: usize| {
        std::fs::read(dir.join(format!("frame-{i:06}.depth.png"))).expect("7-Scenes frames in ../shared/data")
    };
    (0..20).map(|k| (read(50 + k * 25), read(50 + k * 25 + 20))).collect()
}

fn peak_rss_mib(child: &Child) -> f64 {
    let status = std::fs::read_to_string(format!("/proc/{}/status", child.id())).unwrap_or_default();
    status
        .lines()
        .find(|l| l.starts_with("VmHWM:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|kb| kb.parse::<f64>().ok())
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// A child process killed when dropped.
struct Proc(Child);
impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn wait_listening(port: u16, what: &str) {
    let deadline = Instant::now() + Duration::from_secs(30);
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(Instant::now() < deadline, "{what} did not listen on {port}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// A `gpcr serve` in `role`, with the store given by `env`; its base URL.
fn gpcr(role: &str, env: &[(&str, String)]) -> (Proc, String) {
    let port = free_port();
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_gpcr"));
    cmd.args(["serve", "--role", role, "--bind", &format!("127.0.0.1:{port}")])
        .env("GPCR_LOG", "warn")
        .env("GPCR_SERVER__REPLICA", format!("{role}-{port}"))
        .stdout(Stdio::null());
    for (k, v) in env {
        cmd.env(k, v);
    }
    let p = Proc(cmd.spawn().expect("start gpcr serve"));
    wait_listening(port, "gpcr serve");
    (p, format!("http://127.0.0.1:{port}"))
}

/// The Redis the scenarios use: GPCR_LOAD_STORE_URL, or a redis-server of our own (each
/// scenario gets its own key prefix, so runs never see each other's jobs).
fn redis() -> (Option<Proc>, Option<tempfile::TempDir>, String) {
    if let Ok(url) = std::env::var("GPCR_LOAD_STORE_URL") {
        return (None, None, url);
    }
    let (port, dir) = (free_port(), tempfile::tempdir().unwrap());
    let child = Command::new("redis-server")
        .args(["--port", &port.to_string(), "--bind", "127.0.0.1", "--save", ""])
        .args(["--appendonly", "yes", "--appendfsync", "everysec"])
        .arg("--dir")
        .arg(dir.path())
        .stdout(Stdio::null())
        .spawn()
        .expect("redis-server (apt-get install redis-server, or set GPCR_LOAD_STORE_URL)");
    wait_listening(port, "redis-server");
    (Some(Proc(child)), Some(dir), format!("redis://127.0.0.1:{port}/0"))
}

struct Stats {
    jobs: usize,
    wall: f64,
    p50: f64,
    p99: f64,
    max: f64,
    rss: f64,
    busy: usize,
    other_5xx: usize,
    succeeded: usize,
    lost: usize,
}

/// Send the load to `base`; when `kill` is given, SIGKILL it once half the jobs are done.
async fn load(base: &str, jobs: usize, concurrency: usize, mut kill: Option<Proc>) -> Stats {
    let http = reqwest::Client::new();
    let pairs = Arc::new(frames());
    let next = Arc::new(AtomicUsize::new(0));
    let finished = Arc::new(AtomicUsize::new(0));
    let (busy, other_5xx) = (Arc::new(AtomicUsize::new(0)), Arc::new(AtomicUsize::new(0)));
    let t0 = Instant::now();
    let mut tasks = Vec::new();
    for _ in 0..concurrency {
        let (http, base, pairs, next, busy, other_5xx, finished) = (
            http.clone(),
            base.to_string(),
            pairs.clone(),
            next.clone(),
            busy.clone(),
            other_5xx.clone(),
            finished.clone(),
        );
        tasks.push(tokio::spawn(async move {
            let mut done = Vec::new();
            loop {
                let k = next.fetch_add(1, Ordering::Relaxed);
                if k >= jobs {
                    break;
                }
                let (src, tgt) = &pairs[k % pairs.len()];
                let started = Instant::now();
                loop {
                    let form = Form::new()
                        .part("source", Part::bytes(src.clone()).file_name("s.png"))
                        .part("target", Part::bytes(tgt.clone()).file_name("t.png"))
                        .text("options", r#"{"intrinsics": [585, 585, 320, 240]}"#);
                    let resp = http
                        .post(format!("{base}/v1/registrations?wait=300&correspondences=0"))
                        .multipart(form)
                        .send()
                        .await;
                    let Ok(resp) = resp else {
                        other_5xx.fetch_add(1, Ordering::Relaxed);
                        break;
                    };
                    let status = resp.status().as_u16();
                    if status == 503 {
                        busy.fetch_add(1, Ordering::Relaxed);
                        let wait = resp
                            .headers()
                            .get("retry-after")
                            .and_then(|v| v.to_str().ok()?.parse().ok())
                            .unwrap_or(1u64);
                        tokio::time::sleep(Duration::from_secs(wait)).await;
                        continue;
                    }
                    if status >= 500 {
                        other_5xx.fetch_add(1, Ordering::Relaxed);
                    }
                    let body: serde_json::Value = resp.json().await.unwrap_or_default();
                    let id = body["id"].as_str().unwrap_or("").to_string();
                    // Still running after the wait (a taken-over job): poll until it ends.
                    if status == 202 {
                        loop {
                            tokio::time::sleep(Duration::from_millis(100)).await;
                            let v: serde_json::Value =
                                match http.get(format!("{base}/v1/registrations/{id}")).send().await {
                                    Ok(r) => r.json().await.unwrap_or_default(),
                                    Err(_) => continue,
                                };
                            if matches!(v["status"].as_str(), Some("succeeded" | "failed" | "canceled")) {
                                break;
                            }
                        }
                    }
                    finished.fetch_add(1, Ordering::Relaxed);
                    done.push((id, started.elapsed().as_secs_f64()));
                    break;
                }
            }
            done
        }));
    }
    let peak_of_killed = if let Some(victim) = kill.as_ref() {
        while finished.load(Ordering::Relaxed) < jobs / 2 {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        let rss = peak_rss_mib(&victim.0);
        println!("(killed a worker with SIGKILL after {} of {jobs} jobs)", finished.load(Ordering::Relaxed));
        kill.take();
        rss
    } else {
        0.0
    };
    let mut results = Vec::new();
    for t in tasks {
        results.extend(t.await.unwrap());
    }
    let wall = t0.elapsed().as_secs_f64();
    // Zero lost: every accepted job is found and finished.
    let (mut succeeded, mut lost) = (0, 0);
    for (id, _) in &results {
        let v: serde_json::Value = http
            .get(format!("{base}/v1/registrations/{id}"))
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap_or_default();
        match v["status"].as_str() {
            Some("succeeded") => succeeded += 1,
            Some("failed") => {}
            _ => lost += 1,
        }
    }
    lost += jobs - results.len();
    let mut lat: Vec<f64> = results.iter().map(|r| r.1).collect();
    lat.sort_by(f64::total_cmp);
    let pct =
        |q: f64| lat.get(((lat.len().max(1) - 1) as f64 * q).round() as usize).copied().unwrap_or(f64::NAN);
    Stats {
        jobs: results.len(),
        wall,
        p50: pct(0.5),
        p99: pct(0.99),
        max: lat.last().copied().unwrap_or(f64::NAN),
        rss: peak_of_killed,
        busy: busy.load(Ordering::Relaxed),
        other_5xx: other_5xx.load(Ordering::Relaxed),
        succeeded,
        lost,
    }
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() {
    let jobs = env_usize("GPCR_LOAD_JOBS", 200);
    let concurrency = env_usize("GPCR_LOAD_CONCURRENCY", 16);
    let scenarios =
        std::env::var("GPCR_LOAD_SCENARIOS").unwrap_or_else(|_| "memory,redis,replicas-kill".into());
    println!(
        "| scenario | jobs | concurrency | wall s | jobs/s | p50 s | p99 s | max s | peak RSS MiB (processes) | 503 retries | other 5xx | succeeded | lost |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    let mut by_name = std::collections::HashMap::new();
    let mut failed = false;
    for (k, scenario) in scenarios.split(',').map(str::trim).enumerate() {
        let (_redis, _dir, url) = if scenario == "memory" { (None, None, String::new()) } else { redis() };
        let store = vec![
            ("GPCR_STORE__BACKEND", "redis".to_string()),
            ("GPCR_STORE__URL", url.clone()),
            ("GPCR_STORE__KEY_PREFIX", format!("load{k}-{}", std::process::id())),
            ("GPCR_STORE__VISIBILITY_TIMEOUT_S", "5".to_string()),
        ];
        let mut procs = Vec::new();
        let (base, kill) = match scenario {
            "memory" => {
                let (p, base) = gpcr("all", &[]);
                procs.push(p);
                (base, None)
            }
            "redis" => {
                let (p, base) = gpcr("all", &store);
                procs.push(p);
                (base, None)
            }
            "replicas" | "replicas-kill" => {
                let (api, base) = gpcr("api", &store);
                let (w1, _) = gpcr("worker", &store);
                let (w2, _) = gpcr("worker", &store);
                procs.push(api);
                procs.push(w2);
                if scenario == "replicas-kill" {
                    (base, Some(w1))
                } else {
                    procs.push(w1);
                    (base, None)
                }
            }
            other => panic!("unknown scenario {other:?}: memory, redis, replicas, replicas-kill"),
        };
        let mut s = load(&base, jobs, concurrency, kill).await;
        let rss: Vec<String> = procs.iter().map(|p| format!("{:.0}", peak_rss_mib(&p.0))).collect();
        let rss =
            if s.rss > 0.0 { format!("{} + killed {:.0}", rss.join(" + "), s.rss) } else { rss.join(" + ") };
        s.rss = 0.0;
        println!(
            "| {scenario} | {} | {concurrency} | {:.1} | {:.2} | {:.2} | {:.2} | {:.2} | {rss} | {} | {} | {} | {} |",
            s.jobs,
            s.wall,
            s.jobs as f64 / s.wall,
            s.p50,
            s.p99,
            s.max,
            s.busy,
            s.other_5xx,
            s.succeeded,
            s.lost,
        );
        failed |= s.lost > 0 || s.other_5xx > 0;
        by_name.insert(scenario.to_string(), s);
    }
    if let (Some(m), Some(r)) = (by_name.get("memory"), by_name.get("redis")) {
        let tput = |s: &Stats| s.jobs as f64 / s.wall;
        println!(
            "\nredis vs memory, one replica, same run: throughput {:.2}x (target >= 0.9x), p99 latency {:.2}x (target <= 1.2x)",
            tput(r) / tput(m),
            r.p99 / m.p99
        );
    }
    if failed {
        std::process::exit(1);
    }
}
