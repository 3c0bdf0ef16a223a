//! What the README promises a client over HTTP, on `gpcr sample`'s synthetic pairs: runs in a
//! lone clone (no `../shared`). Each check asserts the exact status, code and the detail a
//! client acts on. Accuracy on real frames stays in `tests/server.rs`.

mod common;

use common::*;
use gpcr::synth::{View, sample_pair};
use reqwest::multipart::{Form, Part};
use serde_json::Value;
use std::time::Duration;

/// The synthetic pair `seed` as a registration upload, with its intrinsics.
fn sample_form(seed: u64) -> Form {
    synthetic_form(seed, &synthetic_options(seed))
}

/// Submit synthetic pair `seed` with `?wait=60`: the job's view when it ends.
async fn register_waiting(http: &reqwest::Client, srv: &TestServer, seed: u64) -> Value {
    let resp = http.post(srv.url("/v1/registrations?wait=60")).multipart(sample_form(seed)).send().await;
    resp.unwrap().json().await.unwrap()
}

async fn answer(resp: reqwest::Response) -> (u16, String, Value) {
    let status = resp.status().as_u16();
    let body: Value = resp.json().await.unwrap_or(Value::Null);
    (status, body["error"]["code"].as_str().unwrap_or("").to_string(), body)
}

/// A metric's value in the Prometheus text, summed over its series (`name` may begin the
/// labels: `gpcr_jobs_total{outcome="failed"`), 0 when absent.
async fn metric(http: &reqwest::Client, srv: &TestServer, name: &str) -> f64 {
    let text = http.get(srv.url("/metrics")).send().await.unwrap().text().await.unwrap();
    text.lines()
        .filter(|l| l.starts_with(name) && (name.contains('{') || l[name.len()..].starts_with([' ', '{'])))
        .filter_map(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
        .sum()
}

async fn wait_terminal(http: &reqwest::Client, srv: &TestServer, id: &str) -> Value {
    for _ in 0..600 {
        let v: Value =
            http.get(srv.url(&format!("/v1/registrations/{id}"))).send().await.unwrap().json().await.unwrap();
        if ["succeeded", "failed", "canceled"].contains(&v["status"].as_str().unwrap_or("")) {
            return v;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!("job {id} did not finish");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn request_errors_carry_their_exact_status_code_and_detail() {
    let srv = TestServer::start(&[("GPCR_LIMITS__MAX_BATCH_PAIRS", "2")]).await;
    let http = reqwest::Client::new();
    let post = |form: Form| http.post(srv.url("/v1/registrations")).multipart(form).send();
    let png = || sample_pair(1, false).depth_png(View::Source);

    // A depth image without intrinsics: the field to send.
    let form = Form::new()
        .part("source", Part::bytes(png()).file_name("a.png"))
        .part("target", Part::bytes(png()).file_name("b.png"));
    let (s, c, body) = answer(post(form).await.unwrap()).await;
    assert_eq!((s, c.as_str()), (400, "invalid_argument"), "{body}");
    assert_eq!(
        (&body["error"]["details"]["field"], &body["error"]["details"]["part"]),
        (&"intrinsics".into(), &"source".into())
    );

    // A multipart body that breaks off: invalid_argument, not a hang or a 500.
    let (s, c, body) = answer(
        http.post(srv.url("/v1/registrations"))
            .header("content-type", "multipart/form-data; boundary=XYZ")
            .body("--XYZ\r\nContent-Disposition: form-data; name=\"source\"\r\n\r\nabc")
            .send()
            .await
            .unwrap(),
    )
    .await;
    assert_eq!((s, c.as_str()), (400, "invalid_argument"), "{body}");
    assert!(body["error"]["message"].as_str().unwrap().contains("multipart"), "{body}");
    // A query that does not parse. It is refused before the body is read, so the body is small:
    // a client still writing a large one when the answer comes may see a broken pipe instead.
    let small = Form::new().part("source", Part::bytes(b"0 0 0\n".to_vec()).file_name("a.xyz"));
    let resp = http.post(srv.url("/v1/registrations?wait=soon")).multipart(small).send().await;
    let (s, c, body) = answer(resp.unwrap()).await;
    assert_eq!((s, c.as_str()), (400, "invalid_argument"), "{body}");
    assert!(body["error"]["message"].as_str().unwrap().contains("wait"), "{body}");

    // A batch over limits.max_batch_pairs: 413 with the limit, nothing queued.
    let resp =
        http.post(srv.url("/v1/batches")).multipart(synthetic_batch(&[1, 2, 3], None)).send().await.unwrap();
    let (s, c, body) = answer(resp).await;
    assert_eq!(
        (s, c.as_str(), &body["error"]["details"]["limit"]),
        (413, "payload_too_large", &2.into()),
        "{body}"
    );

    // A batch with one broken pair is refused whole: the pair named, no job made.
    let before = metric(&http, &srv, "gpcr_jobs_total").await;
    let resp =
        http.post(srv.url("/v1/batches")).multipart(synthetic_batch(&[1, 2], Some(1))).send().await.unwrap();
    let (s, c, body) = answer(resp).await;
    assert_eq!((s, c.as_str()), (400, "invalid_point_cloud"), "{body}");
    assert_eq!(
        (&body["error"]["details"]["pair"], &body["error"]["details"]["part"]),
        (&1.into(), &"source_1".into())
    );
    assert_eq!(metric(&http, &srv, "gpcr_queue_depth").await, 0.0);
    assert_eq!(metric(&http, &srv, "gpcr_jobs_running").await, 0.0);
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert_eq!(metric(&http, &srv, "gpcr_jobs_total").await, before, "no job ran");
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn products_of_an_unfinished_job_are_not_ready_and_events_show_progress() {
    let srv = TestServer::start(&[]).await;
    let http = reqwest::Client::new();
    // Four jobs on one worker: the last waits behind three.
    let mut ids = Vec::new();
    for seed in 1..=4 {
        let resp = http.post(srv.url("/v1/registrations")).multipart(sample_form(seed)).send().await.unwrap();
        assert_eq!(resp.status().as_u16(), 202);
        ids.push(resp.json::<Value>().await.unwrap()["id"].as_str().unwrap().to_string());
    }
    let last = ids.last().unwrap();
    let view: Value =
        http.get(srv.url(&format!("/v1/registrations/{last}"))).send().await.unwrap().json().await.unwrap();
    let status = view["status"].as_str().unwrap().to_string();
    assert!(status == "queued" || status == "running", "{view}");
    for product in ["aligned.ply", "images/preview.png"] {
        let resp = http.get(srv.url(&format!("/v1/registrations/{last}/{product}"))).send().await.unwrap();
        let (s, c, body) = answer(resp).await;
        assert_eq!((s, c.as_str()), (409, "not_ready"), "{product}: {body}");
        let st = body["error"]["details"]["status"].as_str().unwrap();
        assert!(st == "queued" || st == "running", "{body}");
    }
    // Its event stream: progress events (queue position, stages) before the one `done`.
    let events = http.get(srv.url(&format!("/v1/registrations/{last}/events"))).send().await.unwrap();
    let text =
        tokio::time::timeout(Duration::from_secs(120), events.text()).await.expect("stream ends").unwrap();
    let names: Vec<&str> = text.lines().filter_map(|l| l.strip_prefix("event: ")).collect();
    let (done, progress) = names.split_last().expect("events");
    assert_eq!(*done, "done", "{text}");
    assert!(!progress.is_empty() && progress.iter().all(|n| *n == "progress"), "{names:?}");
    let views: Vec<Value> = text
        .lines()
        .filter_map(|l| l.strip_prefix("data: "))
        .map(|d| serde_json::from_str(d).unwrap())
        .collect();
    let statuses: Vec<&str> = views.iter().map(|v| v["status"].as_str().unwrap()).collect();
    assert!(statuses.contains(&"running"), "a running event is sent: {statuses:?}");
    assert_eq!(statuses.last(), Some(&"succeeded"), "{statuses:?}");
    // Once succeeded, the products are there.
    let resp =
        http.get(srv.url(&format!("/v1/registrations/{last}/images/preview.png"))).send().await.unwrap();
    assert_eq!(resp.status().as_u16(), 200);
    for id in &ids {
        assert_eq!(wait_terminal(&http, &srv, id).await["status"], "succeeded");
    }
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cors_answers_preflight_for_listed_origins_only() {
    let srv = TestServer::start(&[("GPCR_SERVER__CORS_ORIGINS", r#"["https://app.example"]"#)]).await;
    let http = reqwest::Client::new();
    let preflight = |origin: &str| {
        http.request(reqwest::Method::OPTIONS, srv.url("/v1/registrations"))
            .header("origin", origin)
            .header("access-control-request-method", "POST")
            .header("access-control-request-headers", "authorization, content-type")
            .send()
    };
    let resp = preflight("https://app.example").await.unwrap();
    assert_eq!(resp.status().as_u16(), 200);
    let h = resp.headers();
    assert_eq!(h["access-control-allow-origin"], "https://app.example");
    let methods = h["access-control-allow-methods"].to_str().unwrap().to_ascii_uppercase();
    assert!(methods.contains("POST") && methods.contains("DELETE"), "{methods}");
    let headers = h["access-control-allow-headers"].to_str().unwrap().to_ascii_lowercase();
    assert!(headers.contains("authorization") && headers.contains("content-type"), "{headers}");
    // Another origin gets no grant.
    let resp = preflight("https://evil.example").await.unwrap();
    assert!(resp.headers().get("access-control-allow-origin").is_none(), "{:?}", resp.headers());
    // A simple request from the listed origin: the grant and the headers a client reads.
    let resp = http.get(srv.url("/v1/models")).header("origin", "https://app.example").send().await.unwrap();
    assert_eq!(resp.headers()["access-control-allow-origin"], "https://app.example");
    let exposed_headers = resp.headers().clone();
    let models: serde_json::Value = resp.json().await.unwrap();
    // Where the models run, as `models.device = "auto"` resolved it on this build and machine.
    if !gpcr::device::HAS_CUDA {
        assert_eq!((&models["device"], &models["dtype"]), (&"cpu".into(), &"f32".into()), "{models}");
        assert_eq!(models["models"][0]["device"], "cpu", "{models}");
        assert_eq!(models["models"][0]["dtype"], "f64", "the geometry: {models}");
        // The host's memory, as the kernel counts it.
        let meminfo = std::fs::read_to_string("/proc/meminfo").unwrap();
        let total_kib: u64 =
            meminfo.lines().next().unwrap().split_whitespace().nth(1).unwrap().parse().unwrap();
        let m = &models["device_memory"];
        assert_eq!(m["total_bytes"].as_u64(), Some(total_kib * 1024), "{models}");
        assert!(m["free_bytes"].as_u64().unwrap() <= total_kib * 1024, "{models}");
        let ready: serde_json::Value =
            http.get(srv.url("/readyz")).send().await.unwrap().json().await.unwrap();
        assert_eq!(ready["capabilities"]["device_memory"]["total_bytes"], m["total_bytes"], "{ready}");
    }
    let resp_headers = exposed_headers;
    let exposed = resp_headers["access-control-expose-headers"].to_str().unwrap().to_ascii_lowercase();
    assert!(
        exposed.contains("retry-after") && exposed.contains("location") && exposed.contains("x-request-id"),
        "{exposed}"
    );
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_finished_job_expires_after_its_ttl_with_410() {
    let srv = TestServer::start(&[("GPCR_RESULTS__TTL_S", "1")]).await;
    let http = reqwest::Client::new();
    let view = register_waiting(&http, &srv, 2).await;
    assert_eq!(view["status"], "succeeded", "{view}");
    let id = view["id"].as_str().unwrap().to_string();
    let mut seen = None;
    for _ in 0..100 {
        tokio::time::sleep(Duration::from_millis(100)).await;
        let resp = http.get(srv.url(&format!("/v1/registrations/{id}"))).send().await.unwrap();
        if resp.status().as_u16() != 200 {
            seen = Some(answer(resp).await);
            break;
        }
    }
    let (s, c, body) = seen.expect("evicted within 10 s");
    assert_eq!((s, c.as_str()), (410, "expired"), "{body}");
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_turns_readiness_and_new_jobs_away_while_the_running_job_finishes() {
    let mut srv = ServeProcess::start(&[("GPCR_SERVER__SHUTDOWN_GRACE_S", "60")]);
    let http = reqwest::Client::new();
    assert_eq!(http.get(srv.url("/readyz")).send().await.unwrap().status().as_u16(), 200);
    // A job of a few seconds, running when the signal comes.
    let view: Value = http
        .post(srv.url("/v1/registrations"))
        .multipart(slow_synthetic_form(3))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let job = srv.url(&format!("/v1/registrations/{}", view["id"].as_str().unwrap()));
    loop {
        let v: Value = http.get(&job).send().await.unwrap().json().await.unwrap();
        match v["status"].as_str().unwrap() {
            "running" => break,
            "queued" => tokio::time::sleep(Duration::from_millis(10)).await,
            other => panic!("the slow job ended before the signal: {other} {v}"),
        }
    }
    // Its event stream, opened before the signal, tells how it ends.
    let events = http.get(format!("{job}/events")).send().await.unwrap();
    srv.terminate();
    tokio::time::sleep(Duration::from_millis(200)).await;
    let resp = http.get(srv.url("/readyz")).send().await.unwrap();
    assert_eq!(resp.status().as_u16(), 503, "not ready once shutting down");
    // A small upload: the answer comes before the body is read, and a large one still being
    // written would see the connection close instead.
    let form = Form::new()
        .part("source", Part::bytes(b"0 0 1\n".to_vec()).file_name("a.xyz"))
        .part("target", Part::bytes(b"0 0 1\n".to_vec()).file_name("b.xyz"));
    let resp = http.post(srv.url("/v1/registrations")).multipart(form).send().await.unwrap();
    assert_eq!(resp.headers()["retry-after"], "5");
    let (s, c, body) = answer(resp).await;
    assert_eq!((s, c.as_str()), (503, "shutting_down"), "{body}");
    // The running job is finished, not dropped, and the process then exits cleanly.
    let text =
        tokio::time::timeout(Duration::from_secs(60), events.text()).await.expect("stream ends").unwrap();
    let last = text.lines().rev().find_map(|l| l.strip_prefix("data: ")).expect("events");
    let v: Value = serde_json::from_str(last).unwrap();
    assert_eq!(v["status"], "succeeded", "{text}");
    let exit = srv.wait_exit(Duration::from_secs(30)).expect("gpcr serve exits after its last job");
    assert!(exit.success(), "{exit:?}");
}

/// The real runner, except that a job whose source upload is named `panic*` panics inside.
fn panics_on_marked_uploads(
    r: &gpcr::engine::Registrar,
    plan: &gpcr::engine::Plan,
    g: Option<gpcr::engine::registrar::Generated>,
    obs: &dyn gpcr::register::pipeline::Observer,
) -> gpcr::Result<gpcr::engine::Outcome> {
    if plan.source.name.contains("(panic") {
        panic!("injected failure");
    }
    gpcr::engine::run_plan(r, plan, g, obs)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_panicking_job_fails_alone_with_internal_and_the_server_lives_on() {
    let srv = TestServer::start_with_runner(&[], panics_on_marked_uploads).await;
    let http = reqwest::Client::new();
    let pair = sample_pair(9, false);
    let form = Form::new()
        .part("source", Part::bytes(pair.depth_png(View::Source)).file_name("panic.png"))
        .part("target", Part::bytes(pair.depth_png(View::Target)).file_name("target.png"))
        .text("options", synthetic_options(9));
    let resp = http.post(srv.url("/v1/registrations")).multipart(form).send().await.unwrap();
    assert_eq!(resp.status().as_u16(), 202);
    let id = resp.json::<Value>().await.unwrap()["id"].as_str().unwrap().to_string();
    let v = wait_terminal(&http, &srv, &id).await;
    assert_eq!(
        (v["status"].as_str(), v["error"]["code"].as_str()),
        (Some("failed"), Some("internal")),
        "{v}"
    );
    let msg = v["error"]["message"].as_str().unwrap();
    assert!(msg.contains("panicked") && msg.contains("injected failure"), "{msg}");
    let resp = http.get(srv.url(&format!("/v1/registrations/{id}/aligned.ply"))).send().await.unwrap();
    let (s, c, body) = answer(resp).await;
    assert_eq!(
        (s, c.as_str(), body["error"]["details"]["status"].as_str()),
        (409, "not_ready", Some("failed"))
    );
    // The same server, the next job: registered.
    let v = register_waiting(&http, &srv, 9).await;
    assert_eq!(v["status"], "succeeded", "{v}");
    assert_eq!(metric(&http, &srv, "gpcr_jobs_total{outcome=\"failed\"").await, 1.0);
    srv.stop().await;
}
