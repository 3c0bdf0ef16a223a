//! gpcr-engine, the use-case layer: [`registrar`] plans and runs one registration (the CLI's
//! `register` and `eval` and the server's worker all call it), [`service`] runs jobs for the
//! server (a bounded queue, a batcher, one worker thread that owns the models, a job store),
//! [`config`] holds the settings whose `[registration]` and `[generation]` sections are every
//! request's defaults. No HTTP here and no API description: the server has its own views.

mod access;
pub mod config;
pub mod finetune;
mod generation;
pub mod job;
pub mod models;
mod preview;
mod queue;
pub mod registrar;
pub mod request;
pub mod service;
mod shared_store;
mod store;
mod worker;

pub use models::{BackendStatus, Capabilities, LoadedModels, ModelConfig, ModelInfo};
pub use registrar::{Outcome, Plan, Registrar};
pub use request::{CloudInput, ImageName, Request, RequestDefaults, RequestOptions, Upload};
pub use service::{Engine, EngineConfig, NoTelemetry, StoreConfig, Telemetry};
pub use worker::{Runner, run_plan};

/// The choices a request names, for the layers above that must not reach the model layer
/// itself (the server never touches tensors): the plain enums only.
pub mod choices {
    pub use crate::device::DeviceChoice;
    pub use crate::features::{FusionStrategy, ImageBackend, ImageSource};
    pub use crate::generate::{Precision, SamplerKind};
    pub use crate::register::params::Method;
    pub use crate::register::refine::RefineMethod;
}

// The layers below under their usual names.
use gpcr_geometry::{camera, cloud, error, eval, files, register};
use gpcr_models::{device, features, generate};
