//! What a job is: its plan, lifecycle and products, as the store keeps them.

use crate::error::{Error, ErrorCode};
use crate::register::pipeline::Stage;
use crate::register::result::RegistrationResult;
use crate::registrar::Plan;
use crate::request::ImageName;
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use std::time::SystemTime;

pub type JobId = String;
pub type BatchId = String;

/// A job's status.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum JobStatus {
    Queued,
    Running,
    Succeeded,
    Failed,
    Canceled,
}

gpcr_geometry::choice_names!(JobStatus => "job status");

impl JobStatus {
    pub fn is_terminal(self) -> bool {
        matches!(self, JobStatus::Succeeded | JobStatus::Failed | JobStatus::Canceled)
    }
}

/// Where a job is: waiting, generating, one of the registration's stages, or finished.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum JobStage {
    Queued,
    Generating,
    Downsampling,
    Normals,
    Features,
    Matching,
    Estimating,
    Refining,
    Rendering,
    /// The registration returned; the status follows.
    Done,
    Succeeded,
    Failed,
    Canceled,
}

gpcr_geometry::choice_names!(JobStage => "job stage");

impl From<Stage> for JobStage {
    fn from(s: Stage) -> JobStage {
        match s {
            Stage::Downsampling => JobStage::Downsampling,
            Stage::Normals => JobStage::Normals,
            Stage::Features => JobStage::Features,
            Stage::Matching => JobStage::Matching,
            Stage::Estimating => JobStage::Estimating,
            Stage::Refining => JobStage::Refining,
            Stage::Rendering => JobStage::Rendering,
        }
    }
}

/// Where a job is. `step`/`total` count pipeline stages, or denoising steps while generating.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
pub struct Progress {
    /// queued, generating, downsampling, normals, features, matching, estimating, refining,
    /// rendering, done, succeeded, failed or canceled.
    #[cfg_attr(feature = "schema", schema(value_type = String))]
    pub stage: JobStage,
    pub step: usize,
    pub total: usize,
    pub percent: f64,
}

impl Progress {
    pub fn at(stage: JobStage, step: usize, total: usize) -> Progress {
        Progress { stage, step, total, percent: 100.0 * step as f64 / total.max(1) as f64 }
    }
}

/// What generation did for a job, always reported (off, and why, when it did not run).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
pub struct GenerationReport {
    /// Whether the plan generates.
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

/// A finished job's products. The images' bytes are fetched on their own
/// ([`crate::Engine::image`]): a job view names them only.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct JobOutput {
    pub result: RegistrationResult,
    /// The PNG images made, by name.
    pub images: Vec<ImageName>,
    pub generation: GenerationReport,
}

impl JobOutput {
    pub fn approx_bytes(&self) -> usize {
        4096 + self.result.correspondences.len() * 40
    }
}

/// What a job view says about its inputs, kept apart from the clouds themselves.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct JobSummary {
    pub source: CloudLabel,
    pub target: CloudLabel,
    /// Whether the plan generates images.
    pub generates: bool,
}

/// A cloud's name and what reading it found.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CloudLabel {
    pub name: String,
    pub load: crate::cloud::io::LoadReport,
}

impl JobSummary {
    #[cfg(test)]
    pub fn empty() -> JobSummary {
        let label = || CloudLabel {
            name: String::new(),
            load: crate::cloud::io::LoadReport {
                format: crate::cloud::io::Format::Xyz,
                has_normals: false,
                has_colors: false,
                sanitize: Default::default(),
            },
        };
        JobSummary { source: label(), target: label(), generates: false }
    }

    pub fn of(plan: &Plan) -> JobSummary {
        let label =
            |c: &crate::request::CloudInput| CloudLabel { name: c.name.clone(), load: c.load.clone() };
        JobSummary {
            source: label(&plan.source),
            target: label(&plan.target),
            generates: plan.generation.run,
        }
    }
}

/// The lifecycle record of one job, as every store keeps it and every view reads it. Cloning is
/// cheap (the products are shared): readers take a copy and build their views outside the
/// store's lock. What only one store holds (the in-memory store's plan, images and cancel flag,
/// Redis's encoded request) stays in that store.
#[derive(Debug, Clone)]
pub struct JobRecord {
    pub id: JobId,
    pub batch: Option<BatchId>,
    pub status: JobStatus,
    pub progress: Progress,
    pub created: SystemTime,
    pub started: Option<SystemTime>,
    pub finished: Option<SystemTime>,
    pub summary: JobSummary,
    pub output: Option<Arc<JobOutput>>,
    pub error: Option<Error>,
    /// Workers that took the job (more than one when a worker was lost and another took over).
    pub attempts: u32,
}

/// The answer for a job id a store does not hold: 410 when it held it and evicted it (`gone`),
/// else 404. The one rule both stores apply.
pub fn missing(id: &str, gone: bool) -> Error {
    if gone {
        Error::new(ErrorCode::Expired, format!("job {id} finished and its result was evicted")).with("id", id)
    } else {
        Error::new(ErrorCode::NotFound, format!("no job with id {id}")).with("id", id)
    }
}

/// The answer for a batch id a store does not hold (batches are not tombstoned).
pub fn no_batch(id: &str) -> Error {
    Error::new(ErrorCode::NotFound, format!("no batch with id {id}")).with("id", id)
}
