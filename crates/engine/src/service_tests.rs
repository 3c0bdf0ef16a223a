//! The service end to end, in process: jobs run, refusals leave nothing behind, panics fail
//! one job, cancel and shutdown, lockstep generation on the tiny random generator.

use super::*;
use crate::cloud::PointCloud;
use crate::cloud::io::{Format, LoadReport};
use crate::config::Settings;
use crate::registrar::Outcome;
use crate::request::{CloudInput, ImageName, RequestOptions};
use std::path::PathBuf;

/// Runs a call of the in-memory engine, which never waits on anything: no runtime needed.
fn now<F: std::future::Future>(f: F) -> F::Output {
    let mut f = std::pin::pin!(f);
    match f.as_mut().poll(&mut std::task::Context::from_waker(std::task::Waker::noop())) {
        std::task::Poll::Ready(v) => v,
        std::task::Poll::Pending => panic!("an in-memory engine call waited"),
    }
}

fn cloud(n: usize) -> CloudInput {
    // A small corner of three planes: enough to register quickly.
    let mut pts = Vec::new();
    for i in 0..n {
        for j in 0..n {
            let (a, b) = (i as f32 * 0.05, j as f32 * 0.05);
            pts.extend([[a, b, 0.0], [a, 0.0, b], [0.0, a, b]]);
        }
    }
    let load = LoadReport {
        format: Format::Xyz,
        has_normals: false,
        has_colors: false,
        sanitize: Default::default(),
    };
    CloudInput { name: "x".into(), cloud: PointCloud::from_points(pts), load, upload: None }
}

fn request(n: usize, options: RequestOptions) -> Request {
    Request { source: cloud(n), target: cloud(n), source_image: None, target_image: None, options }
}

fn options() -> RequestOptions {
    RequestOptions { voxel: Some(0.1), images: vec![ImageName::Preview], ..Default::default() }
}

fn config(capacity: usize, models: ModelConfig) -> EngineConfig {
    EngineConfig {
        queue_capacity: capacity,
        batch_max_pairs: 4,
        batch_window: Duration::from_millis(200),
        result_ttl: Duration::from_secs(60),
        store: StoreConfig::Memory { budget_bytes: 1 << 30 },
        role: Role::All,
        replica: "test".into(),
        models,
        defaults: RequestDefaults::from_settings(&Settings::defaults()),
    }
}

fn engine(capacity: usize) -> Arc<Engine> {
    Engine::start(config(capacity, ModelConfig::default()), Arc::new(NoTelemetry)).unwrap()
}

fn submit(e: &Engine, n: usize, count: usize) -> Result<Vec<JobId>> {
    let plans = (0..count).map(|_| e.plan(request(n, options()))).collect::<Result<Vec<_>>>()?;
    Ok(now(e.submit(plans, false))?.0)
}

fn wait_terminal(e: &Engine, id: &str) -> JobStatus {
    for _ in 0..2000 {
        let s = now(e.job(id)).unwrap().status;
        if s.is_terminal() {
            return s;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    panic!("job {id} never finished");
}

#[test]
fn jobs_run_and_report_generation_off() {
    let e = engine(8);
    let id = submit(&e, 30, 1).unwrap().remove(0);
    assert_eq!(wait_terminal(&e, &id), JobStatus::Succeeded);
    let out = now(e.job(&id)).unwrap().output.unwrap();
    assert!(out.images.contains(&ImageName::Preview));
    assert!(
        !out.generation.ran
            && out.generation.reason.as_deref().unwrap_or("").contains("no diffusion weights")
    );
    assert!(!e.capabilities().generation);
}

#[test]
fn all_or_nothing_and_shutdown_cancels_queued_with_a_reason() {
    let e = engine(3);
    let refused = submit(&e, 30, 4).unwrap_err();
    assert_eq!(refused.code, ErrorCode::QueueFull);
    assert!(refused.details.contains_key("retry_after_s"));
    assert_eq!(now(e.queue_depth()).unwrap(), 0, "a refused batch leaves nothing behind");
    let plans = (0..3).map(|_| e.plan(request(60, options())).unwrap()).collect();
    let (ids, batch) = now(e.submit(plans, true)).unwrap();
    assert_eq!(now(e.batch(&batch.unwrap())).unwrap(), ids);
    e.shutdown(Duration::from_secs(30));
    let statuses: Vec<JobStatus> = ids.iter().map(|id| now(e.job(id)).unwrap().status).collect();
    assert!(statuses.iter().all(|s| s.is_terminal()), "{statuses:?}");
    let canceled: Vec<String> =
        ids.iter().filter_map(|id| now(e.job(id)).unwrap().error.map(|x| x.message)).collect();
    assert!(canceled.iter().all(|m| m.contains("shutting down")), "{canceled:?}");
    assert!(statuses.contains(&JobStatus::Canceled), "queued jobs were canceled: {statuses:?}");
    // Canceled by the shutdown, not by a client: the code tells clients to send them again.
    for id in &ids {
        let r = now(e.job(id)).unwrap();
        if r.status == JobStatus::Canceled {
            assert_eq!(r.error.unwrap().code, ErrorCode::ShuttingDown, "{id}");
        }
    }
    assert_eq!(submit(&e, 10, 1).unwrap_err().code, ErrorCode::ShuttingDown);
}

/// Before: a refusal ran the evictor with a time 2^40 s ahead, and every finished job of every
/// client answered 410 afterwards.
#[test]
fn a_refused_submission_leaves_finished_jobs_alone() {
    let e = engine(2);
    let done = submit(&e, 20, 1).unwrap().remove(0);
    assert_eq!(wait_terminal(&e, &done), JobStatus::Succeeded);
    assert_eq!(submit(&e, 20, 3).unwrap_err().code, ErrorCode::QueueFull);
    let r = now(e.job(&done)).expect("the finished job is still there");
    assert_eq!(r.status, JobStatus::Succeeded);
    assert!(r.output.is_some());
}

/// Panics on clouds with exactly 5x5x3 points, runs normally otherwise.
fn panicky(
    r: &Registrar,
    plan: &Plan,
    g: Option<crate::registrar::Generated>,
    obs: &dyn crate::register::pipeline::Observer,
) -> Result<Outcome> {
    if plan.source.cloud.len() == 75 {
        panic!("injected failure");
    }
    r.run(plan, g, obs)
}

#[test]
fn a_panicking_job_fails_alone() {
    let e =
        Engine::start_with_runner(config(8, ModelConfig::default()), Arc::new(NoTelemetry), panicky).unwrap();
    let mut empty = e.plan(request(5, options())).unwrap();
    empty.source.cloud.points.clear();
    let plans = vec![e.plan(request(5, options())).unwrap(), empty, e.plan(request(30, options())).unwrap()];
    let ids = now(e.submit(plans, false)).unwrap().0;
    assert_eq!(wait_terminal(&e, &ids[0]), JobStatus::Failed);
    let msg = now(e.job(&ids[0])).unwrap().error.unwrap().message;
    assert!(msg.contains("panicked") && msg.contains("injected failure"), "{msg}");
    assert_eq!(wait_terminal(&e, &ids[1]), JobStatus::Failed, "an empty cloud is an error, not a panic");
    assert_eq!(wait_terminal(&e, &ids[2]), JobStatus::Succeeded, "the worker lives on");
}

fn generating_engine() -> Arc<Engine> {
    let tiny = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/fixtures/generate/tiny"));
    let models = ModelConfig {
        sd: Some(tiny.join("sd")),
        controlnet: Some(tiny.join("controlnet")),
        ..Default::default()
    };
    Engine::start(config(8, models), Arc::new(NoTelemetry)).unwrap()
}

fn generation_job(e: &Engine, steps: usize) -> Plan {
    let o = RequestOptions {
        generation: Some(true),
        steps: Some(steps),
        guidance_scale: Some(1.0),
        width: Some(32),
        height: Some(32),
        ..options()
    };
    e.plan(request(12, o)).unwrap()
}

#[test]
fn canceling_one_generating_job_leaves_its_batch_mate_running() {
    let e = generating_engine();
    assert!(e.capabilities().generation);
    let ids = now(e.submit(vec![generation_job(&e, 150), generation_job(&e, 150)], false)).unwrap().0;
    // Wait until both are generating, then cancel the first.
    let stage = |id: &str| {
        let p = now(e.job(id)).unwrap().progress;
        (p.stage, p.step)
    };
    let mut seen = false;
    for _ in 0..2000 {
        let (a, b) = (stage(&ids[0]), stage(&ids[1]));
        if a.0 == JobStage::Generating && b.0 == JobStage::Generating && a.1 > 0 {
            seen = true;
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(seen, "both jobs report denoising steps: {:?} {:?}", stage(&ids[0]), stage(&ids[1]));
    assert_eq!(now(e.cancel(&ids[0], "test")).unwrap(), JobStatus::Running);
    assert_eq!(wait_terminal(&e, &ids[0]), JobStatus::Canceled);
    assert_eq!(wait_terminal(&e, &ids[1]), JobStatus::Succeeded, "the batch-mate was not canceled");
    let out = now(e.job(&ids[1])).unwrap().output.unwrap();
    assert!(out.generation.ran && out.generation.batch_size == Some(2));
    for name in ImageName::ALL {
        assert!(out.images.contains(&name), "{name}");
    }
}

#[test]
fn canceling_every_job_of_a_batch_stops_the_denoising() {
    let e = generating_engine();
    let id = now(e.submit(vec![generation_job(&e, 999)], false)).unwrap().0.remove(0);
    for _ in 0..2000 {
        if now(e.job(&id)).unwrap().progress.step > 0 {
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let t0 = Instant::now();
    now(e.cancel(&id, "test")).unwrap();
    assert_eq!(wait_terminal(&e, &id), JobStatus::Canceled);
    assert!(t0.elapsed() < Duration::from_secs(5), "stopped within a step or so: {:?}", t0.elapsed());
    let msg = now(e.job(&id)).unwrap().error.unwrap().message;
    assert!(msg.contains("canceled"), "{msg}");
}

#[test]
fn plans_refuse_what_cannot_be_served_at_submission() {
    let e = engine(4);
    let o = RequestOptions { generation: Some(true), ..options() };
    assert_eq!(e.plan(request(5, o)).unwrap_err().code, ErrorCode::ModelUnavailable);
    let o = RequestOptions { image_features: Some(vec![crate::features::ImageBackend::Dinov2]), ..options() };
    let err = e.plan(request(5, o)).unwrap_err();
    assert_eq!(err.code, ErrorCode::ModelUnavailable);
    // Before: refused only when the job ran.
    let o = RequestOptions { image_source: Some(crate::features::ImageSource::Color), ..options() };
    let err = e.plan(request(5, o)).unwrap_err();
    assert_eq!(err.code, ErrorCode::ValidationFailed);
    assert!(err.message.contains("source has no camera"), "{}", err.message);
}
