//! Load test of the HTTP server: a release `gpcr serve` in a child process, N real
//! registrations (7-Scenes depth-PNG pairs) at concurrency C, each waiting for its result.
//! Reports throughput, latency percentiles, the server's peak memory, 503s, other 5xx and lost
//! jobs. Run: `cargo bench --bench server_load` (GPCR_LOAD_JOBS=200 GPCR_LOAD_CONCURRENCY=16).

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

struct Server(Child);
impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() {
    let jobs = env_usize("GPCR_LOAD_JOBS", 200);
    let concurrency = env_usize("GPCR_LOAD_CONCURRENCY", 16);
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let base = format!("http://127.0.0.1:{port}");
    let server = Server(
        Command::new(env!("CARGO_BIN_EXE_gpcr"))
            .args(["serve", "--bind", &format!("127.0.0.1:{port}")])
            .env("GPCR_LOG", "warn")
            .stdout(Stdio::null())
            .spawn()
            .expect("start gpcr serve"),
    );
    let http = reqwest::Client::new();
    for _ in 0..200 {
        if http.get(format!("{base}/healthz")).send().await.is_ok_and(|r| r.status().is_success()) {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let pairs = Arc::new(frames());
    let next = Arc::new(AtomicUsize::new(0));
    let (busy, other_5xx) = (Arc::new(AtomicUsize::new(0)), Arc::new(AtomicUsize::new(0)));
    let t0 = Instant::now();
    let mut tasks = Vec::new();
    for _ in 0..concurrency {
        let (http, base, pairs, next, busy, other_5xx) =
            (http.clone(), base.clone(), pairs.clone(), next.clone(), busy.clone(), other_5xx.clone());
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
                    done.push((
                        body["id"].as_str().unwrap_or("").to_string(),
                        started.elapsed().as_secs_f64(),
                        status,
                    ));
                    break;
                }
            }
            done
        }));
    }
    let mut results = Vec::new();
    for t in tasks {
        results.extend(t.await.unwrap());
    }
    let wall = t0.elapsed().as_secs_f64();
    let rss = peak_rss_mib(&server.0);
    // Zero lost: every accepted job is found and finished.
    let mut succeeded = 0;
    let mut lost = 0;
    for (id, _, _) in &results {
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
    let mut lat: Vec<f64> = results.iter().map(|r| r.1).collect();
    lat.sort_by(f64::total_cmp);
    let pct =
        |q: f64| lat.get(((lat.len().max(1) - 1) as f64 * q).round() as usize).copied().unwrap_or(f64::NAN);
    println!(
        "| jobs | concurrency | wall s | jobs/s | p50 s | p99 s | max s | server peak RSS MiB | 503 retries | other 5xx | succeeded | lost |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|");
    println!(
        "| {} | {concurrency} | {wall:.1} | {:.2} | {:.2} | {:.2} | {:.2} | {rss:.0} | {} | {} | {succeeded} | {lost} |",
        results.len(),
        results.len() as f64 / wall,
        pct(0.5),
        pct(0.99),
        lat.last().copied().unwrap_or(f64::NAN),
        busy.load(Ordering::Relaxed),
        other_5xx.load(Ordering::Relaxed),
    );
    if lost > 0 || other_5xx.load(Ordering::Relaxed) > 0 {
        std::process::exit(1);
    }
}
