//! The Redis job store with real processes: each test starts its own `redis-server` (free
//! loopback port, temporary `--dir`, AOF on) and real `gpcr serve` processes in their roles,
//! submits real 7-Scenes pairs, kills workers with SIGKILL, restarts Redis and gpcr, and reads
//! everything back over HTTP from replicas other than the one that did the work.

mod common;

use common::*;
use gpcr::eval::pose_errors;
use reqwest::multipart::{Form, Part};
use serde_json::Value;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// A redis-server of the test's own, persistent across restarts (same port, same folder).
struct Redis {
    port: u16,
    dir: tempfile::TempDir,
    child: Option<Child>,
    /// More `redis-server` arguments (a memory limit).
    extra: Vec<String>,
}

impl Redis {
    fn start() -> Redis {
        Redis::start_with(&[])
    }

    fn start_with(extra: &[&str]) -> Redis {
        let extra = extra.iter().map(|a| a.to_string()).collect();
        let mut r = Redis { port: free_port(), dir: tempfile::tempdir().unwrap(), child: None, extra };
        r.restart();
        r
    }

    fn url(&self) -> String {
        format!("redis://127.0.0.1:{}/0", self.port)
    }

    /// Start (again) on the same port and folder: what was written before is loaded back.
    fn restart(&mut self) {
        let child = Command::new("redis-server")
            .args(["--port", &self.port.to_string(), "--bind", "127.0.0.1", "--save", ""])
            .args(["--appendonly", "yes", "--appendfsync", "everysec"])
            .args(&self.extra)
            .arg("--dir")
            .arg(self.dir.path())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("redis-server starts");
        self.child = Some(child);
        let deadline = Instant::now() + Duration::from_secs(10);
        while Instant::now() < deadline {
            if std::net::TcpStream::connect(("127.0.0.1", self.port)).is_ok() {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        panic!("redis-server did not listen on port {} within 10 s", self.port);
    }

    /// A clean stop (SIGTERM: Redis flushes its AOF), as a restart of the host would.
    fn stop(&mut self) {
        if let Some(mut c) = self.child.take() {
            signal(&c, "TERM");
            let _ = c.wait();
        }
    }
}

impl Drop for Redis {
    fn drop(&mut self) {
        if let Some(c) = self.child.as_mut() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn signal(c: &Child, sig: &str) {
    let _ = Command::new("kill").arg(format!("-{sig}")).arg(c.id().to_string()).status();
}

/// One `gpcr serve` process.
struct Gpcr {
    base: String,
    child: Child,
}

impl Gpcr {
    fn start(role: &str, redis: &Redis, env: &[(&str, &str)]) -> Gpcr {
        let port = free_port();
        let log = std::env::temp_dir().join(format!("gpcr-shared-store-{role}-{port}.log"));
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_gpcr"));
        cmd.args(["serve", "--role", role, "--bind", &format!("127.0.0.1:{port}")])
            .env("GPCR_STORE__BACKEND", "redis")
            .env("GPCR_STORE__URL", redis.url())
            .env("GPCR_STORE__VISIBILITY_TIMEOUT_S", "2")
            .env("GPCR_SERVER__REPLICA", format!("{role}-{port}"))
            .env("GPCR_SERVER__SHUTDOWN_GRACE_S", "2")
            .env("GPCR_LOG", "info")
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&log).unwrap());
        for (k, v) in env {
            cmd.env(k, v);
        }
        let child = cmd.spawn().expect("gpcr starts");
        let g = Gpcr { base: format!("http://127.0.0.1:{port}"), child };
        let deadline = Instant::now() + Duration::from_secs(30);
        while Instant::now() < deadline {
            if std::net::TcpStream::connect(("127.0.0.1", port)).is_ok() {
                return g;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        panic!("gpcr --role {role} did not listen within 30 s (log: {})", log.display());
    }

    fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    fn kill9(mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for Gpcr {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

const KINECT: &str = r#"{"intrinsics": [585, 585, 320, 240], "depth_scale": 1000}"#;

async fn submit(http: &reqwest::Client, g: &Gpcr, form: Form) -> (u16, Value) {
    let resp = http.post(g.url("/v1/registrations")).multipart(form).send().await.unwrap();
    (resp.status().as_u16(), resp.json().await.unwrap())
}

async fn view(http: &reqwest::Client, g: &Gpcr, id: &str) -> (u16, Value) {
    let resp = http.get(g.url(&format!("/v1/registrations/{id}"))).send().await.unwrap();
    (resp.status().as_u16(), resp.json().await.unwrap_or(Value::Null))
}

/// Poll until `pred` holds for the job's view (at most `secs`).
async fn wait_view(
    http: &reqwest::Client,
    g: &Gpcr,
    id: &str,
    secs: u64,
    pred: impl Fn(&Value) -> bool,
) -> Value {
    let deadline = Instant::now() + Duration::from_secs(secs);
    let mut last = Value::Null;
    while Instant::now() < deadline {
        let (status, v) = view(http, g, id).await;
        if status == 200 && pred(&v) {
            return v;
        }
        last = v;
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
    panic!("job {id} never reached the awaited state; last view {last}");
}

fn finished(v: &Value) -> bool {
    matches!(v["status"].as_str(), Some("succeeded" | "failed" | "canceled"))
}

fn assert_registered(v: &Value, src: usize, tgt: usize) {
    assert_eq!(v["status"], "succeeded", "{v}");
    let rows: [[f64; 4]; 4] = serde_json::from_value(v["result"]["transform"].clone()).unwrap();
    let (re, te) = pose_errors(&as_matrix(&rows), &frame_gt(src, tgt));
    assert!(re < 5.0 && te < 0.15, "{src}->{tgt}: {re} deg {te} m");
}

fn tiny_generator() -> [(&'static str, String); 6] {
    let fixtures = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/generate/tiny");
    [
        ("GPCR_MODELS__SD", format!("{fixtures}/sd")),
        ("GPCR_MODELS__CONTROLNET", format!("{fixtures}/controlnet")),
        ("GPCR_GENERATION__WIDTH", "64".into()),
        ("GPCR_GENERATION__HEIGHT", "48".into()),
        ("GPCR_QUEUE__BATCH_WINDOW_MS", "3000".into()),
        ("GPCR_QUEUE__BATCH_MAX_PAIRS", "2".into()),
    ]
}

fn env_of<'a>(pairs: &'a [(&'static str, String)]) -> Vec<(&'static str, &'a str)> {
    pairs.iter().map(|(k, v)| (*k, v.as_str())).collect()
}

fn skip_without_redis() -> bool {
    !have_test_data() || !have_program("redis-server")
}

/// The tests on synthetic pairs need Redis only (they run in a lone clone).
fn skip_without_redis_server() -> bool {
    !have_program("redis-server")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_api_replica_answers_for_what_a_worker_ran() {
    if skip_without_redis() {
        return;
    }
    let redis = Redis::start();
    let api = Gpcr::start("api", &redis, &[]);
    let worker = Gpcr::start("worker", &redis, &[]);
    let http = reqwest::Client::new();
    let ready: Value = http.get(api.url("/readyz")).send().await.unwrap().json().await.unwrap();
    assert_eq!(ready["ready"], true, "{ready}");

    let (status, v) = submit(&http, &api, pair_form(100, 150, KINECT)).await;
    assert_eq!(status, 202, "{v}");
    let id = v["id"].as_str().unwrap().to_string();
    // Events from the api replica while the worker runs the job.
    let events = tokio::spawn({
        let url = api.url(&format!("/v1/registrations/{id}/events"));
        async move { reqwest::get(url).await.unwrap().text().await.unwrap() }
    });
    let v = wait_view(&http, &api, &id, 60, finished).await;
    assert_registered(&v, 100, 150);
    assert_eq!(v["attempts"], 1, "{v}");
    let events = tokio::time::timeout(Duration::from_secs(10), events).await.unwrap().unwrap();
    assert!(events.contains("event: done"), "{events}");
    assert!(events.contains("\"succeeded\""), "{events}");

    // Products read from the api replica.
    let png = http.get(api.url(&format!("/v1/registrations/{id}/images/preview.png"))).send().await.unwrap();
    assert_eq!(png.status().as_u16(), 200);
    let img = image::load_from_memory(&png.bytes().await.unwrap()).unwrap();
    assert!(img.width() > 400);
    let ply = http.get(api.url(&format!("/v1/registrations/{id}/aligned.ply"))).send().await.unwrap();
    let ply = ply.bytes().await.unwrap();
    let (merged, _) = gpcr::cloud::io::parse_cloud("aligned.ply", &ply, &Default::default()).unwrap();
    let points = |side: &str| v[side]["load"]["sanitize"]["points_out"].as_u64().unwrap();
    assert_eq!(merged.len() as u64, points("source") + points("target"));
    // The worker replica answers for it as well; another deployment's prefix does not see it.
    assert_eq!(view(&http, &worker, &id).await.1["status"], "succeeded");
    let other = Gpcr::start("api", &redis, &[("GPCR_STORE__KEY_PREFIX", "other")]);
    let (status, body) = view(&http, &other, &id).await;
    assert_eq!((status, body["error"]["code"].as_str()), (404, Some("not_found")), "{body}");

    // A batch accepted by the api replica, read from the worker replica.
    let mut form = Form::new().text("options", KINECT);
    for (k, (s, t)) in [(300usize, 330usize), (0, 20)].into_iter().enumerate() {
        form = form
            .part(format!("source_{k}"), Part::bytes(depth_png(s)).file_name(format!("{s}.png")))
            .part(format!("target_{k}"), Part::bytes(depth_png(t)).file_name(format!("{t}.png")));
    }
    let batch: Value =
        http.post(api.url("/v1/batches")).multipart(form).send().await.unwrap().json().await.unwrap();
    let url = worker.url(batch["links"]["self"].as_str().unwrap());
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let b: Value = http.get(&url).send().await.unwrap().json().await.unwrap();
        if b["done"] == true {
            assert_eq!(b["counts"]["succeeded"], 2, "{b}");
            break;
        }
        assert!(Instant::now() < deadline, "the batch did not finish: {b}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }

    // Metrics: counters carry the replica; the queue depth is the shared one.
    let text = http.get(api.url("/metrics")).send().await.unwrap().text().await.unwrap();
    assert!(text.contains("replica=\"api-"), "{text}");
    assert!(text.lines().any(|l| l.starts_with("gpcr_queue_depth{") && l.ends_with(" 0")), "{text}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_queue_is_global_and_cancels_cross_replicas() {
    if skip_without_redis() {
        return;
    }
    let redis = Redis::start();
    let cap = [("GPCR_QUEUE__CAPACITY", "2")];
    let (a, b) = (Gpcr::start("api", &redis, &cap), Gpcr::start("api", &redis, &cap));
    let http = reqwest::Client::new();
    // No worker: jobs wait. Two fill the shared queue, whichever replica took them.
    let (s1, j1) = submit(&http, &a, pair_form(100, 150, KINECT)).await;
    let (s2, j2) = submit(&http, &b, pair_form(300, 330, KINECT)).await;
    assert_eq!((s1, s2), (202, 202), "{j1} {j2}");
    assert_eq!(j2["progress"]["queue_position"], 1, "{j2}");
    let resp =
        http.post(a.url("/v1/registrations")).multipart(pair_form(0, 20, KINECT)).send().await.unwrap();
    assert_eq!(resp.status().as_u16(), 503);
    assert!(resp.headers().contains_key("retry-after"));
    let body: Value = resp.json().await.unwrap();
    assert_eq!(body["error"]["code"], "queue_full", "{body}");
    assert_eq!(body["error"]["details"]["queue_depth"], 2, "{body}");

    // Cancel on the other replica than the one that accepted.
    let id1 = j1["id"].as_str().unwrap();
    let resp = http.delete(b.url(&format!("/v1/registrations/{id1}"))).send().await.unwrap();
    assert_eq!(resp.status().as_u16(), 200);
    let v: Value = resp.json().await.unwrap();
    assert_eq!(v["status"], "canceled", "{v}");
    assert_eq!(view(&http, &a, id1).await.1["status"], "canceled");
    // The freed place takes a new job; the remaining one moved up.
    let id2 = j2["id"].as_str().unwrap();
    assert_eq!(view(&http, &a, id2).await.1["progress"]["queue_position"], 0);
    let (s3, _) = submit(&http, &a, pair_form(0, 20, KINECT)).await;
    assert_eq!(s3, 202);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_killed_worker_loses_nothing_and_restarts_keep_everything() {
    if skip_without_redis() {
        return;
    }
    let redis = Redis::start();
    let gen_env = tiny_generator();
    let gen_env = env_of(&gen_env);
    let (a, b) = (Gpcr::start("api", &redis, &[]), Gpcr::start("api", &redis, &[]));
    let w1 = Gpcr::start("worker", &redis, &gen_env);
    let http = reqwest::Client::new();
    // The api replicas learn from the worker that generation is available.
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        let m: Value = http.get(a.url("/v1/models")).send().await.unwrap().json().await.unwrap();
        let m2: Value = http.get(b.url("/v1/models")).send().await.unwrap().json().await.unwrap();
        if m["generation"] == true && m2["generation"] == true {
            break;
        }
        assert!(Instant::now() < deadline, "the api replicas never saw the worker's generator: {m}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    // Two generation pairs accepted by different replicas, denoised together; long enough to
    // kill the worker in the middle.
    let opts = r#"{"intrinsics": [585, 585, 320, 240], "depth_scale": 1000, "generation": true, "steps": 400, "guidance": 1.0}"#;
    let (_, j1) = submit(&http, &a, pair_form(100, 150, opts)).await;
    let (_, j2) = submit(&http, &b, pair_form(300, 330, opts)).await;
    let ids = [j1["id"].as_str().unwrap().to_string(), j2["id"].as_str().unwrap().to_string()];
    for id in &ids {
        wait_view(&http, &a, id, 60, |v| {
            v["progress"]["stage"] == "generating" && v["progress"]["step"].as_u64() > Some(0)
        })
        .await;
    }
    w1.kill9();
    let w2 = Gpcr::start("worker", &redis, &gen_env);
    for (id, (s, t)) in ids.iter().zip([(100, 150), (300, 330)]) {
        let v = wait_view(&http, &b, id, 180, finished).await;
        assert_registered(&v, s, t);
        assert_eq!(v["attempts"], 2, "taken over after the kill: {v}");
        assert_eq!(v["generation"]["batch_size"], 2, "still denoised together: {v}");
    }

    // A job queued while no worker runs, then every gpcr process killed and started again.
    drop(w2);
    let (_, j3) = submit(&http, &a, pair_form(0, 20, KINECT)).await;
    let id3 = j3["id"].as_str().unwrap().to_string();
    a.kill9();
    b.kill9();
    let a = Gpcr::start("api", &redis, &[]);
    for id in &ids {
        let v = view(&http, &a, id).await.1;
        assert_eq!(v["status"], "succeeded", "finished jobs survive a restart: {v}");
        let png = http.get(a.url(&format!("/v1/registrations/{id}/images/canvas.png"))).send().await.unwrap();
        assert_eq!(png.status().as_u16(), 200, "and their generated images");
    }
    assert_eq!(view(&http, &a, &id3).await.1["status"], "queued");
    let _w3 = Gpcr::start("worker", &redis, &[]);
    let v = wait_view(&http, &a, &id3, 60, finished).await;
    assert_registered(&v, 0, 20);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn redis_down_is_store_unavailable_and_service_resumes_by_itself() {
    if skip_without_redis() {
        return;
    }
    let mut redis = Redis::start();
    let all = Gpcr::start("all", &redis, &[]);
    let http = reqwest::Client::new();
    let done = register_waiting(&http, &all, 100, 150).await;
    let id = done["id"].as_str().unwrap().to_string();
    // Let the AOF reach the disk (appendfsync everysec), then take Redis away.
    tokio::time::sleep(Duration::from_millis(1500)).await;
    redis.stop();

    let resp = http.get(all.url("/readyz")).send().await.unwrap();
    assert_eq!(resp.status().as_u16(), 503);
    let body: Value = resp.json().await.unwrap();
    assert!(body["reason"].as_str().unwrap_or("").contains("cannot be reached"), "{body}");
    let resp =
        http.post(all.url("/v1/registrations")).multipart(pair_form(0, 20, KINECT)).send().await.unwrap();
    assert_eq!(resp.status().as_u16(), 503);
    let body: Value = resp.json().await.unwrap();
    assert_eq!(body["error"]["code"], "store_unavailable", "{body}");
    let (status, body) = view(&http, &all, &id).await;
    assert_eq!((status, body["error"]["code"].as_str()), (503, Some("store_unavailable")), "{body}");

    redis.restart();
    let deadline = Instant::now() + Duration::from_secs(20);
    while http.get(all.url("/readyz")).send().await.unwrap().status().as_u16() != 200 {
        assert!(Instant::now() < deadline, "not ready again 20 s after Redis returned");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert_eq!(view(&http, &all, &id).await.1["status"], "succeeded", "the job came back with Redis's AOF");
    register_waiting(&http, &all, 0, 20).await;
}

/// Submit a pair with `?wait=` and check the result against ground truth.
async fn register_waiting(http: &reqwest::Client, g: &Gpcr, src: usize, tgt: usize) -> Value {
    let resp = http
        .post(g.url("/v1/registrations?wait=60"))
        .multipart(pair_form(src, tgt, KINECT))
        .send()
        .await
        .unwrap();
    let v: Value = resp.json().await.unwrap();
    assert_registered(&v, src, tgt);
    v
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stopping_worker_hands_back_what_it_holds() {
    if skip_without_redis() {
        return;
    }
    let redis = Redis::start();
    let gen_env = tiny_generator();
    let mut env = env_of(&gen_env);
    env.push(("GPCR_SERVER__SHUTDOWN_GRACE_S", "0"));
    let api = Gpcr::start("api", &redis, &[]);
    let http = reqwest::Client::new();
    // Before any worker: the weight-free backends run, every other one says why not.
    let m: Value = http.get(api.url("/v1/models")).send().await.unwrap().json().await.unwrap();
    for b in m["backends"].as_array().unwrap() {
        let weight_free = b["name"] == "color" || b["name"] == "keypoints";
        assert_eq!(b["available"], weight_free, "{b}");
        let why = b["reason"].as_str().unwrap_or("");
        assert!(weight_free || why.contains("no worker replica"), "{b}");
    }
    let w1 = Gpcr::start("worker", &redis, &env);
    let deadline = Instant::now() + Duration::from_secs(20);
    while http.get(api.url("/v1/models")).send().await.unwrap().json::<Value>().await.unwrap()["generation"]
        != true
    {
        assert!(Instant::now() < deadline, "the api replica never saw the worker's generator");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let opts = r#"{"intrinsics": [585, 585, 320, 240], "depth_scale": 1000, "generation": true, "steps": 400, "guidance": 1.0}"#;
    let (_, j) = submit(&http, &api, pair_form(100, 150, opts)).await;
    let id = j["id"].as_str().unwrap().to_string();
    wait_view(&http, &api, &id, 60, |v| v["progress"]["step"].as_u64() > Some(0)).await;
    // SIGTERM with no grace: the worker gives the job back before it exits.
    let mut w1 = w1;
    signal(&w1.child, "TERM");
    // Polled with a deadline: a worker that hangs fails the test instead of hanging CI.
    let exited = tokio::task::spawn_blocking(move || {
        let deadline = Instant::now() + Duration::from_secs(30);
        while Instant::now() < deadline {
            if let Some(status) = w1.child.try_wait().unwrap() {
                return Some(status);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        None
    })
    .await
    .unwrap();
    assert!(exited.is_some(), "the worker exits within 30 s of SIGTERM");
    let v = view(&http, &api, &id).await.1;
    assert_eq!(
        (v["status"].as_str(), v["attempts"].as_u64()),
        (Some("queued"), Some(0)),
        "handed back, not counted: {v}"
    );
    let _w2 = Gpcr::start("worker", &redis, &env_of(&gen_env));
    let v = wait_view(&http, &api, &id, 120, finished).await;
    assert_registered(&v, 100, 150);
    assert_eq!(v["attempts"], 1, "{v}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_whose_workers_die_max_attempts_times_fails_with_worker_lost() {
    if skip_without_redis_server() {
        return;
    }
    let redis = Redis::start();
    let once = [("GPCR_STORE__MAX_ATTEMPTS", "1")];
    let api = Gpcr::start("api", &redis, &once);
    let w1 = Gpcr::start("worker", &redis, &once);
    let http = reqwest::Client::new();
    let (status, j) = submit(&http, &api, slow_synthetic_form(7)).await;
    assert_eq!(status, 202, "{j}");
    let id = j["id"].as_str().unwrap().to_string();
    wait_view(&http, &api, &id, 60, |v| v["status"] == "running").await;
    w1.kill9();
    // Another worker reaps the lapsed claim: one attempt was all store.max_attempts allows.
    let _w2 = Gpcr::start("worker", &redis, &once);
    let v = wait_view(&http, &api, &id, 60, finished).await;
    assert_eq!(
        (v["status"].as_str(), v["error"]["code"].as_str()),
        (Some("failed"), Some("worker_lost")),
        "{v}"
    );
    assert_eq!(v["attempts"], 1, "{v}");
    assert!(v["error"]["message"].as_str().unwrap().contains("store.max_attempts"), "{v}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_result_in_redis_expires_after_its_ttl_with_410() {
    if skip_without_redis_server() {
        return;
    }
    let redis = Redis::start();
    let all = Gpcr::start("all", &redis, &[("GPCR_RESULTS__TTL_S", "1")]);
    let http = reqwest::Client::new();
    let resp = http
        .post(all.url("/v1/registrations?wait=60"))
        .multipart(synthetic_form(8, &synthetic_options(8)))
        .send()
        .await
        .unwrap();
    let v: Value = resp.json().await.unwrap();
    assert_eq!(v["status"], "succeeded", "{v}");
    let id = v["id"].as_str().unwrap().to_string();
    let deadline = Instant::now() + Duration::from_secs(15);
    loop {
        let (status, body) = view(&http, &all, &id).await;
        if status != 200 {
            assert_eq!((status, body["error"]["code"].as_str()), (410, Some("expired")), "{body}");
            break;
        }
        assert!(Instant::now() < deadline, "still served 15 s after a 1 s TTL: {body}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn redis_out_of_memory_is_store_unavailable_with_retry_after_2() {
    if skip_without_redis_server() {
        return;
    }
    // Redis refuses writes beyond 3 MB (noeviction: what a job store must use).
    let redis = Redis::start_with(&["--maxmemory", "3mb", "--maxmemory-policy", "noeviction"]);
    // No worker: the uploads stay in Redis.
    let api = Gpcr::start("api", &redis, &[]);
    let http = reqwest::Client::new();
    let mut refused = None;
    let mut accepted = Vec::new();
    for seed in 0..60 {
        let form = synthetic_form(seed, &synthetic_options(seed));
        let resp = http.post(api.url("/v1/registrations")).multipart(form).send().await.unwrap();
        if resp.status().as_u16() != 202 {
            let retry = resp.headers().get("retry-after").map(|v| v.to_str().unwrap().to_string());
            let body: Value = resp.json().await.unwrap();
            refused = Some((seed, retry, body));
            break;
        }
        accepted.push(resp.json::<Value>().await.unwrap()["id"].as_str().unwrap().to_string());
    }
    let (seed, retry, body) = refused.expect("Redis never ran out of memory");
    assert!(seed > 0, "the first upload fits: {body}");
    assert_eq!(body["error"]["code"], "store_unavailable", "{body}");
    assert_eq!(retry.as_deref(), Some("2"), "{body}");
    eprintln!("out of memory after {seed} uploads: {body}");
    assert!(body["error"]["message"].as_str().unwrap().contains("memory"), "{body}");
    // What was accepted before is still there, queued.
    let (status, v) = view(&http, &api, &accepted[0]).await;
    assert_eq!((status, v["status"].as_str()), (200, Some("queued")), "{v}");
}
