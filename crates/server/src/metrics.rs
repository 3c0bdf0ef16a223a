//! Prometheus metrics: HTTP traffic by route template (never by id), jobs, queue, stages,
//! batches, diffusion steps, models. Units in the names, `_total` on counters.

use crate::engine::Telemetry;
use crate::engine::job::{JobStage, JobStatus};
use axum::extract::{MatchedPath, Request, State};
use axum::middleware::Next;
use axum::response::Response;
use prometheus::{
    Encoder, Histogram, HistogramOpts, HistogramVec, IntCounterVec, IntGauge, IntGaugeVec, Opts, Registry,
    TextEncoder,
};
use std::time::Instant;

pub struct Metrics {
    pub registry: Registry,
    pub http_requests: IntCounterVec,
    pub http_duration: HistogramVec,
    pub jobs: IntCounterVec,
    pub queue_depth: IntGauge,
    pub jobs_running: IntGauge,
    pub stage_duration: HistogramVec,
    pub batch_size: Histogram,
    pub diffusion_step: Histogram,
    pub models_loaded: IntGaugeVec,
    pub results_memory: IntGauge,
}

fn registered<T: prometheus::core::Collector + Clone + 'static>(r: &Registry, m: T) -> T {
    r.register(Box::new(m.clone())).expect("metric names are unique");
    m
}

impl Metrics {
    /// Every series carries `replica="<name>"`, so the counters of several replicas sum in
    /// Prometheus (the shared queue depth is the same on each: take its max).
    pub fn new(replica: &str) -> Self {
        let labels = std::collections::HashMap::from([("replica".to_string(), replica.to_string())]);
        let r = Registry::new_custom(None, Some(labels)).unwrap_or_default();
        let secs = vec![0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 300.0];
        Metrics {
            http_requests: registered(
                &r,
                IntCounterVec::new(
                    Opts::new(
                        "gpcr_http_requests_total",
                        "HTTP requests by method, route template and status",
                    ),
                    &["method", "route", "status"],
                )
                .unwrap(),
            ),
            http_duration: registered(
                &r,
                HistogramVec::new(
                    HistogramOpts::new("gpcr_http_request_duration_seconds", "HTTP request handling time")
                        .buckets(secs.clone()),
                    &["method", "route"],
                )
                .unwrap(),
            ),
            jobs: registered(
                &r,
                IntCounterVec::new(Opts::new("gpcr_jobs_total", "Finished jobs by outcome"), &["outcome"])
                    .unwrap(),
            ),
            queue_depth: registered(
                &r,
                IntGauge::new("gpcr_queue_depth", "Jobs waiting in the queue").unwrap(),
            ),
            jobs_running: registered(&r, IntGauge::new("gpcr_jobs_running", "Jobs running now").unwrap()),
            stage_duration: registered(
                &r,
                HistogramVec::new(
                    HistogramOpts::new("gpcr_job_stage_duration_seconds", "Time per pipeline stage")
                        .buckets(secs.clone()),
                    &["stage"],
                )
                .unwrap(),
            ),
            batch_size: registered(
                &r,
                Histogram::with_opts(
                    HistogramOpts::new("gpcr_batch_size", "Pairs per formed batch")
                        .buckets(vec![1.0, 2.0, 4.0, 8.0, 16.0, 32.0]),
                )
                .unwrap(),
            ),
            diffusion_step: registered(
                &r,
                Histogram::with_opts(
                    HistogramOpts::new(
                        "gpcr_diffusion_step_duration_seconds",
                        "Time per denoising step of a batch",
                    )
                    .buckets(secs),
                )
                .unwrap(),
            ),
            models_loaded: registered(
                &r,
                IntGaugeVec::new(Opts::new("gpcr_models_loaded", "1 when the model is loaded"), &["model"])
                    .unwrap(),
            ),
            results_memory: registered(
                &r,
                IntGauge::new("gpcr_results_memory_bytes", "Approximate bytes held by kept jobs").unwrap(),
            ),
            registry: r,
        }
    }

    /// The text exposition format.
    pub fn render(&self) -> String {
        let mut buf = Vec::new();
        let _ = TextEncoder::new().encode(&self.registry.gather(), &mut buf);
        String::from_utf8(buf).unwrap_or_default()
    }
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new("gpcr")
    }
}

impl Telemetry for Metrics {
    fn job_finished(&self, status: JobStatus) {
        self.jobs.with_label_values(&[status.to_string()]).inc();
    }
    fn stage_seconds(&self, stage: JobStage, seconds: f64) {
        if stage != JobStage::Queued {
            self.stage_duration.with_label_values(&[stage.to_string()]).observe(seconds);
        }
    }
    fn batch_formed(&self, pairs: usize) {
        self.batch_size.observe(pairs as f64);
    }
    fn diffusion_step(&self, seconds: f64) {
        self.diffusion_step.observe(seconds);
    }
}

/// Count and time every request under its route template (`/v1/registrations/{id}`), so label
/// cardinality stays bounded.
pub async fn track(State(m): State<std::sync::Arc<Metrics>>, req: Request, next: Next) -> Response {
    let route =
        req.extensions().get::<MatchedPath>().map_or("unmatched".to_string(), |p| p.as_str().to_string());
    let method = req.method().as_str().to_string();
    let t0 = Instant::now();
    let resp = next.run(req).await;
    m.http_duration.with_label_values(&[&method, &route]).observe(t0.elapsed().as_secs_f64());
    m.http_requests.with_label_values(&[&method, &route, resp.status().as_str()]).inc();
    resp
}
