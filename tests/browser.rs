//! The browser page in a real browser: headless Chromium (Debian's `chromium` +
//! `chromium-driver`, which `.ci/run` installs) driven over W3C WebDriver.
//!
//! Why fantoccini: it speaks plain W3C WebDriver to the `chromedriver` Debian ships with the
//! browser (same version, no download), on the hyper stack this workspace already builds (we
//! give it a plain-HTTP connector, so no TLS stack comes in), and file uploads, element
//! screenshots and async scripts are single calls. chromiumoxide would drive the DevTools
//! protocol directly, without a driver process, but brings a large generated protocol crate and
//! its own websocket stack, and its versions track Chrome's protocol rather than WebDriver's
//! stable one.
//!
//! One test, the steps in sequence on one browser (two browsers at once on a 2-core CI machine
//! would make timings and waits flaky): a real 7-Scenes pair uploaded through the file inputs,
//! the transform read from the page and checked against ground truth (5 deg / 15 cm), the 3D
//! view's screenshot checked for both cloud colours, the numbers for the closing note
//! (result arrival to first 3D frame, FPS while orbiting, page transfer size), a broken file's
//! message naming it, the jobs list surviving a reload, and a second server with a bearer token
//! whose page works once the token is entered (and runs the sample pair). Every wait is
//! bounded; starting the browser is retried once; on failure a screenshot is written under
//! `target/browser-test/` and its path printed. Without chromedriver the test says so and skips,
//! unless `GPCR_REQUIRE_TEST_DATA=1` / `GPCR_REQUIRE_BROWSER=1` (CI) make that a failure.

mod common;

use common::*;
use fantoccini::{Client, ClientBuilder, Locator};
use gpcr::eval::pose_errors;
use serde_json::{Value, json};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The colours of the two clouds and the correspondence lines (as the page draws them).
const SOURCE_RGB: [u8; 3] = [255, 140, 0];
const TARGET_RGB: [u8; 3] = [0, 110, 255];
const CORR_RGB: [u8; 3] = [61, 220, 132];

/// A chromedriver child process on a free loopback port, killed on drop.
struct Driver {
    child: Child,
    url: String,
}

impl Drop for Driver {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn required() -> bool {
    ["GPCR_REQUIRE_TEST_DATA", "GPCR_REQUIRE_BROWSER"]
        .iter()
        .any(|k| std::env::var(k).is_ok_and(|v| v == "1"))
}

fn find_program(names: &[&str]) -> Option<PathBuf> {
    let path = std::env::var_os("PATH")?;
    names.iter().find_map(|n| std::env::split_paths(&path).map(|d| d.join(n)).find(|p| p.is_file()))
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

fn start_driver(program: &Path) -> Result<Driver, String> {
    let port = free_port();
    let child = Command::new(program)
        .arg(format!("--port={port}"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .map_err(|e| format!("cannot run {}: {e}", program.display()))?;
    let driver = Driver { child, url: format!("http://127.0.0.1:{port}") };
    let t0 = Instant::now();
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        if t0.elapsed() > Duration::from_secs(15) {
            return Err(format!("{} did not listen on port {port} within 15 s", program.display()));
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    Ok(driver)
}

async fn open_browser(driver: &Driver, chromium: &Path) -> Result<Client, String> {
    let caps: serde_json::Map<String, Value> = serde_json::from_value(json!({
        "goog:chromeOptions": {
            "binary": chromium.display().to_string(),
            "args": [
                "--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--window-size=1280,1000",
                "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist",
                "--disable-extensions", "--no-first-run", "--force-device-scale-factor=1",
            ],
        },
        "timeouts": { "script": 30000, "pageLoad": 30000, "implicit": 0 },
    }))
    .unwrap();
    let connect = ClientBuilder::new(hyper_util::client::legacy::connect::HttpConnector::new())
        .capabilities(caps)
        .connect(&driver.url)
        .await;
    connect.map_err(|e| format!("Chromium did not start through {}: {e}", driver.url))
}

/// Start chromedriver and a headless Chromium session, retrying once; None when the browser is
/// not installed and not required.
async fn browser() -> Option<(Driver, Client)> {
    let how = "install them with `apt-get install -y chromium chromium-driver` (.ci/run does)";
    let (Some(driver_bin), Some(chromium)) =
        (find_program(&["chromedriver"]), find_program(&["chromium", "chromium-browser", "google-chrome"]))
    else {
        assert!(!required(), "browser test: chromedriver or chromium is not on PATH; {how}");
        common::loud_skip(&format!("browser test: chromedriver or chromium is not on PATH; {how}"));
        return None;
    };
    let mut why = String::new();
    for attempt in 1..=2 {
        match start_driver(&driver_bin) {
            Ok(driver) => {
                match tokio::time::timeout(Duration::from_secs(60), open_browser(&driver, &chromium)).await {
                    Ok(Ok(client)) => return Some((driver, client)),
                    Ok(Err(e)) => why = e,
                    Err(_) => why = "no browser session within 60 s".into(),
                }
            }
            Err(e) => why = e,
        }
        eprintln!("browser test: attempt {attempt} to start Chromium failed: {why}");
    }
    panic!("browser test: Chromium cannot start ({why}); {how}");
}

type Step<T> = Result<T, String>;

fn err<E: std::fmt::Display>(what: &str) -> impl FnOnce(E) -> String + '_ {
    move |e| format!("{what}: {e}")
}

async fn eval(c: &Client, script: &str) -> Step<Value> {
    c.execute(script, vec![]).await.map_err(err(script))
}

/// Poll `script` (a JS expression) until it is truthy, at most `secs` seconds; its last value.
async fn wait_js(c: &Client, what: &str, script: &str, secs: u64) -> Step<Value> {
    let t0 = Instant::now();
    loop {
        let v = eval(c, &format!("return ({script});")).await?;
        let truthy = !matches!(&v, Value::Null | Value::Bool(false)) && v != json!("") && v != json!(0);
        if truthy {
            return Ok(v);
        }
        if t0.elapsed() > Duration::from_secs(secs) {
            let error = eval(
                c,
                "const e = document.querySelector('#error'); return e && !e.hidden ? e.textContent : '';",
            )
            .await
            .unwrap_or_default();
            return Err(format!("waited {secs} s for {what} ({script}); page error box: {error}"));
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

async fn upload(c: &Client, input: &str, file: &Path) -> Step<()> {
    let path = file.canonicalize().map_err(err("test file"))?;
    let el = c.find(Locator::Css(input)).await.map_err(err(input))?;
    el.send_keys(&path.display().to_string()).await.map_err(err("file input"))
}

async fn click(c: &Client, css: &str) -> Step<()> {
    c.find(Locator::Css(css)).await.map_err(err(css))?.click().await.map_err(err(css))
}

fn artifacts() -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("target/browser-test");
    let _ = std::fs::create_dir_all(&dir);
    dir
}

/// A screenshot and what the page says about its jobs, for a failed step.
async fn screenshot_on_failure(c: &Client, step: &str, why: &str) -> String {
    let path = artifacts().join(format!("failure-{}.png", step.replace(' ', "-")));
    let state = eval(
        c,
        "const p = document.querySelector('#result-panel'); const e = document.querySelector('#error');
         const v = window.gpcrApp && window.gpcrApp.state.viewer;
         return { cards: [...document.querySelectorAll('.job-progress')].map(c => c.dataset.job.slice(0, 8) + ' ' + c.dataset.status + ' ' + c.querySelector('.detail').textContent),
                  result: { job: p.dataset.job, ready: p.dataset.ready, status: p.dataset.status },
                  current: sessionStorage.getItem('gpcr.current'), error: e.hidden ? null : e.textContent,
                  viewer: v ? { moving: v.moving, frames: v.framesDrawn, pending: v.pending } : null,
                  note: document.querySelector('#viewer-note').textContent };",
    )
    .await
    .unwrap_or_default();
    let shot = match c.screenshot().await {
        Ok(png) if std::fs::write(&path, &png).is_ok() => format!("screenshot: {}", path.display()),
        _ => "(no screenshot could be taken)".to_string(),
    };
    format!("{why}\n  page: {state}\n  {shot}")
}

/// Pixels of the view's screenshot close to a colour.
fn count_near(img: &image::RgbImage, rgb: [u8; 3]) -> usize {
    img.pixels()
        .filter(|p| p.0.iter().zip(rgb).all(|(&a, b)| (i32::from(a) - i32::from(b)).abs() <= 40))
        .count()
}

fn transform_of(text: &str) -> Step<[[f64; 4]; 4]> {
    let v: Vec<f64> = text.split_whitespace().filter_map(|t| t.parse().ok()).collect();
    if v.len() != 16 {
        return Err(format!("the page's transform is not 16 numbers: {text:?}"));
    }
    Ok(std::array::from_fn(|i| std::array::from_fn(|j| v[i * 4 + j])))
}

/// Upload the real pair, check the result, the picture and the numbers.
async fn real_pair(c: &Client, base: &str) -> Step<()> {
    c.goto(&format!("{base}/")).await.map_err(err("open /"))?;
    wait_js(
        c,
        "the server status",
        "document.querySelector('#server-status').textContent.startsWith('Connected')",
        20,
    )
    .await?;
    // The Refine selector's unset choice names the server's default (config: auto), read from
    // /v1/models, not a constant of the page.
    let refine =
        eval(c, "return document.querySelector('#opt-refine option[value=\"\"]').textContent;").await?;
    if refine.as_str() != Some("default (auto)") {
        return Err(format!("the Refine selector's default reads {refine}, the server's is auto"));
    }
    // The image-feature boxes are the server's backends: those without weights are disabled and
    // say why.
    let boxes = eval(
        c,
        "return [...document.querySelectorAll('#features-box label')].map(l => \
         [l.textContent.trim(), l.querySelector('input').disabled, l.title]);",
    )
    .await?;
    let names: Vec<&str> = boxes.as_array().into_iter().flatten().filter_map(|b| b[0].as_str()).collect();
    if names != ["color", "keypoints", "sd", "dinov2", "alike", "xfeat"] {
        return Err(format!("the image-feature boxes are {boxes}, not the server's six backends"));
    }
    let xfeat = &boxes[5];
    if xfeat[1] != true || !xfeat[2].as_str().unwrap_or("").contains("models.xfeat") {
        return Err(format!("xfeat (no weights) should be disabled with the setting to change: {xfeat}"));
    }
    upload(c, "#pair0-source", &frame_path(100, "depth.png")).await?;
    upload(c, "#pair0-target", &frame_path(150, "depth.png")).await?;
    click(c, "#kinect-preset").await?;
    let t0 = Instant::now();
    click(c, "#submit").await?;
    wait_js(
        c,
        "the result and its first 3D frame",
        "window.gpcrPerf.resultToFirstFrameMs !== undefined",
        180,
    )
    .await?;
    let waited = t0.elapsed().as_secs_f64();
    let verdict = eval(c, "return document.querySelector('#verdict').textContent;").await?;
    let text = eval(c, "return document.querySelector('#transform').textContent;").await?;
    let rows = transform_of(text.as_str().unwrap_or(""))?;
    let (re, te) = pose_errors(&as_matrix(&rows), &frame_gt(100, 150));
    println!(
        "browser: 7-Scenes 100 -> 150 through the page: {re:.2} deg, {:.1} cm; verdict {verdict}",
        te * 100.0
    );
    if re > 5.0 || te > 0.15 {
        return Err(format!("the page's transform is {re:.2} deg / {te:.3} m from ground truth: {text}"));
    }
    if !verdict.as_str().unwrap_or("").contains("Trusted") {
        return Err(format!("the verdict does not say trusted: {verdict}"));
    }
    // Both clouds drawn: the view's own screenshot has pixels of both colours.
    let canvas = c.find(Locator::Css("#viewer")).await.map_err(err("#viewer"))?;
    let png = canvas.screenshot().await.map_err(err("view screenshot"))?;
    let img = image::load_from_memory(&png).map_err(err("view screenshot"))?.to_rgb8();
    let (src, tgt) = (count_near(&img, SOURCE_RGB), count_near(&img, TARGET_RGB));
    let shot = artifacts().join("view.png");
    let _ = std::fs::write(&shot, &png);
    println!(
        "browser: 3D view {}x{}: {src} source-coloured, {tgt} target-coloured pixels ({})",
        img.width(),
        img.height(),
        shot.display()
    );
    let min = (img.width() * img.height()) as usize / 200;
    if src < min || tgt < min {
        return Err(format!(
            "the 3D view lacks a cloud: {src} source and {tgt} target pixels (want >= {min} each)"
        ));
    }
    // "Before" draws the source in its own frame: the correspondences become long lines.
    click(c, "#show-before").await?;
    tokio::time::sleep(Duration::from_millis(800)).await;
    let png = canvas.screenshot().await.map_err(err("view screenshot"))?;
    let img = image::load_from_memory(&png).map_err(err("view screenshot"))?.to_rgb8();
    let lines = count_near(&img, CORR_RGB);
    println!("browser: before the alignment: {lines} correspondence-line pixels");
    if lines < 100 {
        return Err(format!("the Before view shows no correspondence lines ({lines} pixels)"));
    }
    // The keyboard: B on the focused view toggles back.
    canvas.send_keys("b").await.map_err(err("key B on the view"))?;
    let pressed =
        eval(c, "return document.querySelector('#show-after').getAttribute('aria-pressed');").await?;
    if pressed != json!("true") {
        return Err(format!("B on the view did not go back to After (aria-pressed {pressed})"));
    }
    // The whole page, on a laptop and a phone screen (for a look; not compared).
    if let Ok(png) = c.screenshot().await {
        let _ = std::fs::write(artifacts().join("page-laptop.png"), png);
    }
    if c.set_window_size(390, 844).await.is_ok() {
        tokio::time::sleep(Duration::from_millis(500)).await;
        if let Ok(png) = c.screenshot().await {
            let _ = std::fs::write(artifacts().join("page-phone.png"), png);
        }
        // Nothing wider than the phone's screen (no sideways scrolling).
        let wide = eval(
            c,
            "const w = document.documentElement.clientWidth; \
             return [...document.querySelectorAll('body *')].filter(e => e.getBoundingClientRect().right > w + 1) \
             .slice(0, 5).map(e => e.tagName + '#' + e.id + '.' + e.className);",
        )
        .await?;
        if wide != json!([]) {
            return Err(format!("on a phone-sized window these stick out sideways: {wide}"));
        }
        c.set_window_size(1280, 1000).await.map_err(err("window size"))?;
        tokio::time::sleep(Duration::from_millis(300)).await;
    }
    // Numbers for the closing note.
    let perf = eval(c, "return window.gpcrPerf;").await?;
    let fps = c
        .execute_async(
            "const done = arguments[arguments.length - 1]; window.gpcrApp.benchOrbit(3000).then(done);",
            vec![],
        )
        .await
        .map_err(err("orbit benchmark"))?;
    let sizes = eval(
        c,
        "const nav = performance.getEntriesByType('navigation')[0];
         const res = performance.getEntriesByType('resource');
         const page = res.filter(r => new URL(r.name).pathname.startsWith('/ui/') && !r.name.includes('/ui/sample/'));
         const sum = (l) => l.reduce((a, r) => a + (r.transferSize || 0), 0);
         return { document: nav.transferSize, assets: sum(page), page: nav.transferSize + sum(page),
                  api: sum(res.filter(r => new URL(r.name).pathname.startsWith('/v1/'))),
                  files: page.map(r => [new URL(r.name).pathname, r.transferSize]) };",
    )
    .await?;
    let ms = |v: &Value| v.as_f64().unwrap_or(f64::NAN);
    println!(
        "browser numbers: result arrival -> first 3D frame {:.0} ms ({} points preview), -> full frame {:.0} ms \
         ({} of the pair's {} points shown; aligned.ply {} bytes fetched in {:.0} ms, parsed in {:.0} ms); \
         orbiting {:.1} FPS ({} frames in {:.2} s, {} points per frame while moving, headless SwiftShader); \
         page transfer {} bytes (document {} + assets {}), API during the session {} bytes; submit -> full frame {waited:.1} s",
        ms(&perf["resultToFirstFrameMs"]),
        perf["previewPoints"],
        ms(&perf["resultToFullFrameMs"]),
        perf["shown"],
        perf["points"],
        perf["plyBytes"],
        ms(&perf["fetchMs"]),
        ms(&perf["parseMs"]),
        ms(&fps["fps"]),
        fps["frames"],
        ms(&fps["seconds"]),
        fps["pointsPerFrame"],
        sizes["page"],
        sizes["document"],
        sizes["assets"],
        sizes["api"],
    );
    if fps["frames"].as_u64().unwrap_or(0) < 3 {
        return Err(format!("the view hardly drew while orbiting: {fps}"));
    }
    Ok(())
}

/// A broken file's error names it; two pairs go as a batch; the jobs list survives a reload.
async fn broken_file_and_reload(c: &Client, dir: &Path) -> Step<()> {
    let broken = dir.join("broken.ply");
    std::fs::write(&broken, "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n1 oops 1\n").unwrap();
    upload(c, "#pair0-source", &broken).await?;
    click(c, "#submit").await?;
    let msg = wait_js(
        c,
        "the error message",
        "(() => { const e = document.querySelector('#error'); return !e.hidden && e.dataset.code === 'invalid_point_cloud' ? e.textContent : ''; })()",
        30,
    )
    .await?;
    let msg = msg.as_str().unwrap_or("").to_string();
    println!("browser: broken file message: {}", msg.replace('\n', " "));
    if !msg.contains("broken.ply") {
        return Err(format!("the error does not name broken.ply: {msg}"));
    }
    // Two pairs at once go through /v1/batches; both jobs get their progress card.
    upload(c, "#pair0-source", &frame_path(100, "depth.png")).await?;
    click(c, "#add-pair").await?;
    upload(c, "#pair1-source", &frame_path(150, "depth.png")).await?;
    upload(c, "#pair1-target", &frame_path(200, "depth.png")).await?;
    let cards =
        eval(c, "return document.querySelectorAll('.job-progress').length;").await?.as_u64().unwrap_or(0);
    click(c, "#submit").await?;
    let want = cards + 2;
    wait_js(
        c,
        "both jobs of the batch",
        &format!(
            "document.querySelectorAll('.job-progress').length === {want} && \
             [...document.querySelectorAll('.job-progress')].slice(0, 2).every(e => e.dataset.status === 'succeeded') && \
             document.querySelector('#result-panel').dataset.ready === '1' && \
             document.querySelector('#result-panel').dataset.job === sessionStorage.getItem('gpcr.current')"
        ),
        180,
    )
    .await?;
    let batch_rows = eval(c, "return [...document.querySelectorAll('#jobs tbody tr')].filter(r => r.textContent.includes('(batch)')).length;").await?;
    if batch_rows != json!(2) {
        return Err(format!("the jobs list shows {batch_rows} batch jobs, not 2"));
    }
    let before = eval(c, "return document.querySelectorAll('#jobs tbody tr[data-job]').length;").await?;
    c.refresh().await.map_err(err("reload"))?;
    wait_js(
        c,
        "the jobs list after a reload",
        "document.querySelectorAll('#jobs tbody tr[data-job]').length",
        20,
    )
    .await?;
    let after = eval(c, "return document.querySelectorAll('#jobs tbody tr[data-job]').length;").await?;
    if before != after || after == json!(0) {
        return Err(format!("the jobs list had {before} rows before the reload and {after} after"));
    }
    wait_js(
        c,
        "the last result shown again after the reload",
        "document.querySelector('#result-panel').dataset.ready === '1'",
        60,
    )
    .await?;
    Ok(())
}

/// Behind a bearer token: the page asks once, then works (here with the sample pair).
async fn with_token(c: &Client, base: &str, token: &str) -> Step<()> {
    c.goto(&format!("{base}/")).await.map_err(err("open /"))?;
    wait_js(c, "the token dialog", "document.querySelector('#token-dialog').open", 20).await?;
    let input = c.find(Locator::Css("#token-input")).await.map_err(err("#token-input"))?;
    input.send_keys(token).await.map_err(err("type the token"))?;
    click(c, "#token-save").await?;
    wait_js(
        c,
        "the server status",
        "document.querySelector('#server-status').textContent.startsWith('Connected')",
        20,
    )
    .await?;
    click(c, "#sample-button").await?;
    wait_js(
        c,
        "the sample pair's result",
        "document.querySelector('#result-panel').dataset.ready === '1'",
        180,
    )
    .await?;
    let metrics = eval(c, "return document.querySelector('#metrics').textContent;").await?;
    let verdict = eval(c, "return document.querySelector('#verdict').textContent;").await?;
    println!("browser: sample pair behind a token: {verdict}");
    if !metrics.as_str().unwrap_or("").contains("vs ground truth") {
        return Err(format!("no ground-truth comparison for the sample pair: {metrics}"));
    }
    let text = eval(c, "return document.querySelector('#transform').textContent;").await?;
    let rows = transform_of(text.as_str().unwrap_or(""))?;
    let (re, te) = pose_errors(&as_matrix(&rows), &gpcr::synth::sample_pair(1, false).transform);
    if re > 5.0 || te > 0.15 || !verdict.as_str().unwrap_or("").contains("Trusted") {
        return Err(format!(
            "the sample pair came out {re:.2} deg / {te:.3} m from its ground truth: {verdict}"
        ));
    }
    let asked = eval(c, "return document.querySelector('#token-dialog').open;").await?;
    if asked == json!(true) {
        return Err("the page asked for the token again".into());
    }
    Ok(())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_page_registers_shows_and_explains() {
    require_test_data!();
    let Some((_driver, c)) = browser().await else { return };
    let t0 = Instant::now();
    let tmp = tempfile::tempdir().unwrap();
    let srv = TestServer::start(&[]).await;
    let mut failure = None;
    for (name, step) in [("real pair", 0), ("broken file", 1)] {
        let out = match step {
            0 => tokio::time::timeout(Duration::from_secs(400), real_pair(&c, &srv.base)).await,
            _ => tokio::time::timeout(Duration::from_secs(400), broken_file_and_reload(&c, tmp.path())).await,
        };
        if let Some(why) = match out {
            Ok(Ok(())) => None,
            Ok(Err(e)) => Some(e),
            Err(_) => Some("the step ran past its time limit".to_string()),
        } {
            failure = Some(screenshot_on_failure(&c, name, &format!("{name}: {why}")).await);
            break;
        }
    }
    srv.stop().await;
    if failure.is_none() {
        let token = "browser-s3cret";
        let srv = TestServer::start(&[("GPCR_SERVER__AUTH_TOKEN", token)]).await;
        let out = tokio::time::timeout(Duration::from_secs(300), with_token(&c, &srv.base, token)).await;
        let why = match out {
            Ok(Ok(())) => None,
            Ok(Err(e)) => Some(e),
            Err(_) => Some("the step ran past its time limit".to_string()),
        };
        if let Some(why) = why {
            failure = Some(screenshot_on_failure(&c, "token", &format!("token: {why}")).await);
        }
        srv.stop().await;
    }
    let _ = c.close().await;
    println!("browser test took {:.1} s", t0.elapsed().as_secs_f64());
    if let Some(f) = failure {
        panic!("{f}");
    }
}

/// `server.ui = false`: no page, the API as before.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ui_off_serves_no_page() {
    let srv = TestServer::start(&[("GPCR_SERVER__UI", "false")]).await;
    let http = reqwest::Client::new();
    let page = http.get(format!("{}/", srv.base)).send().await.unwrap();
    assert_eq!(page.status(), 404);
    let asset = http.get(format!("{}/ui/app.js", srv.base)).send().await.unwrap();
    assert_eq!(asset.status(), 404);
    let models = http.get(format!("{}/v1/models", srv.base)).send().await.unwrap();
    assert_eq!(models.status(), 200);
    srv.stop().await;
    // On (the default): the page, its assets and the sample pair, without a token even when
    // the API needs one.
    let srv = TestServer::start(&[("GPCR_SERVER__AUTH_TOKEN", "t")]).await;
    let page = http.get(format!("{}/", srv.base)).send().await.unwrap();
    assert_eq!(page.status(), 200);
    assert!(page.headers()["content-type"].to_str().unwrap().starts_with("text/html"));
    let body = page.text().await.unwrap();
    assert!(
        body.contains("/ui/app.js") && !body.contains("http://") && !body.contains("https://"),
        "no outside URLs"
    );
    for (path, ct) in
        [("/ui/app.js", "text/javascript"), ("/ui/viewer.js", "text/javascript"), ("/ui/app.css", "text/css")]
    {
        let r = http.get(format!("{}{path}", srv.base)).send().await.unwrap();
        assert_eq!(r.status(), 200, "{path}");
        assert!(r.headers()["content-type"].to_str().unwrap().starts_with(ct), "{path}");
    }
    let info: Value =
        http.get(format!("{}/ui/sample/sample.json", srv.base)).send().await.unwrap().json().await.unwrap();
    assert_eq!(info["intrinsics"], json!([585.0, 585.0, 320.0, 240.0]));
    let png = http.get(format!("{}/ui/sample/source.depth.png", srv.base)).send().await.unwrap();
    assert_eq!(png.status(), 200);
    let missing = http.get(format!("{}/ui/nothing.js", srv.base)).send().await.unwrap();
    assert_eq!(missing.status(), 404);
    let e: Value = missing.json().await.unwrap();
    assert_eq!(e["error"]["code"], "not_found");
    let api = http.get(format!("{}/v1/models", srv.base)).send().await.unwrap();
    assert_eq!(api.status(), 401, "the API still needs the token");
    srv.stop().await;
}
