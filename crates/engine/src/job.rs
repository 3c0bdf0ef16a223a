//! What a job is: its plan, lifecycle and products, as the store keeps them.

use crate::error::Error;
use crate::register::pipeline::Stage;
use crate::register::result::RegistrationResult;
use crate::registrar::Plan;
use crate::request::ImageName;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::SystemTime;

pub type JobId = String;
pub type BatchId = String;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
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
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Progress {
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
#[derive(Debug, Clone, Serialize, PartialEq)]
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

/// A finished job's products.
#[derive(Debug, Clone)]
pub struct JobOutput {
    pub result: RegistrationResult,
    /// PNG-encoded images by name.
    pub images: BTreeMap<ImageName, Arc<Vec<u8>>>,
    pub generation: GenerationReport,
}

impl JobOutput {
    pub fn approx_bytes(&self) -> usize {
        self.images.values().map(|i| i.len()).sum::<usize>() + 4096 + self.result.correspondences.len() * 40
    }
}

/// The lifecycle record of one job. Cloning is cheap (the plan and the products are shared):
/// readers take a copy and build their views outside the store's lock.
#[derive(Debug, Clone)]
pub struct JobRecord {
    pub id: JobId,
    pub batch: Option<BatchId>,
    pub status: JobStatus,
    pub progress: Progress,
    pub created: SystemTime,
    pub started: Option<SystemTime>,
    pub finished: Option<SystemTime>,
    pub input: Option<Arc<Plan>>,
    pub output: Option<Arc<JobOutput>>,
    pub error: Option<Error>,
    pub cancel: Arc<AtomicBool>,
    /// Incremented on every change, so waiters can tell news from old state.
    pub version: u64,
}
