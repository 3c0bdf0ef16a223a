//! gpcr: generative point cloud registration.
//!
//! Layers, arrows pointing down: `server` -> `engine` -> (`generate`, `features`, `register`)
//! -> `cloud`, `camera` -> `error`.

pub mod camera;
pub mod cloud;
pub mod config;
pub mod engine;
pub mod error;
pub mod eval;
pub mod features;
pub mod generate;
pub mod register;
pub mod server;

pub use error::{Error, ErrorCode, Result};
