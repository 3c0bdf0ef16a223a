//! Subcommands of the `gpcr` binary.

pub mod args;
pub mod eval;
pub mod healthcheck;
pub mod register;
pub mod serve;
