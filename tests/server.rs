//! The HTTP server over a real socket: real uploads, real error codes, SSE, metrics, OpenAPI.

mod common;

use common::*;
use gpcr::eval::pose_errors;
use gpcr::synth::View;
use reqwest::multipart::{Form, Part};
use serde_json::Value;
use std::time::Duration;

/// Send a request and read its JSON body (tests fail loudly on either).
trait JsonValue {
    async fn json_value(self) -> Value;
}

impl JsonValue for reqwest::RequestBuilder {
    async fn json_value(self) -> Value {
        self.send().await.unwrap().json().await.unwrap()
    }
}

/// Two depth-frame pairs as one batch upload (`source_K`/`target_K` parts) with Kinect options.
fn batch_form(pairs: [(usize, usize); 2]) -> Form {
    let mut form = Form::new().text("options", KINECT);
    for (k, (s, t)) in pairs.into_iter().enumerate() {
        form = form
            .part(format!("source_{k}"), Part::bytes(depth_png(s)).file_name(format!("{s}.png")))
            .part(format!("target_{k}"), Part::bytes(depth_png(t)).file_name(format!("{t}.png")));
    }
    form
}

const KINECT: &str = r#"{"intrinsics": [585, 585, 320, 240], "depth_scale": 1000}"#;

/// Poll a batch until every job is finished (at most a minute); its last view.
async fn wait_batch(http: &reqwest::Client, url: &str) -> Value {
    for _ in 0..600 {
        let b: Value = http.get(url).json_value().await;
        if b["done"] == true {
            return b;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    panic!("batch {url} did not finish within a minute");
}

async fn error_code(resp: reqwest::Response) -> (u16, String, Value) {
    let status = resp.status().as_u16();
    let body: Value = resp.json().await.unwrap();
    (status, body["error"]["code"].as_str().unwrap_or("").to_string(), body)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn registers_a_real_pair_and_serves_its_products() {
    require_test_data!();
    let srv = TestServer::start(&[]).await;
    let http = reqwest::Client::new();
    let resp = http
        .post(srv.url("/v1/registrations?wait=60&correspondences=5"))
        .multipart(pair_form(100, 150, KINECT))
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status().as_u16(), 200, "finished within the wait");
    let loc = resp.headers()["location"].to_str().unwrap().to_string();
    assert!(resp.headers().contains_key("x-request-id"));
    let view: Value = resp.json().await.unwrap();
    assert_eq!(view["status"], "succeeded");
    assert_eq!(loc, format!("/v1/registrations/{}", view["id"].as_str().unwrap()));
    let r = &view["result"];
    assert_eq!(r["success"], true);
    assert_eq!(r["correspondences"].as_array().unwrap().len(), 5);
    let rows: [[f64; 4]; 4] = serde_json::from_value(r["transform"].clone()).unwrap();
    let (re, te) = pose_errors(&as_matrix(&rows), &frame_gt(100, 150));
    assert!(re < 3.0 && te < 0.08, "{re} deg {te} m");
    assert_eq!(view["generation"]["available"], false);
    assert!(view["generation"]["reason"].as_str().unwrap().contains("models.sd"));

    // Poll view, preview image, aligned clouds.
    let polled: Value = http.get(srv.url(&loc)).json_value().await;
    assert_eq!(polled["id"], view["id"]);
    let png = http.get(srv.url(view["links"]["images"]["preview"].as_str().unwrap())).send().await.unwrap();
    assert_eq!(png.headers()["content-type"], "image/png");
    let img = image::load_from_memory(&png.bytes().await.unwrap()).unwrap();
    assert!(img.width() > 400);
    let ply = http.get(srv.url(&format!("{loc}/aligned.ply"))).send().await.unwrap().bytes().await.unwrap();
    let (merged, _) = gpcr::cloud::io::parse_cloud("aligned.ply", &ply, &Default::default()).unwrap();
    assert_eq!(
        merged.len() as u64,
        view["source"]["load"]["sanitize"]["points_out"].as_u64().unwrap()
            + view["target"]["load"]["sanitize"]["points_out"].as_u64().unwrap()
    );
    // Generation images were not made, and the 404 says why.
    let (status, code, body) =
        error_code(http.get(srv.url(&format!("{loc}/images/canvas.png"))).send().await.unwrap()).await;
    assert_eq!((status, code.as_str()), (404, "not_found"));
    assert!(body["error"]["message"].as_str().unwrap().contains("generation did not run"));

    // Metrics count what was asked, by route template.
    let text = http.get(srv.url("/metrics")).send().await.unwrap().text().await.unwrap();
    let line = text
        .lines()
        .find(|l| {
            l.starts_with("gpcr_http_requests_total")
                && l.contains("route=\"/v1/registrations\"")
                && l.contains("status=\"200\"")
        })
        .unwrap_or_else(|| panic!("no request counter in\n{text}"));
    assert!(line.ends_with(" 1"), "{line}");
    assert!(text.contains("route=\"/v1/registrations/{id}\""), "{text}");
    assert!(!text.contains(view["id"].as_str().unwrap()), "ids never become labels");
    // Every series names its replica, so several replicas' counters sum in Prometheus.
    assert!(
        text.lines()
            .any(|l| l.starts_with("gpcr_jobs_total{outcome=\"succeeded\",replica=\"") && l.ends_with(" 1")),
        "{text}"
    );
    for l in text.lines().filter(|l| !l.starts_with('#') && !l.is_empty()) {
        let value = l.rsplit(' ').next().unwrap();
        assert!(value.parse::<f64>().is_ok(), "unparsable sample: {l}");
    }
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_error_code_is_reachable() {
    let srv = TestServer::start(&[("GPCR_SERVER__BODY_LIMIT_MIB", "1")]).await;
    let http = reqwest::Client::new();
    let post = |form: Form| http.post(srv.url("/v1/registrations")).multipart(form).send();

    // Garbage bytes named .ply: invalid_point_cloud naming the part.
    let form = Form::new()
        .part("source", Part::bytes(b"\x00\x01garbage".to_vec()).file_name("a.ply"))
        .part("target", Part::bytes(synthetic_png(0, View::Source)).file_name("b.png"));
    let (s, c, body) = error_code(post(form).await.unwrap()).await;
    assert_eq!((s, c.as_str()), (400, "invalid_point_cloud"), "{body}");
    assert_eq!(body["error"]["details"]["part"], "source");

    // A PLY whose header promises more vertices than it holds: names part and offset.
    let ply = b"ply\nformat binary_little_endian 1.0\nelement vertex 10\nproperty float x\nproperty float y\nproperty float z\nend_header\n\x00\x00\x80\x3f".to_vec();
    let form = Form::new()
        .part("source", Part::bytes(ply).file_name("short.ply"))
        .part("target", Part::bytes(synthetic_png(0, View::Source)).file_name("b.png"));
    let (s, c, body) = error_code(post(form).await.unwrap()).await;
    assert_eq!((s, c.as_str()), (400, "invalid_point_cloud"), "{body}");
    assert!(body["error"]["message"].as_str().unwrap().contains("short.ply"), "{body}");

    // A depth PNG without intrinsics, an unknown format, a JPEG.
    let form = Form::new()
        .part("source", Part::bytes(synthetic_png(0, View::Source)).file_name("a.png"))
        .part("target", Part::bytes(synthetic_png(1, View::Source)).file_name("b.png"));
    let (s, c, body) = error_code(post(form).await.unwrap()).await;
    assert_eq!((s, c.as_str()), (400, "invalid_argument"), "{body}");
    assert_eq!(body["error"]["details"]["field"], "intrinsics");
    let form = Form::new()
        .part("source", Part::bytes(b"hello".to_vec()).file_name("a.weird"))
        .part("target", Part::bytes(synthetic_png(1, View::Source)).file_name("b.png"));
    let (s, c, _) = error_code(post(form).await.unwrap()).await;
    assert_eq!((s, c.as_str()), (415, "unsupported_format"));

    // Ten times the body limit. The server answers before the upload ends and closes the
    // connection, so a client still writing can see a reset instead of the answer: retry.
    let mut answered = None;
    for _ in 0..10 {
        let form = Form::new()
            .part("source", Part::bytes(vec![7u8; 10 * 1024 * 1024]).file_name("a.ply"))
            .part("target", Part::bytes(synthetic_png(1, View::Source)).file_name("b.png"));
        if let Ok(resp) = post(form).await {
            answered = Some(error_code(resp).await);
            break;
        }
    }
    let (s, c, body) = answered.expect("the oversized upload got an answer");
    assert_eq!((s, c.as_str()), (413, "payload_too_large"));
    assert_eq!(body["error"]["details"]["limit_mib"], 1, "the setting to raise: {body}");

    // Missing part, bad options JSON, unknown option, wrong content type, unknown route/method.
    let form = Form::new()
        .part("source", Part::bytes(synthetic_png(0, View::Source)).file_name("a.png"))
        .text("options", synthetic_options(0));
    let (s, c, body) = error_code(post(form).await.unwrap()).await;
    assert_eq!((s, c.as_str()), (422, "validation_failed"));
    assert_eq!(body["error"]["details"]["part"], "target");
    let (s, c, _) = error_code(post(synthetic_form(1, "{not json")).await.unwrap()).await;
    assert_eq!((s, c.as_str()), (422, "validation_failed"));
    let (s, c, body) = error_code(post(synthetic_form(1, r#"{"voxle": 1}"#)).await.unwrap()).await;
    assert_eq!((s, c.as_str()), (422, "validation_failed"));
    assert!(body["error"]["message"].as_str().unwrap().contains("voxle"));
    let (s, c, _) = error_code(http.post(srv.url("/v1/registrations")).body("x").send().await.unwrap()).await;
    assert_eq!((s, c.as_str()), (415, "unsupported_format"));
    let (s, c, _) = error_code(http.get(srv.url("/v2/nothing")).send().await.unwrap()).await;
    assert_eq!((s, c.as_str()), (404, "not_found"));
    let (s, c, _) = error_code(http.put(srv.url("/v1/registrations")).send().await.unwrap()).await;
    assert_eq!((s, c.as_str()), (405, "method_not_allowed"));
    let (s, c, _) = error_code(http.get(srv.url("/v1/registrations/no-such-id")).send().await.unwrap()).await;
    assert_eq!((s, c.as_str()), (404, "not_found"));

    // Checked elsewhere: 410 expired, 409 not_ready, 503 shutting_down, 413 for batches and
    // invalid_argument for broken bodies and queries (tests/http_contract.rs); 401 and 503
    // queue_full (full_queue_cancel_and_auth); 408 (a_slow_upload_is_a_request_timeout); 503
    // model_unavailable (configured_generator_batches_pairs_in_lockstep...); store_unavailable
    // (tests/shared_store.rs).
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn full_queue_cancel_and_auth() {
    let srv =
        TestServer::start(&[("GPCR_QUEUE__CAPACITY", "2"), ("GPCR_SERVER__AUTH_TOKEN", "s3cret")]).await;
    let http = reqwest::Client::new();
    let auth = |r: reqwest::RequestBuilder| r.bearer_auth("s3cret");
    // No token, wrong token: 401; /healthz stays open.
    let (s, c, _) = error_code(http.get(srv.url("/v1/models")).send().await.unwrap()).await;
    assert_eq!((s, c.as_str()), (401, "unauthorized"));
    let (s, _, _) =
        error_code(http.get(srv.url("/v1/models")).bearer_auth("nope").send().await.unwrap()).await;
    assert_eq!(s, 401);
    assert_eq!(http.get(srv.url("/healthz")).send().await.unwrap().status().as_u16(), 200);

    // Fill the queue: one job runs, two wait, the next is refused with Retry-After.
    let mut ids = Vec::new();
    let mut refused = None;
    for k in 0..8 {
        let resp = auth(http.post(srv.url("/v1/registrations")))
            .multipart(synthetic_form(k, &synthetic_options(k)))
            .send()
            .await
            .unwrap();
        if resp.status().as_u16() == 503 {
            let retry = resp.headers()["retry-after"].to_str().unwrap().parse::<u64>().unwrap();
            refused = Some((retry, error_code(resp).await.1));
            break;
        }
        assert_eq!(resp.status().as_u16(), 202);
        ids.push(resp.json::<Value>().await.unwrap()["id"].as_str().unwrap().to_string());
    }
    let (retry, code) = refused.expect("the queue never filled");
    assert!(retry >= 1);
    assert_eq!(code, "queue_full");

    // Cancel the last accepted job (still queued): it is removed and marked canceled.
    let last = ids.last().unwrap().clone();
    let view: Value = auth(http.delete(srv.url(&format!("/v1/registrations/{last}")))).json_value().await;
    assert_eq!(view["status"], "canceled", "{view}");
    // The others finish; none is lost.
    for id in &ids[..ids.len() - 1] {
        let mut status = String::new();
        for _ in 0..300 {
            let v: Value = auth(http.get(srv.url(&format!("/v1/registrations/{id}")))).json_value().await;
            status = v["status"].as_str().unwrap().to_string();
            if status == "succeeded" || status == "failed" {
                break;
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        assert_eq!(status, "succeeded", "job {id}");
    }
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn events_stream_progress_until_done_and_batches_summarise() {
    let srv = TestServer::start(&[]).await;
    let http = reqwest::Client::new();
    let view: Value = http
        .post(srv.url("/v1/registrations"))
        .multipart(synthetic_form(2, &synthetic_options(2)))
        .json_value()
        .await;
    let events = http.get(srv.url(view["links"]["events"].as_str().unwrap())).send().await.unwrap();
    assert!(events.headers()["content-type"].to_str().unwrap().starts_with("text/event-stream"));
    let text = tokio::time::timeout(Duration::from_secs(60), events.text())
        .await
        .expect("stream ends when the job ends")
        .unwrap();
    let names: Vec<&str> = text.lines().filter_map(|l| l.strip_prefix("event: ")).collect();
    assert_eq!(names.last(), Some(&"done"), "{text}");
    let last_data = text.lines().rev().find_map(|l| l.strip_prefix("data: ")).unwrap();
    let done: Value = serde_json::from_str(last_data).unwrap();
    assert_eq!(done["status"], "succeeded");

    // A batch of two pairs, one shared options part.
    let resp =
        http.post(srv.url("/v1/batches")).multipart(synthetic_batch(&[3, 4], None)).send().await.unwrap();
    assert_eq!(resp.status().as_u16(), 202);
    let batch: Value = resp.json().await.unwrap();
    assert_eq!(batch["jobs"].as_array().unwrap().len(), 2);
    let done = wait_batch(&http, &srv.url(batch["links"]["self"].as_str().unwrap())).await;
    assert_eq!(done["counts"]["succeeded"], 2, "{done}");
    // The served document is the committed one.
    let served = http.get(srv.url("/openapi.json")).send().await.unwrap().text().await.unwrap();
    let committed =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/openapi/openapi.json")).unwrap();
    assert_eq!(served.trim_end(), committed.trim_end());
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn colour_uploads_are_fused_and_reported() {
    require_test_data!();
    let srv = TestServer::start(&[]).await;
    let http = reqwest::Client::new();
    let jpg = |i: usize| std::fs::read(frame_path(i, "color.jpg")).unwrap();
    let form = pair_form(100, 150, KINECT)
        .part("source_color", Part::bytes(jpg(100)).file_name("a.jpg"))
        .part("target_color", Part::bytes(jpg(150)).file_name("b.jpg"));
    let view: Value = http.post(srv.url("/v1/registrations?wait=120")).multipart(form).json_value().await;
    assert_eq!(view["status"], "succeeded", "{view}");
    let fusion = &view["result"]["fusion"];
    assert!(fusion.is_object(), "the result reports the fusion choice: {view}");
    assert_ne!(fusion["image_source"].as_str().unwrap_or("none"), "none", "{fusion}");
    let rows: [[f64; 4]; 4] = serde_json::from_value(view["result"]["transform"].clone()).unwrap();
    let (re, te) = pose_errors(&as_matrix(&rows), &frame_gt(100, 150));
    assert!(re < 3.0 && te < 0.08, "{re} deg {te} m");
    // A broken colour image is refused up front, naming the part.
    let form = pair_form(100, 150, KINECT)
        .part("source_color", Part::bytes(b"not an image".to_vec()).file_name("a.jpg"));
    let (s, c, body) =
        error_code(http.post(srv.url("/v1/registrations")).multipart(form).send().await.unwrap()).await;
    assert_eq!((s, c.as_str()), (415, "unsupported_format"), "{body}");
    assert_eq!(body["error"]["details"]["part"], "source_color");
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn configured_generator_batches_pairs_in_lockstep_and_serves_the_images() {
    require_test_data!();
    // Tiny random SD + ControlNet in diffusers layout: the real loading and generation code on
    // weights small enough for CI. Depth uploads without colour: `auto` generates.
    let fixtures = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/generate/tiny");
    let (sd, cn) = (format!("{fixtures}/sd"), format!("{fixtures}/controlnet"));
    // With LoRA adapters on the UNet, as diffusers/peft wrote them (tools/parity/lora_reference.py).
    let lora = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/finetune/lora");
    let srv = TestServer::start(&[
        ("GPCR_MODELS__SD", sd.as_str()),
        ("GPCR_MODELS__CONTROLNET", cn.as_str()),
        ("GPCR_MODELS__UNET_LORA", lora),
        ("GPCR_GENERATION__WIDTH", "64"),
        ("GPCR_GENERATION__HEIGHT", "48"),
        ("GPCR_GENERATION__STEPS", "3"),
        ("GPCR_QUEUE__BATCH_WINDOW_MS", "500"),
    ])
    .await;
    let http = reqwest::Client::new();
    let models: Value = http.get(srv.url("/v1/models")).json_value().await;
    assert!(models.to_string().contains("match-controlnet"), "{models}");
    assert!(models.to_string().contains("+ LoRA") && models.to_string().contains(lora), "{models}");
    assert_eq!(models["generation"], true, "{models}");

    let resp = http
        .post(srv.url("/v1/batches"))
        .multipart(batch_form([(100, 150), (300, 330)]))
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status().as_u16(), 202);
    let batch: Value = resp.json().await.unwrap();
    let done = wait_batch(&http, &srv.url(batch["links"]["self"].as_str().unwrap())).await;
    assert_eq!(done["counts"]["succeeded"], 2, "{done}");
    for (i, (s, t)) in batch["jobs"].as_array().unwrap().iter().zip([(100, 150), (300, 330)]) {
        let id = i.as_str().unwrap();
        let view: Value = http.get(srv.url(&format!("/v1/registrations/{id}"))).json_value().await;
        let g = &view["generation"];
        assert_eq!((g["requested"].clone(), g["ran"].clone()), (Value::Bool(true), Value::Bool(true)), "{g}");
        assert_eq!(g["batch_size"], 2, "both pairs denoised in one lockstep batch: {g}");
        assert_eq!(g["seed"], 0);
        let fusion = &view["result"]["fusion"];
        assert!(fusion["image_source"].as_str().unwrap().starts_with("generated"), "{fusion}");
        let rows: [[f64; 4]; 4] = serde_json::from_value(view["result"]["transform"].clone()).unwrap();
        let (re, te) = pose_errors(&as_matrix(&rows), &frame_gt(s, t));
        assert!(re < 3.0 && te < 0.08, "pair {s}-{t}: {re} deg {te} m");
        for (name, (w, h)) in
            [("condition", (64, 96)), ("canvas", (64, 96)), ("source", (64, 48)), ("target", (64, 48))]
        {
            let link =
                view["links"]["images"][name].as_str().unwrap_or_else(|| panic!("no {name} link: {view}"));
            let resp = http.get(srv.url(link)).send().await.unwrap();
            assert_eq!(resp.headers()["content-type"], "image/png");
            let img = image::load_from_memory(&resp.bytes().await.unwrap()).unwrap();
            assert_eq!((img.width(), img.height()), (w, h), "{name}");
        }
    }
    let text = http.get(srv.url("/metrics")).send().await.unwrap().text().await.unwrap();
    let value = |name: &str| {
        text.lines()
            .find(|l| l.starts_with(name))
            .and_then(|l| l.rsplit(' ').next())
            .and_then(|v| v.parse::<f64>().ok())
            .unwrap_or_else(|| panic!("{name} missing from /metrics"))
    };
    assert!(value("gpcr_diffusion_step_duration_seconds_count") >= 3.0);
    assert!(value("gpcr_models_loaded{model=\"match-controlnet\",replica=") == 1.0);
    // Generation the server cannot run is refused at submission.
    let (s, c, body) = error_code(
        http.post(srv.url("/v1/registrations"))
            .multipart(pair_form(
                100,
                150,
                r#"{"intrinsics": [585, 585, 320, 240], "image_features": ["dinov2"]}"#,
            ))
            .send()
            .await
            .unwrap(),
    )
    .await;
    assert_eq!((s, c.as_str()), (503, "model_unavailable"), "{body}");
    assert!(body.to_string().contains("set models.dinov2 (GPCR_MODELS__DINOV2)"), "{body}");
    srv.stop().await;
}

/// An upload slower than `server.upload_timeout_s` is 408 `request_timeout`, as the error table
/// says (it was 400 `invalid_argument`, "malformed multipart body: failed to read stream").
/// Needs no data: the upload never completes.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_slow_upload_is_a_request_timeout() {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let srv = TestServer::start(&[("GPCR_SERVER__UPLOAD_TIMEOUT_S", "1")]).await;
    let addr = srv.base.trim_start_matches("http://").to_string();
    let mut sock = tokio::net::TcpStream::connect(&addr).await.unwrap();
    let head = format!(
        "POST /v1/registrations HTTP/1.1\r\nHost: {addr}\r\nContent-Type: multipart/form-data; boundary=XX\r\n\
         Content-Length: 100000\r\n\r\n--XX\r\nContent-Disposition: form-data; name=\"source\"; filename=\"a.ply\"\r\n\r\nply\n"
    );
    sock.write_all(head.as_bytes()).await.unwrap();
    // ...and nothing more: the server must give up after a second and say why.
    let mut buf = Vec::new();
    let read = tokio::time::timeout(Duration::from_secs(20), sock.read_to_end(&mut buf)).await;
    assert!(read.is_ok(), "the server answered within 20 s");
    let text = String::from_utf8_lossy(&buf);
    assert!(text.starts_with("HTTP/1.1 408"), "{text}");
    assert!(text.contains("\"request_timeout\"") && text.contains("upload_timeout_s"), "{text}");
    srv.stop().await;
}
