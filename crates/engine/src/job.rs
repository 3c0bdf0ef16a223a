//! What a job is: its input, options, lifecycle and the views the server shows of it.

use crate::camera::Intrinsics;
use crate::cloud::PointCloud;
use crate::cloud::io::LoadReport;
use crate::error::Error;
use crate::features::{FusionInputs, FusionOptions};
use crate::generate::GenerationParams;
use crate::register::params::RegistrationParams;
use crate::register::result::RegistrationResult;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::SystemTime;
use utoipa::ToSchema;

pub type JobId = String;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum JobStatus {
    Queued,
    Running,
    Succeeded,
    Failed,
    Canceled,
}

impl JobStatus {
    pub fn is_terminal(self) -> bool {
        matches!(self, JobStatus::Succeeded | JobStatus::Failed | JobStatus::Canceled)
    }
    pub fn as_str(self) -> &'static str {
        match self {
            JobStatus::Queued => "queued",
            JobStatus::Running => "running",
            JobStatus::Succeeded => "succeeded",
            JobStatus::Failed => "failed",
            JobStatus::Canceled => "canceled",
        }
    }
}

/// Where a job is. `step`/`total` count pipeline stages, or denoising steps while generating.
#[derive(Debug, Clone, Serialize, ToSchema, PartialEq)]
pub struct Progress {
    pub stage: String,
    pub step: usize,
    pub total: usize,
    pub percent: f64,
    /// Jobs ahead of this one while queued (0 = next).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub queue_position: Option<usize>,
}

/// Generation settings of one request (Match-ControlNet): whether it generates, and the
/// generator's own settings, validated at submission.
#[derive(Debug, Clone, PartialEq)]
pub struct GenerationRequest {
    pub enabled: bool,
    pub params: GenerationParams,
}

impl GenerationRequest {
    /// Jobs whose generation settings agree can be denoised in lockstep in one batch.
    pub fn batch_key(&self) -> Option<String> {
        self.enabled.then(|| {
            // One batch shares one prompt encoding, so the prompts are part of the key.
            let p = &self.params;
            format!(
                "{}|{}x{}|{}|{}|{}|{:?}|{:?}",
                p.steps,
                p.width,
                p.height,
                p.scheduler.as_str(),
                p.guidance_scale,
                p.controlnet_scale,
                p.prompt,
                p.negative_prompt
            )
        })
    }
}

/// One uploaded cloud after parsing.
#[derive(Debug)]
pub struct CloudInput {
    /// Upload part or file name, used in messages.
    pub name: String,
    pub cloud: PointCloud,
    pub load: LoadReport,
}

/// Everything the worker needs to run one registration.
#[derive(Debug)]
pub struct JobInput {
    pub source: CloudInput,
    pub target: CloudInput,
    pub params: RegistrationParams,
    pub generation: GenerationRequest,
    /// Image-feature fusion settings and the uploaded colour images.
    pub fusion: FusionOptions,
    pub colour: FusionInputs,
    /// Image names the client asked for (the preview is always made).
    pub images: Vec<String>,
}

impl JobInput {
    /// Rough bytes held, for the results memory budget.
    pub fn approx_bytes(&self) -> usize {
        let cloud = |c: &PointCloud| {
            c.points.len() * 12
                + c.normals.as_ref().map_or(0, |n| n.len() * 12)
                + c.colors.as_ref().map_or(0, |c| c.len() * 3)
        };
        let image = |i: &Option<image::RgbImage>| i.as_ref().map_or(0, |i| i.as_raw().len());
        cloud(&self.source.cloud)
            + cloud(&self.target.cloud)
            + image(&self.colour.source_image)
            + image(&self.colour.target_image)
            + 1024
    }
}

/// What generation did for a job, always reported (off, and why, when it did not run).
#[derive(Debug, Clone, Serialize, ToSchema, PartialEq)]
pub struct GenerationReport {
    pub requested: bool,
    pub ran: bool,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    /// Seed of the initial noise (the registration seed).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    /// Pairs denoised together in this job's lockstep batch.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub batch_size: Option<usize>,
    /// Seconds the batch's generation took (all its pairs together).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub seconds: Option<f64>,
}

/// A finished job's products.
#[derive(Debug, Clone)]
pub struct JobOutput {
    pub result: RegistrationResult,
    /// PNG-encoded images by name ("preview", "condition", "source", "target", "canvas").
    pub images: BTreeMap<String, Arc<Vec<u8>>>,
    pub generation: GenerationReport,
}

impl JobOutput {
    pub fn approx_bytes(&self) -> usize {
        self.images.values().map(|i| i.len()).sum::<usize>() + 4096 + self.result.correspondences.len() * 40
    }
}

/// Intrinsics given per cloud in a request's options.
#[derive(Debug, Clone, Copy, Deserialize, Serialize, ToSchema, PartialEq)]
#[serde(untagged)]
pub enum IntrinsicsSpec {
    /// [fx, fy, cx, cy]
    List([f64; 4]),
    Object(Intrinsics),
}

impl IntrinsicsSpec {
    pub fn to_intrinsics(self) -> Intrinsics {
        match self {
            IntrinsicsSpec::List([fx, fy, cx, cy]) => Intrinsics { fx, fy, cx, cy, width: 0, height: 0 },
            IntrinsicsSpec::Object(k) => k,
        }
    }
}

/// The lifecycle record of one job.
#[derive(Debug)]
pub struct JobRecord {
    pub id: JobId,
    pub batch: Option<String>,
    pub status: JobStatus,
    pub progress: Progress,
    pub created: SystemTime,
    pub started: Option<SystemTime>,
    pub finished: Option<SystemTime>,
    pub input: Option<Arc<JobInput>>,
    pub output: Option<Arc<JobOutput>>,
    pub error: Option<Error>,
    pub cancel: Arc<AtomicBool>,
    /// Incremented on every change, so waiters can tell news from old state.
    pub version: u64,
}
