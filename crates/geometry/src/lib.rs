//! gpcr-geometry, the bottom layer: point clouds and their readers (`cloud`), pinhole cameras and
//! depth rendering (`camera`), geometric registration from FPFH to the verdict (`register`),
//! benchmark pairs and their scores (`eval`), a synthetic RGB-D pair of a procedural room (`synth`),
//! and the one error-code table (`error`).
//!
//! Nothing here runs a model, a job or a server. Three kinds of shared vocabulary live here all
//! the same, because every layer above needs them and this is the one crate all of them depend
//! on: the error table (each code with the HTTP status and exit code it maps to: numbers, no
//! HTTP code), the names of the choices a result reports (`register::sets`: which image
//! backend or fusion strategy made a match set, as enums; the models themselves are in
//! `gpcr-models`) and the result's own schema (behind the `schema` feature, for the server's
//! OpenAPI document).

pub mod camera;
pub mod cloud;
pub mod error;
pub mod eval;
pub mod files;
pub mod names;
pub mod register;
pub mod synth;

pub use error::{Error, ErrorCode, Result};
