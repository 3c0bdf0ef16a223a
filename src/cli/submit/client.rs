//! HTTP to a gpcr server for `gpcr submit`: upload a pair, follow its job's events to the end,
//! and ride out what a busy or restarting server does. A 503 with `Retry-After` (queue full,
//! shutting down, store unavailable) is waited out as the server asks, without limit: the
//! server is there and says when to come back. A connection that fails (refused, reset, timed
//! out) is retried with exponential backoff, `patience` times in a row at most.

use super::pairs::PairFiles;
use eventsource_stream::Eventsource;
use futures_util::StreamExt;
use reqwest::{Method, RequestBuilder, StatusCode, header};
use serde_json::Value;
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::Duration;

/// Why a pair did not register: the server's error (its code, message and details) or the
/// client's own (`io_error` for a file or a server it could not reach).
#[derive(Debug, Clone)]
pub struct Failure {
    pub code: String,
    pub message: String,
    /// The HTTP status of the answer, when the server gave one.
    pub status: Option<u16>,
    pub details: Value,
}

impl Failure {
    fn new(code: &str, message: String) -> Failure {
        Failure { code: code.into(), message, status: None, details: Value::Null }
    }

    /// From an error answer's body (`{"error": {"code", "message", "details"}}`).
    fn from_answer(status: u16, body: &str) -> Failure {
        let v: Value = serde_json::from_str(body).unwrap_or_default();
        let e = &v["error"];
        match (e["code"].as_str(), e["message"].as_str()) {
            (Some(code), Some(message)) => Failure {
                code: code.into(),
                message: message.into(),
                status: Some(status),
                details: e["details"].clone(),
            },
            _ => Failure {
                status: Some(status),
                ..Failure::new("internal", format!("HTTP {status} without a gpcr error body: {body:.200}"))
            },
        }
    }

    /// From the client's own error (a file it could not read, a journal it could not write).
    pub fn from_error(e: &gpcr::error::Error) -> Failure {
        Failure {
            code: e.code.as_str().into(),
            message: e.message.clone(),
            status: None,
            details: Value::Object(e.details.clone()),
        }
    }

    /// From a finished job's `error` (a job that failed on the server).
    pub fn from_job(view: &Value) -> Failure {
        let e = &view["error"];
        let status = view["status"].as_str().unwrap_or("failed");
        Failure {
            code: e["code"]
                .as_str()
                .unwrap_or(if status == "canceled" { "canceled" } else { "internal" })
                .into(),
            message: e["message"].as_str().map_or_else(|| format!("the job ended {status}"), String::from),
            status: None,
            details: e["details"].clone(),
        }
    }

    /// A wrong or missing token fails every pair alike: the run stops at the first.
    pub fn stops_the_run(&self) -> bool {
        self.code == "unauthorized"
    }
}

/// Retries of the whole run, by cause (the progress line and the summary show them).
#[derive(Default)]
pub struct Tally {
    busy: AtomicU32,
    reconnects: AtomicU32,
    resubmits: AtomicU32,
}

/// Retries of one pair, by cause (written in its line as `retried`).
#[derive(Default, Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub struct Retries {
    /// 503 answers waited out (`Retry-After`).
    pub busy: u32,
    /// Failed connections retried.
    pub reconnects: u32,
    /// Jobs the server lost (restarted without a shared store, or evicted) and sent again.
    pub resubmits: u32,
}

impl Retries {
    pub fn total(&self) -> u32 {
        self.busy + self.reconnects + self.resubmits
    }
}

impl Tally {
    pub fn totals(&self) -> Retries {
        Retries {
            busy: self.busy.load(Ordering::Relaxed),
            reconnects: self.reconnects.load(Ordering::Relaxed),
            resubmits: self.resubmits.load(Ordering::Relaxed),
        }
    }
}

/// One pair's retries, counted into the run's too.
pub struct RetryLog<'a> {
    pub pair: Retries,
    run: &'a Tally,
}

impl<'a> RetryLog<'a> {
    pub fn new(run: &'a Tally) -> Self {
        RetryLog { pair: Retries::default(), run }
    }
    fn busy(&mut self) {
        self.pair.busy += 1;
        self.run.busy.fetch_add(1, Ordering::Relaxed);
    }
    fn reconnect(&mut self) {
        self.pair.reconnects += 1;
        self.run.reconnects.fetch_add(1, Ordering::Relaxed);
    }
    pub fn resubmit(&mut self) {
        self.pair.resubmits += 1;
        self.run.resubmits.fetch_add(1, Ordering::Relaxed);
    }
}

/// A pair's upload, read once and sent as often as the server needs.
pub struct Upload {
    /// Part name, file name (its extension tells the server the format), bytes.
    parts: Vec<(&'static str, String, Vec<u8>)>,
    options: String,
}

impl Upload {
    pub async fn read(files: &PairFiles) -> Result<Upload, Failure> {
        let mut parts = Vec::new();
        let named = [
            ("source", Some(&files.source)),
            ("target", Some(&files.target)),
            ("source_color", files.source_color.as_ref()),
            ("target_color", files.target_color.as_ref()),
        ];
        for (part, path) in named {
            let Some(path) = path else { continue };
            let bytes = tokio::fs::read(path).await.map_err(|e| {
                let mut f = Failure::new("io_error", format!("{}: {e}", path.display()));
                f.details = serde_json::json!({"file": path.display().to_string(), "part": part});
                f
            })?;
            let name =
                path.file_name().map_or_else(|| part.to_string(), |n| n.to_string_lossy().into_owned());
            parts.push((part, name, bytes));
        }
        Ok(Upload { parts, options: files.options.to_string() })
    }

    fn form(&self) -> reqwest::multipart::Form {
        let mut form = reqwest::multipart::Form::new();
        for (part, name, bytes) in &self.parts {
            form = form.part(*part, reqwest::multipart::Part::bytes(bytes.clone()).file_name(name.clone()));
        }
        form.text("options", self.options.clone())
    }
}

/// How a followed job ended, when it did not end with a view.
pub enum Unfollowed {
    /// The server no longer knows the job (404 after a restart, 410 evicted) or its shutdown
    /// canceled it: send it again.
    Lost,
    Failed(Failure),
}

/// What an answer means to the client.
enum Answer {
    Ok(Value),
    /// 503 with `Retry-After`: come back then.
    Busy(Duration),
    /// 404 or 410.
    Gone(Failure),
    Refused(Failure),
}

async fn answer(resp: reqwest::Response) -> Answer {
    let status = resp.status();
    let retry_after = resp
        .headers()
        .get(header::RETRY_AFTER)
        .and_then(|v| v.to_str().ok())
        .and_then(|s| s.trim().parse::<f64>().ok())
        .filter(|s| s.is_finite() && *s >= 0.0);
    let body = resp.text().await.unwrap_or_default();
    if status.is_success() {
        return match serde_json::from_str(&body) {
            Ok(v) => Answer::Ok(v),
            Err(e) => Answer::Refused(Failure {
                status: Some(status.as_u16()),
                ..Failure::new("internal", format!("the server's answer is not JSON ({e}): {body:.200}"))
            }),
        };
    }
    let failure = Failure::from_answer(status.as_u16(), &body);
    match (status, retry_after) {
        (StatusCode::SERVICE_UNAVAILABLE, Some(secs)) => {
            Answer::Busy(Duration::from_secs_f64(secs.min(600.0)))
        }
        (StatusCode::NOT_FOUND | StatusCode::GONE, _) => Answer::Gone(failure),
        _ => Answer::Refused(failure),
    }
}

/// The wait before the `n`th retry of a failed connection (n >= 1): 0.25 s doubling, at most 15 s.
fn backoff(n: u32) -> Duration {
    Duration::from_secs_f64((0.25 * 2f64.powi(n.saturating_sub(1).min(6) as i32)).min(15.0))
}

/// A gpcr server.
pub struct Server {
    http: reqwest::Client,
    /// The base URL, without a trailing slash.
    pub base: String,
    token: Option<String>,
    patience: u32,
}

impl Server {
    pub fn new(base: &str, token: Option<String>, patience: u32) -> Result<Server, Failure> {
        let http = reqwest::Client::builder()
            .connect_timeout(Duration::from_secs(10))
            // Longer than the events' keep-alive (15 s) and an upload's wait for parse memory (30 s).
            .read_timeout(Duration::from_secs(90))
            .build()
            .map_err(|e| Failure::new("internal", format!("cannot make an HTTP client: {e}")))?;
        Ok(Server { http, base: base.trim_end_matches('/').to_string(), token, patience })
    }

    /// Failed connections retried in a row, and jobs sent again, before a pair is given up.
    pub fn patience(&self) -> u32 {
        self.patience
    }

    fn request(&self, method: Method, path: &str) -> RequestBuilder {
        let r = self.http.request(method, format!("{}{path}", self.base));
        match &self.token {
            Some(t) => r.bearer_auth(t),
            None => r,
        }
    }

    fn unreachable(&self, e: &reqwest::Error) -> Failure {
        let mut f = Failure::new(
            "io_error",
            format!("cannot reach the server at {} ({} tries): {e}", self.base, self.patience + 1),
        );
        f.details = serde_json::json!({"server": self.base});
        f
    }

    /// Count a failed connection; the failure once `patience` ran out.
    async fn after_failed_connection(
        &self,
        down: &mut u32,
        e: &reqwest::Error,
        log: &mut RetryLog<'_>,
    ) -> Result<(), Failure> {
        *down += 1;
        if *down > self.patience {
            return Err(self.unreachable(e));
        }
        log.reconnect();
        tokio::time::sleep(backoff(*down)).await;
        Ok(())
    }

    /// What the server can do (`/v1/models`): reached first, so that a wrong URL or
    /// token stops the run before any pair is read.
    pub async fn models(&self, log: &mut RetryLog<'_>) -> Result<Value, Failure> {
        let mut down = 0;
        loop {
            match self.request(Method::GET, "/v1/models").send().await {
                Err(e) => self.after_failed_connection(&mut down, &e, log).await?,
                Ok(resp) => match answer(resp).await {
                    Answer::Ok(v) => return Ok(v),
                    Answer::Busy(d) => {
                        log.busy();
                        tokio::time::sleep(d).await;
                    }
                    Answer::Gone(f) | Answer::Refused(f) => return Err(f),
                },
            }
        }
    }

    /// Upload a pair; the id of the job it was accepted as.
    pub async fn submit(&self, upload: &Upload, log: &mut RetryLog<'_>) -> Result<String, Failure> {
        let mut down = 0;
        loop {
            match self.request(Method::POST, "/v1/registrations").multipart(upload.form()).send().await {
                Err(e) => self.after_failed_connection(&mut down, &e, log).await?,
                Ok(resp) => match answer(resp).await {
                    Answer::Ok(view) => {
                        return view["id"].as_str().map(String::from).ok_or_else(|| {
                            Failure::new(
                                "internal",
                                format!("the server accepted the pair without a job id: {view}"),
                            )
                        });
                    }
                    Answer::Busy(d) => {
                        down = 0;
                        log.busy();
                        tokio::time::sleep(d).await;
                    }
                    Answer::Gone(f) | Answer::Refused(f) => return Err(f),
                },
            }
        }
    }

    /// Follow job `id` to its end through its events (`progress` gets each percentage); the
    /// job's final view (its status says how it ended).
    pub async fn follow(
        &self,
        id: &str,
        progress: &mut dyn FnMut(f64),
        log: &mut RetryLog<'_>,
    ) -> Result<Value, Unfollowed> {
        let (events, job) = (format!("/v1/registrations/{id}/events"), format!("/v1/registrations/{id}"));
        let mut down = 0;
        loop {
            match self.request(Method::GET, &events).header(header::ACCEPT, "text/event-stream").send().await
            {
                Err(e) => {
                    self.after_failed_connection(&mut down, &e, log).await.map_err(Unfollowed::Failed)?;
                    continue;
                }
                Ok(resp) if resp.status().is_success() => {
                    down = 0;
                    let mut stream = resp.bytes_stream().eventsource();
                    while let Some(Ok(event)) = stream.next().await {
                        let Ok(view) = serde_json::from_str::<Value>(&event.data) else { continue };
                        progress(view["progress"]["percent"].as_f64().unwrap_or(0.0));
                        if event.event == "done" {
                            return ended(view);
                        }
                    }
                    // The stream broke off before `done`: ask for the job itself below.
                }
                Ok(resp) => match answer(resp).await {
                    Answer::Gone(_) => return Err(Unfollowed::Lost),
                    Answer::Refused(f) => return Err(Unfollowed::Failed(f)),
                    Answer::Busy(d) => {
                        log.busy();
                        tokio::time::sleep(d).await;
                        continue;
                    }
                    Answer::Ok(_) => {}
                },
            }
            match self.request(Method::GET, &job).send().await {
                Err(e) => {
                    self.after_failed_connection(&mut down, &e, log).await.map_err(Unfollowed::Failed)?;
                    continue;
                }
                Ok(resp) => match answer(resp).await {
                    Answer::Ok(view) if is_finished(&view) => return ended(view),
                    Answer::Ok(_) => {}
                    Answer::Gone(_) => return Err(Unfollowed::Lost),
                    Answer::Refused(f) => return Err(Unfollowed::Failed(f)),
                    Answer::Busy(d) => tokio::time::sleep(d).await,
                },
            }
            log.reconnect();
            tokio::time::sleep(backoff(down.max(1))).await;
        }
    }
}

/// A final view, unless the server's shutdown canceled the job (its error is `shutting_down`):
/// nothing was wrong with it, so it is sent again like a job the server lost.
fn ended(view: Value) -> Result<Value, Unfollowed> {
    if view["status"] == "canceled" && view["error"]["code"] == "shutting_down" {
        return Err(Unfollowed::Lost);
    }
    Ok(view)
}

/// Whether a job view is final.
pub fn is_finished(view: &Value) -> bool {
    matches!(view["status"].as_str(), Some("succeeded" | "failed" | "canceled"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backoff_doubles_from_a_quarter_second_up_to_fifteen() {
        let waits: Vec<f64> = (1..=9).map(|n| backoff(n).as_secs_f64()).collect();
        assert_eq!(waits, [0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 15.0, 15.0, 15.0]);
    }

    #[test]
    fn a_server_error_body_keeps_its_code_and_a_foreign_one_says_what_came() {
        let body = r#"{"error": {"code": "invalid_point_cloud", "message": "part source: bad", "details": {"part": "source"}}}"#;
        let f = Failure::from_answer(400, body);
        assert_eq!(
            (f.code.as_str(), f.status, f.details["part"].as_str()),
            ("invalid_point_cloud", Some(400), Some("source"))
        );
        let f = Failure::from_answer(502, "<html>Bad Gateway</html>");
        assert_eq!(f.code, "internal");
        assert!(f.message.contains("502") && f.message.contains("Bad Gateway"), "{}", f.message);
        let view = serde_json::json!({"status": "canceled"});
        assert_eq!(Failure::from_job(&view).code, "canceled");
    }
}
