//! gpcr: generative point cloud registration. This package is the top of the workspace: the
//! `gpcr` command line (`src/main.rs`, `src/cli/`) and the integration tests. The library
//! below is every layer's crate under one name, for the CLI and the tests:
//! `gpcr-geometry` (cloud, camera, register, eval, error) < `gpcr-models` (generate, features)
//! < `gpcr-engine` (the use case, queue, store, settings) < `gpcr-server` (HTTP).

pub use gpcr_engine::{self as engine, config};
pub use gpcr_geometry::{Error, ErrorCode, Result, camera, cloud, error, eval, files, register, synth};
pub use gpcr_models::{device, features, generate};
pub use gpcr_server as server;
