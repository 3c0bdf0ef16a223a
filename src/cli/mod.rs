//! Subcommands of the `gpcr` binary.

pub mod args;
pub mod eval;
pub mod fusion_args;
pub mod healthcheck;
pub mod register;
pub mod serve;
