//! gpcr-geometry, the bottom layer: point clouds and their readers (`cloud`), pinhole cameras and
//! depth rendering (`camera`), geometric registration from FPFH to the verdict (`register`),
//! benchmark pairs and their scores (`eval`), a synthetic RGB-D pair of a procedural room (`synth`),
//! and the one error-code table (`error`).
//! Nothing here knows about models, jobs or HTTP.

pub mod camera;
pub mod cloud;
pub mod error;
pub mod eval;
pub mod files;
pub mod names;
pub mod register;
pub mod synth;

pub use error::{Error, ErrorCode, Result};
