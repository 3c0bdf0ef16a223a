//! What clients see of jobs, batches and models. One policy: a type the engine already has is
//! sent as it is, describing its own schema behind the engine's `schema` feature (the result,
//! a job's status and progress, its generation report, the models and their device, the
//! defaults); the server adds a type only where it composes one (a job view with its links, the
//! capabilities with this server's defaults, a batch's counts).

use crate::api_error::ErrorDetail;
use crate::cloud::io::LoadReport;
use crate::config::RegistrationDefaults;
use crate::engine::Capabilities;
use crate::engine::choices::ImageBackend;
use crate::engine::job::{GenerationReport, JobRecord, JobStatus, Progress};
use crate::register::result::RegistrationResult;
use serde::Serialize;
use std::collections::BTreeMap;
use std::time::{SystemTime, UNIX_EPOCH};
use utoipa::ToSchema;

#[derive(Serialize, ToSchema)]
pub struct CloudView {
    /// Upload part name and file name.
    pub name: String,
    pub load: LoadReport,
}

/// Where a job is, and while it waits, how many jobs are ahead of it.
#[derive(Serialize, ToSchema)]
pub struct ProgressView {
    #[serde(flatten)]
    pub progress: Progress,
    /// Jobs ahead of this one while queued (0 = next).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub queue_position: Option<usize>,
}

/// What generation did for a job, and whether this server can generate.
#[derive(Serialize, ToSchema)]
pub struct GenerationView {
    /// Whether this server can generate at all.
    pub available: bool,
    #[serde(flatten)]
    pub report: GenerationReport,
}

/// What the loaded models allow, and what this server's defaults are.
#[derive(Serialize, ToSchema)]
#[schema(examples(json!({"generation": false, "generation_reason": "no diffusion weights configured: set models.sd and models.controlnet (GPCR_MODELS__SD, GPCR_MODELS__CONTROLNET) to diffusers-layout folders of Stable Diffusion 1.5 and a depth ControlNet", "backends": [{"name": "color", "available": true}, {"name": "keypoints", "available": true}, {"name": "sd", "available": false, "reason": "no diffusion weights configured: set models.sd and models.controlnet (GPCR_MODELS__SD, GPCR_MODELS__CONTROLNET) to diffusers-layout folders of Stable Diffusion 1.5 and a depth ControlNet"}, {"name": "dinov2", "available": false, "reason": "no DINOv2 weights configured: set models.dinov2 (GPCR_MODELS__DINOV2) to a folder with config.json and model.safetensors, as facebook/dinov2-small ships; `gpcr models sources` says where to get them"}, {"name": "alike", "available": false, "reason": "no ALIKE weights configured: set models.alike (GPCR_MODELS__ALIKE) to the authors' folder of alike-{t,s,n,l}.pth (or one of those files) and models.alike_size to one of t, s, n, l; `gpcr models sources` says where to get them"}, {"name": "xfeat", "available": false, "reason": "no XFeat weights configured: set models.xfeat (GPCR_MODELS__XFEAT) to an ONNX export of the authors' weights (such as xfeat_2048_640x360.onnx); `gpcr models sources` says where to get them"}], "image_features": ["color", "keypoints"], "models": [{"name": "fpfh-kcore-ransac-gicp", "kind": "geometric registration", "loaded": true, "device": "cpu", "dtype": "f64"}], "device": "cpu", "dtype": "f32", "device_memory": {"name": "AMD EPYC", "total_bytes": 25769803776_i64, "free_bytes": 21474836480_i64}, "defaults": {"method": "auto", "refine": "auto", "voxel": 0.0, "seed": 0, "correspondences": 100}})))]
pub struct CapabilitiesView {
    #[serde(flatten)]
    pub capabilities: Capabilities,
    /// The names of the `backends` that are available: what `image_features` may ask for.
    #[schema(value_type = Vec<String>)]
    pub image_features: Vec<ImageBackend>,
    /// What the options a request leaves out become on this server, so that clients (the
    /// page's selectors) show what an unset option really means here.
    pub defaults: RegistrationDefaults,
}

impl CapabilitiesView {
    pub fn of(c: &Capabilities, d: &RegistrationDefaults) -> CapabilitiesView {
        CapabilitiesView { capabilities: c.clone(), image_features: c.image_features(), defaults: d.clone() }
    }
}

#[derive(Serialize, ToSchema)]
pub struct Links {
    #[serde(rename = "self")]
    pub self_: String,
    pub events: String,
    /// Image URLs by name (present once the job succeeded).
    pub images: BTreeMap<String, String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub aligned_ply: Option<String>,
}

#[derive(Serialize, ToSchema)]
#[schema(examples(json!({"id": "823af17c-1cc0-48a2-bf1b-8923ed8e2094", "status": "queued", "created_at": "2026-12-20T22:58:22.502Z", "progress": {"stage": "queued", "step": 0, "total": 7, "percent": 0.0, "queue_position": 0}, "queued_seconds": 0.00005, "running_seconds": 0.0, "generation": {"available": false, "requested": false, "ran": false, "reason": "no diffusion weights configured"}, "source": {"name": "source (source.depth.png)", "load": {"format": "depth_png", "has_normals": false, "has_colors": false, "sanitize": {"points_in": 307063, "dropped_non_finite": 0, "points_out": 307063, "normals_dropped": false}}}, "attempts": 0, "links": {"self": "/v1/registrations/823af17c-1cc0-48a2-bf1b-8923ed8e2094", "events": "/v1/registrations/823af17c-1cc0-48a2-bf1b-8923ed8e2094/events", "images": {}}})))]
pub struct JobView {
    pub id: String,
    pub status: JobStatus,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub batch_id: Option<String>,
    /// RFC 3339 UTC times.
    pub created_at: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub started_at: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub finished_at: Option<String>,
    pub progress: ProgressView,
    /// Seconds spent waiting and running so far.
    pub queued_seconds: f64,
    pub running_seconds: f64,
    pub generation: GenerationView,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub source: Option<CloudView>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub target: Option<CloudView>,
    /// Workers that took the job: 0 while it waits, 1 normally, more when a worker was lost
    /// and another took over (shared store).
    pub attempts: u32,
    /// The registration, once succeeded (correspondences capped by `?correspondences=N`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub result: Option<RegistrationResult>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<ErrorDetail>,
    pub links: Links,
}

#[derive(Serialize, ToSchema)]
#[schema(examples(json!({"id": "5d0c3f0e-8f7a-4d8e-9a51-2f1f5b0c9e11", "jobs": ["a1", "b2"], "counts": {"queued": 1, "running": 1}, "done": false, "links": {"self": "/v1/batches/5d0c3f0e-8f7a-4d8e-9a51-2f1f5b0c9e11", "jobs": ["/v1/registrations/a1", "/v1/registrations/b2"]}})))]
pub struct BatchView {
    pub id: String,
    pub jobs: Vec<String>,
    /// Jobs per status.
    pub counts: BTreeMap<String, usize>,
    /// True once every job is finished (succeeded, failed or canceled).
    pub done: bool,
    pub links: BatchLinks,
}

#[derive(Serialize, ToSchema)]
pub struct BatchLinks {
    #[serde(rename = "self")]
    pub self_: String,
    pub jobs: Vec<String>,
}

/// RFC 3339 (UTC, millisecond) rendering of a time, without a date-time dependency.
pub fn rfc3339(t: SystemTime) -> String {
    let d = t.duration_since(UNIX_EPOCH).unwrap_or_default();
    let secs = d.as_secs() as i64;
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Civil-from-days (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}-{month:02}-{day:02}T{:02}:{:02}:{:02}.{:03}Z",
        rem / 3600,
        (rem % 3600) / 60,
        rem % 60,
        d.subsec_millis()
    )
}

fn seconds_between(a: SystemTime, b: Option<SystemTime>) -> f64 {
    b.unwrap_or_else(SystemTime::now).duration_since(a).map(|d| d.as_secs_f64()).unwrap_or(0.0)
}

/// The view of a copy of a job record. `queue_position` comes from the engine; `available`
/// says whether generation can run on this server.
pub fn job_view(
    r: &JobRecord,
    queue_position: Option<usize>,
    correspondences: usize,
    generation_available: bool,
    generation_reason: Option<&str>,
) -> JobView {
    let base = format!("/v1/registrations/{}", r.id);
    let queued = r.status == JobStatus::Queued;
    let output = r.output.as_ref();
    let mut images = BTreeMap::new();
    if let Some(o) = output {
        for name in &o.images {
            images.insert(name.to_string(), format!("{base}/images/{name}.png"));
        }
    }
    let result = output.map(|o| {
        let mut res = o.result.clone();
        res.correspondences.truncate(correspondences);
        res
    });
    let report = match output {
        Some(o) => o.generation.clone(),
        None => GenerationReport {
            requested: r.summary.generates,
            ran: false,
            reason: (!generation_available).then(|| generation_reason.unwrap_or("").to_string()),
            seed: None,
            batch_size: None,
            seconds: None,
        },
    };
    let generation = GenerationView { available: generation_available, report };
    let queued_until = r.started.or(r.finished);
    JobView {
        id: r.id.clone(),
        status: r.status,
        batch_id: r.batch.clone(),
        created_at: rfc3339(r.created),
        started_at: r.started.map(rfc3339),
        finished_at: r.finished.map(rfc3339),
        progress: ProgressView {
            progress: r.progress.clone(),
            queue_position: queued.then(|| queue_position.unwrap_or(0)),
        },
        queued_seconds: seconds_between(r.created, queued_until),
        running_seconds: r.started.map_or(0.0, |s| seconds_between(s, r.finished)),
        generation,
        source: Some(CloudView { name: r.summary.source.name.clone(), load: r.summary.source.load.clone() }),
        target: Some(CloudView { name: r.summary.target.name.clone(), load: r.summary.target.load.clone() }),
        attempts: r.attempts,
        result,
        error: r.error.as_ref().map(|e| ErrorDetail {
            code: e.code.as_str().to_string(),
            message: e.message.clone(),
            details: e.details.clone(),
        }),
        links: Links {
            self_: base.clone(),
            events: format!("{base}/events"),
            aligned_ply: output.is_some().then(|| format!("{base}/aligned.ply")),
            images,
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn rfc3339_of_known_instants() {
        assert_eq!(rfc3339(UNIX_EPOCH), "1970-01-01T00:00:00.000Z");
        assert_eq!(
            rfc3339(UNIX_EPOCH + Duration::from_millis(1_797_216_300_250)),
            "2026-12-14T02:45:00.250Z"
        );
        assert_eq!(rfc3339(UNIX_EPOCH + Duration::from_secs(951_782_400)), "2000-02-29T00:00:00.000Z");
    }
}
